//! OpenDRIVE (`.xodr`, versions 1.4-1.6) map loader.
//!
//! [`load_file`] / [`load_str`] turn an OpenDRIVE file into a [`MapSpec`]
//! (lanes with centerlines and per-vertex widths, lane types and marks, the
//! lane graph through junctions, junction outlines, traffic lights) plus a
//! synthesized static scene of [`Obstacle`]s, ready for [`Map::build`] and
//! [`crate::scene::Scene::new`].
//!
//! # Coordinates
//!
//! OpenDRIVE's own, as everywhere in the simulator core: x east, y north,
//! headings counter-clockwise from +x in radians, metres; elevation is
//! ignored (the map is 2D). CARLA's world frame is left-handed with y
//! flipped: a point `(x, y)` here is CARLA location `(x, -y)` and a heading
//! `h` (radians) here is CARLA yaw `-h` (in degrees: `-h * 180 / pi`).
//! `<geoReference>` and `<header>` offsets are not applied.
//!
//! # What is read
//!
//! * `planView`: `line`, `arc`, `spiral` (clothoid), `poly3`, `paramPoly3`
//!   (`pRange` `arcLength` and `normalized`); see [`geometry`].
//! * `lanes`: `laneOffset`, `laneSection` (with `singleSide`), lane `width`
//!   (and `border` for lanes without widths), `type`, `roadMark`, lane
//!   `link`s, lane `speed`; road `type`/`speed`, `rule="LHT"`; see [`lanes`].
//! * road `link`s and `junction` `connection`s / `laneLink`s, building the
//!   lane graph through connecting roads (`linkedRoad` of direct junctions is
//!   read as a connecting road).
//! * `signal`s of type 1000001, `signalReference`s and `controller`s; or
//!   synthesized lights ([`LightsMode`]); see [`signals`].
//!
//! Everything else (elevation, superelevation, objects, user data, unknown
//! elements) is ignored. Malformed input (bad XML, missing required
//! attributes, non-finite or out-of-range numbers, dangling road / junction
//! / lane links, widths negative over a whole section) is a
//! [`SimError::Map`] whose context names the file and the road, junction,
//! lane section or lane, and whose reason names the element and its line.
//! Polynomial records require `s` / `sOffset` and `a`; `b`, `c`, `d` default
//! to 0. A dangling lane link of a *non-driving* lane is ignored and counted
//! ([`LoadStats::dangling_lane_links`]; CARLA's Town07 has one).
//!
//! # Limits
//!
//! So that no input can make a load take unbounded time or memory: roads
//! and records at most 100 km, coordinates within 1000 km, curvature at most
//! 1000 1/m and at most 2000 rad of turning per arc or spiral, `paramPoly3`
//! within 10 % of its `length`, lane widths at most 1 km, at most 500 lanes
//! per lane section, at most 2e7 lane samples in all, and a lane index
//! (see [`Map::build`]) of at most 16e6 cells and 2e7 entries (a 32 km x
//! 32 km map). Exceeding one is a [`SimError::Map`] like any malformed
//! input.
//!
//! The road and junction ids of the map are the OpenDRIVE ids where they are
//! integers (else `1_000_000_000 + index`); junction ids of the map are the
//! junctions' order in the file.
//!
//! # Scene
//!
//! CARLA's files carry no buildings or street furniture; [`scene`] derives
//! sidewalks where roads have none and synthesizes curbs, buildings, walls,
//! poles and trees that never overlap a lane or junction.

pub mod geometry;
pub mod lanes;
pub mod parse;
pub mod scene;
pub mod signals;

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::geom::Vec2;
use crate::map::{LaneType, Map, MapSpec};
use crate::scene::{Obstacle, ObstacleClass};

/// Where the map's traffic lights come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightsMode {
    /// The file's lights if it has any traffic-light signal (type 1000001),
    /// else synthesized ones.
    Auto,
    /// Only the file's lights (none if it has none).
    FromFile,
    /// Always synthesize; ignore the file's signals.
    Synthesize,
    /// No traffic lights.
    Off,
}

/// Loader options. Every field has a default, so `{}` is a valid config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct XodrOptions {
    pub lights: LightsMode,
    /// Seed of the synthesized scene.
    pub scene_seed: u64,
    /// Synthesize curbs, buildings, walls, poles and trees.
    pub synthesize_scene: bool,
    /// Lay 2 m sidewalks beside roads that have none.
    pub derive_sidewalks: bool,
    /// Centerline sample spacing on curves and non-linear widths, metres
    /// (0.1 to 2; straight stretches use 2 m).
    pub sample_step_m: f64,
}

impl Default for XodrOptions {
    fn default() -> Self {
        XodrOptions { lights: LightsMode::Auto, scene_seed: 0, synthesize_scene: true, derive_sidewalks: true, sample_step_m: 1.0 }
    }
}

/// Where a map's lights came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightsSource {
    None,
    File,
    Synthesized,
}

