"""CORAL: the paper's 99-value state (telemetry 4, route 26, rules 5, LiDAR
64) as the simulator writes it, the stage-aware reward, the multi-stream
actor-critic (:mod:`coral.systems.multistream`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

from coral._sim import BatchEnv
from coral.rewards.stage_aware import StageAwareReward
from coral.sim.layout import ObservationLayout
from coral.envs.observed import F32
from coral.systems.base import ModelSystem, Observer, StageClock, System

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    from coral.config import Config


class SimObserver:
    """The simulator's observation vector as it is."""

    def __init__(self, layout: ObservationLayout) -> None:
        self.dim = layout.dim

    def __call__(self, sim: BatchEnv, rows: Sequence[int] | None = None, terminal: bool = False) -> F32:
        obs = sim.terminal_obs() if terminal else sim.obs()
        return (obs if rows is None else obs[list(rows)]).copy()


class CoralSystem(System):
    name = "coral"
    display_name = "CORAL"

    def env_config(self, cfg: Config) -> dict[str, Any]:
        """The speed-limit episode end, the speed governor, the stop-line
        observation and the waypoint lookahead, where a tuned config turns
        them on (the paper's config adds nothing)."""
        t = cfg.train
        out: dict[str, Any] = {}
        if t.overspeed_end_mps > 0:
            out["overspeed_mps"] = t.overspeed_end_mps
        if t.speed_governor_mps > 0:
            out["vehicle"] = {"max_speed_mps": t.speed_governor_mps}
        if t.stop_line_observation:
            out["observation"] = {"stop_line_distance": True}
        if cfg.reward.route.waypoint_lookahead_m > 0:
            out["waypoint_lookahead_m"] = cfg.reward.route.waypoint_lookahead_m
        return out

    def red_light_end(self, cfg: Config) -> bool:
        return cfg.train.red_light_end

    def reward(self, cfg: Config, stage: int) -> StageAwareReward:
        return StageAwareReward(cfg.reward, stage)

    def set_reward_stage(self, reward: Any, cur: StageClock, step: int) -> None:
        # The reward schedule (which the factorial ablation can hold at
        # Stage 4) and the rule term's ramp-in.
        reward.set_stage(cur.reward_stage(step), cur.rule_ramp(step))

    def policy_kwargs(self, cfg: Config, layout: ObservationLayout) -> dict[str, Any]:
        from coral.systems.multistream import policy_kwargs  # torch: only when training

        return policy_kwargs(cfg.policy, layout)

    def observer(self, cfg: Config, layout: ObservationLayout, vae: Any | None) -> Observer:
        return SimObserver(layout)

    def observe(self, vec: VecEnv, observer: Observer) -> VecEnv:
        return vec  # the simulator's vector is the observation

    def playing(self, cfg: Config, observer: Observer) -> ModelSystem:
        return ModelSystem(self.name, self.lidar_bins(cfg), self.model_env(cfg), None, cfg.ppo.action_space)


SYSTEM = CoralSystem()
