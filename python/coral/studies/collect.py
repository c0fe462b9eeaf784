"""What a study directory holds: the status table of its jobs, the report
over its runs and evaluations, and a copy of the small files the report
needs (``coral study status|report|collect``)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

from coral.common import atomic
from coral.evaluation.report import build_report
from coral.evaluation.runs import RUN_FILE, SUMMARY_FILE
from coral.studies.jobs import (JOB_FILE, JOBS_DIR, STATUSES, STUDY_FILE, Job, is_complete, load_jobs, matching,
                                read_record)

# -- status ----------------------------------------------------------------------------------


def job_rows(study_dir: Path) -> list[dict[str, Any]]:
    """One row per job: name, status, attempts, wall seconds (job.json; a job
    never started is pending, one whose outputs are complete done), and the
    jobs it depends on."""
    _, jobs = load_jobs(study_dir)
    rows = []
    for j in jobs:
        rec = read_record(study_dir, j) or {}
        st = rec.get("status", "pending")
        if st != "done" and is_complete(study_dir, j):
            st = "done"
        rows.append({"name": j.name, "status": st, "attempts": int(rec.get("attempts", 0)),
                     "wall_s": rec.get("wall_s"), "deps": list(j.deps),
                     "progress": job_progress(study_dir, j) if st == "running" else None})
    return rows


def job_progress(study_dir: Path, job: Job) -> str | None:
    """How far a running job has got, from the files it writes as it goes:
    a training's last progress.csv step of its run.json budget, an
    evaluation's results.jsonl episodes of its ``--n``; None before the
    first of them is written."""
    out = study_dir / job.out
    try:
        if job.kind == "train":
            total = int(json.loads((out / RUN_FILE).read_text(encoding="utf-8"))["total_steps"])
            lines = (out / "progress.csv").read_text(encoding="utf-8").splitlines()
            step = int(float(lines[-1].split(",")[0])) if len(lines) > 1 else 0
            return f"{step:,} / {total:,} steps ({100 * step // max(total, 1)} %)"
        if job.kind == "eval" and "--n" in job.argv:
            n = int(job.argv[job.argv.index("--n") + 1])
            played = sum(len(f.read_text(encoding="utf-8").splitlines()) for f in out.glob("*/results.jsonl"))
            return f"{played} / {n} episodes"
    except (OSError, ValueError, KeyError, IndexError, json.JSONDecodeError):
        return None  # not written yet, or being replaced: nothing to say
    return None


def wall_summary(rows: list[dict[str, Any]]) -> tuple[float, int, float, list[str]]:
    """The done jobs' wall seconds summed (what one worker would need), how
    many jobs that is, and the longest chain of dependencies by those walls
    with its jobs (what a cluster with a worker per job would need: the jobs
    off the chain run beside it). Jobs without a done wall count 0."""
    wall = {r["name"]: float(r["wall_s"]) if r["status"] == "done" and r["wall_s"] is not None else 0.0
            for r in rows}
    deps = {r["name"]: r["deps"] for r in rows}
    best: dict[str, tuple[float, list[str]]] = {}
    for r in rows:  # the study's order lists every job after its dependencies
        before = max((best[d] for d in deps[r["name"]] if d in best), default=(0.0, []), key=lambda b: b[0])
        w = wall[r["name"]]
        best[r["name"]] = (before[0] + w, [*before[1], r["name"]] if w > 0 else before[1])
    path = max(best.values(), default=(0.0, []), key=lambda b: b[0])
    done = [w for w in wall.values() if w > 0]
    return sum(done), len(done), path[0], path[1]


def status_text(study_dir: Path) -> str:
    """The table ``coral study status`` prints, and a count per status."""
    rows = job_rows(study_dir)
    w = max([len("job")] + [len(r["name"]) for r in rows])
    lines = [f"{'job':<{w}}  {'status':<8}  {'attempts':>8}  {'wall':>9}"]
    for r in rows:
        wall = "-" if r["wall_s"] is None else f"{r['wall_s']:.0f} s"
        lines.append(f"{r['name']:<{w}}  {r['status']:<8}  {r['attempts']:>8}  {wall:>9}"
                     + (f"  {r['progress']}" if r["progress"] else ""))
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    lines.append("")
    lines.append(f"{len(rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    total, n, chain, names = wall_summary(rows)
    if n:
        lines.append(f"wall of the {n} done jobs: {total / 3600:.2f} h summed (one worker); the longest chain of "
                     f"dependencies {chain / 3600:.2f} h ({' -> '.join(names)}): a worker per job needs about that")
    return "\n".join(lines)


# -- report ------------------------------------------------------------------------------------


def _present(study_dir: Path, jobs: list[Job], missing: list[str]) -> list[Job]:
    out = []
    for j in jobs:
        f = RUN_FILE if j.kind == "train" else SUMMARY_FILE
        if (study_dir / j.out / f).is_file():
            out.append(j)
        else:
            missing.append(j.name)
    return out


def _merge_references(study_dir: Path, jobs: list[Job], out: Path) -> list[str]:
    """One evaluation directory per reference policy and list, holding its
    per-map evaluations, so the cross-town table shows one row group per
    policy (coral.evaluation.report groups run-less evaluations by
    directory)."""
    groups: dict[tuple[str, str], list[Job]] = {}
    for j in jobs:
        groups.setdefault((str(j.policy), str(j.list)), []).append(j)
    dirs = []
    for (policy, lst), js in groups.items():
        sums = [json.loads((study_dir / j.out / SUMMARY_FILE).read_text(encoding="utf-8")) for j in js]
        d = out / "references" / f"{policy}-{lst}"
        atomic.write_json(d / SUMMARY_FILE, {**sums[0], "maps": [m for s in sums for m in s["maps"]],
                                             "sources": [j.out for j in js]})
        dirs.append(str(d))
    return dirs


def report_inputs(study_dir: Path, out: Path) -> dict[str, Any]:
    """build_report's arguments for a study directory: the per-stage arms'
    runs; the cross-town arms' evaluations on the transfer list (every map)
    with the reference policies'; the factorial and LiDAR arms' evaluations
    on the training map with the ablation list, with the reference
    policies' there."""
    doc, jobs = load_jobs(study_dir)
    st = doc["study"]
    rep = st["report"]
    train_map = next(j.map for j in jobs if j.kind == "train")
    cross_list = st["transfer"]["list"] if st["transfer"] else rep["ablation_list"]
    missing: list[str] = []
    trains = _present(study_dir, [j for j in jobs if j.kind == "train" and j.arm in rep["per_stage"]], missing)
    evals = [j for j in jobs if j.kind == "eval"]
    cross = _present(study_dir, [j for j in evals if j.arm in rep["cross_town"] and j.list == cross_list], missing)
    refs = _present(study_dir, [j for j in evals if j.arm is None and j.list == cross_list], missing)

    def ablation(arms: list[str]) -> list[str]:
        es = [j for j in evals if j.arm in arms and j.map == train_map and j.list == rep["ablation_list"]]
        found = [str(study_dir / j.out) for j in _present(study_dir, es, missing)]
        if not found:
            return []
        # the reference policies' rows on the same list, as in the cross-town table
        ref = [j for j in evals if j.arm is None and j.map == train_map and j.list == rep["ablation_list"]]
        return found + [str(study_dir / j.out) for j in _present(study_dir, ref, missing)]

    factorial, lidar = ablation(rep["factorial"]), ablation(rep["lidar"])
    # A reference evaluation on none of the study's lists is one of its
    # per-stage lists (eval.stage_references).
    lists = {lst["name"] for lst in st["lists"]}
    stage_refs = [str(study_dir / j.out)
                  for j in _present(study_dir, [j for j in evals if j.arm is None and j.list not in lists], missing)]
    by_name = {j.name: j for j in jobs}

    def with_run(e: Job) -> str:
        # RUN:EVAL where the run's directory is there: its config.json tells
        # arms that differ only in `set` keys apart (an eval has no config.json).
        run = next((by_name[d] for d in e.deps if by_name[d].kind == "train"), None)
        if run is not None and (study_dir / run.out / RUN_FILE).is_file():
            return f"{study_dir / run.out}:{study_dir / e.out}"
        return str(study_dir / e.out)

    sources = ([str(study_dir / j.out) for j in trains] + [with_run(j) for j in cross]
               + _merge_references(study_dir, refs, out))
    arms = {a["name"]: a for a in st["arms"]}
    first = rep["per_stage"][0] if rep["per_stage"] else st["arms"][0]["name"]
    config = arms[first]["config"]
    if not Path(config).is_file():
        # study.json names the config where the study ran; a copy of the
        # study directory elsewhere has each run's own record of it, the
        # config as read with its base merged (its config.toml may name a
        # base that is not beside it).
        copies = [study_dir / j.out / "config.json" for j in trains if j.arm == first]
        config = next((str(c) for c in copies if c.is_file()), None)
    return {"sources": sources, "factorial": factorial, "lidar": lidar, "config": config,
            "stage_references": stage_refs, "missing": sorted(set(missing))}


