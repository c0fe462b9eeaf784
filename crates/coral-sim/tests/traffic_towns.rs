//! Traffic on every town: 10,000 steps with NPC vehicles around an
//! autopilot ego on every built-in preset and every shared CARLA town, and
//! no two NPC bodies ever overlap.

mod carla;

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;

const STEPS: usize = 10_000;

/// Vehicles per km of driving lane in this test: dense enough that NPCs
/// queue at lights and meet in every junction.
const DENSITY: f64 = 10.0;

struct Outcome {
    vehicles: usize,
    overlaps: usize,
    mean_speed_mps: f64,
    stats: coral_sim::traffic::TrafficStats,
}

fn drive(name: &str, world: Arc<World>) -> Outcome {
    let mut cfg = EnvConfig::default();
    cfg.traffic.vehicles_per_km = DENSITY;
    cfg.stage.d_min_m = 70.0;
    cfg.stage.d_max_m = 150.0;
    let mut b = BatchEnv::new(world, cfg, 1, 1, EpisodeSource::Sampled { base_seed: 3 }).unwrap();
    b.reset(None).unwrap();
    let mut acts = vec![0.0f32; 3];
    let mut overlaps = 0;
    let mut speed_sum = 0.0;
    let mut speed_n = 0usize;
    let vehicles = b.env(0).traffic().n_vehicles();
    for step in 0..STEPS {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        let bodies = b.env(0).traffic().bodies();
        for (i, a) in bodies.iter().enumerate() {
            speed_sum += a.speed_mps;
            speed_n += 1;
            for c in &bodies[i + 1..] {
                if a.obb().overlaps(&c.obb()) {
                    overlaps += 1;
                    if overlaps <= 5 {
                        eprintln!("{name} step {step}: overlap at ({:.1}, {:.1}) / ({:.1}, {:.1})", a.center.x, a.center.y, c.center.x, c.center.y);
                    }
                }
            }
        }
    }
    let stats = b.env(0).traffic().stats();
    let out = Outcome { vehicles, overlaps, mean_speed_mps: speed_sum / speed_n.max(1) as f64, stats };
    eprintln!(
        "{name}: {} vehicles, {} overlapping pair-steps, mean NPC speed {:.2} m/s, {:?}",
        out.vehicles, out.overlaps, out.mean_speed_mps, out.stats
    );
    out
}

fn check(name: &str, o: &Outcome) {
    assert!(o.vehicles >= 5, "{name}: only {} vehicles", o.vehicles);
    assert_eq!(o.overlaps, 0, "{name}: NPC bodies overlapped");
    // Traffic flows: NPCs are not all stuck somewhere.
    assert!(o.mean_speed_mps > 2.0, "{name}: mean NPC speed {}", o.mean_speed_mps);
}

#[test]
fn no_npc_overlaps_on_the_built_in_towns() {
    for preset in coral_sim::town::PRESETS {
        let o = drive(preset, Arc::new(World::town(preset, 0).unwrap()));
        check(preset, &o);
    }
}

#[test]
fn no_npc_overlaps_on_the_shared_carla_towns() {
    for (town, w) in carla::towns() {
        let o = drive(town, Arc::new(w));
        check(town, &o);
    }
}
