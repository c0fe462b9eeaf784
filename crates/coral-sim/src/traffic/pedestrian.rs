//! Pedestrians: circles of [`PEDESTRIAN_RADIUS_M`] that walk the sidewalks,
//! cross roads at junctions, and now and then mid-block.
//!
//! # The walk graph ([`WalkTable`], built once per map)
//!
//! Every sidewalk lane at least [`MIN_WALK_LANE_M`] long is walked along its
//! centreline, in either direction. Neither the OpenDRIVE towns nor the
//! built-in ones have crosswalks, and their sidewalks rarely link up through
//! the lane graph (CARLA's sidewalks stop at each road's end; ours are
//! derived per road), so the graph is geometric. Between two sidewalk lane
//! ends, the straight segment is
//!
//! * a **join** when it is at most [`MAX_JOIN_M`] long, never over a
//!   driving surface and never off the paved map (sampled every
//!   [`SAMPLE_M`]): the next piece of the same sidewalk, or the one around a
//!   junction's corner;
//! * a **crossing** when both ends lie within [`NEAR_JUNCTION_M`] of a
//!   junction's connecting lane, the segment is at most [`MAX_CROSSING_M`]
//!   long, crosses a driving surface, never leaves the paved map, runs over
//!   a junction's connecting lanes only within [`JUNCTION_EDGE_M`] of their
//!   ends, and is within [`MAX_SKEW_DEG`] of perpendicular to every driving
//!   lane it crosses: the crosswalk across a road arm at the junction's
//!   edge, between the sidewalk ends on its two sides. (Requiring the two
//!   ends to be of one road finds few crossings on CARLA's Town01/02, whose
//!   sidewalks run on around the corners in the junctions' own roads.)
//!
//! A crossing is *signalized* when a driving lane it crosses has a stop line
//! within [`SIGNAL_REACH_M`] of it. It is walked only in the walk phase: all
//! those lights red now and still red when a pedestrian at its speed would
//! have reached the far side (plus [`WALK_MARGIN_S`]), which is when the
//! traffic parallel to the crossing has green. At every crossing, signalized
//! or not, and for a mid-block crossing, a pedestrian also waits for a gap:
//! no vehicle (the ego included) whose centre is within
//! `half_length + 1 m + speed * crossing_gap_s` of the segment. At an
//! unsignalized crossing that gap is the whole rule. A pedestrian that waited
//! [`MAX_WAIT_S`] turns back (a gridlocked queue across the crosswalk would
//! otherwise hold it forever).
//!
//! At a lane end a pedestrian takes a uniformly drawn link of that end; with
//! none it turns back. Mid-block crossings (jaywalking) start at a rate of
//! `jaywalk_per_min` per pedestrian and minute of walking (a Poisson
//! process: per step probability `1 - exp(-rate dt)`), from a point of a
//! non-junction sidewalk at least [`JAYWALK_END_CLEAR_M`] from its ends,
//! straight across the road to the first sidewalk on the other side (within
//! [`MAX_CROSSING_M`], never through a junction nor off the map); if the gap
//! rule does not hold at that moment the pedestrian walks on.
//!
//! # Who yields
//!
//! A pedestrian never steps nearer a vehicle's body once within
//! [`BODY_CLEAR_M`] of it: it stands (a vehicle that had passed the
//! crossing's line when it stepped out, one queued across the crosswalk,
//! one overhanging a corner). Symmetrically an NPC never moves its body
//! nearer a pedestrian it is within that distance of (see
//! `Traffic::step`); a step away is always allowed. Where both would have
//! to step nearer (a pedestrian walking into the corner of an NPC that
//! drives towards it) both wait, until the NPC's stuck respawn.
//!
//! A pedestrian on or about to step onto a driving lane (its centre, and the
//! point [`PREVIEW_M`] ahead of it on a crossing) is put into the NPCs'
//! leader search as a stopped agent on every lane under those points, so
//! NPCs stop before it with the IDM and the position guard; the ego's agent
//! ahead ([`super::Traffic::pedestrian_on_route`]) counts it the same way,
//! which is what the reference autopilot yields to.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::geom::Vec2;
use super::junction::Obb;
use super::near::NearPoints;
use crate::map::{LaneHit, LaneId, LaneType, LightState, Map, Surface};

