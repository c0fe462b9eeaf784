//! Traffic: other road users (agents) around the ego, one set per env.
//!
//! Phase 1 has one agent kind, [`AgentKind::Vehicle`]: NPC cars with the
//! ego's body that drive the lane graph.
//!
//! # The exact-path model
//!
//! An NPC is a point moving along lane centrelines by arc length `s` with
//! speed `v`; its pose is the centreline's point and heading at `s`, its body
//! the ego's footprint there. We chose this over running the ego's bicycle
//! model with a path-following controller for every NPC because
//!
//! * it is cheap: one IDM evaluation and one centreline lookup per NPC and
//!   step, where the bicycle model with its tyre forces costs about as much
//!   as the rest of an env step, 30 times over;
//! * it cannot drift: a tracking controller leaves a lateral error that
//!   grows in curves and at lane joints, and the no-overlap guarantees
//!   below rest on vehicles being exactly where their lane says;
//! * lane keeping is exact, so NPCs on adjacent lanes never touch and an
//!   NPC on the ego's lane is exactly on it.
//!
//! NPCs do not change lanes. At each lane end an NPC takes a uniformly drawn
//! successor (planned [`LOOKAHEAD_M`] ahead, so that it knows its path
//! through the next junction); where its path ends (a dead end or the map's
//! edge) it respawns elsewhere, so the count stays constant.
//!
//! # Longitudinal control
//!
//! The IDM ([`idm`]) towards the minimum over leaders: the nearest agent
//! ahead on the NPC's own path (the ego included, wherever its centre lies
//! on one of those lanes), a virtual stopped leader at the stop line of a red
//! light (of a yellow one where a stop at [`TrafficConfig::yellow_decel_mps2`]
//! is still possible, the autopilot's rule), and a virtual stopped leader
//! before a conflict zone it has not been granted ([`junction`]). A
//! position guard keeps an NPC from advancing past the rear of its leader or
//! into an ungranted zone within one step, whatever the IDM asked.
//!
//! # What is not handled
//!
//! * Geometry the zone table cannot express: lanes that are one another's
//!   successor but also overlap away from their joint, and a body whose rear
//!   still hangs over the previous lane meeting a vehicle crossing there.
//!   `tests/traffic_towns.rs` counts NPC-NPC overlaps over 10,000 steps on
//!   every built-in and shared CARLA town at 10 vehicles per km and finds
//!   none.
//! * An ego whose centre is on no driving lane is not seen as a leader
//!   (NPCs may then drive into it: a collision of the ego's episode).
//! * NPCs do not change lanes, overtake or yield to the ego at junctions
//!   (the ego reserves nothing); a gridlock is broken by the stuck respawn.

pub mod idm;
pub mod junction;
pub mod spawn;

use rand::RngExt;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::geom::Vec2;
use crate::map::{LaneHit, LaneId, LaneType, LightState, Map};
use crate::route::Route;
use crate::vehicle::Footprint;
pub use idm::IdmParams;
use junction::{ConflictTable, Obb};
use spawn::SpawnTable;

/// How far ahead an NPC plans its path and looks for leaders, m.
pub const LOOKAHEAD_M: f64 = 80.0;

/// Most lanes an NPC's planned path holds.
pub const PATH_CAP: usize = 16;

/// Most zones one NPC holds at once; a group larger than this is never
/// granted (the NPC waits and, after `stuck_respawn_s`, respawns).
pub const MAX_GRANTS: usize = 48;

/// Largest accepted density, vehicles per km of driving lane: bumper to
/// bumper with the minimum gap that is about 150; beyond, a typo.
pub const MAX_VEHICLES_PER_KM: f64 = 150.0;

/// Height of an NPC vehicle's body, m (what the LiDAR's height filter sees).
pub const VEHICLE_HEIGHT_M: f64 = 1.5;

/// A stop before a stop line or zone leaves this much to spare, m.
const STOP_MARGIN_M: f64 = 0.5;

/// Extra distance beyond the braking distance at which an NPC asks for the
/// zones ahead, m.
const REQUEST_MARGIN_M: f64 = 8.0;

/// Below this speed an NPC counts as stopped, m/s.
const STOPPED_MPS: f64 = 0.1;

