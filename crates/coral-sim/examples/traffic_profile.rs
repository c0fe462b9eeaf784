//! A fixed workload for profilers: the traffic bench's batch (N = 64 envs
//! on the default town, 30 NPC vehicles and 20 pedestrians each, driven by
//! the autopilot), stepped on one thread.
//!
//! ```text
//! cargo build --release -p coral-sim --example traffic_profile
//! valgrind --tool=callgrind --toggle-collect='coral_sim::batch::BatchEnv::step' \
//!     target/release/examples/traffic_profile 50
//! ```
//!
//! Callgrind's instruction counts do not depend on what else the machine
//! runs, so two versions of the step compare on a busy machine, where
//! wall-clock benches cannot (the bench, `benches/traffic.rs`, gives the
//! throughput). The hash of the last observations tells whether a change
//! kept the simulation exact; the mean step time is only a rough guide.

use std::sync::Arc;
use std::time::Instant;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;

const N: usize = 64;
const WARM_UP_STEPS: usize = 100;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps: usize = match std::env::args().nth(1) {
        None => 200,
        Some(s) => s.parse().map_err(|e| format!("steps: {s:?} is not a count ({e})"))?,
    };
    let world = Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0)?);
    let mut cfg = EnvConfig::default();
    let tables = world.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m);
    cfg.traffic.vehicles_per_km = 30.0 / tables.spawn.driving_km;
    cfg.traffic.pedestrians_per_km = 20.0 / tables.walk(&world.map).sidewalk_km;
    cfg.traffic.jaywalk_per_min = 1.0;
    let mut batch = BatchEnv::new(world.clone(), cfg, N, 1, EpisodeSource::Sampled { base_seed: 7 })?;
    batch.reset(None)?;
    let mut actions = vec![0.0f32; 3 * N];
    let mut stepping = std::time::Duration::ZERO;
    for k in 0..WARM_UP_STEPS + steps {
        batch.autopilot_actions(&AutopilotParams::default(), &mut actions)?;
        let t = Instant::now();
        batch.step(&actions)?;
        if k >= WARM_UP_STEPS {
            stepping += t.elapsed();
        }
    }
    let hash = batch.obs().iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64));
    let mean_us = 1e6 * stepping.as_secs_f64() / steps.max(1) as f64;
    println!("{steps} batch steps after {WARM_UP_STEPS}: {mean_us:.1} us each; observation hash {hash:016x}");
    Ok(())
}
