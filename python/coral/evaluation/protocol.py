"""The paper's evaluation protocol: fixed episode lists, played once each
with a deterministic policy under the evaluation-mode termination criteria.

* Episode lists are JSON Lines files, one episode spec (the simulator's
  exact-replay JSON, ``World.sample_episodes``) per line, so ablations can
  replay one list across configurations.
* :func:`evaluate` plays every episode of a list exactly once on one
  ``BatchEnv`` and returns one result per episode, in list order: the
  simulator's episode summary plus ``index`` (position in the list),
  ``map`` (the world's name) and ``episode_seed`` (the spec's seed).
* Episodes end at the goal (within 3 m of the final waypoint), on collision,
  when stuck (< 0.15 m/s for 600 steps, not while waiting at a red light) or
  at the 5000-step timeout (config ``{"mode": "eval"}``). The off-route
  criterion, and so P_off, belongs to a curriculum stage: by default the
  Stage-4 entry of ``configs/coral.toml``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np
import numpy.typing as npt

from coral._sim import BatchEnv, ConfigError, EpisodeError, World
from coral.config import DEFAULT_CONFIG, STAGE_TRAFFIC_KEYS, read_tables
from coral.common.atomic import atomic_open
from coral.common.batches import in_fixed_batches
from coral.sim.layout import ACTION_HIGH, ACTION_LOW
from coral.systems.models import PolicyFn

#: The repository's paper configuration (per-stage settings).
PAPER_CONFIG = DEFAULT_CONFIG

#: A policy: a :data:`coral.systems.models.PolicyFn` (e.g. a :class:`ConstantPolicy`),
#: or "autopilot" / "random" / "constant" (the constant policy at its default throttle).
Policy = Union[PolicyFn, str]

#: The built-in policies :func:`evaluate` takes by name.
BUILTIN_POLICIES = ("autopilot", "random", "constant")

#: Called with (episodes finished, episodes to play).
ProgressFn = Callable[[int, int], None]

#: Called with (env, rows playing, their episodes' list indices, the rows'
#: observations, the policy's actions for them) before each step.
StepHook = Callable[[BatchEnv, Sequence[int], Sequence[int], npt.NDArray[np.float32], npt.NDArray[np.float32]], None]


# -- stages --------------------------------------------------------------------


def load_stages(path: str | Path | None = None) -> list[dict[str, Any]]:
    """The ``[[stage]]`` tables of a CORAL config (a TOML file or a run's
    config.json; default :data:`PAPER_CONFIG`) as StageParams dicts (d_min_m, d_max_m, tolerances,
    off_route, and the stage's own traffic densities where it sets them), stage 0
    first; a missing tolerance key becomes None (criterion inactive)."""
    p = Path(path) if path is not None else PAPER_CONFIG
    try:
        # A run's config.json holds the config as the run read it, its base
        # merged: it stands alone where the run's config.toml names a base
        # that is not beside it.
        doc = json.loads(p.read_text()) if p.suffix == ".json" else read_tables(p)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found (pass a stage explicitly or --config PATH)") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: invalid JSON: {e}") from None
    stages = doc.get("stage")
    if not isinstance(stages, list) or not stages:
        raise ConfigError(f"{p}: no [[stage]] tables")
    out = []
    for k, st in enumerate(stages):
        for key in ("d_min_m", "d_max_m", "off_route"):
            if key not in st:
                raise ConfigError(f"{p}: stage {k}: missing {key}")
        tol = dict(st.get("tolerances", {}))
        for key in ("sidewalk_steps", "off_road_steps", "off_route_steps", "opposite_lane_steps", "stuck_steps"):
            tol.setdefault(key, None)
        params = {"d_min_m": float(st["d_min_m"]), "d_max_m": float(st["d_max_m"]),
                  "tolerances": tol, "off_route": dict(st["off_route"])}
        # Only where set, so that evaluations of the static configs keep
        # their recorded stage parameters.
        params.update({key: st[key] for key in STAGE_TRAFFIC_KEYS if st.get(key) is not None})
        out.append(params)
    return out


def stage_params(k: int = 4, path: str | Path | None = None) -> dict[str, Any]:
    """StageParams of curriculum stage ``k`` (default 4, the paper's
    evaluation mission) from the config at ``path``."""
    stages = load_stages(path)
    if not 0 <= k < len(stages):
        raise ConfigError(f"stage {k}: the config has stages 0..{len(stages) - 1}")
    return stages[k]


def eval_config(stage: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Environment config for evaluation: ``{"mode": "eval"}`` with the
    stage's parameters (default Stage 4) and ``extra`` keys (e.g.
    ``{"lidar": {"n_bins": 32}}``) merged in; ``extra`` may not set mode or
    stage, nor a traffic density where the stage sets its own (the stage's
    would silently win)."""
    cfg: dict[str, Any] = dict(extra or {})
    for key in ("mode", "stage"):
        if key in cfg:
            raise ConfigError(f"eval config: {key!r} is set by the evaluation protocol, not by extra config")
    cfg["mode"] = "eval"
    cfg["stage"] = dict(stage) if stage is not None else stage_params(4)
    for key in STAGE_TRAFFIC_KEYS:
        own = cfg["stage"].get(key)
        if own is not None and key in (cfg.get("traffic") or {}):
            raise ConfigError(f"traffic.{key} = {cfg['traffic'][key]!r}: the stage sets its own "
                              f"{key} = {own!r}, which overrides it; drop one of the two")
    return cfg


# -- episode lists -------------------------------------------------------------


def sample_episode_list(world: World, n: int, d_min_m: float = 100.0, d_max_m: float = 150.0,
                        seed: int = 0) -> list[str]:
    """``n`` episode specs (JSON) on ``world`` with route lengths in
    [d_min_m, d_max_m] metres; the same arguments give the same list."""
    if n < 1:
        raise ConfigError(f"episode count {n}: must be >= 1")
    return world.sample_episodes(n, d_min_m, d_max_m, seed)


def save_episode_list(path: str | Path, episodes: Sequence[str]) -> None:
    """Writes ``episodes`` as JSON Lines (one spec per line), atomically."""
    with atomic_open(path) as f:
        for e in episodes:
            if "\n" in e:
                e = json.dumps(json.loads(e), separators=(",", ":"))
            f.write(e.strip() + "\n")


def load_episode_list(path: str | Path) -> list[str]:
    """Reads a JSON Lines episode list; blank lines are skipped. Raises
    :class:`coral.EpisodeError` naming the file and line of a line that is
    not a JSON object with the spec fields."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise EpisodeError(f"{p}: episode list not found") from None
    out = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as e:
            raise EpisodeError(f"{p}:{lineno}: not JSON ({e.msg} at column {e.colno})") from None
        if not isinstance(doc, dict):
            raise EpisodeError(f"{p}:{lineno}: expected an episode spec (JSON object), got {type(doc).__name__}")
        missing = [k for k in ("map", "seed", "start", "goal", "route") if k not in doc]
        if missing:
            raise EpisodeError(f"{p}:{lineno}: episode spec lacks {', '.join(missing)}")
        out.append(line.strip())
    if not out:
        raise EpisodeError(f"{p}: episode list is empty")
    return out


def episode_info(spec: str) -> dict[str, Any]:
    """Map name, seed and route length (m) of an episode spec."""
    doc = json.loads(spec)
    wps = doc["route"]["waypoints"]
    return {"map": doc["map"], "seed": int(doc["seed"]), "route_m": float(wps[-1]["distance_m"]) if wps else 0.0}


# -- playing a list --------------------------------------------------------------


def act(policy: PolicyFn, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """``policy``'s actions ``(n, 3)`` for ``obs`` ``(n, d)``, called on
    batches of exactly :data:`coral.common.batches.PLAY_ROWS` rows (see
    :func:`coral.common.batches.in_fixed_batches`: why)."""
    def checked(o: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        a = np.asarray(policy(o), dtype=np.float32)
        if a.shape != (len(o), 3):
            raise ConfigError(f"policy returned actions of shape {a.shape}, expected ({len(o)}, 3)")
        return a

    return in_fixed_batches(checked, obs)


class RandomPolicy:
    """Uniform actions in the action box from one generator per episode
    (seeded by the policy seed and the episode's list index), so an
    episode's actions do not depend on the env that plays it."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rngs: dict[int, np.random.Generator] = {}

    def actions(self, playing: Sequence[int | None]) -> npt.NDArray[np.float32]:
        out = np.zeros((len(playing), 3), dtype=np.float32)
        for i, idx in enumerate(playing):
            if idx is None:
                continue
            rng = self.rngs.get(idx)
            if rng is None:
                rng = self.rngs[idx] = np.random.default_rng([self.seed, idx])
            out[i] = rng.uniform(ACTION_LOW, ACTION_HIGH)
        return out

    def forget(self, idx: int) -> None:
        self.rngs.pop(idx, None)


class ConstantPolicy:
    """The same action every step: steer 0, ``throttle`` (default 0.5),
    brake 0. A trivial row for every table: on the grid town's Stage-4
    lists it already reaches a third of the goals, so a learned policy must
    beat it, not only the random one. Deterministic; needs no observation
    (:func:`evaluate` does not compute them for it)."""

    DEFAULT_THROTTLE = 0.5

    def __init__(self, throttle: float = DEFAULT_THROTTLE) -> None:
        t = float(throttle)
        if not (ACTION_LOW[1] <= t <= ACTION_HIGH[1]):
            raise ConfigError(f"constant policy: throttle {throttle!r} is not in [{ACTION_LOW[1]:g}, "
                              f"{ACTION_HIGH[1]:g}]")
        self.throttle = t
        self.action = np.array([0.0, t, 0.0], dtype=np.float32)

    @property
    def label(self) -> str:
        """The policy's name in eval.json and the tables: ``constant 0.5``."""
        return f"constant {self.throttle:g}"

    def actions(self, n: int) -> npt.NDArray[np.float32]:
        return np.ascontiguousarray(np.tile(self.action, (n, 1)))

    def __call__(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return self.actions(int(np.shape(obs)[0]))


def evaluate(
    policy: Policy,
    world: World,
    episodes: Sequence[str],
    *,
    stage: Mapping[str, Any] | None = None,
    n_envs: int = 16,
    progress: ProgressFn | None = None,
    config: Mapping[str, Any] | None = None,
    indices: Sequence[int] | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    on_step: StepHook | None = None,
    seed: int = 0,
    threads: int = 0,
) -> list[dict[str, Any]]:
    """Plays every episode of ``episodes`` exactly once and returns their
    results in list order.

    :param policy: a :data:`coral.systems.models.PolicyFn` (float32 observations
        ``(n, obs_dim)`` -> actions ``(n, 3)``, deterministic), ``"autopilot"``
        (the simulator's reference driver), ``"random"`` (uniform in the
        action box, seeded by ``seed`` and each episode's index),
        ``"constant"`` or a :class:`ConstantPolicy` (one fixed action).
    :param world: the map the episodes were sampled on.
    :param episodes: episode specs (JSON), e.g. from :func:`load_episode_list`.
    :param stage: StageParams dict whose off-route criterion defines P_off
        (default: Stage 4 of ``configs/coral.toml``); its tolerances are
        ignored in evaluation mode.
    :param n_envs: parallel environments (at most one per episode); each
        plays a contiguous block of the list (``BatchEnv`` deals them). The
        policy is called through :func:`act`, so every episode's result is
        the same whatever ``n_envs`` and whichever episodes are played with
        it (a resumed evaluation plays only the missing ones).
    :param progress: called with (finished, total) after each step on which
        episodes finished.
    :param config: extra environment config (e.g. ``{"lidar": {"n_bins":
        32}}`` for a policy trained with 32 bins).
    :param indices: the episodes' indices in a larger list (their results'
        ``index``), when ``episodes`` is part of one (e.g. when resuming).
    :param on_result: called with each result as its episode finishes.
    :param on_step: for a policy function, called on every step before the
        env steps with the env, the rows playing, their episodes' indices
        (as in the results), the observations the policy saw and its
        actions (an analysis such as :mod:`coral.evaluation.probe` looks at
        the same states the evaluation plays).
    :param threads: stepping threads (0 = all cores).
    :returns: per-episode dicts: the episode summary (seed, reason, steps,
        success, collision, d0_m, d_final_m, route_completion,
        mean_lateral_m, lane_invasions, off_route_steps, red_encounters,
        red_violations) plus ``index``, ``map`` and ``episode_seed``.
    """
    eps = list(episodes)
    if not eps:
        return []
    idx = list(indices) if indices is not None else list(range(len(eps)))
    if len(idx) != len(eps):
        raise ConfigError(f"indices: {len(idx)} given for {len(eps)} episodes")
    infos = [episode_info(e) for e in eps]
    for k, info in enumerate(infos):
        if info["map"] != world.name:
            raise EpisodeError(f"episode {idx[k]}: sampled on map {info['map']!r}, evaluating on {world.name!r}")
    if isinstance(policy, str) and policy not in BUILTIN_POLICIES:
        raise ConfigError(f"policy {policy!r}: expected a policy function, 'autopilot', 'random' or 'constant'")
    if policy == "constant":
        policy = ConstantPolicy()
    n = max(1, min(int(n_envs), len(eps)))
    # A system-aware policy (coral.systems.models.load_policy) brings its observer
    # and the env keys it needs (LiDAR bins, camera, extra terminations).
    observer = getattr(policy, "observer", None)
    cfg = eval_config(stage, {**getattr(policy, "env_config", {}), **dict(config or {})})
    env = BatchEnv(world, n, json.dumps(cfg), seed=seed, threads=threads, episodes=eps)
    rand = RandomPolicy(seed) if policy == "random" else None
    const = policy if isinstance(policy, ConstantPolicy) else None
    # playing[i]: the list position env i is playing (None once idle).
    playing: list[int | None] = env.list_index()
    results: dict[int, dict[str, Any]] = {}
    actions = np.zeros((n, 3), dtype=np.float32)
    total = len(eps)
    while len(results) < total:
        if policy == "autopilot":
            actions = env.autopilot_actions()
        elif rand is not None:
            actions = rand.actions([idx[p] if p is not None else None for p in playing])
        elif const is not None:
            actions = const.actions(n)
            actions[[i for i, p in enumerate(playing) if p is None]] = 0.0  # idle envs: zeros, as for a PolicyFn
        else:
            assert callable(policy)
            live = [i for i, p in enumerate(playing) if p is not None]
            actions = np.zeros((n, 3), dtype=np.float32)
            if live:
                obs = observer(env, rows=live) if observer is not None else env.obs()[live]
                actions[live] = act(policy, obs)
                if on_step is not None:
                    on_step(env, live, [idx[p] for p in playing if p is not None], obs, actions[live])
            actions = np.ascontiguousarray(actions)
        env.step(actions)
        done = env.done()
        if not done.any():
            continue
        summaries = env.summaries()
        for i in np.flatnonzero(done):
            s = summaries[int(i)]
            pos = playing[int(i)]
            if s is None or pos is None:
                raise EpisodeError(f"env {int(i)} reported an episode end without a summary or an episode")
            if int(s["seed"]) != infos[pos]["seed"]:
                raise EpisodeError(f"env {int(i)} finished episode seed {s['seed']}, expected list entry {idx[pos]} "
                                   f"(seed {infos[pos]['seed']})")
            r = dict(s)
            r["index"] = idx[pos]
            r["map"] = world.name
            r["episode_seed"] = infos[pos]["seed"]
            results[pos] = r
            if rand is not None:
                rand.forget(idx[pos])
            if on_result is not None:
                on_result(r)
        playing = env.list_index()
        if progress is not None:
            progress(len(results), total)
    return [results[k] for k in range(total)]
