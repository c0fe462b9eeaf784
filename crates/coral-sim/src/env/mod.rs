//! One driving environment: the ego vehicle on a route in a shared world,
//! its sensors, per-step events and termination.
//!
//! `step` is the hot path of everything: it allocates nothing, makes one
//! lane-index query, one junction query, one collision query, steps the
//! traffic ([`crate::traffic`]) and makes one LiDAR scan, and writes its
//! observation and quantity rows in place.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::{EnvConfig, StageParams, TerminationReason};
use crate::episode::EpisodeSpec;
use crate::error::Result;
use crate::geom::{to_local, wrap_angle, Projection, Vec2};
use crate::layout::{self, off, scale, N_WAYPOINTS};
use crate::lidar::Lidar;
use crate::map::{LaneHit, LaneId, LaneType, LightState};
use crate::quantities::{Q, N_QUANTITIES};
use crate::termination::{self, Counters, Snapshot};
use crate::traffic::{AgentCounts, EgoRoute, EgoState, RouteRun, Traffic};
use crate::vehicle::{Action, Vehicle};
use crate::world::World;

/// A stop line on the route: where (route distance) and which light.
#[derive(Debug, Clone, Copy)]
struct RouteStop {
    distance_m: f64,
    trigger_length_m: f64,
    light: u32,
}

/// What the ego hit when an episode ended in a collision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum CollisionKind {
    /// A static obstacle of the scene (building, pole, parked car...).
    Static = 1,
    /// An NPC vehicle.
    Vehicle = 2,
    /// A pedestrian.
    Pedestrian = 3,
}

impl CollisionKind {
    pub const ALL: [CollisionKind; 3] = [CollisionKind::Static, CollisionKind::Vehicle, CollisionKind::Pedestrian];

    pub fn name(self) -> &'static str {
        match self {
            CollisionKind::Static => "static",
            CollisionKind::Vehicle => "vehicle",
            CollisionKind::Pedestrian => "pedestrian",
        }
    }
}

/// What an episode amounted to; reported once, when it ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub seed: u64,
    pub reason: TerminationReason,
    pub steps: u32,
    pub success: bool,
    pub collision: bool,
    /// What was hit, when the episode ended in a collision.
    pub collision_kind: Option<CollisionKind>,
    /// Whether the ego caused the collision that ended the episode (false
    /// without one); the rule is [`ego_caused`].
    #[serde(default)]
    pub collision_ego_fault: bool,
    pub d0_m: f64,
    pub d_final_m: f64,
    /// 1 - d_final / d0, in [0, 1].
    pub route_completion: f64,
    /// Mean |e_lat| over the episode's steps, m.
    pub mean_lateral_m: f64,
    pub lane_invasions: u32,
    pub off_route_steps: u32,
    pub red_encounters: u32,
    pub red_violations: u32,
}

/// Whether the ego caused its contact with the moving road user `other`,
/// judged in the frame of the ego's lane (`lane_heading_rad`, the route's
/// heading at the ego): a standing ego never did; a moving one did when it
/// had left its route's lane (`out_of_lane`: its centre past half the
/// lane's width; a driver out of its lane answers for what it meets there),
/// or when the other was in line with it ahead (their bodies overlap
/// across the lane: the follower keeps the gap), or, side by side, when
/// the ego moved across the lane towards the other faster than the other
/// moved towards it. So an NPC rear-ending the ego, cutting in on it or
/// turning into its side is the NPC's fault, and the ego running into an
/// agent ahead (its front corner included), or swerving into one beside it,
/// is the ego's. Hitting a static obstacle or a parked car, which never
/// move, is always the ego's fault.
pub fn ego_caused(
    ego_center: Vec2,
    ego_vel_mps: Vec2,
    ego_half_width_m: f64,
    lane_heading_rad: f64,
    out_of_lane: bool,
    other: &crate::traffic::AgentBody,
) -> bool {
    if ego_vel_mps.norm() <= 0.1 {
        return false;
    }
    if out_of_lane {
        return true;
    }
    let u = crate::geom::heading_vec(lane_heading_rad);
    let n = crate::geom::left_normal(&u);
    let d = other.center - ego_center;
    let (along, across) = (d.dot(&u), d.dot(&n));
    if across.abs() < ego_half_width_m + other.half_width_m {
        return along > 0.0;
    }
    let towards = n * across.signum();
    ego_vel_mps.dot(&towards) > -(other.dir * other.speed_mps).dot(&towards)
}