/// A pedestrian's body: a circle of this radius, m.
pub const PEDESTRIAN_RADIUS_M: f64 = 0.3;

/// A pedestrian's height, m (what the LiDAR's and the collision check's
/// height filters see).
pub const PEDESTRIAN_HEIGHT_M: f64 = 1.75;

/// Walking speeds are drawn per pedestrian, uniform in this range, m/s.
pub const WALK_SPEED_MPS: [f64; 2] = [1.0, 1.6];

/// Shortest sidewalk lane walked, m (shorter pieces are slivers).
pub const MIN_WALK_LANE_M: f64 = 2.0;

/// Longest join between two sidewalk ends, m.
pub const MAX_JOIN_M: f64 = 12.0;

/// Longest crossing (junction or mid-block), m: four lanes and a median.
pub const MAX_CROSSING_M: f64 = 30.0;

/// A crossing's ends lie this close to a junction's connecting lane, m.
pub const NEAR_JUNCTION_M: f64 = 15.0;

/// Largest angle a crossing may make with the perpendicular of a lane it
/// crosses, degrees.
pub const MAX_SKEW_DEG: f64 = 35.0;

/// A crossing may run over a junction's connecting lanes this close to
/// their ends, m.
pub const JUNCTION_EDGE_M: f64 = 4.0;

/// A stop line this close (along its lane) to a crossing controls it, m.
pub const SIGNAL_REACH_M: f64 = 12.0;

/// The lights must stay red this long past a crossing's end, s.
pub const WALK_MARGIN_S: f64 = 2.0;

/// Spacing of the samples along a candidate segment, m.
pub const SAMPLE_M: f64 = 0.5;

/// A pedestrian that waited this long at a crossing turns back, s.
pub const MAX_WAIT_S: f64 = 90.0;

/// Mid-block crossings start at least this far from a sidewalk's ends, m.
pub const JAYWALK_END_CLEAR_M: f64 = 5.0;

/// On a crossing, vehicles also see the point this far ahead of a
/// pedestrian, m: they stop before it steps into their lane.
pub const PREVIEW_M: f64 = 1.5;

/// A pedestrian on a road keeps this much between its circle and a
/// vehicle's body, m.
pub const BODY_CLEAR_M: f64 = 0.3;

/// No link (a join) in [`Link::crossing`].
pub const JOIN: u32 = u32::MAX;

/// One way out of a sidewalk end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Link {
    /// The end walked to (see [`WalkTable`]'s end numbering).
    pub to: u32,
    /// The crossing walked ([`JOIN`] for a join).
    pub crossing: u32,
}

/// A crossing at a junction's edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossing {
    pub a: Vec2,
    pub b: Vec2,
    /// Its lights: `light_ids[lights.0..lights.1]` (none: unsignalized).
    pub lights: (u32, u32),
}

/// The walk graph of one map (see the module doc). End `2k` is the start of
/// walk lane `k`, end `2k + 1` its end.
#[derive(Debug, Clone)]
pub struct WalkTable {
    lanes: Vec<LaneId>,
    /// Cumulative walk lane lengths (sampling by length), m.
    cum_m: Vec<f64>,
    /// Walk lane index of each map lane (`u32::MAX`: not walked).
    slot: Vec<u32>,
    /// Per walk lane: some of it lies on a driving surface (CARLA's
    /// sidewalks through junction corners that turning lanes sweep).
    over_road: Vec<bool>,
    /// CSR: links of end e are `links[link_start[e]..link_start[e + 1]]`.
    link_start: Vec<u32>,
    links: Vec<Link>,
    crossings: Vec<Crossing>,
    light_ids: Vec<u32>,
    /// Total length of walked sidewalk lanes, km: what
    /// `pedestrians_per_km` counts against.
    pub sidewalk_km: f64,
}

