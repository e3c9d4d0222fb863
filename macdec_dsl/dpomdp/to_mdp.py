"""to_mdp: a flat Dec-POMDP (:class:`FlatModel`) as readable macdec language text.

The text compiles back to the same tensors (``flat_tensors`` of the compiled text equals the
file's T, O, R and b0 up to rounding, checked by :func:`compare_to_flat`). What it contains:

* comments saying where the model came from (file, sha256, the file's own header comments) and
  which names had to change to become identifiers;
* ``type State = {...}; state s : State;`` and the initial distribution (``init s = x;``,
  ``init s ~ uniform;`` or ``init s ~ {x: p, ...};``);
* the agents' primitive actions: ``action listen;`` when every agent has it, else
  ``action listen for agent1;``. No options are declared, so every action is a one-step option:
  a Dec-POMDP is a MacDec-POMDP whose options are its primitive actions;
* one joint rule ``dynamics`` with one clause per distinct next-state distribution:
  ``when s == x and does(agent1, a) and does(agent2, b) -> s := {...};``. Rows (s, joint
  action) with the same distribution share a clause, their conditions joined by ``or`` (a
  few one-test parts per clause; more parts, or parts of several tests, give more clauses
  with the same distribution);
  rows that leave the state unchanged say ``skip``; the most common case is the ``else``;
* per agent ``observe o_agent1 : Obs for agent1 { initially -> o; when ... -> {...}; else
  -> ...; }`` from the agent's marginal O_i(o_i | joint action, s'). The language draws the
  agents' observations independently given (s', a), so the joint O must be the product of
  the marginals: a file whose O does not factorise is refused;
* ``reward r: match (agent1, agent2) { (a, b) -> if s == x then 1 else 0, ... };``.

Sets of states too long for an ``s == x or s == y ...`` chain are declared once as
``set Group1 : State = {...};`` and tested with ``exists(x in Group1: s == x)``.

Initial observation: a Dec-POMDP has none; like :func:`~macdec_dsl.dpomdp.to_model.flat_to_model`
every agent starts having "observed" its first observation (``initially -> o0;``), which is
the same in every state and so carries no information.

Numbers are printed as the shortest decimal within two ulps of the file's value (``0.85``
for a marginal that sums to ``0.8500000000000001``, ``0.07`` for an expected reward of
``0.06999999999999999``): exact up to rounding, and readable.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
import re
from collections import defaultdict
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .. import ast
from ..errors import MacdecError
from .flat import FlatModel, component_table
from .read import load_dpomdp_text, parse_dpomdp

__all__ = ["Converted", "compare_to_flat", "convert", "dpomdp_to_mdp", "flat_to_mdp"]

BUILTINS = frozenset(["min", "max", "does", "after", "at_start", "_"])
OR_CHAIN = 4
"""At most this many ``s == x`` tests in a row; longer sets of states become a named ``set``."""
CLAUSE_TERMS = 8
"""Parts of one test each (``does(agent1, a)``) are joined by ``or`` into one clause while the
clause has at most this many tests; a part of several tests gets a clause of its own (no
``a and b or c and d``: readers need not know that ``and`` binds tighter)."""
CLAUSE_PARTS = 4
"""... and at most this many parts."""
HEADER_COMMENT_LINES = 12


# ---- names ------------------------------------------------------------------------------------


class _Names:
    """One name space for every identifier of the program (the language has only one)."""

    def __init__(self) -> None:
        from ..parse import keywords

        self.taken: set[str] = set(keywords()) | BUILTINS
        self.renamed: list[tuple[str, str]] = []

    def claim(self, raw: str, prefix: str = "x", record: bool = True) -> str:
        """A fresh identifier for ``raw``; ``record``: list the change in the header comment."""
        ident = re.sub(r"\W", "_", raw, flags=re.ASCII)
        if not ident or ident[0].isdigit() or not ident.strip("_"):
            ident = f"{prefix}{ident}" if ident[:1].isdigit() else f"{prefix}_{ident}" if ident else prefix
        base, k = ident, 2
        while ident in self.taken:
            ident = f"{base}_{k}"
            k += 1
        self.taken.add(ident)
        if record and ident != raw:
            self.renamed.append((raw, ident))
        return ident


# ---- numbers and small AST helpers ----------------------------------------------------------


def _nice(x: float) -> float:
    """The shortest decimal within two ulps of ``x`` (``x`` itself when none is)."""
    x = float(x)
    if x == 0.0 or not math.isfinite(x):
        return 0.0 if x == 0.0 else x
    tol = 2 * math.ulp(x)
    for digits in range(1, 17):
        c = float(f"{x:.{digits}g}")
        if abs(c - x) <= tol:
            return c
    return x


def _num(x: float) -> ast.Num:
    x = float(x)
    if x.is_integer() and abs(x) < 2**53:
        return ast.Num(value=int(x))
    return ast.Num(value=x)


def _name(n: str) -> ast.Name:
    return ast.Name(name=n)


def _chain(op: str, parts: Sequence[ast.Expr | None]) -> ast.Expr | None:
    """``a op b op c`` (left-associative); ``None`` parts mean "true" and are dropped for ``and``."""
    items: list[ast.Expr] = []
    for p in parts:
        if p is None:
            if op == "or":
                return None  # something or true
            continue
        items.extend(_operands(op, p))
    if not items:
        return None
    out = items[0]
    for p in items[1:]:
        out = ast.Binary(op=op, left=out, right=p)  # type: ignore[arg-type]
    return out


def _operands(op: str, e: ast.Expr) -> list[ast.Expr]:
    """The operands of a chain ``a op b op c`` (``[e]`` for anything else)."""
    if isinstance(e, ast.Binary) and e.op == op:
        return [*_operands(op, e.left), *_operands(op, e.right)]
    return [e]


def _and(*parts: ast.Expr | None) -> ast.Expr | None:
    return _chain("and", list(parts))


def _true_if_none(e: ast.Expr | None) -> ast.Expr:
    return ast.Bool(value=True) if e is None else e


# ---- the converter ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Part:
    cond: ast.Expr | None
    terms: int


class _Writer:
    def __init__(self, flat: FlatModel, name: str, horizon: int) -> None:
        if not flat.observation_factorises():
            err = flat.observation_factorisation_error()
            raise MacdecError(
                "the joint observation probabilities O(o1, ..., on | a, s') of this model are not the "
                f"product of the agents' marginals (largest difference {err:.3g}): the macdec language "
                "draws each agent's observation independently given (s', a), so the model cannot be "
                "written as .mdp text (use `macdec compile` on the .dpomdp file instead)"
            )
        if not 0.0 < flat.discount <= 1.0:
            raise MacdecError(
                f"the discount {flat.discount:g} is outside (0, 1], which the language requires"
            )
        self.flat = flat
        self.horizon = horizon
        self.names = _Names()
        self.n = flat.n_agents
        self.S = flat.n_states
        self.ja_comps = component_table(flat.n_actions)  # (JA, n)
        self.JA = self.ja_comps.shape[0]
        # names, most-used first: they get the plain spelling when names collide
        self.agents = [self.names.claim(a, "agent") for a in flat.agents]
        self.state_type = self.names.claim("State", record=False)
        self.state_var = self.names.claim("s", record=False)
        self.rule = self.names.claim("dynamics", record=False)
        self.reward = self.names.claim("r", record=False)
        shared_obs = all(o == flat.observations[0] for o in flat.observations)
        if shared_obs:
            t = self.names.claim("Obs", record=False)
            self.obs_types = [t] * self.n
        else:
            self.obs_types = [self.names.claim(f"Obs_{a}", record=False) for a in self.agents]
        self.obs_vars = [self.names.claim(f"o_{a}", record=False) for a in self.agents]
        self.actions, self.action_decls = self._actions()
        self.states = [self.names.claim(s, "s") for s in flat.states]
        if shared_obs:
            values = [self.names.claim(o, "o") for o in flat.observations[0]]
            self.obs_values = [values] * self.n
        else:
            self.obs_values = [[self.names.claim(o, "o") for o in obs] for obs in flat.observations]
        self.sets: dict[frozenset[int], str] = {}
        self.set_decls: list[ast.SetDecl] = []
        self.domain = self.names.claim(name, "model", record=False)
        self.qvar = self.names.claim("x", record=False)  # after the file's names: they keep theirs

    # -- actions ---------------------------------------------------------------------------------
    def _actions(self) -> tuple[list[list[str]], list[tuple[str, list[int] | None]]]:
        """Per agent its action identifiers, and the declarations ``(name, agents or None)`` in an
        order that gives every agent its actions in the file's order."""
        flat = self.flat
        raw_all = [list(a) for a in flat.actions]
        if all(r == raw_all[0] for r in raw_all):
            idents = [self.names.claim(a, "a") for a in raw_all[0]]
            return [idents] * self.n, [(a, None) for a in idents]
        order = _merge_orders(raw_all)
        if order is not None and all(len(set(r)) == len(r) for r in raw_all):
            ident = {raw: self.names.claim(raw, "a") for raw in order}
            decls: list[tuple[str, list[int] | None]] = []
            for raw in order:
                having = [i for i in range(self.n) if raw in raw_all[i]]
                decls.append((ident[raw], None if len(having) == self.n else having))
            return [[ident[raw] for raw in r] for r in raw_all], decls
        # no declaration order fits every agent: one name per agent and action
        per_agent = [
            [self.names.claim(f"{self.agents[i]}_{a}", "a") for a in r] for i, r in enumerate(raw_all)
        ]
        decls2: list[tuple[str, list[int] | None]] = [(a, [i]) for i, r in enumerate(per_agent) for a in r]
        return per_agent, decls2

    # -- conditions ------------------------------------------------------------------------------
    def _state_cond(self, states: frozenset[int]) -> tuple[ast.Expr | None, int]:
        if len(states) == self.S:
            return None, 0
        rest = frozenset(range(self.S)) - states
        positive = len(states) <= len(rest)
        chosen = states if positive else rest
        if len(chosen) <= OR_CHAIN:
            op: Literal["==", "!="] = "==" if positive else "!="
            tests = [
                ast.Binary(op=op, left=_name(self.state_var), right=_name(self.states[k]))
                for k in sorted(chosen)
            ]
            return _chain("or" if positive else "and", tests), len(tests)
        group = self._set_of(chosen)
        test = ast.Quant(
            op="exists",
            var=ast.Ident(name=self.qvar),
            domain=group,
            body=ast.Binary(op="==", left=_name(self.state_var), right=_name(self.qvar)),
        )
        return (test if positive else ast.Unary(op="not", operand=test)), 1

    def _set_of(self, states: frozenset[int]) -> str:
        if states not in self.sets:
            name = self.names.claim(f"Group{len(self.sets) + 1}", record=False)
            self.sets[states] = name
            self.set_decls.append(
                ast.SetDecl(
                    name=ast.Ident(name=name),
                    of=self.state_type,
                    members=[ast.Ident(name=self.states[k]) for k in sorted(states)],
                )
            )
        return self.sets[states]

    def _agent_cond(self, i: int, acts: frozenset[int]) -> tuple[ast.Expr | None, int]:
        n_i = len(self.actions[i])
        if len(acts) == n_i:
            return None, 0

        def does(a: int) -> ast.Expr:
            return ast.Call(name="does", args=[_name(self.agents[i]), _name(self.actions[i][a])])

        if len(acts) <= n_i - len(acts):
            return _chain("or", [does(a) for a in sorted(acts)]), len(acts)
        rest = sorted(set(range(n_i)) - acts)
        return _chain("and", [ast.Unary(op="not", operand=does(a)) for a in rest]), len(rest)

    def _actions_cond(self, jas: Sequence[int]) -> tuple[ast.Expr | None, int]:
        rects = _rectangles(sorted({tuple(int(c) for c in self.ja_comps[ja]) for ja in jas}))
        conds, terms = [], 0
        for rect in rects:
            parts = [self._agent_cond(i, acts) for i, acts in enumerate(rect)]
            conds.append(_chain("and", [c for c, _ in parts]) if any(c for c, _ in parts) else None)
            terms += sum(t for _, t in parts)
        return _chain("or", conds), terms

    def _parts(self, pairs: list[tuple[int, int]]) -> list[_Part]:
        """Conditions covering exactly the (state, joint action) ``pairs``, as few tests as found."""
        best: list[_Part] | None = None
        for by_state in (False, True):
            groups: dict[int, set[int]] = defaultdict(set)
            for s, ja in pairs:
                if by_state:
                    groups[s].add(ja)
                else:
                    groups[ja].add(s)
            inverse: dict[frozenset[int], list[int]] = {}
            for key in sorted(groups):
                inverse.setdefault(frozenset(groups[key]), []).append(key)
            parts = []
            for members, keys in inverse.items():
                states, jas = (frozenset(keys), sorted(members)) if by_state else (members, keys)
                sc, st = self._state_cond(states)
                ac, at = self._actions_cond(jas)
                parts.append(_Part(_and(sc, ac), st + at))
            if best is None or sum(p.terms for p in parts) < sum(p.terms for p in best):
                best = parts
        assert best is not None
        return best

    def _cases(
        self, rows: dict[Hashable, list[tuple[int, int]]]
    ) -> tuple[list[tuple[ast.Expr, Hashable]], Hashable]:
        """Guarded cases (condition, key) and the key of the ``else`` case, for rows grouped by key."""
        parted = {key: self._parts(pairs) for key, pairs in rows.items()}
        default = max(parted, key=lambda k: (sum(p.terms for p in parted[k]), len(rows[k]), min(rows[k])))
        cases: list[tuple[ast.Expr, Hashable]] = []
        for key in sorted((k for k in parted if k != default), key=lambda k: min(rows[k])):
            chunk: list[_Part] = []
            for part in parted[key]:
                if chunk and (
                    part.terms > 1
                    or chunk[-1].terms > 1
                    or sum(p.terms for p in chunk) + part.terms > CLAUSE_TERMS
                    or len(chunk) >= CLAUSE_PARTS
                ):
                    cases.append((_true_if_none(_chain("or", [p.cond for p in chunk])), key))
                    chunk = []
                chunk.append(part)
            if chunk:
                cases.append((_true_if_none(_chain("or", [p.cond for p in chunk])), key))
        return cases, default

    # -- values ----------------------------------------------------------------------------------
    def _dist(self, probs: Sequence[float], labels: list[str]) -> ast.Value:
        nz = [(k, _nice(p)) for k, p in enumerate(probs) if p > 0.0]
        if len(nz) == 1 and nz[0][1] == 1.0:
            return _name(labels[nz[0][0]])
        if len(nz) == len(labels) and all(p == 1.0 / len(labels) for _, p in nz):
            return ast.Uniform()
        return ast.DistLit(entries=[ast.DistEntry(key=[_name(labels[k])], prob=_num(p)) for k, p in nz])

    def _state_value(self, column: Sequence[float]) -> ast.Expr:
        """``if s == x then v1 else if ... else v`` for a reward column over the states."""
        groups: dict[float, list[int]] = defaultdict(list)
        for s, v in enumerate(column):
            groups[float(v)].append(s)
        if len(groups) == 1:
            return _num(next(iter(groups)))
        conds = {v: self._state_cond(frozenset(ss)) for v, ss in groups.items()}
        default = max(groups, key=lambda v: (conds[v][1], len(groups[v]), groups[v][0]))
        ordered = sorted((v for v in groups if v != default), key=lambda v: groups[v][0])
        out: ast.Expr = _num(default)
        for v in reversed(ordered):
            out = ast.IfExpr(cond=_true_if_none(conds[v][0]), then=_num(v), other=out)
        return out

    # -- declarations ----------------------------------------------------------------------------
    def _transition(self) -> ast.RuleDecl | None:
        T = self.flat.T
        rows: dict[Hashable, list[tuple[int, int]]] = defaultdict(list)
        stay: list[tuple[int, int]] = []
        for s in range(self.S):
            for ja in range(self.JA):
                row = T[s, ja]
                if row[s] == 1.0:
                    stay.append((s, ja))
                else:
                    nz = np.flatnonzero(row)
                    rows[tuple((int(k), _nice(row[k])) for k in nz)].append((s, ja))
        # a row that stays in s is "skip", unless other rows go to s for sure: then it joins them
        for s, ja in stay:
            rows[((s, 1.0),) if ((s, 1.0),) in rows else "stay"].append((s, ja))
        if set(rows) == {"stay"}:
            return None
        cases, default = self._cases(rows)

        def outcome(key: Hashable) -> list[ast.Branch]:
            if key == "stay":
                return [ast.Branch(prob=None, assigns=[])]
            probs = np.zeros(self.S)
            for k, p in key:  # type: ignore[attr-defined]
                probs[k] = p
            value = self._dist(probs.tolist(), self.states)
            return [ast.Branch(prob=None, assigns=[ast.Assign(target=_name(self.state_var), value=value)])]

        clauses = [ast.Clause(guard=c, branches=outcome(k), probabilistic=False) for c, k in cases]
        clauses.append(ast.Clause(guard=None, branches=outcome(default), probabilistic=False))
        return ast.RuleDecl(name=ast.Ident(name=self.rule), params=[], effects=[ast.Effect(clauses=clauses)])

    def _observe(self, i: int, marginal: np.ndarray) -> ast.ObserveDecl:
        labels = self.obs_values[i]
        rows: dict[Hashable, list[tuple[int, int]]] = defaultdict(list)
        for ja in range(self.JA):
            for s2 in range(self.S):
                rows[tuple(_nice(p) for p in marginal[ja, s2])].append((s2, ja))
        cases, default = self._cases(rows)
        out = [ast.Case(kind="initially", value=_name(labels[0]))]
        out += [ast.Case(kind="when", cond=c, value=self._dist(k, labels)) for c, k in cases]  # type: ignore[arg-type]
        out.append(ast.Case(kind="else", value=self._dist(default, labels)))  # type: ignore[arg-type]
        return ast.ObserveDecl(
            name=ast.Ident(name=self.obs_vars[i]),
            type=ast.NamedType(name=self.obs_types[i]),
            agents=[self.agents[i]],
            cases=out,
        )

    def _reward(self) -> ast.RewardDecl:
        R = self.flat.R
        columns: dict[tuple[float, ...], list[int]] = defaultdict(list)
        for ja in range(self.JA):
            columns[tuple(_nice(v) for v in R[:, ja])].append(ja)
        name = ast.Ident(name=self.reward)
        if len(columns) == 1:
            return ast.RewardDecl(name=name, value=self._state_value(next(iter(columns))))
        default = max(columns, key=lambda c: (len(columns[c]), -columns[c][0]))
        arms: list[tuple[tuple[int, ...], ast.MatchArm]] = []
        for column, jas in columns.items():
            if column == default:
                continue
            value = self._state_value(column)
            for rect in _rectangles(sorted({tuple(int(c) for c in self.ja_comps[ja]) for ja in jas})):
                axes = [
                    [None] if len(acts) == len(self.actions[i]) else sorted(acts)
                    for i, acts in enumerate(rect)
                ]
                for combo in itertools.product(*axes):
                    patterns: list[ast.Expr] = [
                        _name("_" if a is None else self.actions[i][a]) for i, a in enumerate(combo)
                    ]
                    key = tuple(-1 if a is None else a for a in combo)
                    arms.append((key, ast.MatchArm(patterns=patterns, value=value)))
        arms.sort(key=lambda item: item[0])
        ordered = [arm for _, arm in arms]
        ordered.append(ast.MatchArm(patterns=None, value=self._state_value(default)))
        return ast.RewardDecl(name=name, value=ast.Match(agents=list(self.agents), arms=ordered))

    def _init(self) -> ast.InitDecl:
        value = self._dist(self.flat.b0.tolist(), self.states)
        return ast.InitDecl(targets=[_name(self.state_var)], value=value)

    def program(self, file: str) -> ast.Program:
        rule = self._transition()
        observes = [self._observe(i, m) for i, m in enumerate(self.flat.observation_marginals())]
        reward = self._reward()
        items: list[ast.Decl] = [
            ast.DomainDecl(name=ast.Ident(name=self.domain)),
            ast.HorizonDecl(value=ast.Num(value=self.horizon)),
            ast.DiscountDecl(value=ast.Num(value=float(self.flat.discount))),
            ast.AgentsDecl(names=[ast.Ident(name=a) for a in self.agents]),
            ast.TypeDecl(
                name=ast.Ident(name=self.state_type),
                type=ast.EnumType(values=[ast.Ident(name=s) for s in self.states]),
            ),
        ]
        declared: set[str] = set()
        for t, values in zip(self.obs_types, self.obs_values, strict=True):
            if t not in declared:
                declared.add(t)
                items.append(
                    ast.TypeDecl(
                        name=ast.Ident(name=t), type=ast.EnumType(values=[ast.Ident(name=v) for v in values])
                    )
                )
        items += self.set_decls
        items.append(
            ast.StateDecl(
                name=ast.Ident(name=self.state_var), indices=[], type=ast.NamedType(name=self.state_type)
            )
        )
        items.append(self._init())
        for act, who in self.action_decls:
            agents = None if who is None else [self.agents[i] for i in who]
            items.append(ast.ActionDecl(name=ast.Ident(name=act), params=[], agents=agents, effects=[]))
        if rule is not None:
            items.append(rule)
        items += observes
        items.append(reward)
        return ast.Program(file=file, items=items)


