"""The CuRLA-inspired PPO (after Uppuluri et al. 2025): VAE latent (64) +
[steer, throttle, speed] + the route block;
:class:`coral.rewards.baselines.CuRLAReward` (its collision penalty from
Stage 2); episodes also end after 5 s at a standstill."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from coral.rewards.baselines import CuRLAReward
from coral.systems.camera import CameraSystem

if TYPE_CHECKING:
    from coral.config import Config


class CuRLAPPO(CameraSystem):
    name = "curla_ppo"
    display_name = "CuRLA-Inspired PPO"
    latent_dim = 64
    aux = ("steer", "throttle", "speed_mps")

    def episode_ends(self, cfg: Config) -> dict[str, Any]:
        return {"stopped_steps": cfg.baselines.curla.stopped_steps}

    def reward(self, cfg: Config, stage: int) -> CuRLAReward:
        return CuRLAReward(cfg.baselines.curla, stage)


SYSTEM = CuRLAPPO()
