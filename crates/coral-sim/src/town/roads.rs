//! Lanes, junctions and traffic lights from the street graph.
//!
//! Every edge becomes one road: its centre line (the layout's arc, trimmed
//! at both ends by the junction set-back and sampled every <= 2 m), driving
//! lanes on both sides of it and a sidewalk beyond each outermost lane. All
//! lanes of a road are mitre offsets of the one centre line, so their
//! segments are parallel and adjacent lanes share their edges exactly.
//!
//! Every node becomes a junction: connector lanes (cubic Beziers tangent to
//! the lanes they join) lead from each incoming lane to the outgoing lanes it
//! may turn into, and the junction's outline is the convex hull of the road
//! ends and the connectors.
//! Nodes of degree >= 3 get a light controller with two signal groups (row
//! roads and column roads) and one traffic light per incoming road.

use std::f64::consts::{PI, TAU};

use super::layout::{Axis, End, Layout, Street};
use crate::error::{Result, SimError};
use crate::geom::{cross, heading_vec, left_normal, wrap_angle, Polyline, Vec2};
use crate::map::{
    Junction, LaneId, LaneSpec, LaneType, LightController, LightTiming, MapSpec, MarkType, StopLine, TrafficLight,
};

/// Shortest distance from a node to the end of a road: even where roads meet
/// at wide angles a junction needs room for turns of a reasonable radius.
const MIN_SETBACK_M: f64 = 10.0;
/// Added to the set-back at which two roads' corridors (lanes and sidewalks)
/// would touch; it absorbs the curvature of bent roads near the node.
const SETBACK_MARGIN_M: f64 = 2.0;
/// Shortest road left between two junctions.
const MIN_ROAD_M: f64 = 10.0;
/// Vertex spacing of straight and curved road centre lines and of connectors.
const STRAIGHT_STEP_M: f64 = 2.0;
const CURVE_STEP_M: f64 = 1.5;
const CONNECTOR_STEP_M: f64 = 1.0;
/// Length of the straight last segment of a connector (see [`connector_line`]).
const CONNECTOR_END_STUB_M: f64 = 0.5;
/// CARLA's light timing and trigger volume length.
const GREEN_S: f64 = 10.0;
const YELLOW_S: f64 = 3.0;
const TRIGGER_M: f64 = 6.0;
/// Where a traffic light's pole stands: this far onto the sidewalk from the
/// curb and this far back from the stop line.
const POLE_FROM_CURB_M: f64 = 1.0;
const POLE_BEFORE_STOP_M: f64 = 1.0;

/// One road of the network: the lanes of one layout edge.
#[derive(Debug)]
pub(super) struct Road {
    /// Centre line between the two directions, from the edge's start node to
    /// its end node, trimmed to the road ends.
    pub reference: Polyline,
    /// Width of one direction's driving lanes (centre line to curb).
    pub half_width_m: f64,
    pub sidewalk_m: f64,
    /// Lanes running start -> end (right of the reference) and end -> start,
    /// innermost first.
    fwd: Vec<LaneId>,
    bwd: Vec<LaneId>,
}

#[derive(Debug)]
pub(super) struct Network {
    pub spec: MapSpec,
    pub roads: Vec<Road>,
    /// Where each traffic light's pole stands, on the sidewalk beside it.
    pub signal_poles: Vec<Vec2>,
}

