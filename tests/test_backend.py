"""The execution backends (macdec_dsl/backend): the same results in-process and on any number
of local worker processes, job exceptions raised with their type, a killed worker retried or
reported, and the CLI's --workers / --ray. The Ray backend: tests/test_backend_ray.py."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from macdec_dsl import backend
from macdec_dsl.backend import InProcess, WorkerLost, run_jobs
from macdec_dsl.backend.local import Local
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.simulate import simulate
from macdec_dsl.solve import solve

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
BACKENDS = [InProcess(), Local(1), Local(2), Local(3)]


def draws(rng: np.random.Generator) -> list[float]:
    return rng.random(3).tolist()


@pytest.mark.parametrize("where", BACKENDS, ids=lambda b: b.describe())
def test_job_j_draws_from_its_key_wherever_it_runs(where: backend.Backend) -> None:
    expected = [np.random.default_rng([7, 2, j]).random(3).tolist() for j in range(5)]
    with backend.use(where):
        assert run_jobs([draws] * 5, (7, 2)) == expected
    assert where.run([draws] * 5, (7, 2)) == expected
    assert run_jobs([], (7,)) == []


def test_simulation_batches_give_the_same_episodes_on_every_backend() -> None:
    """Batch c of episodes draws from default_rng([seed, c]) wherever it runs; batch 0's
    stream is default_rng(seed), so a run of one batch is what it always was."""
    model = compile_path(DOMAINS / "dectiger.mdp")
    policy = heuristic_policy(model)
    runs = []
    for where in BACKENDS:
        with backend.use(where):
            runs.append(simulate(model, policy, episodes=5_000, seed=4, horizon=6, batch=1_500, trace=2))
    for run in runs[1:]:
        assert np.array_equal(run.returns, runs[0].returns)
        assert run.traces == runs[0].traces
    one_batch = simulate(model, policy, episodes=1_500, seed=4, horizon=6)
    assert np.array_equal(one_batch.returns, runs[0].returns[:1_500])


def nested(rng: np.random.Generator) -> str:
    return backend.current().describe()


def test_a_job_runs_its_own_parallel_parts_in_its_worker() -> None:
    assert Local(2).run([nested, nested], (0,)) == ["in-process", "in-process"]


class Odd(Exception):
    """An exception whose __init__ does not take its own args (as SimulationError)."""

    def __init__(self, a: int, b: int) -> None:
        self.a, self.b = a, b
        super().__init__(f"odd {a} {b}")


def fails(rng: np.random.Generator) -> None:
    raise Odd(1, 2)


def test_a_jobs_exception_is_raised_with_its_type() -> None:
    with pytest.raises(Odd, match="odd 1 2") as info:
        Local(2).run([draws, fails], (0,))
    assert (info.value.a, info.value.b) == (1, 2)


def bad_input(rng: np.random.Generator) -> None:
    raise MacdecError("bad input")


def test_a_macdec_error_in_a_worker_keeps_its_diagnostics() -> None:
    with pytest.raises(MacdecError) as info:
        Local(2).run([draws, bad_input], (0,))
    assert [d.message for d in info.value.diagnostics] == ["bad input"]


def dies_once(marker: Path, rng: np.random.Generator) -> float:
    if not marker.exists():
        marker.write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return float(rng.random())


def always_dies(rng: np.random.Generator) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_worker_process_is_replaced_and_its_job_run_again(tmp_path: Path) -> None:
    import functools

    jobs = [draws, functools.partial(dies_once, tmp_path / "marker"), draws]
    results = Local(2).run(jobs, (5,))
    assert (tmp_path / "marker").exists()
    assert results == InProcess().run([draws, lambda rng: float(rng.random()), draws], (5,))


def test_a_worker_that_always_dies_is_reported() -> None:
    with pytest.raises(WorkerLost, match="died"):
        Local(2).run([draws, always_dies], (0,))


def test_tries_give_the_same_policy_in_parallel() -> None:
    model = compile_path(DOMAINS / "dectiger.mdp")
    policies = []
    for where in (InProcess(), Local(2)):
        with backend.use(where):
            events: list[dict] = []
            best = solve(model, "o-mbdp", horizon=4, max_trees=1, seed=0, tries=3, progress=events.append)
            policies.append((best.model_dump_json(), sorted({(e["try"], e["tries"]) for e in events})))
    assert policies[0] == policies[1]


def test_options_choose_the_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    assert isinstance(backend.from_options(1), InProcess)
    assert isinstance(backend.from_options(), Local)
    with pytest.raises(MacdecError, match="positive"):
        backend.from_options(0)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(MacdecError, match=r"macdec\[ray\]"):
        backend.from_options(ray="auto")


def test_cli_simulate_workers_do_not_change_the_value(monkeypatch: pytest.MonkeyPatch) -> None:
    """Three batches of episodes, on one worker and on two; --ray without Ray names the extra."""
    runner = CliRunner()
    args = [
        "simulate",
        str(DOMAINS / "dectiger.mdp"),
        "heuristic",
        "-n",
        "250000",
        "--horizon",
        "3",
        "--json",
    ]
    one = runner.invoke(app, [*args, "--workers", "1"])
    two = runner.invoke(app, [*args, "--workers", "2"])
    assert one.exit_code == 0 and two.exit_code == 0, one.output + two.output
    assert json.loads(one.stdout)["mean"] == json.loads(two.stdout)["mean"]
    monkeypatch.setitem(sys.modules, "ray", None)
    missing = runner.invoke(app, [*args, "--ray", "auto"])
    assert missing.exit_code == 1
    assert "pip install 'macdec[ray]'" in missing.output
