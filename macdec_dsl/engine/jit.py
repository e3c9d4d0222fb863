"""An optional compiled kernel of the sampled step (numba): the same values and the same draws as
the numpy engine, row by row in compiled loops.

:func:`build` turns an :class:`~macdec_dsl.engine.Engine`'s compiled model (its optimised DAG,
sampling sources and observation functions) into the source of one numba function that, for a
batch of (state, joint action) rows, computes the rewards, the sampled next states and the
sampled observations. Numba is optional: without it (or for a model using an expression the
generator does not cover: ``tab``, ``g``, ``dtab``, other dtypes than bool / int64 / float64)
:func:`build` returns None and the engine keeps its numpy path, which stays the reference.

Draws. The numpy path draws uniforms site by site (a branch choice, a distribution written or
observed), each site over its rows in ascending order; the kernel visits the sites in the same
order, each over its rows in ascending order, and takes its uniforms from one buffer drawn
from the same generator. The wrapper (:class:`Kernel`) saves the generator's state, draws a
buffer (sized from the previous step), runs the kernel, restores the state and draws exactly
the number of uniforms the kernel used: the generator ends where the numpy path leaves it.

Errors. Wherever the numpy path could raise (a write conflict, a value outside its domain,
probabilities not summing to 1, an index outside a table) the kernel stops and reports it; the
wrapper then restores the generator and the engine reruns the step with numpy, which raises
the documented error (or, for a conflict between writes that a rule overrides, goes on). The
kernel also stops, conservatively, on any two different writes of one priority to a variable
in one row, and on a probability sum within a hair of the 1e-9 tolerance.

Values: each DAG node is evaluated per row with numpy's semantics for its dtype (bool ``+`` is
``or``, ``*`` is ``and``; ``int`` truncates; ``if`` casts both sides to the result dtype), and
float sums are made in the numpy path's order (rewards term by term, branch probabilities and
distributions as ``cumsum`` does).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import optimize as opt

if TYPE_CHECKING:
    from .compiled import CClause, CSource, CValue
    from .core import Engine

OK, ERROR, MORE = 0, 1, 2
TOL = 0.999e-9  # probability sums off by more than this: let numpy decide (its tolerance is 1e-9)
GENERATOR = "6"  # bump when the generated code changes (the source cache is keyed by it)


class Unsupported(Exception):
    """The model uses something the kernel generator does not cover."""


def available() -> bool:
    """Whether numba can be imported (it is optional; a numba too old or too new for this
    numpy fails to import, and the engine then keeps numpy)."""
    try:
        import numba  # noqa: F401
    except Exception:  # noqa: BLE001 - any failure to import means: no kernel
        return False
    return True


def _kind(dt: Any) -> str:
    if dt is None:
        raise Unsupported("a node of unknown dtype")
    dt = np.dtype(dt)
    if dt == np.bool_:
        return "b"
    if dt == np.int64:
        return "i"
    if dt == np.float64:
        return "f"
    raise Unsupported(f"dtype {dt}")


def _lit(v: Any, kind: str) -> str:
    if kind == "b":
        return "True" if bool(v) else "False"
    if kind == "i":
        return f"np.int64({int(v)})"
    f = float(v)
    if np.isnan(f):
        return "np.nan"
    if np.isinf(f):
        return "np.inf" if f > 0 else "-np.inf"
    return f"np.float64({f!r})"


def _cast(x: str, frm: str, to: str) -> str:
    if frm == to:
        return x
    return {"b": f"({x} != 0)", "i": f"np.int64({x})", "f": f"np.float64({x})"}[to]


class _Gen:
    """Source lines with scoped memos of the node variables already computed in a block."""

    def __init__(self, engine: Engine) -> None:
        self.e = engine
        self.g = engine._graph
        self.lines: list[str] = []
        self.depth = 1
        self.scopes: list[dict[tuple[int, str], str]] = [{}]
        self.count = 0
        self.pools: dict[str, list[Any]] = {"b": [], "i": [], "f": []}
        self.lut_at: dict[int, tuple[str, int, int]] = {}
        self.ranges: dict[int, tuple[int, int] | None] = {}

    # -- code
    def emit(self, line: str) -> None:
        self.lines.append("    " * self.depth + line)

    def push(self, head: str) -> None:
        self.emit(head)
        self.depth += 1
        self.scopes.append(dict(self.scopes[-1]))

    def pop(self) -> None:
        self.depth -= 1
        self.scopes.pop()

    def var(self, prefix: str = "t") -> str:
        self.count += 1
        return f"{prefix}{self.count}"

    def fail(self) -> str:
        return "return ERROR, off"

    # -- pools of constant tables (one flat array per kind)
    def pool(self, kind: str, values: np.ndarray) -> int:
        at = sum(len(x) for x in self.pools[kind])
        self.pools[kind].append(np.asarray(values).ravel())
        return at

    def lut(self, t: int) -> tuple[str, int, int]:
        if t not in self.lut_at:
            table = self.g.luts[t]
            kind = _kind(table.dtype)
            data = table.astype(np.uint8) if kind == "b" else table
            self.lut_at[t] = (kind, self.pool(kind, data), int(table.size))
        return self.lut_at[t]

    def range_of(self, nid: int) -> tuple[int, int] | None:
        """Static bounds of an index node (leaves, mixed-radix keys), or None."""
        if nid in self.ranges:
            return self.ranges[nid]
        op, arg, kids = self.g.nodes[nid]
        out: tuple[int, int] | None = None
        if op == "s":
            out = (0, self.e._sizes[arg] - 1)
        elif op == "a1":
            out = (0, len(self.e.model.agents[arg].actions))
        elif op == "mad":
            x, y = self.range_of(kids[0]), self.range_of(kids[1])
            if x is not None and y is not None:
                out = (x[0] * int(arg) + y[0], x[1] * int(arg) + y[1])
        self.ranges[nid] = out
        return out

    # -- expressions: the value of node ``nid`` on row ``r`` of state array ``S``
    def node(self, nid: int, S: str) -> tuple[str, str]:
        key = (nid, S)
        scope = self.scopes[-1]
        kind = _kind(self.g.dtypes[nid])
        if key in scope:
            return scope[key], kind
        op, arg, kids = self.g.nodes[nid]
        if self.g.height[nid] > opt.DEEP:  # the sub-DAG first, in the order recursion would take
            for sub in opt.below(self.g, nid, lambda sub: (sub, S) in scope):
                self.node(sub, S)
        if op == "c":
            value = np.asarray(arg)
            if value.ndim != 0:
                raise Unsupported("an array constant")
            return _lit(value.item(), kind), kind
        if op == "s":
            expr = f"{S}[r, {int(arg)}]"
        elif op == "a1":
            expr = f"A1[{int(arg)}, r]"
        elif op == "mad":
            x, _ = self.node(kids[0], S)
            y, _ = self.node(kids[1], S)
            expr = f"{x} * {int(arg)} + {y}"
        elif op == "lut":
            k, kk = self.node(kids[0], S)
            if kk != "i":
                raise Unsupported("a table key that is not int64")
            pk, at, size = self.lut(int(arg))
            bounds = self.range_of(kids[0])
            if bounds is None or bounds[0] < 0 or bounds[1] >= size:
                idx = self.var("k")
                self.emit(f"{idx} = {k}")
                self.emit(f"if {idx} < 0:")
                self.emit(f"    {idx} += {size}")
                self.emit(f"if {idx} < 0 or {idx} >= {size}:")
                self.emit(f"    {self.fail()}")
                k = idx
            read = f"P{pk}[{at} + {k}]"
            expr = f"({read} != 0)" if pk == "b" else read
        elif op in ("+", "-", "*", "/", "min", "max"):
            (x, kx), (y, ky) = self.node(kids[0], S), self.node(kids[1], S)
            if kind == "b":
                if op in ("+", "max"):
                    expr = f"({x} or {y})"
                elif op in ("*", "min"):
                    expr = f"({x} and {y})"
                else:
                    raise Unsupported(f"boolean {op}")
            elif op == "/":
                expr = f"np.float64({x}) / np.float64({y})"
            elif op in ("min", "max"):
                expr = f"{op}({_cast(x, kx, kind)}, {_cast(y, ky, kind)})"
            else:
                expr = f"{_cast(x, kx, kind)} {op} {_cast(y, ky, kind)}"
        elif op in ("==", "!=", "<", "<=", ">", ">="):
            (x, _), (y, _) = self.node(kids[0], S), self.node(kids[1], S)
            expr = f"({x} {op} {y})"
        elif op in ("and", "or"):
            (x, kx), (y, ky) = self.node(kids[0], S), self.node(kids[1], S)
            expr = f"({_cast(x, kx, 'b')} {op} {_cast(y, ky, 'b')})"
        elif op == "not":
            x, kx = self.node(kids[0], S)
            expr = f"(not {_cast(x, kx, 'b')})"
        elif op == "neg":
            x, kx = self.node(kids[0], S)
            if kx == "b":
                raise Unsupported("negated boolean")
            expr = f"(-{x})"
        elif op == "int":
            x, kx = self.node(kids[0], S)
            expr = _cast(x, kx, "i") if kx != "i" else x
        elif op == "if":
            (c, kc), (x, kx), (y, ky) = (self.node(k, S) for k in kids)
            expr = f"({_cast(x, kx, kind)} if {_cast(c, kc, 'b')} else {_cast(y, ky, kind)})"
        else:
            raise Unsupported(f"op {op}")
        name = self.var("v")
        self.emit(f"{name} = {expr}")
        scope[key] = name
        return name, kind

    def truth(self, nid: int, S: str) -> str:
        x, kx = self.node(nid, S)
        return _cast(x, kx, "b")

    def num(self, nid: int, S: str, to: str) -> str:
        x, kx = self.node(nid, S)
        return _cast(x, kx, to)

    # -- draws
    def uniform(self) -> str:
        u = self.var("u")
        self.emit("if off >= U.shape[0]:")
        self.emit("    return MORE, off")
        self.emit(f"{u} = U[off]")
        self.emit("off += 1")
        return u

    def draw_cum(self, cum: np.ndarray, out: str) -> None:
        """``out`` = draw(cum, u) of engine/compiled.py (constant cumulative probabilities)."""
        u = self.uniform()
        k = int(cum.shape[0])
        if k == 2:
            self.emit(
                f"{out} = np.int64(1) if {u} * {_lit(cum[1], 'f')} >= {_lit(cum[0], 'f')} else np.int64(0)"
            )
            return
        x = self.var("x")
        self.emit(f"{x} = {u} * {_lit(cum[-1], 'f')}")
        self.emit(f"{out} = np.int64(0)")
        for c in cum:
            self.emit(f"if {x} >= {_lit(c, 'f')}:")
            self.emit(f"    {out} += 1")
        self.emit(f"if {out} > {k - 1}:")
        self.emit(f"    {out} = np.int64({k - 1})")

    def draw_probs(self, probs: list[str], out: str) -> None:
        """``out`` = draw_rows of the per-row probabilities ``probs`` (cumsum in order)."""
        u = self.uniform()
        cums = []
        acc = None
        for p in probs:
            c = self.var("c")
            self.emit(f"{c} = {p}" if acc is None else f"{c} = {acc} + {p}")
            cums.append(c)
            acc = c
        x = self.var("x")
        self.emit(f"{x} = {u} * {cums[-1]}")
        self.emit(f"{out} = np.int64(0)")
        for c in cums:
            self.emit(f"if {x} >= {c}:")
            self.emit(f"    {out} += 1")
        self.emit(f"if {out} > {len(probs) - 1}:")
        self.emit(f"    {out} = np.int64({len(probs) - 1})")

    def sample(self, cv: CValue, size: int, S: str, out: str) -> None:
        """``out`` = Engine._sample of a compiled value on this row."""
        if cv.kind == "val":
            self.emit(f"{out} = {self.num(cv.node, S, 'i')}")
            if not cv.in_range:
                self.emit(f"if {out} < 0 or {out} >= {size}:")
                self.emit(f"    {self.fail()}")
            return
        if cv.kind == "uniform":
            u = self.uniform()
            self.emit(f"{out} = min(np.int64({u} * {size}), {size - 1})")
            return
        if cv.kind != "dist":
            raise Unsupported(f"distribution {cv.kind}")
        if cv.cum is not None:
            self.draw_cum(cv.cum, out)
            return
        if cv.error is not None:
            self.emit(self.fail())
            return
        # the distribution matrix of one row, entry by entry (out[r, k] += p), then checked
        probs = [self.var("q") for _ in range(size)]
        for q in probs:
            self.emit(f"{q} = 0.0")
        for key, prob in cv.entries:
            k = self.var("k")
            self.emit(f"{k} = {self.num(key, S, 'i')}")
            p = self.num(prob, S, "f")
            self.emit(f"if {k} < 0 or {k} >= {size}:")
            self.emit(f"    {self.fail()}")
            for j, q in enumerate(probs):
                self.emit(f"{'if' if j == 0 else 'elif'} {k} == {j}:")
                self.emit(f"    {q} += {p}")
        total = self.var("z")
        self.emit(f"{total} = " + " + ".join(probs))
        self.emit(f"if abs({total} - 1.0) > TOL:")
        self.emit(f"    {self.fail()}")
        self.draw_probs(probs, out)


def _writes_draw(clause: CClause) -> bool:
    return any(w.value.kind != "val" for b in clause.branches for w in b.writes)


def draws(src: CSource) -> bool:
    """Whether a source consumes uniforms (a branch choice, a distribution written)."""
    return any(len(c.branches) > 1 or _writes_draw(c) for c in src.clauses)


def _pick(gen: _Gen, src: CSource, body: Any) -> None:
    """``body(clause index)`` on this row, for the first clause whose guard holds (the
    source's prefilter levels are checked by the caller)."""
    if len(src.clauses) == 1:
        body(0)
        return
    for c in src.clauses:
        if c.guard is not None and _kind(gen.g.dtypes[c.guard]) != "b":
            raise Unsupported("a guard that is not boolean")
    opened = 0
    for ci, clause in enumerate(src.clauses):
        if clause.guard is None:
            body(ci)
            break
        gen.push(f"if {gen.truth(clause.guard, 'S')}:")
        gen.emit("pass")  # a clause may write nothing
        body(ci)
        gen.pop()
        gen.push("else:")
        opened += 1
    if opened and src.clauses[-1].guard is not None:
        gen.emit("pass")
    for _ in range(opened):
        gen.pop()


def _conj(src: CSource) -> list[int]:
    """The nodes whose conjunction selects a source's rows (its prefilter levels, and for a
    single clause the rest of its guard), as the numpy path evaluates them."""
    return [*src.levels] + ([src.rest] if len(src.clauses) == 1 and src.rest is not None else [])


def _plain(gen: _Gen, src: CSource) -> None:
    """A source that draws nothing, inside the row loop: its writes on this row."""
    prio = 2 if src.priority == 1 else 1
    _guarded(
        gen,
        _conj(src),
        lambda: _pick(gen, src, lambda ci: _branch_writes(gen, src.clauses[ci].branches[0].writes, prio)),
    )


def _mark(gen: _Gen, src: CSource, k: int) -> None:
    """Inside the row loop: ``CL[k, r]``, the clause of drawing source k on this row (-1: none;
    no draw depends on it, so it is found with the sources that draw nothing)."""
    gen.emit(f"CL[{k}, r] = -1")

    def mark(ci: int) -> None:
        gen.emit(f"CL[{k}, r] = {ci}")

    _guarded(gen, _conj(src), lambda: _pick(gen, src, mark))


def _source(gen: _Gen, src: CSource, k: int) -> None:
    """The draws and writes of drawing source k, in the numpy path's order: per clause, the
    branch choices of its rows, then per branch and write the values of the branch's rows."""
    prio = 2 if src.priority == 1 else 1
    for ci, clause in enumerate(src.clauses):
        branches = clause.branches
        drawing = _writes_draw(clause)
        if len(branches) > 1:
            gen.push("for r in range(n):")
            gen.push(f"if CL[{k}, r] == {ci}:")
            b = gen.var("b")
            _choose(gen, clause, b)
            if drawing:
                gen.emit(f"BR[r] = {b}")
            else:
                for bi, branch in enumerate(branches):
                    if branch.writes:
                        gen.push(f"if {b} == {bi}:")
                        _branch_writes(gen, branch.writes, prio)
                        gen.pop()
            gen.pop()
            gen.pop()
            if not drawing:
                continue
        for bi, branch in enumerate(branches):
            for w in branch.writes:
                gen.push("for r in range(n):")
                cond = f"CL[{k}, r] == {ci}" + (f" and BR[r] == {bi}" if len(branches) > 1 else "")
                gen.push(f"if {cond}:")
                _branch_writes(gen, [w], prio)
                gen.pop()
                gen.pop()


def _guarded(gen: _Gen, conj: list[int], body: Any) -> None:
    """``body`` on the rows where every node of ``conj`` holds (evaluated in order, lazily)."""
    for nid in conj:
        gen.push(f"if {gen.truth(nid, 'S')}:")
    gen.emit("pass")
    body()
    for _ in conj:
        gen.pop()


def _choose(gen: _Gen, clause: CClause, out: str) -> None:
    if clause.probs is not None:
        if abs(clause.probs_sum - 1.0) > 1e-9:
            gen.emit(gen.fail())
            return
        gen.draw_cum(clause.probs, out)
        return
    ps = [gen.num(b.prob, "S", "f") for b in clause.branches]
    if len(ps) == 2:
        total = gen.var("z")
        gen.emit(f"{total} = {ps[0]} + {ps[1]}")
        gen.emit(f"if abs({total} - 1.0) > TOL:")
        gen.emit(f"    {gen.fail()}")
        u = gen.uniform()
        gen.emit(f"{out} = np.int64(1) if {u} * {total} >= {ps[0]} else np.int64(0)")
        return
    total = gen.var("z")
    gen.emit(f"{total} = " + " + ".join(ps))
    gen.emit(f"if abs({total} - 1.0) > TOL:")
    gen.emit(f"    {gen.fail()}")
    gen.draw_probs(ps, out)


def _branch_writes(gen: _Gen, writes: list[Any], prio: int) -> None:
    for w in writes:
        v = gen.var("w")
        gen.sample(w.value, gen.e._sizes[w.var], "S", v)
        # rules (2) override agents (1); two different writes of one priority: let numpy decide
        var = int(w.var)
        gen.emit(f"f = W[{var}, r]")
        if prio == 2:
            gen.push("if f == 2:")
            gen.emit(f"if OS[r, {var}] != {v}:")
            gen.emit(f"    {gen.fail()}")
            gen.pop()
            gen.push("else:")
            gen.emit(f"OS[r, {var}] = {v}")
            gen.emit(f"W[{var}, r] = 2")
            gen.pop()
        else:
            gen.push("if f == 0:")
            gen.emit(f"OS[r, {var}] = {v}")
            gen.emit(f"W[{var}, r] = 1")
            gen.pop()
            gen.push("elif f == 1:")
            gen.emit(f"if OS[r, {var}] != {v}:")
            gen.emit(f"    {gen.fail()}")
            gen.pop()


def _obs_draws(fn: Any) -> bool:
    return any(cv.kind != "val" for _, cv in fn.cases)


def _obs_plain(gen: _Gen, fn_i: int, fn: Any) -> None:
    """An observation that draws nothing, inside the row loop: its joint value on this row."""
    cases = fn.cases
    joint = f"J{fn_i}[r]"
    opened = 0
    closed = False
    for ci, (cond, cv) in enumerate(cases):
        if cond is None:
            if fn.default is not None and ci == len(cases) - 1:
                gen.emit(f"{joint} = {int(fn.default)}")
            else:
                v = gen.var("o")
                gen.sample(cv, fn.size, "OS", v)
                gen.emit(f"{joint} = {v}")
            closed = True
            break
        gen.push(f"if {gen.truth(cond, 'OS')}:")
        v = gen.var("o")
        gen.sample(cv, fn.size, "OS", v)
        gen.emit(f"{joint} = {v}")
        gen.pop()
        gen.push("else:")
        opened += 1
    if not closed:
        gen.emit(gen.fail())
    for _ in range(opened):
        gen.pop()


def _obs_case(gen: _Gen, fn_i: int, fn: Any, k: int) -> None:
    """Inside the row loop, for a drawing observation k whose first case has a condition:
    ``CASE[k, r]``, the first case whose condition holds (-1: the constant default), and the
    default value; no draw depends on them."""
    cases = fn.cases
    default = fn.default
    gen.emit(f"J{fn_i}[r] = {0 if default is None else int(default)}")
    opened = 0
    closed = False
    for ci, (cond, _) in enumerate(cases):
        if cond is None:
            last_default = default is not None and ci == len(cases) - 1
            gen.emit(f"CASE[{k}, r] = {-1 if last_default else ci}")
            closed = True
            break
        gen.push(f"if {gen.truth(cond, 'OS')}:")
        gen.emit(f"CASE[{k}, r] = {ci}")
        gen.pop()
        gen.push("else:")
        opened += 1
    if not closed:
        gen.emit(gen.fail())
    for _ in range(opened):
        gen.pop()


def _obs_drawn(gen: _Gen, fn_i: int, fn: Any, k: int) -> None:
    """A drawing observation, case by case over the rows of each case (numpy's order)."""
    cases = fn.cases
    joint = f"J{fn_i}"
    if cases[0][0] is None:
        gen.push("for r in range(n):")
        v = gen.var("o")
        gen.sample(cases[0][1], fn.size, "OS", v)
        gen.emit(f"{joint}[r] = {v}")
        gen.pop()
        return
    for ci, (cond, cv) in enumerate(cases):
        if cond is None and fn.default is not None and ci == len(cases) - 1:
            break
        gen.push("for r in range(n):")
        gen.push(f"if CASE[{k}, r] == {ci}:")
        v = gen.var("o")
        gen.sample(cv, fn.size, "OS", v)
        gen.emit(f"{joint}[r] = {v}")
        gen.pop()
        gen.pop()
        if cond is None:
            break


def _observations(gen: _Gen) -> None:
    """Every observation function (those drawing nothing in one row loop, the others in
    order), then each agent's observation index (in the last loop)."""
    e = gen.e
    for fn in e._cobs:
        if not fn.cases:
            raise Unsupported("an observation without cases")
        for c, _ in fn.cases:
            if c is not None and _kind(gen.g.dtypes[c]) != "b":
                raise Unsupported("an observation condition that is not boolean")
    for fn_i in range(len(e._cobs)):
        gen.emit(f"J{fn_i} = JT[{fn_i}]")
    drawn = [(fn_i, fn) for fn_i, fn in enumerate(e._cobs) if _obs_draws(fn)]
    # one row loop: the observations that draw nothing, and the case of every row of those
    # that draw; then the drawing ones in order; then each agent's observation index
    gen.push("for r in range(n):")
    for fn_i, fn in enumerate(e._cobs):
        if not _obs_draws(fn):
            _obs_plain(gen, fn_i, fn)
    for k, (fn_i, fn) in enumerate(drawn):
        if fn.cases[0][0] is not None:
            _obs_case(gen, fn_i, fn, k)
    gen.pop()
    for k, (fn_i, fn) in enumerate(drawn):
        _obs_drawn(gen, fn_i, fn, k)
    gen.push("for r in range(n):")
    n_slots = len(e.obs_slots)
    slot_src: list[tuple[int, int, int] | None] = [None] * n_slots  # (fn, divisor, modulus)
    for fn_i, fn in enumerate(e._cobs):
        div = 1
        for pos in range(len(fn.members) - 1, -1, -1):
            slot_src[fn.slots[pos]] = (fn_i, div, fn.dims[pos])
            div *= fn.dims[pos]
    for i, slots in enumerate(e._agent_slots):
        parts = []
        for slot, size in slots:
            src = slot_src[slot]
            if src is None:
                parts.append(("0", size))
                continue
            fn_i, div, mod = src
            value = f"J{fn_i}[r]" if len(e._cobs[fn_i].members) == 1 else f"(J{fn_i}[r] // {div}) % {mod}"
            parts.append((value, size))
        if not parts:
            gen.emit(f"OO[r, {i}] = 0")
            continue
        acc = parts[0][0]
        for value, size in parts[1:]:
            acc = f"({acc}) * {size} + {value}"
        gen.emit(f"OO[r, {i}] = {acc}")
    gen.pop()


def _rewards(gen: _Gen) -> None:
    """Inside the row loop: the row's reward, term by term."""
    acc = "0.0"
    for term in gen.e._rewards:
        assert term is not None
        x = gen.num(term, "S", "f")
        t = gen.var("R")
        gen.emit(f"{t} = {acc} + {x}")
        acc = t
    gen.emit(f"RW[r] = {acc}")


def source_code(engine: Engine) -> tuple[str, dict[str, np.ndarray]]:
    """The kernel's module source and its constant pools (raises :class:`Unsupported`)."""
    gen = _Gen(engine)
    # one row loop for the reward and every source that draws nothing (their order does not
    # matter: every read is of the state before the step, and writes resolve by priority),
    # then the drawing sources in the numpy path's order
    drawing = [src for src in engine._ssources if draws(src)]
    gen.push("for r in range(n):")
    _rewards(gen)
    for src in engine._ssources:
        if not draws(src):
            _plain(gen, src)
    for k, src in enumerate(drawing):
        _mark(gen, src, k)
    gen.pop()
    for k, src in enumerate(drawing):
        _source(gen, src, k)
    _observations(gen)
    body = gen.lines
    pools = {}
    for kind, parts in gen.pools.items():
        dtype = {"b": np.uint8, "i": np.int64, "f": np.float64}[kind]
        pools[kind] = np.concatenate(parts).astype(dtype) if parts else np.zeros(1, dtype=dtype)
    head = [
        '"""Generated by macdec_dsl/engine/jit.py: the sampled step of one model. Do not edit."""',
        "import numpy as np",
        "from numba import njit",
        f"OK, ERROR, MORE = {OK}, {ERROR}, {MORE}",
        f"TOL = {TOL!r}",
        "",
        "",
        "@njit(cache=True, error_model='numpy', boundscheck=False, nogil=True)",
        "def kernel(S, A1, U, OS, OO, RW, W, CL, BR, JT, CASE, Pb, Pi, Pf):",
        "    n = S.shape[0]",
        "    off = 0",
        "    f = np.int8(0)",
    ]
    tail = ["    return OK, off", ""]
    return "\n".join(head + body + tail), pools


_TEMP: list[Path] = []


def _folder() -> Path:
    """Where the generated modules (and numba's compiled cache of them) live: ``jit/`` in the
    user's macdec cache folder when it is private, else a private folder of this process."""
    from ..cache import cache_dir, is_private

    base = cache_dir()
    if base is not None:
        folder = base / "jit"
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            if is_private(folder):
                return folder
        except OSError:
            pass
    if not _TEMP:
        _TEMP.append(Path(tempfile.mkdtemp(prefix="macdec-jit-")))
    return _TEMP[0]


class Kernel:
    """The compiled step of one engine (see the module docstring)."""

    def __init__(self, engine: Engine, fn: Any, pools: dict[str, np.ndarray]) -> None:
        self.engine = engine
        self.fn = fn
        self.pools = [pools[k] for k in "bif"]
        self.n_obs_fns = len(engine._cobs)
        self.n_drawing = sum(1 for src in engine._ssources if draws(src))
        self.n_obs_drawn = sum(1 for fn in engine._cobs if _obs_draws(fn))
        self._scratch: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        self.broken = False
        self.guess = 1024
        self.fallbacks = 0
        self.steps = 0

    def step(
        self, s: np.ndarray, a: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(rewards, next states, observations) of rows (s, a), or None (the generator as it
        was) where the numpy path must decide."""
        if self.broken:
            return None
        e = self.engine
        n, v = s.shape
        a1 = np.add(a.T, 1, order="C", dtype=np.int64)
        out_s = s.copy(order="F")
        obs = np.empty((n, e.n_agents), dtype=np.int64, order="F")
        rw = np.empty(n)
        scratch = self._scratch.get((n, v))
        if scratch is None:
            scratch = (
                np.empty((v, n), dtype=np.int8),
                np.empty((self.n_drawing, n), dtype=np.int64),
                np.empty(n, dtype=np.int64),
                np.empty((self.n_obs_fns, n), dtype=np.int64),
                np.empty((self.n_obs_drawn, n), dtype=np.int64),
            )
            self._scratch = {(n, v): scratch}
        written = scratch[0]
        written[:] = 0
        bitgen = rng.bit_generator
        state = bitgen.state
        size = self.guess
        while True:
            u = rng.random(size)
            try:
                status, used = self.fn(s, a1, u, out_s, obs, rw, *scratch, *self.pools)
            except Exception:  # noqa: BLE001 - a kernel that does not compile: numpy from now on
                self.broken = True
                status, used = ERROR, 0
            if status != MORE:
                break
            bitgen.state = state
            size *= 2
            out_s[:] = s
            written[:] = 0
        self.steps += 1
        if status != OK:
            bitgen.state = state
            self.fallbacks += 1
            return None
        if used != size:  # leave the generator where drawing exactly the used uniforms leaves it
            bitgen.state = state
            if type(bitgen) is np.random.PCG64:
                bitgen.advance(used)  # one 64-bit output per float64 uniform ...
                # ... but advance() also drops the buffered half of a 64-bit output that 32-bit
                # draws (choice, integers) keep, which drawing uniforms leaves alone
                after = bitgen.state
                after["has_uint32"], after["uinteger"] = state["has_uint32"], state["uinteger"]
                bitgen.state = after
            else:
                rng.random(used)
        self.guess = max(1024, int(used * 1.25) + 64)
        return rw, out_s, obs


def build(engine: Engine) -> Kernel | None:
    """The compiled kernel of ``engine``, or None (no numba, or a model it does not cover)."""
    if not available():
        return None
    try:
        code, pools = source_code(engine)
    except Unsupported:
        return None
    from ..cache import is_private

    digest = hashlib.sha256((GENERATOR + code).encode()).hexdigest()[:24]
    folder = _folder()
    path = folder / f"k_{digest}.py"
    try:
        fresh = not (is_private(path) and path.read_text(encoding="utf-8") == code)
    except OSError:
        fresh = True
    if fresh:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".k-", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(code)
        os.replace(tmp, path)
    name = f"_macdec_jit_{digest}"
    module = sys.modules.get(name)
    if module is None:
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except Exception:  # noqa: BLE001 - a generator bug must not stop a run: numpy instead
            del sys.modules[name]
            return None
    return Kernel(engine, module.kernel, pools)


# ---- the controllers' part of a step (generic: one compiled function for every model) --------

_CONTROLLER_FNS: list[Any] = []


def _controller_fns() -> tuple[Any, Any]:
    """The compiled node-table functions (built on first use; numba's cache keeps them)."""
    if not _CONTROLLER_FNS:
        from . import jit_nodes

        _CONTROLLER_FNS.extend([jit_nodes.actions, jit_nodes.advance])
    return _CONTROLLER_FNS[0], _CONTROLLER_FNS[1]


class NodeKernel:
    """Controllers as padded node tables (agents x entries, entry ``node * n_obs + obs``) for
    the compiled actions and terminations of a step (the numpy meaning: ``Runtime.actions``
    and ``Runtime.ended`` with ``"sparse"`` draws, then the next node of every ended option)."""

    def __init__(
        self, acts: list[np.ndarray], stops: list[np.ndarray], nexts: list[np.ndarray], n_obs: list[int]
    ) -> None:
        width = max([1, *(x.shape[0] for x in acts)])
        agents = len(acts)
        self.acts = np.full((agents, width), -1, dtype=np.int64)
        self.stops = np.zeros((agents, width))
        self.nexts = np.full((agents, width), -1, dtype=np.int64)
        for i in range(agents):
            self.acts[i, : acts[i].shape[0]] = acts[i]
            self.stops[i, : stops[i].shape[0]] = stops[i]
            self.nexts[i, : nexts[i].shape[0]] = nexts[i]
        self.n_obs = np.array(n_obs, dtype=np.int64)
        self.fn_actions, self.fn_advance = _controller_fns()
        self.guess = 256

    def actions(self, nodes: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """(actions, -1) or (partial, the first agent with an undefined action)."""
        a = np.empty(nodes.shape, dtype=np.int64, order="F")
        bad = self.fn_actions(nodes, obs, self.acts, self.n_obs, a)
        return a, int(bad)

    def advance(self, nodes: np.ndarray, obs: np.ndarray, rng: np.random.Generator, ended: np.ndarray) -> int:
        """Terminate and move on every agent's option in place (``nodes``; which ended in
        ``ended``); returns -1, or the first agent whose ended option has no next node
        (``nodes`` then as they were)."""
        bitgen = rng.bit_generator
        state = bitgen.state
        size = self.guess
        before = nodes.copy(order="A")
        while True:
            u = rng.random(size)
            status, agent, used = self.fn_advance(nodes, obs, self.stops, self.nexts, self.n_obs, u, ended)
            if status != MORE:
                break
            bitgen.state = state
            nodes[...] = before
            size *= 2
        if status != OK:
            nodes[...] = before
            return int(agent)
        if used != size:
            bitgen.state = state
            if type(bitgen) is np.random.PCG64:
                bitgen.advance(used)
            else:
                rng.random(used)
        self.guess = max(256, int(used * 1.25) + 64)
        return -1
