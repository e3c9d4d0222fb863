"""Local worker processes: the jobs on forked processes of this machine (``--workers N``).

The workers inherit the caller's state by fork, jobs included: nothing is pickled but the
results, so a job may be any closure. Where fork is not available the jobs run in-process.
A worker that dies (killed, out of memory) breaks its pool: the jobs that had not returned
run again on a new pool, up to :data:`~macdec_dsl.backend.RETRIES` times, then
:class:`~macdec_dsl.backend.WorkerLost` is raised. KeyboardInterrupt terminates the workers.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from . import RETRIES, Backend, Failure, InProcess, Job, WorkerLost, attempt, cores, enter_worker, unwrap

T = TypeVar("T")

# the running call's jobs and key, read by the forked workers (set only while a pool runs)
_JOBS: list[Job[Any]] = []
_KEY: list[int] = []


class Local(Backend):
    """``workers`` forked processes (None: one per core)."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers

    def slots(self) -> int:
        if "fork" not in multiprocessing.get_all_start_methods():
            return 1
        return max(1, self.workers or cores())

    def describe(self) -> str:
        n = self.slots()
        return "in-process" if n == 1 else f"{n} local worker processes"

    def run(self, jobs: Sequence[Job[T]], key: Sequence[int]) -> list[T]:
        count = min(len(jobs), self.slots())
        if count <= 1:
            return InProcess().run(jobs, key)
        _JOBS[:], _KEY[:] = list(jobs), list(key)
        try:
            results: dict[int, T | Failure] = {}
            pending = list(range(len(jobs)))
            for _ in range(RETRIES + 1):
                results |= _run_pool(pending, min(count, len(pending)))
                pending = [j for j in pending if j not in results]
                if not pending:
                    return unwrap([results[j] for j in range(len(jobs))])
            raise WorkerLost(
                f"a worker process died while running {len(pending)} of {len(jobs)} jobs, "
                f"and again in each of {RETRIES} retries (out of memory? killed?)"
            )
        finally:
            _JOBS.clear()
            _KEY.clear()


def _run_pool(pending: list[int], count: int) -> dict[int, Any]:
    """Results of the ``pending`` jobs that finished on one pool of ``count`` workers (those of
    a worker that died are missing)."""
    pool = ProcessPoolExecutor(
        count, mp_context=multiprocessing.get_context("fork"), initializer=enter_worker
    )
    try:
        futures: dict[Future[Any], int] = {pool.submit(_run, j): j for j in pending}
        wait(futures)
        done: dict[int, Any] = {}
        for future, j in futures.items():
            try:
                done[j] = future.result()
            except BrokenProcessPool:
                pass  # its worker died: run it again
        return done
    except KeyboardInterrupt:
        for process in list(getattr(pool, "_processes", {}).values()):  # no public way before 3.14
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run(j: int) -> Any:
    return attempt(_JOBS[j], _KEY, j)
