"""The :class:`Engine`: the model's dynamics, observations and rewards over batches of states."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .. import optimize as opt
from ..errors import MacdecError
from ..ir import check_range, distribution, evaluate
from ..model import action_label, rule_label
from .branching import Brancher, Sampler
from .compiled import (
    HOIST_USES,
    MISSING,
    SHARED_ROWS,
    CBranch,
    CClause,
    CObs,
    CSource,
    CValue,
    CWrite,
    Work,
    draw,
    draw_rows,
    row_label,
    rows_disjoint,
    scatter,
    source_label,
)
from .dag import Ctx, Fns
from .errors import ConflictError, ProbabilityError, RangeError, RuntimeModelError, range_error
from .jit import Kernel


class Engine:
    """Vectorised dynamics, observations and rewards of one compiled model."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.sizes = np.array([len(v.values) for v in model.variables], dtype=np.int64)
        self.tables = {k: np.asarray(v, dtype=float) for k, v in model.tables.items()}
        self.n_agents = len(model.agents)
        self.obs_sizes = [[len(o.values) for o in ag.observations] for ag in model.agents]
        self.n_obs = [math.prod(s) for s in self.obs_sizes]
        self.sources: list[tuple[int, int, Any, int, str]] = []  # (agent, action, effect, priority, label)
        for ae in model.action_effects:
            label = action_label(model.agents[ae.agent].name, model.agents[ae.agent].actions[ae.action])
            for eff in ae.effects:
                self.sources.append((ae.agent, ae.action, eff, 0, label))
        for rule in model.rules:
            for eff in rule.effects:
                self.sources.append((-1, -1, eff, 1, rule_label(rule.name)))
        # global observation-variable order: agent-major, variable-minor (last fastest)
        self.obs_slots = [(i, k) for i, sizes in enumerate(self.obs_sizes) for k in range(len(sizes))]
        self._compile()
        self.kernel: Kernel | None = None  # the compiled step (engine/jit.py), once asked for
        self._kernel_tried = False
        self._built: Kernel | None = None

    def use_kernel(self, on: bool = True) -> bool:
        """Run :meth:`sample_step` through the compiled kernel of :mod:`.jit` (built and
        compiled on the first request; numba optional) or, with ``on`` False, through numpy
        only. Returns whether the kernel is in use. Both give the same values and draws."""
        if not on:
            self.kernel = None
            return False
        if not self._kernel_tried:
            self._kernel_tried = True
            from .jit import build

            self._built = build(self)
        self.kernel = self._built
        return self.kernel is not None

    # ------------------------------------------------------------------ compilation
    def _compile(self) -> None:
        m = self.model
        self._sizes = [int(x) for x in self.sizes]
        g = opt.Graph(self._sizes, [len(ag.actions) for ag in m.agents], self.tables)
        self._graph = g
        self._fns = Fns(g)
        csources = []
        for agent, action, eff, priority, label in self.sources:
            clauses = []
            for cl in eff.clauses:
                guard = None if cl.guard is None else g.from_ir(cl.guard)
                branches = [
                    CBranch(g.from_ir(b.prob), [CWrite(w.var, self._cvalue(w.value)) for w in b.writes])
                    for b in cl.branches
                ]
                clauses.append(CClause(guard, branches))
            atom = None
            if agent >= 0:
                atom = g.add("==", None, (g.add("a1", agent), g.const(np.int64(action + 1))))
            levels, rest = opt.prefilter(g, atom, [c.guard for c in clauses], self.n_agents)
            csources.append(
                CSource(
                    agent,
                    action,
                    priority,
                    label,
                    clauses,
                    atom,
                    levels,
                    rest,
                    actions=frozenset([action]) if agent >= 0 else frozenset(),
                )
            )
        ssources = self._fuse(csources)
        every = list({id(s): s for s in csources + ssources}.values())
        for src in every:  # the exact path checks the whole prefilter at once
            src.pre = g.and_all(src.levels) if src.levels else None
        for src, (shared, private) in zip(
            ssources,
            opt.order_levels(g, [s.levels for s in ssources]),
            strict=False,
        ):
            src.n_shared = len(shared)
            src.levels = shared + ([g.and_all(private)] if private else [])
        slot_of = {key: k for k, key in enumerate(self.obs_slots)}
        cobs = []
        for fn in m.observations:
            dims = [self.obs_sizes[i][k] for i, k in fn.members]
            cases = [(None if c.cond is None else g.from_ir(c.cond), self._cvalue(c.value)) for c in fn.cases]
            initial = None if fn.initial is None else self._cvalue(fn.initial)
            cobs.append(
                CObs(
                    [tuple(x) for x in fn.members],
                    dims,
                    math.prod(dims),
                    [slot_of[tuple(x)] for x in fn.members],
                    cases,
                    initial,
                )
            )
        rewards = [g.from_ir(t.value) for t in m.rewards]

        tab = opt.Tabulator(g, self._eval_synthetic, len(m.variables), self.n_agents)
        roots: list[int | None] = list(rewards)
        for src in every:
            roots += [*src.levels, src.rest]
            for cl in src.clauses:
                roots.append(cl.guard)
                for b in cl.branches:
                    roots.append(b.prob)
                    roots += [n for w in b.writes for n in self._value_nodes(w.value)]
        for ob in cobs:
            roots += [c for c, _ in ob.cases] + [n for _, v in ob.cases for n in self._value_nodes(v)]
            if ob.initial is not None:
                roots += self._value_nodes(ob.initial)
        tab.plan(roots)
        for src in every:
            src.levels = [tab(x) for x in src.levels]  # type: ignore[misc]
            src.pre = tab(src.pre)
            src.rest = tab(src.rest)
            for cl in src.clauses:
                cl.guard = tab(cl.guard)
                for b in cl.branches:
                    b.prob = tab(b.prob)  # type: ignore[assignment]
                    for w in b.writes:
                        self._tab_value(w.value, tab)
        for ob in cobs:
            ob.cases = [(tab(c), v) for c, v in ob.cases]
            for _, v in ob.cases:
                self._tab_value(v, tab)
            if ob.initial is not None:
                self._tab_value(ob.initial, tab)
        self._rewards = [tab(r) for r in rewards]

        for src in every:
            for cl in src.clauses:
                for b in cl.branches:
                    for w in b.writes:
                        self._finish_value(w.value, self._sizes[w.var])
                if len(cl.branches) > 1 and all(g.is_const(b.prob) for b in cl.branches):
                    probs = np.stack(
                        [np.broadcast_to(np.asarray(g.value(b.prob), float), (1,)) for b in cl.branches],
                        axis=1,
                    )
                    cl.probs = np.cumsum(probs, axis=1)[0]
                    cl.probs_sum = float(probs.sum(axis=1)[0])
        for ob in cobs:
            for _, v in ob.cases:
                self._finish_value(v, ob.size)
            if ob.initial is not None:
                self._finish_value(ob.initial, ob.size)
            c_last, v_last = ob.cases[-1] if ob.cases else (0, None)
            if (
                len(ob.cases) > 1
                and c_last is None
                and v_last is not None
                and v_last.kind == "val"
                and g.is_const(v_last.node)
                and v_last.in_range
            ):
                ob.default = int(np.asarray(g.value(v_last.node)).astype(np.int64))
        self._csources = csources
        self._ssources = ssources
        for src in ssources:
            tail = src.levels[src.n_shared :] + ([src.rest] if src.rest is not None else [])
            src.tail = (
                (tail[0] if len(tail) == 1 else g.and_all(tail)) if len(src.clauses) == 1 and tail else None
            )
        self._chains = [tuple(src.levels) for src in ssources]
        self._act_chains = [tuple(src.levels[: src.n_shared]) for src in ssources]
        self._fns.ensure()
        self._p0_disjoint = self._disjoint_writes(ssources)
        self._fns.hoist = self._hoisted(ssources)
        self._cobs = cobs
        self._agent_slots = [
            [(slot_of[(i, k)], n) for k, n in enumerate(sizes)] for i, sizes in enumerate(self.obs_sizes)
        ]
        self._fns.ensure()

    def _cvalue(self, ir: Any) -> CValue:
        g = self._graph
        op = ir[0] if isinstance(ir, list) and ir else None
        if op == "dist":
            return CValue("dist", entries=[(g.from_ir(k), g.from_ir(p)) for k, p in ir[1]])
        if op == "uniform":
            return CValue("uniform")
        if op == "dtab":
            return CValue("dtab", table=ir[1], idx=[g.from_ir(i) for i in ir[2]])
        return CValue("val", node=g.from_ir(ir))

    @staticmethod
    def _value_nodes(cv: CValue) -> list[int]:
        return ([cv.node] if cv.kind == "val" else []) + [n for kp in cv.entries for n in kp] + list(cv.idx)

    @staticmethod
    def _tab_value(cv: CValue, tab: opt.Tabulator) -> None:
        if cv.kind == "val":
            cv.node = tab(cv.node)  # type: ignore[assignment]
        cv.entries = [(tab(k), tab(p)) for k, p in cv.entries]  # type: ignore[misc]
        cv.idx = [tab(i) for i in cv.idx]  # type: ignore[misc]

    def _finish_value(self, cv: CValue, size: int) -> None:
        g = self._graph
        if cv.kind == "val":
            op, arg, _ = g.nodes[cv.node]
            if op == "c":
                v = int(np.asarray(arg).astype(np.int64))
                cv.in_range = 0 <= v < size
            elif op == "lut":
                t = np.asarray(g.luts[arg]).astype(np.int64)
                cv.in_range = bool(t.size) and int(t.min()) >= 0 and int(t.max()) < size
            elif op == "s":
                cv.in_range = self._sizes[arg] <= size
        elif cv.kind == "dist" and all(g.is_const(k) and g.is_const(p) for k, p in cv.entries):
            out = np.zeros((1, size))
            r = np.arange(1)
            for k, p in cv.entries:
                kk = np.broadcast_to(np.asarray(g.value(k)).astype(np.int64), (1,))
                pp = np.broadcast_to(np.asarray(g.value(p), dtype=float), (1,))
                if kk[0] < 0 or kk[0] >= size:
                    cv.error = RangeError(f"a value {int(kk[0])} is outside its variable's domain", 0)
                    return
                out[r, kk] += pp
            if np.abs(out.sum(axis=1) - 1.0)[0] > 1e-9:
                cv.error = ProbabilityError(
                    f"a distribution's probabilities sum to {out[0].sum():g}, not 1", 0
                )
                return
            cv.cum = np.cumsum(out[0])

    def _eval_synthetic(self, nid: int, s: np.ndarray, a1: np.ndarray, rows: int) -> Any:
        self._fns.ensure()
        return Ctx(self._fns, s, a1, rows).val(nid)

    def _full_ctx(self, s: np.ndarray, a: np.ndarray) -> Ctx:
        a1 = np.add(a.T, 1, order="C", dtype=np.int64)
        return Ctx(self._fns, s, a1, s.shape[0])

    @staticmethod
    def _as_state(s: Any) -> np.ndarray:
        s = np.asarray(s)
        if s.dtype != np.int64:
            return s.astype(np.int64, order="F")
        return s if s.flags.f_contiguous else np.asfortranarray(s)

    # ------------------------------------------------------------------ transitions
    def transition(
        self, s: np.ndarray, a: np.ndarray, brancher: Brancher
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next states for rows (s, a). Returns (parent row, next state, weight).

        With a :class:`Sampler` there is one output row per input row and weight 1."""
        s = self._as_state(s)
        a = np.asarray(a, dtype=np.int64)
        if type(brancher) is Sampler:
            return self._transition_sampled(s, a, brancher.rng)
        return self._transition_exact(s, a, brancher)

    # -- exact expansion (and any other brancher): the documented algorithm, on the full batch
    def _transition_exact(
        self, s: np.ndarray, a: np.ndarray, brancher: Brancher
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = s.shape[0]
        w = Work(s, a, np.ones(rows), np.arange(rows), self._full_ctx(s, a))
        for src in self._csources:
            if src.agent >= 0:
                active = w.a[:, src.agent] == src.action
                if not active.any():
                    continue
            else:
                active = np.ones(w.s.shape[0], dtype=bool)
            if src.pre is not None and not np.any(w.ctx.val(src.pre)):
                continue  # no clause can apply on any row: the effect does nothing
            try:
                self._apply_exact(w, src, active, brancher)
            except RuntimeModelError as exc:
                exc.source = exc.source or src.label
                raise
        return w.parent, self._resolve_exact(w), w.weight

    def _apply_exact(self, w: Work, src: CSource, active: np.ndarray, brancher: Brancher) -> None:
        n = w.s.shape[0]
        sel = np.full(n, -1)
        open_ = active.copy()
        for ci, clause in enumerate(src.clauses):
            g = open_ if clause.guard is None else open_ & np.broadcast_to(w.ctx.val(clause.guard), (n,))
            sel[g] = ci
            open_ &= ~g
        for ci, clause in enumerate(src.clauses):
            n = w.s.shape[0]
            in_clause = sel == ci
            if not in_clause.any():
                continue
            if len(clause.branches) == 1:
                choice = np.zeros(n, dtype=np.int64)
            else:
                probs = np.stack(
                    [np.broadcast_to(np.asarray(w.ctx.val(b.prob), float), (n,)) for b in clause.branches],
                    axis=1,
                )
                bad = in_clause & (np.abs(probs.sum(axis=1) - 1.0) > 1e-9)
                if bad.any():
                    row = int(np.flatnonzero(bad)[0])
                    raise _branch_sum_error(src.label, probs[row].sum(), int(w.parent[row]))
                probs = np.where(in_clause[:, None], probs, 0.0)
                probs[~in_clause, 0] = 1.0
                parent, choice, p = brancher.choose(probs)
                if parent is not None:
                    assert p is not None
                    w.expand(self, parent, p)
                    sel = sel[parent]
                    in_clause = in_clause[parent]
                    n = w.s.shape[0]
            for bi, branch in enumerate(clause.branches):
                mask = in_clause & (choice == bi)
                if not mask.any():
                    continue
                for write in branch.writes:
                    size = self._sizes[write.var]
                    cv = write.value
                    if cv.kind != "val":
                        try:
                            probs = self._dist_matrix(cv, w.ctx, n, size, mask)
                        except RangeError as exc:  # name the variable the drawn value is for
                            if exc.value is None:
                                raise
                            raise range_error(
                                self.model, write.var, exc.value, int(w.parent[exc.row])
                            ) from None
                        probs[~mask] = 0.0
                        probs[~mask, 0] = 1.0
                        parent, vals, p = brancher.choose(probs)
                        if parent is not None:
                            assert p is not None
                            w.expand(self, parent, p)
                            mask, sel, in_clause, choice = (
                                mask[parent],
                                sel[parent],
                                in_clause[parent],
                                choice[parent],
                            )
                            n = w.s.shape[0]
                        w.record(write.var, vals.astype(np.int64), mask, src.priority, src.label)
                    else:
                        vals = np.broadcast_to(np.asarray(w.ctx.val(cv.node)).astype(np.int64), (n,)).copy()
                        bad = mask & ((vals < 0) | (vals >= size))
                        if bad.any():
                            row = int(np.flatnonzero(bad)[0])
                            raise range_error(self.model, write.var, int(vals[row]), int(w.parent[row]))
                        w.record(write.var, vals, mask, src.priority, src.label)

    def _resolve_exact(self, w: Work) -> np.ndarray:
        out = w.s.copy(order="F")
        by_var: dict[int, list[tuple[np.ndarray, np.ndarray, int, str]]] = {}
        for var, vals, mask, priority, label in w.current_writes():
            by_var.setdefault(var, []).append((vals, mask, priority, label))
        for var, items in by_var.items():
            ruled = np.zeros(out.shape[0], dtype=bool)
            for priority in (1, 0):
                written = np.zeros(out.shape[0], dtype=bool)
                value = np.zeros(out.shape[0], dtype=np.int64)
                first = np.full(out.shape[0], -1)  # per row: the item that wrote it first
                for k, (vals, mask, pr, label) in enumerate(items):
                    if pr != priority:
                        continue
                    m = mask & ~ruled
                    clash = m & written & (value != vals)
                    if clash.any():
                        row = int(np.flatnonzero(clash)[0])
                        raise self._conflict(var, items[first[row]][3], label, int(w.parent[row]))
                    first[m & ~written] = k
                    value = np.where(m, vals, value)
                    written |= m
                out[written, var] = value[written]
                ruled |= written
        return out

    def _conflict(self, var: int, first: str, label: str, row: int) -> ConflictError:
        name = self.model.variables[var].name
        return ConflictError(
            f"conflicting writes to '{name}' in one step: {first} and {label} write different values",
            row,
            var,
            (first, label),
        )  # rows keep their parent index, so the caller can show the state

    def _dist_matrix(
        self, cv: CValue, ctx: Ctx, rows: int, size: int, active: np.ndarray | None = None
    ) -> np.ndarray:
        """:func:`distribution` of a compiled value (the same numpy operations)."""
        if cv.kind == "uniform":
            return np.full((rows, size), 1.0 / size)
        if cv.kind == "dtab":
            tab = self.tables[cv.table]
            idx = tuple(np.asarray(ctx.val(i)).astype(np.int64) for i in cv.idx)
            return np.broadcast_to(tab[idx], (rows, size)).astype(float)
        out = np.zeros((rows, size))
        r = np.arange(rows)
        if cv.kind == "dist":
            for key, prob in cv.entries:
                k = np.broadcast_to(np.asarray(ctx.val(key)).astype(np.int64), (rows,))
                p = np.broadcast_to(np.asarray(ctx.val(prob), dtype=float), (rows,))
                k = check_range(k, size, active)
                out[r, k] += p  # (r, k) pairs are distinct: the same as np.add.at
            bad = np.abs(out.sum(axis=1) - 1.0) > 1e-9
            if active is not None:
                bad &= active
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise ProbabilityError(
                    f"a distribution's probabilities sum to {out[row].sum():g}, not 1", row
                )
            return out
        k = np.broadcast_to(np.asarray(ctx.val(cv.node)).astype(np.int64), (rows,))
        k = check_range(k, size, active)
        out[r, k] = 1.0
        return out

    # -- sampling: effects on their prefilter rows only, sparse writes
    def _transition_sampled(
        self, s: np.ndarray, a: np.ndarray, rng: np.random.Generator, ctx: Ctx | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = s.shape[0]
        if ctx is None:
            ctx = self._full_ctx(s, a)
        groups: dict[tuple[int, ...], Ctx | None] = {(): ctx}
        writes: list[tuple[int, np.ndarray | None, np.ndarray, int, str, int]] = []
        src = None
        try:
            for src, chain, act in zip(self._ssources, self._chains, self._act_chains, strict=False):
                if src.tail is not None:
                    actx = groups.get(act, MISSING)
                    if actx is MISSING:
                        actx = self._rows_of(act, groups)
                    if actx is None:
                        continue
                    if actx.n <= SHARED_ROWS:
                        # few rows satisfy the action conditions: evaluate the rest of the guard
                        # there, where effects with the same action conditions share the memo
                        mask = actx.val(src.tail)
                        if mask.ndim == 0:
                            if mask:
                                self._clause_sampled(src, src.clauses[0], actx, rng, writes)
                            continue
                        local = np.flatnonzero(mask)
                        if local.size:
                            cctx = actx if local.size == actx.n else actx.sub(local)
                            self._clause_sampled(src, src.clauses[0], cctx, rng, writes)
                        continue
                sctx = groups.get(chain, MISSING)
                if sctx is MISSING:
                    sctx = self._rows_of(chain, groups)
                if sctx is not None:
                    self._apply_sampled(src, sctx, rng, writes)
        except RuntimeModelError as exc:  # name the effect that failed (a fused one by the row's action)
            if src is not None and exc.source is None:
                exc.source = row_label(src.label if src.labels is None else src, ctx.a1, exc.row)
            raise
        return np.arange(n), self._resolve_sparse(s, writes, ctx.a1), np.ones(n)

    def _rows_of(self, chain: tuple[int, ...], groups: dict[tuple[int, ...], Any]) -> Ctx | None:
        """The context of the rows where every level of ``chain`` holds (None: no row)."""
        head = chain[:-1]
        parent = groups.get(head, MISSING)
        if parent is MISSING:
            parent = self._rows_of(head, groups)
        out: Ctx | None = None
        if parent is not None:
            mask = parent.val(chain[-1])
            if mask.ndim == 0:
                out = parent if mask else None
            else:
                local = np.flatnonzero(mask)
                if local.size == parent.n:
                    out = parent
                elif local.size:
                    out = parent.sub(local)
                    out.chain = chain
        groups[chain] = out
        return out

    def _apply_sampled(self, src: CSource, sctx: Ctx, rng: np.random.Generator, writes: list[Any]) -> None:
        m = sctx.n
        clauses = src.clauses
        if len(clauses) == 1:
            cctx = sctx
            if src.rest is not None:
                gm = sctx.val(src.rest)
                if gm.ndim == 0:
                    if not gm:
                        return
                else:
                    local = np.flatnonzero(gm)
                    if local.size == 0:
                        return
                    if local.size < m:
                        cctx = sctx.sub(local)
            self._clause_sampled(src, clauses[0], cctx, rng, writes)
            return
        open_ = np.ones(m, dtype=bool)
        for clause in clauses:
            gm = (
                open_.copy()
                if clause.guard is None
                else open_ & np.broadcast_to(sctx.val(clause.guard), (m,))
            )
            open_ &= ~gm
            if gm.any():
                local = np.flatnonzero(gm)
                self._clause_sampled(src, clause, sctx if local.size == m else sctx.sub(local), rng, writes)

    def _clause_sampled(
        self, src: CSource, clause: CClause, cctx: Ctx, rng: np.random.Generator, writes: list[Any]
    ) -> None:
        branches = clause.branches
        if len(branches) == 1:
            for write in branches[0].writes:
                self._write_sampled(src, write, cctx, rng, writes)
            return
        m = cctx.n
        choice = self._choose(src, clause, cctx, rng)
        for bi, branch in enumerate(branches):
            if not branch.writes:
                continue
            local = np.flatnonzero(choice == bi)
            if local.size == 0:
                continue
            bctx = cctx if local.size == m else cctx.sub(local)
            for write in branch.writes:
                self._write_sampled(src, write, bctx, rng, writes)

    def _choose(self, src: CSource, clause: CClause, cctx: Ctx, rng: np.random.Generator) -> np.ndarray:
        m = cctx.n
        if clause.probs is not None:
            if abs(clause.probs_sum - 1.0) > 1e-9:
                raise _branch_sum_error(source_label(src, cctx, 0), clause.probs_sum, cctx.global_row(0))
            return draw(clause.probs, rng.random(m))
        ps = [np.broadcast_to(np.asarray(cctx.val(b.prob), float), (m,)) for b in clause.branches]
        if len(ps) == 2:
            total = ps[0] + ps[1]
            bad = np.abs(total - 1.0) > 1e-9
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise _branch_sum_error(source_label(src, cctx, row), total[row], cctx.global_row(row))
            return (rng.random(m) * total >= ps[0]).astype(np.int64)
        probs = np.stack(ps, axis=1)
        bad = np.abs(probs.sum(axis=1) - 1.0) > 1e-9
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise _branch_sum_error(source_label(src, cctx, row), probs[row].sum(), cctx.global_row(row))
        return draw_rows(probs, rng.random(m))

    def _write_sampled(
        self, src: CSource, write: CWrite, bctx: Ctx, rng: np.random.Generator, writes: list[Any]
    ) -> None:
        cv = write.value
        m = bctx.n
        if cv.kind == "val":
            vals = np.asarray(bctx.val(cv.node)).astype(np.int64, copy=False)
            if vals.ndim == 0:
                vals = np.broadcast_to(vals, (m,))
            if not cv.in_range:
                size = self._sizes[write.var]
                bad = (vals < 0) | (vals >= size)
                if bad.any():
                    row = int(np.flatnonzero(bad)[0])
                    raise range_error(self.model, write.var, int(vals[row]), bctx.global_row(row))
        else:
            try:
                vals = self._sample(cv, bctx, self._sizes[write.var], rng)
            except RangeError as exc:  # name the variable the drawn value is for
                if exc.value is None:
                    raise
                raise range_error(self.model, write.var, exc.value, exc.row) from None
        writes.append(
            (write.var, bctx.rows, vals, src.priority, src.label if src.labels is None else src, src.agent)
        )

    def _sample(self, cv: CValue, ctx: Ctx, size: int, rng: np.random.Generator) -> np.ndarray:
        """One value per row of ``ctx`` drawn from a compiled value or distribution."""
        m = ctx.n
        if cv.kind == "val":
            k = np.asarray(ctx.val(cv.node)).astype(np.int64, copy=False)
            if k.ndim == 0:
                k = np.broadcast_to(k, (m,))
            if not cv.in_range:
                bad = (k < 0) | (k >= size)
                if bad.any():
                    row = int(np.flatnonzero(bad)[0])
                    raise RangeError(
                        f"a value {int(k[row])} is outside its variable's domain",
                        ctx.global_row(row),
                        int(k[row]),
                    )
            return k
        if cv.kind == "uniform":
            return np.minimum((rng.random(m) * size).astype(np.int64), size - 1)
        if cv.cum is not None:
            return draw(cv.cum, rng.random(m))
        if cv.error is not None:
            raise type(cv.error)(cv.error.detail, ctx.global_row(0))
        try:
            probs = self._dist_matrix(cv, ctx, m, size)
        except RuntimeModelError as exc:
            exc.row = ctx.global_row(exc.row)
            raise
        return draw_rows(probs, rng.random(m))

    def _fuse(self, csources: list[CSource]) -> list[CSource]:
        """The sources for sampling: an agent's single-effect actions whose effects have the same
        shape (clauses, branches, written variables) become one source over the union of their
        rows; each expression is ``if(a == k1, e1, if(a == k2, e2, ...))`` (tabulated later)."""
        per_action: dict[tuple[int, int], int] = {}
        for src in csources:
            per_action[(src.agent, src.action)] = per_action.get((src.agent, src.action), 0) + 1

        def shape(src: CSource) -> Any:
            return (
                src.agent,
                tuple(
                    (
                        c.guard is None,
                        tuple(
                            tuple(
                                (w.var, w.value.kind, len(w.value.entries), w.value.table, len(w.value.idx))
                                for w in b.writes
                            )
                            for b in c.branches
                        ),
                    )
                    for c in src.clauses
                ),
            )

        groups: dict[Any, list[CSource]] = {}
        order: list[Any] = []
        for src in csources:
            if src.priority == 0 and src.agent >= 0 and per_action[(src.agent, src.action)] == 1:
                key = shape(src)
                if key not in groups:
                    groups[key] = []
                    order.append(("group", key))
                groups[key].append(src)
            else:
                order.append(("one", src))
        out: list[CSource] = []
        for kind, item in order:
            if kind == "one":
                out.append(item)
                continue
            members = groups[item]
            fused = self._fused(members) if len(members) > 1 else None
            if fused is None:
                out.extend(members)
            else:
                out.append(fused)
        return out

    def _fused(self, members: list[CSource]) -> CSource | None:
        g = self._graph
        agent = members[0].agent
        a1 = g.add("a1", agent)
        actions = [m.action for m in members]
        ok = [True]

        def sel(nodes: list[int]) -> int:
            out = nodes[-1]
            for act, nd in zip(reversed(actions[:-1]), reversed(nodes[:-1]), strict=True):
                out = g.add("if", None, (g.add("==", None, (a1, g.const(np.int64(act + 1)))), nd, out))
            want = {g.dtypes[n] for n in nodes}
            if len(want) != 1 or g.dtypes[out] not in want or None in want:
                ok[0] = False
            return out

        def value(vals: list[CValue]) -> CValue:
            v0 = vals[0]
            if v0.kind == "val":
                return CValue("val", node=sel([v.node for v in vals]))
            return CValue(
                v0.kind,
                entries=[
                    (sel([v.entries[j][0] for v in vals]), sel([v.entries[j][1] for v in vals]))
                    for j in range(len(v0.entries))
                ],
                table=v0.table,
                idx=[sel([v.idx[j] for v in vals]) for j in range(len(v0.idx))],
            )

        clauses = []
        for ci, c0 in enumerate(members[0].clauses):
            cls = [m.clauses[ci] for m in members]
            guard = None if c0.guard is None else sel([c.guard for c in cls])  # type: ignore[misc]
            branches = []
            for bi, b0 in enumerate(c0.branches):
                bs = [c.branches[bi] for c in cls]
                writes = [
                    CWrite(w0.var, value([b.writes[wi].value for b in bs])) for wi, w0 in enumerate(b0.writes)
                ]
                branches.append(CBranch(sel([b.prob for b in bs]), writes))
            clauses.append(CClause(guard, branches))
        if not ok[0]:
            return None
        atom = g.lut(np.isin(np.arange(-1, len(self.model.agents[agent].actions)), actions), a1)
        levels, rest = opt.prefilter(g, atom, [c.guard for c in clauses], self.n_agents)
        return CSource(
            agent,
            -1,
            0,
            members[0].label,
            clauses,
            atom,
            levels,
            rest,
            actions=frozenset(actions),
            labels={m.action: m.label for m in members},
        )

    def _hoisted(self, sources: list[CSource]) -> dict[int, int]:
        """Keys (mixed-radix table indices) that the row-subset evaluations of at least
        ``HOIST_USES`` sources need: computed once per call on the rows all of them share (the
        longest common prefix of their shared prefilter levels) and gathered from there."""
        g = self._graph
        uses: dict[int, int] = {}
        prefix: dict[int, tuple[int, ...]] = {}
        for src in sources:
            act = tuple(src.levels[: src.n_shared])
            roots = [src.tail, src.rest] + [c.guard for c in src.clauses]
            for cl in src.clauses:
                for b in cl.branches:
                    roots.append(b.prob)
                    roots += [n for w in b.writes for n in self._value_nodes(w.value)]
            seen: set[int] = set()
            stack = [r for r in roots if r is not None]
            while stack:
                k = stack.pop()
                if k in seen:
                    continue
                seen.add(k)
                stack.extend(g.nodes[k][2])
            for k in seen:
                if g.nodes[k][0] == "mad":
                    uses[k] = uses.get(k, 0) + 1
                    old = prefix.get(k, act)
                    common = 0
                    while common < min(len(old), len(act)) and old[common] == act[common]:
                        common += 1
                    prefix[k] = act[:common]
        return {k: len(prefix[k]) for k, n in uses.items() if n >= HOIST_USES}

    @staticmethod
    def _disjoint_writes(csources: list[CSource]) -> dict[int, bool]:
        """Per variable: are its agents' writes row-disjoint by construction (one agent only;
        per action one effect, whose clauses and branches partition the rows, each writing the
        variable at most once)? Then they cannot conflict and need no check."""
        sites: dict[int, list[tuple[int, frozenset[int], int, int, int]]] = {}
        for k, src in enumerate(csources):
            if src.priority != 0:
                continue
            for ci, clause in enumerate(src.clauses):
                for bi, branch in enumerate(clause.branches):
                    for w in branch.writes:
                        sites.setdefault(w.var, []).append((src.agent, src.actions, k, ci, bi))
        out = {}
        for var, lst in sites.items():
            ok = len({x[0] for x in lst}) == 1
            by_action: dict[int, set[int]] = {}
            seen: set[tuple[int, int, int]] = set()
            for _, actions, k, ci, bi in lst:
                for action in actions:
                    by_action.setdefault(action, set()).add(k)
                if (k, ci, bi) in seen:
                    ok = False
                seen.add((k, ci, bi))
            out[var] = ok and all(len(v) == 1 for v in by_action.values())
        return out

    def _resolve_sparse(
        self,
        s: np.ndarray,
        writes: list[tuple[int, np.ndarray | None, np.ndarray, int, Any, int]],
        a1: np.ndarray,
    ) -> np.ndarray:
        """The write semantics of :meth:`_resolve_exact` on sparse (rows, values) writes."""
        out = s.copy(order="F")
        by_var: dict[int, list[tuple[np.ndarray | None, np.ndarray, int, str]]] = {}
        for var, rows, vals, priority, label, _ in writes:
            by_var.setdefault(var, []).append((rows, vals, priority, label))
        for var, items in by_var.items():
            col = out[:, var]
            if len(items) == 1:
                scatter(col, items[0][0], items[0][1])
                continue
            ruled = [it for it in items if it[2] == 1]
            agents = [it for it in items if it[2] == 0]
            if (
                len(agents) > 1
                and not self._p0_disjoint.get(var, False)
                and not rows_disjoint(agents, col.shape[0])
            ):
                self._resolve_checked(var, col, ruled, agents, a1)
                continue
            for rows, vals, _, _ in agents:  # disjoint: no conflict possible; rules override
                scatter(col, rows, vals)
            if len(ruled) == 1 or rows_disjoint(ruled, col.shape[0]):
                for rows, vals, _, _ in ruled:
                    scatter(col, rows, vals)
            elif ruled:
                self._resolve_checked(var, col, ruled, [], a1)
        return out

    def _resolve_checked(
        self, var: int, col: np.ndarray, ruled_items: list[Any], agent_items: list[Any], a1: np.ndarray
    ) -> None:
        n = col.shape[0]
        ruled: np.ndarray | None = None
        for mine in (ruled_items, agent_items):
            if not mine:
                continue
            written = np.zeros(n, dtype=bool)
            value = np.zeros(n, dtype=np.int64)
            first = np.full(n, -1)  # per row: the item that wrote it first
            for k, (rows, vals, _, label) in enumerate(mine):
                if rows is None:
                    rows = np.arange(n)
                if ruled is not None:
                    keep = ~ruled[rows]
                    rows, vals = rows[keep], vals[keep]
                old = written[rows]
                if old.any():
                    clash = old & (value[rows] != vals)
                    if clash.any():
                        row = int(rows[np.flatnonzero(clash)[0]])
                        before = mine[first[row]][3]
                        raise self._conflict(var, row_label(before, a1, row), row_label(label, a1, row), row)
                    new = rows[~old]
                else:
                    new = rows
                first[new] = k
                value[rows] = vals
                written[rows] = True
            hit = np.flatnonzero(written)
            col[hit] = value[hit]
            ruled = written if ruled is None else (ruled | written)

    # ------------------------------------------------------------------ observations
    def observation_matrix(self, s_next: np.ndarray, a: np.ndarray, initial: bool = False) -> np.ndarray:
        """Joint observation distribution (rows x prod of every agent's observation tuples).

        Joint index: agents in order, last agent fastest; within an agent, last variable fastest."""
        s = self._as_state(s_next)
        rows = s.shape[0]
        ctx = self._full_ctx(s, np.asarray(a, dtype=np.int64))
        dims = [self.obs_sizes[i][k] for i, k in self.obs_slots]
        out = np.ones((rows, *dims)) if dims else np.ones((rows,))
        for fn in self._cobs:
            member_dims = fn.dims
            probs = self._obs_matrix(fn, ctx, rows, fn.size, initial).reshape(rows, *member_dims)
            axes = list(fn.slots)
            shape = [rows] + [1] * len(dims)
            for ax, d in zip(axes, member_dims, strict=True):
                shape[1 + ax] = d
            order = np.argsort(axes)
            probs = np.transpose(probs, [0, *(1 + order)])
            out = out * probs.reshape(shape)
        return out.reshape(rows, -1)

    def _obs_matrix(self, fn: CObs, ctx: Ctx, rows: int, size: int, initial: bool) -> np.ndarray:
        if initial and fn.initial is not None:
            return self._dist_matrix(fn.initial, ctx, rows, size)
        result = np.zeros((rows, size))
        open_ = np.ones(rows, dtype=bool)
        for cond, cv in fn.cases:
            c = open_ if cond is None else open_ & np.broadcast_to(ctx.val(cond), (rows,))
            if c.any():
                result[c] = self._dist_matrix(cv, ctx, rows, size, c)[c]
            open_ &= ~c
        if open_.any():
            raise MacdecError("an observation has no case for some state (add an 'else' case)")
        return result

    def _obs_function(self, fn: Any, env: dict[str, Any], rows: int, size: int, initial: bool) -> np.ndarray:
        """Probability matrix of one model observation function, on a plain IR environment."""
        if initial and fn.initial is not None:
            return distribution(fn.initial, env, rows, size)
        result = np.zeros((rows, size))
        open_ = np.ones(rows, dtype=bool)
        for case in fn.cases:
            cond = open_ if case.cond is None else open_ & np.broadcast_to(evaluate(case.cond, env), (rows,))
            if cond.any():
                result[cond] = distribution(case.value, env, rows, size, cond)[cond]
            open_ &= ~cond
        if open_.any():
            raise MacdecError("an observation has no case for some state (add an 'else' case)")
        return result

    def sample_observations(
        self,
        s_next: np.ndarray,
        a: np.ndarray,
        rng: np.random.Generator,
        initial: bool = False,
        a1: np.ndarray | None = None,
    ) -> np.ndarray:
        """Per-agent observation tuple indices (rows x agents), drawn jointly. ``a1`` may give
        the actions as the engine holds them (agents x rows, plus one), when already made."""
        s = self._as_state(s_next)
        rows = s.shape[0]
        if a1 is None:
            ctx = self._full_ctx(s, np.asarray(a, dtype=np.int64))
        else:
            ctx = Ctx(self._fns, s, a1, rows)
        values: list[Any] = [0] * len(self.obs_slots)
        for fn in self._cobs:
            if initial and fn.initial is not None:
                joint = self._sample(fn.initial, ctx, fn.size, rng)
            else:
                joint = self._sample_cases(fn, ctx, rng)
            if len(fn.members) == 1:
                values[fn.slots[0]] = joint
                continue
            for pos in range(len(fn.members) - 1, -1, -1):
                values[fn.slots[pos]] = joint % fn.dims[pos]
                joint = joint // fn.dims[pos]
        out = np.zeros((rows, self.n_agents), dtype=np.int64, order="F")
        for i, slots in enumerate(self._agent_slots):
            acc: Any = None
            for slot, size in slots:
                acc = values[slot] if acc is None else acc * size + values[slot]
            if acc is not None:
                out[:, i] = acc
        return out

    def _sample_cases(self, fn: CObs, ctx: Ctx, rng: np.random.Generator) -> np.ndarray:
        n = ctx.n
        cases = fn.cases
        if not cases:
            if n:
                raise MacdecError("an observation has no case for some state (add an 'else' case)")
            return np.zeros(0, dtype=np.int64)
        if cases[0][0] is None:
            return self._sample(cases[0][1], ctx, fn.size, rng)
        default = fn.default
        joint = np.zeros(n, dtype=np.int64) if default is None else np.full(n, default, dtype=np.int64)
        open_: np.ndarray | None = None
        for ci, (cond, cv) in enumerate(cases):
            if cond is None:
                if default is not None and ci == len(cases) - 1:
                    return joint
                assert open_ is not None
                hit = open_
            else:
                c = np.broadcast_to(ctx.val(cond), (n,))
                hit = c if open_ is None else open_ & c
            if hit.any():
                local = np.flatnonzero(hit)
                joint[local] = self._sample(cv, ctx if local.size == n else ctx.sub(local), fn.size, rng)
            if cond is None:
                return joint
            open_ = ~hit if open_ is None else open_ & ~hit
        if open_ is not None and open_.any():
            raise MacdecError("an observation has no case for some state (add an 'else' case)")
        return joint

    # ------------------------------------------------------------------ reward, initial state
    def sample_step(
        self, s: np.ndarray, a: np.ndarray, rng: np.random.Generator, reward: bool = True
    ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """Rewards (None without ``reward``), sampled next states and sampled observations of
        rows (s, a): the same values and draws as :meth:`reward`, then :meth:`transition` with
        a :class:`Sampler`, then :meth:`sample_observations`, with one evaluation context for
        the reward and the transition (a node both need is computed once) and the actions
        converted once."""
        s = self._as_state(s)
        a = np.asarray(a, dtype=np.int64)
        if self.kernel is not None:
            out = self.kernel.step(s, a, rng)
            if out is not None:
                return (out[0] if reward else None), out[1], out[2]
        ctx = self._full_ctx(s, a)
        r = self._reward(ctx, s.shape[0]) if reward else None
        _, s_next, _ = self._transition_sampled(s, a, rng, ctx)
        return r, s_next, self.sample_observations(s_next, a, rng, a1=ctx.a1)

    def reward(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        s = self._as_state(s)
        return self._reward(self._full_ctx(s, np.asarray(a, dtype=np.int64)), s.shape[0])

    def _reward(self, ctx: Ctx, rows: int) -> np.ndarray:
        total = np.zeros(rows)
        for term in self._rewards:
            assert term is not None
            total = total + np.broadcast_to(np.asarray(ctx.val(term)).astype(float), (rows,))
        return total

    def sample_initial(self, rows: int, rng: np.random.Generator) -> np.ndarray:
        s = np.zeros((rows, len(self.model.variables)), dtype=np.int64, order="F")
        sampler = Sampler(rng)
        for group in self.model.init:
            probs = np.broadcast_to(np.array([p for _, p in group.table]), (rows, len(group.table)))
            _, pick, _ = sampler.choose(np.asarray(probs))
            values = np.array([v for v, _ in group.table], dtype=np.int64)
            s[:, group.vars] = values[pick]
        return s

    def initial_support(self, limit: int = 1_000_000) -> tuple[np.ndarray, np.ndarray] | None:
        """All initial states with their probabilities, or None if there are more than ``limit``."""
        count = math.prod(len(g.table) for g in self.model.init)
        if count > limit:
            return None
        s = np.zeros((1, len(self.model.variables)), dtype=np.int64)
        p = np.ones(1)
        for group in self.model.init:
            k = len(group.table)
            values = np.array([v for v, _ in group.table], dtype=np.int64)
            probs = np.array([q for _, q in group.table])
            s = np.repeat(s, k, axis=0)
            s[:, group.vars] = np.tile(values, (len(p), 1))
            p = np.outer(p, probs).ravel()
        return s, p


def _branch_sum_error(label: str, total: float, row: int) -> ProbabilityError:
    """The error for an effect (``label``) whose branch probabilities sum to ``total`` on ``row``."""
    return ProbabilityError(f"the branch probabilities of an effect of {label} sum to {total:g}, not 1", row)
