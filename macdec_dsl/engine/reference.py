"""The reference evaluator: value and distribution IR evaluated directly with numpy, node by
node, on a plain environment (the flat-tensor builder and the tests use it; the engine
evaluates the optimised DAG of :mod:`.dag` instead)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..optimize import BIN
from .errors import ProbabilityError, RangeError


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
