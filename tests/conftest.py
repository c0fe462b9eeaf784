"""Shared fixtures for the Python tests."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from coral import DEFAULT_PRESET, World
from coral.sim.quantities import QUANTITY


class ProgressReward:
    """A test reward: metres of route progress per step (stateless)."""

    def __init__(self) -> None:
        self.resets = 0

    def __call__(
        self, quantities: npt.NDArray[np.float32], done: npt.NDArray[np.uint8], reasons: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.float32]:
        return quantities[:, QUANTITY["progress"]].astype(np.float32)

    def reset(self, n_envs: int) -> None:
        self.resets += 1


@pytest.fixture(scope="session")
def world() -> World:
    return World.town(DEFAULT_PRESET, 0)


@pytest.fixture
def reward() -> ProgressReward:
    return ProgressReward()