/// Light state as the quantity code (0 none, 1 green, 2 yellow, 3 red).
fn light_code(s: Option<LightState>) -> f32 {
    match s {
        None => 0.0,
        Some(LightState::Green) => 1.0,
        Some(LightState::Yellow) => 2.0,
        Some(LightState::Red) => 3.0,
    }
}

pub struct Env {
    world: Arc<World>,
    cfg: EnvConfig,
    vehicle: Vehicle,
    lidar: Lidar,
    episode: Option<EpisodeSpec>,
    stops: Vec<RouteStop>,
    hits: Vec<LaneHit>,
    // Route tracking: the last projection of the vehicle on the route (its
    // segment is the next search hint) and what the step derived from it.
    proj: Projection,
    heading_error_rad: f64,
    curvature: f64,
    remaining_m: f64,
    next_stop: usize,
    // Lane tracking for invasions and the opposite lane.
    lane: Option<LaneId>,
    // The last driving lane the centre was on (best heading match): what the
    // lane offset is measured from once the centre is off every lane.
    last_driving_lane: Option<LaneId>,
    // Consecutive-step counters.
    sidewalk_steps: u32,
    off_road_steps: u32,
    off_route_steps: u32,
    off_route_pending: u32,
    opposite_steps: u32,
    stuck_steps: u32,
    // Red light at the next stop line.
    red_met: bool,
    // Episode statistics.
    step: u32,
    time_s: f64,
    lane_invasions: u32,
    off_route_total: u32,
    red_encounters: u32,
    red_violations: u32,
    sum_abs_lateral: f64,
    done: Option<TerminationReason>,
    collision_kind: Option<CollisionKind>,
    collision_ego_fault: bool,
    /// Other road users.
    traffic: Traffic,
    /// The route's lanes as runs of route distance (for the agent ahead).
    route_runs: Vec<RouteRun>,
    /// The nearest agent ahead on the route after the last reset or step:
    /// bumper gap (m) and speed (m/s).
    agent_ahead: Option<(f64, f64)>,
}

