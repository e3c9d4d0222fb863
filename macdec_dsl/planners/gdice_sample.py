"""G-DICE's sampling and cross-entropy update: node options and starts drawn per
controller, transitions drawn lazily per visited (node, observation) under the sampling rule
(restricted to DEFAULT and the free nodes legal under o), and the elite's frequencies folded
into the distributions where an elite controller was."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gdice_space import AgentSpace, Dist


def _draw_rows(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One category per row of non-negative weights (rows with no weight: the last category)."""
    cum = np.cumsum(probs, axis=1)
    total = cum[:, -1]
    u = rng.random(probs.shape[0]) * total
    pick = (u[:, None] >= cum).sum(axis=1)
    pick = np.minimum(pick, probs.shape[1] - 1)
    return np.where(total > 0, pick, probs.shape[1] - 1)


# ------------------------------------------------------------------------- sampled controllers
@dataclass
class Sampled:
    """One iteration's sampled controllers of one agent, in local node ids (free nodes
    0..N-1, tail node of option m: N + m): ``option`` (C, N), ``start`` (C, K)."""

    option: np.ndarray
    start: np.ndarray


def sample_agent(dist: Dist, space: AgentSpace, count: int, rng: np.random.Generator) -> Sampled:
    """``count`` controllers: node options from ``dist.option``, starts restricted to legal
    nodes (the sampling rule of the module docstring); transitions are drawn lazily."""
    n = dist.option.shape[0]
    option = np.stack([_draw_rows(np.tile(dist.option[k], (count, 1)), rng) for k in range(n)], axis=1)
    start = np.empty((count, space.firsts.size), dtype=np.int64)
    for r, o in enumerate(space.firsts):
        legal = np.concatenate([space.init[option, o], np.ones((count, 1), dtype=bool)], axis=1)
        cat = _draw_rows(np.where(legal, dist.start[r][None, :], 0.0), rng)
        start[:, r] = np.where(cat < n, cat, n + space.first_default[r])
    return Sampled(option.astype(np.int64), start)


def draw_next(
    dist: Dist,
    space: AgentSpace,
    option: np.ndarray,
    free: np.ndarray,
    obs: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Local successors of free nodes ``free`` (node index, per row) of controllers whose node
    options are ``option`` (rows, N), under observations ``obs``: drawn from ``dist.next``
    restricted to DEFAULT and the legal free nodes."""
    n = option.shape[1]
    legal = np.concatenate([space.init[option, obs[:, None]], np.ones((obs.size, 1), dtype=bool)], axis=1)
    cat = _draw_rows(np.where(legal, dist.next[free, obs], 0.0), rng)
    mine = option[np.arange(obs.size), free]
    return np.where(cat < n, cat, n + space.default[mine, obs])


# ------------------------------------------------------------------------------------ update
def update_dist(
    dist: Dist,
    sampled: Sampled,
    drawn: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    elite: np.ndarray,
    rate: float,
) -> None:
    """Move ``dist`` toward the elite's frequencies, only where an elite controller was: the
    options of nodes it entered, the transitions it drew, its starts."""
    n, m = dist.option.shape
    o_count = dist.next.shape[1]
    c, k, o, local = drawn
    is_elite = np.zeros(sampled.option.shape[0], dtype=bool)
    is_elite[elite] = True
    keep = is_elite[c]
    c, k, o, local = c[keep], k[keep], o[keep], local[keep]
    cat = np.minimum(local, n)
    counts = np.bincount((k * o_count + o) * (n + 1) + cat, minlength=n * o_count * (n + 1))
    _smooth(dist.next.reshape(n * o_count, n + 1), counts.reshape(n * o_count, n + 1), rate)
    entered = np.zeros((sampled.option.shape[0], n), dtype=bool)
    entered[c[local < n], local[local < n]] = True
    starts = sampled.start[elite]
    for r in range(starts.shape[1]):
        entered[elite[starts[:, r] < n], starts[starts[:, r] < n, r]] = True
    ec, ek = np.nonzero(entered & is_elite[:, None])
    opt_counts = np.bincount(ek * m + sampled.option[ec, ek], minlength=n * m).reshape(n, m)
    _smooth(dist.option, opt_counts, rate)
    start_counts = np.zeros_like(dist.start)
    for r in range(starts.shape[1]):
        np.add.at(start_counts[r], np.minimum(starts[:, r], n), 1.0)
    _smooth(dist.start, start_counts, rate)


def _smooth(p: np.ndarray, counts: np.ndarray, rate: float) -> None:
    """p <- (1 - rate) p + rate counts / total, for the rows with counts (in place)."""
    total = counts.sum(axis=1)
    rows = np.flatnonzero(total > 0)
    if rows.size:
        p[rows] = (1 - rate) * p[rows] + rate * counts[rows] / total[rows, None]
