//! Traffic lights: from the file's signals, or synthesized at junctions.
//!
//! # From the file
//!
//! Signals of type `1000001` (OpenDRIVE's generic traffic light) are lights.
//! The lanes a light governs are found, in order of preference:
//!
//! 1. from its `<signalReference>`s: each reference's `<validity>` lanes on
//!    the referencing road at the reference's s (all lanes in the
//!    reference's orientation when it gives no validity). A referenced lane
//!    on a junction's connecting road stands for the lanes that enter it
//!    (its predecessors outside the junction). This is how CARLA's towns
//!    (RoadRunner exports) describe their lights: the signal itself stands on
//!    the incoming road with a meaningless `validity 0..0`, and its
//!    references on the connecting roads name the lanes it stops;
//! 2. otherwise from the signal's own `<validity>` (non-zero lanes) on its
//!    road at its s, or without one, from its `orientation`: `+` governs the
//!    lanes that travel along +s, `-` those that travel against it, `none`
//!    both. Where the lanes so chosen do not lead into a junction but the
//!    other direction's lanes do, the other direction is used (some writers
//!    give the direction the head faces instead of the traffic it serves).
//!
//! Each governed driving lane gets a stop line at its exit end (the junction
//! entry) with a 6 m trigger; a lane keeps the first light that claims it.
//!
//! Lights are grouped into one [`LightController`] per junction (the
//! junction their lanes lead into; lights leading into no junction get one
//! each). Signal groups: lights that share a file `<controller>` share a
//! group, and so do lights whose approach headings are within 30 degrees of
//! opposite (opposing approaches run together, crossing ones alternate).
//! More than four groups are merged pairwise (closest approach axes first)
//! down to four.
//!
//! # Synthesized
//!
//! Every junction that three or more roads enter gets one controller and one
//! light per incoming road, governing that road's driving lanes that lead into
//! the junction; incoming roads are grouped by the same heading rule. The
//! head stands 1 m beyond the right edge of the road's rightmost incoming
//! lane, at its end.
//!
//! Timing everywhere: `LightTiming::for_groups(10, 3, groups)` (CARLA's
//! defaults), group `g` offset by `13 g` seconds.

use std::collections::HashMap;

use super::lanes::{world, LaneGraph};
use super::parse::{Orientation, RawDoc};
use crate::geom::{wrap_angle, Vec2};
use crate::map::{LaneId, LaneSpec, LaneType, LightController, LightTiming, StopLine, TrafficLight};

pub const TRIGGER_LENGTH_M: f64 = 6.0;
pub const GREEN_S: f64 = 10.0;
pub const YELLOW_S: f64 = 3.0;
pub const MAX_GROUPS: usize = 4;
/// Approaches whose headings are within this of opposite share a group.
pub const OPPOSITE_TOL_RAD: f64 = 30.0 * std::f64::consts::PI / 180.0;
/// OpenDRIVE's type for a (generic) traffic light.
pub const TRAFFIC_LIGHT_TYPE: &str = "1000001";

#[derive(Debug, Clone, Default)]
pub(crate) struct Lights {
    pub controllers: Vec<LightController>,
    pub lights: Vec<TrafficLight>,
    /// Stop lines not placed because another light already governs the lane.
    pub duplicate_stop_lines: usize,
}

