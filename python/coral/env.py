"""Gymnasium environments over the Rust batch env.

* :class:`coral.vec_env.CoralVecEnv` — a stable-baselines3 ``VecEnv`` of N
  environments stepped in parallel in Rust (what PPO trains on).
* :class:`CoralEnv` — a single ``gymnasium.Env``, registered as
  ``coral/Grid-v0``, ``coral/Compact-v0``, ``coral/Suburb-v0`` (one per
  built-in town preset) and ``coral/Town-v0`` (pass ``town=`` or ``world=``).

The simulator returns raw per-step quantities (``quantity_names()``); a
reward function turns them into rewards, vectorised over envs (see
:class:`RewardFn`). Observations follow the paper's layout, exposed with
named stream slices by :class:`ObservationLayout`.
"""

from __future__ import annotations

import json
import os
import sys
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol, Sequence, Union, runtime_checkable

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from coral._sim import (DEFAULT_PRESET, BatchEnv, EpisodeError, InputError, World, observation_layout, quantity_names,
                        termination_reasons)

#: Steer in [-1, 1], throttle and brake in [0, 1] (the paper's action space).
ACTION_LOW = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], dtype=np.float32)

#: Column of each per-step quantity in ``BatchEnv.quantities()``.
QUANTITY = {name: i for i, name in enumerate(quantity_names())}

#: Termination reason code -> name.
REASONS = dict(termination_reasons())

#: Done codes written by the simulator.
RUNNING, TERMINATED, TRUNCATED = 0, 1, 2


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
    from coral.reward import StageAwareReward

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


