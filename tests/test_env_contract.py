"""The env as users call it: which episode each reset / auto-reset plays,
exhausted lists, one reward state per env, the default reward, render modes
with gymnasium's and stable-baselines3's wrappers."""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import ProgressReward

import coral
from coral import CoralEnv, EpisodeError, World
from coral.config import load_config
from coral.rewards.stage_aware import StageAwareReward
from coral.envs.vec_env import CoralVecEnv

#: Short routes, evaluation mode (no training terminations), 200-step cap.
SHORT = {"mode": "eval", "max_steps": 200}


def seed_of(spec: str | None) -> int:
    assert spec is not None
    return int(json.loads(spec)["seed"])


@pytest.fixture(scope="module")
def specs(world: World) -> list[str]:
    return world.sample_episodes(5, 10.0, 20.0, 7)


def drive_to_end(env: CoralEnv) -> dict[str, Any]:
    """Autopilot until the episode ends; its summary."""
    for _ in range(300):
        a = env.sim.autopilot_actions()[0]
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            return dict(info["episode_summary"])
    raise AssertionError("episode did not end")


def test_a_list_is_played_once_in_order_across_resets_and_auto_resets(world: World, specs: list[str]) -> None:
    seeds = [seed_of(s) for s in specs]
    env = CoralEnv(reward_fn=ProgressReward(), world=world, episodes=specs[:4], config=SHORT)
    _, info = env.reset()
    assert seed_of(info["episode"]) == seeds[0], "the first reset plays entry 0"
    assert drive_to_end(env)["seed"] == seeds[0]
    _, info = env.reset()
    assert seed_of(info["episode"]) == seeds[1], "reset after an auto-reset keeps the started episode"
    env.step(np.zeros(3, dtype=np.float32))
    _, info = env.reset()
    assert seed_of(info["episode"]) == seeds[2], "reset mid-episode moves on"
    _, info = env.reset()
    assert seed_of(info["episode"]) == seeds[2], "a second reset keeps the fresh episode"
    assert drive_to_end(env)["seed"] == seeds[2]
    # No reset: stepping on plays the auto-reset episode.
    assert drive_to_end(env)["seed"] == seeds[3]
    with pytest.raises(EpisodeError, match="used up"):
        env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(EpisodeError, match="used up"):
        env.reset()
    _, info = env.reset(seed=0)
    assert seed_of(info["episode"]) == seeds[0], "reset(seed=...) plays the list again from the start"


def test_a_looped_list_starts_over(world: World, specs: list[str]) -> None:
    env = CoralEnv(reward_fn=ProgressReward(), world=world, episodes=specs[:2], config=SHORT, loop=True)
    env.reset()
    played = [drive_to_end(env)["seed"] for _ in range(5)]
    s = [seed_of(x) for x in specs[:2]]
    assert played == [s[0], s[1], s[0], s[1], s[0]]


def test_sampled_streams_under_reset(world: World) -> None:
    a = CoralEnv(reward_fn=ProgressReward(), world=world, seed=5)
    b = CoralEnv(reward_fn=ProgressReward(), world=world, seed=0)
    first = a.reset()[1]["episode"]
    assert b.reset(seed=5)[1]["episode"] == first, "construction with seed s == reset(seed=s)"
    assert a.reset()[1]["episode"] == first, "no step yet: the same episode"
    a.step(np.zeros(3, dtype=np.float32))
    second = a.reset()[1]["episode"]
    assert second != first
    assert a.reset(seed=5)[1]["episode"] == first
    a.step(np.zeros(3, dtype=np.float32))
    assert a.reset()[1]["episode"] == second, "the stream's k-th episode depends on seed and k only"


