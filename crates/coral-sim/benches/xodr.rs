//! OpenDRIVE load + `Map::build` of each shared CARLA town (skipped when the
//! shared maps are absent).

use std::hint::black_box;
use std::path::Path;

use coral_sim::map::Map;
use coral_sim::xodr::{load_str, XodrOptions};
use criterion::{criterion_group, criterion_main, Criterion};

const CARLA_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/maps/carla");

fn bench(c: &mut Criterion) {
    let dir = Path::new(CARLA_DIR);
    if !dir.is_dir() {
        eprintln!("skipping xodr bench: {CARLA_DIR} is absent");
        return;
    }
    let mut g = c.benchmark_group("xodr");
    g.sample_size(20);
    for town in ["Town01", "Town02", "Town05", "Town06", "Town07"] {
        let path = dir.join(format!("{town}.xodr"));
        let Ok(xml) = std::fs::read_to_string(&path) else {
            eprintln!("skipping {town}: {} is absent", path.display());
            continue;
        };
        let full = XodrOptions::default();
        let bare = XodrOptions { synthesize_scene: false, derive_sidewalks: false, ..XodrOptions::default() };
        g.bench_function(format!("{town}/load+build"), |b| {
            b.iter(|| {
                let m = load_str(black_box(&xml), town, &full).unwrap();
                Map::build(m.map).unwrap()
            })
        });
        g.bench_function(format!("{town}/load+build (no scene, no derived sidewalks)"), |b| {
            b.iter(|| {
                let m = load_str(black_box(&xml), town, &bare).unwrap();
                Map::build(m.map).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
