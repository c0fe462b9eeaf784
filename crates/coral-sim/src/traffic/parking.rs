//! Where parked vehicles may stand: the kerb space of a map.
//!
//! The rule: a parked body lies wholly on a parking or shoulder lane
//! outside junctions, centred on that lane and aligned with it, with no
//! point of it on driving surface (a driving lane or a junction area) and
//! no obstacle at least [`PARK_OBSTACLE_MIN_HEIGHT_M`] tall under it. So a
//! parked vehicle never narrows a driving lane: NPCs (which drive the lane
//! centrelines exactly) cannot touch it, and the ego meets it only by
//! leaving the road. Driving lanes are never parked on, however wide: no
//! town has one wide enough to hold a parked body beside an NPC on its
//! centreline (that needs about 7 m), and we do not want parked cars to
//! block the lane an ego routes on.
//!
//! Maps without such kerb lanes (the built-in towns, whose driving lanes
//! meet the sidewalk, and CARLA's Town01/02 with their 0.3 m shoulders)
//! have no kerb space: `parked_per_km` places nothing there.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::geom::{heading_vec, left_normal, Vec2};
use crate::map::{LaneId, LaneType, Map, Surface};
use crate::scene::Scene;

/// Spacing of the candidate centre positions along a kerb lane, m.
pub const SAMPLE_M: f64 = 0.5;

/// Obstacles at least this tall rule a spot out (curbs, 0.15 m, do not: a
/// parked car stands beside or over the kerb), m. The env's default
/// `collision_min_height_m`.
pub const PARK_OBSTACLE_MIN_HEIGHT_M: f64 = 0.3;

/// Spacing of the points checked along the body's outline, m.
const OUTLINE_STEP_M: f64 = 0.25;

/// The kerb space of one map for one body size.
#[derive(Debug, Clone)]
pub struct ParkingTable {
    /// Ranges of allowed centre positions: (lane, s_lo, s_hi).
    ranges: Vec<(LaneId, f64, f64)>,
    cum_m: Vec<f64>,
    /// Kerb length where a parked body fits, km (the ranges plus a body
    /// length each): what `parked_per_km` counts against.
    pub kerb_km: f64,
}

impl ParkingTable {
    pub fn build(map: &Map, scene: &Scene, half_length_m: f64, half_width_m: f64) -> ParkingTable {
        let mut ranges = Vec::new();
        let mut cum_m = Vec::new();
        let (mut acc, mut kerb) = (0.0, 0.0);
        for lane in map.lanes().iter().filter(|l| matches!(l.kind, LaneType::Parking | LaneType::Shoulder) && l.junction.is_none()) {
            let len = lane.length();
            let lo = half_length_m + super::spawn::END_MARGIN_M;
            let hi = len - half_length_m - super::spawn::END_MARGIN_M;
            if hi <= lo || lane.widths.iter().all(|&w| w < 2.0 * half_width_m) {
                continue;
            }
            let n = ((hi - lo) / SAMPLE_M).floor() as usize;
            let mut run: Option<f64> = None;
            for k in 0..=n + 1 {
                let s = lo + k as f64 * SAMPLE_M;
                let ok = k <= n && fits(map, scene, lane.id, s, half_length_m, half_width_m);
                match (ok, run) {
                    (true, None) => run = Some(s),
                    (false, Some(a)) => {
                        let b = s - SAMPLE_M;
                        // Each sample stands for SAMPLE_M of centre positions
                        // (a lone one is a spot too).
                        acc += b - a + SAMPLE_M;
                        kerb += b - a + 2.0 * half_length_m;
                        ranges.push((lane.id, a, b));
                        cum_m.push(acc);
                        run = None;
                    }
                    _ => {}
                }
            }
        }
        ParkingTable { ranges, cum_m, kerb_km: kerb / 1000.0 }
    }

    pub fn is_empty(&self) -> bool {
        self.ranges.is_empty()
    }

    /// A centre position drawn uniformly over the kerb space: (lane, s).
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Option<(LaneId, f64)> {
        let total = *self.cum_m.last()?;
        let x = rng.random::<f64>() * total;
        let k = self.cum_m.partition_point(|&c| c <= x).min(self.ranges.len() - 1);
        let (lane, lo, hi) = self.ranges[k];
        let before = if k == 0 { 0.0 } else { self.cum_m[k - 1] };
        // The range's weight is (hi - lo) + SAMPLE_M: scale back onto [lo, hi].
        let u = (x - before) / (hi - lo + SAMPLE_M);
        Some((lane, (lo + u * (hi - lo)).clamp(lo, hi)))
    }
}

/// Whether a body centred at `s` on kerb lane `lane` stands wholly off the
/// driving surface, inside the kerb lane's width and clear of obstacles.
fn fits(map: &Map, scene: &Scene, lane: LaneId, s: f64, hl: f64, hw: f64) -> bool {
    let l = map.lane(lane);
    // The lane must hold the body's width over its whole length.
    let mut k = -hl;
    while k <= hl + 1e-9 {
        if l.width_at((s + k).clamp(0.0, l.length())) < 2.0 * hw {
            return false;
        }
        k += OUTLINE_STEP_M;
    }
    let c = l.centerline.point_at(s);
    let yaw = l.centerline.heading_at(s);
    let (u, n) = (heading_vec(yaw), left_normal(&heading_vec(yaw)));
    // The outline and the centre line of the body, every OUTLINE_STEP_M.
    let mut x = -hl;
    while x <= hl + 1e-9 {
        for y in [-hw, 0.0, hw] {
            let p: Vec2 = c + u * x + n * y;
            if map.surface_at(&p) == Surface::Driving {
                return false;
            }
        }
        x += OUTLINE_STEP_M;
    }
    let mut y = -hw;
    while y <= hw + 1e-9 {
        for x in [-hl, hl] {
            if map.surface_at(&(c + u * x + n * y)) == Surface::Driving {
                return false;
            }
        }
        y += OUTLINE_STEP_M;
    }
    scene.first_overlap(c, hl, hw, yaw, PARK_OBSTACLE_MIN_HEIGHT_M).is_none()
}

/// Pose of a parked body at `s` on `lane`: centre and yaw.
pub fn pose(map: &Map, lane: LaneId, s: f64) -> (Vec2, f64) {
    let l = map.lane(lane);
    (l.centerline.point_at(s), l.centerline.heading_at(s))
}
