//! Semantic camera throughput at the default 160 x 80: batch steps of
//! N = 64 envs with the camera off and on (the difference is the camera's
//! cost; throughput is env-steps/s, i.e. frames/s when on), the same with
//! 30 NPC vehicles per env (`benches/traffic.rs`' density; the difference
//! then includes drawing them), and
//! one camera
//! rendering frames serially at poses recorded from autopilot driving, on
//! the default town and on CARLA's Town05 when `../shared/maps/carla` is
//! present.

mod common;

use std::hint::black_box;
use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::camera::{Camera, CameraConfig};
use coral_sim::config::EnvConfig;
use coral_sim::geom::Vec2;
use coral_sim::world::World;
use common::{batch, timed_steps};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

const N: usize = 64;

fn config(camera: bool) -> EnvConfig {
    EnvConfig { camera: CameraConfig { enabled: camera, ..Default::default() }, ..Default::default() }
}

/// NPC vehicles per env of the traffic cases.
const VEHICLES: f64 = 30.0;

/// Vehicle poses met while driving: 64 envs, every 10th step for 300 steps.
fn poses(world: &Arc<World>) -> Vec<(Vec2, f64)> {
    let (mut b, mut acts) = batch(world, config(false), N, 0);
    let mut out = Vec::new();
    for k in 0..300 {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        if k % 10 == 0 {
            out.extend((0..N).map(|i| {
                let s = b.env(i).vehicle().state();
                (s.position, s.yaw_rad)
            }));
        }
    }
    out
}

fn bench_camera(c: &mut Criterion) {
    let town = Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0).expect("default town builds"));
    let mut g = c.benchmark_group("camera_batch_step_64");
    g.throughput(Throughput::Elements(N as u64));
    for (traffic, camera) in [(false, false), (false, true), (true, false), (true, true)] {
        let mut cfg = config(camera);
        if traffic {
            let km = town.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m).spawn.driving_km;
            cfg.traffic.vehicles_per_km = VEHICLES / km;
        }
        let (mut b, mut acts) = batch(&town, cfg, N, 0);
        let name = format!("{}camera_{}", if traffic { "traffic_" } else { "" }, if camera { "on" } else { "off" });
        g.bench_function(name, |bench| bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters)));
    }
    g.finish();

    let mut worlds = vec![("default_town", town)];
    let town05 = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/maps/carla/Town05.xodr");
    if town05.exists() {
        worlds.push(("Town05", Arc::new(World::from_xodr(&town05, &Default::default()).expect("Town05 loads"))));
    }
    let mut g = c.benchmark_group("camera_render_frame");
    g.throughput(Throughput::Elements(1));
    for (name, w) in &worlds {
        let poses = poses(w);
        let mut cam = Camera::new(CameraConfig { enabled: true, ..Default::default() }).unwrap();
        let mut frame = vec![0u8; cam.width() * cam.height()];
        w.ground_raster();
        let mut k = 0;
        g.bench_with_input(BenchmarkId::from_parameter(name), name, |bench, _| {
            bench.iter(|| {
                let (p, yaw) = poses[k % poses.len()];
                k += 1;
                cam.render(w, p, yaw, &mut frame).unwrap();
                black_box(&frame);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_camera);
criterion_main!(benches);