def test_vec_env_deals_lists_as_evaluate_policy_counts(world: World, specs: list[str]) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = CoralVecEnv(2, reward_fn=ProgressReward(), world=world, episodes=specs, config=SHORT, threads=1)

    class Autopilot:
        def predict(self, obs: Any, state: Any = None, episode_start: Any = None,
                    deterministic: bool = True) -> tuple[np.ndarray, None]:
            return venv.autopilot_actions(), None

    finished: list[tuple[int, int]] = []

    def collect(local: dict[str, Any], _: dict[str, Any]) -> None:
        if local["done"]:
            finished.append((int(local["i"]), int(local["info"]["episode_summary"]["seed"])))

    rewards, lengths = evaluate_policy(Autopilot(), venv, n_eval_episodes=len(specs),  # type: ignore[arg-type]
                                       return_episode_rewards=True, callback=collect, warn=False)
    assert len(rewards) == len(lengths) == len(specs)
    seeds = [seed_of(s) for s in specs]
    # env 0 plays entries 0-1 and env 1 entries 2-4, each block in order.
    assert [s for i, s in finished if i == 0][:2] == seeds[:2]
    assert [s for i, s in finished if i == 1][:3] == seeds[2:]
    # Every entry was played, and played once.
    assert sorted(s for _, s in finished) == sorted(seeds)
    # The list is used up now: a clear error instead of a frozen env.
    with pytest.raises(EpisodeError, match="used up"):
        venv.reset()


def test_vec_env_idle_envs_then_error(world: World, specs: list[str]) -> None:
    venv = CoralVecEnv(2, reward_fn=ProgressReward(), world=world, episodes=specs[:3], config=SHORT, threads=1)
    venv.reset()
    ended, idle_seen = 0, False
    with pytest.raises(EpisodeError, match="3 entries"):
        for _ in range(2000):
            _, rew, dones, infos = venv.step(venv.autopilot_actions())
            ended += int(dones.sum())
            for i, info in enumerate(infos):
                if info.get("idle"):
                    idle_seen = True
                    assert rew[i] == 0.0 and not dones[i]
    assert ended == 3 and idle_seen


def test_one_reward_object_serves_one_env(world: World) -> None:
    r = StageAwareReward(load_config().reward, stage=0)
    venv = CoralVecEnv(2, reward_fn=r, world=world)
    with pytest.raises(ValueError, match="already serves another env"):
        CoralEnv(reward_fn=r, world=world)
    # A copy, a factory or the default are each the env's own.
    CoralEnv(reward_fn=copy.deepcopy(r), world=world)
    env = CoralEnv(reward_fn=lambda: StageAwareReward(load_config().reward, stage=0), world=world)
    assert env.reward_fn is not r
    with pytest.raises(TypeError, match="factory returned"):
        CoralEnv(reward_fn=lambda: 3, world=world)  # type: ignore[arg-type, return-value]
    # Closing the owner frees the object.
    venv.close()
    CoralEnv(reward_fn=r, world=world)


def test_separate_rewards_are_independent(world: World) -> None:
    """Stepping one env does not change another env's rewards (a reward
    object shared by two envs did: 0.2205 became 0.1975)."""
    cfg = load_config().reward

    def make(seed: int) -> CoralEnv:
        env = CoralEnv(reward_fn=lambda: StageAwareReward(cfg, stage=2), world=world, seed=seed)
        env.reset()
        return env

    go = np.array([0.1, 0.6, 0.0], dtype=np.float32)
    alone = make(3)
    ref = [alone.step(go)[1] for _ in range(60)]
    b, c = make(3), make(9)
    got = []
    for _ in range(60):
        got.append(b.step(go)[1])
        c.step(np.array([-0.3, 1.0, 0.0], dtype=np.float32))
    assert got == ref


def test_gym_make_works_bare_with_the_default_reward() -> None:
    env = gym.make("coral/Grid-v1")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (99,)
    inner = env.unwrapped
    assert isinstance(inner, CoralEnv) and isinstance(inner.reward_fn, StageAwareReward)
    assert inner.reward_fn.stage == coral.rewards.base.DEFAULT_REWARD_STAGE
    _, r, *_ = env.step(np.array([0.0, 0.5, 0.0], dtype=np.float32))
    assert np.isfinite(r)