def has_display() -> bool:
    """Whether a window can be opened (render_mode="human")."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


RENDER_MODES = ("rgb_array", "human")


def check_render_mode(render_mode: str | None) -> None:
    if render_mode is None:
        return
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode {render_mode!r}: expected one of {', '.join(RENDER_MODES)} or None")
    if render_mode == "human" and not has_display():
        raise ValueError("render_mode 'human' needs a display (no DISPLAY or WAYLAND_DISPLAY is set); "
                         "use render_mode='rgb_array' and save the frames")


def list_used_up(n_entries: int) -> EpisodeError:
    return EpisodeError(f"the episode list ({n_entries} entries) is used up: every entry has been played once; "
                        "reset(seed=...) plays it again from the start, or pass loop=True to replay it")


@dataclass(frozen=True)
class ObservationLayout:
    """Where each field and stream of the observation vector lives."""

    n_lidar: int
    fields: tuple[dict[str, Any], ...]

    @classmethod
    def for_bins(cls, n_lidar: int) -> ObservationLayout:
        return cls(n_lidar, tuple(observation_layout(n_lidar)))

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


def _world(world: World | None, town: str | None, town_seed: int) -> World:
    """The world to run: a given one, or `town` — a built-in preset name
    (generated from `town_seed`), ``name:seed``, or a path to a .xodr file."""
    if world is not None:
        if town is not None:
            raise TypeError("pass either world= or town=, not both")
        return world
    if town is None:
        return World.town(DEFAULT_PRESET, town_seed)
    if ":" in town or town.lower().endswith(".xodr"):
        from coral.maps import load_world

        return load_world(town)
    return World.town(town, town_seed)


def _config_json(config: Mapping[str, Any] | str | None) -> str:
    if config is None:
        return "{}"
    if isinstance(config, str):
        return config
    return json.dumps(dict(config))


def _lidar_bins(config_json: str) -> int:
    lidar = json.loads(config_json).get("lidar", {})
    return int(lidar.get("n_bins", 64)) if isinstance(lidar, dict) else 64


class CoralEnv(gym.Env[npt.NDArray[Any], npt.NDArray[Any]]):
    """One coral environment as a ``gymnasium.Env``.

    Episodes end (terminated) at the goal, on collision and by the
    configured termination criteria, and are truncated at the step limit
    (5000 by default), so no TimeLimit wrapper is needed. ``info`` carries
    the step's raw quantities by name and, on an episode's last step, its
    summary (``episode_summary``).

    Episodes: sampled from ``seed`` (the k-th episode of the stream is a
    function of seed and k), or played from ``episodes``, a list of episode
    specs, once, in order (``loop=True`` plays it over and over). The
    simulator starts the next episode as soon as one ends; ``reset()``
    returns that episode rather than skipping it, and ``reset()`` in the
    middle of an episode abandons it for the next one. ``reset(seed=s)``
    restarts the stream from seed ``s`` (a list from its first entry). Once
    a list is used up, ``reset()`` and ``step()`` raise
    :class:`coral.EpisodeError`.

    :param reward_fn: a reward function (:class:`RewardFn`), which this env
        then owns (one reward object cannot serve two envs), a zero-argument
        factory of one, or None for :func:`default_reward` (the paper's
        stage-aware reward at Stage 4).
    :param render_mode: None, ``"rgb_array"`` (``render()`` returns the
        top-down view ``coral render`` draws, centred on the car, as an
        ``(H, W, 3)`` uint8 array) or ``"human"`` (the same in a window;
        needs a display).
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 20}

    def __init__(
        self,
        *,
        reward_fn: RewardArg = None,
        world: World | None = None,
        town: str | None = None,
        town_seed: int = 0,
        config: Mapping[str, Any] | str | None = None,
        seed: int = 0,
        episodes: Sequence[str] | None = None,
        loop: bool = False,
        render_mode: str | None = None,
        render_size_px: int = 480,
    ) -> None:
        check_render_mode(render_mode)
        cfg = _config_json(config)
        self.world = _world(world, town, town_seed)
        self._n_listed = len(episodes) if episodes is not None else 0
        self.sim = BatchEnv(self.world, 1, cfg, seed=seed, threads=1,
                            episodes=list(episodes) if episodes is not None else None, loop=loop)
        self.layout = ObservationLayout.for_bins(_lidar_bins(cfg))
        self.observation_space = self.layout.space()
        self.action_space = action_space()
        self.reward_fn = claim_reward(reward_fn, self)
        self.render_mode = render_mode
        self._action = np.zeros((1, 3), dtype=np.float32)
        self._ended = False
        self.reward_fn.reset(1)
        self._view: Any = None
        if render_mode is not None:
            from coral.render import LiveView

            self._view = LiveView(self.world, cfg, 1, size_px=render_size_px)
            self._view.start(self.sim, 0)

    def _check_active(self) -> None:
        if not self.sim.active()[0]:
            raise list_used_up(self._n_listed)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        self.sim.reset(seed)
        self._check_active()
        self.reward_fn.reset(1)
        self._ended = False
        if self._view is not None:
            self._view.start(self.sim, 0)
        return self.sim.obs()[0].copy(), {"episode": self.sim.episode(0)}

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action)
        if a.shape != (3,):
            raise InputError(f"action must have shape (3,), got {a.shape}")
        if a.dtype.kind not in "iuf":
            raise InputError(f"action must be numeric, got dtype {a.dtype}")
        self._check_active()
        np.copyto(self._action[0], a, casting="unsafe")
        self._ended = self.sim.step(self._action) > 0
        done = self.sim.done()
        reward = float(np.asarray(self.reward_fn(self.sim.quantities(), done, self.sim.reasons()))[0])
        q = self.sim.quantities()[0]
        info: dict[str, Any] = {name: float(q[i]) for name, i in QUANTITY.items()}
        if self._view is not None:
            self._view.record(self.sim, 0, ended=self._ended)
        if done[0] != RUNNING:
            info["episode_summary"] = self.sim.summaries()[0]
            truncated = bool(done[0] == TRUNCATED)
            out = self.sim.terminal_obs()[0].copy(), reward, not truncated, truncated, info
        else:
            out = self.sim.obs()[0].copy(), reward, False, False, info
        if self.render_mode == "human":
            self.render()
        return out

    def render(self) -> npt.NDArray[np.uint8] | None:
        """The top-down view of the last observation returned (the finished
        episode's last frame after a terminal step), ``(H, W, 3)`` uint8;
        None without a render mode. In ``"human"`` mode it is also shown."""
        if self._view is None:
            return None
        frame: npt.NDArray[np.uint8] = self._view.image(0)
        if self.render_mode == "human":
            self._view.show(frame)
        return frame

    def camera(self) -> npt.NDArray[np.uint8]:
        """The semantic camera frame that goes with the last observation
        returned, ``(height, width)`` class ids (:data:`coral.CAMERA_CLASSES`):
        the episode's last frame after a terminal or truncated step, as the
        observation is. A copy. Raises :class:`coral.ConfigError` unless the
        config sets ``camera.enabled``."""
        frames = self.sim.terminal_camera() if self._ended else self.sim.camera()
        return frames[0].copy()

    def close(self) -> None:
        release_reward(self.reward_fn, self)
        if self._view is not None:
            self._view.close()
        super().close()


def register_envs() -> None:
    """Registers the gymnasium ids (idempotent)."""
    from coral._sim import town_presets

    for preset in town_presets():
        env_id = f"coral/{preset.capitalize()}-v0"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="coral.env:CoralEnv", kwargs={"town": preset})
    if "coral/Town-v0" not in gym.registry:
        gym.register(id="coral/Town-v0", entry_point="coral.env:CoralEnv")
