//! Map point queries and route planning on the largest built-in town
//! (the `grid` preset: the most lanes, junctions and lights).
//!
//! Run: `cargo bench -p coral-sim --bench map`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use coral_sim::episode::{EpisodeSampler, SamplerConfig};
use coral_sim::geom::Vec2;
use coral_sim::map::{LaneId, Map};
use coral_sim::route::RoutePlanner;

/// The map every benchmark runs on.
fn bench_map() -> Map {
    let t = coral_sim::town::generate("grid", 0).expect("grid town generates");
    Map::build(t.map).expect("bench map builds")
}

/// Uniform points over the map's bounding box.
fn query_points(m: &Map, n: usize) -> Vec<Vec2> {
    let (lo, hi) = m.bounds();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    (0..n)
        .map(|_| {
            let (u, v): (f64, f64) = (rng.random(), rng.random());
            Vec2::new(lo.x + u * (hi.x - lo.x), lo.y + v * (hi.y - lo.y))
        })
        .collect()
}

/// Start/goal pairs on non-junction driving lanes that have a route.
fn route_pairs(m: &Map, planner: &RoutePlanner, n: usize) -> Vec<((LaneId, f64), (LaneId, f64))> {
    let lanes: Vec<LaneId> = m.driving_lanes().filter(|l| l.junction.is_none()).map(|l| l.id).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut out = Vec::new();
    while out.len() < n {
        let pick = |rng: &mut ChaCha8Rng| {
            let l = lanes[((rng.random::<f64>() * lanes.len() as f64) as usize).min(lanes.len() - 1)];
            (l, rng.random::<f64>() * m.lane(l).length())
        };
        let (a, b) = (pick(&mut rng), pick(&mut rng));
        if planner.plan(a, b, 2.0).is_ok() {
            out.push((a, b));
        }
    }
    out
}

fn point_queries(c: &mut Criterion) {
    let m = bench_map();
    let pts = query_points(&m, 4096);
    let mut g = c.benchmark_group("map_point_queries");
    g.throughput(Throughput::Elements(pts.len() as u64));
    g.bench_function("surface_at", |b| {
        b.iter(|| {
            for p in &pts {
                black_box(m.surface_at(black_box(p)));
            }
        })
    });
    let mut hits = Vec::new();
    g.bench_function("lanes_at", |b| {
        b.iter(|| {
            for p in &pts {
                hits.clear();
                m.lanes_at(black_box(p), &mut hits);
                black_box(hits.len());
            }
        })
    });
    let mut scratch = Vec::new();
    g.bench_function("driving_lane_at", |b| {
        b.iter(|| {
            for p in &pts {
                black_box(m.driving_lane_at(black_box(p), 0.3, &mut scratch));
            }
        })
    });
    g.finish();
}

fn planning(c: &mut Criterion) {
    let m = bench_map();
    let planner = RoutePlanner::new(&m);
    let pairs = route_pairs(&m, &planner, 256);
    let mean_len: f64 =
        pairs.iter().map(|&(a, b)| planner.plan(a, b, 2.0).unwrap().length_m()).sum::<f64>() / pairs.len() as f64;
    eprintln!(
        "bench map {}: {} lanes, {} driving; {} route pairs, mean route {mean_len:.0} m",
        m.name,
        m.lanes().len(),
        m.driving_lanes().count(),
        pairs.len()
    );
    let mut g = c.benchmark_group("route");
    g.bench_function("planner_new", |b| b.iter(|| black_box(RoutePlanner::new(black_box(&m)))));
    let mut k = 0;
    g.bench_function("plan_random_pair", |b| {
        b.iter(|| {
            let (a, z) = pairs[k % pairs.len()];
            k += 1;
            black_box(planner.plan(a, z, 2.0).unwrap())
        })
    });
    // Corner to opposite corner: the longest searches on the grid, between
    // the driving lanes whose midpoints lie nearest the bounding box's
    // lower-left and upper-right corners (found, not hard-coded, so that
    // the bench follows the town's layout).
    let (lo, hi) = m.bounds();
    let nearest = |c: Vec2| {
        m.driving_lanes()
            .map(|l| (l.id, 0.5 * l.length(), (l.centerline.point_at(0.5 * l.length()) - c).norm()))
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .expect("the grid town has driving lanes")
    };
    let (far_a, far_b) = (nearest(lo), nearest(hi));
    planner.plan((far_a.0, far_a.1), (far_b.0, far_b.1), 2.0).expect("corner lanes connect");
    g.bench_function("plan_corner_to_corner", |b| {
        b.iter(|| black_box(planner.plan((far_a.0, far_a.1), (far_b.0, far_b.1), 2.0).unwrap()))
    });
    let sampler = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
    let mut seed = 0u64;
    g.bench_function("sample_episode_100_150m", |b| {
        b.iter_batched(
            || {
                seed += 1;
                seed
            },
            |s| black_box(sampler.sample(s, 100.0, 150.0).unwrap()),
            BatchSize::SmallInput,
        )
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).warm_up_time(std::time::Duration::from_secs(1))
        .measurement_time(std::time::Duration::from_secs(3));
    targets = point_queries, planning
}
criterion_main!(benches);
