"""The planners against published optima: O-DP exact, O-MBDP close, both tied to their policies.

Expected values are the exact optima of the MADP Toolbox's GMAA*-ICE, run on the shared
``.dpomdp`` files (``../shared/benchmarks/dpomdp/NOTES.md``); never the planners' own output.
Each problem is read two ways where the project has its own version: the shared file
(``@pytest.mark.benchmarks``) and the DSL domain in ``domains/`` (always available). Their
flat tensors are the same (tests/test_domains.py), so their optima are too.

For every returned policy: it validates against the model, and its exact value (forward
propagation, macdec_dsl.exact) equals the value the planner reports, which ties the number
to the policy actually returned rather than to the planner's internal bookkeeping.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from macdec_dsl.dpomdp import dpomdp_to_model
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.memory import default_budget
from macdec_dsl.model import CompiledModel
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners.common import PlanResult
from macdec_dsl.planners.odp import solve_odp
from macdec_dsl.planners.ombdp import Settings, solve_ombdp
from macdec_dsl.policy import validate_policy

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
OPT_TOL = 1e-4  # the published optima have 6 decimals
TIE_TOL = 1e-9  # reported value vs exact evaluation of the returned policy

# source: "file" = shared .dpomdp, "dsl" = domains/*.mdp; gamma None = as in the source
FILES = {
    "dectiger": "dectiger.dpomdp",
    "broadcast": "broadcastChannel.dpomdp",
    "recycling": "recycling.dpomdp",
    "gridsmall": "GridSmall.dpomdp",
    "boxpushing": "boxPushingUAI07.dpomdp",
}


@functools.cache
def _model(where: Path | None, problem: str, gamma: float | None) -> CompiledModel:
    if where is not None:
        model = dpomdp_to_model(where / "dpomdp" / FILES[problem])
    else:
        model = compile_path(DOMAINS / f"{problem}.mdp")
    if gamma is not None:
        model.discount = gamma
    return model


Loader = Callable[[str, str, float | None], CompiledModel]


@pytest.fixture
def load(request: pytest.FixtureRequest) -> Loader:
    """load(source, problem, gamma): the model, a fresh copy per call (no test sees another's
    mutations); "file" sources need the shared benchmarks folder (skipped without it)."""

    def get(source: str, problem: str, gamma: float | None) -> CompiledModel:
        where = request.getfixturevalue("benchmarks_dir") if source == "file" else None
        return _model(where, problem, gamma).model_copy(deep=True)

    return get


def case(source: str, problem: str, gamma: float | None, h: int, value: float) -> object:
    marks = [pytest.mark.benchmarks] if source == "file" else []
    g = "" if gamma is None else f"-g{gamma:g}"
    return pytest.param(source, problem, gamma, h, value, marks=marks, id=f"{source}-{problem}{g}-h{h}")


# Exact optima (NOTES.md). Recycling: with γ forced to 1, and with the sources' own γ = 0.9.
OPTIMA = [
    (problem_source, *row)
    for problem_source in ("file", "dsl")
    for row in [
        ("dectiger", None, 2, -4.0),
        ("dectiger", None, 3, 5.190812),
        ("broadcast", None, 2, 2.0),
        ("broadcast", None, 3, 2.99),
        ("recycling", 1.0, 2, 7.0),
        ("recycling", 1.0, 3, 10.660125),
    ]
] + [
    ("file", "gridsmall", None, 2, 0.856),  # the file's γ = 0.9
    ("file", "recycling", None, 2, 6.8),  # the file's γ = 0.9
    ("file", "recycling", None, 3, 9.764701),
    ("dsl", "recycling", None, 2, 6.8),  # the DSL domain's γ = 0.9
    ("dsl", "recycling", None, 3, 9.764701),
]
OPTIMUM_CASES = [case(*row) for row in OPTIMA]

# O-MBDP at longer horizons: within 5% of the optimum (γ = 1)
LONG = [
    (source, problem, gamma, h, value)
    for source in ("file", "dsl")
    for problem, gamma, values in [
        ("broadcast", None, [3.89, 4.79, 5.69]),
        ("recycling", 1.0, [13.38, 16.486, 19.5542]),
    ]
    for h, value in zip((4, 5, 6), values, strict=True)
]
LONG_CASES = [case(*row) for row in LONG]


def check_policy(model: CompiledModel, result: PlanResult, h: int) -> None:
    """The returned policy is valid and its exact value is the reported one."""
    validate_policy(result.policy, model)
    assert result.policy.horizon == h
    exact = evaluate_exact(model, result.policy, horizon=h)
    assert exact.value == pytest.approx(result.value, abs=TIE_TOL, rel=0.0)
    assert result.policy.value is not None
    assert result.policy.value["value"] == pytest.approx(result.value, abs=TIE_TOL, rel=0.0)


# -- O-DP: exact --------------------------------------------------------------------------------
@pytest.mark.parametrize(("source", "problem", "gamma", "h", "optimum"), OPTIMUM_CASES)
def test_odp_is_optimal(
    load: Loader, source: str, problem: str, gamma: float | None, h: int, optimum: float
) -> None:
    model = load(source, problem, gamma)
    result = solve_odp(model, h)
    assert result.value == pytest.approx(optimum, abs=OPT_TOL, rel=0.0)
    check_policy(model, result, h)


@pytest.mark.parametrize(
    ("source", "problem", "gamma"),
    [
        pytest.param("file", "dectiger", None, marks=pytest.mark.benchmarks, id="file-dectiger"),
        pytest.param("file", "broadcast", None, marks=pytest.mark.benchmarks, id="file-broadcast"),
        pytest.param("file", "recycling", 1.0, marks=pytest.mark.benchmarks, id="file-recycling-g1"),
        pytest.param("dsl", "dectiger", None, id="dsl-dectiger"),
        pytest.param("dsl", "broadcast", None, id="dsl-broadcast"),
        pytest.param("dsl", "recycling", 1.0, id="dsl-recycling-g1"),
    ],
)
def test_odp_pruning_is_sound(load: Loader, source: str, problem: str, gamma: float | None) -> None:
    """Dominance pruning never loses value: exhaustive (no pruning) and pruned O-DP agree at h = 3."""
    model = load(source, problem, gamma)
    full = solve_odp(model, 3, prune=False)
    pruned = solve_odp(model, 3, prune=True)
    assert full.stats["pruned"] == 0
    assert pruned.value == pytest.approx(full.value, abs=TIE_TOL, rel=0.0)
    assert pruned.stats["joint_policies"] <= full.stats["joint_policies"]
    check_policy(model, full, 3)
    check_policy(model, pruned, 3)


def _count(message: str, what: str) -> int:
    found = re.search(rf"([\d,]+) {what}", message)
    assert found is not None, message
    return int(found.group(1).replace(",", ""))


@pytest.mark.benchmarks
def test_odp_refuses_gridsmall_h3(load: Loader) -> None:
    """GridSmall h = 3: 5 actions and 2 observations per agent give 5 * (5 * 5**2)**2 = 78,125
    trees per agent, 78,125**2 joint policies (fewer if pruning removes some), far above the limit."""
    model = load("file", "gridsmall", None)
    with pytest.raises(MacdecError) as info:
        solve_odp(model, 3)
    message = str(info.value)
    joint = _count(message, "joint policies")
    assert 0 < joint <= 78_125**2
    assert joint * model.n_states * 8 > default_budget()
    assert "--max-memory" in message


def test_odp_refuses_over_tree_limit(load: Loader) -> None:
    """Dec-Tiger without pruning: level 3 has 3 * (3 * 3**2)**2 = 2,187 trees per agent."""
    model = load("dsl", "dectiger", None)
    with pytest.raises(MacdecError) as info:
        solve_odp(model, 3, prune=False, tree_limit=1000)
    assert _count(str(info.value), "trees") == 2_187
    assert "1,000" in str(info.value)


def test_odp_refuses_over_the_memory_budget(load: Loader) -> None:
    """Broadcast without pruning: 2 * (2 * 2**2)**2 = 128 trees per agent at h = 3, 16,384 joint
    policies, whose values (16,384 x 4 states x 8 bytes = 512 KiB, twice for the computation)
    pass a 600 kB budget; at 2 MB they fit and the optimum 2.99 is found."""
    model = load("dsl", "broadcast", None)
    with pytest.raises(MacdecError) as info:
        solve_odp(model, 3, prune=False, max_memory=600_000)
    message = str(info.value)
    assert _count(message, "joint policies") == 128**2
    assert "1 MiB" in message and "586 KiB" in message
    assert solve_odp(model, 3, prune=False, max_memory=2_000_000).value == pytest.approx(2.99, abs=1e-9)


# -- O-MBDP: memory-bounded ------------------------------------------------------------------------
@pytest.mark.parametrize(("source", "problem", "gamma", "h", "optimum"), OPTIMUM_CASES)
def test_ombdp_is_optimal_at_short_horizons(
    load: Loader, source: str, problem: str, gamma: float | None, h: int, optimum: float
) -> None:
    model = load(source, problem, gamma)
    result = solve_ombdp(model, h, Settings(seed=0))
    assert result.value == pytest.approx(optimum, abs=OPT_TOL, rel=0.0)
    check_policy(model, result, h)


@pytest.mark.parametrize(("source", "problem", "gamma", "h", "optimum"), LONG_CASES)
def test_ombdp_within_5_percent(
    load: Loader, source: str, problem: str, gamma: float | None, h: int, optimum: float
) -> None:
    model = load(source, problem, gamma)
    result = solve_ombdp(model, h, Settings(seed=0))
    assert result.value <= optimum + OPT_TOL  # nothing beats the optimum
    assert result.value >= 0.95 * optimum
    check_policy(model, result, h)


@pytest.mark.parametrize(
    ("source", "problem", "gamma", "h"),
    [
        pytest.param("file", "dectiger", None, 4, marks=pytest.mark.benchmarks, id="file-dectiger-h4"),
        pytest.param("dsl", "recycling", None, 4, id="dsl-recycling-h4"),  # heuristic rollouts
        pytest.param("dsl", "broadcast", None, 5, id="dsl-broadcast-h5"),
    ],
)
def test_ombdp_is_deterministic(load: Loader, source: str, problem: str, gamma: float | None, h: int) -> None:
    model = load(source, problem, gamma)
    first = solve_ombdp(model, h, Settings(seed=0))
    second = solve_ombdp(model, h, Settings(seed=0))
    assert first.value == second.value
    assert first.policy.model_dump() == second.policy.model_dump()


def test_solving_a_compiled_model_imports_no_front_end(tmp_path: Path) -> None:
    """The planners, the evaluators and the simulator depend on the compiled model only: a
    fresh process that loads a compiled model file, solves it with both planners, evaluates
    and simulates the policy imports neither the grammar, the AST nor the checks."""
    import subprocess
    import sys

    from macdec_dsl.model import save_model

    path = tmp_path / "tiger.model.json"
    save_model(compile_path(DOMAINS / "dectiger.mdp"), path)
    script = f"""
