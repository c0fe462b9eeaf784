"""A study as jobs: deterministic names, directories, dependencies, and the
state each job records.

Every job is one ``coral`` CLI invocation run with the study directory
``DIR`` as its working directory, so its command names only paths inside
``DIR`` (and the maps and configs the study file names) and is the same
whichever backend runs it::

    vae-collect-<map>                 coral vae collect  -> DIR/vae/collect-<map>/frames.npz
    vae-train-<map>-latent<k>         coral vae train    -> DIR/vae/<map>-latent<k>/vae.pt
    train-<arm>-<map>-seed<s>         coral train        -> DIR/runs/<arm>-<map>-seed<s>/final/model.zip
    eval-<arm>-<map>-seed<s>-<list>   coral eval --model -> DIR/evals/<arm>-<map>-seed<s>-<list>/summary.json
    eval-<policy>-<map>-<list>        coral eval --autopilot|--random (once per map and list)

A camera arm's train needs its VAE, the VAE its frames, an evaluation its
train. ``DIR/jobs/<job>/job.json`` (written atomically) records the job's
state::

    pending --> running --> done
                   |   \\-> failed   (exit status != 0, or its outputs incomplete)
                   \\-----> pending  (interrupted: Ctrl-C; the next run resumes it)
    pending --> blocked              (a dependency failed or is blocked; not run)

A job is done when its outputs are complete (``DONE_FILES``), whatever
job.json says, so a rerun skips it; failed and blocked jobs are tried again
by a rerun. An interrupted train continues with ``coral train --resume``
when it saved a checkpoint (it starts over when it did not); an interrupted
eval is rerun as it was (``coral eval`` plays only the missing episodes); an
interrupted ``coral vae train`` continues with ``--resume``.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from coral._sim import ConfigError
from coral.common import atomic
from coral.evaluation.runs import map_label
from coral.studies.spec import EvalList, Study

JOBS_DIR = "jobs"
JOB_FILE = "job.json"
LOG_FILE = "log.txt"
#: The study as expanded, written by ``coral study run`` (read by status, report, collect).
STUDY_FILE = "study.json"

STATUSES = ("pending", "running", "done", "failed", "blocked")

#: Files (relative to a job's output directory) whose presence means the job finished.
#: vae.pt and frames.npz appear before their command ends (vae.pt at each
#: improvement), so the pictures the CLI writes last are required too.
DONE_FILES: dict[str, tuple[str, ...]] = {
    "vae-collect": ("frames.npz", "frames.png"),
    "vae-train": ("vae.pt", "recon.png"),
    "train": ("final/model.zip",),
    "eval": ("summary.json",),
}

#: Lines of a failed job's log kept in job.json.
ERROR_TAIL_LINES = 30

#: The environment every job runs with: one thread for torch's and numpy's
#: pools (the simulator's is set on the command line), so N jobs use N cores.
JOB_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@dataclass(frozen=True)
class Job:
    name: str
    #: vae-collect, vae-train, train or eval.
    kind: str
    #: The ``coral`` arguments of a first attempt (see :func:`attempt_command`).
    argv: tuple[str, ...]
    #: Output directory, relative to the study directory.
    out: str
    deps: tuple[str, ...] = ()
    #: The arm (None for VAE jobs and reference policies), seed, map label and list.
    arm: str | None = None
    seed: int | None = None
    map: str = ""
    list: str | None = None
    #: For an eval: the policy (an arm's model, or autopilot / random).
    policy: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["argv"], d["deps"] = list(self.argv), list(self.deps)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Job:
        return Job(**{**d, "argv": tuple(d["argv"]), "deps": tuple(d["deps"])})


def expand(study: Study) -> list[Job]:
    """The study's jobs, dependencies before their dependents."""
    jobs: list[Job] = []
    m = map_label(study.map)
    vae_jobs: dict[int, str] = {}
    camera_latents = sorted({a.vae_latent for a in study.arms if a.vae_latent is not None})
    if camera_latents:
        collect = f"vae/collect-{m}"
        jobs.append(Job(f"vae-collect-{m}", "vae-collect",
                        ("vae", "collect", "--map", study.map, "--frames", str(study.vae.frames), "--seed",
                         str(study.vae.seed), "--threads", "1", "--out", collect, "--quiet"), collect, map=m))
        for k in camera_latents:
            out = f"vae/{m}-latent{k}"
            argv = ["vae", "train", "--data", f"{collect}/frames.npz", "--latent", str(k), "--threads", "1",
                    "--out", out, "--quiet"]
            if study.vae.max_epochs is not None:
                argv[-1:-1] = ["--max-epochs", str(study.vae.max_epochs)]
            jobs.append(Job(f"vae-train-{m}-latent{k}", "vae-train", tuple(argv), out, (f"vae-collect-{m}",), map=m))
            vae_jobs[k] = out
    for arm in study.arms:
        for s in study.seeds:
            run = f"runs/{arm.name}-{m}-seed{s}"
            argv = ["train", "--system", arm.system, "--config", arm.config, "--map", study.map, "--seed", str(s),
                    "--out", run]
            if study.total_steps is not None:
                argv += ["--steps", str(study.total_steps)]
            deps: tuple[str, ...] = ()
            if arm.vae_latent is not None:
                argv += ["--vae", f"{vae_jobs[arm.vae_latent]}/vae.pt"]
                deps = (f"vae-train-{m}-latent{arm.vae_latent}",)
            for key, value in arm.set.items():
                argv += ["--set", f"{key}={toml_value(value)}"]
            argv += ["--set", "train.sim_threads=1", "--quiet"]
            train = Job(f"train-{arm.name}-{m}-seed{s}", "train", tuple(argv), run, deps, arm=arm.name, seed=s, map=m)
            jobs.append(train)
            maps = [(study.map, lst) for lst in study.lists]
            if study.transfer is not None and arm.name in study.transfer.arms:
                maps += [(tm, study.list_named(study.transfer.list)) for tm in study.transfer.maps]
            for spec, lst in maps:
                ml = map_label(spec)
                out = f"evals/{arm.name}-{ml}-seed{s}-{lst.name}"
                jobs.append(Job(f"eval-{arm.name}-{ml}-seed{s}-{lst.name}", "eval",
                                ("eval", "--model", run, *_eval_args(spec, lst, arm.config, out)), out, (train.name,),
                                arm=arm.name, seed=s, map=ml, list=lst.name, policy=arm.name))
    ref_maps = [(study.map, lst) for lst in study.lists]
    if study.transfer is not None:
        ref_maps += [(tm, study.list_named(study.transfer.list)) for tm in study.transfer.maps]
    # The per-stage table's reference rows: each policy at each stage's
    # setting in the training town, on a list of its own per stage.
    n = study.stage_references
    stage_maps = [(study.map, EvalList(f"stage{k}", n, study.lists[0].seed, k, min(n, 16)))
                  for k in range(5)] if n else []
    for group in (ref_maps, stage_maps):
        for policy in study.references:
            for spec, lst in group:
                ml = map_label(spec)
                out = f"evals/{policy}-{ml}-{lst.name}"
                jobs.append(Job(f"eval-{policy}-{ml}-{lst.name}", "eval",
                                ("eval", f"--{policy}", *_eval_args(spec, lst, study.arms[0].config, out)), out,
                                map=ml, list=lst.name, policy=policy))
    names = [j.name for j in jobs]
    assert len(set(names)) == len(names), "job names must be unique"  # arm and list names are checked
    return jobs


