"""IR optimisation passes, applied when an :class:`~macdec_dsl.engine.Engine` is built.

The saved model is never changed: these passes turn its expression IR (JSON trees, see
:mod:`macdec_dsl.ir`) into a private, hash-consed DAG that the engine evaluates once per distinct
node per call (common sub-expressions shared across all effects, observations and rewards).

Every pass preserves the value *and the numpy dtype* of each node on every row:

* **hash-consing**: structurally equal sub-trees become one node (constants keyed by dtype
  and bytes, so ``1``, ``1.0`` and ``true`` stay distinct);
* **folding**: operators over constants are evaluated once, with the engine's own numpy
  operations; ``x == x`` (``<=``, ``>=``) on non-float x is ``true``, ``x != x`` (``<``, ``>``)
  ``false``; ``and``/``or`` with a constant operand and ``not not x`` simplify when x is
  boolean; ``if`` with a constant condition picks its branch when that keeps the dtype; a gather
  with a constant position reads the variable directly. ``["n", v]`` reads the same array as
  ``["s", v]`` wherever the engine evaluates IR, so both become one leaf;
* **tabulation**: a sub-expression that depends on few small inputs (state variables, action
  columns) whose domain product is small is replaced by a lookup table built by evaluating it
  once on every input combination, when that is cheaper than evaluating it (cost model below);
  the table index is a mixed-radix key over the inputs (keys share prefixes);
* **prefilters** (:func:`prefilter`): for an effect, a cheap boolean node that holds on every
  row where the effect can apply: its action atom, the cheap conjuncts of its guard, and an
  action-only necessary condition found by interval abstract interpretation of the guard over
  all joint actions of the agents it mentions (state variables range over their domains).

Actions are read as ``a1 = a + 1`` (so the "no action" value -1 of t = 0 is index 0 of a table).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .ir import BIN

CMP = frozenset(["==", "!=", "<", "<=", ">", ">="])
ARITH = frozenset(["+", "-", "*", "/", "min", "max"])
LEAVES = frozenset(["s", "a1"])

# cost of one node per row, in units of about 1 microsecond per 10,000 rows (measured on
# int64 / bool arrays); only the ratios matter
COST = {
    "==": 2,
    "!=": 2,
    "<": 2,
    "<=": 2,
    ">": 2,
    ">=": 2,
    "and": 1.5,
    "or": 1.5,
    "not": 1,
    "int": 2,
    "+": 4,
    "-": 4,
    "*": 4,
    "/": 6,
    "min": 4,
    "max": 4,
    "neg": 2,
    "if": 15,
    "g": 30,
    "tab": 12,
    "lut": 8,
    "mad": 7,
    "s": 0,
    "a1": 0,
    "c": 0,
    "bad": 0,
}
OVERHEAD = 6  # fixed cost of evaluating one node (interpreter and numpy call), same units
TAB_LIMIT = 1 << 14  # largest lookup table built by tabulation
DEEP = 64  # a node this high is evaluated (and compiled) after its sub-DAG, bottom up (:func:`below`)
ACTION_LIMIT = 4096  # largest joint-action enumeration for abstract interpretation

INT64 = np.dtype(np.int64)
BOOL = np.dtype(bool)
FLOAT = np.dtype(float)


class UnsupportedOp(Exception):
    pass


def apply_op(op: str, arg: Any, vals: list[Any], tables: dict[str, np.ndarray]) -> Any:
    """The numpy meaning of one non-leaf node, given its children's values (as the engine has it)."""
    if op in BIN:
        return BIN[op](vals[0], vals[1])
    if op == "not":
        return np.logical_not(vals[0])
    if op == "neg":
        return np.negative(vals[0])
    if op == "int":
        return np.asarray(vals[0]).astype(np.int64)
    if op == "if":
        return np.where(vals[0], vals[1], vals[2])
    if op == "tab":
        idx = tuple(np.asarray(v).astype(np.int64) for v in vals)
        return tables[arg][idx]
    raise UnsupportedOp(op)


def _dummy(dt: np.dtype) -> np.ndarray:
    return np.ones(1, dtype=dt)


