use std::sync::Arc;

use super::*;
use crate::map::Map;
use crate::test_maps::{self, NetOpts};

const HL: f64 = 2.4;
const HW: f64 = 1.05;

fn far_ego() -> EgoState<'static> {
    EgoState { center: Vec2::new(1e5, 1e5), yaw_rad: 0.0, half_length_m: HL, half_width_m: HW, speed_mps: 0.0, hits: &[] }
}

const NO_ROUTE: EgoRoute<'static> = EgoRoute { route: None, s_m: 0.0 };

fn traffic(map: &Map, n: usize, seed: u64, cfg: TrafficConfig) -> Traffic {
    let mut t = Traffic::new(cfg, HL, HW).unwrap();
    let tables = Arc::new(TrafficTables::build(map, HL, HW));
    t.reset(map, Some(tables), n, seed, &far_ego(), &NO_ROUTE);
    t
}

/// The eastbound lane of a straight road (heading +x).
fn eastbound(map: &Map) -> LaneId {
    map.driving_lanes().find(|l| l.centerline.heading_at(1.0).abs() < 0.1).unwrap().id
}

#[test]
fn a_follower_stops_behind_a_stopped_ego_at_the_minimum_gap() {
    let map = Map::build(test_maps::straight_road(400.0, 1)).unwrap();
    let lane = eastbound(&map);
    let mut t = traffic(&map, 1, 1, TrafficConfig::default());
    t.place(&map, 0, lane, 20.0, 10.0);
    let l = map.lane(lane);
    let ego_s = 150.0;
    let mut hits = Vec::new();
    map.lanes_at(&l.centerline.point_at(ego_s), &mut hits);
    let ego = EgoState { center: l.centerline.point_at(ego_s), yaw_rad: 0.0, speed_mps: 0.0, hits: &hits, ..far_ego() };
    let mut min_gap = f64::INFINITY;
    for k in 0..1200 {
        t.step(&map, 0.05, 0.05 * k as f64, &[], &ego, &NO_ROUTE);
        let (_, s) = t.lane_position(0);
        min_gap = min_gap.min(ego_s - s - 2.0 * HL);
    }
    let (_, s) = t.lane_position(0);
    let gap = ego_s - s - 2.0 * HL;
    assert!(t.bodies()[0].speed_mps < 0.05, "stopped");
    // IDM at rest behind a stopped leader: the gap s0 = 2 m (the discrete
    // step may undershoot it by a few centimetres, never more).
    assert!((1.9..2.6).contains(&gap), "gap {gap}");
    assert!(min_gap >= 1.9, "never much closer than s0: {min_gap}");
}

#[test]
fn a_follower_settles_to_the_leaders_speed_at_an_idm_headway() {
    // Two NPCs; the leader's desired speed is the lane's, the follower
    // catches up and follows with a gap of about s0 + v T (the IDM's
    // equilibrium gap for a leader at its own desired speed is larger).
    let map = Map::build(test_maps::straight_road(2000.0, 1)).unwrap();
    let lane = eastbound(&map);
    let cfg = TrafficConfig { idm: IdmParams { desired_speed_mps: Some(8.0), ..Default::default() }, ..Default::default() };
    let mut t = traffic(&map, 2, 1, cfg);
    t.place(&map, 0, lane, 100.0, 8.0);
    t.place(&map, 1, lane, 20.0, 8.0);
    for k in 0..1500 {
        t.step(&map, 0.05, 0.05 * k as f64, &[], &far_ego(), &NO_ROUTE);
    }
    let gap = t.lane_position(0).1 - t.lane_position(1).1 - 2.0 * HL;
    // Both want 8 m/s: the follower closes in until s* = s0 + v T = 14 m
    // balances its free term; it never goes below that.
    assert!(gap > 14.0 && gap < 80.0, "gap {gap}");
    assert!((t.bodies()[1].speed_mps - 8.0).abs() < 0.5);
}

#[test]
fn an_npc_stops_at_a_red_light_and_goes_on_green() {
    let o = NetOpts { lanes_per_dir: 1, ..Default::default() };
    let map = Map::build(test_maps::four_way(120.0, &o)).unwrap();
    // An incoming lane with a stop line.
    let (lane, light, stop) = map
        .driving_lanes()
        .find_map(|l| map.stop_on_lane(l.id).map(|(lt, st)| (l.id, lt.clone(), *st)))
        .expect("a governed lane");
    let ctrl = map.controllers()[light.controller as usize].clone();
    // Offset such that the light has just turned red at t = 0.
    let timing = ctrl.timing;
    let mut offsets = vec![0.0; map.controllers().len()];
    offsets[light.controller as usize] = ctrl.group_offsets_s[light.group as usize] + timing.green_s + timing.yellow_s;
    let mut t = traffic(&map, 1, 1, TrafficConfig::default());
    t.place(&map, 0, lane, (stop.s - 60.0).max(1.0), 8.0);
    let mut crossed_at = None;
    for k in 0..800 {
        let time = 0.05 * (k + 1) as f64;
        t.step(&map, 0.05, time, &offsets, &far_ego(), &NO_ROUTE);
        let (l, s) = t.lane_position(0);
        let front_past = l != lane || s + HL > stop.s + 1e-9;
        let state = ctrl.state(light.group, time + offsets[light.controller as usize]);
        if front_past && crossed_at.is_none() {
            crossed_at = Some((time, state));
        }
    }
    let (time, state) = crossed_at.expect("it went on");
    assert_eq!(state, LightState::Green, "crossed at {time} s");
    assert!(time >= timing.red_s, "waited for the red ({} s): crossed at {time}", timing.red_s);
}

