//! Traffic: other road users (agents) around the ego, one set per env.
//!
//! Two agent kinds: [`AgentKind::Vehicle`], NPC cars with the ego's body
//! that drive the lane graph (and parked ones), and
//! [`AgentKind::Pedestrian`], circles that walk the sidewalks and cross the
//! roads ([`pedestrian`] has their rules and the walk graph).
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
//! * NPCs do not change lanes or overtake; a gridlock is broken by the
//!   stuck respawn.
//!
//! # The ego in the reservation
//!
//! The ego takes part in the zone reservation along its route, with the
//! NPCs' rule (a request a little more than its braking distance before the
//! first zone, at the head of its queue, not while a red light stops it
//! first, all or nothing, served first come): the zones it holds keep NPCs
//! out, and [`Traffic::ego_zone_wait_m`] says where the first zone it does
//! not hold begins, which the reference autopilot stops before (a policy
//! may ignore it; the NPCs still keep out of what it holds). Its holds are
//! released once its centre's route distance passes a zone.
//!
//! # Parked and stalled vehicles
//!
//! * Parked vehicles ([`TrafficConfig::parked_per_km`]) stand on kerb lanes
//!   wholly off the driving surface ([`parking`] has the rule); they never
//!   move, are seen by the LiDAR, and hitting one is a collision of kind
//!   `static` (an obstacle, as the scene's are). They come first in
//!   [`Traffic::bodies`] ([`Traffic::parked_bodies`]).
//! * A stalled vehicle ([`TrafficConfig::stalled_probability`], drawn per
//!   episode) is one more NPC placed stopped on the ego's route ahead, in
//!   its lane outside junctions; it stays for a duration drawn from
//!   [`TrafficConfig::stalled_duration_s`] (from the episode start) and
//!   then drives on as any NPC. The ego and NPCs behind it queue (IDM; NPCs
//!   do not overtake). While stalled it asks for no zones, and its stopped
//!   time does not count towards `stuck_respawn_s`, so the stuck respawn
//!   cannot remove it early; NPCs queued behind it do count theirs and
//!   respawn after `stuck_respawn_s` (90 s, beyond the default longest
//!   stall of 45 s). The env's stuck counter does not count while the ego
//!   waits behind a stopped agent (see `EnvConfig::queue_gap_m`).
//!
//! Both draw from their own streams of the episode's traffic seed, so they
//! replay from the episode spec, and turning them on leaves the NPCs' own
//! draws as they were.
//!
//! # Pedestrians
//!
//! [`TrafficConfig::pedestrians_per_km`] per km of walked sidewalk, placed
//! and stepped from their own stream ([`PED_STREAM`]) of the traffic seed;
//! they move first in a step, seeing the vehicles where the last step left
//! them, and the NPCs then see them (see [`pedestrian`]: a pedestrian on a
//! crossing is a stopped leader on every driving lane under it and just
//! ahead of it). They come last in [`Traffic::bodies`]
//! ([`Traffic::pedestrian_bodies`]); hitting one is a collision of kind
//! `pedestrian`.

pub mod idm;
pub mod junction;
mod near;
pub mod parking;
pub mod pedestrian;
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
use parking::ParkingTable;
use near::NearPoints;
use pedestrian::{GapVehicle, GapVehicles, PedParams, Pedestrians, WalkTable, PEDESTRIAN_HEIGHT_M, PEDESTRIAN_RADIUS_M};
use spawn::SpawnTable;
use crate::scene::Scene;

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

/// Largest accepted parked density, vehicles per km of kerb (bumper to
/// bumper is about 200).
pub const MAX_PARKED_PER_KM: f64 = 150.0;

/// Streams of the traffic seed (the NPCs use stream 0).
const PARKED_STREAM: u64 = 1;
const STALL_STREAM: u64 = 2;
const PED_STREAM: u64 = 3;

/// Largest accepted pedestrian density, per km of sidewalk (one every 2 m).
pub const MAX_PEDESTRIANS_PER_KM: f64 = 500.0;

/// Largest accepted jaywalking rate, per pedestrian and minute of walking.
pub const MAX_JAYWALK_PER_MIN: f64 = 60.0;

/// NPCs keep this much beyond a pedestrian's radius (on top of the IDM's
/// minimum gap), m.
const PED_CLEAR_M: f64 = 0.5;

/// Parked bodies keep at least this much between bumpers, m.
const PARKED_GAP_M: f64 = 1.0;

/// A stalled vehicle stands at least this far before the route's end
/// (beyond its body and the ego's), m: the goal is not under it.
const STALL_GOAL_CLEAR_M: f64 = 5.0;

/// A stop before a stop line or zone leaves this much to spare, m.
const STOP_MARGIN_M: f64 = 0.5;

/// Extra distance beyond the braking distance at which an NPC asks for the
/// zones ahead, m.
const REQUEST_MARGIN_M: f64 = 8.0;

/// NPCs within this distance of the ego check whether its body reaches
/// over their path, m.
const EGO_BODY_CHECK_M: f64 = 30.0;

/// A corner of the ego this close to an NPC's body width of its path's
/// centreline counts as on its path, m.
const EGO_BODY_MARGIN_M: f64 = 0.2;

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
    /// Parked vehicles per km of kerb space (see [`parking`]); 0 (the
    /// default): none. Maps without kerb lanes have none whatever the value.
    pub parked_per_km: f64,
    /// Probability that an episode has a stalled vehicle on the ego's route
    /// ahead, in [0, 1]; 0 (the default): never.
    pub stalled_probability: f64,
    /// Range the stall's duration is drawn from (uniform), s, counted from
    /// the episode's start; [lo, hi] with 0 <= lo <= hi.
    pub stalled_duration_s: [f64; 2],
    /// Route distance ahead of the ego's start the stalled vehicle's centre
    /// is drawn from (uniform, and at most the route's length less the two
    /// bodies and a margin), m.
    pub stalled_ahead_m: [f64; 2],
    /// Pedestrians per km of sidewalk ([`pedestrian::WalkTable::sidewalk_km`]);
    /// 0 (the default): none. Maps without sidewalks have none whatever the
    /// value.
    pub pedestrians_per_km: f64,
    /// Mid-block crossings, per pedestrian and minute spent walking along a
    /// sidewalk (a Poisson rate; see [`pedestrian`]); 0 (the default): none.
    pub jaywalk_per_min: f64,
    /// A pedestrian starts a crossing only when no vehicle's centre is
    /// within `half_length + 1 m + speed * crossing_gap_s` of it, s.
    pub crossing_gap_s: f64,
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
            parked_per_km: 0.0,
            stalled_probability: 0.0,
            stalled_duration_s: [15.0, 45.0],
            stalled_ahead_m: [40.0, 100.0],
            pedestrians_per_km: 0.0,
            jaywalk_per_min: 0.0,
            crossing_gap_s: 4.0,
        }
    }
}

