"""Execution backends: where the parallel parts of macdec run (docs/scaling.md).

Every parallel part of macdec (``macdec simulate``'s batches of episodes, the staged
planner's belief points and top-level starts, G-DICE's scoring blocks, ``--tries``) is a list
of independent *jobs*, each a callable of one :class:`numpy.random.Generator`, handed to
:func:`run_jobs`. A backend runs them:

* :class:`InProcess`: here, one after the other;
* :class:`~macdec_dsl.backend.local.Local`: on forked worker processes of this machine
  (``--workers N``; the default, with one worker per core);
* :class:`~macdec_dsl.backend.raycluster.RayBackend`: as Ray tasks, on a local Ray instance
  or an existing cluster (``--ray auto``, ``--ray ADDRESS``; Ray is the optional extra
  ``macdec[ray]``). The model a job refers to is shipped once per worker through Ray's
  object store, not with every job.

Invariant (determinism): job j of a call gets its own generator, seeded by ``(*key, j)`` from
the caller's key and the job's index, never by the backend, the worker that runs it or the
order in which jobs finish; results come back in job order. A result therefore depends on the
jobs and the key alone: the same on every backend and with any number of workers (tests:
tests/test_backend.py, tests/test_backend_ray.py). Each job must compute its result from what
it was given: a worker runs it on its own copy of the process state (a fork, or a Ray worker's
unpickled copy), so whatever a job changes (a cache) is lost there and kept in-process.

Choice: :func:`use` sets the backend of the running context (a context variable, so the CLI's
``--workers`` and ``--ray`` reach every planner without a parameter); :func:`current` reads
it. Inside a worker the backend is always in-process, so a nested parallel part (a try's
planner, a planner's simulations) runs in its job's worker.

Failure: a worker lost in mid-run (killed, its node gone) is replaced and its jobs run again,
up to :data:`RETRIES` times (they are deterministic, so the result is unchanged); after that
:class:`WorkerLost` is raised, never a hang or a result with jobs missing. An exception raised
by a job is raised again here, with its type. KeyboardInterrupt (a second Ctrl-C) stops the
workers, or cancels the cluster's tasks, before it propagates.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from ..errors import MacdecError

__all__ = [
    "RETRIES",
    "Backend",
    "InProcess",
    "WorkerLost",
    "current",
    "from_options",
    "in_worker",
    "run_jobs",
    "use",
    "using",
]

T = TypeVar("T")
Job = Callable[[np.random.Generator], T]

RETRIES = 3
"""How many times the jobs of a lost worker are run again before :class:`WorkerLost`."""


class WorkerLost(MacdecError):
    """A worker (process or Ray task) died, and so did every retry of its jobs."""


class Backend(ABC):
    """Runs a list of jobs (see the module docstring for the invariant every backend keeps)."""

    @abstractmethod
    def run(self, jobs: Sequence[Job[T]], key: Sequence[int]) -> list[T]:
        """``[job(default_rng([*key, j])) for j, job in enumerate(jobs)]``, computed anywhere."""

    @abstractmethod
    def slots(self) -> int:
        """How many jobs run at once (1: none in parallel)."""

    @abstractmethod
    def describe(self) -> str:
        """One line for the user: where the jobs run."""

    def prepare(self, job: Job[Any]) -> None:
        """Run ``job`` where the jobs will run, its result and any error dropped: a warm-up
        (compiled code loaded, a model's runtime built), after which a timed part starts its
        clock. Here by default: forked workers inherit what it loaded; Ray runs it once per
        CPU, on workers that are up."""
        attempt(job, (0,), 0)

    def close(self) -> None:  # noqa: B027 - a hook: most backends start nothing
        """Release what the backend started (worker pools, a local Ray instance)."""


def job_rng(key: Sequence[int], j: int) -> np.random.Generator:
    """The generator of job ``j`` of a call with ``key`` (the invariant's one definition)."""
    return np.random.default_rng([*key, j])


class InProcess(Backend):
    """Every job in this process, in order."""

    def run(self, jobs: Sequence[Job[T]], key: Sequence[int]) -> list[T]:
        return [job(job_rng(key, j)) for j, job in enumerate(jobs)]

    def slots(self) -> int:
        return 1

    def describe(self) -> str:
        return "in-process"


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


# ---- the running context's backend ----------------------------------------------------------

_in_worker = False
_current: contextvars.ContextVar[Backend | None] = contextvars.ContextVar("macdec_backend", default=None)


def enter_worker() -> None:
    """Mark this process as a worker: its own parallel parts run in-process."""
    global _in_worker
    _in_worker = True


def in_worker() -> bool:
    return _in_worker


def current() -> Backend:
    """The backend of the running context: in-process inside a worker, else the one set by
    :func:`use` (default: local worker processes, one per core)."""
    if _in_worker:
        return InProcess()
    backend = _current.get()
    if backend is None:
        from .local import Local

        return Local()
    return backend


@contextlib.contextmanager
def use(backend: Backend) -> Iterator[Backend]:
    """Run the parallel parts of the block on ``backend`` (not closed at the end)."""
    token = _current.set(backend)
    try:
        yield backend
    finally:
        _current.reset(token)


@contextlib.contextmanager
def using(workers: int | None = None, ray: str | None = None) -> Iterator[Backend]:
    """:func:`use` the backend of :func:`from_options` for the block, then close it."""
    backend = from_options(workers, ray)
    try:
        with use(backend):
            yield backend
    finally:
        backend.close()


def from_options(workers: int | None = None, ray: str | None = None) -> Backend:
    """The backend of the CLI's options: ``ray`` (an address, or ``auto``: a running local
    instance, else a new one with ``workers`` CPUs) or else ``workers`` local processes
    (None: one per core; 1: in-process)."""
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise MacdecError(f"the number of workers must be a positive integer, not {workers!r}")
    if ray is not None:
        from .raycluster import RayBackend

        return RayBackend(ray, workers)
    if workers == 1:
        return InProcess()
    from .local import Local

    return Local(workers)


def run_jobs(jobs: Sequence[Job[T]], key: Sequence[int], workers: int | None = None) -> list[T]:
    """Results of every job, in order, job j run with ``default_rng([*key, j])`` (the module
    docstring). ``workers`` None runs them on the :func:`current` backend; a number asks for
    that many local processes (1: in-process), as the planners' ``workers`` settings do."""
    if not jobs:
        return []
    if workers is None or _in_worker:
        return current().run(jobs, key)
    return from_options(workers).run(jobs, key)


# ---- exceptions raised by a job, carried back to the caller ------------------------------------


@dataclass
class Failure:
    """An exception raised by a job, as it travels back from a worker: rebuilt here with its
    type, arguments and attributes (without calling its ``__init__``, which need not accept its
    own ``args``), or as a MacdecError naming it when its class cannot travel."""

    kind: type[BaseException] | None
    args: tuple[Any, ...]
    state: dict[str, Any]
    text: str

    @staticmethod
    def of(exc: BaseException) -> Failure:
        import pickle

        text = "".join(traceback.format_exception(exc))
        try:
            pickle.loads(pickle.dumps((type(exc), exc.args, exc.__dict__)))
        except Exception:  # noqa: BLE001 - any failure to travel: send its text only
            return Failure(None, (), {}, text)
        return Failure(type(exc), exc.args, dict(exc.__dict__), text)

    def exception(self) -> BaseException:
        if self.kind is None:
            return MacdecError(f"a parallel job failed:\n{self.text}")
        exc = self.kind.__new__(self.kind)
        exc.args = self.args
        exc.__dict__.update(self.state)
        exc.add_note(f"(raised in a worker:)\n{self.text}")
        return exc


def attempt(job: Job[T], key: Sequence[int], j: int) -> T | Failure:
    """``job``'s result, or the exception it raised as a :class:`Failure` (in a worker)."""
    try:
        return job(job_rng(key, j))
    except Exception as exc:  # noqa: BLE001 - carried back and raised again by the caller
        return Failure.of(exc)


def unwrap(results: Sequence[T | Failure]) -> list[T]:
    """The results, raising the first job's exception if any job failed."""
    for r in results:
        if isinstance(r, Failure):
            raise r.exception()
    return list(results)  # type: ignore[arg-type]
