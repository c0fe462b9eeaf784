"""coral probe: the static LiDAR scan the LiDAR probe substitutes, both
probes' bookkeeping on hand-written policies whose use of the input is
known, and the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from coral import World
from coral._sim import BatchEnv, InputError
from coral.cli import main
from coral.evaluation.probe import AGENT_BANDS_M, LidarProbe, LightProbe, probe_policy
from coral.evaluation.protocol import eval_config, evaluate, sample_episode_list, save_episode_list
from coral.sim.layout import ObservationLayout

TRAFFIC = {"vehicles_per_km": 20.0}
#: A stalled vehicle on the route soon after the start of every episode: an
#: agent ahead for certain (NPCs do not spawn on the route near the ego).
STALLED = {**TRAFFIC, "stalled_probability": 1.0, "stalled_ahead_m": [20.0, 40.0], "stalled_duration_s": [4.0, 8.0]}
LAYOUT = ObservationLayout.for_bins(64)
LIDAR = LAYOUT.stream("lidar")


@pytest.fixture(scope="module")
def episodes(world: World) -> list[str]:
    return sample_episode_list(world, 6, 60.0, 100.0, seed=5)


def test_static_lidar_is_the_observation_without_the_other_road_users(world: World, episodes: list[str]) -> None:
    static = BatchEnv(world, 2, json.dumps(eval_config()), seed=0, episodes=episodes[:2])
    assert np.array_equal(static.static_lidar([0, 1]), static.obs()[:, LIDAR]), "no agents: the same scan"
    busy = BatchEnv(world, 4, json.dumps(eval_config(extra={"traffic": TRAFFIC})), seed=0, episodes=episodes[:4])
    shorter = 0
    for _ in range(150):
        busy.step(busy.autopilot_actions())
        seen, empty = busy.obs()[:, LIDAR], busy.static_lidar([0, 1, 2, 3])
        assert np.all(empty >= seen), "the agents only ever shorten a bin"
        shorter += int(np.sum(empty > seen))
    assert shorter > 0, "the traffic showed up in some bin"
    assert busy.static_lidar([]).shape == (0, 64)
    with pytest.raises(InputError, match="env index 4 out of range"):
        busy.static_lidar([4])


def _ignores_lidar(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Throttle from the speed alone: the histogram changes nothing."""
    a = np.zeros((len(obs), 3), dtype=np.float32)
    a[:, 1] = np.where(obs[:, 0] < 0.6, 0.6, 0.2)
    return a


