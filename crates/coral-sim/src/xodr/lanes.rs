//! Lanes: lane sections sampled into centerlines with widths, chained into
//! lanes across sections, and linked into a lane graph through road links and
//! junction connections.
//!
//! # From OpenDRIVE lanes to [`LaneSpec`]s
//!
//! 1. **Degenerate sections.** Lane sections shorter than
//!    [`MIN_SECTION_M`] (CARLA's Town05 has hundreds of 0-3 cm sections) are
//!    removed: the previous section is extended over them (the next one, for
//!    a road's first section) and the lane links across them are composed,
//!    so the graph is unchanged.
//! 2. **Sampling.** Each section is sampled along s: every geometry, lane
//!    offset and width record start is a sample; between those, curved or
//!    non-linear stretches every `sample_step_m` (default 1 m), straight and
//!    linear ones every 2 m. At each sample the reference pose is evaluated
//!    once and every lane's inner and outer border `t` follow from the lane
//!    offset and the widths (or borders) of the lanes inside it.
//! 3. **Chaining.** A lane continues into the next section of its road when
//!    the link between them is one-to-one and the type is the same; each such
//!    chain becomes one [`LaneSpec`]. Right lanes (id < 0) run along the
//!    reference line, left lanes against it (the other way round on roads
//!    with `rule="LHT"`).
//! 4. **Graph.** Lane ends are joined by intra-road lane links, road links
//!    (lane `<link>`s of the boundary sections; `contactPoint` inferred from
//!    the nearer end when missing) and junction `<connection>`s (`laneLink`
//!    from the incoming road's end that touches the junction to the
//!    connecting road's `contactPoint` end). A join becomes a successor edge
//!    between two driving lanes when it runs from the exit of one to the
//!    entry of the other; joins that meet exit-to-exit or entry-to-entry are
//!    counted as conflicts and dropped.
//! 5. **Neighbours.** `left` / `right` are the adjacent same-direction
//!    driving lanes (the one overlapping most of the lane's length); `opposite`
//!    is the lane across the centre lane when both innermost lanes (ids 1 and
//!    -1) drive and run opposite ways.
//! 6. **Marks.** OpenDRIVE stores a lane's `roadMark` on its outer edge; the
//!    inner edge's mark is the inner neighbour's (or the centre lane's). The
//!    mark covering most of the lane's length is used for each side. Double
//!    lines are read from the inside out (the centre lane's from left to right
//!    along +s) and turned into this lane's perspective (the line nearer the
//!    lane first: `solid broken` on the near side is
//!    [`MarkType::SolidBroken`]).
//!
//! # Widths
//!
//! Widths of exactly or nearly zero are legitimate where lanes open or close;
//! every vertex width is clamped to at least [`MIN_WIDTH_M`] for the map. A
//! lane whose width is negative at every sample of a section (beyond 1e-9 m)
//! is an error; negative dips elsewhere are clamped to zero when the borders
//! of the lanes outside it are computed. Non-finite or out-of-range results
//! (huge coefficients) are errors naming the road, section and lane.

use std::collections::HashMap;

use super::geometry::Cubic;
use super::parse::{Contact, ElemKind, Line, MarkRaw, RawDoc, RawLane, RawRoad, MAX_COORD_M};
use crate::error::{Result, SimError};
use crate::geom::Vec2;
use crate::map::{Junction, LaneId, LaneSpec, LaneType, MarkType};

/// Lane sections shorter than this are folded into their neighbours, metres.
pub const MIN_SECTION_M: f64 = 0.1;
/// Smallest vertex width handed to the map, metres.
pub const MIN_WIDTH_M: f64 = 0.01;
/// Lanes shorter than this are dropped (their links bridged), metres.
pub const MIN_LANE_M: f64 = 1e-3;
/// Sample spacing on straight stretches with linear widths, metres.
pub const LINE_STEP_M: f64 = 2.0;
/// Widest lane accepted, metres.
pub const MAX_WIDTH_M: f64 = 1000.0;
/// Most lane samples (samples times lanes, over all sections) a map may need.
pub const MAX_LANE_SAMPLES: usize = 20_000_000;
/// Speed limit of lanes whose road and lanes give none (30 km/h).
pub const DEFAULT_SPEED_MPS: f64 = 30.0 / 3.6;

/// A lane section after cleanup: the s range it is sampled over.
#[derive(Debug, Clone)]
pub(crate) struct Sec {
    pub s0: f64,
    pub s1: f64,
    /// The section's own s range: lane offset and widths are evaluated
    /// clamped to it, so a section extended over folded neighbours keeps its
    /// lateral layout there.
    pub eval_lo: f64,
    pub eval_hi: f64,
    pub left: Vec<RawLane>,
    pub right: Vec<RawLane>,
    pub center_marks: Vec<(f64, MarkRaw)>,
}

impl Sec {
    pub fn lane(&self, id: i32) -> Option<&RawLane> {
        if id > 0 {
            self.left.get((id - 1) as usize).filter(|l| l.id == id).or_else(|| self.left.iter().find(|l| l.id == id))
        } else if id < 0 {
            self.right.get((-id - 1) as usize).filter(|l| l.id == id).or_else(|| self.right.iter().find(|l| l.id == id))
        } else {
            None
        }
    }

    pub fn lanes(&self) -> impl Iterator<Item = &RawLane> {
        self.left.iter().chain(self.right.iter())
    }
}

/// One road after section cleanup, with its lane links as id pairs.
#[derive(Debug, Clone)]
pub(crate) struct RoadPrep {
    pub secs: Vec<Sec>,
    /// `links[k]`: (lane in secs[k], lane in secs[k + 1]).
    pub links: Vec<Vec<(i32, i32)>>,
    /// (lane in secs[0], lane of the predecessor road).
    pub start_links: Vec<(i32, i32)>,
    /// (lane in the last section, lane of the successor road).
    pub end_links: Vec<(i32, i32)>,
    /// Original first / last section lane id -> current first / last ids.
    pub start_alias: HashMap<i32, Vec<i32>>,
    pub end_alias: HashMap<i32, Vec<i32>>,
    pub removed_sections: usize,
}

