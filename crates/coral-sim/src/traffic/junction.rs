//! Where NPCs on different lanes can touch, and who may go first.
//!
//! NPCs follow each other along their own lanes (see [`super`]); what that
//! cannot see is a vehicle on another lane whose surface overlaps: crossing,
//! merging and diverging connectors in junctions, and merges outside them.
//! [`ConflictTable`] finds those places once per map: for every pair of
//! driving lanes that are not one another's successor, the set of centre
//! positions `s` on each lane at which a body there overlaps a body on the
//! other lane (sampled every [`SAMPLE_M`], boxes padded by [`PAD_M`]). The
//! hull of that set on each lane is a *zone*; the two zones of a pair
//! conflict.
//!
//! Right of way is a first-come reservation of zones (no vehicle enters a
//! zone it does not hold; see `Traffic::step`): a vehicle at the head of its
//! queue asks, a little more than its braking distance before the first
//! zone, for every zone up to the first place past them where it can wait
//! without standing in one, all or nothing; requests are served in the order
//! they were first made. The lights still rule signalized junctions (an NPC
//! stopped at a red light asks nothing); reservation on top of them keeps
//! permissive left turns and vehicles that cleared late on yellow apart.

use crate::geom::{heading_vec, left_normal, Vec2};
use crate::map::{LaneId, Map};

/// Spacing of the centre positions sampled along each lane, m.
pub const SAMPLE_M: f64 = 0.5;

/// Padding added to each body half-extent when finding overlaps, m: covers
/// the sampling (a body between two samples is within `SAMPLE_M / 2` of
/// one) with room to spare.
pub const PAD_M: f64 = 0.3;

/// A stretch of centre positions `[s0_m, s1_m]` on `lane` where a body
/// overlaps a body on the conflicting lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Zone {
    pub lane: LaneId,
    pub s0_m: f64,
    pub s1_m: f64,
}

/// The conflict zones of one map for one body size.
#[derive(Debug, Clone)]
pub struct ConflictTable {
    zones: Vec<Zone>,
    /// CSR: zones conflicting with zone z are `conflicts[conflict_start[z]..conflict_start[z + 1]]`.
    conflict_start: Vec<u32>,
    conflicts: Vec<u32>,
    /// CSR: zones on lane l, by `s0_m`, are `lane_zones[lane_start[l]..lane_start[l + 1]]`.
    lane_start: Vec<u32>,
    lane_zones: Vec<u32>,
}

/// An oriented rectangle: centre, unit heading, half extents (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    pub center: Vec2,
    pub dir: Vec2,
    pub half_length_m: f64,
    pub half_width_m: f64,
}

impl Obb {
    pub fn new(center: Vec2, yaw_rad: f64, half_length_m: f64, half_width_m: f64) -> Obb {
        Obb { center, dir: heading_vec(yaw_rad), half_length_m, half_width_m }
    }

    /// The four corners: front right, front left, rear left, rear right.
    pub fn corners(&self) -> [Vec2; 4] {
        let f = self.dir * self.half_length_m;
        let l = left_normal(&self.dir) * self.half_width_m;
        let c = self.center;
        [c + f - l, c + f + l, c - f + l, c - f - l]
    }

    /// Squared distance from `p` to the box (0 inside), m^2.
    #[inline]
    pub fn distance2_to(&self, p: Vec2) -> f64 {
        let d = p - self.center;
        let dx = (d.dot(&self.dir).abs() - self.half_length_m).max(0.0);
        let dy = (d.dot(&left_normal(&self.dir)).abs() - self.half_width_m).max(0.0);
        dx * dx + dy * dy
    }

    /// Whether the disc of radius `r_m` about `c` touches the box.
    #[inline]
    pub fn overlaps_circle(&self, c: Vec2, r_m: f64) -> bool {
        self.distance2_to(c) <= r_m * r_m
    }

    /// Separating-axis test (touching counts as overlap).
    #[inline]
    pub fn overlaps(&self, o: &Obb) -> bool {
        let d = o.center - self.center;
        // hl + hw bounds each box's radius without the hypot, which cost
        // more than the rest of the test for the far boxes (most of them:
        // the ego is tested against every body each step).
        let r = self.half_length_m + self.half_width_m + o.half_length_m + o.half_width_m;
        if d.norm_squared() > r * r {
            return false;
        }
        let (a, an) = (self.dir, left_normal(&self.dir));
        let (b, bn) = (o.dir, left_normal(&o.dir));
        for axis in [a, an, b, bn] {
            let ra = self.half_length_m * a.dot(&axis).abs() + self.half_width_m * an.dot(&axis).abs();
            let rb = o.half_length_m * b.dot(&axis).abs() + o.half_width_m * bn.dot(&axis).abs();
            if d.dot(&axis).abs() > ra + rb {
                return false;
            }
        }
        true
    }
}

