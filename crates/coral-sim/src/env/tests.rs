//! Events, sensors and termination on hand-built maps, where the right
//! answer is known.

use std::sync::Arc;

use super::*;
use crate::config::{Mode, Tolerances};
use crate::episode::{EpisodeSpec, Pose};
use crate::geom::Vec2;
use crate::map::MapSpec;
use crate::route::RoutePlanner;
use crate::scene::{Obstacle, ObstacleClass, ObstacleShape};
use crate::test_maps::{self, lane_at, NetOpts};

/// An episode from `from` to `to` (points on driving lanes heading
/// `heading`), with the start yaw turned by `yaw_offset`.
fn episode(world: &World, from: Vec2, to: Vec2, heading: f64, yaw_offset: f64, offsets: Vec<f64>) -> EpisodeSpec {
    let map = &world.map;
    let (sl, ss) = lane_at(map, from, heading);
    let (gl, gs) = lane_at(map, to, heading);
    let route = RoutePlanner::new(map).plan((sl, ss), (gl, gs), 2.0).expect("route");
    let w0 = route.waypoints[0].clone();
    let wn = route.waypoints.last().unwrap().clone();
    EpisodeSpec {
        map: map.name.clone(),
        seed: 0,
        start: Pose { x: w0.x, y: w0.y, yaw_rad: w0.heading_rad + yaw_offset },
        start_lane: sl,
        start_s_m: ss,
        goal: Pose { x: wn.x, y: wn.y, yaw_rad: wn.heading_rad },
        goal_lane: gl,
        goal_s_m: gs,
        light_offsets_s: if offsets.is_empty() { vec![0.0; map.controllers().len()] } else { offsets },
        d_min_m: 0.0,
        d_max_m: route.length_m() + 1.0,
        route,
        traffic_seed: None,
    }
}

fn world(spec: MapSpec, obstacles: Vec<Obstacle>) -> Arc<World> {
    Arc::new(World::new(spec, obstacles).expect("world builds"))
}

struct Run {
    env: Env,
    obs: Vec<f32>,
    q: Vec<f32>,
}

impl Run {
    fn new(world: &Arc<World>, cfg: EnvConfig, ep: EpisodeSpec) -> Run {
        let mut env = Env::new(world.clone(), cfg).unwrap();
        let mut obs = vec![0.0; env.obs_dim()];
        env.reset(ep, &mut obs).unwrap();
        Run { env, obs, q: vec![0.0; N_QUANTITIES] }
    }

    fn step(&mut self, steer: f32, throttle: f32, brake: f32) -> Option<TerminationReason> {
        self.env.step(Action { steer, throttle, brake }, &mut self.obs, &mut self.q).unwrap()
    }

    fn q(&self, k: Q) -> f32 {
        self.q[k as usize]
    }
}

/// Holds about `v` m/s with a proportional throttle.
fn cruise(r: &Run, v: f64) -> f32 {
    (0.5 * (v - r.env.vehicle().state().speed_mps)).clamp(0.0, 1.0) as f32
}

#[test]
fn crossing_a_broken_line_is_one_invasion_and_the_centre_line_another() {
    // Two lanes per direction: eastbound lanes at y = -1.75 (inner) and
    // y = -5.25 (outer). Start in the outer lane angled 4 degrees left.
    let w = world(test_maps::straight_road(400.0, 2), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -5.25), Vec2::new(380.0, -5.25), 0.0, 4f64.to_radians(), vec![]);
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut total = 0.0;
    let mut opposite_seen = false;
    for _ in 0..2000 {
        let thr = cruise(&r, 6.0);
        r.step(0.0, thr, 0.0);
        total += r.q(Q::LaneInvasions);
        let y = r.env.vehicle().state().position.y;
        if y < -1.75 + 0.5 && y > -3.5 + 0.1 {
            // In the inner eastbound lane: exactly the broken line crossed.
            assert_eq!(total, 1.0, "at y = {y}");
            assert_eq!(r.q(Q::OppositeLane), 0.0);
        }
        if y > 1.0 {
            opposite_seen |= r.q(Q::OppositeLane) == 1.0;
        }
        if y > 3.0 {
            break;
        }
    }
    assert_eq!(total, 2.0, "broken line + centre line");
    assert!(opposite_seen);
}

#[test]
fn driving_onto_the_sidewalk_counts_and_terminates_at_the_tolerance() {
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, -6f64.to_radians(), vec![]);
    let stage = StageParams { tolerances: Tolerances { sidewalk_steps: Some(14), ..Tolerances::NONE }, ..Default::default() };
    let cfg = EnvConfig { stage, ..Default::default() };
    let mut r = Run::new(&w, cfg, ep);
    let mut on = 0;
    let mut end = None;
    for _ in 0..2000 {
        let thr = cruise(&r, 4.0);
        end = r.step(0.0, thr, 0.0);
        if r.q(Q::Sidewalk) == 1.0 {
            on += 1;
            assert_eq!(r.q(Q::SidewalkSteps), on as f32, "counter rises by one a step");
        } else {
            assert_eq!(on, 0, "left the sidewalk before the tolerance");
        }
        if end.is_some() {
            break;
        }
    }
    assert_eq!(end, Some(TerminationReason::Sidewalk));
    assert_eq!(on, 14);
    // The solid edge line was crossed on the way.
    assert!(r.env.summary().unwrap().lane_invasions >= 1);
}

/// The four-way junction with lights: drive east through it, the light red
/// for the whole approach.
fn red_light_run(throttle_to: f64, stop: bool, steps: usize) -> (Run, Vec<f32>) {
    red_light_run_with(EnvConfig::default(), throttle_to, stop, steps)
}

