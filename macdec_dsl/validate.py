"""validate: structural invariants of a loaded CompiledModel (indices in range, tables sized).

Run on every model file loaded from disk, so a corrupted or hand-edited file is refused with
a message instead of failing later inside a solver.
"""

from __future__ import annotations

from typing import Any

from .errors import MacdecError
from .ir import BINARY, DIST_OPS, UNARY


def validate_model(model: Any, where: str = "model") -> None:
    problems: list[str] = []
    n_vars = len(model.variables)
    n_agents = len(model.agents)

    def check_ir(ir: Any, ctx: str, dist_ok: bool = False) -> None:
        if not isinstance(ir, list) or not ir or not isinstance(ir[0], str):
            problems.append(f"{ctx}: malformed expression {str(ir)[:40]}")
            return
        op, args = ir[0], ir[1:]
        if op == "c":
            if len(args) != 1 or not isinstance(args[0], (int, float, bool)):
                problems.append(f"{ctx}: bad constant")
        elif op in ("s", "n"):
            if len(args) != 1 or not isinstance(args[0], int) or not 0 <= args[0] < n_vars:
                problems.append(f"{ctx}: variable index out of range")
        elif op == "a":
            if not (0 <= args[0] < n_agents) or any(
                not 0 <= x < len(model.agents[args[0]].actions) for x in args[1]
            ):
                problems.append(f"{ctx}: action index out of range")
        elif op == "aidx":
            if not 0 <= args[0] < n_agents:
                problems.append(f"{ctx}: agent index out of range")
        elif op in ("o", "first", "after"):
            pass
        elif op in BINARY:
            for a in args:
                check_ir(a, ctx)
        elif op in UNARY:
            check_ir(args[0], ctx)
        elif op == "if":
            for a in args:
                check_ir(a, ctx)
        elif op in ("tab", "dtab"):
            if op == "dtab" and not dist_ok:
                problems.append(f"{ctx}: distribution used as a value")
            if args[0] not in model.tables:
                problems.append(f"{ctx}: unknown table {args[0]!r}")
            for a in args[1]:
                check_ir(a, ctx)
        elif op in DIST_OPS and dist_ok:
            if op == "dist":
                for key, prob in args[0]:
                    check_ir(key, ctx)
                    check_ir(prob, ctx)
        elif op == "g":
            if any(not 0 <= v < n_vars for v in args[0]):
                problems.append(f"{ctx}: variable index out of range")
            check_ir(args[1], ctx)
        else:
            problems.append(f"{ctx}: unknown operation {op!r}")

    for ae in model.action_effects:
        if not (0 <= ae.agent < n_agents and 0 <= ae.action < len(model.agents[ae.agent].actions)):
            problems.append("action effects: index out of range")
            continue
        _effects(ae.effects, f"effects of {model.agents[ae.agent].name}", check_ir, n_vars, problems)
    for rule in model.rules:
        _effects(rule.effects, f"rule {rule.name}", check_ir, n_vars, problems)
    for fn in model.observations:
        for i, k in fn.members:
            if not (0 <= i < n_agents and 0 <= k < len(model.agents[i].observations)):
                problems.append("observation: member out of range")
        for case in fn.cases:
            if case.cond is not None:
                check_ir(case.cond, "observation")
            check_ir(case.value, "observation", dist_ok=True)
    for term in model.rewards:
        check_ir(term.value, f"reward {term.name}")
    for group in model.init:
        for values, p in group.table:
            if len(values) != len(group.vars) or not 0 <= p <= 1:
                problems.append("initial distribution: malformed row")
            for v, x in zip(group.vars, values, strict=False):
                if not (0 <= v < n_vars and 0 <= x < len(model.variables[v].values)):
                    problems.append("initial distribution: index out of range")
    for agent in model.agents:
        n_obs = agent.n_obs
        for opt in agent.options:
            if not (len(opt.init) == len(opt.action) == len(opt.stop) == n_obs):
                problems.append(f"option {opt.name}: tables do not match the observation space")
                continue
            if any(not -1 <= x < len(agent.actions) for x in opt.action):
                problems.append(f"option {opt.name}: action index out of range")
            if any(not 0 <= p <= 1 for p in opt.stop):
                problems.append(f"option {opt.name}: termination probability outside [0, 1]")
            if opt.terminal != [o for o, p in enumerate(opt.stop) if p > 0]:
                problems.append(f"option {opt.name}: terminal set does not match its termination table")
        if agent.heuristic is not None:
            if len(agent.heuristic) != len(agent.options) + 1 or any(
                len(r) != n_obs for r in agent.heuristic
            ):
                problems.append(f"heuristic of {agent.name}: wrong shape")
            elif any(not -1 <= x < len(agent.options) for r in agent.heuristic for x in r):
                problems.append(f"heuristic of {agent.name}: option index out of range")
    if problems:
        shown = "; ".join(problems[:5]) + (f" (and {len(problems) - 5} more)" if len(problems) > 5 else "")
        raise MacdecError(f"{where}: invalid model: {shown}")


def _effects(effects: Any, ctx: str, check_ir: Any, n_vars: int, problems: list[str]) -> None:
    for eff in effects:
        for clause in eff.clauses:
            if clause.guard is not None:
                check_ir(clause.guard, ctx)
            for branch in clause.branches:
                check_ir(branch.prob, ctx)
                for write in branch.writes:
                    if not 0 <= write.var < n_vars:
                        problems.append(f"{ctx}: write to a variable out of range")
                    check_ir(write.value, ctx, dist_ok=True)
