"""Evaluation protocol: metrics on hand-built results, episode lists,
replay determinism, `coral eval` end to end, atomic writes."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import coral
from coral import World
from coral.common.atomic import atomic_open, write_jsonl, write_text
from coral.cli import main
from coral.evaluation.protocol import eval_config, evaluate, load_episode_list, load_stages, sample_episode_list, save_episode_list, stage_params
from coral.evaluation.metrics import ResultError, fisher_exact_p, mean_ci, summarize


def result(**kw: Any) -> dict[str, Any]:
    """A hand-built result: a 100-step successful episode unless overridden."""
    r: dict[str, Any] = dict(seed=1, reason="goal", steps=100, success=True, collision=False, d0_m=120.0,
                             d_final_m=2.4, route_completion=0.98, mean_lateral_m=0.2, lane_invasions=0,
                             off_route_steps=0, red_encounters=0, red_violations=0)
    r.update(kw)
    return r


# -- metrics ------------------------------------------------------------------------


def test_summarize_known_answers() -> None:
    rs = [
        result(steps=100, mean_lateral_m=0.2, off_route_steps=10, lane_invasions=1, red_encounters=2,
               red_violations=1, route_completion=0.98),
        result(reason="collision", success=False, collision=True, steps=300, mean_lateral_m=0.6, off_route_steps=30,
               lane_invasions=2, red_encounters=1, route_completion=0.5),
        result(reason="stuck", success=False, steps=600, mean_lateral_m=0.1, route_completion=0.1),
        result(reason="timeout", success=False, steps=5000, mean_lateral_m=0.0, route_completion=0.0),
    ]
    m = summarize(rs)
    steps = 100 + 300 + 600 + 5000
    assert m["episodes"] == 4 and m["steps"] == steps
    assert m["successes"] == 1 and m["success_pct"] == 25.0
    assert m["collisions"] == 1 and m["collision_pct"] == 25.0
    assert m["off_route_pct"] == pytest.approx(100 * 40 / steps)
    # Step-weighted: (0.2*100 + 0.6*300 + 0.1*600 + 0) / 6000.
    assert m["mean_lateral_m"] == pytest.approx((20 + 180 + 60) / steps)
    assert m["lane_invasion_pct"] == pytest.approx(100 * 3 / steps)
    assert (m["red_encounters"], m["red_violations"]) == (3, 1)
    assert m["red_violation_pct"] == pytest.approx(100 / 3)
    assert m["route_completion_pct"] == pytest.approx(100 * (0.98 + 0.5 + 0.1 + 0.0) / 4)
    assert (m["stuck"], m["timeout"]) == (1, 1)
    assert m["ended"] == {"goal": 1, "collision": 1, "sidewalk": 0, "off_road": 0, "off_route": 0,
                          "opposite_lane": 0, "stuck": 1, "timeout": 1, "lane_departure": 0, "overspeed": 0,
                          "red_light": 0}


def test_summarize_zero_episodes() -> None:
    m = summarize([])
    assert m["episodes"] == 0 and m["steps"] == 0 and m["successes"] == 0
    for k in ("success_pct", "collision_pct", "off_route_pct", "mean_lateral_m", "lane_invasion_pct",
              "route_completion_pct", "red_violation_pct"):
        assert m[k] is None, k
    assert (m["red_encounters"], m["red_violations"], m["stuck"], m["timeout"]) == (0, 0, 0, 0)
    json.dumps(m, allow_nan=False)  # writable as strict JSON


def test_summarize_zero_step_episodes() -> None:
    # Zero-step episodes count for the episode rates, not for the step rates.
    only = summarize([result(steps=0, mean_lateral_m=0.0, route_completion=0.0, success=False, reason="timeout")])
    assert only["success_pct"] == 0.0 and only["route_completion_pct"] == 0.0
    assert only["off_route_pct"] is None and only["mean_lateral_m"] is None and only["lane_invasion_pct"] is None
    mixed = summarize([result(steps=0, mean_lateral_m=5.0, success=False, reason="timeout"),
                       result(steps=50, mean_lateral_m=0.4, off_route_steps=5)])
    assert mixed["success_pct"] == 50.0
    assert mixed["mean_lateral_m"] == pytest.approx(0.4) and mixed["off_route_pct"] == pytest.approx(10.0)


def test_summarize_episode_ending_on_first_step() -> None:
    m = summarize([result(reason="collision", success=False, collision=True, steps=1, mean_lateral_m=0.3,
                          off_route_steps=1, lane_invasions=1, route_completion=0.0)])
    assert m["steps"] == 1 and m["collision_pct"] == 100.0
    assert m["off_route_pct"] == 100.0 and m["lane_invasion_pct"] == 100.0 and m["mean_lateral_m"] == 0.3


def test_summarize_no_red_lights() -> None:
    m = summarize([result(), result()])
    assert (m["red_encounters"], m["red_violations"]) == (0, 0) and m["red_violation_pct"] is None


@pytest.mark.parametrize("bad, match", [
    ({"steps": -1}, "steps"), ({"reason": "crash"}, "reason"), ({"off_route_steps": 200}, "off_route_steps"),
    ({"mean_lateral_m": math.nan}, "mean_lateral_m"), ({"lane_invasions": 1.5}, "lane_invasions"),
])
def test_summarize_names_bad_fields(bad: dict[str, Any], match: str) -> None:
    with pytest.raises(ResultError, match=match):
        summarize([result(), result(index=7, **bad)])
    r = result()
    del r["success"]
    with pytest.raises(ResultError, match="result 0: missing success"):
        summarize([r])


def test_fisher_matches_the_paper() -> None:
    # LiDAR ablation: 100, 99 and 96 successes of 100.
    assert fisher_exact_p(100, 100, 99, 100) == pytest.approx(1.0)
    assert round(fisher_exact_p(99, 100, 96, 100), 2) == 0.37
    assert round(fisher_exact_p(100, 100, 96, 100), 2) == 0.12
    assert fisher_exact_p(98, 100, 99, 100) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="successes_a"):
        fisher_exact_p(5, 4, 1, 4)


def test_mean_ci() -> None:
    one = mean_ci([80.0])
    assert one.mean == 80.0 and one.half is None and one.n == 1
    assert mean_ci([]).mean is None
    two = mean_ci([90.0, 100.0])
    # t(0.975, 1) = 12.706; sd = 7.071; half = 12.706 * 7.071 / sqrt(2) = 63.53.
    assert two.mean == 95.0 and two.half == pytest.approx(63.53, abs=0.01)
    three = mean_ci([1.0, 2.0, 3.0, None])
    assert three.n == 3 and three.half == pytest.approx(4.303 * 1.0 / math.sqrt(3), rel=1e-3)
    assert mean_ci([5.0, 5.0]).half == 0.0


# -- stages, lists -------------------------------------------------------------------


def test_stage_defaults_come_from_the_config() -> None:
    stages = load_stages()
    assert len(stages) == 5 and [s["d_min_m"] for s in stages] == [10, 20, 40, 70, 100]
    s4 = stage_params()
    assert (s4["d_min_m"], s4["d_max_m"]) == (100.0, 150.0)
    assert s4["tolerances"]["stuck_steps"] == 130 and stages[0]["tolerances"]["sidewalk_steps"] is None
    cfg = eval_config()
    assert cfg["mode"] == "eval" and cfg["stage"] == s4
    with pytest.raises(coral.ConfigError, match="mode"):
        eval_config(extra={"mode": "train"})
    with pytest.raises(coral.ConfigError, match="stage 7"):
        stage_params(7)


def test_episode_list_round_trip(world: World, tmp_path: Path) -> None:
    eps = sample_episode_list(world, 3, 20.0, 40.0, seed=5)
    assert eps == sample_episode_list(world, 3, 20.0, 40.0, seed=5)
    p = tmp_path / "l" / "eps.jsonl"
    save_episode_list(p, eps)
    assert load_episode_list(p) == eps and len(p.read_text().splitlines()) == 3


def test_episode_list_errors_name_file_and_line(tmp_path: Path, world: World) -> None:
    good = sample_episode_list(world, 1, 20.0, 40.0)[0]
    p = tmp_path / "bad.jsonl"
    p.write_text(good + "\n\n{not json\n")
    with pytest.raises(coral.EpisodeError, match=r"bad\.jsonl:3: not JSON"):
        load_episode_list(p)
    p.write_text(good + "\n[1, 2]\n")
    with pytest.raises(coral.EpisodeError, match=r"bad\.jsonl:2: expected an episode spec"):
        load_episode_list(p)
    p.write_text('{"map": "grid-0"}\n')
    with pytest.raises(coral.EpisodeError, match=r"bad\.jsonl:1: episode spec lacks seed"):
        load_episode_list(p)
    p.write_text("")
    with pytest.raises(coral.EpisodeError, match="empty"):
        load_episode_list(p)
    with pytest.raises(coral.EpisodeError, match="not found"):
        load_episode_list(tmp_path / "missing.jsonl")


# -- evaluate ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_list(world: World) -> list[str]:
    return sample_episode_list(world, 6, 20.0, 40.0, seed=3)


def test_evaluate_plays_each_episode_once_in_order(world: World, short_list: list[str]) -> None:
    calls: list[tuple[int, int]] = []
    rs = evaluate("autopilot", world, short_list, n_envs=4, progress=lambda d, t: calls.append((d, t)))
    assert [r["index"] for r in rs] == list(range(6))
    seeds = [json.loads(e)["seed"] for e in short_list]
    assert [r["episode_seed"] for r in rs] == seeds and [r["seed"] for r in rs] == seeds
    assert all(r["map"] == world.name for r in rs)
    assert calls[-1] == (6, 6) and all(r["reason"] in ("goal", "collision", "stuck", "timeout") for r in rs)
    assert summarize(rs)["success_pct"] == 100.0


def test_replay_is_deterministic(world: World, short_list: list[str]) -> None:
    a = evaluate("autopilot", world, short_list, n_envs=4)
    b = evaluate("autopilot", world, short_list, n_envs=4)
    assert a == b
    # Neither the env count nor playing a part of the list changes a result.
    c = evaluate("autopilot", world, short_list, n_envs=1)
    part = evaluate("autopilot", world, short_list[3:], n_envs=2, indices=[3, 4, 5])
    assert c == a and part == a[3:]


def test_random_and_function_policies(world: World, short_list: list[str]) -> None:
    r1 = evaluate("random", world, short_list[:2], n_envs=2, seed=1)
    r2 = evaluate("random", world, short_list[:2], n_envs=1, seed=1)
    assert r1 == r2
    seen: list[int] = []

    def brake(obs: Any) -> Any:
        import numpy as np

        seen.append(obs.shape[0])
        assert obs.dtype == np.float32 and obs.shape[1] == 99
        return np.tile(np.array([0.0, 0.0, 1.0], dtype=np.float32), (obs.shape[0], 1))

    rs = evaluate(brake, world, short_list[:3], n_envs=2)
    assert all(r["reason"] == "stuck" and r["steps"] == 600 for r in rs)
    assert set(seen) == {16}, "always batches of PLAY_ROWS rows"
    # Envs 0 and 1 play list blocks [0, 1] and [2]: a call per step while one plays.
    assert len(seen) == 2 * 600
    with pytest.raises(coral.ConfigError, match="shape"):
        evaluate(lambda o: o[:, :2], world, short_list[:1])
    with pytest.raises(coral.ConfigError, match="policy 'bogus'"):
        evaluate("bogus", world, short_list[:1])


def test_a_network_policy_s_results_do_not_depend_on_the_batch(world: World, short_list: list[str]) -> None:
    """A network's output for a row changes (~1e-6) with the number of rows
    in its batch; the evaluation calls it on batches of one size, so neither
    --envs, nor a resumed evaluation playing only part of the list, nor a
    one-env replay (`coral render`) changes an episode."""
    import torch

    from coral.common.batches import PLAY_ROWS, in_fixed_batches

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(99, 256), torch.nn.Tanh(), torch.nn.Linear(256, 256), torch.nn.Tanh(),
                              torch.nn.Linear(256, 3))

    def drive(obs: Any) -> Any:
        with torch.no_grad():
            out = net(torch.as_tensor(obs)).numpy()
        # Steer from the net, throttle about 0.6 with the net's wobble, no brake.
        return np.stack([np.tanh(out[:, 0]), 0.6 + 0.1 * np.tanh(out[:, 1]), np.zeros(len(out))], 1).astype(np.float32)

    rng = np.random.default_rng(0)
    rows = rng.uniform(-1, 1, (PLAY_ROWS, 99)).astype(np.float32)
    assert any(not np.array_equal(drive(rows[:m])[0], drive(rows)[0]) for m in range(1, PLAY_ROWS)), \
        "this torch gives a row the same output in every batch size: the test shows nothing here"
    # What the scheme rests on: in a batch of PLAY_ROWS rows, a row's output
    # depends neither on its position nor on the rows beside it.
    ref = drive(rows)[3]
    for pos in (0, 7, PLAY_ROWS - 1):
        other = rng.uniform(-1, 1, (PLAY_ROWS, 99)).astype(np.float32)
        other[pos] = rows[3]
        np.testing.assert_array_equal(drive(other)[pos], ref)
    np.testing.assert_array_equal(in_fixed_batches(drive, rows[3:4])[0], ref)
    np.testing.assert_array_equal(in_fixed_batches(drive, np.concatenate([rows, rows[:5]]))[PLAY_ROWS + 3], ref)

    a = evaluate(drive, world, short_list, n_envs=4)
    assert evaluate(drive, world, short_list, n_envs=1) == a
    assert evaluate(drive, world, short_list[2:], n_envs=3, indices=[2, 3, 4, 5]) == a[2:]


def test_evaluate_rejects_episodes_of_another_map(short_list: list[str]) -> None:
    with pytest.raises(coral.EpisodeError, match="sampled on map 'grid-0'"):
        evaluate("autopilot", World.town("compact", 0), short_list[:1])


# -- atomic writes --------------------------------------------------------------------------


def test_atomic_write_leaves_no_partial_file(tmp_path: Path) -> None:
    p = tmp_path / "out.txt"
    write_text(p, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(p) as f:
            f.write("half of the new")
            raise RuntimeError("writer failed")
    assert p.read_text() == "old\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.txt"], "the temporary file is removed"

    def rows() -> Any:
        yield {"a": 1}
        raise ValueError("generator failed")

    q = tmp_path / "new.jsonl"
    with pytest.raises(ValueError):
        write_jsonl(q, rows())
    assert not q.exists() and list(tmp_path.iterdir()) == [p]
    write_jsonl(q, [{"a": 1}, {"b": 2}])
    assert q.read_text() == '{"a":1}\n{"b":2}\n'
    assert oct(q.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


# -- coral eval -----------------------------------------------------------------------------


def _eval(out: Path, *extra: str) -> int:
    return main(["eval", "--autopilot", "--maps", "grid,compact", "--n", "4", "--d-min", "20", "--d-max", "40",
                 "--envs", "4", "--out", str(out), "--quiet", *extra])


def test_cli_eval_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    assert _eval(out) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [m["map"] for m in summary["maps"]] == ["grid", "compact"]
    for m in summary["maps"]:
        d = out / m["map"]
        results = [json.loads(x) for x in (d / "results.jsonl").read_text().splitlines()]
        assert [r["index"] for r in results] == [0, 1, 2, 3]
        assert m["metrics"] == summarize(results)
        assert len(load_episode_list(d / "episodes.jsonl")) == 4
    md = (out / "summary.md").read_text()
    assert "| Town | P_succ (%) | P_coll (%) | P_off (%) | e_lat (m) | P_lane (%) | Red (E/V) | P_comp (%)" in md
    assert "| grid |" in md and "| compact |" in md
    csv_lines = (out / "summary.csv").read_text().splitlines()
    assert csv_lines[0].startswith("map,world,success_pct") and len(csv_lines) == 3
    assert json.loads((out / "eval.json").read_text())["stage_params"] == stage_params(4)
    prov = json.loads((out / "eval.json").read_text())["provenance"]
    assert {"commit", "dirty", "coral_version", "cpu_isa", "sim_threads"} <= set(prov)
    summary = json.loads((out / "summary.json").read_text())
    assert all(len(m["world_sha256"]) == 64 for m in summary["maps"])


def test_cli_eval_rerun_does_not_redo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "ev"
    assert _eval(out) == 0
    res = out / "grid" / "results.jsonl"
    before = (res.read_bytes(), res.stat().st_mtime_ns)
    played: list[int] = []
    import coral.evaluation.runs as er

    real = er.evaluate

    def counting(*a: Any, **kw: Any) -> Any:
        played.extend(kw["indices"])
        return real(*a, **kw)

    monkeypatch.setattr(er, "evaluate", counting)
    assert _eval(out) == 0
    assert played == [] and (res.read_bytes(), res.stat().st_mtime_ns) == before
    # An interrupted run: two results lost; only those are played again.
    lines = res.read_text().splitlines()
    res.write_text("\n".join(lines[:1] + lines[3:]) + "\n")
    assert _eval(out) == 0
    assert sorted(played) == [1, 2]
    assert res.read_bytes() == before[0]
    played.clear()
    assert _eval(out, "--redo") == 0
    assert sorted(played) == [0, 0, 1, 1, 2, 2, 3, 3] and res.read_bytes() == before[0]


def test_cli_eval_refuses_mixing_settings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ev"
    assert _eval(out) == 0
    assert main(["eval", "--random", "--maps", "grid", "--n", "4", "--d-min", "20", "--d-max", "40",
                 "--out", str(out), "--quiet"]) == 2
    assert 'policy = "autopilot"' in capsys.readouterr().err
    assert _eval(out, "--seed", "9") == 2
    assert "differs from the requested episode list" in capsys.readouterr().err


def test_cli_eval_replays_a_list(tmp_path: Path, world: World) -> None:
    lst = tmp_path / "list.jsonl"
    save_episode_list(lst, sample_episode_list(world, 3, 20.0, 40.0, seed=11))
    a, b = tmp_path / "a", tmp_path / "b"
    # The map is taken from the list when --maps is not given.
    assert main(["eval", "--autopilot", "--episodes", str(lst), "--out", str(a), "--quiet"]) == 0
    assert main(["eval", "--autopilot", "--episodes", str(lst), "--maps", "grid", "--envs", "1", "--out", str(b),
                 "--quiet"]) == 0
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["maps"][0]["list_sha256"] == sb["maps"][0]["list_sha256"]
    assert sa["maps"][0]["metrics"] == sb["maps"][0]["metrics"] and sa["maps"][0]["metrics"]["episodes"] == 3
    assert (a / "grid" / "results.jsonl").read_text() == (b / "grid" / "results.jsonl").read_text()
    assert main(["eval", "--autopilot", "--episodes", str(lst), "--maps", "compact", "--out", str(tmp_path / "c"),
                 "--quiet"]) == 2


def test_cli_eval_missing_xodr_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--autopilot", "--maps", str(tmp_path / "Town05.xodr"), "--n", "2",
                 "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "Town05.xodr" in capsys.readouterr().err


def test_cli_eval_model(tmp_path: Path, reward: Any) -> None:
    """A saved (untrained) PPO model: observation size from the model, run.json
    copied into the evaluation directory."""
    import torch
    from stable_baselines3 import PPO

    from coral.envs.vec_env import CoralVecEnv

    env = CoralVecEnv(2, reward_fn=reward, town="grid", config={"lidar": {"n_bins": 32}})
    run = tmp_path / "run"
    (run / "final").mkdir(parents=True)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu")
    # A braking policy: its episodes end stuck after 600 steps (fast to play).
    net = model.policy.action_net
    torch.nn.init.zeros_(net.weight)
    with torch.no_grad():
        net.bias.copy_(torch.tensor([0.0, -1.0, 1.0]))
    model.save(run / "final" / "model.zip")
    out = tmp_path / "ev"
    assert main(["eval", "--model", str(run), "--maps", "grid", "--n", "2", "--d-min", "20", "--d-max", "30",
                 "--out", str(out), "--quiet"]) == 0
    settings = json.loads((out / "eval.json").read_text())
    assert settings["config"] == {"lidar": {"n_bins": 32}} and settings["model"] == str((run / "final").resolve())
    metrics = json.loads((out / "summary.json").read_text())["maps"][0]["metrics"]
    assert metrics["episodes"] == 2 and metrics["stuck"] == 2
    assert not (out / "run.json").exists()
    info = {"system": "coral", "seed": 3, "map": "grid", "total_steps": 1000, "reward_schedule": True,
            "distance_schedule": True, "lidar_bins": 32, "config": "configs/coral.toml"}
    (run / "run.json").write_text(json.dumps(info))
    out2 = tmp_path / "ev2"
    assert main(["eval", "--model", str(run / "final"), "--maps", "grid", "--n", "2", "--d-min", "20",
                 "--d-max", "30", "--out", str(out2), "--quiet"]) == 0
    assert json.loads((out2 / "run.json").read_text()) == info
    assert (out2 / "grid" / "results.jsonl").read_text() == (out / "grid" / "results.jsonl").read_text()


def test_constant_policy(world: World, short_list: list[str]) -> None:
    from coral.evaluation.protocol import ConstantPolicy

    a = evaluate("constant", world, short_list[:3], n_envs=2)
    # The built-in path (no observations) plays as the same action given as a policy function.
    b = evaluate(lambda obs: ConstantPolicy(0.5)(obs), world, short_list[:3], n_envs=3)
    assert a == b and a == evaluate(ConstantPolicy(), world, short_list[:3], n_envs=1)
    assert ConstantPolicy(0.25).label == "constant 0.25"
    assert ConstantPolicy(0.3)(np.zeros((2, 99), dtype=np.float32)).tolist() == [[0.0, pytest.approx(0.3), 0.0]] * 2
    with pytest.raises(coral.ConfigError, match="throttle 1.5"):
        ConstantPolicy(1.5)


def test_cli_eval_constant_and_route_kinds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from coral.evaluation.route_kinds import summarize_by_route_kind

    out = tmp_path / "ev"
    assert main(["eval", "--constant", "--maps", "grid", "--n", "4", "--d-min", "20", "--d-max", "40", "--envs", "4",
                 "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (s["policy"], s["constant_throttle"]) == ("constant 0.5", 0.5)
    m = s["maps"][0]
    results = [json.loads(x) for x in (out / "grid" / "results.jsonl").read_text().splitlines()]
    assert m["by_route_kind"] == summarize_by_route_kind(results, load_episode_list(out / "grid" / "episodes.jsonl"))
    assert sum(v["episodes"] for v in m["by_route_kind"].values()) == 4
    # Another throttle is another policy: refused in the same directory.
    assert main(["eval", "--constant", "0.3", "--maps", "grid", "--n", "4", "--d-min", "20", "--d-max", "40",
                 "--out", str(out), "--quiet"]) == 2
    assert 'policy = "constant 0.5"' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--constant", "--autopilot", "--out", str(tmp_path / "x")])