def study_report(study_dir: Path, out: Path) -> list[Path]:
    """``coral study report``: build_report over the study's finished jobs."""
    inputs = report_inputs(study_dir, out)
    if inputs["missing"]:
        print(f"coral study report: {len(inputs['missing'])} job(s) not finished, left out: "
              + ", ".join(inputs["missing"]), file=sys.stderr)
    return build_report(inputs["sources"], out, factorial=inputs["factorial"], lidar=inputs["lidar"],
                        config=inputs["config"], stage_references=inputs["stage_references"])


# -- collect ------------------------------------------------------------------------------------

#: The files a report needs, copied by ``coral study collect`` wherever they are.
SMALL_FILES = frozenset({RUN_FILE, "config.json", "config.toml", "progress.csv", "eval.json", SUMMARY_FILE,
                         "episodes.jsonl", "results.jsonl", JOB_FILE, STUDY_FILE, "study.toml"})
#: Directories never entered: models, checkpoints, TensorBoard logs.
SKIP_DIRS = frozenset({"final", "checkpoints", "tb"})


def collect(study_dir: Path, into: Path, only: list[str] | None = None) -> list[Path]:
    """Copies the small files (:data:`SMALL_FILES`, ``stage_evals/*.jsonl``)
    of ``study_dir`` into ``into``, keeping the layout; never a model,
    normalization statistics, VAE, frames or TensorBoard log.

    :param only: glob patterns of job names (as ``coral study run --only``,
        but without the jobs they depend on): copy the study's own files and
        those of the matching jobs only (their ``jobs/NAME`` record and
        output directory). For a study continued in a second directory,
        this adds what that directory ran to a collection of the first
        without overwriting the first one's records of jobs it did not run.
    """
    if not (study_dir / STUDY_FILE).is_file():
        raise FileNotFoundError(f"{study_dir / STUDY_FILE}: not a study directory")
    if into.resolve() == study_dir.resolve() or study_dir.resolve() in into.resolve().parents:
        raise FileExistsError(f"--into {into}: must lie outside the study directory {study_dir}")
    roots = [study_dir]
    if only:
        chosen = matching(load_jobs(study_dir)[1], only)
        roots = [study_dir / STUDY_FILE, study_dir / "study.toml"]
        roots += [p for j in chosen for p in (study_dir / JOBS_DIR / j.name, study_dir / j.out)]
    copied: list[Path] = []

    def take(p: Path) -> None:
        if p.is_file() and (p.name in SMALL_FILES or (p.parent.name == "stage_evals" and p.suffix == ".jsonl")):
            dest = into / p.relative_to(study_dir)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dest)
            copied.append(dest)

    def walk(d: Path) -> None:
        for p in sorted(d.iterdir()):
            if p.is_dir():
                if p.name not in SKIP_DIRS:
                    walk(p)
            else:
                take(p)

    for r in roots:
        if r.is_dir():
            walk(r)
        else:
            take(r)
    return copied


__all__ = ["JOBS_DIR", "collect", "job_rows", "report_inputs", "status_text", "study_report", "wall_summary"]