def _merge_orders(orders: list[list[str]]) -> list[str] | None:
    """One order of all names that keeps each list's order (None if the lists disagree)."""
    nodes: list[str] = []
    for order in orders:
        for x in order:
            if x not in nodes:
                nodes.append(x)
    after: dict[str, set[str]] = {x: set() for x in nodes}
    indegree = dict.fromkeys(nodes, 0)
    for order in orders:
        for a, b in itertools.pairwise(order):
            if b not in after[a]:
                after[a].add(b)
                indegree[b] += 1
    out: list[str] = []
    ready = [x for x in nodes if indegree[x] == 0]
    while ready:
        x = min(ready, key=nodes.index)
        ready.remove(x)
        out.append(x)
        for y in sorted(after[x], key=nodes.index):
            indegree[y] -= 1
            if indegree[y] == 0:
                ready.append(y)
    return out if len(out) == len(nodes) else None


def _rectangles(tuples: list[tuple[int, ...]]) -> list[tuple[frozenset[int], ...]]:
    """Disjoint products A_1 x ... x A_n of per-agent sets whose union is exactly ``tuples``."""
    if len(tuples[0]) == 1:
        return [(frozenset(t[0] for t in tuples),)]
    rest_of: dict[int, set[tuple[int, ...]]] = defaultdict(set)
    for t in tuples:
        rest_of[t[0]].add(t[1:])
    firsts_of: dict[frozenset[tuple[int, ...]], list[int]] = {}
    for first in sorted(rest_of):
        firsts_of.setdefault(frozenset(rest_of[first]), []).append(first)
    out = []
    for rest, firsts in firsts_of.items():
        for sub in _rectangles(sorted(rest)):
            out.append((frozenset(firsts), *sub))
    return out


