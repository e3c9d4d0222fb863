"""G-DICE: graph-based direct cross-entropy search over finite-state controllers.

Omidshafiei, Agha-mohammadi, Amato, Liu, How and Vian (ICRA 2016), and the macro-action
version in Amato et al. (JAIR 2019). Each agent gets a controller of ``nodes`` *free* nodes;
a node runs an option, and when that option terminates under the agent's observation o the
agent moves to the node chosen by (node, o). The search keeps, per agent,

* ``option[k]``: a distribution over the options node k runs;
* ``next[k, o]``: a distribution over the node entered from node k after observation o;
* ``start[o0]``: a distribution over the first node under each initial observation o0;

and each iteration (1) samples ``samples`` joint controllers, (2) scores each by the mean
discounted return of ``episodes`` episodes, all controllers in one batch (planners/fleet.py)
on common initial states, (3) takes the ``elite`` best and moves every distribution toward
the elite's frequencies, ``p <- (1 - learning_rate) p + learning_rate f``, and (4) keeps the
best controller found, re-scored on one fixed set of episodes (or exactly, on small models),
so the noise maximum of a batch does not win.

Design decisions (measured in bench/gdice.py, written up in docs/gdice.md):

* **Default node.** Besides the free nodes every controller has a fixed *tail*: the domain's
  heuristic as a controller (node m runs option m, then the heuristic's next option; where
  the domain has no heuristic, or its choice is illegal, the first legal option). Every
  ``next`` and ``start`` distribution has one more category, DEFAULT: enter the tail node of
  the heuristic's choice after the node's option under o. So the heuristic itself is a
  controller of the search space (all DEFAULT), and DEFAULT is always legal.
* **Legality (the sampling rule).** A node's option is fixed per sampled controller. The
  distribution of ``next[k, o]`` (and ``start[o0]``) is restricted to DEFAULT and the free
  nodes whose option may start under o (``option.init[o]``) and renormalised; if those carry
  no mass, DEFAULT is taken. Options that cannot be used in a complete controller (one of
  their terminal observations admits no usable successor) are never sampled. Hence every
  sampled controller is legal, and so is the policy extracted from it.
* **Lazy transitions.** Observations at termination can be many (1,944 per robot in warehouse
  scenario 3), so a (node, o) entry is drawn only when an episode first needs it (fleet.py).
  The entries drawn are exactly the visited ones: only they are updated from the elite (an
  entry no elite visited keeps its distribution), and a node's option distribution is
  updated only from elite controllers that entered the node.
* **Unvisited entries.** The returned controller takes DEFAULT (the heuristic's choice) at
  every (node, o) its scoring episodes never visited, instead of a random successor.
* **Bias.** Where the domain has a heuristic (or an ``init`` policy is given) it is embedded
  in the free nodes (its first ``nodes`` nodes, breadth first from the start): the initial
  distributions put weight ``bias`` on the embedded choice (DEFAULT where it has none; a
  leaf of an ``init`` policy tree continues at its root, so a finite plan is repeated) and
  spread the rest uniformly. The heuristic controller, the ``init`` policy and the embedded
  ``init`` (every embedded choice taken) are judged before the first iteration, so the
  result is never worse than them on the selection episodes.
* **Elitism.** The best controller so far is scored as one more sample of every iteration,
  on the same initial states, and may be elite. The iteration's best sample is judged only
  when it beats it there by two paired standard errors.
* **Playoff.** On large models the final best and the last few bests it replaced are judged
  again on other, more episodes, and the winner is returned (the maximum of many
  comparisons on one validation set is optimistic); its value is then estimated on fresh
  episodes again.

Invariants: every controller sampled, scored, compared or returned passes
:func:`~macdec_dsl.policy.validate_policy` (kind ``fsc``, reachable nodes only, every terminal
observation of a node's option covered by a node legal under it); everything random flows from
``seed`` (job j of iteration t gets a generator seeded by (seed, 8, t, j), see
planners/workers.py) and the number of jobs per iteration is fixed, so the result does not
depend on the number of worker processes.
"""

from __future__ import annotations

