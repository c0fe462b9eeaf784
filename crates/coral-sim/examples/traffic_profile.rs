//! A fixed workload for profilers: the traffic bench's batch (N = 64 envs
//! on the default town, 30 NPC vehicles and 20 pedestrians each, driven by
//! the autopilot), stepped on one thread. Arguments: steps (200), threads
//! (1; 0 is rayon's global pool), envs (64), and an OpenDRIVE file to run
//! on instead of the default town.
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
use coral_sim::world::World;

// The bench's own batch set-up and traffic workload, so the two cannot drift.
#[path = "../benches/common/mod.rs"]
mod common;

/// Positional argument `k` as a count, `default` when absent.
fn count_arg(k: usize, name: &str, default: usize) -> Result<usize, String> {
    match std::env::args().nth(k) {
        None => Ok(default),
        Some(s) => s.parse().map_err(|e| format!("{name}: {s:?} is not a count ({e})")),
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps = count_arg(1, "steps", 200)?;
    let threads = count_arg(2, "threads", 1)?;
    // Fewer envs than the bench's 64 show what the batch's size costs: the
    // instructions per env step stay the same, the time does not.
    let n_envs = count_arg(3, "envs", 64)?;
    // An OpenDRIVE file instead of the default town (the bench's Town05).
    let world = Arc::new(match std::env::args().nth(4) {
        Some(path) => World::from_xodr(std::path::Path::new(&path), &Default::default())?,
        None => World::town(coral_sim::town::DEFAULT_PRESET, 0)?,
    });
    let (mut batch, mut actions) = common::batch(&world, common::pedestrian_cfg(&world), n_envs, threads);
    let mut stepping = std::time::Duration::ZERO;
    for _ in 0..steps {
        batch.autopilot_actions(&AutopilotParams::default(), &mut actions)?;
        let t = Instant::now();
        batch.step(&actions)?;
        stepping += t.elapsed();
    }
    let hash = batch.obs().iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64));
    let mean_us = 1e6 * stepping.as_secs_f64() / steps.max(1) as f64;
    println!("{steps} batch steps after {}: {mean_us:.1} us each; observation hash {hash:016x}", common::WARM_UP_STEPS);
    Ok(())
}
