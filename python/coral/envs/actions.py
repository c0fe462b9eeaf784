"""The policy's action space (``ppo.action_space``) and how its actions
become the simulator's (steer, throttle, brake).

``steer_throttle_brake`` is the paper's: the policy acts on the simulator's
three actions directly. ``steer_accel`` is two actions in [-1, 1], steer and
one acceleration whose positive part is the throttle and whose negative
part the brake (Roach's ``acc_as_action``): a symmetric box, as
stable-baselines3 recommends, on which "brake while accelerating" cannot be
asked for and "coast" is the centre. The simulator's actions stay the
paper's either way; a saved model records its space (``system.json``) and
is played through it.

Each space maps actions ``a`` to the simulator's as ``a @ linear + |a| @
folded``: exact in float32 (every product is by 0, 0.5 or 1), and the same
two matrices serve numpy here and the ONNX graph of ``coral export``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
import gymnasium as gym
import numpy as np
import numpy.typing as npt

from coral._sim import ConfigError, InputError
from coral.sim.layout import ACTION_HIGH, ACTION_LOW

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class ActionSpace:
    name: str
    #: The policy's action names, in order.
    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    #: (policy dims, 3): the simulator's actions are ``a @ linear + |a| @ folded``.
    linear: tuple[tuple[float, float, float], ...]
    folded: tuple[tuple[float, float, float], ...]

    @property
    def dim(self) -> int:
        return len(self.names)

    def space(self) -> gym.spaces.Box:
        return gym.spaces.Box(np.array(self.low, dtype=np.float32), np.array(self.high, dtype=np.float32),
                              dtype=np.float32)

    @cached_property
    def _matrices(self) -> tuple[F32, F32]:
        # Built once: to_sim runs on every training step.
        return np.array(self.linear, dtype=np.float32), np.array(self.folded, dtype=np.float32)

    def matrices(self) -> tuple[F32, F32]:
        lin, fold = self._matrices
        return lin.copy(), fold.copy()

    def to_sim(self, actions: npt.ArrayLike) -> F32:
        """The simulator's (n, 3) actions for the policy's (n, dim)."""
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != self.dim:
            raise InputError(f"{self.name}: expected actions of shape (n, {self.dim}) ({', '.join(self.names)}), "
                             f"got {a.shape}")
        bad = np.argwhere(~np.isfinite(a))
        if len(bad):
            # Before the mapping spreads it over the simulator's actions.
            i, j = (int(x) for x in bad[0])
            raise InputError(f"{self.name}: action {self.names[j]} of env {i} is {a[i, j]} (must be finite)")
        lin, fold = self._matrices
        out: F32 = a @ lin + np.abs(a) @ fold
        return out


_I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_Z3 = ((0.0, 0.0, 0.0),) * 3

ACTION_SPACES: dict[str, ActionSpace] = {
    s.name: s for s in (
        ActionSpace("steer_throttle_brake", ("steer", "throttle", "brake"), tuple(float(x) for x in ACTION_LOW),
                    tuple(float(x) for x in ACTION_HIGH), _I3, _Z3),
        # throttle = (a + |a|) / 2, brake = (|a| - a) / 2
        ActionSpace("steer_accel", ("steer", "accel"), (-1.0, -1.0), (1.0, 1.0),
                    ((1.0, 0.0, 0.0), (0.0, 0.5, -0.5)), ((0.0, 0.0, 0.0), (0.0, 0.5, 0.5))),
    )
}
#: The paper's, and that of every model saved before the key existed.
DEFAULT_ACTION_SPACE = "steer_throttle_brake"


def get_action_space(name: str) -> ActionSpace:
    try:
        return ACTION_SPACES[name]
    except KeyError:
        raise ConfigError(f"action space {name!r}: one of {', '.join(ACTION_SPACES)}") from None
