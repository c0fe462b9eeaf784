//! Hand-built maps for the routing and episode tests and the map bench.
//!
//! The maps are built like a town generator or an OpenDRIVE import would
//! build them: roads with one or more lanes per direction (broken marks
//! between same-direction lanes, solid centre and edge lines), sidewalks,
//! junction areas whose connector lanes carry `junction = Some(..)`, and
//! traffic-light controllers with stop lines on the incoming lanes.
//!
//! This file is compiled into the library's tests only (`crate::test_maps`).

use crate::geom::{cross, left_normal, Vec2};
use crate::map::{
    Junction, LaneId, LaneSpec, LaneType, LightController, LightTiming, Map, MapSpec, MarkType, StopLine,
    TrafficLight,
};

/// How [`network`] lays out roads and junctions.
#[derive(Debug, Clone, Copy)]
pub struct NetOpts {
    pub lanes_per_dir: usize,
    pub lane_width: f64,
    /// Half-size of the square junction area; road lanes stop this far from
    /// a junction node's centre.
    pub junction_radius: f64,
    pub sidewalks: bool,
    pub lights: bool,
}

impl Default for NetOpts {
    fn default() -> Self {
        NetOpts { lanes_per_dir: 1, lane_width: 3.5, junction_radius: 10.0, sidewalks: true, lights: true }
    }
}

fn lane_spec(road_id: i64, source_lane: i32, kind: LaneType, centerline: Vec<Vec2>, width: f64) -> LaneSpec {
    LaneSpec::plain(road_id, source_lane, kind, centerline, width, 13.9)
}

/// A road at a node: (direction away from the node, incoming lanes, outgoing lanes).
type Arm = (Vec2, Vec<LaneId>, Vec<LaneId>);

/// Points from `a` to `b` at most `step` apart (both ends included).
pub fn subdivide(a: Vec2, b: Vec2, step: f64) -> Vec<Vec2> {
    let n = ((b - a).norm() / step).ceil().max(1.0) as usize;
    (0..=n).map(|i| a + (b - a) * (i as f64 / n as f64)).collect()
}

/// Quadratic Bezier from `p0` (heading `h0`) to `p1` (heading `h1`), the
/// control point where the two tangent lines meet.
pub fn bezier(p0: Vec2, h0: Vec2, p1: Vec2, h1: Vec2, step: f64) -> Vec<Vec2> {
    let den = cross(&h0, &h1);
    if den.abs() < 1e-9 {
        return subdivide(p0, p1, step);
    }
    let t = cross(&(p1 - p0), &h1) / den;
    let c = p0 + h0 * t;
    let approx = (c - p0).norm() + (p1 - c).norm();
    let n = (approx / step).ceil().max(4.0) as usize;
    (0..=n)
        .map(|i| {
            let u = i as f64 / n as f64;
            p0 * ((1.0 - u) * (1.0 - u)) + c * (2.0 * u * (1.0 - u)) + p1 * (u * u)
        })
        .collect()
}

