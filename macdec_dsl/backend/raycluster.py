"""Ray: the jobs as tasks on a Ray cluster (``--ray ADDRESS``) or a local instance (``--ray auto``).

Ray is the optional extra ``macdec[ray]``; without it :class:`RayBackend` raises a
MacdecError naming the extra. Every worker node needs macdec (and the same numpy) installed.

Shipping. The jobs of one call are pickled together (cloudpickle: closures too) into one
payload in the object store. Every :class:`~macdec_dsl.model.CompiledModel` they refer to is
left out of it: it is put in the object store once per backend and unpickled once per worker
process (kept in a small cache there), so a job of a big model costs its own data only. A
model's :class:`~macdec_dsl.runtime.Runtime` and :class:`~macdec_dsl.engine.Engine` travel as
"the worker's runtime of that model" (built once per worker, compiled kernel included when
the caller's used it), and a :class:`~macdec_dsl.stop.Deadline` as the time it has
left. The jobs of a call are grouped into at most four tasks per CPU of the cluster. When the
backend starts, a task per CPU warms a worker up (imports, numba), so that a caller that loads
its model meanwhile does not wait for it.

Failures. A task whose worker process or node dies is retried by Ray up to
:data:`~macdec_dsl.backend.RETRIES` times (the same jobs and seeds, so the same results), then
:class:`~macdec_dsl.backend.WorkerLost` is raised. KeyboardInterrupt cancels the call's tasks
(``ray.cancel(force=True)``) before it propagates.
"""

from __future__ import annotations

import io
import itertools
import logging
import pickle
import signal
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any, TypeVar

from ..engine import Engine
from ..errors import MacdecError
from ..model import CompiledModel
from ..runtime import Runtime, runtime_of
from ..stop import Deadline
from . import RETRIES, Backend, Job, WorkerLost, attempt, enter_worker, unwrap

T = TypeVar("T")

EXTRA_HINT = "pip install 'macdec[ray]'"
TASKS_PER_CPU = 4  # most tasks one call makes per CPU of the cluster (jobs are grouped beyond)
WORKER_MODELS = 4  # models a worker process keeps unpickled
WARM_TASKS = 64  # most workers warmed up when the backend starts


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise MacdecError(
            f"--ray needs Ray, an optional extra of macdec: {EXTRA_HINT} (or pip install 'ray[default]')"
        ) from None
    return ray


class RayBackend(Backend):
    """Ray tasks. ``address``: ``auto`` (the instance this process is connected to, else the
    one RAY_ADDRESS names or ``ray start`` started on this machine, else a new local instance
    with ``workers`` CPUs: None for all) or a cluster's address (``HOST:6379``, ``ray://HOST:10001``)."""

    def __init__(self, address: str = "auto", workers: int | None = None) -> None:
        ray = _ray()
        self.address = address
        self.started = False
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
            if address == "auto":
                if workers is not None:
                    options["num_cpus"] = workers
            else:
                options["address"] = address
            self._sigterm = signal.getsignal(signal.SIGTERM)  # ray.init sets its own
            try:
                ray.init(**options)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise MacdecError(f"cannot start or reach Ray at {address!r}: {exc}") from None
            self.started = True
        self._shipped: dict[int, tuple[CompiledModel, Any]] = {}  # id -> (model, its object ref)
        self._task = ray.remote(max_retries=RETRIES, retry_exceptions=False)(_run_task)
        # each worker imports macdec and starts numba now, while the caller loads its model
        self._warming = [ray.remote(_warm).remote() for _ in range(min(self.slots(), WARM_TASKS))]

    def slots(self) -> int:
        return max(1, int(_ray().cluster_resources().get("CPU", 1)))

    def describe(self) -> str:
        return f"Ray at {self.address} ({self.slots()} CPUs)"

    def prepare(self, job: Job[Any]) -> None:
        ray = _ray()
        if self._warming:
            _gather(ray, self._warming)
            self._warming = []
        models: list[CompiledModel] = []
        try:
            payload = ray.put(dumps([job], models))
        except (pickle.PicklingError, TypeError, AttributeError):
            return  # run() says why
        refs = [self._ship(m) for m in models]
        _gather(
            ray, [self._task.remote(payload, refs, [0], [0]) for _ in range(min(self.slots(), WARM_TASKS))]
        )

    def close(self) -> None:
        self._shipped.clear()
        if self.started:
            _ray().shutdown()
            self.started = False
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, self._sigterm)

    def run(self, jobs: Sequence[Job[T]], key: Sequence[int]) -> list[T]:
        ray = _ray()
        models: list[CompiledModel] = []
        try:
            payload = ray.put(dumps(list(jobs), models))
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            raise MacdecError(f"a job cannot be sent to Ray: {exc}") from None
        refs = [self._ship(m) for m in models]
        groups = _groups(len(jobs), TASKS_PER_CPU * self.slots())
        tasks = [self._task.remote(payload, refs, list(key), group) for group in groups]
        return unwrap([r for out in _gather(ray, tasks) for r in out])

    def _ship(self, model: CompiledModel) -> Any:
        """The object ref of ``model``, put in the object store on first use."""
        hit = self._shipped.get(id(model))
        if hit is None or hit[0] is not model:
            hit = (model, _ray().put(pickle.dumps(model, protocol=5)))
            self._shipped[id(model)] = hit  # holds the model, so its id is not reused
        return hit[1]