/// What a load found and made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoadStats {
    pub roads: usize,
    pub junctions: usize,
    pub lane_sections: usize,
    /// Lane sections shorter than [`lanes::MIN_SECTION_M`] folded away.
    pub folded_sections: usize,
    /// Lanes of the map (derived sidewalks included), by type in
    /// [`LaneType::ALL`] order.
    pub lanes: usize,
    pub lanes_by_type: Vec<(LaneType, usize)>,
    pub successor_links: usize,
    pub derived_sidewalks: usize,
    /// `<signal>` elements of any type, and those of type 1000001.
    pub file_signals: usize,
    pub file_traffic_lights: usize,
    pub lights_source: LightsSource,
    pub lights: usize,
    pub synthesized_lights: usize,
    pub controllers: usize,
    pub stop_lines: usize,
    /// Lanes claimed by a second light (kept with the first).
    pub duplicate_stop_lines: usize,
    /// Lane joins that met exit-to-exit or entry-to-entry (dropped).
    pub link_conflicts: usize,
    /// Successor links whose ends are more than 0.1 m apart, and the largest gap.
    pub link_gaps: usize,
    pub max_link_gap_m: f64,
    /// Lanes without length dropped (links bridged).
    pub dropped_lanes: usize,
    /// Lane links of non-driving lanes to lanes that do not exist (ignored;
    /// the same on a driving lane is an error).
    pub dangling_lane_links: usize,
    pub obstacles: usize,
    pub obstacles_by_class: Vec<(ObstacleClass, usize)>,
    /// Wall-clock time of the whole load, milliseconds.
    pub load_ms: f64,
}

/// A loaded map: the spec for [`Map::build`], the synthesized obstacles for
/// [`crate::scene::Scene::new`], and statistics.
#[derive(Debug, Clone)]
pub struct LoadedMap {
    pub map: MapSpec,
    pub obstacles: Vec<Obstacle>,
    pub stats: LoadStats,
}

/// Loads an OpenDRIVE file; the map is named after the file stem.
pub fn load_file(path: &Path, opts: &XodrOptions) -> Result<LoadedMap> {
    let xml = std::fs::read_to_string(path).map_err(|source| SimError::Io { path: path.to_path_buf(), source })?;
    let name = path.file_stem().map_or_else(|| "map".to_string(), |s| s.to_string_lossy().into_owned());
    load_impl(&xml, &path.display().to_string(), &name, opts)
}

/// Loads OpenDRIVE XML; `name` names the map and the source in errors.
pub fn load_str(xml: &str, name: &str, opts: &XodrOptions) -> Result<LoadedMap> {
    load_impl(xml, name, name, opts)
}

fn check_options(o: &XodrOptions) -> Result<()> {
    if !(o.sample_step_m.is_finite() && (0.1..=2.0).contains(&o.sample_step_m)) {
        return Err(SimError::config("sample_step_m", o.sample_step_m, "must be within [0.1, 2] m"));
    }
    Ok(())
}

/// Cell size of the map's lane index (`map::GRID_CELL_M`), metres.
const INDEX_CELL_M: f64 = 8.0;
/// Most cells the map's lane index may have (a 32 km x 32 km map).
pub const MAX_INDEX_CELLS: f64 = 16.0e6;
/// Most (segment, cell) entries the lane index may hold.
pub const MAX_INDEX_ENTRIES: f64 = 20.0e6;

