//! The ego vehicle: a kinematic bicycle model with longitudinal dynamics.
//!
//! The study drives a mid-size sedan (CARLA's usual ego class) at 20 Hz. At the
//! speeds and steering rates of urban driving, tyre slip is small, so a
//! kinematic bicycle model reproduces the path CARLA's PhysX vehicle takes
//! well enough for the policy, at a tiny fraction of the cost. The
//! longitudinal model keeps what a policy can feel: a traction limit at low
//! speed, a power limit at high speed, braking, rolling resistance and drag.
//!
//! The model integrates the rear-axle point because that is where the
//! kinematic bicycle model has no lateral velocity; the public state reports
//! the body centre because collision and sensors work with the footprint.
//! Each step of `dt_s` is split into `substeps`; within a substep the wheel
//! angle moves under its rate limit, the speed changes at constant
//! acceleration, and the rear axle follows an exact circular arc, so the
//! steady-state turning radius of the rear axle is `L / tan(delta)` to
//! rounding error.

use serde::{Deserialize, Serialize};

use crate::geom::{heading_vec, left_normal, wrap_angle, Vec2};
use crate::{Result, SimError};

/// Standard gravity, m/s^2; turns the rolling-resistance coefficient into a force.
pub const GRAVITY_MPS2: f64 = 9.81;

/// Below this speed (m/s) the power limit is evaluated at this speed instead,
/// so that `power / v` stays finite when starting from rest (the traction
/// limit is the binding one there anyway).
pub const POWER_REF_SPEED_MPS: f64 = 1.0;

/// Vehicle parameters. Defaults describe a mid-size sedan (about a Lincoln
/// MKZ / Tesla Model 3, CARLA's usual ego vehicles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Distance between the front and rear axles, m. Sets the turning radius
    /// `wheelbase / tan(wheel angle)` of the rear axle.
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
    /// Vehicle mass, kg.
    pub mass_kg: f64,
    /// Largest drive force at full throttle, N: the traction/torque limit
    /// that binds at low speed.
    pub max_drive_force_n: f64,
    /// Largest drive power at full throttle, W: above
    /// `max_power_w / max_drive_force_n` m/s the drive force is
    /// `max_power_w / v`.
    pub max_power_w: f64,
    /// Deceleration at full brake, m/s^2 (on top of the resistances).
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
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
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
        }
    }
}