def test_rgb_array_render(world: World) -> None:
    env = CoralEnv(reward_fn=ProgressReward(), world=world, render_mode="rgb_array", config={"max_steps": 30})
    env.reset(seed=1)
    first = env.render()
    assert first is not None and first.shape == (480, 480, 3) and first.dtype == np.uint8
    for _ in range(29):
        env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
    moved = env.render()
    assert moved is not None and not np.array_equal(moved, first)
    *_, trunc, _ = env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
    assert trunc
    last = env.render()  # the finished episode's last frame, not the next start
    assert last is not None and not np.array_equal(last, first)
    assert CoralEnv(reward_fn=ProgressReward(), world=world).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        CoralEnv(reward_fn=ProgressReward(), world=world, render_mode="ansi")


def test_human_render_needs_a_display(world: World, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match="needs a display"):
        CoralEnv(reward_fn=ProgressReward(), world=world, render_mode="human")


def test_record_video(world: World, tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    env = gym.make("coral/Grid-v1", render_mode="rgb_array", config={"max_steps": 15}, render_size_px=128)
    env = gym.wrappers.RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda k: k == 0, disable_logger=True)
    env.reset(seed=0)
    for _ in range(15):
        env.step(np.array([0.0, 0.5, 0.0], dtype=np.float32))
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_make_vec_env_and_vec_video(world: World, tmp_path: Path) -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecVideoRecorder

    venv = make_vec_env("coral/Grid-v1", n_envs=2, seed=0, env_kwargs={"config": {"max_steps": 20},
                                                                        "render_size_px": 96})
    obs = venv.reset()
    assert obs.shape == (2, 99)
    obs, rew, dones, infos = venv.step(np.tile([0.0, 0.5, 0.0], (2, 1)).astype(np.float32))
    assert rew.shape == (2,)
    img = venv.render()
    assert img is not None and img.ndim == 3
    pytest.importorskip("moviepy")
    cv = CoralVecEnv(2, world=world, render_mode="rgb_array", render_size_px=96, config={"max_steps": 20})
    assert len(cv.get_images()) == 2
    rec = VecVideoRecorder(cv, str(tmp_path), record_video_trigger=lambda s: s == 0, video_length=10)
    rec.reset()
    for _ in range(12):
        rec.step(np.tile([0.0, 0.5, 0.0], (2, 1)).astype(np.float32))
    rec.close()
    assert list(tmp_path.glob("*.mp4"))


def lateral_accel_g(poses: np.ndarray, dt: float = 0.05) -> np.ndarray:
    """|v x a| / |v| of a path of (x, y, yaw) poses, in g."""
    v = np.diff(poses[:, :2], axis=0) / dt
    a = np.diff(v, axis=0) / dt
    vm = (v[1:] + v[:-1]) / 2
    return np.abs(vm[:, 0] * a[:, 1] - vm[:, 1] * a[:, 0]) / np.linalg.norm(vm, axis=1) / 9.81


def test_env_ids_name_the_vehicle_model() -> None:
    """-v1: the default dynamic car, bounded by tyre friction; -v0: the
    earlier kinematic car, whatever config the caller passes. Full throttle
    for 3 s, then full lock: the kinematic car corners at over 3 g."""
    peak = {}
    for version in ("v0", "v1"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium: "-v0 is out of date"
            env = gym.make(f"coral/Grid-{version}", config={"max_steps": 200})
        env.reset(seed=0)
        inner = env.unwrapped
        assert isinstance(inner, CoralEnv)
        for _ in range(60):
            env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
        poses = [inner.sim.poses()[0].copy()]
        for _ in range(25):
            *_, term, trunc, _ = env.step(np.array([1.0, 1.0, 0.0], dtype=np.float32))
            if term or trunc:
                break
            poses.append(inner.sim.poses()[0].copy())
        peak[version] = float(lateral_accel_g(np.array(poses)).max())
    assert peak["v0"] > 3.0, peak
    assert 0.8 < peak["v1"] < 1.05, peak
