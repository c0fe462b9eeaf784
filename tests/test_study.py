"""coral study: study files, expansion into jobs, the scheduling logic with
a fake runner (skip, resume, failure, blocked dependents, Ctrl-C), status,
collect, one real run of tiny.toml on the local pool with its report, and
the Ray backend giving the local backend's results."""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path
from typing import Any, Sequence

import pytest

from coral._sim import ConfigError
from coral.cli import main
from coral.evaluation.metrics import summarize
from coral.studies.collect import collect, report_inputs, status_text, wall_summary
from coral.studies.driver import run_study
from coral.studies.jobs import DONE_FILES, Job, expand, load_jobs, read_record
from coral.studies.local import LocalPool
from coral.studies.spec import STUDY_DIR, load_study

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = REPO.parent / "shared" / "maps" / "carla"
needs_maps = pytest.mark.skipif(not (SHARED_MAPS / "Town05.xodr").is_file(),
                                reason=f"the CARLA maps are not in {SHARED_MAPS} (paper.toml trains on Town05)")
TINY = STUDY_DIR / "tiny.toml"

MINIMAL = """
name = "s"
map = "grid"
seeds = [0]
[eval.lists.fixed]
n = 2
seed = 1
[[arm]]
name = "a"
system = "coral"
"""


def _write(tmp_path: Path, text: str) -> Path:
    # Inside tmp_path (no pyproject.toml above it), relative paths start at the working directory.
    p = tmp_path / "study.toml"
    p.write_text(text)
    return p


# -- the study file ----------------------------------------------------------------------------


def test_minimal_study_loads(tmp_path: Path) -> None:
    s = load_study(_write(tmp_path, MINIMAL))
    assert [a.name for a in s.arms] == ["a"] and s.lists[0].stage == 4 and s.lists[0].envs == 2
    assert [j.name for j in expand(s)] == ["train-a-grid-seed0", "eval-a-grid-seed0-fixed"]


def test_stage_references_feed_the_per_stage_table(tmp_path: Path) -> None:
    study = _write(tmp_path, MINIMAL.replace("[eval.lists.fixed]", "[eval]\nreferences = [\"autopilot\"]\n"
                                             "stage_references = 4\n[eval.lists.fixed]"))
    jobs = expand(load_study(study))
    refs = [j for j in jobs if j.name.startswith("eval-autopilot-grid-stage")]
    assert [j.list for j in refs] == [f"stage{k}" for k in range(5)]
    st = tmp_path / "st"
    run_study(load_study(study), st, LocalPool(2, FakeRunner()))
    for j in [*refs, *(j for j in jobs if j.name == "eval-autopilot-grid-fixed")]:  # what coral eval writes
        (st / j.out / "summary.json").write_text(json.dumps(
            {"policy": "autopilot", "stage": int(j.list[-1]) if j in refs else 4,
             "maps": [{"map": "grid", "spec": "grid", "world": "grid-0", "list_sha256": j.list,
                       "metrics": summarize([{"seed": 1, "reason": "goal", "steps": 10, "success": True,
                                              "collision": False, "d0_m": 20.0, "d_final_m": 1.0,
                                              "route_completion": 1.0, "mean_lateral_m": 0.1,
                                              "lane_invasions": 0, "off_route_steps": 0, "red_encounters": 0,
                                              "red_violations": 0, "map": "grid-0", "episode_seed": 1}] * 4)}]}))
    inputs = report_inputs(st, tmp_path / "r")
    assert inputs["stage_references"] == [str(st / j.out) for j in refs]
    assert not any("-stage" in Path(x).name for x in inputs["sources"] + inputs["factorial"] + inputs["lidar"])
    with pytest.raises(ConfigError, match="stage_references"):
        load_study(_write(tmp_path, MINIMAL.replace("[eval.lists.fixed]", "[eval]\nstage_references = 4\n"
                                                     "[eval.lists.fixed]")))