import functools
import itertools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..engine import Engine
from ..errors import MacdecError
from ..exact import evaluate_exact
from ..flat import exact_feasible
from ..model import Agent, CompiledModel
from ..observations import initial_observations
from ..policy import AgentPolicy, Controller, Node, Policy, controllers, heuristic_policy, validate_policy
from .common import PlanResult
from .context import Progress
from .fleet import NodeTable, Tables, run_fleet
from .stop import Deadline, stop_requested
from .workers import run_jobs


@dataclass
class GDiceSettings:
    """G-DICE's effort and seed (see the module docstring).

    ``nodes`` free nodes per agent; ``samples`` joint controllers per iteration, each scored on
    ``episodes`` episodes; the ``elite`` best move the distributions with ``learning_rate``;
    at most ``iterations`` iterations or ``time_limit`` seconds (the running iteration is
    finished); ``workers`` processes (None: one per core; the result does not depend on it);
    ``init``: a policy to start from (embedded in the initial distributions and scored as a
    candidate); ``final_episodes``: fresh episodes for the reported value on large models."""

    nodes: int = 12
    samples: int = 60
    episodes: int = 100
    elite: int = 6
    learning_rate: float = 0.2
    iterations: int = 200
    seed: int = 0
    time_limit: float | None = None
    workers: int | None = None
    init: Policy | None = None
    final_episodes: int = 10_000


@dataclass(frozen=True)
class Tuning:
    """Knobs below the public settings, measured in bench/gdice.py.

    ``bias``: initial weight of the embedded heuristic (or init) choice; ``unvisited``: what the
    returned controller does at a (node, o) its scoring episodes never visited ("heuristic":
    DEFAULT; "sample": a draw from the final distribution, as plain G-DICE's sample would
    hold; "uniform": a uniform legal successor); the search itself is the same for all three;
    ``validation_episodes``: fixed episodes on which candidates are compared (large models);
    ``jobs``: scoring jobs per iteration (fixed, so results do not depend on the workers);
    ``elitism``: the best controller so far is scored as one more sample of every iteration
    (and may be elite); ``validate_z``: the iteration's best sample is judged only when its score beats the best
    controller's, run on the same initial states, by this many paired standard errors;
    ``playoff``: on large models the best controller and the last ``playoff`` bests it
    replaced are compared again at the end on ``playoff_episodes`` other fixed episodes (the
    winner's curse of many comparisons on the same validation episodes); ``ramp``: the scoring horizon grows geometrically from ``ramp_start`` steps to the horizon
    over this fraction of the iterations (0: always the full horizon)."""

    bias: float = 0.9
    unvisited: Literal["heuristic", "sample", "uniform"] = "heuristic"
    validation_episodes: int = 2000
    jobs: int = 2
    elitism: bool = True
    validate_z: float = 2.0
    ramp: float = 0.0
    ramp_start: int = 3
    playoff: int = 4
    playoff_episodes: int = 10_000


# ---------------------------------------------------------------------------------- the space
@dataclass
class AgentSpace:
    """What one agent's controllers may contain (fixed for the whole search).

    ``default[m, o]``: the option the tail starts after option m terminates under o (-1 where
    o is not terminal for m or m is unusable); ``firsts``: the initial observations, with
    ``first_default`` the tail's first option under each; ``first_row[o]``: the row of o in
    ``firsts`` (-1 if not initial)."""

    names: list[str]
    init: np.ndarray  # (M, O) bool
    terminal: np.ndarray  # (M, O) bool
    usable: np.ndarray  # (M,) bool
    default: np.ndarray  # (M, O) int64
    firsts: np.ndarray  # (K,) int64
    first_default: np.ndarray  # (K,) int64
    first_row: np.ndarray  # (O,) int64

    @property
    def n_options(self) -> int:
        return len(self.names)

    @property
    def n_obs(self) -> int:
        return int(self.init.shape[1])


