//! Route planning over the lane graph: the role of CARLA's GlobalRoutePlanner.
//!
//! [`RoutePlanner::plan`] runs A* from a position on a lane to a position on
//! another (or the same) lane. Search states are positions on lanes: the
//! start, the entry (s = 0) of a lane reached through a successor link, and
//! the landing point of a lane change. Edges are
//!
//! * successor links, costing the rest of the lane (plus the gap to the
//!   successor's start, zero on a well-formed map);
//! * legal lane changes to a same-direction neighbour (`left` when
//!   `left_mark.allows_change()`, `right` when `right_mark.allows_change()`,
//!   neither lane in a junction), starting as early as the neighbour runs
//!   alongside and taking [`LANE_CHANGE_LENGTH_M`] of road, costing the arc
//!   length of the transition curve plus [`LANE_CHANGE_PENALTY_M`];
//! * the goal, from a state on the goal lane at or before the goal (from
//!   the start state only when the goal is strictly ahead: a goal behind the
//!   start, or at it, is reached by going around).
//!
//! The heuristic is the Euclidean distance to the goal point; every edge
//! costs at least the straight-line distance it covers, so the heuristic is
//! consistent and the route is the shortest in this graph.
//!
//! The route's geometry is the travelled stretch of each lane's centerline
//! and, for lane changes, a smoothstep blend from the old lane's centerline
//! to the new one's. It is resampled at a fixed arc-length spacing (default
//! 2 m, the goal point always last); the [`Route`] polyline runs through the
//! waypoints, and `distance_m` is arc length along that polyline.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::geom::{wrap_angle, Polyline, Projection, Vec2};
use crate::map::{Lane, LaneId, LaneType, Map};

/// Waypoint spacing used by the episode sampler unless configured.
pub const DEFAULT_SPACING_M: f64 = 2.0;
/// Smallest waypoint spacing accepted.
pub const MIN_SPACING_M: f64 = 0.01;
/// Largest waypoint spacing accepted.
pub const MAX_SPACING_M: f64 = 100.0;
/// Road length (along the old lane) over which a lane change moves across.
pub const LANE_CHANGE_LENGTH_M: f64 = 10.0;
/// Extra cost of a lane change, metres: a route changes lanes only when that
/// saves more than this (or when it must).
pub const LANE_CHANGE_PENALTY_M: f64 = 5.0;
/// A junction connector turning more than this (total signed heading change)
/// is a left or right turn; otherwise it goes straight.
pub const TURN_THRESHOLD_DEG: f64 = 30.0;
/// [`Route::track`] searches this far behind the hint segment...
pub const TRACK_BACK_M: f64 = 10.0;
/// ... and this far ahead of it.
pub const TRACK_AHEAD_M: f64 = 30.0;
/// Half window of [`Route::curvature_at`] (at least one spacing).
pub const CURVATURE_HALF_WINDOW_M: f64 = 3.0;

/// Tolerance on lane coordinates given to the planner, metres.
const S_EPS: f64 = 1e-6;
/// Vertices of a lane-change curve (the curve has `CHANGE_STEPS` segments).
const CHANGE_STEPS: usize = 40;
/// A regular sample closer than this to the goal is dropped (the goal point
/// is always the last waypoint).
const END_GAP_M: f64 = 1e-4;
/// Consecutive waypoints closer than this are merged (well above
/// `Polyline::MIN_SEGMENT_M`, so the route polyline keeps every waypoint).
const MIN_WAYPOINT_GAP_M: f64 = 2.0 * Polyline::MIN_SEGMENT_M;

/// What a route does at a waypoint, as CARLA's `RoadOption`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoadOption {
    LaneFollow,
    Left,
    Right,
    Straight,
    ChangeLaneLeft,
    ChangeLaneRight,
}

impl RoadOption {
    pub const ALL: [RoadOption; 6] = [
        RoadOption::LaneFollow,
        RoadOption::Left,
        RoadOption::Right,
        RoadOption::Straight,
        RoadOption::ChangeLaneLeft,
        RoadOption::ChangeLaneRight,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RoadOption::LaneFollow => "lane_follow",
            RoadOption::Left => "left",
            RoadOption::Right => "right",
            RoadOption::Straight => "straight",
            RoadOption::ChangeLaneLeft => "change_lane_left",
            RoadOption::ChangeLaneRight => "change_lane_right",
        }
    }
}

/// One point of a planned route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub x: f64,
    pub y: f64,
    /// Direction of the route here (radians, CCW from +x).
    pub heading_rad: f64,
    /// The lane the waypoint is on; during a lane change, the nearer of the
    /// two lanes.
    pub lane: LaneId,
    /// Arc length of the waypoint on `lane`.
    pub s_lane_m: f64,
    /// Cumulative distance along the route (arc length of the route polyline).
    pub distance_m: f64,
    pub option: RoadOption,
}

impl Waypoint {
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }
}

/// A planned route: dense waypoints at a fixed spacing (default 2 m) plus
/// the polyline through them.
///
/// Serialized as `{"waypoints": [...], "spacing_m": ...}`; the polyline is
/// rebuilt (and the waypoints checked) on deserialization. The fields are
/// public for reading; build a modified route with [`Route::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RouteRepr", into = "RouteRepr")]
pub struct Route {
    pub waypoints: Vec<Waypoint>,
    pub spacing_m: f64,
    polyline: Polyline,
    /// Heading of each polyline segment, rad.
    seg_heading: Vec<f64>,
    /// Prefix sums of the wrapped heading change between consecutive
    /// segments: `turn_prefix[i]` is the turn from segment 0 to segment i.
    /// Both make the per-step curvature and heading lookups trig-free.
    turn_prefix: Vec<f64>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RouteRepr {
    waypoints: Vec<Waypoint>,
    spacing_m: f64,
}

impl TryFrom<RouteRepr> for Route {
    type Error = SimError;
    fn try_from(r: RouteRepr) -> Result<Route> {
        Route::new(r.waypoints, r.spacing_m)
    }
}

impl From<Route> for RouteRepr {
    fn from(r: Route) -> Self {
        RouteRepr { waypoints: r.waypoints, spacing_m: r.spacing_m }
    }
}

fn check_spacing(spacing_m: f64) -> Result<()> {
    if !(spacing_m.is_finite() && (MIN_SPACING_M..=MAX_SPACING_M).contains(&spacing_m)) {
        return Err(SimError::config(
            "spacing_m",
            spacing_m,
            format!("waypoint spacing must be finite and in [{MIN_SPACING_M}, {MAX_SPACING_M}] m"),
        ));
    }
    Ok(())
}

impl Route {
    /// Builds a route from waypoints, checking that there are at least two,
    /// that every number is finite, that no two consecutive waypoints
    /// coincide and that `distance_m` is the polyline's arc length.
    pub fn new(waypoints: Vec<Waypoint>, spacing_m: f64) -> Result<Route> {
        check_spacing(spacing_m)?;
        if waypoints.len() < 2 {
            return Err(SimError::episode(format!(
                "route has {} waypoint(s); a route needs at least 2",
                waypoints.len()
            )));
        }
        for (i, w) in waypoints.iter().enumerate() {
            for (name, v) in [
                ("x", w.x),
                ("y", w.y),
                ("heading_rad", w.heading_rad),
                ("s_lane_m", w.s_lane_m),
                ("distance_m", w.distance_m),
            ] {
                if !v.is_finite() {
                    return Err(SimError::episode(format!("route waypoint {i}: {name} is not finite ({v})")));
                }
            }
        }
        for (i, p) in waypoints.windows(2).enumerate() {
            if (p[1].position() - p[0].position()).norm() < MIN_WAYPOINT_GAP_M {
                return Err(SimError::episode(format!(
                    "route waypoints {i} and {} coincide at ({}, {})",
                    i + 1,
                    p[1].x,
                    p[1].y
                )));
            }
        }
        let polyline = Polyline::new(waypoints.iter().map(Waypoint::position).collect())
            .map_err(|e| SimError::episode(format!("route polyline: {e}")))?;
        for (i, (w, c)) in waypoints.iter().zip(polyline.cum_lengths()).enumerate() {
            if (w.distance_m - c).abs() > 1e-6 * (1.0 + c) {
                return Err(SimError::episode(format!(
                    "route waypoint {i}: distance_m = {} but the arc length of the route there is {c}",
                    w.distance_m
                )));
            }
        }
        Ok(Route::from_parts(waypoints, spacing_m, polyline))
    }

