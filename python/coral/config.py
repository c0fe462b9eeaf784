"""Typed training configuration, read from TOML (``configs/coral.toml``).

Every section is a frozen dataclass; loading rejects unknown keys, missing
keys and values of the wrong type, naming the file and the dotted key.
The simulator's per-stage settings (``[[stage]]``) pass through as the JSON
the Rust side validates.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coral._sim import ConfigError

N_STAGES = 5

#: The configurations shipped inside the package (``coral/configs``; the
#: repository's top-level ``configs`` links there), so an installed wheel
#: has them too.
CONFIG_DIR = Path(str(importlib.resources.files("coral").joinpath("configs")))

#: The paper-faithful configuration.
DEFAULT_CONFIG = CONFIG_DIR / "coral.toml"


@dataclass(frozen=True)
class Curriculum:
    stage_starts: list[int]
    budget_steps: int
    reward_schedule: bool
    distance_schedule: bool
    #: A traffic-density curriculum: per stage, the fraction of the
    #: ``[traffic]`` table's vehicle, parked, stall and pedestrian densities
    #: its episodes get (a stage's own density keys win). All 1: every stage
    #: the table's traffic.
    traffic_scale: list[float] = field(default_factory=lambda: [1.0] * N_STAGES)
    #: Per stage, the fraction of training episodes whose route must take a
    #: turn (the simulator's ``stage.turn_fraction``). All 0: the map's own
    #: mix (the paper). Stage evaluations and ``coral eval`` keep the map's mix.
    turn_fraction: list[float] = field(default_factory=lambda: [0.0] * N_STAGES)


@dataclass(frozen=True)
class Ppo:
    learning_rate: float
    n_steps: int
    batch_size: int
    n_epochs: int
    gamma: float
    gae_lambda: float
    clip_range: float
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    normalize_obs: bool
    normalize_reward: bool
    #: Initial log standard deviation of the Gaussian policy.
    log_std_init: float
    #: The policy's action distribution (:data:`ACTION_DISTS`); runs
    #: recorded before the key used SB3's Gaussian.
    action_dist: str = "gaussian"
    #: What the policy acts on (:data:`ACTION_SPACE_NAMES`,
    #: :mod:`coral.envs.actions`); the paper's three actions before the key.
    action_space: str = "steer_throttle_brake"
    #: VecNormalize's clip of the normalized reward (SB3's default 10;
    #: ``inf``: no clip).
    clip_reward: float = 10.0
    #: Weight of the exploration prior (:mod:`coral.training.exploration`;
    #: 0: off, the paper) and the seconds before a bad episode end it covers.
    exploration_prior: float = 0.0
    exploration_prior_s: float = 5.0
    #: The squashed Gaussian's bound on its mean and samples before the tanh
    #: (:class:`coral.systems.distributions.BoundedSquashedGaussian`; 6,
    #: its bound before the key); only ``squashed_gaussian`` reads it.
    squash_bound: float = 6.0
    #: SB3's ``target_kl``: an update's epochs stop once the approximate KL
    #: divergence from the rollout's policy passes 1.5 x this (``inf``: no
    #: limit, SB3's default and the paper's).
    target_kl: float = math.inf


@dataclass(frozen=True)
class PolicyNet:
    telemetry_dim: int
    route_dim: int
    rules_dim: int
    lidar_dim: int
    fusion: list[int]
    actor: list[int]
    critic: list[int]
    activation: str


@dataclass(frozen=True)
class Mission:
    progress_norm_m: float
    progress_min_speed_mps: float
    idle_speed_mps: float
    idle_patience_steps: list[int]
    idle_saturation_steps: int
    warmup_steps: int
    warmup_stages: list[int]


@dataclass(frozen=True)
class RouteTerms:
    beta: list[float]
    lambda_heading: float
    #: The beta_2 term's "angle to the next waypoint" aims at the route point
    #: this far ahead (m; 0 = the next 2 m waypoint, the paper): the next
    #: waypoint's angle swings towards 90 degrees as the car passes it.
    waypoint_lookahead_m: float = 0.0
    #: The route term's positive part is paid in full from this speed on and
    #: in proportion to the speed below it (m/s; 0 = always in full, the
    #: paper), except in a red light's stop zone: the paper pays a car that
    #: stands aligned on the route as much as one that drives it.
    full_pay_speed_mps: float = 0.0
    #: The path part's lateral cost inside the lane is (|e_lat| / half the
    #: lane width) to this power, linear beyond the lane's edge (1 = linear
    #: everywhere, the paper): below 1 it grows faster near the centreline,
    #: where the linear cost of a steady 0.5 m offset is 0.11 per step.
    lateral_exponent: float = 1.0


@dataclass(frozen=True)
class Safety:
    v_min_mps: float
    v_base_mps: list[float]
    curvature_gain_m: float
    overspeed_factor: float
    overspeed_weight: float
    steer_speed_threshold_mps: float
    steer_speed_weight: float
    #: Braking profile towards a red light's stop line (m/s^2; 0 = none, the
    #: paper): inside the stop zone the target speed is at most
    #: sqrt(2 a d) at d metres from the line.
    red_stop_decel_mps2: float
    #: Braking profile behind the agent ahead on the route (m/s^2; 0 = none,
    #: the paper): the target speed is at most sqrt(v_l^2 + 2 a (d - gap)),
    #: the speed from which braking at a meets the agent's speed v_l with
    #: ``follow_gap_m`` to spare, d the bumper gap (m).
    follow_decel_mps2: float = 0.0
    #: The gap that braking profile keeps to the agent ahead, m.
    follow_gap_m: float = 2.0


@dataclass(frozen=True)
class Smoothness:
    alpha_action: float
    alpha_steer: float
    alpha_throttle_brake: float
    throttle_threshold: float
    brake_threshold: float


@dataclass(frozen=True)
class Rules:
    red_violation: float
    stop_bonus: float
    stop_speed_mps: float
    resume_bonus: float
    ramp_fraction_of_stage2: float


@dataclass(frozen=True)
class Terminal:
    goal_base: float
    goal_min_scale: float
    goal_distance_m: float
    goal_stage_gain: float
    crash: float
    timeout: float
    #: On the speed-limit episode end (``train.overspeed_end_mps``), when on.
    overspeed: float
    #: On the red-light episode end (``train.red_light_end``), when on.
    red_light: float
    #: On a stuck episode end (the stage tolerances' stuck criterion, or
    #: ``train.stuck_end_steps``); 0 = the paper's, which lists none.
    stuck: float = 0.0
    #: On an episode end by a stage tolerance (sidewalk, off-road, off-route,
    #: opposite-lane steps) or the optional lane-departure criterion; 0 = the
    #: paper's, which lists none.
    tolerance: float = 0.0


@dataclass(frozen=True)
class Reward:
    weights: list[list[float]]
    step_clip: float
    mission: Mission
    route: RouteTerms
    safety: Safety
    smoothness: Smoothness
    rules: Rules
    terminal: Terminal


@dataclass(frozen=True)
class Train:
    total_steps: int
    n_envs: int
    episode_step_limit: int
    lidar_bins: int
    stage_eval_episodes: int
    checkpoint_every_steps: int
    sim_threads: int
    #: CORAL's episodes end above this speed (m/s; 0 = never, the paper).
    overspeed_end_mps: float
    #: CORAL's vehicle cannot exceed this speed (m/s; 0 = the simulator's
    #: vehicle as it is, the paper).
    speed_governor_mps: float
    #: CORAL's training episodes end on a red light run, from the first stage
    #: whose rule-compliance weight is positive (false = never, the paper).
    red_light_end: bool
    #: Runs shorter than this (steps) skip the stage evaluations (0: every
    #: run evaluates); runs recorded before the key evaluated at any budget.
    stage_eval_min_steps: int = 0
    #: CORAL observes a sixth rule value, the route distance to the next
    #: light's stop line (false = the paper's five).
    stop_line_observation: bool = False
    #: Training episodes end as stuck after this many steps below the stuck
    #: speed in the stages whose tolerance table has no stuck criterion
    #: (Stages 0-1 of the paper's); 0 = the paper's table.
    stuck_end_steps: int = 0


@dataclass(frozen=True)
class E2EBaseline:
    """E2E PPO's lane-centred reward and its own episode ends
    (:class:`coral.rewards.baselines.E2EReward`)."""

    speed_low_mps: float
    speed_high_mps: float
    speed_max_mps: float
    centring_max_m: float
    angle_max_deg: float
    terminal_penalty: float
    goal_bonus: float
    #: Passed to the simulator's ``lane_departure_m`` / ``overspeed_mps``.
    lane_departure_m: float
    overspeed_mps: float


@dataclass(frozen=True)
class CuRLABaseline:
    """CuRLA's reward (:class:`coral.rewards.baselines.CuRLAReward`)."""

    speed_min_mps: float
    speed_target_mps: float
    speed_max_mps: float
    overspeed_slope_per_mps: float
    #: Lower bound of the speed term below speed_min_mps (the original: -1).
    low_speed_floor: float
    centring_max_m: float
    angle_max_deg: float
    #: How speed, centring and angle combine: "multiply" or "add".
    combine: str
    jerk_weight: float
    jerk_saturation_mps3: float
    collision_from_stage: int
    #: Consecutive steps below the env's stuck speed that end an episode
    #: (the simulator's ``stopped_steps``).
    stopped_steps: int
    collision_penalty_floor: float
    terminal_penalty: float
    goal_bonus: float