pub(crate) fn lane_length(l: &LaneSpec) -> f64 {
    l.centerline.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

fn end_heading(l: &LaneSpec) -> f64 {
    let n = l.centerline.len();
    let d = l.centerline[n - 1] - l.centerline[n - 2];
    d.y.atan2(d.x)
}

fn preds(lanes: &[LaneSpec]) -> Vec<Vec<LaneId>> {
    let mut p = vec![Vec::new(); lanes.len()];
    for (i, l) in lanes.iter().enumerate() {
        for &s in &l.successors {
            p[s as usize].push(i as LaneId);
        }
    }
    p
}

/// The junction a lane leads into (its first successor's), if any.
fn leads_into(lanes: &[LaneSpec], l: LaneId) -> Option<u32> {
    lanes[l as usize].successors.iter().find_map(|&s| lanes[s as usize].junction)
}

/// Whether the file has any traffic-light signal.
pub(crate) fn file_has_lights(doc: &RawDoc) -> bool {
    doc.roads.iter().any(|r| r.signals.iter().any(|s| s.kind == TRAFFIC_LIGHT_TYPE))
}

struct Proto {
    source_id: String,
    position: Vec2,
    lanes: Vec<LaneId>,
    /// File controllers it belongs to.
    file_ctrl: Vec<String>,
}

fn expand(validity: &[(i32, i32)]) -> Vec<i32> {
    let mut v = Vec::new();
    for &(a, b) in validity {
        let (lo, hi) = (a.min(b), a.max(b));
        // Bound hostile ranges: no road has more than a few dozen lanes.
        if (hi as i64 - lo as i64) > 256 {
            continue;
        }
        for id in lo..=hi {
            if id != 0 && !v.contains(&id) {
                v.push(id);
            }
        }
    }
    v
}

/// Driving lanes of road `r` at `s` by explicit ids, or by orientation.
fn lanes_at(g: &LaneGraph, lanes: &[LaneSpec], r: usize, s: f64, ids: &[i32], o: Orientation) -> Vec<LaneId> {
    let prep = &g.roads[r];
    let k = prep.section_at(s);
    let sec = &prep.secs[k];
    let pick = |want: Option<bool>| -> Vec<LaneId> {
        sec.lanes()
            .filter(|l| ids.is_empty() || ids.contains(&l.id))
            .filter_map(|l| g.node_lane.get(&(r as u32, k as u32, l.id)).copied())
            .filter(|&li| lanes[li as usize].kind == LaneType::Driving)
            .filter(|&li| want.is_none_or(|f| g.meta[li as usize].forward == f))
            .collect()
    };
    if !ids.is_empty() {
        return pick(None);
    }
    match o {
        Orientation::Both => pick(None),
        Orientation::Plus | Orientation::Minus => {
            let fwd = o == Orientation::Plus;
            let chosen = pick(Some(fwd));
            let into = |v: &[LaneId]| v.iter().any(|&l| leads_into(lanes, l).is_some());
            if !into(&chosen) {
                let other = pick(Some(!fwd));
                if into(&other) {
                    return other;
                }
            }
            chosen
        }
    }
}

/// Approach heading of a set of lanes: mean direction at their ends.
fn approach_heading(lanes: &[LaneSpec], v: &[LaneId]) -> Option<f64> {
    let mut d = Vec2::zeros();
    for &l in v {
        let h = end_heading(&lanes[l as usize]);
        d += Vec2::new(h.cos(), h.sin());
    }
    (d.norm() > 1e-9).then(|| d.y.atan2(d.x))
}

fn find(p: &mut [usize], i: usize) -> usize {
    let mut r = i;
    while p[r] != r {
        r = p[r];
    }
    let mut i = i;
    while p[i] != r {
        let n = p[i];
        p[i] = r;
        i = n;
    }
    r
}

/// Groups approaches: `same[i][j]` forces a shared group; opposite headings
/// share one; at most [`MAX_GROUPS`]. Returns the group of each approach.
fn group(headings: &[Option<f64>], forced: &[(usize, usize)]) -> Vec<u32> {
    let n = headings.len();
    let mut p: Vec<usize> = (0..n).collect();
    for &(a, b) in forced {
        let (ra, rb) = (find(&mut p, a), find(&mut p, b));
        p[ra] = rb;
    }
    // Opposing approaches pair up one-to-one (closest to opposite first), so
    // that irregular junctions do not chain every approach into one group.
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if let (Some(a), Some(b)) = (headings[i], headings[j]) {
                let dev = wrap_angle(a - b - std::f64::consts::PI).abs();
                if dev <= OPPOSITE_TOL_RAD {
                    pairs.push((dev, i, j));
                }
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut paired = vec![false; n];
    for (_, i, j) in pairs {
        if !paired[i] && !paired[j] {
            paired[i] = true;
            paired[j] = true;
            let (ri, rj) = (find(&mut p, i), find(&mut p, j));
            p[ri] = rj;
        }
    }
    // Groups in order of first appearance, with a mean axis each.
    let mut roots: Vec<usize> = Vec::new();
    let mut of = vec![0usize; n];
    for (i, g) in of.iter_mut().enumerate() {
        let r = find(&mut p, i);
        *g = roots.iter().position(|&x| x == r).unwrap_or_else(|| {
            roots.push(r);
            roots.len() - 1
        });
    }
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); roots.len()];
    for i in 0..n {
        members[of[i]].push(i);
    }
    // Axis (heading mod pi, doubled-angle mean) of each group.
    let axis = |m: &[usize]| -> Option<f64> {
        let mut d = Vec2::zeros();
        for &i in m {
            if let Some(h) = headings[i] {
                d += Vec2::new((2.0 * h).cos(), (2.0 * h).sin());
            }
        }
        (d.norm() > 1e-9).then(|| 0.5 * d.y.atan2(d.x))
    };
    while members.len() > MAX_GROUPS {
        let mut best = (f64::INFINITY, 0, 1);
        for a in 0..members.len() {
            for b in a + 1..members.len() {
                let d = match (axis(&members[a]), axis(&members[b])) {
                    (Some(x), Some(y)) => wrap_angle(2.0 * (x - y)).abs() / 2.0,
                    _ => 0.0,
                };
                if d < best.0 {
                    best = (d, a, b);
                }
            }
        }
        let merged = members.remove(best.2);
        members[best.1].extend(merged);
    }
    let mut out = vec![0u32; n];
    for (g, m) in members.iter().enumerate() {
        for &i in m {
            out[i] = g as u32;
        }
    }
    out
}