/// Traffic settings (the env config's `traffic` table); units in the names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// NPC vehicles per km of driving lane outside junctions; 0 (the
    /// default) is the paper's static world. A stage's `vehicles_per_km`
    /// overrides it.
    pub vehicles_per_km: f64,
    /// Longitudinal control of the NPCs.
    pub idm: IdmParams,
    /// No NPC spawns with its centre closer than this to another agent's, m.
    pub spawn_clearance_m: f64,
    /// No NPC spawns on the ego's route within this distance ahead of the
    /// ego (nor within `spawn_clearance_m` of it), m: vehicles do not pop up
    /// in front of the car.
    pub ego_clear_ahead_m: f64,
    /// An NPC stopped this long (waiting included) respawns, s: breaks the
    /// rare gridlock and frees vehicles the ego keeps waiting forever.
    pub stuck_respawn_s: f64,
    /// Firmest deceleration the yellow-light decision counts on, m/s^2 (the
    /// autopilot's `yellow_decel_mps2`).
    pub yellow_decel_mps2: f64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        TrafficConfig {
            vehicles_per_km: 0.0,
            idm: IdmParams::default(),
            spawn_clearance_m: 12.0,
            ego_clear_ahead_m: 40.0,
            stuck_respawn_s: 90.0,
            yellow_decel_mps2: 6.0,
        }
    }
}

impl TrafficConfig {
    /// Checks every field; errors name it (`traffic.<field>`) and its value.
    pub fn validate(&self) -> Result<()> {
        check_density("traffic.vehicles_per_km", self.vehicles_per_km)?;
        self.idm.validate()?;
        for (f, v) in [("traffic.spawn_clearance_m", self.spawn_clearance_m), ("traffic.ego_clear_ahead_m", self.ego_clear_ahead_m)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::config(f, v, "must be finite and >= 0 (metres)"));
            }
        }
        for (f, v) in [("traffic.stuck_respawn_s", self.stuck_respawn_s), ("traffic.yellow_decel_mps2", self.yellow_decel_mps2)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::config(f, v, "must be finite and > 0"));
            }
        }
        Ok(())
    }
}

/// Checks a density value (also a stage's override).
pub fn check_density(field: &str, v: f64) -> Result<()> {
    if !(v.is_finite() && (0.0..=MAX_VEHICLES_PER_KM).contains(&v)) {
        return Err(SimError::config(field, v, format!("must be in [0, {MAX_VEHICLES_PER_KM}] vehicles per km")));
    }
    Ok(())
}

/// What an agent is; pedestrians join in a later phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Vehicle,
}

/// An agent's body now: an oriented box (m, rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentBody {
    pub kind: AgentKind,
    pub center: Vec2,
    pub yaw_rad: f64,
    /// Unit heading (cos, sin) of `yaw_rad`.
    pub dir: Vec2,
    pub half_length_m: f64,
    pub half_width_m: f64,
    pub height_m: f64,
    pub speed_mps: f64,
}

impl AgentBody {
    pub fn obb(&self) -> Obb {
        Obb { center: self.center, dir: self.dir, half_length_m: self.half_length_m, half_width_m: self.half_width_m }
    }
}

/// Map-level tables for one body size, built once per world and shared by
/// every env (see [`crate::world::World::traffic_tables`]).
#[derive(Debug)]
pub struct TrafficTables {
    pub conflicts: ConflictTable,
    pub spawn: SpawnTable,
}

impl TrafficTables {
    pub fn build(map: &Map, half_length_m: f64, half_width_m: f64) -> TrafficTables {
        let conflicts = ConflictTable::build(map, half_length_m, half_width_m);
        let spawn = SpawnTable::build(map, half_length_m);
        TrafficTables { conflicts, spawn }
    }
}

/// Counters over the env's lifetime (respawn causes, failed placements).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrafficStats {
    /// Respawns at the end of a path (dead end or map edge).
    pub path_end_respawns: u64,
    /// Respawns after `stuck_respawn_s` stopped.
    pub stuck_respawns: u64,
    /// Placements that found no free spot (the NPC waits a step, off map).
    pub failed_spawns: u64,
    /// Zone groups too large to grant.
    pub oversized_groups: u64,
}

