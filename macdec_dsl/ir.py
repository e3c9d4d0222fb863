"""The expression IR of the compiled model: JSON lists, evaluated with numpy (never ``eval``).

Every node is a list ``[op, *args]``. Quantifiers are unrolled and parameters grounded at
compile time, so agents and action sets in the IR are concrete indices.

Values (each evaluates to a numpy array broadcastable to the batch):

    ["c", x]                  constant (number or bool)
    ["s", v] / ["n", v]       stored index of state variable v in the pre-state s / next state s'
    ["g", [v...], pos, "s"|"n"]  gather: variable vs[pos] (dynamic family index)
    ["a", agent, [ids]]       bool: agent's current primitive action is one of ids
    ["aidx", agent]           agent's current primitive action index
    ["o", k]                  the agent's observation variable k (option / heuristic tables)
    ["after", [ids]]          heuristic: the option that just terminated is one of ids
    ["first"]                 heuristic: true at t = 0
    [op, x, y]                op in + - * / == != < <= > >= and or min max
    ["neg", x] ["not", x] ["int", x]   (int: bool -> 0/1)
    ["if", c, x, y]
    ["tab", name, [irs]]      lookup in model.tables[name] at integer indices

Distributions (the value of a write, of an observation case, nothing else):

    ["dist", [[value, prob], ...]]   value and prob are value IR; equal values add up
    ["uniform"]                      uniform over the target's domain
    ["dtab", name, [irs]]            row of model.tables[name]: probabilities over the domain
"""

from __future__ import annotations

from typing import Any

BINARY = frozenset(["+", "-", "*", "/", "==", "!=", "<", "<=", ">", ">=", "and", "or", "min", "max"])
UNARY = frozenset(["neg", "not", "int"])
DIST_OPS = frozenset(["dist", "uniform", "dtab"])


def is_dist(node: Any) -> bool:
    return isinstance(node, list) and bool(node) and node[0] in DIST_OPS


def const(x: Any) -> list[Any]:
    return ["c", x]


def is_const(node: Any) -> bool:
    return isinstance(node, list) and len(node) == 2 and node[0] == "c"