impl TrafficConfig {
    /// Checks every field; errors name it (`traffic.<field>`) and its value.
    pub fn validate(&self) -> Result<()> {
        self.check_densities("traffic")?;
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
        let v = self.crossing_gap_s;
        if !(v.is_finite() && v >= 0.0) {
            return Err(SimError::config("traffic.crossing_gap_s", v, "must be finite and >= 0 (seconds)"));
        }
        for (f, [lo, hi]) in [("traffic.stalled_duration_s", self.stalled_duration_s), ("traffic.stalled_ahead_m", self.stalled_ahead_m)] {
            if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi) {
                return Err(SimError::config(f, format!("[{lo}, {hi}]"), "must be a range [lo, hi] with 0 <= lo <= hi"));
            }
        }
        Ok(())
    }

    /// The densities of the traffic benchmark "coral-traffic v1"
    /// (docs/evaluation.md), in which the autopilot is checked: 10 NPC
    /// vehicles and 20 parked per km, a stall in 30 % of episodes, 10
    /// pedestrians per km of sidewalk crossing mid-block 0.1 times a minute;
    /// everything else the defaults. Python reads it through the binding
    /// (`coral.evaluation.autopilot.TRAFFIC_CHECK`); `configs/coral-traffic.toml`
    /// trains in it (a test compares the two).
    pub fn benchmark() -> TrafficConfig {
        TrafficConfig {
            vehicles_per_km: 10.0,
            parked_per_km: 20.0,
            stalled_probability: 0.3,
            pedestrians_per_km: 10.0,
            jaywalk_per_min: 0.1,
            ..TrafficConfig::default()
        }
    }

    /// This config with `stage`'s density overrides in place of its own
    /// (what that stage's episodes get).
    pub fn for_stage(&self, stage: &crate::config::StageParams) -> TrafficConfig {
        TrafficConfig {
            vehicles_per_km: stage.vehicles_per_km.unwrap_or(self.vehicles_per_km),
            parked_per_km: stage.parked_per_km.unwrap_or(self.parked_per_km),
            stalled_probability: stage.stalled_probability.unwrap_or(self.stalled_probability),
            pedestrians_per_km: stage.pedestrians_per_km.unwrap_or(self.pedestrians_per_km),
            jaywalk_per_min: stage.jaywalk_per_min.unwrap_or(self.jaywalk_per_min),
            ..*self
        }
    }

    /// Checks the keys a stage may override; errors name them as
    /// `<table>.<field>` (`traffic` or `stage`).
    pub fn check_densities(&self, table: &str) -> Result<()> {
        // The field's name is formatted only on failure: a stage change
        // validates in the step loop, which must not allocate.
        let densities = [
            ("vehicles_per_km", self.vehicles_per_km, MAX_VEHICLES_PER_KM, "vehicles per km"),
            ("parked_per_km", self.parked_per_km, MAX_PARKED_PER_KM, "vehicles per km of kerb"),
            ("stalled_probability", self.stalled_probability, 1.0, "(per episode)"),
            ("pedestrians_per_km", self.pedestrians_per_km, MAX_PEDESTRIANS_PER_KM, "pedestrians per km of sidewalk"),
            ("jaywalk_per_min", self.jaywalk_per_min, MAX_JAYWALK_PER_MIN, "per pedestrian and minute"),
        ];
        for (key, v, max, unit) in densities {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(SimError::config(format!("{table}.{key}"), v, format!("must be in [0, {max}] {unit}")));
            }
        }
        Ok(())
    }
}

/// What an agent is; the kind decides the body's shape (a vehicle is an
/// oriented box, a pedestrian a circle). Whether a vehicle moves is not its
/// kind: parked ones are [`Traffic::parked_bodies`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Vehicle,
    Pedestrian,
}

/// An agent's body now (m, rad): an oriented box, or for a
/// [`AgentKind::Pedestrian`] a circle of radius `half_length_m` (=
/// `half_width_m`; `yaw_rad`/`dir` are then its walking direction). The
/// shape follows the kind so that no consumer can pair a kind with the
/// wrong shape.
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
    /// Whether the body is a circle (of radius `half_length_m`).
    #[inline]
    pub fn is_circle(&self) -> bool {
        self.kind == AgentKind::Pedestrian
    }

    /// The body's box; for a circle the square about it (exact tests use
    /// [`AgentBody::overlaps_obb`] and [`AgentBody::overlaps`]).
    pub fn obb(&self) -> Obb {
        Obb { center: self.center, dir: self.dir, half_length_m: self.half_length_m, half_width_m: self.half_width_m }
    }

    /// The body as scene geometry (what the LiDAR and camera trace).
    pub(crate) fn geom(&self) -> crate::scene::Geom {
        if self.is_circle() {
            crate::scene::Geom::Circle { c: self.center, r: self.half_length_m }
        } else {
            crate::scene::Geom::Rect { c: self.center, u: self.dir, hl: self.half_length_m, hw: self.half_width_m }
        }
    }

    /// Exact overlap with a box (touching counts).
    pub fn overlaps_obb(&self, b: &Obb) -> bool {
        if self.is_circle() {
            b.overlaps_circle(self.center, self.half_length_m)
        } else {
            b.overlaps(&self.obb())
        }
    }

    /// Exact overlap of two bodies (touching counts).
    pub fn overlaps(&self, o: &AgentBody) -> bool {
        match (self.is_circle(), o.is_circle()) {
            (true, true) => {
                let r = self.half_length_m + o.half_length_m;
                (self.center - o.center).norm_squared() <= r * r
            }
            (true, false) => o.obb().overlaps_circle(self.center, self.half_length_m),
            (false, _) => o.overlaps_obb(&self.obb()),
        }
    }
}

