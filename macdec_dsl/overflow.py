"""overflow: a value is reported only when it is a number (issue 20).

Rewards are float64. A reward expression over the state (``1e300 * level * level``) can
overflow to ``inf`` at run time (or ``inf - inf`` give NaN), and a discounted sum of large
finite rewards can overflow too. Every place that reports a value (``simulate``, exact
evaluation, ``solve``) checks it here and raises :class:`ValueOverflow` (exit 1) instead of
printing ``value: inf``: a step's non-finite reward names the reward term, the step, state and
actions, at the term's declaration when the model's domain file is at hand; a non-finite sum
says so.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from .engine.errors import describe_state
from .errors import Diagnostic, MacdecError
from .ir import evaluate
from .model import CompiledModel
from .span import Span

FLOAT_MAX = sys.float_info.max  # about 1.8e308
HINT = "scale the rewards down (or bound them with min and max): values are float64"


class ValueOverflow(MacdecError):
    """A reward or a value beyond the float range: not a number to report (not a reason to
    estimate by Monte Carlo instead of evaluating exactly). ``term``: the reward term, if one
    is to blame."""

    term: str | None = None


def check_step_rewards(model: CompiledModel, s: np.ndarray, a: np.ndarray, r: np.ndarray, t: int) -> None:
    """Raise :class:`ValueOverflow` if a reward of step ``t`` (rows ``s``, ``a``) is not finite."""
    bad = ~np.isfinite(r)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise reward_overflow(model, s[row], a[row], float(r[row]), t)


def check_value(value: float, what: str) -> float:
    """``value`` if it is finite, else :class:`ValueOverflow` naming ``what`` it is."""
    if math.isfinite(value):
        return value
    raise ValueOverflow(
        Diagnostic(
            f"the {what} is {value}: the discounted sum of the rewards is beyond the float range "
            f"(about {FLOAT_MAX:.1e})",
            hint=HINT,
        )
    )


def reward_overflow(
    model: CompiledModel, state: np.ndarray, actions: np.ndarray, value: float, t: int
) -> ValueOverflow:
    """The error for a non-finite reward ``value`` at step ``t`` in one state and joint action."""
    term = _overflowing_term(model, state, actions)
    acts = ", ".join(f"{ag.name}:{ag.actions[int(actions[i])]}" for i, ag in enumerate(model.agents))
    where = f"at t={t}, in state ({describe_state(model, state)}) with actions ({acts})"
    name = f"the reward '{term}'" if term is not None else "the sum of the reward terms"
    message = f"{name} is {value} {where}: beyond the float range (about {FLOAT_MAX:.1e})"
    error = ValueOverflow(Diagnostic(message, hint=HINT))
    error.term = term
    return located(error, model)


def located(error: ValueOverflow, model: CompiledModel) -> ValueOverflow:
    """``error`` at its reward term's declaration in the domain ``model`` was compiled from (a
    runtime is shared by byte-identical models, which may come from other files)."""
    if error.term is None:
        return error
    span, sources = _declaration(model, error.term)
    out = ValueOverflow(replace(error.diagnostics[0], span=span), sources)
    out.term = error.term
    return out


def _overflowing_term(model: CompiledModel, state: np.ndarray, actions: np.ndarray) -> str | None:
    """The first reward term that is not finite in this state and joint action (None: each is
    finite, their sum is not)."""
    env = {
        "s": np.asarray(state, dtype=np.int64)[None, :],
        "a": np.asarray(actions, dtype=np.int64)[None, :],
        "tables": {k: np.asarray(v) for k, v in (model.tables or {}).items()},
    }
    with np.errstate(all="ignore"):
        for term in model.rewards:
            if not np.isfinite(np.asarray(evaluate(term.value, env), dtype=float)).all():
                return term.name
    return None


def _declaration(model: CompiledModel, term: str) -> tuple[Span | None, dict[str, str]]:
    """The span of ``reward TERM`` in the domain the model was compiled from, read again (and
    the sources to show it), when that file is at hand."""
    from .load import load_file

    if not model.source.endswith(".mdp") or not Path(model.source).is_file():
        return None, {}
    try:
        loaded = load_file(model.source)
    except (MacdecError, OSError):
        return None, {}
    for item in loaded.program.items:
        name = getattr(item, "name", None)
        if item.kind == "reward" and name is not None and name.name == term:
            return name.span, loaded.sources
    return None, {}