    /// Length of the route (arc length of its polyline), metres.
    pub fn length_m(&self) -> f64 {
        self.polyline.length()
    }

    /// The polyline through the waypoints (vertex i is waypoint i).
    pub fn polyline(&self) -> &Polyline {
        &self.polyline
    }

    /// Projection of `p` on the route, searching only the segments from
    /// [`TRACK_BACK_M`] behind to [`TRACK_AHEAD_M`] ahead of segment
    /// `hint_segment` (pass the previous result's `segment`; 0 at the start).
    /// `s` is the distance along the route, `t` the lateral offset (left
    /// positive).
    pub fn track(&self, p: &Vec2, hint_segment: usize) -> Projection {
        let n_seg = self.polyline.points().len() - 1;
        let per = |m: f64| {
            let k = (m / self.spacing_m).ceil();
            if k.is_finite() && k < n_seg as f64 { k as usize + 1 } else { n_seg }
        };
        let hint = hint_segment.min(n_seg - 1);
        let lo = hint.saturating_sub(per(TRACK_BACK_M));
        let hi = hint.saturating_add(per(TRACK_AHEAD_M)).saturating_add(1).min(n_seg);
        self.polyline.project_range(p, lo, hi)
    }

    /// Curvature (1/m, left positive) at route distance `s`: the heading
    /// change between the route segments [`CURVATURE_HALF_WINDOW_M`] (at
    /// least one spacing) before and after `s`, divided by the distance
    /// between their midpoints. Zero on a single segment.
    pub fn curvature_at(&self, s: f64) -> f64 {
        let pl = &self.polyline;
        let hw = CURVATURE_HALF_WINDOW_M.max(self.spacing_m);
        let i0 = pl.segment_at(s - hw);
        let i1 = pl.segment_at(s + hw);
        if i1 <= i0 {
            return 0.0;
        }
        let cum = pl.cum_lengths();
        let mid = |i: usize| 0.5 * (cum[i] + cum[i + 1]);
        (self.turn_prefix[i1] - self.turn_prefix[i0]) / (mid(i1) - mid(i0))
    }

    /// Route direction at distance `s`, rad.
    pub fn heading_at(&self, s: f64) -> f64 {
        self.seg_heading[self.polyline.segment_at(s)]
    }

    /// Builds the derived lookup tables of a checked route.
    fn from_parts(waypoints: Vec<Waypoint>, spacing_m: f64, polyline: Polyline) -> Route {
        let n = polyline.points().len() - 1;
        let seg_heading: Vec<f64> = (0..n)
            .map(|i| {
                let d = polyline.segment_dir(i);
                d.y.atan2(d.x)
            })
            .collect();
        let mut turn_prefix = Vec::with_capacity(n);
        let mut acc = 0.0;
        turn_prefix.push(0.0);
        for w in seg_heading.windows(2) {
            acc += wrap_angle(w[1] - w[0]);
            turn_prefix.push(acc);
        }
        Route { waypoints, spacing_m, polyline, seg_heading, turn_prefix }
    }

    /// Index of the first waypoint with `distance_m > s`
    /// (`waypoints.len()` when `s` is at or past the goal).
    pub fn next_waypoint(&self, s: f64) -> usize {
        self.waypoints.partition_point(|w| w.distance_m <= s)
    }

    /// The first waypoint (the start).
    pub fn start(&self) -> &Waypoint {
        &self.waypoints[0]
    }

    /// The last waypoint (the goal).
    pub fn goal(&self) -> &Waypoint {
        &self.waypoints[self.waypoints.len() - 1]
    }
}

/// A possible lane change: from lane `from` between `s_from0` and `s_from1`
/// to lane `to`, arriving at `s_to1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LaneChange {
    pub from: LaneId,
    pub to: LaneId,
    pub left: bool,
    pub s_from0: f64,
    pub s_from1: f64,
    pub s_to0: f64,
    pub s_to1: f64,
    /// Arc length of the transition curve.
    pub arc_m: f64,
}

#[inline]
fn smoothstep(f: f64) -> f64 {
    f * f * (3.0 - 2.0 * f)
}

impl LaneChange {
    /// Point of the transition at fraction `f` in [0, 1].
    fn point(&self, map: &Map, f: f64) -> Vec2 {
        let a = map.lane(self.from).centerline.point_at(self.s_from0 + f * (self.s_from1 - self.s_from0));
        let c = map.lane(self.to).centerline.point_at(self.s_to0 + f * (self.s_to1 - self.s_to0));
        let b = smoothstep(f);
        a * (1.0 - b) + c * b
    }

    /// (lane, s on that lane) of the nearer lane at fraction `f`.
    fn lane_at(&self, f: f64) -> (LaneId, f64) {
        if smoothstep(f) <= 0.5 {
            (self.from, self.s_from0 + f * (self.s_from1 - self.s_from0))
        } else {
            (self.to, self.s_to0 + f * (self.s_to1 - self.s_to0))
        }
    }

    fn option(&self) -> RoadOption {
        if self.left {
            RoadOption::ChangeLaneLeft
        } else {
            RoadOption::ChangeLaneRight
        }
    }
}

/// A legal lane change out of a lane, may start anywhere in [s_min, s_max].
#[derive(Debug, Clone, Copy)]
struct ChangeEdge {
    to: LaneId,
    left: bool,
    s_min: f64,
    s_max: f64,
    /// The change starting at `s_min` (what every state entering the lane
    /// at its start gets), precomputed.
    earliest: Option<LaneChange>,
}

/// A stretch of the route.
#[derive(Debug, Clone, Copy)]
enum Piece {
    Lane { lane: LaneId, s0: f64, s1: f64 },
    Change(LaneChange),
}

#[derive(Debug, Clone, Copy)]
enum Via {
    Start,
    Succ,
    Change(LaneChange),
    Goal,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    lane: LaneId,
    s: f64,
    g: f64,
    parent: usize,
    via: Via,
}

/// Min-heap entry: lowest f first, then first pushed (deterministic ties).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Item {
    f: f64,
    idx: usize,
}

impl Eq for Item {}

impl Ord for Item {
    fn cmp(&self, other: &Self) -> Ordering {
        other.f.total_cmp(&self.f).then_with(|| other.idx.cmp(&self.idx))
    }
}

