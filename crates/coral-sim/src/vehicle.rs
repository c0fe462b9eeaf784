//! The ego vehicle: a dynamic single-track (bicycle) model with a tyre
//! friction limit, blended into a kinematic bicycle at low speed; or, with
//! `model = "kinematic"`, the original kinematic bicycle alone.
//!
//! # Why a dynamic model
//!
//! The study drives a mid-size sedan (CARLA's usual ego class) at 20 Hz. A
//! kinematic bicycle follows the commanded curvature at any speed, so a
//! policy can corner at 10-20 g; a real car cannot, and CARLA's PhysX car
//! does not. The dynamic model bounds the car by tyre friction: past the
//! limit it runs wide (understeer) instead of following the wheels.
//!
//! # The dynamic model
//!
//! State: body-frame longitudinal speed `vx` (this is `speed_mps`), lateral
//! velocity `vy` of the centre of gravity (CG), yaw rate `r`, pose, wheel
//! angle and the two lagged pedal positions. Forces per axle (Rajamani,
//! *Vehicle Dynamics and Control*, 2nd ed., 2012, §2.3; the CommonRoad
//! "ST" single-track model, Althoff et al., *CommonRoad: Vehicle Models*,
//! 2020):
//!
//! * Longitudinal: front-wheel drive (the Lincoln MKZ is FWD) with the drive
//!   force `throttle * min(F_max, P / v)`; the brake force is split between
//!   the axles in proportion to their static loads, and each axle's
//!   longitudinal force is capped at `mu_x * F_z` (ideal ABS / traction
//!   control: no wheel lock or wheelspin state). Rolling resistance and drag
//!   act on the body.
//! * Lateral: the **Fiala** brush-model tyre curve per axle,
//!   `F = C t (1 - x + x^2/3)` with `t = tan(alpha)` and
//!   `x = C |t| / (3 F_max)`, flat at `F_max` beyond `x = 1` (Pacejka,
//!   *Tire and Vehicle Dynamics*, 3rd ed., §3.2; used for limit handling by
//!   Hindiyeh & Gerdes, 2014). Chosen over a linear-saturated curve because
//!   force and slope are continuous (no kink at the limit that a policy could
//!   exploit or that rings in the integrator), and over the Magic Formula
//!   because it needs only the cornering stiffness and the friction limit,
//!   both of which can be cited for this car; its slope `C (1 - x)^2` is
//!   closed-form, which the implicit integrator below needs.
//! * Friction ellipse: the lateral limit of each axle is
//!   `F_max = mu * F_z * sqrt(1 - (F_x / (mu_x F_z))^2)` with `mu_x =
//!   longitudinal_mu_ratio * mu`, so driving or braking takes grip away
//!   from cornering.
//! * Understeer: the same tyres front and rear (equal cornering stiffness)
//!   on a front-heavy car give a positive understeer gradient in the linear
//!   range; at the limit the driven front axle, which also carries the drive
//!   force, saturates first, so the car runs wide rather than spinning.
//!
//! Longitudinal load transfer is **not** modelled: with the brake force split
//! by axle load and friction-capped per axle, the straight-line stop is
//! limited by `mu_x * m * g` whether or not load moves forward, so transfer
//! would not change the 100-0 km/h distance; it would mainly add lift-off
//! and trail-braking oversteer, which the study's urban driving does not
//! need, and an algebraic loop (forces depend on the acceleration).
//!
//! # Low speed
//!
//! The tyre equations divide by the speed and become stiff near standstill,
//! so below `blend_speed_low_mps` the car moves as the kinematic bicycle and
//! above `blend_speed_high_mps` fully dynamically, with the weight
//! `w = clamp((v - v_lo) / (v_hi - v_lo), 0, 1)` in between (the blend of the
//! AMZ Driverless model, Kabzan et al., *AMZ Driverless: The Full Autonomous
//! Racing System*, J. Field Robotics 2020, who blend over 3-5 m/s). Each
//! substep the lateral state is `w * dynamic + (1 - w) * kinematic`, where
//! the kinematic lateral state is the one with no slip at the rear axle
//! (`r = vx tan(delta) / L`, `vy = l_r r`); below the band the state is
//! exactly kinematic, so crossing the band has no jump, and at `w = 0` the
//! pose update reduces to the kinematic model's exact arc.
//!
//! # Integration
//!
//! Each step of `dt_s` is split into `substeps`. Within a substep the wheel
//! angle moves under its rate limit and the pedals through their first-order
//! lags (exact exponential update); the longitudinal speed changes at
//! constant acceleration (ending exactly at rest or at the cap, as in the
//! kinematic model); `(vy, r)` take one linearly implicit (Rosenbrock-Euler)
//! step using the Fiala slopes, which is stable for any substep length even
//! where the tyre dynamics are stiff (low speed, stiff tyres) and damps
//! rather than creates energy; and the rear axle moves along the exact arc
//! of constant body velocity and yaw rate.
//!
//! # The kinematic model
//!
//! `model = "kinematic"` runs the original code path unchanged: the rear
//! axle, which has no lateral velocity in that model, follows an exact
//! circular arc per substep, so its steady-state turning radius is
//! `L / tan(delta)` to rounding error; no friction limit, no pedal lag.
//!
//! The public state reports the body centre because collision and sensors
//! work with the footprint.

use serde::{Deserialize, Serialize};

use crate::geom::{heading_vec, left_normal, wrap_angle, Vec2};
use crate::{Result, SimError};

/// Standard gravity, m/s^2; turns the rolling-resistance coefficient into a force.
pub const GRAVITY_MPS2: f64 = 9.81;

/// Below this speed (m/s) the power limit is evaluated at this speed instead,
/// so that `power / v` stays finite when starting from rest (the traction
/// limit is the binding one there anyway).
pub const POWER_REF_SPEED_MPS: f64 = 1.0;

/// Which equations move the car.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VehicleModel {
    /// Dynamic single-track model with Fiala tyres and a friction ellipse,
    /// blended to kinematic at low speed (the default).
    #[default]
    Dynamic,
    /// The original kinematic bicycle: follows the wheels at any speed.
    Kinematic,
}

/// Vehicle parameters. The defaults ([`VehicleParams::dynamic`]) describe a
/// mid-size front-wheel-drive sedan (about a Lincoln MKZ, CARLA's usual ego
/// vehicle) for the dynamic model; [`VehicleParams::kinematic`] is the
/// original kinematic car, value for value.
///
/// Deserialized (JSON, Python dicts) with unknown fields rejected; a field
/// left out takes the value of the preset of the `model` given (dynamic if
/// none), so `{"model": "kinematic"}` is exactly the original car.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "VehicleParamsSpec")]
pub struct VehicleParams {
    /// Which equations move the car; see the module doc.
    pub model: VehicleModel,
    /// Distance between the front and rear axles, m. Sets the turning radius
    /// `wheelbase / tan(wheel angle)` of the rear axle at low speed. 2.9 m:
    /// Lincoln MKZ 2017 (2.85 m), Tesla Model 3 (2.875 m), rounded up.
    pub wheelbase_m: f64,
    /// Bumper-to-bumper length of the body, m (footprint for collisions).
    pub length_m: f64,
    /// Width of the body, m (footprint for collisions).
    pub width_m: f64,
    /// Distance from the rear bumper to the rear axle, m. The body centre is
    /// `length_m / 2 - rear_overhang_m` ahead of the rear axle. Must be less
    /// than `length_m`.
    pub rear_overhang_m: f64,
    /// Front-wheel angle at `steer = +-1`, rad. Must be below pi/2.
    pub max_steer_rad: f64,
    /// Steering actuator rate limit on the front-wheel angle, rad/s; stops a
    /// policy from flicking the wheels from lock to lock in one step.
    pub steer_rate_rad_s: f64,
    /// Vehicle mass with driver, kg. 1850 kg: Lincoln MKZ 2.0T curb mass
    /// about 1.7 t plus a driver; Tesla Model 3 Long Range 1.85 t.
    pub mass_kg: f64,
    /// Largest drive force at full throttle, N: the torque limit that binds
    /// at low speed. Dynamic preset 7500 N (4.05 m/s^2 on 1850 kg, a
    /// 240-250 hp turbo four in first gear), which with `max_power_w`
    /// gives the class's 0-100 km/h in about 7.5 s (MKZ 2.0T is quoted at
    /// 7-7.5 s). Kinematic preset 5500 N (the original value).
    pub max_drive_force_n: f64,
    /// Largest drive power at full throttle, W: above
    /// `max_power_w / max_drive_force_n` m/s the drive force is
    /// `max_power_w / v`. Dynamic preset 160 kW: the MKZ 2.0T's 183 kW
    /// (245 hp) at the crank less about 12 % driveline loss. Kinematic
    /// preset 110 kW (the original value).
    pub max_power_w: f64,
    /// Deceleration the brakes could give at full brake, m/s^2 (on top of
    /// the resistances). In the dynamic model tyre friction caps it: the
    /// dynamic preset's 11 m/s^2 exceeds `mu_x * g`, so a full stop is
    /// friction-limited (an ABS stop) as in a real car, whose brakes can lock
    /// the wheels. Kinematic preset 8 m/s^2 (the original value).
    pub max_brake_decel_mps2: f64,
    /// Rolling-resistance coefficient c_rr (dimensionless); the resisting
    /// force is `c_rr * mass * g` while moving. Zero is allowed.
    pub rolling_resistance: f64,
    /// Aerodynamic drag area `0.5 * rho * Cd * A`, N/(m/s)^2; the drag force is
    /// `drag_area * v^2`. Zero is allowed.
    pub drag_area: f64,
    /// Hard speed cap, m/s (the study's speed limit for the ego).
    pub max_speed_mps: f64,
    /// Length of one simulator step, s (20 Hz like the study's CARLA setup).
    pub dt_s: f64,
    /// Integration substeps per step (at least 1).
    pub substeps: u32,
    /// Distance from the CG forward to the front axle `l_f`, m; the CG is
    /// `wheelbase_m - cg_to_front_axle_m` ahead of the rear axle. 1.30 m of
    /// 2.9 m puts 55.2 % of the weight on the front axle, the split of the
    /// CommonRoad BMW 320i set (a = 1.156 m, b = 1.423 m; Althoff et al.,
    /// CommonRoad vehicle models, parameters_vehicle2). Must be in
    /// (0, wheelbase_m).
    pub cg_to_front_axle_m: f64,
    /// Yaw moment of inertia about the CG, kg m^2. 3830 kg m^2 =
    /// `0.996 * m * l_f * l_r`: the dynamic index `I_z / (m a b) = 0.996` of
    /// the CommonRoad BMW 320i set (I_z = 1791.6 kg m^2, m = 1093.3 kg), the
    /// value near 1 typical of passenger cars (Milliken & Milliken, *Race
    /// Car Vehicle Dynamics*, 1995, §5.4).
    pub yaw_inertia_kg_m2: f64,
    /// Cornering stiffness of the front axle (both tyres), N/rad. 199 kN/rad:
    /// the CommonRoad BMW 320i tyre's normalised stiffness `K_y / F_z =
    /// 21.92 /rad` (p_ky1) at the mean tyre load `m g / 4`, times two tyres.
    pub front_cornering_stiffness_n_rad: f64,
    /// Cornering stiffness of the rear axle (both tyres), N/rad; the same
    /// tyres as the front, so 199 kN/rad.
    pub rear_cornering_stiffness_n_rad: f64,
    /// Peak lateral tyre-road friction coefficient (dimensionless): the
    /// skid-pad limit is about `mu * g`. 0.95: dry asphalt (0.9-1.0;
    /// the CommonRoad BMW 320i tyre has p_dy1 = 1.049 on a test surface).
    pub mu: f64,
    /// Longitudinal over lateral peak friction, the aspect of the friction
    /// ellipse: the braking/traction limit is `longitudinal_mu_ratio * mu`.
    /// 1.12: the CommonRoad BMW 320i tyre's p_dx1 / p_dy1 = 1.1739 / 1.0489.
    pub longitudinal_mu_ratio: f64,
    /// Time constant of the first-order lag from the throttle command to the
    /// drive force, s (0 = none). Default 0.05 s, one control step: a
    /// drive-by-wire actuator's response. A real engine and driveline are
    /// slower (a few tenths of a second, the ACC design models in Rajamani
    /// 2012, ch. 5), but with 0.2 s / 0.1 s the paper's PPO (independent
    /// Gaussian noise of std 1 on throttle and brake) does not start moving:
    /// the lags average both pedals' noise into a steady net brake, and a
    /// seed-0 grid run finished 1 episode in its first 50k steps, where
    /// 0.05 s (and 0) reach 10/10 Stage-0 goals by 30k (README, Vehicle).
    /// Set it higher for a slower car.
    pub drive_lag_s: f64,
    /// Time constant of the first-order lag from the brake command to the
    /// brake force, s (0 = none). Default 0.05 s, see `drive_lag_s`; hydraulic
    /// brakes identified on a production car have about 0.1 s (Ploeg et al.,
    /// *Design and experimental evaluation of cooperative adaptive cruise
    /// control*, ITSC 2011).
    pub brake_lag_s: f64,
    /// Below this longitudinal speed the dynamic model is purely kinematic,
    /// m/s. 3 m/s (AMZ Driverless blend, Kabzan et al. 2020). Must be >= 0.
    pub blend_speed_low_mps: f64,
    /// Above this longitudinal speed the dynamic model is purely dynamic,
    /// m/s. 5 m/s (AMZ Driverless). Must exceed `blend_speed_low_mps`.
    pub blend_speed_high_mps: f64,
}