impl Env {
    pub fn new(world: Arc<World>, cfg: EnvConfig) -> Result<Env> {
        cfg.validate()?;
        let vehicle = Vehicle::new(cfg.vehicle)?;
        let lidar = Lidar::new(cfg.lidar)?;
        let traffic = Traffic::new(cfg.traffic.for_stage(&cfg.stage), 0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m)?;
        Ok(Env {
            world,
            vehicle,
            lidar,
            cfg,
            episode: None,
            stops: Vec::with_capacity(16),
            hits: Vec::with_capacity(16),
            proj: Projection { s: 0.0, t: 0.0, segment: 0, dist2: 0.0 },
            heading_error_rad: 0.0,
            curvature: 0.0,
            remaining_m: 0.0,
            next_stop: 0,
            lane: None,
            last_driving_lane: None,
            sidewalk_steps: 0,
            off_road_steps: 0,
            off_route_steps: 0,
            off_route_pending: 0,
            opposite_steps: 0,
            stuck_steps: 0,
            red_met: false,
            step: 0,
            time_s: 0.0,
            lane_invasions: 0,
            off_route_total: 0,
            red_encounters: 0,
            red_violations: 0,
            sum_abs_lateral: 0.0,
            done: None,
            collision_kind: None,
            collision_ego_fault: false,
            traffic,
            route_runs: Vec::with_capacity(64),
            agent_ahead: None,
        })
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    pub fn episode(&self) -> Option<&EpisodeSpec> {
        self.episode.as_ref()
    }

    /// The env's other road users.
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    #[cfg(test)]
    pub(crate) fn traffic_mut(&mut self) -> &mut Traffic {
        &mut self.traffic
    }

    /// The nearest agent ahead on the route, vehicle or pedestrian: bumper
    /// gap (m) and speed along the route (m/s).
    fn agent_ahead_now(&self, s_m: f64, half_length_m: f64) -> Option<(f64, f64)> {
        let v = self.traffic.nearest_on_route(&self.route_runs, s_m, half_length_m);
        match (v, self.traffic.pedestrian_ahead()) {
            (Some(a), Some(b)) => Some(if b.0 < a.0 { b } else { a }),
            (a, b) => a.or(b),
        }
    }

    /// Pedestrians this env's episodes get: the density times the map's
    /// walked sidewalk km.
    pub fn pedestrian_count(&self) -> usize {
        let density = self.traffic.config().pedestrians_per_km;
        if density <= 0.0 {
            return 0;
        }
        let fp = self.vehicle.footprint();
        let tables = self.world.traffic_tables(fp.half_length_m, fp.half_width_m);
        (density * tables.walk(&self.world.map).sidewalk_km).round() as usize
    }

    /// NPC vehicles this env's episodes get at the current stage: the
    /// density (the stage's, else the config's) times the map's driving km.
    pub fn vehicle_count(&self) -> usize {
        let density = self.traffic.config().vehicles_per_km;
        if density <= 0.0 {
            return 0;
        }
        let fp = self.vehicle.footprint();
        let tables = self.world.traffic_tables(fp.half_length_m, fp.half_width_m);
        (density * tables.spawn.driving_km).round() as usize
    }

    /// Dimension of the observation row.
    pub fn obs_dim(&self) -> usize {
        layout::lidar_offset(self.cfg.observation) + self.cfg.lidar.n_bins
    }

    /// Sets the curriculum stage's parameters for episodes from now on
    /// (tolerances apply at once; distances at the next sampled episode).
    pub fn set_stage(&mut self, stage: StageParams) -> Result<()> {
        stage.validate()?;
        self.traffic.set_config(self.cfg.traffic.for_stage(&stage));
        self.cfg.stage = stage;
        Ok(())
    }

    /// Samples an episode at the current stage's distances.
    pub fn sample_episode(&self, seed: u64) -> Result<EpisodeSpec> {
        let w = &*self.world;
        let sampler = crate::episode::EpisodeSampler::with_planner(&w.map, w.planner(), self.cfg.sampler)?;
        sampler.sample_turning(seed, self.cfg.stage.d_min_m, self.cfg.stage.d_max_m, self.cfg.stage.turn_fraction)
    }

    /// Starts `episode` and writes the first observation into `obs`.
    pub fn reset(&mut self, episode: EpisodeSpec, obs: &mut [f32]) -> Result<()> {
        episode.check_map(&self.world.map)?;
        let map = &self.world.map;
        self.stops.clear();
        let wps = &episode.route.waypoints;
        for w in wps.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            let Some((light, stop)) = map.stop_on_lane(a.lane) else { continue };
            let passes = a.s_lane_m < stop.s && (b.lane != a.lane || b.s_lane_m >= stop.s);
            if passes {
                let d = (a.distance_m + (stop.s - a.s_lane_m)).min(b.distance_m);
                if self.stops.last().is_none_or(|l| (l.distance_m - d).abs() > 1e-6) {
                    self.stops.push(RouteStop { distance_m: d, trigger_length_m: stop.trigger_length_m, light: light.id });
                }
            }
        }
        self.vehicle.reset(Vec2::new(episode.start.x, episode.start.y), episode.start.yaw_rad, 0.0)?;
        let st = *self.vehicle.state();
        let proj = episode.route.track(&st.position, 0);
        self.proj = proj;
        self.heading_error_rad = wrap_angle(st.yaw_rad - episode.route.heading_at(proj.s));
        self.curvature = episode.route.curvature_at(proj.s);
        self.remaining_m = episode.route.length_m() - proj.s;
        self.next_stop = self.stops.partition_point(|s| s.distance_m <= self.proj.s);
        self.lane = Some(episode.start_lane);
        self.last_driving_lane = Some(episode.start_lane);
        self.sidewalk_steps = 0;
        self.off_road_steps = 0;
        self.off_route_steps = 0;
        self.off_route_pending = 0;
        self.opposite_steps = 0;
        self.stuck_steps = 0;
        self.red_met = false;
        self.step = 0;
        self.time_s = 0.0;
        self.lane_invasions = 0;
        self.off_route_total = 0;
        self.red_encounters = 0;
        self.red_violations = 0;
        self.sum_abs_lateral = 0.0;
        self.done = None;
        self.collision_kind = None;
        self.collision_ego_fault = false;
        crate::traffic::route_runs(&episode.route, &mut self.route_runs);
        let counts = AgentCounts { vehicles: self.vehicle_count(), pedestrians: self.pedestrian_count() };
        let fp = self.vehicle.footprint();
        let tables = Traffic::needs_tables(self.traffic.config(), counts).then(|| self.world.traffic_tables(fp.half_length_m, fp.half_width_m));
        self.hits.clear();
        map.lanes_at(&st.position, &mut self.hits);
        let on_route = EgoRoute { route: Some(&episode.route), s_m: self.proj.s, runs: &self.route_runs, light: None };
        self.traffic.reset(map, tables, counts, episode.traffic_seed(), &EgoState::new(&fp, st.speed_mps, &self.hits),
                           &on_route);
        self.agent_ahead = self.agent_ahead_now(self.proj.s, fp.half_length_m);
        self.episode = Some(episode);
        self.write_obs(obs)
    }

