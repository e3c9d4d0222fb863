"""Joint trees at a belief point: which rows share a tree, which options are legal, the
trees an agent may take there, and the points every pass starts from.

Invariant: a choice made here only starts an option at a row where it is legal under every
observation (or label) the row's agent may hold there (``legal_options``), and only enters a
kept child whose root option is legal under the observation it is entered with.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import MacdecError
from ..model import CompiledModel
from .context import Choice, Joint, PlanContext
from .points import Point
from .trees import Level, TreeSpec


def point_groups(point: Point, i: int) -> dict[int, np.ndarray]:
    """Rows of the point that share one tree of agent i. At the top level (``point.split``) the
    root is indexed by the initial observation; elsewhere one tree serves the whole point and
    is keyed by the first row's observation. (Memoised on the point: its rows never change.)"""
    key = ("groups", i)
    if key not in point.memo:
        if point.split:
            keys = point.keys()[:, i]
            point.memo[key] = {int(o): np.flatnonzero(keys == o) for o in np.unique(keys)}
        else:
            point.memo[key] = {int(point.keys()[0, i]): np.arange(point.obs.shape[0])}
    groups: dict[int, np.ndarray] = point.memo[key]
    return groups


def tree_for(choice: Choice, point: Point, j: int, r: int) -> TreeSpec:
    """Agent j's tree at row r."""
    if point.split:
        return choice[int(point.keys()[r, j])]
    return next(iter(choice.values()))


def trees_per_row(choice: Choice, point: Point, j: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def legal_options(init: np.ndarray, point: Point, i: int, rows: np.ndarray) -> np.ndarray:
    """Options legal under every observation of agent i in these rows (a group of
    :func:`point_groups`; memoised on the point)."""
    key = ("legal", i, id(init), int(rows[0]) if rows.size else -1, rows.size)
    if key not in point.memo:
        point.memo[key] = np.all(init[:, point.obs[rows, i]], axis=1)
    legal: np.ndarray = point.memo[key]
    return legal


def random_choice(ctx: PlanContext, i: int, kept: Level, point: Point, first_level: bool) -> Choice:
    """Random legal trees of agent i at the point (a restart of the alternation)."""
    agent = ctx.model.agents[i]
    out = {}
    for o, rows in point_groups(point, i).items():
        legal = np.flatnonzero(legal_options(ctx.inits[i], point, i, rows))
        if legal.size == 0:
            raise MacdecError(f"agent {agent.name} has no option legal under an observation it can receive")
        m = int(ctx.rng.choice(legal))
        child = np.full(agent.n_obs, -1, dtype=np.int64)
        if not first_level:
            for t in agent.options[m].terminal:
                ok = legal_children(ctx, i, kept, int(t))
                if ok.size == 0:
                    break
                child[t] = int(ctx.rng.choice(ok))
        out[o] = (m, tuple(int(c) for c in child))
    return out


def legal_children(ctx: PlanContext, i: int, kept: Level, o: int) -> np.ndarray:
    """Indices of agent i's kept trees whose root option is legal under observation o."""
    key = (i, kept.uid, o)
    if key not in ctx.children:
        ctx.children[key] = np.flatnonzero(ctx.inits[i][kept.option, o])
    return ctx.children[key]


def level_from_specs(agent: Any, specs: list[TreeSpec], below: Level | None) -> Level:
    """The level of these tree specs, above ``below``."""
    option = np.array([m for m, _ in specs], dtype=np.int64)
    child = np.array([c for _, c in specs], dtype=np.int64).reshape(len(specs), agent.n_obs)
    return Level(option, child, below, 1 if below is None else below.depth + 1)


def first_legal(init: np.ndarray, level: Level) -> np.ndarray:
    """Per observation o: the first tree of ``level`` whose root option may start under o
    (-1 where none may); ``init`` is the agent's (options, obs) table."""
    legal = init[level.option]  # (trees, obs)
    return np.where(legal.any(axis=0), legal.argmax(axis=0), -1)


def cover_specs(agent: Any, specs: list[TreeSpec], below: Level | None) -> list[TreeSpec]:
    """Trees to keep beside ``specs`` so that every observation under which some option may
    start has a kept tree that may start under it (a tree above may then always enter a child,
    whatever its option ends with, reachable or not). Each added tree is the lowest option
    legal under the uncovered observation, followed by the first tree of ``below`` legal under
    each of its terminal observations (``below`` is itself covered, or leaves)."""
    init = np.array([o.init for o in agent.options], dtype=bool)  # (options, obs)
    covered = np.zeros(agent.n_obs, dtype=bool)
    for m, _ in specs:
        covered |= init[m]
    out: list[TreeSpec] = []
    first = None if below is None else first_legal(init, below)
    for o in np.flatnonzero(~covered & init.any(axis=0)):
        if covered[o]:
            continue
        m = int(np.flatnonzero(init[:, o])[0])
        child = [-1] * agent.n_obs
        if first is not None:
            for t in agent.options[m].terminal:
                child[int(t)] = int(first[int(t)])
        out.append((m, tuple(child)))
        covered |= init[m]
    return out


def heuristic_specs(agent: Any, below: dict[int, int], k: int) -> Choice:
    """Level-k trees that follow the heuristic: option m, then the heuristic's next option."""
    table = agent.heuristic
    assert table is not None
    out: Choice = {}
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


def heuristic_seed(model: CompiledModel, specs: list[Choice], point: Point) -> list[Joint]:
    """The heuristic's own joint trees at the point (empty where it has none there)."""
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


def initial_point(model: CompiledModel, obs0: np.ndarray, weights0: np.ndarray) -> Point:
    """b0 as a point of flat states (exact mode): one row per (initial observation, state)."""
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


def sampled_initial_point(ctx: PlanContext, episodes: int) -> Point:
    """b0 as ``episodes`` sampled rows (Monte Carlo mode): one tree per initial observation."""
    engine = ctx.simulator().engine
    s = engine.sample_initial(episodes, ctx.rng)
    none = np.full((episodes, len(ctx.model.agents)), -1, dtype=np.int64)
    obs = engine.sample_observations(s, none, ctx.rng, initial=True)
    return Point(s, None, obs, np.full(episodes, 1.0 / episodes), split=True)


def flat_to_states(model: CompiledModel, point: Point) -> np.ndarray:
    from ..flat import all_states

    assert point.flat is not None
    return all_states(model)[point.flat]