impl Default for VehicleParams {
    /// The dynamic sedan, [`VehicleParams::dynamic`].
    fn default() -> Self {
        VehicleParams::dynamic()
    }
}

impl VehicleParams {
    /// The dynamic mid-size sedan (the default); every value is cited on its
    /// field.
    pub fn dynamic() -> Self {
        VehicleParams {
            model: VehicleModel::Dynamic,
            max_drive_force_n: 7500.0,
            max_power_w: 160_000.0,
            max_brake_decel_mps2: 11.0,
            ..VehicleParams::kinematic_values()
        }
    }

    /// The original kinematic car, value for value: `{"model":
    /// "kinematic"}` reproduces the results of the simulator before the
    /// dynamic model bit for bit. The dynamic-only fields carry the dynamic
    /// preset's values (unused by this model).
    pub fn kinematic() -> Self {
        VehicleParams::kinematic_values()
    }

    fn kinematic_values() -> Self {
        VehicleParams {
            model: VehicleModel::Kinematic,
            wheelbase_m: 2.9,
            length_m: 4.8,
            width_m: 2.1,
            rear_overhang_m: 0.95,
            // 37 degrees.
            max_steer_rad: 0.6458,
            steer_rate_rad_s: 2.5,
            mass_kg: 1850.0,
            max_drive_force_n: 5500.0,
            max_power_w: 110_000.0,
            max_brake_decel_mps2: 8.0,
            rolling_resistance: 0.012,
            drag_area: 0.45,
            max_speed_mps: 30.0,
            dt_s: 0.05,
            substeps: 4,
            cg_to_front_axle_m: 1.30,
            yaw_inertia_kg_m2: 3830.0,
            front_cornering_stiffness_n_rad: 199_000.0,
            rear_cornering_stiffness_n_rad: 199_000.0,
            mu: 0.95,
            longitudinal_mu_ratio: 1.12,
            drive_lag_s: 0.05,
            brake_lag_s: 0.05,
            blend_speed_low_mps: 3.0,
            blend_speed_high_mps: 5.0,
        }
    }

    /// The preset of `model`.
    pub fn preset(model: VehicleModel) -> Self {
        match model {
            VehicleModel::Dynamic => VehicleParams::dynamic(),
            VehicleModel::Kinematic => VehicleParams::kinematic(),
        }
    }

    /// Checks every field: finite and positive (`rolling_resistance`,
    /// `drag_area`, the two lags and `blend_speed_low_mps` may be zero,
    /// `substeps >= 1`), the rear overhang shorter than the body, the
    /// steering lock below 90 degrees, the CG between the axles and the
    /// blend band non-empty. Every field is checked whichever the model. The
    /// error names the first offending field and its value.
    pub fn validate(&self) -> Result<()> {
        let positive: [(&str, f64); 19] = [
            ("wheelbase_m", self.wheelbase_m),
            ("length_m", self.length_m),
            ("width_m", self.width_m),
            ("rear_overhang_m", self.rear_overhang_m),
            ("max_steer_rad", self.max_steer_rad),
            ("steer_rate_rad_s", self.steer_rate_rad_s),
            ("mass_kg", self.mass_kg),
            ("max_drive_force_n", self.max_drive_force_n),
            ("max_power_w", self.max_power_w),
            ("max_brake_decel_mps2", self.max_brake_decel_mps2),
            ("max_speed_mps", self.max_speed_mps),
            ("dt_s", self.dt_s),
            ("cg_to_front_axle_m", self.cg_to_front_axle_m),
            ("yaw_inertia_kg_m2", self.yaw_inertia_kg_m2),
            ("front_cornering_stiffness_n_rad", self.front_cornering_stiffness_n_rad),
            ("rear_cornering_stiffness_n_rad", self.rear_cornering_stiffness_n_rad),
            ("mu", self.mu),
            ("longitudinal_mu_ratio", self.longitudinal_mu_ratio),
            ("blend_speed_high_mps", self.blend_speed_high_mps),
        ];
        for (field, value) in positive {
            if !value.is_finite() || value <= 0.0 {
                return Err(SimError::config(field, value, "must be finite and > 0"));
            }
        }
        for (field, value) in [
            ("rolling_resistance", self.rolling_resistance),
            ("drag_area", self.drag_area),
            ("drive_lag_s", self.drive_lag_s),
            ("brake_lag_s", self.brake_lag_s),
            ("blend_speed_low_mps", self.blend_speed_low_mps),
        ] {
            if !value.is_finite() || value < 0.0 {
                return Err(SimError::config(field, value, "must be finite and >= 0"));
            }
        }
        if self.substeps == 0 {
            return Err(SimError::config("substeps", self.substeps, "must be >= 1"));
        }
        if self.rear_overhang_m >= self.length_m {
            return Err(SimError::config(
                "rear_overhang_m",
                self.rear_overhang_m,
                format!("must be less than length_m = {}", self.length_m),
            ));
        }
        // tan() of the wheel angle sets the curvature; at 90 degrees it is infinite.
        if self.max_steer_rad >= std::f64::consts::FRAC_PI_2 {
            return Err(SimError::config("max_steer_rad", self.max_steer_rad, "must be below pi/2"));
        }
        if self.cg_to_front_axle_m >= self.wheelbase_m {
            return Err(SimError::config(
                "cg_to_front_axle_m",
                self.cg_to_front_axle_m,
                format!("must be less than wheelbase_m = {} (the CG lies between the axles)", self.wheelbase_m),
            ));
        }
        if self.blend_speed_high_mps <= self.blend_speed_low_mps {
            return Err(SimError::config(
                "blend_speed_high_mps",
                self.blend_speed_high_mps,
                format!("must exceed blend_speed_low_mps = {}", self.blend_speed_low_mps),
            ));
        }
        Ok(())
    }

    /// Distance from the rear axle forward to the body centre, m (negative
    /// if the rear overhang exceeds half the length).
    #[inline]
    pub fn rear_axle_to_center_m(&self) -> f64 {
        0.5 * self.length_m - self.rear_overhang_m
    }

    /// Distance from the rear axle forward to the CG `l_r`, m.
    #[inline]
    pub fn rear_axle_to_cg_m(&self) -> f64 {
        self.wheelbase_m - self.cg_to_front_axle_m
    }
}

/// Declares the deserialization form of [`VehicleParams`]: every field
/// optional, unknown fields rejected, and the missing ones filled from the
/// preset of the `model` given.
macro_rules! vehicle_params_spec {
    ($($field:ident: $ty:ty),* $(,)?) => {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct VehicleParamsSpec {
            model: Option<VehicleModel>,
            $(#[serde(default)] $field: Option<$ty>,)*
        }

        impl From<VehicleParamsSpec> for VehicleParams {
            fn from(s: VehicleParamsSpec) -> Self {
                let model = s.model.unwrap_or_default();
                let base = VehicleParams::preset(model);
                VehicleParams { model, $($field: s.$field.unwrap_or(base.$field),)* }
            }
        }
    };
}

vehicle_params_spec! {
    wheelbase_m: f64,
    length_m: f64,
    width_m: f64,
    rear_overhang_m: f64,
    max_steer_rad: f64,
    steer_rate_rad_s: f64,
    mass_kg: f64,
    max_drive_force_n: f64,
    max_power_w: f64,
    max_brake_decel_mps2: f64,
    rolling_resistance: f64,
    drag_area: f64,
    max_speed_mps: f64,
    dt_s: f64,
    substeps: u32,
    cg_to_front_axle_m: f64,
    yaw_inertia_kg_m2: f64,
    front_cornering_stiffness_n_rad: f64,
    rear_cornering_stiffness_n_rad: f64,
    mu: f64,
    longitudinal_mu_ratio: f64,
    drive_lag_s: f64,
    brake_lag_s: f64,
    blend_speed_low_mps: f64,
    blend_speed_high_mps: f64,
}

/// One control command, CARLA's `VehicleControl` without gears.
///
/// `steer` in [-1, 1] (positive turns left, i.e. counter-clockwise), `throttle`
/// and `brake` in [0, 1]. Out-of-range values are clamped, as CARLA does;
/// NaN or infinite values are rejected.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Action {
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
}