def _comment_lines(
    flat: FlatModel, writer: _Writer, source: str | None, source_text: str | None
) -> list[str]:
    where = source if source is not None else "a flat Dec-POMDP"
    lines = [
        f"{writer.domain}: imported by `macdec import` from {where}",
        "(a Dec-POMDP in the MADP Toolbox .dpomdp format).",
    ]
    if source_text is not None:
        lines.append(f"sha256 of the source text: {hashlib.sha256(source_text.encode('utf-8')).hexdigest()}")
    sizes = " x ".join(str(n) for n in flat.n_actions)
    lines += [
        f"{flat.n_states:,} states, {flat.n_agents} agents, {sizes} actions, observations "
        + " x ".join(str(n) for n in flat.n_observations)
        + ".",
        "No options are declared: every primitive action is a one-step option, which makes",
        "the MacDec-POMDP the Dec-POMDP itself. A .dpomdp file has no horizon; this one is set",
        "with `macdec import --horizon`. Observations are the agents' marginals of the file's O,",
        "which factorises; at t = 0 every agent observes its first observation (no information).",
    ]
    if writer.names.renamed:
        shown = writer.names.renamed[:30]
        text = ", ".join(f"{a} -> {b}" for a, b in shown)
        more = f" (and {len(writer.names.renamed) - 30} more)" if len(writer.names.renamed) > 30 else ""
        lines.append("Names changed into identifiers: " + text + more + ".")
    if source_text is not None:
        head = []
        for line in source_text.splitlines():
            stripped = line.strip()
            if not stripped:
                continue
            if not stripped.startswith("#"):
                break
            head.append(stripped.lstrip("#").rstrip())
        if head:
            lines.append("")
            lines.append("The comments at the top of the source file:")
            lines += [f"  {h}" for h in head[:HEADER_COMMENT_LINES]]
            if len(head) > HEADER_COMMENT_LINES:
                lines.append(f"  ... ({len(head) - HEADER_COMMENT_LINES} more lines)")
    return [("// " + line).rstrip() for line in _wrap(lines)]


