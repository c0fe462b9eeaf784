"""What a reward is to an env: the :class:`RewardFn` protocol, the default
reward, and the rule that one reward object (which keeps per-env state)
serves one env."""

from __future__ import annotations

import weakref
from typing import Any, Callable, Protocol, Union, runtime_checkable

import numpy as np
import numpy.typing as npt

@runtime_checkable
class RewardFn(Protocol):
    """Turns one step's per-env quantities into rewards.

    Called once per batch step with ``quantities`` of shape
    ``(n_envs, N_QUANTITIES)`` (columns in :data:`QUANTITY` order), the done
    codes (0 running, 1 terminated, 2 truncated) and the termination reason
    codes (:data:`REASONS`). Returns ``(n_envs,)`` float rewards. The arrays
    are overwritten by the next step. Stateful rewards reset their state of
    an env where its done code is non-zero (its next step starts a new
    episode), and of all envs in :meth:`reset`.
    """

    def __call__(
        self, quantities: npt.NDArray[np.float32], done: npt.NDArray[np.uint8], reasons: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.float32]: ...

    def reset(self, n_envs: int) -> None: ...


#: What an env's ``reward_fn`` may be: a reward object (the env becomes its
#: only user), a zero-argument factory returning one, or None for the
#: default (:func:`default_reward`).
RewardArg = Union[RewardFn, Callable[[], RewardFn], None]

#: The stage whose weights the default reward uses: Stage 4, the paper's
#: full task (100-150 m routes, every term weighted), which is also the
#: route length of the simulator's default stage.
DEFAULT_REWARD_STAGE = 4

# reward object -> the env that uses it (weakly: a closed or collected env
# frees its reward).
_REWARD_OWNERS: "weakref.WeakKeyDictionary[Any, weakref.ReferenceType[Any]]" = weakref.WeakKeyDictionary()


def default_reward(stage: int = DEFAULT_REWARD_STAGE) -> RewardFn:
    """The paper's stage-aware reward (``configs/coral.toml``) at ``stage``."""
    from coral.config import load_config
    from coral.rewards.stage_aware import StageAwareReward

    return StageAwareReward(load_config().reward, stage)


def claim_reward(reward_fn: RewardArg, owner: object) -> RewardFn:
    """The reward function ``owner`` (an env) will use, made its own.

    Rewards keep per-env state (idle counters, previous actions, episode
    sums), so one object must not serve two envs: a reward object already
    used by another live env is refused with :class:`ValueError`. A
    zero-argument callable is called for a fresh reward; None gives
    :func:`default_reward`."""
    if reward_fn is None:
        reward: Any = default_reward()
    elif isinstance(reward_fn, RewardFn):
        reward = reward_fn
    elif callable(reward_fn):
        reward = reward_fn()  # type: ignore[call-arg]
        if not isinstance(reward, RewardFn):
            raise TypeError(f"reward_fn factory returned {type(reward).__name__}, not a reward function "
                            "(a callable with a reset(n_envs) method)")
    else:
        raise TypeError(f"reward_fn must be a reward function or a factory of one, got {type(reward_fn).__name__}")
    try:
        prev = _REWARD_OWNERS.get(reward)
    except TypeError:  # not weak-referenceable: cannot be tracked, cannot be checked
        return reward
    other = prev() if prev is not None else None
    if other is not None and other is not owner:
        raise ValueError(
            f"this {type(reward).__name__} already serves another env ({type(other).__name__}); rewards keep "
            "per-env state, so give each env its own: reward_fn=lambda: StageAwareReward(cfg, stage), "
            "copy.deepcopy(reward), or leave reward_fn out for the default")
    _REWARD_OWNERS[reward] = weakref.ref(owner)
    return reward


def release_reward(reward: RewardFn, owner: object) -> None:
    """Frees ``reward`` for another env once ``owner`` is closed."""
    try:
        prev = _REWARD_OWNERS.get(reward)
        if prev is not None and prev() is owner:
            del _REWARD_OWNERS[reward]
    except TypeError:
        pass


def reward_state(reward: object) -> dict[str, np.ndarray]:
    """The per-env state of a reward object, for an exact checkpoint: its
    numpy-array attributes (idle counters, previous actions, ...) and the
    arrays of its dict attributes (per-episode sums), keyed
    ``"attr"`` / ``"attr/key"``."""
    out: dict[str, np.ndarray] = {}
    for name, value in vars(reward).items():
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
        elif isinstance(value, dict) and value and all(isinstance(v, np.ndarray) for v in value.values()):
            out.update({f"{name}/{k}": v.copy() for k, v in value.items()})
    return out


def load_reward_state(reward: object, state: dict[str, np.ndarray]) -> None:
    """Puts back what :func:`reward_state` took (the reward already built
    for the same number of envs)."""
    for key, value in state.items():
        name, _, sub = key.partition("/")
        if not hasattr(reward, name):
            raise ValueError(f"reward state has {key!r}, which {type(reward).__name__} does not hold")
        if sub:
            getattr(reward, name)[sub] = value.copy()
        else:
            setattr(reward, name, value.copy())