import sys
from macdec_dsl.model import load_model
from macdec_dsl.solve import solve
from macdec_dsl.simulate import simulate
model = load_model({str(path)!r})
for algorithm in ("o-dp", "o-mbdp"):
    policy = solve(model, algorithm, horizon=3)
    assert abs(policy.value["value"] - 5.190812) < 1e-4, policy.value
simulate(model, policy, episodes=100, trace=1)
front = [m for m in ("lark", "macdec_dsl.ast", "macdec_dsl.parse", "macdec_dsl.lower", "macdec_dsl.check")
         if m in sys.modules]
print(",".join(front) or "none")
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "none"


STUCK = """
domain stuck;
agents a1;
state flip : bool;
init flip = true;
horizon 6;
action go { flip := {true: 0.5, false: 0.5}; }
observe o : bool = flip;
option run { start when o; policy -> go; stop when true; }
reward r: 0;
"""


def test_random_rollouts_stop_an_episode_where_no_option_is_legal() -> None:
    """With random options (no heuristic), an agent that observes something no option starts
    under stops its episode there: no option is drawn from an empty set (before, 0/0 gave NaN
    probabilities and an illegal option ran on), and the episode's state stays as it was."""
    import warnings

    import numpy as np

    from macdec_dsl.load import load_text
    from macdec_dsl.lower import compile_program
    from macdec_dsl.planners.points import rollout

    m = compile_program(load_text(STUCK))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "invalid value encountered in divide"
        snapshots = rollout(m, 5, 400, np.random.default_rng(0), use_heuristic=False)
    false = m.agents[0].observations[0].values.index("false")
    (s1, o1, _), *later = snapshots[1:]
    down = o1[:, 0] == false
    assert 0.4 < down.mean() < 0.6  # the first go came up false in about half the episodes
    for s, o, _ in later:
        assert (s[down] == s1[down]).all() and (o[down, 0] == false).all()
    # the others go on (and some of them are stopped later)
    assert (later[-1][1][:, 0] != false).sum() < (~down).sum()