@pytest.mark.parametrize("change, field", [
    (('name = "s"', 'name = "s"\ncolour = 1'), "unknown key colour"),
    (('system = "coral"', 'system = "coral"\nsett = 1'), "unknown key arm[0].sett"),
    (('system = "coral"', 'system = "ppo"'), "arm[0].system = 'ppo'"),
    (('name = "a"\n', ""), "missing key arm[0].name"),
    (("seeds = [0]", "seeds = 0"), "seeds = 0"),
    (("n = 2", "n = 2\nstages = 4"), "unknown key eval.lists.fixed.stages"),
    (("n = 2", 'n = "two"'), "eval.lists.fixed.n = 'two'"),
    (('system = "coral"', 'system = "coral"\nset = { "train.lidar_bin" = 3 }'), "arm[0].set"),
    (('system = "coral"', 'system = "coral"\nvae_latent = 64'), "arm[0].vae_latent"),
    (('map = "grid"', 'map = "nowhere/Town99.xodr"'), "map = 'nowhere/Town99.xodr'"),
    (("[[arm]]", '[eval.transfer]\narms = ["b"]\nmaps = ["compact"]\n[[arm]]'), "eval.transfer.arms"),
    (("n = 2", "n = 2\ntraffic = { vehicles_per_km = -1 }"), "eval.lists.fixed.traffic"),
    (("n = 2", "n = 2\ntraffic = { vehicles = 3 }"), "unknown field `vehicles`"),
])
def test_bad_study_file_names_the_file_and_field(tmp_path: Path, change: tuple[str, str], field: str) -> None:
    assert change[0] in MINIMAL
    p = _write(tmp_path, MINIMAL.replace(change[0], change[1], 1))
    with pytest.raises(ConfigError) as e:
        load_study(p)
    assert str(p) in str(e.value) and field in str(e.value), str(e.value)


def test_an_eval_list_with_traffic_evaluates_in_it(tmp_path: Path) -> None:
    text = MINIMAL.replace("n = 2", "n = 2\ntraffic = { vehicles_per_km = 10.0, idm = { time_headway_s = 1.2 } }")
    s = load_study(_write(tmp_path, text))
    assert s.lists[0].traffic == {"vehicles_per_km": 10.0, "idm": {"time_headway_s": 1.2}}
    ev = [j for j in expand(s) if j.kind == "eval"][0]
    i = ev.argv.index("--traffic")
    assert ev.argv[i:i + 4] == ("--traffic", "idm.time_headway_s=1.2", "--traffic", "vehicles_per_km=10.0")
    static = [j for j in expand(load_study(_write(tmp_path, MINIMAL))) if j.kind == "eval"][0]
    assert "--traffic" not in static.argv, "a static list's command is what it was"
    from coral.cli import build_parser, traffic_table

    args = build_parser().parse_args(list(ev.argv))
    assert traffic_table(args.traffic) == s.lists[0].traffic, "coral eval reads back the list's table"


def test_traffic_study_evaluates_on_the_simulators_benchmark_traffic() -> None:
    from coral.evaluation.autopilot import TRAFFIC_CHECK

    s = load_study(STUDY_DIR / "traffic.toml")
    (bench,) = [lst for lst in s.lists if lst.traffic]
    assert bench.traffic == TRAFFIC_CHECK, "coral-traffic v1 is TrafficConfig::benchmark()"
    assert (bench.stage, bench.n) == (4, 100)


@needs_maps
@pytest.mark.parametrize("name", sorted(p.name for p in STUDY_DIR.glob("*.toml")))
def test_every_shipped_study_file_loads_and_expands(name: str) -> None:
    jobs = expand(load_study(STUDY_DIR / name))
    assert jobs and all(j.kind in DONE_FILES for j in jobs)


