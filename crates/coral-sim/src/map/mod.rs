//! The road map: lanes with their graph, junctions, traffic lights, and fast
//! point queries. Built-in towns and OpenDRIVE files both fill a [`MapSpec`];
//! [`Map::build`] validates it and derives everything else.

pub mod index;
pub mod lane;
pub mod signals;

use std::collections::VecDeque;

pub use lane::{Lane, LaneId, LaneType, MarkType};
pub use signals::{LightController, LightState, LightTiming, StopLine, TrafficLight};

use crate::error::{Result, SimError};
use crate::geom::{cross, Polyline, Vec2};
use index::{Entry, Grid};

/// A lane as a map source describes it, before validation.
#[derive(Debug, Clone)]
pub struct LaneSpec {
    pub road_id: i64,
    pub source_lane: i32,
    pub kind: LaneType,
    pub centerline: Vec<Vec2>,
    /// Width at each centerline vertex (same length), metres.
    pub widths: Vec<f64>,
    pub left_mark: MarkType,
    pub right_mark: MarkType,
    pub junction: Option<u32>,
    /// Indices (into `MapSpec::lanes`) of the lanes this one flows into.
    pub successors: Vec<LaneId>,
    pub left: Option<LaneId>,
    pub right: Option<LaneId>,
    pub opposite: Option<LaneId>,
    pub speed_limit_mps: f64,
}

impl LaneSpec {
    /// A lane of constant width with no marks and no links: the starting
    /// point map sources fill in.
    pub fn plain(
        road_id: i64,
        source_lane: i32,
        kind: LaneType,
        centerline: Vec<Vec2>,
        width_m: f64,
        speed_limit_mps: f64,
    ) -> LaneSpec {
        LaneSpec {
            road_id,
            source_lane,
            kind,
            widths: vec![width_m; centerline.len()],
            centerline,
            left_mark: MarkType::None,
            right_mark: MarkType::None,
            junction: None,
            successors: Vec::new(),
            left: None,
            right: None,
            opposite: None,
            speed_limit_mps,
        }
    }
}

/// A junction's area: a convex outline of its drivable surface.
#[derive(Debug, Clone)]
pub struct Junction {
    pub id: u32,
    pub source_id: i64,
    /// Convex polygon, counter-clockwise; empty when the source gives none.
    pub outline: Vec<Vec2>,
}

/// Everything a map source provides.
#[derive(Debug, Clone, Default)]
pub struct MapSpec {
    pub name: String,
    pub lanes: Vec<LaneSpec>,
    pub junctions: Vec<Junction>,
    pub controllers: Vec<LightController>,
    pub lights: Vec<TrafficLight>,
}

/// What lies under a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Surface {
    /// A driving lane or a junction area.
    Driving,
    Sidewalk,
    /// Paved but not for driving: shoulder, parking, biking, border.
    OtherPaved,
    OffRoad,
}

/// A lane under a point with the point's lane coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneHit {
    pub lane: LaneId,
    pub s: f64,
    pub t: f64,
}

/// A validated road map with derived boundaries, predecessors and index.
#[derive(Debug, Clone)]
pub struct Map {
    pub name: String,
    lanes: Vec<Lane>,
    junctions: Vec<Junction>,
    controllers: Vec<LightController>,
    lights: Vec<TrafficLight>,
    /// For each lane, the stop line on it: (light index, stop-line index).
    lane_stop: Vec<Option<(u32, u32)>>,
    grid: Grid,
    min: Vec2,
    max: Vec2,
}

/// Grid cell size for the lane index, metres: a few lane widths, so that a
/// cell holds a handful of segments.
const GRID_CELL_M: f64 = 8.0;

fn check_finite(v: f64, ctx: &str, what: &str) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(SimError::map(ctx, format!("{what} is not finite ({v})")))
    }
}

