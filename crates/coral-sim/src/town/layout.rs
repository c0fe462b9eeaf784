//! The street graph of a town.
//!
//! Nodes sit on a jittered grid and two-way roads (edges) join grid
//! neighbours along the rows and columns. Each row and each column is a
//! *street* with one cross-section (lane count, lane and sidewalk widths,
//! speed) along its whole length, so that going straight through a junction
//! always joins two roads of the same street and the same lane count.
//!
//! A few interior edges are removed to turn 4-way junctions into
//! T-junctions, never leaving a node of degree < 2 (no dead ends) or
//! disconnecting the graph, and a few edges are bent into circular arcs.

use std::f64::consts::{PI, TAU};

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use super::{index, uniform, Preset};
use crate::geom::{heading_vec, Vec2};

/// Smallest angle between two roads leaving a node. The set-back of a road
/// end from its node grows as 1 / tan(gap / 2); at 55 degrees it stays near
/// 20 m for the widest roads, and connector turns stay gentle enough.
const MIN_GAP_RAD: f64 = 55.0 * PI / 180.0;

/// Which grid direction a street runs along. It also names the signal group
/// of its approaches: at a junction the row roads and the column roads take
/// turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Axis {
    Row,
    Column,
}

impl Axis {
    pub fn signal_group(self) -> u32 {
        match self {
            Axis::Row => 0,
            Axis::Column => 1,
        }
    }
}

/// The cross-section shared by all roads of one grid row or column.
#[derive(Debug, Clone)]
pub(super) struct Street {
    pub axis: Axis,
    /// Driving lanes per direction.
    pub lanes: usize,
    pub lane_width_m: f64,
    pub sidewalk_m: f64,
    pub speed_mps: f64,
    pub arterial: bool,
}

impl Street {
    /// Width of the driving lanes of one direction: the distance from the
    /// centre line to the curb.
    pub fn half_width_m(&self) -> f64 {
        self.lanes as f64 * self.lane_width_m
    }
}

/// Centre line of an edge: an arc of constant curvature (zero when straight)
/// from its start node to its end node, parameterised by arc length.
#[derive(Debug, Clone, Copy)]
pub(super) struct Arc {
    start: Vec2,
    h0: f64,
    kappa: f64,
    pub length: f64,
}

impl Arc {
    /// The arc from `a` to `b` whose heading turns by `bend` radians (left
    /// positive) along the way; it leaves `a` at `bend / 2` right of the chord.
    fn between(a: Vec2, b: Vec2, bend: f64) -> Arc {
        let d = b - a;
        let chord = d.norm();
        let hc = d.y.atan2(d.x);
        if bend.abs() < 1e-9 {
            return Arc { start: a, h0: hc, kappa: 0.0, length: chord };
        }
        let half = 0.5 * bend;
        let length = chord * half / half.sin();
        Arc { start: a, h0: hc - half, kappa: bend / length, length }
    }

    pub fn is_straight(&self) -> bool {
        self.kappa == 0.0
    }

    /// Total heading change from start to end, radians (left positive).
    fn bend(&self) -> f64 {
        self.kappa * self.length
    }

    pub fn point(&self, s: f64) -> Vec2 {
        if self.kappa == 0.0 {
            return self.start + heading_vec(self.h0) * s;
        }
        let h = self.h0 + self.kappa * s;
        self.start + Vec2::new(h.sin() - self.h0.sin(), self.h0.cos() - h.cos()) / self.kappa
    }
}

#[derive(Debug, Clone)]
pub(super) struct Edge {
    pub a: usize,
    pub b: usize,
    pub street: usize,
    pub arc: Arc,
}

/// A road end at a node: the edge, and whether the edge starts there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct End {
    pub edge: usize,
    pub at_start: bool,
}

#[derive(Debug)]
pub(super) struct Layout {
    pub nodes: Vec<Vec2>,
    pub streets: Vec<Street>,
    pub edges: Vec<Edge>,
}

impl Layout {
    /// The road ends at each node, counter-clockwise by departure heading.
    pub fn ends_by_node(&self) -> Vec<Vec<End>> {
        let mut by_node = vec![Vec::new(); self.nodes.len()];
        for (e, edge) in self.edges.iter().enumerate() {
            by_node[edge.a].push(End { edge: e, at_start: true });
            by_node[edge.b].push(End { edge: e, at_start: false });
        }
        for ends in &mut by_node {
            sort_ccw(ends, |end| self.departure(*end));
        }
        by_node
    }

