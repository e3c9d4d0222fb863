"""The numeric engine: evaluates compiled IR with numpy over batches of states.

One implementation of the dynamics serves both uses: *sampling* (the simulator: one branch
drawn per row) and *exact expansion* (flat tensors and exact evaluation: every branch kept,
rows multiplied, weights carried). The difference is only the :class:`Brancher` passed in.

Write semantics (the documented meaning of several effects on one variable in one step): a
rule's write overrides agents' action writes; otherwise equal writes are fine and different
writes raise :class:`ConflictError`, as do two rules writing different values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MacdecError

_BIN = {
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
    if op in _BIN:
        return _BIN[op](evaluate(ir[1], env), evaluate(ir[2], env))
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


def distribution(ir: Any, env: dict[str, Any], rows: int, size: int, active: np.ndarray | None = None) -> np.ndarray:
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
            k = _check_range(k, size, active)
            np.add.at(out, (r, k), p)
        bad = np.abs(out.sum(axis=1) - 1.0) > 1e-9
        if active is not None:
            bad &= active
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ProbabilityError(f"a distribution's probabilities sum to {out[row].sum():g}, not 1", row)
        return out
    k = np.broadcast_to(np.asarray(evaluate(ir, env)).astype(np.int64), (rows,))
    k = _check_range(k, size, active)
    out[r, k] = 1.0
    return out


def _check_range(k: np.ndarray, size: int, active: np.ndarray | None) -> np.ndarray:
    bad = (k < 0) | (k >= size)
    if active is not None:
        bad = bad & active
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise RangeError(f"a value {int(k[row])} is outside its variable's domain", row)
    return np.clip(k, 0, size - 1)


class RuntimeModelError(MacdecError):
    """A problem that shows only when the model runs; ``row`` is the batch row it occurred in
    (the simulator adds the time step and the state to the message)."""

    def __init__(self, message: str, row: int = 0) -> None:
        self.row = row
        self.detail = message
        super().__init__(message)


class RangeError(RuntimeModelError):
    """A computed value lies outside the domain of the variable it is written to."""


class ConflictError(RuntimeModelError):
    """Two effects wrote different values to one variable in one step."""


class ProbabilityError(RuntimeModelError):
    """Probabilities computed during a run do not sum to 1."""


# ---------------------------------------------------------------------------- branching
class Brancher:
    """Chooses among branches with given probabilities; see the module docstring."""

    exact = False

    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        """Return (parent rows or None, chosen branch per row, probability per row or None)."""
        raise NotImplementedError


class Sampler(Brancher):
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        cum = np.cumsum(probs, axis=1)
        u = self.rng.random(probs.shape[0]) * cum[:, -1]
        idx = (u[:, None] >= cum).sum(axis=1)
        return None, np.minimum(idx, probs.shape[1] - 1), None


class Expander(Brancher):
    exact = True

    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        parent, idx = np.nonzero(probs > 0)
        return parent, idx, probs[parent, idx]


# ---------------------------------------------------------------------------- the engine
@dataclass
class _Work:
    s: np.ndarray
    a: np.ndarray
    weight: np.ndarray
    parent: np.ndarray
    writes: list[tuple[int, np.ndarray, np.ndarray, int, str]] = field(default_factory=list)

    def env(self, tables: dict[str, np.ndarray]) -> dict[str, Any]:
        return {"s": self.s, "a": self.a, "tables": tables}

    def expand(self, parent: np.ndarray, prob: np.ndarray) -> None:
        self.s = self.s[parent]
        self.a = self.a[parent]
        self.weight = self.weight[parent] * prob
        self.parent = self.parent[parent]
        self.writes = [(v, val[parent], m[parent], pr, src) for v, val, m, pr, src in self.writes]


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
            label = f"{model.agents[ae.agent].name}:{model.agents[ae.agent].actions[ae.action]}"
            for eff in ae.effects:
                self.sources.append((ae.agent, ae.action, eff, 0, label))
        for rule in model.rules:
            for eff in rule.effects:
                self.sources.append((-1, -1, eff, 1, f"rule {rule.name}"))
        # global observation-variable order: agent-major, variable-minor (last fastest)
        self.obs_slots = [(i, k) for i, sizes in enumerate(self.obs_sizes) for k in range(len(sizes))]

    # ------------------------------------------------------------------ transitions
    def transition(
        self, s: np.ndarray, a: np.ndarray, brancher: Brancher
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next states for rows (s, a). Returns (parent row, next state, weight).

        With a :class:`Sampler` there is one output row per input row and weight 1."""
        s = np.asarray(s, dtype=np.int64)
        a = np.asarray(a, dtype=np.int64)
        rows = s.shape[0]
        w = _Work(s, a, np.ones(rows), np.arange(rows))
        for agent, action, effect, priority, label in self.sources:
            if agent >= 0:
                active = w.a[:, agent] == action
                if not active.any():
                    continue
            else:
                active = np.ones(w.s.shape[0], dtype=bool)
            self._apply_effect(w, effect, active, priority, label, brancher)
        return w.parent, self._resolve(w), w.weight

    def _apply_effect(self, w: _Work, effect: Any, active: np.ndarray, priority: int, label: str,
                      brancher: Brancher) -> None:
        env = w.env(self.tables)
        n = w.s.shape[0]
        sel = np.full(n, -1)
        open_ = active.copy()
        for ci, clause in enumerate(effect.clauses):
            g = open_ if clause.guard is None else open_ & np.broadcast_to(evaluate(clause.guard, env), (n,))
            sel[g] = ci
            open_ &= ~g
        for ci, clause in enumerate(effect.clauses):
            env = w.env(self.tables)
            n = w.s.shape[0]
            if not (sel == ci).any():
                continue
            in_clause = sel == ci
            if len(clause.branches) == 1:
                choice = np.zeros(n, dtype=np.int64)
            else:
                probs = np.stack([np.broadcast_to(np.asarray(evaluate(b.prob, env), float), (n,))
                                  for b in clause.branches], axis=1)
                bad = in_clause & (np.abs(probs.sum(axis=1) - 1.0) > 1e-9)
                if bad.any():
                    row = int(np.flatnonzero(bad)[0])
                    raise ProbabilityError(
                        f"the branch probabilities of an effect of {label} sum to {probs[row].sum():g}, not 1",
                        int(w.parent[row]))
                probs = np.where(in_clause[:, None], probs, 0.0)
                probs[~in_clause, 0] = 1.0
                parent, choice, p = brancher.choose(probs)
                if parent is not None:
                    assert p is not None
                    w.expand(parent, p)
                    sel = sel[parent]
                    in_clause = in_clause[parent]
                    env = w.env(self.tables)
                    n = w.s.shape[0]
            for bi, branch in enumerate(clause.branches):
                mask = in_clause & (choice == bi)
                if not mask.any():
                    continue
                for write in branch.writes:
                    size = int(self.sizes[write.var])
                    value = write.value
                    if isinstance(value, list) and value and value[0] in ("dist", "uniform", "dtab"):
                        probs = distribution(value, env, n, size, mask)
                        probs[~mask] = 0.0
                        probs[~mask, 0] = 1.0
                        parent, vals, p = brancher.choose(probs)
                        if parent is not None:
                            assert p is not None
                            w.expand(parent, p)
                            mask, sel, in_clause, choice = mask[parent], sel[parent], in_clause[parent], choice[parent]
                            env = w.env(self.tables)
                            n = w.s.shape[0]
                        w.writes.append((write.var, vals.astype(np.int64), mask, priority, label))
                    else:
                        vals = np.broadcast_to(np.asarray(evaluate(value, env)).astype(np.int64), (n,)).copy()
                        bad = mask & ((vals < 0) | (vals >= size))
                        if bad.any():
                            row = int(np.flatnonzero(bad)[0])
                            raise _range_error(self.model, write.var, int(vals[row]), int(w.parent[row]))
                        w.writes.append((write.var, vals, mask, priority, label))

    def _resolve(self, w: _Work) -> np.ndarray:
        out = w.s.copy()
        by_var: dict[int, list[tuple[np.ndarray, np.ndarray, int, str]]] = {}
        for var, vals, mask, priority, label in w.writes:
            by_var.setdefault(var, []).append((vals, mask, priority, label))
        for var, items in by_var.items():
            ruled = np.zeros(out.shape[0], dtype=bool)
            for priority in (1, 0):
                written = np.zeros(out.shape[0], dtype=bool)
                value = np.zeros(out.shape[0], dtype=np.int64)
                first_label: dict[int, str] = {}
                for vals, mask, pr, label in items:
                    if pr != priority:
                        continue
                    m = mask & ~ruled
                    clash = m & written & (value != vals)
                    if clash.any():
                        row = int(np.flatnonzero(clash)[0])
                        name = self.model.variables[var].name
                        raise ConflictError(
                            f"conflicting writes to '{name}' in one step: "
                            f"{first_label.get(row, '?')} and {label} write different values",
                            int(w.parent[row]),
                        )  # rows keep their parent index, so the caller can show the state
                    for row in np.flatnonzero(m & ~written)[:1]:
                        first_label[int(row)] = label
                    value = np.where(m, vals, value)
                    written |= m
                out[written, var] = value[written]
                ruled |= written
        return out

    # ------------------------------------------------------------------ observations
    def observation_matrix(self, s_next: np.ndarray, a: np.ndarray, initial: bool = False) -> np.ndarray:
        """Joint observation distribution (rows x prod of every agent's observation tuples).

        Joint index: agents in order, last agent fastest; within an agent, last variable fastest."""
        rows = s_next.shape[0]
        env = {"s": s_next, "n": s_next, "a": a, "tables": self.tables}
        dims = [self.obs_sizes[i][k] for i, k in self.obs_slots]
        out = np.ones((rows, *dims)) if dims else np.ones((rows,))
        for fn in self.model.observations:
            member_dims = [self.obs_sizes[i][k] for i, k in fn.members]
            size = math.prod(member_dims)
            probs = self._obs_function(fn, env, rows, size, initial).reshape(rows, *member_dims)
            axes = [self.obs_slots.index((i, k)) for i, k in fn.members]
            shape = [rows] + [1] * len(dims)
            for ax, d in zip(axes, member_dims, strict=True):
                shape[1 + ax] = d
            order = np.argsort(axes)
            probs = np.transpose(probs, [0, *(1 + order)])
            out = out * probs.reshape(shape)
        return out.reshape(rows, -1)

    def _obs_function(self, fn: Any, env: dict[str, Any], rows: int, size: int, initial: bool) -> np.ndarray:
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

    def sample_observations(self, s_next: np.ndarray, a: np.ndarray, rng: np.random.Generator,
                            initial: bool = False) -> np.ndarray:
        """Per-agent observation tuple indices (rows x agents), drawn jointly."""
        rows = s_next.shape[0]
        env = {"s": s_next, "n": s_next, "a": a, "tables": self.tables}
        values = np.zeros((rows, len(self.obs_slots)), dtype=np.int64)
        sampler = Sampler(rng)
        for fn in self.model.observations:
            member_dims = [self.obs_sizes[i][k] for i, k in fn.members]
            probs = self._obs_function(fn, env, rows, math.prod(member_dims), initial)
            _, joint, _ = sampler.choose(probs)
            for pos in range(len(fn.members) - 1, -1, -1):
                slot = self.obs_slots.index(fn.members[pos])
                values[:, slot] = joint % member_dims[pos]
                joint = joint // member_dims[pos]
        out = np.zeros((rows, self.n_agents), dtype=np.int64)
        for slot, (i, k) in enumerate(self.obs_slots):
            stride = math.prod(self.obs_sizes[i][k + 1:])
            out[:, i] += values[:, slot] * stride
        return out

    # ------------------------------------------------------------------ reward, initial state
    def reward(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        env = {"s": s, "a": a, "tables": self.tables}
        total = np.zeros(s.shape[0])
        for term in self.model.rewards:
            total = total + np.broadcast_to(np.asarray(evaluate(term.value, env), float), (s.shape[0],))
        return total

    def sample_initial(self, rows: int, rng: np.random.Generator) -> np.ndarray:
        s = np.zeros((rows, len(self.model.variables)), dtype=np.int64)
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


def _range_error(model: Any, var: int, value: int, row: int) -> RangeError:
    v = model.variables[var]
    if v.kind == "range":
        text = f"value {value + v.offset} written to '{v.name}' is outside its domain {v.values[0]}..{v.values[-1]}"
    else:
        text = f"value index {value} written to '{v.name}' is outside its domain"
    return RangeError(text, row)


def describe_state(model: Any, state: np.ndarray) -> str:
    """``var=value, ...`` for one stored state row (for error messages and traces)."""
    return ", ".join(f"{v.name}={v.values[int(x)]}" for v, x in zip(model.variables, state, strict=True))
