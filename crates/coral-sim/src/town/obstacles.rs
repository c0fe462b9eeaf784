//! The static scene of a town: curbs along every road edge, street lamps,
//! trees and traffic-light poles on the outer part of the sidewalks, and
//! buildings in the blocks behind them.
//!
//! Curbs are placed by construction (a thin strip just inside the sidewalk).
//! Everything else is placed along a road side and checked against an
//! occupancy raster of the lanes and junctions, so that nothing stands on the
//! driving surface whatever the geometry of a junction, buildings keep their
//! set-back from every sidewalk and lane, and nothing overlaps.

use rand_chacha::ChaCha8Rng;

use super::raster::{box_corners, Raster};
use super::roads::{Network, Road};
use super::{uniform, Preset};
use crate::geom::{left_normal, Polyline, Vec2};
use crate::map::{LaneType, MapSpec};
use crate::scene::{Obstacle, ObstacleClass, ObstacleShape};

/// Raster flags.
const DRIVING: u8 = 1;
/// Within [`BUILDING_CLEARANCE_M`] of a lane (any type) or junction.
const NEAR_ROAD: u8 = 2;
const BUILT: u8 = 4;
/// Lamps, trees and signal poles.
const PROP: u8 = 8;

const CURB_HEIGHT_M: f64 = 0.15;
const CURB_HALF_WIDTH_M: f64 = 0.075;
/// The curb's centre line lies this far onto the sidewalk from the edge of
/// the road, so that it stays clear of the driving lane (whose edge counts as
/// driving surface) and within the sidewalk.
const CURB_OFFSET_M: f64 = 0.1;

/// Street lamps and signal poles.
const POLE_RADIUS_M: f64 = 0.15;
const LAMP_HEIGHT_M: [f64; 2] = [4.0, 8.0];
const SIGNAL_POLE_HEIGHT_M: f64 = 5.0;
const LAMP_SPACING_M: [f64; 2] = [22.0, 34.0];
const TREE_RADIUS_M: [f64; 2] = [0.3, 0.5];
const TREE_HEIGHT_M: [f64; 2] = [5.0, 10.0];
const TREE_SPACING_M: [f64; 2] = [7.0, 12.0];
/// Space left between a lamp or tree and the sidewalk's outer edge.
const PROP_INSET_M: f64 = 0.15;
/// No lamps or trees this close to a sidewalk's ends, next to the junction.
const END_CLEAR_M: f64 = 4.0;

/// Smallest distance from a building to any sidewalk or lane.
const BUILDING_CLEARANCE_M: f64 = 1.5;
/// Distance from the sidewalk's outer edge to the building front, drawn; the
/// raster enforces [`BUILDING_CLEARANCE_M`] wherever the geometry is tighter.
const BUILDING_SETBACK_M: [f64; 2] = [1.6, 4.0];
const BUILDING_FRONT_M: [f64; 2] = [10.0, 28.0];
const BUILDING_DEPTH_M: [f64; 2] = [8.0, 22.0];
/// Gap drawn between consecutive buildings along a road, and the least gap
/// between any two buildings.
const BUILDING_GAP_M: [f64; 2] = [0.5, 6.0];
const BUILDING_MIN_GAP_M: f64 = 0.3;
/// Buildings may start this far beyond a road's ends, to fill block corners.
const BUILDING_OVERHANG_M: f64 = 8.0;
/// How far past the lanes the raster (and so the scene) extends.
const SCENE_MARGIN_M: f64 = 40.0;

pub(super) fn place(net: &Network, p: &Preset, rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    let mut raster = surface_raster(&net.spec);
    let mut out = Vec::new();
    for road in &net.roads {
        curbs(road, &mut out);
    }
    for &c in &net.signal_poles {
        if !raster.disc_hits(c, POLE_RADIUS_M, DRIVING | PROP) {
            raster.mark_capsule(c, c, POLE_RADIUS_M, PROP);
            out.push(circle(c, POLE_RADIUS_M, SIGNAL_POLE_HEIGHT_M, ObstacleClass::Pole));
        }
    }
    for road in &net.roads {
        for side in [-1.0, 1.0] {
            sidewalk_props(road, side, p, rng, &mut raster, &mut out);
        }
    }
    for road in &net.roads {
        for side in [-1.0, 1.0] {
            buildings(road, side, p, rng, &mut raster, &mut out);
        }
    }
    out
}