fn red_light_run_with(cfg: EnvConfig, throttle_to: f64, stop: bool, steps: usize) -> (Run, Vec<f32>) {
    let o = NetOpts { lights: true, ..Default::default() };
    let w = world(test_maps::four_way(80.0, &o), vec![]);
    let map = &w.map;
    // The light governing the westward-arriving (eastbound) lane at x = -10.
    let (lane, _) = lane_at(map, Vec2::new(-20.0, -1.75), 0.0);
    let (light, _) = map.stop_on_lane(lane).expect("eastbound approach has a stop line");
    let ctrl = &map.controllers()[light.controller as usize];
    let mut offsets = vec![0.0; map.controllers().len()];
    // Red starts green + yellow into the group's phase; start 1 s into red.
    offsets[light.controller as usize] = ctrl.group_offsets_s[light.group as usize] + ctrl.timing.green_s + ctrl.timing.yellow_s + 1.0;
    let ep = episode(&w, Vec2::new(-40.0, -1.75), Vec2::new(40.0, -1.75), 0.0, 0.0, offsets);
    let mut r = Run::new(&w, cfg, ep);
    let mut violations = Vec::new();
    for _ in 0..steps {
        let d = r.q(Q::StopLineDistance) as f64;
        let (thr, brk) = if stop && d > 0.0 && d < 8.0 {
            (0.0, 1.0)
        } else {
            (cruise(&r, throttle_to), 0.0)
        };
        if r.step(0.0, thr, brk).is_some() {
            break;
        }
        violations.push(r.q(Q::RedViolation));
    }
    (r, violations)
}

#[test]
fn crossing_a_stop_line_on_red_is_one_violation() {
    let (r, v) = red_light_run(6.0, false, 400);
    assert_eq!(v.iter().filter(|&&x| x == 1.0).count(), 1);
    let s = &r.env;
    assert_eq!(s.red_violations, 1);
    assert_eq!(s.red_encounters, 1);
}

#[test]
fn a_red_light_tolerance_ends_the_training_episode_on_the_violation() {
    let mut cfg = EnvConfig::default();
    cfg.stage.tolerances.red_lights = Some(1);
    let (r, v) = red_light_run_with(cfg, 6.0, false, 400);
    // The violating step is the last: it ends the episode, so no value was pushed for it.
    assert!(v.iter().all(|&x| x == 0.0));
    assert_eq!(r.env.red_violations, 1);
    assert_eq!(r.env.done, Some(TerminationReason::RedLight));
    assert_eq!(r.q(Q::RedViolation), 1.0);
    // Stopping at the same light does not end it.
    let mut cfg = EnvConfig::default();
    cfg.stage.tolerances.red_lights = Some(1);
    let (r, _) = red_light_run_with(cfg, 6.0, true, 200);
    assert_eq!(r.env.done, None);
}

#[test]
fn stopping_at_red_is_an_encounter_without_violation_and_not_stuck() {
    let (r, v) = red_light_run(6.0, true, 200); // 10 s, within the 12 s of red left
    assert!(v.iter().all(|&x| x == 0.0));
    assert_eq!(r.env.red_encounters, 1);
    assert_eq!(r.env.red_violations, 0);
    assert_eq!(r.q(Q::InStopZone), 1.0);
    assert_eq!(r.q(Q::StuckSteps), 0.0, "waiting at red is not being stuck");
    assert_eq!(r.q(Q::LightState), 3.0);
}

/// Stops before the red light's line, waits for `go_on`, then drives on;
/// the steps at which `red_resume` was 1.
fn resume_run(go_on: f32) -> Vec<usize> {
    let o = NetOpts { lights: true, ..Default::default() };
    let w = world(test_maps::four_way(80.0, &o), vec![]);
    let map = &w.map;
    let (lane, _) = lane_at(map, Vec2::new(-20.0, -1.75), 0.0);
    let (light, _) = map.stop_on_lane(lane).expect("eastbound approach has a stop line");
    let ctrl = &map.controllers()[light.controller as usize];
    let mut offsets = vec![0.0; map.controllers().len()];
    offsets[light.controller as usize] = ctrl.group_offsets_s[light.group as usize] + ctrl.timing.green_s + ctrl.timing.yellow_s + 1.0;
    let ep = episode(&w, Vec2::new(-40.0, -1.75), Vec2::new(40.0, -1.75), 0.0, 0.0, offsets);
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut going = false;
    let mut resumed = Vec::new();
    for t in 0..2000 {
        let d = r.q(Q::StopLineDistance) as f64;
        going |= r.q(Q::LightState) == go_on && r.q(Q::Speed) < 0.1;
        let (thr, brk) = if !going && d > 0.0 && d < 8.0 { (0.0, 1.0) } else { (cruise(&r, 6.0), 0.0) };
        let end = r.step(0.0, thr, brk);
        if r.q(Q::RedResume) == 1.0 {
            resumed.push(t);
        }
        if end.is_some() {
            break;
        }
    }
    assert_eq!(r.env.done, Some(TerminationReason::Goal), "drove through the junction to the goal");
    assert_eq!(r.env.red_violations, 0);
    assert_eq!(r.env.red_encounters, 1);
    resumed
}

#[test]
fn crossing_on_green_after_a_red_is_a_resumption_and_on_yellow_is_not() {
    assert_eq!(resume_run(1.0).len(), 1, "stopped at red, went on green");
    // Waiting through green and going on yellow crosses on yellow: no resumption.
    assert_eq!(resume_run(2.0).len(), 0, "stopped at red, went on yellow");
}