fn polyline_len(p: &[Vec2]) -> f64 {
    p.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// A road network: straight two-way roads between `nodes`; every node with
/// two or more roads is a junction with connector lanes (straight from each
/// lane to the same lane index, left turns from the leftmost lane, right
/// turns from the rightmost, no U-turns) and, with three or more roads and
/// `lights`, a two-group light controller. Nodes with one road are dead ends.
///
/// Lane ids: per road in order, the lanes from `a` to `b` (innermost first)
/// then the lanes from `b` to `a`, then sidewalks; connectors come last.
pub fn network(name: &str, nodes: &[Vec2], roads: &[(usize, usize)], o: &NetOpts) -> MapSpec {
    let m = o.lanes_per_dir;
    let w = o.lane_width;
    let r = o.junction_radius;
    let mut degree = vec![0usize; nodes.len()];
    for &(a, b) in roads {
        degree[a] += 1;
        degree[b] += 1;
    }
    let mut junction_of = vec![None; nodes.len()];
    let mut junctions = Vec::new();
    for (i, p) in nodes.iter().enumerate() {
        if degree[i] >= 2 {
            let id = junctions.len() as u32;
            let outline = vec![
                p + Vec2::new(-r, -r),
                p + Vec2::new(r, -r),
                p + Vec2::new(r, r),
                p + Vec2::new(-r, r),
            ];
            junctions.push(Junction { id, source_id: i as i64, outline });
            junction_of[i] = Some(id);
        }
    }

    let mut lanes: Vec<LaneSpec> = Vec::new();
    let mut arms: Vec<Vec<Arm>> = vec![Vec::new(); nodes.len()];
    for (ri, &(a, b)) in roads.iter().enumerate() {
        let (pa, pb) = (nodes[a], nodes[b]);
        let d = (pb - pa).normalize();
        let n = left_normal(&d);
        let ra = if junction_of[a].is_some() { r } else { 0.0 };
        let rb = if junction_of[b].is_some() { r } else { 0.0 };
        let (qa, qb) = (pa + d * ra, pb - d * rb);
        let base = lanes.len() as LaneId;
        let fwd: Vec<LaneId> = (0..m).map(|k| base + k as LaneId).collect();
        let bwd: Vec<LaneId> = (0..m).map(|k| base + (m + k) as LaneId).collect();
        for dir in 0..2 {
            for k in 0..m {
                let off = (k as f64 + 0.5) * w;
                let (p0, p1, ids, other) =
                    if dir == 0 { (qa - n * off, qb - n * off, &fwd, &bwd) } else { (qb + n * off, qa + n * off, &bwd, &fwd) };
                let source = if dir == 0 { -(k as i32 + 1) } else { k as i32 + 1 };
                let mut l = lane_spec(ri as i64, source, LaneType::Driving, subdivide(p0, p1, 2.0), w);
                l.left_mark = if k == 0 { MarkType::Solid } else { MarkType::Broken };
                l.right_mark = if k + 1 == m { MarkType::Solid } else { MarkType::Broken };
                l.left = (k > 0).then(|| ids[k - 1]);
                l.right = (k + 1 < m).then(|| ids[k + 1]);
                l.opposite = (k == 0).then(|| other[0]);
                lanes.push(l);
            }
        }
        arms[a].push((d, bwd.clone(), fwd.clone()));
        arms[b].push((-d, fwd, bwd));
        if o.sidewalks {
            for side in [-1.0, 1.0] {
                let off = side * (m as f64 * w + 1.0);
                let (p0, p1) = if side < 0.0 { (qa + n * off, qb + n * off) } else { (qb + n * off, qa + n * off) };
                let source = if side < 0.0 { -(m as i32 + 1) } else { m as i32 + 1 };
                lanes.push(lane_spec(ri as i64, source, LaneType::Sidewalk, subdivide(p0, p1, 2.0), 2.0));
            }
        }
    }

    let mut controllers = Vec::new();
    let mut lights = Vec::new();
    for (ni, node_arms) in arms.iter().enumerate() {
        let Some(jid) = junction_of[ni] else { continue };
        for (ai, (dir_a, inc_a, _)) in node_arms.iter().enumerate() {
            let h_in = -*dir_a;
            for (bi, (dir_b, _, out_b)) in node_arms.iter().enumerate() {
                if ai == bi {
                    continue;
                }
                let ang = cross(&h_in, dir_b).atan2(h_in.dot(dir_b));
                let straight = ang.abs() < 45f64.to_radians();
                let pairs: Vec<(usize, usize)> = if straight {
                    (0..m).map(|k| (k, k)).collect()
                } else if ang.abs() > 170f64.to_radians() {
                    vec![]
                } else if ang > 0.0 {
                    vec![(0, 0)]
                } else {
                    vec![(m - 1, m - 1)]
                };
                for (ki, ko) in pairs {
                    let (from, to) = (inc_a[ki], out_b[ko]);
                    let p0 = *lanes[from as usize].centerline.last().unwrap();
                    let p1 = lanes[to as usize].centerline[0];
                    let pts = if straight { subdivide(p0, p1, 1.0) } else { bezier(p0, h_in, p1, *dir_b, 1.0) };
                    let id = lanes.len() as LaneId;
                    let mut l = lane_spec(10_000 + id as i64, -1, LaneType::Driving, pts, w);
                    l.junction = Some(jid);
                    l.successors = vec![to];
                    l.speed_limit_mps = 8.3;
                    lanes.push(l);
                    lanes[from as usize].successors.push(id);
                }
            }
        }
        if o.lights && node_arms.len() >= 3 {
            let cid = controllers.len() as u32;
            let timing = LightTiming::for_groups(10.0, 3.0, 2);
            controllers.push(LightController {
                id: cid,
                timing,
                group_offsets_s: vec![0.0, timing.green_s + timing.yellow_s],
            });
            for (dir_a, inc_a, _) in node_arms {
                let group = if dir_a.x.abs() >= dir_a.y.abs() { 0 } else { 1 };
                let stop_lines = inc_a
                    .iter()
                    .map(|&l| StopLine {
                        lane: l,
                        s: polyline_len(&lanes[l as usize].centerline) - 0.5,
                        trigger_length_m: 5.0,
                    })
                    .collect();
                let position = nodes[ni] + dir_a * r + left_normal(dir_a) * (m as f64 * w + 0.5);
                lights.push(TrafficLight {
                    id: lights.len() as u32,
                    source_id: format!("j{jid}_{}", lights.len()),
                    controller: cid,
                    group,
                    position,
                    stop_lines,
                });
            }
        }
    }
    MapSpec { name: name.into(), lanes, junctions, controllers, lights }
}

/// An `n` x `n` grid of junctions `block` metres apart.
pub fn grid(name: &str, n: usize, block: f64, o: &NetOpts) -> MapSpec {
    let idx = |i: usize, j: usize| j * n + i;
    let nodes: Vec<Vec2> =
        (0..n * n).map(|k| Vec2::new((k % n) as f64 * block, (k / n) as f64 * block)).collect();
    let mut roads = Vec::new();
    for j in 0..n {
        for i in 0..n {
            if i + 1 < n {
                roads.push((idx(i, j), idx(i + 1, j)));
            }
            if j + 1 < n {
                roads.push((idx(i, j), idx(i, j + 1)));
            }
        }
    }
    network(name, &nodes, &roads, o)
}

/// One four-way junction at the origin with arms `arm` metres long to the
/// east, north, west and south (dead ends at the far ends).
pub fn four_way(arm: f64, o: &NetOpts) -> MapSpec {
    let nodes = [
        Vec2::new(0.0, 0.0),
        Vec2::new(arm, 0.0),
        Vec2::new(0.0, arm),
        Vec2::new(-arm, 0.0),
        Vec2::new(0.0, -arm),
    ];
    network("four_way", &nodes, &[(0, 1), (0, 2), (0, 3), (0, 4)], o)
}

/// A straight road along +x from 0 to `len` (dead ends, no junction).
pub fn straight_road(len: f64, lanes_per_dir: usize) -> MapSpec {
    let o = NetOpts { lanes_per_dir, lights: false, ..Default::default() };
    network("straight", &[Vec2::new(0.0, 0.0), Vec2::new(len, 0.0)], &[(0, 1)], &o)
}

/// Two short straight roads 100 m apart with nothing between them.
pub fn disconnected(len: f64) -> MapSpec {
    let o = NetOpts { lights: false, ..Default::default() };
    let nodes = [Vec2::new(0.0, 0.0), Vec2::new(len, 0.0), Vec2::new(0.0, 100.0), Vec2::new(len, 100.0)];
    network("disconnected", &nodes, &[(0, 1), (2, 3)], &o)
}

/// A one-way ring road, counter-clockwise, of `arcs` lanes per ring; lane k
/// (k = 0 innermost, the leftmost) has radius `radius + k * 3.5`. Lane id of
/// arc i in ring k is `k * arcs + i`; arc i spans angles [i, i + 1] * 2 pi / arcs.
pub fn ring(radius: f64, arcs: usize, lanes: usize) -> MapSpec {
    let w = 3.5;
    let mut out = Vec::new();
    for k in 0..lanes {
        let rk = radius + k as f64 * w;
        for i in 0..arcs {
            let a0 = i as f64 * std::f64::consts::TAU / arcs as f64;
            let span = std::f64::consts::TAU / arcs as f64;
            let nseg = ((rk * span) / 1.0).ceil() as usize;
            let pts: Vec<Vec2> = (0..=nseg)
                .map(|j| {
                    let a = a0 + span * j as f64 / nseg as f64;
                    Vec2::new(rk * a.cos(), rk * a.sin())
                })
                .collect();
            let mut l = lane_spec(i as i64, -(k as i32 + 1), LaneType::Driving, pts, w);
            l.successors = vec![(k * arcs + (i + 1) % arcs) as LaneId];
            l.left = (k > 0).then(|| ((k - 1) * arcs + i) as LaneId);
            l.right = (k + 1 < lanes).then(|| ((k + 1) * arcs + i) as LaneId);
            l.left_mark = if k == 0 { MarkType::Solid } else { MarkType::Broken };
            l.right_mark = if k + 1 == lanes { MarkType::Solid } else { MarkType::Broken };
            out.push(l);
        }
    }
    MapSpec { name: "ring".into(), lanes: out, ..Default::default() }
}

/// Lane 0 from (0, 0) to (10, 0) forks into lanes 1 and 2 from (10, 0) to
/// (50, 0), which both join lane 3 from (50, 0) to (60, 0). Lane 2 bulges
/// smoothly 8 m north (about 43.8 m long); lane 1 is straight (40 m) unless
/// `long_straight`, when it bulges 16 m south (about 53 m). Lane 0 lists
/// lane 2 first.
pub fn two_alternatives(long_straight: bool) -> MapSpec {
    let w = 3.5;
    let bump = |h: f64| -> Vec<Vec2> {
        (0..=80)
            .map(|k| {
                let u = k as f64 / 80.0;
                let y = h * (std::f64::consts::PI * u).sin().powi(2);
                Vec2::new(10.0 + 40.0 * u, if k == 0 || k == 80 { 0.0 } else { y })
            })
            .collect()
    };
    let mut l0 = lane_spec(0, -1, LaneType::Driving, vec![Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0)], w);
    l0.successors = vec![2, 1];
    let mut l1 = lane_spec(1, -1, LaneType::Driving, bump(if long_straight { -16.0 } else { 0.0 }), w);
    l1.successors = vec![3];
    let mut l2 = lane_spec(2, -1, LaneType::Driving, bump(8.0), w);
    l2.successors = vec![3];
    let l3 = lane_spec(3, -1, LaneType::Driving, vec![Vec2::new(50.0, 0.0), Vec2::new(60.0, 0.0)], w);
    MapSpec { name: "two_alternatives".into(), lanes: vec![l0, l1, l2, l3], ..Default::default() }
}

/// The driving lane under `p` heading within 45 degrees of `heading`: (lane, s).
pub fn lane_at(map: &Map, p: Vec2, heading: f64) -> (LaneId, f64) {
    let mut scratch = Vec::new();
    let (hit, dh) = map.driving_lane_at(&p, heading, &mut scratch).expect("no driving lane at point");
    assert!(dh < 45f64.to_radians(), "lane at {p:?} heads {dh} rad off");
    (hit.lane, hit.s)
}