def test_paper_study_expands_into_the_papers_jobs() -> None:
    s = load_study(STUDY_DIR / "paper.toml")
    jobs = expand(s)
    by = {j.name: j for j in jobs}
    arms = ["coral", "e2e_ppo", "curla_ppo", "reward-only", "distance-only", "no-curriculum", "lidar-0", "lidar-32",
            "lidar-128"]
    assert [a.name for a in s.arms] == arms and s.seeds == [0, 1, 2]
    trains = [j for j in jobs if j.kind == "train"]
    assert {j.name for j in trains} == {f"train-{a}-Town05-seed{k}" for a in arms for k in range(3)}
    transfer = ["grid", "Town01", "Town02", "Town06", "Town07"]
    evals = {j.name for j in jobs if j.kind == "eval"}
    assert evals == ({f"eval-{a}-Town05-seed{k}-fixed" for a in arms for k in range(3)}
                     | {f"eval-coral-{m}-seed{k}-fixed" for m in transfer for k in range(3)}
                     | {f"eval-{p}-{m}-fixed" for p in ("autopilot", "random", "constant")
                        for m in ["Town05", *transfer]}
                     | {f"eval-{p}-Town05-stage{k}" for p in ("autopilot", "random", "constant") for k in range(5)})
    assert by["vae-train-Town05-latent95"].deps == ("vae-collect-Town05",)
    assert by["train-e2e_ppo-Town05-seed1"].deps == ("vae-train-Town05-latent95",)
    assert "vae/Town05-latent95/vae.pt" in by["train-e2e_ppo-Town05-seed1"].argv
    assert by["train-curla_ppo-Town05-seed0"].deps == ("vae-train-Town05-latent64",)
    assert by["train-coral-Town05-seed0"].deps == ()
    assert by["eval-coral-Town07-seed2-fixed"].deps == ("train-coral-Town05-seed2",)
    assert by["eval-autopilot-Town01-fixed"].deps == ()
    # the trivial reference: steer 0, throttle 0.5 (coral eval --constant's default)
    assert by["eval-constant-grid-fixed"].argv[:2] == ("eval", "--constant")
    argv = " ".join(by["train-reward-only-Town05-seed0"].argv)
    assert "--set curriculum.distance_schedule=false" in argv and "--set train.sim_threads=1" in argv
    assert "--set train.lidar_bins=128" in " ".join(by["train-lidar-128-Town05-seed0"].argv)
    assert str(SHARED_MAPS.resolve() / "Town05.xodr") in by["train-coral-Town05-seed0"].argv
    e = by["eval-coral-Town05-seed0-fixed"].argv
    assert e[e.index("--n") + 1] == "100" and e[e.index("--threads") + 1] == "1"
    assert len(jobs) == 3 + 27 + 27 + 15 + 18 + 15
    # the per-stage table's references: each policy at each stage in the training town
    st = by["eval-constant-Town05-stage3"].argv
    assert st[st.index("--stage") + 1] == "3" and st[st.index("--n") + 1] == "20"
    assert st[st.index("--maps") + 1] == str(SHARED_MAPS.resolve() / "Town05.xodr")
    # dependencies come before their dependents
    seen: set[str] = set()
    for j in jobs:
        assert set(j.deps) <= seen, j.name
        seen.add(j.name)


# -- scheduling, with a fake runner ------------------------------------------------------------


class FakeRunner:
    """Writes a job's expected outputs instead of running it; records commands."""

    def __init__(self, fail: Sequence[str] = ()) -> None:
        self.fail = set(fail)
        self.calls: list[list[str]] = []
        self.lock = threading.Lock()

    def __call__(self, argv: Sequence[str], cwd: Path, log: Path) -> int:
        with self.lock:
            self.calls.append(list(argv))
        out = cwd / argv[argv.index("--out") + 1]
        if any(x in self.fail for x in argv):
            raise RuntimeError(f"fake failure of {out.name}")
        kind = {"train": "train", "eval": "eval"}.get(argv[0], f"vae-{argv[1]}" if argv[0] == "vae" else "")
        for f in DONE_FILES[kind]:
            (out / f).parent.mkdir(parents=True, exist_ok=True)
            (out / f).write_text("{}")
        if kind == "train":
            (out / "run.json").write_text("{}")
            (out / "tb").mkdir(exist_ok=True)
            (out / "tb" / "events").write_text("x")
        return 0


def _run(tmp_path: Path, runner: FakeRunner, workers: int = 2) -> dict[str, int]:
    return run_study(load_study(TINY), tmp_path / "st", LocalPool(workers, runner))


def _jobs(tmp_path: Path) -> list[Job]:
    return load_jobs(tmp_path / "st")[1]


def test_fake_run_does_every_job_and_a_rerun_skips_them(tmp_path: Path) -> None:
    r = FakeRunner()
    counts = _run(tmp_path, r)
    n = len(expand(load_study(TINY)))
    assert counts["done"] == n == 14 and len(r.calls) == n
    rec = read_record(tmp_path / "st", "train-coral-compact-seed0")
    assert rec is not None and rec["status"] == "done" and rec["attempts"] == 1 and rec["wall_s"] >= 0
    assert rec["command"][:2] == ["coral", "train"] and rec["started"] <= rec["ended"]
    again = FakeRunner()
    assert _run(tmp_path, again)["done"] == n and again.calls == []


