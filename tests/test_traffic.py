"""Traffic through the Python binding: the env config's ``traffic`` table,
NPC poses for rendering, collision kinds in summaries, quantities and
metrics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import coral
from coral import BatchEnv, ConfigError, InputError, World
from coral.evaluation.metrics import ResultError, summarize
from coral.sim.quantities import COLLISION_KINDS, QUANTITY


def traffic_config(per_km: float, **extra: Any) -> str:
    return json.dumps({"traffic": {"vehicles_per_km": per_km, **extra}})


def test_agent_poses_follow_the_config(world: World) -> None:
    b = BatchEnv(world, 2, config=traffic_config(3.0), seed=1, threads=1)
    b.reset()
    poses = b.agent_poses(0)
    assert poses.ndim == 2 and poses.shape[1] == 7 and poses.shape[0] > 5
    assert np.all(poses[:, 6] == 1.0), "all vehicles"
    assert np.allclose(poses[:, 3], 4.8) and np.allclose(poses[:, 4], 2.1), "the ego's body"
    for _ in range(40):
        b.step(np.tile([0.0, 0.3, 0.0], (2, 1)).astype(np.float32))
    moved = b.agent_poses(0)
    assert moved.shape == poses.shape and not np.array_equal(moved[:, :2], poses[:, :2])
    assert np.all(moved[:, 5] >= 0.0)
    with pytest.raises(InputError, match="out of range"):
        b.agent_poses(2)
    static = BatchEnv(world, 1, seed=1, threads=1)
    static.reset()
    assert static.agent_poses(0).shape == (0, 7)


def test_bad_traffic_config_names_the_field(world: World) -> None:
    with pytest.raises(ConfigError, match=r"traffic\.vehicles_per_km"):
        BatchEnv(world, 1, config=traffic_config(-1.0))
    with pytest.raises(ConfigError, match=r"traffic\.idm\.min_gap_m"):
        BatchEnv(world, 1, config=traffic_config(1.0, idm={"min_gap_m": -2.0}))
    with pytest.raises(coral.ParseError, match="vehicles_per_kilometre"):
        BatchEnv(world, 1, config=json.dumps({"traffic": {"vehicles_per_kilometre": 2}}))


def test_traffic_quantities_and_collision_kinds_are_named() -> None:
    names = coral.quantity_names()
    for q in ("collision_kind", "agent_ahead_distance", "agent_closing_speed", "time_to_collision"):
        assert q in QUANTITY
    assert names[-1] == "episode_step"
    assert COLLISION_KINDS == {1: "static", 2: "vehicle", 3: "pedestrian"}


def test_summaries_carry_the_collision_kind(world: World) -> None:
    # Full throttle straight on: the ego hits something; the summary says what.
    b = BatchEnv(world, 4, config=traffic_config(8.0), seed=2, threads=1)
    b.reset()
    kinds = []
    for _ in range(3000):
        b.step(np.tile([0.0, 1.0, 0.0], (4, 1)).astype(np.float32))
        for s in b.summaries():
            if s is not None:
                assert (s["collision_kind"] is not None) == s["collision"]
                assert isinstance(s["collision_ego_fault"], bool)
                assert s["collision_ego_fault"] <= s["collision"], "no fault without a collision"
                if s["collision_kind"] == "static":
                    assert s["collision_ego_fault"], "a static obstacle is always the ego's"
                kinds.append(s["collision_kind"])
    assert kinds and set(kinds) <= {None, "static", "vehicle", "pedestrian"}


def result(**kw: Any) -> dict[str, Any]:
    r: dict[str, Any] = dict(seed=1, reason="goal", steps=100, success=True, collision=False, d0_m=120.0,
                             d_final_m=2.4, route_completion=0.98, mean_lateral_m=0.2, lane_invasions=0,
                             off_route_steps=0, red_encounters=0, red_violations=0)
    r.update(kw)
    return r


def test_metrics_split_collisions_by_kind() -> None:
    crash = dict(reason="collision", success=False, collision=True)
    m = summarize([result(), result(**crash, collision_kind="vehicle"), result(**crash, collision_kind="static"),
                   result(**crash, collision_kind="vehicle"), result(**crash)])
    assert m["collisions"] == 4
    # A collision without a kind (written before traffic) was static.
    assert m["collisions_by_kind"] == {"static": 2, "vehicle": 2, "pedestrian": 0}
    assert m["collision_vehicle_pct"] == 40.0 and m["collision_static_pct"] == 40.0
    assert summarize([])["collisions_by_kind"] == {"static": 0, "vehicle": 0, "pedestrian": 0}
    assert summarize([result(**crash, collision_kind="pedestrian")])["collisions_by_kind"]["pedestrian"] == 1
    # The ego's own collisions; one recorded before the rule counts as its.
    m = summarize([result(**crash, collision_kind="vehicle", collision_ego_fault=False),
                   result(**crash, collision_kind="vehicle", collision_ego_fault=True), result(**crash)])
    assert m["collisions_ego_fault"] == 2
    with pytest.raises(ResultError, match="collision_kind"):
        summarize([result(**crash, collision_kind="cyclist")])


# -- evaluation, rendering and the env classes with traffic ---------------------------


def test_episode_lists_replay_their_traffic(world: World) -> None:
    from coral.evaluation.protocol import sample_episode_list

    eps = sample_episode_list(world, 3, 30.0, 60.0, seed=4)
    cfg = traffic_config(10.0)

    def first_poses(specs: list[str]) -> list[np.ndarray]:
        b = BatchEnv(world, 3, config=cfg, threads=1, episodes=specs)
        return [b.agent_poses(i) for i in range(3)]

    a, b = first_poses(eps), first_poses(eps)
    assert all(np.array_equal(x, y) and len(x) > 0 for x, y in zip(a, b))
    # Another traffic seed on the same route: other traffic.
    doc = json.loads(eps[0])
    assert isinstance(doc["traffic_seed"], int)
    doc["traffic_seed"] += 1
    c = first_poses([json.dumps(doc), *eps[1:]])
    assert not np.array_equal(a[0], c[0]) and np.array_equal(a[1], c[1])


def test_cli_eval_with_traffic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from coral.cli import main

    out = tmp_path / "ev"
    args = ["eval", "--autopilot", "--maps", "grid", "--n", "6", "--d-min", "60", "--d-max", "120", "--envs", "3"]
    assert main([*args, "--traffic", "vehicles_per_km=25", "--traffic", "idm.time_headway_s=1.2",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Coll (static/vehicle/pedestrian)" in printed and '"vehicles_per_km": 25' in printed
    settings = json.loads((out / "eval.json").read_text())
    assert settings["config"]["traffic"] == {"vehicles_per_km": 25, "idm": {"time_headway_s": 1.2}}
    metrics = json.loads((out / "summary.json").read_text())["maps"][0]["metrics"]
    assert set(metrics["collisions_by_kind"]) == {"static", "vehicle", "pedestrian"}
    row = next(r for r in (out / "summary.csv").read_text().splitlines()[1:])
    header = (out / "summary.csv").read_text().splitlines()[0].split(",")
    assert "collisions_vehicle" in header and "collisions_static" in header
    assert int(row.split(",")[header.index("collisions_vehicle")]) == metrics["collisions_by_kind"]["vehicle"]
    # The list replays with its traffic: the same results in another directory.
    again = tmp_path / "again"
    assert main(["eval", "--autopilot", "--episodes", str(out / "grid" / "episodes.jsonl"), "--envs", "2",
                 "--traffic", "vehicles_per_km=25", "--traffic", "idm.time_headway_s=1.2", "--out", str(again),
                 "--quiet"]) == 0
    assert (again / "grid" / "results.jsonl").read_text() == (out / "grid" / "results.jsonl").read_text()
    # Results with traffic are not mixed with results without.
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    assert "config" in capsys.readouterr().err
    # A bad value is refused before anything is written, naming the field.
    bad = tmp_path / "bad"
    assert main([*args, "--traffic", "vehicles_per_km=-3", "--out", str(bad), "--quiet"]) == 2
    assert "traffic.vehicles_per_km" in capsys.readouterr().err and not (bad / "eval.json").exists()
    assert main([*args, "--traffic", "idm.headway=1", "--out", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "traffic.idm has no key 'headway'" in err and "time_headway_s" in err
    assert main([*args, "--traffic", "idm=1", "--out", str(bad), "--quiet"]) == 2
    assert "traffic.idm is a table" in capsys.readouterr().err


def test_eval_config_refuses_two_densities() -> None:
    from coral.evaluation.protocol import eval_config, stage_params

    stage = {**stage_params(4), "vehicles_per_km": 5.0}
    assert eval_config(stage, {"traffic": {"idm": {"time_headway_s": 1.2}}})["stage"]["vehicles_per_km"] == 5.0
    with pytest.raises(ConfigError, match=r"traffic\.vehicles_per_km = 20.*stage sets its own vehicles_per_km = 5"):
        eval_config(stage, {"traffic": {"vehicles_per_km": 20}})


def test_env_classes_take_the_traffic_config() -> None:
    import gymnasium as gym

    from coral.envs.topdown import AGENT

    cfg = {"traffic": {"vehicles_per_km": 30.0}}
    env = gym.make("coral/Grid-v1", config=cfg, render_mode="rgb_array")
    env.reset(seed=3)
    sim = env.unwrapped.sim  # type: ignore[attr-defined]
    assert len(sim.agent_poses(0)) > 0
    fill = np.array(AGENT[1][1])
    magenta = 0
    for _ in range(30):
        env.step(np.array([0.0, 0.4, 0.0], dtype=np.float32))
        frame = env.render()
        assert frame is not None
        magenta += int((np.abs(frame.reshape(-1, 3).astype(int) - fill).sum(axis=1) <= 6).sum())
    assert magenta > 0, "the live view draws the NPCs"
    env.close()
    with pytest.raises(coral.ParseError, match="vehicles_per_kilometre"):
        gym.make("coral/Grid-v1", config={"traffic": {"vehicles_per_kilometre": 3}})
    from coral.envs import CoralVecEnv

    venv = CoralVecEnv(2, town="grid", config=cfg, seed=1, threads=1)
    venv.reset()
    assert all(len(venv.sim.agent_poses(i)) > 0 for i in range(2))
    venv.close()


def test_env_classes_and_gym_ids_take_the_phase_2_keys(world: World) -> None:
    import gymnasium as gym

    from coral.envs import CoralVecEnv

    traffic = {"vehicles_per_km": 6.0, "parked_per_km": 20.0, "stalled_probability": 1.0,
               "stalled_duration_s": [5.0, 8.0], "stalled_ahead_m": [40.0, 60.0]}
    venv = CoralVecEnv(n_envs=2, world=world, config={"traffic": traffic}, seed=3)
    venv.reset()
    venv.step(np.zeros((2, 3), dtype=np.float32))
    venv.close()
    env = gym.make("coral/Grid-v1", config={"traffic": traffic, "queue_gap_m": 6.0})
    env.reset(seed=1)
    env.step(np.zeros(3, dtype=np.float32))
    env.close()
    for key, value, field in [("stalled_probability", 2.0, r"traffic\.stalled_probability"),
                              ("parked_per_km", -1.0, r"traffic\.parked_per_km"),
                              ("stalled_duration_s", [9.0, 1.0], r"traffic\.stalled_duration_s")]:
        with pytest.raises(ConfigError, match=field):
            BatchEnv(world, 1, config=json.dumps({"traffic": {key: value}}))
    with pytest.raises(coral.ParseError, match="stalled_probabilty"):
        BatchEnv(world, 1, config=json.dumps({"traffic": {"stalled_probabilty": 0.5}}))


def test_a_stalled_vehicle_is_an_agent_ahead_that_stands(world: World) -> None:
    # The stalled vehicle alone (no other traffic), on every episode.
    cfg = {"traffic": {"stalled_probability": 1.0, "stalled_duration_s": [30.0, 30.0]}}
    b = BatchEnv(world, 2, config=json.dumps(cfg), seed=4, threads=1)
    b.reset()
    for i in range(2):
        poses = b.agent_poses(i)
        assert poses.shape == (1, 7) and poses[0, 5] == 0.0
    b.step(np.zeros((2, 3), dtype=np.float32))
    ahead = b.quantities()[:, QUANTITY["agent_ahead_distance"]]
    assert np.all(ahead > 20.0), ahead


def test_the_autopilot_check_in_traffic_drives_its_episodes(world: World) -> None:
    from coral.evaluation.autopilot import drive, traffic_check_config

    cfg = traffic_check_config()
    assert cfg["traffic"] == {"vehicles_per_km": 10.0, "parked_per_km": 20.0, "stalled_probability": 0.3,
                              "pedestrians_per_km": 10.0, "jaywalk_per_min": 0.1}
    tally = drive(world, 8, n_envs=4, seed=0, config=cfg)
    assert len(tally.episodes) == 8
    assert sum(e["success"] for e in tally.episodes) >= 7


def test_pedestrians_are_circles_in_agent_poses_and_replay(world: World) -> None:
    cfg = traffic_config(8.0, pedestrians_per_km=15.0, jaywalk_per_min=1.0)
    b = BatchEnv(world, 2, config=cfg, seed=3, threads=1)
    b.reset()
    for _ in range(200):
        b.step(np.zeros((2, 3), dtype=np.float32))
    rows = b.agent_poses(0)
    peds = rows[rows[:, 6] == 2]
    assert len(peds) >= 5 and np.all(peds[:, 3] == 0.6) and np.all(peds[:, 4] == 0.6)
    assert np.all((peds[:, 5] >= 1.0) & (peds[:, 5] <= 1.6))
    again = BatchEnv(world, 2, config=cfg, seed=3, threads=2)
    again.reset()
    for _ in range(200):
        again.step(np.zeros((2, 3), dtype=np.float32))
    assert np.array_equal(again.agent_poses(0), rows)
    with pytest.raises(ConfigError, match="traffic.jaywalk_per_min"):
        BatchEnv(world, 1, config=traffic_config(1.0, jaywalk_per_min=-1.0))


def traffic_training_config(traffic: dict[str, Any], stage_keys: dict[int, dict[str, Any]]) -> Any:
    """The paper config with a ``[traffic]`` table and some stages' own
    densities, as a TOML file with those tables would read."""
    from coral.config import DEFAULT_CONFIG, config_from_dict, read_tables

    data = read_tables(DEFAULT_CONFIG)
    data["traffic"] = traffic
    data["stage"] = [{**st, **stage_keys.get(k, {})} for k, st in enumerate(data["stage"])]
    return config_from_dict(data, "coral-traffic.toml")


def test_a_training_config_sets_traffic_and_each_stage_its_own_densities(world: World) -> None:
    from coral.config import load_config
    from coral.training.train import env_config

    assert load_config().traffic == {} and "traffic" not in env_config(load_config(), load_config().stage[4]), \
        "the paper's config has no traffic, and its env config is what it was"
    cfg = traffic_training_config({"vehicles_per_km": 2.0, "pedestrians_per_km": 4.0},
                                  {0: {"vehicles_per_km": 0.0, "pedestrians_per_km": 0.0}, 4: {"vehicles_per_km": 8.0}})
    counts = []
    for k in (0, 2, 4):
        env = env_config(cfg, cfg.stage[k])
        assert env["traffic"] == {"vehicles_per_km": 2.0, "pedestrians_per_km": 4.0}
        b = BatchEnv(world, 1, config=json.dumps(env), seed=0, threads=1)
        b.reset()
        counts.append(len(b.agent_poses(0)))
    assert counts[0] == 0, "stage 0 sets no traffic of its own: none"
    assert 0 < counts[1] < counts[2], "stage 2 runs the table's densities, stage 4 more vehicles"
    # The simulator checks the table and each stage's densities at load,
    # naming the file, the stage and the key.
    with pytest.raises(ConfigError, match=r"coral-traffic\.toml: \[\[stage\]\] 3: .*stage\.pedestrians_per_km = -1"):
        traffic_training_config({}, {3: {"pedestrians_per_km": -1.0}})
    with pytest.raises(ConfigError, match=r"coral-traffic\.toml: \[traffic\]: .*vehicles_per_kilometre"):
        traffic_training_config({"vehicles_per_kilometre": 3.0}, {})
    with pytest.raises(ConfigError, match=r"\[traffic\]: .*traffic\.stalled_probability = 2"):
        load_config(overrides={"traffic.stalled_probability": 2.0})


def test_a_run_trains_and_evaluates_its_stages_in_its_traffic(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from coral.training.train import RunSpec, train

    cfg = traffic_training_config({"vehicles_per_km": 6.0, "pedestrians_per_km": 10.0},
                                  {4: {"stalled_probability": 1.0}})
    tiny = {"train.stage_eval_episodes": 2, "train.stage_eval_min_steps": 0, "train.episode_step_limit": 60,
            "train.checkpoint_every_steps": 0,
            "ppo.n_steps": 256, "ppo.batch_size": 128, "ppo.n_epochs": 1, "train.n_envs": 2}
    from coral.config import as_dict, config_from_dict

    data = as_dict(cfg)
    for key, value in tiny.items():
        section, name = key.split(".")
        data[section][name] = value
    run = tmp_path / "run"
    train(RunSpec(config=config_from_dict(data, "tiny-traffic"), map="compact", out=run, seed=0, total_steps=1280,
                  progress=False))
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["traffic"] == {"vehicles_per_km": 6.0, "pedestrians_per_km": 10.0}
    assert recorded["stage"][4]["stalled_probability"] == 1.0
    evals = sorted((run / "stage_evals").glob("*.jsonl"))
    assert evals, "the stages were evaluated"


def test_the_traffic_curriculum_scales_the_table_per_stage() -> None:
    from coral.config import DEFAULT_CONFIG, load_config
    from coral.training.curriculum import Curriculum

    cfg = load_config(DEFAULT_CONFIG.parent / "coral-traffic.toml")
    cur = Curriculum.from_config(cfg)
    s0, s2, s4 = cur.stage_params[0], cur.stage_params[2], cur.stage_params[4]
    assert (s0["vehicles_per_km"], s0["pedestrians_per_km"], s0["parked_per_km"], s0["stalled_probability"]) == (0, 0, 0, 0)
    assert (s2["vehicles_per_km"], s2["pedestrians_per_km"], s2["stalled_probability"]) == (5.0, 5.0, 0.15)
    assert "jaywalk_per_min" not in s2, "a per-pedestrian rate: fewer pedestrians already cross less"
    assert s4 == cfg.stage[4], "the full table: the stage is left as it is"
    # The distance switch holds Stage 4, and with it the full traffic.
    held = Curriculum.from_config(load_config(DEFAULT_CONFIG.parent / "coral-traffic.toml",
                                              overrides={"curriculum.distance_schedule": False}))
    assert held.sim_params(0) == cfg.stage[4]
    # A stage's own density wins over the scaled table.
    own = traffic_training_config({"vehicles_per_km": 10.0}, {0: {"vehicles_per_km": 3.0}})
    from dataclasses import replace

    cur = Curriculum.from_config(replace(own, curriculum=replace(own.curriculum, traffic_scale=[0.0] * 5)))
    assert cur.stage_params[0]["vehicles_per_km"] == 3.0 and cur.stage_params[1]["vehicles_per_km"] == 0.0
    for bad in ([0.5] * 4, [0.0, 0.0, 0.5, 1.0, 1.5]):
        with pytest.raises(ConfigError, match=r"curriculum\.traffic_scale"):
            load_config(overrides={"curriculum.traffic_scale": bad})