pub(super) fn build(layout: &Layout, name: String) -> Result<Network> {
    let ends = layout.ends_by_node();
    let setback = setbacks(layout, &ends);
    let mut spec = MapSpec { name, ..Default::default() };
    let mut roads = Vec::with_capacity(layout.edges.len());
    for (e, edge) in layout.edges.iter().enumerate() {
        let (s0, s1) = (setback[e][0], edge.arc.length - setback[e][1]);
        if s1 - s0 < MIN_ROAD_M {
            return Err(SimError::map(&spec.name, format!(
                "road {e} between nodes {} and {} is {:.1} m long after its junction set-backs", edge.a, edge.b, s1 - s0)));
        }
        let step = if edge.arc.is_straight() { STRAIGHT_STEP_M } else { CURVE_STEP_M };
        let n = ((s1 - s0) / step).ceil() as usize;
        let points = (0..=n).map(|k| edge.arc.point(s0 + (s1 - s0) * k as f64 / n as f64)).collect();
        let reference = Polyline::new(points).map_err(|r| SimError::map(format!("{}: road {e}", spec.name), r))?;
        roads.push(add_road(&mut spec, e as i64, layout.street_of(e), reference));
    }
    let connector_road_ids = layout.edges.len() as i64 - spec.lanes.len() as i64;
    let mut signal_poles = Vec::new();
    for (node, node_ends) in ends.iter().enumerate() {
        let approaches: Vec<Approach> = node_ends.iter().map(|&end| Approach::new(layout, &roads, end)).collect();
        add_junction(&mut spec, node, &approaches, connector_road_ids);
        if approaches.len() >= 3 {
            add_signals(&mut spec, node, &approaches, &mut signal_poles);
        }
    }
    Ok(Network { spec, roads, signal_poles })
}

/// Adds the junction of `node`: connectors for every movement and the
/// outline. Connector lane `i` gets road id `i + connector_road_ids`, which
/// numbers the connectors after the roads.
fn add_junction(spec: &mut MapSpec, node: usize, approaches: &[Approach], connector_road_ids: i64) {
    let junction = spec.junctions.len() as u32;
    let first_lane = spec.lanes.len();
    // Road ends are counter-clockwise by departure, so from approach i the
    // exits i+1, i+2, ... run from the sharpest right turn to the sharpest
    // left: each incoming lane lists its connectors right to left.
    let m = approaches.len();
    for (i, from) in approaches.iter().enumerate() {
        for to in (1..m).map(|k| &approaches[(i + k) % m]) {
            for (a, b) in movement(from, to, m) {
                let road_id = spec.lanes.len() as i64 + connector_road_ids;
                add_connector(spec, road_id, junction, a, b);
            }
        }
    }
    // The outline: the convex hull of the road-end corners and of the
    // connectors' surfaces. The corners alone would leave out the lanes that
    // swing around the outside of a bend.
    let mut points: Vec<Vec2> = approaches
        .iter()
        .flat_map(|a| {
            let lat = left_normal(&a.out) * a.half_width_m;
            [a.point + lat, a.point - lat]
        })
        .collect();
    for lane in &spec.lanes[first_lane..] {
        points.extend(surface_corners(lane));
    }
    spec.junctions.push(Junction { id: junction, source_id: node as i64, outline: convex_hull(points) });
}

/// How far each road end must stay from its node: [at start, at end] per edge.
///
/// Two roads that are neighbours around a node face each other with one
/// side each; their corridors (driving lanes plus sidewalk) must not overlap
/// before the road ends. For straight corridors of half widths c1, c2 leaving
/// in directions u1, u2 (u2 counter-clockwise of u1, less than 180 degrees
/// apart), the facing edges s u1 + c1 n1 and s u2 - c2 n2 cross at distances
/// (s1, s2) from the node; ending the roads beyond that keeps them apart.
fn setbacks(layout: &Layout, ends: &[Vec<End>]) -> Vec<[f64; 2]> {
    let mut need = vec![[0.0f64; 2]; layout.edges.len()];
    let slot = |e: End| usize::from(!e.at_start);
    for node_ends in ends {
        let m = node_ends.len();
        for i in 0..m {
            let (e1, e2) = (node_ends[i], node_ends[(i + 1) % m]);
            let (h1, h2) = (layout.departure(e1), layout.departure(e2));
            if (h2 - h1).rem_euclid(TAU) >= PI - 1e-3 {
                // The roads open away from each other on this side.
                continue;
            }
            let corridor = |e: End| {
                let st = layout.street_of(e.edge);
                st.half_width_m() + st.sidewalk_m
            };
            let (u1, u2) = (heading_vec(h1), heading_vec(h2));
            let r = -(left_normal(&u2) * corridor(e2)) - left_normal(&u1) * corridor(e1);
            let det = cross(&u1, &-u2);
            let (s1, s2) = (cross(&r, &-u2) / det, cross(&u1, &r) / det);
            need[e1.edge][slot(e1)] = need[e1.edge][slot(e1)].max(s1);
            need[e2.edge][slot(e2)] = need[e2.edge][slot(e2)].max(s2);
        }
    }
    need.into_iter().map(|n| n.map(|s| (s + SETBACK_MARGIN_M).max(MIN_SETBACK_M))).collect()
}

