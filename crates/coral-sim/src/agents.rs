//! The reference autopilot: a rule-based driver with privileged access to
//! the route and the lights. It checks the simulator (every failure is a bug
//! until shown otherwise), is a reference row in result tables, and drives
//! data collection for the baselines.

use serde::{Deserialize, Serialize};

use crate::geom::to_local;
use crate::map::{LightState, Map};
use crate::route::Route;
use crate::vehicle::{Action, Vehicle};

/// What the autopilot may look at.
pub struct AutopilotView<'a> {
    pub route: &'a Route,
    pub map: &'a Map,
    /// Vehicle's distance along the route, m.
    pub s_m: f64,
    pub vehicle: &'a Vehicle,
    /// State of the light at the next stop line and the route distance to it.
    pub light: Option<(LightState, f64)>,
    /// The nearest other road user ahead on the route: bumper-to-bumper
    /// gap (m, <= 0 when the bodies overlap along the route) and its speed
    /// (m/s); `Q::AgentAheadDistance` and `Q::AgentClosingSpeed` carry the
    /// same. None without traffic.
    pub agent_ahead: Option<(f64, f64)>,
    /// Route distance to the first junction conflict zone ahead that the
    /// ego does not hold in the traffic's reservation, m (see
    /// [`crate::traffic::Traffic::ego_zone_wait_m`]): the autopilot yields
    /// there as at a red stop line. None without traffic.
    pub zone_wait_m: Option<f64>,
}

/// Tuning of the autopilot; units in the names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotParams {
    /// Cruise speed on straight road, capped by the lane's speed limit, m/s.
    pub cruise_mps: f64,
    /// Lateral acceleration allowed in curves, m/s^2.
    pub lateral_accel_mps2: f64,
    /// Comfortable deceleration used to plan stops, m/s^2.
    pub comfort_decel_mps2: f64,
    /// Firmest deceleration the yellow-light decision counts on, m/s^2. It
    /// must exceed the comfortable one: a car already slowing on the
    /// comfortable profile then never flips from "stop" to "go".
    pub yellow_decel_mps2: f64,
    /// Stop this far before a stop line, m.
    pub stop_margin_m: f64,
    /// Pure-pursuit lookahead: base + gain * speed, clamped to [min, max], m.
    pub lookahead_base_m: f64,
    pub lookahead_gain_s: f64,
    pub lookahead_min_m: f64,
    pub lookahead_max_m: f64,
    /// How far ahead curvature limits the target speed, m.
    pub preview_m: f64,
    /// Proportional gain from speed error to desired acceleration, 1/s.
    pub speed_gain: f64,
    /// Following the agent ahead (an IDM with the target speed as its
    /// desired speed and `comfort_decel_mps2` as b): time headway T, s.
    pub follow_time_headway_s: f64,
    /// Gap kept to a stopped agent ahead (the IDM's s0), m. Larger than the
    /// NPCs' 2 m: the ego's gap is measured along the route, which cuts the
    /// corners the bodies do not.
    pub follow_min_gap_m: f64,
    /// The IDM's maximum acceleration a, m/s^2.
    pub follow_accel_mps2: f64,
}

impl Default for AutopilotParams {
    fn default() -> Self {
        AutopilotParams {
            cruise_mps: 8.0,
            lateral_accel_mps2: 2.0,
            comfort_decel_mps2: 3.0,
            yellow_decel_mps2: 6.0,
            stop_margin_m: 1.5,
            lookahead_base_m: 3.0,
            lookahead_gain_s: 0.5,
            lookahead_min_m: 3.0,
            lookahead_max_m: 10.0,
            preview_m: 25.0,
            speed_gain: 1.0,
            follow_time_headway_s: 1.5,
            follow_min_gap_m: 3.0,
            follow_accel_mps2: 1.5,
        }
    }
}