/// What a segment between two points runs over.
struct Over {
    driving: bool,
    off_map: bool,
    in_junction: bool,
}

fn samples(a: Vec2, b: Vec2) -> impl Iterator<Item = Vec2> {
    let n = ((b - a).norm() / SAMPLE_M).ceil().max(1.0) as usize;
    (0..=n).map(move |i| a + (b - a) * (i as f64 / n as f64))
}

fn over(map: &Map, a: Vec2, b: Vec2) -> Over {
    let mut o = Over { driving: false, off_map: false, in_junction: false };
    for p in samples(a, b) {
        match map.surface_at(&p) {
            Surface::Driving => o.driving = true,
            Surface::OffRoad => o.off_map = true,
            _ => {}
        }
        o.in_junction |= map.junction_at(&p).is_some();
    }
    o
}

impl WalkTable {
    pub fn build(map: &Map) -> WalkTable {
        let mut lanes = Vec::new();
        let mut cum_m = Vec::new();
        let mut slot = vec![u32::MAX; map.lanes().len()];
        let mut acc = 0.0;
        for l in map.lanes().iter().filter(|l| l.kind == LaneType::Sidewalk && l.length() >= MIN_WALK_LANE_M) {
            slot[l.id as usize] = lanes.len() as u32;
            lanes.push(l.id);
            acc += l.length();
            cum_m.push(acc);
        }
        let end_point = |e: usize| {
            let c = &map.lane(lanes[e / 2]).centerline;
            if e % 2 == 0 { c.points()[0] } else { *c.points().last().expect("a polyline has points") }
        };
        let junction_pts: Vec<Vec2> = map
            .driving_lanes()
            .filter(|l| l.junction.is_some())
            .flat_map(|l| [l.centerline.points()[0], *l.centerline.points().last().expect("points")])
            .collect();
        let n_ends = 2 * lanes.len();
        let near_junction: Vec<bool> = (0..n_ends)
            .map(|e| {
                let p = end_point(e);
                junction_pts.iter().any(|q| (q - p).norm_squared() <= NEAR_JUNCTION_M * NEAR_JUNCTION_M)
            })
            .collect();
        let mut per_end: Vec<Vec<Link>> = vec![Vec::new(); n_ends];
        let mut crossings = Vec::new();
        let mut light_ids = Vec::new();
        let mut hits: Vec<LaneHit> = Vec::new();
        let max_skew_cos = MAX_SKEW_DEG.to_radians().sin(); // |cos(angle to lane)| allowed
        for e in 0..n_ends {
            let pe = end_point(e);
            for f in e + 1..n_ends {
                if e / 2 == f / 2 {
                    continue;
                }
                let pf = end_point(f);
                let d = (pf - pe).norm();
                if d > MAX_CROSSING_M {
                    continue;
                }
                let o = over(map, pe, pf);
                if !o.driving {
                    // Off the paving a join can graze a lane's edge that
                    // no sidewalk keeps it from (CARLA's Town07).
                    if d <= MAX_JOIN_M && !o.off_map {
                        per_end[e].push(Link { to: f as u32, crossing: JOIN });
                        per_end[f].push(Link { to: e as u32, crossing: JOIN });
                    }
                    continue;
                }
                if o.off_map || !near_junction[e] || !near_junction[f] || d < 1.0 {
                    continue;
                }
                let u = (pf - pe) / d;
                let mut ok = true;
                let first_light = light_ids.len();
                for p in samples(pe, pf) {
                    hits.clear();
                    map.lanes_at(&p, &mut hits);
                    for h in &hits {
                        let lane = map.lane(h.lane);
                        if lane.kind != LaneType::Driving {
                            continue;
                        }
                        // Junction lanes near their ends are the arm's
                        // continuation; deeper in, the segment cuts
                        // through the junction's box, not across its edge.
                        let edge = lane.junction.is_none() || h.s <= JUNCTION_EDGE_M || h.s >= lane.length() - JUNCTION_EDGE_M;
                        let hd = lane.centerline.heading_at(h.s);
                        if !edge || (u.x * hd.cos() + u.y * hd.sin()).abs() > max_skew_cos {
                            ok = false;
                        }
                        if let (Some((_, stop)), Some(li)) = (map.stop_on_lane(h.lane), map.light_index_on_lane(h.lane)) {
                            if (stop.s - h.s).abs() <= SIGNAL_REACH_M && !light_ids[first_light..].contains(&li) {
                                light_ids.push(li);
                            }
                        }
                    }
                }
                if !ok {
                    light_ids.truncate(first_light);
                    continue;
                }
                let c = crossings.len() as u32;
                crossings.push(Crossing { a: pe, b: pf, lights: (first_light as u32, light_ids.len() as u32) });
                per_end[e].push(Link { to: f as u32, crossing: c });
                per_end[f].push(Link { to: e as u32, crossing: c });
            }
        }
        let mut link_start = Vec::with_capacity(n_ends + 1);
        let mut links = Vec::new();
        link_start.push(0);
        for l in per_end {
            links.extend(l);
            link_start.push(links.len() as u32);
        }
        let over_road = lanes
            .iter()
            .map(|&l| {
                let c = &map.lane(l).centerline;
                let n = (c.length() / SAMPLE_M).ceil() as usize;
                (0..=n).any(|i| map.surface_at(&c.point_at(c.length() * i as f64 / n.max(1) as f64)) == Surface::Driving)
            })
            .collect();
        WalkTable { lanes, cum_m, slot, over_road, link_start, links, crossings, light_ids, sidewalk_km: acc / 1000.0 }
    }

    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    pub fn n_crossings(&self) -> usize {
        self.crossings.len()
    }