impl PartialOrd for Item {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Whether a state (s, g) on a lane is no better than a closed one: a closed
/// state at or before s whose cost plus the drive up to s is no more.
fn dominated(closed: &[(f64, f64)], s: f64, g: f64) -> bool {
    closed.iter().any(|&(cs, cg)| cs <= s + 1e-9 && cg + (s - cs) <= g + 1e-9)
}

/// Signed total heading change along a polyline, radians (left positive).
fn total_turn(p: &Polyline) -> f64 {
    let n = p.points().len() - 1;
    (0..n.saturating_sub(1))
        .map(|i| {
            let (a, b) = (p.segment_dir(i), p.segment_dir(i + 1));
            wrap_angle(b.y.atan2(b.x) - a.y.atan2(a.x))
        })
        .sum()
}

fn turn_option(turn_rad: f64) -> RoadOption {
    let th = TURN_THRESHOLD_DEG.to_radians();
    if turn_rad > th {
        RoadOption::Left
    } else if turn_rad < -th {
        RoadOption::Right
    } else {
        RoadOption::Straight
    }
}

/// What a planner precomputes for one map. Build it once per map
/// ([`PlannerTables::new`]) and share it: planning a route is far cheaper
/// than building these.
#[derive(Debug, Clone)]
pub struct PlannerTables {
    lengths: Vec<f64>,
    /// Option of the waypoints that follow each lane.
    options: Vec<RoadOption>,
    /// Driving successors with the gap to their start.
    succ: Vec<Vec<(LaneId, f64)>>,
    changes: Vec<Vec<ChangeEdge>>,
}

impl PlannerTables {
    pub fn new(map: &Map) -> PlannerTables {
        match RoutePlanner::new(map).tables {
            Cow::Owned(t) => t,
            Cow::Borrowed(t) => t.clone(),
        }
    }
}

/// Plans routes on one map (A* over the lane graph).
#[derive(Debug, Clone)]
pub struct RoutePlanner<'m> {
    map: &'m Map,
    tables: Cow<'m, PlannerTables>,
}

impl<'m> RoutePlanner<'m> {
    /// Precomputes lane lengths, the road option of each junction connector,
    /// successor gaps and the legal lane changes.
    pub fn new(map: &'m Map) -> Self {
        let lanes = map.lanes();
        let mut lengths = Vec::with_capacity(lanes.len());
        let mut options = Vec::with_capacity(lanes.len());
        let mut succ = Vec::with_capacity(lanes.len());
        let mut changes = Vec::with_capacity(lanes.len());
        for lane in lanes {
            lengths.push(lane.length());
            options.push(if lane.junction.is_some() {
                turn_option(total_turn(&lane.centerline))
            } else {
                RoadOption::LaneFollow
            });
            let mut out: Vec<(LaneId, f64)> = Vec::new();
            let mut ch = Vec::new();
            if lane.kind == LaneType::Driving {
                for &n in &lane.successors {
                    let nl = &lanes[n as usize];
                    if nl.kind == LaneType::Driving && !out.iter().any(|&(x, _)| x == n) {
                        out.push((n, (nl.centerline.first() - lane.centerline.last()).norm()));
                    }
                }
                if lane.junction.is_none() {
                    for (nb, mark, left) in [(lane.left, lane.left_mark, true), (lane.right, lane.right_mark, false)] {
                        let Some(nb) = nb else { continue };
                        let nl = &lanes[nb as usize];
                        if nl.kind != LaneType::Driving || nl.junction.is_some() || !mark.allows_change() {
                            continue;
                        }
                        let s_min = lane.frame(&nl.centerline.first()).s;
                        let s_max = lane.frame(&nl.centerline.last()).s.min(lane.length()) - LANE_CHANGE_LENGTH_M;
                        if s_max >= s_min {
                            ch.push(ChangeEdge { to: nb, left, s_min, s_max, earliest: None });
                        }
                    }
                }
            }
            succ.push(out);
            changes.push(ch);
        }
        let mut planner = RoutePlanner { map, tables: Cow::Owned(PlannerTables { lengths, options, succ, changes }) };
        let n = planner.tables.changes.len();
        for i in 0..n {
            for k in 0..planner.tables.changes[i].len() {
                let e = planner.tables.changes[i][k];
                let earliest = planner.compute_change(i as LaneId, e.s_min, &e);
                planner.tables.to_mut().changes[i][k].earliest = earliest;
            }
        }
        planner
    }

    /// A planner over `map` using tables built for it beforehand.
    pub fn with_tables(map: &'m Map, tables: &'m PlannerTables) -> Self {
        RoutePlanner { map, tables: Cow::Borrowed(tables) }
    }