/// Rasterizes the driving surface (driving lanes and junction areas) and the
/// building exclusion zone around every lane and junction.
fn surface_raster(spec: &MapSpec) -> Raster {
    let mut min = Vec2::new(f64::INFINITY, f64::INFINITY);
    let mut max = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
    for p in spec.lanes.iter().flat_map(|l| &l.centerline) {
        min = min.inf(p);
        max = max.sup(p);
    }
    let margin = Vec2::new(SCENE_MARGIN_M, SCENE_MARGIN_M);
    let mut raster = Raster::new(min - margin, max + margin);
    // Connectors lie inside their junction's outline, marked below. A road
    // lane is marked one straight run of segments at a time: a straight road
    // is a single capsule instead of dozens of overlapping ones.
    for lane in spec.lanes.iter().filter(|l| l.junction.is_none()) {
        let r = 0.5 * lane.widths.iter().copied().fold(0.0, f64::max);
        for (a, b) in straight_runs(&lane.centerline) {
            if lane.kind == LaneType::Driving {
                raster.mark_capsule(a, b, r, DRIVING);
            }
            raster.mark_capsule(a, b, r + BUILDING_CLEARANCE_M, NEAR_ROAD);
        }
    }
    for j in &spec.junctions {
        raster.mark_convex(&j.outline, 0.0, DRIVING);
        raster.mark_convex(&j.outline, BUILDING_CLEARANCE_M, NEAR_ROAD);
    }
    raster
}

/// Curbs along both edges of a road: one box per run of collinear segments
/// (a straight road gets one per side), one per segment along arcs.
fn curbs(road: &Road, out: &mut Vec<Obstacle>) {
    for side in [-1.0, 1.0] {
        let line = road.reference.offset(|_| side * (road.half_width_m + CURB_OFFSET_M));
        for (a, b) in straight_runs(line.points()) {
            let d = b - a;
            out.push(Obstacle {
                shape: ObstacleShape::Box {
                    center: to_array(0.5 * (a + b)),
                    half_length_m: 0.5 * d.norm(),
                    half_width_m: CURB_HALF_WIDTH_M,
                    yaw_rad: d.y.atan2(d.x),
                },
                height_m: CURB_HEIGHT_M,
                class: ObstacleClass::Curb,
            });
        }
    }
}

/// The runs of collinear segments of a polyline, as (first, last) points.
fn straight_runs(pts: &[Vec2]) -> Vec<(Vec2, Vec2)> {
    let dir = |k: usize| (pts[k + 1] - pts[k]).normalize();
    let mut runs = Vec::new();
    let mut start = 0;
    for k in 1..pts.len() {
        let end = k == pts.len() - 1;
        if end || !collinear(dir(start), dir(k)) {
            runs.push((pts[start], pts[k]));
            start = k;
        }
    }
    runs
}

fn collinear(a: Vec2, b: Vec2) -> bool {
    a.dot(&b) > 0.0 && crate::geom::cross(&a, &b).abs() < 1e-6
}