/// Computes the autopilot's action for the current state.
pub fn autopilot_action(view: &AutopilotView<'_>, params: &AutopilotParams) -> Action {
    let st = view.vehicle.state();
    let vp = view.vehicle.params();
    let route = view.route;
    let poly = route.polyline();
    let len = route.length_m();
    let v = st.speed_mps;

    // Pure pursuit from the rear axle towards a point a lookahead ahead.
    let ld = (params.lookahead_base_m + params.lookahead_gain_s * v).clamp(params.lookahead_min_m, params.lookahead_max_m);
    let rear = view.vehicle.rear_axle();
    let s_rear = view.s_m - vp.rear_axle_to_center_m();
    let target = poly.point_at((s_rear + ld).min(len));
    let local = to_local(&target, &rear, st.yaw_rad);
    let l2 = local.norm_squared().max(1e-6);
    let curvature = 2.0 * local.y / l2;
    let delta = (vp.wheelbase_m * curvature).atan();
    let steer = (delta / vp.max_steer_rad).clamp(-1.0, 1.0);

    // Target speed: cruise, the lane's limit, curves ahead, stops ahead.
    let wps = &route.waypoints;
    let i = route.next_waypoint(view.s_m).min(wps.len() - 1);
    let limit = view.map.lane(wps[i].lane).speed_limit_mps;
    let mut v_target = params.cruise_mps.min(limit);
    let mut s = view.s_m;
    while s < (view.s_m + params.preview_m).min(len) {
        let k = route.curvature_at(s).abs();
        if k > 1e-4 {
            // Slow down in time for the curve: v^2 = v_c^2 + 2 a d.
            let v_curve = (params.lateral_accel_mps2 / k).sqrt();
            let d = (s - view.s_m).max(0.0);
            v_target = v_target.min((v_curve * v_curve + 2.0 * params.comfort_decel_mps2 * d).sqrt());
        }
        s += 2.0;
    }
    let stop_before = |d: f64| -> f64 {
        let room = (d - params.stop_margin_m).max(0.0);
        (2.0 * params.comfort_decel_mps2 * room).sqrt()
    };
    // Stop at the goal.
    v_target = v_target.min(stop_before(len - view.s_m + params.stop_margin_m).max(1.0));
    let mut stop_room = None;
    if let Some((state, d)) = view.light {
        let must_stop = match state {
            LightState::Red => true,
            // Stop on yellow only where a comfortable stop is still possible.
            LightState::Yellow => v * v / (2.0 * params.yellow_decel_mps2) < d - params.stop_margin_m,
            LightState::Green => false,
        };
        if must_stop && d > -0.5 {
            v_target = v_target.min(stop_before(d));
            stop_room = Some(d - params.stop_margin_m);
        }
    }
    // Yield before a junction zone another road user holds (once inside
    // one, go on: stopping there blocks it).
    if let Some(d) = view.zone_wait_m.filter(|&d| d > -0.5) {
        v_target = v_target.min(stop_before(d));
        let room = d - params.stop_margin_m;
        stop_room = Some(stop_room.map_or(room, |r: f64| r.min(room)));
    }

    // Desired acceleration: track the target speed, and where a stop is
    // planned brake at least as hard as the stop needs (a P-term alone lags
    // behind the profile and would then give up on a yellow light).
    let mut a_des = params.speed_gain * (v_target - v);
    if let Some(room) = stop_room {
        if room > 0.05 {
            a_des = a_des.min(-v * v / (2.0 * room));
        } else {
            a_des = -vp.max_brake_decel_mps2;
        }
    }
    // Follow the agent ahead: the IDM's interaction term on top of the
    // target speed (its free term is the P-term above), so that without an
    // agent ahead nothing changes.
    if let Some((gap, v_lead)) = view.agent_ahead {
        let (a, b) = (params.follow_accel_mps2, params.comfort_decel_mps2);
        let s_star = params.follow_min_gap_m + (v * params.follow_time_headway_s + v * (v - v_lead) / (2.0 * (a * b).sqrt())).max(0.0);
        let r = s_star / gap.max(1e-3);
        let v0 = v_target.max(0.1);
        let a_idm = a * (1.0 - (v / v0).powi(4) - r * r);
        a_des = a_des.min(a_idm);
        if gap < params.follow_min_gap_m && v_lead < 0.5 {
            // Closer to a stopped agent than the gap to keep: hold still.
            v_target = 0.0;
        }
    }
    // Invert the vehicle model: drive force against resistances, or brake.
    let resist = vp.rolling_resistance * crate::vehicle::GRAVITY_MPS2 + vp.drag_area * v * v / vp.mass_kg;
    let (throttle, brake) = if a_des >= 0.0 {
        let f_max = vp.max_drive_force_n.min(vp.max_power_w / v.max(crate::vehicle::POWER_REF_SPEED_MPS));
        (((a_des + resist) * vp.mass_kg / f_max).clamp(0.0, 1.0), 0.0)
    } else {
        (0.0, ((-a_des - resist) / vp.max_brake_decel_mps2).clamp(0.0, 1.0))
    };
    let brake = if v_target < 0.05 && v < 0.5 { 1.0 } else { brake };
    Action { steer: steer as f32, throttle: throttle as f32, brake: brake as f32 }
}
