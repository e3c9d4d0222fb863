"""O-MBDP over decision stages with the heuristic as the tail (large models, Monte Carlo).

The exact O-MBDP (ombdp.py) builds one level per primitive step to go, which makes its
Monte Carlo mode quadratic in the horizon. For models too large for flat tensors that have
a hand-coded heuristic, this planner keeps O-MBDP's structure (bottom-up levels, at most
``max_trees`` trees per agent and level, chosen by alternating best responses at belief
points reached by the heuristic) but counts levels in *options*, not steps:

* Level 0, the tail, is the heuristic's finite-state controller: one node per option m,
  whose children are the heuristic's choices after m. Every tree eventually runs into it,
  so a policy never ends before the horizon.
* Level k (1..``stages``) trees run one option and, under each terminal observation, a kept
  level-(k-1) tree. The top level (k = ``stages``) is chosen at b0.
* Level k's points are heuristic-rollout rows at time t_k = round((stages - k) * tau),
  tau = the heuristic's mean option duration; a tree at such a point is scored by rollouts
  to the horizon (h - t_k steps), the tail included. Every level costs about the same, so
  the planner is linear in the number of stages and in the horizon.

Invariants: every tree only has children legal under the observation they are entered with
(the tail's are the heuristic's, checked when the domain was compiled); the heuristic's own
trees are kept at every level, so the planner can always reproduce the heuristic.
The result is an ``fsc`` policy: the planned trees on top of the heuristic's controller.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from ..model import Agent, CompiledModel
from ..policy import Policy
from .common import PlanResult, extract_policy
from .context import Joint, PlanContext, Progress
from .joint import cover_specs, heuristic_seed, heuristic_specs, level_from_specs, sampled_initial_point
from .mc import MonteCarlo
from .points import Point, Snapshot, rollout, sample_points
from .search import alternate
from .trees import Level, TreeSpec
from .workers import run_jobs

T = TypeVar("T")


def tail_level(agent: Agent) -> Level:
    """The heuristic as level 0: node m runs option m, then the heuristic's next option."""
    table = np.asarray(agent.heuristic, dtype=np.int64)  # (1 + options, n_obs)
    n = len(agent.options)
    return Level(np.arange(n, dtype=np.int64), table[1:].copy(), None, 0)


def plan_staged(ctx: PlanContext, h: int, progress: Progress | None, started: float) -> PlanResult:
    """O-MBDP's staged mode (the module docstring), with ``Settings.stages`` option levels:
    the policy, marked as such in its planner settings, and its estimated value."""
    settings = ctx.settings
    assert settings.stages is not None
    policy, out = solve_staged(ctx, h, settings.stages, progress)
    policy.planner = {
        "name": "o-mbdp",
        "horizon": h,
        "max_trees": settings.max_trees,
        "seed": settings.seed,
        "episodes": settings.episodes,
        "stages": settings.stages,
        "tail": "heuristic",
        "stage_effort": dataclasses.asdict(settings.stage),
    }
    if out["stats"]["time_limited"]:
        policy.planner["time_limited"] = True
    policy.value = {"kind": "planner-estimate", "value": out["value"], "horizon": h}
    policy.horizon = h
    out["stats"]["seconds"] = time.perf_counter() - started
    return PlanResult(policy=policy, value=out["value"], stats=out["stats"])