def agent_space(agent: Agent, firsts: np.ndarray) -> AgentSpace:
    """The agent's usable options and default (tail) choices; see :class:`AgentSpace`."""
    init = np.array([o.init for o in agent.options], dtype=bool)
    terminal = np.array([o.stop for o in agent.options], dtype=float) > 0
    usable = _usable(init, terminal)
    table = agent.heuristic
    default = np.full(init.shape, -1, dtype=np.int64)
    for m in np.flatnonzero(usable):
        for o in np.flatnonzero(terminal[m]):
            default[m, o] = _default_choice(init, usable, None if table is None else table[m + 1][o], int(o))
    first = np.flatnonzero(firsts).astype(np.int64)
    first_default = np.array(
        [_default_choice(init, usable, None if table is None else table[0][o], int(o)) for o in first],
        dtype=np.int64,
    )
    if (first_default < 0).any():
        bad = int(first[np.flatnonzero(first_default < 0)[0]])
        raise MacdecError(
            f"g-dice: no option of agent {agent.name} can start under initial observation {bad}"
        )
    first_row = np.full(init.shape[1], -1, dtype=np.int64)
    first_row[first] = np.arange(first.size)
    return AgentSpace(
        [o.name for o in agent.options], init, terminal, usable, default, first, first_default, first_row
    )


def _usable(init: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """Options usable in a complete controller: every terminal observation admits a usable
    option (the greatest fixed point, from all options down)."""
    usable: np.ndarray = np.ones(init.shape[0], dtype=bool)
    while True:
        covered: np.ndarray = (init & usable[:, None]).any(axis=0)  # (O,): some usable option may start
        ok: np.ndarray = usable & ~(terminal & ~covered[None, :]).any(axis=1)
        if (ok == usable).all():
            return usable
        usable = ok


def _default_choice(init: np.ndarray, usable: np.ndarray, pick: int | None, o: int) -> int:
    """The heuristic's ``pick`` under o when usable and legal, else the first such option (-1: none)."""
    if pick is not None and 0 <= pick < init.shape[0] and usable[pick] and init[pick, o]:
        return int(pick)
    legal = np.flatnonzero(usable & init[:, o])
    return int(legal[0]) if legal.size else -1


# ---------------------------------------------------------------------------- distributions
@dataclass
class Dist:
    """One agent's search distributions: ``option`` (N, M), ``next`` (N, O, N + 1) and
    ``start`` (K, N + 1); the last category of ``next`` and ``start`` is DEFAULT."""

    option: np.ndarray
    next: np.ndarray
    start: np.ndarray


@dataclass
class Targets:
    """The embedded policy in the free nodes: ``option[k]`` (-1: node k not embedded),
    ``next[k, o]`` and ``start[r]`` in categories (a free node, or N for DEFAULT)."""

    option: np.ndarray  # (N,)
    next: np.ndarray  # (N, O)
    start: np.ndarray  # (K,)


def embed_targets(space: AgentSpace, nodes: int, embed: AgentPolicy | None) -> Targets:
    """Where the initial distributions lean: the first ``nodes`` nodes of ``embed`` (breadth
    first) with their successors; a successor not embedded is DEFAULT, and a leaf of a policy
    tree continues at the tree's root (the plan is repeated) when the root is embedded."""
    n = nodes
    targets = Targets(
        np.full(n, -1, dtype=np.int64),
        np.full((n, space.n_obs), n, dtype=np.int64),
        np.full(space.firsts.size, n, dtype=np.int64),
    )
    if embed is None or not embed.start:
        return targets
    slots = _embedding(embed, n)
    names = {name: k for k, name in enumerate(space.names)}
    root = slots.get(embed.start[min(embed.start)], n)
    for p, k in slots.items():
        node = embed.nodes[p]
        m = names[node.option]
        targets.option[k] = m
        if node.next:
            for obs, child in node.next.items():
                targets.next[k, obs] = slots.get(child, n)
        else:
            terminal = space.terminal[m]
            targets.next[k, terminal] = root
    for obs, p in embed.start.items():
        if space.first_row[obs] >= 0:
            targets.start[space.first_row[obs]] = slots.get(p, n)
    return targets


def initial_dist(space: AgentSpace, nodes: int, bias: float, targets: Targets) -> Dist:
    """Uniform distributions (over usable options; over the N + 1 successors), with weight
    ``bias`` moved to the targets (the embedded policy's choices, DEFAULT where it has none)."""
    n, o = nodes, space.n_obs
    uniform_opt = space.usable / space.usable.sum()
    option = np.tile(uniform_opt, (n, 1))
    embedded = np.flatnonzero(targets.option >= 0)
    option[embedded] *= 1 - bias
    option[embedded, targets.option[embedded]] += bias
    nxt = np.full((n, o, n + 1), (1 - bias) / (n + 1))
    np.put_along_axis(nxt, targets.next[:, :, None], (1 - bias) / (n + 1) + bias, axis=2)
    start = np.full((space.firsts.size, n + 1), (1 - bias) / (n + 1))
    start[np.arange(space.firsts.size), targets.start] += bias
    return Dist(option, nxt, start)


def mode_controller(space: AgentSpace, targets: Targets) -> Controller:
    """The embedded policy as a controller of the search's shape: every target taken where it
    is legal, DEFAULT elsewhere (and for nodes not embedded)."""
    n = targets.option.size
    option = np.where(targets.option >= 0, targets.option, int(np.argmax(space.usable)))
    legal_next = np.ones_like(targets.next, dtype=bool)
    free = targets.next < n
    o_idx = np.broadcast_to(np.arange(space.n_obs), targets.next.shape)
    legal_next[free] = space.init[option[targets.next[free]], o_idx[free]]
    k, o = np.nonzero(space.terminal[option] & free & legal_next & (targets.option >= 0)[:, None])
    start = np.where(targets.start < n, targets.start, n + space.first_default)
    bad = (targets.start < n) & ~space.init[option[np.minimum(targets.start, n - 1)], space.firsts]
    start = np.where(bad, n + space.first_default, start)
    return complete(space, option, start, (k, o, targets.next[k, o]))


def _embedding(ap: AgentPolicy, nodes: int) -> dict[int, int]:
    """Policy node -> free node for the policy's first ``nodes`` nodes, breadth first."""
    slots: dict[int, int] = {}
    queue = deque(ap.start[o] for o in sorted(ap.start))
    while queue and len(slots) < nodes:
        p = queue.popleft()
        if p in slots:
            continue
        slots[p] = len(slots)
        queue.extend(ap.nodes[p].next[o] for o in sorted(ap.nodes[p].next))
    return slots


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
    tables: Tables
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
    rng: np.random.Generator,
) -> BlockResult:
    """Run controllers ``lo..hi`` (and ``reference``) on the common initial rows in one batch.
    ``known = (row, next)``: controller ``row`` is the best controller so far, whose entries
    are ``next[i]`` (N, O) in local ids, not drawn."""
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
            fixed = c == known[0] - lo
            local[fixed] = known[1][i][k[fixed], o[fixed]]
        return _to_global(local, c, n, count)

    returns = run_fleet(
        ctx.model, ctx.engine, ctx.tables, tables, start, s, obs, horizon, ctx.gamma, rng, draw
    )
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