/// One NPC vehicle.
#[derive(Debug, Clone)]
struct Npc {
    active: bool,
    /// path[0] is the lane the centre is on.
    path: [LaneId; PATH_CAP],
    path_len: usize,
    /// Start of path[k] relative to the start of path[0], m.
    path_start: [f64; PATH_CAP],
    /// The lane before path[0] (where the rear may still hang).
    prev_lane: Option<LaneId>,
    s: f64,
    v: f64,
    pos: Vec2,
    yaw: f64,
    dir: Vec2,
    /// Step of the pending zone request (u32::MAX: none).
    request_step: u32,
    granted: [u32; MAX_GRANTS],
    n_granted: usize,
    stopped_s: f64,
    /// Centreline segment of `s` on path[0] (usize::MAX: unknown).
    seg: usize,
}

impl Npc {
    fn idle() -> Npc {
        Npc {
            active: false,
            path: [0; PATH_CAP],
            path_len: 0,
            path_start: [0.0; PATH_CAP],
            prev_lane: None,
            s: 0.0,
            v: 0.0,
            pos: Vec2::zeros(),
            yaw: 0.0,
            dir: Vec2::x(),
            request_step: u32::MAX,
            granted: [0; MAX_GRANTS],
            n_granted: 0,
            stopped_s: 0.0,
            seg: usize::MAX,
        }
    }

    fn holds(&self, z: u32) -> bool {
        self.granted[..self.n_granted].contains(&z)
    }

    /// Planned path length ahead of the centre, m.
    fn ahead_m(&self, map: &Map) -> f64 {
        let last = self.path_len - 1;
        self.path_start[last] + map.lane(self.path[last]).length() - self.s
    }
}

/// An agent's centre on a lane, for the leader search: sorted by (lane, s).
#[derive(Debug, Clone, Copy)]
struct Occ {
    /// Sort key: the lane in the high half, `s` as f32 bits (ordered like
    /// the values, `s` being >= 0) in the low half.
    key: u64,
    lane: LaneId,
    s: f64,
    /// NPC index, or [`EGO`].
    agent: u32,
    half_length_m: f64,
    /// Speed along the lane, m/s (>= 0).
    v: f64,
}

const EGO: u32 = u32::MAX;

#[inline]
fn occ_key(lane: LaneId, s: f64) -> u64 {
    ((lane as u64) << 32) | (s.max(0.0) as f32).to_bits() as u64
}

/// What phase A decided for one NPC.
#[derive(Debug, Clone, Copy, Default)]
struct Plan {
    /// Bumper gap to the nearest agent ahead and its speed, m and m/s.
    leader: Option<(f64, f64)>,
    /// Gap to the red (or stoppable yellow) stop line ahead, m.
    light_gap: Option<f64>,
    /// Distance from the centre to the first ungranted zone ahead within the
    /// request horizon, m; cleared once granted.
    zone_entry: Option<f64>,
}

/// What the traffic needs to know about the ego each step.
#[derive(Debug, Clone, Copy)]
pub struct EgoState<'a> {
    pub center: Vec2,
    pub yaw_rad: f64,
    pub half_length_m: f64,
    pub half_width_m: f64,
    pub speed_mps: f64,
    /// Lanes under the ego's centre, with its lane coordinates.
    pub hits: &'a [LaneHit],
}

impl<'a> EgoState<'a> {
    /// The ego of body `fp`, at `speed_mps`, over lanes `hits`.
    pub fn new(fp: &Footprint, speed_mps: f64, hits: &'a [LaneHit]) -> Self {
        EgoState {
            center: fp.center,
            yaw_rad: fp.yaw_rad,
            half_length_m: fp.half_length_m,
            half_width_m: fp.half_width_m,
            speed_mps,
            hits,
        }
    }
}

/// Where the ego is on its route (for keeping spawns out of its way).
#[derive(Debug, Clone, Copy)]
pub struct EgoRoute<'a> {
    pub route: Option<&'a Route>,
    pub s_m: f64,
}

/// A stretch of the ego's route along one lane: lane positions
/// `[s0_m, s1_m]` map to route distances from `d0_m` on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteRun {
    pub lane: LaneId,
    pub s0_m: f64,
    pub s1_m: f64,
    pub d0_m: f64,
}