    /// State of the light at the next stop line and the route distance to
    /// that stop line.
    fn light_ahead(&self) -> Option<(LightState, f64, &RouteStop)> {
        let stop = self.stops.get(self.next_stop)?;
        let ep = self.episode.as_ref()?;
        let light = &self.world.map.lights()[stop.light as usize];
        let ctrl = &self.world.map.controllers()[light.controller as usize];
        let t = self.time_s + ep.light_offsets_s[light.controller as usize];
        Some((ctrl.state(light.group, t), stop.distance_m - self.proj.s, stop))
    }

    /// Advances one step with `action`; writes the new observation and the
    /// step's quantities. Returns the termination reason if the episode ended.
    pub fn step(&mut self, action: Action, obs: &mut [f32], q: &mut [f32]) -> Result<Option<TerminationReason>> {
        debug_assert_eq!(q.len(), N_QUANTITIES);
        let Some(ep) = self.episode.as_ref() else {
            return Err(crate::SimError::episode("step before reset"));
        };
        if self.done.is_some() {
            return Err(crate::SimError::episode("step after the episode ended; reset first"));
        }
        self.vehicle.step(action)?;
        self.step += 1;
        self.time_s += self.cfg.vehicle.dt_s;
        let world = &*self.world;
        let map = &world.map;
        let st = *self.vehicle.state();
        let p = st.position;
        let route = &ep.route;

        // Route progress.
        let prev_s = self.proj.s;
        let proj = route.track(&p, self.proj.segment);
        self.proj = proj;
        let remaining = (route.length_m() - proj.s).max(0.0);
        let progress = self.remaining_m - remaining;
        self.remaining_m = remaining;
        let e_lat = proj.t;
        let heading_error = wrap_angle(st.yaw_rad - route.heading_at(proj.s));
        let curvature = route.curvature_at(proj.s);
        self.heading_error_rad = heading_error;
        self.curvature = curvature;
        let wps = &route.waypoints;
        let seg_wp = &wps[proj.segment.min(wps.len() - 1)];
        let route_lane = map.lane(seg_wp.lane);
        let lane_width = route_lane.width_at(seg_wp.s_lane_m);
        let aim = if self.cfg.waypoint_lookahead_m > 0.0 {
            route.polyline().point_at(proj.s + self.cfg.waypoint_lookahead_m)
        } else {
            let next_wp = &wps[route.next_waypoint(proj.s).min(wps.len() - 1)];
            Vec2::new(next_wp.x, next_wp.y)
        };
        let to_wp = to_local(&aim, &p, st.yaw_rad);
        let wp_angle = to_wp.y.atan2(to_wp.x);

        // What lies under the vehicle centre.
        self.hits.clear();
        map.lanes_at(&p, &mut self.hits);
        let junction = map.junction_at(&p);
        let mut on_driving = junction.is_some();
        let mut on_sidewalk = false;
        let mut on_same_dir = false;
        let mut on_opposite = false;
        // The driving lane whose direction best matches the heading (what
        // `Map::driving_lane_at` picks), from the same hits: (lane, |heading
        // error|, lateral coordinate t, signed heading error vehicle - lane).
        let mut best_lane: Option<(LaneId, f64, f64, f64)> = None;
        for h in &self.hits {
            let lane = map.lane(h.lane);
            match lane.kind {
                LaneType::Driving => {
                    on_driving = true;
                    let err = wrap_angle(st.yaw_rad - lane.centerline.heading_at(h.s));
                    let dh = err.abs();
                    if dh < std::f64::consts::FRAC_PI_2 {
                        on_same_dir = true;
                    } else if lane.junction.is_none() {
                        on_opposite = true;
                    }
                    if best_lane.is_none_or(|b| dh < b.1) {
                        best_lane = Some((h.lane, dh, h.t, err));
                    }
                }
                LaneType::Sidewalk => on_sidewalk = true,
                _ => {}
            }
        }
        // The other road users move after the ego, seeing where it is now.
        let fp = self.vehicle.footprint();
        let light = self.light_ahead().map(|(state, d, _)| (state, d));
        let on_route = EgoRoute { route: Some(route), s_m: proj.s, runs: &self.route_runs, light };
        self.traffic.step(map, self.cfg.vehicle.dt_s, self.time_s, &ep.light_offsets_s,
                          &EgoState::new(&fp, st.speed_mps, &self.hits), &on_route);

        let in_junction = junction.is_some() || route_lane.junction.is_some();
        let sidewalk = on_sidewalk && !on_driving;
        let off_road = !on_driving && !on_sidewalk;
        let opposite = on_opposite && !on_same_dir && junction.is_none();

        // Lane-centred offset and heading error (the camera baselines' reward
        // and E2E's lane departure). On a driving lane: from that lane. Off
        // every lane: projected onto the last driving lane the centre was on,
        // so that the offset keeps growing as the car leaves the road (a
        // foot point past a lane's end counts its Euclidean distance). Only
        // before any lane was seen (not after a reset, which starts on one)
        // would the route's deviation and heading error stand in. Never NaN:
        // every input is finite.
        let (lane_offset, lane_heading_error) = match best_lane {
            Some((l, _, t, err)) => {
                self.last_driving_lane = Some(l);
                (t, err)
            }
            None => match self.last_driving_lane {
                Some(l) => {
                    let lane = map.lane(l);
                    let fr = lane.frame(&p);
                    (fr.t, wrap_angle(st.yaw_rad - lane.centerline.heading_at(fr.s)))
                }
                None => (e_lat, heading_error),
            },
        };

        // Lane invasions: the centre leaving its lane sideways across a
        // painted mark counts once; moving on to a successor does not.
        let mut invasions = 0u32;
        let still_in = self.lane.is_some_and(|l| self.hits.iter().any(|h| h.lane == l));
        if !still_in {
            let new_lane = best_lane.map(|b| b.0);
            match self.lane {
                Some(cur) => {
                    let lane = map.lane(cur);
                    let longitudinal = new_lane.is_some_and(|n| lane.successors.contains(&n) || lane.predecessors.contains(&n));
                    if !longitudinal {
                        let fr = lane.frame(&p);
                        let inside_s = fr.s > 1e-3 && fr.s < lane.length() - 1e-3;
                        if inside_s {
                            let mark = if fr.t > 0.0 { lane.left_mark } else { lane.right_mark };
                            invasions += mark.is_painted() as u32;
                        }
                    }
                }
                None => {
                    if let Some((n, _, t, _)) = best_lane {
                        let lane = map.lane(n);
                        let mark = if t > 0.0 { lane.left_mark } else { lane.right_mark };
                        invasions += mark.is_painted() as u32;
                    }
                }
            }
            self.lane = new_lane;
        }
        self.lane_invasions += invasions;

        // Collision of the footprint with anything tall enough: the scene
        // first, then the agents. A parked vehicle is hit like an obstacle
        // (kind static): it is part of the street, not of the traffic.
        let me = crate::traffic::junction::Obb::new(fp.center, fp.yaw_rad, fp.half_length_m, fp.half_width_m);
        let hits = |bodies: &[crate::traffic::AgentBody]| {
            bodies.iter().any(|b| b.height_m >= self.cfg.collision_min_height_m && b.overlaps_obb(&me))
        };
        let collision_kind = if world
            .scene
            .first_overlap(fp.center, fp.half_length_m, fp.half_width_m, fp.yaw_rad, self.cfg.collision_min_height_m)
            .is_some()
            || hits(self.traffic.parked_bodies())
        {
            Some(CollisionKind::Static)
        } else if hits(self.traffic.moving_bodies()) {
            Some(CollisionKind::Vehicle)
        } else {
            hits(self.traffic.pedestrian_bodies()).then_some(CollisionKind::Pedestrian)
        };
        let ego_fault = match collision_kind {
            None => false,
            Some(CollisionKind::Static) => true,
            Some(_) => {
                let out_of_lane = e_lat.abs() > 0.5 * lane_width;
                let ego_vel = Vec2::new(st.yaw_rad.cos(), st.yaw_rad.sin()) * st.speed_mps;
                let lane_heading = st.yaw_rad - heading_error;
                let mut agents = self.traffic.moving_bodies().iter().chain(self.traffic.pedestrian_bodies());
                agents.any(|b| {
                    b.height_m >= self.cfg.collision_min_height_m
                        && b.overlaps_obb(&me)
                        && ego_caused(p, ego_vel, fp.half_width_m, lane_heading, out_of_lane, b)
                })
            }
        };
        let collision = collision_kind.is_some();
        let ahead = self.agent_ahead_now(proj.s, fp.half_length_m);
        self.agent_ahead = ahead;

        // Traffic light at the next stop line on the route.
        let mut red_violation = false;
        let mut red_encounter = false;
        let mut red_resume = false;
        let mut light_state = None;
        let mut light_distance = -1.0;
        let mut stop_distance = -1.0;
        let mut in_stop_zone = false;
        while let Some(stop) = self.stops.get(self.next_stop).copied() {
            if !(prev_s < stop.distance_m && self.proj.s >= stop.distance_m) {
                break;
            }
            // Crossed this stop line during the step: judge by the state now.
            let (state, _, _) = self.light_ahead().expect("stop exists");
            if state == LightState::Red {
                red_violation = true;
                self.red_violations += 1;
                if !self.red_met {
                    red_encounter = true;
                    self.red_encounters += 1;
                }
            } else if self.red_met && state == LightState::Green {
                // Resuming on green after a red met in the stop zone (the
                // paper's "resuming on green"; crossing on yellow is not a
                // resumption). Whether the car had stopped is the reward's
                // business: it knows its stopping speed.
                red_resume = true;
            }
            self.next_stop += 1;
            self.red_met = false;
        }
        if let Some((state, d_stop, stop)) = self.light_ahead() {
            light_state = Some(state);
            stop_distance = d_stop;
            light_distance = (d_stop - stop.trigger_length_m).max(0.0);
            in_stop_zone = state == LightState::Red && d_stop <= self.cfg.stop_zone_m;
            if in_stop_zone && !self.red_met {
                self.red_met = true;
                red_encounter = true;
                self.red_encounters += 1;
            }
        }

        // Adaptive off-route criterion.
        let dev = e_lat.abs();
        let o = &self.cfg.stage.off_route;
        let k_hat = (12.0 * curvature.abs()).clamp(0.0, 1.0);
        let allowed = 0.5 * lane_width
            + o.margin_m
            + o.curvature_margin_m * k_hat
            + if in_junction { o.junction_margin_m } else { 0.0 };
        let off_route = if dev > o.immediate_lane_widths * lane_width {
            self.off_route_pending = o.patience_steps + 1;
            true
        } else if dev > allowed {
            self.off_route_pending += 1;
            self.off_route_pending > o.patience_steps
        } else {
            self.off_route_pending = 0;
            false
        };

        // Counters.
        let bump = |c: &mut u32, on: bool| *c = if on { *c + 1 } else { 0 };
        bump(&mut self.sidewalk_steps, sidewalk);
        bump(&mut self.off_road_steps, off_road);
        bump(&mut self.off_route_steps, off_route);
        bump(&mut self.opposite_steps, opposite);
        // Waiting at a red light inside the stop zone is not being stuck, nor
        // is waiting for another road user: a stopped agent just ahead on the
        // route, or a junction zone another holds just ahead.
        let queued = ahead.is_some_and(|(gap, v)| gap <= self.cfg.queue_gap_m && v < self.cfg.stuck_speed_mps)
            || self.traffic.ego_zone_wait_m(proj.s).is_some_and(|d| (-0.5..=self.cfg.queue_gap_m).contains(&d));
        bump(&mut self.stuck_steps, st.speed_mps < self.cfg.stuck_speed_mps && !in_stop_zone && !queued);
        self.off_route_total += off_route as u32;
        self.sum_abs_lateral += dev;

        let last = wps.last().expect("route has waypoints");
        let goal_reached = (p - Vec2::new(last.x, last.y)).norm() <= self.cfg.goal_radius_m;

        let counters = Counters {
            sidewalk: self.sidewalk_steps,
            off_road: self.off_road_steps,
            off_route: self.off_route_steps,
            opposite_lane: self.opposite_steps,
            stuck: self.stuck_steps,
            red_lights: self.red_violations,
            steps: self.step,
        };
        let now = Snapshot { lane_offset_m: lane_offset, speed_mps: st.speed_mps };
        let reason = termination::check(&self.cfg, goal_reached, collision, &counters, &now);
        self.done = reason;
        if reason == Some(TerminationReason::Collision) {
            self.collision_kind = collision_kind;
            self.collision_ego_fault = ego_fault;
        }

        let a = st.applied;
        q[Q::Speed as usize] = st.speed_mps as f32;
        q[Q::Steer as usize] = a.steer;
        q[Q::Throttle as usize] = a.throttle;
        q[Q::Brake as usize] = a.brake;
        q[Q::SteerAngle as usize] = st.steer_rad as f32;
        q[Q::Accel as usize] = st.accel_mps2 as f32;
        q[Q::Collision as usize] = collision as u8 as f32;
        q[Q::LaneInvasions as usize] = invasions as f32;
        q[Q::Sidewalk as usize] = sidewalk as u8 as f32;
        q[Q::OffRoad as usize] = off_road as u8 as f32;
        q[Q::OffRoute as usize] = off_route as u8 as f32;
        q[Q::OppositeLane as usize] = opposite as u8 as f32;
        q[Q::SidewalkSteps as usize] = self.sidewalk_steps as f32;
        q[Q::OffRoadSteps as usize] = self.off_road_steps as f32;
        q[Q::OffRouteSteps as usize] = self.off_route_steps as f32;
        q[Q::OppositeLaneSteps as usize] = self.opposite_steps as f32;
        q[Q::StuckSteps as usize] = self.stuck_steps as f32;
        q[Q::LightState as usize] = light_code(light_state);
        q[Q::LightDistance as usize] = light_distance as f32;
        q[Q::StopLineDistance as usize] = stop_distance as f32;
        q[Q::InStopZone as usize] = in_stop_zone as u8 as f32;
        q[Q::RedViolation as usize] = red_violation as u8 as f32;
        q[Q::RedEncounter as usize] = red_encounter as u8 as f32;
        q[Q::RedResume as usize] = red_resume as u8 as f32;
        q[Q::RouteRemaining as usize] = remaining as f32;
        q[Q::Progress as usize] = progress as f32;
        q[Q::RouteInitial as usize] = route.length_m() as f32;
        q[Q::LateralDeviation as usize] = e_lat as f32;
        q[Q::HeadingError as usize] = heading_error as f32;
        q[Q::RouteAlignment as usize] = heading_error.cos() as f32;
        q[Q::WaypointAngle as usize] = wp_angle as f32;
        q[Q::Curvature as usize] = curvature as f32;
        q[Q::LaneWidth as usize] = lane_width as f32;
        q[Q::InJunction as usize] = in_junction as u8 as f32;
        q[Q::GoalReached as usize] = goal_reached as u8 as f32;
        q[Q::LaneOffset as usize] = lane_offset as f32;
        q[Q::LaneHeadingError as usize] = lane_heading_error as f32;
        q[Q::CollisionKind as usize] = collision_kind.map_or(0.0, |k| k as u8 as f32);
        let (d_ahead, closing, ttc) = match ahead {
            None => (-1.0, 0.0, -1.0),
            Some((gap, v_agent)) => {
                let closing = st.speed_mps - v_agent;
                let ttc = if gap <= 0.0 { 0.0 } else if closing > 0.0 { gap / closing } else { -1.0 };
                (gap.max(0.0), closing, ttc)
            }
        };
        q[Q::AgentAheadDistance as usize] = d_ahead as f32;
        q[Q::AgentClosingSpeed as usize] = closing as f32;
        q[Q::TimeToCollision as usize] = ttc as f32;
        q[Q::EpisodeStep as usize] = self.step as f32;

        self.write_obs(obs)?;
        Ok(reason)
    }