#[test]
fn goal_is_reached_within_three_metres() {
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(60.0, -1.75), 0.0, 0.0, vec![]);
    let d0 = ep.route.length_m();
    let goal = Vec2::new(ep.goal.x, ep.goal.y);
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut end = None;
    let mut prev_remaining = d0;
    for _ in 0..1000 {
        let thr = cruise(&r, 5.0);
        end = r.step(0.0, thr, 0.0);
        let rem = r.q(Q::RouteRemaining) as f64;
        assert!((r.q(Q::Progress) as f64 - (prev_remaining - rem)).abs() < 1e-3);
        prev_remaining = rem;
        if end.is_some() {
            break;
        }
    }
    assert_eq!(end, Some(TerminationReason::Goal));
    let p = r.env.vehicle().state().position;
    assert!((p - goal).norm() <= 3.0);
    let s = r.env.summary().unwrap();
    assert!(s.success && s.route_completion > 0.9 && (s.d0_m - d0).abs() < 1e-9);
    assert_eq!(s.lane_invasions, 0);
}

#[test]
fn collision_with_an_obstacle_on_the_sidewalk() {
    let pole = Obstacle { shape: ObstacleShape::Circle { center: [60.0, -5.0], radius_m: 0.3 }, height_m: 5.0, class: ObstacleClass::Pole };
    let curb = Obstacle {
        shape: ObstacleShape::Box { center: [100.0, -3.6], half_length_m: 90.0, half_width_m: 0.1, yaw_rad: 0.0 },
        height_m: 0.15,
        class: ObstacleClass::Curb,
    };
    let w = world(test_maps::straight_road(200.0, 1), vec![pole, curb]);
    // Aim at the pole: from (20, -1.75) to (60, -5) is about -4.6 degrees.
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(180.0, -1.75), 0.0, (-3.25f64).atan2(40.0), vec![]);
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut end = None;
    for _ in 0..1000 {
        let thr = cruise(&r, 5.0);
        end = r.step(0.0, thr, 0.0);
        if end.is_some() {
            break;
        }
    }
    assert_eq!(end, Some(TerminationReason::Collision), "the curb is too low to collide, the pole is not");
    assert_eq!(r.q(Q::Collision), 1.0);
    let x = r.env.vehicle().state().position.x;
    assert!(x > 50.0 && x < 60.0, "hit at x = {x}");
}

#[test]
fn eval_mode_stuck_after_600_steps_and_timeout_truncates() {
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, 0.0, vec![]);
    let cfg = EnvConfig { mode: Mode::Eval, ..Default::default() };
    let mut r = Run::new(&w, cfg, ep.clone());
    let mut n = 0;
    let end = loop {
        n += 1;
        if let Some(e) = r.step(0.0, 0.0, 1.0) {
            break e;
        }
    };
    assert_eq!((end, n), (TerminationReason::Stuck, 600));

    let cfg = EnvConfig { mode: Mode::Eval, max_steps: 50, ..Default::default() };
    let mut r = Run::new(&w, cfg, ep);
    let mut n = 0;
    let end = loop {
        n += 1;
        if let Some(e) = r.step(0.0, 0.0, 1.0) {
            break e;
        }
    };
    assert_eq!((end, n), (TerminationReason::Timeout, 50));
    assert!(end.is_truncation());
    assert!(r.env.step(Action::default(), &mut r.obs, &mut r.q).is_err(), "stepping a finished episode is an error");
}

#[test]
fn off_route_counts_after_patience_and_at_once_beyond_one_and_a_half_lanes() {
    let w = world(test_maps::straight_road(400.0, 2), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -5.25), Vec2::new(380.0, -5.25), 0.0, 3f64.to_radians(), vec![]);
    let mut stage = StageParams::default();
    stage.off_route.patience_steps = 10;
    stage.off_route.margin_m = 0.5;
    let cfg = EnvConfig { stage, ..Default::default() };
    let mut r = Run::new(&w, cfg, ep);
    let mut first_excess = None;
    let mut first_off = None;
    for k in 0..3000 {
        let thr = cruise(&r, 5.0);
        r.step(0.0, thr, 0.0);
        let dev = r.q(Q::LateralDeviation).abs() as f64;
        let width = r.q(Q::LaneWidth) as f64;
        if first_excess.is_none() && dev > 0.5 * width + 0.5 {
            first_excess = Some(k);
        }
        if first_off.is_none() && r.q(Q::OffRoute) == 1.0 {
            first_off = Some(k);
        }
        if dev > 1.5 * width {
            assert_eq!(r.q(Q::OffRoute), 1.0);
            break;
        }
    }
    assert_eq!(first_off.unwrap() - first_excess.unwrap(), 10, "patience of 10 steps");
}

#[test]
fn observation_layout_is_filled() {
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, 0.0, vec![]);
    let r = Run::new(&w, EnvConfig::default(), ep);
    let o = &r.obs;
    assert_eq!(o.len(), 99);
    // First waypoint ahead on a straight eastbound lane: x > 0, y = 0.
    assert!(o[off::WAYPOINTS] > 0.0 && o[off::WAYPOINTS + 1].abs() < 1e-6);
    assert!((o[off::WAYPOINTS + 2] - o[off::WAYPOINTS] - 2.0 / 20.0).abs() < 1e-5, "2 m spacing over 20 m");
    assert!((o[off::ALIGN] - 1.0).abs() < 1e-6);
    assert!((o[off::GOAL_DIST] as f64 - 130.0 / 150.0).abs() < 0.01);
    assert_eq!(&o[off::RED..off::STOP_ZONE + 1], &[0.0, 0.0, 0.0, 1.0, 0.0], "no light on this road");
    assert!(o[off::LIDAR..].iter().all(|&b| b == 1.0), "no obstacles");
}

