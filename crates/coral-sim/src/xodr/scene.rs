//! Scene synthesis for maps whose files carry no objects (CARLA's towns):
//! derived sidewalks where a road has none, then curbs, buildings, walls,
//! poles and trees, seeded and checked against the built map.
//!
//! # Derived sidewalks
//!
//! Outside junctions, on each side of a road whose lane sections have no
//! sidewalk but some driving or shoulder lane, a 2 m [`LaneType::Sidewalk`]
//! band is laid beyond the outermost lane. Band vertices whose surface
//! (sampled at 30 %, 65 % and 100 % of the band's width) would lie on a
//! driving lane or inside a junction outline are cut out, and pieces
//! shorter than 2 m are dropped, so a derived sidewalk never covers another
//! road.
//!
//! # Obstacles
//!
//! * **Curbs** ([`ObstacleClass::Curb`], 0.15 m high, 0.2 m wide boxes of at
//!   most 2 m) run along the road-side edge of every sidewalk that borders a
//!   driving lane or shoulder, 0.05-0.25 m inside the sidewalk.
//! * **Poles** (circles r 0.15 m, 4-8 m high, every 20-35 m), **trees**
//!   (r 0.3-0.5 m, 4-9 m high, every 9-18 m), **buildings** (boxes 8-22 m
//!   along the road, 8-18 m deep, 5-30 m high, set back 3.5-6 m) and now and
//!   then a **wall** (0.3-0.5 m thick, 1.5-2.5 m high, set back 2.6-3.2 m)
//!   stand beyond the outer edge of the outermost sidewalk or shoulder of
//!   every road outside junctions.
//!
//! Every candidate is checked against the built [`Map`]: `surface_at` must
//! be [`Surface::OffRoad`] at points sampled over the shape grown by a
//! clearance (0.5 m for buildings and walls, 0.3 m for poles and trees;
//! perimeter every 0.25 m, interior every 2 m, plus an exact test that no
//! lane or junction lies wholly inside); curbs must not come within 3 cm
//! of a driving surface or junction. Tall obstacles also may not overlap each
//! other. A candidate that fails is dropped (a building or wall is retried
//! once at half its length). All randomness comes from
//! `ChaCha8Rng::seed_from_u64(scene_seed)`, one stream per lane
//! (`set_stream(lane index)`); lanes are checked in parallel and overlaps
//! resolved in lane order, so a seed gives the same scene every time.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::lanes::{world, LaneGraph, LaneMeta};
use crate::geom::{left_normal, Polyline, Vec2};
use crate::map::{LaneSpec, LaneType, Map, Surface};
use crate::scene::{Obstacle, ObstacleClass, ObstacleShape};

pub const SIDEWALK_WIDTH_M: f64 = 2.0;
pub const CURB_HEIGHT_M: f64 = 0.15;
/// Curbs keep this far from driving surfaces and junctions.
pub const CURB_CLEARANCE_M: f64 = 0.03;