impl Action {
    /// Clamps each field to its range. A NaN or infinite field is an
    /// [`SimError::Input`] naming the field and value: clamping cannot give
    /// such a value a meaning, and passing it on would poison the state.
    pub fn clamped(self) -> Result<Action> {
        for (field, value) in [("steer", self.steer), ("throttle", self.throttle), ("brake", self.brake)] {
            if !value.is_finite() {
                return Err(SimError::input(format!("action.{field} = {value} is not finite")));
            }
        }
        Ok(Action {
            steer: self.steer.clamp(-1.0, 1.0),
            throttle: self.throttle.clamp(0.0, 1.0),
            brake: self.brake.clamp(0.0, 1.0),
        })
    }
}

/// State of the vehicle after the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Body centre (centre of the footprint rectangle), m.
    pub position: Vec2,
    /// Heading, rad, CCW from +x, wrapped to (-pi, pi].
    pub yaw_rad: f64,
    /// Longitudinal (forward) speed along the heading, m/s, in
    /// [0, max_speed_mps] (no reverse gear). In a rigid body every point on
    /// the centreline has this forward speed; the body centre's speed over
    /// ground is `hypot(speed_mps, lateral_speed_mps)`.
    pub speed_mps: f64,
    /// Lateral velocity of the body centre in the body frame at the end of
    /// the step, m/s, positive to the left. The kinematic model's rear axle
    /// has none, so there this is the lever `(centre - rear axle) * yaw rate`.
    pub lateral_speed_mps: f64,
    /// Actual front-wheel angle after the rate limit, rad (positive left).
    pub steer_rad: f64,
    /// Mean longitudinal acceleration over the last step, m/s^2
    /// (speed change / dt, so it reads 0 while held at rest).
    pub accel_mps2: f64,
    /// Mean lateral acceleration of the body centre over the last step,
    /// m/s^2, positive to the left: lateral-velocity change / dt plus
    /// mean forward speed times mean yaw rate (`v^2 / R` in a steady turn).
    pub lateral_accel_mps2: f64,
    /// Mean yaw rate over the last step, rad/s.
    pub yaw_rate_rad_s: f64,
    /// The last action after clamping.
    pub applied: Action,
}

impl VehicleState {
    fn at_rest(position: Vec2, yaw_rad: f64, speed_mps: f64) -> VehicleState {
        VehicleState {
            position,
            yaw_rad,
            speed_mps,
            lateral_speed_mps: 0.0,
            steer_rad: 0.0,
            accel_mps2: 0.0,
            lateral_accel_mps2: 0.0,
            yaw_rate_rad_s: 0.0,
            applied: Action::default(),
        }
    }
}

/// Oriented rectangle, used for collision with the static scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Centre of the rectangle, m.
    pub center: Vec2,
    /// Half the extent along the heading, m.
    pub half_length_m: f64,
    /// Half the extent across the heading, m.
    pub half_width_m: f64,
    /// Heading of the long axis, rad, CCW from +x.
    pub yaw_rad: f64,
}

impl Footprint {
    /// The corners counter-clockwise starting at the front right:
    /// `[front_right, front_left, rear_left, rear_right]`.
    pub fn corners(&self) -> [Vec2; 4] {
        let f = heading_vec(self.yaw_rad) * self.half_length_m;
        let l = left_normal(&heading_vec(self.yaw_rad)) * self.half_width_m;
        let c = self.center;
        [c + f - l, c + f + l, c - f + l, c - f - l]
    }
}

/// The dynamic model's state beyond [`VehicleState`]: what the next step
/// integrates from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct DynamicState {
    /// Lateral velocity of the CG, body frame, m/s (positive left).
    vy_cg_mps: f64,
    /// Instantaneous yaw rate, rad/s.
    yaw_rate_rad_s: f64,
    /// Throttle after its lag, [0, 1].
    drive: f64,
    /// Brake after its lag, [0, 1].
    brake: f64,
}

/// Per-substep constants of the dynamic model, computed once from the
/// parameters so the step does no `exp` or division it need not.
#[derive(Debug, Clone, Copy)]
struct DynamicConsts {
    h: f64,
    l_f: f64,
    l_r: f64,
    inv_mass: f64,
    inv_inertia: f64,
    /// Static axle loads times the longitudinal friction: per-axle caps on
    /// the longitudinal force, N.
    fx_max_front: f64,
    fx_max_rear: f64,
    /// Lateral over longitudinal friction, `1 / longitudinal_mu_ratio`.
    lat_over_long: f64,
    /// Brake-force shares of the axles (static load split).
    brake_front: f64,
    brake_rear: f64,
    /// Pedal update factors `1 - exp(-h / tau)`.
    drive_alpha: f64,
    brake_alpha: f64,
    blend_lo: f64,
    inv_blend_width: f64,
}

impl DynamicConsts {
    fn new(p: &VehicleParams) -> DynamicConsts {
        let h = p.dt_s / p.substeps as f64;
        let l_f = p.cg_to_front_axle_m;
        let l_r = p.rear_axle_to_cg_m();
        let weight = p.mass_kg * GRAVITY_MPS2;
        let mu_x = p.mu * p.longitudinal_mu_ratio;
        let alpha = |tau: f64| if tau > 0.0 { 1.0 - (-h / tau).exp() } else { 1.0 };
        DynamicConsts {
            h,
            l_f,
            l_r,
            inv_mass: 1.0 / p.mass_kg,
            inv_inertia: 1.0 / p.yaw_inertia_kg_m2,
            fx_max_front: mu_x * weight * l_r / p.wheelbase_m,
            fx_max_rear: mu_x * weight * l_f / p.wheelbase_m,
            lat_over_long: 1.0 / p.longitudinal_mu_ratio,
            brake_front: l_r / p.wheelbase_m,
            brake_rear: l_f / p.wheelbase_m,
            drive_alpha: alpha(p.drive_lag_s),
            brake_alpha: alpha(p.brake_lag_s),
            blend_lo: p.blend_speed_low_mps,
            inv_blend_width: 1.0 / (p.blend_speed_high_mps - p.blend_speed_low_mps),
        }
    }
}

/// The ego vehicle: parameters (fixed at construction) and state.
#[derive(Debug, Clone)]
pub struct Vehicle {
    params: VehicleParams,
    state: VehicleState,
    dynamic: DynamicState,
    consts: DynamicConsts,
}

/// `sin(x) / x`, accurate near 0, where the direct quotient loses digits.
#[inline]
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        // The next term, x^4/120, is below 1e-18 here.
        1.0 - x * x / 6.0
    } else {
        x.sin() / x
    }
}

/// Speed after a substep of length `h` at constant acceleration `acc` from
/// `v`, and the distance covered: ending early at rest or continuing at the
/// cap, which keeps stopping distances exact.
#[inline]
fn advance_speed(v: f64, acc: f64, h: f64, max_speed: f64) -> (f64, f64) {
    let v_free = v + acc * h;
    if v_free < 0.0 {
        // v >= 0 and v_free < 0 imply acc < 0.
        (0.0, v * v / (-2.0 * acc))
    } else if v_free > max_speed {
        // v <= max_speed and v_free > max_speed imply acc > 0.
        let t_cap = (max_speed - v) / acc;
        (max_speed, 0.5 * (v + max_speed) * t_cap + max_speed * (h - t_cap))
    } else {
        (v_free, 0.5 * (v + v_free) * h)
    }
}

/// Fiala tyre: the lateral force magnitude (sign of `tan_alpha`) for the
/// tangent of the slip angle, cornering stiffness `c` and limit `f_max`, and
/// its slope d|F|/d(tan_alpha) >= 0.
#[inline]
fn fiala(tan_alpha: f64, c: f64, f_max: f64) -> (f64, f64) {
    if f_max <= 0.0 {
        return (0.0, 0.0);
    }
    let x = c * tan_alpha.abs() / (3.0 * f_max);
    if x >= 1.0 {
        (f_max.copysign(tan_alpha), 0.0)
    } else {
        let one_minus = 1.0 - x;
        (c * tan_alpha * (one_minus + x * x / 3.0), c * one_minus * one_minus)
    }
}

impl Vehicle {
    /// A vehicle at rest at the origin heading east; fails if `params` do not
    /// validate.
    pub fn new(params: VehicleParams) -> Result<Vehicle> {
        params.validate()?;
        Ok(Vehicle {
            params,
            state: VehicleState::at_rest(Vec2::zeros(), 0.0, 0.0),
            dynamic: DynamicState::default(),
            consts: DynamicConsts::new(&params),
        })
    }

    /// Places the body centre at `position` with heading `yaw_rad` (wrapped
    /// to (-pi, pi]) and forward speed `speed_mps`; wheels straight, no
    /// slip (no lateral velocity or yaw rate), pedals released, no last
    /// action.
    ///
    /// Fails, leaving the state unchanged, if any input is not finite or the
    /// speed is outside [0, max_speed_mps]: a corrupt pose would otherwise
    /// surface only much later as NaN observations.
    pub fn reset(&mut self, position: Vec2, yaw_rad: f64, speed_mps: f64) -> Result<()> {
        for (field, value) in [("position.x", position.x), ("position.y", position.y), ("yaw_rad", yaw_rad)] {
            if !value.is_finite() {
                return Err(SimError::input(format!("reset: {field} = {value} is not finite")));
            }
        }
        if !(0.0..=self.params.max_speed_mps).contains(&speed_mps) {
            return Err(SimError::input(format!(
                "reset: speed_mps = {speed_mps} is outside [0, {}]",
                self.params.max_speed_mps
            )));
        }
        self.state = VehicleState::at_rest(position, wrap_angle(yaw_rad), speed_mps);
        self.dynamic = DynamicState::default();
        Ok(())
    }

    /// Validates and clamps `action`, then advances the state by `dt_s`.
    /// On error the state is unchanged.
    pub fn step(&mut self, action: Action) -> Result<()> {
        let a = action.clamped()?;
        match self.params.model {
            VehicleModel::Kinematic => self.step_kinematic(a),
            VehicleModel::Dynamic => self.step_dynamic(a),
        }
        Ok(())
    }