/// Turns light prototypes into controllers and lights, one controller per
/// junction the lights lead into.
fn assemble(protos: Vec<Proto>, lanes: &[LaneSpec]) -> Lights {
    let mut out = Lights::default();
    // Junction key of each light: the junction most of its lanes lead into.
    let key = |p: &Proto| -> Option<u32> {
        let mut c: Vec<(u32, usize)> = Vec::new();
        for &l in &p.lanes {
            if let Some(j) = leads_into(lanes, l) {
                match c.iter_mut().find(|e| e.0 == j) {
                    Some(e) => e.1 += 1,
                    None => c.push((j, 1)),
                }
            }
        }
        c.iter().max_by_key(|e| e.1).map(|e| e.0)
    };
    let mut by_key: Vec<(Option<u32>, Vec<usize>)> = Vec::new();
    for (i, p) in protos.iter().enumerate() {
        let k = key(p);
        match by_key.iter_mut().find(|e| e.0 == k && k.is_some()) {
            Some(e) => e.1.push(i),
            None => by_key.push((k, vec![i])),
        }
    }
    let mut claimed = vec![false; lanes.len()];
    for (_, members) in by_key {
        let headings: Vec<Option<f64>> = members.iter().map(|&i| approach_heading(lanes, &protos[i].lanes)).collect();
        let mut forced = Vec::new();
        for a in 0..members.len() {
            for b in a + 1..members.len() {
                if protos[members[a]].file_ctrl.iter().any(|c| protos[members[b]].file_ctrl.contains(c)) {
                    forced.push((a, b));
                }
            }
        }
        let groups = group(&headings, &forced);
        let ngroups = groups.iter().map(|&g| g as usize + 1).max().unwrap_or(1);
        let timing = LightTiming::for_groups(GREEN_S, YELLOW_S, ngroups);
        let cid = out.controllers.len() as u32;
        out.controllers.push(LightController {
            id: cid,
            timing,
            group_offsets_s: (0..ngroups.max(1)).map(|g| g as f64 * (GREEN_S + YELLOW_S)).collect(),
        });
        for (m, &i) in members.iter().enumerate() {
            let p = &protos[i];
            let mut stop_lines = Vec::new();
            for &l in &p.lanes {
                if claimed[l as usize] {
                    out.duplicate_stop_lines += 1;
                    continue;
                }
                claimed[l as usize] = true;
                stop_lines.push(StopLine { lane: l, s: lane_length(&lanes[l as usize]), trigger_length_m: TRIGGER_LENGTH_M });
            }
            out.lights.push(TrafficLight {
                id: out.lights.len() as u32,
                source_id: p.source_id.clone(),
                controller: cid,
                group: groups[m],
                position: p.position,
                stop_lines,
            });
        }
    }
    out
}

