"""G-DICE's scoring: a block of sampled joint controllers run in one batch on common
initial states (planners/fleet.py), with the transitions each drew, and a sampled controller
completed into a :class:`~macdec_dsl.policy.Controller`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..engine import Engine
from ..errors import MacdecError
from ..model import CompiledModel
from ..policy import Controller
from .fleet import NodeTable, run_fleet
from .gdice_sample import Sampled, draw_next
from .gdice_space import AgentSpace, Dist, complete


# ------------------------------------------------------------------------------ scoring jobs
@dataclass
class BlockResult:
    """Scores of controllers ``lo..hi`` and the transitions they drew, per agent, as arrays
    (controller, node, observation, local successor)."""

    returns: np.ndarray  # (hi - lo, episodes)
    reference: np.ndarray | None  # (episodes,) returns of the reference controller, if run
    drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


@dataclass
class Search:
    """Everything the scoring jobs read (workers inherit it by fork)."""

    model: CompiledModel
    engine: Engine
    spaces: list[AgentSpace]
    nodes: int
    horizon: int
    gamma: float


def score_block(
    ctx: Search,
    horizon: int,
    dists: list[Dist],
    sampled: list[Sampled],
    lo: int,
    hi: int,
    s0: np.ndarray,
    obs0: np.ndarray,
    reference: list[Controller] | None,
    known: tuple[int, list[np.ndarray]] | None,
    frozen: tuple[bool, ...],
    rng: np.random.Generator,
) -> BlockResult:
    """Run controllers ``lo..hi`` (and ``reference``) on the common initial rows in one batch.
    ``known = (row, next)``: controller ``row`` is the best controller so far, whose entries
    are ``next[i]`` (N, O) in local ids, not drawn; for a ``frozen`` agent every row is the
    best controller's (its entries are ``next[i]`` too)."""
    n_agents, n, count, episodes = len(ctx.spaces), ctx.nodes, hi - lo, s0.shape[0]
    tables: list[NodeTable] = []
    starts = []
    ref_start = []
    for i, space in enumerate(ctx.spaces):
        opt = sampled[i].option[lo:hi]
        table, base = _global_table(space, opt, reference[i] if reference is not None else None)
        tables.append(table)
        first = space.first_row[obs0[:, i]]
        if (first < 0).any():
            raise MacdecError(
                f"g-dice: agent {ctx.model.agents[i].name} received an initial observation "
                "outside those found for its start (observations.initial_observations)"
            )
        local = sampled[i].start[lo:hi][:, first]  # (count, episodes)
        starts.append(_to_global(local, np.arange(count)[:, None], n, count).ravel())
        if reference is not None:
            ref_start.append(base + reference[i].start[obs0[:, i]])
    start = np.stack(starts, axis=1)
    if reference is not None:
        start = np.concatenate([start, np.stack(ref_start, axis=1)], axis=0)
    rows = count + (reference is not None)
    s = np.tile(s0, (rows, 1))
    obs = np.tile(obs0, (rows, 1))

    def draw(i: int, g: np.ndarray, o: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if (g >= count * n).any():
            raise MacdecError(
                f"g-dice: a fixed controller of agent {ctx.model.agents[i].name} has no next node"
            )
        c, k = g // n, g % n
        local = draw_next(dists[i], ctx.spaces[i], sampled[i].option[lo:hi][c], k, o, rng)
        if known is not None:
            fixed = np.ones(c.size, dtype=bool) if frozen[i] else c == known[0] - lo
            local[fixed] = known[1][i][k[fixed], o[fixed]]
        return _to_global(local, c, n, count)

    returns = run_fleet(ctx.model, tables, start, s, obs, horizon, ctx.gamma, rng, draw)
    returns = returns.reshape(rows, episodes)
    drawn = [_drawn_entries(tables[i].next[: count * n], n, count) for i in range(n_agents)]
    return BlockResult(returns[:count], returns[count] if reference is not None else None, drawn)


def _global_table(
    space: AgentSpace, option: np.ndarray, reference: Controller | None
) -> tuple[NodeTable, int]:
    """Free nodes of the block (to be drawn), the shared tail, then the reference controller;
    returns the table and the reference's first global id."""
    count, n = option.shape
    tail = count * n
    tail_next = np.where(space.default >= 0, tail + space.default, -1)
    parts_opt = [option.ravel(), np.arange(space.n_options, dtype=np.int64)]
    parts_next = [np.full((count * n, space.n_obs), -1, dtype=np.int64), tail_next]
    base = tail + space.n_options
    if reference is not None:
        parts_opt.append(reference.option)
        parts_next.append(np.where(reference.next >= 0, reference.next + base, -1))
    return NodeTable(np.concatenate(parts_opt), np.concatenate(parts_next)), base


def _to_global(local: np.ndarray, c: np.ndarray, n: int, count: int) -> np.ndarray:
    """Local ids of controllers ``c`` of a block (free < n, tail n + m) as global ids."""
    return np.where(local < n, c * n + local, count * n + local - n)


def _drawn_entries(
    table: np.ndarray, n: int, count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(controller, node, observation, local successor) of every drawn free entry."""
    g, o = np.nonzero(table >= 0)
    v = table[g, o]
    c, k = g // n, g % n
    local = np.where(v < count * n, v - c * n, n + v - count * n)
    return c, k, o, local


def merge_drawn(
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], offsets: list[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The drawn entries of all blocks, with controller indices made global."""
    return (
        np.concatenate([p[0] + off for p, off in zip(parts, offsets, strict=True)]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
        np.concatenate([p[3] for p in parts]),
    )


def controllers_of(
    ctx: Search,
    sampled: list[Sampled],
    drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    c: int,
) -> tuple[list[Controller], list[np.ndarray]]:
    """Sampled joint controller ``c``, completed with DEFAULT where its episodes drew nothing,
    and per agent the mask (N, O) of the entries they drew."""
    out, visited = [], []
    for i, space in enumerate(ctx.spaces):
        cc, k, o, local = drawn[i]
        mine = cc == c
        out.append(
            complete(space, sampled[i].option[c], sampled[i].start[c], (k[mine], o[mine], local[mine]))
        )
        mask = np.zeros((ctx.nodes, space.n_obs), dtype=bool)
        mask[k[mine], o[mine]] = True
        visited.append(mask)
    return out, visited