    /// The original kinematic bicycle; unchanged apart from the two lateral
    /// readings computed after the loop.
    fn step_kinematic(&mut self, a: Action) {
        let p = &self.params;
        let s = &mut self.state;

        let n = p.substeps;
        let h = p.dt_s / n as f64;
        let steer_target = a.steer as f64 * p.max_steer_rad;
        let max_dsteer = p.steer_rate_rad_s * h;
        let inv_mass = 1.0 / p.mass_kg;
        let rolling_n = p.rolling_resistance * p.mass_kg * GRAVITY_MPS2;
        let throttle = a.throttle as f64;
        let brake_decel = a.brake as f64 * p.max_brake_decel_mps2;
        let inv_wheelbase = 1.0 / p.wheelbase_m;
        let to_center = p.rear_axle_to_center_m();

        let yaw0 = s.yaw_rad;
        let v0 = s.speed_mps;
        let lat0 = s.lateral_speed_mps;
        let mut yaw = yaw0;
        let mut v = v0;
        let mut delta = s.steer_rad;
        // Displacement of the rear axle over the whole step; the body centre
        // is moved by it plus the rotation of the axle-to-centre lever, so a
        // step that does not move leaves the position bit-for-bit unchanged.
        let mut d_rear = Vec2::zeros();

        for _ in 0..n {
            let delta_prev = delta;
            delta += (steer_target - delta).clamp(-max_dsteer, max_dsteer);

            // Resistances are applied unconditionally; at rest a net
            // negative acceleration is cancelled by the clamp at 0 below, which
            // is exactly static friction: no creep from rest without enough
            // throttle, and no negative speed from braking.
            let drive = throttle * p.max_drive_force_n.min(p.max_power_w / v.max(POWER_REF_SPEED_MPS));
            let acc = (drive - rolling_n - p.drag_area * v * v) * inv_mass - brake_decel;
            let (v_next, ds) = advance_speed(v, acc, h, p.max_speed_mps);
            v = v_next;

            // Exact arc: the chord of an arc of length ds turning by dyaw has
            // length ds * sinc(dyaw / 2) and points along the mean heading.
            // The wheel angle is taken at mid-substep since it ramps linearly.
            let curvature = (0.5 * (delta_prev + delta)).tan() * inv_wheelbase;
            let dyaw = curvature * ds;
            d_rear += heading_vec(yaw + 0.5 * dyaw) * (ds * sinc(0.5 * dyaw));
            yaw += dyaw;
        }

        s.position += d_rear + (heading_vec(yaw) - heading_vec(yaw0)) * to_center;
        s.yaw_rad = wrap_angle(yaw);
        s.speed_mps = v;
        s.steer_rad = delta;
        s.accel_mps2 = (v - v0) / p.dt_s;
        s.yaw_rate_rad_s = (yaw - yaw0) / p.dt_s;
        s.applied = a;
        // The rear axle does not slip: the centre's lateral velocity is the
        // lever times the yaw rate v tan(delta) / L.
        s.lateral_speed_mps = to_center * v * delta.tan() * inv_wheelbase;
        s.lateral_accel_mps2 = (s.lateral_speed_mps - lat0) / p.dt_s + 0.5 * (v0 + v) * s.yaw_rate_rad_s;
    }

    /// The dynamic single-track model blended to kinematic at low speed;
    /// see the module doc.
    fn step_dynamic(&mut self, a: Action) {
        let p = &self.params;
        let k = &self.consts;
        let s = &mut self.state;
        let d = &mut self.dynamic;

        let h = k.h;
        let steer_target = a.steer as f64 * p.max_steer_rad;
        let max_dsteer = p.steer_rate_rad_s * h;
        let rolling_n = p.rolling_resistance * p.mass_kg * GRAVITY_MPS2;
        let throttle = a.throttle as f64;
        let brake_cmd = a.brake as f64;
        let inv_wheelbase = 1.0 / p.wheelbase_m;
        let to_center = p.rear_axle_to_center_m();
        let (l_f, l_r) = (k.l_f, k.l_r);
        let (c_f, c_r) = (p.front_cornering_stiffness_n_rad, p.rear_cornering_stiffness_n_rad);
        let centre_lever = to_center - l_r;

        let yaw0 = s.yaw_rad;
        let v0 = s.speed_mps;
        let lat0 = s.lateral_speed_mps;
        let mut yaw = yaw0;
        let mut v = v0;
        let mut vy = d.vy_cg_mps;
        let mut r = d.yaw_rate_rad_s;
        let mut delta = s.steer_rad;
        let mut d_rear = Vec2::zeros();
        let mut w = 0.0;

        for _ in 0..p.substeps {
            let delta_prev = delta;
            delta += (steer_target - delta).clamp(-max_dsteer, max_dsteer);
            d.drive += (throttle - d.drive) * k.drive_alpha;
            d.brake += (brake_cmd - d.brake) * k.brake_alpha;
            let tan_d = (0.5 * (delta_prev + delta)).tan();
            let curvature = tan_d * inv_wheelbase;

            // Longitudinal tyre forces: drive on the front axle, brakes split
            // by static load, each capped by the axle's friction.
            let drive_n = d.drive * p.max_drive_force_n.min(p.max_power_w / v.max(POWER_REF_SPEED_MPS));
            let brake_n = d.brake * p.max_brake_decel_mps2 * p.mass_kg;
            let fx_f = (drive_n - brake_n * k.brake_front).clamp(-k.fx_max_front, k.fx_max_front);
            let fx_r = (-brake_n * k.brake_rear).max(-k.fx_max_rear);
            // As in the kinematic model the resistances apply unconditionally
            // and the clamp at rest is static friction.
            let resist_n = rolling_n + p.drag_area * v * v;
            let acc_kin = (fx_f + fx_r - resist_n) * k.inv_mass;

            w = ((v - k.blend_lo) * k.inv_blend_width).clamp(0.0, 1.0);
            let (acc, vy_dyn, r_dyn) = if w > 0.0 {
                // Slip angles from the velocities of the axles (tangent,
                // exact for the front wheel's own frame); v > v_lo >= 0 here.
                let vy_f = vy + l_f * r;
                let vy_r = vy - l_r * r;
                let tan_af = (vy_f - v * tan_d) / (v + vy_f * tan_d);
                let tan_ar = vy_r / v;
                // Friction ellipse: what longitudinal force leaves for lateral.
                let ell = |fx: f64, fx_max: f64| {
                    let u = fx / fx_max;
                    k.lat_over_long * fx_max * (1.0 - u * u).max(0.0).sqrt()
                };
                let (ff, kf) = fiala(tan_af, c_f, ell(fx_f, k.fx_max_front));
                let (fr, kr) = fiala(tan_ar, c_r, ell(fx_r, k.fx_max_rear));
                let (fy_f, fy_r) = (-ff, -fr);
                let cos_d = 1.0 / (1.0 + tan_d * tan_d).sqrt();
                let sin_d = tan_d * cos_d;
                let front_lat = fx_f * sin_d + fy_f * cos_d;
                // Body-frame accelerations from the forces; the transport
                // terms (vy r, -vx r) are the rotation of the velocity with
                // the body, applied exactly below.
                let acc_dyn = (fx_f * cos_d - fy_f * sin_d + fx_r - resist_n) * k.inv_mass;
                let f_vy = (front_lat + fy_r) * k.inv_mass;
                let f_r = (l_f * front_lat - l_r * fy_r) * k.inv_inertia;
                // Linearly implicit Euler: (I - h J) dx = h f with the
                // Jacobian of the tyre forces through the slip angles.
                let (kfc, inv_v) = (kf * cos_d, 1.0 / v);
                let j11 = -(kfc + kr) * inv_v * k.inv_mass;
                let j12 = (-kfc * l_f + kr * l_r) * inv_v * k.inv_mass;
                let j21 = (-kfc * l_f + kr * l_r) * inv_v * k.inv_inertia;
                let j22 = -(kfc * l_f * l_f + kr * l_r * l_r) * inv_v * k.inv_inertia;
                let (a11, a12, a21, a22) = (1.0 - h * j11, -h * j12, -h * j21, 1.0 - h * j22);
                let inv_det = 1.0 / (a11 * a22 - a12 * a21);
                let (b1, b2) = (h * f_vy, h * f_r);
                let dvy = (a22 * b1 - a12 * b2) * inv_det;
                let dr = (a11 * b2 - a21 * b1) * inv_det;
                (w * acc_dyn + (1.0 - w) * acc_kin, vy + dvy, r + dr)
            } else {
                (acc_kin, 0.0, 0.0)
            };
            let (v_free, ds) = advance_speed(v, acc, h, p.max_speed_mps);
            // Rotate (vx, vy) by -r h (Cayley form: exactly norm-preserving,
            // no trig), so turning trades forward for lateral speed without
            // creating any; only the dynamic share rotates.
            let (v_next, vy_dyn) = if w > 0.0 {
                let t = -0.25 * (r + r_dyn) * h;
                let inv = 1.0 / (1.0 + t * t);
                let (c, sn) = ((1.0 - t * t) * inv, 2.0 * t * inv);
                let vx_rot = (c * v_free - sn * vy_dyn).clamp(0.0, p.max_speed_mps);
                (v_free + w * (vx_rot - v_free), sn * v_free + c * vy_dyn)
            } else {
                (v_free, vy_dyn)
            };

            // Blend the lateral state with the kinematic (no rear slip) one.
            let r_kin = v_next * curvature;
            let vy_new = w * vy_dyn + (1.0 - w) * (l_r * r_kin);
            let r_new = w * r_dyn + (1.0 - w) * r_kin;

            // Pose: exact arc of constant body velocity and yaw rate. At
            // w = 0 this is the kinematic model's update: dyaw = curvature *
            // ds and no lateral motion of the rear axle.
            let dyaw = w * 0.5 * (r + r_new) * h + (1.0 - w) * (curvature * ds);
            let lat_rear = w * 0.5 * ((vy - l_r * r) + (vy_new - l_r * r_new)) * h;
            let chord = sinc(0.5 * dyaw);
            let dir = heading_vec(yaw + 0.5 * dyaw);
            d_rear += dir * (ds * chord) + left_normal(&dir) * (lat_rear * chord);
            yaw += dyaw;
            v = v_next;
            vy = vy_new;
            r = r_new;
        }

        if w == 0.0 {
            // Kinematic regime: the no-slip state at the final wheel angle
            // (the substeps used the mid-substep angle), as the kinematic
            // model reports it.
            r = v * delta.tan() * inv_wheelbase;
            vy = l_r * r;
        }
        d.vy_cg_mps = vy;
        d.yaw_rate_rad_s = r;
        s.position += d_rear + (heading_vec(yaw) - heading_vec(yaw0)) * to_center;
        s.yaw_rad = wrap_angle(yaw);
        s.speed_mps = v;
        s.steer_rad = delta;
        s.accel_mps2 = (v - v0) / p.dt_s;
        s.yaw_rate_rad_s = (yaw - yaw0) / p.dt_s;
        s.applied = a;
        s.lateral_speed_mps = vy + centre_lever * r;
        s.lateral_accel_mps2 = (s.lateral_speed_mps - lat0) / p.dt_s + 0.5 * (v0 + v) * s.yaw_rate_rad_s;
    }

