"""The Ray backend (macdec_dsl/backend/raycluster.py) on a real Ray: a local instance of two
CPUs, then a two-node test cluster on this machine (ray.cluster_utils.Cluster). The same
results as in-process (jobs, simulation, the staged planner, G-DICE, the CLI), the model
shipped once, a killed worker retried (or reported), Ctrl-C cancelling the tasks. One Ray per
class, so the whole file costs a Ray start-up twice."""

from __future__ import annotations

import _thread
import functools
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from macdec_dsl import backend
from macdec_dsl.backend import InProcess, WorkerLost
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners.gdice import GDiceSettings, solve_gdice
from macdec_dsl.planners.ombdp import Settings, solve_ombdp
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.simulate import simulate

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'macdec[ray]')")
from ray import cloudpickle  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

from macdec_dsl.backend.raycluster import RayBackend  # noqa: E402

pytestmark = pytest.mark.ray

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
RAY_OPTIONS = {"include_dashboard": False, "logging_level": "WARNING"}

# this file's jobs travel by value: the workers cannot import the tests
cloudpickle.register_pickle_by_value(sys.modules[__name__])


@functools.cache
def model(name: str):  # type: ignore[no-untyped-def]
    return compile_path(DOMAINS / f"{name}.mdp")


def draws(rng: np.random.Generator) -> list[float]:
    time.sleep(0.05)
    return rng.random(3).tolist()


def dies_once(marker: Path, rng: np.random.Generator) -> float:
    if not marker.exists():
        marker.write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return float(rng.random())


def always_dies(rng: np.random.Generator) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def sleeps(folder: Path, rng: np.random.Generator) -> None:
    (folder / f"{os.getpid()}.pid").write_text("started")
    time.sleep(30)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _interrupt_when_started(folder: Path, count: int) -> None:
    """Ctrl-C for this process once ``count`` sleepers have started (not before: an
    interrupt that lands while the tasks are being sent would test something else)."""
    while len(list(folder.glob("*.pid"))) < count:
        time.sleep(0.05)
    _thread.interrupt_main()


def bad_input(rng: np.random.Generator) -> None:
    raise MacdecError("bad input")


def node(rng: np.random.Generator) -> str:
    time.sleep(1.0)
    return str(ray.get_runtime_context().get_node_id())


def killed_worker_is_retried(where: RayBackend, tmp_path: Path) -> None:
    jobs = [draws, functools.partial(dies_once, tmp_path / "marker"), draws]
    results = where.run(jobs, (5,))
    assert (tmp_path / "marker").exists()  # the job did kill its worker once
    assert results == InProcess().run([draws, lambda rng: float(rng.random()), draws], (5,))


def same_simulation(where: RayBackend) -> None:
    m = model("warehouse_nocomm2")
    policy = heuristic_policy(m)
    runs = [
        simulate(m, policy, episodes=2_400, seed=9, horizon=12, batch=600, kernel=False, trace=1)
        for _ in range(2)
    ]
    with backend.use(where):
        remote = simulate(m, policy, episodes=2_400, seed=9, horizon=12, batch=600, kernel=False, trace=1)
    assert np.array_equal(remote.returns, runs[0].returns) and remote.traces == runs[0].traces