/// Adds the lanes of one road: driving lanes of both directions and the two
/// sidewalks.
fn add_road(spec: &mut MapSpec, road_id: i64, st: &Street, reference: Polyline) -> Road {
    let (n, w) = (st.lanes, st.lane_width_m);
    let base = spec.lanes.len() as LaneId;
    let fwd: Vec<LaneId> = (0..n).map(|k| base + k as LaneId).collect();
    let bwd: Vec<LaneId> = (0..n).map(|k| base + (n + k) as LaneId).collect();
    let lane = |kind, source_lane, line: Polyline, width: f64| {
        LaneSpec::plain(road_id, source_lane, kind, line.points().to_vec(), width, st.speed_mps)
    };
    for forward in [true, false] {
        let (own, other) = if forward { (&fwd, &bwd) } else { (&bwd, &fwd) };
        for k in 0..n {
            let t = (k as f64 + 0.5) * w;
            let line = if forward { reference.offset(|_| -t) } else { reference.offset(|_| t).reversed() };
            let source = if forward { -(k as i32 + 1) } else { k as i32 + 1 };
            let (inner, outer) = (k == 0, k == n - 1);
            spec.lanes.push(LaneSpec {
                left_mark: if inner { MarkType::DoubleSolid } else { MarkType::Broken },
                right_mark: if outer { MarkType::Solid } else { MarkType::Broken },
                left: (!inner).then(|| own[k - 1]),
                right: (!outer).then(|| own[k + 1]),
                opposite: inner.then(|| other[0]),
                ..lane(LaneType::Driving, source, line, w)
            });
        }
    }
    // Sidewalks run with the traffic next to them, so the road is on their left.
    let t = st.half_width_m() + 0.5 * st.sidewalk_m;
    let sidewalk = n as i32 + 1;
    spec.lanes.push(lane(LaneType::Sidewalk, -sidewalk, reference.offset(|_| -t), st.sidewalk_m));
    spec.lanes.push(lane(LaneType::Sidewalk, sidewalk, reference.offset(|_| t).reversed(), st.sidewalk_m));
    Road { reference, half_width_m: st.half_width_m(), sidewalk_m: st.sidewalk_m, fwd, bwd }
}

/// A road end seen from its junction.
struct Approach {
    edge: usize,
    street: usize,
    axis: Axis,
    /// Centre-line point at the road end and the unit direction from the
    /// node into the road.
    point: Vec2,
    out: Vec2,
    half_width_m: f64,
    /// Lanes arriving at the junction (on the left of `out`) and leaving it
    /// (on the right), innermost first.
    incoming: Vec<LaneId>,
    outgoing: Vec<LaneId>,
}

impl Approach {
    fn new(layout: &Layout, roads: &[Road], end: End) -> Approach {
        let road = &roads[end.edge];
        let r = &road.reference;
        let (point, out, incoming, outgoing) = if end.at_start {
            (r.first(), r.segment_dir(0), road.bwd.clone(), road.fwd.clone())
        } else {
            (r.last(), -r.segment_dir(r.points().len() - 2), road.fwd.clone(), road.bwd.clone())
        };
        Approach {
            edge: end.edge,
            street: layout.edges[end.edge].street,
            axis: layout.street_of(end.edge).axis,
            point,
            out,
            half_width_m: road.half_width_m,
            incoming,
            outgoing,
        }
    }
}

