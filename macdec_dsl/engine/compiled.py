"""The engine's compiled form of a model's effects, values and observations, and the small
helpers its sampled and exact steps share."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .dag import Ctx
from .errors import RuntimeModelError

if TYPE_CHECKING:
    from .core import Engine


@dataclass
class CValue:
    """A compiled value IR ('val') or distribution IR ('dist', 'uniform', 'dtab')."""

    kind: str
    node: int = -1
    entries: list[tuple[int, int]] = field(default_factory=list)
    table: str = ""
    idx: list[int] = field(default_factory=list)
    # 'dist' over constants (checked once): cumulative probabilities over the domain, or the
    # error it raises on any row where it applies
    cum: np.ndarray | None = None
    error: RuntimeModelError | None = None
    in_range: bool = False  # 'val' whose every possible value lies in the domain


@dataclass
class CWrite:
    var: int
    value: CValue


@dataclass
class CBranch:
    prob: int
    writes: list[CWrite]


@dataclass
class CClause:
    guard: int | None
    branches: list[CBranch]
    probs: np.ndarray | None = None  # constant branch probabilities
    probs_sum: float = 1.0


@dataclass
class CSource:
    agent: int
    action: int
    priority: int
    label: str
    clauses: list[CClause]
    atom: int | None
    levels: list[int]  # prefilter: conjunction of these nodes, evaluated level by level
    rest: int | None
    n_shared: int = 0  # how many leading levels other sources share
    pre: int | None = None  # the whole prefilter as one node (exact path)
    tail: int | None = None  # conjunction of the other levels and ``rest`` (single clause)
    actions: frozenset[int] = frozenset()  # the agent's actions this source stands for
    labels: dict[int, str] | None = None  # fused sources: label per action


@dataclass
class CObs:
    members: list[tuple[int, int]]
    dims: list[int]
    size: int
    slots: list[int]
    cases: list[tuple[int | None, CValue]]
    initial: CValue | None
    default: int | None = None  # value of a final 'else' case with a constant, in-range value


@dataclass
class Work:
    """Exact expansion: the full batch, its recorded writes (dense masks) and a memo context.

    A write is kept in the rows of the batch it was recorded on (with that batch's
    generation: how many expansions came before it); :meth:`current_writes` maps them all to
    the final rows at once. (Re-indexing every write at every expansion was quadratic in the
    clauses: 38 of 55 s of an imported Grid3x3corners' tensors.)"""

    s: np.ndarray
    a: np.ndarray
    weight: np.ndarray
    parent: np.ndarray
    ctx: Ctx
    writes: list[tuple[int, np.ndarray, np.ndarray, int, str, int]] = field(default_factory=list)
    lineage: list[np.ndarray] = field(default_factory=list)  # per expansion: its parent rows

    def expand(self, engine: Engine, parent: np.ndarray, prob: np.ndarray) -> None:
        self.s = np.asfortranarray(self.s[parent])
        self.a = self.a[parent]
        self.weight = self.weight[parent] * prob
        self.parent = self.parent[parent]
        self.lineage.append(parent)
        self.ctx = engine._full_ctx(self.s, self.a)

    def record(self, var: int, vals: np.ndarray, mask: np.ndarray, priority: int, label: str) -> None:
        """A write on the current rows."""
        self.writes.append((var, vals, mask, priority, label, len(self.lineage)))

    def current_writes(self) -> list[tuple[int, np.ndarray, np.ndarray, int, str]]:
        """Every write, in the order recorded, on the final rows."""
        out: list[tuple[int, np.ndarray, np.ndarray, int, str] | None] = [None] * len(self.writes)
        by_generation = sorted(range(len(self.writes)), key=lambda k: -self.writes[k][5])
        index: np.ndarray | None = None  # final rows -> rows of generation ``at``
        at = len(self.lineage)
        for k in by_generation:
            var, vals, mask, priority, label, g = self.writes[k]
            while at > g:
                at -= 1
                index = self.lineage[at] if index is None else self.lineage[at][index]
            out[k] = (
                (var, vals, mask, priority, label)
                if index is None
                else (var, vals[index], mask[index], priority, label)
            )
        return [w for w in out if w is not None]


MISSING: Any = object()
SHARED_ROWS = 2048
HOIST_USES = 3


def row_label(label: Any, a1: np.ndarray, row: int) -> str:
    """The label of a write: a string, or a fused source (labelled by the row's action)."""
    if isinstance(label, str):
        return label
    assert label.labels is not None
    return label.labels.get(int(a1[label.agent][row]) - 1, label.label)


def source_label(src: Any, ctx: Any, local: int) -> str:
    if src.labels is None:
        return src.label
    root = ctx
    while root.parent is not None:
        root = root.parent
    return row_label(src, root.a1, ctx.global_row(local))


def rows_disjoint(items: list[Any], n: int) -> bool:
    """Do the writes (rows, ...) touch pairwise different rows? (checked only when few rows)"""
    if len(items) < 2:
        return True
    if any(it[0] is None for it in items):
        return False
    total = sum(it[0].size for it in items)
    if total > n // 4:
        return False
    both = np.concatenate([it[0] for it in items])
    both.sort()
    return not (both[1:] == both[:-1]).any()


def scatter(col: np.ndarray, rows: np.ndarray | None, vals: np.ndarray) -> None:
    if rows is None:
        col[:] = vals
    else:
        col[rows] = vals


def draw(cum: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index drawn from cumulative probabilities ``cum`` (k,) for uniforms ``u`` in [0, 1)."""
    k = cum.shape[0]
    if k == 2:
        return (u * cum[1] >= cum[0]).astype(np.int64)
    idx = ((u * cum[-1])[:, None] >= cum).sum(axis=1)
    return np.minimum(idx, k - 1)


def draw_rows(probs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Per-row draw from a (rows x k) probability matrix, as :meth:`Sampler.choose`."""
    cum = np.cumsum(probs, axis=1)
    x = u * cum[:, -1]
    idx = (x[:, None] >= cum).sum(axis=1)
    return np.minimum(idx, probs.shape[1] - 1)
