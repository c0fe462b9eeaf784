//! The paper's static protocol must not change when traffic is absent: a
//! fingerprint of a static run (every observation and every quantity column
//! that existed before traffic, over 300 autopilot steps of 13 envs) is
//! pinned to the value the simulator produced before traffic was added
//! (commit 8d9629d), and the same run with an explicit zero-density traffic
//! table is bit-identical to it. The semantic camera's frames of a static
//! run are pinned the same way (to commit b4f0b7d, before the camera drew
//! agents).

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::camera::CameraConfig;
use coral_sim::config::EnvConfig;
use coral_sim::quantities::NAMES;
use coral_sim::world::World;

/// The quantity columns of the simulator before traffic (commit 8d9629d).
const STATIC_COLUMNS: [&str; 38] = [
    "speed", "steer", "throttle", "brake", "steer_angle", "accel", "collision", "lane_invasions", "sidewalk",
    "off_road", "off_route", "opposite_lane", "sidewalk_steps", "off_road_steps", "off_route_steps",
    "opposite_lane_steps", "stuck_steps", "light_state", "light_distance", "stop_line_distance", "in_stop_zone",
    "red_violation", "red_encounter", "red_resume", "route_remaining", "progress", "route_initial",
    "lateral_deviation", "heading_error", "route_alignment", "waypoint_angle", "curvature", "lane_width",
    "in_junction", "goal_reached", "lane_offset", "lane_heading_error", "episode_step",
];

/// FNV-1a over the bits of every observation and static quantity column.
fn fingerprint(cfg: EnvConfig) -> u64 {
    let w = Arc::new(World::town("grid", 0).unwrap());
    let mut c = cfg;
    c.stage.d_min_m = 40.0;
    c.stage.d_max_m = 70.0;
    let mut b = BatchEnv::new(w, c, 13, 1, EpisodeSource::Sampled { base_seed: 11 }).unwrap();
    b.reset(None).unwrap();
    let cols: Vec<usize> = STATIC_COLUMNS
        .iter()
        .map(|n| NAMES.iter().position(|m| m == n).unwrap_or_else(|| panic!("column {n} is gone")))
        .collect();
    let nq = NAMES.len();
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    let mut eat = |x: u32| {
        for byte in x.to_le_bytes() {
            h = (h ^ byte as u64).wrapping_mul(0x0100_0000_01B3);
        }
    };
    let mut acts = vec![0.0f32; 3 * 13];
    let mut ended = 0;
    for _ in 0..300 {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        b.obs().iter().for_each(|x| eat(x.to_bits()));
        for row in b.quantities().chunks(nq) {
            cols.iter().for_each(|&c| eat(row[c].to_bits()));
        }
        b.done().iter().for_each(|&d| eat(d as u32));
        ended += b.done().iter().filter(|&&d| d != 0).count();
    }
    assert!(ended > 0, "some episodes ended");
    h
}

#[test]
fn an_explicit_zero_density_is_the_static_run() {
    let json = r#"{"traffic": {"vehicles_per_km": 0.0, "idm": {"time_headway_s": 1.0}}}"#;
    let zero = EnvConfig::from_json(json).unwrap();
    assert_eq!(fingerprint(zero), PINNED);
    // A stage override of zero, over a positive config density, too.
    let mut c = EnvConfig::default();
    c.traffic.vehicles_per_km = 5.0;
    c.stage.vehicles_per_km = Some(0.0);
    assert_eq!(fingerprint(c), PINNED);
    // The check can fail: traffic changes the run.
    let mut c = EnvConfig::default();
    c.traffic.vehicles_per_km = 5.0;
    assert_ne!(fingerprint(c), PINNED);
}

#[test]
fn static_run_is_unchanged() {
    let before = fingerprint(EnvConfig::default());
    eprintln!("static fingerprint: {before:#018x}");
    assert_eq!(before, PINNED, "the static run changed");
}

/// Printed by `static_run_is_unchanged` on commit 8d9629d.
const PINNED: u64 = 0xa21d_2b7f_d949_4f9f;

/// FNV-1a over every camera frame (and terminal frame where an episode
/// ended) of 200 autopilot steps of 6 envs with the default camera.
fn camera_fingerprint(cfg: EnvConfig) -> u64 {
    let w = Arc::new(World::town("grid", 0).unwrap());
    let mut c = cfg;
    c.stage.d_min_m = 40.0;
    c.stage.d_max_m = 70.0;
    c.camera = CameraConfig { enabled: true, ..Default::default() };
    let n = 6;
    let mut b = BatchEnv::new(w, c, n, 1, EpisodeSource::Sampled { base_seed: 5 }).unwrap();
    b.reset(None).unwrap();
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    let mut eat = |bytes: &[u8]| {
        for &byte in bytes {
            h = (h ^ byte as u64).wrapping_mul(0x0100_0000_01B3);
        }
    };
    eat(b.camera().unwrap());
    let fl = b.camera().unwrap().len() / n;
    let mut acts = vec![0.0f32; 3 * n];
    let mut ended = 0;
    for _ in 0..200 {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        eat(b.camera().unwrap());
        for i in 0..n {
            if b.done()[i] != 0 {
                ended += 1;
                eat(&b.terminal_camera().unwrap()[i * fl..(i + 1) * fl]);
            }
        }
    }
    assert!(ended > 0, "some episodes ended");
    h
}

#[test]
fn static_camera_is_unchanged() {
    let before = camera_fingerprint(EnvConfig::default());
    eprintln!("static camera fingerprint: {before:#018x}");
    assert_eq!(before, PINNED_CAMERA, "the static camera frames changed");
    // The check can fail: traffic puts vehicles in the frames.
    let mut c = EnvConfig::default();
    c.traffic.vehicles_per_km = 20.0;
    assert_ne!(camera_fingerprint(c), PINNED_CAMERA);
}

/// Printed by `static_camera_is_unchanged` on commit b4f0b7d.
const PINNED_CAMERA: u64 = 0x65d8_6ef6_5b3d_46d4;
