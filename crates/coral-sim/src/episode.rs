//! Episode sampling: a start on a driving lane, a goal whose planned route
//! length lies in a requested range, and per-episode traffic-light phase
//! offsets, all drawn from one seeded ChaCha8 stream so that a seed names an
//! episode; and [`EpisodeSpec`], the JSON record that replays it exactly.
//!
//! Sampling, per attempt (at most [`SamplerConfig::max_attempts`]):
//!
//! 1. a start lane, with probability proportional to the length available
//!    for starting (the lane length less [`SamplerConfig::min_start_margin_m`]
//!    at each end), and a uniform `s` in that range;
//! 2. a target distance, uniform in `[d_min, d_max]`;
//! 3. a random walk forward from the start (a uniformly chosen successor at
//!    each lane end, or with probability [`SamplerConfig::lane_change_prob`]
//!    a legal lane change), never entering a lane twice, until it has covered
//!    the target distance; the goal goes there;
//! 4. A* from start to goal; the episode is accepted when the planned route's
//!    length lies in `[d_min, d_max]` (the shortest route may be shorter than
//!    the walk).
//!
//! The light offsets are drawn first, so they do not depend on how many
//! attempts the route took.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::map::{LaneId, LaneType, Map};
use crate::route::{RoadOption, Route, RoutePlanner, DEFAULT_SPACING_M, MAX_SPACING_M, MIN_SPACING_M};

/// A position and heading in the map plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    /// Heading, radians CCW from +x.
    pub yaw_rad: f64,
}

/// Everything needed to replay an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSpec {
    /// Name of the map ([`Map::name`]).
    pub map: String,
    pub seed: u64,
    /// On the start lane's centerline, heading along the lane.
    pub start: Pose,
    pub start_lane: LaneId,
    pub start_s_m: f64,
    /// On the goal lane's centerline, heading along the lane.
    pub goal: Pose,
    pub goal_lane: LaneId,
    pub goal_s_m: f64,
    pub route: Route,
    /// One per light controller: phase offset added to episode time.
    pub light_offsets_s: Vec<f64>,
    pub d_min_m: f64,
    pub d_max_m: f64,
    /// Seed of the episode's traffic (NPC placement and route choices). The
    /// sampler derives it from `seed`; a spec without one (written before
    /// traffic existed) uses that same derivation, so it replays the same
    /// traffic as a freshly sampled spec of its seed. Set it to vary the
    /// traffic of one route.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub traffic_seed: Option<u64>,
}

/// Domain of the traffic seeds derived from episode seeds.
pub const TRAFFIC_STREAMS: &str = "traffic";

/// The traffic seed a spec of episode seed `seed` gets by default.
pub fn default_traffic_seed(seed: u64) -> u64 {
    crate::batch::derive_seed(seed, TRAFFIC_STREAMS, 0)
}

/// How far the route's ends may lie from the start and goal poses, metres.
const ENDPOINT_TOL_M: f64 = 1e-3;

impl EpisodeSpec {
    /// The seed of this episode's traffic (see [`EpisodeSpec::traffic_seed`]).
    pub fn traffic_seed(&self) -> u64 {
        self.traffic_seed.unwrap_or_else(|| default_traffic_seed(self.seed))
    }

