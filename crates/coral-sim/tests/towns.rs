//! Routes and episodes on every built-in town at every curriculum distance.

mod carla;

use rayon::prelude::*;

use coral_sim::episode::EpisodeSampler;
use coral_sim::map::LaneType;
use coral_sim::world::World;

/// The paper's five curriculum ranges, metres.
const STAGES: [(f64, f64); 5] = [(10.0, 20.0), (20.0, 40.0), (40.0, 70.0), (70.0, 100.0), (100.0, 150.0)];

/// Samples `per_stage` episodes at each curriculum distance and checks
/// their routes: length in range, contiguous waypoints on driving lanes.
fn check_routes(preset: &str, w: &World, per_stage: u64) {
    let map = &w.map;
    let sampler = EpisodeSampler::with_planner(map, w.planner(), Default::default()).unwrap();
    for (k, &(lo, hi)) in STAGES.iter().enumerate() {
        for seed in 0..per_stage {
            let ep = sampler
                .sample(seed, lo, hi)
                .unwrap_or_else(|e| panic!("{preset} stage {k} seed {seed}: {e}"));
            let r = &ep.route;
            let len = r.length_m();
            assert!(len >= lo - 1e-9 && len <= hi + 1e-9, "{preset} stage {k}: length {len}");
            for pair in r.waypoints.windows(2) {
                let gap = (pair[1].position() - pair[0].position()).norm();
                assert!(gap <= r.spacing_m + 1e-6, "{preset}: waypoint gap {gap}");
                assert!(pair[1].distance_m > pair[0].distance_m);
            }
            for wp in &r.waypoints {
                let lane = map.lane(wp.lane);
                assert_eq!(lane.kind, LaneType::Driving);
                let f = lane.frame(&wp.position());
                assert!(
                    f.t.abs() <= 0.5 * lane.width_at(f.s) + 0.05,
                    "{preset}: waypoint off its lane by {}",
                    f.t
                );
            }
            ep.check_map(map).unwrap();
        }
    }
}

#[test]
fn routes_at_every_stage_distance_on_every_preset() {
    for preset in coral_sim::town::PRESETS {
        check_routes(preset, &World::town(preset, 0).unwrap(), 40);
    }
}

#[test]
fn routes_at_every_stage_distance_on_every_shared_carla_town() {
    for (town, w) in carla::towns() {
        check_routes(town, &w, 200);
    }
}

#[test]
fn sampling_is_identical_across_runs_and_thread_counts() {
    let w = World::town("grid", 3).unwrap();
    let again = World::town("grid", 3).unwrap();
    let sample_all = |w: &World, parallel: bool| -> Vec<String> {
        let s = EpisodeSampler::with_planner(&w.map, w.planner(), Default::default()).unwrap();
        let f = |seed: u64| s.sample(seed, 70.0, 100.0).unwrap().to_json();
        if parallel {
            (0..64u64).into_par_iter().map(f).collect()
        } else {
            (0..64u64).map(f).collect()
        }
    };
    let serial = sample_all(&w, false);
    assert_eq!(serial, sample_all(&again, false), "same town + seed, same episodes");
    assert_eq!(serial, sample_all(&w, true), "thread count does not matter");
    let other = World::town("grid", 4).unwrap();
    assert_ne!(serial, sample_all(&other, false));
}
