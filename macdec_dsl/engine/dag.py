"""Evaluation of the optimised expression DAG (:mod:`macdec_dsl.optimize`): one closure per node
(:class:`Fns`), computed at most once per set of rows (:class:`Ctx`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import optimize as opt


class Fns(list):
    """One closure per DAG node (grown on demand while the optimiser adds nodes)."""

    def __init__(self, graph: opt.Graph) -> None:
        super().__init__()
        self.graph = graph
        self.hoist: dict[int, int] = {}  # node -> prefilter depth of the context computing it

    def ensure(self) -> None:
        g = self.graph
        for nid in range(len(self), len(g.nodes)):
            fn = make_fn(g, nid)
            self.append(deep_fn(g, nid, fn) if g.height[nid] > opt.DEEP else fn)


def deep_fn(g: opt.Graph, nid: int, fn: Any) -> Any:
    """``fn`` of a node high in the DAG (an agent's fused ``if`` chain over its 500 actions):
    its sub-DAG is computed bottom up first, so that evaluating it recurses a few levels, not
    one per level of the chain (no RecursionError)."""

    def deep(ctx: Ctx) -> Any:
        memo = ctx.memo
        p = ctx.parent
        pm: dict[int, Any] = {} if p is None else p.memo
        hoist = {} if p is None else ctx.fns.hoist

        def have(k: int) -> bool:  # what ctx.val gets without evaluating below k here
            return k in memo or k in pm or k in hoist

        for k in opt.below(g, nid, have):
            ctx.val(k)
        return fn(ctx)

    return deep


def make_fn(g: opt.Graph, nid: int) -> Any:
    op, arg, kids = g.nodes[nid]
    if op == "c":
        return lambda ctx: arg
    if op == "s":

        def leaf_s(ctx: Ctx) -> Any:  # a subset gathers straight from the full batch
            return ctx.s[:, arg] if ctx.parent is None else ctx.s[:, arg].take(ctx.rows)

        return leaf_s
    if op == "a1":

        def leaf_a(ctx: Ctx) -> Any:
            return ctx.a1[arg] if ctx.parent is None else ctx.a1[arg].take(ctx.rows)

        return leaf_a
    if op in opt.BIN:
        fx = opt.BIN[op]
        x, y = kids
        if g.is_const(y):  # constants are bound, not looked up
            cy = g.value(y)

            def bin_c(ctx: Ctx) -> Any:
                a = ctx.memo.get(x)
                return fx(ctx.val(x) if a is None else a, cy)

            return bin_c
        if g.is_const(x):
            cx = g.value(x)

            def c_bin(ctx: Ctx) -> Any:
                b = ctx.memo.get(y)
                return fx(cx, ctx.val(y) if b is None else b)

            return c_bin

        def bin_(ctx: Ctx) -> Any:
            memo = ctx.memo
            a = memo.get(x)
            b = memo.get(y)
            return fx(ctx.val(x) if a is None else a, ctx.val(y) if b is None else b)

        return bin_
    if op == "not":
        (x,) = kids
        return lambda ctx: np.logical_not(ctx.val(x))
    if op == "neg":
        (x,) = kids
        return lambda ctx: np.negative(ctx.val(x))
    if op == "int":
        (x,) = kids
        return lambda ctx: np.asarray(ctx.val(x)).astype(np.int64)
    if op == "if":
        c, x, y = kids
        return lambda ctx: np.where(ctx.val(c), ctx.val(x), ctx.val(y))
    if op == "lut":
        table = g.luts[arg]
        (k,) = kids

        def lut(ctx: Ctx) -> Any:
            v = ctx.memo.get(k)
            return table.take(ctx.val(k) if v is None else v)

        return lut
    if op == "mad":
        x, y = kids
        m = int(arg)

        def mad(ctx: Ctx) -> Any:  # int64 index arrays of the context's rows: one new array
            memo = ctx.memo
            a = memo.get(x)
            b = memo.get(y)
            out = (ctx.val(x) if a is None else a) * m
            out += ctx.val(y) if b is None else b
            return out

        return mad
    if op == "tab":
        tab = g.tables[arg]
        return lambda ctx: tab[tuple(np.asarray(ctx.val(k)).astype(np.int64) for k in kids)]
    if op == "g":
        leaves = [g.add("s", v) for v in arg]
        (k,) = kids

        def gather(ctx: Ctx) -> Any:
            pos = np.asarray(ctx.val(k)).astype(np.int64)
            n = ctx.n
            cols = np.stack([np.broadcast_to(ctx.val(lf), (n,)) for lf in leaves], axis=1)
            return np.take_along_axis(cols, np.broadcast_to(pos, (n,))[:, None], axis=1)[:, 0]

        return gather

    def bad(ctx: Ctx) -> Any:
        raise ValueError(f"IR op {arg!r} cannot be evaluated by the engine")

    return bad


class Ctx:
    """The rows of one evaluation: the full batch (``parent`` None) or a subset ``idx`` of its
    parent's rows (``rows``: the subset's indices in the full batch). A node is computed at most
    once per context; a subset context gathers what its parent already has."""

    __slots__ = ("a1", "chain", "fns", "idx", "memo", "n", "parent", "rows", "s")

    def __init__(
        self,
        fns: Fns,
        s: Any,
        a1: Any,
        n: int,
        parent: Ctx | None = None,
        idx: np.ndarray | None = None,
        rows: np.ndarray | None = None,
    ) -> None:
        self.fns = fns
        self.memo: dict[int, Any] = {}
        self.n = n
        self.s = s
        self.a1 = a1
        self.parent = parent
        self.idx = idx
        self.rows = rows
        self.chain: tuple[int, ...] | None = () if parent is None else None  # prefilter levels, if any

    def val(self, nid: int) -> Any:
        v = self.memo.get(nid)
        if v is not None:
            return v
        p = self.parent
        if p is not None:
            pv = p.memo.get(nid)
            if pv is not None:
                v = pv if pv.ndim == 0 else pv.take(self.idx)
                self.memo[nid] = v
                return v
            level = self.fns.hoist.get(nid)
            if level is not None and (self.chain is None or len(self.chain) > level):
                # computed once on the rows all its users share (an ancestor), then gathered
                v = p.val(nid)
                if v.ndim:
                    v = v.take(self.idx)
                self.memo[nid] = v
                return v
        v = self.fns[nid](self)
        self.memo[nid] = v
        return v

    def sub(self, idx: np.ndarray) -> Ctx:
        rows = idx if self.rows is None else self.rows.take(idx)
        return Ctx(self.fns, self.s, self.a1, idx.size, self, idx, rows)

    def global_row(self, local: int) -> int:
        return int(local if self.rows is None else self.rows[local])
