//! Batch set-up and timing shared by the step, camera and traffic
//! benchmarks, and the traffic workload (also `examples/traffic_profile`'s,
//! which includes this file). Not every includer uses every item.
#![allow(dead_code)]

use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;

/// Autopilot steps a batch is driven before timing starts.
pub const WARM_UP_STEPS: usize = 100;

/// A batch of `n` envs driven [`WARM_UP_STEPS`] steps by the autopilot, so that timing
/// starts in the middle of episodes; with its action buffer.
pub fn batch(world: &Arc<World>, cfg: EnvConfig, n: usize, threads: usize) -> (BatchEnv, Vec<f32>) {
    let mut b = BatchEnv::new(world.clone(), cfg, n, threads, EpisodeSource::Sampled { base_seed: 7 })
        .expect("batch builds");
    b.reset(None).expect("reset");
    let mut acts = vec![0.0f32; 3 * n];
    for _ in 0..WARM_UP_STEPS {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
    }
    (b, acts)
}

/// Times `iters` batch steps; the autopilot's actions for each step are
/// computed outside the timed region.
pub fn timed_steps(b: &mut BatchEnv, acts: &mut [f32], iters: u64) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        b.autopilot_actions(&AutopilotParams::default(), acts).unwrap();
        let t = Instant::now();
        b.step(black_box(acts)).unwrap();
        total += t.elapsed();
    }
    total
}

/// NPC vehicles and pedestrians per env in the traffic workload.
pub const VEHICLES: f64 = 30.0;
pub const PEDESTRIANS: f64 = 20.0;

/// The default config with [`VEHICLES`] NPCs per env on `w`.
pub fn traffic_cfg(w: &World) -> EnvConfig {
    let mut cfg = EnvConfig::default();
    let km = w.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m).spawn.driving_km;
    cfg.traffic.vehicles_per_km = VEHICLES / km;
    cfg
}

/// [`traffic_cfg`] with [`PEDESTRIANS`] pedestrians per env besides.
pub fn pedestrian_cfg(w: &World) -> EnvConfig {
    let mut cfg = traffic_cfg(w);
    let t = w.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m);
    cfg.traffic.pedestrians_per_km = PEDESTRIANS / t.walk(&w.map).sidewalk_km;
    cfg.traffic.jaywalk_per_min = 1.0;
    cfg
}