    pub fn street_of(&self, edge: usize) -> &Street {
        &self.streets[self.edges[edge].street]
    }

    /// Heading in which a road leaves its node, radians.
    pub fn departure(&self, end: End) -> f64 {
        let e = &self.edges[end.edge];
        departure(&self.nodes, e, e.arc.bend(), end.at_start)
    }
}

/// Heading in which edge `e`, bent by `bend`, leaves its start or end node.
fn departure(nodes: &[Vec2], e: &Edge, bend: f64, at_start: bool) -> f64 {
    let d = nodes[e.b] - nodes[e.a];
    let chord = d.y.atan2(d.x);
    if at_start {
        chord - 0.5 * bend
    } else {
        chord + 0.5 * bend + PI
    }
}

fn sort_ccw(ends: &mut [End], heading: impl Fn(&End) -> f64) {
    ends.sort_by(|x, y| heading(x).rem_euclid(TAU).total_cmp(&heading(y).rem_euclid(TAU)).then(x.edge.cmp(&y.edge)));
}

/// Smallest angle between consecutive headings (any order), radians.
fn min_gap(mut headings: Vec<f64>) -> f64 {
    for h in &mut headings {
        *h = h.rem_euclid(TAU);
    }
    headings.sort_by(f64::total_cmp);
    let n = headings.len();
    (0..n).map(|i| (headings[(i + 1) % n] - headings[i]).rem_euclid(TAU)).fold(TAU, f64::min)
}

fn street(p: &Preset, axis: Axis, arterial: bool, rng: &mut ChaCha8Rng) -> Street {
    if arterial {
        // The arterial: two lanes per direction at 50 km/h on wide lanes.
        let sidewalk_m = p.sidewalk_m[1];
        return Street { axis, lanes: 2, lane_width_m: 3.5, sidewalk_m, speed_mps: 50.0 / 3.6, arterial };
    }
    let lanes = if rng.random_bool(p.two_lane_prob) { 2 } else { 1 };
    let lane_width_m = uniform(rng, p.lane_width_m[0], p.lane_width_m[1]);
    let sidewalk_m = uniform(rng, p.sidewalk_m[0], p.sidewalk_m[1]);
    Street { axis, lanes, lane_width_m, sidewalk_m, speed_mps: 30.0 / 3.6, arterial }
}

/// Fisher-Yates with u32 draws (portable across pointer widths).
fn shuffle<T>(v: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, index(rng, i + 1));
    }
}

pub(super) fn generate(p: &Preset, rng: &mut ChaCha8Rng) -> Layout {
    let (nx, ny) = (p.columns, p.rows);
    let art_row = 1 + index(rng, ny - 2);
    let art_col = p.arterial_column.then(|| 1 + index(rng, nx - 2));
    let mut streets = Vec::with_capacity(nx + ny);
    for j in 0..ny {
        streets.push(street(p, Axis::Row, j == art_row, rng));
    }
    for i in 0..nx {
        streets.push(street(p, Axis::Column, Some(i) == art_col, rng));
    }

    // Border nodes move only along the border, so the town keeps its full
    // extent, and arterial nodes only along the arterial, so it stays a
    // straight through-road. The grid is centred on the origin.
    let (sx, sy) = (p.size_m[0] / (nx - 1) as f64, p.size_m[1] / (ny - 1) as f64);
    let id = |i: usize, j: usize| j * nx + i;
    let mut nodes = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            let free_x = i > 0 && i < nx - 1 && Some(i) != art_col;
            let free_y = j > 0 && j < ny - 1 && j != art_row;
            let jx = if free_x { uniform(rng, -p.jitter_m, p.jitter_m) } else { 0.0 };
            let jy = if free_y { uniform(rng, -p.jitter_m, p.jitter_m) } else { 0.0 };
            nodes.push(Vec2::new(-0.5 * p.size_m[0] + i as f64 * sx + jx, -0.5 * p.size_m[1] + j as f64 * sy + jy));
        }
    }

    // Grid edges: (a, b, street, removable).
    let mut grid: Vec<(usize, usize, usize, bool)> = Vec::new();
    let four_way = id(1 + index(rng, nx - 2), art_row);
    for j in 0..ny {
        for i in 0..nx - 1 {
            let removable = j > 0 && j < ny - 1 && j != art_row;
            grid.push((id(i, j), id(i + 1, j), j, removable));
        }
    }
    for i in 0..nx {
        for j in 0..ny - 1 {
            let (a, b) = (id(i, j), id(i, j + 1));
            // One junction on the row arterial keeps all four roads, so that
            // every town has a 4-way junction; the ends of the arterial on the
            // border ring are T-junctions that nothing can remove.
            let removable = i > 0 && i < nx - 1 && Some(i) != art_col && a != four_way && b != four_way;
            grid.push((a, b, ny + i, removable));
        }
    }
    let removed = remove_edges(nodes.len(), &grid, p.removal, rng);

    let mut edges: Vec<Edge> = grid
        .iter()
        .zip(&removed)
        .filter(|(_, &r)| !r)
        .map(|(&(a, b, street, _), _)| Edge { a, b, street, arc: Arc::between(nodes[a], nodes[b], 0.0) })
        .collect();
    bend_edges(p, &nodes, &streets, &mut edges, rng);
    Layout { nodes, streets, edges }
}

