//! Simulator step throughput: one env, and batches of N = 1, 16, 64, 256
//! with the 64-bin LiDAR on the default built-in town, driven by the
//! reference autopilot so that the vehicle moves through junctions, curves
//! and lights as in training. `vehicle_model/{kinematic,dynamic}/64` times the
//! N = 64 batch with each vehicle model in the same run (the default config
//! uses the dynamic one).

mod common;

use std::sync::Arc;

use coral_sim::config::EnvConfig;
use coral_sim::vehicle::{VehicleModel, VehicleParams};
use coral_sim::world::World;
use common::{batch, timed_steps};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

fn world() -> Arc<World> {
    Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0).expect("default town builds"))
}

fn bench_step(c: &mut Criterion) {
    let w = world();
    let mut g = c.benchmark_group("batch_step");
    for &n in &[1usize, 16, 64, 256] {
        let (mut b, mut acts) = batch(&w, EnvConfig::default(), n, 0);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |bench, _| {
            bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("vehicle_model");
    let n = 64;
    for (name, model) in [("kinematic", VehicleModel::Kinematic), ("dynamic", VehicleModel::Dynamic)] {
        let cfg = EnvConfig { vehicle: VehicleParams::preset(model), ..Default::default() };
        let (mut b, mut acts) = batch(&w, cfg, n, 0);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new(name, n), &n, |bench, _| {
            bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("single_env_step");
    let (mut b, mut acts) = batch(&w, EnvConfig::default(), 1, 1);
    g.throughput(Throughput::Elements(1));
    g.bench_function("serial", |bench| bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters)));
    g.finish();
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
