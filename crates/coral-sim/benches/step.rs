//! Simulator step throughput: one env, and batches of N = 1, 16, 64, 256
//! with the 64-bin LiDAR on the default built-in town, driven by the
//! reference autopilot so that the vehicle moves through junctions, curves
//! and lights as in training.

use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

fn world() -> Arc<World> {
    Arc::new(World::town(coral_sim::town::DEFAULT_PRESET, 0).expect("default town builds"))
}

fn batch(world: &Arc<World>, n: usize, threads: usize) -> (BatchEnv, Vec<f32>) {
    let mut b = BatchEnv::new(world.clone(), EnvConfig::default(), n, threads, EpisodeSource::Sampled { base_seed: 7 })
        .expect("batch builds");
    b.reset(None).expect("reset");
    let mut acts = vec![0.0f32; 3 * n];
    // Warm up into the middle of episodes.
    for _ in 0..100 {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
    }
    (b, acts)
}

/// Times `iters` batch steps; the autopilot's actions for each step are
/// computed outside the timed region.
fn timed_steps(b: &mut BatchEnv, acts: &mut [f32], iters: u64) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        b.autopilot_actions(&AutopilotParams::default(), acts).unwrap();
        let t = Instant::now();
        b.step(black_box(acts)).unwrap();
        total += t.elapsed();
    }
    total
}

fn bench_step(c: &mut Criterion) {
    let w = world();
    let mut g = c.benchmark_group("batch_step");
    for &n in &[1usize, 16, 64, 256] {
        let (mut b, mut acts) = batch(&w, n, 0);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |bench, _| {
            bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("single_env_step");
    let (mut b, mut acts) = batch(&w, 1, 1);
    g.throughput(Throughput::Elements(1));
    g.bench_function("serial", |bench| bench.iter_custom(|iters| timed_steps(&mut b, &mut acts, iters)));
    g.finish();
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