    pub fn n_signalized(&self) -> usize {
        self.crossings.iter().filter(|c| c.lights.1 > c.lights.0).count()
    }

    pub fn n_joins(&self) -> usize {
        self.links.iter().filter(|l| l.crossing == JOIN).count() / 2
    }

    pub fn crossing(&self, c: u32) -> &Crossing {
        &self.crossings[c as usize]
    }

    pub fn links(&self, end: u32) -> &[Link] {
        &self.links[self.link_start[end as usize] as usize..self.link_start[end as usize + 1] as usize]
    }

    /// A uniform position over all walk lanes: (walk lane index, s).
    fn sample(&self, map: &Map, rng: &mut ChaCha8Rng) -> Option<(u32, f64)> {
        let total = *self.cum_m.last()?;
        let x = rng.random::<f64>() * total;
        let k = self.cum_m.partition_point(|&c| c <= x).min(self.lanes.len() - 1);
        let before = if k == 0 { 0.0 } else { self.cum_m[k - 1] };
        Some((k as u32, (x - before).clamp(0.0, map.lane(self.lanes[k]).length())))
    }

    /// Whether `crossing` is in its walk phase at `time_s` for a pedestrian
    /// needing `walk_s` to cross (always, unsignalized).
    fn walk_phase(&self, map: &Map, crossing: u32, time_s: f64, walk_s: f64, light_offsets_s: &[f64]) -> bool {
        let (a, b) = self.crossings[crossing as usize].lights;
        self.light_ids[a as usize..b as usize].iter().all(|&li| {
            let light = &map.lights()[li as usize];
            let ctrl = &map.controllers()[light.controller as usize];
            let off = light_offsets_s.get(light.controller as usize).copied().unwrap_or(0.0);
            ctrl.state(light.group, time_s + off) == LightState::Red
                && ctrl.state(light.group, time_s + off + walk_s + WALK_MARGIN_S) == LightState::Red
                && ctrl.time_to_change(light.group, time_s + off) > walk_s + WALK_MARGIN_S
        })
    }
}