impl Map {
    /// Validates a spec and builds the map. Errors name the lane (index and
    /// source road / lane id) or element at fault.
    pub fn build(mut spec: MapSpec) -> Result<Map> {
        for j in &mut spec.junctions {
            // Containment tests assume counter-clockwise outlines.
            if signed_area(&j.outline) < 0.0 {
                j.outline.reverse();
            }
        }
        let n = spec.lanes.len();
        if n == 0 {
            return Err(SimError::map(&spec.name, "map has no lanes"));
        }
        let ctx = |i: usize, l: &LaneSpec| format!("{}: lane {i} (road {}, lane {})", spec.name, l.road_id, l.source_lane);
        let link_ok = |x: LaneId| (x as usize) < n;
        for (i, l) in spec.lanes.iter().enumerate() {
            let c = ctx(i, l);
            if l.widths.len() != l.centerline.len() {
                return Err(SimError::map(c, format!(
                    "{} widths for {} centerline vertices", l.widths.len(), l.centerline.len())));
            }
            for (k, w) in l.widths.iter().enumerate() {
                check_finite(*w, &c, &format!("width at vertex {k}"))?;
                if *w <= 0.0 {
                    return Err(SimError::map(c, format!("width at vertex {k} is {w} m; widths must be positive")));
                }
            }
            for (k, p) in l.centerline.iter().enumerate() {
                check_finite(p.x, &c, &format!("x of vertex {k}"))?;
                check_finite(p.y, &c, &format!("y of vertex {k}"))?;
                if p.x.abs() > 1e6 || p.y.abs() > 1e6 {
                    return Err(SimError::map(c, format!("vertex {k} ({}, {}) is over 1000 km from the origin", p.x, p.y)));
                }
            }
            check_finite(l.speed_limit_mps, &c, "speed limit")?;
            for s in &l.successors {
                if !link_ok(*s) {
                    return Err(SimError::map(c, format!("successor {s} does not exist ({n} lanes)")));
                }
            }
            for (name, x) in [("left", l.left), ("right", l.right), ("opposite", l.opposite)] {
                if let Some(x) = x {
                    if !link_ok(x) || x as usize == i {
                        return Err(SimError::map(c, format!("{name} neighbour {x} does not exist")));
                    }
                }
            }
            if let Some(j) = l.junction {
                if !spec.junctions.iter().any(|jj| jj.id == j) {
                    return Err(SimError::map(c, format!("junction {j} does not exist")));
                }
            }
        }
        for (i, j) in spec.junctions.iter().enumerate() {
            if j.id as usize != i {
                return Err(SimError::map(&spec.name, format!("junction at index {i} has id {}", j.id)));
            }
            for p in &j.outline {
                check_finite(p.x, &spec.name, &format!("junction {} outline x", j.source_id))?;
                check_finite(p.y, &spec.name, &format!("junction {} outline y", j.source_id))?;
            }
        }

        // Lane geometry with duplicate vertices dropped: rebuild the width
        // array along the surviving vertices.
        let mut lanes = Vec::with_capacity(n);
        for (i, l) in spec.lanes.iter().enumerate() {
            let (pts, widths) = dedup_with_widths(&l.centerline, &l.widths);
            let centerline = Polyline::new(pts).map_err(|e| SimError::map(ctx(i, l), e))?;
            let w2 = widths.clone();
            let cum: Vec<f64> = centerline.cum_lengths().to_vec();
            let width_at = move |s: f64| interp(&cum, &w2, s);
            let left_boundary = centerline.offset(|s| 0.5 * width_at(s));
            let right_boundary = centerline.offset(|s| -0.5 * width_at(s));
            lanes.push(Lane {
                id: i as LaneId,
                road_id: l.road_id,
                source_lane: l.source_lane,
                kind: l.kind,
                centerline,
                widths,
                left_mark: l.left_mark,
                right_mark: l.right_mark,
                junction: l.junction,
                successors: l.successors.clone(),
                predecessors: Vec::new(),
                left: l.left,
                right: l.right,
                opposite: l.opposite,
                speed_limit_mps: l.speed_limit_mps,
                left_boundary,
                right_boundary,
            });
        }
        for i in 0..n {
            let succ = lanes[i].successors.clone();
            for s in succ {
                let p = &mut lanes[s as usize].predecessors;
                if !p.contains(&(i as LaneId)) {
                    p.push(i as LaneId);
                }
            }
        }

        for (k, c) in spec.controllers.iter().enumerate() {
            let t = &c.timing;
            for (name, v) in [("green_s", t.green_s), ("yellow_s", t.yellow_s), ("red_s", t.red_s)] {
                if !v.is_finite() || v < 0.0 {
                    return Err(SimError::map(&spec.name, format!("controller {k}: {name} = {v} must be finite and >= 0")));
                }
            }
            if t.cycle_s() <= 0.0 {
                return Err(SimError::map(&spec.name, format!("controller {k}: cycle length is zero")));
            }
            if c.id as usize != k {
                return Err(SimError::map(&spec.name, format!("controller at index {k} has id {}", c.id)));
            }
        }
        let mut lane_stop = vec![None; n];
        for (li, light) in spec.lights.iter().enumerate() {
            let lctx = format!("{}: traffic light {} ({})", spec.name, li, light.source_id);
            let Some(c) = spec.controllers.get(light.controller as usize) else {
                return Err(SimError::map(lctx, format!("controller {} does not exist", light.controller)));
            };
            if light.group as usize >= c.group_offsets_s.len() {
                return Err(SimError::map(lctx, format!(
                    "group {} but controller {} has {} groups", light.group, c.id, c.group_offsets_s.len())));
            }
            for (si, sl) in light.stop_lines.iter().enumerate() {
                let Some(lane) = lanes.get(sl.lane as usize) else {
                    return Err(SimError::map(lctx, format!("stop line {si} on lane {} that does not exist", sl.lane)));
                };
                if !(sl.s.is_finite() && sl.s >= 0.0 && sl.s <= lane.length() + 1e-6) {
                    return Err(SimError::map(lctx, format!(
                        "stop line {si} at s = {} outside lane {} (length {:.2} m)", sl.s, sl.lane, lane.length())));
                }
                if !(sl.trigger_length_m.is_finite() && sl.trigger_length_m > 0.0) {
                    return Err(SimError::map(lctx, format!("stop line {si} trigger length {} must be positive", sl.trigger_length_m)));
                }
                if let Some((other, _)) = lane_stop[sl.lane as usize] {
                    return Err(SimError::map(lctx, format!(
                        "stop line {si} on lane {} which light {other} already governs", sl.lane)));
                }
                lane_stop[sl.lane as usize] = Some((li as u32, si as u32));
            }
        }

        let mut min = Vec2::new(f64::INFINITY, f64::INFINITY);
        let mut max = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        let mut boxes = Vec::new();
        for lane in &lanes {
            let pts = lane.centerline.points();
            for k in 0..pts.len() - 1 {
                let r = 0.5 * lane.widths[k].max(lane.widths[k + 1]);
                let lo = Vec2::new(pts[k].x.min(pts[k + 1].x) - r, pts[k].y.min(pts[k + 1].y) - r);
                let hi = Vec2::new(pts[k].x.max(pts[k + 1].x) + r, pts[k].y.max(pts[k + 1].y) + r);
                min = min.inf(&lo);
                max = max.sup(&hi);
                boxes.push((Entry { lane: lane.id, segment: k as u32 }, lo, hi));
            }
        }
        for j in &spec.junctions {
            if j.outline.len() >= 3 {
                let mut lo = j.outline[0];
                let mut hi = j.outline[0];
                for p in &j.outline {
                    lo = lo.inf(p);
                    hi = hi.sup(p);
                }
                min = min.inf(&lo);
                max = max.sup(&hi);
                boxes.push((Entry { lane: j.id, segment: Entry::JUNCTION }, lo, hi));
            }
        }
        let grid = Grid::build(min, max, GRID_CELL_M, &boxes);
        Ok(Map {
            name: spec.name,
            lanes,
            junctions: spec.junctions,
            controllers: spec.controllers,
            lights: spec.lights,
            lane_stop,
            grid,
            min,
            max,
        })
    }

