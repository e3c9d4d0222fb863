"""check: every static check of a domain, as separate passes that collect all diagnostics.

Passes, in order (each runs even when an earlier one found errors, as far as it can):

1. ``declare`` (symbols.py): duplicates, unknown types and sets, missing agents.
2. ``lower`` (lower.py): names (undefined, with "did you mean"), types, constants, write
   targets, distributions whose constant probabilities do not sum to 1, initial values.
   ``constants`` (constants.py): numbers the compiled model holds are ones a model file
   may hold (at most 2^53 in magnitude; the compiler folds constants up to about 1.8e308).
3. ``options`` (options.py): options legal under no observation, options that can never
   terminate, options whose policy is undefined for an observation where they may run.
   A warning (not an error) for an option that can start where its stop condition can
   never become true along its own policy (``check_stuck_options``, a static rule).
4. ``heuristic`` (options.py): the hand-coded heuristic picks no option or an illegal one
   (at the start or after an option it can pick).
5. ``reachable`` (reachable.py): runtime errors a run of legal options reaches (write
   conflicts, values outside their domain, probabilities not summing to 1), found by a
   seeded search; only on a model without errors.

A pass never stops at the first problem, and a later pass skips what an earlier pass
already rejected (an option whose conditions did not type-check is not checked for
termination), so each mistake is reported once, where it is.
"""

from __future__ import annotations

from ..errors import Diagnostic, DiagnosticSink, sorted_diagnostics
from ..load import Loaded
from ..lower import lower_program
from ..model import CompiledModel
from .constants import check_constants
from .options import check_heuristics, check_options, check_stuck_options
from .reachable import check_reachable


def run_checks(loaded: Loaded) -> list[Diagnostic]:
    """All diagnostics for a loaded program, sorted by position, each reported once."""
    return check_and_lower(loaded)[0]


def check_and_lower(loaded: Loaded) -> tuple[list[Diagnostic], CompiledModel | None]:
    """:func:`run_checks`, and the compiled model the checks lowered when none of them found
    an error (None otherwise): compiling after checking reuses it instead of lowering the
    program a second time. The passes only read the model."""
    sink = DiagnosticSink(dict(loaded.sources))
    result = lower_program(loaded, sink)
    if result is not None:
        model, source_map = result
        check_constants(loaded, model, source_map, sink)
        check_options(model, source_map, sink)
        check_stuck_options(model, source_map, sink)
        check_heuristics(model, source_map, sink)
        if not sink.errors:
            check_reachable(model, source_map, sink)
    unique = list(dict.fromkeys(sink.items))
    compiled = result[0] if result is not None and not sink.errors else None
    return sorted_diagnostics(unique), compiled
