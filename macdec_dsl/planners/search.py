"""The search for the best joint trees at a belief point: alternating best responses.

From each start (a seed, or random legal trees), the agents in turn replace their trees by a
best response to the others' until no agent improves or ``iterations`` rounds are done. A
best response depends only on the others' trees, so it is memoised per point and shared by
the starts. :func:`respond_any` is the strategy O-MBDP uses: exact where the kernel is there
and the agent's candidates are few enough, else Monte Carlo.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import MacdecError
from ..exact import evaluate_exact
from ..overflow import ValueOverflow
from .common import extract_policy
from .context import BestResponse, Choice, Joint, PlanContext, Query
from .joint import legal_options, level_from_specs, point_groups, random_choice
from .mc import MonteCarlo
from .points import Point
from .respond_exact import respond_enumerated, respond_sync
from .trees import Level, backup_count

BLOCK_WORK_LIMIT = 2e7  # above this, multi-step options are evaluated by Monte Carlo instead
# ... and above this many kernel entries x steps^2 x candidates (about a second of blocks a
# response on 2 cores: tests/fixtures/rovers.mdp with --max-trees 1 took 10-30 s a response at
# horizon 20 without it)
ENUMERATION_WORK_LIMIT = 1e9
SEED_LIMIT = 16


def respond_any(ctx: PlanContext, q: Query) -> tuple[Choice, float]:
    """O-MBDP's strategy: the exact one-step response on the kernel when options last one
    step; the enumerated exact response when the agent's candidates (and the work of valuing
    them) are small; else Monte Carlo, with ``Settings.samples`` rollouts."""
    exact = ctx.blocks is not None and ctx.rollouts is None
    if exact and ctx.sync:
        return respond_sync(ctx, q)
    agent = ctx.model.agents[q.i]
    count = len(agent.options) if q.first_level else backup_count(agent, q.kept[q.i])
    small = q.first_level or count <= ctx.settings.candidate_limit
    work = (ctx.blocks.kernel.entries if ctx.blocks is not None else math.inf) * q.k * q.k
    if exact and small and work <= BLOCK_WORK_LIMIT and work * count <= ENUMERATION_WORK_LIMIT:
        return respond_enumerated(ctx, q)
    ctx.simulator()  # too many candidates to enumerate: estimate from now on
    return MonteCarlo(ctx.settings.samples)(ctx, q)


def alternate(
    ctx: PlanContext,
    respond: BestResponse,
    starts: list[Joint | None],
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
    iterations: int,
) -> list[tuple[Joint, float]]:
    """The joint trees every start ends with and their values, in start order (None: random
    legal trees). Once the deadline is due no further start is begun (at least one is)."""
    n = len(ctx.model.agents)
    finals: list[tuple[Joint, float]] = []
    memo: dict[Any, tuple[Choice, float]] = {}
    for seed in starts:
        if finals and ctx.deadline.due():
            break
        if seed is None:
            fixed = [random_choice(ctx, i, kept[i], point, first_level) for i in range(n)]
        else:
            fixed = [dict(f) for f in seed]
        value = float("-inf")
        for _ in range(iterations):
            before = value
            for i in range(n):
                key = (i, tuple(tuple(sorted(fixed[j].items())) for j in range(n) if j != i))
                if key not in memo:
                    memo[key] = respond(ctx, Query(i, fixed, kept, k, point, first_level))
                fixed[i], value = dict(memo[key][0]), memo[key][1]
            if value <= before + 1e-12 or ctx.deadline.due():
                break
        finals.append(([dict(f) for f in fixed], value))
    return finals


def best_joint(
    ctx: PlanContext,
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
    extra: list[Joint] | None = None,
    exact: bool = False,
) -> tuple[Joint, float]:
    """The best joint trees found at the point from the ``extra`` seeds, the constant seeds and
    ``Settings.restarts`` random starts (ties: the earlier start).

    With ``exact`` (the top level) and the kernel at hand, the value returned is the joint
    trees' exact value: where some responses were Monte Carlo estimates (an agent with too many
    candidates to enumerate), every start's final trees are valued again exactly and compared
    on those values (when that is refused, the estimates stand and ``ctx.top_estimated`` says
    so)."""
    seeds: list[Joint | None] = [*(extra or []), *constant_seeds(ctx, kept, point, first_level)]
    starts = seeds + [None] * max(1, ctx.settings.restarts)
    finals = alternate(ctx, respond_any, starts, kept, k, point, first_level, ctx.settings.iterations)
    if exact and ctx.blocks is not None and ctx.rollouts is not None:
        values = exact_values(ctx, [joint for joint, _ in finals], kept, k, first_level)
        if values is None:  # too large to value exactly: the estimates stand, and say so
            ctx.top_estimated = True
        else:
            finals = [(joint, v) for (joint, _), v in zip(finals, values, strict=True)]
    best: tuple[float, Joint] | None = None
    for joint, value in finals:
        if best is None or value > best[0] + 1e-12:
            best = (value, joint)
    assert best is not None
    return best[1], best[0]


def exact_values(
    ctx: PlanContext, joints: list[Joint], kept: list[Level], k: int, first_level: bool
) -> list[float] | None:
    """The exact values of top-level joint trees at b0, over the levels of the running pass
    (``ctx.chains``): each joint's policy is evaluated forward (:func:`~macdec_dsl.exact.
    evaluate_exact`, work bounded by the reachable rows); None when that refuses."""
    model = ctx.model
    n = len(model.agents)
    out = []
    for joint in joints:
        specs = [sorted(set(joint[i].values())) for i in range(n)]
        tops = [
            level_from_specs(model.agents[i], specs[i], None if first_level else kept[i]) for i in range(n)
        ]
        chains = [[*ctx.chains[i], tops[i]] for i in range(n)]
        roots = [{o: specs[i].index(spec) for o, spec in joint[i].items()} for i in range(n)]
        policy = extract_policy(model, chains, roots, {}, None)
        try:
            out.append(evaluate_exact(model, policy, horizon=k).value)
        except ValueOverflow:
            raise
        except MacdecError:  # too many reachable rows
            return None
    return out


def constant_seeds(ctx: PlanContext, kept: list[Level], point: Point, first_level: bool) -> list[Joint]:
    """Deterministic starting points: every agent runs option m and then, whatever it
    observes, the kept tree of index c (the same (m, c) for all agents, where legal)."""
    n = len(ctx.model.agents)
    n_opts = min(len(a.options) for a in ctx.model.agents)
    n_kept = 1 if first_level else min(len(lv) for lv in kept)
    seeds = []
    for m in range(n_opts):
        for c in range(n_kept):
            seed = []
            for i in range(n):
                agent = ctx.model.agents[i]
                choice = {}
                for o, rows in point_groups(point, i).items():
                    if not legal_options(ctx.inits[i], point, i, rows)[m]:
                        break
                    child = np.full(agent.n_obs, -1, dtype=np.int64)
                    if not first_level:
                        for t in agent.options[m].terminal:
                            child[t] = c if ctx.inits[i][kept[i].option[c], t] else -1
                        if (child[agent.options[m].terminal] < 0).any():
                            break
                    choice[o] = (m, tuple(int(x) for x in child))
                else:
                    seed.append(choice)
                    continue
                break
            if len(seed) == n:
                seeds.append(seed)
            if len(seeds) >= SEED_LIMIT:
                return seeds
    return seeds
