"""The stage-aware reward of the paper ("Stage-Aware Reward Design"),
vectorised over environments.

    R_t = w_mis R_mis + w_rt R_rt + w_saf R_saf + w_smo R_smo + w_rule R_rule,

clipped to [-10, 10], plus a separate terminal reward (goal, crash,
timeout). The weights and the stage-dependent constants (N_pat, v_base,
warm-up, s_k) come from the stage set with :meth:`StageAwareReward.set_stage`.
Every term is kept by name (``last_terms``: this step's weighted values) and
summed per episode (``finished_terms``, attached to the env's info when an
episode ends).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from coral.config import Reward
from coral.sim.quantities import QUANTITY, REASONS

F = npt.NDArray[np.float64]

TERMS = ("mission", "route", "safety", "smoothness", "rules")
#: Terms reported besides the five weighted components.
EXTRA = ("terminal", "total")

_REASON = {name: code for code, name in REASONS.items()}
#: The episode ends by a stage tolerance (and the lane-departure criterion):
#: reward.terminal.tolerance's.
_TOLERANCE_ENDS = np.array([_REASON[k] for k in ("sidewalk", "off_road", "off_route", "opposite_lane",
                                                  "lane_departure")], np.uint8)


def _col(q: npt.NDArray[np.float32], name: str) -> F:
    return q[:, QUANTITY[name]].astype(np.float64)


class StageAwareReward:
    """The paper's reward as a :class:`coral.rewards.base.RewardFn`."""

    #: The weighted components, by name (``last_terms`` adds EXTRA).
    terms = TERMS

    def __init__(self, cfg: Reward, stage: int = 0) -> None:
        self.cfg = cfg
        self.stage = stage
        self.rule_ramp = 1.0
        self.last_terms: dict[str, F] = {}
        self.finished_terms: dict[int, dict[str, float]] = {}
        self.reset(0)

    def set_stage(self, stage: int, rule_ramp: float = 1.0) -> None:
        """Stage whose weights and constants apply from the next step on;
        `rule_ramp` in [0, 1] scales the rule-compliance weight."""
        if not 0 <= stage < len(self.cfg.weights):
            raise ValueError(f"stage {stage} out of range 0..{len(self.cfg.weights) - 1}")
        self.stage = stage
        self.rule_ramp = float(np.clip(rule_ramp, 0.0, 1.0))

    def reset(self, n_envs: int) -> None:
        self.n = n_envs
        self.idle = np.zeros(n_envs, dtype=np.int64)
        self.prev_action = np.zeros((n_envs, 3))
        self.held = np.zeros(n_envs, dtype=bool)
        #: Came to rest in the stop zone of the red light ahead (cleared when
        #: its line is crossed): what makes crossing on green a resumption.
        self.stopped_red = np.zeros(n_envs, dtype=bool)
        self.sums = {t: np.zeros(n_envs) for t in TERMS + EXTRA}
        self.finished_terms = {}

    # -- the five components ------------------------------------------------

    def mission(self, q: npt.NDArray[np.float32]) -> F:
        m = self.cfg.mission
        k = self.stage
        speed = _col(q, "speed")
        prog = np.clip(_col(q, "progress") / m.progress_norm_m, -1.0, 1.0)
        prog = np.where(speed < m.progress_min_speed_mps, 0.0, prog)
        # Idle counter: rises while slow; waiting at a red light inside the
        # stop zone and the warm-up are legitimate stops and reset it.
        self.idle = np.where(speed < m.idle_speed_mps, self.idle + 1, 0)
        exempt = _col(q, "in_stop_zone") > 0.5
        if k in m.warmup_stages:
            exempt |= _col(q, "episode_step") <= m.warmup_steps
        self.idle[exempt] = 0
        over = np.maximum(0, self.idle - m.idle_patience_steps[k])
        idle_pen = -np.clip(over / m.idle_saturation_steps, 0.0, 1.0)
        return prog + idle_pen

    def route(self, q: npt.NDArray[np.float32]) -> F:
        r = self.cfg.route
        b1, b2, b3, b4 = r.beta
        align = b1 * _col(q, "route_alignment") + b2 * np.cos(_col(q, "waypoint_angle"))
        half_w = 0.5 * np.maximum(_col(q, "lane_width"), 1e-3)
        lat = np.abs(_col(q, "lateral_deviation")) / half_w
        if r.lateral_exponent != 1.0:
            # Steeper near the centreline, unchanged at the lane's edge and
            # beyond it, so leaving the lane costs what the paper charges.
            lat = np.where(lat < 1.0, lat ** r.lateral_exponent, lat)
        path = (1.0 - lat
                - r.lambda_heading * np.abs(_col(q, "heading_error")) / (np.pi / 2))
        out = b3 * align + b4 * path
        if r.full_pay_speed_mps > 0:
            # Only what the term pays scales with speed: standing off the
            # route still costs in full. A stop for a red light is paid.
            pay = np.clip(_col(q, "speed") / r.full_pay_speed_mps, 0.0, 1.0)
            pay = np.where(_col(q, "in_stop_zone") > 0.5, 1.0, pay)
            out = np.where(out > 0, out * pay, out)
        return out

    def target_speed(self, q: npt.NDArray[np.float32]) -> F:
        s = self.cfg.safety
        k_hat = np.clip(s.curvature_gain_m * np.abs(_col(q, "curvature")), 0.0, 1.0)
        v_base = s.v_base_mps[self.stage]
        vt = s.v_min_mps + (v_base - s.v_min_mps) * (1.0 - k_hat) ** 2
        if s.red_stop_decel_mps2 > 0:
            red = _col(q, "in_stop_zone") > 0.5
            d = np.maximum(_col(q, "stop_line_distance"), 0.0)
            vt = np.where(red, np.minimum(vt, np.sqrt(2.0 * s.red_stop_decel_mps2 * d)), vt)
        if s.follow_decel_mps2 > 0:
            gap = _col(q, "agent_ahead_distance")
            ahead = gap >= 0.0  # -1: no agent ahead on the route
            v_lead = np.maximum(_col(q, "speed") - _col(q, "agent_closing_speed"), 0.0)
            room = np.maximum(gap - s.follow_gap_m, 0.0)
            vt = np.where(ahead, np.minimum(vt, np.sqrt(v_lead * v_lead + 2.0 * s.follow_decel_mps2 * room)), vt)
        return vt

    def safety(self, q: npt.NDArray[np.float32]) -> F:
        s = self.cfg.safety
        v = _col(q, "speed")
        vt = self.target_speed(q)
        # The paper's target never falls below v_min, so the floor changes
        # nothing there; it keeps the term finite at a red light's line.
        scale = np.maximum(vt, s.v_min_mps)
        base = 1.0 - np.abs(v - vt) / scale
        over = -s.overspeed_weight * np.clip((v - s.overspeed_factor * vt) / scale, 0.0, 1.0)
        thr = s.steer_speed_threshold_mps
        steer_speed = -s.steer_speed_weight * np.clip((np.abs(_col(q, "steer")) * v - thr) / thr, 0.0, 1.0)
        return base + over + steer_speed

    def smoothness(self, q: npt.NDArray[np.float32]) -> F:
        s = self.cfg.smoothness
        a = np.stack([_col(q, "steer"), _col(q, "throttle"), _col(q, "brake")], axis=1)
        da = a - self.prev_action
        self.prev_action = a
        conflict = (a[:, 1] > s.throttle_threshold) & (a[:, 2] > s.brake_threshold)
        return (-s.alpha_action * np.sum(da * da, axis=1) - s.alpha_steer * np.abs(da[:, 0])
                - s.alpha_throttle_brake * conflict)

    def rules(self, q: npt.NDArray[np.float32]) -> F:
        r = self.cfg.rules
        in_zone = _col(q, "in_stop_zone") > 0.5
        stopped = in_zone & (_col(q, "speed") < r.stop_speed_mps) & ~self.held
        self.held = (self.held | stopped) & in_zone
        self.stopped_red |= stopped
        # The paper's "resuming on green" after "stopping correctly": the
        # simulator's red_resume (crossed on green after meeting the light
        # red) counts only if the car had stopped for it.
        resumed = (_col(q, "red_resume") > 0.5) & self.stopped_red
        self.stopped_red &= (_col(q, "red_resume") <= 0.5) & (_col(q, "red_violation") <= 0.5)
        return (r.red_violation * (_col(q, "red_violation") > 0.5) + r.stop_bonus * stopped
                + r.resume_bonus * resumed)

    def terminal(self, q: npt.NDArray[np.float32], reasons: npt.NDArray[np.uint8]) -> F:
        t = self.cfg.terminal
        s_d = np.maximum(t.goal_min_scale, _col(q, "route_initial") / t.goal_distance_m)
        s_k = 1.0 + t.goal_stage_gain * self.stage
        out = np.zeros(len(reasons))
        out = np.where(reasons == _REASON["goal"], t.goal_base * s_d * s_k, out)
        out = np.where(reasons == _REASON["collision"], t.crash, out)
        out = np.where(reasons == _REASON["timeout"], t.timeout, out)
        out = np.where(reasons == _REASON["overspeed"], t.overspeed, out)
        out = np.where(reasons == _REASON["red_light"], t.red_light, out)
        out = np.where(reasons == _REASON["stuck"], t.stuck, out)
        out = np.where(np.isin(reasons, _TOLERANCE_ENDS), t.tolerance, out)
        return out

    # -- RewardFn -----------------------------------------------------------

    def __call__(
        self, quantities: npt.NDArray[np.float32], done: npt.NDArray[np.uint8], reasons: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.float32]:
        if len(quantities) != self.n:
            self.reset(len(quantities))
        w = np.array(self.cfg.weights[self.stage], dtype=np.float64)
        w[4] *= self.rule_ramp
        parts = {
            "mission": self.mission(quantities),
            "route": self.route(quantities),
            "safety": self.safety(quantities),
            "smoothness": self.smoothness(quantities),
            "rules": self.rules(quantities),
        }
        terms = {name: w[i] * parts[name] for i, name in enumerate(TERMS)}
        step = np.clip(sum(terms.values()), -self.cfg.step_clip, self.cfg.step_clip)
        terms["terminal"] = self.terminal(quantities, reasons)
        terms["total"] = step + terms["terminal"]
        self.last_terms = terms
        for name, v in terms.items():
            self.sums[name] += v
        ended = np.flatnonzero(done)
        for i in ended:
            self.finished_terms[int(i)] = {name: float(self.sums[name][i]) for name in self.sums}
            for name in self.sums:
                self.sums[name][i] = 0.0
        # The next step of a finished env belongs to a new episode.
        self.idle[ended] = 0
        self.prev_action[ended] = 0.0
        self.held[ended] = False
        self.stopped_red[ended] = False
        return terms["total"].astype(np.float32)