@dataclass(frozen=True)
class Baselines:
    #: Hidden layers of the baselines' separate policy and value MLPs.
    net_arch: list[int]
    e2e: E2EBaseline
    curla: CuRLABaseline


#: The simulator's vehicle models (``vehicle.model``).
VEHICLE_MODELS = ("dynamic", "kinematic")


@dataclass(frozen=True)
class Vehicle:
    #: "dynamic" (tyre friction, the default) or "kinematic" (the earlier car).
    model: str
    #: Other fields of the simulator's VehicleParams to set (e.g.
    #: ``drive_lag_s``); the simulator checks names and values. Empty: the
    #: model's own parameters.
    params: dict[str, Any] = field(default_factory=dict)

    def env(self) -> dict[str, Any]:
        """The env config's ``vehicle`` table."""
        return {"model": self.model, **self.params}


@dataclass(frozen=True)
class Config:
    curriculum: Curriculum
    ppo: Ppo
    policy: PolicyNet
    reward: Reward
    train: Train
    baselines: Baselines
    vehicle: Vehicle
    #: The simulator's StageParams of stages 0-4, as TOML tables; a stage
    #: may set its own traffic densities (``vehicles_per_km``,
    #: ``parked_per_km``, ``stalled_probability``, ``pedestrians_per_km``,
    #: ``jaywalk_per_min``), overriding :attr:`traffic`'s.
    stage: list[dict[str, Any]] = field(default_factory=list)
    #: The training env's ``traffic`` table (the simulator's TrafficConfig:
    #: densities, IDM, pedestrians; checked by the simulator at load).
    #: Empty: no traffic, the paper's static world. Evaluations set their
    #: own traffic (the protocol's, not the run's).
    traffic: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def stage_params(self, k: int) -> dict[str, Any]:
        return self.stage[k]


