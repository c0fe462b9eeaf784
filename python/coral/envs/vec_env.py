"""stable-baselines3 ``VecEnv`` over the Rust batch env (what PPO trains on)."""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn, VecEnvWrapper

from coral._sim import BatchEnv, ConfigError, InputError, World, default_config
from coral.sim.quantities import TRUNCATED
from coral.sim.layout import action_space
from coral.rewards.base import RewardArg, release_reward
from coral.envs.gym_env import _config_json, build, list_used_up
from coral.envs.actions import ActionSpace
from coral.envs.observed import F32, Observer


class CoralVecEnv(VecEnv):
    """N coral environments as one stable-baselines3 ``VecEnv``.

    Follows the contract PPO relies on: envs reset automatically when an
    episode ends; ``infos[i]["terminal_observation"]`` holds the last
    observation of the finished episode and ``infos[i]["TimeLimit.truncated"]``
    tells a step-limit truncation (bootstrapped) from a terminal state.
    Finished envs also get ``infos[i]["episode_summary"]`` (termination
    reason, success, route completion, mean lateral deviation, lane
    invasions, red-light encounters and violations, ...).

    :param world: a :class:`coral.World` (built-in town or loaded map); or
    :param town: a built-in town preset (default ``coral.DEFAULT_PRESET``)
        generated from ``town_seed``, or a path to an OpenDRIVE .xodr file.
    :param reward_fn: turns per-step quantities into rewards
        (:class:`coral.rewards.base.RewardFn`); this VecEnv then owns it (one reward
        object cannot serve two envs). A zero-argument factory of one is
        called once; None gives the paper's reward at Stage 4
        (:func:`coral.rewards.base.default_reward`).
    :param config: environment config (dict or JSON; unknown keys rejected),
        see ``coral.default_config()``.
    :param seed: base seed; env i samples its episodes from its own stream
        (`coral.derive_seed(seed, "train", i)`), unrelated to other seeds' streams.
    :param threads: worker threads for stepping (0 = all cores).
    :param episodes: episode specs (JSON) to play instead of sampling, each
        once: env i plays a contiguous block of ``(len + i) // n_envs``
        entries in order (the episode counts stable-baselines3's
        ``evaluate_policy(n_eval_episodes=len)`` expects per env). An env
        whose block is done sits idle (reward 0, never done, ``infos[i]
        ["idle"] = True``) until the whole list is played; then ``step()``
        and ``reset()`` raise :class:`coral.EpisodeError`.
    :param loop: replay each env's block over and over instead.
    :param record: keep every env's actions since its episode began, so
        that :meth:`snapshot` can capture the batch and :meth:`restore` put
        it back exactly (training checkpoints).
    :param render_mode: None or ``"rgb_array"``: ``render()`` tiles the
        envs' top-down views, ``get_images()`` returns them (what
        ``VecVideoRecorder`` records).

    ``reset()`` keeps episodes that have not been stepped yet (after an
    auto-reset, or right after construction) and starts the next one in
    envs that are mid-episode; ``seed(s)`` before ``reset()`` restarts every
    stream.
    """

    def __init__(
        self,
        n_envs: int = 16,
        *,
        reward_fn: RewardArg = None,
        world: World | None = None,
        town: str | None = None,
        town_seed: int = 0,
        config: Mapping[str, Any] | str | None = None,
        seed: int = 0,
        threads: int = 0,
        episodes: Sequence[str] | None = None,
        loop: bool = False,
        render_mode: str | None = None,
        render_size_px: int = 320,
        record: bool = False,
    ) -> None:
        if render_mode == "human":
            raise ValueError("CoralVecEnv renders render_mode='rgb_array' only; show its frames yourself")
        b = build(self, n_envs, reward_fn, world, town, town_seed, config, seed, threads, episodes, loop,
                  render_mode, render_size_px)
        self.world, self.sim, self.layout, self.reward_fn, self._view = b.world, b.sim, b.layout, b.reward, b.view
        self.render_mode = render_mode
        # A list played once can leave envs idle; their rewards are zeroed.
        self._n_listed = len(episodes) if episodes is not None and not loop else 0
        # With `record`: the action batches since the oldest live episode
        # began (global step of rec[0]: rec_base) and where each env's began.
        self._record = record
        self._rec: list[npt.NDArray[np.float32]] = []
        self._rec_base = 0
        self._t = 0
        self._ep_start = np.zeros(n_envs, dtype=np.int64)
        # (global step, stage JSON): the stage in force from that step on.
        stage0 = json.loads(_config_json(config)).get("stage", json.loads(default_config())["stage"])
        self._stage_log: list[tuple[int, str]] = [(0, json.dumps(stage0))]
        self._base_seed = seed
        self._actions = np.zeros((n_envs, 3), dtype=np.float32)
        self._env_indices = range(n_envs)
        # The binding's per-step arrays are allocated once and overwritten in
        # place, so one reference to each serves every step.
        self._obs = self.sim.obs()
        self._terminal = self.sim.terminal_obs()
        self._quantities = self.sim.quantities()
        self._done = self.sim.done()
        self._reasons = self.sim.reasons()
        # Camera frames exist only with ``camera.enabled`` in the config.
        self._camera: npt.NDArray[np.uint8] | None
        self._terminal_camera: npt.NDArray[np.uint8] | None
        try:
            self._camera, self._terminal_camera = self.sim.camera(), self.sim.terminal_camera()
        except ConfigError:
            self._camera = self._terminal_camera = None
        super().__init__(n_envs, self.layout.space(), action_space())
        self.reward_fn.reset(n_envs)

    # -- VecEnv contract ----------------------------------------------------

    def reset(self) -> npt.NDArray[np.float32]:
        seed = self._seeds[0]
        if seed is not None:
            self._base_seed = int(seed)
        self.sim.reset(seed)
        if self._n_listed and not any(self.sim.active()):
            raise list_used_up(self._n_listed)
        self.reward_fn.reset(self.num_envs)
        self._reset_seeds()
        self._reset_options()
        self._rec, self._rec_base = [], self._t
        self._ep_start[:] = self._t
        if self._view is not None:
            for i in range(self.num_envs):
                self._view.start(self.sim, i)
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        # PPO hands over a fresh float32 array of the right shape every step:
        # take it without numpy's slower general checks (the step's hot path).
        a = actions
        if type(a) is not np.ndarray or a.dtype != np.float32 or a.shape != self._actions.shape:
            a = np.asarray(actions)
            if a.shape != (self.num_envs, 3):
                raise InputError(f"actions must have shape ({self.num_envs}, 3), got {a.shape}")
            if a.dtype.kind not in "iuf":
                raise InputError(f"actions must be numeric, got dtype {a.dtype}")
        np.copyto(self._actions, a, casting="unsafe")

    def step_wait(self) -> VecEnvStepReturn:
        sim = self.sim
        idle: list[int] = []
        if self._n_listed:
            idle = [i for i, a in enumerate(sim.active()) if not a]
            if len(idle) == self.num_envs:
                raise list_used_up(self._n_listed)
        ended = sim.step(self._actions)
        done = self._done
        if self._record:
            self._rec.append(self._actions.copy())
            self._t += 1
            if ended:
                self._ep_start[np.flatnonzero(done)] = self._t
            if len(self._rec) > 512 and self._t % 512 == 0:
                oldest = int(self._ep_start.min())
                del self._rec[: oldest - self._rec_base]
                self._rec_base = oldest
        rewards = np.asarray(self.reward_fn(self._quantities, done, self._reasons), dtype=np.float32)
        obs = self._obs.copy()
        infos: list[dict[str, Any]] = [{} for _ in self._env_indices]
        for i in idle:
            rewards[i] = 0.0
            infos[i]["idle"] = True
        if self._view is not None:
            for i in self._env_indices:
                if i not in idle:
                    self._view.record(sim, i, ended=bool(done[i]))
        if ended:
            summaries = sim.summaries()
            terms = getattr(self.reward_fn, "finished_terms", None)
            for i in np.flatnonzero(done).tolist():
                info = infos[i]
                info["terminal_observation"] = self._terminal[i].copy()
                info["TimeLimit.truncated"] = int(done[i]) == TRUNCATED
                info["episode_summary"] = summaries[i]
                if terms is not None and i in terms:
                    info["reward_terms"] = terms.pop(i)
        return obs, rewards, done.astype(bool), infos

    def close(self) -> None:
        release_reward(self.reward_fn, self)

    # -- exact checkpoints ------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Every env's stream position, current episode (JSON) and the
        actions applied since it began: what :meth:`restore` needs to put
        the batch back exactly. Needs ``record=True``."""
        if not self._record:
            raise ConfigError("snapshot() needs CoralVecEnv(record=True)")
        episodes = [self.sim.episode(i) for i in self._env_indices]
        actions = []
        for i in self._env_indices:
            rows = self._rec[int(self._ep_start[i]) - self._rec_base:]
            actions.append(np.stack([r[i] for r in rows]) if rows else np.zeros((0, 3), dtype=np.float32))
        stages = []
        for i in self._env_indices:
            s0 = int(self._ep_start[i])
            first = max(k for k, (t, _) in enumerate(self._stage_log) if t <= s0)
            stages.append([(0, self._stage_log[first][1])]
                          + [(t - s0, doc) for t, doc in self._stage_log[first + 1:]])
        return {"started": list(self.sim.started()), "episodes": episodes, "actions": actions, "stages": stages}

    def restore(self, snap: dict[str, Any]) -> None:
        """Puts every env back to a :meth:`snapshot` (of a batch built with
        the same world, config and seed): the simulator replays each env's
        actions from its episode's start."""
        started, episodes, actions = snap["started"], snap["episodes"], snap["actions"]
        if not (len(started) == len(episodes) == len(actions) == self.num_envs):
            raise ConfigError(f"snapshot of {len(started)} envs, this VecEnv has {self.num_envs}")
        for i in self._env_indices:
            if episodes[i] is None:
                raise ConfigError(f"snapshot: env {i} has no episode (an exhausted list cannot be restored)")
            self.sim.restore(i, int(started[i]), episodes[i], np.ascontiguousarray(actions[i], dtype=np.float32),
                             [(int(k), str(doc)) for k, doc in snap["stages"][i]])
        longest = max(len(a) for a in actions)
        self._rec = [np.zeros((self.num_envs, 3), dtype=np.float32) for _ in range(longest)]
        for i, a in enumerate(actions):
            for k, row in enumerate(a):
                self._rec[longest - len(a) + k][i] = row
            self._ep_start[i] = longest - len(a)
        self._rec_base, self._t = 0, longest
        # The stage history within the window, in the restored time frame
        # (every env shares it), for the next snapshot.
        log = sorted({(longest - len(a) + int(k), str(doc)) for a, st in zip(actions, snap["stages"]) for k, doc in st})
        self._stage_log = [(0, log[0][1])] + log[1:]

    def get_images(self) -> Sequence[npt.NDArray[np.uint8] | None]:
        """Every env's top-down view (``render_mode="rgb_array"``), each
        ``(H, W, 3)`` uint8; Nones without a render mode."""
        if self._view is None:
            return [None for _ in self._env_indices]
        return [self._view.image(i) for i in self._env_indices]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Per-env attributes: ``episode`` (current episode spec as JSON),
        ``render_mode``; any other name is read from this VecEnv."""
        idx = self._get_indices(indices)
        if attr_name == "episode":
            return [self.sim.episode(int(i)) for i in idx]
        if attr_name == "render_mode":
            return [self.render_mode for _ in idx]
        if not hasattr(self, attr_name):
            raise AttributeError(f"CoralVecEnv has no attribute {attr_name!r}")
        return [getattr(self, attr_name) for _ in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(
            f"cannot set {attr_name!r} per env: coral envs share one configuration; "
            "use set_stage() for curriculum settings"
        )

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        """Calls a method of this VecEnv once per selected env index (coral
        envs share their state, so e.g. ``set_stage`` applies to all)."""
        idx = self._get_indices(indices)
        method = getattr(self, method_name, None)
        if method is None or not callable(method):
            raise AttributeError(f"CoralVecEnv has no method {method_name!r}")
        return [method(*method_args, **method_kwargs) for _ in idx]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # -- coral --------------------------------------------------------------

    def set_stage(self, stage: Mapping[str, Any] | str) -> None:
        """Sets the curriculum stage parameters (route distances, termination
        tolerances, off-route criterion) of every env."""
        doc = stage if isinstance(stage, str) else json.dumps(dict(stage))
        self.sim.set_stage(doc)
        if self._record:
            self._stage_log.append((self._t, doc))

    def quantities(self) -> npt.NDArray[np.float32]:
        """The last step's raw quantities, ``(n_envs, N_QUANTITIES)``."""
        return self._quantities

    def camera(self) -> npt.NDArray[np.uint8]:
        """The semantic camera frames after the last step or reset,
        ``(n_envs, height, width)`` class ids (:data:`coral.CAMERA_CLASSES`);
        overwritten by every step. Raises :class:`coral.ConfigError` unless
        the config sets ``camera.enabled``."""
        return self._camera if self._camera is not None else self.sim.camera()

    def terminal_camera(self) -> npt.NDArray[np.uint8]:
        """The last frames of the episodes that ended on the last step (valid
        where the step's ``dones`` are true), like :meth:`camera`."""
        return self._terminal_camera if self._terminal_camera is not None else self.sim.terminal_camera()

    def autopilot_actions(self) -> npt.NDArray[np.float32]:
        """The reference autopilot's actions for the current state."""
        return self.sim.autopilot_actions().copy()