def test_only_runs_the_matching_jobs_and_their_dependencies(tmp_path: Path) -> None:
    r = FakeRunner()
    st = tmp_path / "st"
    counts = run_study(load_study(TINY), st, LocalPool(2, r), only=["eval-coral-grid-seed1-*"])
    assert counts["done"] == 2 and sum(counts.values()) == 2
    assert [c[0] for c in r.calls] == ["train", "eval"] and "runs/coral-compact-seed1" in r.calls[0]
    # the rest of the study stays pending, and a plain rerun does it
    assert "14 jobs: 12 pending, 0 running, 2 done" in status_text(st)
    with pytest.raises(ConfigError, match="'eval-nope-\\*': matches none of the study's 14 jobs"):
        run_study(load_study(TINY), st, LocalPool(2, r), only=["eval-nope-*"])
    r2 = FakeRunner()
    assert run_study(load_study(TINY), st, LocalPool(2, r2))["done"] == 14 and len(r2.calls) == 12


def test_interrupted_train_resumes_and_one_without_checkpoint_starts_over(tmp_path: Path) -> None:
    st = tmp_path / "st"
    a, b = st / "runs/coral-compact-seed0", st / "runs/coral-compact-seed1"
    (a / "checkpoints/step_2048").mkdir(parents=True)
    for f in ("run.json", "checkpoints/step_2048/state.json", "checkpoints/step_2048/model.zip"):
        (a / f).write_text("{}")
    b.mkdir(parents=True)
    (b / "run.json").write_text("{}")
    (b / "stale").write_text("x")
    r = FakeRunner()
    _run(tmp_path, r)
    trains = {c[c.index("--seed") + 1]: c for c in r.calls if c[0] == "train" and "runs/coral-compact-seed0" in c
              or c[0] == "train" and "runs/coral-compact-seed1" in c}
    assert "--resume" in trains["0"] and "--resume" not in trains["1"]
    assert not (b / "stale").exists(), "a run with no checkpoint starts over"
    rec = read_record(st, "train-coral-compact-seed0")
    assert rec is not None and "--resume" in rec["command"]


def test_status_shows_how_far_running_jobs_have_got(tmp_path: Path) -> None:
    from coral.studies.jobs import write_record

    st = tmp_path / "st"
    _run(tmp_path, FakeRunner())
    jobs = {j.name: j for j in _jobs(tmp_path)}
    train, ev = jobs["train-coral-compact-seed0"], jobs["eval-coral-grid-seed1-fixed"]
    for j in (train, ev):
        write_record(st, j, status="running")
    (st / train.out / "final" / "model.zip").unlink()
    (st / train.out / "run.json").write_text('{"total_steps": 8192}')
    (st / train.out / "progress.csv").write_text("global_step,stage\n2048,0\n6144,2\n")
    for f in (st / ev.out).glob("*/results.jsonl"):
        f.unlink()
    (st / ev.out / "grid").mkdir(parents=True, exist_ok=True)
    (st / ev.out / "grid" / "results.jsonl").write_text("{}\n{}\n{}\n")
    (st / ev.out / "summary.json").unlink()
    text = status_text(st)
    n = ev.argv[ev.argv.index("--n") + 1]
    assert any(line.startswith("train-coral-compact-seed0") and line.endswith("6,144 / 8,192 steps (75 %)")
               for line in text.splitlines()), text
    assert any(line.startswith("eval-coral-grid-seed1-fixed") and line.endswith(f"3 / {n} episodes")
               for line in text.splitlines()), text


def test_failed_job_blocks_its_dependents_only(tmp_path: Path) -> None:
    r = FakeRunner(fail=["runs/coral-compact-seed1"])
    counts = _run(tmp_path, r)
    st = tmp_path / "st"
    failed = read_record(st, "train-coral-compact-seed1")
    assert failed is not None and failed["status"] == "failed" and "fake failure" in failed["error_tail"]
    blocked = {j.name for j in _jobs(tmp_path) if (read_record(st, j) or {}).get("status") == "blocked"}
    assert blocked == {"eval-coral-compact-seed1-fixed", "eval-coral-grid-seed1-fixed"}
    assert counts == {"pending": 0, "running": 0, "done": 11, "failed": 1, "blocked": 2}
    text = status_text(st)
    assert "train-coral-compact-seed1" in text and "14 jobs: 0 pending, 0 running, 11 done, 1 failed, 2 blocked" in text
    # a rerun tries the failed job again, then its dependents
    r2 = FakeRunner()
    assert _run(tmp_path, r2)["done"] == 14 and len(r2.calls) == 3
    assert (read_record(st, "train-coral-compact-seed1") or {})["attempts"] == 2


