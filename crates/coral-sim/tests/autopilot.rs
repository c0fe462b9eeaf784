//! The reference autopilot as a check of the simulator: on every built-in
//! town it must reach the goal in at least 98 % of 200 Stage-4 (100-150 m)
//! evaluation episodes without running a red light. A failure is treated as
//! a simulator bug until shown otherwise, so each one is printed.
//!
//! With traffic ([`TrafficConfig::benchmark`]: 10 NPC vehicles per km of driving lane,
//! 20 parked per km of kerb where the map has kerb lanes, a stalled vehicle
//! on the route in 30 % of episodes, 10 pedestrians per km of sidewalk
//! crossing at junctions and 0.1 times a minute each mid-block) it must
//! reach at least 97 % of the same episodes on every built-in and shared
//! CARLA town, with no collision it caused and no red light run: the
//! benchmark with traffic is solvable. Who caused a collision is the
//! simulator's call ([`coral_sim::env::ego_caused`]): a static obstacle or
//! parked car is always the ego's fault; a moving road user is when the
//! ego, moving, had left its lane, ran into it from behind or with its
//! front, or moved across into it. Collisions others caused (an NPC
//! rear-ending the standing ego) are printed, not ruled out. Every town is
//! driven and printed before a miss fails the test.

mod carla;

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::{EnvConfig, Mode};
use coral_sim::env::EpisodeSummary;
use coral_sim::traffic::TrafficConfig;
use coral_sim::world::World;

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

#[test]
fn autopilot_reaches_the_goal_on_every_shared_carla_town() {
    for (town, w) in carla::towns() {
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

/// What the traffic requirement counts over a town's episodes.
struct Tally {
    goals: usize,
    /// Collisions the ego caused ([`coral_sim::env::ego_caused`]).
    ego_caused: usize,
    red_lights_run: u32,
}

/// Tallies `eps`, printing the collisions by kind and fault and every
/// failure.
fn tally(town: &str, eps: &[EpisodeSummary]) -> Tally {
    use coral_sim::env::CollisionKind;
    let goals = eps.iter().filter(|e| e.success).count();
    let count = |k, fault: bool| eps.iter().filter(|e| e.collision_kind == Some(k) && e.collision_ego_fault == fault).count();
    let by_kind = CollisionKind::ALL.map(|k| (k.name(), count(k, true), count(k, false)));
    let ego_caused = eps.iter().filter(|e| e.collision && e.collision_ego_fault).count();
    let red_lights_run: u32 = eps.iter().map(|e| e.red_violations).sum();
    for e in eps.iter().filter(|e| !e.success || e.red_violations > 0) {
        eprintln!("{town} in traffic: {e:?}");
    }
    eprintln!("{town} in traffic: collisions (kind, ego's fault, other's fault) {by_kind:?}");
    eprintln!("{town} in traffic: {goals}/{} goals, {ego_caused} collisions caused by the ego, {red_lights_run} red lights run", eps.len());
    Tally { goals, ego_caused, red_lights_run }
}

/// The requirement with traffic on one town: >= 97 % of the goals, no
/// collision the ego caused, no red light run. Returns what it misses
/// (empty when met), so that every town is driven and printed before the
/// test fails.
fn check_in_traffic(town: &str, eps: &[EpisodeSummary]) -> Vec<String> {
    let t = tally(town, eps);
    let n = eps.len();
    let mut missed = Vec::new();
    if 100 * t.goals < 97 * n {
        missed.push(format!("{town}: {}/{n} goals in traffic", t.goals));
    }
    if t.ego_caused > 0 {
        missed.push(format!("{town}: {} collisions the ego caused in traffic", t.ego_caused));
    }
    if t.red_lights_run > 0 {
        missed.push(format!("{town}: {} red lights run in traffic", t.red_lights_run));
    }
    missed
}

#[test]
fn autopilot_reaches_the_goal_in_traffic_on_every_builtin_town() {
    let mut missed = Vec::new();
    for preset in coral_sim::town::PRESETS {
        missed.extend(check_in_traffic(preset, &drive_in(World::town(preset, 0).unwrap(), 200, TrafficConfig::benchmark())));
    }
    assert!(missed.is_empty(), "{missed:#?}");
}

#[test]
fn autopilot_reaches_the_goal_in_traffic_on_every_shared_carla_town() {
    let mut missed = Vec::new();
    for (town, w) in carla::towns() {
        missed.extend(check_in_traffic(town, &drive_in(w, 200, TrafficConfig::benchmark())));
    }
    assert!(missed.is_empty(), "{missed:#?}");
}