    pub fn state(&self) -> &VehicleState {
        &self.state
    }

    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// The body rectangle at the current pose.
    pub fn footprint(&self) -> Footprint {
        Footprint {
            center: self.state.position,
            half_length_m: 0.5 * self.params.length_m,
            half_width_m: 0.5 * self.params.width_m,
            yaw_rad: self.state.yaw_rad,
        }
    }

    /// The rear-axle midpoint, m: at low speed the point whose path has
    /// curvature `tan(steer) / wheelbase`.
    pub fn rear_axle(&self) -> Vec2 {
        self.state.position - heading_vec(self.state.yaw_rad) * self.params.rear_axle_to_center_m()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The original kinematic car: the tests that hand-compute kinematic
    /// motion document it.
    fn sedan() -> Vehicle {
        Vehicle::new(VehicleParams::kinematic()).unwrap()
    }

    /// The default dynamic car.
    fn dynamic_sedan() -> Vehicle {
        Vehicle::new(VehicleParams::dynamic()).unwrap()
    }

    /// Both models, for the tests that hold for either.
    fn both() -> [Vehicle; 2] {
        [sedan(), dynamic_sedan()]
    }

    fn act(steer: f32, throttle: f32, brake: f32) -> Action {
        Action { steer, throttle, brake }
    }

    #[test]
    fn defaults_validate_and_are_the_documented_sedan() {
        let p = VehicleParams::kinematic();
        p.validate().unwrap();
        assert_eq!(p.model, VehicleModel::Kinematic);
        // The hand-computed expectations below rely on these values.
        assert_eq!(
            (p.mass_kg, p.max_drive_force_n, p.rolling_resistance, p.drag_area, p.max_brake_decel_mps2),
            (1850.0, 5500.0, 0.012, 0.45, 8.0)
        );
        assert_eq!((p.dt_s, p.substeps, p.wheelbase_m), (0.05, 4, 2.9));
        // The dynamic sedan is the default and differs only in the model
        // and the drive and brake capability.
        let d = VehicleParams::default();
        d.validate().unwrap();
        assert_eq!(d, VehicleParams::dynamic());
        assert_eq!(d.model, VehicleModel::Dynamic);
        assert_eq!((d.max_drive_force_n, d.max_power_w, d.max_brake_decel_mps2), (7500.0, 160_000.0, 11.0));
        let same = VehicleParams {
            model: p.model,
            max_drive_force_n: p.max_drive_force_n,
            max_power_w: p.max_power_w,
            max_brake_decel_mps2: p.max_brake_decel_mps2,
            ..d
        };
        assert_eq!(same, p);
    }

    #[test]
    fn full_throttle_from_rest_matches_traction_limited_closed_form() {
        let mut v = sedan();
        for _ in 0..10 {
            v.step(act(0.0, 1.0, 0.0)).unwrap();
        }
        // Below 20 m/s the force is traction-limited: 5500 N.
        // c_rr m g = 0.012 * 1850 * 9.81 = 217.782 N
        // a0 = (5500 - 217.782) / 1850 = 2.855252973 m/s^2
        // v(0.5) = a0 * 0.5 = 1.427626486 m/s, x(0.5) = a0 * 0.25 / 2 = 0.356906622 m
        let (v_ref, x_ref) = (1.427626486, 0.356906622);
        // Drag k v^2 (k = 0.45/1850) only slows the car. Over 0.5 s it removes
        // at most k a0^2 T^3 / 3 = 8.3e-5 m/s and k a0^2 T^4 / 12 = 1.0e-5 m
        // (the integrator evaluates drag at the substep's start speed, which
        // is lower, so it removes less); 1e-9 covers the rounded constants.
        let s = v.state();
        assert!(s.speed_mps <= v_ref + 1e-9 && s.speed_mps >= v_ref - 8.3e-5 - 1e-9, "{}", s.speed_mps);
        assert!(s.position.x <= x_ref + 1e-9 && s.position.x >= x_ref - 1.04e-5 - 1e-9, "{}", s.position.x);
        assert_eq!(s.position.y, 0.0);
        assert_eq!(s.yaw_rad, 0.0);
        // Last step's mean acceleration: a0 less at most 2 k v^2 ~ 1e-3.
        assert!((s.accel_mps2 - 2.855252973).abs() < 1e-3, "{}", s.accel_mps2);
    }

    #[test]
    fn power_limit_binds_at_speed() {
        let mut v = sedan();
        v.reset(Vec2::zeros(), 0.0, 25.0).unwrap();
        v.step(act(0.0, 1.0, 0.0)).unwrap();
        // At 25 m/s: F = 110000 / 25 = 4400 N < 5500 N;
        // a = (4400 - 217.782 - 0.45 * 625) / 1850 = 2.108631 m/s^2.
        // Over one step the speed rises 0.1 m/s, changing F and drag by
        // < 20 N, i.e. < 0.011 m/s^2.
        let a = v.state().accel_mps2;
        assert!((a - 2.108631).abs() < 0.011, "{a}");
    }

    #[test]
    fn speed_is_capped() {
        let mut v = sedan();
        for _ in 0..2000 {
            v.step(act(0.0, 1.0, 0.0)).unwrap();
            assert!(v.state().speed_mps <= 30.0);
        }
        // At 30 m/s the drive force 3667 N still beats 218 + 405 N of
        // resistance, so the cap is reached and held exactly.
        assert_eq!(v.state().speed_mps, 30.0);
        assert_eq!(v.state().accel_mps2, 0.0);
    }

    fn braking_distance(params: VehicleParams) -> f64 {
        let mut v = Vehicle::new(params).unwrap();
        v.reset(Vec2::new(3.0, -2.0), 0.0, 10.0).unwrap();
        for _ in 0..200 {
            v.step(act(0.0, 0.0, 1.0)).unwrap();
            assert!(v.state().speed_mps >= 0.0);
        }
        assert_eq!(v.state().speed_mps, 0.0);
        v.state().position.x - 3.0
    }

    #[test]
    fn braking_distance_without_drag_is_exact() {
        let p = VehicleParams { drag_area: 0.0, ..VehicleParams::kinematic() };
        // a = 8 + 0.012 * 9.81 = 8.11772 m/s^2, d = 100 / (2 a) = 6.159364945 m.
        // Deceleration is constant and the stop inside a substep is solved
        // exactly, so only rounding remains.
        let d = braking_distance(p);
        assert!((d - 6.159364945).abs() < 1e-8, "{d}");
    }

    #[test]
    fn braking_distance_with_drag_matches_closed_form() {
        // dv/dt = -(a + k v^2) integrates to d = ln(1 + k v0^2 / a) / (2 k),
        // k = 0.45 / 1850: d = 6.150155230 m; drag-free bound 6.159364945 m.
        // The drag is taken at each substep's start speed, an O(h) error on
        // a 9 mm drag effect; 1 mm bounds it.
        let d = braking_distance(VehicleParams::kinematic());
        assert!(d < 6.159364945, "{d}");
        assert!((d - 6.150155230).abs() < 1e-3, "{d}");
    }

    #[test]
    fn steady_state_turning_radius_of_rear_axle() {
        let p = VehicleParams::kinematic();
        for steer in [-1.0_f32, -0.5, 0.1, 0.3, 0.7, 1.0] {
            let mut v = sedan();
            v.reset(Vec2::new(-7.0, 12.0), 0.4, 3.0).unwrap();
            // Let the wheel angle reach its target (at most 0.65 rad at 2.5 rad/s).
            for _ in 0..10 {
                v.step(act(steer, 0.1, 0.0)).unwrap();
            }
            let delta = steer as f64 * p.max_steer_rad;
            assert!((v.state().steer_rad - delta).abs() < 1e-12);
            // Signed radius, positive for a left turn: centre is to the left.
            let r = p.wheelbase_m / delta.tan();
            let centre = v.rear_axle() + left_normal(&heading_vec(v.state().yaw_rad)) * r;
            let mut pts = Vec::new();
            for _ in 0..200 {
                v.step(act(steer, 0.1, 0.0)).unwrap();
                let d = (v.rear_axle() - centre).norm();
                assert!((d - r.abs()).abs() < 1e-9 * r.abs(), "steer {steer}: {d} vs {r}");
                pts.push(v.rear_axle());
            }
            // Independently, the circumradius of three points on the path.
            let (a, b, c) = (pts[0], pts[60], pts[120]);
            let cross = (b - a).perp(&(c - a)).abs();
            let circ = (b - a).norm() * (c - b).norm() * (a - c).norm() / (2.0 * cross);
            assert!((circ - r.abs()).abs() < 1e-7 * r.abs(), "steer {steer}: {circ} vs {r}");
            // Yaw rate is v / R; the speed changes < 1% within the last step.
            let (w, vr) = (v.state().yaw_rate_rad_s, v.state().speed_mps / r);
            assert!((w - vr).abs() < 0.01 * vr.abs(), "steer {steer}: {w} vs {vr}");
        }
    }

    #[test]
    fn no_motion_from_rest_without_throttle() {
        for mut v in both() {
            no_motion_from_rest(&mut v);
        }
    }

    fn no_motion_from_rest(v: &mut Vehicle) {
        let start = Vec2::new(12.5, -3.25);
        v.reset(start, 1.1, 0.0).unwrap();
        for k in 0..100 {
            let steer = if k % 20 < 10 { 1.0 } else { -0.6 };
            let brake = if k % 3 == 0 { 0.5 } else { 0.0 };
            v.step(act(steer, 0.0, brake)).unwrap();
            let s = v.state();
            assert_eq!(s.position, start);
            assert_eq!(s.yaw_rad, 1.1);
            assert_eq!(s.speed_mps, 0.0);
            assert_eq!(s.accel_mps2, 0.0);
            assert_eq!(s.yaw_rate_rad_s, 0.0);
        }
        // Throttle below the rolling resistance does not creep either:
        // 0.02 * 5500 = 110 N and 0.02 * 7500 = 150 N < 217.8 N.
        for _ in 0..40 {
            v.step(act(0.0, 0.02, 0.0)).unwrap();
        }
        assert_eq!(v.state().position, start);
    }

    #[test]
    fn steering_rate_limit() {
        for mut v in both() {
            steering_rate_limit_holds(&mut v);
        }
    }

    fn steering_rate_limit_holds(v: &mut Vehicle) {
        let p = *v.params();
        let max_step = p.steer_rate_rad_s * p.dt_s;
        v.reset(Vec2::zeros(), 0.0, 5.0).unwrap();
        v.step(act(1.0, 0.0, 0.0)).unwrap();
        let d1 = v.state().steer_rad;
        assert!(d1 > 0.0 && d1 <= max_step + 1e-12, "{d1}");
        assert!((d1 - max_step).abs() < 1e-12);
        // Full reversal moves by at most the same amount per step.
        let mut prev = d1;
        for _ in 0..20 {
            v.step(act(-1.0, 0.0, 0.0)).unwrap();
            let d = v.state().steer_rad;
            assert!((d - prev).abs() <= max_step + 1e-12);
            assert!(d >= -p.max_steer_rad - 1e-12);
            prev = d;
        }
        assert!((prev + p.max_steer_rad).abs() < 1e-12);
    }

    #[test]
    fn out_of_range_actions_are_clamped() {
        for model in [VehicleModel::Kinematic, VehicleModel::Dynamic] {
            let mut a = Vehicle::new(VehicleParams::preset(model)).unwrap();
            let mut b = a.clone();
            clamping_matches(&mut a, &mut b);
        }
    }

    fn clamping_matches(a: &mut Vehicle, b: &mut Vehicle) {
        for _ in 0..30 {
            a.step(act(3.0, 2.0, -1.0)).unwrap();
            b.step(act(1.0, 1.0, 0.0)).unwrap();
        }
        assert_eq!(a.state(), b.state());
        assert_eq!(a.state().applied, act(1.0, 1.0, 0.0));
        for _ in 0..30 {
            a.step(act(-7.0, -0.5, 9.0)).unwrap();
            b.step(act(-1.0, 0.0, 1.0)).unwrap();
        }
        assert_eq!(a.state(), b.state());
    }

    #[test]
    fn non_finite_actions_are_rejected_without_side_effects() {
        for mut v in both() {
            non_finite_rejected(&mut v);
        }
    }

    fn non_finite_rejected(v: &mut Vehicle) {
        v.reset(Vec2::new(1.0, 2.0), 0.3, 4.0).unwrap();
        v.step(act(0.2, 0.5, 0.0)).unwrap();
        let before = *v.state();
        let before_dynamic = v.dynamic;
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for field in ["steer", "throttle", "brake"] {
                let mut a = act(0.1, 0.2, 0.3);
                match field {
                    "steer" => a.steer = bad,
                    "throttle" => a.throttle = bad,
                    _ => a.brake = bad,
                }
                let e = v.step(a).unwrap_err();
                match &e {
                    SimError::Input { reason } => {
                        assert!(reason.contains(field) && reason.contains(&bad.to_string()), "{reason}")
                    }
                    other => panic!("wrong variant {other:?}"),
                }
                assert_eq!(v.state(), &before);
                assert_eq!(v.dynamic, before_dynamic);
            }
        }
    }