/// The runs of `route` (consecutive waypoints on one lane), each widened by
/// a waypoint spacing so that the stretches between waypoints of
/// consecutive lanes are covered; written into `out` (cleared first).
pub fn route_runs(route: &Route, out: &mut Vec<RouteRun>) {
    out.clear();
    let wps = &route.waypoints;
    let mut i = 0;
    while i < wps.len() {
        let mut j = i;
        while j + 1 < wps.len() && wps[j + 1].lane == wps[i].lane && wps[j + 1].s_lane_m >= wps[j].s_lane_m {
            j += 1;
        }
        let (a, b) = (&wps[i], &wps[j]);
        out.push(RouteRun {
            lane: a.lane,
            s0_m: a.s_lane_m - route.spacing_m,
            s1_m: b.s_lane_m + route.spacing_m,
            d0_m: a.distance_m - route.spacing_m,
        });
        i = j + 1;
    }
}

/// The agents of one env and the scratch space to step them without
/// allocating.
#[derive(Debug, Clone)]
pub struct Traffic {
    cfg: TrafficConfig,
    half_length_m: f64,
    half_width_m: f64,
    tables: Option<std::sync::Arc<TrafficTables>>,
    rng: ChaCha8Rng,
    npcs: Vec<Npc>,
    bodies: Vec<AgentBody>,
    occ: Vec<Occ>,
    plans: Vec<Plan>,
    /// (request step, npc, start, end into `want`).
    requests: Vec<(u32, u32, u32, u32)>,
    want: Vec<u32>,
    /// Per zone: how many NPCs hold it.
    held: Vec<u16>,
    /// Per zone: the step a waiting earlier request claimed it.
    claimed: Vec<u32>,
    step: u32,
    stats: TrafficStats,
}

impl Traffic {
    /// Traffic for bodies of the ego's half extents (m); no vehicles until a
    /// reset with a positive density.
    pub fn new(cfg: TrafficConfig, half_length_m: f64, half_width_m: f64) -> Result<Traffic> {
        cfg.validate()?;
        Ok(Traffic {
            cfg,
            half_length_m,
            half_width_m,
            tables: None,
            rng: ChaCha8Rng::seed_from_u64(0),
            npcs: Vec::new(),
            bodies: Vec::new(),
            occ: Vec::new(),
            plans: Vec::new(),
            requests: Vec::new(),
            want: Vec::new(),
            held: Vec::new(),
            claimed: Vec::new(),
            step: 0,
            stats: TrafficStats::default(),
        })
    }

    pub fn config(&self) -> &TrafficConfig {
        &self.cfg
    }

    pub fn stats(&self) -> TrafficStats {
        self.stats
    }

    /// The agents' bodies after the last reset or step (active ones only).
    pub fn bodies(&self) -> &[AgentBody] {
        &self.bodies
    }