impl RoadPrep {
    pub fn section_at(&self, s: f64) -> usize {
        self.secs.partition_point(|k| k.s0 <= s).saturating_sub(1)
    }
}

/// Sampled geometry of one section.
#[derive(Debug, Clone)]
pub(crate) struct SecGeom {
    pub pose: Vec<(f64, f64, f64)>,
    /// Per lane of the section (left lanes then right lanes, in `Sec` order):
    /// (id, inner border t, outer border t) per sample.
    pub lanes: Vec<(i32, Vec<f64>, Vec<f64>)>,
}

impl SecGeom {
    pub fn lane(&self, id: i32) -> Option<(&[f64], &[f64])> {
        self.lanes.iter().find(|l| l.0 == id).map(|l| (l.1.as_slice(), l.2.as_slice()))
    }
}

#[inline]
pub(crate) fn world(pose: (f64, f64, f64), t: f64) -> Vec2 {
    let (x, y, h) = pose;
    Vec2::new(x - h.sin() * t, y + h.cos() * t)
}

/// Per-lane facts the signal and scene code need.
#[derive(Debug, Clone)]
pub(crate) struct LaneMeta {
    pub road: u32,
    pub forward: bool,
    /// Whether the map lane's left boundary (in centerline direction) is its
    /// OpenDRIVE outer edge.
    pub outer_is_left: bool,
    /// Whether no lane lies beyond it on its side (most of its length).
    pub outermost: bool,
    /// Type of the lane inside it (toward the centre lane), most of its length.
    pub inner_kind: Option<LaneType>,
    pub derived: bool,
}

#[derive(Debug, Clone, Default)]
pub(crate) struct GraphStats {
    pub removed_sections: usize,
    pub link_conflicts: usize,
    pub link_gaps: usize,
    pub max_link_gap_m: f64,
    pub dropped_lanes: usize,
    /// Lane links of non-driving lanes to lanes that do not exist (ignored).
    pub dangling_lane_links: usize,
}

pub(crate) struct LaneGraph {
    pub lanes: Vec<LaneSpec>,
    pub meta: Vec<LaneMeta>,
    pub junctions: Vec<Junction>,
    /// Junction index of each road (attribute or connecting road).
    pub road_junction: Vec<Option<usize>>,
    /// (road, section, lane id) -> lane index.
    pub node_lane: HashMap<(u32, u32, i32), LaneId>,
    pub roads: Vec<RoadPrep>,
    pub geoms: Vec<Vec<SecGeom>>,
    pub stats: GraphStats,
}

fn road_ctx(file: &str, road: &RawRoad) -> String {
    format!("{file}: road {}", road.id)
}

fn compose(a: &[(i32, i32)], b: &[(i32, i32)]) -> Vec<(i32, i32)> {
    let mut out = Vec::new();
    for &(x, y) in a {
        for &(y2, z) in b {
            if y == y2 && !out.contains(&(x, z)) {
                out.push((x, z));
            }
        }
    }
    out
}

/// Section cleanup and link extraction for one road.
fn prep_road(file: &str, road: &RawRoad, dangling: &mut usize) -> Result<RoadPrep> {
    let ctx = road_ctx(file, road);
    let n = road.sections.len();
    let mut secs: Vec<Sec> = Vec::with_capacity(n);
    for (k, raw) in road.sections.iter().enumerate() {
        let s1 = if k + 1 < n { road.sections[k + 1].s } else { road.length };
        let mut sec = Sec { s0: raw.s, s1, eval_lo: raw.s, eval_hi: s1, left: raw.left.clone(), right: raw.right.clone(), center_marks: raw.center_marks.clone() };
        // singleSide: the side a section leaves out continues from the
        // previous section.
        if raw.single_side && k > 0 {
            let prev = &secs[k - 1];
            let inherit = |v: &[RawLane]| -> Vec<RawLane> {
                v.iter().map(|l| RawLane { pred: vec![l.id], succ: Vec::new(), ..l.clone() }).collect()
            };
            if sec.left.is_empty() {
                sec.left = inherit(&prev.left);
            }
            if sec.right.is_empty() {
                sec.right = inherit(&prev.right);
            }
        }
        secs.push(sec);
    }
    // Links between consecutive sections, from both sides' declarations.
    let mut links = Vec::with_capacity(n.saturating_sub(1));
    for k in 0..n.saturating_sub(1) {
        let (a, b) = (&secs[k], &secs[k + 1]);
        let mut v: Vec<(i32, i32)> = Vec::new();
        let mut declared = false;
        for l in a.lanes() {
            for &m in &l.succ {
                declared = true;
                if b.lane(m).is_none() {
                    if l.kind == LaneType::Driving {
                        return Err(SimError::map(format!("{ctx} lane section {k} lane {}", l.id), format!(
                            "<link> at line {}: successor lane {m} does not exist in the next lane section", l.line)));
                    }
                    *dangling += 1;
                    continue;
                }
                if !v.contains(&(l.id, m)) {
                    v.push((l.id, m));
                }
            }
        }
        for l in b.lanes() {
            for &m in &l.pred {
                declared = true;
                if a.lane(m).is_none() {
                    if l.kind == LaneType::Driving {
                        return Err(SimError::map(format!("{ctx} lane section {} lane {}", k + 1, l.id), format!(
                            "<link> at line {}: predecessor lane {m} does not exist in the previous lane section", l.line)));
                    }
                    *dangling += 1;
                    continue;
                }
                if !v.contains(&(m, l.id)) {
                    v.push((m, l.id));
                }
            }
        }
        if !declared {
            // No lane links at all across this boundary: continue lanes by id.
            for l in a.lanes() {
                if b.lane(l.id).is_some_and(|m| m.kind == l.kind) {
                    v.push((l.id, l.id));
                }
            }
        }
        links.push(v);
    }
    let start_links: Vec<(i32, i32)> = secs[0].lanes().flat_map(|l| l.pred.iter().map(move |&p| (l.id, p))).collect();
    let end_links: Vec<(i32, i32)> = secs[n - 1].lanes().flat_map(|l| l.succ.iter().map(move |&p| (l.id, p))).collect();
    let start_alias: HashMap<i32, Vec<i32>> = secs[0].lanes().map(|l| (l.id, vec![l.id])).collect();
    let end_alias: HashMap<i32, Vec<i32>> = secs[n - 1].lanes().map(|l| (l.id, vec![l.id])).collect();
    let mut prep = RoadPrep { secs, links, start_links, end_links, start_alias, end_alias, removed_sections: 0 };

    // Fold degenerate sections into their neighbours.
    let mut k = 0;
    while k < prep.secs.len() && prep.secs.len() > 1 {
        if prep.secs[k].s1 - prep.secs[k].s0 >= MIN_SECTION_M {
            k += 1;
            continue;
        }
        let last = prep.secs.len() - 1;
        if k == 0 {
            let l0 = prep.links.remove(0);
            let rev: Vec<(i32, i32)> = l0.iter().map(|&(x, y)| (y, x)).collect();
            prep.start_links = compose(&rev, &prep.start_links);
            for cur in prep.start_alias.values_mut() {
                let mut next = Vec::new();
                for &(x, y) in &l0 {
                    if cur.contains(&x) && !next.contains(&y) {
                        next.push(y);
                    }
                }
                *cur = next;
            }
            let s0 = prep.secs[0].s0;
            prep.secs.remove(0);
            prep.secs[0].s0 = s0;
        } else if k == last {
            let lk = prep.links.pop().unwrap();
            prep.end_links = compose(&lk, &prep.end_links);
            for cur in prep.end_alias.values_mut() {
                let mut next = Vec::new();
                for &(x, y) in &lk {
                    if cur.contains(&y) && !next.contains(&x) {
                        next.push(x);
                    }
                }
                *cur = next;
            }
            let s1 = prep.secs[k].s1;
            prep.secs.pop();
            prep.secs[k - 1].s1 = s1;
        } else {
            let b = prep.links.remove(k);
            prep.links[k - 1] = compose(&prep.links[k - 1], &b);
            let s1 = prep.secs[k].s1;
            prep.secs.remove(k);
            prep.secs[k - 1].s1 = s1;
        }
        prep.removed_sections += 1;
    }
    Ok(prep)
}