# -------------------------------------------------------------------------------- controllers
def complete(
    space: AgentSpace,
    option: np.ndarray,
    start: np.ndarray,
    entries: tuple[np.ndarray, np.ndarray, np.ndarray],
    fill: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> Controller:
    """One sampled controller (node options, starts, drawn entries (node, obs, successor)) as
    a complete :class:`Controller` of N free nodes and the tail: an entry not drawn takes
    DEFAULT, or ``fill(nodes, obs)`` (local successors) when given."""
    n, m = option.size, space.n_options
    nodes = np.concatenate([option, np.arange(m, dtype=np.int64)])
    nxt = np.full((n + m, space.n_obs), -1, dtype=np.int64)
    nxt[n:] = np.where(space.default >= 0, n + space.default, -1)
    term = space.terminal[option]  # (N, O)
    kk, oo = np.nonzero(term)
    if fill is None:
        nxt[kk, oo] = n + space.default[option[kk], oo]
    else:
        nxt[kk, oo] = fill(kk, oo)
    k, o, local = entries
    nxt[k, o] = local
    first = np.full(space.n_obs, -1, dtype=np.int64)
    first[space.firsts] = start
    return Controller(nodes, nxt, first)


_NONE = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))


def default_controller(space: AgentSpace) -> Controller:
    """The tail alone: the domain's heuristic (with the default choices where it has none)."""
    m = space.n_options
    first = np.full(space.n_obs, -1, dtype=np.int64)
    first[space.firsts] = space.first_default
    return Controller(np.arange(m, dtype=np.int64), space.default.copy(), first)


