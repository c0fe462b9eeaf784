//! Built-in procedural towns: seeded, CARLA-like street grids with lanes,
//! signalized junctions, sidewalks and a static scene of obstacles, so that
//! training runs out of the box on as many towns as there are seeds.
//!
//! [`generate`] runs three stages that draw from one ChaCha8 stream:
//!
//! 1. [`layout`]: the street graph. Nodes on a jittered grid, two-way roads
//!    along the rows and columns, some edges removed (T-junctions) and some
//!    bent into arcs, one or two straight multi-lane arterials.
//! 2. [`roads`]: the lanes of every road, set back from each node far enough
//!    for the junction between the road ends; connector lanes through each
//!    junction; junction outlines; traffic lights at junctions of degree >= 3.
//! 3. [`obstacles`]: curbs along every road edge, street lamps, trees and
//!    traffic-light poles on the sidewalks, and buildings set back behind them.
//!
//! The same preset and seed give the same town on any machine: the random
//! stream is ChaCha (portable), floats are drawn from it through one helper,
//! and every stage iterates vectors in index order.

mod layout;
mod obstacles;
mod raster;
mod roads;
#[cfg(test)]
mod tests;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Result, SimError};
use crate::map::MapSpec;
use crate::scene::Obstacle;

/// A generated town: the road map and the static obstacles around it.
#[derive(Debug, Clone)]
pub struct TownSpec {
    pub map: MapSpec,
    pub obstacles: Vec<Obstacle>,
}

/// Names of the presets, the default first.
pub const PRESETS: &[&str] = &["grid", "compact", "suburb"];

/// The preset used when a config names none.
pub const DEFAULT_PRESET: &str = PRESETS[0];

/// Generates the town of `preset` for `seed`. Same preset and seed give an
/// identical town; an unknown preset is a configuration error that lists the
/// valid names.
pub fn generate(preset: &str, seed: u64) -> Result<TownSpec> {
    let p = PRESET_TABLE.iter().find(|p| p.name == preset).ok_or_else(|| {
        SimError::config("preset", preset, format!("unknown town preset; valid presets are {}", PRESETS.join(", ")))
    })?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let layout = layout::generate(p, &mut rng);
    let net = roads::build(&layout, format!("{preset}-{seed}"))?;
    let obstacles = obstacles::place(&net, p, &mut rng);
    Ok(TownSpec { map: net.spec, obstacles })
}

/// The knobs of one preset. Lengths in metres, probabilities in [0, 1].
#[derive(Debug)]
struct Preset {
    name: &'static str,
    /// Grid nodes along x and along y (>= 3 each, so that there is an
    /// interior row for the arterial).
    columns: usize,
    rows: usize,
    /// Distance between the outermost node columns and rows. The lanes and
    /// sidewalks of the border roads add a few metres on each side.
    size_m: [f64; 2],
    /// Largest displacement of an interior node from its grid position. At
    /// most a tenth of the node spacing, which keeps the roads at a node at
    /// least ~60 degrees apart before any bending.
    jitter_m: f64,
    /// Fraction of the removable edges (interior, not on an arterial) to try
    /// to remove; each removal turns two 4-way junctions into T-junctions.
    removal: f64,
    /// Probability that a non-arterial edge is bent into an arc (at least
    /// one always is), and the largest total heading change of such an arc.
    curve_prob: f64,
    max_bend_deg: f64,
    /// Whether a column arterial crosses the row arterial (there is always one
    /// row arterial).
    arterial_column: bool,
    /// Probability that a normal street has two lanes per direction.
    two_lane_prob: f64,
    lane_width_m: [f64; 2],
    sidewalk_m: [f64; 2],
    building_height_m: [f64; 2],
    /// Probability of a tree at each tree slot along a sidewalk.
    tree_prob: f64,
}

const PRESET_TABLE: &[Preset] = &[
    Preset {
        name: "grid",
        columns: 6,
        rows: 6,
        size_m: [500.0, 500.0],
        jitter_m: 8.0,
        removal: 0.12,
        curve_prob: 0.15,
        max_bend_deg: 30.0,
        arterial_column: true,
        two_lane_prob: 0.25,
        lane_width_m: [3.3, 3.6],
        sidewalk_m: [2.5, 3.0],
        building_height_m: [10.0, 40.0],
        tree_prob: 0.5,
    },
    Preset {
        name: "compact",
        columns: 6,
        rows: 6,
        size_m: [400.0, 400.0],
        jitter_m: 6.0,
        removal: 0.12,
        curve_prob: 0.1,
        max_bend_deg: 25.0,
        arterial_column: false,
        two_lane_prob: 0.0,
        lane_width_m: [3.2, 3.4],
        sidewalk_m: [2.0, 2.5],
        building_height_m: [12.0, 40.0],
        tree_prob: 0.3,
    },
    Preset {
        name: "suburb",
        columns: 5,
        rows: 5,
        size_m: [520.0, 520.0],
        jitter_m: 12.0,
        removal: 0.4,
        curve_prob: 0.5,
        max_bend_deg: 60.0,
        arterial_column: false,
        two_lane_prob: 0.1,
        lane_width_m: [3.3, 3.5],
        sidewalk_m: [2.0, 2.5],
        building_height_m: [8.0, 16.0],
        tree_prob: 0.9,
    },
];

/// A float uniform in [lo, hi) (lo when the range is empty). All float draws
/// go through here: it never panics on an empty range and uses only the
/// portable 53-bit conversion of the generator's output.
fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// An index uniform in 0..n (n >= 1), drawn as u32 so that it does not depend
/// on the platform's usize.
fn index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    rng.random_range(0..n.max(1) as u32) as usize
}
