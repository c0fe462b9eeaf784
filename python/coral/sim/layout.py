"""The observation vector's layout (the paper's four streams) and the
action box, as the simulator defines them (``crates/coral-sim/src/layout.rs``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from coral._sim import observation_layout

#: Steer in [-1, 1], throttle and brake in [0, 1] (the paper's action space).
ACTION_LOW = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], dtype=np.float32)


@dataclass(frozen=True)
class ObservationLayout:
    """Where each field and stream of the observation vector lives."""

    n_lidar: int
    fields: tuple[dict[str, Any], ...]

    @classmethod
    def for_bins(cls, n_lidar: int) -> ObservationLayout:
        """The paper's layout at ``n_lidar`` bins."""
        return cls(n_lidar, tuple(observation_layout(n_lidar)))

    @classmethod
    def for_env(cls, env_config: Mapping[str, Any]) -> ObservationLayout:
        """The layout of an env built with ``env_config``: its LiDAR bins
        (default 64) and its ``observation`` options (the simulator refuses
        unknown ones when the env is built)."""
        lidar = env_config.get("lidar") or {}
        opts = env_config.get("observation") or {}
        n = int(lidar.get("n_bins", 64))
        return cls(n, tuple(observation_layout(n, stop_line_distance=bool(opts.get("stop_line_distance", False)))))

    @property
    def dim(self) -> int:
        return sum(int(f["count"]) for f in self.fields)

    def field(self, name: str) -> slice:
        for f in self.fields:
            if f["name"] == name:
                return slice(f["offset"], f["offset"] + f["count"])
        raise KeyError(f"no observation field {name!r}; fields: {[f['name'] for f in self.fields]}")

    def stream(self, name: str) -> slice:
        """Slice of a stream: 'telemetry', 'route', 'rules' or 'lidar'."""
        parts = [f for f in self.fields if f["stream"] == name]
        if not parts:
            raise KeyError(f"no observation stream {name!r}; streams: telemetry, route, rules, lidar")
        return slice(parts[0]["offset"], parts[-1]["offset"] + parts[-1]["count"])

    @property
    def streams(self) -> dict[str, slice]:
        names = ("telemetry", "route", "rules", "lidar")
        return {n: self.stream(n) for n in names if any(f["stream"] == n and f["count"] > 0 for f in self.fields)}

    def space(self) -> gym.spaces.Box:
        lo = np.concatenate([np.full(f["count"], f["lo"], dtype=np.float32) for f in self.fields])
        hi = np.concatenate([np.full(f["count"], f["hi"], dtype=np.float32) for f in self.fields])
        return gym.spaces.Box(lo, hi, dtype=np.float32)


def action_space() -> gym.spaces.Box:
    return gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