/// The (incoming, outgoing) lane pairs of the movement from one approach to
/// another. Straight on (the same street) joins lanes counted from the right;
/// so does the only movement through a degree-2 bend. Right turns leave from
/// the rightmost lane into the rightmost lane, left turns from the leftmost
/// lane into the leftmost lane.
fn movement(from: &Approach, to: &Approach, degree: usize) -> Vec<(LaneId, LaneId)> {
    let (inc, out) = (&from.incoming, &to.outgoing);
    if degree == 2 || from.street == to.street {
        return (0..inc.len()).map(|r| (inc[inc.len() - 1 - r], out[out.len() - 1 - r.min(out.len() - 1)])).collect();
    }
    let arrival = from.out.y.atan2(from.out.x) + PI;
    let turn = wrap_angle(to.out.y.atan2(to.out.x) - arrival);
    if turn < 0.0 {
        vec![(inc[inc.len() - 1], out[out.len() - 1])]
    } else {
        vec![(inc[0], out[0])]
    }
}

/// Adds a connector lane through `junction` from the end of lane `from` to
/// the start of lane `to`, and links it.
fn add_connector(spec: &mut MapSpec, road_id: i64, junction: u32, from: LaneId, to: LaneId) {
    let (a, b) = (&spec.lanes[from as usize], &spec.lanes[to as usize]);
    let n = a.centerline.len();
    let (p0, p3) = (a.centerline[n - 1], b.centerline[0]);
    let d0 = (p0 - a.centerline[n - 2]).normalize();
    let d3 = (b.centerline[1] - p3).normalize();
    let (w0, w1) = (a.widths[n - 1], b.widths[0]);
    let centerline = connector_line(p0, d0, p3, d3, 0.5 * w0 + 0.05);
    // Constant where the two lanes have the same width; where they differ
    // (turning off the arterial) the width blends from one to the other
    // instead of leaving a step at one end.
    let total = length(&centerline);
    let mut run = 0.0;
    let widths = (0..centerline.len())
        .map(|k| {
            if k > 0 {
                run += (centerline[k] - centerline[k - 1]).norm();
            }
            w0 + (w1 - w0) * run / total
        })
        .collect();
    let speed_limit_mps = a.speed_limit_mps.min(b.speed_limit_mps);
    let id = spec.lanes.len() as LaneId;
    spec.lanes.push(LaneSpec {
        road_id,
        source_lane: -1,
        kind: LaneType::Driving,
        centerline,
        widths,
        left_mark: MarkType::None,
        right_mark: MarkType::None,
        junction: Some(junction),
        successors: vec![to],
        left: None,
        right: None,
        opposite: None,
        speed_limit_mps,
    });
    spec.lanes[from as usize].successors.push(id);
}

/// A connector's centre line from `p0` heading `d0` to `p3` heading `d3`:
/// a straight stub along `d0`, a cubic Bezier sampled about every
/// [`CONNECTOR_STEP_M`], and a short straight stub along `d3`.
///
/// The stubs make the first and last segments continue the lanes exactly,
/// so the connector's surface meets theirs along the road-end line and the
/// junction outline (which holds the connectors' surfaces) ends there too.
/// The start stub is longer than half the lane width because
/// [`crate::map::Lane::segment_contains`] grows a disc of radius w/2 around
/// each interior vertex, which would spill back over the incoming lane if
/// the first segment were shorter.
///
/// The Bezier's handle length is the one that makes a symmetric turn a
/// near-perfect circular arc: (4/3) tan(turn/4) R, written with the chord.
fn connector_line(p0: Vec2, d0: Vec2, p3: Vec2, d3: Vec2, start_stub: f64) -> Vec<Vec2> {
    let (a, b) = (p0 + d0 * start_stub, p3 - d3 * CONNECTOR_END_STUB_M);
    let chord = (b - a).norm();
    let turn = wrap_angle(d3.y.atan2(d3.x) - d0.y.atan2(d0.x)).abs().min(170f64.to_radians());
    let handle = if turn < 1e-3 { chord / 3.0 } else { chord * (4.0 / 3.0) * (0.25 * turn).tan() / (2.0 * (0.5 * turn).sin()) };
    let (p1, p2) = (a + d0 * handle, b - d3 * handle);
    let approx_len = 0.5 * (chord + (p1 - a).norm() + (p2 - p1).norm() + (b - p2).norm());
    let n = (approx_len / CONNECTOR_STEP_M).ceil().max(2.0) as usize;
    let bezier = (0..=n).map(|k| {
        let t = k as f64 / n as f64;
        let u = 1.0 - t;
        a * (u * u * u) + p1 * (3.0 * u * u * t) + p2 * (3.0 * u * t * t) + b * (t * t * t)
    });
    std::iter::once(p0).chain(bezier).chain([p3]).collect()
}