    #[test]
    fn bad_reset_is_rejected_without_side_effects() {
        let mut v = sedan();
        v.reset(Vec2::new(1.0, 2.0), 0.3, 4.0).unwrap();
        let before = *v.state();
        assert!(v.reset(Vec2::new(f64::NAN, 0.0), 0.0, 0.0).unwrap_err().to_string().contains("position.x"));
        assert!(v.reset(Vec2::zeros(), f64::INFINITY, 0.0).unwrap_err().to_string().contains("yaw_rad"));
        assert!(v.reset(Vec2::zeros(), 0.0, -1.0).unwrap_err().to_string().contains("speed_mps"));
        assert!(v.reset(Vec2::zeros(), 0.0, 31.0).unwrap_err().to_string().contains("speed_mps"));
        assert!(v.reset(Vec2::zeros(), 0.0, f64::NAN).is_err());
        assert_eq!(v.state(), &before);
        v.reset(Vec2::zeros(), 7.0, 0.0).unwrap();
        assert!((v.state().yaw_rad - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
    }

    #[test]
    fn params_validation_names_the_field() {
        type Set = fn(&mut VehicleParams, f64);
        let fields: [(&str, Set); 24] = [
            ("wheelbase_m", |p, x| p.wheelbase_m = x),
            ("length_m", |p, x| p.length_m = x),
            ("width_m", |p, x| p.width_m = x),
            ("rear_overhang_m", |p, x| p.rear_overhang_m = x),
            ("max_steer_rad", |p, x| p.max_steer_rad = x),
            ("steer_rate_rad_s", |p, x| p.steer_rate_rad_s = x),
            ("mass_kg", |p, x| p.mass_kg = x),
            ("max_drive_force_n", |p, x| p.max_drive_force_n = x),
            ("max_power_w", |p, x| p.max_power_w = x),
            ("max_brake_decel_mps2", |p, x| p.max_brake_decel_mps2 = x),
            ("rolling_resistance", |p, x| p.rolling_resistance = x),
            ("drag_area", |p, x| p.drag_area = x),
            ("dt_s", |p, x| p.dt_s = x),
            ("cg_to_front_axle_m", |p, x| p.cg_to_front_axle_m = x),
            ("yaw_inertia_kg_m2", |p, x| p.yaw_inertia_kg_m2 = x),
            ("front_cornering_stiffness_n_rad", |p, x| p.front_cornering_stiffness_n_rad = x),
            ("rear_cornering_stiffness_n_rad", |p, x| p.rear_cornering_stiffness_n_rad = x),
            ("mu", |p, x| p.mu = x),
            ("longitudinal_mu_ratio", |p, x| p.longitudinal_mu_ratio = x),
            ("drive_lag_s", |p, x| p.drive_lag_s = x),
            ("brake_lag_s", |p, x| p.brake_lag_s = x),
            ("blend_speed_low_mps", |p, x| p.blend_speed_low_mps = x),
            ("blend_speed_high_mps", |p, x| p.blend_speed_high_mps = x),
            ("max_speed_mps", |p, x| p.max_speed_mps = x),
        ];
        for (name, set) in fields {
            for bad in [f64::NAN, f64::INFINITY, -1.0] {
                let mut p = VehicleParams::default();
                set(&mut p, bad);
                match p.validate() {
                    Err(SimError::Config { field, value, .. }) => {
                        assert_eq!(field, name);
                        assert_eq!(value, bad.to_string());
                    }
                    other => panic!("{name} = {bad}: {other:?}"),
                }
                assert!(Vehicle::new(p).is_err());
            }
        }
        let mut p = VehicleParams { max_speed_mps: 0.0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("max_speed_mps"));
        p = VehicleParams { substeps: 0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("substeps"));
        p = VehicleParams { rear_overhang_m: 5.0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("rear_overhang_m"));
        p = VehicleParams { max_steer_rad: 1.6, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("max_steer_rad"));
        p = VehicleParams { cg_to_front_axle_m: 2.9, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("cg_to_front_axle_m"));
        p = VehicleParams { blend_speed_low_mps: 5.0, blend_speed_high_mps: 5.0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("blend_speed_high_mps"));
        for zero in [VehicleParams { mu: 0.0, ..Default::default() }, VehicleParams { yaw_inertia_kg_m2: 0.0, ..Default::default() }] {
            assert!(zero.validate().is_err());
        }
        // Zero resistances, no pedal lag and a blend from standstill are a
        // legitimate (idealised) car.
        VehicleParams {
            drag_area: 0.0,
            rolling_resistance: 0.0,
            drive_lag_s: 0.0,
            brake_lag_s: 0.0,
            blend_speed_low_mps: 0.0,
            ..Default::default()
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn params_deserialize_with_defaults_and_reject_unknown_fields() {
        let p: VehicleParams = serde_json::from_str(r#"{"mass_kg": 1500.0, "substeps": 8}"#).unwrap();
        assert_eq!(p, VehicleParams { mass_kg: 1500.0, substeps: 8, ..Default::default() });
        let e = serde_json::from_str::<VehicleParams>(r#"{"mass": 1500.0}"#).unwrap_err().to_string();
        assert!(e.contains("mass"), "{e}");
        // Left-out fields come from the chosen model's preset: the
        // kinematic car is the original one, value for value.
        let k: VehicleParams = serde_json::from_str(r#"{"model": "kinematic"}"#).unwrap();
        assert_eq!(k, VehicleParams::kinematic());
        let k: VehicleParams = serde_json::from_str(r#"{"model": "kinematic", "mu": 0.5}"#).unwrap();
        assert_eq!(k, VehicleParams { mu: 0.5, ..VehicleParams::kinematic() });
        let d: VehicleParams = serde_json::from_str(r#"{"model": "dynamic"}"#).unwrap();
        assert_eq!(d, VehicleParams::dynamic());
        assert!(serde_json::from_str::<VehicleParams>(r#"{"model": "Kinematic"}"#).is_err());
        assert!(serde_json::from_str::<VehicleParams>(r#"{"model": "pacejka"}"#).is_err());
        // Serialized parameters read back identically, for either model.
        for p in [VehicleParams::dynamic(), VehicleParams { mu: 0.3, ..VehicleParams::kinematic() }] {
            let back: VehicleParams = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
            assert_eq!(back, p);
        }
    }

    #[test]
    fn footprint_corners_for_known_pose() {
        let f = Footprint {
            center: Vec2::new(10.0, 5.0),
            half_length_m: 2.4,
            half_width_m: 1.05,
            yaw_rad: std::f64::consts::FRAC_PI_2,
        };
        // Heading north: front is +y, right is +x.
        let want = [
            Vec2::new(11.05, 7.4), // front right
            Vec2::new(8.95, 7.4),  // front left
            Vec2::new(8.95, 2.6),  // rear left
            Vec2::new(11.05, 2.6), // rear right
        ];
        for (c, w) in f.corners().iter().zip(want) {
            assert!((c - w).norm() < 1e-12, "{c:?} vs {w:?}");
        }
    }

    #[test]
    fn footprint_and_rear_axle_follow_the_pose() {
        let mut v = sedan();
        v.reset(Vec2::new(10.0, 5.0), std::f64::consts::FRAC_PI_2, 0.0).unwrap();
        let f = v.footprint();
        assert_eq!(f.center, Vec2::new(10.0, 5.0));
        assert_eq!((f.half_length_m, f.half_width_m), (2.4, 1.05));
        // Centre is 2.4 - 0.95 = 1.45 m ahead of the rear axle.
        assert!((v.rear_axle() - Vec2::new(10.0, 3.55)).norm() < 1e-12);
    }

    /// The kinematic step as it was before the dynamic model, verbatim:
    /// the reference for bit-for-bit reproducibility of `model = "kinematic"`.
    fn original_kinematic_step(p: &VehicleParams, s: &mut VehicleState, a: Action) {
        let n = p.substeps;
        let h = p.dt_s / n as f64;
        let steer_target = a.steer as f64 * p.max_steer_rad;
        let max_dsteer = p.steer_rate_rad_s * h;
        let inv_mass = 1.0 / p.mass_kg;
        let rolling_n = p.rolling_resistance * p.mass_kg * GRAVITY_MPS2;
        let throttle = a.throttle as f64;
        let brake_decel = a.brake as f64 * p.max_brake_decel_mps2;
        let inv_wheelbase = 1.0 / p.wheelbase_m;
        let to_center = p.rear_axle_to_center_m();
        let yaw0 = s.yaw_rad;
        let v0 = s.speed_mps;
        let mut yaw = yaw0;
        let mut v = v0;
        let mut delta = s.steer_rad;
        let mut d_rear = Vec2::zeros();
        for _ in 0..n {
            let delta_prev = delta;
            delta += (steer_target - delta).clamp(-max_dsteer, max_dsteer);
            let drive = throttle * p.max_drive_force_n.min(p.max_power_w / v.max(POWER_REF_SPEED_MPS));
            let acc = (drive - rolling_n - p.drag_area * v * v) * inv_mass - brake_decel;
            let v_free = v + acc * h;
            let (v_next, ds) = if v_free < 0.0 {
                (0.0, v * v / (-2.0 * acc))
            } else if v_free > p.max_speed_mps {
                let t_cap = (p.max_speed_mps - v) / acc;
                (p.max_speed_mps, 0.5 * (v + p.max_speed_mps) * t_cap + p.max_speed_mps * (h - t_cap))
            } else {
                (v_free, 0.5 * (v + v_free) * h)
            };
            v = v_next;
            let curvature = (0.5 * (delta_prev + delta)).tan() * inv_wheelbase;
            let dyaw = curvature * ds;
            d_rear += heading_vec(yaw + 0.5 * dyaw) * (ds * sinc(0.5 * dyaw));
            yaw += dyaw;
        }
        s.position += d_rear + (heading_vec(yaw) - heading_vec(yaw0)) * to_center;
        s.yaw_rad = wrap_angle(yaw);
        s.speed_mps = v;
        s.steer_rad = delta;
        s.accel_mps2 = (v - v0) / p.dt_s;
        s.yaw_rate_rad_s = (yaw - yaw0) / p.dt_s;
        s.applied = a;
    }

    #[test]
    fn kinematic_model_reproduces_the_original_car_bit_for_bit() {
        let p: VehicleParams = serde_json::from_str(r#"{"model": "kinematic"}"#).unwrap();
        let mut v = Vehicle::new(p).unwrap();
        v.reset(Vec2::new(3.5, -7.25), 2.0, 4.0).unwrap();
        let mut reference = *v.state();
        // A deterministic pseudo-random drive: steering sweeps, throttle,
        // brake to standstill, the speed cap.
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f32 / (1u64 << 53) as f32
        };
        for k in 0..3000 {
            let a = match (k / 200) % 4 {
                0 => act(2.0 * rnd() - 1.0, rnd(), 0.0),
                1 => act(2.0 * rnd() - 1.0, 1.0, 0.0),
                2 => act(rnd() - 0.5, 0.0, rnd()),
                _ => act(-1.0, 0.0, 1.0),
            };
            v.step(a).unwrap();
            original_kinematic_step(&p, &mut reference, a.clamped().unwrap());
            let s = v.state();
            assert_eq!(
                (s.position, s.yaw_rad, s.speed_mps, s.steer_rad, s.accel_mps2, s.yaw_rate_rad_s, s.applied),
                (
                    reference.position,
                    reference.yaw_rad,
                    reference.speed_mps,
                    reference.steer_rad,
                    reference.accel_mps2,
                    reference.yaw_rate_rad_s,
                    reference.applied
                ),
                "step {k}"
            );
        }
        assert!(v.state().speed_mps >= 0.0);
    }

    // ---- The dynamic model -------------------------------------------------

    const G: f64 = GRAVITY_MPS2;

    /// Kinetic energy of the dynamic car (translation of the CG and yaw), J.
    fn kinetic_energy_j(v: &Vehicle) -> f64 {
        let p = v.params();
        let (vx, vy, r) = (v.state().speed_mps, v.dynamic.vy_cg_mps, v.dynamic.yaw_rate_rad_s);
        0.5 * p.mass_kg * (vx * vx + vy * vy) + 0.5 * p.yaw_inertia_kg_m2 * r * r
    }

    /// Seconds of full throttle from rest to 100 km/h.
    fn zero_to_hundred_s(params: VehicleParams) -> f64 {
        let mut v = Vehicle::new(params).unwrap();
        let mut t = 0.0;
        while v.state().speed_mps < 100.0 / 3.6 {
            v.step(act(0.0, 1.0, 0.0)).unwrap();
            t += params.dt_s;
            assert!(t < 30.0);
        }
        t
    }

    /// Metres from the full-brake command at 100 km/h to standstill.
    fn hundred_to_zero_m(params: VehicleParams) -> f64 {
        let mut v = Vehicle::new(params).unwrap();
        v.reset(Vec2::zeros(), 0.0, 100.0 / 3.6).unwrap();
        for _ in 0..400 {
            v.step(act(0.0, 0.0, 1.0)).unwrap();
        }
        assert_eq!(v.state().speed_mps, 0.0);
        assert!(v.state().position.y.abs() < 1e-12);
        v.state().position.x
    }

    #[test]
    fn dynamic_sedan_accelerates_and_brakes_like_the_class() {
        let t = zero_to_hundred_s(VehicleParams::dynamic());
        let d = hundred_to_zero_m(VehicleParams::dynamic());
        eprintln!("dynamic sedan: 0-100 km/h {t:.2} s, 100-0 km/h {d:.2} m");
        assert!((6.0..=8.0).contains(&t), "0-100 km/h in {t} s");
        assert!((35.0..=40.0).contains(&d), "100-0 km/h in {d} m");
        // The stop is friction-limited: lighter brakes than mu_x g would only
        // lengthen it, and half the friction roughly doubles it.
        let p = VehicleParams::dynamic();
        let d_low_mu = hundred_to_zero_m(VehicleParams { mu: 0.5 * p.mu, ..p });
        assert!(d_low_mu > 1.8 * d && d_low_mu < 2.1 * d, "{d_low_mu} vs {d}");
    }

    /// Holds `target_mps` with a P throttle at constant `steer` for 20 s;
    /// returns the mean forward speed, lateral acceleration and path radius
    /// of the body centre over the last 2 s.
    fn steady_circle(steer: f32, target_mps: f64) -> (f64, f64, f64) {
        let mut v = dynamic_sedan();
        v.reset(Vec2::zeros(), 0.0, target_mps.min(25.0)).unwrap();
        let (mut n, mut sv, mut sa, mut sr) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..400 {
            let speed = v.state().speed_mps;
            let throttle = (0.3 + 1.0 * (target_mps - speed)).clamp(0.0, 1.0) as f32;
            v.step(act(steer, throttle, 0.0)).unwrap();
            let s = v.state();
            assert!(s.lateral_accel_mps2.abs() <= 1.05 * v.params().mu * G, "{}", s.lateral_accel_mps2);
            if k >= 360 {
                let vc = s.speed_mps.hypot(s.lateral_speed_mps);
                n += 1.0;
                sv += s.speed_mps;
                sa += s.lateral_accel_mps2;
                sr += vc / s.yaw_rate_rad_s;
            }
        }
        (sv / n, sa / n, sr / n)
    }

    #[test]
    fn steady_state_circle_saturates_near_mu_g_then_understeers() {
        let p = VehicleParams::dynamic();
        let steer = 0.1_f32;
        let r_kin = p.wheelbase_m / (steer as f64 * p.max_steer_rad).tan();
        let mut prev_r = 0.0;
        let mut peak_ay: f64 = 0.0;
        let mut last = (0.0, 0.0, 0.0);
        for target in [6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 19.0, 20.0, 21.0, 22.0, 24.0, 26.0, 28.0] {
            let (v, ay, r) = steady_circle(steer, target);
            eprintln!("circle steer {steer}: v {v:.2} m/s, a_lat {:.3} g, R {r:.2} m (kinematic {r_kin:.2} m)", ay / G);
            // Lateral acceleration is v^2 / R on the path actually driven.
            let vc2 = v * v;
            assert!((ay - vc2 / r).abs() < 0.02 * ay + 0.02, "{ay} vs {}", vc2 / r);
            if ay < 0.5 * p.mu * G {
                // Linear range: close to the geometric radius, mild understeer.
                assert!(r >= r_kin * 0.999 && r < 1.15 * r_kin, "v {v}: R {r} vs {r_kin}");
            }
            // The radius only grows with speed.
            assert!(r >= prev_r - 1e-6, "v {v}: R {r} after {prev_r}");
            prev_r = r;
            peak_ay = peak_ay.max(ay);
            last = (v, ay, r);
        }
        // Saturation near mu g (the front axle also carries the drive force).
        assert!(peak_ay <= 1.01 * p.mu * G && peak_ay >= 0.88 * p.mu * G, "peak {:.3} g", peak_ay / G);
        // Past the limit the car runs wide: the radius for 26 m/s is far
        // beyond the kinematic one, at the friction limit.
        assert!(last.0 > 27.0, "{last:?}");
        let (v, ay, r) = last;
        assert!(r > 1.4 * r_kin && ay > 0.85 * p.mu * G, "v {v}: R {r}, a_lat {ay}");
    }

    #[test]
    fn full_throttle_then_full_lock_stays_within_friction() {
        // The issue's case: 3 s of full throttle, then full lock.
        for mut v in both() {
            for _ in 0..60 {
                v.step(act(0.0, 1.0, 0.0)).unwrap();
            }
            let mut peak: f64 = 0.0;
            for _ in 0..60 {
                v.step(act(1.0, 1.0, 0.0)).unwrap();
                peak = peak.max(v.state().lateral_accel_mps2.abs());
            }
            eprintln!("{:?}: full lock after 3 s of throttle, peak a_lat {:.2} g", v.params().model, peak / G);
            match v.params().model {
                // The original car follows the wheels: several g.
                VehicleModel::Kinematic => assert!(peak > 2.0 * G),
                // No more than the friction ellipse's largest axis, mu_x g:
                // the steered front wheels also turn the drive force sideways.
                VehicleModel::Dynamic => {
                    let p = v.params();
                    assert!(peak <= p.longitudinal_mu_ratio * p.mu * G, "{peak}")
                }
            }
        }
    }

    /// Bang-bang steering (full lock one way, then the other, as the paper
    /// config's deterministic policies steer) at speeds below, in and above
    /// the kinematic blend band: the body's lateral acceleration stays
    /// within the friction ellipse's largest axis. The margin is the
    /// step-difference estimate of `lateral_accel_mps2` during a lock-to-lock
    /// swing (the sweep's worst is 1.19 g against 1.064 g).
    #[test]
    fn bang_bang_steering_in_and_around_the_blend_band_stays_within_friction() {
        let p = VehicleParams::dynamic();
        let bound = 1.15 * p.longitudinal_mu_ratio * p.mu * G;
        let mut worst = (0.0f64, 0.0, 0usize, 0.0f32);
        for v0 in [1.0, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 8.0] {
            for period in [1usize, 2, 3, 4, 6, 10, 20] {
                for thr in [0.0f32, 0.5, 1.0] {
                    let mut v = Vehicle::new(p).unwrap();
                    v.reset(Vec2::zeros(), 0.0, v0).unwrap();
                    for k in 0..400usize {
                        let steer = if (k / period) % 2 == 0 { 1.0 } else { -1.0 };
                        // Hold about v0: brake lightly once 0.5 m/s above it.
                        let (t, b) = if v.state().speed_mps > v0 + 0.5 { (0.0, 0.3) } else { (thr, 0.0) };
                        v.step(Action { steer, throttle: t, brake: b }).unwrap();
                        let a = v.state().lateral_accel_mps2.abs();
                        if a > worst.0 {
                            worst = (a, v0, period, thr);
                        }
                    }
                }
            }
        }
        eprintln!("bang-bang sweep: worst |a_lat| {:.2} g (v0 {} m/s, period {} steps, throttle {})", worst.0 / G, worst.1,
                  worst.2, worst.3);
        assert!(worst.0 <= bound, "{:.2} g", worst.0 / G);
    }

    #[test]
    fn coasting_never_gains_energy_even_while_steering() {
        for period_steps in [7usize, 20, 60] {
            let mut v = dynamic_sedan();
            v.reset(Vec2::zeros(), 0.0, 28.0).unwrap();
            let mut e_prev = kinetic_energy_j(&v);
            let v0 = v.state().speed_mps;
            let mut k = 0usize;
            while v.state().speed_mps > 0.0 && k < 4000 {
                let phase = (k % period_steps) as f64 / period_steps as f64;
                let steer = (std::f64::consts::TAU * phase).sin() as f32;
                v.step(act(steer, 0.0, 0.0)).unwrap();
                let s = *v.state();
                // Forward speed may trade with lateral speed within a swing
                // of the wheel, but never exceeds what the car started with.
                assert!(s.speed_mps <= v0, "step {k}: speed {}", s.speed_mps);
                // Above the blend band no energy appears; within it the car
                // is steered onto the kinematic path, which (like any
                // kinematic car) can add yaw energy at constant speed.
                let e = kinetic_energy_j(&v);
                if s.speed_mps > v.params().blend_speed_high_mps {
                    assert!(e <= e_prev, "period {period_steps}, step {k}: {e} J after {e_prev} J");
                }
                e_prev = e;
                k += 1;
            }
            assert!(k > 100, "{k}");
        }
    }

    #[test]
    fn step_steer_settles_without_oscillation() {
        // No resistances, so the speed stays near 20 m/s (only tyre drag).
        let p = VehicleParams { rolling_resistance: 0.0, drag_area: 0.0, ..VehicleParams::dynamic() };
        let mut v = Vehicle::new(p).unwrap();
        v.reset(Vec2::zeros(), 0.0, 20.0).unwrap();
        let mut curv = Vec::new();
        for _ in 0..100 {
            v.step(act(0.05, 0.0, 0.0)).unwrap();
            curv.push(v.state().yaw_rate_rad_s / v.state().speed_mps);
        }
        let last = *curv.last().unwrap();
        assert!(last > 0.0);
        let peak = curv.iter().cloned().fold(0.0, f64::max);
        // Overshoot of the path curvature is below 1 % and dies out: within
        // 1 % of the final value from 0.5 s (10 steps) on, and still after
        // 5 s (it creeps up as tyre drag slows the car).
        assert!(peak <= 1.01 * last, "peak {peak} vs final {last}");
        for (k, c) in curv.iter().enumerate().skip(10) {
            assert!((c - last).abs() <= 0.01 * last, "step {k}: {c} vs {last}");
        }
        // No ringing: after the first 10 steps the step-to-step change never
        // exceeds 0.1 % of the final curvature.
        for w in curv[10..].windows(2) {
            assert!((w[1] - w[0]).abs() < 1e-3 * last, "{w:?}");
        }
    }

    #[test]
    fn dynamic_model_is_kinematic_below_the_blend_speed() {
        // Same parameters, no pedal lag: below 3 m/s the dynamic car drives
        // the kinematic car's path.
        let p = VehicleParams { drive_lag_s: 0.0, brake_lag_s: 0.0, ..VehicleParams::dynamic() };
        let mut dyn_car = Vehicle::new(p).unwrap();
        let mut kin_car = Vehicle::new(VehicleParams { model: VehicleModel::Kinematic, ..p }).unwrap();
        for car in [&mut dyn_car, &mut kin_car] {
            car.reset(Vec2::new(4.0, -2.0), 0.7, 1.0).unwrap();
        }
        for k in 0..200 {
            let steer = [1.0, -0.4, 0.6, -1.0][(k / 15) % 4];
            let throttle = if dyn_car.state().speed_mps < 2.7 { 0.3 } else { 0.0 };
            let a = act(steer, throttle, if k % 50 > 45 { 0.2 } else { 0.0 });
            dyn_car.step(a).unwrap();
            kin_car.step(a).unwrap();
            let (d, q) = (dyn_car.state(), kin_car.state());
            assert!(d.speed_mps < p.blend_speed_low_mps);
            assert!((d.position - q.position).norm() < 1e-9, "step {k}: {d:?} vs {q:?}");
            assert!((d.yaw_rad - q.yaw_rad).abs() < 1e-12, "step {k}");
            assert!((d.speed_mps - q.speed_mps).abs() < 1e-12, "step {k}");
            assert!((d.lateral_speed_mps - q.lateral_speed_mps).abs() < 1e-9, "step {k}");
        }
        // With the default lags and released pedals the paths are the same too.
        let mut a = dynamic_sedan();
        let mut b = Vehicle::new(VehicleParams { model: VehicleModel::Kinematic, ..VehicleParams::dynamic() }).unwrap();
        for car in [&mut a, &mut b] {
            car.reset(Vec2::zeros(), -2.0, 2.9).unwrap();
        }
        for k in 0..100 {
            let s = act(if k % 30 < 15 { 1.0 } else { -0.7 }, 0.0, 0.0);
            a.step(s).unwrap();
            b.step(s).unwrap();
            assert!((a.state().position - b.state().position).norm() < 1e-9, "step {k}");
        }
    }

    #[test]
    fn crossing_the_blend_band_has_no_jump() {
        // Accelerate at constant steer from 1 to 9 m/s: yaw rate and lateral
        // speed change smoothly through 3-5 m/s.
        let mut v = dynamic_sedan();
        v.reset(Vec2::zeros(), 0.0, 1.0).unwrap();
        for _ in 0..10 {
            v.step(act(0.2, 0.0, 0.0)).unwrap();
        }
        let mut prev = *v.state();
        let mut passed = false;
        while v.state().speed_mps < 9.0 {
            v.step(act(0.2, 0.25, 0.0)).unwrap();
            let s = *v.state();
            // Kinematic yaw rate grows with speed at about a * tan(delta) / L
            // = 1 m/s^2 * 0.13 / 2.9 per second: 0.0025 rad/s per step.
            assert!((s.yaw_rate_rad_s - prev.yaw_rate_rad_s).abs() < 0.006, "{prev:?} -> {s:?}");
            assert!((s.lateral_speed_mps - prev.lateral_speed_mps).abs() < 0.01, "{prev:?} -> {s:?}");
            assert!((s.lateral_accel_mps2 - prev.lateral_accel_mps2).abs() < 0.15, "{prev:?} -> {s:?}");
            passed |= s.speed_mps > 5.0;
            prev = s;
        }
        assert!(passed);
    }

    #[test]
    fn reset_leaves_no_slip() {
        let mut v = dynamic_sedan();
        v.reset(Vec2::zeros(), 0.0, 20.0).unwrap();
        for _ in 0..40 {
            v.step(act(0.6, 1.0, 0.0)).unwrap();
        }
        assert!(v.dynamic.vy_cg_mps.abs() > 0.01);
        v.reset(Vec2::new(5.0, 5.0), 0.5, 15.0).unwrap();
        assert_eq!(v.dynamic, DynamicState::default());
        v.step(act(0.0, 0.0, 0.0)).unwrap();
        let s = v.state();
        assert_eq!((s.yaw_rad, s.lateral_speed_mps, s.yaw_rate_rad_s), (0.5, 0.0, 0.0));
    }

    #[test]
    fn pedals_act_through_their_lags() {
        let p = VehicleParams::dynamic();
        let mut v = dynamic_sedan();
        v.reset(Vec2::zeros(), 0.0, 10.0).unwrap();
        v.step(act(0.0, 0.0, 1.0)).unwrap();
        // After one step of 0.05 s with tau = 0.1 s the brake is at about
        // 1 - exp(-0.5) = 39 % (substep-exact: 1 - (exp(-h/tau))^4).
        let u = 1.0 - (-p.dt_s / p.brake_lag_s).exp();
        assert!((v.dynamic.brake - u).abs() < 1e-12, "{}", v.dynamic.brake);
        assert!(v.state().accel_mps2 < 0.0 && v.state().accel_mps2 > -p.max_brake_decel_mps2);
    }

    #[test]
    fn dynamic_steps_are_deterministic() {
        let run = || {
            let mut v = dynamic_sedan();
            let mut out = Vec::new();
            for k in 0..300 {
                let s = ((k as f32) * 0.05).sin();
                v.step(act(s, if k < 150 { 0.8 } else { 0.0 }, if k > 250 { 0.5 } else { 0.0 })).unwrap();
                out.push(*v.state());
            }
            out
        };
        assert_eq!(run(), run());
    }
}
