"""The five-stage curriculum: which stage a global step is in, and what the
reward and the simulator are told at that step.

Stages start at fixed global steps (paper: 0, 60k, 150k, 250k, 350k of
500k), scaled proportionally for other budgets. The factorial ablation's
switches hold a schedule at its Stage-4 value for the whole run: the reward
schedule (weights and every stage-dependent reward constant) and the
distance schedule (route distances plus the termination tolerances and
off-route criterion that tighten with them, and a traffic curriculum's
densities: ``curriculum.traffic_scale``).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any

from coral._sim import ConfigError
from coral.config import N_STAGES, SCALED_TRAFFIC_KEYS, Config

FINAL_STAGE = N_STAGES - 1


@dataclass(frozen=True)
class Curriculum:
    #: Global step at which each stage starts, scaled to the budget.
    starts: tuple[int, ...]
    total_steps: int
    reward_schedule: bool
    distance_schedule: bool
    #: Stage-2 rule-compliance ramp length, steps (0 = no ramp).
    rule_ramp_steps: int
    stage_params: tuple[dict[str, Any], ...]

    @classmethod
    def from_config(cls, cfg: Config, total_steps: int | None = None, *, red_light_end: bool = False) -> Curriculum:
        """``red_light_end``: the stage tables whose rule-compliance weight
        is positive also end a training episode on the first red light run
        (the simulator's ``tolerances.red_lights``). ``train.stuck_end_steps``
        gives the stages without a stuck tolerance one;
        ``curriculum.turn_fraction`` each stage its share of turning routes."""
        total = total_steps if total_steps is not None else cfg.train.total_steps
        c = cfg.curriculum
        starts = tuple(round(s * total / c.budget_steps) for s in c.stage_starts)
        if any(b <= a for a, b in zip(starts, starts[1:])):
            raise ConfigError(f"a budget of {total} steps is too small for {N_STAGES} distinct stages")
        stage2 = (starts[3] - starts[2]) if N_STAGES > 3 else 0
        stages = tuple(scaled_traffic(p, cfg.traffic, f) for p, f in zip(cfg.stage, c.traffic_scale))
        stages = tuple({**p, "turn_fraction": float(f)} if f > 0 else p for p, f in zip(stages, c.turn_fraction))
        if cfg.train.stuck_end_steps > 0:
            n = cfg.train.stuck_end_steps
            stages = tuple(p if p.get("tolerances", {}).get("stuck_steps") is not None
                           else {**p, "tolerances": {**p.get("tolerances", {}), "stuck_steps": n}} for p in stages)
        if red_light_end:
            stages = tuple({**p, "tolerances": {**p.get("tolerances", {}), "red_lights": 1}} if cfg.reward.weights[k][4] > 0
                           else p for k, p in enumerate(stages))
        return cls(starts, total, c.reward_schedule, c.distance_schedule,
                   round(cfg.reward.rules.ramp_fraction_of_stage2 * stage2), stages)

    def stage_at(self, step: int) -> int:
        """The curriculum stage of global step `step` (0-based)."""
        return bisect.bisect_right(self.starts, step) - 1

    def window(self, k: int) -> tuple[int, int]:
        """[start, end) of stage k in global steps."""
        end = self.starts[k + 1] if k + 1 < N_STAGES else self.total_steps
        return self.starts[k], end

    def midpoint(self, k: int) -> int:
        a, b = self.window(k)
        return (a + b) // 2

    def reward_stage(self, step: int) -> int:
        return self.stage_at(step) if self.reward_schedule else FINAL_STAGE

    def sim_stage(self, step: int) -> int:
        return self.stage_at(step) if self.distance_schedule else FINAL_STAGE

    def sim_params(self, step: int) -> dict[str, Any]:
        """The simulator's StageParams at `step`."""
        return self.stage_params[self.sim_stage(step)]

    def rule_ramp(self, step: int) -> float:
        """Factor on the rule-compliance weight: ramps 0 -> 1 over the first
        part of Stage 2 when the reward schedule is on, else 1."""
        if not self.reward_schedule or self.stage_at(step) != 2 or self.rule_ramp_steps <= 0:
            return 1.0
        return min(1.0, (step - self.starts[2]) / self.rule_ramp_steps)


def scaled_traffic(stage: dict[str, Any], traffic: dict[str, Any], fraction: float) -> dict[str, Any]:
    """``stage`` with ``fraction`` of each of ``traffic``'s scaled densities
    as its own, where the stage does not set that density itself (a
    fraction of 1 leaves the stage as it is)."""
    if fraction == 1.0:
        return stage
    own = {k: fraction * float(traffic[k]) for k in SCALED_TRAFFIC_KEYS if k in traffic and k not in stage}
    return {**stage, **own}
