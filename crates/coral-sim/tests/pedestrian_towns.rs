//! Pedestrians on every town: the walk graph has crossings, and over 4,000
//! steps with NPC vehicles and pedestrians around an autopilot ego on every
//! built-in preset and every shared CARLA town, no NPC body ever overlaps a
//! pedestrian, pedestrians keep walking and cross roads.

mod carla;

use std::sync::Arc;

use coral_sim::agents::AutopilotParams;
use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::config::EnvConfig;
use coral_sim::world::World;

const STEPS: usize = 4_000;

/// Pedestrians per km of sidewalk and mid-block crossings per pedestrian
/// and minute in this test: dense and careless enough that NPCs meet them
/// on crossings in every town.
const PED_DENSITY: f64 = 20.0;
const JAYWALK_PER_MIN: f64 = 0.5;
const VEHICLE_DENSITY: f64 = 10.0;

struct Outcome {
    pedestrians: usize,
    overlaps: usize,
    crossings: usize,
    on_road_steps: usize,
    mean_speed_mps: f64,
}

fn drive(name: &str, world: Arc<World>) -> Outcome {
    let mut cfg = EnvConfig::default();
    cfg.traffic.vehicles_per_km = VEHICLE_DENSITY;
    cfg.traffic.pedestrians_per_km = PED_DENSITY;
    cfg.traffic.jaywalk_per_min = JAYWALK_PER_MIN;
    cfg.stage.d_min_m = 70.0;
    cfg.stage.d_max_m = 150.0;
    let walk = world.traffic_tables(0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m);
    let walk = walk.walk(&world.map);
    let crossings = walk.n_crossings();
    eprintln!(
        "{name}: walk graph {:.2} km of sidewalk, {} crossings ({} signalized), {} joins",
        walk.sidewalk_km,
        crossings,
        walk.n_signalized(),
        walk.n_joins()
    );
    let mut b = BatchEnv::new(world.clone(), cfg, 1, 1, EpisodeSource::Sampled { base_seed: 5 }).unwrap();
    b.reset(None).unwrap();
    let mut acts = vec![0.0f32; 3];
    let mut overlaps = 0;
    let mut on_road_steps = 0;
    let (mut speed_sum, mut speed_n) = (0.0, 0usize);
    let pedestrians = b.env(0).traffic().n_pedestrians();
    let mut last: Vec<coral_sim::geom::Vec2> = b.env(0).traffic().pedestrian_bodies().iter().map(|p| p.center).collect();
    for step in 0..STEPS {
        b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        let t = b.env(0).traffic();
        let map = &world.map;
        for (k, p) in t.pedestrian_bodies().iter().enumerate() {
            // A reset places them anew: not a step's walk.
            if let Some(q) = last.get(k).filter(|q| (p.center - *q).norm() < 1.0) {
                speed_sum += (p.center - q).norm() / 0.05;
                speed_n += 1;
            }
            on_road_steps += (map.surface_at(&p.center) == coral_sim::map::Surface::Driving) as usize;
            for v in t.parked_bodies().iter().chain(t.moving_bodies()) {
                if p.overlaps(v) {
                    overlaps += 1;
                    if overlaps <= 5 {
                        eprintln!(
                            "{name} step {step}: pedestrian at ({:.1}, {:.1}) heading {:.2} on {:?} overlaps a vehicle at ({:.1}, {:.1}) yaw {:.2} at {:.2} m/s",
                            p.center.x, p.center.y, p.yaw_rad, map.surface_at(&p.center), v.center.x, v.center.y, v.yaw_rad, v.speed_mps
                        );
                    }
                }
            }
        }
        last.clear();
        last.extend(t.pedestrian_bodies().iter().map(|p| p.center));
    }
    let out = Outcome { pedestrians, overlaps, crossings, on_road_steps, mean_speed_mps: speed_sum / speed_n.max(1) as f64 };
    eprintln!(
        "{name}: {} pedestrians, {} overlapping pedestrian-vehicle steps, {} pedestrian-steps on a driving surface, mean walking speed {:.2} m/s, {:?}",
        out.pedestrians,
        out.overlaps,
        out.on_road_steps,
        out.mean_speed_mps,
        b.env(0).traffic().stats()
    );
    out
}

fn check(name: &str, o: &Outcome) {
    assert!(o.pedestrians >= 10, "{name}: only {} pedestrians", o.pedestrians);
    assert!(o.crossings >= 4, "{name}: only {} crossings", o.crossings);
    assert_eq!(o.overlaps, 0, "{name}: a pedestrian and a vehicle overlapped");
    // They walk (waiting at crossings lowers the mean) and they cross.
    assert!(o.mean_speed_mps > 0.5 && o.mean_speed_mps < 1.6 + 1e-9, "{name}: mean walking speed {}", o.mean_speed_mps);
    // Town06 is a highway town: its few crossings are far from where the
    // pedestrians start, and its roads are too wide to cross mid-block.
    if name != "Town06" {
        assert!(o.on_road_steps > 100, "{name}: pedestrians on a road for only {} steps", o.on_road_steps);
    }
}

#[test]
fn no_pedestrian_vehicle_overlaps_on_the_built_in_towns() {
    for preset in coral_sim::town::PRESETS {
        let o = drive(preset, Arc::new(World::town(preset, 0).unwrap()));
        check(preset, &o);
    }
}

#[test]
fn no_pedestrian_vehicle_overlaps_on_the_shared_carla_towns() {
    for (town, w) in carla::towns() {
        let o = drive(town, Arc::new(w));
        check(town, &o);
    }
}