def observation_space(dim: int) -> gym.spaces.Box:
    return gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


class ObservedVecEnv(VecEnvWrapper):
    """Replaces a :class:`coral.envs.CoralVecEnv`'s observations (and the
    ``terminal_observation`` of finished episodes) with an observer's."""

    def __init__(self, venv: VecEnv, observer: Observer) -> None:
        super().__init__(venv, observation_space=observation_space(observer.dim))
        self.observer = observer
        self.sim: BatchEnv = venv.sim  # type: ignore[attr-defined]

    def reset(self) -> F32:
        self.venv.reset()
        return self.observer(self.sim)

    def step_wait(self) -> VecEnvStepReturn:
        _, rewards, dones, infos = self.venv.step_wait()
        obs = self.observer(self.sim)
        ended = np.flatnonzero(dones)
        if len(ended):
            term = self.observer(self.sim, rows=[int(i) for i in ended], terminal=True)
            for j, i in enumerate(ended):
                infos[i]["terminal_observation"] = term[j]
        return obs, rewards, dones, infos


class ActionSpaceVecEnv(VecEnvWrapper):
    """A VecEnv whose actions are ``space``'s (``ppo.action_space``), passed
    on as the simulator's (:mod:`coral.envs.actions`)."""

    def __init__(self, venv: VecEnv, space: ActionSpace) -> None:
        super().__init__(venv, action_space=space.space())
        self.mapping = space

    def reset(self) -> Any:
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.mapping.to_sim(actions))

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()