/// What a pedestrian is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Along walk lane `lane` at `s`, towards its end (`dir` +1) or start.
    Walk,
    /// At end `end` of its lane, waiting to walk link `link`.
    Wait { end: u32, link: u32 },
    /// Along the straight segment `a -> b` (`u` m done), then on walk lane
    /// `to_lane` at `to_s` in direction `to_dir`; `on_road`: a crossing
    /// (junction or mid-block), not a join.
    Straight { a: Vec2, b: Vec2, u: f64, to_lane: u32, to_s: f64, to_dir: f64, on_road: bool },
}

/// One pedestrian.
#[derive(Debug, Clone)]
pub(crate) struct Pedestrian {
    mode: Mode,
    /// Walk lane index and position on it (meaningful while walking).
    lane: u32,
    s: f64,
    dir: f64,
    pub(crate) speed_mps: f64,
    pub(crate) pos: Vec2,
    /// Unit heading of the walk.
    pub(crate) heading: Vec2,
    wait_s: f64,
    /// Where [`pose_on_lane`] last found it: a walk stays on one segment
    /// for many steps, and the segment's search and the heading's atan2,
    /// cos and sin then give the same numbers again.
    pose_cache: PoseCache,
}

/// Walk lane, centreline segment and direction (negative: `dir < 0`) of
/// a heading.
#[derive(Debug, Clone, Copy)]
struct PoseCache {
    lane: u32,
    seg: usize,
    neg: bool,
    heading: Vec2,
}

const NO_POSE: PoseCache = PoseCache { lane: u32::MAX, seg: usize::MAX, neg: false, heading: Vec2::new(0.0, 0.0) };

impl Pedestrian {
    /// Whether it is on (or about to step onto) a road, and the preview
    /// point vehicles also see: on a crossing, or on a sidewalk lane that
    /// runs over a driving surface.
    pub(crate) fn on_road(&self, walk: &WalkTable) -> Option<Vec2> {
        let on = match self.mode {
            Mode::Straight { on_road, .. } => on_road,
            Mode::Walk | Mode::Wait { .. } => walk.over_road[self.lane as usize],
        };
        on.then(|| self.pos + self.heading * PREVIEW_M)
    }
}

#[cfg(test)]
impl Pedestrian {
    /// A pedestrian crossing from `a` to `b` at `speed_mps`, walking on
    /// along walk lane 0 after (tests set up scenes with it).
    pub(crate) fn crossing(a: Vec2, b: Vec2, speed_mps: f64) -> Pedestrian {
        let heading = (b - a).normalize();
        let mode = Mode::Straight { a, b, u: 0.0, to_lane: 0, to_s: 0.0, to_dir: 1.0, on_road: true };
        Pedestrian { mode, lane: 0, s: 0.0, dir: 1.0, speed_mps, pos: a, heading, wait_s: 0.0, pose_cache: NO_POSE }
    }
}

/// A vehicle the pedestrians look at: its body and speed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GapVehicle {
    pub body: Obb,
    pub speed_mps: f64,
}

/// The vehicles the pedestrians look at, with their centres also as
/// [`NearPoints`]: a pedestrian first asks whether any is near at all and
/// looks at the boxes only when one is (most pedestrians have none near).
#[derive(Debug, Clone, Default)]
pub(crate) struct GapVehicles {
    list: Vec<GapVehicle>,
    centres: NearPoints,
    /// The largest `half_length + half_width` in the list, m.
    loose_m: f64,
}

impl GapVehicles {
    pub(crate) fn clear(&mut self) {
        self.list.clear();
        self.centres.clear();
    }

    pub(crate) fn reserve(&mut self, n: usize) {
        self.list.reserve(n.saturating_sub(self.list.capacity()));
        self.centres.reserve(n);
    }

