"""O-MBDP (Amato et al., Algorithm 2): memory-bounded dynamic programming over option trees.

Bottom-up, one level per step to go. At level k the candidate trees of an agent are its
backups of the kept level-(k-1) trees; at most ``max_trees`` are kept, chosen as the best
joint trees at belief points reached by the heuristic after h - k steps (points.py). The
top level is chosen at b0. Cost is linear in the horizon: every level does the same work.

Choosing the best joint tree at a point never enumerates the joint product of candidates:
agents alternate best responses. Given the other agents' trees, an agent's value is
separable in its children: once its root option terminates under observation o it follows
child c(o), and those events are disjoint, so each branch is maximised on its own
(``_best_response_sync``). When options may last several steps (asynchronous termination),
the agent's candidates are enumerated one agent at a time and evaluated exactly against the
others' fixed trees (``_best_response_blocks``). Several restarts from random legal trees
guard against poor local optima; ties go to the lowest option / child index.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import MacdecError
from ..flat import state_index
from ..kernel import Kernel, build_kernel
from ..memory import OverBudget, default_budget, size_text
from ..model import CompiledModel
from ..policy import controllers
from .blocks import BlockValues
from .common import PlanResult, extract_policy, initial_joint
from .mc import Rollouts, best_response_mc
from .odp import Progress, synchronous
from .points import Point, chained, labelled_point, rollout, sample_points
from .portfolio import mdp_rollout
from .stop import Deadline
from .trees import Level, backup, backup_count, leaves

TreeSpec = tuple[int, tuple[int, ...]]
BLOCK_WORK_LIMIT = 2e7  # above this, multi-step options are evaluated by Monte Carlo instead
POINTS_PER_TREE = 4  # points examined per kept tree; the trees chosen at the most mass are kept  # (option, child per observation or -1)


@dataclass
class StageSettings:
    """Effort of the staged Monte Carlo planner (staged.py); its cost is about
    stages x points x (restarts + 1) x iterations x agents best responses of 2 rollout batches."""

    points: int = 2  # belief points per level below the top
    restarts: int = 1  # random starts per point, besides the heuristic's trees
    iterations: int = 2  # rounds of best responses per start
    samples: int = 100  # rollouts per root option and point
    top_restarts: int = 3  # random starts at b0 (each simulated on fresh episodes)
    top_samples: int = 400
    passes: int = 1  # planning passes; each further one takes its points from the last policy


@dataclass
class Settings:
    """Effort and mechanisms of O-MBDP (docs/planners.md). With exact evaluation of a model
    whose options last one step, points are labelled (``labels``), sampled first from the
    ``portfolio`` (or, above ``block_horizon``, from chained plans of the ``blocks``
    horizons), and up to ``passes`` - 1 improvement passes re-plan at the best policy's own
    points."""

    max_trees: int = 5
    restarts: int = 4
    iterations: int = 20
    episodes: int = 2000
    seed: int = 0
    portfolio: tuple[str, ...] = ("mdp",)  # first pass's point heuristics
    point_history: str = "options"  # what the first pass's points condition on (points.rollout)
    block_horizon: int = 10  # above it (exact one-step models) the first points are chained plans
    blocks: tuple[int, ...] = (3, 4, 5, 6)  # the short horizons chained for those points
    labels: int = 4  # exact one-step models: labelled points, labels per agent per kept tree (0: off)
    conditioned: int = 2  # first pass: history-conditioned points per kept tree and heuristic
    passes: int = 8  # exact mode: bottom-up passes (each further one at the last policy's points)
    full_work: int = 5_000_000  # kernel entries x horizon up to which the mechanisms above apply
    candidate_limit: int = 20_000
    time_limit: float | None = None
    samples: int = 200  # Monte Carlo rollouts per option and point (large models)
    flat_limit: int | None = None  # |S| x |A| above which evaluation is Monte Carlo (None: no cap)
    max_memory: int | None = None  # bytes for exact evaluation (None: memory.default_budget())
    stages: int | None = 6  # Monte Carlo mode with a heuristic: option levels planned above it
    workers: int | None = None  # staged mode: worker processes (None: one per core)
    stage: StageSettings = field(default_factory=StageSettings)


@dataclass
class _Ctx:
    model: CompiledModel
    blocks: BlockValues
    settings: Settings
    rng: np.random.Generator
    acts: list[np.ndarray] = field(default_factory=list)
    inits: list[np.ndarray] = field(default_factory=list)
    sync: bool = True
    cache: dict[Any, Any] = field(default_factory=dict)
    rollouts: Any = None  # Monte Carlo mode when set
    chains: list[list[Level]] = field(default_factory=list)
    heur_index: list[dict[int, int]] = field(default_factory=list)  # staged mode: option -> kept tree
    deadline: Deadline = field(default_factory=Deadline)  # time limit / stop request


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
    blocks: Any = BlockValues(model.agents, kernel, model.discount, budget) if kernel is not None else None
    ctx = _Ctx(model, blocks, settings, np.random.default_rng(settings.seed))
    ctx.deadline = Deadline(settings.time_limit, started)
    if not exact:
        ctx.rollouts = Rollouts.of(model)
        if settings.stages is not None and all(a.heuristic is not None for a in model.agents):
            result = _staged(ctx, h, settings, progress, started)
            result.policy.planner["evaluation"] = mode
            return result
    ctx.acts = [np.array([o.action for o in a.options], dtype=np.int64) for a in model.agents]
    ctx.inits = [np.array([o.init for o in a.options], dtype=bool) for a in model.agents]
    ctx.sync = synchronous(model)
    work = kernel.entries * h if kernel is not None else 0
    full = exact and ctx.sync and work <= settings.full_work
    if exact and ctx.sync and not full:  # large: one pass at the heuristic's points, as before
        settings = ctx.settings = dataclasses.replace(settings, labels=0, portfolio=("heuristic",), passes=1)
    if exact:
        obs0, weights0 = initial_joint(model)
        top_point = _initial_point(model, obs0, weights0)
    else:
        top_point = _sampled_initial_point(ctx, settings.episodes)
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
    chain_plan: _Plan | None = None
    if labelled and settings.passes > 1 and h > settings.block_horizon and settings.blocks:
        snaps, chain_plan = _block_rollouts(model, h, settings, ctx.rng, block_stats, ctx.deadline)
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
                    *_single_rows(model, snaps[h - k], count, ctx.rng),
                ]
            ]
        return [
            p
            for snaps in sources
            for p in sample_points(
                model, snaps[h - k], count, ctx.rng, flat=exact, conditioned=settings.conditioned * count
            )
        ]

    plan = _bottom_up(ctx, h, first_points, top_point, chain_plan, progress)
    pass_values = [plan.value]
    if exact and ctx.sync:
        for number in range(2, settings.passes + 1):
            if ctx.deadline.due() or plan.timed_out:
                break
            policy = extract_policy(model, plan.chain, plan.roots, planner, None)
            snaps = rollout(
                model, h - 1, settings.episodes, ctx.rng, policy=policy, history="nodes", per_agent=labelled
            )

            def again(k: int, snaps: list[Any] = snaps) -> list[Point]:
                if labelled:
                    own = [labelled_point(model, snaps[h - k], settings.labels * count)]
                    own += _single_rows(model, snaps[h - k], count, ctx.rng)
                else:
                    own = sample_points(
                        model, snaps[h - k], count, ctx.rng, flat=True, conditioned=POLICY_POINTS * count
                    )
                return own

            nxt = _bottom_up(ctx, h, again, top_point, plan, progress, number)
            pass_values.append(nxt.value)
            if nxt.value <= plan.value + 1e-9:
                break
            plan = nxt
    ctx.chains = plan.chain
    value = plan.value
    seconds = time.perf_counter() - started
    if plan.timed_out:
        planner["time_limited"] = True
    if exact:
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


def _block_rollouts(
    model: CompiledModel,
    h: int,
    settings: Settings,
    rng: np.random.Generator,
    stats: dict[str, Any],
    deadline: Deadline,
) -> tuple[list[Any], _Plan]:
    """Top-down points for long horizons. Every horizon of ``Settings.blocks`` is planned;
    for each block length b, h = q b + L with b <= L < 2 b is covered by q plans of b steps
    followed by the plan of L steps (when L was planned), and the chain with the highest sum
    of plan values is rolled out to horizon h, keyed by each agent's node. Where a reset of
    the problem lets short policies be chained (Dec-Tiger: opening a door), these rollouts
    reach the "just reset" beliefs at every step, which the MDP's or a random heuristic's
    rollouts do not; the passes that follow plan at them and improve on the chain. Returns
    the rollouts and the chain as a plan (the first pass keeps its trees)."""
    plans = {}
    for b in settings.blocks:
        if b < h:  # each short plan gets what is left of the time limit (and sees a stop request)
            left = None if deadline.limit is None else max(deadline.remaining() or 0.0, 1e-3)
            plans[b] = solve_ombdp(model, b, dataclasses.replace(settings, time_limit=left))
    stats["block_values"] = {b: r.value for b, r in plans.items()}
    best: tuple[float, list[int]] | None = None
    for b in plans:
        tail = b + (h - b) % b
        if tail in plans:
            q = (h - tail) // b
            score = q * plans[b].value + plans[tail].value
            if best is None or score > best[0] + 1e-9:
                best = (score, [b] * q + [tail])
    assert best is not None
    stats["block_chain"] = best[1]
    ctrls = chained([controllers(plans[b].policy, model) for b in best[1]])
    snaps = rollout(model, h - 1, settings.episodes, rng, history="nodes", per_agent=True, ctrls=ctrls)
    return snaps, _plan_of(model, ctrls, h)


def _plan_of(model: CompiledModel, ctrls: list[Any], h: int) -> _Plan:
    """A finite-horizon controller as a plan of h levels (level k: the nodes it may be in
    with k steps to go), valued exactly; a pass given it as ``previous`` keeps its trees."""
    from ..exact import evaluate_exact

    chain: list[list[Level]] = []
    roots: list[dict[int, int]] = []
    for c in ctrls:
        starts = {int(o): int(c.start[o]) for o in np.flatnonzero(c.start >= 0)}
        layers = [sorted(set(starts.values()))]
        for _ in range(h - 1):
            nxt = c.next[layers[-1]]
            layers.append(sorted({int(x) for x in nxt.ravel() if x >= 0}))
        levels: list[Level] = []
        below: Level | None = None
        for t in range(h - 1, -1, -1):
            nodes = np.array(layers[t], dtype=np.int64)
            child = np.full((nodes.size, c.next.shape[1]), -1, dtype=np.int64)
            if t < h - 1:
                position = np.full(c.next.shape[0], -1, dtype=np.int64)
                position[layers[t + 1]] = np.arange(len(layers[t + 1]))
                child = np.where(c.next[nodes] >= 0, position[np.maximum(c.next[nodes], 0)], -1)
            below = Level(c.option[nodes], child, below, 1 if below is None else below.depth + 1)
            levels.append(below)
        chain.append(levels)
        roots.append({o: layers[0].index(node) for o, node in starts.items()})
    value = evaluate_exact(model, ctrls, horizon=h).value
    return _Plan(chain, roots, value)


def _single_rows(model: CompiledModel, snapshot: Any, count: int, rng: np.random.Generator) -> list[Point]:
    """``count`` single sampled rows of a snapshot (diversity where the mixtures agree)."""
    s, obs, _ = snapshot
    episodes = s.shape[0]
    out = []
    for r in rng.choice(episodes, size=count, replace=True):
        states = s[r : r + 1]
        out.append(Point(states, state_index(model, states), obs[r : r + 1], np.ones(1), mass=1.0 / episodes))
    return out


def _portfolio(ctx: _Ctx, h: int, kernel: Kernel | None, per_agent: bool = False) -> list[list[Any]]:
    """Rollout snapshots of every heuristic of ``Settings.portfolio`` that applies: the
    domain's heuristic, random legal options, the underlying MDP's policy (exact one-step
    models only). Without a domain heuristic, "heuristic" is the random one (run once)."""
    model, settings = ctx.model, ctx.settings
    has_heuristic = all(a.heuristic is not None for a in model.agents)
    out: list[list[Any]] = []
    for name in settings.portfolio:
        if name == "heuristic" or (name == "random" and has_heuristic):
            history = "observations" if per_agent else settings.point_history
            out.append(
                rollout(
                    model,
                    h - 1,
                    settings.episodes,
                    ctx.rng,
                    use_heuristic=name == "heuristic",
                    history=history,
                    per_agent=per_agent,
                )
            )
        elif name == "mdp" and kernel is not None and ctx.sync:
            out.append(
                mdp_rollout(
                    model, kernel, h - 1, settings.episodes, ctx.rng, ctx.acts, ctx.inits, per_agent=per_agent
                )
            )
    if not out:
        out.append(
            rollout(
                model,
                h - 1,
                settings.episodes,
                ctx.rng,
                history="observations" if per_agent else "options",
                per_agent=per_agent,
            )
        )
    return out


POLICY_POINTS = 50


@dataclass
class _Plan:
    """The result of one bottom-up pass: per agent its chain of levels (bottom first), the
    root per initial observation, the exact (or estimated) value at b0."""

    chain: list[list[Level]]
    roots: list[dict[int, int]]
    value: float
    timed_out: bool = False


def _reachable(plan: _Plan, i: int) -> list[list[int]]:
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


def _bottom_up(
    ctx: _Ctx,
    h: int,
    points_at: Any,
    top_point: Point,
    previous: _Plan | None,
    progress: Progress | None,
    number: int = 1,
) -> _Plan:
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
    heur_specs: list[dict[int, TreeSpec]] = [{} for _ in range(n)]
    reach = [_reachable(previous, i) for i in range(n)] if previous is not None else None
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
            heur_specs = [_heuristic_specs(model.agents[i], heur_index[i], k) for i in range(n)]
        forced: list[dict[int, TreeSpec]] = [{} for _ in range(n)]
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
        best_top: tuple[float, list[dict[int, TreeSpec]]] | None = None
        for p in points:
            extra = _heuristic_seed(model, heur_specs, p) if heuristic and k == h else []
            if k == h and previous is not None:
                extra = [[{o: forced[i][t] for o, t in previous.roots[i].items()} for i in range(n)], *extra]
            joint, v = _best_joint(ctx, candidates, k, p, first_level=kept[0] is None, extra=extra)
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
            new_levels.append(_level_from_specs(model.agents[i], specs, kept[i]))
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
    return _Plan(chain, roots, value, timed_out)


def choose_evaluation(
    model: CompiledModel, settings: Settings, budget: int
) -> tuple[Kernel | None, dict[str, Any]]:
    """Exact evaluation (the sparse kernel) when it fits the memory budget and the best
    responses it needs are affordable, else Monte Carlo.

    With options that last several steps, an exact best response enumerates the agent's
    candidate trees (every option x a kept tree per terminal observation); when that count
    (bounded with the trees a level keeps) passes ``candidate_limit`` and every agent has a
    heuristic, the staged Monte Carlo planner over the heuristic is chosen before the kernel
    is built. Returns the kernel (None for Monte Carlo) and the decision as stored in the
    policy's planner settings: ``{"mode", "reason", "budget"}`` (``kernel_bytes`` when exact)."""
    pairs = model.n_states * model.n_joint_actions
    decision: dict[str, Any] = {"budget": budget}
    if settings.flat_limit is not None and pairs > settings.flat_limit:
        reason = f"{pairs:,} (state, joint action) pairs, over the flat limit of {settings.flat_limit:,}"
        return None, {"mode": "monte-carlo", "reason": reason, **decision}
    heuristic = all(a.heuristic is not None for a in model.agents)
    if not synchronous(model) and heuristic and settings.stages is not None:
        kept = settings.max_trees + max(len(a.options) for a in model.agents)  # + the heuristic's trees
        count = max(sum(kept ** len(o.terminal) for o in a.options) for a in model.agents)
        if count > settings.candidate_limit:
            many = f"{count:,}" if count < 10**9 else f"about 10^{len(str(count)) - 1}"
            reason = (
                f"options last several steps and an exact best response would enumerate up to "
                f"{many} candidate trees per agent (limit {settings.candidate_limit:,}); "
                f"staged planning over the heuristic"
            )
            return None, {"mode": "monte-carlo", "reason": reason, **decision}
    try:
        kernel = build_kernel(model, budget // 2)
    except OverBudget as exc:
        reason = (
            f"{exc.what} needs at least {size_text(exc.needed)}, over half the memory budget of "
            f"{size_text(budget)}"
        )
        return None, {"mode": "monte-carlo", "reason": reason, **decision}
    reason = (
        f"{kernel.entries:,} kernel entries in {size_text(kernel.nbytes)}, "
        f"within the memory budget of {size_text(budget)}"
    )
    return kernel, {"mode": "exact", "reason": reason, "kernel_bytes": kernel.nbytes, **decision}


def _staged(ctx: _Ctx, h: int, settings: Settings, progress: Progress | None, started: float) -> PlanResult:
    from .staged import solve_staged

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


def _initial_point(model: CompiledModel, obs0: np.ndarray, weights0: np.ndarray) -> Point:
    rows_s, rows_o, rows_w = [], [], []
    for o, w in zip(obs0, weights0, strict=True):
        for s in np.flatnonzero(w > 0):
            rows_s.append(int(s))
            rows_o.append(o)
            rows_w.append(float(w[s]))
    flat = np.array(rows_s, dtype=np.int64)
    return Point(
        np.zeros((len(flat), 0), dtype=np.int64),
        flat,
        np.array(rows_o, dtype=np.int64).reshape(len(flat), -1),
        np.array(rows_w),
        split=True,
    )


def _flat_to_states(model: CompiledModel, point: Point) -> np.ndarray:
    from ..flat import all_states

    assert point.flat is not None
    return all_states(model)[point.flat]


def _sampled_initial_point(ctx: _Ctx, episodes: int) -> Point:
    engine = ctx.rollouts.engine
    s = engine.sample_initial(episodes, ctx.rng)
    none = np.full((episodes, len(ctx.model.agents)), -1, dtype=np.int64)
    obs = engine.sample_observations(s, none, ctx.rng, initial=True)
    return Point(s, None, obs, np.full(episodes, 1.0 / episodes), split=True)


def _level_from_specs(agent: Any, specs: list[TreeSpec], below: Level | None) -> Level:
    option = np.array([m for m, _ in specs], dtype=np.int64)
    child = np.array([c for _, c in specs], dtype=np.int64).reshape(len(specs), agent.n_obs)
    return Level(option, child, below, 1 if below is None else below.depth + 1)


# ------------------------------------------------------------------------------ alternation
def _heuristic_specs(agent: Any, below: dict[int, int], k: int) -> dict[int, TreeSpec]:
    """Level-k trees that follow the heuristic: option m, then the heuristic's next option."""
    table = agent.heuristic
    assert table is not None
    out: dict[int, TreeSpec] = {}
    for m, opt in enumerate(agent.options):
        child = [-1] * agent.n_obs
        if k > 1:
            ok = True
            for o in opt.terminal:
                pick = table[m + 1][o]
                if pick < 0 or pick not in below:
                    ok = False
                    break
                child[o] = below[pick]
            if not ok:
                continue
        out[m] = (m, tuple(child))
    return out


def _heuristic_seed(
    model: CompiledModel, specs: list[dict[int, TreeSpec]], point: Point
) -> list[list[dict[int, TreeSpec]]]:
    seed = []
    for i, agent in enumerate(model.agents):
        choice = {}
        table = agent.heuristic
        assert table is not None
        for o in np.unique(point.obs[:, i]):
            pick = table[0][int(o)]
            if pick < 0 or pick not in specs[i]:
                return []
            choice[int(o)] = specs[i][pick]
        seed.append(choice)
    return [seed]


def _best_joint(
    ctx: _Ctx,
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
    extra: list[list[dict[int, TreeSpec]]] | None = None,
) -> tuple[list[dict[int, TreeSpec]], float]:
    n = len(ctx.model.agents)
    best: tuple[float, list[dict[int, TreeSpec]]] | None = None
    seeds = (extra or []) + _constant_seeds(ctx, kept, point, first_level)
    memo: dict[Any, tuple[dict[int, TreeSpec], float]] = {}
    starts = seeds + [None] * max(1, ctx.settings.restarts)
    for seed in starts:
        if best is not None and ctx.deadline.due():
            break
        if seed is None:
            fixed = [_random_choice(ctx, i, kept[i], point, first_level) for i in range(n)]
        else:
            fixed = seed
        value = float("-inf")
        for _ in range(ctx.settings.iterations):
            before = value
            for i in range(n):
                # a best response depends only on the others' trees: memoise it per point
                key = (i, tuple(tuple(sorted(fixed[j].items())) for j in range(n) if j != i))
                if key not in memo:
                    memo[key] = _best_response(ctx, i, fixed, kept, k, point, first_level)
                fixed[i], value = memo[key]
                fixed[i] = dict(fixed[i])
            if value <= before + 1e-12 or ctx.deadline.due():
                break
        if best is None or value > best[0] + 1e-12:
            best = (value, [dict(f) for f in fixed])
    assert best is not None
    return best[1], best[0]


SEED_LIMIT = 16


def _constant_seeds(
    ctx: _Ctx, kept: list[Level], point: Point, first_level: bool
) -> list[list[dict[int, TreeSpec]]]:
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
                for o, rows in _groups(point, i).items():
                    if not _legal(ctx.inits[i], point, i, rows)[m]:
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


def _groups(point: Point, i: int) -> dict[int, np.ndarray]:
    """Rows of the point that share one tree of agent i. At the top level (``point.split``) the
    root is indexed by the initial observation; elsewhere one tree serves the whole point and
    is keyed by the first row's observation."""
    if point.split:
        keys = point.keys()[:, i]
        return {int(o): np.flatnonzero(keys == o) for o in np.unique(keys)}
    return {int(point.keys()[0, i]): np.arange(point.obs.shape[0])}


def _tree_for(choice: dict[int, TreeSpec], point: Point, j: int, r: int) -> TreeSpec:
    if point.split:
        return choice[int(point.keys()[r, j])]
    return next(iter(choice.values()))


def _trees_per_row(
    choice: dict[int, TreeSpec], point: Point, j: int, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Agent j's tree at each of these rows: root options (rows,) and children (rows, n_obs)."""
    if not point.split:
        m, child = next(iter(choice.values()))
        return np.full(rows.size, m, dtype=np.int64), np.broadcast_to(
            np.array(child, dtype=np.int64), (rows.size, len(child))
        )
    keys = sorted(choice)
    table_m = np.array([choice[o][0] for o in keys], dtype=np.int64)
    table_c = np.array([choice[o][1] for o in keys], dtype=np.int64)
    pick = np.searchsorted(np.array(keys), point.keys()[rows, j])
    return table_m[pick], table_c[pick]


def _legal(init: np.ndarray, point: Point, i: int, rows: np.ndarray) -> np.ndarray:
    """Options legal under every observation of agent i in these rows."""
    return np.all(init[:, point.obs[rows, i]], axis=1)


def _random_choice(ctx: _Ctx, i: int, kept: Level, point: Point, first_level: bool) -> dict[int, TreeSpec]:
    agent = ctx.model.agents[i]
    out = {}
    for o, rows in _groups(point, i).items():
        legal = np.flatnonzero(_legal(ctx.inits[i], point, i, rows))
        if legal.size == 0:
            raise MacdecError(f"agent {agent.name} has no option legal under an observation it can receive")
        m = int(ctx.rng.choice(legal))
        child = np.full(agent.n_obs, -1, dtype=np.int64)
        if not first_level:
            for t in agent.options[m].terminal:
                ok = np.flatnonzero(ctx.inits[i][kept.option, t])
                if ok.size == 0:
                    break
                child[t] = int(ctx.rng.choice(ok))
        out[o] = (m, tuple(int(c) for c in child))
    return out


def _best_response(
    ctx: _Ctx,
    i: int,
    fixed: list[dict[int, TreeSpec]],
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
) -> tuple[dict[int, TreeSpec], float]:
    if ctx.rollouts is None and ctx.sync:
        return _best_response_sync(ctx, i, fixed, kept, k, point, first_level)
    small = first_level or backup_count(ctx.model.agents[i], kept[i]) <= ctx.settings.candidate_limit
    work = (ctx.blocks.kernel.entries if ctx.blocks is not None else math.inf) * k * k
    if ctx.rollouts is None and small and work <= BLOCK_WORK_LIMIT:
        return _best_response_blocks(ctx, i, fixed, kept, k, point, first_level)
    if ctx.rollouts is None:
        ctx.rollouts = Rollouts.of(ctx.model)  # too many candidates to enumerate: estimate instead
    if point.states.shape[1] == 0:
        point.states = _flat_to_states(ctx.model, point)
    return best_response_mc(ctx, i, fixed, kept, k, point, first_level, ctx.chains, ctx.settings.samples)


def _best_response_sync(
    ctx: _Ctx,
    i: int,
    fixed: list[dict[int, TreeSpec]],
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
) -> tuple[dict[int, TreeSpec], float]:
    """Exact best response when every option lasts one step (see module docstring).

    For each legal option m and observation o, Q[m, o, sigma] is the expected value of
    continuing in situation sigma of the kept level below, summed over the kernel's entries
    (s', joint observation) of every point row's (state, joint action); each branch takes its
    best legal child independently."""
    model, blocks = ctx.model, ctx.blocks
    kernel: Kernel = blocks.kernel
    n = len(model.agents)
    agent = model.agents[i]
    n_act = [len(a.actions) for a in model.agents]
    n_obs = [a.n_obs for a in model.agents]
    a_strides = np.array([int(np.prod(n_act[j + 1 :])) for j in range(n)], dtype=np.int64)
    others = [j for j in range(n) if j != i]
    assert point.flat is not None
    n_opt = len(agent.options)
    terminal = np.zeros((n_opt, agent.n_obs), dtype=bool)
    for m, opt in enumerate(agent.options):
        terminal[m, opt.terminal] = True
    if not first_level:
        key = (i, k, tuple(lv.uid for lv in kept))
        if key not in ctx.cache:
            V = blocks.values(tuple(kept), k - 1)
            sits = [blocks.sits(j, kept[j]) for j in range(n)]
            legal_child = ctx.inits[i][kept[i].option].T  # (obs, kept trees)
            child_sit = np.where(legal_child, sits[i].of.T, -1)  # (obs, kept trees)
            ctx.cache.clear()
            ctx.cache[key] = (np.ascontiguousarray(np.moveaxis(V, i, -1)), sits, child_sit)
        Vm, sits, child_sit = ctx.cache[key]  # Vm: (..others' situations.., s', own situations)
    choice: dict[int, TreeSpec] = {}
    total = 0.0
    for g, rows in _groups(point, i).items():
        w = point.weight[rows]
        s_rows = point.flat[rows]
        opts = np.flatnonzero(_legal(ctx.inits[i], point, i, rows))
        roots, children = {}, {}
        for j in others:  # the others' trees per row: option (rows,), children (rows, n_obs_j)
            roots[j], children[j] = _trees_per_row(fixed[j], point, j, rows)
        ja_other = np.zeros(rows.size, dtype=np.int64)
        for j in others:
            ja_other += ctx.acts[j][roots[j], point.obs[rows, j]] * a_strides[j]
        ja = ctx.acts[i][opts][:, point.obs[rows, i]] * a_strides[i] + ja_other[None, :]  # (legal, rows)
        score = np.full(n_opt, -np.inf)
        score[opts] = (kernel.R[s_rows[None, :], ja] * w[None, :]).sum(axis=1)
        child = np.full((n_opt, agent.n_obs), -1, dtype=np.int64)
        if not first_level and opts.size:
            Q = _continuations(kernel, Vm, sits, children, others, i, n_obs, ja, s_rows, w)
            Q = Q.reshape(opts.size, agent.n_obs, -1)  # (legal options, o, own situations)
            G = np.where(
                child_sit[None, :, :] >= 0,
                np.take_along_axis(Q, np.maximum(child_sit, 0)[None, :, :].repeat(opts.size, 0), axis=2),
                -np.inf,
            )  # (legal options, o, kept trees)
            best_child = np.argmax(G, axis=2)
            best_value = np.take_along_axis(G, best_child[:, :, None], axis=2)[:, :, 0]
            cont = np.where(terminal[opts], best_value, 0.0).sum(axis=1)
            score[opts] = score[opts] + blocks.gamma * cont
            child[opts] = np.where(terminal[opts], best_child, -1)
        m = int(np.argmax(score))
        choice[g] = (m, tuple(int(c) for c in child[m]))
        total += float(score[m])
    return choice, total


def _continuations(
    kernel: Kernel,
    Vm: np.ndarray,
    sits: list[Any],
    children: dict[int, np.ndarray],
    others: list[int],
    i: int,
    n_obs: list[int],
    ja: np.ndarray,
    s_rows: np.ndarray,
    w: np.ndarray,
) -> np.ndarray:
    """Q[(option, o), sigma] = sum over rows r and kernel entries (s', jo) of (s_r, ja[option, r])
    of w_r P(s', jo) V[others' child situations under their part of jo, sigma, s'], where agent
    i observes o (its part of jo). Chunked over (option, row) pairs."""
    from scipy.sparse import csr_matrix

    n_rows = ja.shape[1]
    X = Vm.shape[-1]
    obs_of = kernel.agent_obs()
    Q = np.zeros((ja.shape[0] * n_obs[i], X))
    pair_a, pair_s = ja.ravel(), np.tile(s_rows, ja.shape[0])
    lo_e = kernel.start[pair_a * kernel.n_states + pair_s]
    mean = float((kernel.start[pair_a * kernel.n_states + pair_s + 1] - lo_e).mean())
    per = max(1, int(CHUNK_ENTRIES // max(1.0, X * max(1.0, mean))))
    for lo in range(0, pair_a.shape[0], per):
        ent, pair = kernel.rows(pair_a[lo : lo + per], pair_s[lo : lo + per])
        if not ent.size:
            continue
        pair = pair + lo
        opt, r = pair // n_rows, pair % n_rows
        o_all = obs_of[ent]
        index: list[Any] = []
        for j in others:
            cj = children[j][r, o_all[:, j]]
            sit = sits[j].of[np.maximum(cj, 0), o_all[:, j]]
            index.append(np.where(cj >= 0, sit, 0))
        vals = Vm[(*index, kernel.next_state[ent])]  # (entries, own situations)
        weight = kernel.prob[ent] * w[r]
        key = opt * n_obs[i] + o_all[:, i]
        if X <= DENSE_SITUATIONS:  # one bincount over (key, situation) cells: no sparse matrix set-up
            cell = (key[:, None] * X + np.arange(X)[None, :]).ravel()
            Q += np.bincount(cell, weights=(weight[:, None] * vals).ravel(), minlength=Q.size).reshape(
                Q.shape
            )
        else:
            Q += csr_matrix((weight, (key, np.arange(ent.size))), shape=(Q.shape[0], ent.size)) @ vals
    return Q


CHUNK_ENTRIES = 4_000_000
DENSE_SITUATIONS = 64  # up to this many own situations, Q is summed by one bincount


def _best_response_blocks(
    ctx: _Ctx,
    i: int,
    fixed: list[dict[int, TreeSpec]],
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
) -> tuple[dict[int, TreeSpec], float]:
    """Best response by enumerating this agent's candidates (options may last several steps)."""
    model, blocks = ctx.model, ctx.blocks
    n = len(model.agents)
    agent = model.agents[i]
    if first_level:
        cand = leaves(agent)
    else:
        count = backup_count(agent, kept[i])
        if count > ctx.settings.candidate_limit:
            raise MacdecError(
                f"O-MBDP would enumerate {count:,} candidate trees for agent {agent.name} "
                f"(limit {ctx.settings.candidate_limit:,}); lower --max-trees"
            )
        cand = backup(agent, kept[i], ctx.settings.candidate_limit)
    levels: list[Level] = []
    maps: list[dict[int, int]] = []
    for j in range(n):
        if j == i:
            levels.append(cand)
            maps.append({})
            continue
        specs = sorted(set(fixed[j].values()))
        levels.append(_level_from_specs(model.agents[j], specs, None if first_level else kept[j]))
        maps.append(
            {int(o): specs.index(_tree_for(fixed[j], point, j, r)) for r, o in enumerate(point.obs[:, j])}
        )
    V = blocks.values(tuple(levels), k)
    sit = [blocks.sits(j, levels[j]) for j in range(n)]
    assert point.flat is not None
    choice: dict[int, TreeSpec] = {}
    total = 0.0
    for g, rows in _groups(point, i).items():
        legal = _legal(ctx.inits[i], point, i, rows)[cand.option]
        for r in rows:
            legal &= sit[i].of[:, point.obs[r, i]] >= 0
        scores = np.zeros(len(cand))
        for r in rows:
            idx: list[Any] = []
            for j in range(n):
                if j == i:
                    idx.append(np.where(legal, sit[i].of[:, point.obs[r, i]], 0))
                else:
                    oj = int(point.obs[r, j])
                    idx.append(np.full(len(cand), sit[j].of[maps[j][oj], oj]))
            idx.append(np.full(len(cand), point.flat[r]))
            scores += point.weight[r] * V[tuple(idx)]
        scores = np.where(legal, scores, -np.inf)
        pick = int(np.argmax(scores))
        choice[g] = (int(cand.option[pick]), tuple(int(c) for c in cand.child[pick]))
        total += float(scores[pick])
    blocks.forget({lv.uid for j, lv in enumerate(levels) if j != i})
    return choice, total
