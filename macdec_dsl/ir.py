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

This module is the IR's one home: its vocabulary and constructors, the numpy meaning of every
operator (``BIN``), and the reference semantics (:func:`evaluate`, :func:`distribution`),
evaluated node by node on a plain environment. The lowerer folds constants with it, the
flat-tensor builder and the tests evaluate with it, and the engine's optimised DAG
(engine/dag.py, optimize.py) applies the same operator table; it imports nothing but numpy
and the base errors.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import ProbabilityError, RangeError

BINARY = frozenset(["+", "-", "*", "/", "==", "!=", "<", "<=", ">", ">=", "and", "or", "min", "max"])
UNARY = frozenset(["neg", "not", "int"])
DIST_OPS = frozenset(["dist", "uniform", "dtab"])


def is_dist(node: Any) -> bool:
    return isinstance(node, list) and bool(node) and node[0] in DIST_OPS


def const(x: Any) -> list[Any]:
    return ["c", x]


def is_const(node: Any) -> bool:
    return isinstance(node, list) and len(node) == 2 and node[0] == "c"


# the numpy meaning of each binary operator
BIN = {
    "+": np.add,
    "-": np.subtract,
    "*": np.multiply,
    "/": np.true_divide,
    "==": np.equal,
    "!=": np.not_equal,
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "and": np.logical_and,
    "or": np.logical_or,
    "min": np.minimum,
    "max": np.maximum,
}


def evaluate(ir: Any, env: dict[str, Any]) -> Any:
    """Evaluate value IR; ``env`` has s, n (B x V), a (B x agents), obs, last, first, tables."""
    op = ir[0]
    if op == "c":
        return np.asarray(ir[1])
    if op == "s":
        return env["s"][:, ir[1]]
    if op == "n":
        return env["n"][:, ir[1]]
    if op == "a":
        col = env["a"][:, ir[1]]
        ids = ir[2]
        if len(ids) == 1:
            return col == ids[0]
        return np.isin(col, ids)
    if op == "aidx":
        return env["a"][:, ir[1]]
    if op == "o":
        return env["obs"][:, ir[1]]
    if op == "after":
        return np.isin(env["last"], ir[1])
    if op == "first":
        return env["first"]
    if op in BIN:
        return BIN[op](evaluate(ir[1], env), evaluate(ir[2], env))
    if op == "not":
        return np.logical_not(evaluate(ir[1], env))
    if op == "neg":
        return np.negative(evaluate(ir[1], env))
    if op == "int":
        return np.asarray(evaluate(ir[1], env)).astype(np.int64)
    if op == "if":
        return np.where(evaluate(ir[1], env), evaluate(ir[2], env), evaluate(ir[3], env))
    if op == "g":
        source = env["s" if ir[3] == "s" else "n"]
        pos = np.asarray(evaluate(ir[2], env)).astype(np.int64)
        cols = source[:, ir[1]]
        return np.take_along_axis(cols, np.broadcast_to(pos, (cols.shape[0],))[:, None], axis=1)[:, 0]
    if op == "tab":
        tab = env["tables"][ir[1]]
        idx = tuple(np.asarray(evaluate(i, env)).astype(np.int64) for i in ir[2])
        return tab[idx]
    raise ValueError(f"unknown IR op {op!r}")


def distribution(
    ir: Any, env: dict[str, Any], rows: int, size: int, active: np.ndarray | None = None
) -> np.ndarray:
    """Probability matrix (rows x size) of a value or distribution IR.

    Values are range-checked only on ``active`` rows (default: all); other rows, where the
    expression does not apply, get a harmless placeholder."""
    op = ir[0]
    if op == "uniform":
        return np.full((rows, size), 1.0 / size)
    if op == "dtab":
        tab = env["tables"][ir[1]]
        idx = tuple(np.asarray(evaluate(i, env)).astype(np.int64) for i in ir[2])
        return np.broadcast_to(tab[idx], (rows, size)).astype(float)
    out = np.zeros((rows, size))
    r = np.arange(rows)
    if op == "dist":
        for key, prob in ir[1]:
            k = np.broadcast_to(np.asarray(evaluate(key, env)).astype(np.int64), (rows,))
            p = np.broadcast_to(np.asarray(evaluate(prob, env), dtype=float), (rows,))
            k = check_range(k, size, active)
            np.add.at(out, (r, k), p)
        bad = np.abs(out.sum(axis=1) - 1.0) > 1e-9
        if active is not None:
            bad &= active
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ProbabilityError(f"a distribution's probabilities sum to {out[row].sum():g}, not 1", row)
        return out
    k = np.broadcast_to(np.asarray(evaluate(ir, env)).astype(np.int64), (rows,))
    k = check_range(k, size, active)
    out[r, k] = 1.0
    return out


def check_range(k: np.ndarray, size: int, active: np.ndarray | None) -> np.ndarray:
    bad = (k < 0) | (k >= size)
    if active is not None:
        bad = bad & active
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise RangeError(f"a value {int(k[row])} is outside its variable's domain", row, int(k[row]))
    return np.clip(k, 0, size - 1)
