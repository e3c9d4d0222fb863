"""One bottom-up pass of O-MBDP: levels 1..h, each keeping at most ``max_trees`` trees per agent.

Level k's candidates are backups of the kept level-(k-1) trees; the trees kept are those
chosen (by :func:`~macdec_dsl.planners.search.best_joint`) at the pass's belief points for k
steps to go, ranked by the probability mass of the points that chose them. The top level is
chosen at b0. Invariants: the heuristic's own trees are kept at every level (so a pass can
reproduce the heuristic), with a ``previous`` plan, that plan's reachable trees too (so a
pass is never worse than the plan it improves on), and a tree that may start under every
observation some option may start under (joint.cover_specs: so every branch of a tree above
has a child, and the policy is complete).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from .context import Choice, PlanContext, Progress
from .joint import cover_specs, heuristic_seed, heuristic_specs, level_from_specs
from .points import Point
from .search import best_joint
from .trees import Level, TreeSpec, leaves


@dataclass
class Plan:
    """The result of one bottom-up pass: per agent its chain of levels (bottom first), the
    root per initial observation, the exact (or estimated) value at b0."""

    chain: list[list[Level]]
    roots: list[dict[int, int]]
    value: float
    timed_out: bool = False


def reachable(plan: Plan, i: int) -> list[list[int]]:
    """Per level (bottom first): the indices of agent i's trees the plan's roots reach."""
    chain = plan.chain[i]
    out: list[list[int]] = [[] for _ in chain]
    live = sorted(set(plan.roots[i].values()))
    for k in range(len(chain) - 1, -1, -1):
        out[k] = live
        if k:
            ch = chain[k].child[live]
            live = sorted({int(c) for c in ch.ravel() if c >= 0})
    return out


def bottom_up(
    ctx: PlanContext,
    h: int,
    points_at: Callable[[int], list[Point]],
    top_point: Point,
    previous: Plan | None,
    progress: Progress | None,
    number: int = 1,
) -> Plan:
    """One bottom-up pass (the ``number``-th, reported with every level): levels 1..h, level
    k's trees chosen at ``points_at(k)`` (the top at ``top_point``). With ``previous``, that
    plan's reachable trees are kept at every level and its roots seed the top, so the pass is
    never worse than ``previous``."""
    model, settings = ctx.model, ctx.settings
    n = len(model.agents)
    chain: list[list[Level]] = [[] for _ in range(n)]
    ctx.chains = chain
    kept: list[Level | None] = [None] * n
    timed_out = False
    last_level = 0.0  # seconds the last full level took
    roots: list[dict[int, int]] = []
    value = float("-inf")
    # The heuristic's own trees are always kept (one per option, following the heuristic's
    # choices below), so O-MBDP can reproduce the heuristic and only ever improve on it.
    heuristic = all(a.heuristic is not None for a in model.agents)
    heur_index: list[dict[int, int]] = [{} for _ in range(n)]
    heur_specs: list[Choice] = [{} for _ in range(n)]
    reach = [reachable(previous, i) for i in range(n)] if previous is not None else None
    prev_index: list[dict[int, int]] = [{} for _ in range(n)]  # previous plan's tree -> kept index
    for k in range(1, h + 1):
        if ctx.deadline.due(reserve=last_level):
            timed_out = True  # finish quickly: one tree per level, one start per point
        level_started = time.perf_counter()
        max_trees = 1 if timed_out else settings.max_trees
        candidates: list[Level] = [
            leaves(a) if lv is None else lv for lv, a in zip(kept, model.agents, strict=True)
        ]
        if heuristic:
            heur_specs = [heuristic_specs(model.agents[i], heur_index[i], k) for i in range(n)]
        forced: list[Choice] = [{} for _ in range(n)]
        if previous is not None and reach is not None:
            for i in range(n):
                level = previous.chain[i][k - 1]
                for t in reach[i][k - 1]:
                    child = tuple(prev_index[i][int(c)] if c >= 0 else -1 for c in level.child[t])
                    forced[i][t] = (int(level.option[t]), child)
        points = [top_point] if k == h else points_at(k)
        if timed_out and k < h:
            points = points[:1]  # finishing quickly: one point per level
        chosen: list[dict[TreeSpec, float]] = [{} for _ in range(n)]
        best_top: tuple[float, list[Choice]] | None = None
        for p in points:
            extra = heuristic_seed(model, heur_specs, p) if heuristic and k == h else []
            if k == h and previous is not None:
                extra = [[{o: forced[i][t] for o, t in previous.roots[i].items()} for i in range(n)], *extra]
            joint, v = best_joint(
                ctx, candidates, k, p, first_level=kept[0] is None, extra=extra, exact=k == h
            )
            for i in range(n):
                for o, spec in joint[i].items():
                    share = float(p.weight[p.keys()[:, i] == o].sum()) if p.split else 1.0
                    chosen[i][spec] = chosen[i].get(spec, 0.0) + p.mass * share
            if best_top is None or v > best_top[0]:
                best_top = (v, joint)
        new_levels = []
        for i in range(n):
            mass = chosen[i]
            ranked = sorted(mass, key=lambda spec: -mass[spec])  # stable: the first found wins ties
            specs = ranked[:max_trees] if k < h else list(chosen[i])
            if k < h:
                if heuristic:
                    specs += [spec for spec in heur_specs[i].values() if spec not in specs]
                specs += [spec for spec in forced[i].values() if spec not in specs]
                specs += cover_specs(model.agents[i], specs, kept[i])
            new_levels.append(level_from_specs(model.agents[i], specs, kept[i]))
            if heuristic:
                heur_index[i] = {m: specs.index(spec) for m, spec in heur_specs[i].items() if spec in specs}
            prev_index[i] = {t: specs.index(spec) for t, spec in forced[i].items() if spec in specs}
        kept = list(new_levels)
        last_level = 0.0 if timed_out else time.perf_counter() - level_started
        for i in range(n):
            chain[i].append(new_levels[i])
        if k == h:
            assert best_top is not None
            value = best_top[0]
            for i in range(n):
                index = {spec: t for t, spec in enumerate(list(chosen[i]))}  # top: every chosen tree kept
                roots.append({o: index[spec] for o, spec in best_top[1][i].items()})
        if progress:
            trees = [len(lv) for lv in new_levels]
            progress({"level": k, "trees": trees, "value": value if k == h else None, "pass": number})
    return Plan(chain, roots, value, timed_out)
