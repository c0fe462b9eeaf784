"""The local backend: a pool of N workers, each running one job at a time
as a ``coral`` subprocess (so N jobs use N cores: every job runs with one
torch, BLAS and simulator thread)."""

from __future__ import annotations

import concurrent.futures as cf
from pathlib import Path

from coral.studies.jobs import Job, Outcome, Runner, run_job, stop_children


class LocalPool:
    """Runs up to ``workers`` jobs at once; ``runner`` replaces the
    subprocess (tests)."""

    def __init__(self, workers: int, runner: Runner | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers = {workers}: must be >= 1")
        self.slots: int | None = workers
        self.runner = runner
        self._pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="coral-study")
        self._futures: dict[cf.Future[Outcome], Job] = {}

    def submit(self, study_dir: Path, job: Job) -> None:
        self._futures[self._pool.submit(run_job, study_dir, job, self.runner)] = job

    def wait(self) -> list[tuple[Job, Outcome]]:
        done, _ = cf.wait(list(self._futures), return_when=cf.FIRST_COMPLETED)
        return [(self._futures.pop(f), f.result()) for f in done]

    def stop(self) -> None:
        stop_children()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