/// How many agents of each moving kind an episode gets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AgentCounts {
    pub vehicles: usize,
    pub pedestrians: usize,
}

impl AgentCounts {
    pub fn vehicles(n: usize) -> AgentCounts {
        AgentCounts { vehicles: n, pedestrians: 0 }
    }
}

/// Map-level tables for one body size, built once per world and shared by
/// every env (see [`crate::world::World::traffic_tables`]).
#[derive(Debug)]
pub struct TrafficTables {
    pub conflicts: ConflictTable,
    pub spawn: SpawnTable,
    pub parking: ParkingTable,
    /// Per map lane: the box of its centreline's points (min, max), m.
    pub lane_bounds: Vec<(Vec2, Vec2)>,
    /// Every lane's centreline's segment boxes
    /// ([`crate::geom::Polyline::segment_boxes`]), lane after lane; lane
    /// `l`'s are `segment_boxes[box_start[l]..box_start[l + 1]]`.
    segment_boxes: Vec<(Vec2, Vec2)>,
    box_start: Vec<u32>,
    /// Built on first use: only pedestrians need it, and its pairwise
    /// search costs up to a second on a CARLA town.
    walk: std::sync::OnceLock<WalkTable>,
}

impl TrafficTables {
    pub fn build(map: &Map, scene: &Scene, half_length_m: f64, half_width_m: f64) -> TrafficTables {
        let conflicts = ConflictTable::build(map, half_length_m, half_width_m);
        let spawn = SpawnTable::build(map, half_length_m);
        let parking = ParkingTable::build(map, scene, half_length_m, half_width_m);
        let lane_bounds = map
            .lanes()
            .iter()
            .map(|l| {
                let pts = l.centerline.points();
                pts.iter().fold((pts[0], pts[0]), |(lo, hi), p| (lo.inf(p), hi.sup(p)))
            })
            .collect();
        let mut segment_boxes = Vec::new();
        let mut box_start = vec![0];
        for l in map.lanes() {
            segment_boxes.extend(l.centerline.segment_boxes());
            box_start.push(segment_boxes.len() as u32);
        }
        TrafficTables { conflicts, spawn, parking, lane_bounds, segment_boxes, box_start, walk: std::sync::OnceLock::new() }
    }

    /// `map.lane(lane).centerline.project(p)`, bit for bit, at a fraction of
    /// its cost on a CARLA town's long lanes (hundreds of segments).
    pub fn project_on_lane(&self, map: &Map, lane: LaneId, p: &Vec2) -> crate::geom::Projection {
        let (a, b) = (self.box_start[lane as usize] as usize, self.box_start[lane as usize + 1] as usize);
        map.lane(lane).centerline.project_boxed(p, &self.segment_boxes[a..b])
    }