def to_agent_policy(agent: Agent, space: AgentSpace, ctrl: Controller) -> AgentPolicy:
    """The reachable part of ``ctrl`` (from the initial observations) as an ``fsc``."""
    order: list[int] = []
    index: dict[int, int] = {}

    def visit(g: int) -> int:
        if g not in index:
            index[g] = len(order)
            order.append(g)
        return index[g]

    start = {int(o): visit(int(ctrl.start[o])) for o in space.firsts}
    nodes: list[Node] = []
    while len(nodes) < len(order):
        g = order[len(nodes)]
        m = int(ctrl.option[g])
        nxt = {int(o): visit(int(ctrl.next[g, o])) for o in agent.options[m].terminal if ctrl.next[g, o] >= 0}
        nodes.append(Node(option=agent.options[m].name, next=nxt))
    return AgentPolicy(agent=agent.name, kind="fsc", start=start, nodes=nodes)


# ------------------------------------------------------------------------------------ judging
@dataclass
class Judge:
    """Compares candidate controllers on a common footing: the exact value on small models,
    else the mean of ``episodes`` fixed episodes (same seed for every candidate)."""

    model: CompiledModel
    horizon: int
    episodes: int
    seed: int
    exact: bool
    calls: int = 0

    def __call__(self, ctrls: list[Controller]) -> float:
        from ..simulate import simulate

        self.calls += 1
        if self.exact:
            return evaluate_exact(self.model, ctrls, horizon=self.horizon).value
        return simulate(self.model, ctrls, episodes=self.episodes, seed=self.seed, horizon=self.horizon).mean


def make_judge(
    model: CompiledModel, h: int, episodes: int, seed: int, first: list[Controller]
) -> tuple[Judge, float]:
    """The judge (exact when the model is small and ``first`` evaluates exactly) and the
    value of ``first``."""
    judge = Judge(model, h, episodes, seed, exact=exact_feasible(model))
    if judge.exact:
        try:
            return judge, judge(first)
        except MacdecError:
            judge.exact = False
    return judge, judge(first)


# ------------------------------------------------------------------------------------- solve
@dataclass
class Best:
    """The best controller found: its controllers, where it came from and its judged value."""

    ctrls: list[Controller]
    source: str
    value: float
    shaped: bool  # free nodes then the tail (a sampled controller, or the heuristic as one)
    history: list[tuple[int, float]] = field(default_factory=list)
    visited: list[np.ndarray] | None = None  # per agent (N, O): entries its scoring episodes drew
    replaced: list[Best] = field(default_factory=list)  # the last few bests it replaced

    def replace_with(self, other: Best, keep: int) -> None:
        """Make ``other`` the best, remembering the current one among the last ``keep``."""
        old = Best(self.ctrls, self.source, self.value, self.shaped, visited=self.visited)
        self.replaced = [*self.replaced, old][-keep:] if keep > 0 else []
        self.ctrls, self.source, self.value = other.ctrls, other.source, other.value
        self.shaped, self.visited = other.shaped, other.visited
        self.history.append((int(other.history[-1][0]) if other.history else 0, other.value))