/// Lights from the file's signals.
pub(crate) fn from_file(doc: &RawDoc, g: &LaneGraph, lanes: &[LaneSpec]) -> Lights {
    let pred = preds(lanes);
    let mut refs: HashMap<&str, Vec<(usize, &super::parse::RawSignalRef)>> = HashMap::new();
    for (ri, r) in doc.roads.iter().enumerate() {
        for sr in &r.signal_refs {
            refs.entry(sr.id.as_str()).or_default().push((ri, sr));
        }
    }
    let mut ctrl_of: HashMap<&str, Vec<String>> = HashMap::new();
    for c in &doc.controllers {
        for s in &c.signals {
            let v = ctrl_of.entry(s.as_str()).or_default();
            if !v.contains(&c.id) {
                v.push(c.id.clone());
            }
        }
    }
    let mut protos = Vec::new();
    for (ri, road) in doc.roads.iter().enumerate() {
        for sig in road.signals.iter().filter(|s| s.kind == TRAFFIC_LIGHT_TYPE) {
            let mut governed: Vec<LaneId> = Vec::new();
            let push = |l: LaneId, v: &mut Vec<LaneId>| {
                if !v.contains(&l) {
                    v.push(l);
                }
            };
            for &(rr, sr) in refs.get(sig.id.as_str()).map(Vec::as_slice).unwrap_or(&[]) {
                let ids = expand(&sr.validity);
                for l in lanes_at(g, lanes, rr, sr.s, &ids, sr.orientation) {
                    if lanes[l as usize].junction.is_some() {
                        for &p in &pred[l as usize] {
                            if lanes[p as usize].junction.is_none() {
                                push(p, &mut governed);
                            }
                        }
                    } else {
                        push(l, &mut governed);
                    }
                }
            }
            if governed.is_empty() {
                let ids = expand(&sig.validity);
                for l in lanes_at(g, lanes, ri, sig.s, &ids, sig.orientation) {
                    push(l, &mut governed);
                }
            }
            let s = sig.s.clamp(0.0, road.length);
            let position = world(road.refline.pose(s), sig.t);
            protos.push(Proto {
                source_id: sig.id.clone(),
                position,
                lanes: governed,
                file_ctrl: ctrl_of.get(sig.id.as_str()).cloned().unwrap_or_default(),
            });
        }
    }
    assemble(protos, lanes)
}

