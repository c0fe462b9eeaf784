"""Rewards: functions of the simulator's per-step quantities, vectorised
over envs (:class:`coral.rewards.base.RewardFn`). The paper's stage-aware
reward (:mod:`coral.rewards.stage_aware`) and the two camera baselines'
(:mod:`coral.rewards.baselines`)."""

from coral.rewards.base import RewardFn, default_reward
from coral.rewards.baselines import CuRLAReward, E2EReward
from coral.rewards.stage_aware import StageAwareReward

__all__ = ["CuRLAReward", "E2EReward", "RewardFn", "StageAwareReward", "default_reward"]