def matching(jobs: list[Job], patterns: Sequence[str]) -> list[Job]:
    """The jobs whose names match one of the glob patterns (``--only``), in
    the study's order. A pattern that matches no job is an error naming it,
    so that a typo does not quietly select nothing."""
    hit: set[str] = set()
    for pat in patterns:
        names = [j.name for j in jobs if fnmatch.fnmatchcase(j.name, pat)]
        if not names:
            raise ConfigError(f"--only {pat!r}: matches none of the study's {len(jobs)} jobs "
                              "(`coral study status DIR` lists their names)")
        hit.update(names)
    return [j for j in jobs if j.name in hit]


def _eval_args(spec: str, lst: Any, config: str, out: str) -> tuple[str, ...]:
    traffic = tuple(a for key, value in _dotted(lst.traffic) for a in ("--traffic", f"{key}={json.dumps(value)}"))
    return ("--maps", spec, "--n", str(lst.n), "--seed", str(lst.seed), "--stage", str(lst.stage), "--config", config,
            "--envs", str(lst.envs), "--threads", "1", *traffic, "--out", out, "--quiet")


def _dotted(table: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """A nested table's leaves as (dotted key, value), sorted by key:
    ``--traffic idm.time_headway_s=1.2``."""
    out: list[tuple[str, Any]] = []
    for key in sorted(table):
        value = table[key]
        out += _dotted(value, f"{prefix}{key}.") if isinstance(value, dict) else [(f"{prefix}{key}", value)]
    return out


def toml_value(v: Any) -> str:
    """A ``--set`` value as the TOML text ``coral train`` parses back."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"--set value {v!r}: not a TOML scalar or array")


# -- state -----------------------------------------------------------------------------------


def job_dir(study_dir: Path, job: Job | str) -> Path:
    return study_dir / JOBS_DIR / (job if isinstance(job, str) else job.name)


def is_complete(study_dir: Path, job: Job) -> bool:
    """Whether the job's outputs are complete (then it is skipped)."""
    return all((study_dir / job.out / f).is_file() for f in DONE_FILES[job.kind])


def read_record(study_dir: Path, job: Job | str) -> dict[str, Any] | None:
    p = job_dir(study_dir, job) / JOB_FILE
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except json.JSONDecodeError:
        return None  # job.json is written atomically; a foreign file does not stop the study
    return rec if isinstance(rec, dict) else None


def write_record(study_dir: Path, job: Job, **fields: Any) -> dict[str, Any]:
    """Updates DIR/jobs/<job>/job.json with ``fields`` (atomically)."""
    rec = read_record(study_dir, job) or {"name": job.name, "kind": job.kind, "status": "pending", "attempts": 0,
                                           "started": None, "ended": None, "wall_s": None,
                                           "command": None, "error_tail": None}
    rec.update(fields)
    rec["deps"] = list(job.deps)
    rec["out"] = job.out
    atomic.write_json(job_dir(study_dir, job) / JOB_FILE, rec)
    return rec


def _has_checkpoint(run: Path) -> bool:
    # The files coral.training.train._latest_checkpoint resumes from.
    for d in [*(run / "checkpoints").glob("step_*"), run / "final"]:
        if (d / "state.json").is_file() and (d / "model.zip").is_file():
            return True
    return False


def attempt_command(study_dir: Path, job: Job) -> list[str]:
    """The ``coral`` arguments of the next attempt, after tidying what an
    interrupted attempt left: a train with a checkpoint resumes, one without
    starts over; a VAE training resumes from its train_state.pt; frames
    collected but not previewed are collected again."""
    argv = list(job.argv)
    out = study_dir / job.out
    if job.kind == "train" and (out / "run.json").is_file():
        if _has_checkpoint(out):
            argv.insert(argv.index("--quiet"), "--resume")
        else:
            shutil.rmtree(out)
    elif job.kind == "vae-train" and out.is_dir():
        argv.insert(argv.index("--quiet"), "--resume" if (out / "train_state.pt").is_file() else "--force")
    elif job.kind == "vae-collect" and (out / "frames.npz").is_file():
        argv.insert(argv.index("--quiet"), "--force")
    return argv


# -- running one job ---------------------------------------------------------------------------


@dataclass
class Outcome:
    """What one attempt of a job gave."""

    returncode: int
    command: list[str]
    started: float
    ended: float
    error_tail: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


#: Runs ``coral ARGV`` in the study directory, its output appended to the log; returns the exit status.
#: Tests inject a fake one.
Runner = Callable[[Sequence[str], Path, Path], int]

#: Children of subprocess_runner still running, so Ctrl-C can stop them.
LIVE: dict[int, subprocess.Popen[bytes]] = {}


def coral_command(argv: Sequence[str]) -> list[str]:
    """The full command line of ``coral ARGV`` with this interpreter."""
    return [sys.executable, "-m", "coral.cli", *argv]


def subprocess_runner(argv: Sequence[str], cwd: Path, log: Path) -> int:
    """``python -m coral.cli ARGV`` in ``cwd``, one thread per pool
    (:data:`JOB_ENV`), stdout and stderr appended to ``log``."""
    env = {**os.environ, **JOB_ENV}
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(f"\n== {time.strftime('%Y-%m-%d %H:%M:%S')} coral {' '.join(argv)}\n".encode())
        f.flush()
        proc = subprocess.Popen(coral_command(argv), cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        LIVE[proc.pid] = proc
        try:
            return proc.wait()
        except BaseException:  # KeyboardInterrupt (a Ray task cancelled): the child goes too
            _stop([proc], STOP_GRACE_S)
            raise
        finally:
            LIVE.pop(proc.pid, None)


#: Seconds a stopped job gets between SIGTERM and SIGKILL.
STOP_GRACE_S = 10.0


def stop_children(grace_s: float = STOP_GRACE_S) -> None:
    """Terminates the running children, then kills those still alive after ``grace_s``."""
    _stop(list(LIVE.values()), grace_s)


def _stop(procs: list[subprocess.Popen[bytes]], grace_s: float) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _tail(log: Path, n: int = ERROR_TAIL_LINES) -> str:
    try:
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        return ""
    return "\n".join(lines[-n:])


def run_job(study_dir: Path, job: Job, runner: Runner | None = None) -> Outcome:
    """One attempt of ``job``: tidies, runs, and checks its outputs. A runner
    that raises gives a failed outcome whose error tail is the traceback."""
    log = job_dir(study_dir, job) / LOG_FILE
    started = time.time()
    argv: list[str] = list(job.argv)
    try:
        argv = attempt_command(study_dir, job)
        rc = (runner or subprocess_runner)(argv, study_dir, log)
    except Exception:
        return Outcome(1, argv, started, time.time(), traceback.format_exc(limit=8)[-4000:])
    ended = time.time()
    if rc == 0 and not is_complete(study_dir, job):
        missing = [f for f in DONE_FILES[job.kind] if not (study_dir / job.out / f).is_file()]
        return Outcome(1, argv, started, ended, _tail(log) + f"\n[coral study] exit 0 but {job.out}/"
                       f"{', '.join(missing)} missing")
    return Outcome(rc, argv, started, ended, None if rc == 0 else _tail(log))


def load_jobs(study_dir: Path) -> tuple[dict[str, Any], list[Job]]:
    """study.json's header and its jobs, as ``coral study run`` wrote them."""
    p = study_dir / STUDY_FILE
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: not a study directory (run `coral study run STUDY.toml --out "
                                f"{study_dir}`)") from None
    return doc, [Job.from_dict(j) for j in doc["jobs"]]
