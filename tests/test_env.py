"""The Gymnasium / stable-baselines3 contract of CoralEnv and CoralVecEnv."""

from __future__ import annotations

import json
import multiprocessing as mp

import gymnasium as gym
import numpy as np
import pytest
from conftest import ProgressReward

import coral
from coral import CoralEnv, World
from coral.sim.quantities import QUANTITY
from coral.envs.vec_env import CoralVecEnv


def autopilot_rollout(env: CoralVecEnv, steps: int) -> list[tuple]:
    out = []
    for _ in range(steps):
        obs, rew, dones, infos = env.step(env.autopilot_actions())
        out.append((obs, rew, dones, infos))
    return out


def test_spaces_match_the_paper(world: World, reward: ProgressReward) -> None:
    env = CoralVecEnv(4, reward_fn=reward, world=world)
    assert env.observation_space.shape == (99,)
    assert env.observation_space.dtype == np.float32
    assert np.array_equal(env.action_space.low, [-1, 0, 0]) and np.array_equal(env.action_space.high, [1, 1, 1])
    lay = env.layout
    assert {k: (v.start, v.stop) for k, v in lay.streams.items()} == {
        "telemetry": (0, 4), "route": (4, 30), "rules": (30, 35), "lidar": (35, 99)}
    obs = env.reset()
    assert obs.shape == (4, 99) and obs.dtype == np.float32
    for o, r, d, _ in autopilot_rollout(env, 200):
        assert env.observation_space.contains(o[0]) and all(env.observation_space.contains(x) for x in o)
        assert r.shape == (4,) and r.dtype == np.float32 and d.dtype == bool


@pytest.mark.parametrize("bins, dim", [(0, 35), (32, 67), (128, 163)])
def test_lidar_bins_change_the_observation(world: World, reward: ProgressReward, bins: int, dim: int) -> None:
    env = CoralVecEnv(2, reward_fn=reward, world=world, config={"lidar": {"n_bins": bins}})
    assert env.observation_space.shape == (dim,)
    assert env.reset().shape == (2, dim)
    assert ("lidar" in env.layout.streams) == (bins > 0)


def test_actions_are_clamped(world: World, reward: ProgressReward) -> None:
    a = CoralVecEnv(2, reward_fn=reward, world=world, seed=3, threads=1)
    b = CoralVecEnv(2, reward_fn=ProgressReward(), world=world, seed=3, threads=1)
    a.reset(), b.reset()
    wild = np.array([[5.0, 3.0, -2.0], [-7.0, 0.5, 9.0]], dtype=np.float32)
    for _ in range(20):
        oa, *_ = a.step(wild)
        ob, *_ = b.step(np.clip(wild, a.action_space.low, a.action_space.high))
        assert np.array_equal(oa, ob)
    assert a.quantities()[0, QUANTITY["steer"]] == 1.0 and a.quantities()[1, QUANTITY["brake"]] == 1.0


def test_seed_and_reset_semantics(world: World, reward: ProgressReward) -> None:
    env = CoralVecEnv(3, reward_fn=reward, world=world)
    env.seed(11)
    first = env.reset()
    eps = env.get_attr("episode")
    env.seed(11)
    assert np.array_equal(env.reset(), first), "same seed, same start"
    assert env.get_attr("episode") == eps
    assert np.array_equal(env.reset(), first), "plain reset before any step keeps the fresh episodes"
    env.step(np.zeros((3, 3), dtype=np.float32))
    nxt = env.reset()
    assert env.get_attr("episode") != eps and not np.array_equal(nxt, first), "plain reset mid-episode: next episodes"
    env.seed(12)
    assert not np.array_equal(env.reset(), first)
    assert reward.resets >= 4


def test_truncation_and_terminal_observation(world: World, reward: ProgressReward) -> None:
    env = CoralVecEnv(3, reward_fn=reward, world=world, config={"max_steps": 25, "mode": "eval"})
    env.reset()
    for k in range(25):
        obs, _, dones, infos = env.step(np.zeros((3, 3), dtype=np.float32))
        if k < 24:
            assert not dones.any()
    assert dones.all()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["episode_summary"]["reason"] == "timeout" and info["episode_summary"]["steps"] == 25
        term = info["terminal_observation"]
        assert term.shape == (99,) and not np.array_equal(term, obs[i]), "obs is the next episode's first"


def test_goal_terminates_without_truncation(world: World, reward: ProgressReward) -> None:
    stage = {"mode": "eval", "stage": json.loads(coral.default_config())["stage"]}
    stage["stage"].update(d_min_m=10.0, d_max_m=20.0)
    env = CoralVecEnv(4, reward_fn=reward, world=world, config=stage)
    env.reset()
    goals = 0
    for _, _, dones, infos in autopilot_rollout(env, 300):
        for i in np.flatnonzero(dones):
            s = infos[i]["episode_summary"]
            if s["success"]:
                goals += 1
                assert infos[i]["TimeLimit.truncated"] is False
                assert s["reason"] == "goal" and 0.0 <= s["route_completion"] <= 1.0
    assert goals > 0