def _groups(n: int, most: int) -> list[list[int]]:
    """``range(n)`` in at most ``most`` contiguous groups of nearly equal size."""
    count = max(1, min(n, most))
    bounds = [round(k * n / count) for k in range(count + 1)]
    return [list(range(lo, hi)) for lo, hi in itertools.pairwise(bounds) if hi > lo]


def _gather(ray: Any, tasks: list[Any]) -> list[Any]:
    """The tasks' results; waits in short steps so that Ctrl-C is seen."""
    from ray.exceptions import RayError, RayTaskError

    try:
        pending = list(tasks)
        while pending:
            _, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
        return list(ray.get(tasks))
    except KeyboardInterrupt:
        for task in tasks:
            ray.cancel(task, force=True)
        raise
    except RayTaskError as exc:  # the task itself failed (not a job: those come back as Failure)
        raise MacdecError(f"a Ray task failed: {exc}") from None
    except RayError as exc:
        raise WorkerLost(
            f"a Ray worker was lost and its jobs failed again in each of {RETRIES} retries: "
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from None


# ---- pickling: the models by reference ----------------------------------------------------------


def dumps(value: Any, models: list[CompiledModel]) -> bytes:
    """``value`` pickled with every CompiledModel it refers to replaced by its index in
    ``models`` (appended to, in first-seen order); see the module docstring."""
    from ray import cloudpickle

    class Pickler(cloudpickle.Pickler):
        def persistent_id(self, obj: Any) -> int | None:
            if isinstance(obj, CompiledModel):
                for k, m in enumerate(models):
                    if m is obj:
                        return k
                models.append(obj)
                return len(models) - 1
            return None

        def reducer_override(self, obj: Any) -> Any:
            if isinstance(obj, Runtime):
                return _worker_runtime, (obj.model, obj.engine.kernel is not None)
            if isinstance(obj, Engine):
                return _worker_engine, (obj.model, obj.kernel is not None)
            if isinstance(obj, Deadline):
                return _deadline, (obj.remaining(),)
            return super().reducer_override(obj)

    buffer = io.BytesIO()
    Pickler(buffer, protocol=5).dump(value)
    return buffer.getvalue()


def loads(data: bytes, models: Sequence[CompiledModel]) -> Any:
    """The inverse of :func:`dumps`, given the models."""

    class Unpickler(pickle.Unpickler):
        def persistent_load(self, pid: Any) -> CompiledModel:
            return models[int(pid)]

    return Unpickler(io.BytesIO(data)).load()


def _worker_runtime(model: CompiledModel, kernel: bool) -> Runtime:
    rt = runtime_of(model)
    if kernel:
        rt.use_kernel()
    return rt


def _worker_engine(model: CompiledModel, kernel: bool) -> Engine:
    return _worker_runtime(model, kernel).engine


def _deadline(remaining: float | None) -> Deadline:
    return Deadline(remaining, time.perf_counter())


# ---- the worker's side ------------------------------------------------------------------------

_models: OrderedDict[str, CompiledModel] = OrderedDict()  # this worker's unpickled models


def _worker_model(ref: Any) -> CompiledModel:
    name = ref.hex()
    model = _models.get(name)
    if model is None:
        import ray

        model = pickle.loads(ray.get(ref))
        _models[name] = model
        while len(_models) > WORKER_MODELS:
            _models.popitem(last=False)
    else:
        _models.move_to_end(name)
    return model


def _warm() -> None:
    """Import what jobs run and start numba's compiler (a second or two a worker, once)."""
    enter_worker()
    import macdec_dsl.engine.jit
    import macdec_dsl.planners.staged
    import macdec_dsl.simulate  # noqa: F401

    try:
        import numba
    except ImportError:
        return
    numba.njit(lambda x: x + 1)(1)


def _run_task(payload: bytes, refs: list[Any], key: list[int], group: list[int]) -> list[Any]:
    """One task: jobs ``group`` of the payload (results, or Failures)."""
    enter_worker()
    jobs = loads(payload, [_worker_model(ref) for ref in refs])
    return [attempt(jobs[j], key, j) for j in group]
