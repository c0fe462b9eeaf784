//! A world: the road map plus the static scene on it, shared read-only by
//! every environment of a batch.

use std::sync::{Arc, Mutex, OnceLock};

use crate::camera::raster::GroundRaster;
use crate::error::{Result, SimError};
use crate::map::{Map, MapSpec, Surface};
use crate::scene::{Obstacle, ObstacleClass, ObstacleShape, Scene};
use crate::geom::Vec2;
use crate::route::{PlannerTables, RoutePlanner};
use crate::traffic::TrafficTables;

#[derive(Debug)]
pub struct World {
    pub map: Map,
    pub scene: Scene,
    /// Routing tables of `map`, built once: every episode reset plans a route.
    pub planner_tables: PlannerTables,
    /// The camera's semantic ground raster, built on first use: worlds that
    /// no camera looks at pay nothing for it.
    ground_raster: OnceLock<GroundRaster>,
    /// Traffic tables (conflict zones, spawn lanes) per body size (half
    /// length and width, as f64 bits), built on first use like the raster.
    traffic_tables: Mutex<Vec<(BodyBits, Arc<TrafficTables>)>>,
}

/// A body's half length and half width as f64 bits (the traffic tables' key).
type BodyBits = (u64, u64);

impl World {
    /// Builds the map and scene and checks that no obstacle stands on a
    /// driving lane or junction (curbs excepted: they line the road edge).
    pub fn new(spec: MapSpec, obstacles: Vec<Obstacle>) -> Result<World> {
        let map = Map::build(spec)?;
        for (i, o) in obstacles.iter().enumerate() {
            if o.class == ObstacleClass::Curb {
                continue;
            }
            if let Some(p) = sample_points(&o.shape).into_iter().find(|p| map.surface_at(p) == Surface::Driving) {
                return Err(SimError::map(
                    &map.name,
                    format!("obstacle {i} ({:?}) overlaps driving surface at ({:.2}, {:.2})", o.class, p.x, p.y),
                ));
            }
        }
        let scene = Scene::new(obstacles)?;
        let planner_tables = PlannerTables::new(&map);
        Ok(World { map, scene, planner_tables, ground_raster: OnceLock::new(), traffic_tables: Mutex::new(Vec::new()) })
    }

    /// A route planner over this world's map.
    pub fn planner(&self) -> RoutePlanner<'_> {
        RoutePlanner::with_tables(&self.map, &self.planner_tables)
    }

    /// The semantic ground raster of the map (see [`crate::camera::raster`]),
    /// built on the first call; concurrent first calls wait for one build.
    pub fn ground_raster(&self) -> &GroundRaster {
        self.ground_raster.get_or_init(|| GroundRaster::build(&self.map))
    }

    /// The traffic tables of the map for NPC bodies of the given half
    /// extents (m), built on the first call for that size; concurrent first
    /// calls wait for one build.
    pub fn traffic_tables(&self, half_length_m: f64, half_width_m: f64) -> Arc<TrafficTables> {
        let key = (half_length_m.to_bits(), half_width_m.to_bits());
        let mut cache = self.traffic_tables.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, t)) = cache.iter().find(|(k, _)| *k == key) {
            return t.clone();
        }
        let t = Arc::new(TrafficTables::build(&self.map, &self.scene, half_length_m, half_width_m));
        cache.push((key, t.clone()));
        t
    }

    /// An OpenDRIVE map (see [`crate::xodr`] for lights and scene synthesis).
    pub fn from_xodr(path: &std::path::Path, opts: &crate::xodr::XodrOptions) -> Result<World> {
        let m = crate::xodr::load_file(path, opts)?;
        World::new(m.map, m.obstacles)
    }

    /// A built-in procedural town (`preset` from [`crate::town::PRESETS`]).
    pub fn town(preset: &str, seed: u64) -> Result<World> {
        let t = crate::town::generate(preset, seed)?;
        World::new(t.map, t.obstacles)
    }
}

/// Points covering a shape's boundary and interior (for overlap checks).
pub fn sample_points(shape: &ObstacleShape) -> Vec<Vec2> {
    let mut out = Vec::new();
    match shape {
        ObstacleShape::Circle { center, radius_m } => {
            let c = Vec2::new(center[0], center[1]);
            out.push(c);
            for ring in 1..=2 {
                let r = radius_m * ring as f64 / 2.0;
                for k in 0..12 {
                    let a = k as f64 * std::f64::consts::TAU / 12.0;
                    out.push(c + Vec2::new(a.cos(), a.sin()) * r);
                }
            }
        }
        ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
            let c = Vec2::new(center[0], center[1]);
            let (s, co) = yaw_rad.sin_cos();
            let ax = Vec2::new(co, s);
            let ay = Vec2::new(-s, co);
            let nx = ((2.0 * half_length_m) / 0.5).ceil().max(1.0) as usize;
            let ny = ((2.0 * half_width_m) / 0.5).ceil().max(1.0) as usize;
            for i in 0..=nx {
                for j in 0..=ny {
                    let u = -half_length_m + 2.0 * half_length_m * i as f64 / nx as f64;
                    let v = -half_width_m + 2.0 * half_width_m * j as f64 / ny as f64;
                    out.push(c + ax * u + ay * v);
                }
            }
        }
        ObstacleShape::Polygon { points } => {
            let pts: Vec<Vec2> = points.iter().map(|p| Vec2::new(p[0], p[1])).collect();
            let n = pts.len();
            let centroid = pts.iter().fold(Vec2::zeros(), |a, b| a + b) / n.max(1) as f64;
            out.push(centroid);
            for i in 0..n {
                let (a, b) = (pts[i], pts[(i + 1) % n]);
                let k = ((b - a).norm() / 0.5).ceil().max(1.0) as usize;
                for j in 0..k {
                    let p = a + (b - a) * (j as f64 / k as f64);
                    out.push(p);
                    out.push(centroid + (p - centroid) * 0.5);
                }
            }
        }
    }
    out
}
