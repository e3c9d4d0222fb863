"""How O-MBDP evaluates: exactly on the sparse kernel, or by Monte Carlo rollouts."""

from __future__ import annotations

from typing import Any

from ..kernel import Kernel, build_kernel
from ..memory import OverBudget, size_text
from ..model import CompiledModel
from .common import synchronous
from .settings import Settings


def choose_evaluation(
    model: CompiledModel, settings: Settings, budget: int
) -> tuple[Kernel | None, dict[str, Any]]:
    """Exact evaluation (the sparse kernel) when it fits the memory budget and the best
    responses it needs are affordable, else Monte Carlo.

    With options that last several steps, an exact best response enumerates the agent's
    candidate trees (every option x a kept tree per terminal observation); when that count
    (bounded with the trees a level keeps) passes ``candidate_limit`` and every agent has a
    heuristic, the staged Monte Carlo planner over the heuristic is chosen before the kernel
    is built. Returns the kernel (None for Monte Carlo) and the decision as stored in the
    policy's planner settings: ``{"mode", "reason", "budget"}`` (``kernel_bytes`` when exact)."""
    pairs = model.n_states * model.n_joint_actions
    decision: dict[str, Any] = {"budget": budget}
    if settings.flat_limit is not None and pairs > settings.flat_limit:
        reason = f"{pairs:,} (state, joint action) pairs, over the flat limit of {settings.flat_limit:,}"
        return None, {"mode": "monte-carlo", "reason": reason, **decision}
    heuristic = all(a.heuristic is not None for a in model.agents)
    if not synchronous(model) and heuristic and settings.stages is not None:
        kept = settings.max_trees + max(len(a.options) for a in model.agents)  # + the heuristic's trees
        count = max(sum(kept ** len(o.terminal) for o in a.options) for a in model.agents)
        if count > settings.candidate_limit:
            many = f"{count:,}" if count < 10**9 else f"about 10^{len(str(count)) - 1}"
            reason = (
                f"options last several steps and an exact best response would enumerate up to "
                f"{many} candidate trees per agent (limit {settings.candidate_limit:,}); "
                f"staged planning over the heuristic"
            )
            return None, {"mode": "monte-carlo", "reason": reason, **decision}
    try:
        kernel = build_kernel(model, budget // 2)
    except OverBudget as exc:
        reason = (
            f"{exc.what} needs at least {size_text(exc.needed)}, over half the memory budget of "
            f"{size_text(budget)}"
        )
        return None, {"mode": "monte-carlo", "reason": reason, **decision}
    reason = (
        f"{kernel.entries:,} kernel entries in {size_text(kernel.nbytes)}, "
        f"within the memory budget of {size_text(budget)}"
    )
    return kernel, {"mode": "exact", "reason": reason, "kernel_bytes": kernel.nbytes, **decision}
