"""Planning within a memory budget, and stopping early (issue: planners that solve the models
users write): the exact/Monte Carlo decision and its reason, memory estimates against the
arrays actually allocated, refusals that allocate nothing large, and Ctrl-C / stop requests
that leave a complete, evaluated policy."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from macdec_dsl import pipeline
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.flat import flat_tensors
from macdec_dsl.kernel import build_kernel, lower_bound
from macdec_dsl.memory import OverBudget, default_budget, parse_size, size_text
from macdec_dsl.planners.blocks import BlockValues
from macdec_dsl.planners.odp import solve_odp
from macdec_dsl.planners.ombdp import Settings, choose_evaluation, solve_ombdp
from macdec_dsl.planners.trees import backup, leaves
from macdec_dsl.policy import load_policy
from macdec_dsl.solve import solve
from macdec_dsl.stop import clear_stop, request_stop

ROOT = Path(__file__).resolve().parent.parent
TIGER = ROOT / "domains" / "dectiger.mdp"
PATROL = ROOT / "bench" / "domains" / "patrol.mdp"


@pytest.fixture(autouse=True)
def no_stop_request() -> Iterator[None]:
    clear_stop()
    yield
    clear_stop()


@pytest.fixture(scope="module")
def tiger() -> object:
    return pipeline.compile_path(TIGER)


# -- sizes and the budget ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "nbytes"),
    [("4G", 4 << 30), ("512M", 512 << 20), ("1.5GiB", 3 << 29), ("2000000", 2_000_000), ("64k", 65536)],
)
def test_parse_size(text: str, nbytes: int) -> None:
    assert parse_size(text) == nbytes


@pytest.mark.parametrize("text", ["", "four gigs", "-1G", "0"])
def test_parse_size_refuses_nonsense(text: str) -> None:
    with pytest.raises(MacdecError, match="memory"):
        parse_size(text)


def test_default_budget_is_half_the_ram_capped_at_4_gib() -> None:
    ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert default_budget() == min(4 << 30, ram // 2)
    assert size_text(9.13 * (1 << 30)) == "9.13 GiB" and size_text(412 << 20) == "412 MiB"
    assert size_text(1460 * (1 << 30)) == "1,460 GiB" and size_text(999) == "999 B"


# -- the kernel: the exact model, sparse --------------------------------------------------------------
def test_kernel_equals_the_dense_tensors(tiger: object) -> None:
    """Every entry is T(s, a, s') O(a, s', o) of the dense flat tensors, and nothing is missing."""
    flat = flat_tensors(tiger)  # type: ignore[arg-type]
    kernel = build_kernel(tiger, 1 << 30)  # type: ignore[arg-type]
    dense = np.einsum("sjt,jto->jsot", flat.T, flat.O)  # (a, s, o, s')
    rebuilt = np.zeros_like(dense)
    a = np.repeat(np.arange(kernel.n_actions * kernel.n_states), np.diff(kernel.start)) // kernel.n_states
    np.add.at(rebuilt, (a, kernel.state, kernel.obs, kernel.next_state), kernel.prob)
    assert np.allclose(rebuilt, dense, atol=1e-15)
    assert kernel.entries == int((dense > 0).sum()) == 136
    assert np.array_equal(kernel.R, flat.R)


def test_kernel_memory_is_what_its_arrays_hold(tiger: object) -> None:
    kernel = build_kernel(tiger, 1 << 30)  # type: ignore[arg-type]
    arrays = (kernel.start, kernel.state, kernel.next_state, kernel.obs, kernel.prob, kernel.R)
    assert kernel.nbytes == sum(x.nbytes for x in arrays)
    assert lower_bound(tiger) <= kernel.nbytes  # type: ignore[arg-type]


def test_kernel_refused_over_the_budget_before_building() -> None:
    """patrol: 252 states x 49 joint actions; the lower bound (one entry per pair) is 592,704
    bytes, so a 500 kB budget is refused before the engine expands a single row."""
    model = pipeline.compile_path(PATROL)
    assert lower_bound(model) == 252 * 49 * 48
    tracemalloc.start()
    try:
        with pytest.raises(OverBudget) as info:
            build_kernel(model, 500_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert info.value.needed == 592_704
    assert peak < 100_000


def test_block_estimate_is_the_allocated_block(tiger: object) -> None:
    """block_bytes (checked against the budget before computing) is the block's exact size."""
    kernel = build_kernel(tiger, 1 << 30)  # type: ignore[arg-type]
    agents = tiger.agents  # type: ignore[attr-defined]
    blocks = BlockValues(agents, kernel, 1.0, budget=1 << 30)
    levels = tuple(backup(a, leaves(a), 1000) for a in agents)
    estimate = blocks.block_bytes(levels)
    assert estimate == 27 * 27 * 2 * 8
    assert blocks.values(levels, 2).nbytes == estimate


def test_odp_refusal_allocates_nothing_large(tiger: object) -> None:
    """Dec-Tiger h = 3 without pruning: 2,187 trees per agent, a top block of 2,187^2 x 2 states
    (76.5 MB); with a 40 MB budget O-DP refuses, and nothing near that size was allocated."""
    tracemalloc.start()
    try:
        with pytest.raises(MacdecError) as info:
            solve_odp(tiger, 3, prune=False, max_memory=40_000_000)  # type: ignore[arg-type]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    message = str(info.value)
    assert f"{2187**2:,} joint policies" in message and "--max-memory" in message
    assert peak < 20_000_000