/// Value of a piecewise cubic; before the first record its start value.
fn eval_records(recs: &[Cubic], s: f64) -> f64 {
    let i = recs.partition_point(|r| r.s0 <= s);
    if i == 0 {
        recs[0].eval(recs[0].s0)
    } else {
        recs[i - 1].eval(s)
    }
}

/// [`eval_records`] for a section whose own range is `[lo, hi]`: clamped to
/// it, and at `s >= hi` the left limit (records starting before `hi`).
fn eval_in(recs: &[Cubic], s: f64, lo: f64, hi: f64) -> f64 {
    if s >= hi && hi > lo {
        let i = recs.partition_point(|r| r.s0 < hi);
        if i == 0 {
            recs[0].eval(recs[0].s0)
        } else {
            recs[i - 1].eval(hi)
        }
    } else {
        eval_records(recs, s.max(lo))
    }
}

fn record_at(recs: &[Cubic], s: f64) -> Option<&Cubic> {
    if recs.is_empty() {
        return None;
    }
    Some(&recs[recs.partition_point(|r| r.s0 <= s).saturating_sub(1)])
}

/// Samples one section: s values, reference poses and lane borders.
fn sample_section(ctx: &str, road: &RawRoad, k: usize, sec: &Sec, step: f64) -> Result<SecGeom> {
    let (a, b) = (sec.s0, sec.s1);
    let mut brk = vec![a, b, sec.eval_lo, sec.eval_hi];
    for g in &road.refline.geoms {
        brk.push(g.s0);
    }
    for o in &road.lane_offsets {
        brk.push(o.s0);
    }
    for l in sec.lanes() {
        brk.extend(l.widths.iter().map(|w| w.s0));
        brk.extend(l.borders.iter().map(|w| w.s0));
    }
    brk.retain(|&s| s >= a && s <= b);
    brk.sort_by(f64::total_cmp);
    brk.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
    let mut ss = Vec::new();
    for w in brk.windows(2) {
        let (p, q) = (w[0], w[1]);
        let mid = 0.5 * (p + q);
        let g = &road.refline.geoms[road.refline.index_at(mid)];
        let linear = g.is_straight()
            && record_at(&road.lane_offsets, mid).is_none_or(Cubic::is_linear)
            && sec.lanes().all(|l| {
                record_at(&l.widths, mid).is_none_or(Cubic::is_linear) && record_at(&l.borders, mid).is_none_or(Cubic::is_linear)
            });
        let h = if linear { LINE_STEP_M } else { step };
        let n = ((q - p) / h).ceil().max(1.0) as usize;
        for i in 0..n {
            ss.push(p + (q - p) * i as f64 / n as f64);
        }
    }
    ss.push(b);
    if ss.len() < 2 {
        ss.push(b);
    }
    let mut pose = Vec::with_capacity(ss.len());
    for &s in &ss {
        let p = road.refline.pose(s);
        if !(p.0.is_finite() && p.1.is_finite() && p.2.is_finite()) || p.0.abs() > MAX_COORD_M || p.1.abs() > MAX_COORD_M {
            return Err(SimError::map(ctx, format!(
                "reference line at s = {s:.3} is not finite or over 1000 km from the origin ({}, {})", p.0, p.1)));
        }
        pose.push(p);
    }
    // Lateral layout evaluated inside the section's own range: at and beyond
    // its end, the records in force just before the end (not a record that
    // starts exactly there, which belongs to the next section).
    let (lo, hi) = (sec.eval_lo, sec.eval_hi.max(sec.eval_lo));
    let layout = |recs: &[Cubic], s: f64| eval_in(recs, s, lo, hi);
    let offsets: Vec<f64> = ss.iter().map(|&s| if road.lane_offsets.is_empty() { 0.0 } else { layout(&road.lane_offsets, s) }).collect();
    let mut lanes = Vec::with_capacity(sec.left.len() + sec.right.len());
    for (side, list) in [(1.0f64, &sec.left), (-1.0f64, &sec.right)] {
        let mut t_cur = offsets.clone();
        for l in list.iter() {
            let lctx = || format!("{ctx} lane section {k} lane {}", l.id);
            let mut t_in = Vec::with_capacity(ss.len());
            let mut t_out = Vec::with_capacity(ss.len());
            let mut max_w = f64::NEG_INFINITY;
            for (i, &s) in ss.iter().enumerate() {
                let inner = t_cur[i];
                let w = if !l.widths.is_empty() {
                    layout(&l.widths, s)
                } else {
                    // Border: outer edge distance from the centre lane.
                    let out = offsets[i] + side * layout(&l.borders, s);
                    side * (out - inner)
                };
                if !w.is_finite() || w.abs() > MAX_WIDTH_M {
                    return Err(SimError::map(lctx(), format!("width at s = {s:.3} is {w}")));
                }
                max_w = max_w.max(w);
                let outer = inner + side * w.max(0.0);
                t_in.push(inner);
                t_out.push(outer);
                t_cur[i] = outer;
            }
            if max_w < -1e-9 {
                return Err(SimError::map(lctx(), format!(
                    "<lane> at line {}: width is negative over the whole lane section (at most {max_w} m)", l.line)));
            }
            lanes.push((l.id, t_in, t_out));
        }
    }
    // Keep `lanes` in Sec order: left lanes then right lanes.
    Ok(SecGeom { pose, lanes })
}