/// Derived sidewalk bands (with their metadata) for the roads of `g`,
/// clipped against the map `prelim` built without them.
pub(crate) fn derive_sidewalks(g: &LaneGraph, lanes: &[LaneSpec], prelim: &Map) -> Vec<(LaneSpec, LaneMeta)> {
    let mut out = Vec::new();
    // A lane of each road, for its id and speed limit.
    let mut first_lane = vec![None; g.roads.len()];
    for (i, m) in g.meta.iter().enumerate() {
        first_lane[m.road as usize].get_or_insert(i);
    }
    for (ri, prep) in g.roads.iter().enumerate() {
        if g.road_junction[ri].is_some() {
            continue;
        }
        let Some(l) = first_lane[ri] else { continue };
        let (road_id, speed) = (lanes[l].road_id, lanes[l].speed_limit_mps);
        for side in [1.0f64, -1.0] {
            // Candidate band vertices: (point at inner edge, outward normal),
            // broken where a section has a sidewalk.
            let mut pieces: Vec<Vec<(Vec2, Vec2)>> = vec![Vec::new()];
            let mut kinds: Vec<(LaneType, f64)> = Vec::new();
            let mut outer_id = 0;
            for (k, sec) in prep.secs.iter().enumerate() {
                let list = if side > 0.0 { &sec.left } else { &sec.right };
                let has_sidewalk = list.iter().any(|l| l.kind == LaneType::Sidewalk);
                let has_road = list.iter().any(|l| matches!(l.kind, LaneType::Driving | LaneType::Shoulder));
                if has_sidewalk || !has_road {
                    if !pieces.last().unwrap().is_empty() {
                        pieces.push(Vec::new());
                    }
                    continue;
                }
                let outer = list.last().unwrap();
                outer_id = outer_id.max(outer.id.abs());
                match kinds.iter_mut().find(|e| e.0 == outer.kind) {
                    Some(e) => e.1 += sec.s1 - sec.s0,
                    None => kinds.push((outer.kind, sec.s1 - sec.s0)),
                }
                let geo = &g.geoms[ri][k];
                let (_, t_out) = geo.lane(outer.id).unwrap();
                let cur = pieces.last_mut().unwrap();
                for (i, &pose) in geo.pose.iter().enumerate() {
                    let p = world(pose, t_out[i]);
                    let n = Vec2::new(-pose.2.sin(), pose.2.cos()) * side;
                    if cur.last().is_some_and(|q: &(Vec2, Vec2)| (q.0 - p).norm() < 1e-6) {
                        continue;
                    }
                    cur.push((p, n));
                }
            }
            let inner_kind = kinds.iter().fold((None, -1.0), |b, e| if e.1 > b.1 { (Some(e.0), e.1) } else { b }).0;
            for piece in pieces {
                // Clip against driving surface and junctions.
                let ok: Vec<bool> = piece
                    .iter()
                    .map(|(p, n)| {
                        [0.3, 0.65, 1.0].iter().all(|f| prelim.surface_at(&(p + n * (f * SIDEWALK_WIDTH_M))) != Surface::Driving)
                    })
                    .collect();
                let mut i = 0;
                while i < piece.len() {
                    if !ok[i] {
                        i += 1;
                        continue;
                    }
                    let mut j = i;
                    while j + 1 < piece.len() && ok[j + 1] {
                        j += 1;
                    }
                    let mut pts: Vec<Vec2> = piece[i..=j].iter().map(|(p, n)| p + n * (0.5 * SIDEWALK_WIDTH_M)).collect();
                    let len: f64 = pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
                    if pts.len() >= 2 && len >= 2.0 && Polyline::new(pts.clone()).is_ok() {
                        if side > 0.0 {
                            pts.reverse();
                        }
                        let source_lane = if side > 0.0 { outer_id + 1 } else { -(outer_id + 1) };
                        out.push((
                            LaneSpec::plain(road_id, source_lane, LaneType::Sidewalk, pts, SIDEWALK_WIDTH_M, speed),
                            LaneMeta {
                                road: ri as u32,
                                forward: side < 0.0,
                                // Right side along +s, left side against it: the
                                // outer edge is on the centerline's right.
                                outer_is_left: false,
                                outermost: true,
                                inner_kind,
                                derived: true,
                            },
                        ));
                    }
                    i = j + 1;
                }
            }
        }
    }
    out
}

/// A convex footprint as a polygon (CCW), for overlap tests.
fn polygon(shape: &ObstacleShape) -> Vec<Vec2> {
    match shape {
        ObstacleShape::Circle { center, radius_m } => {
            // Circumscribed octagon.
            let r = radius_m / (std::f64::consts::PI / 8.0).cos();
            (0..8)
                .map(|k| {
                    let a = k as f64 * std::f64::consts::PI / 4.0 + std::f64::consts::PI / 8.0;
                    Vec2::new(center[0] + r * a.cos(), center[1] + r * a.sin())
                })
                .collect()
        }
        ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
            let c = Vec2::new(center[0], center[1]);
            let u = Vec2::new(yaw_rad.cos(), yaw_rad.sin());
            let v = left_normal(&u);
            vec![
                c + u * *half_length_m + v * *half_width_m,
                c - u * *half_length_m + v * *half_width_m,
                c - u * *half_length_m - v * *half_width_m,
                c + u * *half_length_m - v * *half_width_m,
            ]
        }
        ObstacleShape::Polygon { points } => points.iter().map(|p| Vec2::new(p[0], p[1])).collect(),
    }
}

fn separated(a: &[Vec2], b: &[Vec2]) -> bool {
    for poly in [a, b] {
        let n = poly.len();
        for i in 0..n {
            let e = poly[(i + 1) % n] - poly[i];
            let axis = Vec2::new(e.y, -e.x);
            let (mut amin, mut amax) = (f64::INFINITY, f64::NEG_INFINITY);
            for p in a {
                let d = axis.dot(p);
                amin = amin.min(d);
                amax = amax.max(d);
            }
            let (mut bmin, mut bmax) = (f64::INFINITY, f64::NEG_INFINITY);
            for p in b {
                let d = axis.dot(p);
                bmin = bmin.min(d);
                bmax = bmax.max(d);
            }
            if amax < bmin || bmax < amin {
                return true;
            }
        }
    }
    false
}

