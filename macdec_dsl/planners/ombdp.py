"""O-MBDP (Amato et al., Algorithm 2): memory-bounded dynamic programming over option trees.

Bottom-up, one level per step to go. At level k the candidate trees of an agent are its
backups of the kept level-(k-1) trees; at most ``max_trees`` are kept, chosen as the best
joint trees at belief points reached by the heuristic after h - k steps (points.py). The
top level is chosen at b0. Cost is linear in the horizon: every level does the same work.

Choosing the best joint tree at a point never enumerates the joint product of candidates:
agents alternate best responses. Given the other agents' trees, an agent's value is
separable in its children: once its root option terminates under observation o it follows
child c(o), and those events are disjoint, so each branch is maximised on its own
(``respond_sync``). When options may last several steps (asynchronous termination),
the agent's candidates are enumerated one agent at a time and evaluated exactly against the
others' fixed trees. Both strategies are in respond_exact.py; models too large for the
kernel are planned by Monte Carlo best responses (mc.py), with a domain heuristic by the
staged planner (staged.py). Several restarts from random legal trees
guard against poor local optima (search.py); ties go to the lowest option / child index.

This module runs the passes: the first at points of the heuristic portfolio (or of chained
short plans, chain.py), then improvement passes at the best policy's own points, each one
bottom-up (bottomup.py).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from ..kernel import Kernel
from ..memory import default_budget
from ..model import CompiledModel
from ..runtime import plan_on_kernel
from ..stop import Deadline
from .blocks import BlockValues
from .bottomup import Plan, bottom_up
from .chain import block_rollouts
from .common import PlanResult, extract_policy, initial_joint
from .context import PlanContext, Progress
from .evaluation import choose_evaluation
from .joint import initial_point, sampled_initial_point
from .points import Point, Snapshot, labelled_point, rollout, sample_points, single_rows
from .portfolio import mdp_rollout
from .settings import Settings, StageSettings
from .staged import plan_staged

__all__ = ["Settings", "StageSettings", "choose_evaluation", "solve_ombdp"]

MIN_PASS_GAIN = 1e-4  # improvement passes stop once one gains less than this share of the value
POLICY_POINTS = 50  # improvement passes without labels: history-conditioned points per kept tree


def solve_ombdp(
    model: CompiledModel,
    horizon: int | None = None,
    settings: Settings | None = None,
    progress: Progress | None = None,
) -> PlanResult:
    """Plan a horizon-``horizon`` joint policy by O-MBDP (see the module docstring).

    With exact evaluation, a first bottom-up pass at points of the heuristic portfolio is
    followed by improvement passes (``Settings.passes``): each re-plans at points sampled
    from the best policy so far, keeping that policy's own trees, and is kept only when its
    exact value is higher."""
    settings = settings or Settings()
    started = time.perf_counter()
    h = model.horizon if horizon is None else horizon
    budget = default_budget() if settings.max_memory is None else settings.max_memory
    kernel, mode = choose_evaluation(model, settings, budget)
    if progress:
        progress({"note": f"evaluation: {mode['mode']} ({mode['reason']})"})
    exact = kernel is not None
    blocks = BlockValues(model.agents, kernel, model.discount, budget) if kernel is not None else None
    ctx = PlanContext.create(model, settings, Deadline(settings.time_limit, started), blocks=blocks)
    if not exact:
        plan_on_kernel(model)
        ctx.simulator()
        if settings.stages is not None and all(a.heuristic is not None for a in model.agents):
            result = plan_staged(ctx, h, progress, started)
            result.policy.planner["evaluation"] = mode
            return result
    work = kernel.entries * h if kernel is not None else 0
    full = exact and ctx.sync and work <= settings.full_work
    if exact and ctx.sync and not full:  # large: one pass at the heuristic's points, as before
        settings = ctx.settings = dataclasses.replace(settings, labels=0, portfolio=("heuristic",), passes=1)
    if exact:
        obs0, weights0 = initial_joint(model)
        top_point = initial_point(model, obs0, weights0)
    else:
        top_point = sampled_initial_point(ctx, settings.episodes)
    planner = {
        "name": "o-mbdp",
        "horizon": h,
        "max_trees": settings.max_trees,
        "restarts": settings.restarts,
        "seed": settings.seed,
        "episodes": settings.episodes,
    }
    planner["evaluation"] = mode
    if exact and ctx.sync:
        planner["mechanisms"] = (
            "labelled points, portfolio, passes, chained plans"
            if full
            else f"one pass at the heuristic's points (kernel entries x horizon = {work:,} > {settings.full_work:,})"
        )
    labelled = settings.labels > 0 and exact and ctx.sync
    sources = _portfolio(ctx, h, kernel, labelled)
    block_stats: dict[str, Any] = {}
    chain_plan: Plan | None = None
    if labelled and settings.passes > 1 and h > settings.block_horizon and settings.blocks:
        snaps, chain_plan = block_rollouts(
            model, h, settings, ctx.rng, block_stats, ctx.deadline, lambda b, s: solve_ombdp(model, b, s)
        )
        sources = [snaps]
        block_stats["chain_value"] = chain_plan.value
    count = settings.max_trees

    def first_points(k: int) -> list[Point]:
        if labelled:
            return [
                p
                for snaps in sources
                for p in [
                    labelled_point(model, snaps[h - k], settings.labels * count),
                    *single_rows(model, snaps[h - k], count, ctx.rng),
                ]
            ]
        return [
            p
            for snaps in sources
            for p in sample_points(
                model, snaps[h - k], count, ctx.rng, flat=exact, conditioned=settings.conditioned * count
            )
        ]

    plan = bottom_up(ctx, h, first_points, top_point, chain_plan, progress)
    pass_values = [plan.value]
    if exact and ctx.sync:
        for number in range(2, settings.passes + 1):
            if ctx.deadline.due() or plan.timed_out:
                break
            policy = extract_policy(model, plan.chain, plan.roots, planner, None)
            snaps = rollout(
                model, h - 1, settings.episodes, ctx.rng, policy=policy, history="nodes", per_agent=labelled
            )

            def again(k: int, snaps: list[Snapshot] = snaps) -> list[Point]:
                if labelled:
                    own = [labelled_point(model, snaps[h - k], settings.labels * count)]
                    own += single_rows(model, snaps[h - k], count, ctx.rng)
                else:
                    own = sample_points(
                        model, snaps[h - k], count, ctx.rng, flat=True, conditioned=POLICY_POINTS * count
                    )
                return own

            nxt = bottom_up(ctx, h, again, top_point, plan, progress, number)
            pass_values.append(nxt.value)
            if nxt.value <= plan.value + 1e-9:
                break
            gain = nxt.value - plan.value
            plan = nxt
            if gain < MIN_PASS_GAIN * max(1.0, abs(plan.value)):
                break  # converged: a further pass would cost as much for less
    ctx.chains = plan.chain
    value = plan.value
    seconds = time.perf_counter() - started
    if plan.timed_out:
        planner["time_limited"] = True
    if exact and not ctx.top_estimated:
        estimate: dict[str, Any] = {"kind": "exact", "value": value, "horizon": h}
    else:
        estimate = {"kind": "planner-estimate", "value": value, "horizon": h}
        planner["samples"] = settings.samples
    policy = extract_policy(model, plan.chain, plan.roots, planner, estimate)
    policy.horizon = h
    stats = {
        "seconds": seconds,
        "trees_per_level": [[len(lv) for lv in c] for c in plan.chain],
        "time_limited": plan.timed_out,
        "pass_values": pass_values,
        **block_stats,
    }
    return PlanResult(policy=policy, value=value, stats=stats)


def _portfolio(
    ctx: PlanContext, h: int, kernel: Kernel | None, per_agent: bool = False
) -> list[list[Snapshot]]:
    """Rollout snapshots of every heuristic of ``Settings.portfolio`` that applies: the
    domain's heuristic, random legal options, the underlying MDP's policy (exact one-step
    models only). Without a domain heuristic, "heuristic" is the random one (run once)."""
    model, settings = ctx.model, ctx.settings
    has_heuristic = all(a.heuristic is not None for a in model.agents)

    def heuristic(use: bool, history: str) -> list[Snapshot]:
        return rollout(
            model, h - 1, settings.episodes, ctx.rng, use_heuristic=use, history=history, per_agent=per_agent
        )

    out: list[list[Snapshot]] = []
    for name in settings.portfolio:
        if name == "heuristic" or (name == "random" and has_heuristic):
            out.append(
                heuristic(name == "heuristic", "observations" if per_agent else settings.point_history)
            )
        elif name == "mdp" and kernel is not None and ctx.sync:
            out.append(
                mdp_rollout(
                    model, kernel, h - 1, settings.episodes, ctx.rng, ctx.acts, ctx.inits, per_agent=per_agent
                )
            )
    if not out:
        out.append(heuristic(True, "observations" if per_agent else "options"))
    return out