# -- O-MBDP at every horizon (the fast subset of bench/planners.py's targets) ----------------------
# Published optima (MASPlan / MADP Toolbox, undiscounted) and the Dec-Tiger repetition floor: an
# optimal short policy played again after every door opening (which resets the tiger) earns the
# sum of the blocks' optima, e.g. 4 x 5.190812 (h3) + 12.217 (h8) = 32.980248 at h = 20.
TIGER_H6, TIGER_FLOOR_H20, BOXPUSHING_H4 = 10.381625, 4 * 5.190812 + 12.217, 98.593613


def test_ombdp_dectiger_h6_within_3_percent(load: Loader) -> None:
    model = load("dsl", "dectiger", None)
    result = solve_ombdp(model, 6, Settings(seed=0))
    check_policy(model, result, 6)
    assert result.value >= 0.97 * TIGER_H6


def test_ombdp_dectiger_h20_clears_the_repetition_floor(load: Loader) -> None:
    model = load("dsl", "dectiger", None)
    result = solve_ombdp(model, 20, Settings(seed=0))
    check_policy(model, result, 20)
    assert result.value >= TIGER_FLOOR_H20 - 1e-6


@pytest.mark.benchmarks
def test_ombdp_boxpushing_h4_within_1_percent(load: Loader) -> None:
    model = load("file", "boxpushing", None)
    result = solve_ombdp(model, 4, Settings(seed=0))
    check_policy(model, result, 4)
    assert result.value >= 0.99 * BOXPUSHING_H4
