"""Runtime errors that a legal run reaches, reported before anything is planned.

Some mistakes show only when the model runs: two effects writing different values to one
variable in one step (docs/language.md, "Conflicting writes"), a value written outside its
variable's domain (``level := level + 1`` at the top of ``0..3``), branch probabilities that
do not sum to 1 in some state. Whether they happen depends on which states and joint actions
are reachable, so this pass searches rather than proves. It runs episodes in which every agent
picks a random legal option whenever its option ends (seeded, so a domain always gets the same
verdict) and reports the first such error met. The episodes last the model's horizon, but at
least ``MIN_STEPS`` steps: the dynamics do not depend on the horizon, and ``solve`` and
``simulate`` may run longer ones; and at most ``MAX_STEPS`` (issue 20's budgets: a search
over a horizon of 100,000 took minutes, and the planners and the simulator report what it
misses).

Invariants: an error reported here is real, since its witness is a run of legal options. It
sits at the declaration of the effect that raised it (for a conflict, the one that wrote
second), and its hint gives the step, the state and the joint action (for a conflict, also
the other write). The search is bounded, so an error it does not meet may still be
reachable; the simulator and the planners then report it with the same witness, as they do
for errors with no declaration to point at (an observation's distribution). The pass runs
only on a model whose earlier checks found no error.
"""

from __future__ import annotations

import numpy as np

from ..engine import ConflictError, RangeError
from ..errors import DiagnosticSink
from ..lower import SourceMap
from ..model import CompiledModel
from ..planners.points import rollout
from ..simulate import SimulationError

EPISODES = 256
MIN_STEPS = 8
MAX_STEPS = 500


def check_reachable(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink, seed: int = 0) -> None:
    """Report (at most) one runtime error met in random legal episodes of ``model``."""
    steps = min(max(model.horizon, MIN_STEPS), MAX_STEPS) - 1
    try:
        rollout(model, steps, EPISODES, np.random.default_rng(seed), use_heuristic=False)
    except SimulationError as exc:
        _report(exc, source_map, sink)


def _report(exc: SimulationError, source_map: SourceMap, sink: DiagnosticSink) -> None:
    error = exc.error
    witness = (
        f"Legal option choices reach this at t={exc.t}, in state ({exc.state}) with actions ({exc.actions})."
    )
    if isinstance(error, ConflictError):
        first, second = error.writers
        other = source_map.effects.get(first)
        at = f" ({other.label()})" if other is not None else ""
        sink.error(
            error.detail,
            source_map.effects.get(second) or other,
            hint=f"the other write is {first}{at}. {witness} Make the two effects exclusive, or let a "
            "rule decide: a rule's write overrides the actions' writes",
        )
        return
    source = error.source
    span = source_map.effects.get(source) if source is not None else None
    if source is None or span is None:
        return  # nothing to point at: the simulator reports it with its witness
    advice = "; guard the effect, or bound the value (min, max)" if isinstance(error, RangeError) else ""
    hint = witness[0].lower() + witness[1:-1] + advice
    message = error.detail if source in error.detail else f"{error.detail} (in {source})"
    sink.error(message, span, hint=hint)