def test_bad_actions_raise_and_the_env_stays_usable(world: World, reward: ProgressReward) -> None:
    env = CoralVecEnv(2, reward_fn=reward, world=world)
    env.reset()
    with pytest.raises(coral.InputError, match=r"shape \(2, 3\)"):
        env.step(np.zeros((3, 3)))
    with pytest.raises(coral.InputError, match="NaN"):
        env.step(np.full((2, 3), np.nan))
    with pytest.raises(coral.InputError, match="numeric"):
        env.step(np.array([["a", "b", "c"]] * 2))
    with pytest.raises(coral.InputError, match="numeric"):
        env.step(np.ones((2, 3), dtype=bool))
    # float32 of the right shape takes the fast path; the simulator still checks it.
    with pytest.raises(coral.InputError, match="NaN"):
        env.step(np.full((2, 3), np.nan, dtype=np.float32))
    with pytest.raises(coral.InputError, match=r"shape \(2, 3\)"):
        env.step(np.zeros((2, 4), dtype=np.float32))
    obs, *_ = env.step(np.zeros((2, 3)))
    assert obs.shape == (2, 99)
    # A strided float32 view is copied into the contiguous action buffer.
    obs, *_ = env.step(np.zeros((2, 6), dtype=np.float32)[:, ::2])
    assert obs.shape == (2, 99)


def test_step_returns_how_many_episodes_ended(world: World) -> None:
    sim = coral.BatchEnv(world, 6, seed=2, threads=1)
    ended_total = 0
    for _ in range(600):
        ended = sim.step(np.ascontiguousarray(sim.autopilot_actions()))
        assert ended == int(np.count_nonzero(sim.done()))
        ended_total += ended
    assert ended_total > 0


def test_bad_construction(world: World, reward: ProgressReward) -> None:
    with pytest.raises(TypeError, match="reward_fn"):
        CoralVecEnv(2, reward_fn=42, world=world)  # type: ignore[arg-type]
    with pytest.raises(coral.ParseError, match="nbins"):
        CoralVecEnv(2, reward_fn=reward, world=world, config={"lidar": {"nbins": 3}})
    with pytest.raises(TypeError, match="either world= or town="):
        CoralVecEnv(2, reward_fn=reward, world=world, town="grid")
    with pytest.raises(coral.ConfigError, match="preset"):
        CoralVecEnv(2, reward_fn=reward, town="atlantis")


def test_get_attr_env_method(world: World, reward: ProgressReward) -> None:
    env = CoralVecEnv(3, reward_fn=reward, world=world)
    assert env.get_attr("render_mode") == [None, None, None]
    assert len(env.get_attr("episode", indices=[0, 2])) == 2
    assert env.env_is_wrapped(gym.Wrapper) == [False] * 3
    stage = json.loads(coral.default_config())["stage"]
    stage.update(d_min_m=10.0, d_max_m=20.0)
    env.env_method("set_stage", stage, indices=[0])
    env.reset()
    assert all(json.loads(e)["d_max_m"] == 20.0 for e in env.get_attr("episode"))
    with pytest.raises(AttributeError):
        env.get_attr("no_such_thing")


def test_gymnasium_checkers_pass(world: World) -> None:
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    gym_check(CoralEnv(reward_fn=ProgressReward(), world=world), skip_render_check=True)
    sb3_check(CoralEnv(reward_fn=ProgressReward(), world=world), warn=True)


def test_registered_ids() -> None:
    for preset in coral.town_presets():
        env = gym.make(f"coral/{preset.capitalize()}-v1", reward_fn=ProgressReward())
        obs, info = env.reset(seed=1)
        assert obs.shape == (99,) and json.loads(info["episode"])["map"] == f"{preset}-0"
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert set(info) >= {"speed", "lane_invasions", "red_violation", "route_remaining"}
        env.close()
    env = gym.make("coral/Town-v1", town="compact", town_seed=2, reward_fn=ProgressReward())
    assert json.loads(env.reset()[1]["episode"])["map"] == "compact-2"


def test_single_env_episode_ends_and_resets(world: World) -> None:
    env = CoralEnv(reward_fn=ProgressReward(), world=world, config={"max_steps": 10})
    env.reset(seed=0)
    for k in range(10):
        obs, r, term, trunc, info = env.step(np.zeros(3, dtype=np.float32))
    assert trunc and not term and info["episode_summary"]["reason"] == "timeout"
    obs2, info2 = env.reset()
    assert info2["episode"] != json.loads("null")


def test_ppo_trains_on_the_vec_env(world: World) -> None:
    from stable_baselines3 import PPO

    env = CoralVecEnv(4, reward_fn=ProgressReward(), world=world, config={"max_steps": 40})
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256


def _child_steps(q: "mp.Queue[str]", pre: CoralVecEnv | None) -> None:
    try:
        env = CoralVecEnv(8, reward_fn=ProgressReward(), town=coral.DEFAULT_PRESET)
        env.reset()
        for _ in range(20):
            env.step(env.autopilot_actions())
        if pre is not None:
            for _ in range(20):
                pre.step(pre.autopilot_actions())
        q.put("ok")
    except Exception as e:  # reported to the parent
        q.put(repr(e))


@pytest.mark.parametrize("use_parent_env", [False, True])
def test_fork_after_parallel_stepping_does_not_deadlock(world: World, use_parent_env: bool) -> None:
    parent = CoralVecEnv(8, reward_fn=ProgressReward(), world=world, threads=0)
    parent.reset()
    for _ in range(20):
        parent.step(parent.autopilot_actions())
    ctx = mp.get_context("fork")
    q: mp.Queue[str] = ctx.Queue()
    p = ctx.Process(target=_child_steps, args=(q, parent if use_parent_env else None))
    p.start()
    # A deadlock guard, not a speed requirement: the child needs well under a second.
    p.join(120)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive, "child process deadlocked"
    assert p.exitcode == 0 and q.get(timeout=5) == "ok"