impl VehicleParams {
    /// Checks every field: finite and positive (`rolling_resistance` and
    /// `drag_area` may be zero, `substeps >= 1`), the rear overhang shorter
    /// than the body and the steering lock below 90 degrees. The error names
    /// the first offending field and its value.
    pub fn validate(&self) -> Result<()> {
        let positive: [(&str, f64); 12] = [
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
        ];
        for (field, value) in positive {
            if !value.is_finite() || value <= 0.0 {
                return Err(SimError::config(field, value, "must be finite and > 0"));
            }
        }
        for (field, value) in [("rolling_resistance", self.rolling_resistance), ("drag_area", self.drag_area)] {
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
        Ok(())
    }

    /// Distance from the rear axle forward to the body centre, m (negative
    /// if the rear overhang exceeds half the length).
    #[inline]
    pub fn rear_axle_to_center_m(&self) -> f64 {
        0.5 * self.length_m - self.rear_overhang_m
    }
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

/// Kinematic state of the vehicle after the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Body centre (centre of the footprint rectangle), m.
    pub position: Vec2,
    /// Heading, rad, CCW from +x, wrapped to (-pi, pi].
    pub yaw_rad: f64,
    /// Speed along the heading, m/s, in [0, max_speed_mps] (no reverse gear).
    pub speed_mps: f64,
    /// Actual front-wheel angle after the rate limit, rad (positive left).
    pub steer_rad: f64,
    /// Mean longitudinal acceleration over the last step, m/s^2
    /// (speed change / dt, so it reads 0 while held at rest).
    pub accel_mps2: f64,
    /// Mean yaw rate over the last step, rad/s.
    pub yaw_rate_rad_s: f64,
    /// The last action after clamping.
    pub applied: Action,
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

/// The ego vehicle: parameters (fixed at construction) and state.
#[derive(Debug, Clone)]
pub struct Vehicle {
    params: VehicleParams,
    state: VehicleState,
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

impl Vehicle {
    /// A vehicle at rest at the origin heading east; fails if `params` do not
    /// validate.
    pub fn new(params: VehicleParams) -> Result<Vehicle> {
        params.validate()?;
        Ok(Vehicle {
            params,
            state: VehicleState {
                position: Vec2::zeros(),
                yaw_rad: 0.0,
                speed_mps: 0.0,
                steer_rad: 0.0,
                accel_mps2: 0.0,
                yaw_rate_rad_s: 0.0,
                applied: Action::default(),
            },
        })
    }

    /// Places the body centre at `position` with heading `yaw_rad` (wrapped
    /// to (-pi, pi]) and speed `speed_mps`; wheels straight, no last action.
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
        self.state = VehicleState {
            position,
            yaw_rad: wrap_angle(yaw_rad),
            speed_mps,
            steer_rad: 0.0,
            accel_mps2: 0.0,
            yaw_rate_rad_s: 0.0,
            applied: Action::default(),
        };
        Ok(())
    }

    /// Validates and clamps `action`, then advances the state by `dt_s`.
    /// On error the state is unchanged.
    pub fn step(&mut self, action: Action) -> Result<()> {
        let a = action.clamped()?;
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
            let v_free = v + acc * h;
            // Distance at constant acceleration, ending early at rest or
            // continuing at the cap; keeps stopping distances exact.
            let (v_next, ds) = if v_free < 0.0 {
                // v >= 0 and v_free < 0 imply acc < 0.
                (0.0, v * v / (-2.0 * acc))
            } else if v_free > p.max_speed_mps {
                // v <= max_speed and v_free > max_speed imply acc > 0.
                let t_cap = (p.max_speed_mps - v) / acc;
                (p.max_speed_mps, 0.5 * (v + p.max_speed_mps) * t_cap + p.max_speed_mps * (h - t_cap))
            } else {
                (v_free, 0.5 * (v + v_free) * h)
            };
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
        Ok(())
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

    /// The rear-axle midpoint, m: the point whose path has curvature
    /// `tan(steer) / wheelbase`.
    pub fn rear_axle(&self) -> Vec2 {
        self.state.position - heading_vec(self.state.yaw_rad) * self.params.rear_axle_to_center_m()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sedan() -> Vehicle {
        Vehicle::new(VehicleParams::default()).unwrap()
    }

    fn act(steer: f32, throttle: f32, brake: f32) -> Action {
        Action { steer, throttle, brake }
    }

    #[test]
    fn defaults_validate_and_are_the_documented_sedan() {
        let p = VehicleParams::default();
        p.validate().unwrap();
        // The hand-computed expectations below rely on these values.
        assert_eq!(
            (p.mass_kg, p.max_drive_force_n, p.rolling_resistance, p.drag_area, p.max_brake_decel_mps2),
            (1850.0, 5500.0, 0.012, 0.45, 8.0)
        );
        assert_eq!((p.dt_s, p.substeps, p.wheelbase_m), (0.05, 4, 2.9));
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
        let p = VehicleParams { drag_area: 0.0, ..Default::default() };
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
        let d = braking_distance(VehicleParams::default());
        assert!(d < 6.159364945, "{d}");
        assert!((d - 6.150155230).abs() < 1e-3, "{d}");
    }

    #[test]
    fn steady_state_turning_radius_of_rear_axle() {
        let p = VehicleParams::default();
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
        let mut v = sedan();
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
        // 0.03 * 5500 = 165 N < 217.8 N.
        v.step(act(0.0, 0.03, 0.0)).unwrap();
        assert_eq!(v.state().position, start);
    }

    #[test]
    fn steering_rate_limit() {
        let p = VehicleParams::default();
        let max_step = p.steer_rate_rad_s * p.dt_s;
        let mut v = sedan();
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
        let mut a = sedan();
        let mut b = sedan();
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
        let mut v = sedan();
        v.reset(Vec2::new(1.0, 2.0), 0.3, 4.0).unwrap();
        v.step(act(0.2, 0.5, 0.0)).unwrap();
        let before = *v.state();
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
        let fields: [(&str, Set); 13] = [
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
        // Zero resistances are a legitimate (idealised) car.
        VehicleParams { drag_area: 0.0, rolling_resistance: 0.0, ..Default::default() }.validate().unwrap();
    }

    #[test]
    fn params_deserialize_with_defaults_and_reject_unknown_fields() {
        let p: VehicleParams = serde_json::from_str(r#"{"mass_kg": 1500.0, "substeps": 8}"#).unwrap();
        assert_eq!(p, VehicleParams { mass_kg: 1500.0, substeps: 8, ..Default::default() });
        assert!(serde_json::from_str::<VehicleParams>(r#"{"mass": 1500.0}"#).is_err());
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
}
