"""The multi-stream actor-critic of the paper ("Multi-Stream Actor-Critic
Policy Network") as a stable-baselines3 policy configuration.

Each observation stream has its own small MLP (telemetry 4 -> 32, route
26 -> 64, rules 5 -> 32, LiDAR n -> 64); the embeddings are concatenated
(192 values, 128 without LiDAR) and fused by 192 -> 1024 -> 512 -> 256. The
actor and the critic share the fused features and have separate heads
256 -> 128 -> 64; the actor parameterises a diagonal Gaussian over steer,
throttle and brake (stable-baselines3's default for a Box action space).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from coral.config import PolicyNet
from coral.sim.layout import ObservationLayout

ACTIVATION: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def _mlp(sizes: list[int], act: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes, sizes[1:]):
        layers += [nn.Linear(a, b), act()]
    return nn.Sequential(*layers)


class MultiStreamExtractor(BaseFeaturesExtractor):
    """Per-stream encoders and the fusion MLP.

    A stream encoder is two layers, in -> d -> d ("lightweight MLP"; the
    paper gives only the embedding sizes).
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        streams: dict[str, tuple[int, int]],
        dims: dict[str, int],
        fusion: list[int],
        activation: str = "relu",
    ) -> None:
        super().__init__(observation_space, features_dim=fusion[-1])
        act = ACTIVATION[activation]
        self.slices = {name: slice(a, b) for name, (a, b) in streams.items() if b > a}
        self.encoders = nn.ModuleDict(
            {name: _mlp([sl.stop - sl.start, dims[name], dims[name]], act) for name, sl in self.slices.items()}
        )
        fused_in = sum(dims[name] for name in self.slices)
        self.fusion = _mlp([fused_in, *fusion], act)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        parts = [enc(obs[:, self.slices[name]]) for name, enc in self.encoders.items()]
        return self.fusion(torch.cat(parts, dim=1))


def policy_kwargs(net: PolicyNet, layout: ObservationLayout) -> dict[str, Any]:
    """Keyword arguments for ``PPO("MlpPolicy", ..., policy_kwargs=...)``."""
    streams = {name: (sl.start, sl.stop) for name, sl in layout.streams.items()}
    dims = {"telemetry": net.telemetry_dim, "route": net.route_dim, "rules": net.rules_dim, "lidar": net.lidar_dim}
    return {
        "features_extractor_class": MultiStreamExtractor,
        "features_extractor_kwargs": {"streams": streams, "dims": dims, "fusion": list(net.fusion),
                                      "activation": net.activation},
        "share_features_extractor": True,
        "net_arch": {"pi": list(net.actor), "vf": list(net.critic)},
        "activation_fn": ACTIVATION[net.activation],
    }