def _wrap(lines: list[str], width: int = 100) -> list[str]:
    out = []
    for line in lines:
        while len(line) > width and " " in line[:width]:
            cut = line.rfind(" ", 0, width)
            out.append(line[:cut])
            line = "  " + line[cut + 1 :]
        out.append(line)
    return out


@dataclass(frozen=True)
class Converted:
    """What :func:`convert` returns: the text, its domain name, and the number of clauses of
    its dynamics rule (which is what compiling the text to tensors costs)."""

    text: str
    domain: str
    clauses: int

    def compile_cost(self, flat: FlatModel) -> float:
        """A rough measure of the work of :func:`compare_to_flat` (about 1e8 per few seconds):
        the engine expands the (state, joint action) rows once per stochastic clause."""
        rows = flat.n_states * flat.n_joint_actions
        return float(self.clauses) * rows * (flat.n_states + self.clauses)


def convert(
    flat: FlatModel,
    name: str,
    horizon: int = 2,
    source: str | None = None,
    source_text: str | None = None,
) -> Converted:
    """:func:`flat_to_mdp` with the domain name and size of the result."""
    from ..format import format_program

    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise MacdecError(f"the horizon must be a positive integer, not {horizon!r}")
    writer = _Writer(flat, name, horizon)
    program = writer.program(f"{writer.domain}.mdp")
    body = format_program(program)
    rules = [item for item in program.items if isinstance(item, ast.RuleDecl)]
    clauses = sum(len(e.clauses) for r in rules for e in r.effects)
    text = "\n".join(_comment_lines(flat, writer, source, source_text)) + "\n\n" + body
    return Converted(text=text, domain=writer.domain, clauses=clauses)