#[test]
fn same_seed_same_traffic_and_different_seeds_differ() {
    let o = NetOpts { lanes_per_dir: 2, ..Default::default() };
    let map = Map::build(test_maps::grid("g", 3, 80.0, &o)).unwrap();
    let run = |seed: u64| -> Vec<(u64, u64)> {
        let mut t = traffic(&map, 12, seed, TrafficConfig::default());
        let mut out = Vec::new();
        for k in 0..600 {
            t.step(&map, 0.05, 0.05 * k as f64, &vec![0.0; map.controllers().len()], &far_ego(), &NO_ROUTE);
            out.extend(t.bodies().iter().map(|b| (b.center.x.to_bits(), b.center.y.to_bits())));
        }
        out
    };
    let a = run(5);
    assert_eq!(a, run(5));
    assert_ne!(a, run(6));
}

#[test]
fn zero_vehicles_is_no_traffic() {
    let map = Map::build(test_maps::straight_road(100.0, 1)).unwrap();
    let mut t = Traffic::new(TrafficConfig::default(), HL, HW).unwrap();
    t.reset(&map, None, 0, 1, &far_ego(), &NO_ROUTE);
    t.step(&map, 0.05, 0.05, &[], &far_ego(), &NO_ROUTE);
    assert!(t.bodies().is_empty());
    assert_eq!(t.n_vehicles(), 0);
}

#[test]
fn bad_config_values_name_the_field() {
    for (json, field) in [
        (r#"{"vehicles_per_km": -1}"#, "traffic.vehicles_per_km"),
        (r#"{"vehicles_per_km": 1000}"#, "traffic.vehicles_per_km"),
        (r#"{"spawn_clearance_m": -2}"#, "traffic.spawn_clearance_m"),
        (r#"{"stuck_respawn_s": 0}"#, "traffic.stuck_respawn_s"),
        (r#"{"idm": {"comfort_decel_mps2": 0}}"#, "traffic.idm.comfort_decel_mps2"),
    ] {
        let full = format!(r#"{{"traffic": {json}}}"#);
        let e = crate::config::EnvConfig::from_json(&full).unwrap_err().to_string();
        assert!(e.contains(field), "{json}: {e}");
    }
    let e = crate::config::EnvConfig::from_json(r#"{"traffic": {"vehicles_per_kmm": 3}}"#).unwrap_err().to_string();
    assert!(e.contains("vehicles_per_kmm"), "{e}");
    let e = crate::config::EnvConfig::from_json(r#"{"traffic": {"idm": {"T": 1}}}"#).unwrap_err().to_string();
    assert!(e.contains('T'), "{e}");
    let mut c = crate::config::EnvConfig::default();
    c.stage.vehicles_per_km = Some(f64::NAN);
    assert!(c.validate().unwrap_err().to_string().contains("stage.vehicles_per_km"));
    let c = crate::config::EnvConfig::from_json(r#"{"traffic": {"vehicles_per_km": 4.5, "idm": {"time_headway_s": 1.2}}}"#).unwrap();
    assert_eq!(c.traffic.vehicles_per_km, 4.5);
    assert_eq!(c.traffic.idm.time_headway_s, 1.2);
    assert_eq!(c.traffic.idm.min_gap_m, 2.0);
}

#[test]
fn route_runs_map_lane_positions_to_route_distance() {
    let o = NetOpts { lanes_per_dir: 1, lights: false, ..Default::default() };
    let map = Map::build(test_maps::grid("g", 3, 80.0, &o)).unwrap();
    let s = crate::episode::EpisodeSampler::new(&map, Default::default()).unwrap();
    let ep = s.sample(3, 100.0, 150.0).unwrap();
    let mut runs = Vec::new();
    route_runs(&ep.route, &mut runs);
    assert!(runs.len() >= 2);
    // Every waypoint maps back to its own route distance.
    for w in &ep.route.waypoints {
        let r = runs.iter().find(|r| r.lane == w.lane && w.s_lane_m >= r.s0_m && w.s_lane_m <= r.s1_m).unwrap();
        assert!((r.d0_m + (w.s_lane_m - r.s0_m) - w.distance_m).abs() < 0.05, "{} vs {}", r.d0_m + (w.s_lane_m - r.s0_m), w.distance_m);
    }
}