    pub fn lanes(&self) -> &[Lane] {
        &self.lanes
    }

    pub fn lane(&self, id: LaneId) -> &Lane {
        &self.lanes[id as usize]
    }

    pub fn junctions(&self) -> &[Junction] {
        &self.junctions
    }

    pub fn controllers(&self) -> &[LightController] {
        &self.controllers
    }

    pub fn lights(&self) -> &[TrafficLight] {
        &self.lights
    }

    /// Bounding box of all lane surfaces: (min, max), metres.
    pub fn bounds(&self) -> (Vec2, Vec2) {
        (self.min, self.max)
    }

    /// The stop line on `lane`, if a light governs it.
    pub fn stop_on_lane(&self, lane: LaneId) -> Option<(&TrafficLight, &StopLine)> {
        self.lane_stop[lane as usize].map(|(l, s)| {
            let light = &self.lights[l as usize];
            (light, &light.stop_lines[s as usize])
        })
    }

    /// Index of the light governing `lane`, if any.
    pub fn light_index_on_lane(&self, lane: LaneId) -> Option<u32> {
        self.lane_stop[lane as usize].map(|(l, _)| l)
    }

    pub fn driving_lanes(&self) -> impl Iterator<Item = &Lane> {
        self.lanes.iter().filter(|l| l.kind == LaneType::Driving)
    }