/// Index of a lane run: chained lanes of consecutive sections of a road.
#[derive(Debug, Clone)]
struct Run {
    road: u32,
    k0: u32,
    ids: Vec<i32>,
    kind: LaneType,
    forward: bool,
}

impl Run {
    fn k1(&self) -> u32 {
        self.k0 + self.ids.len() as u32 - 1
    }
    fn exit(&self) -> Contact {
        if self.forward { Contact::End } else { Contact::Start }
    }
}

type Node = (u32, u32, i32);

/// Perspective of a mark record relative to the lane it bounds.
#[derive(Clone, Copy)]
enum Persp {
    /// The lane's own (outer-edge) mark: first line is nearest.
    Own,
    /// The inner neighbour's outer mark: second line is nearest.
    Neighbour,
    /// The centre lane's mark (left to right along +s), for a lane on the
    /// left (`true`) or right side.
    Center(bool),
}

fn mark_type(m: MarkRaw, p: Persp) -> MarkType {
    match m {
        MarkRaw::None => MarkType::None,
        MarkRaw::Single(Line::Solid) => MarkType::Solid,
        MarkRaw::Single(Line::Broken) => MarkType::Broken,
        MarkRaw::Double(a, b) => {
            let near_first = match p {
                Persp::Own => true,
                Persp::Neighbour => false,
                Persp::Center(left) => left,
            };
            let (near, far) = if near_first { (a, b) } else { (b, a) };
            match (near, far) {
                (Line::Solid, Line::Solid) => MarkType::DoubleSolid,
                (Line::Broken, Line::Broken) => MarkType::Broken,
                (Line::Solid, Line::Broken) => MarkType::SolidBroken,
                (Line::Broken, Line::Solid) => MarkType::BrokenSolid,
            }
        }
    }
}

/// Adds the coverage of mark records over [s0, s1] to `acc`.
fn accumulate_marks(acc: &mut Vec<(MarkType, f64)>, recs: &[(f64, MarkRaw)], s0: f64, s1: f64, p: Persp) {
    let mut add = |m: MarkType, len: f64| {
        if len <= 0.0 {
            return;
        }
        if let Some(e) = acc.iter_mut().find(|e| e.0 == m) {
            e.1 += len;
        } else {
            acc.push((m, len));
        }
    };
    if recs.is_empty() {
        add(MarkType::None, s1 - s0);
        return;
    }
    for (i, &(s, m)) in recs.iter().enumerate() {
        let start = if i == 0 { s0 } else { s.max(s0) };
        let end = recs.get(i + 1).map_or(s1, |r| r.0.min(s1));
        add(mark_type(m, p), end - start);
    }
}

fn dominant(acc: &[(MarkType, f64)]) -> MarkType {
    let mut best = (MarkType::None, -1.0);
    for &(m, l) in acc {
        if l > best.1 {
            best = (m, l);
        }
    }
    best.0
}

/// Lane id adjacent toward +t / -t of lane `l` (across the centre lane too).
fn plus_t(l: i32) -> i32 {
    if l == -1 { 1 } else { l + 1 }
}
fn minus_t(l: i32) -> i32 {
    if l == 1 { -1 } else { l - 1 }
}
fn inner_id(l: i32) -> i32 {
    if l < 0 { l + 1 } else { l - 1 }
}

