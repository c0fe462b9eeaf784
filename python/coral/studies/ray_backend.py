"""The Ray backend: the same jobs as Ray tasks (one CPU each, retried twice
on failure), each running the same ``coral`` subprocess on its worker. The
study directory must be one path on every node (a shared file system), and
coral installed on every worker; the driver submits a job once its
dependencies are done (Ray places it) and records job.json as tasks
finish."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coral._sim import CoralError
from coral.studies.jobs import Job, Outcome, Runner, run_job


class JobFailed(RuntimeError):
    """A job's attempt failed on a worker (Ray retries the task)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise CoralError("--ray needs Ray: pip install 'coral[ray]' (the 'ray' extra, ray>=2.9)") from None
    return ray


def _attempt(study_dir: str, job: dict[str, Any], runner: Runner | None) -> Outcome:
    out = run_job(Path(study_dir), Job.from_dict(job), runner)
    if out.returncode != 0:
        raise JobFailed(f"exit {out.returncode}\n{out.error_tail or ''}")
    return out


class RayBackend:
    """Connects to ``address`` (``auto``: the running cluster; None: an
    already initialized Ray, else a local one)."""

    slots: int | None = None

    def __init__(self, address: str | None, runner: Runner | None = None) -> None:
        ray = _import_ray()
        self.ray = ray
        self.owns = False
        if not ray.is_initialized():
            if address is None:
                # A Ray of this machine alone: keep its traffic on loopback.
                ray.init(_node_ip_address="127.0.0.1", include_dashboard=False)
            else:
                ray.init(address=address)
            self.owns = True
        self.runner = runner
        self.task = ray.remote(num_cpus=1, max_retries=2, retry_exceptions=True)(_attempt)
        self._refs: dict[Any, tuple[Job, float]] = {}

    def submit(self, study_dir: Path, job: Job) -> None:
        import time

        ref = self.task.remote(str(study_dir.resolve()), job.to_dict(), self.runner)
        self._refs[ref] = (job, time.time())

    def wait(self) -> list[tuple[Job, Outcome]]:
        import time

        ready, _ = self.ray.wait(list(self._refs), num_returns=1)
        out = []
        for ref in ready:
            job, submitted = self._refs.pop(ref)
            try:
                out.append((job, self.ray.get(ref)))
            except Exception as e:  # the last retry's failure (a RayTaskError wrapping JobFailed)
                cause = getattr(e, "cause", None) or e
                out.append((job, Outcome(1, list(job.argv), submitted, time.time(), str(cause)[-4000:])))
        return out

    def stop(self) -> None:
        # Not force: the task gets a KeyboardInterrupt and stops its child (jobs.subprocess_runner).
        for ref in list(self._refs):
            self.ray.cancel(ref, force=False)
        try:
            self.ray.wait(list(self._refs), num_returns=len(self._refs), timeout=15)
        except Exception:
            pass
        self._refs.clear()

    def close(self) -> None:
        if self.owns:
            self.ray.shutdown()