    /// Compact JSON; floats are written so that [`EpisodeSpec::from_json`]
    /// reads back the identical values.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("an EpisodeSpec always serializes")
    }

    /// Parses and validates a spec (see [`EpisodeSpec::validate`]).
    pub fn from_json(s: &str) -> Result<Self> {
        let spec: EpisodeSpec = serde_json::from_str(s)
            .map_err(|e| SimError::Json { context: "episode spec".into(), source: e })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Checks what a spec can be checked for without its map: finite numbers,
    /// non-negative lane coordinates and offsets, a valid distance range, and
    /// a route that starts at the start pose and ends at the goal pose.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: f64, why: &str| SimError::episode(format!("episode spec: {what} = {v} {why}"));
        for (what, v) in [
            ("start.x", self.start.x),
            ("start.y", self.start.y),
            ("start.yaw_rad", self.start.yaw_rad),
            ("goal.x", self.goal.x),
            ("goal.y", self.goal.y),
            ("goal.yaw_rad", self.goal.yaw_rad),
        ] {
            if !v.is_finite() {
                return Err(bad(what, v, "is not finite"));
            }
        }
        for (what, v) in [("start_s_m", self.start_s_m), ("goal_s_m", self.goal_s_m), ("d_min_m", self.d_min_m)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(what, v, "must be finite and >= 0"));
            }
        }
        if !(self.d_max_m.is_finite() && self.d_max_m >= self.d_min_m) {
            return Err(bad("d_max_m", self.d_max_m, &format!("must be finite and >= d_min_m ({})", self.d_min_m)));
        }
        for (i, v) in self.light_offsets_s.iter().enumerate() {
            if !(v.is_finite() && *v >= 0.0) {
                return Err(bad(&format!("light_offsets_s[{i}]"), *v, "must be finite and >= 0"));
            }
        }
        let r = &self.route;
        let (a, b) = (r.start().position(), r.goal().position());
        let ds = ((a.x - self.start.x).powi(2) + (a.y - self.start.y).powi(2)).sqrt();
        let dg = ((b.x - self.goal.x).powi(2) + (b.y - self.goal.y).powi(2)).sqrt();
        if ds.is_nan() || ds > ENDPOINT_TOL_M {
            return Err(SimError::episode(format!("episode spec: the route starts {ds:.3} m from the start pose")));
        }
        if dg.is_nan() || dg > ENDPOINT_TOL_M {
            return Err(SimError::episode(format!("episode spec: the route ends {dg:.3} m from the goal pose")));
        }
        Ok(())
    }

    /// Checks the spec against the map it is replayed on: the map's name,
    /// lane ids and lane coordinates, and one light offset per controller.
    pub fn check_map(&self, map: &Map) -> Result<()> {
        if self.map != map.name {
            return Err(SimError::episode(format!(
                "episode spec is for map {:?}, not {:?}",
                self.map, map.name
            )));
        }
        let n = map.lanes().len();
        let lane_ok = |what: &str, lane: LaneId, s: Option<f64>| -> Result<()> {
            let Some(l) = map.lanes().get(lane as usize) else {
                return Err(SimError::episode(format!("episode spec: {what} {lane} does not exist ({n} lanes)")));
            };
            if let Some(s) = s {
                if s > l.length() + 1e-6 {
                    return Err(SimError::episode(format!(
                        "episode spec: s = {s} on {what} {lane}, which is {:.3} m long",
                        l.length()
                    )));
                }
            }
            Ok(())
        };
        lane_ok("start_lane", self.start_lane, Some(self.start_s_m))?;
        lane_ok("goal_lane", self.goal_lane, Some(self.goal_s_m))?;
        for (i, w) in self.route.waypoints.iter().enumerate() {
            lane_ok(&format!("lane of route waypoint {i}"), w.lane, None)?;
        }
        if self.light_offsets_s.len() != map.controllers().len() {
            return Err(SimError::episode(format!(
                "episode spec has {} light offsets; map {} has {} light controllers",
                self.light_offsets_s.len(),
                map.name,
                map.controllers().len()
            )));
        }
        Ok(())
    }
}

/// Episode sampler settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerConfig {
    /// Route waypoint spacing, metres.
    pub spacing_m: f64,
    /// Attempts per [`EpisodeSampler::sample`] before giving up.
    pub max_attempts: u32,
    /// Never start on a junction connector lane.
    pub avoid_junction_start: bool,
    /// Don't start closer than this to either end of the start lane, metres.
    pub min_start_margin_m: f64,
    /// Never put the goal on a junction connector lane.
    pub avoid_junction_goal: bool,
    /// Probability that the sampling walk takes an available lane change
    /// rather than driving on (in [0, 1]).
    pub lane_change_prob: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            spacing_m: DEFAULT_SPACING_M,
            max_attempts: 200,
            avoid_junction_start: true,
            min_start_margin_m: 3.0,
            avoid_junction_goal: true,
            lane_change_prob: 0.25,
        }
    }
}

/// Largest `max_attempts` accepted.
pub const MAX_ATTEMPTS: u32 = 1_000_000;