def _brakes_for_what_it_sees(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Steers along the route like nothing else; brakes hard when the middle
    third of the histogram shows anything nearer than 6 m."""
    a = np.zeros((len(obs), 3), dtype=np.float32)
    lidar = obs[:, LIDAR]
    n = lidar.shape[1]
    near = lidar[:, n // 3: 2 * n // 3].min(axis=1) < 6.0 / 30.0
    # Pure pursuit of the third waypoint (ego frame, 20 m per unit).
    x, y = obs[:, 8] * 20.0, obs[:, 9] * 20.0
    a[:, 0] = np.clip(np.arctan(2.0 * 2.9 * y / np.maximum(x * x + y * y, 1.0)) / 0.6, -1.0, 1.0)
    a[:, 1] = np.where(near, 0.0, 0.5)
    a[:, 2] = np.where(near, 1.0, 0.0)
    return a


def _band(rows: list[dict], band: str) -> dict:
    (r,) = [r for r in rows if r["band"] == band]
    return r


def probe_lidar(policy, world, episodes, **kw):  # type: ignore[no-untyped-def]
    return probe_policy("lidar", policy, world, episodes, **kw)


def test_a_policy_that_ignores_its_lidar_shows_no_effect(world: World, episodes: list[str]) -> None:
    cfg = {"traffic": STALLED}
    got = probe_lidar(_ignores_lidar, world, episodes, config=cfg, n_envs=3)
    assert got["results"] == evaluate(_ignores_lidar, world, episodes, config=cfg, n_envs=3), \
        "the probe plays the evaluation's episodes"
    rows = got["rows"]
    assert [r["band"] for r in rows] == [*LidarProbe.BANDS.values(), LidarProbe.EVENT[1]]
    assert sum(r["steps"] for r in rows[:-1]) == sum(r["steps"] for r in got["results"]), "every step in one band"
    assert rows[0]["steps"] > 0, "an agent came within 5 m ahead"
    for r in rows:
        if r["steps"]:
            for v in ("no_agents", "blind"):
                assert r[f"effect_{v}"] == 0.0 and r[f"abs_speed_cmd_diff_{v}"] == 0.0, r


def test_a_policy_braking_for_its_lidar_slows_for_the_agents_ahead(world: World, episodes: list[str]) -> None:
    got = probe_lidar(_brakes_for_what_it_sees, world, episodes, config={"traffic": STALLED}, n_envs=3)
    rows = got["rows"]
    close = _band(rows, LidarProbe.BANDS["0-5"])
    assert close["steps"] > 0, "some step had an agent within 5 m ahead"
    assert close["effect_no_agents"] < 0.0, "seeing the agent ahead makes it slow down"
    for r in rows:
        if r["steps"]:
            assert r["effect_blind"] <= 0.0, "blind, it never brakes"


def test_probe_run_and_report_on_the_command_line(world: World, episodes: list[str], tmp_path: Path) -> None:
    import torch
    from stable_baselines3 import PPO

    from coral.envs.vec_env import CoralVecEnv

    class NoReward:
        def __call__(self, q, done, reasons):  # type: ignore[no-untyped-def]
            return np.zeros(len(q), dtype=np.float32)

        def reset(self, n_envs: int) -> None:
            pass

    env = CoralVecEnv(2, reward_fn=NoReward(), town="grid")
    run = tmp_path / "run"
    (run / "final").mkdir(parents=True)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu")
    with torch.no_grad():
        model.policy.action_net.bias.copy_(torch.tensor([0.0, 1.0, -1.0]))
    model.save(run / "final" / "model.zip")
    lst = tmp_path / "list.jsonl"
    save_episode_list(lst, episodes[:2])
    out = tmp_path / "probe"
    assert main(["probe", "run", "--model", str(run), "--episodes", str(lst), "--traffic", "vehicles_per_km=20",
                 "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "probe.json").read_text())
    assert doc["format"] == 2 and doc["kind"] == "lidar" and doc["config"]["traffic"] == TRAFFIC
    assert doc["metrics"]["episodes"] == 2 and doc["world"] == world.name and len(doc["rows"]) == len(AGENT_BANDS_M) + 2
    assert (out / "lidar_probe.md").read_text().startswith("# LiDAR probe")
    rep = tmp_path / "rep"
    assert main(["probe", "report", str(out), str(out), "--out", str(rep)]) == 0
    md = (rep / "lidar_probe.md").read_text()
    assert md.count("| probe | 0-5 m |") == 2
    assert main(["probe", "report", str(out), "--band", "0-5", "--band", "pre-collision", "--out", str(rep)]) == 0
    rows = json.loads((rep / "lidar_probe.json").read_text())["rows"]
    assert [r["band"].split(" (")[0] for r in rows] == ["0-5 m", "last 2 s before hitting a vehicle"]
    assert main(["probe", "report", str(out), "--band", "0-4", "--out", str(rep)]) == 2
    light = tmp_path / "light"
    assert main(["probe", "run", "--kind", "light", "--model", str(run), "--episodes", str(lst), "--out", str(light),
                 "--quiet"]) == 0
    assert json.loads((light / "probe.json").read_text())["kind"] == "light"
    assert (light / "light_probe.md").is_file()
    assert main(["probe", "report", str(out), str(light), "--out", str(rep)]) == 2, "one table is one kind"
    assert main(["probe", "report", str(tmp_path / "nothing"), "--out", str(rep)]) == 2


def _stops_on_red(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Follows the route; brakes while its rules block shows red within
    20 m of the light's trigger region, drives on otherwise."""
    a = _brakes_for_what_it_sees(obs)
    light, dist = obs[:, LAYOUT.field("light_state")], obs[:, LAYOUT.field("light_distance")][:, 0]
    red = (light[:, 0] > 0.5) & (dist < 20.0 / 50.0)
    a[:, 1] = np.where(red, 0.0, 0.5)
    a[:, 2] = np.where(red, 1.0, 0.0)
    return a


def test_the_light_probe_finds_a_policy_that_stops_on_red_and_none_in_one_that_ignores_it(
        world: World, episodes: list[str]) -> None:
    many = sample_episode_list(world, 16, 60.0, 100.0, seed=6)
    stops = probe_policy("light", _stops_on_red, world, many, config={}, n_envs=4)["rows"]
    red = [r for r in stops[:-1] if r["steps"]]
    assert red, "some step had a red light ahead"
    assert all(r["effect_as_green"] < -0.5 for r in red), "the red makes it brake"
    # The same driver without the light rule (it brakes only for what its LiDAR shows).
    ignores = probe_policy("light", _brakes_for_what_it_sees, world, many, config={}, n_envs=4)["rows"]
    assert sum(r["steps"] for r in ignores[:-1]) > 0
    assert all(r["effect_as_green"] == 0.0 for r in ignores if r["steps"])
    last = ignores[-1]
    assert last["band"] == LightProbe.EVENT[1] and last["events"] > 0 and last["steps"] > 0, \
        "a policy blind to the light runs reds, and the window before each is counted"
    assert stops[-1]["events"] < last["events"], "the one that stops on red runs fewer"