struct Sample {
    lane: LaneId,
    s: f64,
    p: Vec2,
    yaw: f64,
}

impl ConflictTable {
    /// Finds the zones of `map` for bodies of the given half extents (m).
    pub fn build(map: &Map, half_length_m: f64, half_width_m: f64) -> ConflictTable {
        let (hl, hw) = (half_length_m + PAD_M, half_width_m + PAD_M);
        let reach = 2.0 * hl.hypot(hw);
        let mut samples = Vec::new();
        for lane in map.driving_lanes() {
            let len = lane.length();
            let n = (len / SAMPLE_M).ceil().max(1.0) as usize;
            for k in 0..=n {
                let s = (k as f64 * SAMPLE_M).min(len);
                let p = lane.centerline.point_at(s);
                samples.push(Sample { lane: lane.id, s, p, yaw: lane.centerline.heading_at(s) });
            }
        }
        let n_lanes = map.lanes().len();
        let (lo, hi) = map.bounds();
        let cell = reach;
        let nx = (((hi.x - lo.x) / cell).ceil() as usize).max(1);
        let ny = (((hi.y - lo.y) / cell).ceil() as usize).max(1);
        let cell_of = |p: &Vec2| {
            let cx = (((p.x - lo.x) / cell).floor().max(0.0) as usize).min(nx - 1);
            let cy = (((p.y - lo.y) / cell).floor().max(0.0) as usize).min(ny - 1);
            (cx, cy)
        };
        let mut start = vec![0u32; nx * ny + 1];
        for s in &samples {
            let (cx, cy) = cell_of(&s.p);
            start[cy * nx + cx + 1] += 1;
        }
        for c in 1..start.len() {
            start[c] += start[c - 1];
        }
        let mut fill = start.clone();
        let mut items = vec![0u32; samples.len()];
        for (i, s) in samples.iter().enumerate() {
            let (cx, cy) = cell_of(&s.p);
            let c = cy * nx + cx;
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        let sequential = |a: LaneId, b: LaneId| map.lane(a).successors.contains(&b) || map.lane(b).successors.contains(&a);
        // (lane a, lane b) with a < b -> [a0, a1, b0, b1].
        let mut pairs: std::collections::BTreeMap<(LaneId, LaneId), [f64; 4]> = Default::default();
        for si in &samples {
            let (cx, cy) = cell_of(&si.p);
            let bi = Obb::new(si.p, si.yaw, hl, hw);
            for y in cy.saturating_sub(1)..=(cy + 1).min(ny - 1) {
                for x in cx.saturating_sub(1)..=(cx + 1).min(nx - 1) {
                    let c = y * nx + x;
                    for &j in &items[start[c] as usize..start[c + 1] as usize] {
                        let sj = &samples[j as usize];
                        if sj.lane <= si.lane || (sj.p - si.p).norm() > reach || sequential(si.lane, sj.lane) {
                            continue;
                        }
                        if !bi.overlaps(&Obb::new(sj.p, sj.yaw, hl, hw)) {
                            continue;
                        }
                        let e = pairs.entry((si.lane, sj.lane)).or_insert([f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY]);
                        e[0] = e[0].min(si.s);
                        e[1] = e[1].max(si.s);
                        e[2] = e[2].min(sj.s);
                        e[3] = e[3].max(sj.s);
                    }
                }
            }
        }
        let mut zones = Vec::with_capacity(2 * pairs.len());
        let mut partner = Vec::with_capacity(2 * pairs.len());
        for (&(a, b), iv) in &pairs {
            // Widen by one sample step: a centre between two samples can
            // overlap where neither sample did.
            let za = zones.len() as u32;
            let (la, lb) = (map.lane(a).length(), map.lane(b).length());
            zones.push(Zone { lane: a, s0_m: (iv[0] - SAMPLE_M).max(0.0), s1_m: (iv[1] + SAMPLE_M).min(la) });
            zones.push(Zone { lane: b, s0_m: (iv[2] - SAMPLE_M).max(0.0), s1_m: (iv[3] + SAMPLE_M).min(lb) });
            partner.push(za + 1);
            partner.push(za);
        }
        // One conflict per zone: its pair's other side.
        let conflict_start: Vec<u32> = (0..=zones.len() as u32).collect();
        let conflicts = partner;
        let mut by_lane: Vec<Vec<u32>> = vec![Vec::new(); n_lanes];
        for (z, zone) in zones.iter().enumerate() {
            by_lane[zone.lane as usize].push(z as u32);
        }
        let mut lane_start = Vec::with_capacity(n_lanes + 1);
        let mut lane_zones = Vec::with_capacity(zones.len());
        lane_start.push(0);
        for mut l in by_lane {
            l.sort_by(|&x, &y| zones[x as usize].s0_m.total_cmp(&zones[y as usize].s0_m).then(x.cmp(&y)));
            lane_zones.extend(l);
            lane_start.push(lane_zones.len() as u32);
        }
        ConflictTable { zones, conflict_start, conflicts, lane_start, lane_zones }
    }

    pub fn len(&self) -> usize {
        self.zones.len()
    }

    pub fn is_empty(&self) -> bool {
        self.zones.is_empty()
    }

    pub fn zone(&self, z: u32) -> &Zone {
        &self.zones[z as usize]
    }

    /// Zones on `lane`, by start.
    #[inline]
    pub fn zones_on(&self, lane: LaneId) -> &[u32] {
        let l = lane as usize;
        &self.lane_zones[self.lane_start[l] as usize..self.lane_start[l + 1] as usize]
    }

    /// Zones that conflict with `z`.
    #[inline]
    pub fn conflicts(&self, z: u32) -> &[u32] {
        let z = z as usize;
        &self.conflicts[self.conflict_start[z] as usize..self.conflict_start[z + 1] as usize]
    }

    /// Whether a centre at `s_m` on `lane`, within `margin_m`, lies in a zone.
    pub fn in_zone(&self, lane: LaneId, s_m: f64, margin_m: f64) -> bool {
        self.zones_on(lane).iter().any(|&z| {
            let zone = &self.zones[z as usize];
            s_m >= zone.s0_m - margin_m && s_m <= zone.s1_m + margin_m
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_maps::{self, NetOpts};

    #[test]
    fn obb_overlap_cases() {
        let a = Obb::new(Vec2::new(0.0, 0.0), 0.0, 2.0, 1.0);
        assert!(a.overlaps(&Obb::new(Vec2::new(3.9, 0.0), 0.0, 2.0, 1.0)));
        assert!(!a.overlaps(&Obb::new(Vec2::new(4.1, 0.0), 0.0, 2.0, 1.0)));
        assert!(!a.overlaps(&Obb::new(Vec2::new(0.0, 2.1), 0.0, 2.0, 1.0)));
        // Rotated 45 degrees: the corner reaches sqrt(4.5) ~ 2.12 along x.
        let r = Obb::new(Vec2::new(4.0, 0.0), std::f64::consts::FRAC_PI_4, 1.5, 1.5);
        assert!(a.overlaps(&r));
        let r = Obb::new(Vec2::new(4.2, 0.0), std::f64::consts::FRAC_PI_4, 1.5, 1.5);
        assert!(!a.overlaps(&r));
        // Only an edge axis of the rotated box separates these two.
        let thin = Obb::new(Vec2::new(2.6, 1.6), -std::f64::consts::FRAC_PI_4, 1.0, 0.1);
        assert!(!a.overlaps(&thin));
    }

    #[test]
    fn a_grid_junction_has_crossing_zones_and_parallel_lanes_none() {
        let o = NetOpts { lanes_per_dir: 2, ..Default::default() };
        let map = crate::map::Map::build(test_maps::grid("g", 3, 80.0, &o)).unwrap();
        let t = ConflictTable::build(&map, 2.4, 1.05);
        assert!(!t.is_empty());
        for z in 0..t.len() as u32 {
            let zone = t.zone(z);
            let lane = map.lane(zone.lane);
            assert!(zone.s0_m <= zone.s1_m && zone.s1_m <= lane.length() + 1e-9);
            for &c in t.conflicts(z) {
                let other = map.lane(t.zone(c).lane);
                assert_ne!(other.id, lane.id);
                assert!(t.conflicts(c).contains(&z), "conflicts are symmetric");
                assert!(!lane.successors.contains(&other.id) && !other.successors.contains(&lane.id));
                // Zones of straight road lanes (outside junctions) only come
                // from merges and diverges at their ends, never along them.
                if lane.junction.is_none() {
                    let mid = 0.5 * lane.length();
                    assert!(!(zone.s0_m < mid - 5.0 && zone.s1_m > mid + 5.0), "zone along road lane {}", lane.id);
                }
            }
        }
        // A connector crossing another (both in the junction) conflicts.
        let crossing = (0..t.len() as u32).any(|z| {
            let a = map.lane(t.zone(z).lane);
            t.conflicts(z).iter().any(|&c| {
                let b = map.lane(t.zone(c).lane);
                a.junction.is_some() && b.junction.is_some() && a.predecessors != b.predecessors && a.successors != b.successors
            })
        });
        assert!(crossing);
    }
}