    pub(crate) fn push(&mut self, v: GapVehicle) {
        self.list.push(v);
    }

    /// Lays out the centres and the largest reach; call after the last
    /// push of a step.
    pub(crate) fn finish(&mut self) {
        self.centres.set(self.list.iter().map(|v| v.body.center));
        self.loose_m = self.list.iter().fold(0.0, |m, v| m.max(v.body.half_length_m + v.body.half_width_m));
    }
}

/// Distance from `p` to the segment `a -> b`, m.
fn dist_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let u = if l2 > 0.0 { ((p - a).dot(&ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (p - (a + ab * u)).norm()
}

/// Settings the pedestrians step with (from the traffic config).
#[derive(Debug, Clone, Copy)]
pub(crate) struct PedParams {
    pub jaywalk_per_min: f64,
    pub crossing_gap_s: f64,
}

/// Whether a step from `from` to `to` would bring the pedestrian nearer a
/// vehicle body it is within [`BODY_CLEAR_M`] of (a step away is always
/// allowed, so that neither side can hold the other forever).
fn steps_into(vehicles: &GapVehicles, from: Vec2, to: Vec2) -> bool {
    let r = PEDESTRIAN_RADIUS_M + BODY_CLEAR_M;
    // The far test below, with the largest body, for all at once.
    if !vehicles.centres.any_within(to, vehicles.loose_m + r + 1.0) {
        return false;
    }
    vehicles.list.iter().any(|v| {
        // Farther from the centre than the box's corners reach (hl + hw
        // bounds their radius; the metre covers rounding): `to` is out of
        // `r` of the body, and most vehicles are, so the two box distances
        // are spared.
        let far = v.body.half_length_m + v.body.half_width_m + r + 1.0;
        if (to - v.body.center).norm_squared() > far * far {
            return false;
        }
        let d2 = v.body.distance2_to(to);
        d2 <= r * r && d2 < v.body.distance2_to(from)
    })
}

fn gap_clear(a: Vec2, b: Vec2, vehicles: &GapVehicles, p: &PedParams) -> bool {
    vehicles.list.iter().all(|v| dist_to_segment(v.body.center, a, b) > v.body.half_length_m + 1.0 + v.speed_mps.max(0.0) * p.crossing_gap_s)
}

/// The pedestrians of one env.
#[derive(Debug, Clone, Default)]
pub(crate) struct Pedestrians {
    pub(crate) peds: Vec<Pedestrian>,
    hits: Vec<LaneHit>,
}

impl Pedestrians {
    /// Places `n` pedestrians (fewer if the map has no sidewalks), clear of
    /// every body in `blocked` (centre and radius, m).
    pub(crate) fn reset(&mut self, map: &Map, walk: &WalkTable, n: usize, rng: &mut ChaCha8Rng, blocked: &dyn Fn(Vec2) -> bool) {
        self.peds.clear();
        self.hits.reserve(16usize.saturating_sub(self.hits.capacity()));
        if walk.is_empty() {
            return;
        }
        self.peds.reserve(n.saturating_sub(self.peds.capacity()));
        for _ in 0..n {
            let speed = WALK_SPEED_MPS[0] + rng.random::<f64>() * (WALK_SPEED_MPS[1] - WALK_SPEED_MPS[0]);
            let dir = if rng.random::<bool>() { 1.0 } else { -1.0 };
            for _ in 0..64 {
                let Some((k, s)) = walk.sample(map, rng) else { break };
                let p = map.lane(walk.lanes[k as usize]).centerline.point_at(s);
                if blocked(p) || self.peds.iter().any(|o| (o.pos - p).norm_squared() < 1.0) {
                    continue;
                }
                let mut ped =
                    Pedestrian { mode: Mode::Walk, lane: k, s, dir, speed_mps: speed, pos: p, heading: Vec2::x(), wait_s: 0.0, pose_cache: NO_POSE };
                pose_on_lane(map, walk, &mut ped);
                self.peds.push(ped);
                break;
            }
        }
    }

    /// Advances every pedestrian by `dt_s` (`time_s`: the episode time
    /// after the step, for the lights).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn step(
        &mut self,
        map: &Map,
        walk: &WalkTable,
        rng: &mut ChaCha8Rng,
        p: &PedParams,
        dt_s: f64,
        time_s: f64,
        light_offsets_s: &[f64],
        vehicles: &GapVehicles,
    ) {
        let jay_p = 1.0 - (-p.jaywalk_per_min / 60.0 * dt_s).exp();
        for i in 0..self.peds.len() {
            let ped = &mut self.peds[i];
            match ped.mode {
                Mode::Walk => {
                    let lane = map.lane(walk.lanes[ped.lane as usize]);
                    let len = lane.length();
                    // Drawn every step whatever the rate, so that the rate
                    // does not shift the other draws.
                    let jay = rng.random::<f64>() < jay_p;
                    if jay && lane.junction.is_none() && ped.s > JAYWALK_END_CLEAR_M && ped.s < len - JAYWALK_END_CLEAR_M {
                        if let Some(m) = jaywalk_target(map, walk, ped, &mut self.hits) {
                            if let Mode::Straight { a, b, .. } = m {
                                if gap_clear(a, b, vehicles, p) {
                                    ped.heading = (b - a).normalize();
                                    ped.mode = m;
                                    continue;
                                }
                            }
                        }
                    }
                    let ds = ped.dir * ped.speed_mps * dt_s;
                    let next = ped.pos + ped.heading * ds.abs();
                    if steps_into(vehicles, ped.pos, next) {
                        continue;
                    }
                    ped.s += ds;
                    if ped.s < 0.0 || ped.s > len {
                        ped.s = ped.s.clamp(0.0, len);
                        let end = 2 * ped.lane + (ped.s > 0.5 * len) as u32;
                        let links = walk.links(end);
                        if links.is_empty() {
                            ped.dir = -ped.dir;
                        } else {
                            let pick = ((rng.random::<f64>() * links.len() as f64) as usize).min(links.len() - 1);
                            ped.mode = Mode::Wait { end, link: pick as u32 };
                            ped.wait_s = 0.0;
                        }
                    }
                    pose_on_lane(map, walk, ped);
                }
                Mode::Wait { end, link } => {
                    let l = walk.links(end)[link as usize];
                    let (a, b) = (end_point(map, walk, end), end_point(map, walk, l.to));
                    let go = if l.crossing == JOIN {
                        true
                    } else {
                        let walk_s = (b - a).norm() / ped.speed_mps;
                        walk.walk_phase(map, l.crossing, time_s, walk_s, light_offsets_s) && gap_clear(a, b, vehicles, p)
                    };
                    if go {
                        let (to_lane, to_s, to_dir) = enter_from_end(map, walk, l.to);
                        ped.mode = Mode::Straight { a, b, u: 0.0, to_lane, to_s, to_dir, on_road: l.crossing != JOIN };
                        if (b - a).norm() > 1e-9 {
                            ped.heading = (b - a).normalize();
                        }
                    } else {
                        ped.wait_s += dt_s;
                        if ped.wait_s > MAX_WAIT_S {
                            ped.mode = Mode::Walk;
                            ped.dir = if end % 2 == 0 { 1.0 } else { -1.0 };
                            pose_on_lane(map, walk, ped);
                        }
                    }
                }
                Mode::Straight { a, b, u, to_lane, to_s, to_dir, on_road } => {
                    let len = (b - a).norm();
                    let u = u + ped.speed_mps * dt_s;
                    // A pedestrian does not walk into a vehicle (one that
                    // was past the crossing's line when it stepped out, or
                    // queued across it): it waits where it is.
                    let next = a + (b - a) * (u / len).min(1.0);
                    if steps_into(vehicles, ped.pos, next) {
                        continue;
                    }
                    if u >= len {
                        ped.mode = Mode::Walk;
                        ped.lane = to_lane;
                        ped.s = to_s;
                        ped.dir = to_dir;
                        pose_on_lane(map, walk, ped);
                    } else {
                        ped.pos = a + (b - a) * (u / len);
                        ped.mode = Mode::Straight { a, b, u, to_lane, to_s, to_dir, on_road };
                    }
                }
            }
        }
    }
}

fn end_point(map: &Map, walk: &WalkTable, end: u32) -> Vec2 {
    let c = &map.lane(walk.lanes[(end / 2) as usize]).centerline;
    if end % 2 == 0 {
        c.points()[0]
    } else {
        *c.points().last().expect("a polyline has points")
    }
}

/// Arriving at `end`: the lane, position and direction walked on from it.
fn enter_from_end(map: &Map, walk: &WalkTable, end: u32) -> (u32, f64, f64) {
    let k = end / 2;
    if end % 2 == 0 {
        (k, 0.0, 1.0)
    } else {
        (k, map.lane(walk.lanes[k as usize]).length(), -1.0)
    }
}

fn pose_on_lane(map: &Map, walk: &WalkTable, ped: &mut Pedestrian) {
    let c = &map.lane(walk.lanes[ped.lane as usize]).centerline;
    let pc = ped.pose_cache;
    let seg = if pc.lane == ped.lane { c.segment_near(ped.s, pc.seg) } else { c.segment_at(ped.s) };
    ped.pos = c.point_on_segment(ped.s, seg);
    let neg = ped.dir < 0.0;
    if (pc.lane, pc.seg, pc.neg) != (ped.lane, seg, neg) {
        let h = c.segment_heading(seg);
        ped.pose_cache = PoseCache { lane: ped.lane, seg, neg, heading: Vec2::new(h.cos(), h.sin()) * ped.dir };
    }
    ped.heading = ped.pose_cache.heading;
}

/// The mid-block crossing from where `ped` walks: straight across the road
/// (the side of its sidewalk with a driving surface) to the first walked
/// sidewalk beyond it.
fn jaywalk_target(map: &Map, walk: &WalkTable, ped: &Pedestrian, hits: &mut Vec<LaneHit>) -> Option<Mode> {
    let lane = map.lane(walk.lanes[ped.lane as usize]);
    let h = lane.centerline.heading_at(ped.s);
    let left = Vec2::new(-h.sin(), h.cos());
    let probe = 0.5 * lane.width_at(ped.s) + 1.0;
    let n = if map.surface_at(&(ped.pos + left * probe)) == Surface::Driving {
        left
    } else if map.surface_at(&(ped.pos - left * probe)) == Surface::Driving {
        -left
    } else {
        return None;
    };
    let mut seen_road = false;
    let mut d = SAMPLE_M;
    while d <= MAX_CROSSING_M {
        let q = ped.pos + n * d;
        if map.junction_at(&q).is_some() {
            return None;
        }
        match map.surface_at(&q) {
            Surface::Driving => seen_road = true,
            Surface::OffRoad => return None,
            Surface::Sidewalk if seen_road => {
                hits.clear();
                map.lanes_at(&q, hits);
                let hit = hits.iter().find(|h| walk.slot[h.lane as usize] != u32::MAX && map.lane(h.lane).junction.is_none())?;
                let k = walk.slot[hit.lane as usize];
                let to = map.lane(hit.lane);
                let s = hit.s.clamp(0.0, to.length());
                let b = to.centerline.point_at(s);
                // Walk on in the direction closest to the one before.
                let th = to.centerline.heading_at(s);
                let to_dir = if th.cos() * ped.heading.x + th.sin() * ped.heading.y >= 0.0 { 1.0 } else { -1.0 };
                return Some(Mode::Straight { a: ped.pos, b, u: 0.0, to_lane: k, to_s: s, to_dir, on_road: true });
            }
            _ => {}
        }
        d += SAMPLE_M;
    }
    None
}