    /// Starts an episode's traffic: `n_vehicles` NPCs drawn from `seed`,
    /// clear of the ego and of its route ahead. `tables` come from
    /// [`crate::world::World::traffic_tables`] (unused with no vehicles).
    pub fn reset(
        &mut self,
        map: &Map,
        tables: Option<std::sync::Arc<TrafficTables>>,
        n_vehicles: usize,
        seed: u64,
        ego: &EgoState<'_>,
        route: &EgoRoute<'_>,
    ) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.step = 0;
        self.npcs.clear();
        self.bodies.clear();
        if n_vehicles == 0 {
            return;
        }
        let tables = tables.expect("traffic tables for a positive vehicle count");
        let nz = tables.conflicts.len();
        self.held.clear();
        self.held.resize(nz, 0);
        self.claimed.clear();
        self.claimed.resize(nz, u32::MAX);
        self.npcs.resize(n_vehicles, Npc::idle());
        let cap = 2 * n_vehicles + 16;
        self.occ.reserve(cap.saturating_sub(self.occ.capacity()));
        self.plans.resize(n_vehicles, Plan::default());
        self.requests.reserve(n_vehicles.saturating_sub(self.requests.capacity()));
        self.want.reserve((4 * MAX_GRANTS).saturating_sub(self.want.capacity()));
        self.bodies.reserve(n_vehicles.saturating_sub(self.bodies.capacity()));
        for i in 0..n_vehicles {
            self.spawn(&tables, map, i, ego, route);
        }
        self.tables = Some(tables);
        self.write_bodies();
    }

    /// The nearest agent ahead on the ego's route: its bumper-to-bumper
    /// route distance (m, negative when the bodies overlap along the route)
    /// and its speed (m/s). `ego_s_m` is the ego's route distance and
    /// `ego_half_length_m` its half length.
    pub fn nearest_on_route(&self, runs: &[RouteRun], ego_s_m: f64, ego_half_length_m: f64) -> Option<(f64, f64)> {
        let mut best: Option<(f64, f64)> = None;
        for n in self.npcs.iter().filter(|n| n.active) {
            for r in runs.iter().filter(|r| r.lane == n.path[0] && n.s >= r.s0_m && n.s <= r.s1_m) {
                let d = r.d0_m + (n.s - r.s0_m) - ego_s_m;
                if d > 0.0 {
                    let gap = d - ego_half_length_m - self.half_length_m;
                    if best.is_none_or(|b| gap < b.0) {
                        best = Some((gap, n.v));
                    }
                }
            }
        }
        best
    }

    /// Number of NPC slots (active or waiting to be placed).
    pub fn n_vehicles(&self) -> usize {
        self.npcs.len()
    }

    /// Places NPC `i` at a free random spot; leaves it inactive if none of
    /// the attempts found one.
    fn spawn(&mut self, tables: &TrafficTables, map: &Map, i: usize, ego: &EgoState<'_>, route: &EgoRoute<'_>) {
        self.release_all(i);
        self.npcs[i].active = false;
        let hl = self.half_length_m;
        let clear2 = self.cfg.spawn_clearance_m * self.cfg.spawn_clearance_m;
        for _ in 0..64 {
            let Some((lane, s)) = tables.spawn.sample(&mut self.rng) else { break };
            if tables.conflicts.in_zone(lane, s, hl) {
                continue;
            }
            let l = map.lane(lane);
            let p = l.centerline.point_at(s);
            if (p - ego.center).norm_squared() < clear2 {
                continue;
            }
            if self.npcs.iter().enumerate().any(|(j, o)| j != i && o.active && (o.pos - p).norm_squared() < clear2) {
                continue;
            }
            // Not on the ego's route just ahead of it.
            if let Some(r) = route.route {
                let proj = r.polyline().project(&p);
                let ahead = proj.s - route.s_m;
                if proj.t.abs() < 0.5 * l.width_at(s) + 1.0 && ahead > -hl && ahead < self.cfg.ego_clear_ahead_m {
                    continue;
                }
            }
            self.put(map, i, lane, s, 0.0);
            return;
        }
        self.stats.failed_spawns += 1;
    }

    /// Puts NPC `i` (its reservations released) at `s` on `lane` with
    /// speed `v_mps`, its path planned from there.
    fn put(&mut self, map: &Map, i: usize, lane: LaneId, s: f64, v_mps: f64) {
        let n = &mut self.npcs[i];
        n.active = true;
        n.path[0] = lane;
        n.path_len = 1;
        n.path_start[0] = 0.0;
        n.prev_lane = None;
        n.s = s;
        n.v = v_mps;
        n.stopped_s = 0.0;
        n.seg = usize::MAX;
        self.extend_path(map, i);
        self.update_pose(map, i);
    }

    /// Puts NPC `i` at `s` on `lane` with speed `v_mps` (tests set up
    /// scenes with it).
    #[cfg(test)]
    pub(crate) fn place(&mut self, map: &Map, i: usize, lane: LaneId, s: f64, v_mps: f64) {
        self.release_all(i);
        self.put(map, i, lane, s, v_mps);
        self.write_bodies();
    }

    /// NPC i's lane and position on it (tests).
    #[cfg(test)]
    pub(crate) fn lane_position(&self, i: usize) -> (LaneId, f64) {
        (self.npcs[i].path[0], self.npcs[i].s)
    }

    /// Plans NPC i's path to at least [`LOOKAHEAD_M`] ahead (or its end).
    fn extend_path(&mut self, map: &Map, i: usize) {
        loop {
            let n = &self.npcs[i];
            if n.path_len >= PATH_CAP || n.ahead_m(map) >= LOOKAHEAD_M {
                return;
            }
            let last = n.path[n.path_len - 1];
            let lane = map.lane(last);
            let k = lane.successors.iter().filter(|&&s| map.lane(s).kind == LaneType::Driving).count();
            if k == 0 {
                return;
            }
            let pick = ((self.rng.random::<f64>() * k as f64) as usize).min(k - 1);
            let next = *lane.successors.iter().filter(|&&s| map.lane(s).kind == LaneType::Driving).nth(pick).expect("k > pick");
            let n = &mut self.npcs[i];
            let start = n.path_start[n.path_len - 1] + lane.length();
            n.path[n.path_len] = next;
            n.path_start[n.path_len] = start;
            n.path_len += 1;
        }
    }

    fn update_pose(&mut self, map: &Map, i: usize) {
        let n = &mut self.npcs[i];
        let c = &map.lane(n.path[0]).centerline;
        let (pts, cum) = (c.points(), c.cum_lengths());
        let last = pts.len() - 2;
        // The segment of the last step is the search start (what
        // `Polyline::segment_at` would find, without its binary search).
        if n.seg > last || cum[n.seg] > n.s {
            n.seg = c.segment_at(n.s);
        }
        while n.seg < last && cum[n.seg + 1] <= n.s {
            n.seg += 1;
        }
        let (a, b) = (pts[n.seg], pts[n.seg + 1]);
        let len = cum[n.seg + 1] - cum[n.seg];
        let u = ((n.s - cum[n.seg]) / len).clamp(0.0, 1.0);
        n.pos = a + (b - a) * u;
        n.dir = (b - a) / len;
        n.yaw = n.dir.y.atan2(n.dir.x);
    }

    fn release_all(&mut self, i: usize) {
        let n = &mut self.npcs[i];
        for &z in &n.granted[..n.n_granted] {
            self.held[z as usize] -= 1;
        }
        n.n_granted = 0;
        n.request_step = u32::MAX;
    }

    fn write_bodies(&mut self) {
        self.bodies.clear();
        for n in self.npcs.iter().filter(|n| n.active) {
            self.bodies.push(AgentBody {
                kind: AgentKind::Vehicle,
                center: n.pos,
                yaw_rad: n.yaw,
                dir: n.dir,
                half_length_m: self.half_length_m,
                half_width_m: self.half_width_m,
                height_m: VEHICLE_HEIGHT_M,
                speed_mps: n.v,
            });
        }
    }

    /// Advances every NPC by `dt_s`; `time_s` is the episode time after the
    /// step (for the lights, with the episode's `light_offsets_s`).
    pub fn step(
        &mut self,
        map: &Map,
        dt_s: f64,
        time_s: f64,
        light_offsets_s: &[f64],
        ego: &EgoState<'_>,
        route: &EgoRoute<'_>,
    ) {
        if self.npcs.is_empty() {
            return;
        }
        self.step += 1;
        // Taken out for the step (no reference-count traffic on the Arc
        // every env shares) and put back at the end.
        let tables = self.tables.take().expect("tables set at reset");
        let zones = &tables.conflicts;
        let p = self.cfg.idm;
        let hl = self.half_length_m;

        // Who is where: every NPC centre (and its rear over the previous
        // lane), and the ego wherever its centre is on a driving lane.
        self.occ.clear();
        for (i, n) in self.npcs.iter().enumerate().filter(|(_, n)| n.active) {
            self.occ.push(Occ { key: occ_key(n.path[0], n.s), lane: n.path[0], s: n.s, agent: i as u32, half_length_m: hl, v: n.v });
            if n.s < hl {
                if let Some(prev) = n.prev_lane {
                    let s = map.lane(prev).length() + n.s;
                    self.occ.push(Occ { key: occ_key(prev, s), lane: prev, s, agent: i as u32, half_length_m: hl, v: n.v });
                }
            }
        }
        for h in ego.hits {
            let lane = map.lane(h.lane);
            if lane.kind != LaneType::Driving {
                continue;
            }
            let along = (ego.yaw_rad - lane.centerline.heading_at(h.s)).cos() * ego.speed_mps;
            let key = occ_key(h.lane, h.s);
            self.occ.push(Occ { key, lane: h.lane, s: h.s, agent: EGO, half_length_m: ego.half_length_m, v: along.max(0.0) });
        }
        self.occ.sort_unstable_by_key(|o| (o.key, o.agent));

        // Phase A: leaders, lights and zone requests from the state at the
        // start of the step (so the order of NPCs does not matter).
        self.requests.clear();
        self.want.clear();
        for i in 0..self.npcs.len() {
            let n = &self.npcs[i];
            if !n.active {
                continue;
            }
            let mut plan = Plan::default();
            // Nearest agent ahead along the path.
            let mut best: Option<(f64, f64)> = None; // (centre distance, v)
            let mut best_hl = 0.0;
            for k in 0..n.path_len {
                let base = n.path_start[k] - n.s;
                if base > LOOKAHEAD_M || best.is_some_and(|b| base > b.0) {
                    break;
                }
                let lane = n.path[k];
                let lo = self.occ.partition_point(|o| o.lane < lane);
                for o in self.occ[lo..].iter().take_while(|o| o.lane == lane) {
                    if o.agent == i as u32 || (k == 0 && o.s <= n.s) {
                        continue;
                    }
                    let d = base + o.s;
                    if best.is_none_or(|b| d < b.0) {
                        best = Some((d, o.v));
                        best_hl = o.half_length_m;
                    }
                    break;
                }
            }
            plan.leader = best.map(|(d, v)| (d - hl - best_hl, v));

            // Lights: the first stop line ahead on the path.
            let mut light_pos = f64::INFINITY;
            for k in 0..n.path_len {
                let base = n.path_start[k] - n.s;
                if base > LOOKAHEAD_M {
                    break;
                }
                let Some((light, stop)) = map.stop_on_lane(n.path[k]) else { continue };
                let gap = base + stop.s - hl - STOP_MARGIN_M;
                if gap < -STOP_MARGIN_M {
                    continue; // front already past the line
                }
                let ctrl = &map.controllers()[light.controller as usize];
                let off = light_offsets_s.get(light.controller as usize).copied().unwrap_or(0.0);
                let stop_here = match ctrl.state(light.group, time_s + off) {
                    LightState::Red => true,
                    LightState::Yellow => n.v * n.v / (2.0 * self.cfg.yellow_decel_mps2) < gap,
                    LightState::Green => false,
                };
                if stop_here {
                    plan.light_gap = Some(gap.max(0.0));
                    light_pos = base + stop.s;
                }
                break;
            }

            // Zones: the first ungranted one ahead, and the group that must
            // be granted with it.
            let horizon = n.v * n.v / (2.0 * p.comfort_decel_mps2) + p.min_gap_m + REQUEST_MARGIN_M;
            let room = 2.0 * hl + p.min_gap_m + 1.0;
            let want_start = self.want.len();
            let mut group: Option<(f64, f64)> = None; // (entry, exit) relative to the centre
            'lanes: for k in 0..n.path_len {
                let base = n.path_start[k] - n.s;
                if base > horizon + room && group.is_none() {
                    break;
                }
                for &z in zones.zones_on(n.path[k]) {
                    let zone = zones.zone(z);
                    let (e, x) = (base + zone.s0_m, base + zone.s1_m);
                    if x < 0.0 || n.holds(z) {
                        continue;
                    }
                    match group {
                        None => {
                            if e > horizon {
                                break 'lanes;
                            }
                            group = Some((e, x));
                        }
                        Some((ge, gx)) => {
                            if e > gx + room {
                                break 'lanes;
                            }
                            group = Some((ge, gx.max(x)));
                        }
                    }
                    self.want.push(z);
                }
            }
            if let Some((entry, exit)) = group {
                plan.zone_entry = Some(entry);
                let stopping_for_light = light_pos < entry;
                // Head of the queue: nobody between the NPC and the zones.
                let leader_before = plan.leader.is_some_and(|(gap, _)| gap + hl + best_hl < entry);
                // Do not block the box: room past the zones to clear them.
                let no_room = plan.leader.is_some_and(|(gap, v)| {
                    let rear = gap + hl; // leader's rear, from the centre
                    v < 1.0 && rear >= entry && rear < exit + hl + p.min_gap_m
                });
                if !stopping_for_light && !leader_before && !no_room {
                    let n = &mut self.npcs[i];
                    if n.request_step == u32::MAX {
                        n.request_step = self.step;
                    }
                    self.requests.push((n.request_step, i as u32, want_start as u32, self.want.len() as u32));
                }
            } else {
                self.npcs[i].request_step = u32::MAX;
            }
            self.plans[i] = plan;
        }

        // Phase B: grant in order of first request, all or nothing; a
        // refused request claims its zones so that later ones cannot
        // overtake it.
        self.requests.sort_unstable();
        let stamp = self.step;
        for r in 0..self.requests.len() {
            let (_, i, a, b) = self.requests[r];
            let (i, a, b) = (i as usize, a as usize, b as usize);
            let npc = &self.npcs[i];
            let mut ok = b - a + npc.n_granted <= MAX_GRANTS;
            if !ok {
                self.stats.oversized_groups += 1;
            }
            'check: for &z in &self.want[a..b] {
                if !ok {
                    break;
                }
                for &c in zones.conflicts(z) {
                    let own = npc.holds(c) as u16;
                    if self.held[c as usize] > own || (self.claimed[c as usize] == stamp && !self.want[a..b].contains(&c)) {
                        ok = false;
                        break 'check;
                    }
                }
            }
            if ok {
                let n = &mut self.npcs[i];
                for &z in &self.want[a..b] {
                    self.held[z as usize] += 1;
                    n.granted[n.n_granted] = z;
                    n.n_granted += 1;
                }
                n.request_step = u32::MAX;
                self.plans[i].zone_entry = None;
            } else {
                for &z in &self.want[a..b] {
                    self.claimed[z as usize] = stamp;
                }
            }
        }

        // Phase C: the IDM towards the nearest constraint, a position guard,
        // and moving along the path.
        for i in 0..self.npcs.len() {
            if !self.npcs[i].active {
                continue;
            }
            let plan = self.plans[i];
            let n = &self.npcs[i];
            let v = n.v;
            let v0 = p.desired_speed_mps.unwrap_or_else(|| map.lane(n.path[0]).speed_limit_mps);
            let mut worst = 0.0f64;
            let mut limit = f64::INFINITY;
            if let Some((gap, vl)) = plan.leader {
                worst = worst.max(p.interaction(v, gap, v - vl));
                limit = limit.min(gap - 0.05);
            }
            if let Some(gap) = plan.light_gap {
                worst = worst.max(p.interaction(v, gap, v));
            }
            if let Some(entry) = plan.zone_entry {
                worst = worst.max(p.interaction(v, entry - STOP_MARGIN_M, v));
                limit = limit.min(entry - 0.05);
            }
            let a = p.max_accel_mps2 * (p.free_term(v, v0) - worst);
            let mut v_new = (v + a * dt_s).max(0.0);
            let mut ds = v_new * dt_s;
            let limit = limit.max(0.0);
            if ds > limit {
                ds = limit;
                v_new = v_new.min(ds / dt_s);
            }
            let n = &mut self.npcs[i];
            n.v = v_new;
            n.s += ds;
            n.stopped_s = if v_new < STOPPED_MPS { n.stopped_s + dt_s } else { 0.0 };
            // Zones on the current lane that the centre has passed.
            let (lane0, s) = (n.path[0], n.s);
            let mut k = 0;
            while k < n.n_granted {
                let z = n.granted[k];
                let zone = zones.zone(z);
                if zone.lane == lane0 && zone.s1_m < s {
                    self.held[z as usize] -= 1;
                    n.n_granted -= 1;
                    n.granted[k] = n.granted[n.n_granted];
                } else {
                    k += 1;
                }
            }
            let mut respawn = n.stopped_s > self.cfg.stuck_respawn_s;
            if respawn {
                self.stats.stuck_respawns += 1;
            }
            while !respawn {
                let n = &mut self.npcs[i];
                let len = map.lane(n.path[0]).length();
                if n.s <= len {
                    break;
                }
                if n.path_len == 1 {
                    self.stats.path_end_respawns += 1;
                    respawn = true;
                    break;
                }
                // On to the next lane: any zone still held on the old one is
                // passed too.
                let old = n.path[0];
                let mut k = 0;
                while k < n.n_granted {
                    let z = n.granted[k];
                    if zones.zone(z).lane == old {
                        self.held[z as usize] -= 1;
                        n.n_granted -= 1;
                        n.granted[k] = n.granted[n.n_granted];
                    } else {
                        k += 1;
                    }
                }
                n.s -= len;
                n.seg = usize::MAX;
                n.prev_lane = Some(old);
                n.path.copy_within(1..n.path_len, 0);
                let shift = n.path_start[1];
                for k in 1..n.path_len {
                    n.path_start[k - 1] = n.path_start[k] - shift;
                }
                n.path_len -= 1;
                self.extend_path(map, i);
            }
            if respawn {
                self.spawn(&tables, map, i, ego, route);
            } else {
                self.update_pose(map, i);
            }
        }
        // NPCs that found no spot last time try again.
        for i in 0..self.npcs.len() {
            if !self.npcs[i].active {
                self.spawn(&tables, map, i, ego, route);
            }
        }
        self.tables = Some(tables);
        self.write_bodies();
    }
}

#[cfg(test)]
mod tests;
