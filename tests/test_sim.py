"""The compiled module seen from Python: worlds, batch stepping, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

import coral
from coral import BatchEnv, World


def test_presets_and_world_info(world: World) -> None:
    presets = coral.town_presets()
    assert presets[0] == coral.DEFAULT_PRESET and len(presets) >= 3
    info = world.info()
    assert info["lanes"]["driving"] > 0 and info["lanes"]["sidewalk"] > 0
    assert info["junctions"] > 0 and info["traffic_lights"] > 0 and info["obstacles"] > 0
    (x0, y0), (x1, y1) = info["bounds_m"]
    assert x1 - x0 >= 400 and y1 - y0 >= 400


def test_unknown_preset_names_it() -> None:
    with pytest.raises(coral.ConfigError, match="nowhere"):
        World.town("nowhere", 0)


def test_layout_matches_paper_dimensions() -> None:
    layout = coral.observation_layout(64)
    assert sum(f["count"] for f in layout) == 99
    streams = {}
    for f in layout:
        streams[f["stream"]] = streams.get(f["stream"], 0) + f["count"]
    assert streams == {"telemetry": 4, "route": 26, "rules": 5, "lidar": 64}
    assert sum(f["count"] for f in coral.observation_layout(0)) == 35


def test_batch_shapes_and_bounds(world: World) -> None:
    env = BatchEnv(world, 4, seed=1)
    assert env.obs().shape == (4, 99) and env.obs().dtype == np.float32
    assert env.quantities().shape == (4, coral.N_QUANTITIES)
    lo = np.array([f["lo"] for f in coral.observation_layout(64) for _ in range(f["count"])], dtype=np.float32)
    hi = np.array([f["hi"] for f in coral.observation_layout(64) for _ in range(f["count"])], dtype=np.float32)
    for _ in range(50):
        env.step(env.autopilot_actions())
        o = env.obs()
        assert np.all(o >= lo) and np.all(o <= hi)


def run(world: World, seed: int, threads: int, steps: int = 300) -> np.ndarray:
    env = BatchEnv(world, 8, seed=seed, threads=threads)
    out = []
    for _ in range(steps):
        env.step(env.autopilot_actions())
        out.append(env.obs().copy())
    return np.stack(out)


def test_same_seed_same_trajectory_any_thread_count(world: World) -> None:
    a = run(world, 3, threads=1)
    b = run(world, 3, threads=2)
    assert np.array_equal(a, b)
    c = run(world, 4, threads=2)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((2, 3), dtype=np.float32), r"shape \(4, 3\)"),
        (np.zeros((4, 3), dtype=np.float64), "float32"),
        (np.full((4, 3), np.nan, dtype=np.float32), "NaN"),
        ([[0.0, 0.0, 0.0]] * 4, "float32"),
    ],
)
def test_bad_actions_raise_and_env_stays_usable(world: World, bad: object, match: str) -> None:
    env = BatchEnv(world, 4, seed=0)
    before = env.obs().copy()
    with pytest.raises(coral.InputError, match=match):
        env.step(bad)  # type: ignore[arg-type]
    assert np.array_equal(env.obs(), before)
    env.step(np.zeros((4, 3), dtype=np.float32))


def test_bad_config_names_the_key(world: World) -> None:
    with pytest.raises(coral.ParseError, match="max_stepz"):
        BatchEnv(world, 2, config=json.dumps({"max_stepz": 3}))
    with pytest.raises(coral.ConfigError, match="n_envs"):
        BatchEnv(world, 0)


def test_episode_list_replays(world: World) -> None:
    eps = world.sample_episodes(3, 40.0, 70.0, seed=5)
    assert len(eps) == 3
    for e in eps:
        spec = json.loads(e)
        assert 40.0 <= spec["route"]["waypoints"][-1]["distance_m"] <= 70.0
    env = BatchEnv(world, 2, config=json.dumps({"mode": "eval"}), episodes=eps)
    assert json.loads(env.episode(0))["seed"] == json.loads(eps[0])["seed"]