/// [`Map::build`] indexes every lane segment in every grid cell its box
/// touches, over the map's bounding box; a sparse or huge map (or absurdly
/// long segments) would take unbounded time and memory there. This checks
/// the cost first and names the worst lane.
fn check_index_budget(label: &str, spec: &MapSpec) -> Result<()> {
    let mut lo = Vec2::new(f64::INFINITY, f64::INFINITY);
    let mut hi = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
    let mut entries = 0.0;
    let mut worst = (0.0, 0usize);
    for (i, l) in spec.lanes.iter().enumerate() {
        let mut lane_entries = 0.0;
        for k in 0..l.centerline.len().saturating_sub(1) {
            let (a, b) = (l.centerline[k], l.centerline[k + 1]);
            let r = 0.5 * l.widths[k].max(l.widths[k + 1]);
            let (sl, sh) = (a.inf(&b).add_scalar(-r), a.sup(&b).add_scalar(r));
            lo = lo.inf(&sl);
            hi = hi.sup(&sh);
            lane_entries += ((sh.x - sl.x) / INDEX_CELL_M + 2.0) * ((sh.y - sl.y) / INDEX_CELL_M + 2.0);
        }
        entries += lane_entries;
        if lane_entries > worst.0 {
            worst = (lane_entries, i);
        }
    }
    for j in &spec.junctions {
        for p in &j.outline {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
    }
    let cells = ((hi.x - lo.x) / INDEX_CELL_M + 1.0) * ((hi.y - lo.y) / INDEX_CELL_M + 1.0);
    if cells.is_finite() && cells > MAX_INDEX_CELLS {
        return Err(SimError::map(label, format!(
            "the map spans {:.1} km x {:.1} km; at most {:.0} km x {:.0} km is supported",
            (hi.x - lo.x) / 1e3, (hi.y - lo.y) / 1e3, MAX_INDEX_CELLS.sqrt() * INDEX_CELL_M / 1e3, MAX_INDEX_CELLS.sqrt() * INDEX_CELL_M / 1e3)));
    }
    if entries > MAX_INDEX_ENTRIES {
        let l = &spec.lanes[worst.1];
        return Err(SimError::map(format!("{label}: road {} lane {}", l.road_id, l.source_lane), format!(
            "lane segments too long or wide to index ({entries:.0} grid entries, at most {MAX_INDEX_ENTRIES:.0})")));
    }
    Ok(())
}

fn load_impl(xml: &str, label: &str, name: &str, opts: &XodrOptions) -> Result<LoadedMap> {
    check_options(opts)?;
    let t0 = Instant::now();
    let doc = parse::parse(label, xml)?;
    let mut graph = lanes::build(label, &doc, opts.sample_step_m)?;

    let file_lights = signals::file_has_lights(&doc);
    let (source, lights) = match opts.lights {
        LightsMode::Off => (LightsSource::None, signals::Lights::default()),
        LightsMode::FromFile => (LightsSource::File, signals::from_file(&doc, &graph, &graph.lanes)),
        LightsMode::Synthesize => (LightsSource::Synthesized, signals::synthesize(&graph, &graph.lanes)),
        LightsMode::Auto if file_lights => (LightsSource::File, signals::from_file(&doc, &graph, &graph.lanes)),
        LightsMode::Auto => (LightsSource::Synthesized, signals::synthesize(&graph, &graph.lanes)),
    };
    let source = if lights.lights.is_empty() { LightsSource::None } else { source };

    let mut spec = MapSpec {
        name: name.to_string(),
        lanes: std::mem::take(&mut graph.lanes),
        junctions: std::mem::take(&mut graph.junctions),
        controllers: lights.controllers,
        lights: lights.lights,
    };
    let built_err = |e: SimError| match e {
        SimError::Map { context, reason } => SimError::map(format!("{label}: {context}"), reason),
        other => other,
    };
    // The map is always built once here, so that `Ok` means `Map::build`
    // accepts the spec; derived sidewalks need a first build without them.
    let mut derived = 0;
    let mut built = None;
    check_index_budget(label, &spec)?;
    if opts.derive_sidewalks {
        let prelim = Map::build(spec.clone()).map_err(built_err)?;
        let bands = scene::derive_sidewalks(&graph, &spec.lanes, &prelim);
        derived = bands.len();
        if bands.is_empty() {
            built = Some(prelim);
        }
        for (l, m) in bands {
            spec.lanes.push(l);
            graph.meta.push(m);
        }
    }
    let map = match built {
        Some(m) => m,
        None => {
            check_index_budget(label, &spec)?;
            Map::build(spec.clone()).map_err(built_err)?
        }
    };
    let obstacles = if opts.synthesize_scene { scene::synthesize(&map, &graph.meta, opts.scene_seed) } else { Vec::new() };

    let lanes_by_type: Vec<(LaneType, usize)> =
        LaneType::ALL.iter().map(|&k| (k, spec.lanes.iter().filter(|l| l.kind == k).count())).collect();
    const CLASSES: [ObstacleClass; 7] = [
        ObstacleClass::Building,
        ObstacleClass::Wall,
        ObstacleClass::Pole,
        ObstacleClass::Tree,
        ObstacleClass::Bollard,
        ObstacleClass::ParkedVehicle,
        ObstacleClass::Curb,
    ];
    let stats = LoadStats {
        roads: doc.roads.len(),
        junctions: doc.junctions.len(),
        lane_sections: doc.roads.iter().map(|r| r.sections.len()).sum(),
        folded_sections: graph.stats.removed_sections,
        lanes: spec.lanes.len(),
        lanes_by_type,
        successor_links: spec.lanes.iter().map(|l| l.successors.len()).sum(),
        derived_sidewalks: derived,
        file_signals: doc.signal_count,
        file_traffic_lights: doc.roads.iter().map(|r| r.signals.iter().filter(|s| s.kind == signals::TRAFFIC_LIGHT_TYPE).count()).sum(),
        lights_source: source,
        lights: spec.lights.len(),
        synthesized_lights: if source == LightsSource::Synthesized { spec.lights.len() } else { 0 },
        controllers: spec.controllers.len(),
        stop_lines: spec.lights.iter().map(|l| l.stop_lines.len()).sum(),
        duplicate_stop_lines: lights.duplicate_stop_lines,
        link_conflicts: graph.stats.link_conflicts,
        link_gaps: graph.stats.link_gaps,
        max_link_gap_m: graph.stats.max_link_gap_m,
        dropped_lanes: graph.stats.dropped_lanes,
        dangling_lane_links: graph.stats.dangling_lane_links,
        obstacles: obstacles.len(),
        obstacles_by_class: CLASSES.iter().map(|&c| (c, obstacles.iter().filter(|o| o.class == c).count())).collect(),
        load_ms: t0.elapsed().as_secs_f64() * 1e3,
    };
    Ok(LoadedMap { map: spec, obstacles, stats })
}

#[cfg(test)]
mod tests;