/// Builds the lane graph of a parsed document.
pub(crate) fn build(file: &str, doc: &RawDoc, step: f64) -> Result<LaneGraph> {
    let mut stats = GraphStats::default();
    // Road -> junction and dangling-reference checks.
    let mut road_junction: Vec<Option<usize>> = Vec::with_capacity(doc.roads.len());
    for road in &doc.roads {
        let j = match &road.junction {
            None => None,
            Some(j) => Some(*doc.junction_index.get(j).ok_or_else(|| {
                SimError::map(road_ctx(file, road), format!("<road> at line {}: junction {j} does not exist", road.line))
            })?),
        };
        road_junction.push(j);
        for l in [&road.pred, &road.succ].into_iter().flatten() {
            let ok = match l.kind {
                ElemKind::Road => doc.road_index.contains_key(&l.id),
                ElemKind::Junction => doc.junction_index.contains_key(&l.id),
            };
            if !ok {
                let what = if l.kind == ElemKind::Road { "road" } else { "junction" };
                return Err(SimError::map(road_ctx(file, road), format!("<link> at line {}: linked {what} {} does not exist", l.line, l.id)));
            }
        }
    }
    for (ji, j) in doc.junctions.iter().enumerate() {
        for c in &j.connections {
            for r in [&c.incoming, &c.connecting] {
                if !doc.road_index.contains_key(r) {
                    return Err(SimError::map(format!("{file}: junction {} connection {}", j.id, c.id), format!(
                        "<connection> at line {}: road {r} does not exist", c.line)));
                }
            }
            let ci = doc.road_index[&c.connecting];
            if road_junction[ci].is_none() {
                road_junction[ci] = Some(ji);
            }
        }
    }

    // Per-road cleanup and sampling.
    let mut work = 0usize;
    let mut roads = Vec::with_capacity(doc.roads.len());
    let mut geoms = Vec::with_capacity(doc.roads.len());
    for road in &doc.roads {
        let ctx = road_ctx(file, road);
        let end = road.refline.end();
        if end + 1e-3 < road.length && road.length - end > 0.01 * road.length.max(1.0) {
            return Err(SimError::map(&ctx, format!(
                "<road> at line {}: planView ends at s = {end:.3} but the road is {:.3} m long", road.line, road.length)));
        }
        let prep = prep_road(file, road, &mut stats.dangling_lane_links)?;
        stats.removed_sections += prep.removed_sections;
        let mut g = Vec::with_capacity(prep.secs.len());
        for (k, sec) in prep.secs.iter().enumerate() {
            let sg = sample_section(&ctx, road, k, sec, step)?;
            work += sg.pose.len() * (1 + sg.lanes.len());
            if work > MAX_LANE_SAMPLES {
                return Err(SimError::map(&ctx, format!(
                    "the map needs more than {MAX_LANE_SAMPLES} lane samples (roads too long or too many lanes)")));
            }
            g.push(sg);
        }
        roads.push(prep);
        geoms.push(g);
    }

    // Runs.
    let mut runs: Vec<Run> = Vec::new();
    let mut node_run: HashMap<Node, u32> = HashMap::new();
    for (ri, (road, prep)) in doc.roads.iter().zip(&roads).enumerate() {
        let nsec = prep.secs.len();
        // next[k][id] = id in k+1 when the link is one-to-one and same type.
        let mut next: Vec<HashMap<i32, i32>> = vec![HashMap::new(); nsec];
        let mut has_prev: Vec<HashMap<i32, ()>> = vec![HashMap::new(); nsec];
        for k in 0..nsec.saturating_sub(1) {
            let lk = &prep.links[k];
            for &(x, y) in lk {
                let outs = lk.iter().filter(|e| e.0 == x).count();
                let ins = lk.iter().filter(|e| e.1 == y).count();
                let same = prep.secs[k].lane(x).map(|l| l.kind) == prep.secs[k + 1].lane(y).map(|l| l.kind);
                if outs == 1 && ins == 1 && same {
                    next[k].insert(x, y);
                    has_prev[k + 1].insert(y, ());
                }
            }
        }
        for (k, sec) in prep.secs.iter().enumerate() {
            for l in sec.lanes() {
                if has_prev[k].contains_key(&l.id) {
                    continue;
                }
                let mut ids = vec![l.id];
                let mut kk = k;
                while let Some(&y) = next[kk].get(ids.last().unwrap()) {
                    ids.push(y);
                    kk += 1;
                }
                let forward = (l.id < 0) != road.lht;
                let run = Run { road: ri as u32, k0: k as u32, ids, kind: l.kind, forward };
                let id = runs.len() as u32;
                for (i, &lid) in run.ids.iter().enumerate() {
                    node_run.insert((ri as u32, k as u32 + i as u32, lid), id);
                }
                runs.push(run);
            }
        }
    }

    // Run geometry.
    let mut lanes: Vec<LaneSpec> = Vec::with_capacity(runs.len());
    let mut meta: Vec<LaneMeta> = Vec::with_capacity(runs.len());
    for run in &runs {
        let road = &doc.roads[run.road as usize];
        let prep = &roads[run.road as usize];
        let mut pts: Vec<Vec2> = Vec::new();
        let mut widths: Vec<f64> = Vec::new();
        for (i, &lid) in run.ids.iter().enumerate() {
            let k = run.k0 as usize + i;
            let g = &geoms[run.road as usize][k];
            let (t_in, t_out) = g.lane(lid).expect("sampled lane");
            for j in 0..g.pose.len() {
                let p = world(g.pose[j], 0.5 * (t_in[j] + t_out[j]));
                let w = (t_out[j] - t_in[j]).abs().max(MIN_WIDTH_M);
                if pts.last().is_some_and(|q: &Vec2| (p - q).norm() < 1e-6) {
                    continue;
                }
                if !(p.x.is_finite() && p.y.is_finite()) || p.x.abs() > MAX_COORD_M || p.y.abs() > MAX_COORD_M {
                    return Err(SimError::map(format!("{} lane section {k} lane {lid}", road_ctx(file, road)), format!(
                        "centerline point ({}, {}) is not finite or over 1000 km from the origin", p.x, p.y)));
                }
                pts.push(p);
                widths.push(w);
            }
        }
        if !run.forward {
            pts.reverse();
            widths.reverse();
        }
        // Marks, speed, outermost, inner kind.
        let (mut outer, mut inner) = (Vec::new(), Vec::new());
        let mut out_len = (0.0, 0.0);
        let mut inner_kinds: Vec<(Option<LaneType>, f64)> = Vec::new();
        for (i, &lid) in run.ids.iter().enumerate() {
            let sec = &prep.secs[run.k0 as usize + i];
            let lane = sec.lane(lid).unwrap();
            accumulate_marks(&mut outer, &lane.marks, sec.s0, sec.s1, Persp::Own);
            let ii = inner_id(lid);
            let len = sec.s1 - sec.s0;
            if ii == 0 {
                accumulate_marks(&mut inner, &sec.center_marks, sec.s0, sec.s1, Persp::Center(lid > 0));
            } else if let Some(n) = sec.lane(ii) {
                accumulate_marks(&mut inner, &n.marks, sec.s0, sec.s1, Persp::Neighbour);
            } else {
                accumulate_marks(&mut inner, &[], sec.s0, sec.s1, Persp::Own);
            }
            let ik = if ii == 0 { None } else { sec.lane(ii).map(|l| l.kind) };
            if let Some(e) = inner_kinds.iter_mut().find(|e| e.0 == ik) {
                e.1 += len;
            } else {
                inner_kinds.push((ik, len));
            }
            let outermost = sec.lane(if lid > 0 { lid + 1 } else { lid - 1 }).is_none();
            if outermost {
                out_len.0 += len;
            } else {
                out_len.1 += len;
            }
        }
        let l0 = run.ids[0];
        let outer_is_driver_right = run.forward == (l0 < 0);
        let (left_mark, right_mark) = if outer_is_driver_right {
            (dominant(&inner), dominant(&outer))
        } else {
            (dominant(&outer), dominant(&inner))
        };
        let s_start = prep.secs[run.k0 as usize].s0;
        let first = prep.secs[run.k0 as usize].lane(l0).unwrap();
        let speed = first
            .speed
            .iter()
            .rev()
            .find(|r| r.0 <= s_start + 1e-6)
            .or(first.speed.first())
            .map(|r| r.1)
            .or_else(|| road.speed.iter().rev().find(|r| r.0 <= s_start + 1e-6).or(road.speed.first()).map(|r| r.1));
        let inner_kind = inner_kinds.iter().fold((None, -1.0), |b, e| if e.1 > b.1 { (e.0, e.1) } else { b }).0;
        lanes.push(LaneSpec {
            road_id: road.num_id,
            source_lane: l0,
            kind: run.kind,
            centerline: pts,
            widths,
            left_mark,
            right_mark,
            junction: road_junction[run.road as usize].map(|j| j as u32),
            successors: Vec::new(),
            left: None,
            right: None,
            opposite: None,
            speed_limit_mps: speed.unwrap_or(f64::NAN),
        });
        meta.push(LaneMeta {
            road: run.road,
            forward: run.forward,
            outer_is_left: (l0 > 0) == run.forward,
            outermost: out_len.0 >= out_len.1,
            inner_kind,
            derived: false,
        });
    }

    // Joins between run ends.
    let mut joins: Vec<((Node, Contact), (Node, Contact))> = Vec::new();
    let end_point = |ri: usize, c: Contact| -> Vec2 {
        let r = &doc.roads[ri];
        let p = r.refline.pose(if c == Contact::Start { 0.0 } else { r.length });
        Vec2::new(p.0, p.1)
    };
    let end_sec = |ri: usize, c: Contact| -> u32 { if c == Contact::Start { 0 } else { roads[ri].secs.len() as u32 - 1 } };
    let alias = |ri: usize, c: Contact, id: i32| -> Option<&Vec<i32>> {
        if c == Contact::Start { roads[ri].start_alias.get(&id) } else { roads[ri].end_alias.get(&id) }
    };
    for (ri, prep) in roads.iter().enumerate() {
        for k in 0..prep.links.len() {
            for &(x, y) in &prep.links[k] {
                let a = (ri as u32, k as u32, x);
                let b = (ri as u32, k as u32 + 1, y);
                if node_run[&a] != node_run[&b] {
                    joins.push(((a, Contact::End), (b, Contact::Start)));
                }
            }
        }
        let road = &doc.roads[ri];
        for (own_end, link, list) in [(Contact::Start, &road.pred, &prep.start_links), (Contact::End, &road.succ, &prep.end_links)] {
            let Some(link) = link else { continue };
            if link.kind != ElemKind::Road {
                continue;
            }
            let qi = doc.road_index[&link.id];
            let contact = link.contact.unwrap_or_else(|| {
                let p = end_point(ri, own_end);
                if (end_point(qi, Contact::Start) - p).norm() <= (end_point(qi, Contact::End) - p).norm() { Contact::Start } else { Contact::End }
            });
            for &(own, other) in list {
                let Some(targets) = alias(qi, contact, other) else {
                    let own_sec = &prep.secs[end_sec(ri, own_end) as usize];
                    if own_sec.lane(own).is_some_and(|l| l.kind != LaneType::Driving) {
                        stats.dangling_lane_links += 1;
                        continue;
                    }
                    return Err(SimError::map(format!("{}: road {} lane {own}", file, road.id), format!(
                        "<link> at line {}: lane {other} does not exist at the {} of road {}", link.line,
                        if contact == Contact::Start { "start" } else { "end" }, link.id)));
                };
                let a = (ri as u32, end_sec(ri, own_end), own);
                for &t in targets {
                    joins.push(((a, own_end), ((qi as u32, end_sec(qi, contact), t), contact)));
                }
            }
        }
    }
    for j in &doc.junctions {
        for c in &j.connections {
            let ii = doc.road_index[&c.incoming];
            let ci = doc.road_index[&c.connecting];
            let inc = &doc.roads[ii];
            let is_j = |l: &Option<super::parse::Link>| l.as_ref().is_some_and(|l| l.kind == ElemKind::Junction && l.id == j.id);
            let (at_start, at_end) = (is_j(&inc.pred), is_j(&inc.succ));
            let c_contact = c.contact;
            let guess_c = |p: Vec2| {
                if (end_point(ci, Contact::Start) - p).norm() <= (end_point(ci, Contact::End) - p).norm() { Contact::Start } else { Contact::End }
            };
            let (i_end, c_end) = match (at_start, at_end, c_contact) {
                (true, false, Some(cc)) => (Contact::Start, cc),
                (false, true, Some(cc)) => (Contact::End, cc),
                (true, false, None) => (Contact::Start, guess_c(end_point(ii, Contact::Start))),
                (false, true, None) => (Contact::End, guess_c(end_point(ii, Contact::End))),
                _ => {
                    // Ambiguous: pick the pair of ends that are closest.
                    let mut best = (f64::INFINITY, Contact::Start, Contact::Start);
                    for ie in [Contact::Start, Contact::End] {
                        for ce in [Contact::Start, Contact::End] {
                            if c_contact.is_some_and(|cc| cc != ce) {
                                continue;
                            }
                            let d = (end_point(ii, ie) - end_point(ci, ce)).norm();
                            if d < best.0 {
                                best = (d, ie, ce);
                            }
                        }
                    }
                    (best.1, best.2)
                }
            };
            for &(from, to) in &c.lane_links {
                let ctx = || format!("{file}: junction {} connection {}", j.id, c.id);
                let kind_of = |ri: usize, e: Contact, id: i32| roads[ri].secs[end_sec(ri, e) as usize].lane(id).map(|l| l.kind);
                let (fs, ts) = (alias(ii, i_end, from), alias(ci, c_end, to));
                if fs.is_none() || ts.is_none() {
                    let other = if fs.is_none() { kind_of(ci, c_end, to) } else { kind_of(ii, i_end, from) };
                    if other.is_some_and(|k| k != LaneType::Driving) {
                        stats.dangling_lane_links += 1;
                        continue;
                    }
                }
                let Some(fs) = fs else {
                    return Err(SimError::map(ctx(), format!(
                        "<laneLink> in <connection> at line {}: lane {from} does not exist at the junction end of incoming road {}", c.line, c.incoming)));
                };
                let Some(ts) = ts else {
                    return Err(SimError::map(ctx(), format!(
                        "<laneLink> in <connection> at line {}: lane {to} does not exist at the contact end of connecting road {}", c.line, c.connecting)));
                };
                for &f in fs {
                    for &t in ts {
                        joins.push((((ii as u32, end_sec(ii, i_end), f), i_end), ((ci as u32, end_sec(ci, c_end), t), c_end)));
                    }
                }
            }
        }
    }

    // Successor edges between driving runs.
    let mut succ: Vec<Vec<u32>> = vec![Vec::new(); runs.len()];
    for ((a, ea), (b, eb)) in joins {
        let (Some(&ra), Some(&rb)) = (node_run.get(&a), node_run.get(&b)) else { continue };
        if ra == rb {
            continue;
        }
        let (pa, pb) = (&runs[ra as usize], &runs[rb as usize]);
        if pa.kind != LaneType::Driving || pb.kind != LaneType::Driving {
            continue;
        }
        // The join must be at the runs' ends.
        let at_end = |r: &Run, n: &Node, e: Contact| if e == Contact::Start { n.1 == r.k0 } else { n.1 == r.k1() };
        if !at_end(pa, &a, ea) || !at_end(pb, &b, eb) {
            continue;
        }
        let (from, to) = if ea == pa.exit() && eb != pb.exit() {
            (ra, rb)
        } else if eb == pb.exit() && ea != pa.exit() {
            (rb, ra)
        } else {
            stats.link_conflicts += 1;
            continue;
        };
        if !succ[from as usize].contains(&to) {
            succ[from as usize].push(to);
            let gap = (lanes[from as usize].centerline.last().unwrap() - lanes[to as usize].centerline[0]).norm();
            if gap > 0.1 {
                stats.link_gaps += 1;
            }
            stats.max_link_gap_m = stats.max_link_gap_m.max(gap);
        }
    }

    // Drop lanes without length, bridging their driving links.
    let keep: Vec<bool> = lanes.iter().map(|l| {
        let mut len = 0.0;
        for w in l.centerline.windows(2) {
            len += (w[1] - w[0]).norm();
        }
        l.centerline.len() >= 2 && len >= MIN_LANE_M
    }).collect();
    let mut preds: Vec<Vec<u32>> = vec![Vec::new(); runs.len()];
    for (i, s) in succ.iter().enumerate() {
        for &j in s {
            preds[j as usize].push(i as u32);
        }
    }
    for d in 0..runs.len() {
        if keep[d] {
            continue;
        }
        stats.dropped_lanes += 1;
        let (ps, ss) = (preds[d].clone(), succ[d].clone());
        for &p in &ps {
            succ[p as usize].retain(|&x| x as usize != d);
            for &s in &ss {
                if s != p && !succ[p as usize].contains(&s) {
                    succ[p as usize].push(s);
                }
            }
        }
        for &s in &ss {
            preds[s as usize].retain(|&x| x as usize != d);
            for &p in &ps {
                if p != s && !preds[s as usize].contains(&p) {
                    preds[s as usize].push(p);
                }
            }
        }
    }
    let mut new_index = vec![u32::MAX; runs.len()];
    let mut n = 0u32;
    for i in 0..runs.len() {
        if keep[i] {
            new_index[i] = n;
            n += 1;
        }
    }

    // Neighbours and opposite, by overlap length.
    for (ri, run) in runs.iter().enumerate() {
        if !keep[ri] || run.kind != LaneType::Driving {
            continue;
        }
        let prep = &roads[run.road as usize];
        let mut cand: [Vec<(u32, f64)>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for (i, &lid) in run.ids.iter().enumerate() {
            let k = run.k0 + i as u32;
            let sec = &prep.secs[k as usize];
            let len = sec.s1 - sec.s0;
            let (lid_left, lid_right) = if run.forward { (plus_t(lid), minus_t(lid)) } else { (minus_t(lid), plus_t(lid)) };
            for (slot, nid) in [(0usize, lid_left), (1usize, lid_right)] {
                let Some(&nr) = node_run.get(&(run.road, k, nid)) else { continue };
                let other = &runs[nr as usize];
                if !keep[nr as usize] || other.kind != LaneType::Driving {
                    continue;
                }
                let slot = if other.forward == run.forward {
                    slot
                } else if (lid < 0) != (nid < 0) && lid.abs() == 1 && nid.abs() == 1 {
                    2
                } else {
                    continue;
                };
                if let Some(e) = cand[slot].iter_mut().find(|e| e.0 == nr) {
                    e.1 += len;
                } else {
                    cand[slot].push((nr, len));
                }
            }
        }
        let pick = |v: &Vec<(u32, f64)>| v.iter().fold(None, |b: Option<(u32, f64)>, e| if b.is_none_or(|b| e.1 > b.1) { Some(*e) } else { b }).map(|e| new_index[e.0 as usize]);
        lanes[ri].left = pick(&cand[0]);
        lanes[ri].right = pick(&cand[1]);
        lanes[ri].opposite = pick(&cand[2]);
    }

    // Junction speeds: inherit from the lanes feeding them.
    for ri in 0..runs.len() {
        if lanes[ri].speed_limit_mps.is_nan() {
            let inherited = preds[ri].iter().map(|&p| lanes[p as usize].speed_limit_mps).find(|v| v.is_finite());
            lanes[ri].speed_limit_mps = inherited.unwrap_or(DEFAULT_SPEED_MPS);
        }
    }

    // Compact.
    let mut out_lanes = Vec::with_capacity(n as usize);
    let mut out_meta = Vec::with_capacity(n as usize);
    for (i, (mut l, m)) in lanes.into_iter().zip(meta).enumerate() {
        if !keep[i] {
            continue;
        }
        l.successors = succ[i].iter().filter(|&&s| keep[s as usize]).map(|&s| new_index[s as usize]).collect();
        out_lanes.push(l);
        out_meta.push(m);
    }
    let mut node_lane = HashMap::with_capacity(node_run.len());
    for (node, r) in node_run {
        if keep[r as usize] {
            node_lane.insert(node, new_index[r as usize]);
        }
    }

    // Junction outlines: convex hull of the connecting driving lanes' borders.
    let mut pts: Vec<Vec<Vec2>> = vec![Vec::new(); doc.junctions.len()];
    for (ri, j) in road_junction.iter().enumerate() {
        let Some(j) = *j else { continue };
        for (k, g) in geoms[ri].iter().enumerate() {
            for (lid, t_in, t_out) in &g.lanes {
                if roads[ri].secs[k].lane(*lid).is_none_or(|l| l.kind != LaneType::Driving) {
                    continue;
                }
                for (i, &p) in g.pose.iter().enumerate() {
                    pts[j].push(world(p, t_in[i]));
                    pts[j].push(world(p, t_out[i]));
                }
            }
        }
    }
    let junctions = doc
        .junctions
        .iter()
        .zip(pts)
        .enumerate()
        .map(|(i, (j, p))| Junction { id: i as u32, source_id: j.num_id, outline: convex_hull(p) })
        .collect();

    Ok(LaneGraph { lanes: out_lanes, meta: out_meta, junctions, road_junction, node_lane, roads, geoms, stats })
}

/// Convex hull, counter-clockwise, without collinear points (Andrew's
/// monotone chain); fewer than 3 points give an empty outline.
pub(crate) fn convex_hull(mut p: Vec<Vec2>) -> Vec<Vec2> {
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup_by(|a, b| (*a - *b).norm() < 1e-9);
    if p.len() < 3 {
        return Vec::new();
    }
    let cross = |o: &Vec2, a: &Vec2, b: &Vec2| (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x);
    let mut h: Vec<Vec2> = Vec::with_capacity(2 * p.len());
    for q in p.iter() {
        while h.len() >= 2 && cross(&h[h.len() - 2], &h[h.len() - 1], q) <= 0.0 {
            h.pop();
        }
        h.push(*q);
    }
    let lower = h.len() + 1;
    for q in p.iter().rev().skip(1) {
        while h.len() >= lower && cross(&h[h.len() - 2], &h[h.len() - 1], q) <= 0.0 {
            h.pop();
        }
        h.push(*q);
    }
    h.pop();
    if h.len() < 3 {
        return Vec::new();
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_is_ccw_and_convex() {
        let pts = vec![
            Vec2::new(0.0, 0.0), Vec2::new(4.0, 0.0), Vec2::new(4.0, 4.0), Vec2::new(0.0, 4.0),
            Vec2::new(2.0, 2.0), Vec2::new(2.0, 0.0), Vec2::new(1.0, 3.0),
        ];
        let h = convex_hull(pts);
        assert_eq!(h.len(), 4);
        let n = h.len();
        for i in 0..n {
            let (a, b, c) = (h[i], h[(i + 1) % n], h[(i + 2) % n]);
            assert!(crate::geom::cross(&(b - a), &(c - b)) > 0.0);
        }
        assert!(convex_hull(vec![Vec2::new(0.0, 0.0), Vec2::new(1.0, 1.0), Vec2::new(2.0, 2.0)]).is_empty());
    }

    #[test]
    fn marks_from_each_perspective() {
        use Line::*;
        let sb = MarkRaw::Double(Solid, Broken);
        assert_eq!(mark_type(sb, Persp::Own), MarkType::SolidBroken);
        assert_eq!(mark_type(sb, Persp::Neighbour), MarkType::BrokenSolid);
        assert_eq!(mark_type(sb, Persp::Center(true)), MarkType::SolidBroken);
        assert_eq!(mark_type(sb, Persp::Center(false)), MarkType::BrokenSolid);
        assert_eq!(mark_type(MarkRaw::Double(Solid, Solid), Persp::Own), MarkType::DoubleSolid);
        assert_eq!(mark_type(MarkRaw::Double(Broken, Broken), Persp::Own), MarkType::Broken);
        assert_eq!(mark_type(MarkRaw::Single(Broken), Persp::Neighbour), MarkType::Broken);
    }

    #[test]
    fn dominant_mark_by_length() {
        let mut acc = Vec::new();
        let recs = [(0.0, MarkRaw::Single(Line::Broken)), (80.0, MarkRaw::Single(Line::Solid))];
        accumulate_marks(&mut acc, &recs, 0.0, 100.0, Persp::Own);
        assert_eq!(dominant(&acc), MarkType::Broken);
        let mut acc = Vec::new();
        accumulate_marks(&mut acc, &recs, 70.0, 100.0, Persp::Own);
        assert_eq!(dominant(&acc), MarkType::Solid);
    }

    #[test]
    fn link_composition() {
        assert_eq!(compose(&[(1, 2), (3, 4)], &[(2, 5), (2, 6), (7, 8)]), vec![(1, 5), (1, 6)]);
    }
}