def flat_to_mdp(
    flat: FlatModel,
    name: str,
    horizon: int = 2,
    source: str | None = None,
    source_text: str | None = None,
) -> str:
    """The macdec text of ``flat`` (see the module docstring).

    ``name`` becomes the domain name (made an identifier), ``horizon`` the horizon; ``source``
    (the file's name) and ``source_text`` (its text, hashed and its header comments quoted) go
    into the comments at the top. Raises :class:`MacdecError` if O does not factorise over the
    agents or the discount is outside (0, 1].
    """
    return convert(flat, name, horizon, source, source_text).text


def dpomdp_to_mdp(source: str | os.PathLike[str], horizon: int = 2, name: str | None = None) -> str:
    """Read a ``.dpomdp`` file (``.gz`` too) and return its macdec text; ``name`` defaults to the stem."""
    text, file = load_dpomdp_text(source)
    flat = parse_dpomdp(text, file)
    if name is None:
        name = re.sub(r"(\.dpomdp)?(\.gz)?$", "", Path(file).name)
    return flat_to_mdp(flat, name, horizon=horizon, source=file, source_text=text)


def compare_to_flat(text: str, flat: FlatModel, file: str = "<import>.mdp") -> float:
    """Compile ``text`` and return the largest difference between its flat tensors (T, O, R, b0)
    and ``flat``'s (``inf`` if their shapes differ). Raises :class:`MacdecError` if the text
    does not compile or is too large for tensors."""
    from ..flat import flat_tensors
    from ..load import load_text
    from ..pipeline import checked_model

    tensors = flat_tensors(checked_model(load_text(text, file))[1])
    worst = 0.0
    for key in ("T", "O", "R", "b0"):
        a, b = getattr(tensors, key), getattr(flat, key)
        if a.shape != b.shape:
            return math.inf
        if a.size:
            worst = max(worst, float(np.max(np.abs(a - b))))
    return worst
