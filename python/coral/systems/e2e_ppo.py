"""E2E PPO (after Zhao et al. 2024): VAE latent (95) of the semantic front
camera + [throttle, speed, normalized speed, normalized lane offset,
normalized lane heading error] + the route block; the lane-centred reward
of :class:`coral.rewards.baselines.E2EReward`; episodes also end on leaving
the lane by more than 3 m and on overspeed."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from coral.rewards.baselines import E2EReward
from coral.systems.camera import AuxScales, CameraSystem

if TYPE_CHECKING:
    from coral.config import Config


class E2EPPO(CameraSystem):
    name = "e2e_ppo"
    display_name = "E2E PPO"
    latent_dim = 95
    aux = ("throttle", "speed_mps", "speed_norm", "lane_offset_norm", "lane_heading_norm")

    def episode_ends(self, cfg: Config) -> dict[str, Any]:
        e = cfg.baselines.e2e
        return {"lane_departure_m": e.lane_departure_m, "overspeed_mps": e.overspeed_mps}

    def aux_scales(self, cfg: Config) -> AuxScales:
        """The reward's own limits, so 1.0 is where the reward reaches 0."""
        e = cfg.baselines.e2e
        return AuxScales(speed_mps=e.speed_high_mps, lane_offset_m=e.centring_max_m, lane_heading_deg=e.angle_max_deg)

    def reward(self, cfg: Config, stage: int) -> E2EReward:
        return E2EReward(cfg.baselines.e2e, stage)


SYSTEM = E2EPPO()