    /// Every lane whose surface contains `p`, appended to `out` with the
    /// point's lane coordinates. At most one hit per lane.
    pub fn lanes_at(&self, p: &Vec2, out: &mut Vec<LaneHit>) {
        for e in self.grid.candidates(p) {
            if e.segment == Entry::JUNCTION {
                continue;
            }
            if out.iter().any(|h| h.lane == e.lane) {
                continue;
            }
            if let Some((s, t)) = self.lanes[e.lane as usize].segment_contains(p, e.segment as usize) {
                out.push(LaneHit { lane: e.lane, s, t });
            }
        }
    }

    /// [`Map::lanes_at`] for driving lanes only (the same hits, in the same
    /// order, less the others): a point's sidewalks are not tested.
    pub fn driving_lanes_at(&self, p: &Vec2, out: &mut Vec<LaneHit>) {
        for e in self.grid.candidates(p) {
            if e.segment == Entry::JUNCTION {
                continue;
            }
            let lane = &self.lanes[e.lane as usize];
            if lane.kind != LaneType::Driving || out.iter().any(|h| h.lane == e.lane) {
                continue;
            }
            if let Some((s, t)) = lane.segment_contains(p, e.segment as usize) {
                out.push(LaneHit { lane: e.lane, s, t });
            }
        }
    }

    /// Whether `p` lies inside a junction's outline.
    pub fn junction_at(&self, p: &Vec2) -> Option<u32> {
        self.grid.candidates(p).find_map(|e| {
            (e.segment == Entry::JUNCTION && convex_contains(&self.junctions[e.lane as usize].outline, p))
                .then_some(e.lane)
        })
    }

    /// What lies under `p`: driving surface beats sidewalk beats other paving.
    pub fn surface_at(&self, p: &Vec2) -> Surface {
        let mut best = Surface::OffRoad;
        for e in self.grid.candidates(p) {
            if e.segment == Entry::JUNCTION {
                if convex_contains(&self.junctions[e.lane as usize].outline, p) {
                    return Surface::Driving;
                }
                continue;
            }
            let lane = &self.lanes[e.lane as usize];
            let rank = match lane.kind {
                LaneType::Driving => Surface::Driving,
                LaneType::Sidewalk => Surface::Sidewalk,
                _ => Surface::OtherPaved,
            };
            if surface_rank(rank) <= surface_rank(best) {
                continue;
            }
            if lane.segment_contains(p, e.segment as usize).is_some() {
                if rank == Surface::Driving {
                    return rank;
                }
                best = rank;
            }
        }
        best
    }

    /// Among the driving lanes containing `p`, the one whose direction is
    /// closest to `heading`: (hit, absolute heading difference, rad).
    pub fn driving_lane_at(&self, p: &Vec2, heading: f64, scratch: &mut Vec<LaneHit>) -> Option<(LaneHit, f64)> {
        scratch.clear();
        self.lanes_at(p, scratch);
        let mut best: Option<(LaneHit, f64)> = None;
        for h in scratch.iter() {
            let lane = &self.lanes[h.lane as usize];
            if lane.kind != LaneType::Driving {
                continue;
            }
            let dh = crate::geom::wrap_angle(lane.centerline.heading_at(h.s) - heading).abs();
            if best.as_ref().is_none_or(|b| dh < b.1) {
                best = Some((*h, dh));
            }
        }
        best
    }

    /// Lanes reachable from `start` by following successors and legal lane
    /// changes (breadth-first), including `start`.
    pub fn reachable_from(&self, start: LaneId) -> Vec<bool> {
        let mut seen = vec![false; self.lanes.len()];
        let mut q = VecDeque::new();
        seen[start as usize] = true;
        q.push_back(start);
        while let Some(i) = q.pop_front() {
            let lane = &self.lanes[i as usize];
            let can_change = |n: &Option<LaneId>| {
                n.filter(|&n| {
                    let other = &self.lanes[n as usize];
                    lane.junction.is_none() && other.junction.is_none() && other.kind == LaneType::Driving
                })
            };
            let changes = [
                can_change(&lane.left).filter(|_| lane.left_mark.allows_change()),
                can_change(&lane.right).filter(|_| lane.right_mark.allows_change()),
            ];
            for &n in lane.successors.iter().chain(changes.iter().flatten()) {
                if !seen[n as usize] {
                    seen[n as usize] = true;
                    q.push_back(n);
                }
            }
        }
        seen
    }