def test_wall_summary_sums_done_jobs_and_follows_the_longest_dependency_chain() -> None:
    def row(name: str, status: str, wall: float | None, *deps: str) -> dict[str, Any]:
        return {"name": name, "status": status, "wall_s": wall, "deps": list(deps)}

    rows = [row("vae", "done", 10.0), row("train-cam", "done", 100.0, "vae"), row("train", "done", 50.0),
            row("eval-cam", "pending", None, "train-cam"), row("eval", "done", 30.0, "train"),
            row("failed", "failed", 500.0)]
    total, n, chain, names = wall_summary(rows)
    assert (total, n) == (190.0, 4), "a failed or pending job's wall is not the study's"
    assert (chain, names) == (110.0, ["vae", "train-cam"])
    assert wall_summary([]) == (0.0, 0, 0.0, [])


def test_ctrl_c_puts_running_jobs_back_to_pending(tmp_path: Path) -> None:
    class Interrupting(FakeRunner):
        def __call__(self, argv: Sequence[str], cwd: Path, log: Path) -> int:
            if argv[0] == "train" and "runs/coral-compact-seed1" in argv:
                os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C reaches the driver's main thread
                threading.Event().wait(1.0)
                return 130
            return super().__call__(argv, cwd, log)

    # A process started in the background by a non-interactive shell (as CI
    # may start the tests) inherits SIGINT ignored; Ctrl-C's handler must be
    # Python's for the signal to raise KeyboardInterrupt here.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            _run(tmp_path, Interrupting(), workers=1)
    finally:
        signal.signal(signal.SIGINT, previous)
    rec = read_record(tmp_path / "st", "train-coral-compact-seed1")
    assert rec is not None and rec["status"] == "pending" and "interrupted" in rec["error_tail"]
    assert _run(tmp_path, FakeRunner())["done"] == 14


def test_collect_copies_only_the_small_files(tmp_path: Path) -> None:
    _run(tmp_path, FakeRunner())
    st = tmp_path / "st"
    run = st / "runs/coral-compact-seed0"
    for f in ("progress.csv", "config.json", "stage_evals/stage0_mid.jsonl", "checkpoints/step_2048/model.zip",
              "vecnormalize.pkl", "final/vecnormalize.pkl"):
        (run / f).parent.mkdir(parents=True, exist_ok=True)
        (run / f).write_text("x")
    (st / "vae/x").mkdir(parents=True)
    (st / "vae/x/vae.pt").write_text("x")
    (st / "vae/x/frames.npz").write_text("x")
    into = tmp_path / "results" / "tiny"
    copied = {p.relative_to(into).as_posix() for p in collect(st, into)}
    assert "study.json" in copied and "runs/coral-compact-seed0/progress.csv" in copied
    assert "runs/coral-compact-seed0/stage_evals/stage0_mid.jsonl" in copied
    assert "evals/coral-compact-seed0-fixed/summary.json" in copied
    assert "jobs/train-coral-compact-seed0/job.json" in copied
    assert not any(p.endswith((".zip", ".pkl", ".pt", ".npz")) or "/tb/" in p for p in copied), copied
    assert "14 jobs" in status_text(into)


