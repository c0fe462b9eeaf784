use std::sync::Arc;

use super::*;
use crate::map::Map;
use crate::test_maps::{self, NetOpts};

const HL: f64 = 2.4;
const HW: f64 = 1.05;

fn far_ego() -> EgoState<'static> {
    EgoState { center: Vec2::new(1e5, 1e5), yaw_rad: 0.0, half_length_m: HL, half_width_m: HW, speed_mps: 0.0, hits: &[] }
}

const NO_ROUTE: EgoRoute<'static> = EgoRoute::NONE;

fn no_scene() -> crate::scene::Scene {
    crate::scene::Scene::new(Vec::new()).unwrap()
}

fn traffic(map: &Map, n: usize, seed: u64, cfg: TrafficConfig) -> Traffic {
    let mut t = Traffic::new(cfg, HL, HW).unwrap();
    let tables = Arc::new(TrafficTables::build(map, &no_scene(), HL, HW));
    t.reset(map, Some(tables), AgentCounts::vehicles(n), seed, &far_ego(), &NO_ROUTE);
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
    t.reset(&map, None, AgentCounts::vehicles(0), 1, &far_ego(), &NO_ROUTE);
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
        (r#"{"parked_per_km": -1}"#, "traffic.parked_per_km"),
        (r#"{"parked_per_km": 1e9}"#, "traffic.parked_per_km"),
        (r#"{"stalled_probability": 1.5}"#, "traffic.stalled_probability"),
        (r#"{"stalled_duration_s": [30, 10]}"#, "traffic.stalled_duration_s"),
        (r#"{"stalled_ahead_m": [-1, 10]}"#, "traffic.stalled_ahead_m"),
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

/// A straight road (no sidewalks) with a 2.5 m parking lane along the
/// eastbound lane's kerb and a 1.0 m shoulder (too narrow for a body)
/// along the westbound one.
fn road_with_kerb(len: f64) -> Map {
    use crate::map::LaneSpec;
    let o = NetOpts { lights: false, sidewalks: false, ..Default::default() };
    let mut spec = test_maps::network("kerb", &[Vec2::new(0.0, 0.0), Vec2::new(len, 0.0)], &[(0, 1)], &o);
    let probe = Map::build(spec.clone()).unwrap();
    let east = probe.lane(eastbound(&probe));
    let (p0, w) = (east.centerline.point_at(0.0), east.width_at(0.0));
    let y_east = p0.y;
    let line = |y: f64| test_maps::subdivide(Vec2::new(0.0, y), Vec2::new(len, y), 5.0);
    // Right of an eastbound lane is -y; the westbound lane lies at -y_east.
    spec.lanes.push(LaneSpec::plain(900, -9, LaneType::Parking, line(y_east - 0.5 * w - 1.25), 2.5, 13.9));
    spec.lanes.push(LaneSpec::plain(901, 9, LaneType::Shoulder, line(-y_east + 0.5 * w + 0.5), 1.0, 13.9));
    Map::build(spec).unwrap()
}

#[test]
fn parked_vehicles_stand_wholly_off_the_driving_surface() {
    let map = road_with_kerb(300.0);
    let t = parking::ParkingTable::build(&map, &no_scene(), HL, HW);
    // Only the parking lane holds a body: about its length less the ends.
    assert!((0.28..0.3).contains(&t.kerb_km), "kerb {} km", t.kerb_km);
    let cfg = TrafficConfig { parked_per_km: 20.0, ..Default::default() };
    let mut tr = Traffic::new(cfg, HL, HW).unwrap();
    let tables = Arc::new(TrafficTables::build(&map, &no_scene(), HL, HW));
    tr.reset(&map, Some(tables.clone()), AgentCounts::vehicles(0), 7, &far_ego(), &NO_ROUTE);
    let parked = tr.parked_bodies().to_vec();
    assert_eq!(parked.len(), 6, "round(20 per km x {} km)", t.kerb_km);
    assert_eq!(tr.bodies().len(), 6);
    assert!(tr.moving_bodies().is_empty());
    for (i, b) in parked.iter().enumerate() {
        assert_eq!(b.speed_mps, 0.0);
        for c in b.obb().corners() {
            assert_ne!(map.surface_at(&c), crate::map::Surface::Driving, "corner {c:?} of parked {i}");
        }
        for o in &parked[i + 1..] {
            assert!(!b.obb().overlaps(&o.obb()));
        }
    }
    // Stepping moves nothing; the same seed places the same cars, another
    // seed others.
    tr.step(&map, 0.05, 0.05, &[], &far_ego(), &NO_ROUTE);
    assert_eq!(tr.parked_bodies(), &parked[..]);
    let mut again = Traffic::new(cfg, HL, HW).unwrap();
    again.reset(&map, Some(tables.clone()), AgentCounts::vehicles(0), 7, &far_ego(), &NO_ROUTE);
    assert_eq!(again.parked_bodies(), &parked[..]);
    again.reset(&map, Some(tables.clone()), AgentCounts::vehicles(0), 8, &far_ego(), &NO_ROUTE);
    assert_ne!(again.parked_bodies(), &parked[..]);
    // No spot within spawn_clearance_m of the ego's start.
    let start = parked[0].center;
    let ego = EgoState { center: start, ..far_ego() };
    for seed in 0..20 {
        again.reset(&map, Some(tables.clone()), AgentCounts::vehicles(0), seed, &ego, &NO_ROUTE);
        assert!(again.parked_bodies().iter().all(|b| (b.center - start).norm() >= cfg.spawn_clearance_m));
    }
    // A map without kerb lanes has no kerb space.
    let plain = Map::build(test_maps::straight_road(300.0, 1)).unwrap();
    assert_eq!(parking::ParkingTable::build(&plain, &no_scene(), HL, HW).kerb_km, 0.0);
}

#[test]
fn parked_spots_avoid_obstacles() {
    use crate::scene::{Obstacle, ObstacleClass, ObstacleShape};
    let map = road_with_kerb(300.0);
    let free = parking::ParkingTable::build(&map, &no_scene(), HL, HW);
    let lane = map.lanes().iter().find(|l| l.kind == LaneType::Parking).unwrap();
    let p = lane.centerline.point_at(150.0);
    let pole = |h: f64| Obstacle { class: ObstacleClass::Pole, height_m: h, shape: ObstacleShape::Circle { center: [p.x, p.y], radius_m: 0.2 } };
    let scene = crate::scene::Scene::new(vec![pole(3.0)]).unwrap();
    let t = parking::ParkingTable::build(&map, &scene, HL, HW);
    // The kerb (the union of the bodies that fit) loses about the pole's
    // diameter; the centre positions lose a body length more (below).
    let lost_m = 1000.0 * (free.kerb_km - t.kerb_km);
    assert!((0.4..2.0).contains(&lost_m), "lost {lost_m} m");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..500 {
        let (l, s) = t.sample(&mut rng).unwrap();
        assert!((map.lane(l).centerline.point_at(s) - p).norm() > HL, "a spot over the pole at s = {s}");
    }
    // Lower than PARK_OBSTACLE_MIN_HEIGHT_M (a curb): no loss.
    let low = crate::scene::Scene::new(vec![pole(0.15)]).unwrap();
    assert_eq!(parking::ParkingTable::build(&map, &low, HL, HW).kerb_km, free.kerb_km);
}

/// A sampled episode of 150-300 m on `map`, and its route's runs.
fn long_episode(map: &Map) -> (crate::episode::EpisodeSpec, Vec<RouteRun>) {
    let ep = crate::episode::EpisodeSampler::new(map, Default::default()).unwrap().sample(1, 150.0, 300.0).unwrap();
    let mut runs = Vec::new();
    route_runs(&ep.route, &mut runs);
    (ep, runs)
}

#[test]
fn a_stalled_vehicle_stands_its_time_on_the_route_then_drives_on() {
    let map = Map::build(test_maps::straight_road(600.0, 1)).unwrap();
    let (ep, runs) = long_episode(&map);
    let route = &ep.route;
    let lane = ep.start_lane;
    // Shorter than the stall: the stuck respawn must not take it away.
    let cfg = TrafficConfig {
        stalled_probability: 1.0,
        stalled_duration_s: [20.0, 20.0],
        stuck_respawn_s: 5.0,
        ..Default::default()
    };
    let mut t = Traffic::new(cfg, HL, HW).unwrap();
    let tables = Arc::new(TrafficTables::build(&map, &no_scene(), HL, HW));
    let ego = EgoState { center: Vec2::new(ep.start.x, ep.start.y), yaw_rad: ep.start.yaw_rad, ..far_ego() };
    let s_ego = map.lane(lane).frame(&ego.center).s;
    let on = EgoRoute { route: Some(route), s_m: 0.0, runs: &runs, light: None };
    t.reset(&map, Some(tables), AgentCounts::vehicles(0), 3, &ego, &on);
    assert_eq!(t.n_vehicles(), 1);
    assert_eq!((t.stats().stalls, t.stats().failed_stalls), (1, 0));
    let (l, s0) = t.lane_position(0);
    assert_eq!(l, lane, "on the ego's route");
    let ahead = s0 - s_ego;
    assert!((cfg.stalled_ahead_m[0]..=cfg.stalled_ahead_m[1]).contains(&ahead), "{ahead} m ahead");
    // The ego, stopped at its start, sees it ahead; the NPC stands for 20 s.
    let (gap, v) = t.nearest_on_route(&runs, 0.0, HL).unwrap();
    assert!((gap - (ahead - 2.0 * HL)).abs() < 0.1 && v == 0.0, "gap {gap}");
    let mut moved_at = None;
    for k in 1..=800 {
        t.step(&map, 0.05, 0.05 * k as f64, &[], &ego, &on);
        if moved_at.is_none() && t.lane_position(0).1 > s0 + 1e-9 {
            moved_at = Some(0.05 * k as f64);
        }
    }
    assert_eq!(t.stats().stuck_respawns, 0);
    let moved_at = moved_at.expect("it drove on");
    assert!((19.9..20.2).contains(&moved_at), "moved at {moved_at} s");
    assert!(t.bodies()[0].speed_mps > 3.0, "driving");

    // Probability 0 draws nothing: the NPCs are those of the plain traffic.
    let plain = |c: TrafficConfig| {
        let mut t = Traffic::new(c, HL, HW).unwrap();
        let tables = Arc::new(TrafficTables::build(&map, &no_scene(), HL, HW));
        t.reset(&map, Some(tables), AgentCounts::vehicles(4), 9, &ego, &on);
        t.bodies().to_vec()
    };
    assert_eq!(plain(TrafficConfig::default()), plain(TrafficConfig { stalled_probability: 0.0, ..cfg }));
}

#[test]
fn npcs_queue_behind_a_stalled_vehicle() {
    let map = Map::build(test_maps::straight_road(600.0, 1)).unwrap();
    let lane = eastbound(&map);
    let cfg = TrafficConfig { stalled_duration_s: [30.0, 30.0], ..Default::default() };
    let mut t = traffic(&map, 2, 1, cfg);
    t.place(&map, 0, lane, 200.0, 0.0);
    t.npcs[0].stall_s = 30.0;
    t.place(&map, 1, lane, 100.0, 10.0);
    for k in 0..400 {
        t.step(&map, 0.05, 0.05 * k as f64, &[], &far_ego(), &NO_ROUTE);
    }
    let gap = t.lane_position(0).1 - t.lane_position(1).1 - 2.0 * HL;
    assert_eq!(t.lane_position(0).1, 200.0, "the stalled one stands");
    assert!((1.9..2.6).contains(&gap) && t.bodies()[1].speed_mps < 0.05, "queued at s0: gap {gap}");
}

#[test]
fn the_phase_2_keys_are_read_and_queue_gap_is_checked() {
    let e = crate::config::EnvConfig::from_json(r#"{"queue_gap_m": 0}"#).unwrap_err().to_string();
    assert!(e.contains("queue_gap_m"), "{e}");
    let c = crate::config::EnvConfig::from_json(r#"{"traffic": {"parked_per_km": 12, "stalled_probability": 0.5, "stalled_duration_s": [5, 6]}}"#).unwrap();
    assert_eq!((c.traffic.parked_per_km, c.traffic.stalled_probability, c.traffic.stalled_duration_s), (12.0, 0.5, [5.0, 6.0]));
}

#[test]
fn an_npc_stops_before_a_crossing_pedestrian_and_drives_on_after() {
    // An NPC at 10 m/s towards a pedestrian crossing both lanes at x = 60
    // (from the eastbound lane to the north sidewalk).
    let map = Map::build(test_maps::straight_road(400.0, 1)).unwrap();
    let lane = eastbound(&map);
    let cfg = TrafficConfig { pedestrians_per_km: 1.0, ..TrafficConfig::default() };
    let mut t = Traffic::new(cfg, HL, HW).unwrap();
    let tables = Arc::new(TrafficTables::build(&map, &no_scene(), HL, HW));
    t.reset(&map, Some(tables), AgentCounts { vehicles: 1, pedestrians: 1 }, 1, &far_ego(), &NO_ROUTE);
    t.place(&map, 0, lane, 20.0, 10.0);
    // Slow (0.25 m/s), so that it is still on the lane when the car comes.
    t.place_crossing_pedestrian(0, Vec2::new(60.0, -3.0), Vec2::new(60.0, 4.5), 0.25);
    let mut min_clear = f64::INFINITY;
    let mut stopped = false;
    for k in 0..600 {
        t.step(&map, 0.05, 0.05 * k as f64, &[], &far_ego(), &NO_ROUTE);
        let (car, ped) = (t.moving_bodies()[0], t.pedestrian_bodies()[0]);
        assert!(!ped.overlaps(&car), "step {k}: the NPC hit the pedestrian");
        // While the pedestrian's circle reaches across the car's left
        // side (y = -1.75 + HW), the car's front stays short of it.
        if (ped.center.x - 60.0).abs() < 1e-9 && ped.center.y - PEDESTRIAN_RADIUS_M < -1.75 + HW {
            min_clear = min_clear.min(ped.center.x - PEDESTRIAN_RADIUS_M - (car.center.x + HL));
            stopped |= car.speed_mps < 0.05;
        }
    }
    assert!(stopped, "the NPC stopped for the pedestrian");
    assert!(min_clear > 0.5, "front {min_clear} m from the pedestrian");
    let (_, s) = t.lane_position(0);
    assert!(s > 100.0, "the NPC drove on after the pedestrian crossed: s = {s}");
}

#[test]
fn the_walk_graph_of_a_junction_network_has_signalized_crossings() {
    let map = Map::build(test_maps::grid("grid", 3, 80.0, &NetOpts::default())).unwrap();
    let w = pedestrian::WalkTable::build(&map);
    assert!(w.sidewalk_km > 0.5, "{} km", w.sidewalk_km);
    assert!(w.n_crossings() >= 9 && w.n_signalized() > 0, "{} crossings, {} signalized", w.n_crossings(), w.n_signalized());
    // (The grid's junction outlines cover its corners, so it has no joins;
    // the towns have them, see tests/pedestrian_towns.rs.)
    // Every crossing lies across a driving surface and is at most 30 m.
    for c in 0..w.n_crossings() as u32 {
        let x = w.crossing(c);
        let mid = (x.a + x.b) * 0.5;
        assert!((x.b - x.a).norm() <= pedestrian::MAX_CROSSING_M);
        assert_eq!(map.surface_at(&mid), crate::map::Surface::Driving, "crossing {c} at {mid:?}");
    }
}

#[test]
fn pedestrians_replay_from_the_seed_and_config_is_checked() {
    let map = Map::build(test_maps::grid("grid", 3, 80.0, &NetOpts::default())).unwrap();
    let cfg = TrafficConfig { pedestrians_per_km: 20.0, jaywalk_per_min: 2.0, ..TrafficConfig::default() };
    let tables = Arc::new(TrafficTables::build(&map, &no_scene(), HL, HW));
    let run = |seed: u64| {
        let mut t = Traffic::new(cfg, HL, HW).unwrap();
        t.reset(&map, Some(tables.clone()), AgentCounts { vehicles: 6, pedestrians: 15 }, seed, &far_ego(), &NO_ROUTE);
        let mut trace = Vec::new();
        for k in 0..2000 {
            t.step(&map, 0.05, 0.05 * k as f64, &[], &far_ego(), &NO_ROUTE);
            trace.extend(t.pedestrian_bodies().iter().map(|b| (b.center.x.to_bits(), b.center.y.to_bits())));
        }
        assert_eq!(t.pedestrian_bodies().len(), 15);
        trace
    };
    assert_eq!(run(4), run(4));
    assert_ne!(run(4), run(5));
    for (field, bad) in [
        ("traffic.pedestrians_per_km", TrafficConfig { pedestrians_per_km: -1.0, ..cfg }),
        ("traffic.jaywalk_per_min", TrafficConfig { jaywalk_per_min: f64::NAN, ..cfg }),
        ("traffic.crossing_gap_s", TrafficConfig { crossing_gap_s: -0.1, ..cfg }),
    ] {
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
}