    pub fn map(&self) -> &'m Map {
        self.map
    }

    pub(crate) fn lane_length(&self, lane: LaneId) -> f64 {
        self.tables.lengths[lane as usize]
    }

    /// Driving successors of `lane` with the gap to each one's start.
    pub(crate) fn successors(&self, lane: LaneId) -> &[(LaneId, f64)] {
        &self.tables.succ[lane as usize]
    }

    /// The lane changes open to a vehicle at `s` on `lane`, each starting as
    /// early as possible.
    pub(crate) fn lane_changes(&self, lane: LaneId, s: f64) -> impl Iterator<Item = LaneChange> + '_ {
        self.tables.changes[lane as usize].iter().filter_map(move |e| self.change_at(lane, s, e))
    }

    fn change_at(&self, lane: LaneId, s: f64, e: &ChangeEdge) -> Option<LaneChange> {
        if s <= e.s_min {
            return e.earliest;
        }
        self.compute_change(lane, s, e)
    }

    fn compute_change(&self, lane: LaneId, s: f64, e: &ChangeEdge) -> Option<LaneChange> {
        let s0 = s.max(e.s_min);
        if s0 > e.s_max + S_EPS {
            return None;
        }
        let src: &Lane = self.map.lane(lane);
        let dst: &Lane = self.map.lane(e.to);
        let s1 = (s0 + LANE_CHANGE_LENGTH_M).min(self.tables.lengths[lane as usize]);
        let p0 = src.centerline.point_at(s0);
        let p1 = src.centerline.point_at(s1);
        let q0 = dst.frame(&p0);
        let q1 = dst.frame(&p1);
        // The neighbour must run alongside: about a lane width away at both
        // ends, and in the same direction.
        let lim = |sa: f64, sb: f64| 0.75 * (src.width_at(sa) + dst.width_at(sb)) + 0.5;
        if q0.dist2.sqrt() > lim(s0, q0.s) || q1.dist2.sqrt() > lim(s1, q1.s) || q1.s - q0.s < 0.25 * (s1 - s0) {
            return None;
        }
        let mut lc =
            LaneChange { from: lane, to: e.to, left: e.left, s_from0: s0, s_from1: s1, s_to0: q0.s, s_to1: q1.s, arc_m: 0.0 };
        let mut prev = p0;
        for j in 1..=CHANGE_STEPS {
            let p = lc.point(self.map, j as f64 / CHANGE_STEPS as f64);
            lc.arc_m += (p - prev).norm();
            prev = p;
        }
        Some(lc)
    }

    fn check_position(&self, which: &str, (lane, s): (LaneId, f64)) -> Result<(LaneId, f64)> {
        let n = self.map.lanes().len();
        let Some(l) = self.map.lanes().get(lane as usize) else {
            return Err(SimError::config(
                format!("{which}_lane"),
                lane,
                format!("no such lane (map {} has {n} lanes)", self.map.name),
            ));
        };
        if l.kind != LaneType::Driving {
            return Err(SimError::config(
                format!("{which}_lane"),
                lane,
                format!("lane {lane} is a {} lane, not a driving lane", l.kind.name()),
            ));
        }
        let len = self.tables.lengths[lane as usize];
        if !(s.is_finite() && s >= -S_EPS && s <= len + S_EPS) {
            return Err(SimError::config(
                format!("{which}_s"),
                s,
                format!("outside lane {lane}, which is {len:.3} m long"),
            ));
        }
        Ok((lane, s.clamp(0.0, len)))
    }

    /// A* over the lane graph from `(start_lane, start_s)` to
    /// `(goal_lane, goal_s)`, waypoints every `spacing_m` metres.
    ///
    /// Errors: [`SimError::Config`] for a lane id that does not exist or is
    /// not a driving lane, an `s` outside its lane or a spacing outside
    /// [[`MIN_SPACING_M`], [`MAX_SPACING_M`]]; [`SimError::NoRoute`] when the
    /// goal cannot be reached; [`SimError::Episode`] for a zero-length route.
    pub fn plan(&self, start: (LaneId, f64), goal: (LaneId, f64), spacing_m: f64) -> Result<Route> {
        check_spacing(spacing_m)?;
        let start = self.check_position("start", start)?;
        let goal = self.check_position("goal", goal)?;
        let pieces = self.search(start, goal, true)?;
        self.build_route(&pieces, spacing_m, start, goal)
    }

    /// Cost of the cheapest route (as the search counts it), for tests
    /// comparing A* with Dijkstra.
    #[cfg(test)]
    fn cost(&self, start: (LaneId, f64), goal: (LaneId, f64), heuristic: bool) -> Result<f64> {
        let pieces = self.search(start, goal, heuristic)?;
        Ok(pieces
            .iter()
            .map(|p| match p {
                Piece::Lane { s0, s1, .. } => s1 - s0,
                Piece::Change(lc) => lc.arc_m + LANE_CHANGE_PENALTY_M,
            })
            .sum())
    }

    fn search(&self, start: (LaneId, f64), goal: (LaneId, f64), heuristic: bool) -> Result<Vec<Piece>> {
        let (sl, ss) = start;
        let (gl, gs) = goal;
        let map = self.map;
        let goal_pt = map.lane(gl).centerline.point_at(gs);
        let h = |lane: LaneId, s: f64| {
            if heuristic {
                (map.lane(lane).centerline.point_at(s) - goal_pt).norm()
            } else {
                0.0
            }
        };
        let n = self.tables.lengths.len();
        let mut nodes = vec![Node { lane: sl, s: ss, g: 0.0, parent: usize::MAX, via: Via::Start }];
        let mut heap = BinaryHeap::new();
        heap.push(Item { f: h(sl, ss), idx: 0 });
        let mut closed: Vec<Vec<(f64, f64)>> = vec![Vec::new(); n];
        let max_expansions = 64 * n + 4096;
        let mut expansions = 0usize;
        while let Some(Item { idx, .. }) = heap.pop() {
            let node = nodes[idx];
            if let Via::Goal = node.via {
                return Ok(self.pieces(&nodes, idx));
            }
            let li = node.lane as usize;
            let is_start = idx == 0;
            // The start may not stand in for a later pass over the start
            // lane: a goal behind it is reached only by coming around.
            if !(is_start && sl == gl) {
                if dominated(&closed[li], node.s, node.g) {
                    continue;
                }
                closed[li].push((node.s, node.g));
            }
            expansions += 1;
            if expansions > max_expansions {
                return Err(SimError::episode(format!(
                    "route search from lane {sl} to lane {gl} on map {} gave up after {max_expansions} expansions",
                    map.name
                )));
            }
            if node.lane == gl {
                let ahead = gs - node.s;
                if (is_start && ahead > S_EPS) || (!is_start && ahead >= -S_EPS) {
                    let g = node.g + ahead.max(0.0);
                    nodes.push(Node { lane: gl, s: gs, g, parent: idx, via: Via::Goal });
                    heap.push(Item { f: g, idx: nodes.len() - 1 });
                }
            }
            let rest = (self.tables.lengths[li] - node.s).max(0.0);
            for &(next, gap) in &self.tables.succ[li] {
                let g = node.g + rest + gap;
                if dominated(&closed[next as usize], 0.0, g) {
                    continue;
                }
                nodes.push(Node { lane: next, s: 0.0, g, parent: idx, via: Via::Succ });
                heap.push(Item { f: g + h(next, 0.0), idx: nodes.len() - 1 });
            }
            for e in &self.tables.changes[li] {
                let Some(lc) = self.change_at(node.lane, node.s, e) else { continue };
                let g = node.g + (lc.s_from0 - node.s) + lc.arc_m + LANE_CHANGE_PENALTY_M;
                if dominated(&closed[e.to as usize], lc.s_to1, g) {
                    continue;
                }
                nodes.push(Node { lane: e.to, s: lc.s_to1, g, parent: idx, via: Via::Change(lc) });
                heap.push(Item { f: g + h(e.to, lc.s_to1), idx: nodes.len() - 1 });
            }
        }
        Err(SimError::NoRoute { from: sl, to: gl })
    }

    /// The stretches travelled on the way to node `goal_idx`.
    fn pieces(&self, nodes: &[Node], goal_idx: usize) -> Vec<Piece> {
        let mut chain = vec![goal_idx];
        let mut i = goal_idx;
        while nodes[i].parent != usize::MAX {
            i = nodes[i].parent;
            chain.push(i);
        }
        chain.reverse();
        let mut out = Vec::new();
        // Zero-length stretches are kept: they carry the start (or goal)
        // point when it lies at a lane's end.
        fn lane_piece(out: &mut Vec<Piece>, lane: LaneId, s0: f64, s1: f64) {
            if s1 >= s0 {
                out.push(Piece::Lane { lane, s0, s1 });
            }
        }
        for w in chain.windows(2) {
            let (a, b) = (nodes[w[0]], nodes[w[1]]);
            match b.via {
                Via::Succ => lane_piece(&mut out, a.lane, a.s, self.tables.lengths[a.lane as usize]),
                Via::Goal => lane_piece(&mut out, a.lane, a.s, b.s),
                Via::Change(lc) => {
                    lane_piece(&mut out, a.lane, a.s, lc.s_from0);
                    out.push(Piece::Change(lc));
                }
                Via::Start => {}
            }
        }
        out
    }

    fn build_route(&self, pieces: &[Piece], spacing: f64, start: (LaneId, f64), goal: (LaneId, f64)) -> Result<Route> {
        let map = self.map;
        let zero = || {
            SimError::episode(format!(
                "the route from lane {} at s = {} to lane {} at s = {} on map {} has zero length",
                start.0, start.1, goal.0, goal.1, map.name
            ))
        };
        // Dense geometry: every centerline vertex of the travelled stretches
        // and the lane-change curves, deduplicated as Polyline::new does.
        let mut pts: Vec<Vec2> = Vec::new();
        let mut first_vertex: Vec<usize> = Vec::with_capacity(pieces.len());
        let push = |pts: &mut Vec<Vec2>, p: Vec2| {
            if pts.last().is_none_or(|q| (p - q).norm() >= Polyline::MIN_SEGMENT_M) {
                pts.push(p);
            }
        };
        for piece in pieces {
            match *piece {
                Piece::Lane { lane, s0, s1 } => {
                    let c = &map.lane(lane).centerline;
                    push(&mut pts, c.point_at(s0));
                    first_vertex.push(pts.len() - 1);
                    let cum = c.cum_lengths();
                    let k0 = cum.partition_point(|&x| x <= s0);
                    for (q, _) in c.points()[k0..].iter().zip(&cum[k0..]).take_while(|(_, &x)| x < s1) {
                        push(&mut pts, *q);
                    }
                    push(&mut pts, c.point_at(s1));
                }
                Piece::Change(lc) => {
                    push(&mut pts, lc.point(map, 0.0));
                    first_vertex.push(pts.len() - 1);
                    for j in 1..=CHANGE_STEPS {
                        push(&mut pts, lc.point(map, j as f64 / CHANGE_STEPS as f64));
                    }
                }
            }
        }
        if pts.len() < 2 {
            return Err(zero());
        }
        let n_pts = pts.len();
        let dense = Polyline::new(pts).map_err(|_| zero())?;
        if dense.points().len() != n_pts {
            return Err(SimError::episode("route geometry lost vertices while building (internal error)"));
        }
        let cum = dense.cum_lengths();
        let piece_u: Vec<f64> = first_vertex.iter().map(|&k| cum[k]).collect();
        let total = dense.length();

        let mut waypoints: Vec<Waypoint> = Vec::with_capacity((total / spacing) as usize + 2);
        let mut k = 0u64;
        loop {
            let u = k as f64 * spacing;
            let last = u >= total - END_GAP_M;
            let u = if last { total } else { u };
            let i = piece_u.partition_point(|&x| x <= u).saturating_sub(1);
            let (lane, s_lane, option) = match pieces[i] {
                Piece::Lane { lane, s0, s1 } => {
                    (lane, (s0 + (u - piece_u[i])).clamp(s0, s1), self.tables.options[lane as usize])
                }
                Piece::Change(lc) => {
                    let seg = dense.segment_at(u);
                    let j = seg.saturating_sub(first_vertex[i]).min(CHANGE_STEPS - 1);
                    let seg_len = cum[seg + 1] - cum[seg];
                    let frac = ((u - cum[seg]) / seg_len).clamp(0.0, 1.0);
                    let f = ((j as f64 + frac) / CHANGE_STEPS as f64).clamp(0.0, 1.0);
                    let (lane, s) = lc.lane_at(f);
                    (lane, s, lc.option())
                }
            };
            let p = dense.point_at(u);
            let w = Waypoint {
                x: p.x,
                y: p.y,
                heading_rad: dense.heading_at(u),
                lane,
                s_lane_m: s_lane,
                distance_m: 0.0,
                option,
            };
            let close = |ws: &Vec<Waypoint>| ws.last().is_some_and(|q| (q.position() - p).norm() < MIN_WAYPOINT_GAP_M);
            if last {
                // The goal replaces a sample it (almost) coincides with.
                while close(&waypoints) {
                    waypoints.pop();
                }
                waypoints.push(w);
            } else if !close(&waypoints) {
                waypoints.push(w);
            }
            if last {
                break;
            }
            k += 1;
        }
        if waypoints.len() < 2 {
            return Err(zero());
        }
        let polyline = Polyline::new(waypoints.iter().map(Waypoint::position).collect()).map_err(|_| zero())?;
        if polyline.points().len() != waypoints.len() {
            return Err(SimError::episode("route waypoints lost while building (internal error)"));
        }
        for (w, c) in waypoints.iter_mut().zip(polyline.cum_lengths()) {
            w.distance_m = *c;
        }
        Ok(Route::from_parts(waypoints, spacing, polyline))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::MarkType;
    use crate::test_maps::{self, lane_at, NetOpts};
    use std::f64::consts::{FRAC_PI_2, PI};

    fn build(spec: crate::map::MapSpec) -> Map {
        Map::build(spec).unwrap()
    }

    /// Every structural property a route must have.
    fn check_route(map: &Map, r: &Route) {
        let w = &r.waypoints;
        assert!(w.len() >= 2);
        let cum = r.polyline().cum_lengths();
        assert_eq!(cum.len(), w.len());
        assert_eq!(w[0].distance_m, 0.0);
        for (i, wp) in w.iter().enumerate() {
            assert_eq!(wp.distance_m, cum[i], "waypoint {i}");
            assert_eq!(wp.position(), r.polyline().points()[i]);
            let lane = map.lane(wp.lane);
            let changing = matches!(wp.option, RoadOption::ChangeLaneLeft | RoadOption::ChangeLaneRight);
            let fr = lane.frame(&wp.position());
            if changing {
                assert!(lane.junction.is_none(), "lane change in a junction at waypoint {i}");
                assert!(fr.t.abs() <= 0.5 * lane.width_at(fr.s) + 0.05, "waypoint {i} off lane {} by t = {}", wp.lane, fr.t);
                assert!((fr.s - wp.s_lane_m).abs() < 0.5, "waypoint {i}: s {} vs lane s {}", wp.s_lane_m, fr.s);
            } else {
                assert!(lane.contains(&wp.position()).is_some(), "waypoint {i} ({}, {}) not on lane {}", wp.x, wp.y, wp.lane);
                assert!(fr.t.abs() < 1e-6, "waypoint {i} off centerline by {}", fr.t);
                assert!((lane.centerline.point_at(wp.s_lane_m) - wp.position()).norm() < 1e-6, "waypoint {i} s_lane");
                let dh = wrap_angle(lane.centerline.heading_at(wp.s_lane_m) - wp.heading_rad).abs();
                // At a vertex the two neighbouring segments' headings differ.
                assert!(dh < 0.2, "waypoint {i} heading off lane by {dh}");
            }
            assert!(wp.s_lane_m >= 0.0 && wp.s_lane_m <= lane.length() + 1e-9);
        }
        for i in 1..w.len() {
            let d = (w[i].position() - w[i - 1].position()).norm();
            assert!(d <= r.spacing_m + 1e-3, "gap {d} between waypoints {} and {i}", i - 1);
            assert!(w[i].distance_m > w[i - 1].distance_m);
            if i + 1 < w.len() {
                // Interior gaps are one spacing, up to chord shrink on curves.
                assert!(d > 0.9 * r.spacing_m, "gap {d} at {i}");
            }
        }
        assert_eq!(r.length_m(), w.last().unwrap().distance_m);
    }

    #[test]
    fn straight_same_lane_route_is_direct_and_exact() {
        let m = build(test_maps::straight_road(100.0, 1));
        let p = RoutePlanner::new(&m);
        let (lane, _) = lane_at(&m, Vec2::new(50.0, -1.75), 0.0);
        let r = p.plan((lane, 10.0), (lane, 31.0), 2.0).unwrap();
        check_route(&m, &r);
        assert!((r.length_m() - 21.0).abs() < 1e-9);
        assert_eq!(r.waypoints.len(), 12); // 0, 2, ..., 20 and the goal at 21
        assert!((r.waypoints[0].position() - Vec2::new(10.0, -1.75)).norm() < 1e-12);
        assert!((r.goal().position() - Vec2::new(31.0, -1.75)).norm() < 1e-12);
        assert!(r.waypoints.iter().all(|w| w.option == RoadOption::LaneFollow && w.lane == lane));
        assert_eq!(r.next_waypoint(0.0), 1);
        assert_eq!(r.next_waypoint(3.9), 2);
        assert_eq!(r.next_waypoint(4.0), 3);
        assert_eq!(r.next_waypoint(-1.0), 0);
        assert_eq!(r.next_waypoint(21.0), r.waypoints.len());
        // Spacing that divides the length exactly: no sliver at the end.
        let r = p.plan((lane, 10.0), (lane, 30.0), 2.0).unwrap();
        assert_eq!(r.waypoints.len(), 11);
        check_route(&m, &r);
    }

    #[test]
    fn route_length_is_the_sum_of_travelled_lane_pieces() {
        let m = build(test_maps::four_way(50.0, &NetOpts::default()));
        let p = RoutePlanner::new(&m);
        // From the eastbound lane of the west arm across to the east arm.
        let (a, sa) = lane_at(&m, Vec2::new(-30.0, -1.75), 0.0);
        let (b, _) = lane_at(&m, Vec2::new(30.0, -1.75), 0.0);
        let conn = m.lane(a).successors.iter().copied().find(|&c| m.lane(c).successors == vec![b]).unwrap();
        let r = p.plan((a, sa), (b, 7.0), 2.0).unwrap();
        check_route(&m, &r);
        let expected = (m.lane(a).length() - sa) + m.lane(conn).length() + 7.0;
        assert!((r.length_m() - expected).abs() < 1e-9, "{} vs {expected}", r.length_m());
        // The same through a curved connector: the polyline through 2 m
        // samples cuts the curve by less than 0.1 %.
        let (c, _) = lane_at(&m, Vec2::new(1.75, 30.0), FRAC_PI_2);
        let left = m.lane(a).successors.iter().copied().find(|&x| m.lane(x).successors == vec![c]).unwrap();
        let r = p.plan((a, sa), (c, 7.0), 2.0).unwrap();
        check_route(&m, &r);
        let expected = (m.lane(a).length() - sa) + m.lane(left).length() + 7.0;
        assert!(r.length_m() <= expected + 1e-9 && r.length_m() > expected * 0.999, "{} vs {expected}", r.length_m());
        // Waypoints visit exactly the lanes in order.
        let mut lanes: Vec<LaneId> = r.waypoints.iter().map(|w| w.lane).collect();
        lanes.dedup();
        assert_eq!(lanes, vec![a, left, c]);
    }

    #[test]
    fn astar_takes_the_shorter_of_two_alternatives() {
        for (long_straight, via, other) in [(false, 1, 2), (true, 2, 1)] {
            let m = build(test_maps::two_alternatives(long_straight));
            let p = RoutePlanner::new(&m);
            let r = p.plan((0, 1.0), (3, 5.0), 2.0).unwrap();
            check_route(&m, &r);
            assert!(r.waypoints.iter().any(|w| w.lane == via));
            assert!(r.waypoints.iter().all(|w| w.lane != other));
            let expected = 9.0 + m.lane(via).length() + 5.0;
            assert!((r.length_m() - expected).abs() < 0.2, "{} vs {expected}", r.length_m());
        }
    }

    #[test]
    fn goal_behind_start_goes_around_the_ring() {
        let m = build(test_maps::ring(30.0, 4, 1));
        let p = RoutePlanner::new(&m);
        let ring_len: f64 = (0..4).map(|i| m.lane(i).length()).sum();
        let r = p.plan((0, 10.0), (0, 5.0), 2.0).unwrap();
        check_route(&m, &r);
        let mut lanes: Vec<LaneId> = r.waypoints.iter().map(|w| w.lane).collect();
        lanes.dedup();
        assert_eq!(lanes, vec![0, 1, 2, 3, 0]);
        let expected = ring_len - 5.0;
        assert!(r.length_m() < expected && r.length_m() > expected * 0.999, "{} vs {expected}", r.length_m());
        // Goal at the start: one full loop.
        let r = p.plan((1, 3.0), (1, 3.0), 2.0).unwrap();
        check_route(&m, &r);
        assert!(r.length_m() > 0.999 * ring_len && r.length_m() < ring_len);
        // Goal ahead on the same lane: direct.
        let r = p.plan((0, 5.0), (0, 10.0), 2.0).unwrap();
        assert!((r.length_m() - 5.0).abs() < 0.01);
    }

    #[test]
    fn junction_turns_get_left_right_straight() {
        for lanes_per_dir in [1, 2] {
            let m = build(test_maps::four_way(50.0, &NetOpts { lanes_per_dir, ..Default::default() }));
            let p = RoutePlanner::new(&m);
            // Eastbound on the west arm, rightmost lane.
            let yr = -(lanes_per_dir as f64 - 0.5) * 3.5;
            let (a, sa) = lane_at(&m, Vec2::new(-30.0, yr), 0.0);
            // Straight and right keep the lane index, left turns arrive in
            // the leftmost lane.
            let cases = [
                (Vec2::new(30.0, yr), 0.0, RoadOption::Straight),
                (Vec2::new(1.75, 30.0), FRAC_PI_2, RoadOption::Left),
                (Vec2::new(yr, -30.0), -FRAC_PI_2, RoadOption::Right),
            ];
            for (pt, heading, want) in cases {
                let (b, sb) = lane_at(&m, pt, heading);
                let r = p.plan((a, sa), (b, sb), 2.0).unwrap();
                check_route(&m, &r);
                let mut opts: Vec<RoadOption> = r.waypoints.iter().map(|w| w.option).collect();
                opts.dedup();
                let turn: Vec<RoadOption> =
                    opts.iter().copied().filter(|o| !matches!(o, RoadOption::LaneFollow)).collect();
                let turn_opts: Vec<RoadOption> = turn
                    .iter()
                    .copied()
                    .filter(|o| matches!(o, RoadOption::Left | RoadOption::Right | RoadOption::Straight))
                    .collect();
                assert_eq!(turn_opts, vec![want], "lanes {lanes_per_dir}: {opts:?}");
                for w in &r.waypoints {
                    let in_junction = m.lane(w.lane).junction.is_some();
                    match w.option {
                        RoadOption::Left | RoadOption::Right | RoadOption::Straight => assert!(in_junction),
                        _ => assert!(!in_junction),
                    }
                }
                if lanes_per_dir == 2 && want == RoadOption::Left {
                    // Left turns leave from the left lane: the route changes
                    // lanes first.
                    assert!(opts.contains(&RoadOption::ChangeLaneLeft), "{opts:?}");
                } else {
                    assert!(!opts.iter().any(|o| matches!(o, RoadOption::ChangeLaneLeft | RoadOption::ChangeLaneRight)), "{opts:?}");
                }
            }
        }
    }

    #[test]
    fn lane_changes_when_the_route_needs_them() {
        let m = build(test_maps::straight_road(100.0, 2));
        let p = RoutePlanner::new(&m);
        let (inner, _) = lane_at(&m, Vec2::new(50.0, -1.75), 0.0);
        let (outer, _) = lane_at(&m, Vec2::new(50.0, -5.25), 0.0);
        assert_eq!(m.lane(outer).left, Some(inner));
        for (from, to, want) in [(outer, inner, RoadOption::ChangeLaneLeft), (inner, outer, RoadOption::ChangeLaneRight)] {
            let r = p.plan((from, 5.0), (to, 80.0), 2.0).unwrap();
            check_route(&m, &r);
            let mut opts: Vec<RoadOption> = r.waypoints.iter().map(|w| w.option).collect();
            opts.dedup();
            // The change starts as early as it can: right at the start.
            assert_eq!(opts, vec![want, RoadOption::LaneFollow]);
            let n_change = r.waypoints.iter().filter(|w| w.option == want).count();
            assert!((5..=6).contains(&n_change), "{n_change} change waypoints");
            // 75 m along the road plus the sideways part of the transition.
            assert!(r.length_m() > 75.5 && r.length_m() < 76.5, "{}", r.length_m());
            assert_eq!(r.waypoints[0].lane, from);
            assert_eq!(r.goal().lane, to);
            // The transition is smooth: heading changes at most ~30 degrees.
            assert!(r.waypoints.iter().all(|w| w.heading_rad.abs() < 0.6));
        }
        // The goal in the other lane, too close for a change: no route.
        assert!(matches!(p.plan((outer, 95.0), (inner, 99.0), 2.0), Err(SimError::NoRoute { .. })));
    }

    #[test]
    fn no_lane_change_across_a_solid_mark() {
        let mut spec = test_maps::straight_road(100.0, 2);
        // Lanes 0 (inner) and 1 (outer) run east: solid from the outer lane's
        // side, broken from the inner lane's (a broken-solid pair).
        spec.lanes[1].left_mark = MarkType::SolidBroken;
        spec.lanes[0].right_mark = MarkType::BrokenSolid;
        let m = build(spec);
        let p = RoutePlanner::new(&m);
        assert_eq!(m.lane(1).left, Some(0));
        let e = p.plan((1, 5.0), (0, 80.0), 2.0).unwrap_err();
        assert!(matches!(e, SimError::NoRoute { from: 1, to: 0 }), "{e}");
        let r = p.plan((0, 5.0), (1, 80.0), 2.0).unwrap();
        check_route(&m, &r);
        assert!(r.waypoints.iter().any(|w| w.option == RoadOption::ChangeLaneRight));
        // The map's reachability agrees.
        assert!(!m.reachable_from(1)[0] && m.reachable_from(0)[1]);
    }

    #[test]
    fn lane_change_prefers_the_cheaper_route() {
        // Around a ring with two lanes, a goal on the other lane just ahead
        // is reached by one lane change, not by a loop.
        let m = build(test_maps::ring(30.0, 4, 2));
        let p = RoutePlanner::new(&m);
        let r = p.plan((4, 2.0), (0, 30.0), 2.0).unwrap(); // outer -> inner, same arc
        check_route(&m, &r);
        assert!(r.length_m() < 40.0, "{}", r.length_m());
        assert!(r.waypoints.iter().any(|w| w.option == RoadOption::ChangeLaneLeft));
        // A goal ahead on the start lane never detours through a change.
        let r = p.plan((4, 2.0), (5, 30.0), 2.0).unwrap();
        assert!(r.waypoints.iter().all(|w| w.option == RoadOption::LaneFollow));
    }

    #[test]
    fn no_route_between_disconnected_lanes() {
        let m = build(test_maps::disconnected(30.0));
        let p = RoutePlanner::new(&m);
        let (a, _) = lane_at(&m, Vec2::new(15.0, -1.75), 0.0);
        let (b, _) = lane_at(&m, Vec2::new(15.0, 98.25), 0.0);
        let (c, _) = lane_at(&m, Vec2::new(15.0, 1.75), PI);
        for to in [b, c] {
            match p.plan((a, 1.0), (to, 5.0), 2.0) {
                Err(SimError::NoRoute { from, to: t }) => assert_eq!((from, t), (a, to)),
                other => panic!("expected NoRoute, got {other:?}"),
            }
        }
        // Goal behind the start on a dead-end lane: no way around.
        assert!(matches!(p.plan((a, 10.0), (a, 5.0), 2.0), Err(SimError::NoRoute { .. })));
        let e = p.plan((a, 1.0), (b, 5.0), 2.0).unwrap_err().to_string();
        assert!(e.contains(&format!("lane {a}")) && e.contains(&format!("lane {b}")), "{e}");
    }

    #[test]
    fn invalid_inputs_name_the_value() {
        let m = build(test_maps::straight_road(100.0, 1));
        let p = RoutePlanner::new(&m);
        let check = |r: Result<Route>, field: &str, value: &str| {
            let e = r.unwrap_err();
            match &e {
                SimError::Config { field: f, value: v, .. } => {
                    assert_eq!(f, field, "{e}");
                    assert!(v.contains(value), "{e}");
                }
                other => panic!("expected a config error, got {other}"),
            }
        };
        check(p.plan((999, 0.0), (0, 5.0), 2.0), "start_lane", "999");
        check(p.plan((0, 0.0), (77, 5.0), 2.0), "goal_lane", "77");
        check(p.plan((0, -1.0), (0, 5.0), 2.0), "start_s", "-1");
        check(p.plan((0, 0.0), (0, 100.5), 2.0), "goal_s", "100.5");
        check(p.plan((0, f64::NAN), (0, 5.0), 2.0), "start_s", "NaN");
        check(p.plan((0, 0.0), (0, 5.0), 0.0), "spacing_m", "0");
        check(p.plan((0, 0.0), (0, 5.0), -2.0), "spacing_m", "-2");
        check(p.plan((0, 0.0), (0, 5.0), f64::INFINITY), "spacing_m", "inf");
        // Lane 2 is a sidewalk.
        assert_eq!(m.lane(2).kind, LaneType::Sidewalk);
        check(p.plan((2, 0.0), (0, 5.0), 2.0), "start_lane", "2");
        // Within the tolerance, ends of the lane are fine.
        assert!(p.plan((0, -1e-9), (0, 100.0 + 1e-9), 2.0).is_ok());
        // Start at the end of a lane and goal at the start of its
        // successor, the same point: a zero-length route.
        let m2 = build(test_maps::two_alternatives(false));
        let p2 = RoutePlanner::new(&m2);
        let r = p2.plan((0, 10.0), (1, 0.0), 2.0);
        assert!(matches!(r, Err(SimError::Episode { .. })), "{r:?}");
        // Starting at a lane's end is fine otherwise.
        let r = p2.plan((0, 10.0), (1, 5.0), 2.0).unwrap();
        assert!((r.length_m() - 5.0).abs() < 1e-9 && r.start().position() == Vec2::new(10.0, 0.0));
    }

    #[test]
    fn astar_matches_dijkstra_and_routes_are_well_formed_on_a_grid() {
        let m = build(test_maps::grid("grid", 3, 60.0, &NetOpts { lanes_per_dir: 2, ..Default::default() }));
        let p = RoutePlanner::new(&m);
        let driving: Vec<LaneId> = m.driving_lanes().filter(|l| l.junction.is_none()).map(|l| l.id).collect();
        let mut planned = 0;
        for (i, &a) in driving.iter().enumerate() {
            for &b in driving.iter().skip(i % 5).step_by(5) {
                let start = (a, 0.3 * m.lane(a).length());
                let goal = (b, 0.6 * m.lane(b).length());
                let fast = p.cost(start, goal, true);
                let slow = p.cost(start, goal, false);
                match (fast, slow) {
                    (Ok(x), Ok(y)) => assert!((x - y).abs() < 1e-6, "{a} -> {b}: A* {x}, Dijkstra {y}"),
                    (Err(SimError::NoRoute { .. }), Err(SimError::NoRoute { .. })) => continue,
                    other => panic!("{a} -> {b}: {other:?}"),
                }
                let r = p.plan(start, goal, 2.0).unwrap();
                check_route(&m, &r);
                let straight = (r.goal().position() - r.start().position()).norm();
                assert!(r.length_m() >= straight - 1e-9);
                planned += 1;
            }
        }
        assert!(planned > 100, "{planned}");
    }

    #[test]
    fn track_agrees_with_full_projection() {
        let m = build(test_maps::grid("grid", 3, 60.0, &NetOpts::default()));
        let p = RoutePlanner::new(&m);
        let (a, _) = lane_at(&m, Vec2::new(30.0, -1.75), 0.0);
        let (b, _) = lane_at(&m, Vec2::new(121.75, 90.0), FRAC_PI_2);
        let r = p.plan((a, 1.0), (b, 20.0), 2.0).unwrap();
        check_route(&m, &r);
        assert!(r.length_m() > 100.0);
        let pl = r.polyline();
        let mut hint = 0;
        let mut s = 0.0;
        while s < r.length_m() {
            for t in [-1.5, -0.4, 0.0, 0.7, 1.5] {
                let q = pl.frame_to_world(s, t);
                let full = pl.project(&q);
                for h in [full.segment, full.segment.saturating_sub(3), full.segment + 3, hint] {
                    let tr = r.track(&q, h);
                    assert!((tr.s - full.s).abs() < 1e-9 && (tr.t - full.t).abs() < 1e-9, "s {s} t {t} hint {h}: {tr:?} vs {full:?}");
                }
                hint = r.track(&q, hint).segment;
            }
            s += 0.37;
        }
        // A hint far off only searches its window.
        let q = pl.point_at(r.length_m() - 1.0);
        let tr = r.track(&q, 0);
        assert!(tr.s < 45.0, "{tr:?}");
        let tr = r.track(&q, usize::MAX);
        assert!((tr.s - (r.length_m() - 1.0)).abs() < 1e-9);
    }

    #[test]
    fn curvature_of_a_circular_route() {
        let radius = 30.0;
        let m = build(test_maps::ring(radius, 4, 1));
        let p = RoutePlanner::new(&m);
        for spacing in [2.0, 2.5, 1.0] {
            let r = p.plan((0, 1.0), (3, 20.0), spacing).unwrap();
            check_route(&m, &r);
            let mut s = 5.0;
            while s < r.length_m() - 5.0 {
                let k = r.curvature_at(s);
                assert!((k - 1.0 / radius).abs() < 0.02 / radius, "spacing {spacing} s {s}: {k}");
                s += 0.9;
            }
        }
        // Straight road: zero; a left turn: positive, a right turn: negative.
        let m = build(test_maps::four_way(50.0, &NetOpts::default()));
        let p = RoutePlanner::new(&m);
        let (a, _) = lane_at(&m, Vec2::new(-30.0, -1.75), 0.0);
        let (left, _) = lane_at(&m, Vec2::new(1.75, 30.0), FRAC_PI_2);
        let (right, _) = lane_at(&m, Vec2::new(-1.75, -30.0), -FRAC_PI_2);
        let r = p.plan((a, 1.0), (left, 20.0), 2.0).unwrap();
        assert!(r.curvature_at(10.0).abs() < 1e-12);
        let mid = |r: &Route, o: RoadOption| {
            let d: Vec<f64> = r.waypoints.iter().filter(|w| w.option == o).map(|w| w.distance_m).collect();
            0.5 * (d[0] + d[d.len() - 1])
        };
        assert!(r.curvature_at(mid(&r, RoadOption::Left)) > 0.05);
        let r = p.plan((a, 1.0), (right, 20.0), 2.0).unwrap();
        assert!(r.curvature_at(mid(&r, RoadOption::Right)) < -0.05);
        assert_eq!(r.curvature_at(f64::NAN), 0.0);
    }

    #[test]
    fn route_serde_rebuilds_and_checks() {
        let m = build(test_maps::four_way(50.0, &NetOpts::default()));
        let p = RoutePlanner::new(&m);
        let (a, _) = lane_at(&m, Vec2::new(-30.0, -1.75), 0.0);
        let (b, _) = lane_at(&m, Vec2::new(1.75, 30.0), FRAC_PI_2);
        let r = p.plan((a, 1.234567), (b, 20.0), 2.0).unwrap();
        let js = serde_json::to_string(&r).unwrap();
        let back: Route = serde_json::from_str(&js).unwrap();
        assert_eq!(back, r);
        assert!(js.contains("\"option\":\"left\"") && js.contains("\"lane_follow\""));
        // Tampered distances, unknown fields and too few waypoints fail.
        let mut v: serde_json::Value = serde_json::from_str(&js).unwrap();
        v["waypoints"][3]["distance_m"] = serde_json::json!(123.0);
        let e = serde_json::from_value::<Route>(v).unwrap_err().to_string();
        assert!(e.contains("waypoint 3") && e.contains("distance_m"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&js).unwrap();
        v["waypoints"][0]["extra"] = serde_json::json!(1);
        assert!(serde_json::from_value::<Route>(v).unwrap_err().to_string().contains("extra"));
        let mut v: serde_json::Value = serde_json::from_str(&js).unwrap();
        v["waypoints"] = serde_json::json!([v["waypoints"][0].clone()]);
        assert!(serde_json::from_value::<Route>(v).unwrap_err().to_string().contains("at least 2"));
        assert!(Route::new(r.waypoints.clone(), 0.0).is_err());
    }

    #[test]
    fn turn_classification() {
        assert_eq!(turn_option(0.4), RoadOption::Straight);
        assert_eq!(turn_option(0.6), RoadOption::Left);
        assert_eq!(turn_option(-0.6), RoadOption::Right);
        // A U-turn sums to +pi rather than wrapping.
        let u = Polyline::new((0..=20).map(|k| {
            let a = -FRAC_PI_2 + PI * k as f64 / 20.0;
            Vec2::new(5.0 * a.cos(), 5.0 * a.sin())
        }).collect()).unwrap();
        assert!((total_turn(&u) - PI).abs() < 0.2);
        assert_eq!(turn_option(total_turn(&u)), RoadOption::Left);
    }

    #[test]
    fn planning_is_deterministic() {
        let m = build(test_maps::grid("grid", 3, 60.0, &NetOpts { lanes_per_dir: 2, ..Default::default() }));
        let p = RoutePlanner::new(&m);
        let (a, _) = lane_at(&m, Vec2::new(30.0, -5.25), 0.0);
        let (b, _) = lane_at(&m, Vec2::new(90.0, 121.75), PI);
        let r1 = p.plan((a, 3.0), (b, 10.0), 2.0).unwrap();
        let r2 = RoutePlanner::new(&m).plan((a, 3.0), (b, 10.0), 2.0).unwrap();
        assert_eq!(r1, r2);
        check_route(&m, &r1);
    }
}