def solve_staged(
    ctx: PlanContext, h: int, stages: int, progress: Progress | None = None
) -> tuple[Policy, dict[str, Any]]:
    """Plan ``stages`` option levels above the heuristic (see the module docstring). With
    ``passes`` > 1, each further pass takes its belief points from rollouts of the previous
    pass's policy instead of the heuristic's (the tail stays the heuristic), so situations
    that only the planned policy reaches (a robot waiting for a signal, a light switched on)
    get trees of their own; the best pass's policy on common fresh episodes is returned."""
    from ..simulate import simulate

    model: CompiledModel = ctx.model
    settings = ctx.settings
    started = time.perf_counter()
    ctx.simulator()
    passes = max(1, settings.stage.passes)
    results: list[tuple[Policy, float, dict[str, Any]]] = []
    previous: Policy | None = None
    for number in range(passes):
        if results and ctx.deadline.due():
            break
        policy, value, stats = _plan_pass(ctx, h, stages, previous, number, started, progress)
        results.append((policy, value, stats))
        previous = policy
    best = 0
    if len(results) > 1:
        seed = int(ctx.rng.integers(2**31))
        means = [
            simulate(model, r[0], episodes=settings.episodes, seed=seed, horizon=h).mean for r in results
        ]
        best = max(range(len(results)), key=lambda j: (means[j], -j))
        results = [(p, m, st) for (p, _, st), m in zip(results, means, strict=True)]
    policy, value, stats = results[best]
    stats = dict(stats, seconds=time.perf_counter() - started, passes=passes, pass_chosen=best + 1)
    stats["pass_values"] = [r[1] for r in results]
    if progress:
        progress({"level": stages, "levels": stages, "trees": [1] * len(model.agents), "value": value})
    return policy, {"value": value, "stats": stats}


def _plan_pass(
    ctx: PlanContext,
    h: int,
    stages: int,
    previous: Policy | None,
    number: int,
    started: float,
    progress: Progress | None,
) -> tuple[Policy, float, dict[str, Any]]:
    """One bottom-up pass: levels 1..stages-1 at points from rollouts of ``previous`` (the
    heuristic when None), then the top at b0."""
    model: CompiledModel = ctx.model
    settings = ctx.settings
    stage = settings.stage
    n = len(model.agents)
    tails = [tail_level(a) for a in model.agents]
    chains: list[list[Level]] = [[t] for t in tails]
    ctx.chains = chains
    kept: list[Level] = list(tails)
    heur_index: list[dict[int, int]] = [{m: m for m in range(len(a.options))} for a in model.agents]
    ctx.heur_index = heur_index  # unreached branches default to the heuristic (mc._default_child)
    snapshots, tau = _snapshots(model, h, settings.episodes, ctx.rng, previous)
    top_point = sampled_initial_point(ctx, settings.episodes)
    timed_out = False
    last_level = 0.0  # seconds the last level took: one that cannot finish in time is not begun
    salt = 1000 * number  # a further pass draws its own seeds
    for k in range(1, stages):
        if ctx.deadline.due(reserve=last_level):
            timed_out = True  # the levels built so far, then the top over them
            break
        level_started = time.perf_counter()
        max_trees = settings.max_trees
        heur_specs = [heuristic_specs(model.agents[i], heur_index[i], 2) for i in range(n)]
        t = min(h - 1, round((stages - k) * tau))
        points = sample_points(model, snapshots[t], max_trees, ctx.rng, flat=False)[: stage.points]
        chosen: list[dict[TreeSpec, float]] = [{} for _ in range(n)]
        jobs = [
            _on(ctx, _searcher(ctx, kept, h - t, p, heuristic_seed(model, heur_specs, p), stage.samples))
            for p in points
        ]
        for p, found in zip(points, run_jobs(jobs, (settings.seed, k + salt), settings.workers), strict=True):
            joint = found[0][0]
            for i in range(n):
                for spec in joint[i].values():
                    chosen[i][spec] = chosen[i].get(spec, 0.0) + p.mass
        new_levels = []
        for i in range(n):
            mass = chosen[i]
            ranked = sorted(mass, key=lambda spec: -mass[spec])[:max_trees]
            specs = ranked + [spec for spec in heur_specs[i].values() if spec not in ranked]
            specs += cover_specs(model.agents[i], specs, kept[i])
            level = level_from_specs(model.agents[i], specs, kept[i])
            new_levels.append(level)
            heur_index[i].clear()
            heur_index[i].update({m: specs.index(spec) for m, spec in heur_specs[i].items() if spec in specs})
            chains[i].append(level)
        kept = new_levels
        last_level = time.perf_counter() - level_started
        if progress:
            progress({"level": k, "levels": stages, "trees": [len(lv) for lv in kept], "value": None})
    heur_specs = [heuristic_specs(model.agents[i], heur_index[i], 2) for i in range(n)]
    policy, value, tried = _top(
        ctx, kept, chains, top_point, heuristic_seed(model, heur_specs, top_point), h, salt, last_level
    )
    stats = {
        "trees_per_level": [[len(lv) for lv in c[1:]] for c in chains],
        "time_limited": timed_out,
        "stages": stages,
        "option_steps": tau,
        "top_candidates": tried,
    }
    return policy, value, stats


