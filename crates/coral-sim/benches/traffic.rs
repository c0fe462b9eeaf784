//! Traffic cost: a batch step of N = 64 envs on the default town with 30
//! NPC vehicles per env (and with 20 pedestrians besides) against the same
//! batch without traffic, the same on CARLA's Town05 when
//! `../shared/maps/carla` is there, and one 64-bin LiDAR scan with the
//! agents of a running env against the static scan from the same poses.

mod common;

use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

use coral_sim::config::EnvConfig;
use coral_sim::lidar::{Lidar, LidarConfig};
use coral_sim::traffic::AgentBody;
use coral_sim::world::World;
use common::{batch, pedestrian_cfg, timed_steps, traffic_cfg, PEDESTRIANS, VEHICLES};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

fn bench_traffic(c: &mut Criterion) {
    let w = Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0).expect("default town builds"));
    let n = 64;
    let mut worlds = vec![("traffic_step", w.clone())];
    let town05 = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/maps/carla/Town05.xodr");
    if town05.exists() {
        worlds.push(("traffic_step_town05", Arc::new(World::from_xodr(&town05, &Default::default()).expect("Town05 loads"))));
    } else {
        eprintln!("skipping the Town05 traffic step: {} is absent", town05.display());
    }
    for (group, world) in &worlds {
        let mut g = c.benchmark_group(*group);
        for (name, cfg) in [
            ("static", EnvConfig::default()),
            ("vehicles30", traffic_cfg(world)),
            ("vehicles30_pedestrians20", pedestrian_cfg(world)),
        ] {
            let (mut b, mut acts) = batch(world, cfg, n, 0);
            g.throughput(Throughput::Elements(n as u64));
            g.bench_with_input(BenchmarkId::new(name, n), &n, |bench, _| {
                bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters))
            });
        }
        g.finish();
    }

    // Poses and NPC bodies of 64 envs mid-episode.
    let (b, _) = batch(&w, pedestrian_cfg(&w), n, 0);
    let snaps: Vec<(coral_sim::geom::Vec2, f64, Vec<AgentBody>)> = (0..n)
        .map(|i| {
            let st = b.env(i).vehicle().state();
            (st.position, st.yaw_rad, b.env(i).traffic().bodies().to_vec())
        })
        .collect();
    assert!(snaps.iter().all(|s| s.2.len() == (VEHICLES + PEDESTRIANS) as usize));
    let mut lidar = Lidar::new(LidarConfig::default()).unwrap();
    let mut out = vec![0.0f32; 64];
    let mut g = c.benchmark_group("lidar_scan");
    for with_agents in [false, true] {
        let name = if with_agents { "with_30_vehicles_20_pedestrians" } else { "static" };
        g.bench_function(name, |bench| {
            bench.iter_custom(|iters| {
                let t = Instant::now();
                for k in 0..iters {
                    let (p, yaw, bodies) = &snaps[k as usize % snaps.len()];
                    let agents: &[AgentBody] = if with_agents { bodies } else { &[] };
                    lidar.scan_with_agents(&w.scene, agents, *p, *yaw, &mut out).unwrap();
                    black_box(&out);
                }
                t.elapsed()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_traffic);
criterion_main!(benches);