# -- the exact / Monte Carlo decision -----------------------------------------------------------------
def test_decision_exact_when_the_kernel_fits(tiger: object) -> None:
    kernel, decision = choose_evaluation(tiger, Settings(), 1 << 30)  # type: ignore[arg-type]
    assert kernel is not None and kernel.entries == 136
    assert decision["mode"] == "exact" and decision["kernel_bytes"] == kernel.nbytes
    assert decision["reason"] == "136 kernel entries in 4.54 KiB, within the memory budget of 1 GiB"


def test_decision_monte_carlo_over_the_budget(tiger: object) -> None:
    kernel, decision = choose_evaluation(tiger, Settings(), 1000)  # type: ignore[arg-type]
    assert kernel is None and decision["mode"] == "monte-carlo"
    assert decision["reason"] == (
        "the exact transition-observation kernel needs at least 864 B, over half the memory budget of 1000 B"
    )


def test_decision_staged_for_long_options_with_a_heuristic() -> None:
    """patrol's options last several steps and branch on many observations: exact best
    responses would enumerate too many candidate trees, so the staged planner is chosen
    before any kernel is built."""
    model = pipeline.compile_path(PATROL)
    kernel, decision = choose_evaluation(model, Settings(), 1 << 30)
    assert kernel is None and decision["mode"] == "monte-carlo"
    assert (
        "candidate trees per agent (limit 20,000); staged planning over the heuristic" in decision["reason"]
    )


def test_solve_stores_and_reports_the_decision(tiger: object) -> None:
    events: list[dict] = []
    small = solve(tiger, horizon=3, max_memory=1000, progress=events.append)  # type: ignore[arg-type]
    assert small.planner["evaluation"]["mode"] == "monte-carlo"
    assert small.planner["max_memory"] == 1000
    assert events[0]["note"].startswith("evaluation: monte-carlo (the exact transition-observation kernel")
    exact = solve(tiger, horizon=3)  # type: ignore[arg-type]
    assert exact.planner["evaluation"]["mode"] == "exact"
    assert exact.value == {"kind": "exact", "value": pytest.approx(5.190812, abs=1e-6), "horizon": 3}


# -- stopping early ---------------------------------------------------------------------------------
def _stop_at(level: int) -> object:
    def progress(event: dict) -> None:
        if event.get("level") == level:
            request_stop()

    return progress


def test_ombdp_stop_request_finishes_a_complete_policy(tiger: object) -> None:
    """Asked to stop at level 5 of 10 of its first pass, O-MBDP finishes that pass quickly, runs
    none of the improvement passes that take the unstopped planner to the optimum 15.184380,
    and returns a complete policy whose reported value is its exact value."""
    policy = solve(tiger, horizon=10, progress=_stop_at(5))  # type: ignore[arg-type]
    assert policy.planner["interrupted"] is True and policy.planner["time_limited"] is True
    assert len(policy.planner["stats"]["pass_values"]) == 1
    assert policy.value is not None and policy.value["value"] < 15.18
    assert policy.value["value"] == pytest.approx(evaluate_exact(tiger, policy, horizon=10).value, abs=1e-9)  # type: ignore[arg-type]


def test_odp_stop_request_hands_over_to_ombdp(tiger: object) -> None:
    policy = solve(tiger, algorithm="o-dp", horizon=3, progress=_stop_at(2))  # type: ignore[arg-type]
    assert policy.planner["fallback"] == "o-mbdp" and policy.planner["interrupted"] is True
    assert policy.planner["fallback_reason"] == "interrupted after 2 of 3 levels"
    assert policy.value is not None
    assert policy.value["value"] == pytest.approx(evaluate_exact(tiger, policy, horizon=3).value, abs=1e-9)  # type: ignore[arg-type]


def test_staged_stop_request_keeps_the_levels_built(domains_dir: Path) -> None:
    """The staged planner (forced onto Dec-Tiger) asked to stop after its first level builds no
    further level and chooses the top over what it has."""
    model = pipeline.compile_path(domains_dir / "dectiger.mdp")
    settings = Settings(flat_limit=0, stages=4, episodes=300, workers=1)
    result = solve_ombdp(model, 6, settings, progress=_stop_at(1))  # type: ignore[arg-type]
    assert result.stats["time_limited"] is True
    assert [len(levels) for levels in result.stats["trees_per_level"]] == [1, 1]
    evaluate_exact(model, result.policy, horizon=6)  # complete: every branch reaches the horizon


def test_ctrl_c_writes_the_best_policy_and_exits_130(tmp_path: Path) -> None:
    """The real signal: SIGINT once the first level is reported (stderr is a pipe, so the
    progress comes as plain lines); the policy is written, valid, marked and evaluated."""
    out = tmp_path / "tiger.policy.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "macdec_dsl", "solve", str(TIGER), "--horizon", "10", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if " level 1/10 " in line:
            proc.send_signal(signal.SIGINT)
            break
    rest_out, rest_err = proc.communicate(timeout=300)
    stderr = "".join(lines) + rest_err
    assert proc.returncode == 130, stderr
    assert "interrupted: finishing the best complete policy found so far" in stderr
    assert f"interrupted: wrote the best complete policy found so far to {out}" in stderr
    model = pipeline.load_any(TIGER, 10).model  # the model at the horizon it was solved for
    policy = load_policy(out, model)
    assert policy.planner["interrupted"] is True
    assert policy.value is not None and policy.value["kind"] == "exact"
    assert policy.value["value"] == pytest.approx(evaluate_exact(model, policy, horizon=10).value, abs=1e-9)
    assert "value" in rest_out and json.loads(out.read_text())["horizon"] == 10
