"""Issue 20, the last two: a domain at the grounding limits checks (no RecursionError from the
engine's optimiser), and integer arithmetic never wraps around in int64 (refused at compile
time, at the expression, with its bound).

The deep-DAG reproducers run with Python's recursion limit lowered to a few hundred frames
above the test's own: an agent's 300 actions make a fused ``if`` chain 300 deep in the engine's
DAG, which the recursive optimiser and evaluator needed two frames a level for.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from macdec_dsl import optimize
from macdec_dsl.cli import app
from macdec_dsl.engine import Engine, Sampler
from macdec_dsl.engine.jit import source_code
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program

ROOT = Path(__file__).resolve().parent.parent
N = 300  # actions per agent: a fused chain 300 deep
DEEP_DOMAIN = f"""domain deep;
agents a1, a2;
type Big = 0..{N - 1};
state level[agents] : Big;
init level = 0;
observe seen : Big = level[self];
action pick(x in Big) {{ level[self] := min(x + level[a2], {N - 1}); }}
option pick(x in Big);
reward r: sum(x in Big: if does(a1, pick(x)) then x * level[a2] else 0);
"""
# each write's chain reads a1's action and level[a2]: 301 x 300 rows, too many to tabulate, so
# the chain stays in the DAG for the evaluator and the kernel generator


def frames() -> int:
    f, n = sys._getframe(), 0
    while f is not None:
        n, f = n + 1, f.f_back
    return n


@pytest.fixture
def shallow_stack() -> Iterator[None]:
    """Python's recursion limit 250 frames above the caller's (the default is 1,000 in all)."""
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(frames() + 250)
    try:
        yield
    finally:
        sys.setrecursionlimit(old)


def run(args: list[object]) -> tuple[int, str]:
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def test_deep_fused_chains_check_on_a_shallow_stack(tmp_path: Path, shallow_stack: None) -> None:
    path = tmp_path / "deep.mdp"
    path.write_text(DEEP_DOMAIN, encoding="utf-8")
    code, output = run(["check", path])
    assert (code, output.strip()) == (0, "ok: deep (2 agents, 2 state variables)")


def _values(text: str) -> tuple[np.ndarray, np.ndarray, str]:
    engine = Engine(compile_program(load_text(text, "deep.mdp")))
    assert max(engine._graph.height) > N  # the chain is in the DAG, not tabulated away
    rng = np.random.default_rng(0)
    s = rng.integers(0, N, size=(400, 2))
    a = rng.integers(0, N, size=(400, 2))
    r = engine.reward(s, a)
    _, s_next, _ = engine.transition(s, a, Sampler(np.random.default_rng(1)))
    return r, s_next, source_code(engine)[0]


def test_deep_dag_values_and_kernel_are_those_of_recursion(monkeypatch: pytest.MonkeyPatch) -> None:
    """Bottom-up evaluation (numpy) and generation (the kernel's source) of the nodes above
    ``optimize.DEEP`` give what plain recursion gives, on a stack too shallow for recursion."""
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(frames() + 250)
    try:
        r, s_next, code = _values(DEEP_DOMAIN)
    finally:
        sys.setrecursionlimit(old)
    with monkeypatch.context() as m:
        m.setattr(optimize, "DEEP", 10**9)  # recursion only: needs the default stack
        r_rec, s_rec, code_rec = _values(DEEP_DOMAIN)
    assert np.array_equal(r, r_rec) and np.array_equal(s_next, s_rec)
    assert code == code_rec


@pytest.mark.slow
def test_domain_at_the_grounding_limits_checks(tmp_path: Path) -> None:
    """4 agents x 500 actions + 500 options (bench/limits.py times it): exit 0, not a
    RecursionError (exit 3) from the optimiser's rewrite of the fused chains."""
    sys.path.insert(0, str(ROOT / "bench"))
    from limits import limits_domain

    path = tmp_path / "limits.mdp"
    path.write_text(limits_domain(), encoding="utf-8")
    code, output = run(["check", path])
    assert (code, output.strip()) == (0, "ok: limits (4 agents, 4 state variables)")


# -- integer arithmetic: exact within 2^53, refused beyond it -------------------------------------
LEVEL = """domain d;
horizon 2;
agents a, b;
type L = 0..99999;
state level : L;
init level = 99999;
action wait;
option w { policy -> wait; stop when true; }
heuristic { else -> w; }
REWARD
"""
HINT = (
    "  = hint: arithmetic on whole numbers is exact (int64) and must stay within 2^53 for every value "
    "of the variables it reads; compute in floats instead (a float first: '1.0 * x * y'), or keep "
    "the operands smaller"
)


def test_integer_reward_over_2_53_is_refused_at_the_expression(tmp_path: Path) -> None:
    """It was 8.7e18 (99,999^4 wrapped around in int64) with exit 0."""
    path = tmp_path / "d.mdp"
    path.write_text(LEVEL.replace("REWARD", "reward r: level * level * level * level;"), encoding="utf-8")
    for command in (["check", path], ["simulate", path, "heuristic", "-n", "3"]):
        code, output = run(command)
        assert code == 1, output
        assert output.splitlines() == [
            f"{path}:10:11: error: this integer expression can reach 99,996,000,059,999,600,001 in "
            "magnitude, more than 2^53 (9,007,199,254,740,992)",
            " 10 | reward r: level * level * level * level;",
            "    |           ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^",
            HINT,
        ]


def test_the_float_form_computes_the_right_value(tmp_path: Path) -> None:
    path = tmp_path / "d.mdp"
    path.write_text(LEVEL.replace("REWARD", "reward r: 1.0 * level * level * level * level;"), "utf-8")
    code, output = run(["simulate", path, "heuristic", "-n", "3", "--exact"])
    assert code == 0, output
    assert f"exact value: {2 * 99999.0**4:.6f}" in output  # two steps of 9.9996e19


def test_integers_up_to_2_53_are_exact(tmp_path: Path) -> None:
    """The bound is sound, not a heuristic: 2^53 itself is accepted, and computed exactly
    (folded in Python integers at compile time, in int64 at run time)."""
    path = tmp_path / "d.mdp"
    reward = "reward r: min(max(level - 99997, 0), 2) * 4503599627370496;"  # 0..2 times 2^52
    path.write_text(LEVEL.replace("REWARD", reward), encoding="utf-8")
    code, output = run(["simulate", path, "heuristic", "-n", "3", "--exact"])
    assert code == 0, output
    assert f"exact value: {2 * 2.0**53:.6f}" in output
