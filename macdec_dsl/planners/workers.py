"""Independent planner jobs on forked worker processes, deterministic whatever their number.

Invariant: job j is called with its own generator, seeded by ``(*key, j)``, so results
depend on the key and the jobs, never on how many workers ran them. Workers inherit the
planner's state by fork (nothing is pickled but the results); without fork, or with one
worker, the jobs run in this process in order.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")
Job = Callable[[np.random.Generator], T]

_JOBS: list[tuple[Callable[[np.random.Generator], Any], np.random.Generator]] = []


def run_jobs(jobs: Sequence[Job[T]], key: Sequence[int], workers: int | None = None) -> list[T]:
    """Results of ``job(rng_j)`` for every job, in order (see the module docstring).
    ``workers`` caps the processes (None: one per core)."""
    count = min(len(jobs), workers or os.cpu_count() or 1)
    rngs = [np.random.default_rng([*key, j]) for j in range(len(jobs))]
    if count <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [job(rng) for job, rng in zip(jobs, rngs, strict=True)]
    _JOBS[:] = list(zip(jobs, rngs, strict=True))
    try:
        with multiprocessing.get_context("fork").Pool(count) as pool:
            return pool.map(_run, range(len(jobs)), chunksize=1)
    finally:
        _JOBS.clear()


def _run(j: int) -> Any:
    job, rng = _JOBS[j]
    return job(rng)