    /// Counts of lanes by type, in [`LaneType::ALL`] order.
    pub fn lane_counts(&self) -> Vec<(LaneType, usize)> {
        LaneType::ALL
            .iter()
            .map(|&k| (k, self.lanes.iter().filter(|l| l.kind == k).count()))
            .collect()
    }
}

fn surface_rank(s: Surface) -> u8 {
    match s {
        Surface::OffRoad => 0,
        Surface::OtherPaved => 1,
        Surface::Sidewalk => 2,
        Surface::Driving => 3,
    }
}

/// The signed area of a polygon (positive when counter-clockwise).
fn signed_area(poly: &[Vec2]) -> f64 {
    let n = poly.len();
    (0..n).map(|i| cross(&poly[i], &poly[(i + 1) % n])).sum::<f64>() / 2.0
}

/// Point in convex counter-clockwise polygon (boundary included).
pub fn convex_contains(poly: &[Vec2], p: &Vec2) -> bool {
    if poly.len() < 3 {
        return false;
    }
    let n = poly.len();
    (0..n).all(|i| cross(&(poly[(i + 1) % n] - poly[i]), &(p - poly[i])) >= 0.0)
}

fn interp(cum: &[f64], vals: &[f64], s: f64) -> f64 {
    let i = cum.partition_point(|&c| c <= s).saturating_sub(1).min(cum.len() - 2);
    let u = ((s - cum[i]) / (cum[i + 1] - cum[i])).clamp(0.0, 1.0);
    vals[i] + (vals[i + 1] - vals[i]) * u
}