/// The controller and lights of a signalized junction: row roads in group 0,
/// column roads in group 1, so opposing approaches share a group and
/// crossing ones alternate (at a T, the through road against the stem).
fn add_signals(spec: &mut MapSpec, node: usize, approaches: &[Approach], signal_poles: &mut Vec<Vec2>) {
    let controller = spec.controllers.len() as u32;
    spec.controllers.push(LightController {
        id: controller,
        timing: LightTiming::for_groups(GREEN_S, YELLOW_S, 2),
        group_offsets_s: vec![0.0, GREEN_S + YELLOW_S],
    });
    for a in approaches {
        let lat = left_normal(&a.out);
        let stop_lines = a
            .incoming
            .iter()
            .map(|&lane| StopLine { lane, s: length(&spec.lanes[lane as usize].centerline), trigger_length_m: TRIGGER_M })
            .collect();
        spec.lights.push(TrafficLight {
            id: spec.lights.len() as u32,
            source_id: format!("junction{node}-road{}", a.edge),
            controller,
            group: a.axis.signal_group(),
            // The incoming lanes lie left of `out`: this is their right edge.
            position: a.point + lat * a.half_width_m,
            stop_lines,
        });
        signal_poles.push(a.point + lat * (a.half_width_m + POLE_FROM_CURB_M) + a.out * POLE_BEFORE_STOP_M);
    }
}

/// The corners of the rectangle of each segment of a lane, whose hull holds
/// the lane's surface.
fn surface_corners(lane: &LaneSpec) -> impl Iterator<Item = Vec2> + '_ {
    let (c, w) = (&lane.centerline, &lane.widths);
    (0..c.len() - 1).flat_map(move |k| {
        let n = left_normal(&(c[k + 1] - c[k]).normalize());
        let (a, b) = (n * (0.5 * w[k]), n * (0.5 * w[k + 1]));
        [c[k] + a, c[k] - a, c[k + 1] + b, c[k + 1] - b]
    })
}

/// Length of a polyline, summed in the same order as [`Polyline::new`] so
/// that a stop line at the end is exactly at the built lane's length.
fn length(points: &[Vec2]) -> f64 {
    points.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// Convex hull, counter-clockwise, without collinear points (Andrew's
/// monotone chain).
///
/// The points are first snapped to a micrometre grid: many of them lie on
/// one straight road edge, and with coordinates that differ only by rounding
/// noise the x-order along a nearly vertical edge is random, which can drop a
/// true corner. Snapped, such points share their x exactly, sort by y and
/// are recognised as collinear by the exact predicate.
fn convex_hull(points: Vec<Vec2>) -> Vec<Vec2> {
    let snap = |v: f64| (v * 1e6).round() / 1e6;
    let mut pts: Vec<Vec2> = points.into_iter().map(|p| Vec2::new(snap(p.x), snap(p.y))).collect();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let half = |iter: &mut dyn Iterator<Item = Vec2>| {
        let mut h: Vec<Vec2> = Vec::new();
        for p in iter {
            while h.len() >= 2 && cross(&(h[h.len() - 1] - h[h.len() - 2]), &(p - h[h.len() - 2])) <= 0.0 {
                h.pop();
            }
            h.push(p);
        }
        h.pop();
        h
    };
    let mut hull = half(&mut pts.iter().copied());
    hull.extend(half(&mut pts.iter().rev().copied()));
    // Rounding can still leave a vertex whose two edges are collinear to
    // within 1e-9 radians; dropping it moves the outline by nanometres.
    let mut i = 0;
    while hull.len() > 3 && i < hull.len() {
        let n = hull.len();
        let (a, b) = (hull[i] - hull[(i + n - 1) % n], hull[(i + 1) % n] - hull[i]);
        if cross(&a, &b) <= 1e-9 * a.norm() * b.norm() {
            hull.remove(i);
            i = i.saturating_sub(1);
        } else {
            i += 1;
        }
    }
    hull
}