/// Spatial hash of placed tall obstacles.
struct Placed {
    cell: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<usize>>,
    polys: Vec<Vec<Vec2>>,
}

impl Placed {
    fn new() -> Placed {
        Placed { cell: 16.0, cells: Default::default(), polys: Vec::new() }
    }

    fn range(&self, poly: &[Vec2]) -> (i64, i64, i64, i64) {
        let (mut lo, mut hi) = (poly[0], poly[0]);
        for p in poly {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let f = |v: f64| (v / self.cell).floor() as i64;
        (f(lo.x), f(lo.y), f(hi.x), f(hi.y))
    }

    fn overlaps(&self, poly: &[Vec2]) -> bool {
        let (x0, y0, x1, y1) = self.range(poly);
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                if let Some(v) = self.cells.get(&(cx, cy)) {
                    if v.iter().any(|&i| !separated(&self.polys[i], poly)) {
                        return true;
                    }
                }
            }
        }
        false
    }

    fn insert(&mut self, poly: Vec<Vec2>) {
        let (x0, y0, x1, y1) = self.range(&poly);
        let i = self.polys.len();
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                self.cells.entry((cx, cy)).or_default().push(i);
            }
        }
        self.polys.push(poly);
    }
}

/// Points over a shape grown by `clearance`: perimeter every 0.25 m,
/// interior every 2 m (see [`Anchors`] for why the interior can be coarse).
fn sample_points(shape: &ObstacleShape, clearance: f64, out: &mut Vec<Vec2>) {
    out.clear();
    match shape {
        ObstacleShape::Circle { center, radius_m } => {
            let c = Vec2::new(center[0], center[1]);
            let r = radius_m + clearance;
            let n = ((std::f64::consts::TAU * r / 0.25).ceil() as usize).max(8);
            for k in 0..n {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                out.push(c + Vec2::new(a.cos(), a.sin()) * r);
                out.push(c + Vec2::new(a.cos(), a.sin()) * (0.5 * r));
            }
            out.push(c);
        }
        ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
            let c = Vec2::new(center[0], center[1]);
            let u = Vec2::new(yaw_rad.cos(), yaw_rad.sin());
            let v = left_normal(&u);
            let (hl, hw) = (half_length_m + clearance, half_width_m + clearance);
            let nl = ((2.0 * hl / 0.25).ceil() as usize).max(1);
            let nw = ((2.0 * hw / 0.25).ceil() as usize).max(1);
            for i in 0..=nl {
                let a = -hl + 2.0 * hl * i as f64 / nl as f64;
                out.push(c + u * a + v * hw);
                out.push(c + u * a - v * hw);
            }
            for j in 1..nw {
                let b = -hw + 2.0 * hw * j as f64 / nw as f64;
                out.push(c + u * hl + v * b);
                out.push(c - u * hl + v * b);
            }
            let il = ((2.0 * hl / 2.0).ceil() as usize).max(1);
            let iw = ((2.0 * hw / 2.0).ceil() as usize).max(1);
            for i in 1..il {
                for j in 1..iw {
                    let a = -hl + 2.0 * hl * i as f64 / il as f64;
                    let b = -hw + 2.0 * hw * j as f64 / iw as f64;
                    out.push(c + u * a + v * b);
                }
            }
        }
        ObstacleShape::Polygon { points } => out.extend(points.iter().map(|p| Vec2::new(p[0], p[1]))),
    }
}

/// Whether `p` lies in `shape` grown by `clearance`.
fn shape_contains(shape: &ObstacleShape, clearance: f64, p: &Vec2) -> bool {
    match shape {
        ObstacleShape::Circle { center, radius_m } => (p - Vec2::new(center[0], center[1])).norm() <= radius_m + clearance,
        ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
            let d = p - Vec2::new(center[0], center[1]);
            let u = Vec2::new(yaw_rad.cos(), yaw_rad.sin());
            d.dot(&u).abs() <= half_length_m + clearance && crate::geom::cross(&u, &d).abs() <= half_width_m + clearance
        }
        ObstacleShape::Polygon { .. } => false,
    }
}