/// Lights synthesized at every junction with three or more incoming roads.
pub(crate) fn synthesize(g: &LaneGraph, lanes: &[LaneSpec]) -> Lights {
    let nj = g.junctions.len();
    // Incoming (road, lanes) per junction, in lane order.
    let mut incoming: Vec<Vec<(i64, u32, Vec<LaneId>)>> = vec![Vec::new(); nj];
    for (i, l) in lanes.iter().enumerate() {
        if l.kind != LaneType::Driving || l.junction.is_some() || g.meta[i].derived {
            continue;
        }
        let Some(j) = leads_into(lanes, i as LaneId) else { continue };
        let road = g.meta[i].road;
        let v = &mut incoming[j as usize];
        match v.iter_mut().find(|e| e.1 == road) {
            Some(e) => e.2.push(i as LaneId),
            None => v.push((l.road_id, road, vec![i as LaneId])),
        }
    }
    let mut protos = Vec::new();
    for (j, inc) in incoming.into_iter().enumerate() {
        if inc.len() < 3 {
            continue;
        }
        for (road_id, _, ls) in inc {
            // Rightmost lane: the one with the largest |OpenDRIVE id|.
            let &r = ls.iter().max_by_key(|&&l| lanes[l as usize].source_lane.abs()).unwrap();
            let lane = &lanes[r as usize];
            let n = lane.centerline.len();
            let end = lane.centerline[n - 1];
            let h = end_heading(lane);
            let right = Vec2::new(h.sin(), -h.cos());
            let position = end + right * (0.5 * lane.widths[n - 1] + 1.0);
            protos.push(Proto { source_id: format!("synth-j{j}-r{road_id}"), position, lanes: ls, file_ctrl: Vec::new() });
        }
    }
    assemble(protos, lanes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn four_way_groups_alternate() {
        // N, E, S, W approaches: N/S share, E/W share.
        let h = [Some(-PI / 2.0), Some(PI), Some(PI / 2.0), Some(0.0)];
        let g = group(&h, &[]);
        assert_eq!(g[0], g[2]);
        assert_eq!(g[1], g[3]);
        assert_ne!(g[0], g[1]);
    }

    #[test]
    fn t_junction_has_two_or_three_groups() {
        // Two opposing approaches plus one from the side.
        let h = [Some(0.0), Some(PI + 0.2), Some(PI / 2.0)];
        let g = group(&h, &[]);
        assert_eq!(g[0], g[1]);
        assert_ne!(g[0], g[2]);
        // Three at 120 degrees: no pair is opposite.
        let h = [Some(0.0), Some(2.0 * PI / 3.0), Some(-2.0 * PI / 3.0)];
        let g = group(&h, &[]);
        assert_eq!(g.iter().collect::<std::collections::HashSet<_>>().len(), 3);
    }

    #[test]
    fn group_count_is_capped() {
        // Six approaches within 100 degrees of each other: none opposite.
        let h: Vec<Option<f64>> = (0..6).map(|k| Some((k as f64 * 20.0).to_radians())).collect();
        let g = group(&h, &[]);
        assert!(g.iter().all(|&x| (x as usize) < MAX_GROUPS));
        assert_eq!(*g.iter().max().unwrap() as usize + 1, MAX_GROUPS);
    }

    #[test]
    fn opposites_pair_one_to_one() {
        // Seven approaches 51 degrees apart: each is within 30 degrees of
        // opposite of two others; pairing must not chain them all together.
        let h: Vec<Option<f64>> = (0..7).map(|k| Some(k as f64 * 2.0 * PI / 7.0)).collect();
        let g = group(&h, &[]);
        let n = g.iter().collect::<std::collections::HashSet<_>>().len();
        assert!(n >= 3, "{g:?}");
        for k in 0..MAX_GROUPS as u32 {
            assert!(g.iter().filter(|&&x| x == k).count() <= 3, "{g:?}");
        }
    }

    #[test]
    fn forced_groups_are_kept() {
        let h = [Some(0.0), Some(PI / 2.0), Some(PI)];
        let g = group(&h, &[(0, 1)]);
        assert!(g[0] == g[1] && g[1] == g[2]);
    }

    #[test]
    fn validity_expansion_skips_lane_zero() {
        assert_eq!(expand(&[(-2, 1)]), vec![-2, -1, 1]);
        assert_eq!(expand(&[(0, 0)]), Vec::<i32>::new());
        assert!(expand(&[(i32::MIN, i32::MAX)]).is_empty());
    }
}