#[test]
fn lane_offset_and_heading_error_follow_a_known_displacement_and_yaw_in_both_directions() {
    // Two-way road, one lane per direction: eastbound centreline y = -1.75,
    // westbound y = +1.75. The route runs along the lane, so on the lane the
    // lane-centred values equal the route's, signs included (left positive).
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let yaw = 5f64.to_radians();
    for (from, to, heading, left) in [
        (Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, Vec2::new(0.0, 1.0)),
        (Vec2::new(180.0, 1.75), Vec2::new(50.0, 1.75), std::f64::consts::PI, Vec2::new(0.0, -1.0)),
    ] {
        let mut ep = episode(&w, from, to, heading, yaw, vec![]);
        // 0.8 m to the left of the direction of travel.
        ep.start.x += 0.8 * left.x;
        ep.start.y += 0.8 * left.y;
        let mut r = Run::new(&w, EnvConfig::default(), ep);
        assert!(r.step(0.0, 0.0, 0.0).is_none());
        let ctx = format!("heading {heading}");
        assert!((r.q(Q::LaneOffset) - 0.8).abs() < 1e-4, "{ctx}: {}", r.q(Q::LaneOffset));
        assert!((r.q(Q::LaneHeadingError) as f64 - yaw).abs() < 1e-5, "{ctx}: {}", r.q(Q::LaneHeadingError));
        assert!((r.q(Q::LateralDeviation) - r.q(Q::LaneOffset)).abs() < 1e-4, "{ctx}");
        assert!((r.q(Q::HeadingError) - r.q(Q::LaneHeadingError)).abs() < 1e-5, "{ctx}");
    }
    // Turned the other way and displaced to the right: both negative.
    let mut ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, -0.2, vec![]);
    ep.start.y -= 1.2;
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    r.step(0.0, 0.0, 0.0);
    assert!((r.q(Q::LaneOffset) + 1.2).abs() < 1e-4 && (r.q(Q::LaneHeadingError) + 0.2).abs() < 1e-5);
}

#[test]
fn lane_values_are_measured_against_the_lane_not_the_route() {
    // Route on the eastbound lane, car standing on the centre of the
    // westbound lane facing east: 3.5 m off the route but centred on the
    // (oncoming) lane it is on, whose direction is opposite to its heading.
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let mut ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, 0.0, vec![]);
    ep.start.y = 1.75;
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    r.step(0.0, 0.0, 0.0);
    assert!((r.q(Q::LateralDeviation) - 3.5).abs() < 1e-4);
    assert!(r.q(Q::LaneOffset).abs() < 1e-4, "{}", r.q(Q::LaneOffset));
    assert!((r.q(Q::LaneHeadingError).abs() as f64 - std::f64::consts::PI).abs() < 1e-5);
    assert_eq!(r.q(Q::OppositeLane), 1.0);
}

#[test]
fn lane_offset_keeps_growing_off_the_road_and_ends_the_episode_beyond_the_departure_limit() {
    // Eastbound at -6 degrees with no steering: the centre crosses the lane
    // edge (t = -1.75) onto the sidewalk, off every driving lane. The offset
    // is then measured from the lane it left, so it decreases smoothly
    // through the edge, and the episode ends the step |offset| passes 3 m.
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, -6f64.to_radians(), vec![]);
    for mode in [Mode::Train, Mode::Eval] {
        let cfg = EnvConfig { mode, lane_departure_m: Some(3.0), ..Default::default() };
        let mut r = Run::new(&w, cfg, ep.clone());
        let mut prev = 0.0f32;
        let mut off_lane_steps = 0;
        let mut end = None;
        for k in 0..2000 {
            let thr = cruise(&r, 4.0);
            end = r.step(0.0, thr, 0.0);
            let d = r.q(Q::LaneOffset);
            assert!(d.is_finite() && r.q(Q::LaneHeadingError).is_finite());
            if k > 5 {
                assert!(d <= prev + 1e-4, "{mode:?} step {k}: offset {d} after {prev}");
                assert!(d - prev > -0.5, "{mode:?} step {k}: offset jumps from {prev} to {d}");
            }
            // Heading is constant (no steering): -6 degrees from the lane on
            // and off it.
            assert!((r.q(Q::LaneHeadingError) as f64 + 6f64.to_radians()).abs() < 1e-3, "{mode:?} step {k}");
            off_lane_steps += (d < -1.75) as u32;
            if end.is_some() {
                break;
            }
            assert!(d >= -3.0, "{mode:?}: still running at offset {d}");
            prev = d;
        }
        assert_eq!(end, Some(TerminationReason::LaneDeparture), "{mode:?}");
        assert!(r.q(Q::LaneOffset) < -3.0 && prev >= -3.0, "{mode:?}: {} after {prev}", r.q(Q::LaneOffset));
        assert!(off_lane_steps > 5, "{mode:?}: the offset was measured off the lane for a while");
        assert_eq!(r.q(Q::Sidewalk), 1.0, "{mode:?}: ended on the sidewalk");
    }
    // Without the criterion the same drive is not ended by it.
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    for _ in 0..400 {
        let thr = cruise(&r, 4.0);
        assert_ne!(r.step(0.0, thr, 0.0), Some(TerminationReason::LaneDeparture));
    }
}

