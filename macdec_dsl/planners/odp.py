"""O-DP (Amato et al., Algorithm 1): exhaustive backups of legal option trees, then exact
evaluation of every joint combination, returning a hierarchically optimal joint policy.

Levels: a tree of level k is valid for any k remaining steps (each option runs at least one
step), so ``horizon`` levels guarantee that every joint combination reaches the horizon.

Pruning (sound, optional): when every option of every agent terminates after each step with
probability 1 (a Dec-POMDP), all agents descend one level per step, so the level-k block of
values V[q_1, ..., q_n, s] is the value of the subtrees with exactly k steps to go. A tree q
of agent i is then removed if another tree q' of the same level, whose root option is legal
wherever q's is, satisfies V[q', q_-i, s] >= V[q, q_-i, s] for every (q_-i, s) (pointwise
dominance; exact duplicates keep the lowest index). Any joint policy using q can use q'
instead without losing value, because parents weight child values with non-negative
probabilities; eliminating iteratively agent by agent is sound for the same reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ..errors import MacdecError
from ..kernel import build_kernel
from ..memory import OverBudget, default_budget, size_text
from ..model import CompiledModel
from .blocks import BlockValues
from .common import PlanResult, best_roots, extract_policy, initial_joint, synchronous
from .context import Progress
from .trees import Level, backup, leaves

DEFAULT_TREE_LIMIT = 200_000


def solve_odp(
    model: CompiledModel,
    horizon: int | None = None,
    tree_limit: int = DEFAULT_TREE_LIMIT,
    max_memory: int | None = None,
    prune: bool = True,
    progress: Progress | None = None,
    check: Callable[[], None] | None = None,
) -> PlanResult:
    """Exhaustive O-DP within ``max_memory`` bytes (default: the machine's budget).

    Refuses (MacdecError) with the count and the memory estimate when a backup would pass
    ``tree_limit`` trees per agent, or the exact kernel or a value block would pass the memory
    budget; nothing larger than the budget is allocated. ``check`` is called between units of
    work and may raise to abandon the search (time limit, Ctrl-C)."""
    started = time.perf_counter()
    h = model.horizon if horizon is None else horizon
    budget = default_budget() if max_memory is None else max_memory
    try:
        return _solve(model, h, tree_limit, budget, prune, progress, check, started)
    except OverBudget as exc:
        raise MacdecError(
            f"O-DP cannot plan this model within the memory budget: {exc.what} needs at least "
            f"{size_text(exc.needed)} (budget {size_text(exc.budget)}); use --algorithm o-mbdp "
            "or raise --max-memory"
        ) from None


def _solve(
    model: CompiledModel,
    h: int,
    tree_limit: int,
    budget: int,
    prune: bool,
    progress: Progress | None,
    check: Callable[[], None] | None,
    started: float,
) -> PlanResult:
    kernel = build_kernel(model, budget)
    agents = model.agents
    levels: list[list[Level]] = [[leaves(a)] for a in agents]
    blocks = BlockValues(agents, kernel, model.discount, budget=budget)
    blocks.check = check
    sync = synchronous(model)
    pruned_total = 0
    for k in range(2, h + 1):
        if prune and sync:
            pruned_total += _prune_level(blocks, levels, k - 1)
        for i, agent in enumerate(agents):
            levels[i].append(backup(agent, levels[i][-1], tree_limit, budget // 2))
        if progress:
            progress({"level": k, "trees": [len(lv[-1]) for lv in levels], "pruned": pruned_total})
        if check is not None:
            check()
    tops = tuple(lv[-1] for lv in levels)
    need = blocks.held_bytes() + kernel.nbytes + 2 * blocks.block_bytes(tops)
    if need > budget:
        raise MacdecError(
            f"O-DP would evaluate {math.prod(len(lv[-1]) for lv in levels):,} joint policies, whose "
            f"values need at least {size_text(need)} (memory budget {size_text(budget)}); use "
            "--algorithm o-mbdp or raise --max-memory"
        )
    top = blocks.values(tops, h)
    obs0, weights = initial_joint(model)
    starts = [sorted({int(o) for o in obs0[:, i]}) for i in range(len(agents))]
    U: dict[tuple[int, ...], np.ndarray] = {}
    for row, w in zip(obs0, weights, strict=True):
        key = tuple(int(o) for o in row)
        idx = [blocks.sits(i, tops[i]).of[:, key[i]] for i in range(len(agents))]
        valid = [ix >= 0 for ix in idx]
        vals = top[np.ix_(*[np.where(v, ix, 0) for v, ix in zip(valid, idx, strict=True)])] @ w
        mask = valid[0]
        for v in valid[1:]:
            mask = np.multiply.outer(mask, v)
        U[key] = U.get(key, 0.0) + np.where(mask, vals, -np.inf)
    roots, value = best_roots(U, starts)
    seconds = time.perf_counter() - started
    stats = {
        "seconds": seconds,
        "trees_per_level": [[len(lv) for lv in levels[i]] for i in range(len(agents))],
        "joint_policies": math.prod(len(lv[-1]) for lv in levels),
        "pruned": pruned_total,
    }
    planner = {"name": "o-dp", "horizon": h, "prune": prune, "tree_limit": tree_limit}
    policy = extract_policy(model, levels, roots, planner, {"kind": "exact", "value": value, "horizon": h})
    policy.horizon = h
    return PlanResult(policy=policy, value=value, stats=stats)


def _prune_level(blocks: BlockValues, levels: list[list[Level]], k: int) -> int:
    """Remove pointwise-dominated level-k trees of each agent (synchronous models only)."""
    n = len(levels)
    current = tuple(lv[k - 1] for lv in levels)
    V = blocks.values(current, k)
    removed = 0
    new_levels = list(current)
    for i in range(n):
        sits = blocks.sits(i, current[i])
        if (sits.obs >= 0).any():
            continue  # situations are not trees: skip
        agent = blocks.agents[i]
        init = np.array([o.init for o in agent.options], dtype=bool)
        level = levels[i][k - 1]
        X = np.moveaxis(V, i, 0).reshape(len(sits), -1)
        order = np.argsort(-X.sum(axis=1), kind="stable")
        kept: list[int] = []
        for step, c in enumerate(order):
            if blocks.check is not None and step % 64 == 0:
                blocks.check()  # a large level's dominance test is long: a checkpoint
            if kept:
                K = X[kept]
                dom = (K >= X[c] - 1e-9).all(axis=1)
                if dom.any():
                    roots_ok = [
                        bool(np.all(init[level.option[sits.tree[kk]]] >= init[level.option[sits.tree[c]]]))
                        for kk in np.array(kept)[dom]
                    ]
                    if any(roots_ok):
                        continue
            kept.append(int(c))
        kept_sorted = sorted(kept)
        removed += len(sits) - len(kept_sorted)
        trees = sits.tree[kept_sorted]
        new_levels[i] = level.subset(trees)
        levels[i][k - 1] = new_levels[i]
        V = np.take(V, kept_sorted, axis=i)
        # the kept situations stay sorted by action, so V's new axis order matches the new level
    blocks.forget({lv.uid for lv in current})
    blocks.memo[(tuple(lv.uid for lv in new_levels), k)] = V
    return removed
