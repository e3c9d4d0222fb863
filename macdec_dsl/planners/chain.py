"""Chained short plans: top-down belief points for long horizons (exact one-step models).

Where a reset of the problem lets short policies be chained (Dec-Tiger: opening a door), a
long-horizon policy made of optimal short ones earns the sum of their values; rollouts of
such a chain reach the "just reset" beliefs at every step, which the MDP's or a random
heuristic's rollouts do not. O-MBDP's first pass plans at them and keeps the chain's own
trees, so it is never worse than the chain.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ..exact import evaluate_exact
from ..model import CompiledModel
from ..policy import Controller, controllers
from ..stop import Deadline
from .bottomup import Plan
from .common import PlanResult
from .points import chained, rollout
from .settings import Settings
from .trees import Level

Planner = Callable[[int, Settings], PlanResult]


def block_rollouts(
    model: CompiledModel,
    h: int,
    settings: Settings,
    rng: np.random.Generator,
    stats: dict[str, Any],
    deadline: Deadline,
    plan: Planner,
) -> tuple[list[Any], Plan]:
    """Top-down points for long horizons. Every horizon of ``Settings.blocks`` is planned;
    for each block length b, h = q b + L with b <= L < 2 b is covered by q plans of b steps
    followed by the plan of L steps (when L was planned), and the chain with the highest sum
    of plan values is rolled out to horizon h, keyed by each agent's node. Where a reset of
    the problem lets short policies be chained (Dec-Tiger: opening a door), these rollouts
    reach the "just reset" beliefs at every step, which the MDP's or a random heuristic's
    rollouts do not; the passes that follow plan at them and improve on the chain. Returns
    the rollouts and the chain as a plan (the first pass keeps its trees). ``plan(b,
    settings)`` plans horizon b (O-MBDP itself)."""
    plans = {}
    for b in settings.blocks:
        if b < h:  # each short plan gets what is left of the time limit (and sees a stop request)
            left = None if deadline.limit is None else max(deadline.remaining() or 0.0, 1e-3)
            plans[b] = plan(b, dataclasses.replace(settings, time_limit=left))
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
    return snaps, plan_of(model, ctrls, h)


def plan_of(model: CompiledModel, ctrls: list[Controller], h: int) -> Plan:
    """A finite-horizon controller as a plan of h levels (level k: the nodes it may be in
    with k steps to go), valued exactly; a pass given it as ``previous`` keeps its trees."""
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
    return Plan(chain, roots, value)
