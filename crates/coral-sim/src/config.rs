//! Typed environment configuration, with units in every name. Deserialized
//! from JSON with unknown keys rejected, so a typo is an error rather than a
//! silently ignored setting.

use serde::{Deserialize, Serialize};

use crate::camera::CameraConfig;
use crate::episode::SamplerConfig;
use crate::error::{Result, SimError};
use crate::lidar::LidarConfig;
use crate::layout::ObsOptions;
use crate::traffic::TrafficConfig;
use crate::vehicle::VehicleParams;

/// How episodes end: the paper's training criteria (stage tolerances) or its
/// fixed evaluation criteria.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Train,
    Eval,
}

/// Consecutive-step tolerances before a violation ends a training episode;
/// `None` = criterion inactive (the paper's termination table, "-").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tolerances {
    pub sidewalk_steps: Option<u32>,
    pub off_road_steps: Option<u32>,
    pub off_route_steps: Option<u32>,
    pub opposite_lane_steps: Option<u32>,
    pub stuck_steps: Option<u32>,
    /// Red lights run in the episode before it ends (1 = the first). Not in
    /// the paper's table (inactive there and in `configs/coral.toml`); a
    /// tuned config turns it on from Stage 2 (`train.red_light_end`). A
    /// count, not consecutive steps; absent from a stage table = `None`.
    #[serde(default)]
    pub red_lights: Option<u32>,
}

impl Tolerances {
    /// No criterion active.
    pub const NONE: Tolerances = Tolerances {
        sidewalk_steps: None,
        off_road_steps: None,
        off_route_steps: None,
        opposite_lane_steps: None,
        stuck_steps: None,
        red_lights: None,
    };
}

/// The adaptive off-route criterion: the allowed deviation grows with lane
/// width, curvature and junctions; moderate excess counts after a patience,
/// beyond `immediate_lane_widths` lane widths at once.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OffRouteParams {
    /// Allowance beyond half the lane width, m.
    pub margin_m: f64,
    /// Extra allowance on the tightest curves (scaled by clip(12 |kappa|, 0, 1)), m.
    pub curvature_margin_m: f64,
    /// Extra allowance inside junctions, m.
    pub junction_margin_m: f64,
    /// Steps a moderate deviation may last before it counts as off route.
    pub patience_steps: u32,
    /// Deviation (in lane widths) that counts at once.
    pub immediate_lane_widths: f64,
}

/// What a curriculum stage sets in the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageParams {
    pub d_min_m: f64,
    pub d_max_m: f64,
    pub tolerances: Tolerances,
    pub off_route: OffRouteParams,
    /// Optional traffic densities for this stage's episodes, each
    /// overriding the `traffic` table's key of the same name (a
    /// traffic-density curriculum, CuRLA's); see
    /// [`crate::traffic::TrafficConfig::for_stage`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles_per_km: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parked_per_km: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stalled_probability: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pedestrians_per_km: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jaywalk_per_min: Option<f64>,
    /// Fraction of this stage's episodes whose route must take a turn (see
    /// [`crate::episode::EpisodeSampler::sample_turning`]); 0, the default,
    /// keeps the map's own mix of routes (mostly straight on CARLA's Town05).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub turn_fraction: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Default for StageParams {
    /// A neutral setting (100-150 m, no training terminations); the paper's
    /// per-stage values come from `configs/`, not from code.
    fn default() -> Self {
        StageParams {
            d_min_m: 100.0,
            d_max_m: 150.0,
            tolerances: Tolerances::NONE,
            off_route: OffRouteParams {
                margin_m: 1.0,
                curvature_margin_m: 1.0,
                junction_margin_m: 1.0,
                patience_steps: 10,
                immediate_lane_widths: 1.5,
            },
            vehicles_per_km: None,
            parked_per_km: None,
            stalled_probability: None,
            pedestrians_per_km: None,
            jaywalk_per_min: None,
            turn_fraction: 0.0,
        }
    }
}