#[test]
fn overspeed_ends_the_episode_when_configured() {
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, 0.0, vec![]);
    for mode in [Mode::Train, Mode::Eval] {
        let cfg = EnvConfig { mode, overspeed_mps: Some(3.0), ..Default::default() };
        let mut r = Run::new(&w, cfg, ep.clone());
        let mut prev_speed = 0.0;
        let end = loop {
            if let Some(e) = r.step(0.0, 1.0, 0.0) {
                break e;
            }
            prev_speed = r.q(Q::Speed);
            assert!(prev_speed <= 3.0);
        };
        assert_eq!(end, TerminationReason::Overspeed, "{mode:?}");
        assert!(r.q(Q::Speed) > 3.0 && prev_speed <= 3.0);
        assert_eq!(r.env.summary().unwrap().reason, TerminationReason::Overspeed);
    }
}

#[test]
fn off_the_road_the_offset_is_from_the_lane_left_not_from_the_route() {
    // Two lanes per direction: the route follows the inner eastbound lane
    // (y = -1.75); the car starts on the outer one (y = -5.25) and drifts
    // right off the road. Off every lane the offset stays measured from the
    // outer lane it left, 3.5 m closer than the route's deviation.
    let w = world(test_maps::straight_road(400.0, 2), vec![]);
    let mut ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, -6f64.to_radians(), vec![]);
    ep.start.y = -5.25;
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut off_lane = 0;
    for _ in 0..400 {
        let thr = cruise(&r, 4.0);
        r.step(0.0, thr, 0.0);
        let y = r.env.vehicle().state().position.y;
        if y < -7.0 - 0.05 {
            off_lane += 1;
            assert!((r.q(Q::LaneOffset) as f64 - (y + 5.25)).abs() < 1e-3, "at y = {y}: {}", r.q(Q::LaneOffset));
            assert!((r.q(Q::LaneOffset) - r.q(Q::LateralDeviation) - 3.5).abs() < 1e-3);
        }
        if y < -10.0 {
            break;
        }
    }
    assert!(off_lane > 10, "{off_lane} steps off the road");
}

#[test]
fn driving_into_an_npc_ends_as_a_vehicle_collision_after_closing_in() {
    // An NPC crawling (desired speed 0.5 m/s) 60 m ahead in the ego's lane;
    // the ego at full throttle runs into it.
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig::default();
    cfg.traffic.vehicles_per_km = 1.0;
    cfg.traffic.idm.desired_speed_mps = Some(0.5);
    let mut r = Run::new(&w, cfg, ep);
    assert!(r.env.traffic().n_vehicles() >= 1);
    let (lane, s) = {
        let map = &w.map;
        let (l, s) = lane_at(map, Vec2::new(80.0, -1.75), 0.0);
        (l, s)
    };
    let n = r.env.traffic().n_vehicles();
    let t = r.env.traffic_mut();
    t.place(&w.map, 0, lane, s, 0.0);
    // The others far away on the other lane, behind the ego.
    let other = lane_at(&w.map, Vec2::new(10.0, 1.75), std::f64::consts::PI).0;
    for i in 1..n {
        t.place(&w.map, i, other, w.map.lane(other).length() - 5.0 - 10.0 * i as f64, 0.0);
    }
    let mut last_gap = f32::INFINITY;
    let mut saw_ttc = false;
    let mut reason = None;
    for _ in 0..600 {
        reason = r.step(0.0, 1.0, 0.0);
        if reason.is_some() {
            break;
        }
        let gap = r.q(Q::AgentAheadDistance);
        assert!(gap >= 0.0, "the NPC is ahead on the route");
        assert!(gap <= last_gap + 0.1, "closing in: {gap} after {last_gap}");
        last_gap = gap;
        if r.q(Q::AgentClosingSpeed) > 0.5 {
            let ttc = r.q(Q::TimeToCollision);
            assert!((ttc - gap / r.q(Q::AgentClosingSpeed)).abs() < 1e-3 * ttc.max(1.0));
            saw_ttc = true;
        }
        assert_eq!(r.q(Q::CollisionKind), 0.0);
    }
    assert_eq!(reason, Some(TerminationReason::Collision));
    assert!(saw_ttc);
    assert_eq!(r.q(Q::CollisionKind), CollisionKind::Vehicle as u8 as f32);
    let s = r.env.summary().unwrap();
    assert_eq!(s.collision_kind, Some(CollisionKind::Vehicle));
    assert!(last_gap < 2.0, "it touched after a small gap, not from afar ({last_gap})");
}

#[test]
fn hitting_a_static_obstacle_is_a_static_collision_and_no_agent_is_ahead() {
    // A wall beside the road (obstacles never stand on driving lanes); the
    // ego steers into it.
    let w = world(test_maps::straight_road(400.0, 1), vec![Obstacle {
        shape: ObstacleShape::Box { center: [70.0, -8.0], half_length_m: 50.0, half_width_m: 1.0, yaw_rad: 0.0 },
        height_m: 2.0,
        class: ObstacleClass::Wall,
    }]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, 0.0, vec![]);
    let mut r = Run::new(&w, EnvConfig::default(), ep);
    let mut reason = None;
    for _ in 0..600 {
        reason = r.step(-0.15, 0.6, 0.0);
        assert_eq!((r.q(Q::AgentAheadDistance), r.q(Q::AgentClosingSpeed), r.q(Q::TimeToCollision)), (-1.0, 0.0, -1.0));
        if reason.is_some() {
            break;
        }
    }
    assert_eq!(reason, Some(TerminationReason::Collision));
    assert_eq!(r.q(Q::CollisionKind), CollisionKind::Static as u8 as f32);
    assert_eq!(r.env.summary().unwrap().collision_kind, Some(CollisionKind::Static));
}