    /// The summary of the episode that just ended (None while it runs).
    pub fn summary(&self) -> Option<EpisodeSummary> {
        let reason = self.done?;
        let ep = self.episode.as_ref()?;
        let d0 = ep.route.length_m();
        Some(EpisodeSummary {
            seed: ep.seed,
            reason,
            steps: self.step,
            success: reason == TerminationReason::Goal,
            collision: reason == TerminationReason::Collision,
            collision_kind: self.collision_kind,
            collision_ego_fault: self.collision_ego_fault,
            d0_m: d0,
            d_final_m: self.remaining_m,
            route_completion: if d0 > 0.0 { (1.0 - self.remaining_m / d0).clamp(0.0, 1.0) } else { 1.0 },
            mean_lateral_m: if self.step > 0 { self.sum_abs_lateral / self.step as f64 } else { 0.0 },
            lane_invasions: self.lane_invasions,
            off_route_steps: self.off_route_total,
            red_encounters: self.red_encounters,
            red_violations: self.red_violations,
        })
    }

    /// Writes the observation of the current state (layout in [`crate::layout`]).
    fn write_obs(&mut self, obs: &mut [f32]) -> Result<()> {
        let dim = self.obs_dim();
        if obs.len() != dim {
            return Err(crate::SimError::input(format!("observation buffer has {} values, expected {dim}", obs.len())));
        }
        let ep = self.episode.as_ref().expect("episode set before writing observations");
        let st = *self.vehicle.state();
        let p = st.position;
        let route = &ep.route;
        let wps = &route.waypoints;
        let clip = |v: f64, lo: f64, hi: f64| v.clamp(lo, hi) as f32;

        obs[off::SPEED] = clip(st.speed_mps / scale::SPEED_MPS, 0.0, 3.0);
        obs[off::STEER] = st.applied.steer;
        obs[off::THROTTLE] = st.applied.throttle;
        obs[off::BRAKE] = st.applied.brake;

        let first = route.next_waypoint(self.proj.s);
        for k in 0..N_WAYPOINTS {
            let w = &wps[(first + k).min(wps.len() - 1)];
            let l = to_local(&Vec2::new(w.x, w.y), &p, st.yaw_rad);
            obs[off::WAYPOINTS + 2 * k] = clip(l.x / scale::WAYPOINT_M, -3.0, 3.0);
            obs[off::WAYPOINTS + 2 * k + 1] = clip(l.y / scale::WAYPOINT_M, -3.0, 3.0);
        }
        let proj = self.proj;
        obs[off::LATERAL] = clip(proj.t / scale::LATERAL_M, -3.0, 3.0);
        let last = wps.last().expect("route has waypoints");
        let g = to_local(&Vec2::new(last.x, last.y), &p, st.yaw_rad);
        obs[off::GOAL_X] = clip(g.x / scale::GOAL_M, -2.0, 2.0);
        obs[off::GOAL_Y] = clip(g.y / scale::GOAL_M, -2.0, 2.0);
        obs[off::GOAL_DIST] = clip(self.remaining_m / scale::GOAL_M, 0.0, 2.0);
        obs[off::ALIGN] = self.heading_error_rad.cos() as f32;
        obs[off::CURV] = clip(self.curvature * scale::CURVATURE_M, -1.0, 1.0);

        let (mut red, mut yellow, mut green, mut dist, mut zone) = (0.0, 0.0, 0.0, 1.0, 0.0);
        if let Some((state, d_stop, stop)) = self.light_ahead() {
            let d_trig = (d_stop - stop.trigger_length_m).max(0.0);
            if d_trig <= scale::LIGHT_M {
                match state {
                    LightState::Red => red = 1.0,
                    LightState::Yellow => yellow = 1.0,
                    LightState::Green => green = 1.0,
                }
                dist = (d_trig / scale::LIGHT_M) as f32;
            }
            if state == LightState::Red && d_stop <= self.cfg.stop_zone_m {
                zone = 1.0;
            }
        }
        obs[off::RED] = red;
        obs[off::YELLOW] = yellow;
        obs[off::GREEN] = green;
        obs[off::LIGHT_DIST] = dist;
        obs[off::STOP_ZONE] = zone;
        if self.cfg.observation.stop_line_distance {
            obs[off::STOP_LINE] = match self.light_ahead() {
                Some((_, d_stop, _)) => clip(d_stop / scale::LIGHT_M, 0.0, 1.0),
                None => 1.0,
            };
        }

        if self.cfg.lidar.n_bins > 0 {
            let fp_yaw = st.yaw_rad;
            let lidar_off = layout::lidar_offset(self.cfg.observation);
            self.lidar.scan_with_agents(&self.world.scene, self.traffic.bodies(), p, fp_yaw, &mut obs[lidar_off..])?;
        }
        Ok(())
    }