def test_collect_only_copies_the_matching_jobs_and_refuses_a_pattern_that_matches_none(tmp_path: Path) -> None:
    _run(tmp_path, FakeRunner())
    st = tmp_path / "st"
    into = tmp_path / "results" / "tiny"
    # A first collection, then one job redone elsewhere: only that job's files change.
    collect(st, into)
    first = (into / "jobs/train-coral-compact-seed0/job.json").read_text()
    (st / "evals/coral-compact-seed0-fixed/summary.json").write_text('{"redone": true}')
    (st / "jobs/train-coral-compact-seed0/job.json").write_text('{"status": "pending"}')
    copied = {p.relative_to(into).as_posix() for p in collect(st, into, only=["eval-coral-compact-seed0-*"])}
    assert "study.json" in copied and "evals/coral-compact-seed0-fixed/summary.json" in copied
    assert "jobs/eval-coral-compact-seed0-fixed/job.json" in copied
    assert not any(p.startswith(("runs/", "jobs/train-")) for p in copied), copied
    assert (into / "evals/coral-compact-seed0-fixed/summary.json").read_text() == '{"redone": true}'
    assert (into / "jobs/train-coral-compact-seed0/job.json").read_text() == first
    with pytest.raises(ConfigError, match="--only 'eval-nothing-\\*'"):
        collect(st, into, only=["eval-nothing-*"])


# -- real runs ---------------------------------------------------------------------------------


def _results(study_dir: Path) -> dict[str, object]:
    """Each eval's results.jsonl and each train's run.json (no timing fields
    in either), less the checkout's git state, which says when the job ran
    (an edit between two runs in a working copy), not what it computed."""
    out: dict[str, object] = {}
    for j in load_jobs(study_dir)[1]:
        d = study_dir / j.out
        if j.kind == "train":
            run = json.loads((d / "run.json").read_text())
            for key in ("commit", "dirty"):
                run["provenance"].pop(key)
            out[j.name] = run
        else:
            out[j.name] = sorted((p.parent.name, p.read_text()) for p in d.glob("*/results.jsonl"))
    return out


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("local") / "tiny"
    assert main(["study", "run", str(TINY), "--out", str(d), "--jobs", "2", "--quiet"]) == 0
    return d


def test_real_tiny_study_on_the_local_pool_then_report_on_the_copy(local_run: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["study", "status", str(local_run)]) == 0
    assert "14 jobs: 0 pending, 0 running, 14 done, 0 failed, 0 blocked" in capsys.readouterr().out
    into = tmp_path / "results" / "tiny"
    assert main(["study", "collect", str(local_run), "--into", str(into)]) == 0
    assert not list(into.rglob("model.zip")) and not list(into.rglob("vecnormalize.pkl"))
    inputs = report_inputs(into, tmp_path / "r")
    # 2 arms x 2 seeds, 1 arm x 2 seeds, and each with the 2 reference policies
    assert not inputs["missing"] and len(inputs["factorial"]) == 6 and len(inputs["lidar"]) == 4
    assert main(["study", "report", str(into), "--out", str(tmp_path / "report")]) == 0
    for t in ("per_stage", "cross_town", "factorial", "lidar"):
        assert (tmp_path / "report" / f"{t}.md").is_file(), t
    for t in ("cross_town", "factorial", "lidar"):
        text = (tmp_path / "report" / f"{t}.md").read_text()
        assert "autopilot" in text and "random" in text, t
    assert "grid" in (tmp_path / "report" / "cross_town.md").read_text()
    # Where the study's config is gone (a frozen worktree deleted), the
    # stages come from a run's config.json, base merged: the same route
    # lengths as the config itself.
    from coral.evaluation.protocol import load_stages

    study_json = into / "study.json"
    st = json.loads(study_json.read_text())
    was = st["study"]["arms"][0]["config"]
    for a in st["study"]["arms"]:
        a["config"] = str(tmp_path / "gone" / "coral-x.toml")
    study_json.write_text(json.dumps(st))
    moved = report_inputs(into, tmp_path / "r2")["config"]
    assert moved is not None and Path(moved).name == "config.json"
    assert load_stages(moved) == load_stages(was)
    # a rerun finds everything done and starts nothing
    assert main(["study", "run", str(TINY), "--out", str(local_run), "--quiet"]) == 0
    assert all((read_record(local_run, j) or {})["attempts"] == 1 for j in load_jobs(local_run)[1])


def test_ray_backend_gives_the_local_backends_results(local_run: Path, tmp_path: Path) -> None:
    ray = pytest.importorskip("ray", reason="the 'ray' extra is not installed")
    from coral.studies.ray_backend import RayBackend

    # Loopback only: the test's Ray talks to nothing but this machine.
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        d = tmp_path / "tiny"
        backend = RayBackend(None)
        counts = run_study(load_study(TINY), d, backend)
        assert counts["done"] == 14, status_text(d)
    finally:
        ray.shutdown()
    assert _results(d) == _results(local_run)