    /// The walk graph of `map` (the map these tables were built for).
    pub fn walk(&self, map: &Map) -> &WalkTable {
        self.walk.get_or_init(|| WalkTable::build(map))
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
    /// Parked vehicles that found no free kerb spot.
    pub failed_parked: u64,
    /// Episodes drawn to have a stalled vehicle, and those of them where no
    /// spot on the route ahead was free (no stall then).
    pub stalls: u64,
    pub failed_stalls: u64,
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
    /// Time left of a stall, s (> 0: stalled, standing still).
    stall_s: f64,
    /// Centreline segment of `s` on path[0] (usize::MAX: unknown).
    seg: usize,
    /// (path[0], seg) that `dir` and `yaw` were computed for: they depend
    /// on the segment alone, and the atan2 is worth sparing.
    pose_seg: (LaneId, usize),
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
            stall_s: 0.0,
            seg: usize::MAX,
            pose_seg: (0, usize::MAX),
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

/// An agent's centre on a lane, for the leader search: each lane's entries
/// are listed in (lane, s) order (`Traffic::occ_next`).
#[derive(Debug, Clone, Copy)]
struct Occ {
    /// Order key: the lane in the high half, `s` as f32 bits (ordered like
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

/// Where the ego is on its route (for keeping spawns out of its way and
/// for its zone reservation).
#[derive(Debug, Clone, Copy)]
pub struct EgoRoute<'a> {
    pub route: Option<&'a Route>,
    pub s_m: f64,
    /// The route's runs ([`route_runs`]); empty: the ego reserves nothing.
    pub runs: &'a [RouteRun],
    /// The ego's next stop line: its light's state and the route distance
    /// to it, m.
    pub light: Option<(LightState, f64)>,
}

impl EgoRoute<'_> {
    /// No route: nothing is kept clear for the ego, which reserves nothing.
    pub const NONE: EgoRoute<'static> = EgoRoute { route: None, s_m: 0.0, runs: &[], light: None };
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
    /// Route distance of the exit of each zone the ego asks for (aligned
    /// with its stretch of `want`).
    ego_want_exit: Vec<f64>,
    /// Where the ego's stretch of `want` begins.
    ego_want_base: usize,
    step: u32,
    stats: TrafficStats,
    /// Parked vehicles: the first `n_parked` of `bodies`.
    n_parked: usize,
    /// Zones the ego holds, with the route distance of each one's exit.
    ego_granted: [(u32, f64); MAX_GRANTS],
    ego_n_granted: usize,
    /// Zones the ego's centre is in now (on any driving lane under it):
    /// held whether granted or not, so that no NPC is granted a zone
    /// conflicting with where the ego stands (a policy's ego that ignored
    /// the reservation, or one that stopped late).
    ego_occupied: [u32; MAX_GRANTS],
    ego_n_occupied: usize,
    ego_request_step: u32,
    /// Route distance of the first zone ahead the ego does not hold (within
    /// its request horizon), as of the last step.
    ego_wait_d: Option<f64>,
    peds: Pedestrians,
    ped_rng: ChaCha8Rng,
    /// `bodies[n_parked..n_vehicle_bodies]` are the moving vehicles', the
    /// rest the pedestrians'.
    n_vehicle_bodies: usize,
    /// Scratch: the vehicles the pedestrians' gap rule looks at.
    gap: GapVehicles,
    /// Scratch: lanes under a pedestrian.
    ped_hits: Vec<LaneHit>,
    /// Every pedestrian's centre after this step's walk: an NPC's check for
    /// pedestrians beside it first asks whether any is near at all.
    ped_centres: NearPoints,
    /// Driving lanes under each pedestrian on a road and under its preview
    /// point, as of the last step (pedestrian index, hit), in the order
    /// pedestrian, point, `Map::lanes_at`: the ego's pedestrian ahead (its
    /// route runs only over driving lanes, the planner's rule) and the
    /// NPCs' leaders both read them.
    ped_road_hits: Vec<(u32, LaneHit)>,
    /// Per map lane: index of its first entry in `occ` (u32::MAX: none),
    /// set for the leader search and cleared after it.
    lane_first_occ: Vec<u32>,
    /// Per `occ` entry: the next entry on its lane in (lane, s, agent)
    /// order (u32::MAX: the last).
    occ_next: Vec<u32>,
    /// Per pedestrian: the heading bits its body's yaw was computed for.
    ped_yaw: Vec<(u64, u64, f64)>,
    /// Radius of the NPC body's corners about its centre, m.
    body_radius_m: f64,
    /// The nearest pedestrian on (or stepping onto) the ego's route ahead:
    /// bumper gap (m) and speed along the route (0), as of the last step.
    ped_ahead: Option<(f64, f64)>,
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
            ego_want_exit: Vec::new(),
            ego_want_base: 0,
            step: 0,
            stats: TrafficStats::default(),
            n_parked: 0,
            ego_granted: [(0, 0.0); MAX_GRANTS],
            ego_n_granted: 0,
            ego_occupied: [0; MAX_GRANTS],
            ego_n_occupied: 0,
            ego_request_step: u32::MAX,
            ego_wait_d: None,
            peds: Pedestrians::default(),
            ped_rng: ChaCha8Rng::seed_from_u64(0),
            n_vehicle_bodies: 0,
            gap: GapVehicles::default(),
            ped_hits: Vec::new(),
            ped_centres: NearPoints::default(),
            ped_road_hits: Vec::new(),
            lane_first_occ: Vec::new(),
            occ_next: Vec::new(),
            ped_yaw: Vec::new(),
            body_radius_m: half_length_m.hypot(half_width_m),
            ped_ahead: None,
        })
    }

    pub fn config(&self) -> &TrafficConfig {
        &self.cfg
    }

    /// Replaces the settings the next episodes use (a curriculum stage's
    /// densities); `cfg` must be valid, as [`Traffic::new`] checks.
    pub fn set_config(&mut self, cfg: TrafficConfig) {
        self.cfg = cfg;
    }

    pub fn stats(&self) -> TrafficStats {
        self.stats
    }

    /// The agents' bodies after the last reset or step (active ones only):
    /// the parked vehicles first, then the moving ones.
    pub fn bodies(&self) -> &[AgentBody] {
        &self.bodies
    }

    /// The parked vehicles' bodies.
    pub fn parked_bodies(&self) -> &[AgentBody] {
        &self.bodies[..self.n_parked]
    }

    /// The bodies of the vehicles that drive (stalled ones included).
    pub fn moving_bodies(&self) -> &[AgentBody] {
        &self.bodies[self.n_parked..self.n_vehicle_bodies]
    }

    /// The pedestrians' bodies (circles).
    pub fn pedestrian_bodies(&self) -> &[AgentBody] {
        &self.bodies[self.n_vehicle_bodies..]
    }

    /// Whether an episode with `counts` agents needs the traffic tables.
    pub fn needs_tables(cfg: &TrafficConfig, counts: AgentCounts) -> bool {
        counts.vehicles > 0 || counts.pedestrians > 0 || cfg.parked_per_km > 0.0 || cfg.stalled_probability > 0.0
    }

    /// The nearest pedestrian on the ego's route ahead, or stepping onto it
    /// (within [`pedestrian::PREVIEW_M`]), as of the last reset or step:
    /// the gap from the ego's front to its circle along the route (m) and
    /// its speed along the route (0: it crosses). None without one.
    pub fn pedestrian_ahead(&self) -> Option<(f64, f64)> {
        self.ped_ahead
    }

    /// Route distance from the ego (as of the last step) to the first
    /// conflict zone ahead on its route that it does not hold, m (negative:
    /// its centre is already past the zone's start); None when it holds
    /// every zone within its request horizon, or there is no traffic.
    pub fn ego_zone_wait_m(&self, ego_s_m: f64) -> Option<f64> {
        self.ego_wait_d.map(|d| d - ego_s_m)
    }

    /// Starts an episode's traffic: `n_vehicles` NPCs drawn from `seed`,
    /// clear of the ego and of its route ahead. `tables` come from
    /// [`crate::world::World::traffic_tables`] (unused with no vehicles).
    pub fn reset(
        &mut self,
        map: &Map,
        tables: Option<std::sync::Arc<TrafficTables>>,
        counts: AgentCounts,
        seed: u64,
        ego: &EgoState<'_>,
        route: &EgoRoute<'_>,
    ) {
        let n_vehicles = counts.vehicles;
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.ped_rng = ChaCha8Rng::seed_from_u64(seed);
        self.ped_rng.set_stream(PED_STREAM);
        self.step = 0;
        self.npcs.clear();
        self.peds.peds.clear();
        self.bodies.clear();
        self.n_parked = 0;
        self.n_vehicle_bodies = 0;
        self.ped_ahead = None;
        self.ped_road_hits.clear();
        self.ped_centres.clear();
        self.ego_n_granted = 0;
        self.ego_n_occupied = 0;
        self.ego_request_step = u32::MAX;
        self.ego_wait_d = None;
        if !Self::needs_tables(&self.cfg, counts) {
            return;
        }
        let tables = tables.expect("traffic tables where Traffic::needs_tables");
        self.place_parked(&tables, map, seed, ego, route);
        let mut stall_rng = ChaCha8Rng::seed_from_u64(seed);
        stall_rng.set_stream(STALL_STREAM);
        let stall = self.cfg.stalled_probability > 0.0 && stall_rng.random::<f64>() < self.cfg.stalled_probability;
        let n = n_vehicles + stall as usize;
        let nz = tables.conflicts.len();
        self.held.clear();
        self.held.resize(nz, 0);
        self.claimed.clear();
        self.claimed.resize(nz, u32::MAX);
        self.npcs.resize(n, Npc::idle());
        let cap = 2 * n + 16;
        self.occ.reserve(cap.saturating_sub(self.occ.capacity()));
        self.occ_next.reserve(cap.saturating_sub(self.occ_next.capacity()));
        self.plans.resize(n, Plan::default());
        self.requests.reserve((n + 1).saturating_sub(self.requests.capacity()));
        self.want.reserve((4 * MAX_GRANTS).saturating_sub(self.want.capacity()));
        self.ego_want_exit.reserve((4 * MAX_GRANTS).saturating_sub(self.ego_want_exit.capacity()));
        self.bodies.reserve((self.n_parked + n).saturating_sub(self.bodies.capacity()));
        if stall {
            // Placed first, so that the other NPCs spawn clear of it.
            self.stats.stalls += 1;
            if !self.place_stalled(&tables, map, n_vehicles, &mut stall_rng, route) {
                self.stats.failed_stalls += 1;
                self.npcs.truncate(n_vehicles);
            }
        }
        for i in 0..n_vehicles {
            self.spawn(&tables, map, i, ego, route);
        }
        if counts.pedestrians > 0 {
            let walk = tables.walk(map);
            let (hl, hw) = (self.half_length_m, self.half_width_m);
            let r = PEDESTRIAN_RADIUS_M + PED_CLEAR_M;
            let ego_box = Obb::new(ego.center, ego.yaw_rad, ego.half_length_m, ego.half_width_m);
            let npcs = &self.npcs;
            let parked = &self.bodies[..self.n_parked];
            // Clear of every vehicle body, the ego's included.
            let blocked = |p: Vec2| {
                ego_box.overlaps_circle(p, r)
                    || parked.iter().any(|b| b.obb().overlaps_circle(p, r))
                    || npcs.iter().filter(|n| n.active).any(|n| Obb { center: n.pos, dir: n.dir, half_length_m: hl, half_width_m: hw }.overlaps_circle(p, r))
            };
            self.peds.reset(map, walk, counts.pedestrians, &mut self.ped_rng, &blocked);
            let n = self.npcs.len();
            self.gap.reserve(n + 1);
            self.ped_hits.reserve(16usize.saturating_sub(self.ped_hits.capacity()));
            let cap = 2 * 16 * self.peds.peds.len();
            self.ped_road_hits.reserve(cap.saturating_sub(self.ped_road_hits.capacity()));
            self.ped_yaw.reserve(self.peds.peds.len().saturating_sub(self.ped_yaw.capacity()));
            self.ped_centres.reserve(self.peds.peds.len());
            // Each pedestrian on a crossing: two points, a few lanes each.
            let cap = 2 * n + 16 + 8 * self.peds.peds.len();
            self.occ.reserve(cap.saturating_sub(self.occ.capacity()));
            self.occ_next.reserve(cap.saturating_sub(self.occ_next.capacity()));
            self.bodies.reserve((self.n_parked + n + self.peds.peds.len()).saturating_sub(self.bodies.capacity()));
        }
        self.ped_road_hits.clear();
        if !self.peds.peds.is_empty() {
            self.find_pedestrian_road_hits(map, tables.walk(map));
            self.ped_ahead = self.find_pedestrian_ahead(ego, route);
        }
        self.lane_first_occ.clear();
        self.lane_first_occ.resize(map.lanes().len(), u32::MAX);
        self.tables = Some(tables);
        self.write_bodies();
    }

    /// Fills [`Traffic::ped_road_hits`] from where the pedestrians are now.
    fn find_pedestrian_road_hits(&mut self, map: &Map, walk: &WalkTable) {
        self.ped_road_hits.clear();
        for (j, ped) in self.peds.peds.iter().enumerate() {
            let Some(preview) = ped.on_road(walk) else { continue };
            for q in [ped.pos, preview] {
                self.ped_hits.clear();
                map.driving_lanes_at(&q, &mut self.ped_hits);
                self.ped_road_hits.extend(self.ped_hits.iter().map(|h| (j as u32, *h)));
            }
        }
    }

    /// See [`Traffic::pedestrian_ahead`]; from [`Traffic::ped_road_hits`].
    fn find_pedestrian_ahead(&self, ego: &EgoState<'_>, route: &EgoRoute<'_>) -> Option<(f64, f64)> {
        let mut best: Option<(f64, f64)> = None;
        for (_, h) in &self.ped_road_hits {
            for r in route.runs.iter().filter(|r| r.lane == h.lane && h.s >= r.s0_m && h.s <= r.s1_m) {
                let d = r.d0_m + (h.s - r.s0_m) - route.s_m;
                if d > 0.0 {
                    let gap = d - ego.half_length_m - PEDESTRIAN_RADIUS_M;
                    if best.is_none_or(|b| gap < b.0) {
                        best = Some((gap, 0.0));
                    }
                }
            }
        }
        best
    }

    /// Number of pedestrians placed.
    pub fn n_pedestrians(&self) -> usize {
        self.peds.peds.len()
    }

    /// Places the episode's parked vehicles (stream [`PARKED_STREAM`] of
    /// the traffic seed), clear of one another and of the ego's start and
    /// goal.
    fn place_parked(&mut self, tables: &TrafficTables, map: &Map, seed: u64, ego: &EgoState<'_>, route: &EgoRoute<'_>) {
        let n = (self.cfg.parked_per_km * tables.parking.kerb_km).round() as usize;
        if n == 0 {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(PARKED_STREAM);
        self.bodies.reserve(n.saturating_sub(self.bodies.capacity()));
        let clear2 = self.cfg.spawn_clearance_m * self.cfg.spawn_clearance_m;
        let goal = route.route.and_then(|r| r.waypoints.last()).map(|w| Vec2::new(w.x, w.y));
        let (hl, hw) = (self.half_length_m, self.half_width_m);
        for _ in 0..n {
            let mut placed = false;
            for _ in 0..64 {
                let Some((lane, s)) = tables.parking.sample(&mut rng) else { break };
                let (c, yaw) = parking::pose(map, lane, s);
                if (c - ego.center).norm_squared() < clear2 || goal.is_some_and(|g| (c - g).norm_squared() < clear2) {
                    continue;
                }
                let padded = Obb::new(c, yaw, hl + 0.5 * PARKED_GAP_M, hw);
                if self.bodies.iter().any(|b| padded.overlaps(&Obb { half_length_m: hl + 0.5 * PARKED_GAP_M, ..b.obb() })) {
                    continue;
                }
                self.bodies.push(AgentBody {
                    kind: AgentKind::Vehicle,
                    center: c,
                    yaw_rad: yaw,
                    dir: padded.dir,
                    half_length_m: hl,
                    half_width_m: hw,
                    height_m: VEHICLE_HEIGHT_M,
                    speed_mps: 0.0,
                });
                placed = true;
                break;
            }
            if !placed {
                self.stats.failed_parked += 1;
            }
        }
        self.n_parked = self.bodies.len();
    }

    /// Puts NPC `i` stalled on the ego's route ahead: in a lane outside
    /// junctions and conflict zones, `stalled_ahead_m` ahead of the ego.
    /// False when no such spot was found.
    fn place_stalled(&mut self, tables: &TrafficTables, map: &Map, i: usize, rng: &mut ChaCha8Rng, route: &EgoRoute<'_>) -> bool {
        let Some(r) = route.route else { return false };
        let hl = self.half_length_m;
        let [lo, hi] = self.cfg.stalled_ahead_m;
        let hi = hi.min(r.length_m() - route.s_m - 4.0 * hl - STALL_GOAL_CLEAR_M);
        if hi < lo {
            return false;
        }
        let wps = &r.waypoints;
        for _ in 0..16 {
            let d = route.s_m + lo + rng.random::<f64>() * (hi - lo);
            let k = wps.partition_point(|w| w.distance_m <= d).saturating_sub(1);
            let w = &wps[k];
            let lane = map.lane(w.lane);
            let s = w.s_lane_m + (d - w.distance_m);
            let margin = hl + spawn::END_MARGIN_M;
            if lane.kind != LaneType::Driving || lane.junction.is_some() || s < margin || s > lane.length() - margin {
                continue;
            }
            if tables.conflicts.in_zone(w.lane, s, hl) {
                continue;
            }
            self.put(map, i, w.lane, s, 0.0);
            let [a, b] = self.cfg.stalled_duration_s;
            self.npcs[i].stall_s = a + rng.random::<f64>() * (b - a);
            return true;
        }
        false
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
            // Nor on a pedestrian (one on a crossing, or where a sidewalk
            // runs over the road).
            let ped_clear = hl + PEDESTRIAN_RADIUS_M + 1.0;
            if self.peds.peds.iter().any(|o| (o.pos - p).norm_squared() < ped_clear * ped_clear) {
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
        n.stall_s = 0.0;
        n.seg = usize::MAX;
        n.pose_seg = (0, usize::MAX);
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

    /// Makes pedestrian `i` (one more if `i` is the count) cross from `a`
    /// to `b` at `speed_mps` (tests set up scenes with it).
    #[cfg(test)]
    pub(crate) fn place_crossing_pedestrian(&mut self, i: usize, a: Vec2, b: Vec2, speed_mps: f64) {
        let p = pedestrian::Pedestrian::crossing(a, b, speed_mps);
        if i == self.peds.peds.len() {
            self.peds.peds.push(p);
        } else {
            self.peds.peds[i] = p;
        }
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
        if n.pose_seg != (n.path[0], n.seg) {
            n.pose_seg = (n.path[0], n.seg);
            n.dir = (b - a) / len;
            n.yaw = n.dir.y.atan2(n.dir.x);
        }
    }

    /// Whether NPC `i` moving `ds` m along its lane would bring its body
    /// nearer a pedestrian it is within [`pedestrian::BODY_CLEAR_M`] of.
    fn npc_steps_into_pedestrian(&self, map: &Map, i: usize, ds: f64) -> bool {
        let n = &self.npcs[i];
        let (hl, hw) = (self.half_length_m, self.half_width_m);
        let r = PEDESTRIAN_RADIUS_M + pedestrian::BODY_CLEAR_M;
        let reach = self.body_radius_m + r + ds;
        let now = Obb { center: n.pos, dir: n.dir, half_length_m: hl, half_width_m: hw };
        let mut next: Option<Obb> = None;
        // None within `reach`: none can pass the distance test below, and
        // most NPCs have none.
        if !self.ped_centres.any_within(n.pos, reach) {
            return false;
        }
        for ped in &self.peds.peds {
            if (ped.pos - n.pos).norm_squared() > reach * reach {
                continue;
            }
            // The pose after the move, on the current lane (a lane joint
            // within one step changes the heading by little).
            let b = *next.get_or_insert_with(|| {
                let lane = map.lane(n.path[0]);
                let s1 = (n.s + ds).min(lane.length());
                Obb::new(lane.centerline.point_at(s1), lane.centerline.heading_at(s1), hl, hw)
            });
            let d2 = b.distance2_to(ped.pos);
            if d2 <= r * r && d2 < now.distance2_to(ped.pos) {
                return true;
            }
        }
        false
    }

    /// How many holds of zone `z` are the ego's (granted and occupied).
    fn ego_holds(&self, z: u32) -> u16 {
        self.ego_granted[..self.ego_n_granted].iter().any(|&(g, _)| g == z) as u16
            + self.ego_occupied[..self.ego_n_occupied].contains(&z) as u16
    }

    /// The ego's part in the reservation: releases the zones its centre
    /// has passed along the route and asks, by the NPCs' rule, for the
    /// group of zones ahead on its route (see the module doc).
    fn ego_request(&mut self, map: &Map, zones: &ConflictTable, ego: &EgoState<'_>, route: &EgoRoute<'_>) {
        self.ego_wait_d = None;
        for &z in &self.ego_occupied[..self.ego_n_occupied] {
            self.held[z as usize] -= 1;
        }
        self.ego_n_occupied = 0;
        for h in ego.hits {
            if map.lane(h.lane).kind != LaneType::Driving {
                continue;
            }
            for &z in zones.zones_on(h.lane) {
                let zone = zones.zone(z);
                if h.s >= zone.s0_m && h.s <= zone.s1_m && self.ego_n_occupied < MAX_GRANTS {
                    self.held[z as usize] += 1;
                    self.ego_occupied[self.ego_n_occupied] = z;
                    self.ego_n_occupied += 1;
                }
            }
        }
        let s = route.s_m;
        let mut k = 0;
        while k < self.ego_n_granted {
            let (z, exit) = self.ego_granted[k];
            if exit < s {
                self.held[z as usize] -= 1;
                self.ego_n_granted -= 1;
                self.ego_granted[k] = self.ego_granted[self.ego_n_granted];
            } else {
                k += 1;
            }
        }
        if route.runs.is_empty() {
            self.ego_request_step = u32::MAX;
            return;
        }
        let p = self.cfg.idm;
        let v = ego.speed_mps;
        let hl = ego.half_length_m;
        let horizon = v * v / (2.0 * p.comfort_decel_mps2) + p.min_gap_m + REQUEST_MARGIN_M;
        let room = 2.0 * hl + p.min_gap_m + 1.0;
        let want_start = self.want.len();
        self.ego_want_base = want_start;
        self.ego_want_exit.clear();
        let mut group: Option<(f64, f64)> = None; // (entry, exit) route distances from the ego
        'runs: for r in route.runs {
            if r.d0_m + (r.s1_m - r.s0_m) < s {
                continue;
            }
            // Route distance (from the ego) of lane position 0 of this run.
            let base = r.d0_m - r.s0_m - s;
            if base + r.s0_m > horizon + room && group.is_none() {
                break;
            }
            for &z in zones.zones_on(r.lane) {
                let zone = zones.zone(z);
                if zone.s1_m < r.s0_m || zone.s0_m > r.s1_m {
                    continue;
                }
                let (e, x) = (base + zone.s0_m, base + zone.s1_m);
                let granted = self.ego_granted[..self.ego_n_granted].iter().any(|&(g, _)| g == z);
                if x < 0.0 || granted || self.want[want_start..].contains(&z) {
                    continue;
                }
                match group {
                    None => {
                        if e > horizon {
                            break 'runs;
                        }
                        group = Some((e, x));
                    }
                    Some((ge, gx)) => {
                        if e > gx + room {
                            break 'runs;
                        }
                        group = Some((ge, gx.max(x)));
                    }
                }
                self.want.push(z);
                self.ego_want_exit.push(s + x);
            }
        }
        let Some((entry, exit)) = group else {
            self.ego_request_step = u32::MAX;
            return;
        };
        self.ego_wait_d = Some(s + entry);
        let stopping_for_light = route.light.is_some_and(|(state, d)| {
            d > -0.5
                && d < exit
                && match state {
                    LightState::Red => true,
                    LightState::Yellow => v * v / (2.0 * self.cfg.yellow_decel_mps2) < d,
                    LightState::Green => false,
                }
        });
        let ahead = self.nearest_on_route(route.runs, s, hl);
        let leader_before = ahead.is_some_and(|(gap, _)| gap + hl + self.half_length_m < entry);
        let no_room = ahead.is_some_and(|(gap, vl)| {
            let rear = gap + hl;
            vl < 1.0 && rear >= entry && rear < exit + hl + p.min_gap_m
        });
        if !stopping_for_light && !leader_before && !no_room {
            if self.ego_request_step == u32::MAX {
                self.ego_request_step = self.step;
            }
            self.requests.push((self.ego_request_step, EGO, want_start as u32, self.want.len() as u32));
        }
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
        self.bodies.truncate(self.n_parked);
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
        self.n_vehicle_bodies = self.bodies.len();
        self.ped_yaw.resize(self.peds.peds.len(), (u64::MAX, u64::MAX, 0.0));
        for (p, cache) in self.peds.peds.iter().zip(&mut self.ped_yaw) {
            // Bits, not values: atan2 tells -0.0 from 0.0.
            let key = (p.heading.x.to_bits(), p.heading.y.to_bits());
            if (cache.0, cache.1) != key {
                *cache = (key.0, key.1, p.heading.y.atan2(p.heading.x));
            }
            self.bodies.push(AgentBody {
                kind: AgentKind::Pedestrian,
                center: p.pos,
                yaw_rad: cache.2,
                dir: p.heading,
                half_length_m: PEDESTRIAN_RADIUS_M,
                half_width_m: PEDESTRIAN_RADIUS_M,
                height_m: PEDESTRIAN_HEIGHT_M,
                speed_mps: p.speed_mps,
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
        if self.npcs.is_empty() && self.peds.peds.is_empty() {
            return;
        }
        self.step += 1;
        // Taken out for the step (no reference-count traffic on the Arc
        // every env shares) and put back at the end.
        let tables = self.tables.take().expect("tables set at reset");
        let zones = &tables.conflicts;
        let p = self.cfg.idm;
        let hl = self.half_length_m;

        // Pedestrians first, against the vehicles where the last step left
        // them (the ego where it is now).
        if !self.peds.peds.is_empty() {
            self.gap.clear();
            let ego_box = Obb::new(ego.center, ego.yaw_rad, ego.half_length_m, ego.half_width_m);
            self.gap.push(GapVehicle { body: ego_box, speed_mps: ego.speed_mps });
            for n in self.npcs.iter().filter(|n| n.active) {
                let body = Obb { center: n.pos, dir: n.dir, half_length_m: hl, half_width_m: self.half_width_m };
                self.gap.push(GapVehicle { body, speed_mps: n.v });
            }
            self.gap.finish();
            let pp = PedParams { jaywalk_per_min: self.cfg.jaywalk_per_min, crossing_gap_s: self.cfg.crossing_gap_s };
            self.peds.step(map, tables.walk(map), &mut self.ped_rng, &pp, dt_s, time_s, light_offsets_s, &self.gap);
            self.ped_centres.set(self.peds.peds.iter().map(|p| p.pos));
            self.find_pedestrian_road_hits(map, tables.walk(map));
            self.ped_ahead = self.find_pedestrian_ahead(ego, route);
        }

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
        // A pedestrian on a crossing: a stopped agent on every driving lane
        // under it and under the point it steps to next.
        let first_ped = self.npcs.len() as u32;
        for &(j, h) in &self.ped_road_hits {
            let key = occ_key(h.lane, h.s);
            let half = PEDESTRIAN_RADIUS_M + PED_CLEAR_M;
            self.occ.push(Occ { key, lane: h.lane, s: h.s, agent: first_ped + j, half_length_m: half, v: 0.0 });
        }
        // Each lane's entries as a list in (key, agent) order: lanes hold a
        // few entries each, so inserting into their lists costs less than
        // sorting the whole table (and gives each lane the same order).
        self.occ_next.clear();
        self.occ_next.resize(self.occ.len(), u32::MAX);
        for k in 0..self.occ.len() {
            let o = &self.occ[k];
            let before = |j: u32| {
                let q = &self.occ[j as usize];
                (q.key, q.agent) > (o.key, o.agent)
            };
            let head = self.lane_first_occ[o.lane as usize];
            if head == u32::MAX || before(head) {
                self.occ_next[k] = head;
                self.lane_first_occ[o.lane as usize] = k as u32;
            } else {
                let mut p = head as usize;
                while self.occ_next[p] != u32::MAX && !before(self.occ_next[p]) {
                    p = self.occ_next[p] as usize;
                }
                self.occ_next[k] = self.occ_next[p];
                self.occ_next[p] = k as u32;
            }
        }

        let ego_corners = Obb::new(ego.center, ego.yaw_rad, ego.half_length_m, ego.half_width_m).corners();
        // The ego's speed, as a leader seen by its corners (its direction
        // relative to each NPC is not worth working out: a protruding ego
        // is nearly always slow).
        let ego_along_max = ego.speed_mps.max(0.0);

        // Phase A: leaders, lights and zone requests from the state at the
        // start of the step (so the order of NPCs does not matter).
        self.requests.clear();
        self.want.clear();
        for i in 0..self.npcs.len() {
            let n = &self.npcs[i];
            if !n.active {
                continue;
            }
            if n.stall_s > 0.0 {
                // Standing still: it needs no leader, light or zone.
                self.plans[i] = Plan::default();
                self.npcs[i].request_step = u32::MAX;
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
                let mut next = self.lane_first_occ[lane as usize];
                while next != u32::MAX {
                    let o = &self.occ[next as usize];
                    next = self.occ_next[next as usize];
                    if o.agent == i as u32 || (k == 0 && o.s <= n.s) {
                        continue;
                    }
                    // A pedestrian beside the body, not ahead of its front:
                    // stopping would leave the body across its way (it
                    // waits for the NPC instead; see `pedestrian`).
                    let is_ped = o.agent != EGO && o.agent >= first_ped;
                    if is_ped && base + o.s <= hl {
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
            // The ego's body where it reaches over the NPC's path with its
            // centre elsewhere (angled out of a turn, or over the lane line):
            // its corners, projected onto the NPC's next two lanes.
            if (ego.center - n.pos).norm_squared() < EGO_BODY_CHECK_M * EGO_BODY_CHECK_M {
                for k in 0..n.path_len.min(2) {
                    let base = n.path_start[k] - n.s;
                    let lane = map.lane(n.path[k]);
                    let (lo, hi) = tables.lane_bounds[n.path[k] as usize];
                    // A corner this far outside the box of the centreline's
                    // points is farther than that from the line itself (the
                    // metre covers rounding), so its projection would fail
                    // the `t` test below.
                    let far = self.half_width_m + EGO_BODY_MARGIN_M + 1.0;
                    for c in &ego_corners {
                        if c.x < lo.x - far || c.x > hi.x + far || c.y < lo.y - far || c.y > hi.y + far {
                            continue;
                        }
                        let pr = tables.project_on_lane(map, n.path[k], c);
                        if pr.s <= 0.0 || pr.s >= lane.length() || pr.t.abs() > self.half_width_m + EGO_BODY_MARGIN_M {
                            continue;
                        }
                        let d = base + pr.s;
                        if d > 0.0 && plan.leader.is_none_or(|(g, _)| d - hl < g) {
                            plan.leader = Some((d - hl, ego_along_max));
                        }
                    }
                }
            }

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
        for o in &self.occ {
            self.lane_first_occ[o.lane as usize] = u32::MAX;
        }
        self.ego_request(map, zones, ego, route);

        // Phase B: grant in order of first request, all or nothing; a
        // refused request claims its zones so that later ones cannot
        // overtake it.
        self.requests.sort_unstable();
        let stamp = self.step;
        for r in 0..self.requests.len() {
            let (_, i, a, b) = self.requests[r];
            let (a, b) = (a as usize, b as usize);
            let is_ego = i == EGO;
            let n_granted = if is_ego { self.ego_n_granted } else { self.npcs[i as usize].n_granted };
            let mut ok = b - a + n_granted <= MAX_GRANTS;
            if !ok {
                self.stats.oversized_groups += 1;
            }
            'check: for &z in &self.want[a..b] {
                if !ok {
                    break;
                }
                for &c in zones.conflicts(z) {
                    let own = if is_ego { self.ego_holds(c) } else { self.npcs[i as usize].holds(c) as u16 };
                    if self.held[c as usize] > own || (self.claimed[c as usize] == stamp && !self.want[a..b].contains(&c)) {
                        ok = false;
                        break 'check;
                    }
                }
            }
            if ok && is_ego {
                let base = self.ego_want_base;
                for k in a..b {
                    let z = self.want[k];
                    self.held[z as usize] += 1;
                    self.ego_granted[self.ego_n_granted] = (z, self.ego_want_exit[k - base]);
                    self.ego_n_granted += 1;
                }
                self.ego_request_step = u32::MAX;
                self.ego_wait_d = None;
            } else if ok {
                let i = i as usize;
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
            if self.npcs[i].stall_s > 0.0 {
                // Its stopped time does not count: the stuck respawn is
                // for gridlocks, not for a stall.
                let n = &mut self.npcs[i];
                n.stall_s -= dt_s;
                n.v = 0.0;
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
            // Never nearer a pedestrian the body is already within
            // `BODY_CLEAR_M` of (one beside it, which no leader sees).
            if ds > 0.0 && self.npc_steps_into_pedestrian(map, i, ds) {
                ds = 0.0;
                v_new = 0.0;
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