class TestLocalInstance:
    @pytest.fixture(scope="class")
    def local(self) -> Iterator[RayBackend]:
        ray.init(num_cpus=2, **RAY_OPTIONS)
        where = RayBackend("auto")  # connected already: uses this instance
        try:
            yield where
        finally:
            where.close()
            ray.shutdown()

    def test_jobs_draw_from_their_keys(self, local: RayBackend) -> None:
        assert local.slots() == 2
        expected = InProcess().run([draws] * 11, (3, 1))
        assert local.run([draws] * 11, (3, 1)) == expected
        with backend.use(local):
            assert backend.run_jobs([draws] * 3, (3, 1)) == expected[:3]

    def test_simulation_is_the_same_and_the_model_shipped_once(self, local: RayBackend) -> None:
        same_simulation(local)
        with backend.use(local):
            simulate(
                model("warehouse_nocomm2"), heuristic_policy(model("warehouse_nocomm2")), 1_200, batch=600
            )
        assert len(local._shipped) == 1  # one model, put once for every run and job

    def test_planners_plan_the_same_policy(self, local: RayBackend) -> None:
        quick = dict(flat_limit=0, samples=100, restarts=1, iterations=3, max_trees=2, episodes=500)
        settings = Settings(stages=2, seed=3, **quick)  # type: ignore[arg-type]
        gdice = GDiceSettings(nodes=4, samples=16, episodes=40, elite=3, iterations=4)
        m = model("dectiger")
        staged = [solve_ombdp(m, horizon=5, settings=settings).policy.model_dump_json()]
        searched = [solve_gdice(m, horizon=3, settings=gdice).policy.model_dump(exclude={"planner"})]
        with backend.use(local):
            staged.append(solve_ombdp(m, horizon=5, settings=settings).policy.model_dump_json())
            searched.append(solve_gdice(m, horizon=3, settings=gdice).policy.model_dump(exclude={"planner"}))
        assert staged[0] == staged[1] and searched[0] == searched[1]

    def test_a_jobs_exception_comes_back(self, local: RayBackend) -> None:
        with pytest.raises(MacdecError) as info:
            local.run([draws, bad_input], (0,))
        assert [d.message for d in info.value.diagnostics] == ["bad input"]

    def test_a_killed_worker_is_retried(self, local: RayBackend, tmp_path: Path) -> None:
        killed_worker_is_retried(local, tmp_path)

    def test_a_worker_that_always_dies_is_reported(self, local: RayBackend) -> None:
        with pytest.raises(WorkerLost, match="retries"):
            local.run([always_dies], (0,))

    def test_ctrl_c_cancels_the_tasks(self, local: RayBackend, tmp_path: Path) -> None:
        # a shell's background job starts with SIGINT ignored, and Python then has no handler
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            threading.Thread(target=_interrupt_when_started, args=(tmp_path, 2), daemon=True).start()
            with pytest.raises(KeyboardInterrupt):
                local.run([functools.partial(sleeps, tmp_path)] * 2, (0,))
        finally:
            signal.signal(signal.SIGINT, previous)
        pids = [int(f.stem) for f in tmp_path.glob("*.pid")]
        for _ in range(600):  # the sleepers' processes are killed (they would sleep 30 s more)
            if not any(_alive(pid) for pid in pids):
                break
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in pids)
        assert local.run([draws, draws], (0,)) == InProcess().run([draws, draws], (0,))

    def test_cli_ray_auto_gives_the_value_of_one_worker(self, local: RayBackend) -> None:
        runner = CliRunner()
        args = ["simulate", str(DOMAINS / "dectiger.mdp"), "heuristic", "-n", "250000", "--horizon", "3"]
        one = runner.invoke(app, [*args, "--workers", "1", "--json"])
        remote = runner.invoke(app, [*args, "--ray", "auto", "--json"])
        assert one.exit_code == 0 and remote.exit_code == 0, one.output + remote.output
        assert json.loads(remote.stdout)["mean"] == json.loads(one.stdout)["mean"]
        assert ray.is_initialized()  # the CLI used this process's instance and left it running

    def test_cli_solve_tries_on_ray_write_the_same_policy(self, local: RayBackend, tmp_path: Path) -> None:
        runner = CliRunner()
        files = [tmp_path / "one.policy.json", tmp_path / "ray.policy.json"]
        args = ["solve", str(DOMAINS / "dectiger.mdp"), "--horizon", "4", "--max-trees", "1", "--tries", "3"]
        one = runner.invoke(app, [*args, "--workers", "1", "-o", str(files[0])])
        remote = runner.invoke(app, [*args, "--ray", "auto", "-o", str(files[1])])
        assert one.exit_code == 0 and remote.exit_code == 0, one.output + remote.output
        assert files[0].read_bytes() == files[1].read_bytes()
        assert "best of 3 tries" in remote.stdout


class TestTwoNodeCluster:
    @pytest.fixture(scope="class")
    def cluster(self) -> Iterator[RayBackend]:
        nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        try:
            nodes.add_node(num_cpus=1)
            nodes.wait_for_nodes()
            where = RayBackend(nodes.address)
            try:
                yield where
            finally:
                where.close()
                ray.shutdown()
        finally:
            nodes.shutdown()

    def test_jobs_run_on_both_nodes_with_the_same_results(self, cluster: RayBackend) -> None:
        assert cluster.slots() == 2
        assert len(set(cluster.run([node, node], (0,)))) == 2
        same_simulation(cluster)

    def test_a_killed_worker_is_retried(self, cluster: RayBackend, tmp_path: Path) -> None:
        killed_worker_is_retried(cluster, tmp_path)