/// One point of every lane (its first centerline vertex) and of every
/// junction outline, bucketed by position.
///
/// The perimeter samples find every lane that crosses a candidate's
/// (grown) outline; a lane or junction that does not cross it but overlaps
/// the shape lies wholly inside, so its anchor point does too. Together the
/// two checks are exact up to the perimeter spacing, without dense interior
/// sampling.
struct Anchors {
    cell: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<Vec2>>,
}

impl Anchors {
    fn new(map: &Map) -> Anchors {
        let mut a = Anchors { cell: 16.0, cells: Default::default() };
        let pts = map.lanes().iter().map(|l| l.centerline.first()).chain(map.junctions().iter().filter_map(|j| j.outline.first().copied()));
        for p in pts {
            let k = ((p.x / a.cell).floor() as i64, (p.y / a.cell).floor() as i64);
            a.cells.entry(k).or_default().push(p);
        }
        a
    }

    /// Whether an anchor lies in `shape` grown by `clearance`.
    fn any_inside(&self, shape: &ObstacleShape, clearance: f64) -> bool {
        let poly = polygon(shape);
        let (mut lo, mut hi) = (poly[0], poly[0]);
        for p in &poly {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let f = |v: f64| (v / self.cell).floor() as i64;
        let c = clearance + 0.5;
        for cx in f(lo.x - c)..=f(hi.x + c) {
            for cy in f(lo.y - c)..=f(hi.y + c) {
                if let Some(v) = self.cells.get(&(cx, cy)) {
                    if v.iter().any(|p| shape_contains(shape, clearance, p)) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// Point and outward normal at arc length `s` along a boundary polyline.
fn along(b: &Polyline, s: f64, outward_left: bool) -> (Vec2, Vec2, f64) {
    let i = b.segment_at(s);
    let d = b.segment_dir(i);
    let n = if outward_left { left_normal(&d) } else { -left_normal(&d) };
    (b.point_at(s), n, d.y.atan2(d.x))
}

/// Candidate obstacles of one lane: curbs, and tall ones that passed the
/// surface checks (obstacle-obstacle overlaps are resolved afterwards).
#[derive(Default)]
struct LaneCandidates {
    curbs: Vec<Obstacle>,
    /// Tall candidates in order; each with its half-length fallback (tried
    /// when the first overlaps an obstacle placed before it).
    tall: Vec<(Obstacle, Option<Obstacle>)>,
}

/// Curb, pole, tree, building and wall candidates along lane `i`.
fn lane_candidates(map: &Map, anchors: &Anchors, i: usize, m: &LaneMeta, seed: u64) -> LaneCandidates {
    let lane = &map.lanes()[i];
    let mut out = LaneCandidates::default();
    let mut pts = Vec::new();
    let mut clear_of = |shape: &ObstacleShape, clearance: f64, ok: &dyn Fn(Surface) -> bool| {
        sample_points(shape, clearance, &mut pts);
        pts.iter().all(|p| ok(map.surface_at(p)))
    };
    let off_road = |s: Surface| s == Surface::OffRoad;
    let not_driving = |s: Surface| s != Surface::Driving;

    // Curbs along the road-side edge of sidewalks bordering the road.
    if lane.kind == LaneType::Sidewalk && matches!(m.inner_kind, Some(LaneType::Driving | LaneType::Shoulder)) {
        // The inner (road-side) edge is the boundary opposite the outer one.
        let inner_left = !m.outer_is_left;
        let c = lane.centerline.points();
        for k in 0..c.len() - 1 {
            let (w0, w1) = (lane.widths[k], lane.widths[k + 1]);
            if w0.min(w1) < 0.6 {
                continue;
            }
            let d = lane.centerline.segment_dir(k);
            let n = if inner_left { left_normal(&d) } else { -left_normal(&d) };
            let a = c[k] + n * (0.5 * w0 - 0.15);
            let b = c[k + 1] + n * (0.5 * w1 - 0.15);
            let len = (b - a).norm();
            if len < 0.05 {
                continue;
            }
            let shape = ObstacleShape::Box {
                center: [0.5 * (a.x + b.x), 0.5 * (a.y + b.y)],
                half_length_m: 0.5 * len,
                half_width_m: 0.1,
                yaw_rad: d.y.atan2(d.x),
            };
            if clear_of(&shape, CURB_CLEARANCE_M, &not_driving) {
                out.curbs.push(Obstacle { shape, height_m: CURB_HEIGHT_M, class: ObstacleClass::Curb });
            }
        }
    }

    // Tall obstacles beyond the outermost sidewalks and shoulders.
    if lane.junction.is_some() || !m.outermost || !matches!(lane.kind, LaneType::Sidewalk | LaneType::Shoulder) {
        return out;
    }
    let b = if m.outer_is_left { &lane.left_boundary } else { &lane.right_boundary };
    let len = b.length();
    if len < 4.0 {
        return out;
    }
    // One ChaCha stream per lane: the scene does not depend on the order
    // (or threads) in which lanes are processed.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(i as u64);
    let mut check = |shape: &ObstacleShape, clearance: f64| clear_of(shape, clearance, &off_road) && !anchors.any_inside(shape, clearance);
    // Poles.
    let mut s = rng.random_range(0.0..20.0);
    while s < len {
        let (p, n, _) = along(b, s, m.outer_is_left);
        let c = p + n * (0.6 + 0.15);
        let h = rng.random_range(4.0..8.0);
        let shape = ObstacleShape::Circle { center: [c.x, c.y], radius_m: 0.15 };
        if check(&shape, 0.3) {
            out.tall.push((Obstacle { shape, height_m: h, class: ObstacleClass::Pole }, None));
        }
        s += rng.random_range(20.0..35.0);
    }
    // Trees.
    let mut s = rng.random_range(0.0..12.0);
    while s < len {
        let (p, n, _) = along(b, s, m.outer_is_left);
        let r = rng.random_range(0.3..0.5);
        let c = p + n * (rng.random_range(1.2..2.2) + r);
        let h = rng.random_range(4.0..9.0);
        let shape = ObstacleShape::Circle { center: [c.x, c.y], radius_m: r };
        if check(&shape, 0.3) {
            out.tall.push((Obstacle { shape, height_m: h, class: ObstacleClass::Tree }, None));
        }
        s += rng.random_range(9.0..18.0);
    }
    // Buildings and walls, each with a half-length fallback.
    let mut s = rng.random_range(0.0..6.0);
    while s < len {
        let wall = rng.random_bool(0.2);
        let l = if wall { rng.random_range(6.0..15.0) } else { rng.random_range(8.0..22.0) };
        let depth = if wall { rng.random_range(0.3..0.5) } else { rng.random_range(8.0..18.0) };
        let setback = if wall { rng.random_range(2.6..3.2) } else { rng.random_range(3.5..6.0) };
        let h = if wall { rng.random_range(1.5..2.5) } else { rng.random_range(5.0..30.0) };
        let gap = rng.random_range(1.5..5.0);
        let class = if wall { ObstacleClass::Wall } else { ObstacleClass::Building };
        let mut make = |l: f64| -> Option<Obstacle> {
            let mid = (s + 0.5 * l).min(len);
            let (p, n, yaw) = along(b, mid, m.outer_is_left);
            let c = p + n * (setback + 0.5 * depth);
            let shape = ObstacleShape::Box { center: [c.x, c.y], half_length_m: 0.5 * l, half_width_m: 0.5 * depth, yaw_rad: yaw };
            check(&shape, 0.5).then_some(Obstacle { shape, height_m: h, class })
        };
        match make(l) {
            Some(full) => {
                let half = make(0.5 * l);
                out.tall.push((full, half));
            }
            None => {
                if let Some(half) = make(0.5 * l) {
                    out.tall.push((half, None));
                }
            }
        }
        s += l + gap;
    }
    out
}

/// Synthesizes the obstacles of a built map. `meta[i]` describes lane `i`.
///
/// Lanes are processed in parallel (rayon), each with its own ChaCha stream
/// of `seed`; tall candidates are then accepted in lane order unless they
/// overlap one accepted before, so the result depends only on the map and
/// the seed.
pub(crate) fn synthesize(map: &Map, meta: &[LaneMeta], seed: u64) -> Vec<Obstacle> {
    use rayon::prelude::*;
    let anchors = Anchors::new(map);
    let per_lane: Vec<LaneCandidates> =
        (0..map.lanes().len()).into_par_iter().map(|i| lane_candidates(map, &anchors, i, &meta[i], seed)).collect();
    let mut obstacles: Vec<Obstacle> = Vec::new();
    for c in &per_lane {
        obstacles.extend(c.curbs.iter().cloned());
    }
    let mut placed = Placed::new();
    for c in per_lane {
        for (first, fallback) in c.tall {
            for o in std::iter::once(first).chain(fallback) {
                let poly = polygon(&o.shape);
                if !placed.overlaps(&poly) {
                    placed.insert(poly);
                    obstacles.push(o);
                    break;
                }
            }
        }
    }
    obstacles
}