impl SamplerConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.spacing_m.is_finite() && (MIN_SPACING_M..=MAX_SPACING_M).contains(&self.spacing_m)) {
            return Err(SimError::config(
                "spacing_m",
                self.spacing_m,
                format!("must be finite and in [{MIN_SPACING_M}, {MAX_SPACING_M}] m"),
            ));
        }
        if self.max_attempts == 0 || self.max_attempts > MAX_ATTEMPTS {
            return Err(SimError::config("max_attempts", self.max_attempts, format!("must be in [1, {MAX_ATTEMPTS}]")));
        }
        if !(self.min_start_margin_m.is_finite() && self.min_start_margin_m >= 0.0) {
            return Err(SimError::config("min_start_margin_m", self.min_start_margin_m, "must be finite and >= 0"));
        }
        if !(0.0..=1.0).contains(&self.lane_change_prob) {
            return Err(SimError::config("lane_change_prob", self.lane_change_prob, "must be in [0, 1]"));
        }
        Ok(())
    }
}

/// Why attempts failed, for the error message.
#[derive(Debug, Default)]
struct Failures {
    dead_end: u32,
    goal_in_junction: u32,
    too_short: u32,
    too_long: u32,
    no_route: u32,
    no_turn: u32,
}

impl std::fmt::Display for Failures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} walks ran out of unvisited lanes, {} goals fell in junctions, {} routes were too short, \
             {} too long, {} failed to plan, {} took no turn where one was asked for",
            self.dead_end, self.goal_in_junction, self.too_short, self.too_long, self.no_route, self.no_turn
        )
    }
}

/// Samples episodes on one map.
#[derive(Debug, Clone)]
pub struct EpisodeSampler<'m> {
    map: &'m Map,
    planner: RoutePlanner<'m>,
    config: SamplerConfig,
    /// Eligible start lanes with the range of s to start in.
    starts: Vec<(LaneId, f64, f64)>,
    /// Cumulative start weights (the lengths of those ranges).
    cum_weight: Vec<f64>,
}

fn uniform(rng: &mut ChaCha8Rng) -> f64 {
    rng.random::<f64>()
}

/// Uniform index in 0..n (n > 0).
fn index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    ((uniform(rng) * n as f64) as usize).min(n - 1)
}

impl<'m> EpisodeSampler<'m> {
    /// Validates `config` and collects the start lanes: driving lanes (not
    /// junction connectors when `avoid_junction_start`) longer than twice
    /// the start margin.
    pub fn new(map: &'m Map, config: SamplerConfig) -> Result<Self> {
        Self::with_planner(map, RoutePlanner::new(map), config)
    }

    /// As [`EpisodeSampler::new`] with a planner built beforehand (the
    /// planner's tables are the costly part; share them across episodes).
    pub fn with_planner(map: &'m Map, planner: RoutePlanner<'m>, config: SamplerConfig) -> Result<Self> {
        config.validate()?;
        let n_driving = map.driving_lanes().count();
        if n_driving == 0 {
            return Err(SimError::episode(format!("map {} has no driving lanes to start an episode on", map.name)));
        }
        let margin = config.min_start_margin_m;
        let mut starts = Vec::new();
        let mut cum_weight = Vec::new();
        let mut acc = 0.0;
        for lane in map.driving_lanes() {
            if config.avoid_junction_start && lane.junction.is_some() {
                continue;
            }
            let (lo, hi) = (margin, lane.length() - margin);
            if hi > lo {
                acc += hi - lo;
                starts.push((lane.id, lo, hi));
                cum_weight.push(acc);
            }
        }
        if starts.is_empty() {
            return Err(SimError::episode(format!(
                "map {}: none of its {n_driving} driving lanes can hold a start (junction lanes excluded: {}, \
                 start margin {margin} m at each end)",
                map.name, config.avoid_junction_start
            )));
        }
        Ok(EpisodeSampler { map, planner, config, starts, cum_weight })
    }