class Graph:
    """Hash-consed expression DAG. Node ``k`` is ``nodes[k] = (op, arg, kids)``; kids < k."""

    def __init__(self, sizes: list[int], n_actions: list[int], tables: dict[str, np.ndarray]) -> None:
        self.sizes = list(sizes)
        self.n_actions = list(n_actions)
        self.tables = tables
        self.nodes: list[tuple[str, Any, tuple[int, ...]]] = []
        self.dtypes: list[np.dtype | None] = []
        self.support: list[frozenset[tuple[str, int]]] = []
        self.height: list[int] = []  # longest path to a leaf (a leaf: 0)
        self.luts: list[np.ndarray] = []
        self._index: dict[Any, int] = {}
        self._lut_index: dict[Any, int] = {}
        self._cost: dict[int, float] = {}

    # ------------------------------------------------------------------ construction
    def const(self, value: Any) -> int:
        v = np.asarray(value) if not isinstance(value, np.generic) else value
        key = ("c", v.dtype.str, v.tobytes())
        nid = self._index.get(key)
        if nid is None:
            nid = self._new(key, "c", v, (), v.dtype, frozenset())
        return nid

    def is_const(self, nid: int) -> bool:
        return self.nodes[nid][0] == "c"

    def value(self, nid: int) -> Any:
        return self.nodes[nid][1]

    def _new(
        self,
        key: Any,
        op: str,
        arg: Any,
        kids: tuple[int, ...],
        dtype: np.dtype | None,
        support: frozenset[tuple[str, int]],
    ) -> int:
        nid = len(self.nodes)
        self.nodes.append((op, arg, kids))
        self.dtypes.append(dtype)
        self.support.append(support)
        self.height.append(1 + max(self.height[k] for k in kids) if kids else 0)
        self._index[key] = nid
        return nid

    def lookup(self, op: str, arg: Any, kids: tuple[int, ...]) -> int | None:
        """The node (op, arg, kids) if it exists (no simplification, nothing created)."""
        return self._index.get((op, _hashable(arg), tuple(kids)))

    def key_cost(self, leaves: list[tuple[str, int]]) -> float:
        """Cost of the mixed-radix key over ``leaves`` not already paid by an existing node."""
        cost = 0.0
        cur = self.lookup(leaves[0][0] if leaves[0][0] == "s" else "a1", leaves[0][1], ())
        for leaf in leaves[1:]:
            nxt = None
            if cur is not None:
                lf = self.lookup("s" if leaf[0] == "s" else "a1", leaf[1], ())
                nxt = None if lf is None else self.lookup("mad", self.domain(leaf), (cur, lf))
            if nxt is None:
                cost += COST["mad"] + 2 * OVERHEAD
            cur = nxt
        return cost

    def lut(self, table: np.ndarray, key: int) -> int:
        table = np.ascontiguousarray(table)
        tkey = (table.dtype.str, table.shape, table.tobytes())
        t = self._lut_index.get(tkey)
        if t is None:
            t = len(self.luts)
            self.luts.append(table)
            self._lut_index[tkey] = t
        return self.add("lut", t, (key,))

    def add(self, op: str, arg: Any = None, kids: tuple[int, ...] = ()) -> int:
        kids = tuple(kids)
        simple = self._simplify(op, arg, kids)
        if simple is not None:
            return simple
        key = (op, _hashable(arg), kids)
        nid = self._index.get(key)
        if nid is not None:
            return nid
        dtype = self._infer_dtype(op, arg, kids)
        support: frozenset[tuple[str, int]]
        if op == "s":
            support = frozenset([("s", arg)])
        elif op == "a1":
            support = frozenset([("a", arg)])
        elif op == "g":
            support = frozenset([("s", v) for v in arg]).union(*(self.support[k] for k in kids))
        else:
            support = frozenset().union(*(self.support[k] for k in kids)) if kids else frozenset()
        return self._new(key, op, arg, kids, dtype, support)

    def _infer_dtype(self, op: str, arg: Any, kids: tuple[int, ...]) -> np.dtype | None:
        if op in ("s", "a1", "mad", "g", "int"):
            return INT64
        if op in CMP or op in ("and", "or", "not"):
            return BOOL
        if op == "tab":
            return self.tables[arg].dtype
        if op == "lut":
            return self.luts[arg].dtype
        maybe = [self.dtypes[k] for k in kids]
        if any(d is None for d in maybe):
            return None
        kd = [d for d in maybe if d is not None]
        try:
            if op in ARITH:
                return BIN[op](_dummy(kd[0]), _dummy(kd[1])).dtype
            if op == "neg":
                return np.negative(_dummy(kd[0])).dtype
            if op == "if":
                return np.where(_dummy(BOOL), _dummy(kd[1]), _dummy(kd[2])).dtype
        except Exception:  # noqa: BLE001 - optimising is optional: on any failure keep the plain expression
            return None
        return None

    def _is_bool(self, nid: int) -> bool:
        return self.dtypes[nid] == BOOL

    def _simplify(self, op: str, arg: Any, kids: tuple[int, ...]) -> int | None:
        if op in LEAVES or op in ("lut", "mad", "bad"):
            return None
        if op == "g":
            (pos,) = kids
            if self.is_const(pos):
                p = int(np.asarray(self.value(pos)).astype(np.int64))
                if 0 <= p < len(arg):
                    return self.add("s", arg[p])
            return None
        if kids and all(self.is_const(k) for k in kids):
            try:
                with np.errstate(all="ignore"):
                    v = apply_op(op, arg, [self.value(k) for k in kids], self.tables)
            except Exception:  # noqa: BLE001 - optimising is optional: on any failure keep the plain expression
                return None
            if isinstance(v, np.ndarray) and v.ndim > 0:
                return None
            return self.const(v)
        if op in CMP and kids[0] == kids[1]:
            dt = self.dtypes[kids[0]]
            if dt is not None and dt.kind in "biu":
                return self.const(np.bool_(op in ("==", "<=", ">=")))
            return None
        if op in ("and", "or"):
            x, y = kids
            for c, other in ((x, y), (y, x)):
                if self.is_const(c):
                    truth = bool(np.asarray(self.value(c)))
                    if op == "and" and not truth:
                        return self.const(np.False_)
                    if op == "or" and truth:
                        return self.const(np.True_)
                    if self._is_bool(other):
                        return other
                    return None
            if x == y and self._is_bool(x):
                return x
            return None
        if op == "not":
            inner = self.nodes[kids[0]]
            if inner[0] == "not" and self._is_bool(inner[2][0]):
                return inner[2][0]
            return None
        if op == "if":
            c, x, y = kids
            want = self._infer_dtype("if", None, kids)
            if want is None:
                return None
            if self.is_const(c):
                pick = x if bool(np.asarray(self.value(c))) else y
                if self.dtypes[pick] == want:
                    return pick
                if self.is_const(pick):
                    return self.const(np.asarray(self.value(pick)).astype(want)[()])
                return None
            if x == y and self.dtypes[x] == want:
                return x
            return None
        return None

    # ------------------------------------------------------------------ from IR
    def from_ir(self, ir: Any) -> int:
        op = ir[0]
        if op == "c":
            return self.const(np.asarray(ir[1]))
        if op in ("s", "n"):
            return self.add("s", int(ir[1]))
        if op == "a":
            agent, ids = int(ir[1]), [int(i) for i in ir[2]]
            a1 = self.add("a1", agent)
            if len(ids) == 1:
                return self.add("==", None, (a1, self.const(np.int64(ids[0] + 1))))
            table = np.isin(np.arange(-1, self.n_actions[agent]), ids)
            return self.lut(table, a1)
        if op == "aidx":
            return self.add("-", None, (self.add("a1", int(ir[1])), self.const(np.int64(1))))
        if op in BIN:
            return self.add(op, None, (self.from_ir(ir[1]), self.from_ir(ir[2])))
        if op in ("not", "neg", "int"):
            return self.add(op, None, (self.from_ir(ir[1]),))
        if op == "if":
            return self.add("if", None, (self.from_ir(ir[1]), self.from_ir(ir[2]), self.from_ir(ir[3])))
        if op == "g":
            return self.add("g", tuple(int(v) for v in ir[1]), (self.from_ir(ir[2]),))
        if op == "tab":
            return self.add("tab", ir[1], tuple(self.from_ir(i) for i in ir[2]))
        # "o", "after", "first" have no meaning inside the engine (as before, evaluating fails)
        return self.add("bad", op)

    # ------------------------------------------------------------------ helpers
    def and_all(self, parts: list[int]) -> int:
        parts = sorted(set(parts))
        if not parts:
            return self.const(np.True_)
        out = parts[0]
        for p in parts[1:]:
            out = self.add("and", None, (out, p))
        return out

    def conjuncts(self, nid: int) -> list[int]:
        """The operands of a tree of ``and`` nodes (a boolean guard is true iff all are truthy)."""
        out: list[int] = []
        stack = [nid]
        while stack:  # left to right, without recursion (and_all builds long chains)
            k = stack.pop()
            op, _, kids = self.nodes[k]
            if op == "and":
                stack += [kids[1], kids[0]]
            else:
                out.append(k)
        return out

    def domain(self, leaf: tuple[str, int]) -> int:
        kind, i = leaf
        return self.sizes[i] if kind == "s" else self.n_actions[i] + 1

    def leaf_node(self, leaf: tuple[str, int]) -> int:
        return self.add("s" if leaf[0] == "s" else "a1", leaf[1])

    def key(self, leaves: list[tuple[str, int]]) -> int:
        """Mixed-radix index over ``leaves`` (first most significant), built Horner-style."""
        out = self.leaf_node(leaves[0])
        for leaf in leaves[1:]:
            out = self.add("mad", self.domain(leaf), (out, self.leaf_node(leaf)))
        return out

    def subtree_cost(self, nid: int) -> float:
        c = self._cost.get(nid)
        if c is not None:
            return c
        seen: set[int] = set()
        stack = [nid]
        total = 0.0
        while stack:
            k = stack.pop()
            if k in seen:
                continue
            seen.add(k)
            op, _, kids = self.nodes[k]
            if op not in ("c", "s", "a1"):
                total += COST.get(op, 10) + OVERHEAD
            stack.extend(kids)
        self._cost[nid] = total
        return total

    def is_cheap(self, nid: int) -> bool:
        """A node costing about one elementwise operation over leaves and constants."""
        op, _, kids = self.nodes[nid]
        if op in CMP:
            return all(self.nodes[k][0] in ("s", "a1", "c") for k in kids)
        if op == "not":
            return self.is_cheap(kids[0])
        if op == "lut":
            return self.nodes[kids[0]][0] in LEAVES
        return op in LEAVES and self.dtypes[nid] == BOOL