/// Removes up to `fraction` of the removable edges, in random order, keeping
/// every node at degree >= 2 and the graph connected. Returns the removed
/// flags.
fn remove_edges(n_nodes: usize, grid: &[(usize, usize, usize, bool)], fraction: f64, rng: &mut ChaCha8Rng) -> Vec<bool> {
    let mut candidates: Vec<usize> = (0..grid.len()).filter(|&e| grid[e].3).collect();
    shuffle(&mut candidates, rng);
    let target = (fraction * candidates.len() as f64).round() as usize;
    let mut removed = vec![false; grid.len()];
    let mut degree = vec![0usize; n_nodes];
    for &(a, b, _, _) in grid {
        degree[a] += 1;
        degree[b] += 1;
    }
    let mut count = 0;
    for e in candidates {
        if count == target {
            break;
        }
        let (a, b, _, _) = grid[e];
        if degree[a] <= 2 || degree[b] <= 2 {
            continue;
        }
        removed[e] = true;
        if connected(n_nodes, grid, &removed) {
            degree[a] -= 1;
            degree[b] -= 1;
            count += 1;
        } else {
            removed[e] = false;
        }
    }
    removed
}

fn connected(n_nodes: usize, grid: &[(usize, usize, usize, bool)], removed: &[bool]) -> bool {
    let mut adj = vec![Vec::new(); n_nodes];
    for (e, &(a, b, _, _)) in grid.iter().enumerate() {
        if !removed[e] {
            adj[a].push(b);
            adj[b].push(a);
        }
    }
    let mut seen = vec![false; n_nodes];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(v) = stack.pop() {
        for &w in &adj[v] {
            if !seen[w] {
                seen[w] = true;
                stack.push(w);
            }
        }
    }
    seen.iter().all(|&s| s)
}

/// Bends some non-arterial edges into arcs. A bend turns the road's departure
/// at both nodes, so it is kept only while every node keeps its roads at
/// least [`MIN_GAP_RAD`] apart; otherwise half the bend is tried, then none.
fn bend_edges(p: &Preset, nodes: &[Vec2], streets: &[Street], edges: &mut [Edge], rng: &mut ChaCha8Rng) {
    let mut at_node: Vec<Vec<End>> = vec![Vec::new(); nodes.len()];
    for (e, edge) in edges.iter().enumerate() {
        at_node[edge.a].push(End { edge: e, at_start: true });
        at_node[edge.b].push(End { edge: e, at_start: false });
    }
    let mut order: Vec<usize> = (0..edges.len()).collect();
    shuffle(&mut order, rng);
    let max_bend = p.max_bend_deg.to_radians();
    let mut bent = 0;
    for e in order {
        // Arterials stay straight: they are the through-roads. Every town
        // gets at least one curve: edges are tried until one bends.
        if streets[edges[e].street].arterial || !(bent == 0 || rng.random_bool(p.curve_prob)) {
            continue;
        }
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let full = sign * uniform(rng, 0.5, 1.0) * max_bend;
        for bend in [full, 0.5 * full] {
            let gaps_ok = [edges[e].a, edges[e].b].iter().all(|&n| {
                let heads = at_node[n]
                    .iter()
                    .map(|end| {
                        let b = if end.edge == e { bend } else { edges[end.edge].arc.bend() };
                        departure(nodes, &edges[end.edge], b, end.at_start)
                    })
                    .collect();
                min_gap(heads) >= MIN_GAP_RAD
            });
            if gaps_ok {
                let edge = &mut edges[e];
                edge.arc = Arc::between(nodes[edge.a], nodes[edge.b], bend);
                bent += 1;
                break;
            }
        }
    }
}
