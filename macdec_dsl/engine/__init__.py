"""The numeric engine: evaluates compiled IR with numpy over batches of states.

One implementation of the dynamics serves both uses: *sampling* (the simulator: one branch
drawn per row) and *exact expansion* (flat tensors and exact evaluation: every branch kept,
rows multiplied, weights carried). The difference is only the :class:`Brancher` passed in.

Write semantics (the documented meaning of several effects on one variable in one step): a
rule's write overrides agents' action writes; otherwise equal writes are fine and different
writes raise :class:`ConflictError`, as do two rules writing different values.

Evaluation. When an :class:`Engine` is built, :mod:`macdec_dsl.optimize` turns the model's IR
into one hash-consed DAG (folded, with small-support sub-expressions tabulated) and finds for
every effect a cheap *prefilter* that holds wherever the effect can apply. Each call evaluates a
distinct node at most once per set of rows (a memo keyed by node id). Exact expansion (any
brancher other than :class:`Sampler`) follows the documented algorithm step by step on the full
batch; with a :class:`Sampler` an effect is evaluated only on the rows of its prefilter (a
compressed row subset), branches and distributions are drawn only where they apply, writes are
kept sparse, and deterministic observations are written directly. States are int64 ``(rows,
variables)`` arrays, returned in Fortran order (a variable's column is contiguous); any layout
is accepted.

Modules: ``core`` (the :class:`Engine`), ``dag`` (evaluating the optimised DAG), ``compiled``
(the engine's form of effects, values and observations), ``branching`` (:class:`Sampler`,
:class:`Expander`), ``errors`` (runtime model errors); the plain IR evaluator is ``macdec_dsl.ir``'s.
"""

from __future__ import annotations

from ..ir import distribution, evaluate
from .branching import Brancher, Expander, Sampler
from .core import Engine
from .errors import ConflictError, ProbabilityError, RangeError, RuntimeModelError, describe_state

__all__ = [
    "Brancher",
    "ConflictError",
    "Engine",
    "Expander",
    "ProbabilityError",
    "RangeError",
    "RuntimeModelError",
    "Sampler",
    "describe_state",
    "distribution",
    "evaluate",
]
