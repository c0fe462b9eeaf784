//! Where NPCs may appear: driving lanes outside junctions, weighted by
//! length, so that a density per km of driving lane places vehicles
//! uniformly along the roads.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::map::{LaneId, Map};

/// Space kept free at each end of a spawn lane beyond the half body, m: a
/// vehicle never appears across a lane joint.
pub const END_MARGIN_M: f64 = 1.0;

#[derive(Debug, Clone)]
pub struct SpawnTable {
    /// Spawn lanes with the range of centre positions allowed on each.
    lanes: Vec<(LaneId, f64, f64)>,
    /// Cumulative lengths of those ranges, m.
    cum_m: Vec<f64>,
    /// Total length of driving lanes outside junctions, km: what the density
    /// `vehicles_per_km` counts against.
    pub driving_km: f64,
}

impl SpawnTable {
    pub fn build(map: &Map, half_length_m: f64) -> SpawnTable {
        let mut lanes = Vec::new();
        let mut cum_m = Vec::new();
        let mut acc = 0.0;
        let mut total = 0.0;
        for lane in map.driving_lanes().filter(|l| l.junction.is_none()) {
            let len = lane.length();
            total += len;
            let (lo, hi) = (half_length_m + END_MARGIN_M, len - half_length_m - END_MARGIN_M);
            if hi > lo {
                acc += hi - lo;
                lanes.push((lane.id, lo, hi));
                cum_m.push(acc);
            }
        }
        SpawnTable { lanes, cum_m, driving_km: total / 1000.0 }
    }

    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    /// A uniform centre position over all spawn ranges: (lane, s).
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Option<(LaneId, f64)> {
        let total = *self.cum_m.last()?;
        let x = rng.random::<f64>() * total;
        let k = self.cum_m.partition_point(|&c| c <= x).min(self.lanes.len() - 1);
        let (lane, lo, hi) = self.lanes[k];
        let before = if k == 0 { 0.0 } else { self.cum_m[k - 1] };
        Some((lane, (lo + (x - before)).clamp(lo, hi)))
    }
}
