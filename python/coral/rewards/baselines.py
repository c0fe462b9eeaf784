"""The rewards of the paper's two PPO baselines ("Baseline methods"),
vectorised over environments like :class:`coral.rewards.StageAwareReward`.

Both score the car against the centre of the lane it is on (the
simulator's ``lane_offset`` and ``lane_heading_error``), not against the
planned route, and neither changes with the curriculum stage except for
CuRLA's collision penalty, which its second curriculum fold switches on.
Constants come from ``[baselines.e2e]`` / ``[baselines.curla]`` of the
config, each cited there.

* :class:`E2EReward` (E2E PPO): r = speed x centring x angle, the
  speed-centring-angle product of bitsauce/Carla-ppo's
  ``reward_speed_centering_angle_multiply``, with its speed band set for
  this urban task.
* :class:`CuRLAReward` (CuRLA-inspired PPO): CuRLA's ``highway_reward``:
  its piecewise speed term plus centring plus angle (the sum of its public
  code; ``combine = "multiply"`` gives the product, which the config
  explains does not train with this speed term), a jerk penalty and, from
  Stage 2, the collision penalty max(floor, -log10(max(1, impulse))).

Episode ends follow Carla-ppo's ``create_reward_fn``, which both originals
use: a terminal step scores ``terminal_penalty`` (-10) *in place of* the
shaped reward. The reference rewards have no goal term and come from lap /
open-ended driving, where every terminal state is a failure; in this
goal-directed task reaching the goal is not, so the goal step keeps its
shaped reward plus ``goal_bonus`` (0 in the shipped config) and every other
end (collision, lane departure, overspeed, the stage tolerances, stuck, and
the step limit) scores the penalty. In CARLA a collision need not end an
episode, so CuRLA computes its collision penalty on a running step; here a
collision always ends it, so the penalty is added to that terminal step.

Terms are kept by name: ``terms`` lists the reward's components, and
``last_terms`` holds this step's values of each component plus
``terminal`` and ``total`` (:data:`coral.rewards.stage_aware.EXTRA`), ``finished_terms``
their sums over each episode that just ended — what ``coral train`` logs.
The factor terms (``speed``, ``centring``, ``angle``) are the raw factors
of every step, terminal ones included, for diagnosis; ``shaped`` is what
the step actually scored from them.
"""

from __future__ import annotations

import json
import math

import numpy as np
import numpy.typing as npt

from coral._sim import default_config
from coral.config import N_STAGES, CuRLABaseline, E2EBaseline
from coral.sim.quantities import QUANTITY, REASONS
from coral.rewards.stage_aware import EXTRA

F = npt.NDArray[np.float64]
Q32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

_GOAL = next(code for code, name in REASONS.items() if name == "goal")


def _col(q: Q32, name: str) -> F:
    return q[:, QUANTITY[name]].astype(np.float64)


def centring_factor(lane_offset_m: F, max_m: float) -> F:
    """1 on the lane centre, falling linearly to 0 at ``max_m`` from it."""
    return np.maximum(1.0 - np.abs(lane_offset_m) / max_m, 0.0)


def angle_factor(heading_error_rad: F, max_deg: float) -> F:
    """1 along the lane, falling linearly to 0 at ``max_deg`` off it."""
    return np.maximum(1.0 - np.abs(heading_error_rad) / math.radians(max_deg), 0.0)


def e2e_speed_term(speed_mps: F, low: float, high: float, vmax: float) -> F:
    """1 inside [low, high]; v / low below; 1 - (v - high) / (vmax - high)
    above, floored at 0 (0 from vmax on)."""
    v = np.maximum(speed_mps, 0.0)
    above = np.maximum(1.0 - (v - high) / (vmax - high), 0.0)
    return np.where(v < low, v / low, np.where(v > high, above, 1.0))


def curla_speed_term(speed_mps: F, vmin: float, target: float, vmax: float, slope_per_mps: float,
                     low_floor: float = -1.0) -> F:
    """CuRLA's piecewise speed term: -1 at rest rising to 0 at ``vmin``
    (bounded below by ``low_floor``), to 1 at ``target``, falling to 0 at
    ``vmax``, and beyond it -1 - ``slope_per_mps`` (v - vmax). The step from
    0 to -1 at ``vmax`` is the original's."""
    v = np.maximum(speed_mps, 0.0)
    return np.select(
        [v <= vmin, v <= target, v <= vmax],
        [np.maximum((v - vmin) / vmin, low_floor), 1.0 - (target - v) / (target - vmin),
         (vmax - v) / (vmax - target)],
        -1.0 - slope_per_mps * (v - vmax),
    )


def collision_penalty(impulse_ns: F, floor: float) -> F:
    """CuRLA's max(floor, -log10(max(1, impulse))): 0 up to 1 N s, -1 from 10 N s (floor -1)."""
    return np.maximum(floor, -np.log10(np.maximum(impulse_ns, 1.0)))


def _vehicle_default(key: str) -> float:
    return float(json.loads(default_config())["vehicle"][key])


