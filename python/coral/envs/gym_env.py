"""Gymnasium environments over the Rust batch env.

* :class:`coral.envs.CoralVecEnv` — a stable-baselines3 ``VecEnv`` of N
  environments stepped in parallel in Rust (what PPO trains on).
* :class:`CoralEnv` — a single ``gymnasium.Env``, registered as
  ``coral/Grid-v1``, ``coral/Compact-v1``, ``coral/Suburb-v1`` (one per
  built-in town preset) and ``coral/Town-v1`` (pass ``town=`` or ``world=``),
  on the default (dynamic) car; the ``-v0`` ids keep the earlier kinematic
  car.

The simulator returns raw per-step quantities (``quantity_names()``); a
reward function turns them into rewards, vectorised over envs (see
:class:`RewardFn`). Observations follow the paper's layout, exposed with
named stream slices by :class:`ObservationLayout`.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from coral._sim import DEFAULT_PRESET, BatchEnv, EpisodeError, InputError, World
from coral.rewards.base import RewardArg, RewardFn, claim_reward, release_reward
from coral.sim.layout import ObservationLayout, action_space
from coral.sim.quantities import QUANTITY, RUNNING, TRUNCATED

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
        from coral.sim.maps import load_world

        return load_world(town)
    return World.town(town, town_seed)


def _config_json(config: Mapping[str, Any] | str | None) -> str:
    if config is None:
        return "{}"
    if isinstance(config, str):
        return config
    return json.dumps(dict(config))



@dataclass
class Built:
    """What both env classes are made of."""

    world: World
    sim: BatchEnv
    layout: ObservationLayout
    reward: RewardFn
    view: Any


def build(owner: object, n_envs: int, reward_fn: RewardArg, world: World | None, town: str | None, town_seed: int,
          config: Mapping[str, Any] | str | None, seed: int, threads: int, episodes: Sequence[str] | None,
          loop: bool, render_mode: str | None, render_size_px: int) -> Built:
    """The batch env, observation layout, reward (owned by ``owner``) and
    top-down view (with a render mode) of a :class:`CoralEnv` or
    :class:`coral.envs.CoralVecEnv`."""
    check_render_mode(render_mode)
    cfg = _config_json(config)
    w = _world(world, town, town_seed)
    sim = BatchEnv(w, n_envs, cfg, seed=seed, threads=threads,
                   episodes=list(episodes) if episodes is not None else None, loop=loop)
    view = None
    if render_mode is not None:
        from coral.envs.topdown import LiveView

        view = LiveView(w, cfg, n_envs, size_px=render_size_px)
        for i in range(n_envs):
            view.start(sim, i)
    return Built(w, sim, ObservationLayout.for_env(json.loads(cfg)), claim_reward(reward_fn, owner), view)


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
        b = build(self, 1, reward_fn, world, town, town_seed, config, seed, 1, episodes, loop, render_mode,
                  render_size_px)
        self.world, self.sim, self.layout, self.reward_fn, self._view = b.world, b.sim, b.layout, b.reward, b.view
        self._n_listed = len(episodes) if episodes is not None else 0
        self.observation_space = self.layout.space()
        self.action_space = action_space()
        self.render_mode = render_mode
        self._action = np.zeros((1, 3), dtype=np.float32)
        self._ended = False
        self.reward_fn.reset(1)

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


def kinematic_env(**kwargs: Any) -> CoralEnv:
    """A :class:`CoralEnv` on the earlier kinematic car (the ``-v0`` ids):
    ``vehicle.model = "kinematic"`` merged into the given config."""
    cfg = json.loads(_config_json(kwargs.pop("config", None)))
    cfg["vehicle"] = {"model": "kinematic", **dict(cfg.get("vehicle") or {})}
    return CoralEnv(config=cfg, **kwargs)


def register_envs() -> None:
    """Registers the gymnasium ids (idempotent): ``coral/<Town>-v1`` on the
    default car (dynamic, tyre friction) for every built-in town and
    ``coral/Town-v1`` (pass ``town=`` or ``world=``); the ``-v0`` ids keep
    the earlier kinematic car, so results made with them reproduce."""
    from coral._sim import town_presets

    for version, entry in (("v1", "coral.envs.gym_env:CoralEnv"), ("v0", "coral.envs.gym_env:kinematic_env")):
        for preset in town_presets():
            env_id = f"coral/{preset.capitalize()}-{version}"
            if env_id not in gym.registry:
                gym.register(id=env_id, entry_point=entry, kwargs={"town": preset})
        if f"coral/Town-{version}" not in gym.registry:
            gym.register(id=f"coral/Town-{version}", entry_point=entry)