fn dedup_with_widths(pts: &[Vec2], widths: &[f64]) -> (Vec<Vec2>, Vec<f64>) {
    let mut p: Vec<Vec2> = Vec::with_capacity(pts.len());
    let mut w = Vec::with_capacity(pts.len());
    for (q, wq) in pts.iter().zip(widths) {
        if p.last().is_some_and(|l: &Vec2| (q - l).norm() < Polyline::MIN_SEGMENT_M) {
            continue;
        }
        p.push(*q);
        w.push(*wq);
    }
    (p, w)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A straight two-way road along +x: lane 0 eastbound (y in [-3.5, 0]),
    /// lane 1 westbound (y in [0, 3.5]), sidewalks beyond each.
    pub fn two_way_road(len: f64) -> MapSpec {
        let lane = |kind, pts: Vec<Vec2>, w: f64, road_lane: i32, left: MarkType, right: MarkType, opp| LaneSpec {
            road_id: 1,
            source_lane: road_lane,
            kind,
            widths: vec![w; pts.len()],
            centerline: pts,
            left_mark: left,
            right_mark: right,
            junction: None,
            successors: vec![],
            left: None,
            right: None,
            opposite: opp,
            speed_limit_mps: 13.9,
        };
        MapSpec {
            name: "two_way".into(),
            lanes: vec![
                lane(LaneType::Driving, vec![Vec2::new(0.0, -1.75), Vec2::new(len, -1.75)], 3.5, -1, MarkType::Broken, MarkType::Solid, Some(1)),
                lane(LaneType::Driving, vec![Vec2::new(len, 1.75), Vec2::new(0.0, 1.75)], 3.5, 1, MarkType::Broken, MarkType::Solid, Some(0)),
                lane(LaneType::Sidewalk, vec![Vec2::new(0.0, -4.5), Vec2::new(len, -4.5)], 2.0, -2, MarkType::None, MarkType::None, None),
                lane(LaneType::Sidewalk, vec![Vec2::new(len, 4.5), Vec2::new(0.0, 4.5)], 2.0, 2, MarkType::None, MarkType::None, None),
            ],
            ..Default::default()
        }
    }

    #[test]
    fn point_queries_on_a_straight_road() {
        let m = Map::build(two_way_road(50.0)).unwrap();
        assert_eq!(m.surface_at(&Vec2::new(10.0, -1.0)), Surface::Driving);
        assert_eq!(m.surface_at(&Vec2::new(10.0, 4.0)), Surface::Sidewalk);
        assert_eq!(m.surface_at(&Vec2::new(10.0, 8.0)), Surface::OffRoad);
        assert_eq!(m.surface_at(&Vec2::new(-10.0, 0.0)), Surface::OffRoad);
        let mut hits = Vec::new();
        m.lanes_at(&Vec2::new(10.0, -1.0), &mut hits);
        assert_eq!(hits.len(), 1);
        assert_eq!(hits[0].lane, 0);
        assert!((hits[0].s - 10.0).abs() < 1e-9 && (hits[0].t - 0.75).abs() < 1e-9);
        // Westbound lane: s runs from x = 50 down.
        hits.clear();
        m.lanes_at(&Vec2::new(10.0, 1.0), &mut hits);
        assert_eq!(hits[0].lane, 1);
        assert!((hits[0].s - 40.0).abs() < 1e-9 && (hits[0].t - 0.75).abs() < 1e-9);
        let (h, dh) = m.driving_lane_at(&Vec2::new(10.0, -1.0), 0.1, &mut hits).unwrap();
        assert_eq!(h.lane, 0);
        assert!((dh - 0.1).abs() < 1e-9);
    }

    #[test]
    fn point_queries_match_brute_force() {
        let m = Map::build(two_way_road(50.0)).unwrap();
        let mut hits = Vec::new();
        for ix in -10..70 {
            for iy in -30..30 {
                let p = Vec2::new(ix as f64 * 0.9, iy as f64 * 0.3);
                hits.clear();
                m.lanes_at(&p, &mut hits);
                let brute: Vec<u32> = m.lanes().iter().filter(|l| l.contains(&p).is_some()).map(|l| l.id).collect();
                let mut got: Vec<u32> = hits.iter().map(|h| h.lane).collect();
                got.sort();
                assert_eq!(got, brute, "at {p:?}");
            }
        }
    }

    #[test]
    fn bad_specs_name_the_problem() {
        let mut s = two_way_road(50.0);
        s.lanes[1].widths[0] = -1.0;
        let e = Map::build(s).unwrap_err().to_string();
        assert!(e.contains("lane 1") && e.contains("-1"), "{e}");

        let mut s = two_way_road(50.0);
        s.lanes[0].successors = vec![17];
        let e = Map::build(s).unwrap_err().to_string();
        assert!(e.contains("successor 17"), "{e}");

        let mut s = two_way_road(50.0);
        s.lanes[2].centerline[1].x = f64::NAN;
        let e = Map::build(s).unwrap_err().to_string();
        assert!(e.contains("lane 2") && e.contains("not finite"), "{e}");

        let mut s = two_way_road(50.0);
        s.lanes[0].centerline[1].x = 1e300;
        assert!(Map::build(s).unwrap_err().to_string().contains("1000 km"));

        let mut s = two_way_road(50.0);
        s.lanes[0].widths.pop();
        assert!(Map::build(s).unwrap_err().to_string().contains("widths"));

        assert!(Map::build(MapSpec::default()).is_err());
    }

    #[test]
    fn predecessors_are_derived() {
        let mut s = two_way_road(50.0);
        s.lanes[0].successors = vec![1];
        let m = Map::build(s).unwrap();
        assert_eq!(m.lane(1).predecessors, vec![0]);
        let r = m.reachable_from(0);
        assert!(r[0] && r[1] && !r[2]);
    }

    #[test]
    fn clockwise_junction_outline_is_normalised() {
        let mut s = two_way_road(50.0);
        s.junctions.push(Junction {
            id: 0,
            source_id: 7,
            outline: vec![Vec2::new(60.0, 0.0), Vec2::new(60.0, 10.0), Vec2::new(70.0, 10.0), Vec2::new(70.0, 0.0)],
        });
        let m = Map::build(s).unwrap();
        assert_eq!(m.junction_at(&Vec2::new(65.0, 5.0)), Some(0));
        assert_eq!(m.surface_at(&Vec2::new(65.0, 5.0)), Surface::Driving);
    }

    #[test]
    fn convex_polygon_test() {
        let sq = [Vec2::new(0.0, 0.0), Vec2::new(2.0, 0.0), Vec2::new(2.0, 2.0), Vec2::new(0.0, 2.0)];
        assert!(convex_contains(&sq, &Vec2::new(1.0, 1.0)));
        assert!(!convex_contains(&sq, &Vec2::new(3.0, 1.0)));
    }
}
