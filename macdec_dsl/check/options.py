"""Checks on the compiled option and heuristic tables (they need the observation space).

A declaration that applies to several agents (or is grounded for several parameter values)
is one piece of text, so its mistake is reported once: findings with the same position and
wording are merged, naming the agents only when not all agents that have the option share
the problem. Options and heuristics whose lowering already reported an error are skipped (their
tables are placeholders and would only produce follow-on errors).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import DiagnosticSink, MacdecError
from ..ir import is_dist
from ..lower import SourceMap
from ..model import CompiledModel
from ..observations import describe_obs, initial_observations
from ..span import Span

MAX_HEURISTIC_REPORTS = 3  # per heuristic declaration; the rest is summarised


def _names(items: list[str]) -> str:
    quoted = [f"'{x}'" for x in items]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " and " + quoted[-1]


def _agents(names: list[str]) -> str:
    return ("agent " if len(names) == 1 else "agents ") + ", ".join(names)


@dataclass
class _Finding:
    """One mistake at one place; ``subjects`` are the (agent, option label) pairs it holds for."""

    template: str  # the message, with LABELS (the option names) and WHO (which agents) to fill in
    span: Span | None
    hint: str | None
    subjects: list[tuple[str, str]] = field(default_factory=list)

    def render(self, labels: list[str], who: str) -> str:
        return self.template.replace(LABELS, _names(labels) if labels else "").replace(WHO, who)


LABELS, WHO = "\x00labels\x00", "\x00who\x00"


class _Grouper:
    def __init__(self) -> None:
        self.findings: dict[tuple[object, ...], _Finding] = {}

    def add(self, key: tuple[object, ...], agent: str, label: str, finding: _Finding) -> None:
        found = self.findings.setdefault(key, finding)
        if (agent, label) not in found.subjects:
            found.subjects.append((agent, label))


def check_options(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink) -> None:
    """Each option must be legal somewhere, able to terminate, and defined where it may run."""
    holders: dict[tuple[Span | None, str], list[str]] = {}  # (option name span, label) -> agents having it
    grouper = _Grouper()
    for i, agent in enumerate(model.agents):
        for m, opt in enumerate(agent.options):
            span = source_map.options.get((i, m))
            holders.setdefault((span, opt.name), []).append(agent.name)
            if opt.primitive or (i, m) in source_map.broken:
                continue
            init = np.array(opt.init, dtype=bool)
            stop = np.array(opt.stop, dtype=float)
            action = np.array(opt.action, dtype=np.int64)
            if not init.any():
                grouper.add(
                    (span, "init"),
                    agent.name,
                    opt.name,
                    _Finding(
                        (
                            f"option {LABELS}{WHO} can never start: its 'start when' "
                            "condition is false for every observation"
                        ),
                        span,
                        None,
                    ),
                )
            if not (stop > 0).any():
                grouper.add(
                    (span, "stop"),
                    agent.name,
                    opt.name,
                    _Finding(
                        (
                            f"option {LABELS}{WHO} can never stop: no 'stop when' "
                            "condition holds for any observation"
                        ),
                        span,
                        "add a 'stop when ...;' line (e.g. 'stop when true;' to stop after one step)",
                    ),
                )
            may_run = init | (stop < 1)
            missing = np.flatnonzero(may_run & (action < 0))
            if missing.size:
                seen = describe_obs(agent, int(missing[0]))
                more = f" and {missing.size - 1} more" if missing.size > 1 else ""
                grouper.add(
                    (span, "policy", seen, more),
                    agent.name,
                    opt.name,
                    _Finding(
                        (
                            f"the policy of option {LABELS}{WHO} "
                            f"picks no action for observation {seen}{more}, where the option may be running"
                        ),
                        span,
                        "add an 'else ->' case to its policy",
                    ),
                )
    for finding in grouper.findings.values():
        labels = list(dict.fromkeys(label for _, label in finding.subjects))
        affected = list(dict.fromkeys(agent for agent, _ in finding.subjects))
        having = list(dict.fromkeys(a for label in labels for a in holders.get((finding.span, label), [])))
        who = "" if affected == having else f" (of {_agents(affected)})"
        sink.error(finding.render(labels, who), finding.span, finding.hint)


def check_heuristics(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink) -> None:
    """The heuristic must pick a legal option at the start and after every terminal observation."""
    checked = [
        i
        for i, a in enumerate(model.agents)
        if a.heuristic is not None and i not in source_map.broken_heuristics
    ]
    if not checked:
        return
    try:
        starts = initial_observations(model, checked)
    except MacdecError as exc:
        if not sink.errors:  # otherwise the model's own diagnostics explain it
            for d in exc.diagnostics:
                sink.error(f"{d.message} (evaluating the observations of the initial states)", d.span, d.hint)
        return
    grouper = _Grouper()
    for i in checked:
        agent = model.agents[i]
        assert agent.heuristic is not None
        span = source_map.heuristics.get(i)
        cases = source_map.heuristic_cases.get(i, [])
        picked_by = source_map.heuristic_picks.get(i)
        reached = _reached_nodes(agent.heuristic, np.flatnonzero(starts[i]), agent.options)
        for node, row in enumerate(agent.heuristic):
            if node not in reached:  # an option the heuristic never picks: what follows it never runs
                continue
            if node == 0:
                observed = np.flatnonzero(starts[i])
                after = "at the start"  # "... picks X {after}, when the agent observes ..."
            else:
                if (i, node - 1) in source_map.broken:
                    continue
                observed = np.array(agent.options[node - 1].terminal, dtype=np.int64)
                after = f"after '{agent.options[node - 1].name}' stops"
            for o in observed:
                pick = row[int(o)]
                seen = describe_obs(agent, int(o))
                if pick < 0:
                    grouper.add(
                        (span, "none", after, seen),
                        agent.name,
                        "",
                        _Finding(
                            (f"the heuristic{WHO} picks no option {after}, when the agent observes {seen}"),
                            span,
                            "add an 'else ->' case",
                        ),
                    )
                elif (i, pick) in source_map.broken:
                    continue
                elif not agent.options[pick].init[int(o)]:
                    k = int(picked_by[node][int(o)]) if picked_by is not None else -1
                    where = cases[k] if 0 <= k < len(cases) and cases[k] is not None else span
                    name = agent.options[pick].name
                    grouper.add(
                        (where, "illegal", name, after, seen),
                        agent.name,
                        "",
                        _Finding(
                            (
                                f"the heuristic{WHO} picks "
                                f"option '{name}' {after}, when the agent observes {seen}, but '{name}' cannot start there"
                            ),
                            where,
                            "its 'start when' condition is false for that observation",
                        ),
                    )
    per_decl: dict[Span | None, int] = {}
    findings = list(grouper.findings.values())
    for n, finding in enumerate(findings):
        affected = list(dict.fromkeys(agent for agent, _ in finding.subjects))
        heuristic_span = _heuristic_of(finding, source_map, model)
        count = per_decl.get(heuristic_span, 0)
        per_decl[heuristic_span] = count + 1
        if count >= MAX_HEURISTIC_REPORTS:
            continue
        holders = [model.agents[i].name for i in checked if source_map.heuristics.get(i) == heuristic_span]
        who = "" if affected == holders else f" of {_agents(affected)}"
        message = finding.render([], who)
        if count == MAX_HEURISTIC_REPORTS - 1:
            rest = sum(1 for f in findings[n + 1 :] if _heuristic_of(f, source_map, model) == heuristic_span)
            if rest:
                message += f" (and {rest} more such {'problem' if rest == 1 else 'problems'})"
        sink.error(message, finding.span, finding.hint)


def _reached_nodes(heuristic: list[list[int]], starts: np.ndarray, options: list[Any]) -> set[int]:
    """The heuristic's nodes a run can reach: node 0 (the start), and node ``k + 1`` ("option
    ``k`` just stopped") once the heuristic picks option ``k`` at a reached node, for an
    observation that node is entered with (the initial ones, or where that option may stop).
    Where a reached node picks nothing (an error), every option the heuristic names counts."""
    reached = {0}
    frontier = [0]
    while frontier:
        node = frontier.pop()
        observed = starts if node == 0 else options[node - 1].terminal
        for o in observed:
            pick = heuristic[node][int(o)]
            if pick < 0:  # reported; the fixed heuristic may pick anything it names
                return {0} | {p + 1 for row in heuristic for p in row if p >= 0}
            if pick + 1 not in reached:
                reached.add(pick + 1)
                frontier.append(pick + 1)
    return reached


def _heuristic_of(finding: _Finding, source_map: SourceMap, model: CompiledModel) -> Span | None:
    """The span of the heuristic declaration a finding is about."""
    for i, agent in enumerate(model.agents):
        if agent.name == finding.subjects[0][0]:
            return source_map.heuristics.get(i)
    return None


# ---- options that may never stop (a warning) ------------------------------------------------


def check_stuck_options(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink) -> None:
    """Warn about an option that can start where its stop condition is false and can never
    become true while it runs. The rule is static and errs on the side of silence:

    * the observation variables the stop condition depends on (its table varies along them)
      are each a deterministic function of the next state alone: no distribution, no
      ``does()`` or ``match``, no ``initially`` case;
    * no state variable those functions read is written by an action the option's policy
      picks, by any action of another agent, or by any rule (whatever the guards);
    * the option can start at some observation where the stop probability is 0.

    Then, started there, the agent keeps observing the same values of those variables, and
    the option runs until the horizon."""
    grouper = _Grouper()
    rule_writes = {w.var for rule in model.rules for w in _writes(rule.effects)}
    # the variables each (agent, action) writes, and those every other agent's actions write:
    # computed once, not per option (4 agents of 500 actions and options: 2,000,000 lookups)
    action_writes: dict[tuple[int, int], set[int]] = {}
    for effects in model.action_effects:
        action_writes.setdefault((effects.agent, effects.action), set()).update(
            w.var for w in _writes(effects.effects)
        )
    others_write = [
        set().union(*(v for (ag, _), v in action_writes.items() if ag != i)) for i in range(len(model.agents))
    ]
    for i, agent in enumerate(model.agents):
        dims = [len(v.values) for v in agent.observations]
        if not dims:
            continue
        for m, opt in enumerate(agent.options):
            if opt.primitive or (i, m) in source_map.broken:
                continue
            stop = np.array(opt.stop, dtype=float)
            init = np.array(opt.init, dtype=bool)
            action = np.array(opt.action, dtype=np.int64)
            if not (stop > 0).any() or ((init | (stop < 1)) & (action < 0)).any():
                continue  # "can never stop", "picks no action": reported as errors
            stuck = np.flatnonzero(init & (stop == 0))
            if not stuck.size:
                continue
            table = stop.reshape(dims)
            relevant = [k for k in range(len(dims)) if np.any(np.diff(table, axis=k) != 0)]
            read = _state_read(model, i, relevant)
            if read is None or not read:
                continue
            picked = {int(a) for a in action[(init | (stop < 1)) & (action >= 0)]}
            written = rule_writes | others_write[i]
            for a in picked:
                written |= action_writes.get((i, a), set())
            if read & written:
                continue
            span = source_map.options.get((i, m))
            names = [agent.observations[k].name for k in relevant]
            variables = sorted({model.variables[v].family for v in read})
            seen = describe_obs(agent, int(stuck[0]))
            more = f" (and {stuck.size - 1} more)" if stuck.size > 1 else ""
            grouper.add(
                (span, "stuck", seen),
                agent.name,
                opt.name,
                _Finding(
                    (
                        f"option {LABELS}{WHO} never stops if it starts where the agent observes "
                        f"{seen}{more}: its stop condition is false there, and nothing changes "
                        f"{_names(names)} while it runs"
                    ),
                    span,
                    (
                        f"{_names(names)} {'depends' if len(names) == 1 else 'depend'} only on "
                        f"{_names(variables)}, which neither the actions of its policy, nor another "
                        "agent, nor a rule writes; let the policy change it, or add a 'stop when' "
                        "line that can hold there"
                    ),
                ),
            )
    for finding in grouper.findings.values():
        labels = list(dict.fromkeys(label for _, label in finding.subjects))
        affected = list(dict.fromkeys(agent for agent, _ in finding.subjects))
        having = [
            a.name for a in model.agents if any(o.name in labels and not o.primitive for o in a.options)
        ]
        who = "" if affected == having else f" (of {_agents(affected)})"
        sink.warning(finding.render(labels, who), finding.span, finding.hint)


def _writes(effects: list[Any]) -> list[Any]:
    return [w for e in effects for c in e.clauses for b in c.branches for w in b.writes]


def _state_read(model: CompiledModel, agent: int, obs_vars: list[int]) -> set[int] | None:
    """The state variables the observation variables ``obs_vars`` of ``agent`` read, or None
    when one of them is not a deterministic function of the next state alone."""
    read: set[int] = set()
    for k in obs_vars:
        function = next((f for f in model.observations if (agent, k) in [tuple(x) for x in f.members]), None)
        if function is None or function.initial is not None or len(function.members) != 1:
            return None
        for case in function.cases:
            for ir in (case.cond, case.value):
                if ir is None:
                    continue
                if is_dist(ir) or not _reads(ir, read):
                    return None
    return read


def _reads(ir: Any, read: set[int]) -> bool:
    """Add the next-state variables ``ir`` reads to ``read``; False if it reads anything else
    (the actions, the pre-state)."""
    if not isinstance(ir, list) or not ir:
        return True
    op = ir[0]
    if op == "c":
        return True
    if op == "n":
        read.add(int(ir[1]))
        return True
    if op == "g" and ir[3] == "n":
        read.update(int(v) for v in ir[1])
        return _reads(ir[2], read)
    if op in ("s", "g", "a", "aidx", "o", "after", "first", "tab", "dtab", "dist", "uniform"):
        return False
    return all(_reads(x, read) for x in ir[1:])
