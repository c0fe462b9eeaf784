//! Speed work on the traffic step must not change a single float: a
//! fingerprint of traffic runs (every agent body's pose and speed, every
//! observation, quantity and done flag over 400 autopilot steps of 8 envs
//! with vehicles, a stalled one, parked ones and jaywalking pedestrians) is
//! pinned to what the simulator produced before the proximity grid and the
//! LiDAR's agent culling (commit 39126ae), on the default town and, where
//! the shared CARLA maps are present, on Town05.

mod carla;

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;

/// A dense scene: 30 vehicles and 20 pedestrians per env (the traffic
/// bench's), stalls in most episodes, parked cars where there is kerb.
fn traffic_cfg(w: &World) -> EnvConfig {
    let mut cfg = EnvConfig::default();
    let t = w.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m);
    cfg.traffic.vehicles_per_km = 30.0 / t.spawn.driving_km;
    cfg.traffic.pedestrians_per_km = 20.0 / t.walk(&w.map).sidewalk_km;
    cfg.traffic.jaywalk_per_min = 1.0;
    cfg.traffic.stalled_probability = 0.8;
    cfg.traffic.parked_per_km = 20.0;
    cfg
}

/// FNV-1a over the bits of every agent body, observation, quantity and
/// done flag of 400 steps of 8 envs stepped on `threads` threads.
fn fingerprint(w: World, threads: usize) -> u64 {
    let w = Arc::new(w);
    let cfg = traffic_cfg(&w);
    let n = 8;
    let mut b = BatchEnv::new(w, cfg, n, threads, EpisodeSource::Sampled { base_seed: 5 }).unwrap();
    b.reset(None).unwrap();
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    let mut eat = |x: u64| {
        for byte in x.to_le_bytes() {
            h = (h ^ byte as u64).wrapping_mul(0x0100_0000_01B3);
        }
    };
    let mut acts = vec![0.0f32; 3 * n];
    let (mut ended, mut bodies) = (0, 0);
    for _ in 0..400 {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        for i in 0..n {
            for a in b.env(i).traffic().bodies() {
                eat(a.kind as u64);
                for x in [a.center.x, a.center.y, a.yaw_rad, a.dir.x, a.dir.y, a.speed_mps] {
                    eat(x.to_bits());
                }
                bodies += 1;
            }
        }
        b.obs().iter().for_each(|x| eat(x.to_bits() as u64));
        b.quantities().iter().for_each(|x| eat(x.to_bits() as u64));
        b.done().iter().for_each(|&d| eat(d as u64));
        ended += b.done().iter().filter(|&&d| d != 0).count();
    }
    assert!(ended > 0, "some episodes ended");
    assert!(bodies > 400 * n * 40, "{bodies} bodies");
    h
}

#[test]
fn traffic_on_the_default_town_is_unchanged() {
    let w = || World::town(coral_sim::town::DEFAULT_PRESET, 0).unwrap();
    let got = fingerprint(w(), 1);
    eprintln!("default town traffic fingerprint: {got:#018x}");
    assert_eq!(got, PINNED_DEFAULT, "the traffic changed");
    assert_eq!(fingerprint(w(), 2), got, "the thread count changed the traffic");
}

#[test]
fn traffic_on_town05_is_unchanged() {
    let Some(path) = carla::path("Town05") else { return };
    let got = fingerprint(World::from_xodr(&path, &Default::default()).unwrap(), 2);
    eprintln!("Town05 traffic fingerprint: {got:#018x}");
    assert_eq!(got, PINNED_TOWN05, "the traffic changed");
}

/// Printed by these tests on commit 39126ae.
const PINNED_DEFAULT: u64 = 0x46fc_571e_05d2_992f;
const PINNED_TOWN05: u64 = 0x081a_1209_bcb9_3f4f;
