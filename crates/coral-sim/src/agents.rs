//! The reference autopilot: a rule-based driver with privileged access to
//! the route and the lights. It checks the simulator (every failure is a bug
//! until shown otherwise), is a reference row in result tables, and drives
//! data collection for the baselines.

use serde::{Deserialize, Serialize};

use crate::geom::{cross, to_local, Vec2};
use crate::map::{LightState, Map};
use crate::route::{RoadOption, Route};
use crate::traffic::AgentBody;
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
    /// The NPC vehicles' bodies now (stalled ones included, parked ones
    /// not); empty without traffic.
    pub vehicles: &'a [AgentBody],
    /// The pedestrians' bodies now; empty without traffic.
    pub pedestrians: &'a [AgentBody],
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
    /// Clearance kept between the body's swept path and a pedestrian's
    /// circle, m: a pedestrian nearer the route than that is followed as an
    /// agent ahead, wherever it walks off the sidewalks (a shoulder, a
    /// verge, the road).
    pub pedestrian_clearance_m: f64,
    /// How far ahead pedestrians near the path are looked for, m.
    pub pedestrian_preview_m: f64,
    /// A route lane change is begun only when every vehicle in the target
    /// lane behind it reaches it at least this long after the ego is
    /// through (at the vehicle's speed), s.
    pub lane_change_gap_s: f64,
    /// ... nor within this distance of it (bumper to bumper), m.
    pub lane_change_gap_m: f64,
    /// How far ahead a route lane change is prepared for, m: long enough to
    /// see one right after a long junction from before its entry.
    pub lane_change_preview_m: f64,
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
            pedestrian_clearance_m: 0.3,
            pedestrian_preview_m: 20.0,
            lane_change_gap_s: 1.5,
            lane_change_gap_m: 3.0,
            lane_change_preview_m: 60.0,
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

    // Wait before a lane change of the route while the target lane is
    // taken near it: the route's path cuts across that lane, and an NPC in
    // it does not yield to a car merging in.
    if let Some(d) = lane_change_wait_m(view, params) {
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
    let ahead = match (view.agent_ahead, pedestrian_near_path(view, params)) {
        (Some(a), Some(b)) => Some(if b.0 < a.0 { b } else { a }),
        (a, b) => a.or(b),
    };
    if let Some((gap, v_lead)) = ahead {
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

/// Route frame (distance s along the route, lateral t, left positive) of
/// `p`, searched over route distances `[s_lo, s_hi]`; before the route's
/// start the first segment's line is extended, so that a point behind the
/// start gets a negative s and its true lateral offset.
fn route_frame(route: &Route, p: &Vec2, s_lo: f64, s_hi: f64) -> (f64, f64) {
    let poly = route.polyline();
    let lo = poly.segment_at(s_lo.max(0.0));
    let hi = poly.segment_at(s_hi.min(route.length_m())) + 1;
    let pr = poly.project_range(p, lo, hi);
    if pr.segment == 0 && pr.s <= 0.0 {
        let (a, d) = (poly.first(), poly.segment_dir(0));
        let ap = p - a;
        return (ap.dot(&d), cross(&d, &ap));
    }
    (pr.s, pr.t)
}

/// The nearest pedestrian whose circle comes within the clearance of the
/// body's swept path ahead, as an agent ahead: (gap along the route from
/// the front bumper, m; its speed along the route, m/s, >= 0). The traffic's
/// own agent ahead counts only pedestrians on the route's lanes; on narrow
/// roads the body also sweeps the edge of the next lane or shoulder, most of
/// all its front corner on the outside of a curve.
fn pedestrian_near_path(view: &AutopilotView<'_>, params: &AutopilotParams) -> Option<(f64, f64)> {
    if view.pedestrians.is_empty() {
        return None;
    }
    let vp = view.vehicle.params();
    let (s0, route) = (view.s_m, view.route);
    let (hl, hw) = (0.5 * vp.length_m, 0.5 * vp.width_m);
    // Rear axle to front bumper: the lever of the front's outward swing.
    let front_m = vp.length_m - vp.rear_overhang_m;
    let centre = view.vehicle.state().position;
    let reach2 = (params.pedestrian_preview_m + hl).powi(2);
    let mut best: Option<(f64, f64)> = None;
    for p in view.pedestrians.iter().filter(|p| (p.center - centre).norm_squared() < reach2) {
        // One on a sidewalk is behind the kerb, which the body does not
        // cross; holding for it would also hold the pedestrians who wait
        // at the kerb for the ego to pass.
        if view.map.surface_at(&p.center) == crate::map::Surface::Sidewalk {
            continue;
        }
        let (s, t) = route_frame(route, &p.center, s0 - hl, s0 + params.pedestrian_preview_m + hl);
        if s <= s0 || s > route.length_m() {
            continue;
        }
        // A body whose rear axle follows a curve of curvature k swings its
        // front corner out by about front^2 k / 2.
        let k = [s0, 0.5 * (s0 + s), s].iter().map(|&x| route.curvature_at(x).abs()).fold(0.0, f64::max);
        let half_path = hw + 0.5 * front_m * front_m * k + params.pedestrian_clearance_m;
        if t.abs() > half_path + p.half_length_m {
            continue;
        }
        let gap = s - s0 - hl - p.half_length_m;
        let along = (p.dir * p.speed_mps).dot(&crate::geom::heading_vec(route.heading_at(s))).max(0.0);
        if best.is_none_or(|b| gap < b.0) {
            best = Some((gap, along));
        }
    }
    best
}

/// Below this speed a vehicle in the target lane does not hold a lane change
/// (see [`lane_change_wait_m`]), m/s.
const LANE_CHANGE_MOVING_MPS: f64 = 1.0;

/// Route distance from the ego's centre to where it should wait for the
/// next lane change of the route, when a vehicle in the target lane is too
/// near the manoeuvre to begin it; None when the way is clear, the change
/// is under way (it is finished then), or no change lies within the
/// preview. The wait is before the junction when the change begins in one
/// or right after it: a car does not stop inside a junction.
fn lane_change_wait_m(view: &AutopilotView<'_>, params: &AutopilotParams) -> Option<f64> {
    if view.vehicles.is_empty() {
        return None;
    }
    let (s0, route, map) = (view.s_m, view.route, view.map);
    let wps = &route.waypoints;
    let is_change = |o: RoadOption| matches!(o, RoadOption::ChangeLaneLeft | RoadOption::ChangeLaneRight);
    let first = route.next_waypoint(s0).saturating_sub(1);
    let k = (first..wps.len())
        .take_while(|&k| wps[k].distance_m <= s0 + params.lane_change_preview_m)
        .find(|&k| is_change(wps[k].option))?;
    // The change begins at the waypoint before the first marked one.
    let start = k.saturating_sub(1);
    let s_start = wps[start].distance_m;
    if s0 >= s_start {
        return None;
    }
    let end = (k..wps.len()).find(|&j| !is_change(wps[j].option)).unwrap_or(wps.len() - 1);
    let s_end = wps[end].distance_m;
    let target = map.lane(wps[end].lane);
    let w = target.width_at(wps[end].s_lane_m);
    // Before the change the target lane lies one lane width to the side of
    // the route, after it the route is on it.
    let side = if wps[k].option == RoadOption::ChangeLaneLeft { 1.0 } else { -1.0 };
    let lane_t = |s: f64| side * w * ((s_end - s) / (s_end - s_start).max(1e-6)).clamp(0.0, 1.0);
    let vp = view.vehicle.params();
    let body_m = vp.length_m + params.lane_change_gap_m;
    // Time the ego needs to finish the change, accelerating as it follows.
    let (v, d_end) = (view.vehicle.state().speed_mps, s_end - s0);
    let t_ego = 2.0 * d_end / (v + (v * v + 2.0 * params.follow_accel_mps2 * d_end).sqrt()).max(1e-6);
    // Only moving vehicles: one standing in the target lane (queued at a
    // light, stalled) would hold the ego for as long as it stands, and the
    // ego's following stops behind it once it is on the ego's path.
    let taken = view.vehicles.iter().filter(|n| n.speed_mps > LANE_CHANGE_MOVING_MPS).any(|n| {
        // An NPC that reaches the change before the ego is through it and a
        // headway clear.
        let back = body_m + n.speed_mps * (params.lane_change_gap_s + t_ego);
        let (s, t) = route_frame(route, &n.center, s_start - back, s_end + body_m);
        let aligned = n.dir.dot(&crate::geom::heading_vec(route.heading_at(s.max(0.0)))) > 0.5;
        aligned && s >= s_start - back && s <= s_end + body_m && (t - lane_t(s)).abs() < 0.5 * w + 0.5
    });
    if !taken {
        return None;
    }
    // Hold before the junction the change starts in or right after (where
    // the stopped body would still be in it); once in the junction, go on.
    let in_junction = |j: usize| map.lane(wps[j].lane).junction.is_some();
    let body_back_m = vp.length_m + params.stop_margin_m + 2.0;
    let Some(j) = (0..=start).rev().take_while(|&j| wps[j].distance_m >= s_start - body_back_m).find(|&j| in_junction(j)) else {
        return Some(s_start - s0);
    };
    let entry = (0..=j).rev().find(|&i| !in_junction(i))?;
    let d = wps[entry].distance_m - s0;
    (d > 0.0).then_some(d)
}