    pub fn planner(&self) -> &RoutePlanner<'m> {
        &self.planner
    }

    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// Number of lanes an episode may start on.
    pub fn start_lane_count(&self) -> usize {
        self.starts.len()
    }

    /// Samples the episode named by `seed`: a start on a driving lane and a
    /// goal whose route length lies in `[d_min_m, d_max_m]`. The same seed
    /// (on the same map and config) gives the same episode.
    ///
    /// Errors: [`SimError::Config`] for a negative or non-finite distance,
    /// `d_min_m > d_max_m` or `d_max_m == 0`; [`SimError::Episode`] when no
    /// episode was found within `max_attempts`.
    pub fn sample(&self, seed: u64, d_min_m: f64, d_max_m: f64) -> Result<EpisodeSpec> {
        self.sample_turning(seed, d_min_m, d_max_m, 0.0)
    }

    /// As [`EpisodeSampler::sample`], where with probability `turn_fraction`
    /// (in [0, 1]) the route must take at least one turn, a junction
    /// connector driven left or right: the episode draws whether it must,
    /// then rejects routes without one. At 0 nothing is drawn, so the
    /// episode is `sample`'s.
    pub fn sample_turning(&self, seed: u64, d_min_m: f64, d_max_m: f64, turn_fraction: f64) -> Result<EpisodeSpec> {
        if !(0.0..=1.0).contains(&turn_fraction) {
            return Err(SimError::config("turn_fraction", turn_fraction, "must be in [0, 1]"));
        }
        if !(d_min_m.is_finite() && d_min_m >= 0.0) {
            return Err(SimError::config("d_min_m", d_min_m, "must be finite and >= 0"));
        }
        if !(d_max_m.is_finite() && d_max_m > 0.0) {
            return Err(SimError::config("d_max_m", d_max_m, "must be finite and > 0"));
        }
        if d_min_m > d_max_m {
            return Err(SimError::config("d_min_m", d_min_m, format!("must not exceed d_max_m ({d_max_m})")));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let light_offsets_s: Vec<f64> = self
            .map
            .controllers()
            .iter()
            .map(|c| {
                let cycle = c.timing.cycle_s();
                let x = uniform(&mut rng) * cycle;
                if x < cycle { x } else { 0.0 }
            })
            .collect();
        // Drawn only when asked for, so that without it the stream is unchanged.
        let need_turn = turn_fraction > 0.0 && uniform(&mut rng) < turn_fraction;
        let total = *self.cum_weight.last().unwrap_or(&0.0);
        let mut fails = Failures::default();
        for _ in 0..self.config.max_attempts {
            let r = uniform(&mut rng) * total;
            let k = self.cum_weight.partition_point(|&c| c <= r).min(self.starts.len() - 1);
            let (start_lane, lo, hi) = self.starts[k];
            let start_s = lo + uniform(&mut rng) * (hi - lo);
            let target = d_min_m + uniform(&mut rng) * (d_max_m - d_min_m);
            let Some((goal_lane, goal_s)) = self.walk(&mut rng, start_lane, start_s, target) else {
                fails.dead_end += 1;
                continue;
            };
            if self.config.avoid_junction_goal && self.map.lane(goal_lane).junction.is_some() {
                fails.goal_in_junction += 1;
                continue;
            }
            let route = match self.planner.plan((start_lane, start_s), (goal_lane, goal_s), self.config.spacing_m) {
                Ok(r) => r,
                Err(_) => {
                    fails.no_route += 1;
                    continue;
                }
            };
            let len = route.length_m();
            if len < d_min_m {
                fails.too_short += 1;
                continue;
            }
            if len > d_max_m {
                fails.too_long += 1;
                continue;
            }
            if need_turn && !route.waypoints.iter().any(|w| matches!(w.option, RoadOption::Left | RoadOption::Right)) {
                fails.no_turn += 1;
                continue;
            }
            let pose = |lane: LaneId, s: f64| {
                let c = &self.map.lane(lane).centerline;
                let p = c.point_at(s);
                Pose { x: p.x, y: p.y, yaw_rad: c.heading_at(s) }
            };
            return Ok(EpisodeSpec {
                map: self.map.name.clone(),
                seed,
                start: pose(start_lane, start_s),
                start_lane,
                start_s_m: start_s,
                goal: pose(goal_lane, goal_s),
                goal_lane,
                goal_s_m: goal_s,
                route,
                light_offsets_s,
                d_min_m,
                d_max_m,
                traffic_seed: Some(default_traffic_seed(seed)),
            });
        }
        Err(SimError::episode(format!(
            "map {}: no episode with a route length in [{d_min_m}, {d_max_m}] m after {} attempts (seed {seed}): {fails}",
            self.map.name, self.config.max_attempts
        )))
    }

    /// Walks forward `target` metres from (lane, s) without entering a lane
    /// twice; the end point, or None at a dead end.
    fn walk(&self, rng: &mut ChaCha8Rng, lane: LaneId, s: f64, target: f64) -> Option<(LaneId, f64)> {
        let p = &self.planner;
        let mut visited = vec![lane];
        let (mut lane, mut s, mut rem) = (lane, s, target);
        // Every step enters a new lane, so this bounds the walk.
        for _ in 0..=self.map.lanes().len() {
            let avail = (p.lane_length(lane) - s).max(0.0);
            if rem <= avail {
                return Some((lane, s + rem));
            }
            let succ: Vec<(LaneId, f64)> =
                p.successors(lane).iter().copied().filter(|(n, _)| !visited.contains(n)).collect();
            let changes: Vec<_> = p
                .lane_changes(lane, s)
                .filter(|lc| {
                    self.map.lane(lc.to).kind == LaneType::Driving
                        && !visited.contains(&lc.to)
                        && rem > (lc.s_from0 - s) + lc.arc_m
                })
                .collect();
            let take_change = !changes.is_empty()
                && (succ.is_empty() || (self.config.lane_change_prob > 0.0 && uniform(rng) < self.config.lane_change_prob));
            if take_change {
                let lc = changes[index(rng, changes.len())];
                rem -= (lc.s_from0 - s) + lc.arc_m;
                lane = lc.to;
                s = lc.s_to1;
            } else if !succ.is_empty() {
                let (next, gap) = succ[index(rng, succ.len())];
                rem -= avail + gap;
                lane = next;
                s = 0.0;
            } else {
                return None;
            }
            visited.push(lane);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::MapSpec;
    use crate::test_maps::{self, NetOpts};

    const CURRICULUM: [(f64, f64); 5] = [(10.0, 20.0), (20.0, 40.0), (40.0, 70.0), (70.0, 100.0), (100.0, 150.0)];

    fn grid_map() -> Map {
        Map::build(test_maps::grid("grid4", 4, 60.0, &NetOpts { lanes_per_dir: 2, ..Default::default() })).unwrap()
    }

    fn check_spec(map: &Map, spec: &EpisodeSpec, cfg: &SamplerConfig) {
        spec.validate().unwrap();
        spec.check_map(map).unwrap();
        let len = spec.route.length_m();
        assert!(len >= spec.d_min_m && len <= spec.d_max_m, "seed {}: {len} not in [{}, {}]", spec.seed, spec.d_min_m, spec.d_max_m);
        let sl = map.lane(spec.start_lane);
        assert_eq!(sl.kind, LaneType::Driving);
        assert!(sl.junction.is_none());
        assert!(spec.start_s_m >= cfg.min_start_margin_m && spec.start_s_m <= sl.length() - cfg.min_start_margin_m);
        assert!(map.lane(spec.goal_lane).junction.is_none());
        assert_eq!(spec.route.start().position(), crate::geom::Vec2::new(spec.start.x, spec.start.y));
        assert_eq!(spec.route.goal().position(), crate::geom::Vec2::new(spec.goal.x, spec.goal.y));
        assert_eq!(spec.route.waypoints[0].lane, spec.start_lane);
        assert_eq!(spec.route.goal().lane, spec.goal_lane);
        // (A route that changes lanes right away starts slightly askew.)
        let dh = crate::geom::wrap_angle(spec.start.yaw_rad - spec.route.start().heading_rad).abs();
        assert!(dh < 0.1, "seed {} start heading off by {dh}: {:?}", spec.seed, &spec.route.waypoints[..3]);
        // Replaying the spec's start and goal reproduces the route exactly.
        let replay = RoutePlanner::new(map)
            .plan((spec.start_lane, spec.start_s_m), (spec.goal_lane, spec.goal_s_m), spec.route.spacing_m)
            .unwrap();
        assert_eq!(replay, spec.route);
        assert_eq!(spec.light_offsets_s.len(), map.controllers().len());
        for (o, c) in spec.light_offsets_s.iter().zip(map.controllers()) {
            assert!(*o >= 0.0 && *o < c.timing.cycle_s());
        }
    }

    #[test]
    fn curriculum_ranges_on_a_grid() {
        let m = grid_map();
        assert!(!m.controllers().is_empty());
        let cfg = SamplerConfig::default();
        let s = EpisodeSampler::new(&m, cfg).unwrap();
        let mut changes = 0;
        for (d_min, d_max) in CURRICULUM {
            for seed in 0..50 {
                let spec = s.sample(seed, d_min, d_max).unwrap_or_else(|e| panic!("{d_min}-{d_max} seed {seed}: {e}"));
                check_spec(&m, &spec, &cfg);
                changes += spec.route.waypoints.iter().any(|w| {
                    matches!(w.option, crate::route::RoadOption::ChangeLaneLeft | crate::route::RoadOption::ChangeLaneRight)
                }) as usize;
            }
        }
        assert!(changes > 10, "only {changes} routes change lanes");
    }

    #[test]
    fn curriculum_ranges_on_a_ring() {
        let m = Map::build(test_maps::ring(30.0, 6, 2)).unwrap();
        let cfg = SamplerConfig::default();
        let s = EpisodeSampler::new(&m, cfg).unwrap();
        for (d_min, d_max) in CURRICULUM {
            for seed in 0..50 {
                let spec = s.sample(seed, d_min, d_max).unwrap_or_else(|e| panic!("{d_min}-{d_max} seed {seed}: {e}"));
                check_spec(&m, &spec, &cfg);
            }
        }
    }

    #[test]
    fn turn_fraction_asks_that_many_routes_to_turn_and_zero_changes_nothing() {
        let m = grid_map();
        let turns = |spec: &EpisodeSpec| spec.route.waypoints.iter().any(|w| matches!(w.option, RoadOption::Left | RoadOption::Right));
        let cfg = SamplerConfig::default();
        let s = EpisodeSampler::new(&m, cfg).unwrap();
        for (d_min, d_max) in CURRICULUM {
            let (mut n_base, mut n_half) = (0, 0);
            for seed in 0..60 {
                let b = s.sample(seed, d_min, d_max).unwrap();
                assert_eq!(s.sample_turning(seed, d_min, d_max, 0.0).unwrap(), b, "0 draws nothing: the stream is sample's");
                n_base += turns(&b) as usize;
                n_half += turns(&s.sample_turning(seed, d_min, d_max, 0.5).unwrap()) as usize;
                let a = s.sample_turning(seed, d_min, d_max, 1.0).unwrap_or_else(|e| panic!("{d_min}-{d_max} seed {seed}: {e}"));
                check_spec(&m, &a, &cfg);
                assert!(turns(&a), "{d_min}-{d_max} seed {seed}: no turn");
            }
            // Half the episodes must turn (about 30 of 60: 20 is 2.6 standard
            // deviations below), the rest turn as often as before.
            assert!(n_half >= 20 && n_half > n_base, "{d_min}-{d_max}: {n_half} of 60 turn, {n_base} by default");
        }
        let e = s.sample_turning(1, 40.0, 70.0, 1.5).unwrap_err().to_string();
        assert!(e.contains("turn_fraction") && e.contains("1.5"), "{e}");
        // A map without junctions has no turning route to give.
        let m = Map::build(test_maps::disconnected(30.0)).unwrap();
        let s = EpisodeSampler::new(&m, SamplerConfig { max_attempts: 50, ..Default::default() }).unwrap();
        let e = s.sample_turning(3, 5.0, 10.0, 1.0).unwrap_err().to_string();
        assert!(e.contains("50 attempts") && e.contains("took no turn where one was asked for"), "{e}");
    }

    #[test]
    fn same_seed_same_episode_and_seeds_differ() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let a = s.sample(7, 40.0, 70.0).unwrap();
        let b = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap().sample(7, 40.0, 70.0).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.to_json(), b.to_json());
        let specs: Vec<EpisodeSpec> = (0..20).map(|k| s.sample(k, 40.0, 70.0).unwrap()).collect();
        for i in 0..specs.len() {
            for j in i + 1..specs.len() {
                assert_ne!(specs[i].start, specs[j].start, "seeds {i} and {j}");
                assert_ne!(specs[i].light_offsets_s, specs[j].light_offsets_s);
            }
        }
    }

    #[test]
    fn impossible_ranges_fail_within_the_attempts() {
        let m = Map::build(test_maps::disconnected(30.0)).unwrap();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let e = s.sample(1, 500.0, 600.0).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, SimError::Episode { .. }), "{msg}");
        assert!(msg.contains("disconnected") && msg.contains("[500, 600]") && msg.contains("200 attempts"), "{msg}");
        // A ring allows any length by looping; the walk never re-enters a
        // lane, so a range beyond one lap fails too.
        let m = Map::build(test_maps::ring(30.0, 4, 1)).unwrap();
        let cfg = SamplerConfig { max_attempts: 50, ..Default::default() };
        let s = EpisodeSampler::new(&m, cfg).unwrap();
        let e = s.sample(1, 10_000.0, 10_000.0).unwrap_err().to_string();
        assert!(e.contains("ring") && e.contains("50 attempts"), "{e}");
        // The short map still serves short episodes.
        let m = Map::build(test_maps::disconnected(30.0)).unwrap();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let spec = s.sample(3, 5.0, 10.0).unwrap();
        assert!(spec.route.length_m() >= 5.0 && spec.route.length_m() <= 10.0);
    }

    #[test]
    fn bad_distances_are_config_errors_naming_the_field() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        for (d_min, d_max, field, value) in [
            (-1.0, 10.0, "d_min_m", "-1"),
            (f64::NAN, 10.0, "d_min_m", "NaN"),
            (5.0, f64::INFINITY, "d_max_m", "inf"),
            (0.0, 0.0, "d_max_m", "0"),
            (30.0, 20.0, "d_min_m", "30"),
            (1.0, -3.0, "d_max_m", "-3"),
        ] {
            match s.sample(0, d_min, d_max) {
                Err(SimError::Config { field: f, value: v, reason }) => {
                    assert_eq!(f, field, "{d_min} {d_max}");
                    assert!(v.contains(value), "{v}");
                    assert!(!reason.is_empty());
                }
                other => panic!("{d_min} {d_max}: {other:?}"),
            }
        }
        // d_min == 0 and d_min == d_max are fine.
        assert!(s.sample(0, 0.0, 20.0).is_ok());
        let spec = s.sample(0, 0.0, 20.0).unwrap();
        assert!(spec.route.length_m() <= 20.0);
    }

    #[test]
    fn bad_configs_and_maps_are_rejected() {
        let m = grid_map();
        for (cfg, field) in [
            (SamplerConfig { spacing_m: 0.0, ..Default::default() }, "spacing_m"),
            (SamplerConfig { spacing_m: f64::NAN, ..Default::default() }, "spacing_m"),
            (SamplerConfig { max_attempts: 0, ..Default::default() }, "max_attempts"),
            (SamplerConfig { min_start_margin_m: -1.0, ..Default::default() }, "min_start_margin_m"),
            (SamplerConfig { lane_change_prob: 1.5, ..Default::default() }, "lane_change_prob"),
        ] {
            match EpisodeSampler::new(&m, cfg) {
                Err(SimError::Config { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {:?}", other.map(|_| ())),
            }
        }
        // Only sidewalks: no driving lanes.
        let mut spec = test_maps::straight_road(50.0, 1);
        spec.lanes.retain(|l| l.kind == LaneType::Sidewalk);
        for l in &mut spec.lanes {
            l.opposite = None;
        }
        let sw = Map::build(MapSpec { name: "sidewalks".into(), ..spec }).unwrap();
        let e = EpisodeSampler::new(&sw, SamplerConfig::default()).unwrap_err().to_string();
        assert!(e.contains("sidewalks") && e.contains("no driving lanes"), "{e}");
        // Driving lanes too short for the margin.
        let short = Map::build(test_maps::straight_road(5.0, 1)).unwrap();
        let e = EpisodeSampler::new(&short, SamplerConfig::default()).unwrap_err().to_string();
        assert!(e.contains("margin"), "{e}");
        assert!(EpisodeSampler::new(&short, SamplerConfig { min_start_margin_m: 1.0, ..Default::default() }).is_ok());
    }

    #[test]
    fn config_json_defaults_and_unknown_fields() {
        let c: SamplerConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, SamplerConfig::default());
        let c: SamplerConfig = serde_json::from_str(r#"{"max_attempts": 7}"#).unwrap();
        assert_eq!(c.max_attempts, 7);
        assert_eq!(c.spacing_m, 2.0);
        assert!(serde_json::from_str::<SamplerConfig>(r#"{"max_attempt": 7}"#).is_err());
    }

    #[test]
    fn spec_json_round_trip_is_exact() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        for seed in 0..25 {
            let spec = s.sample(seed * 7919 + 13, 70.0, 100.0).unwrap();
            let js = spec.to_json();
            let back = EpisodeSpec::from_json(&js).unwrap();
            assert_eq!(back, spec);
            assert_eq!(back.to_json(), js);
            back.check_map(&m).unwrap();
        }
        // Extreme seeds survive JSON (u64 beyond 2^53).
        let spec = s.sample(u64::MAX, 10.0, 20.0).unwrap();
        assert_eq!(EpisodeSpec::from_json(&spec.to_json()).unwrap().seed, u64::MAX);
    }

    #[test]
    fn spec_json_rejects_unknown_fields_and_bad_values() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let spec = s.sample(5, 20.0, 40.0).unwrap();
        let v: serde_json::Value = serde_json::from_str(&spec.to_json()).unwrap();
        let edit = |f: &dyn Fn(&mut serde_json::Value)| {
            let mut w = v.clone();
            f(&mut w);
            EpisodeSpec::from_json(&w.to_string())
        };
        for (what, r) in [
            ("top", edit(&|w| w["weather"] = serde_json::json!("rain"))),
            ("pose", edit(&|w| w["start"]["z"] = serde_json::json!(0.0))),
            ("route", edit(&|w| w["route"]["lanes"] = serde_json::json!([]))),
            ("waypoint", edit(&|w| w["route"]["waypoints"][1]["speed"] = serde_json::json!(3.0))),
        ] {
            match r {
                Err(SimError::Json { context, source }) => {
                    assert_eq!(context, "episode spec");
                    assert!(source.to_string().contains("unknown field"), "{what}: {source}");
                }
                other => panic!("{what}: {other:?}"),
            }
        }
        // Missing field.
        let r = edit(&|w| {
            w.as_object_mut().unwrap().remove("goal_s_m");
        });
        assert!(matches!(&r, Err(SimError::Json { source, .. }) if source.to_string().contains("goal_s_m")), "{r:?}");
        // Malformed JSON.
        for bad in ["", "{", "[1, 2]", "{\"map\": 3}", "nan"] {
            let e = EpisodeSpec::from_json(bad).unwrap_err();
            assert!(matches!(e, SimError::Json { .. }), "{bad}: {e}");
            assert!(e.to_string().contains("episode spec"), "{e}");
        }
        // Valid JSON, inconsistent content: episode errors naming the value.
        let e = edit(&|w| w["d_min_m"] = serde_json::json!(500.0)).unwrap_err().to_string();
        assert!(e.contains("d_max_m") && e.contains("500"), "{e}");
        let e = edit(&|w| w["light_offsets_s"][0] = serde_json::json!(-2.0)).unwrap_err().to_string();
        assert!(e.contains("light_offsets_s[0]") && e.contains("-2"), "{e}");
        let e = edit(&|w| w["start"]["x"] = serde_json::json!(1e6)).unwrap_err().to_string();
        assert!(e.contains("start pose"), "{e}");
        let e = edit(&|w| w["route"]["waypoints"] = serde_json::json!([])).unwrap_err().to_string();
        assert!(e.contains("at least 2"), "{e}");
        // Against the wrong map, or with the wrong number of light offsets.
        let other = Map::build(test_maps::ring(30.0, 4, 1)).unwrap();
        assert!(spec.check_map(&other).unwrap_err().to_string().contains("ring"));
        let mut fewer = spec.clone();
        fewer.light_offsets_s.pop();
        assert!(fewer.check_map(&m).unwrap_err().to_string().contains("light offsets"));
        let mut far = spec.clone();
        far.goal_lane = 99_999;
        assert!(far.check_map(&m).unwrap_err().to_string().contains("99999"));
    }

    #[test]
    fn light_offsets_cover_the_cycle() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let cycle = m.controllers()[0].timing.cycle_s();
        let offs: Vec<f64> = (0..200).map(|k| s.sample(k, 10.0, 20.0).unwrap().light_offsets_s[0]).collect();
        let mean = offs.iter().sum::<f64>() / offs.len() as f64;
        assert!((mean - 0.5 * cycle).abs() < 0.1 * cycle, "{mean} vs cycle {cycle}");
        assert!(offs.iter().any(|&o| o < 0.2 * cycle) && offs.iter().any(|&o| o > 0.8 * cycle));
    }

    #[test]
    fn starts_are_spread_over_the_map() {
        let m = grid_map();
        let s = EpisodeSampler::new(&m, SamplerConfig::default()).unwrap();
        let mut seen = vec![false; m.lanes().len()];
        for seed in 0..400 {
            seen[s.sample(seed, 10.0, 20.0).unwrap().start_lane as usize] = true;
        }
        let used = seen.iter().filter(|&&x| x).count();
        assert!(used as f64 > 0.8 * s.start_lane_count() as f64, "{used} of {}", s.start_lane_count());
    }
}
