"""`coral report` on hand-built run and evaluation directories with known
contents."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import pytest

import coral
from coral.cli import main
from coral.evaluation.metrics import fisher_exact_p, mean_ci, summarize
from coral.evaluation.report import build_report, read_stage_evals, read_run
from coral.evaluation.tables import format_p


def result(success: bool, steps: int = 100, **kw: Any) -> dict[str, Any]:
    r: dict[str, Any] = dict(seed=1, reason="goal" if success else "collision", steps=steps, success=success,
                             collision=not success, d0_m=100.0, d_final_m=2.0 if success else 50.0,
                             route_completion=0.98 if success else 0.5, mean_lateral_m=0.2, lane_invasions=0,
                             off_route_steps=0, red_encounters=0, red_violations=0, map="grid-0", episode_seed=1)
    r.update(kw)
    return r


def run_json(system: str = "coral", seed: int = 0, reward: bool = True, distance: bool = True,
             bins: int = 64) -> dict[str, Any]:
    return {"system": system, "seed": seed, "map": "grid", "total_steps": 500000, "reward_schedule": reward,
            "distance_schedule": distance, "lidar_bins": bins, "config": "configs/coral.toml"}


def make_run(d: Path, info: dict[str, Any], stage_success: dict[int, int] | None = None,
             progress: bool = False) -> Path:
    """A run directory; stage k gets 10 mid + 10 end episodes of which
    stage_success[k] succeed (the first ones, mid before end)."""
    d.mkdir(parents=True)
    (d / "run.json").write_text(json.dumps(info))
    for k, n_succ in (stage_success or {}).items():
        (d / "stage_evals").mkdir(exist_ok=True)
        for w, when in enumerate(("mid", "end")):
            rows = [dict(result(10 * w + i < n_succ, red_encounters=1, red_violations=i % 2), index=i, stage=k,
                         when=when, global_step=1000 * k + 500 * w) for i in range(10)]
            (d / "stage_evals" / f"stage{k}_{when}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if progress:
        lines = ["global_step,stage,ep_rew_mean,success_rate,ep_len_mean"]
        lines += [f"{s * 1000},{min(s // 3, 4)},{s * 1.5},{min(1.0, s / 10)},{100 + s}" for s in range(1, 16)]
        (d / "progress.csv").write_text("\n".join(lines) + "\n")
    return d


def make_eval(d: Path, maps: dict[str, list[dict[str, Any]]], info: dict[str, Any] | None = None,
              sha: str = "L1", policy: str = "autopilot") -> Path:
    """An evaluation directory as `coral eval` writes it (summary.json only)."""
    d.mkdir(parents=True)
    entries = [{"map": m, "spec": m, "world": f"{m}-0", "list_sha256": sha, "metrics": summarize(rs)}
               for m, rs in maps.items()]
    (d / "summary.json").write_text(json.dumps({"policy": policy, "stage": 4, "maps": entries}))
    if info is not None:
        (d / "run.json").write_text(json.dumps(info))
    return d


def successes(n_succ: int, n: int = 100) -> list[dict[str, Any]]:
    return [result(i < n_succ) for i in range(n)]


def read_csv(p: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(p.read_text())))


# -- per-stage ---------------------------------------------------------------------------


def test_per_stage_table_single_runs(tmp_path: Path) -> None:
    a = make_run(tmp_path / "coral", run_json(), {0: 20, 4: 19})
    b = make_run(tmp_path / "e2e", run_json("e2e_ppo"), {0: 2})
    out = tmp_path / "rep"
    written = build_report([str(a), str(b)], out)
    assert out / "per_stage.md" in written and out / "report.md" in written
    rows = json.loads((out / "per_stage.json").read_text())["rows"]
    got = [(r["system"], r["stage"], r["success_pct"], r["collision_pct"], r["episodes"]) for r in rows]
    assert got == [("CORAL", "0 (10–20 m)", 100.0, 0.0, 20), ("CORAL", "4 (100–150 m)", 95.0, 5.0, 20),
                   ("E2E PPO", "0 (10–20 m)", 10.0, 90.0, 20)]
    # Red lights: 20 encounters, violations on odd indices: 10.
    assert (rows[0]["red_encounters"], rows[0]["red_violations"]) == (20, 10)
    md = (out / "per_stage.md").read_text()
    assert "| Method | Stage (route distance) | P_succ (%) | P_coll (%) | P_off (%) | e_lat (m) | P_lane (%) | Red (E/V) |" in md
    assert "| CORAL | 4 (100–150 m) | 95.0 | 5.0 | 0.00 | 0.20 | 0.00 | 20/10 | 20 |" in md
    assert "Seeds" not in md
    assert read_csv(out / "per_stage.csv")[1]["success_pct"] == "95.0"


def test_per_stage_mean_and_ci_over_seeds(tmp_path: Path) -> None:
    runs = [make_run(tmp_path / f"s{s}", run_json(seed=s), {2: n}) for s, n in ((0, 20), (1, 18), (2, 16))]
    out = tmp_path / "rep"
    build_report([str(r) for r in runs], out)
    row = json.loads((out / "per_stage.json").read_text())["rows"][0]
    want = mean_ci([100.0, 90.0, 80.0])
    assert row["success_pct"]["mean"] == pytest.approx(90.0) and row["success_pct"]["n"] == 3
    assert row["success_pct"]["ci95"] == pytest.approx(want.half)
    assert row["episodes"] == 60 and row["seeds"] == 3
    md = (out / "per_stage.md").read_text()
    assert f"90.0 ± {want.half:.1f}" in md and "| Seeds |" in md
    c = read_csv(out / "per_stage.csv")[0]
    assert float(c["success_pct"]) == pytest.approx(90.0) and float(c["success_pct_ci95"]) == pytest.approx(want.half)
    assert c["success_pct_n"] == "3"


def test_stage_evals_are_checked(tmp_path: Path) -> None:
    r = make_run(tmp_path / "r", run_json(), {1: 10})
    f = r / "stage_evals" / "stage1_mid.jsonl"
    rows = [json.loads(x) for x in f.read_text().splitlines()]
    rows[3]["stage"] = 2
    f.write_text("".join(json.dumps(x) + "\n" for x in rows))
    with pytest.raises(coral.ConfigError, match=r"stage1_mid\.jsonl:4: stage 2 in a stage-1 file"):
        read_stage_evals(read_run(r))
    rows[3]["stage"] = 1
    del rows[3]["steps"]
    f.write_text("".join(json.dumps(x) + "\n" for x in rows))
    with pytest.raises(coral.ConfigError, match=r"stage1_mid\.jsonl: result 3.*missing steps"):
        read_stage_evals(read_run(r))


def test_run_json_is_checked(tmp_path: Path) -> None:
    bad = run_json()
    bad["seed"] = "zero"
    make_run(tmp_path / "r", bad)
    with pytest.raises(coral.ConfigError, match=r"run\.json: seed = 'zero' is not an int"):
        build_report([str(tmp_path / "r")], tmp_path / "rep")


# -- cross-town --------------------------------------------------------------------------------


def test_cross_town_table(tmp_path: Path) -> None:
    e = make_eval(tmp_path / "ev", {"grid": successes(93), "compact": successes(68) + [result(False, reason="timeout",
                                                                                             collision=False)]})
    out = tmp_path / "rep"
    main(["report", str(e), "--out", str(out)])
    rows = json.loads((out / "cross_town.json").read_text())["rows"]
    assert [(r["map"], r["success_pct"], r["episodes"]) for r in rows] == [("grid", 93.0, 100),
                                                                           ("compact", 68 / 101 * 100, 101)]
    assert rows[1]["timeout"] == 1
    md = (out / "cross_town.md").read_text()
    assert "| Town | P_succ (%) | P_coll (%) | P_off (%) | e_lat (m) | P_lane (%) | Red (E/V) | P_comp (%) |" in md
    assert "| grid | 93.0 | 7.0 |" in md and "Policy: autopilot." in md


def test_cross_town_groups_seeds_of_one_configuration(tmp_path: Path) -> None:
    e0 = make_eval(tmp_path / "e0", {"grid": successes(90)}, run_json(seed=0))
    e1 = make_eval(tmp_path / "e1", {"grid": successes(100)}, run_json(seed=1))
    e2 = make_eval(tmp_path / "e2", {"grid": successes(50)}, run_json("e2e_ppo"))
    out = tmp_path / "rep"
    build_report([str(e0), str(e1), str(e2)], out)
    rows = json.loads((out / "cross_town.json").read_text())["rows"]
    assert [(r["policy"], r["map"]) for r in rows] == [("CORAL", "grid"), ("E2E PPO", "grid")]
    assert rows[0]["success_pct"]["mean"] == 95.0 and rows[0]["seeds"] == 2
    assert rows[1]["success_pct"] == 50.0


def test_seeds_trained_from_two_checkouts_are_one_configuration(tmp_path: Path) -> None:
    # The same config file by two paths (two frozen worktrees) is one
    # configuration; a file of the same name that holds other values is not.
    a = dict(run_json(seed=0), config="/w/a/configs/coral-x.toml")
    b = dict(run_json(seed=1), config="/w/b/configs/coral-x.toml")
    srcs = []
    for name, info, ppo in (("e0", a, 0.99), ("e1", b, 0.99), ("e2", dict(b, seed=2), 0.9)):
        run = make_run(tmp_path / f"run-{name}", info)
        (run / "config.json").write_text(json.dumps({"ppo": {"gamma": ppo}}))
        ev = make_eval(tmp_path / name, {"grid": successes(90 if name == "e0" else 100)})
        srcs.append(f"{run}:{ev}")
    build_report(srcs, tmp_path / "rep")
    rows = json.loads((tmp_path / "rep" / "cross_town.json").read_text())["rows"]
    assert [r["seeds"] if isinstance(r["success_pct"], dict) else 1 for r in rows] == [2, 1]
    assert rows[0]["success_pct"]["mean"] == 95.0


def test_per_seed_table_lists_every_seed_on_every_map_with_its_red_lights(tmp_path: Path) -> None:
    srcs = []
    for seed, (g, t) in enumerate(((90, 40), (70, 10))):
        reds = [result(True, red_encounters=2, red_violations=seed) for _ in range(10)]
        srcs.append(str(make_eval(tmp_path / f"g{seed}", {"grid": successes(g)[:90] + reds}, run_json(seed=seed))))
        srcs.append(str(make_eval(tmp_path / f"t{seed}", {"Town01": successes(t)}, run_json(seed=seed))))
    # one seed only: no row (the cross-town table already shows it), nor the references
    srcs.append(str(make_eval(tmp_path / "e2e", {"grid": successes(50)}, run_json("e2e_ppo"))))
    srcs.append(str(make_eval(tmp_path / "auto", {"grid": successes(100)})))
    build_report(srcs, tmp_path / "rep")
    rows = json.loads((tmp_path / "rep" / "cross_town_per_seed.json").read_text())["rows"]
    assert [(r["policy"], r["seed"]) for r in rows] == [("CORAL", 0), ("CORAL", 1)]
    assert rows[0]["success_pct:grid"] == 100.0 and rows[0]["success_pct:Town01"] == 40.0
    assert rows[1]["success_pct:grid"] == 80.0 and rows[1]["success_pct:Town01"] == 10.0
    assert (rows[0]["red_violations"], rows[0]["red_encounters"]) == (0, 20)
    assert (rows[1]["red_violations"], rows[1]["red_encounters"]) == (10, 20)
    md = (tmp_path / "rep" / "cross_town_per_seed.md").read_text()
    assert "| CORAL | 1 | 80 | 10 | 10 / 20 (50 %) |" in md, md


# -- ablations -----------------------------------------------------------------------------------


def test_factorial_ablation(tmp_path: Path) -> None:
    cells = {(True, True): 99, (False, True): 72, (True, False): 90, (False, False): 55}
    srcs = []
    for k, ((rw, ds), n) in enumerate(cells.items()):
        run = make_run(tmp_path / f"run{k}", run_json(reward=rw, distance=ds))
        ev = make_eval(tmp_path / f"ev{k}", {"grid": successes(n)})
        srcs.append(f"{run}:{ev}")
    out = tmp_path / "rep"
    assert main(["report", "--factorial", *srcs, "--out", str(out)]) == 0
    t = json.loads((out / "factorial.json").read_text())
    got = [(r["configuration"], r["reward"], r["distance"], r["success_pct"], r["p_fisher"]) for r in t["rows"]]
    assert got == [
        ("Full (CORAL)", True, True, 99.0, "ref."),
        ("Distance only", False, True, 72.0, fisher_exact_p(72, 100, 99, 100)),
        ("Reward only", True, False, 90.0, fisher_exact_p(90, 100, 99, 100)),
        ("No curriculum", False, False, 55.0, fisher_exact_p(55, 100, 99, 100)),
    ]
    assert t["rows"][0]["route_completion_pct"] == pytest.approx(0.99 * 98 + 0.01 * 50)
    md = (out / "factorial.md").read_text()
    assert ("| Configuration | Reward | Distance | P_succ (%) | P_comp (%) | Fisher p vs Full (pooled, as the paper) "
            "| McNemar p vs Full (per seed) |") in md
    assert "| Full (CORAL) | ✓ | ✓ | 99.0 | 97.52 | ref. |" in md and "| No curriculum | – | – | 55.0 |" in md
    assert "WARNING" not in md


def test_lidar_ablation_and_list_check(tmp_path: Path) -> None:
    srcs = []
    for bins, n, sha in ((0, 98, "L"), (32, 100, "L"), (64, 99, "L"), (128, 96, "other")):
        # run.json inside the eval directory, as `coral eval --model RUN` copies it.
        srcs.append(str(make_eval(tmp_path / f"ev{bins}", {"grid": successes(n)}, run_json(bins=bins), sha=sha)))
    out = tmp_path / "rep"
    build_report([], out, lidar=srcs)
    rows = json.loads((out / "lidar.json").read_text())["rows"]
    assert [(r["n_bins"], r["obs_dim"], r["success_pct"]) for r in rows] == [(0, 35, 98.0), (32, 67, 100.0),
                                                                             (64, 99, 99.0), (128, 163, 96.0)]
    assert rows[0]["ang_res_deg"] is None and rows[1]["ang_res_deg"] == 5.625
    assert [None if isinstance(r["p_fisher"], str) else round(r["p_fisher"], 2) for r in rows] == [1.0, 1.0, None,
                                                                                                   0.37]
    md = (out / "lidar.md").read_text()
    assert "| None | — | 35 | 98.0 | 2.0 |" in md and "| 32 | 5.6° | 67 | 100.0 | 0.0 |" in md
    assert "| 128 | 1.4° | 163 | 96.0 |" in md
    assert "WARNING: these evaluations did not replay one episode list" in md


def test_ablation_needs_runs_and_single_maps(tmp_path: Path) -> None:
    e = make_eval(tmp_path / "ev", {"grid": successes(5, 10)})
    with pytest.raises(coral.ConfigError, match="needs its run"):
        build_report([], tmp_path / "rep", factorial=[str(e)])
    two = make_eval(tmp_path / "two", {"grid": successes(5, 10), "compact": successes(5, 10)}, run_json())
    with pytest.raises(coral.ConfigError, match="must evaluate one map"):
        build_report([], tmp_path / "rep", lidar=[str(two)])
    r = make_run(tmp_path / "run", run_json())
    with pytest.raises(coral.ConfigError, match="RUN:EVAL"):
        build_report([], tmp_path / "rep", factorial=[str(r)])
    with pytest.raises(coral.ConfigError, match="not a directory"):
        build_report([str(tmp_path / "nowhere")], tmp_path / "rep")


# -- learning curves -------------------------------------------------------------------------------


def test_learning_curves(tmp_path: Path) -> None:
    from PIL import Image

    a = make_run(tmp_path / "a", run_json(), progress=True)
    b = make_run(tmp_path / "b", run_json(seed=1), progress=True)
    # SB3 logger names and a missing column are accepted.
    (b / "progress.csv").write_text("time/total_timesteps,rollout/ep_rew_mean\n100,1.0\n200,\n300,2.5\n")
    out = tmp_path / "rep"
    written = build_report([str(a), str(b)], out)
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    assert pngs == ["a.png", "all.png", "b.png"]
    with Image.open(out / "curves" / "a.png") as im:
        assert im.format == "PNG" and im.width > 400
    assert "![a](curves/a.png)" in (out / "report.md").read_text()
    (b / "progress.csv").write_text("global_step,ep_rew_mean\n100,abc\n")
    with pytest.raises(coral.ConfigError, match=r"progress\.csv:2: column 'ep_rew_mean': 'abc'"):
        build_report([str(b)], out)


def test_stage_evals_written_by_training_feed_the_report(tmp_path: Path) -> None:
    from coral import World
    from coral.evaluation.protocol import load_stages
    from coral.evaluation.stage_evals import record_stage_eval, stage_eval_path

    run = make_run(tmp_path / "run", run_json())
    world = World.town("grid", 0)
    stages = load_stages()
    for k in (0, 1):
        for when in ("mid", "end"):
            rows = record_stage_eval(run, "autopilot", world, k, when, stages[k], global_step=1000 * k, n=3)
            assert len(rows) == 3 and all(r["stage"] == k and r["when"] == when for r in rows)
    lines = stage_eval_path(run, 1, "end").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["global_step"] == 1000
    out = tmp_path / "rep"
    build_report([str(run)], out)
    rows = json.loads((out / "per_stage.json").read_text())["rows"]
    assert [(r["stage_k"], r["episodes"], r["success_pct"]) for r in rows] == [(0, 6, 100.0), (1, 6, 100.0)]
    with pytest.raises(coral.ConfigError, match="when 'late'"):
        stage_eval_path(run, 0, "late")


# -- statistics, reference rows, route kinds ------------------------------------------------------


def make_eval_results(d: Path, outcomes: list[bool], info: dict[str, Any] | None = None,
                      policy: str = "model", kinds: dict[str, list[dict[str, Any]]] | None = None) -> Path:
    """An evaluation directory with grid/results.jsonl (episode i succeeds
    when outcomes[i]) on list L1, as `coral eval` writes it."""
    rs = [dict(result(ok), index=i, episode_seed=1000 + i) for i, ok in enumerate(outcomes)]
    (d / "grid").mkdir(parents=True)
    (d / "grid" / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rs))
    entry: dict[str, Any] = {"map": "grid", "spec": "grid", "world": "grid-0", "list_sha256": "L1",
                             "results_file": "grid/results.jsonl", "metrics": summarize(rs)}
    if kinds is not None:
        entry["by_route_kind"] = {k: summarize(v) for k, v in kinds.items()}
    (d / "summary.json").write_text(json.dumps({"policy": policy, "stage": 4, "maps": [entry]}))
    if info is not None:
        (d / "run.json").write_text(json.dumps(info))
    return d


def test_factorial_mcnemar_per_seed_and_reference_rows(tmp_path: Path) -> None:
    from coral.evaluation.stats import Paired, bootstrap_ci, iqm, mcnemar_exact_p, pooled_mcnemar_p, wilson_interval

    n = 20
    full = {0: [True] * 18 + [False] * 2, 1: [True] * 16 + [False] * 4, 2: [True] * 20}
    # No curriculum: seed s loses the first 6 + s episodes Full won, wins Full's last failures.
    none = {s: [ok and i >= 6 + s for i, ok in enumerate(o)] for s, o in full.items()}
    none[1][19] = True  # one episode Full's seed 1 failed
    srcs = [str(make_eval_results(tmp_path / f"full{s}", o, run_json(seed=s))) for s, o in full.items()]
    srcs += [str(make_eval_results(tmp_path / f"none{s}", o, run_json(seed=s, reward=False, distance=False)))
             for s, o in none.items()]
    const = make_eval_results(tmp_path / "const", [i < 7 for i in range(n)], policy="constant 0.5")
    out = tmp_path / "rep"
    # The constant policy's evaluation as a source (it replays list L1): a reference row.
    build_report([str(const)], out, factorial=srcs)
    t = json.loads((out / "factorial.json").read_text())
    rows = {r["configuration"]: r for r in t["rows"]}
    assert list(rows) == ["Full (CORAL)", "No curriculum", "constant 0.5"]
    nc = rows["No curriculum"]
    # Discordant pairs per seed (only Full, only No curriculum): s0 (6, 0), s1 (7, 1), s2 (8, 0).
    assert [(m["seed"], m["only_ref"], m["only_row"]) for m in nc["mcnemar"]] == [(0, 6, 0), (1, 7, 1), (2, 8, 0)]
    assert [m["p"] for m in nc["mcnemar"]] == [mcnemar_exact_p(6, 0), mcnemar_exact_p(7, 1), mcnemar_exact_p(8, 0)]
    assert nc["p_mcnemar_pooled"] == pytest.approx(pooled_mcnemar_p([Paired(0, 21, 1, 0)]))
    # The paper's Fisher test pools the seeds' episodes.
    s_full, s_none = 18 + 16 + 20, sum(map(sum, none.values()))
    assert nc["p_fisher"] == fisher_exact_p(s_none, 3 * n, s_full, 3 * n)
    assert rows["Full (CORAL)"]["p_mcnemar_pooled"] == "ref."
    # IQM of the per-seed P_succ (90, 80, 100): (80 + 4*90 + 100) / 6; Wilson of the pooled count.
    assert rows["Full (CORAL)"]["success_iqm"] == pytest.approx(iqm([90.0, 80.0, 100.0]))
    # and its percentile bootstrap over the seeds, inside the seeds' range
    boot = bootstrap_ci([90.0, 80.0, 100.0], statistic="iqm")
    assert (rows["Full (CORAL)"]["success_iqm_low"], rows["Full (CORAL)"]["success_iqm_high"]) == (boot.low, boot.high)
    assert boot.low is not None and boot.high is not None and 80.0 <= boot.low < boot.high <= 100.0
    w = wilson_interval(s_full, 3 * n).pct()
    assert w is not None and rows["Full (CORAL)"]["success_wilson_low"] == pytest.approx(w[0])
    # The reference row: constant 0.5 against each Full seed.
    c = rows["constant 0.5"]
    assert c["reference"] is True and c["reward"] is None and c["success_pct"] == 35.0
    assert [m["seed"] for m in c["mcnemar"]] == [0, 1, 2]
    md = (out / "factorial.md").read_text()
    assert ("| Fisher p vs Full (pooled, as the paper) | McNemar p vs Full (per seed) | McNemar p (seeds pooled) "
            "| Episodes | P_succ 95 % CI (Wilson) | Seeds | P_succ IQM |") in md
    assert f"s0: {format_p(mcnemar_exact_p(6, 0))}, s1: {format_p(mcnemar_exact_p(7, 1))}" in md
    assert "| constant 0.5 | — | — | 35.0 |" in md and "Reference rows" in md
    assert "overstates confidence" in md
    c_csv = read_csv(out / "factorial.csv")[1]
    assert json.loads(c_csv["mcnemar"])[0] == {"seed": 0, "n": 20, "only_ref": 6, "only_row": 0,
                                               "p": mcnemar_exact_p(6, 0)}


def test_cross_town_reference_rows_and_route_kinds(tmp_path: Path) -> None:
    kinds = {"straight": successes(9, 10), "one_turn": successes(3, 10), "more": successes(0, 5)}
    model = make_eval_results(tmp_path / "m", [True] * 20, run_json(), kinds=kinds)
    const = make_eval_results(tmp_path / "c", [i < 7 for i in range(20)], policy="constant 0.5",
                              kinds={"straight": successes(7, 10), "one_turn": successes(0, 10),
                                     "more": successes(0, 5)})
    auto = make_eval(tmp_path / "a", {"grid": successes(20, 20)})
    out = tmp_path / "rep"
    build_report([str(const), str(auto), str(model)], out)
    rows = json.loads((out / "cross_town.json").read_text())["rows"]
    # Trained policies first, then the reference rows in the order given.
    assert [(r["policy"], r["reference"]) for r in rows] == [("CORAL", False), ("constant 0.5", True),
                                                             ("autopilot", True)]
    assert rows[1]["success_wilson_low"] == pytest.approx(100 * wilson_interval_low(7, 20))
    md = (out / "cross_town.md").read_text()
    assert "P_succ 95 % CI (Wilson)" in md and "Reference rows (built-in policies, no training): constant 0.5, autopilot" in md
    kt = json.loads((out / "cross_town_route_kinds.json").read_text())["rows"]
    assert [(r["policy"], r["straight_success_pct"], r["one_turn_success_pct"], r["more_episodes"]) for r in kt] == [
        ("CORAL", 90.0, 30.0, 5), ("constant 0.5", 70.0, 0.0, 5)]
    kmd = (out / "cross_town_route_kinds.md").read_text()
    assert "| Policy | Town | Straight P_succ (%) | Straight k/n | Straight 95 % CI |" in kmd
    assert "| constant 0.5 | grid | 70.0 | 7/10 |" in kmd


def wilson_interval_low(k: int, n: int) -> float:
    from coral.evaluation.stats import wilson_interval

    low = wilson_interval(k, n).low
    assert low is not None
    return low


def test_runs_that_differ_only_in_config_keys_are_two_configurations(tmp_path: Path) -> None:
    """A study arm's `set` of PPO keys shows only in config.json: the runs
    group by the keys that differ, and the labels name them; a key only
    newer runs record does not split one configuration, nor does the path
    a config was read from (another checkout of the same study)."""
    srcs = []
    for name, dist, seed, extra in (("g0", "gaussian", 0, {}), ("g1", "gaussian", 1, {"new_key": 1}),
                                    ("b0", "beta", 0, {})):
        run = make_run(tmp_path / name, run_json(seed=seed))
        (run / "config.json").write_text(json.dumps({"ppo": {"action_dist": dist, **extra},
                                                     "train": {"sim_threads": seed + 1},
                                                     "source": f"/checkout-{name}/configs/coral.toml"}))
        ev = make_eval(tmp_path / f"e-{name}", {"grid": successes(50 if dist == "gaussian" else 90)},
                       info=run_json(seed=seed), policy="model")
        srcs.append(f"{run}:{ev}")
    build_report(srcs, tmp_path / "rep")
    rows = json.loads((tmp_path / "rep" / "cross_town.json").read_text())["rows"]
    labels = sorted({r["policy"] for r in rows})
    assert labels == ["CORAL (ppo.action_dist=beta)", "CORAL (ppo.action_dist=gaussian)"], labels
    seeds = {r["policy"]: r.get("seeds") for r in rows}
    assert seeds["CORAL (ppo.action_dist=gaussian)"] == 2 and seeds["CORAL (ppo.action_dist=beta)"] == 1


def test_runs_of_two_config_files_are_labelled_by_the_file_not_its_keys(tmp_path: Path) -> None:
    """Two tuned configs differ in their keys; the label names the file
    (the keys would only repeat it), and a key that differs between runs of
    one file (an arm's `set`) still qualifies it."""
    srcs = []
    for name, config, dist, space in (("a", "configs/coral-accel.toml", "gaussian", "steer_accel"),
                                      ("b", "configs/coral-beta.toml", "beta", "steer_accel"),
                                      ("c", "configs/coral.toml", "gaussian", "steer_throttle_brake"),
                                      ("d", "configs/coral.toml", "beta", "steer_throttle_brake")):
        info = {**run_json(), "config": config}
        run = make_run(tmp_path / name, info)
        (run / "config.json").write_text(json.dumps({"ppo": {"action_dist": dist, "action_space": space},
                                                     "source": config}))
        ev = make_eval(tmp_path / f"e-{name}", {"grid": successes(50)}, info=info, policy="model")
        srcs.append(f"{run}:{ev}")
    build_report(srcs, tmp_path / "rep")
    rows = json.loads((tmp_path / "rep" / "cross_town.json").read_text())["rows"]
    assert [r["policy"] for r in rows] == ["CORAL (coral-accel)", "CORAL (coral-beta)",
                                           "CORAL (coral, ppo.action_dist=gaussian)",
                                           "CORAL (coral, ppo.action_dist=beta)"]