def _snapshots(
    model: CompiledModel, h: int, episodes: int, rng: np.random.Generator, policy: Policy | None = None
) -> tuple[list[Snapshot], float]:
    """Rollouts of ``policy`` (default: the heuristic) for every time step, and the mean
    number of steps an option lasts."""
    starts: list[int] = []
    snaps = rollout(model, h - 1, episodes, rng, starts=starts, policy=policy)
    tau = (h - 1) * episodes * len(model.agents) / max(1, sum(starts))
    return snaps, float(max(1.0, tau))


def _searcher(
    ctx: PlanContext,
    kept: list[Level],
    steps: int,
    point: Point,
    seeds: list[Joint],
    samples: int,
    seeded_only: bool = False,
) -> Callable[[], list[tuple[Joint, float]]]:
    """Alternating Monte Carlo best responses from the given seeds plus the stage's random
    restarts (none with ``seeded_only``): the joint trees each start ends with and their
    estimated values, best first (ties: the earlier start)."""
    starts: list[Joint | None] = [s for s in seeds if s]
    if not seeded_only:
        starts += [None] * ctx.settings.stage.restarts
    iterations = ctx.settings.stage.iterations

    def search() -> list[tuple[Joint, float]]:
        finals = alternate(ctx, MonteCarlo(samples), starts or [None], kept, steps, point, False, iterations)
        order = sorted(range(len(finals)), key=lambda j: -finals[j][1])
        return [finals[j] for j in order]

    return search


def _on(ctx: PlanContext, work: Callable[[], T]) -> Callable[[np.random.Generator], T]:
    """``work`` as a worker job: run with the job's own generator as the planner's."""

    def job(rng: np.random.Generator) -> T:
        saved, ctx.rng = ctx.rng, rng
        try:
            return work()
        finally:
            ctx.rng = saved

    return job


def _top(
    ctx: PlanContext,
    kept: list[Level],
    chains: list[list[Level]],
    point: Point,
    seeds: list[Joint],
    h: int,
    salt: int = 0,
    reserve: float = 0.0,
) -> tuple[Policy, float, list[float]]:
    """The top level at b0. The joint trees found from every start, and the heuristic's own
    (first), are each simulated on the same fresh episodes; the best mean wins (ties: the
    earlier). Selecting on independent episodes keeps the planner's optimistic Monte Carlo
    maxima out of the choice and out of the reported value."""
    from ..simulate import simulate

    model = ctx.model
    starts = [[s] for s in seeds if s] + [[]] * ctx.settings.stage.top_restarts or [[]]
    jobs = [
        _on(ctx, _searcher(ctx, kept, h, point, start, ctx.settings.stage.top_samples, bool(start)))
        for start in starts
    ]
    # stopping (or no time for a search as long as the last level): the heuristic's start
    due = ctx.deadline.due(reserve) and bool(seeds)
    found = (
        []
        if due
        else [r for rs in run_jobs(jobs, (ctx.settings.seed, salt), ctx.settings.workers) for r in rs]
    )
    candidates = [j for j, _ in ([(seeds[0], 0.0)] if seeds else []) + found]
    seed = int(ctx.rng.integers(2**31))
    best: tuple[float, Policy] | None = None
    tried: list[float] = []
    seen: set[Any] = set()
    for joint in candidates:
        key = tuple(tuple(sorted(c.items())) for c in joint)
        if key in seen:
            continue
        seen.add(key)
        roots, top = [], []
        for i, agent in enumerate(model.agents):
            specs = sorted(set(joint[i].values()))
            top.append(chains[i] + [level_from_specs(agent, specs, kept[i])])
            roots.append({o: specs.index(spec) for o, spec in joint[i].items()})
        policy = extract_policy(model, top, roots, {}, None, tail=True)
        mean = simulate(model, policy, episodes=ctx.settings.episodes, seed=seed, horizon=h).mean
        tried.append(mean)
        if best is None or mean > best[0] + 1e-12:
            best = (mean, policy)
    assert best is not None
    return best[1], best[0], tried
