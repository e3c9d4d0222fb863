"""G-DICE's search space: what one agent's controllers may contain (:class:`AgentSpace`),
the distributions over them (:class:`Dist`, leaning toward an embedded policy), and
controllers built from choices (free nodes 0..N-1, then the tail: node N + m runs option m and
continues as the domain's heuristic).

Invariant: every controller built here is legal (a node's successor under o may start under
o) and covers every terminal observation of its option. Imports the model and policy types
only."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import MacdecError
from ..model import Agent
from ..policy import AgentPolicy, Controller, Node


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
    usable = usable_options(init, terminal)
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


def usable_options(init: np.ndarray, terminal: np.ndarray) -> np.ndarray:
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


NO_ENTRIES = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))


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