#[test]
fn the_stop_line_option_shows_the_distance_to_the_line_where_the_paper_value_reads_zero() {
    let mut cfg = EnvConfig::default();
    cfg.observation.stop_line_distance = true;
    let (mut r, _) = red_light_run_with(cfg, 6.0, false, 1);
    assert_eq!(r.obs.len(), 100, "one rule value more than the paper's 99");
    let (mut inside_trigger, mut checked) = (0, 0);
    for _ in 0..400 {
        let d = r.q(Q::StopLineDistance) as f64;
        if (0.0..50.0).contains(&d) {
            assert!((r.obs[off::STOP_LINE] as f64 - d / 50.0).abs() < 1e-4, "stop line value at {d} m");
            checked += 1;
            if r.obs[off::LIGHT_DIST] == 0.0 && d > 0.5 {
                inside_trigger += 1;
            }
        }
        if r.step(0.0, cruise(&r, 6.0), 0.0).is_some() {
            break;
        }
    }
    assert!(checked > 50, "the approach was observed ({checked} steps)");
    assert!(inside_trigger > 5, "the paper's light distance is 0 while the stop line is still metres away");
    // The LiDAR moved one place on: still all free on this empty map.
    assert!(r.obs[crate::layout::lidar_offset(r.env.config().observation)..].iter().all(|&b| b == 1.0));
    assert_eq!(r.obs.len() - crate::layout::lidar_offset(r.env.config().observation), 64);
}

#[test]
fn without_a_light_ahead_the_stop_line_value_is_one() {
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(150.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig::default();
    cfg.observation.stop_line_distance = true;
    let r = Run::new(&w, cfg, ep);
    assert_eq!(r.obs[off::STOP_LINE], 1.0);
}

#[test]
fn a_waypoint_lookahead_keeps_the_angle_small_while_the_next_waypoint_swings() {
    // On a straight lane, 0.5 m left of the centre: the next 2 m waypoint
    // passes beside the car, so its angle swings up to 90 degrees; a point
    // 5 m ahead stays within atan(0.5 / 3) of straight ahead.
    let w = world(test_maps::straight_road(200.0, 1), vec![]);
    let run = |lookahead: f64| {
        let ep = episode(&w, Vec2::new(20.0, -1.25), Vec2::new(150.0, -1.25), 0.0, 0.0, vec![]);
        let mut ep2 = ep.clone();
        ep2.start.y -= 0.5; // start beside the route, parallel to it
        let cfg = EnvConfig { waypoint_lookahead_m: lookahead, ..EnvConfig::default() };
        let mut r = Run::new(&w, cfg, ep2);
        let mut worst: f64 = 0.0;
        for _ in 0..60 {
            r.step(0.0, cruise(&r, 4.0), 0.0);
            worst = worst.max((r.q(Q::WaypointAngle) as f64).abs());
        }
        worst
    };
    let next = run(0.0);
    let ahead = run(5.0);
    assert!(next > 0.5, "the paper's next waypoint swings ({next} rad)");
    assert!(ahead < (0.5f64 / 2.9).atan() + 0.02, "5 m ahead stays small ({ahead} rad)");
}

#[test]
fn a_waypoint_lookahead_outside_its_range_is_refused_by_name() {
    for bad in [-1.0, f64::NAN, 80.0] {
        let cfg = EnvConfig { waypoint_lookahead_m: bad, ..EnvConfig::default() };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("waypoint_lookahead_m"), "{err}");
    }
}

