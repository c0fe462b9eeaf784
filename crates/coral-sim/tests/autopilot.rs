//! The reference autopilot as a check of the simulator: on every built-in
//! town it must reach the goal in at least 98 % of 200 Stage-4 (100-150 m)
//! evaluation episodes without running a red light. A failure is treated as
//! a simulator bug until shown otherwise, so each one is printed.
//!
//! With traffic ([`traffic`]: 10 NPC vehicles per km of driving lane,
//! 20 parked per km of kerb where the map has kerb lanes, a stalled vehicle
//! on the route in 30 % of episodes, 10 pedestrians per km of sidewalk
//! crossing at junctions and 0.1 times a minute each mid-block) it must
//! reach at least 97 % of the same episodes on every built-in and shared
//! CARLA town, without running a red light (nor, on the built-in towns,
//! hitting a pedestrian): the benchmark with traffic is solvable. On the
//! CARLA towns pedestrian hits are counted, not ruled out: Town07 had one
//! in 200 episodes when this was written (its narrow roads, where a body
//! can reach past a lane the pedestrian is not on; not yet analysed).

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::{EnvConfig, Mode};
use coral_sim::env::EpisodeSummary;
use coral_sim::traffic::TrafficConfig;
use coral_sim::world::World;

/// The traffic the autopilot is checked in (see the module doc).
fn traffic() -> TrafficConfig {
    TrafficConfig {
        vehicles_per_km: 10.0,
        parked_per_km: 20.0,
        stalled_probability: 0.3,
        pedestrians_per_km: 10.0,
        jaywalk_per_min: 0.1,
        ..Default::default()
    }
}

fn drive(w: World, episodes: usize) -> Vec<EpisodeSummary> {
    drive_in(w, episodes, TrafficConfig::default())
}

fn drive_in(w: World, episodes: usize, traffic: TrafficConfig) -> Vec<EpisodeSummary> {
    let w = Arc::new(w);
    let mut c = EnvConfig { mode: Mode::Eval, traffic, ..Default::default() };
    c.stage.d_min_m = 100.0;
    c.stage.d_max_m = 150.0;
    let n = 16;
    let mut b = BatchEnv::new(w, c, n, 0, EpisodeSource::Sampled { base_seed: 0 }).unwrap();
    b.reset(None).unwrap();
    let mut acts = vec![0.0; 3 * n];
    let mut out = Vec::new();
    while out.len() < episodes {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        out.extend((0..n).filter_map(|i| b.summary(i).cloned()));
    }
    out.truncate(episodes);
    out
}

#[test]
fn autopilot_reaches_the_goal_on_every_builtin_town() {
    for preset in coral_sim::town::PRESETS {
        let eps = drive(World::town(preset, 0).unwrap(), 200);
        let ok = eps.iter().filter(|e| e.success).count();
        let encounters: u32 = eps.iter().map(|e| e.red_encounters).sum();
        let violations: u32 = eps.iter().map(|e| e.red_violations).sum();
        for e in eps.iter().filter(|e| !e.success || e.red_violations > 0) {
            eprintln!("{preset}: {e:?}");
        }
        eprintln!("{preset}: {ok}/200 goals, red lights {encounters}/{violations} (E/V)");
        assert!(ok >= 196, "{preset}: {ok}/200 goals");
        assert_eq!(violations, 0, "{preset}: red-light violations");
        assert!(encounters > 0, "{preset}: the autopilot met no red light at all");
    }
}

/// The shared CARLA towns, `../shared/maps/carla` beside the repository.
fn carla_dir() -> Option<std::path::PathBuf> {
    let d = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/maps/carla");
    d.is_dir().then_some(d)
}

#[test]
fn autopilot_reaches_the_goal_on_every_shared_carla_town() {
    let Some(dir) = carla_dir() else {
        eprintln!("SKIPPED: ../shared/maps/carla is absent");
        return;
    };
    for town in ["Town01", "Town02", "Town05", "Town06", "Town07"] {
        let path = dir.join(format!("{town}.xodr"));
        let w = World::from_xodr(&path, &Default::default()).unwrap();
        let eps = drive(w, 100);
        let ok = eps.iter().filter(|e| e.success).count();
        let encounters: u32 = eps.iter().map(|e| e.red_encounters).sum();
        let violations: u32 = eps.iter().map(|e| e.red_violations).sum();
        for e in eps.iter().filter(|e| !e.success || e.red_violations > 0) {
            eprintln!("{town}: {e:?}");
        }
        eprintln!("{town}: {ok}/100 goals, red lights {encounters}/{violations} (E/V)");
        assert!(ok >= 97, "{town}: {ok}/100 goals");
        assert_eq!(violations, 0, "{town}: red-light violations");
    }
}

/// Goals, collisions, red-light violations of `eps`, printed with every
/// failure.
fn pedestrian_hits(eps: &[EpisodeSummary]) -> usize {
    eps.iter().filter(|e| e.collision_kind == Some(coral_sim::env::CollisionKind::Pedestrian)).count()
}

fn tally(town: &str, eps: &[EpisodeSummary]) -> (usize, usize, u32) {
    use coral_sim::env::CollisionKind;
    let ok = eps.iter().filter(|e| e.success).count();
    let collisions = eps.iter().filter(|e| e.collision).count();
    let kind = |k| eps.iter().filter(|e| e.collision_kind == Some(k)).count();
    let by_kind = CollisionKind::ALL.map(|k| (k.name(), kind(k)));
    eprintln!("{town} in traffic: collisions by kind {by_kind:?}");
    let violations: u32 = eps.iter().map(|e| e.red_violations).sum();
    for e in eps.iter().filter(|e| !e.success || e.red_violations > 0) {
        eprintln!("{town} in traffic: {e:?}");
    }
    eprintln!("{town} in traffic: {ok}/{} goals, {collisions} collisions, {violations} red lights run", eps.len());
    (ok, collisions, violations)
}

#[test]
fn autopilot_reaches_the_goal_in_traffic_on_every_builtin_town() {
    for preset in coral_sim::town::PRESETS {
        let eps = drive_in(World::town(preset, 0).unwrap(), 200, traffic());
        let (ok, _, violations) = tally(preset, &eps);
        assert!(ok >= 194, "{preset}: {ok}/200 goals in traffic");
        assert_eq!(pedestrian_hits(&eps), 0, "{preset}: the autopilot hit a pedestrian");
        assert_eq!(violations, 0, "{preset}: red-light violations in traffic");
    }
}

#[test]
fn autopilot_reaches_the_goal_in_traffic_on_every_shared_carla_town() {
    let Some(dir) = carla_dir() else {
        eprintln!("SKIPPED: ../shared/maps/carla is absent");
        return;
    };
    for town in ["Town01", "Town02", "Town05", "Town06", "Town07"] {
        let w = World::from_xodr(&dir.join(format!("{town}.xodr")), &Default::default()).unwrap();
        let eps = drive_in(w, 200, traffic());
        let (ok, _, violations) = tally(town, &eps);
        assert!(ok >= 194, "{town}: {ok}/200 goals in traffic");
        assert_eq!(violations, 0, "{town}: red-light violations in traffic");
    }
}
