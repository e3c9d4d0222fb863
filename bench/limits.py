"""Compile time of a generated domain at the grounding limits (issue 20, item 4).

    python bench/limits.py [RUNS]

The domain has 4 agents, each with MAX_AGENT_CHOICES (500) grounded actions (one action of
MAX_GROUNDINGS parameter combinations) and as many grounded options, MAX_TEAM_CHOICES (4,000)
in all: a1 and a2 run the actions as one-step options (``option pick(x in Big);``), a3 and a4
an option with a body per value (``policy -> pick(x);``), each action writes the agent's own
variable (``level[self] := x``), and a reward tests every grounding of every agent with
``does()``. It prints, best of RUNS (default 3):

* the whole ``check`` (``pipeline.check``: lowering, then the checks on the compiled model:
  constants, options, heuristics, and the reachable-error search, which builds the engine,
  whose optimiser works on each agent's fused 500-deep ``if`` chain);
* of it, the lowering of the domain to its compiled model (name resolution, grounding, option
  tables), and the time spent in the two lookups that were quadratic before
  (``Lowerer.primitive_action``: one per one-step option grounding; ``Lowerer.match_grounded``:
  one per ``does()``, option policy and ``after()`` pattern).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from macdec_dsl import check, lower, pipeline, runtime  # noqa: E402
from macdec_dsl.load import load_text  # noqa: E402
from macdec_dsl.symbols import MAX_AGENT_CHOICES, MAX_GROUNDINGS, MAX_TEAM_CHOICES  # noqa: E402

AGENTS = 4


def limits_domain(values: int = MAX_GROUNDINGS) -> str:
    """A domain of ``AGENTS`` agents with ``values`` grounded actions and options each."""
    agents = [f"a{i}" for i in range(1, AGENTS + 1)]
    does = " + ".join(f"sum(x in Big: if does({a}, pick(x)) then x else 0)" for a in agents)
    return "\n".join(
        [
            "domain limits;",
            "horizon 3;",
            f"agents {', '.join(agents)};",
            f"type Big = 0..{values - 1};",
            "state level[agents] : Big;",
            "init level = 0;",
            "observe seen : Big = level[self];",
            "action pick(x in Big) { level[self] := x; }",
            f"option pick(x in Big) for {agents[0]}, {agents[1]};",
            f"option go(x in Big) for {agents[2]}, {agents[3]} {{ policy -> pick(x); stop when seen == x; }}",
            f"reward picked: {does};",
            "",
        ]
    )


def timed(totals: dict[str, float], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - t0

    return wrapper


def main(argv: list[str]) -> int:
    runs = int(argv[1]) if len(argv) > 1 else 3
    text = limits_domain()
    loaded = load_text(text, "limits.mdp")
    totals: dict[str, float] = {}
    names = ("primitive_action", "match_grounded")
    originals = {name: getattr(lower.Lowerer, name) for name in names}
    originals["lower_program"] = check.lower_program  # what run_checks calls
    for name in names:
        setattr(lower.Lowerer, name, timed(totals, name, originals[name]))
    check.lower_program = timed(totals, "lower_program", originals["lower_program"])  # type: ignore[attr-defined]
    best = float("inf")
    best_parts: dict[str, float] = {}
    try:
        for _ in range(runs):
            totals.clear()
            runtime._by_hash.clear()  # every run builds its engine (runtimes are cached by model)
            runtime._by_id.clear()
            t0 = time.perf_counter()
            diagnostics = pipeline.check(loaded)
            elapsed = time.perf_counter() - t0
            if elapsed < best:
                best, best_parts = elapsed, dict(totals)
    finally:
        for name in names:
            setattr(lower.Lowerer, name, originals[name])
        check.lower_program = originals["lower_program"]  # type: ignore[attr-defined]
    errors = pipeline.errors_in(diagnostics)
    if errors or diagnostics:
        print(f"the generated domain does not check clean: {(errors or diagnostics)[0].message}")
        return 1
    choices = AGENTS * 2 * MAX_GROUNDINGS
    print(
        f"domain              {AGENTS} agents x {MAX_AGENT_CHOICES} actions + {MAX_AGENT_CHOICES} options "
        f"= {choices:,} choices (MAX_TEAM_CHOICES {MAX_TEAM_CHOICES:,})"
    )
    print(f"check               {best:.3f} s (best of {runs})")
    print(f"  lowering          {best_parts.get('lower_program', 0.0):.3f} s")
    for name in names:
        print(f"    {name:<16}  {best_parts.get(name, 0.0):.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