def _check(value: Any, tp: Any, key: str, src: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{src}: {key} = {value!r}: expected a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{src}: {key} = {value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{src}: {key} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{src}: {key} = {value!r}: expected a string")
        return value
    if origin is list:
        (inner,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{src}: {key} = {value!r}: expected a list")
        return [_check(v, inner, f"{key}[{i}]", src) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{src}: {key}: expected a table")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key, src)
    raise TypeError(f"unsupported config type {tp!r}")  # a bug in this module, not in the file


def _build(cls: Any, data: Any, prefix: str, src: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: [{prefix}] must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{src}: unknown key {prefix + '.' if prefix else ''}{unknown[0]} (known: {', '.join(fields)})")
    out = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{src}: missing key {key}")
        out[name] = _check(data[name], hints[name], key, src)
    return cls(**out)


def _validate(c: Config, src: str) -> None:
    def bad(key: str, value: Any, why: str) -> ConfigError:
        return ConfigError(f"{src}: {key} = {value!r}: {why}")

    s = c.curriculum.stage_starts
    if len(s) != N_STAGES or s[0] != 0 or any(b <= a for a, b in zip(s, s[1:])) or s[-1] >= c.curriculum.budget_steps:
        raise bad("curriculum.stage_starts", s, f"need {N_STAGES} increasing steps from 0, below budget_steps")
    ts = c.curriculum.traffic_scale
    if len(ts) != N_STAGES or not all(0.0 <= v <= 1.0 for v in ts):
        raise bad("curriculum.traffic_scale", ts, f"need {N_STAGES} fractions in [0, 1], one per stage")
    tf = c.curriculum.turn_fraction
    if len(tf) != N_STAGES or not all(0.0 <= f <= 1.0 for f in tf):
        raise bad("curriculum.turn_fraction", tf, f"need {N_STAGES} fractions in [0, 1], one per stage")
    if len(c.stage) != N_STAGES:
        raise bad("stage", f"{len(c.stage)} tables", f"need {N_STAGES} [[stage]] tables")
    w = c.reward.weights
    if len(w) != N_STAGES or any(len(row) != 5 for row in w):
        raise bad("reward.weights", w, f"need {N_STAGES} rows of 5 weights")
    for key, lst in (("reward.mission.idle_patience_steps", c.reward.mission.idle_patience_steps),
                     ("reward.safety.v_base_mps", c.reward.safety.v_base_mps)):
        if len(lst) != N_STAGES:
            raise bad(key, lst, f"need {N_STAGES} values, one per stage")
    if len(c.reward.route.beta) != 4:
        raise bad("reward.route.beta", c.reward.route.beta, "need 4 values")
    la = c.reward.route.waypoint_lookahead_m
    if not (math.isfinite(la) and 0 <= la <= 50):
        raise bad("reward.route.waypoint_lookahead_m", la, "must be in [0, 50] m (0 = the next waypoint, the paper)")
    fp = c.reward.route.full_pay_speed_mps
    if not (math.isfinite(fp) and 0 <= fp <= 30):
        raise bad("reward.route.full_pay_speed_mps", fp, "must be in [0, 30] m/s (0 = always paid in full, the paper)")
    le = c.reward.route.lateral_exponent
    if not (math.isfinite(le) and 0 < le <= 1):
        raise bad("reward.route.lateral_exponent", le, "must be in (0, 1] (1 = linear, the paper)")
    if c.reward.safety.v_min_mps <= 0 or min(c.reward.safety.v_base_mps) < c.reward.safety.v_min_mps:
        raise bad("reward.safety.v_base_mps", c.reward.safety.v_base_mps, "need v_base >= v_min > 0")
    a = c.reward.safety.red_stop_decel_mps2
    if not (math.isfinite(a) and a >= 0):
        raise bad("reward.safety.red_stop_decel_mps2", a, "must be >= 0 (0 = off)")
    a = c.reward.safety.follow_decel_mps2
    if not (math.isfinite(a) and a >= 0):
        raise bad("reward.safety.follow_decel_mps2", a, "must be >= 0 (0 = off)")
    g = c.reward.safety.follow_gap_m
    if not (math.isfinite(g) and g >= 0):
        raise bad("reward.safety.follow_gap_m", g, "must be >= 0 m")
    if c.reward.mission.progress_norm_m <= 0:
        raise bad("reward.mission.progress_norm_m", c.reward.mission.progress_norm_m, "must be > 0")
    t = c.train
    if t.n_envs < 1 or c.ppo.n_steps % t.n_envs:
        raise bad("train.n_envs", t.n_envs, f"must be >= 1 and divide ppo.n_steps ({c.ppo.n_steps})")
    if t.total_steps < 1:
        raise bad("train.total_steps", t.total_steps, "must be >= 1")
    if t.stage_eval_episodes < 0:
        raise bad("train.stage_eval_episodes", t.stage_eval_episodes, "must be >= 0 (0 = no stage evaluations)")
    if t.stage_eval_min_steps < 0:
        raise bad("train.stage_eval_min_steps", t.stage_eval_min_steps, "must be >= 0 (0 = evaluate at any budget)")
    if t.stuck_end_steps < 0:
        raise bad("train.stuck_end_steps", t.stuck_end_steps, "must be >= 0 (0 = the paper's tolerance table)")
    if t.lidar_bins < 0:
        raise bad("train.lidar_bins", t.lidar_bins, "must be >= 0")
    if not (math.isfinite(t.overspeed_end_mps) and t.overspeed_end_mps >= 0):
        raise bad("train.overspeed_end_mps", t.overspeed_end_mps, "must be >= 0 (0 = off)")
    if not (math.isfinite(t.speed_governor_mps) and t.speed_governor_mps >= 0):
        raise bad("train.speed_governor_mps", t.speed_governor_mps, "must be >= 0 (0 = off)")
    if not math.isfinite(c.ppo.log_std_init):
        raise bad("ppo.log_std_init", c.ppo.log_std_init, "must be finite")
    if c.policy.activation not in ACTIVATIONS:
        raise bad("policy.activation", c.policy.activation, f"one of {sorted(ACTIVATIONS)}")
    if not (math.isfinite(c.ppo.exploration_prior) and c.ppo.exploration_prior >= 0):
        raise bad("ppo.exploration_prior", c.ppo.exploration_prior, "must be >= 0 (0 = off)")
    if not (math.isfinite(c.ppo.exploration_prior_s) and c.ppo.exploration_prior_s > 0):
        raise bad("ppo.exploration_prior_s", c.ppo.exploration_prior_s, "must be > 0 (seconds)")
    if not c.ppo.clip_reward > 0:
        raise bad("ppo.clip_reward", c.ppo.clip_reward, "must be > 0 (inf: no clip)")
    if not (math.isfinite(c.ppo.squash_bound) and 0 < c.ppo.squash_bound <= 8.0):
        raise bad("ppo.squash_bound", c.ppo.squash_bound, "must be in (0, 8]: float32's atanh recovers a "
                  "squashed sample only up to about 9")
    if not c.ppo.target_kl > 0:
        raise bad("ppo.target_kl", c.ppo.target_kl, "must be > 0 (inf: no limit)")
    if c.ppo.action_dist not in ACTION_DISTS:
        raise bad("ppo.action_dist", c.ppo.action_dist, f"one of {', '.join(ACTION_DISTS)}")
    if c.ppo.action_space not in ACTION_SPACE_NAMES:
        raise bad("ppo.action_space", c.ppo.action_space, f"one of {', '.join(ACTION_SPACE_NAMES)}")
    if c.vehicle.model not in VEHICLE_MODELS:
        raise bad("vehicle.model", c.vehicle.model, f"one of {', '.join(VEHICLE_MODELS)}")
    _validate_baselines(c.baselines, bad)
    _validate_traffic(c, src)


def check_traffic(table: dict[str, Any]) -> None:
    """Checks an env config's ``traffic`` table with the simulator (names,
    types, ranges); a ConfigError names the key."""
    from coral._sim import ParseError, check_config

    try:
        check_config(json.dumps({"traffic": table}))
    except ParseError as e:
        # An unknown key is the simulator's parse error; here it is the config's.
        raise ConfigError(str(e)) from None


def _validate_traffic(c: Config, src: str) -> None:
    """The simulator checks the traffic table and each stage's densities,
    so that a bad value fails at load, not minutes into a run when the
    stage starts."""
    from coral._sim import ParseError, check_config, default_config

    try:
        check_traffic(c.traffic)
    except ConfigError as e:
        raise ConfigError(f"{src}: [traffic]: {e}") from None
    for k, st in enumerate(c.stage):
        own = {key: st[key] for key in STAGE_TRAFFIC_KEYS if key in st}
        if not own:
            continue
        # Only the densities: the stage's distances and criteria are checked
        # where the env takes the stage, with the loader's defaults.
        neutral = json.loads(default_config())["stage"]
        try:
            check_config(json.dumps({"stage": {**neutral, **own}}))
        except (ConfigError, ParseError) as e:
            raise ConfigError(f"{src}: [[stage]] {k}: {e}") from None


CURLA_COMBINE = ("multiply", "add")


def _validate_baselines(b: Baselines, bad: Any) -> None:
    if not b.net_arch or min(b.net_arch) < 1:
        raise bad("baselines.net_arch", b.net_arch, "need at least one layer, every size >= 1")
    e, k = b.e2e, b.curla
    for key, lo, mid, hi in (("baselines.e2e.speed_low_mps", e.speed_low_mps, e.speed_high_mps, e.speed_max_mps),
                             ("baselines.curla.speed_min_mps", k.speed_min_mps, k.speed_target_mps, k.speed_max_mps)):
        if not 0 < lo < mid < hi < math.inf:
            raise bad(key, [lo, mid, hi], "the three speeds must be finite and increasing from > 0")
    positive = {"baselines.e2e.centring_max_m": e.centring_max_m, "baselines.e2e.lane_departure_m": e.lane_departure_m,
                "baselines.e2e.overspeed_mps": e.overspeed_mps, "baselines.curla.centring_max_m": k.centring_max_m,
                "baselines.curla.jerk_saturation_mps3": k.jerk_saturation_mps3}
    for key, v in positive.items():
        if not 0 < v < math.inf:
            raise bad(key, v, "must be finite and > 0")
    if k.stopped_steps < 1:
        raise bad("baselines.curla.stopped_steps", k.stopped_steps, "must be >= 1")
    if not -1.0 <= k.low_speed_floor <= 0.0:
        raise bad("baselines.curla.low_speed_floor", k.low_speed_floor, "must be in [-1, 0]")
    # The saturation jerk is a log10 decade count's base: below 1 m/s^3 the
    # penalty would never saturate sensibly.
    if k.jerk_saturation_mps3 <= 1.0:
        raise bad("baselines.curla.jerk_saturation_mps3", k.jerk_saturation_mps3, "must be > 1")
    for key, v in (("baselines.e2e.angle_max_deg", e.angle_max_deg), ("baselines.curla.angle_max_deg", k.angle_max_deg)):
        if not 0 < v <= 180:
            raise bad(key, v, "must be in (0, 180]")
    for key, v in (("baselines.curla.overspeed_slope_per_mps", k.overspeed_slope_per_mps),
                   ("baselines.curla.jerk_weight", k.jerk_weight)):
        if not 0 <= v < math.inf:
            raise bad(key, v, "must be finite and >= 0")
    for key, v in (("baselines.e2e.terminal_penalty", e.terminal_penalty), ("baselines.e2e.goal_bonus", e.goal_bonus),
                   ("baselines.curla.terminal_penalty", k.terminal_penalty), ("baselines.curla.goal_bonus", k.goal_bonus)):
        if not math.isfinite(v):
            raise bad(key, v, "must be finite")
    if k.combine not in CURLA_COMBINE:
        raise bad("baselines.curla.combine", k.combine, f"one of {', '.join(CURLA_COMBINE)}")
    if not 0 <= k.collision_from_stage <= N_STAGES:
        raise bad("baselines.curla.collision_from_stage", k.collision_from_stage,
                  f"a stage 0..{N_STAGES - 1}, or {N_STAGES} for never")
    if not -math.inf < k.collision_penalty_floor <= 0:
        raise bad("baselines.curla.collision_penalty_floor", k.collision_penalty_floor, "must be finite and <= 0")


ACTIVATIONS = {"relu", "tanh", "elu"}
#: The traffic keys a ``[[stage]]`` table may set for its own episodes
#: (the simulator's StageParams), overriding ``[traffic]``'s.
STAGE_TRAFFIC_KEYS = ("vehicles_per_km", "parked_per_km", "stalled_probability", "pedestrians_per_km",
                      "jaywalk_per_min")
#: The densities ``curriculum.traffic_scale`` scales (the jaywalking rate
#: is per pedestrian, so fewer pedestrians already cross less).
SCALED_TRAFFIC_KEYS = ("vehicles_per_km", "parked_per_km", "stalled_probability", "pedestrians_per_km")
#: ``ppo.action_dist`` (:mod:`coral.systems.distributions`).
ACTION_DISTS = ("gaussian", "squashed_gaussian", "beta")
#: ``ppo.squash_bound``'s default: the squashed Gaussian's bound before the key.
SQUASH_BOUND = Ppo.squash_bound
#: ``ppo.action_space`` (:mod:`coral.envs.actions`).
ACTION_SPACE_NAMES = ("steer_throttle_brake", "steer_accel")


def _merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_tables(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A config file's TOML tables. A file whose top-level ``base`` names
    another config (relative to it) holds only what differs from that one:
    its tables are merged over the base's, key by key (arrays such as
    ``[[stage]]`` replace the base's whole), so a tuned variant states just
    its change."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"config file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str):
        raise ConfigError(f"{p}: base = {base!r}: expected the path of another config file")
    bp = p.parent / base
    if bp.resolve() in _seen + (p.resolve(),):
        raise ConfigError(f"{p}: base = {base!r} leads back to a config that names it (a cycle)")
    return _merge_tables(read_tables(bp, _seen + (p.resolve(),)), data)


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Reads a configuration file (default: configs/coral.toml; see
    :func:`read_tables` for ``base``); `overrides` maps dotted keys
    (``train.n_envs``) to values applied before checking."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    data = read_tables(p)
    for key, value in (overrides or {}).items():
        node = data
        *parents, last = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key}: {part} is not a table")
        node[last] = value
    data.setdefault("source", str(p))
    cfg: Config = _build(Config, data, "", str(p))
    _validate(cfg, str(p))
    return cfg


def config_from_dict(data: dict[str, Any], source: str) -> Config:
    """A configuration as a run recorded it (``config.json``: the config as
    read, base merged and overrides applied), checked like a TOML file;
    ``source`` names it in errors."""
    cfg: Config = _build(Config, data, "", source)
    _validate(cfg, source)
    return cfg


def as_dict(c: Config) -> dict[str, Any]:
    return dataclasses.asdict(c)

