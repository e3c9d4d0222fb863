"""bounds: how large an integer expression can get, computed before any run (issue 20).

The engine (numpy, the compiled kernel, the exact evaluator) computes an expression over whole
numbers only (no float literal, no ``/``, no table lookup) in int64, which wraps around beyond
2^63 without a word: ``level * level * level * level`` over ``0..99999`` would be reported as
a value of 8.7e18 with exit 0. Every state variable has a finite range, so the largest
magnitude an integer expression can take is computable by interval arithmetic over the
domains of what it reads; the rule (``Lowerer.bounded`` for a domain, ``validate`` for a model
file) is that every integer sub-expression stays within :data:`MAX_INT` = 2^53
(``validate.MAX_CONST``: the largest number a model file holds, exact as a float and as an
int64, so an integer reward is also exact once summed in float64). Within it, no int64
operation of the engine can wrap. Float expressions are not bounded here: they overflow to
``inf``, which :mod:`macdec_dsl.overflow` reports at run time.

The analysis is sound, not exact (``x - x`` over ``0..9`` is bounded by 9 in magnitude, not 0)
and iterative (no recursion, whatever the depth of the IR).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

MAX_INT = 2**53

Interval = tuple[float, float, bool]
"""(lo, hi, integer): the values lie in [lo, hi]; ``integer``: computed in int64 (or bool)."""

UNKNOWN: Interval = (-math.inf, math.inf, False)
TRUTH: Interval = (0, 1, True)
BOOLEAN = frozenset(["==", "!=", "<", "<=", ">", ">=", "and", "or", "not", "a", "after", "first"])

Leaf = Callable[[list[Any]], Interval]


def _mul(x: float, y: float) -> float:
    return 0 if x == 0 or y == 0 else x * y  # no inf * 0 = nan


def combine(op: str, kids: list[Interval]) -> Interval:
    """The interval of ``[op, ...]`` over its operands' intervals."""
    if op in BOOLEAN:
        return TRUTH
    if op == "neg":
        lo, hi, i = kids[0]
        return -hi, -lo, i
    if op == "int":
        lo, hi, i = kids[0]
        if i or not (math.isfinite(lo) and math.isfinite(hi)):
            return lo, hi, True  # (a float beyond the int64 range: unbounded, so refused)
        return math.trunc(lo), math.trunc(hi), True
    if op == "if":
        (_, _, _), (alo, ahi, ai), (blo, bhi, bi) = kids
        return min(alo, blo), max(ahi, bhi), ai and bi
    if len(kids) != 2:
        return UNKNOWN
    (alo, ahi, ai), (blo, bhi, bi) = kids
    integer = ai and bi
    if op == "+":
        return alo + blo, ahi + bhi, integer
    if op == "-":
        return alo - bhi, ahi - blo, integer
    if op == "*":
        c = [_mul(alo, blo), _mul(alo, bhi), _mul(ahi, blo), _mul(ahi, bhi)]
        return min(c), max(c), integer
    if op == "min":
        return min(alo, blo), min(ahi, bhi), integer
    if op == "max":
        return max(alo, blo), max(ahi, bhi), integer
    if op == "/":
        if blo <= 0 <= bhi or not all(map(math.isfinite, (alo, ahi, blo, bhi))):
            return UNKNOWN
        c = [alo / blo, alo / bhi, ahi / blo, ahi / bhi]
        return min(c), max(c), False
    return UNKNOWN


def constant(x: Any) -> Interval:
    if type(x) is bool:
        return int(x), int(x), True
    if type(x) is int:
        return x, x, True
    if type(x) is float and not math.isnan(x):
        return x, x, False
    return UNKNOWN


def magnitude(iv: Interval) -> float:
    return max(abs(iv[0]), abs(iv[1]))


def too_large(iv: Interval) -> bool:
    """An integer interval reaching beyond :data:`MAX_INT` in magnitude."""
    return iv[2] and magnitude(iv) > MAX_INT


class Bounds:
    """Intervals of IR nodes (memoised by node: each node is computed once, however many
    expressions share it). ``leaf`` gives the interval of a node that reads the state, an
    action or an observation (``s``, ``n``, ``g``, ``aidx``, ``o``); a ``tab`` lookup is a float
    (the engine holds tables as float64)."""

    def __init__(self, leaf: Leaf) -> None:
        self.leaf = leaf
        self._memo: dict[int, tuple[Any, Interval]] = {}  # id(node) -> (node kept alive, interval)

    def known(self, ir: Any) -> Interval | None:
        hit = self._memo.get(id(ir))
        return None if hit is None or hit[0] is not ir else hit[1]

    def remember(self, ir: Any, iv: Interval) -> None:
        self._memo[id(ir)] = (ir, iv)

    def first_too_large(self, root: Any) -> tuple[Any, Interval] | None:
        """The first node of ``root`` (children before parents) that is an integer expression
        able to reach beyond :data:`MAX_INT` in magnitude, and its interval; None if none is."""
        stack: list[tuple[Any, bool]] = [(root, False)]
        while stack:
            node, ready = stack.pop()
            if self.known(node) is not None:
                continue
            if not isinstance(node, list) or not node or not isinstance(node[0], str):
                self.remember(node, UNKNOWN)
                continue
            op = node[0]
            kids = _kids(node)
            if not ready and kids:
                stack.append((node, True))
                stack.extend((k, False) for k in reversed(kids) if self.known(k) is None)
                continue
            if op == "c":
                iv = constant(node[1]) if len(node) == 2 else UNKNOWN
            elif op in ("s", "n", "g", "aidx", "o"):
                iv = self.leaf(node)
            elif op == "tab":
                iv = UNKNOWN
            else:
                got = [g if (g := self.known(k)) is not None else UNKNOWN for k in kids]
                try:
                    iv = combine(op, got)
                except OverflowError:  # a float bound beyond the float range
                    iv = (-math.inf, math.inf, all(g[2] for g in got))
            self.remember(node, iv)
            if too_large(iv):
                return node, iv
        return None

    def interval(self, ir: Any) -> Interval:
        self.first_too_large(ir)
        iv = self.known(ir)
        return UNKNOWN if iv is None else iv


def _kids(node: list[Any]) -> list[Any]:
    """The sub-expressions of an IR node (a gather's position and a lookup's indices are
    computed too, though they only select the node's value)."""
    op = node[0]
    if op in ("c", "s", "n", "a", "aidx", "o", "after", "first"):
        return []
    if op == "g":
        return node[2:3] if len(node) > 2 and isinstance(node[2], list) else []
    if op == "tab":
        idx = node[2] if len(node) > 2 and isinstance(node[2], list) else []
        return [k for k in idx if isinstance(k, list)]
    return [k for k in node[1:] if isinstance(k, list)]


def reach(iv: Interval) -> str:
    """What an interval too large for :data:`MAX_INT` reaches, for a message."""
    m = magnitude(iv)
    if not math.isfinite(m):
        return "can take any value"
    if iv[0] == iv[1]:
        return f"is {int(iv[0]):,}"
    return f"can reach {int(m):,} in magnitude"
