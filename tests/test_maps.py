"""OpenDRIVE maps from Python and the `coral map` commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import coral
from coral.cli import main
from coral.sim.maps import load_world

CARLA = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "carla"
needs_maps = pytest.mark.skipif(not CARLA.is_dir(), reason=f"shared CARLA maps not found at {CARLA}")


@needs_maps
def test_town05_loads_with_synthesized_lights_and_scene() -> None:
    w = load_world(str(CARLA / "Town05.xodr"))
    info = w.info()
    assert info["name"] == "Town05"
    assert info["lanes"]["driving"] > 100 and info["traffic_lights"] > 0 and info["obstacles"] > 0
    eps = w.sample_episodes(3, 100.0, 150.0, seed=0)
    assert all(json.loads(e)["map"] == "Town05" for e in eps)
    no_lights = coral.World.from_xodr(CARLA / "Town05.xodr", json.dumps({"lights": "off", "synthesize_scene": False}))
    assert no_lights.info()["traffic_lights"] == 0 and no_lights.info()["obstacles"] == 0


def test_bad_map_arguments(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_world(str(tmp_path / "missing.xodr"))
    bad = tmp_path / "bad.xodr"
    bad.write_text("<OpenDRIVE><road id='1'")
    with pytest.raises(coral.MapError, match="bad.xodr"):
        load_world(str(bad))
    with pytest.raises(coral.ConfigError, match="not a built-in town"):
        load_world("atlantis")
    with pytest.raises(coral.ParseError, match="lightz"):
        coral.World.from_xodr(bad, json.dumps({"lightz": "off"}))


def test_map_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map", "info", "compact"]) == 0
    out = capsys.readouterr().out
    assert "junctions" in out and "driving" in out
    png = tmp_path / "compact.png"
    assert main(["map", "render", "compact", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["map", "info", str(tmp_path / "nope.xodr")]) == 2


@needs_maps
def test_gymnasium_make_accepts_a_map_path() -> None:
    import gymnasium as gym
    from conftest import ProgressReward

    env = gym.make("coral/Town-v1", town=str(CARLA / "Town02.xodr"), reward_fn=ProgressReward())
    obs, info = env.reset(seed=0)
    assert json.loads(info["episode"])["map"] == "Town02" and obs.shape == (99,)
