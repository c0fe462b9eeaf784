//! An env step with traffic (30 NPC vehicles on the default town, a
//! stalled one in most episodes, 20 pedestrians, the LiDAR seeing them)
//! must not allocate: a counting global allocator (this
//! test binary only) checks it over many steps. Resets, which sample an
//! episode and place the NPCs, are not counted.

use std::sync::Arc;

use coral_sim::agents::{autopilot_action, AutopilotParams};
use coral_sim::config::EnvConfig;
use coral_sim::env::Env;
use coral_sim::quantities::N_QUANTITIES;
use coral_sim::world::World;

mod common;

#[global_allocator]
static GLOBAL: common::Counting = common::Counting;

#[test]
fn a_step_with_traffic_does_not_allocate() {
    let world = Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0).unwrap());
    let mut cfg = EnvConfig::default();
    let km = world.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m).spawn.driving_km;
    cfg.traffic.vehicles_per_km = 30.0 / km;
    // A stalled vehicle in most episodes (one more NPC), so that stalls and
    // the ego's zone reservation run too.
    cfg.traffic.stalled_probability = 0.8;
    // 20 pedestrians, crossing at junctions and mid-block.
    let walk_km = world.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m).walk(&world.map).sidewalk_km;
    cfg.traffic.pedestrians_per_km = 20.0 / walk_km;
    cfg.traffic.jaywalk_per_min = 1.0;
    let mut env = Env::new(world, cfg).unwrap();
    assert_eq!(env.vehicle_count(), 30);
    assert_eq!(env.pedestrian_count(), 20);
    let mut obs = vec![0.0f32; env.obs_dim()];
    let mut q = vec![0.0f32; N_QUANTITIES];
    let mut seed = 0;
    let mut counted = 0usize;
    let mut steps = 0;
    let mut seen = 0usize;
    for k in 0..3000 {
        if env.episode().is_none() || env.summary().is_some() {
            let ep = env.sample_episode(seed).unwrap();
            seed += 1;
            env.reset(ep, &mut obs).unwrap();
        }
        let action = autopilot_action(&env.autopilot_view().unwrap(), &AutopilotParams::default());
        let before = common::allocations();
        env.step(action, &mut obs, &mut q).unwrap();
        let after = common::allocations();
        // The first steps let the scratch buffers grow.
        if k >= 200 {
            counted += after - before;
            steps += 1;
        }
        seen = seen.max(env.traffic().bodies().len());
    }
    assert!((50..=51).contains(&seen), "{seen} bodies");
    assert!(steps > 2000);
    assert_eq!(counted, 0, "{counted} allocations in {steps} steps with traffic");
}