/// The autopilot behind a vehicle stalled 40 s on its route, in evaluation
/// mode with a 200-step (10 s) stuck criterion; `queue_gap_m` as given.
fn wait_behind_a_stall(queue_gap_m: f64) -> (Option<TerminationReason>, u32) {
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(250.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig { mode: Mode::Eval, eval_stuck_steps: 200, queue_gap_m, ..Default::default() };
    cfg.traffic.stalled_probability = 1.0;
    cfg.traffic.stalled_duration_s = [40.0, 40.0];
    let mut r = Run::new(&w, cfg, ep);
    assert_eq!(r.env.traffic().n_vehicles(), 1, "the stalled vehicle alone");
    let mut stopped_steps = 0;
    for _ in 0..5000 {
        let a = crate::agents::autopilot_action(&r.env.autopilot_view().unwrap(), &Default::default());
        let reason = r.env.step(a, &mut r.obs, &mut r.q).unwrap();
        stopped_steps += (r.q(Q::Speed) < 0.15) as u32;
        if reason.is_some() {
            return (reason, stopped_steps);
        }
    }
    (None, stopped_steps)
}

#[test]
fn waiting_behind_a_stalled_vehicle_is_not_stuck_in_evaluation() {
    let (reason, stopped) = wait_behind_a_stall(8.0);
    assert_eq!(reason, Some(TerminationReason::Goal));
    // It waited far longer than the stuck criterion's 200 steps.
    assert!(stopped > 300, "stopped {stopped} steps");
    // With a queue gap below the autopilot's 3 m following gap the wait
    // counts, and the episode ends as stuck.
    let (reason, _) = wait_behind_a_stall(1.0);
    assert_eq!(reason, Some(TerminationReason::Stuck));
}

#[test]
fn hitting_a_parked_vehicle_is_a_static_collision() {
    // A parking lane along the eastbound lane's kerb (the eastbound lane
    // is at y = -1.75, 3.5 m wide: the parking lane's centre at -4.75).
    use crate::map::{LaneSpec, LaneType};
    let o = NetOpts { lights: false, sidewalks: false, ..Default::default() };
    let mut spec = test_maps::network("kerb", &[Vec2::new(0.0, 0.0), Vec2::new(400.0, 0.0)], &[(0, 1)], &o);
    let line = test_maps::subdivide(Vec2::new(0.0, -4.75), Vec2::new(400.0, -4.75), 5.0);
    spec.lanes.push(LaneSpec::plain(900, -9, LaneType::Parking, line, 2.5, 13.9));
    let w = world(spec, vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig::default();
    cfg.traffic.parked_per_km = 40.0;
    let mut r = Run::new(&w, cfg, ep);
    let parked = r.env.traffic().parked_bodies().len();
    assert!(parked >= 10, "{parked} parked");
    // Veer right into the parking lane, then drive along it.
    let mut reason = None;
    for k in 0..2000 {
        let st = *r.env.vehicle().state();
        let steer = if k < 60 && st.position.y > -4.5 { -0.15 } else { (-2.0 * st.yaw_rad - 0.5 * (st.position.y + 4.75)).clamp(-1.0, 1.0) as f32 };
        reason = r.step(steer, cruise(&r, 4.0), 0.0);
        if reason.is_some() {
            break;
        }
    }
    assert_eq!(reason, Some(TerminationReason::Collision));
    assert_eq!(r.env.summary().unwrap().collision_kind, Some(CollisionKind::Static));
    assert!(r.env.vehicle().state().position.y < -3.0, "it hit the kerb side");
}

#[test]
fn hitting_a_pedestrian_is_a_pedestrian_collision_and_the_autopilot_stops_before_one() {
    // A pedestrian crossing the ego's lane 60 m ahead, standing still there
    // (speed 0 keeps it on the lane).
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(380.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig::default();
    cfg.traffic.pedestrians_per_km = 1.3;
    let place = |r: &mut Run| {
        assert_eq!(r.env.traffic().n_pedestrians(), 1);
        r.env.traffic_mut().place_crossing_pedestrian(0, Vec2::new(80.0, -1.75), Vec2::new(80.0, 4.5), 0.0);
    };
    let mut r = Run::new(&w, cfg.clone(), ep.clone());
    place(&mut r);
    let mut reason = None;
    for _ in 0..600 {
        reason = r.step(0.0, 1.0, 0.0);
        if reason.is_some() {
            break;
        }
    }
    assert_eq!(reason, Some(TerminationReason::Collision));
    assert_eq!(r.q(Q::CollisionKind), CollisionKind::Pedestrian as u8 as f32);
    assert_eq!(r.env.summary().unwrap().collision_kind, Some(CollisionKind::Pedestrian));

    let mut r = Run::new(&w, cfg, ep);
    place(&mut r);
    let mut min_gap = f32::INFINITY;
    for _ in 0..400 {
        let a = crate::agents::autopilot_action(&r.env.autopilot_view().unwrap(), &crate::agents::AutopilotParams::default());
        assert_eq!(r.env.step(a, &mut r.obs, &mut r.q).unwrap(), None);
        min_gap = min_gap.min(r.q(Q::AgentAheadDistance));
    }
    assert!(r.env.vehicle().state().speed_mps < 0.05, "waits before the pedestrian");
    assert!((0.5..5.0).contains(&min_gap), "stopped {min_gap} m before it");
}

#[test]
fn a_stage_sets_its_own_traffic_densities_until_the_next_stage() {
    // A traffic curriculum: the table gives 2 vehicles and 5 pedestrians
    // per km; the stage raises vehicles and adds parked cars and jaywalking,
    // and the next stage (no overrides) falls back to the table.
    let w = world(test_maps::straight_road(2000.0, 1), vec![]);
    let mut cfg = EnvConfig::default();
    cfg.traffic.vehicles_per_km = 2.0;
    cfg.traffic.pedestrians_per_km = 5.0;
    cfg.stage.vehicles_per_km = Some(6.0);
    cfg.stage.parked_per_km = Some(10.0);
    cfg.stage.jaywalk_per_min = Some(0.5);
    cfg.stage.stalled_probability = Some(1.0);
    let mut env = Env::new(w, cfg.clone()).unwrap();
    let t = *env.traffic().config();
    assert_eq!((t.vehicles_per_km, t.parked_per_km, t.jaywalk_per_min, t.stalled_probability), (6.0, 10.0, 0.5, 1.0));
    assert_eq!(t.pedestrians_per_km, 5.0, "a key the stage leaves out is the table's");
    let at_stage = env.vehicle_count();
    assert!(at_stage > 0);
    env.set_stage(StageParams { vehicles_per_km: None, parked_per_km: None, jaywalk_per_min: None,
                                stalled_probability: None, ..cfg.stage }).unwrap();
    assert_eq!(*env.traffic().config(), cfg.traffic, "without overrides the stage runs the table's traffic");
    assert_eq!(env.vehicle_count() * 3, at_stage, "a third of the density, a third of the vehicles");

    // Bad overrides name the stage's key, whether set at start or later.
    for (stage, key) in [
        (StageParams { pedestrians_per_km: Some(-1.0), ..cfg.stage }, "stage.pedestrians_per_km"),
        (StageParams { stalled_probability: Some(1.5), ..cfg.stage }, "stage.stalled_probability"),
        (StageParams { parked_per_km: Some(f64::NAN), ..cfg.stage }, "stage.parked_per_km"),
        (StageParams { jaywalk_per_min: Some(1e6), ..cfg.stage }, "stage.jaywalk_per_min"),
    ] {
        let e = env.set_stage(stage).unwrap_err().to_string();
        assert!(e.contains(key), "{key}: {e}");
    }
    assert_eq!(env.traffic().config().pedestrians_per_km, 5.0, "a refused stage changes nothing");
}

/// A body of `kind` at `center` heading along `dir` at `speed_mps`.
fn body(kind: crate::traffic::AgentKind, center: Vec2, dir: Vec2, speed_mps: f64) -> crate::traffic::AgentBody {
    let (hl, hw) = if kind == crate::traffic::AgentKind::Pedestrian { (0.3, 0.3) } else { (2.3, 1.05) };
    crate::traffic::AgentBody { kind, center, yaw_rad: dir.y.atan2(dir.x), dir, half_length_m: hl, half_width_m: hw, height_m: 1.5, speed_mps }
}

#[test]
fn fault_goes_to_whoever_drives_into_the_other() {
    use crate::traffic::AgentKind::{Pedestrian, Vehicle};
    let (x, y) = (Vec2::new(1.0, 0.0), Vec2::new(0.0, 1.0));
    let ego = Vec2::zeros();
    // A stopped ego rear-ended: the NPC's fault.
    assert!(!ego_caused(ego, Vec2::zeros(), 1.05, 0.0, false, &body(Vehicle, Vec2::new(-4.5, 0.0), x, 3.0)));
    // Even out of its lane, a standing ego hit is not at fault.
    assert!(!ego_caused(ego, Vec2::zeros(), 1.05, 0.0, true, &body(Vehicle, Vec2::new(-4.5, 0.0), x, 3.0)));
    // The ego running into a slower or stopped NPC ahead: the ego's.
    assert!(ego_caused(ego, x * 8.0, 1.05, 0.0, false, &body(Vehicle, Vec2::new(4.5, 0.0), x, 2.0)));
    assert!(ego_caused(ego, x * 8.0, 1.05, 0.0, false, &body(Vehicle, Vec2::new(4.5, 0.0), x, 0.0)));
    // A faster NPC from behind into a slow ego in its lane: the NPC's.
    assert!(!ego_caused(ego, x * 2.0, 1.05, 0.0, false, &body(Vehicle, Vec2::new(-4.5, 0.0), x, 9.0)));
    // An NPC cutting in from the side into an ego keeping its lane: the NPC's;
    // the ego swerving into one alongside: the ego's (it closes the gap).
    assert!(!ego_caused(ego, x * 8.0, 1.05, 0.0, false, &body(Vehicle, Vec2::new(0.5, -2.2), (x * 8.0 + y * 1.0).normalize(), 8.0)));
    assert!(ego_caused(ego, (x * 8.0 - y * 1.0).normalize() * 8.0, 1.05, 0.0, false, &body(Vehicle, Vec2::new(0.5, -2.2), x, 8.0)));
    // Out of its lane and moving, the ego answers for what it meets there.
    assert!(ego_caused(ego, x * 8.0, 1.05, 0.0, true, &body(Vehicle, Vec2::new(-1.0, -2.1), x, 9.0)));
    // A pedestrian walking into the side of a passing ego: not the ego's; one
    // ahead on its path: the ego's.
    assert!(!ego_caused(ego, x * 5.0, 1.05, 0.0, false, &body(Pedestrian, Vec2::new(0.0, 1.4), -y, 1.4)));
    assert!(ego_caused(ego, x * 5.0, 1.05, 0.0, false, &body(Pedestrian, Vec2::new(2.5, 0.5), y, 1.4)));
}

#[test]
fn the_static_lidar_is_the_observation_with_the_other_road_users_taken_out() {
    // A vehicle stalled on the route 40 m ahead: the forward bins see it as
    // the car closes in; the static scan of the same pose does not.
    let w = world(test_maps::straight_road(400.0, 1), vec![]);
    let ep = episode(&w, Vec2::new(20.0, -1.75), Vec2::new(250.0, -1.75), 0.0, 0.0, vec![]);
    let mut cfg = EnvConfig { mode: Mode::Eval, ..Default::default() };
    cfg.traffic.stalled_probability = 1.0;
    cfg.traffic.stalled_ahead_m = [40.0, 40.0];
    cfg.traffic.stalled_duration_s = [60.0, 60.0];
    let mut r = Run::new(&w, cfg, ep);
    let off = crate::layout::lidar_offset(r.env.config().observation);
    let mut empty = vec![0.0f32; 64];
    let mut nearer = 0;
    for _ in 0..150 {
        let v = cruise(&r, 4.0);
        assert_eq!(r.step(0.0, v, 0.0), None, "short of the stalled vehicle");
        r.env.static_lidar(&mut empty).unwrap();
        let seen = &r.obs[off..off + 64];
        assert!(seen.iter().zip(&empty).all(|(s, e)| s <= e), "the agent only shortens bins");
        // Nothing else on this straight road within 30 m ahead: free bins.
        assert!(empty[24..40].iter().all(|&e| e == 1.0), "{empty:?}");
        nearer += seen.iter().zip(&empty).filter(|(s, e)| s < e).count();
    }
    assert!(nearer > 0, "the stalled vehicle showed up in the scan");
    assert!(r.env.static_lidar(&mut [0.0; 63]).is_err(), "a buffer of the wrong size is refused");
}
