"""Policy observations built from a batch env's arrays, for systems whose
policy does not see the simulator's vector as it is (the VecEnv that puts
them where PPO reads them is :class:`coral.envs.vec_env.ObservedVecEnv`).
No stable-baselines3 here, so that playing an exported policy needs none."""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np
import numpy.typing as npt

from coral._sim import BatchEnv

F32 = npt.NDArray[np.float32]


class Observer(Protocol):
    """Policy observations from a batch env's current arrays."""

    dim: int

    def __call__(self, sim: BatchEnv, rows: Sequence[int] | None = None, terminal: bool = False) -> F32: ...
