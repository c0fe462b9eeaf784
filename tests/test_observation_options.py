"""The observation and reward-geometry options beyond the paper's (issue 18),
each off in configs/coral.toml: the stop-line distance as a sixth rule value
(train.stop_line_observation) and the waypoint angle aimed a few metres
ahead (reward.route.waypoint_lookahead_m). What the env writes, what the
saved model records, and that it plays back with it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coral import BatchEnv, ConfigError, World
from coral.config import DEFAULT_CONFIG, load_config
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY
from coral.systems import get_system
from coral.training.train import env_config

CFG = load_config()


@pytest.fixture(scope="module")
def world() -> World:
    return World.town("grid", 0)


def test_both_options_are_off_in_the_paper_config() -> None:
    assert CFG.train.stop_line_observation is False
    assert CFG.reward.route.waypoint_lookahead_m == 0.0
    env = get_system("coral").env_config(CFG)
    assert "observation" not in env and "waypoint_lookahead_m" not in env
    assert ObservationLayout.for_env(env_config(CFG, CFG.stage[4])).dim == 99


def test_the_stop_line_layout_adds_one_rule_value_before_the_lidar() -> None:
    tuned = load_config(DEFAULT_CONFIG.parent / "coral-stopline.toml")
    env = env_config(tuned, tuned.stage[4])
    assert env["observation"] == {"stop_line_distance": True}
    paper, opt = ObservationLayout.for_bins(64), ObservationLayout.for_env(env)
    assert opt.dim == 100
    assert opt.stream("rules") == slice(30, 36) and opt.stream("lidar") == slice(36, 100)
    assert opt.field("stop_line_distance") == slice(35, 36)
    for name in ("telemetry", "route"):
        assert opt.stream(name) == paper.stream(name)
    assert ObservationLayout.for_env({"lidar": {"n_bins": 32}, "observation": {"stop_line_distance": True}}).dim == 68


def test_the_stop_line_value_is_the_quantity_over_fifty_metres(world: World) -> None:
    tuned = load_config(DEFAULT_CONFIG.parent / "coral-stopline.toml")
    cfg = env_config(tuned, tuned.stage[4])
    n = 8
    sim = BatchEnv(world, n, json.dumps(cfg), seed=5, threads=1)
    layout = ObservationLayout.for_env(cfg)
    assert sim.obs().shape == (n, 100)
    col = layout.field("stop_line_distance").start
    seen = 0
    for _ in range(400):
        sim.step(np.ascontiguousarray(sim.autopilot_actions(), dtype=np.float32))
        q, obs, done = sim.quantities(), sim.obs(), sim.done().astype(bool)
        for i in np.flatnonzero(~done):
            d = float(q[i, QUANTITY["stop_line_distance"]])
            if 0.0 <= d < 50.0:
                assert obs[i, col] == pytest.approx(d / 50.0, abs=1e-5)
                seen += 1
            elif d < 0.0:
                assert obs[i, col] == 1.0, "no light ahead"
    assert seen > 100, f"the autopilot approached lights ({seen} steps)"


def test_the_waypoint_lookahead_reaches_the_env_and_steadies_the_angle(world: World) -> None:
    tuned = load_config(DEFAULT_CONFIG.parent / "coral-lookahead.toml")
    assert get_system("coral").env_config(tuned)["waypoint_lookahead_m"] == 5.0
    angles = {}
    for name, c in (("paper", CFG), ("lookahead", tuned)):
        sim = BatchEnv(world, 4, json.dumps(env_config(c, c.stage[4])), seed=2, threads=1)
        rows = []
        for _ in range(300):
            sim.step(np.ascontiguousarray(sim.autopilot_actions(), dtype=np.float32))
            rows.append(np.cos(sim.quantities()[:, QUANTITY["waypoint_angle"]]))
        angles[name] = np.concatenate(rows)
    # The same autopilot drive: the next waypoint's cosine is noisy, the
    # cosine to the point 5 m ahead stays near 1.
    assert angles["lookahead"].std() < 0.5 * angles["paper"].std()
    assert angles["lookahead"].mean() > angles["paper"].mean()


def test_out_of_range_options_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="reward.route.waypoint_lookahead_m"):
        load_config(overrides={"reward.route.waypoint_lookahead_m": -1.0})
    with pytest.raises(ConfigError, match="reward.route.waypoint_lookahead_m"):
        load_config(overrides={"reward.route.waypoint_lookahead_m": 80.0})
    with pytest.raises(ConfigError, match="train.stop_line_observation"):
        load_config(overrides={"train.stop_line_observation": 1})


def test_a_stop_line_model_trains_saves_and_evaluates_with_its_observation(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from coral.cli import main
    from coral.systems.models import load_policy
    from coral.training.train import RunSpec, train

    tiny = {"train.stage_eval_episodes": 0, "train.episode_step_limit": 80, "train.checkpoint_every_steps": 0,
            "ppo.n_steps": 512, "ppo.batch_size": 128, "ppo.n_epochs": 1, "train.n_envs": 4,
            "train.stop_line_observation": True, "reward.route.waypoint_lookahead_m": 4.0}
    run = tmp_path / "run"
    train(RunSpec(config=load_config(overrides=tiny), map="compact", out=run, seed=0, total_steps=512,
                  progress=False))
    doc = json.loads((run / "final" / "system.json").read_text())
    assert doc["env_config"]["observation"] == {"stop_line_distance": True}
    assert doc["env_config"]["waypoint_lookahead_m"] == 4.0
    p = load_policy(run)
    assert p.model.observation_space.shape == (100,)
    # The rules stream of the multi-stream policy takes the six values.
    extractor = p.model.policy.features_extractor
    assert extractor.slices["rules"] == slice(30, 36) and extractor.slices["lidar"] == slice(36, 100)
    out = tmp_path / "eval"
    assert main(["eval", "--model", str(run), "--maps", "compact", "--n", "2", "--d-min", "20", "--d-max", "40",
                 "--envs", "2", "--out", str(out), "--quiet"]) == 0
    assert len((out / "compact" / "results.jsonl").read_text().splitlines()) == 2