    /// Episode time, seconds.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The LiDAR histogram at the ego's pose now against the static scene
    /// alone: what the observation's LiDAR bins would read with no other
    /// road user in the world (an analysis of what the agents change in a
    /// policy's input; `lidar.n_bins` values into `out`).
    pub fn static_lidar(&mut self, out: &mut [f32]) -> Result<()> {
        let n = self.cfg.lidar.n_bins;
        if out.len() != n {
            return Err(crate::SimError::input(format!("static LiDAR buffer has {} values, expected {n}", out.len())));
        }
        if n == 0 {
            return Ok(());
        }
        let st = *self.vehicle.state();
        self.lidar.scan(&self.world.scene, st.position, st.yaw_rad, out)
    }

    /// State of every traffic light of the map at the current time.
    pub fn light_states(&self) -> Vec<LightState> {
        let map = &self.world.map;
        let offsets = self.episode.as_ref().map(|e| e.light_offsets_s.as_slice()).unwrap_or(&[]);
        map.lights()
            .iter()
            .map(|l| {
                let c = &map.controllers()[l.controller as usize];
                let t = self.time_s + offsets.get(l.controller as usize).copied().unwrap_or(0.0);
                c.state(l.group, t)
            })
            .collect()
    }

    /// Privileged view for the reference autopilot.
    pub fn autopilot_view(&self) -> Option<crate::agents::AutopilotView<'_>> {
        let ep = self.episode.as_ref()?;
        let light = self.light_ahead().map(|(s, d, _)| (s, d));
        Some(crate::agents::AutopilotView {
            route: &ep.route,
            map: &self.world.map,
            s_m: self.proj.s,
            vehicle: &self.vehicle,
            light,
            agent_ahead: self.agent_ahead,
            zone_wait_m: self.traffic.ego_zone_wait_m(self.proj.s),
            vehicles: self.traffic.moving_bodies(),
            pedestrians: self.traffic.pedestrian_bodies(),
        })
    }
}

#[cfg(test)]
mod tests;