impl StageParams {
    pub fn validate(&self) -> Result<()> {
        let d = |field: &str, v: f64| -> Result<()> {
            if !v.is_finite() || v < 0.0 {
                return Err(SimError::config(field, v, "must be finite and >= 0"));
            }
            Ok(())
        };
        if !(0.0..=1.0).contains(&self.turn_fraction) {
            return Err(SimError::config("stage.turn_fraction", self.turn_fraction, "must be in [0, 1]"));
        }
        d("stage.d_min_m", self.d_min_m)?;
        d("stage.d_max_m", self.d_max_m)?;
        if self.d_max_m <= 0.0 || self.d_min_m > self.d_max_m {
            return Err(SimError::config(
                "stage.d_max_m",
                self.d_max_m,
                format!("must be > 0 and >= d_min_m ({})", self.d_min_m),
            ));
        }
        // A tolerance of 0 would end every training episode on its first step.
        let t = &self.tolerances;
        for (field, tol) in [
            ("stage.tolerances.sidewalk_steps", t.sidewalk_steps),
            ("stage.tolerances.off_road_steps", t.off_road_steps),
            ("stage.tolerances.off_route_steps", t.off_route_steps),
            ("stage.tolerances.opposite_lane_steps", t.opposite_lane_steps),
            ("stage.tolerances.stuck_steps", t.stuck_steps),
            ("stage.tolerances.red_lights", t.red_lights),
        ] {
            if tol == Some(0) {
                return Err(SimError::config(field, 0, "must be >= 1 (leave it out to turn the criterion off)"));
            }
        }
        let o = &self.off_route;
        d("stage.off_route.margin_m", o.margin_m)?;
        d("stage.off_route.curvature_margin_m", o.curvature_margin_m)?;
        d("stage.off_route.junction_margin_m", o.junction_margin_m)?;
        if !(o.immediate_lane_widths.is_finite() && o.immediate_lane_widths > 0.0) {
            return Err(SimError::config("stage.off_route.immediate_lane_widths", o.immediate_lane_widths, "must be > 0"));
        }
        // Keys left out read as the (valid) defaults, so only the stage's own
        // values can fail, under their `stage.` names.
        crate::traffic::TrafficConfig::default().for_stage(self).check_densities("stage")
    }

    /// Whether the stage sets any traffic density of its own.
    pub fn sets_traffic(&self) -> bool {
        self.vehicles_per_km.is_some()
            || self.parked_per_km.is_some()
            || self.stalled_probability.is_some()
            || self.pedestrians_per_km.is_some()
            || self.jaywalk_per_min.is_some()
    }
}

/// Longest accepted `waypoint_lookahead_m`: the observation's waypoints
/// span 20 m; much beyond that the angle describes a later curve.
pub const MAX_WAYPOINT_LOOKAHEAD_M: f64 = 50.0;

/// Everything one environment needs besides its world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    pub mode: Mode,
    pub stage: StageParams,
    /// Episode step limit (truncation), steps at 20 Hz.
    pub max_steps: u32,
    /// Goal reached within this distance of the final waypoint, m.
    pub goal_radius_m: f64,
    /// Red-light stop zone before a stop line, m.
    pub stop_zone_m: f64,
    /// Below this speed the vehicle counts as stuck, m/s.
    pub stuck_speed_mps: f64,
    /// Evaluation-mode stuck termination, steps.
    pub eval_stuck_steps: u32,
    /// The stuck counter does not count while the ego waits for another road
    /// user: a stopped agent (below `stuck_speed_mps`) ahead on the route
    /// within this bumper gap, or a junction zone held by another that
    /// starts within this route distance (the traffic's reservation), m.
    /// Like waiting at a red light in the stop zone. Without traffic there is
    /// neither, so the paper's protocol is unchanged.
    pub queue_gap_m: f64,
    /// Obstacles lower than this do not collide (curbs are 0.15 m: the car
    /// mounts them, as in CARLA), m.
    pub collision_min_height_m: f64,
    /// Optional: end the episode once |lane_offset| (the vehicle centre's
    /// distance from its lane's centreline, see `Q::LaneOffset`) exceeds
    /// this, m. Off (None) for CORAL; the E2E PPO baseline's environment
    /// sets it. Applies in both modes, like goal and collision.
    pub lane_departure_m: Option<f64>,
    /// Optional: end the episode once the speed exceeds this, m/s. Off for
    /// CORAL; set by the E2E PPO baseline. Applies in both modes.
    pub overspeed_mps: Option<f64>,
    /// Optional: end the episode (as stuck) once the vehicle has stayed
    /// below `stuck_speed_mps` for this many consecutive steps, in both modes
    /// and every stage. Off for CORAL; the CuRLA-inspired baseline sets it
    /// (its original ends an episode after 5 s below 1 km/h).
    pub stopped_steps: Option<u32>,
    pub vehicle: VehicleParams,
    pub lidar: LidarConfig,
    pub sampler: SamplerConfig,
    /// Semantic front camera (off by default).
    pub camera: CameraConfig,
    /// Other vehicles (none by default: the paper's static world).
    pub traffic: TrafficConfig,
    /// Observation values beyond the paper's (none by default).
    pub observation: ObsOptions,
    /// The `waypoint_angle` quantity (the reward's "angle to the next
    /// waypoint") measures the route point this far ahead of the vehicle's
    /// projection, m; 0 (the default, the paper) takes the next 2 m
    /// waypoint, whose angle swings towards 90 degrees as the car passes it.
    pub waypoint_lookahead_m: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            mode: Mode::Train,
            stage: StageParams::default(),
            max_steps: 5000,
            goal_radius_m: 3.0,
            stop_zone_m: 20.0,
            stuck_speed_mps: 0.15,
            eval_stuck_steps: 600,
            queue_gap_m: 8.0,
            collision_min_height_m: 0.3,
            lane_departure_m: None,
            overspeed_mps: None,
            stopped_steps: None,
            vehicle: VehicleParams::default(),
            lidar: LidarConfig::default(),
            sampler: SamplerConfig::default(),
            camera: CameraConfig::default(),
            traffic: TrafficConfig::default(),
            observation: ObsOptions::default(),
            waypoint_lookahead_m: 0.0,
        }
    }
}