def below(graph: Graph, root: int, have: Callable[[int], bool]) -> list[int]:
    """The nodes below ``root`` that ``have`` does not hold for, children before parents (first
    child first, each once), not looking below a node ``have`` holds for: the order in which a
    recursive evaluation of ``root`` computes them. Evaluating them in this order first makes
    evaluating ``root`` shallow, however deep the DAG (no RecursionError)."""
    nodes = graph.nodes
    out: list[int] = []
    seen: set[int] = set()
    stack: list[tuple[int, bool]] = [(k, False) for k in reversed(nodes[root][2])]
    while stack:
        k, post = stack.pop()
        if post:
            out.append(k)
            continue
        if k in seen or have(k):
            continue
        seen.add(k)
        stack.append((k, True))
        stack.extend((c, False) for c in reversed(nodes[k][2]))
    return out


def _hashable(arg: Any) -> Any:
    if isinstance(arg, list):
        return tuple(_hashable(a) for a in arg)
    return arg


# ---------------------------------------------------------------------------- tabulation
def enumerate_support(
    graph: Graph, leaves: list[tuple[str, int]], n_vars: int, n_agents: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """Synthetic (state F-order, a1) arrays over every combination of ``leaves`` (C order)."""
    dims = [graph.domain(leaf) for leaf in leaves]
    rows = math.prod(dims)
    s = np.zeros((rows, n_vars), dtype=np.int64, order="F")
    a1 = np.zeros((n_agents, rows), dtype=np.int64)
    grids = np.unravel_index(np.arange(rows), dims) if dims else ()
    for leaf, g in zip(leaves, grids, strict=True):
        if leaf[0] == "s":
            s[:, leaf[1]] = g
        else:
            a1[leaf[1]] = g
    return s, a1, rows


EvalFn = Callable[[int, np.ndarray, np.ndarray, int], Any]


class Tabulator:
    """Replaces worthwhile small-support sub-expressions by lookup tables (memoised rewrite)."""

    def __init__(
        self, graph: Graph, evaluate: EvalFn, n_vars: int, n_agents: int, limit: int = TAB_LIMIT
    ) -> None:
        self.g = graph
        self.evaluate = evaluate
        self.n_vars = n_vars
        self.n_agents = n_agents
        self.limit = limit
        self.done: dict[int, int] = {}
        self.share: dict[frozenset[tuple[str, int]], int] = {}

    def plan(self, roots: list[int | None]) -> None:
        """Count, per input set, the maximal candidate sub-expressions over exactly those inputs:
        they share one key, whose cost is spread over them."""
        g = self.g
        seen: set[int] = set()
        stack = [r for r in roots if r is not None]
        parents: dict[int, list[int]] = {}
        while stack:
            k = stack.pop()
            if k in seen:
                continue
            seen.add(k)
            for c in g.nodes[k][2]:
                parents.setdefault(c, []).append(k)
                stack.append(c)
        share: dict[frozenset[tuple[str, int]], int] = {}
        for k in seen:
            if not self._candidate(k):
                continue
            sup = g.support[k]
            if any(g.support[p] == sup and self._candidate(p) for p in parents.get(k, ())):
                continue
            share[sup] = share.get(sup, 0) + 1
        self.share = share

    def _candidate(self, nid: int) -> bool:
        g = self.g
        sup = g.support[nid]
        return (
            bool(sup)
            and g.dtypes[nid] is not None
            and g.nodes[nid][0] not in ("lut", "mad", "c", "s", "a1", "bad")
            and math.prod(g.domain(leaf) for leaf in sup) <= self.limit
        )

    def __call__(self, nid: int | None) -> int | None:
        if nid is None:
            return None
        return self._rw(nid)

    def _rw(self, root: int) -> int:
        """The rewrite of ``root``: a node worth it becomes a table, else its children are
        rewritten (first to last, depth first) and it is rebuilt over them. Iterative: the DAG
        can be far deeper than Python's recursion limit (an agent's fused ``if`` chain over its
        500 actions)."""
        done = self.done
        hit = done.get(root)
        if hit is not None:
            return hit
        g = self.g
        stack: list[tuple[int, bool]] = [(root, False)]
        while stack:
            nid, rebuild = stack.pop()
            op, arg, kids = g.nodes[nid]
            if rebuild:
                new = tuple(done[k] for k in kids)
                done[nid] = g.add(op, arg, new) if new != kids else nid
                continue
            if nid in done:
                continue
            if op in ("c", "s", "a1", "bad"):
                done[nid] = nid
                continue
            made = self._try_table(nid) if self._worth(nid) else None
            if made is not None:
                done[nid] = made
                continue
            stack.append((nid, True))
            stack.extend((k, False) for k in reversed(kids) if k not in done)
        return done[root]

    def _worth(self, nid: int) -> bool:
        g = self.g
        if not self._candidate(nid):
            return False
        sup = g.support[nid]
        lut_cost = COST["lut"] + OVERHEAD + g.key_cost(sorted(sup)) / max(1, self.share.get(sup, 1))
        return lut_cost < 0.9 * g.subtree_cost(nid)

    def _try_table(self, nid: int) -> int | None:
        g = self.g
        leaves = sorted(g.support[nid])
        s, a1, rows = enumerate_support(g, leaves, self.n_vars, self.n_agents)
        try:
            with np.errstate(all="ignore"):
                v = self.evaluate(nid, s, a1, rows)
            table = np.array(np.broadcast_to(v, (rows,)))
        except Exception:  # noqa: BLE001 - optimising is optional: on any failure keep the plain expression
            return None  # e.g. an index out of range on some combination: keep the expression
        if table.dtype != g.dtypes[nid]:
            return None
        return g.lut(table, g.key(leaves))


# ---------------------------------------------------------------------------- abstract interpretation
def _truth(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(definitely truthy, possibly truthy) of an interval."""
    definitely = (lo > 0) | (hi < 0)
    possibly = ~((lo == 0) & (hi == 0))
    return definitely.astype(float), possibly.astype(float)


def abstract_eval(
    graph: Graph, nid: int, acts: dict[int, np.ndarray], rows: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sound interval (lo, hi) of node ``nid`` for each of ``rows`` joint actions of the agents
    in ``acts`` (agent -> action index per row, -1 = none); state variables range over their
    domains. Booleans are 0/1."""
    memo: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    inf = np.full(rows, np.inf)
    unknown = (-inf, inf)

    def ev(k: int) -> tuple[np.ndarray, np.ndarray]:
        hit = memo.get(k)
        if hit is not None:
            return hit
        op, arg, kids = graph.nodes[k]
        lo: np.ndarray
        hi: np.ndarray
        with np.errstate(all="ignore"):
            if op == "c":
                try:
                    x = float(np.asarray(arg))
                except (TypeError, ValueError):
                    x = math.nan
                lo, hi = np.full(rows, x), np.full(rows, x)
            elif op == "s":
                lo, hi = np.zeros(rows), np.full(rows, float(graph.sizes[arg] - 1))
            elif op == "a1":
                if arg in acts:
                    lo = hi = acts[arg].astype(float) + 1.0
                else:
                    lo, hi = np.zeros(rows), np.full(rows, float(graph.n_actions[arg]))
            elif op == "g":
                lo, hi = np.zeros(rows), np.full(rows, float(max(graph.sizes[v] for v in arg) - 1))
            elif op == "tab":
                t = graph.tables[arg]
                lo, hi = (np.full(rows, float(t.min())), np.full(rows, float(t.max()))) if t.size else unknown
            elif op == "lut":
                t = graph.luts[arg].astype(float)
                klo, khi = ev(kids[0])
                if np.array_equal(klo, khi) and np.isfinite(klo).all() and t.size:
                    idx = klo.astype(np.int64)
                    if (idx >= 0).all() and (idx < t.size).all():
                        lo = hi = t[idx]
                    else:
                        lo, hi = unknown
                elif t.size:
                    lo, hi = np.full(rows, t.min()), np.full(rows, t.max())
                else:
                    lo, hi = unknown
            elif op == "mad":
                (xl, xh), (yl, yh) = ev(kids[0]), ev(kids[1])
                lo, hi = xl * arg + yl, xh * arg + yh
            elif op in CMP:
                (xl, xh), (yl, yh) = ev(kids[0]), ev(kids[1])
                if op in (">", ">="):
                    (xl, xh), (yl, yh) = (yl, yh), (xl, xh)
                    op = "<" if op == ">" else "<="
                if op in ("==", "!="):
                    d = (xl == xh) & (yl == yh) & (xl == yl)
                    p = (xl <= yh) & (yl <= xh)
                    if op == "!=":
                        d, p = ~p, ~d
                elif op == "<":
                    d, p = xh < yl, xl < yh
                else:
                    d, p = xh <= yl, xl <= yh
                lo, hi = d.astype(float), p.astype(float)
            elif op in ("and", "or"):
                dx, px = _truth(*ev(kids[0]))
                dy, py = _truth(*ev(kids[1]))
                f = np.minimum if op == "and" else np.maximum
                lo, hi = f(dx, dy), f(px, py)
            elif op == "not":
                d, p = _truth(*ev(kids[0]))
                lo, hi = 1.0 - p, 1.0 - d
            elif op == "int":
                xl, xh = ev(kids[0])
                lo, hi = np.trunc(xl), np.trunc(xh)
            elif op == "neg":
                xl, xh = ev(kids[0])
                lo, hi = -xh, -xl
            elif op in ("+", "-"):
                (xl, xh), (yl, yh) = ev(kids[0]), ev(kids[1])
                lo, hi = (xl + yl, xh + yh) if op == "+" else (xl - yh, xh - yl)
            elif op in ("*", "/"):
                (xl, xh), (yl, yh) = ev(kids[0]), ev(kids[1])
                if op == "/":
                    zero = (yl <= 0) & (yh >= 0)
                    yl, yh = np.where(zero, 1.0, yl), np.where(zero, 1.0, yh)
                    c = np.stack([xl / yl, xl / yh, xh / yl, xh / yh])
                else:
                    zero = np.zeros(rows, dtype=bool)
                    c = np.stack([xl * yl, xl * yh, xh * yl, xh * yh])
                lo, hi = c.min(axis=0), c.max(axis=0)
                lo, hi = np.where(zero, -np.inf, lo), np.where(zero, np.inf, hi)
            elif op in ("min", "max"):
                (xl, xh), (yl, yh) = ev(kids[0]), ev(kids[1])
                f = np.minimum if op == "min" else np.maximum
                lo, hi = f(xl, yl), f(xh, yh)
            elif op == "if":
                d, p = _truth(*ev(kids[0]))
                (xl, xh), (yl, yh) = ev(kids[1]), ev(kids[2])
                lo = np.where(d > 0, xl, np.where(p > 0, np.minimum(xl, yl), yl))
                hi = np.where(d > 0, xh, np.where(p > 0, np.maximum(xh, yh), yh))
            else:
                lo, hi = unknown
            bad = np.isnan(lo) | np.isnan(hi)
            if bad.any():
                lo, hi = np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)
        memo[k] = (lo, hi)
        return lo, hi

    for k in below(graph, nid, memo.__contains__):  # bottom up: no deep recursion
        ev(k)
    return ev(nid)


def action_condition(graph: Graph, nid: int, n_agents: int) -> int | None:
    """A boolean node over action columns only that holds wherever ``nid`` can be truthy, or
    None when it would not exclude any joint action (or the enumeration is too large)."""
    agents = sorted(i for kind, i in graph.support[nid] if kind == "a")
    if not agents:
        return None
    dims = [graph.n_actions[i] + 1 for i in agents]
    rows = math.prod(dims)
    if rows > ACTION_LIMIT:
        return None
    grids = np.unravel_index(np.arange(rows), dims)
    acts = {i: g - 1 for i, g in zip(agents, grids, strict=True)}
    _, possibly = _truth(*abstract_eval(graph, nid, acts, rows))
    table = (possibly > 0).reshape(dims)
    if table.all():
        return None
    keep = [ax for ax in range(len(agents)) if not (table == table.take([0], axis=ax)).all()]
    if not keep:
        return graph.const(np.False_)
    for ax in reversed(range(len(agents))):
        if ax not in keep:
            table = np.asarray(table.take(0, axis=ax))
    leaves = [("a", agents[ax]) for ax in keep]
    flat = table.ravel()
    if len(keep) == 1:
        a1 = graph.leaf_node(leaves[0])
        if flat.sum() == 1:
            return graph.add("==", None, (a1, graph.const(np.int64(int(np.flatnonzero(flat)[0])))))
        if (~flat).sum() == 1:
            return graph.add("!=", None, (a1, graph.const(np.int64(int(np.flatnonzero(~flat)[0])))))
    return graph.lut(flat, graph.key(leaves))


def prefilter(
    graph: Graph, atom: int | None, guards: list[int | None], n_agents: int
) -> tuple[list[int], int | None]:
    """(parts, rest) for an effect. The conjunction of ``parts`` holds wherever some clause can
    apply (with the action ``atom`` of an agent's effect): the atom, the cheap conjuncts of the
    guard, and an action-only necessary condition of the guard. ``rest`` is what remains of a
    single clause's guard on those rows (None: nothing, or several clauses: evaluate their
    guards). :func:`order_levels` turns the parts of all effects into evaluation levels."""
    base = [atom] if atom is not None else []
    if len(guards) == 1 and guards[0] is not None:
        conj = graph.conjuncts(guards[0])
        cheap = [c for c in conj if graph.is_cheap(c)]
        rest = [c for c in conj if not graph.is_cheap(c)]
        act = action_condition(graph, graph.and_all(base + conj), n_agents)
        parts = base + cheap + ([act] if act is not None else [])
        return _clean(graph, parts), (graph.and_all(rest) if rest else None)
    if any(gd is None for gd in guards):
        return _clean(graph, base), None
    alts = []
    for gd in guards:
        assert gd is not None
        conj = graph.conjuncts(gd)
        parts = [c for c in conj if graph.is_cheap(c)]
        act = action_condition(graph, graph.and_all(base + conj), n_agents)
        if act is not None:
            parts.append(act)
        alts.append(graph.and_all(parts))
    union = alts[0]
    for alt in alts[1:]:
        union = graph.add("or", None, (union, alt))
    return _clean(graph, [*base, union]), None


def _clean(graph: Graph, parts: list[int]) -> list[int]:
    parts = list(dict.fromkeys(parts))
    if any(graph.is_const(p) and not bool(np.asarray(graph.value(p))) for p in parts):
        return [graph.const(np.False_)]
    return [p for p in parts if not graph.is_const(p)]


def order_levels(graph: Graph, all_parts: list[list[int]]) -> list[tuple[list[int], list[int]]]:
    """Per effect (shared, private): its parts used by other effects too, most widely shared
    first (action-only conditions first among equals), evaluated one level each so that effects
    share the row subsets of common prefixes; and the parts only it uses (one level)."""
    count: dict[int, int] = {}
    for parts in all_parts:
        for p in set(parts):
            count[p] = count.get(p, 0) + 1

    def is_action(p: int) -> bool:
        return bool(graph.support[p]) and all(kind == "a" for kind, _ in graph.support[p])

    out = []
    for parts in all_parts:
        shared = sorted((p for p in parts if count[p] > 1), key=lambda p: (-count[p], not is_action(p), p))
        private = [p for p in parts if count[p] == 1]
        out.append((shared, private))
    return out
