"""Write conflicts that a legal policy reaches, reported before anything is planned.

Two effects writing different values to one variable in one step are an error
(docs/language.md, "Conflicting writes"). Whether they ever do depends on which states and
joint actions are reachable, so the check is a search rather than a proof from the text: it
runs episodes in which every agent picks a random legal option whenever its option ends
(seeded, so a domain always gets the same verdict) and reports the first conflict met. The
episodes last the model's horizon but at least ``MIN_STEPS`` steps, since the dynamics do
not depend on the horizon and `solve` and `simulate` may run longer ones.

Invariants: a conflict reported here is real, since its witness is a run of a legal policy.
The diagnostic sits at the declaration of the effect that wrote second, and its hint names
the other effect, the step, the state and the joint action. The search is bounded, so a
conflict it does not meet may still be reachable; the simulator and the planners then report
it with the same witness. Other runtime errors (a value outside its domain, probabilities
not summing to 1) are left to them too, since they have no declaration to point at. The pass
runs only on a model whose earlier checks found no error.
"""

from __future__ import annotations

import numpy as np

from ..engine import ConflictError
from ..errors import DiagnosticSink
from ..lower import SourceMap
from ..model import CompiledModel
from ..planners.points import rollout
from ..simulate import SimulationError

EPISODES = 256
MIN_STEPS = 8


def check_conflicts(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink, seed: int = 0) -> None:
    """Report (at most) one write conflict met in random legal episodes of ``model``."""
    steps = max(model.horizon, MIN_STEPS) - 1
    try:
        rollout(model, steps, EPISODES, np.random.default_rng(seed), use_heuristic=False)
    except SimulationError as exc:
        if isinstance(exc.error, ConflictError):
            _report(exc, exc.error, source_map, sink)


def _report(exc: SimulationError, error: ConflictError, source_map: SourceMap, sink: DiagnosticSink) -> None:
    first, second = error.writers
    other = source_map.effects.get(first)
    at = f" ({other.label()})" if other is not None else ""
    sink.error(
        error.detail,
        source_map.effects.get(second) or other,
        hint=f"the other write is {first}{at}. Legal option choices reach this at t={exc.t}, in state "
        f"({exc.state}) with actions ({exc.actions}). Make the two effects exclusive, or let a rule "
        "decide: a rule's write overrides the actions' writes",
    )