impl EnvConfig {
    pub fn from_json(s: &str) -> Result<EnvConfig> {
        let c: EnvConfig = serde_json::from_str(s)
            .map_err(|e| SimError::Json { context: "environment config".into(), source: e })?;
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        self.stage.validate()?;
        self.vehicle.validate()?;
        self.lidar.validate()?;
        self.camera.validate()?;
        self.traffic.validate()?;
        if self.max_steps == 0 {
            return Err(SimError::config("max_steps", 0, "must be >= 1"));
        }
        for (f, v) in [
            ("goal_radius_m", self.goal_radius_m),
            ("stop_zone_m", self.stop_zone_m),
            ("stuck_speed_mps", self.stuck_speed_mps),
            ("collision_min_height_m", self.collision_min_height_m),
            ("queue_gap_m", self.queue_gap_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::config(f, v, "must be finite and > 0"));
            }
        }
        if !(self.waypoint_lookahead_m.is_finite() && (0.0..=MAX_WAYPOINT_LOOKAHEAD_M).contains(&self.waypoint_lookahead_m)) {
            return Err(SimError::config(
                "waypoint_lookahead_m",
                self.waypoint_lookahead_m,
                format!("must be in [0, {MAX_WAYPOINT_LOOKAHEAD_M}] m"),
            ));
        }
        if self.eval_stuck_steps == 0 {
            return Err(SimError::config("eval_stuck_steps", 0, "must be >= 1"));
        }
        if self.stopped_steps == Some(0) {
            return Err(SimError::config("stopped_steps", 0, "must be >= 1 (or absent: criterion off)"));
        }
        for (f, v) in [("lane_departure_m", self.lane_departure_m), ("overspeed_mps", self.overspeed_mps)] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    return Err(SimError::config(f, v, "must be finite and > 0 (or absent: criterion off)"));
                }
            }
        }
        Ok(())
    }
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum TerminationReason {
    Goal = 1,
    Collision = 2,
    Sidewalk = 3,
    OffRoad = 4,
    OffRoute = 5,
    OppositeLane = 6,
    Stuck = 7,
    /// Step limit reached: a truncation, not a terminal state.
    Timeout = 8,
    /// |lane offset| beyond `EnvConfig::lane_departure_m` (optional criterion).
    LaneDeparture = 9,
    /// Speed beyond `EnvConfig::overspeed_mps` (optional criterion).
    Overspeed = 10,
    /// The stage's `Tolerances::red_lights`-th red light run (training only).
    RedLight = 11,
}