/// Street lamps and trees on the outer part of one sidewalk (`side` -1:
/// right of the reference line, +1: left).
fn sidewalk_props(road: &Road, side: f64, p: &Preset, rng: &mut ChaCha8Rng, raster: &mut Raster, out: &mut Vec<Obstacle>) {
    let line = &road.reference;
    let (len, outer) = (line.length(), road.half_width_m + road.sidewalk_m);
    let mut s = uniform(rng, END_CLEAR_M, END_CLEAR_M + LAMP_SPACING_M[0]);
    while s < len - END_CLEAR_M {
        let c = line.frame_to_world(s, side * (outer - PROP_INSET_M - POLE_RADIUS_M));
        let height = uniform(rng, LAMP_HEIGHT_M[0], LAMP_HEIGHT_M[1]);
        if !raster.disc_hits(c, POLE_RADIUS_M, DRIVING | PROP) {
            raster.mark_capsule(c, c, POLE_RADIUS_M, PROP);
            out.push(circle(c, POLE_RADIUS_M, height, ObstacleClass::Pole));
        }
        s += uniform(rng, LAMP_SPACING_M[0], LAMP_SPACING_M[1]);
    }
    let mut s = uniform(rng, END_CLEAR_M, END_CLEAR_M + TREE_SPACING_M[0]);
    while s < len - END_CLEAR_M {
        let radius = uniform(rng, TREE_RADIUS_M[0], TREE_RADIUS_M[1]);
        let height = uniform(rng, TREE_HEIGHT_M[0], TREE_HEIGHT_M[1]);
        let c = line.frame_to_world(s, side * (outer - PROP_INSET_M - radius));
        if uniform(rng, 0.0, 1.0) < p.tree_prob && !raster.disc_hits(c, radius, DRIVING | PROP) {
            raster.mark_capsule(c, c, radius, PROP);
            out.push(circle(c, radius, height, ObstacleClass::Tree));
        }
        s += uniform(rng, TREE_SPACING_M[0], TREE_SPACING_M[1]);
    }
}

/// A row of buildings along one side of a road, facing it. A building that
/// does not fit is tried once at 60 % size, then the row moves on a little.
fn buildings(road: &Road, side: f64, p: &Preset, rng: &mut ChaCha8Rng, raster: &mut Raster, out: &mut Vec<Obstacle>) {
    let line = &road.reference;
    let front = road.half_width_m + road.sidewalk_m;
    let mut s = uniform(rng, -BUILDING_OVERHANG_M, 0.0);
    while s < line.length() + BUILDING_OVERHANG_M {
        let length = uniform(rng, BUILDING_FRONT_M[0], BUILDING_FRONT_M[1]);
        let depth = uniform(rng, BUILDING_DEPTH_M[0], BUILDING_DEPTH_M[1]);
        let setback = uniform(rng, BUILDING_SETBACK_M[0], BUILDING_SETBACK_M[1]);
        let height = uniform(rng, p.building_height_m[0], p.building_height_m[1]);
        let gap = uniform(rng, BUILDING_GAP_M[0], BUILDING_GAP_M[1]);
        let mut advance = 4.0;
        for scale in [1.0, 0.6] {
            let (l, d) = (scale * length, scale * depth);
            let (center, yaw) = extended_frame(line, s + 0.5 * l, side * (front + setback + 0.5 * d));
            let corners = box_corners(center, 0.5 * l, 0.5 * d, yaw);
            if !raster.convex_hits(&corners, 0.0, NEAR_ROAD | BUILT) {
                raster.mark_convex(&corners, BUILDING_MIN_GAP_M, BUILT);
                out.push(Obstacle {
                    shape: ObstacleShape::Box { center: to_array(center), half_length_m: 0.5 * l, half_width_m: 0.5 * d, yaw_rad: yaw },
                    height_m: height,
                    class: ObstacleClass::Building,
                });
                advance = l + gap;
                break;
            }
        }
        s += advance;
    }
}

/// Point at arc length `s` and lateral offset `t` of `line`, with the end
/// segments extended straight beyond the ends; and the heading there.
fn extended_frame(line: &Polyline, s: f64, t: f64) -> (Vec2, f64) {
    let sc = s.clamp(0.0, line.length());
    let d = line.segment_dir(line.segment_at(sc));
    (line.point_at(sc) + d * (s - sc) + left_normal(&d) * t, d.y.atan2(d.x))
}

fn circle(c: Vec2, radius_m: f64, height_m: f64, class: ObstacleClass) -> Obstacle {
    Obstacle { shape: ObstacleShape::Circle { center: to_array(c), radius_m }, height_m, class }
}

fn to_array(v: Vec2) -> [f64; 2] {
    [v.x, v.y]
}
