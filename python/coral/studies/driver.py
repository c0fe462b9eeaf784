"""The study driver: submits each job once its dependencies are done,
records job.json as jobs finish, marks the dependents of a failed job
blocked, and on Ctrl-C stops the running jobs and puts them back to
pending. Which processes run the jobs is the backend's business
(:mod:`coral.studies.local`, :mod:`coral.studies.ray_backend`)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Protocol

from coral._sim import ConfigError
from coral.common import atomic
from coral.studies.jobs import STUDY_FILE, Job, Outcome, expand, is_complete, matching, read_record, write_record
from coral.studies.spec import Study


class Backend(Protocol):
    #: Jobs run at once (None: every ready job is submitted; the backend queues them).
    slots: int | None

    def submit(self, study_dir: Path, job: Job) -> None: ...

    def wait(self) -> list[tuple[Job, Outcome]]:
        """Blocks until at least one submitted job finished; returns those that did."""
        ...

    def stop(self) -> None:
        """Stops the running jobs (Ctrl-C)."""
        ...


def write_study(study: Study, study_dir: Path, jobs: list[Job]) -> None:
    """DIR/study.json (the study as read and its jobs) and DIR/study.toml; a
    directory of another study is refused."""
    p = study_dir / STUDY_FILE
    if p.is_file():
        old = json.loads(p.read_text(encoding="utf-8"))
        if old.get("name") != study.name:
            raise ConfigError(f"{study_dir}: holds study {old.get('name')!r}, not {study.name!r}; use another --out")
    study_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(p, {"format": 1, "name": study.name, "study": dataclasses.asdict(study),
                          "jobs": [j.to_dict() for j in jobs]})
    if Path(study.source).is_file():
        atomic.write_bytes(study_dir / "study.toml", Path(study.source).read_bytes())


def _check_done_command(study_dir: Path, job: Job, rec: dict[str, Any] | None) -> None:
    if rec is not None and rec.get("argv") is not None and rec["argv"] != list(job.argv):
        raise ConfigError(f"{study_dir / job.out}: finished by a different command than the study now gives "
                          f"(the study file changed?); remove it and {study_dir / 'jobs' / job.name} to redo it, "
                          "or use another --out")


def select(jobs: list[Job], only: list[str]) -> list[Job]:
    """The jobs whose names match one of the glob patterns, with everything
    they depend on (in the study's order); every job when ``only`` is empty.
    A pattern that matches no job is an error naming it, so that a typo does
    not quietly run nothing."""
    if not only:
        return jobs
    by_name = {j.name: j for j in jobs}
    chosen = {j.name for j in matching(jobs, only)}
    todo = list(chosen)
    while todo:
        for d in by_name[todo.pop()].deps:
            if d not in chosen:
                chosen.add(d)
                todo.append(d)
    return [j for j in jobs if j.name in chosen]


def run_study(study: Study, study_dir: Path, backend: Backend, log: Any = None,
              only: list[str] | None = None) -> dict[str, int]:
    """Runs every job that is not done (of those ``only`` selects, see
    :func:`select`); returns the count of the selected jobs per status."""
    say = log or (lambda msg: None)
    everything = expand(study)
    write_study(study, study_dir, everything)
    jobs = select(everything, list(only or []))
    if len(jobs) < len(everything):
        say(f"--only: {len(jobs)} of {len(everything)} jobs selected")
    status: dict[str, str] = {}
    for j in jobs:
        rec = read_record(study_dir, j)
        if is_complete(study_dir, j):
            _check_done_command(study_dir, j, rec)
            status[j.name] = "done"
            if rec is None or rec.get("status") != "done":
                write_record(study_dir, j, status="done", argv=list(j.argv))
        else:
            status[j.name] = "pending"
            write_record(study_dir, j, status="pending", argv=list(j.argv))
    skipped = sum(s == "done" for s in status.values())
    if skipped:
        say(f"{skipped} of {len(jobs)} jobs already done")
    running: set[str] = set()
    try:
        while True:
            for j in jobs:  # dependencies come first, so one pass propagates
                if status[j.name] == "pending":
                    bad = [d for d in j.deps if status[d] in ("failed", "blocked")]
                    if bad:
                        status[j.name] = "blocked"
                        write_record(study_dir, j, status="blocked", error_tail=f"blocked: {bad[0]} {status[bad[0]]}")
                        say(f"{j.name}: blocked ({bad[0]} {status[bad[0]]})")
            for j in jobs:
                if backend.slots is not None and len(running) >= backend.slots:
                    break
                if status[j.name] == "pending" and all(status[d] == "done" for d in j.deps):
                    rec = read_record(study_dir, j) or {}
                    write_record(study_dir, j, status="running", attempts=int(rec.get("attempts", 0)) + 1,
                                 started=time.time(), ended=None, wall_s=None, error_tail=None,
                                 command=["coral", *j.argv])
                    status[j.name] = "running"
                    running.add(j.name)
                    say(f"{j.name}: started")
                    backend.submit(study_dir, j)
            if not running:
                break
            for j, out in backend.wait():
                running.discard(j.name)
                ok = out.returncode == 0
                status[j.name] = "done" if ok else "failed"
                write_record(study_dir, j, status=status[j.name], started=out.started, ended=out.ended,
                             wall_s=round(out.ended - out.started, 3), command=["coral", *out.command],
                             returncode=out.returncode, error_tail=out.error_tail)
                say(f"{j.name}: {status[j.name]} after {out.ended - out.started:.0f} s"
                    + ("" if ok else f" (exit {out.returncode}; see {study_dir / 'jobs' / j.name})"))
    except KeyboardInterrupt:
        say(f"interrupted: stopping {len(running)} running job(s)")
        backend.stop()
        by_name = {j.name: j for j in jobs}
        for name in sorted(running):
            write_record(study_dir, by_name[name], status="pending", ended=time.time(),
                         error_tail="interrupted (Ctrl-C); a rerun resumes it")
        raise
    counts = {s: 0 for s in ("pending", "running", "done", "failed", "blocked")}
    for s in status.values():
        counts[s] += 1
    return counts

