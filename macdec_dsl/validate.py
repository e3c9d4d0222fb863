"""validate: invariants of a loaded CompiledModel (IR shape, indices in range, probabilities).

Run on every model file loaded from disk, so a corrupted or hand-edited file is refused with
a message instead of failing later inside a solver or giving a wrong value. The IR is checked
against a schema per operation (arity and argument types, see :mod:`macdec_dsl.ir`), without
recursion (an expression may be at most :data:`MAX_IR_DEPTH` deep); every probability table
and every constant distribution must be non-negative and sum to 1 within :data:`PROB_TOL`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import MacdecError
from .ir import BINARY, UNARY

MAX_IR_DEPTH = 128
"""Deepest expression accepted (the compiler builds balanced trees: real models stay far below)."""
PROB_TOL = 1e-9
MAX_CONST = 2**53
"""Largest magnitude of a numeric constant (exact as a float and as an int64); the compiler
refuses a larger number literal by the same rule (``lower.Lowerer._x_num``)."""
HEURISTIC_ONLY = frozenset(["o", "after", "first"])


def _is_int(x: Any) -> bool:
    return type(x) is int


def _number(x: Any) -> float | None:
    """``x`` as a float if it is a usable numeric constant (bool, int or finite float), else None."""
    if type(x) is bool:
        return float(x)
    if type(x) is int:
        return float(x) if abs(x) <= MAX_CONST else None
    if type(x) is float and math.isfinite(x) and abs(x) <= MAX_CONST:
        return x
    return None


def _const_value(ir: Any) -> float | None:
    if isinstance(ir, list) and len(ir) == 2 and ir[0] == "c":
        return _number(ir[1])
    return None


def _over_state_only(ir: Any) -> bool:
    """Whether a (well-formed) expression reads nothing but the current state: the runtime
    evaluates the terminal condition on states alone."""
    stack = [ir]
    while stack:
        node = stack.pop()
        if not isinstance(node, list) or not node:
            continue
        if node[0] in ("n", "a", "aidx") or (node[0] == "g" and len(node) == 4 and node[3] != "s"):
            return False
        if node[0] != "c":
            stack.extend(x for x in node[1:] if isinstance(x, list))
    return True


def validate_model(model: Any, where: str = "model") -> None:
    problems: list[str] = []
    n_vars = len(model.variables)
    n_agents = len(model.agents)
    tables = model.tables or {}

    def check_ir(root: Any, ctx: str, dist_size: int | None = None, dist_ok: bool = False) -> None:
        """Check one expression; ``dist_ok``: it may be a distribution over ``dist_size`` values."""
        if dist_ok and isinstance(root, list) and root and root[0] in ("dist", "uniform", "dtab"):
            check_dist(root, ctx, dist_size)
            return
        if dist_ok and dist_size is not None:
            key = _const_value(root)
            if key is not None and not (key == int(key) and 0 <= key < dist_size):
                problems.append(f"{ctx}: value {root[1]!r} is outside the domain (size {dist_size})")
        stack: list[tuple[Any, int]] = [(root, 1)]
        while stack:
            ir, depth = stack.pop()
            if depth > MAX_IR_DEPTH:
                problems.append(f"{ctx}: expression nested deeper than {MAX_IR_DEPTH} levels")
                return
            bad = _shape_problem(ir, depth, stack)
            if bad:
                problems.append(f"{ctx}: {bad}")
                return

    def _shape_problem(ir: Any, depth: int, stack: list[tuple[Any, int]]) -> str | None:
        if not isinstance(ir, list) or not ir or not isinstance(ir[0], str):
            return f"malformed expression {str(ir)[:40]}"
        op, args = ir[0], ir[1:]
        shown = str(ir)[:60]

        def arity(n: int) -> str | None:
            return (
                None
                if len(args) == n
                else f"operation {op!r} takes {n} argument(s), got {len(args)}: {shown}"
            )

        def push(*subs: Any) -> None:
            stack.extend((s, depth + 1) for s in subs)

        if op == "c":
            if arity(1):
                return arity(1)
            if _number(args[0]) is None:
                return f"bad constant {args[0]!r} (a finite number or bool of magnitude <= 2**53)"
        elif op in ("s", "n"):
            if arity(1):
                return arity(1)
            if not _is_int(args[0]) or not 0 <= args[0] < n_vars:
                return f"variable index {args[0]!r} out of range"
        elif op == "a":
            if arity(2):
                return arity(2)
            agent, ids = args
            if not _is_int(agent) or not 0 <= agent < n_agents:
                return f"agent index {agent!r} out of range"
            n_act = len(model.agents[agent].actions)
            if not isinstance(ids, list) or not ids or any(not _is_int(x) or not 0 <= x < n_act for x in ids):
                return f"action index out of range in {shown}"
        elif op == "aidx":
            if arity(1):
                return arity(1)
            if not _is_int(args[0]) or not 0 <= args[0] < n_agents:
                return f"agent index {args[0]!r} out of range"
        elif op in HEURISTIC_ONLY:
            return f"operation {op!r} is only meaningful in a heuristic, not in a model expression"
        elif op in BINARY:
            if arity(2):
                return arity(2)
            push(*args)
        elif op in UNARY:
            if arity(1):
                return arity(1)
            push(*args)
        elif op == "if":
            if arity(3):
                return arity(3)
            push(*args)
        elif op == "g":
            if arity(3):
                return arity(3)
            vs, pos, which = args
            if not isinstance(vs, list) or not vs or any(not _is_int(v) or not 0 <= v < n_vars for v in vs):
                return f"variable index out of range in {shown}"
            if which not in ("s", "n"):
                return f"gather must read 's' or 'n', not {which!r}"
            push(pos)
        elif op == "tab":
            bad = check_table_ref(args, 0)
            if bad:
                return bad
            push(*args[1])
        elif op in ("dist", "uniform", "dtab"):
            return f"distribution {op!r} used as a value"
        else:
            return f"unknown operation {op!r}"
        return None

    def check_table_ref(args: list[Any], drop: int) -> str | None:
        if len(args) != 2 or not isinstance(args[0], str) or not isinstance(args[1], list):
            return "a table lookup takes a table name and a list of indices"
        name, idx = args
        if name not in tables:
            return f"unknown table {name!r}"
        ndim = np.ndim(tables[name])
        if len(idx) != ndim - drop:
            return f"table {name!r} has {ndim} dimensions, looked up with {len(idx)} indices"
        return None

    def check_dist(ir: list[Any], ctx: str, size: int | None) -> None:
        op, args = ir[0], ir[1:]
        if op == "uniform":
            if args:
                problems.append(f"{ctx}: operation 'uniform' takes no argument")
            return
        if op == "dtab":
            bad = check_table_ref(args, 1)
            if bad:
                problems.append(f"{ctx}: {bad}")
                return
            if size is not None and np.shape(tables[args[0]])[-1] != size:
                problems.append(f"{ctx}: table {args[0]!r} rows do not match the domain (size {size})")
            for sub in args[1]:
                check_ir(sub, ctx)
            return
        if len(args) != 1 or not isinstance(args[0], list) or not args[0]:
            problems.append(f"{ctx}: a distribution takes a non-empty list of [value, probability]")
            return
        probs: list[float | None] = []
        for entry in args[0]:
            if not isinstance(entry, list) or len(entry) != 2:
                problems.append(f"{ctx}: a distribution entry must be [value, probability]")
                return
            check_ir(entry[0], ctx, size, dist_ok=size is not None and _const_value(entry[0]) is not None)
            check_ir(entry[1], ctx)
            probs.append(_const_value(entry[1]))
        _check_probs(probs, f"{ctx}: distribution", problems)

    def write_size(var: int) -> int | None:
        return len(model.variables[var].values) if 0 <= var < n_vars else None

    def effects(effs: Any, ctx: str) -> None:
        for eff in effs:
            if not eff.clauses:
                problems.append(f"{ctx}: an effect without clauses")
            for clause in eff.clauses:
                if clause.guard is not None:
                    check_ir(clause.guard, ctx)
                if not clause.branches:
                    problems.append(f"{ctx}: a clause without branches")
                for branch in clause.branches:
                    check_ir(branch.prob, ctx)
                    for write in branch.writes:
                        if not 0 <= write.var < n_vars:
                            problems.append(f"{ctx}: write to a variable out of range")
                        check_ir(write.value, ctx, write_size(write.var), dist_ok=True)
                _check_probs([_const_value(b.prob) for b in clause.branches], f"{ctx}: branch", problems)

    # -- scalars ---------------------------------------------------------------------------------
    if not (type(model.horizon) is int and model.horizon >= 1):
        problems.append(f"horizon {model.horizon!r} must be an integer >= 1")
    elif model.horizon > _max_horizon():
        problems.append(f"horizon {model.horizon:,} is over the limit of {_max_horizon():,} primitive steps")
    if not (isinstance(model.discount, (int, float)) and 0.0 <= model.discount <= 1.0):
        problems.append(f"discount {model.discount!r} must be a number in [0, 1]")
    if not model.agents:
        problems.append("the model has no agents")

    # -- tables (imported flat models) -----------------------------------------------------------
    for name, value in tables.items():
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            problems.append(f"table {name!r} is not a numeric array")
            continue
        if arr.ndim == 0 or not np.isfinite(arr).all():
            problems.append(f"table {name!r} must be a finite numeric array")
    dist_tables = {
        ir[1]
        for ir in _dtab_refs(model)
        if isinstance(ir, list) and len(ir) == 3 and isinstance(ir[1], str) and ir[1] in tables
    }
    for name in sorted(dist_tables):
        arr = np.asarray(tables[name], dtype=np.float64)
        if arr.ndim and arr.size and ((arr < 0).any() or (np.abs(arr.sum(axis=-1) - 1.0) > PROB_TOL).any()):
            problems.append(f"table {name!r}: probability rows must be non-negative and sum to 1")

    # -- IR --------------------------------------------------------------------------------------
    for ae in model.action_effects:
        if not (0 <= ae.agent < n_agents and 0 <= ae.action < len(model.agents[ae.agent].actions)):
            problems.append("action effects: index out of range")
            continue
        effects(ae.effects, f"effects of {model.agents[ae.agent].name}")
    for rule in model.rules:
        effects(rule.effects, f"rule {rule.name}")
    for fn in model.observations:
        size: int | None = 1
        for i, k in fn.members:
            if not (0 <= i < n_agents and 0 <= k < len(model.agents[i].observations)):
                problems.append("observation: member out of range")
                size = None
            elif size is not None:
                size *= len(model.agents[i].observations[k].values)
        if not fn.members:
            problems.append("observation: no members")
        for case in fn.cases:
            if case.cond is not None:
                check_ir(case.cond, "observation")
            check_ir(case.value, "observation", size, dist_ok=True)
        if fn.initial is not None:
            check_ir(fn.initial, "initial observation", size, dist_ok=True)
    drawn = sorted(tuple(m) for fn in model.observations for m in fn.members)
    every = [(i, k) for i, agent in enumerate(model.agents) for k in range(len(agent.observations))]
    if drawn != every:
        problems.append(
            "observations: every observation variable of every agent must be drawn by exactly one "
            "observation function"
        )
    for term in model.rewards:
        check_ir(term.value, f"reward {term.name}")
    if model.terminal_state is not None:
        check_ir(model.terminal_state.cond, "terminal")
        if not problems and not _over_state_only(model.terminal_state.cond):
            problems.append("terminal: the condition may read only the state (no actions, no next state)")

    # -- names: policies, controllers and labels refer to agents, options and actions by name ----
    _unique([a.name for a in model.agents], "agents", problems)
    _unique([v.name for v in model.variables], "state variables", problems)
    for agent in model.agents:
        _unique(list(agent.actions), f"actions of agent {agent.name}", problems)
        _unique([o.name for o in agent.options], f"options of agent {agent.name}", problems)
        _unique(
            [v.name for v in agent.observations], f"observation variables of agent {agent.name}", problems
        )

    # -- initial distribution --------------------------------------------------------------------
    covered: list[int] = []
    for group in model.init:
        covered += group.vars
        if not group.table:
            problems.append("initial distribution: a group without rows")
        for values, _p in group.table:
            if len(values) != len(group.vars):
                problems.append("initial distribution: malformed row")
            for v, x in zip(group.vars, values, strict=False):
                if not (0 <= v < n_vars and 0 <= x < len(model.variables[v].values)):
                    problems.append("initial distribution: index out of range")
        _check_probs([_number(p) for _, p in group.table], "initial distribution", problems, strict=True)
    if sorted(covered) != list(range(n_vars)):
        problems.append("initial distribution: every state variable must be in exactly one group")

    # -- options and heuristics ------------------------------------------------------------------
    for agent in model.agents:
        n_obs = agent.n_obs
        if not agent.options:
            problems.append(f"agent {agent.name}: no options")
        legal = False
        for opt in agent.options:
            if not (len(opt.init) == len(opt.action) == len(opt.stop) == n_obs):
                problems.append(f"option {opt.name}: tables do not match the observation space")
                continue
            legal = legal or any(opt.init)
            if any(not -1 <= x < len(agent.actions) for x in opt.action):
                problems.append(f"option {opt.name}: action index out of range")
            if any(not 0 <= p <= 1 for p in opt.stop):
                problems.append(f"option {opt.name}: termination probability outside [0, 1]")
            elif not any(p > 0 for p in opt.stop):
                problems.append(
                    f"option {opt.name}: it never terminates (its termination table is all zeros)"
                )
            if opt.terminal != [o for o, p in enumerate(opt.stop) if p > 0]:
                problems.append(f"option {opt.name}: terminal set does not match its termination table")
        if agent.options and not legal:
            problems.append(f"agent {agent.name}: no option can start under any observation")
        if agent.heuristic is not None:
            if len(agent.heuristic) != len(agent.options) + 1 or any(
                len(r) != n_obs for r in agent.heuristic
            ):
                problems.append(f"heuristic of {agent.name}: wrong shape")
            elif any(not -1 <= x < len(agent.options) for r in agent.heuristic for x in r):
                problems.append(f"heuristic of {agent.name}: option index out of range")
    if not problems:
        _integer_overflow(model, problems)
    if problems:
        cut = [p if len(p) <= 300 else p[:297] + "..." for p in problems[:5]]  # values from the file
        shown = "; ".join(cut) + (f" (and {len(problems) - 5} more)" if len(problems) > 5 else "")
        raise MacdecError(f"{where}: invalid model: {shown}")


def _integer_overflow(model: Any, problems: list[str]) -> None:
    """The first integer expression of a (well-formed) model that can reach beyond 2^53 for
    some values of the variables it reads: the engine computes it in int64, which would wrap
    around to a wrong value (the rule of :mod:`macdec_dsl.bounds`, as the compiler's)."""
    from .bounds import UNKNOWN, Bounds, Interval, reach

    sizes = [len(v.values) for v in model.variables]
    n_actions = [len(a.actions) for a in model.agents]

    def leaf(ir: list[Any]) -> Interval:
        if ir[0] in ("s", "n"):
            return 0, sizes[ir[1]] - 1, True
        if ir[0] == "g":
            return 0, max(sizes[v] for v in ir[1]) - 1, True
        if ir[0] == "aidx":
            return -1, n_actions[ir[1]] - 1, True
        return UNKNOWN

    def values(ir: Any) -> list[Any]:
        """The value expressions of a write or observation value (a distribution's entries)."""
        if isinstance(ir, list) and ir[:1] == ["dist"]:
            return [x for entry in ir[1] for x in entry]
        if isinstance(ir, list) and ir[:1] == ["dtab"]:
            return list(ir[2])
        return [] if isinstance(ir, list) and ir[:1] == ["uniform"] else [ir]

    roots: list[tuple[str, Any]] = []
    holders = [(f"effects of {model.agents[ae.agent].name}", ae.effects) for ae in model.action_effects]
    for ctx, effs in holders + [(f"rule {rule.name}", rule.effects) for rule in model.rules]:
        for eff in effs:
            for clause in eff.clauses:
                roots += [(ctx, clause.guard)] if clause.guard is not None else []
                for branch in clause.branches:
                    roots.append((ctx, branch.prob))
                    roots += [(ctx, x) for w in branch.writes for x in values(w.value)]
    for fn in model.observations:
        for case in fn.cases:
            roots += [("observation", case.cond)] if case.cond is not None else []
            roots += [("observation", x) for x in values(case.value)]
        roots += [("initial observation", x) for x in values(fn.initial)] if fn.initial is not None else []
    roots += [(f"reward {term.name}", term.value) for term in model.rewards]
    if model.terminal_state is not None:
        roots.append(("terminal", model.terminal_state.cond))
    found = Bounds(leaf)
    for ctx, ir in roots:
        hit = found.first_too_large(ir)
        if hit is not None:
            text = str(hit[0])
            problems.append(
                f"{ctx}: the integer expression {text if len(text) <= 60 else text[:57] + '...'} "
                f"{reach(hit[1])}, more than 2**53 (the engine computes it in int64)"
            )
            return


def _unique(names: list[str], what: str, problems: list[str]) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            problems.append(f"two {what} are named {name[:60]!r}")
            return
        seen.add(name)


def _check_probs(probs: list[float | None], ctx: str, problems: list[str], strict: bool = False) -> None:
    """Constant probabilities (None: not a constant, or unusable when ``strict``) must be in
    [0, 1]; when all are constant they must sum to 1 within PROB_TOL."""
    if strict and any(p is None for p in probs):
        problems.append(f"{ctx}: a probability is not a finite number")
        return
    known = [p for p in probs if p is not None]
    if any(not 0.0 <= p <= 1.0 for p in known):
        problems.append(f"{ctx}: probability outside [0, 1] ({', '.join(f'{p:g}' for p in known)})")
    elif known and len(known) == len(probs) and abs(math.fsum(known) - 1.0) > PROB_TOL:
        problems.append(f"{ctx}: probabilities sum to {math.fsum(known):g}, not 1")


def _dtab_refs(model: Any) -> list[Any]:
    """The ``dtab`` nodes at the top of write values and observation cases."""
    out: list[Any] = []
    for holder in [*model.action_effects, *model.rules]:
        for eff in holder.effects:
            for clause in eff.clauses:
                for branch in clause.branches:
                    out += [
                        w.value
                        for w in branch.writes
                        if isinstance(w.value, list) and w.value[:1] == ["dtab"]
                    ]
    for fn in model.observations:
        out += [c.value for c in fn.cases if isinstance(c.value, list) and c.value[:1] == ["dtab"]]
    return out


def _max_horizon() -> int:
    from .model import MAX_HORIZON  # model imports this module

    return MAX_HORIZON