class _LaneReward:
    """What both baselines share: terms by name, per-episode sums, the
    stage, and the terminal rule."""

    terms: tuple[str, ...] = ()

    def __init__(self, terminal_penalty: float, goal_bonus: float, stage: int) -> None:
        self.terminal_penalty = terminal_penalty
        self.goal_bonus = goal_bonus
        self.stage = 0
        self.set_stage(stage)
        self.last_terms: dict[str, F] = {}
        self.finished_terms: dict[int, dict[str, float]] = {}
        self.reset(0)

    def set_stage(self, stage: int, rule_ramp: float = 1.0) -> None:
        """Curriculum stage from the next step on. ``rule_ramp`` is accepted
        for :class:`coral.rewards.StageAwareReward`'s signature and unused:
        the baselines have no rule-compliance term."""
        if not 0 <= stage < N_STAGES:
            raise ValueError(f"stage {stage} out of range 0..{N_STAGES - 1}")
        self.stage = stage

    def reset(self, n_envs: int) -> None:
        self.n = n_envs
        self.sums = {t: np.zeros(n_envs) for t in self.terms + EXTRA}
        self.finished_terms = {}

    def _end_terms(self, done: U8, reasons: U8) -> tuple[npt.NDArray[np.bool_], F]:
        """(failed: the episode ended other than at the goal, terminal reward)."""
        ended = np.asarray(done) != 0
        goal = ended & (np.asarray(reasons) == _GOAL)
        failed = ended & ~goal
        return failed, np.where(failed, self.terminal_penalty, np.where(goal, self.goal_bonus, 0.0))

    def _finish(self, terms: dict[str, F], done: U8) -> npt.NDArray[np.float32]:
        self.last_terms = terms
        for name, v in terms.items():
            self.sums[name] += v
        for i in np.flatnonzero(done):
            self.finished_terms[int(i)] = {name: float(self.sums[name][i]) for name in self.sums}
            for name in self.sums:
                self.sums[name][i] = 0.0
        return terms["total"].astype(np.float32)


class E2EReward(_LaneReward):
    """E2E PPO's reward as a :class:`coral.rewards.base.RewardFn` (fixed across
    stages: :meth:`set_stage` only records the stage)."""

    terms = ("speed", "centring", "angle", "shaped")

    def __init__(self, cfg: E2EBaseline, stage: int = 0) -> None:
        self.cfg = cfg
        super().__init__(cfg.terminal_penalty, cfg.goal_bonus, stage)

    def __call__(self, quantities: Q32, done: U8, reasons: U8) -> npt.NDArray[np.float32]:
        if len(quantities) != self.n:
            self.reset(len(quantities))
        c = self.cfg
        speed = e2e_speed_term(_col(quantities, "speed"), c.speed_low_mps, c.speed_high_mps, c.speed_max_mps)
        centring = centring_factor(_col(quantities, "lane_offset"), c.centring_max_m)
        angle = angle_factor(_col(quantities, "lane_heading_error"), c.angle_max_deg)
        failed, terminal = self._end_terms(done, reasons)
        shaped = np.where(failed, 0.0, speed * centring * angle)
        terms = {"speed": speed, "centring": centring, "angle": angle, "shaped": shaped,
                 "terminal": terminal, "total": shaped + terminal}
        return self._finish(terms, done)


class CuRLAReward(_LaneReward):
    """CuRLA's reward as a :class:`coral.rewards.base.RewardFn`.

    ``mass_kg`` (collision impulse = mass x speed) and ``dt_s`` (the jerk's
    step) default to the simulator's vehicle (``coral.default_config()``),
    which the training env uses unchanged.
    """

    terms = ("speed", "centring", "angle", "shaped", "jerk", "collision")

    def __init__(self, cfg: CuRLABaseline, stage: int = 0, mass_kg: float | None = None,
                 dt_s: float | None = None) -> None:
        self.cfg = cfg
        self.mass_kg = _vehicle_default("mass_kg") if mass_kg is None else float(mass_kg)
        self.dt_s = _vehicle_default("dt_s") if dt_s is None else float(dt_s)
        if not (self.mass_kg > 0 and self.dt_s > 0):
            raise ValueError(f"mass_kg ({self.mass_kg}) and dt_s ({self.dt_s}) must be > 0")
        super().__init__(cfg.terminal_penalty, cfg.goal_bonus, stage)

    def reset(self, n_envs: int) -> None:
        super().reset(n_envs)
        # Longitudinal acceleration of each env's previous step (episodes
        # start at rest, so 0 before the first).
        self.prev_accel = np.zeros(n_envs)

    def __call__(self, quantities: Q32, done: U8, reasons: U8) -> npt.NDArray[np.float32]:
        if len(quantities) != self.n:
            self.reset(len(quantities))
        c = self.cfg
        v = _col(quantities, "speed")
        speed = curla_speed_term(v, c.speed_min_mps, c.speed_target_mps, c.speed_max_mps, c.overspeed_slope_per_mps,
                                 c.low_speed_floor)
        centring = centring_factor(_col(quantities, "lane_offset"), c.centring_max_m)
        angle = angle_factor(_col(quantities, "lane_heading_error"), c.angle_max_deg)
        combined = speed * centring * angle if c.combine == "multiply" else speed + centring + angle

        accel = _col(quantities, "accel")
        jerk_mps3 = np.abs(accel - self.prev_accel) / self.dt_s
        self.prev_accel = accel
        decades = np.log10(np.maximum(jerk_mps3, 1.0)) / math.log10(c.jerk_saturation_mps3)
        jerk = -c.jerk_weight * np.minimum(decades, 1.0)

        hit = _col(quantities, "collision") > 0.5
        if self.stage >= c.collision_from_stage:
            collision = np.where(hit, collision_penalty(self.mass_kg * v, c.collision_penalty_floor), 0.0)
        else:
            collision = np.zeros(len(v))

        failed, terminal = self._end_terms(done, reasons)
        shaped = np.where(failed, 0.0, combined)
        jerk = np.where(failed, 0.0, jerk)
        terms = {"speed": speed, "centring": centring, "angle": angle, "shaped": shaped, "jerk": jerk,
                 "collision": collision, "terminal": terminal, "total": shaped + jerk + collision + terminal}
        # The next step of a finished env belongs to a new episode, at rest.
        self.prev_accel[np.asarray(done) != 0] = 0.0
        return self._finish(terms, done)