impl TerminationReason {
    pub const ALL: [TerminationReason; 11] = [
        TerminationReason::Goal,
        TerminationReason::Collision,
        TerminationReason::Sidewalk,
        TerminationReason::OffRoad,
        TerminationReason::OffRoute,
        TerminationReason::OppositeLane,
        TerminationReason::Stuck,
        TerminationReason::Timeout,
        TerminationReason::LaneDeparture,
        TerminationReason::Overspeed,
        TerminationReason::RedLight,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TerminationReason::Goal => "goal",
            TerminationReason::Collision => "collision",
            TerminationReason::Sidewalk => "sidewalk",
            TerminationReason::OffRoad => "off_road",
            TerminationReason::OffRoute => "off_route",
            TerminationReason::OppositeLane => "opposite_lane",
            TerminationReason::Stuck => "stuck",
            TerminationReason::Timeout => "timeout",
            TerminationReason::LaneDeparture => "lane_departure",
            TerminationReason::Overspeed => "overspeed",
            TerminationReason::RedLight => "red_light",
        }
    }

    pub fn is_truncation(self) -> bool {
        self == TerminationReason::Timeout
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_are_rejected() {
        let e = EnvConfig::from_json(r#"{"max_stepz": 10}"#).unwrap_err().to_string();
        assert!(e.contains("max_stepz"), "{e}");
        let c = EnvConfig::from_json(r#"{"max_steps": 10, "mode": "eval"}"#).unwrap();
        assert_eq!(c.max_steps, 10);
        assert_eq!(c.mode, Mode::Eval);
    }

    #[test]
    fn bad_values_name_the_field() {
        let mut c = EnvConfig::default();
        c.stage.d_min_m = 50.0;
        c.stage.d_max_m = 20.0;
        assert!(c.validate().unwrap_err().to_string().contains("stage.d_max_m"));
        let mut c = EnvConfig::default();
        c.stage.d_min_m = -1.0;
        assert!(c.validate().unwrap_err().to_string().contains("stage.d_min_m"));
        let mut c = EnvConfig::default();
        c.stage.tolerances.red_lights = Some(0);
        assert!(c.validate().unwrap_err().to_string().contains("stage.tolerances.red_lights"));
        let mut c = EnvConfig::default();
        c.stage.tolerances.stuck_steps = Some(0);
        assert!(c.validate().unwrap_err().to_string().contains("stage.tolerances.stuck_steps"));
        let c = EnvConfig { goal_radius_m: f64::NAN, ..Default::default() };
        assert!(c.validate().unwrap_err().to_string().contains("goal_radius_m"));
    }

    #[test]
    fn optional_criteria_default_off_parse_and_validate() {
        let d = EnvConfig::default();
        assert_eq!((d.lane_departure_m, d.overspeed_mps), (None, None));
        let c = EnvConfig::from_json(r#"{"lane_departure_m": 3.0, "overspeed_mps": 10.0}"#).unwrap();
        assert_eq!((c.lane_departure_m, c.overspeed_mps), (Some(3.0), Some(10.0)));
        let c = EnvConfig::from_json(r#"{"lane_departure_m": null}"#).unwrap();
        assert_eq!(c.lane_departure_m, None);
        for (json, field) in [
            (r#"{"lane_departure_m": 0.0}"#, "lane_departure_m"),
            (r#"{"lane_departure_m": -1.0}"#, "lane_departure_m"),
            (r#"{"overspeed_mps": 0.0}"#, "overspeed_mps"),
        ] {
            let e = EnvConfig::from_json(json).unwrap_err().to_string();
            assert!(e.contains(field), "{json}: {e}");
        }
        let c = EnvConfig { overspeed_mps: Some(f64::INFINITY), ..Default::default() };
        assert!(c.validate().unwrap_err().to_string().contains("overspeed_mps"));
    }

    #[test]
    fn vehicle_model_defaults_to_dynamic_and_kinematic_is_the_original_car() {
        use crate::vehicle::{VehicleModel, VehicleParams};
        assert_eq!(EnvConfig::default().vehicle.model, VehicleModel::Dynamic);
        let c = EnvConfig::from_json(r#"{"vehicle": {"model": "kinematic"}}"#).unwrap();
        assert_eq!(c.vehicle, VehicleParams::kinematic());
        let c = EnvConfig::from_json(r#"{"vehicle": {"mu": 0.5}}"#).unwrap();
        assert_eq!(c.vehicle, VehicleParams { mu: 0.5, ..VehicleParams::dynamic() });
        let e = EnvConfig::from_json(r#"{"vehicle": {"muu": 0.5}}"#).unwrap_err().to_string();
        assert!(e.contains("muu"), "{e}");
        let e = EnvConfig::from_json(r#"{"vehicle": {"mu": -0.5}}"#).unwrap_err().to_string();
        assert!(e.contains("mu") && e.contains("-0.5"), "{e}");
        let e = EnvConfig::from_json(r#"{"vehicle": {"blend_speed_low_mps": 6.0}}"#).unwrap_err().to_string();
        assert!(e.contains("blend_speed_high_mps"), "{e}");
        // A serialized config (what Python's default_config() returns) reads back unchanged.
        let c = EnvConfig::default();
        assert_eq!(EnvConfig::from_json(&serde_json::to_string(&c).unwrap()).unwrap(), c);
    }

    #[test]
    fn reason_codes_and_names_are_unique() {
        let mut codes: Vec<u8> = TerminationReason::ALL.iter().map(|r| *r as u8).collect();
        let mut names: Vec<&str> = TerminationReason::ALL.iter().map(|r| r.name()).collect();
        assert_eq!(codes, (1..=11).collect::<Vec<u8>>(), "codes are 1.. in order, 0 is 'none'");
        codes.dedup();
        names.sort();
        names.dedup();
        assert_eq!((codes.len(), names.len()), (11, 11));
        assert_eq!(TerminationReason::RedLight.name(), "red_light");
        assert_eq!(TerminationReason::LaneDeparture.name(), "lane_departure");
        assert_eq!(TerminationReason::Overspeed.name(), "overspeed");
        assert!(!TerminationReason::Overspeed.is_truncation() && !TerminationReason::LaneDeparture.is_truncation());
    }
}