def check_settings(settings: GDiceSettings, horizon: int) -> None:
    """Raise MacdecError on settings G-DICE cannot run with."""
    for name in ("nodes", "samples", "episodes", "elite", "final_episodes"):
        value = getattr(settings, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise MacdecError(f"g-dice: {name} must be a positive integer, not {value!r}")
    if isinstance(settings.iterations, bool) or not isinstance(settings.iterations, (int, np.integer)):
        raise MacdecError(f"g-dice: iterations must be an integer, not {settings.iterations!r}")
    if settings.iterations < 0:
        raise MacdecError(f"g-dice: iterations must be >= 0, not {settings.iterations}")
    if settings.elite > settings.samples:
        raise MacdecError(f"g-dice: elite ({settings.elite}) must not exceed samples ({settings.samples})")
    rate = settings.learning_rate
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not 0 < rate <= 1:
        raise MacdecError(f"g-dice: learning_rate must lie in (0, 1], not {rate!r}")
    if settings.time_limit is not None and not settings.time_limit > 0:
        raise MacdecError(f"g-dice: time_limit must be positive seconds, not {settings.time_limit!r}")
    if settings.workers is not None and (isinstance(settings.workers, bool) or settings.workers < 1):
        raise MacdecError(f"g-dice: workers must be a positive integer or None, not {settings.workers!r}")
    if horizon < 1:
        raise MacdecError(f"g-dice: the horizon must be positive, not {horizon}")


def solve_gdice(
    model: CompiledModel,
    horizon: int | None = None,
    settings: GDiceSettings | None = None,
    progress: Progress | None = None,
) -> PlanResult:
    """Plan with G-DICE (see the module docstring) and return the best controller found as an
    ``fsc`` policy, valued exactly on small models, else on ``final_episodes`` fresh episodes."""
    return run_gdice(model, horizon, settings, progress, Tuning())


def run_gdice(
    model: CompiledModel,
    horizon: int | None,
    settings: GDiceSettings | None,
    progress: Progress | None,
    tuning: Tuning,
) -> PlanResult:
    """:func:`solve_gdice` with the knobs of :class:`Tuning` (bench/gdice.py measures them)."""
    started = time.perf_counter()
    cfg = settings or GDiceSettings()
    h = model.horizon if horizon is None else horizon
    check_settings(cfg, h)
    deadline = Deadline(cfg.time_limit, started)
    firsts = initial_observations(model)
    spaces = [agent_space(a, firsts[i]) for i, a in enumerate(model.agents)]
    ctx = Search(model, Engine(model), Tables.of(model), spaces, cfg.nodes, h, model.discount)
    embed, candidates = _starting_points(model, spaces, cfg.init, cfg.nodes)
    judge, first_value = make_judge(
        model, h, tuning.validation_episodes, _seed(cfg.seed, 3), candidates[0][1]
    )
    best = Best(candidates[0][1], candidates[0][0], first_value, True, [(0, first_value)])
    skipped: dict[str, str] = {}
    for name, ctrls in candidates[1:]:
        try:
            value = judge(ctrls)
        except MacdecError as exc:  # e.g. a policy tree shorter than the horizon: embedded only
            skipped[name] = str(exc)
            continue
        if value > best.value:
            best.replace_with(Best(ctrls, name, value, False, [(0, value)]), tuning.playoff)
    targets = [
        embed_targets(space, cfg.nodes, None if embed is None else embed.agents[i])
        for i, space in enumerate(spaces)
    ]
    dists = [initial_dist(space, cfg.nodes, tuning.bias, t) for space, t in zip(spaces, targets, strict=True)]
    if cfg.init is not None:  # the init policy as the search's initial mode, a candidate too
        mode = [mode_controller(space, t) for space, t in zip(spaces, targets, strict=True)]
        value = judge(mode)
        if value > best.value:
            best.replace_with(Best(mode, "init (embedded)", value, True, [(0, value)]), tuning.playoff)
    done = 0
    for it in range(cfg.iterations):
        if deadline.due():
            break
        _iterate(ctx, cfg, tuning, dists, best, judge, it)
        done = it + 1
        if progress is not None:
            progress(
                {
                    "level": done,
                    "levels": cfg.iterations,
                    "trees": [cfg.nodes] * len(spaces),
                    "value": best.value,
                }
            )
    playoff = _playoff(model, h, best, judge, tuning, cfg.seed)
    final = refill(spaces, dists, best, tuning.unvisited, np.random.default_rng([cfg.seed, 11]))
    result = _result(model, cfg, tuning, spaces, best, final, judge, h, done, started)
    if skipped:
        result.stats["candidates_skipped"] = skipped
    if playoff is not None:
        result.stats["playoff_means"] = playoff
    return result


def _playoff(
    model: CompiledModel, h: int, best: Best, judge: Judge, tuning: Tuning, seed: int
) -> list[float] | None:
    """Monte Carlo only: re-judge the best and the bests it replaced on other, more episodes
    and keep the winner (ties: the current best). Returns the playoff means, best first."""
    if judge.exact or not best.replaced or tuning.playoff <= 0:
        return None
    again = Judge(model, h, tuning.playoff_episodes, _seed(seed, 5), exact=False)
    entrants = [best, *reversed(best.replaced)]
    means = [again(e.ctrls) for e in entrants]
    judge.calls += again.calls
    win = int(np.argmax(means))  # the first maximum: the current best on ties
    if win > 0:
        chosen = entrants[win]
        best.ctrls, best.source, best.value = chosen.ctrls, f"{chosen.source} (playoff)", chosen.value
        best.shaped, best.visited = chosen.shaped, chosen.visited
    return means


def _seed(seed: int, purpose: int) -> int:
    """A seed of its own for one use (validation, final value) of ``seed``."""
    return int(np.random.SeedSequence([seed, purpose]).generate_state(1)[0])


def _starting_points(
    model: CompiledModel, spaces: list[AgentSpace], init: Policy | None, nodes: int
) -> tuple[Policy | None, list[tuple[str, list[Controller]]]]:
    """The policy embedded in the initial distributions (init, else the heuristic, else none)
    and the candidates scored before the first iteration: the tail alone (as a controller of
    the search's shape, every choice DEFAULT), then the init policy."""
    has_heuristic = all(a.heuristic is not None for a in model.agents)
    tails = [
        complete(s, np.full(nodes, int(np.argmax(s.usable)), dtype=np.int64), nodes + s.first_default, _NONE)
        for s in spaces
    ]
    candidates = [("heuristic" if has_heuristic else "default", tails)]
    embed = heuristic_policy(model) if has_heuristic else None
    if init is not None:
        validate_policy(init, model, "g-dice init policy")
        candidates.append(("init", controllers(init, model)))
        embed = init
    return embed, candidates


def _iterate(
    ctx: Search,
    cfg: GDiceSettings,
    tuning: Tuning,
    dists: list[Dist],
    best: Best,
    judge: Judge,
    it: int,
) -> None:
    """One cross-entropy iteration: sample, score (in jobs), update, keep the best."""
    rng = np.random.default_rng([cfg.seed, 7, it])
    n = cfg.nodes
    sampled = [sample_agent(d, s, cfg.samples, rng) for d, s in zip(dists, ctx.spaces, strict=True)]
    known: tuple[int, list[np.ndarray]] | None = None
    if best.shaped and tuning.elitism:  # the best controller so far competes as one more sample
        sampled = [
            Sampled(
                np.concatenate([smp.option, c.option[None, :n]]),
                np.concatenate([smp.start, c.start[space.firsts][None, :]]),
            )
            for smp, c, space in zip(sampled, best.ctrls, ctx.spaces, strict=True)
        ]
        known = (cfg.samples, [c.next[:n] for c in best.ctrls])
    total = cfg.samples + (known is not None)
    s0 = ctx.engine.sample_initial(cfg.episodes, rng)
    none = np.full((cfg.episodes, len(ctx.spaces)), -1, dtype=np.int64)
    obs0 = ctx.engine.sample_observations(s0, none, rng, initial=True)
    horizon = scoring_horizon(ctx.horizon, it, cfg.iterations, tuning)
    bounds = [int(b) for b in np.linspace(0, total, min(tuning.jobs, total) + 1).round()]
    reference = None if known is not None else best.ctrls
    jobs = [
        functools.partial(
            score_block, ctx, horizon, dists, sampled, lo, hi, s0, obs0, reference if j == 0 else None, known
        )
        for j, (lo, hi) in enumerate(itertools.pairwise(bounds))
    ]
    results = run_jobs(jobs, (cfg.seed, 8, it), cfg.workers)
    returns = np.concatenate([r.returns for r in results])
    incumbent = returns[known[0]] if known is not None else results[0].reference
    assert incumbent is not None
    scores = returns.mean(axis=1)
    elite = np.argsort(-scores, kind="stable")[: cfg.elite]
    drawn = [_merge([r.drawn[i] for r in results], bounds[:-1]) for i in range(len(dists))]
    top = int(elite[0])
    if (known is None or top != known[0]) and _beats(returns[top], incumbent, tuning.validate_z):
        ctrls, visited = _controllers_of(ctx, sampled, drawn, top)
        value = judge(ctrls)
        if value > best.value:
            found = Best(ctrls, f"iteration {it + 1}", value, True, [(it + 1, value)], visited)
            best.replace_with(found, tuning.playoff)
    for i, dist in enumerate(dists):
        update_dist(dist, sampled[i], drawn[i], elite, cfg.learning_rate)


def _beats(returns: np.ndarray, incumbent: np.ndarray, z: float) -> bool:
    """Whether ``returns`` beat the incumbent's on the same initial states by ``z`` paired
    standard errors."""
    diff = returns - incumbent
    margin = z * float(diff.std(ddof=1)) / np.sqrt(diff.size) if diff.size > 1 else 0.0
    return bool(diff.mean() > margin)


def scoring_horizon(horizon: int, it: int, iterations: int, tuning: Tuning) -> int:
    """The horizon samples are scored with at iteration ``it`` (see ``Tuning.ramp``)."""
    span = tuning.ramp * iterations
    if span <= 0 or it >= span or tuning.ramp_start >= horizon:
        return horizon
    return min(horizon, round(tuning.ramp_start * (horizon / tuning.ramp_start) ** (it / span)))


def _merge(
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], offsets: list[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The drawn entries of all blocks, with controller indices made global."""
    return (
        np.concatenate([p[0] + off for p, off in zip(parts, offsets, strict=True)]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
        np.concatenate([p[3] for p in parts]),
    )


def _controllers_of(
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


def refill(
    spaces: list[AgentSpace],
    dists: list[Dist],
    best: Best,
    mode: str,
    rng: np.random.Generator,
) -> list[Controller]:
    """The best controller with its unvisited free entries drawn anew (the ablation of the
    DEFAULT rule): from the final distributions (``"sample"``, what plain G-DICE's complete
    sample would hold there) or uniformly among the legal successors (``"uniform"``)."""
    if mode == "heuristic" or best.visited is None or not best.shaped:
        return best.ctrls
    out = []
    for space, dist, ctrl, seen in zip(spaces, dists, best.ctrls, best.visited, strict=True):
        n = seen.shape[0]
        option = ctrl.option[:n]
        k, o = np.nonzero(space.terminal[option] & ~seen)
        use = dist if mode == "sample" else Dist(dist.option, np.ones_like(dist.next), dist.start)
        nxt = ctrl.next.copy()
        nxt[k, o] = draw_next(use, space, np.tile(option, (k.size, 1)), k, o, rng)
        out.append(Controller(ctrl.option, nxt, ctrl.start))
    return out


def _result(
    model: CompiledModel,
    cfg: GDiceSettings,
    tuning: Tuning,
    spaces: list[AgentSpace],
    best: Best,
    final: list[Controller],
    judge: Judge,
    h: int,
    done: int,
    started: float,
) -> PlanResult:
    """The best controller (``final``: as completed for the result) as a validated policy with
    its value record and planner settings."""
    from ..simulate import simulate

    agents = [to_agent_policy(a, spaces[i], final[i]) for i, a in enumerate(model.agents)]
    policy = Policy(model_hash=model.content_hash(), domain=model.name, horizon=h, agents=agents)
    validate_policy(policy, model, "g-dice result")
    planning = time.perf_counter() - started
    if judge.exact:
        value = evaluate_exact(model, policy, horizon=h).value
        policy.value = {"kind": "exact", "value": value, "horizon": h}
    else:
        seed = _seed(cfg.seed, 4)
        sim = simulate(model, policy, episodes=cfg.final_episodes, seed=seed, horizon=h)
        value = sim.mean
        policy.value = {
            "kind": "monte-carlo",
            "mean": sim.mean,
            "ci95": sim.ci95,
            "episodes": sim.episodes,
            "horizon": h,
            "seed": seed,
        }
    time_limited = done < cfg.iterations
    policy.planner = {
        "name": "g-dice",
        "nodes": cfg.nodes,
        "samples": cfg.samples,
        "episodes": cfg.episodes,
        "elite": cfg.elite,
        "learning_rate": cfg.learning_rate,
        "iterations": cfg.iterations,
        "seed": cfg.seed,
        "time_limit": cfg.time_limit,
        "init": cfg.init is not None,
        "iterations_done": done,
        "best_score": best.value,
        "best_source": best.source,
        "selection": {
            "kind": "exact" if judge.exact else "monte-carlo",
            "episodes": None if judge.exact else judge.episodes,
        },
        "unvisited": tuning.unvisited,
        "bias": tuning.bias,
        "time_limited": time_limited,
        "interrupted": time_limited and stop_requested(),
        "seconds": planning,
    }
    stats = {
        "iterations_done": done,
        "validations": judge.calls,
        "best_history": [[k, v] for k, v in best.history],
        "planning_seconds": planning,
        "seconds": time.perf_counter() - started,
        "nodes_used": [len(a.nodes) for a in agents],
        "visited_entries": None if best.visited is None else [int(v.sum()) for v in best.visited],
    }
    return PlanResult(policy=policy, value=float(value), stats=stats)
