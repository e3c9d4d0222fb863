"""polish: local search over a joint controller, one agent's entry at a time, each change
judged by branching at the episodes' first visits.

A *move* changes one agent's controller in one place: the successor of one entry (node k,
observation o), or the option node k runs (its entries then continue as the domain's
heuristic, the tail). Before a move's place is first reached, the changed controller acts as
the current one, so the change of value is

    delta = E[ gamma^tau (V_new(x_tau) - V_cur(x_tau)) ; the place is reached ],

with x_tau the situation (state, observations, every agent's node) at the first visit, at
step tau. Each sweep (1) runs ``episodes`` episodes of the current controller and records
every situation, (2) for every move of one agent continues the current and the changed
controller from the recorded first visits (all moves in one batch, the current controller's
continuations shared by every move of a place), (3) estimates delta and its standard error
over the episodes (an episode that never reaches the place contributes 0), and (4) takes the
moves whose delta exceeds ``z`` standard errors, best first, at most one per node, and keeps
them when a judge (exact on small models, else fresh common episodes) confirms the gain
(else the best alone, else none). Rare places are thus judged on their own visits only,
which is what single-sample scoring cannot do (a move at a place visited in 5% of the
episodes changes a 100-episode mean by noise alone).

A move to a tail node (the heuristic's continuation after an option) gives the agent a node of
its own: the tail node is copied, so later moves can change it without changing the other
places that continue in the tail. Nodes no start reaches are dropped at the end.

Invariants: every controller tried is legal (a successor of (k, o) may start under o, and a
node's option may start under every observation that leads into it); everything random flows
from ``seed``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model import CompiledModel
from ..policy import Controller
from ..runtime import Controllers, Runtime, runtime_of
from ..stop import Deadline
from .gdice_space import AgentSpace

Judge = Callable[[list[Controller], int], float]
"""``judge(controllers, purpose)``: a value to compare controllers by, on the footing
``purpose`` names (the same purpose: the same initial states and seed)."""


@dataclass(frozen=True)
class PolishSettings:
    """Effort of :func:`polish`: ``sweeps`` rounds over the agents, ``episodes`` recorded per
    agent step, each place continued from at most ``visits`` of its first visits, moves kept
    when ``z`` standard errors above zero, at most ``accept`` per agent step."""

    sweeps: int = 8
    episodes: int = 1000
    z: float = 2.0
    accept: int = 4
    visits: int = 500
    batch_rows: int = 400_000


@dataclass
class Recording:
    """The situations of ``episodes`` runs of a joint controller: ``s[tau]``, ``obs[tau]`` and
    ``node[tau]`` (episodes, ...) where step tau's actions are chosen, and per agent the
    arrays (episode, tau, node, observation) of every termination (the node ended under the
    observation; ``node[tau]`` holds the successor) and (episode, tau, node) of every entry
    into a node (the starts at tau = 0 included)."""

    s: np.ndarray  # (horizon, episodes, variables)
    obs: np.ndarray  # (horizon, episodes, agents)
    node: np.ndarray  # (horizon, episodes, agents)
    ends: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    entries: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    episodes: int


@dataclass(frozen=True)
class Move:
    """Agent ``agent``: the successor of entry (``node``, ``obs``) becomes ``value``, or, with
    ``obs`` = -1, node ``node`` runs option ``value`` (its entries: the tail)."""

    agent: int
    node: int
    obs: int
    value: int


def with_tail(ctrl: Controller, space: AgentSpace) -> tuple[Controller, int]:
    """``ctrl`` with the tail appended (node base + m runs option m, then the heuristic) and
    the tail's first id ``base``."""
    base = ctrl.option.size
    tail_next = np.where(space.default >= 0, base + space.default, -1)
    option = np.concatenate([ctrl.option, np.arange(space.n_options, dtype=np.int64)])
    nxt = np.concatenate([ctrl.next, tail_next])
    return Controller(option, nxt, ctrl.start.copy()), base


def polish(
    model: CompiledModel,
    ctrls: list[Controller],
    spaces: list[AgentSpace],
    horizon: int,
    judge: Judge,
    seed: int,
    settings: PolishSettings | None = None,
    deadline: Deadline | None = None,
    progress: Callable[[int, int, float | None], None] | None = None,
) -> tuple[list[Controller], list[dict[str, float]]]:
    """The controllers improved by local search (module docstring) and a log of the kept
    moves per agent step (sweep, agent, moves, value); ``progress(step, steps, value)`` after
    each agent step (value: the last kept move's judged value, None before any)."""
    cfg = settings or PolishSettings()
    rt = runtime_of(model)
    gamma = model.discount
    joint = [with_tail(c, s) for c, s in zip(ctrls, spaces, strict=True)]
    current, tails = [c for c, _ in joint], [b for _, b in joint]
    log: list[dict[str, float]] = []
    step, steps = 0, cfg.sweeps * len(current)
    for sweep in range(cfg.sweeps):
        for i in range(len(current)):
            if deadline is not None and deadline.due():
                return current, log
            rng = np.random.default_rng([seed, 21, step])
            step += 1
            rec = record(rt, current, cfg.episodes, horizon, gamma, rng)
            moves = candidate_moves(current[i], spaces[i], i, rec)
            kept = None
            if moves:
                delta, se = estimate(rt, current, tails, spaces, rec, moves, horizon, gamma, rng, cfg)
                kept = _confirm(current, _choose(moves, delta, se, cfg), spaces, tails, judge, step)
            if kept is not None:
                current, value, count = kept
                log.append({"sweep": sweep, "agent": i, "moves": count, "value": value})
            if progress is not None:
                progress(step, steps, log[-1]["value"] if log else None)
    return current, log


def record(
    rt: Runtime, ctrls: list[Controller], episodes: int, horizon: int, gamma: float, rng: np.random.Generator
) -> Recording:
    """Run ``episodes`` episodes of ``ctrls`` and keep every situation (:class:`Recording`)."""
    n_agents = len(ctrls)
    s, obs = rt.initial(episodes, rng)
    node = np.asfortranarray(np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1))
    ctl = rt.controllers([c.option for c in ctrls], [c.next for c in ctrls])
    states: list[np.ndarray] = []
    observed: list[np.ndarray] = []
    at: list[np.ndarray] = []
    ends: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(n_agents)]
    entries: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(n_agents)]
    rows = np.arange(episodes)
    for i in range(n_agents):
        entries[i].append((rows, np.zeros(episodes, dtype=np.int64), node[:, i].copy()))
    for t in range(horizon - 1):
        states.append(s)
        observed.append(obs)
        at.append(node.copy())
        before = at[-1]
        st = rt.episode_step(s, node, obs, rng, t, controllers=ctl)
        assert st.ended is not None
        s, obs = st.s, st.obs
        for i in range(n_agents):
            e = np.flatnonzero(st.ended[:, i])
            tau = np.full(e.size, t + 1, dtype=np.int64)
            ends[i].append((e, tau, before[e, i], obs[e, i]))
            entries[i].append((e, tau, node[e, i].copy()))
    states.append(s)
    observed.append(obs)
    at.append(node.copy())
    return Recording(
        np.stack(states),
        np.stack(observed),
        np.stack(at),
        [_cat4(parts) for parts in ends],
        [_cat3(parts) for parts in entries],
        episodes,
    )


def candidate_moves(ctrl: Controller, space: AgentSpace, agent: int, rec: Recording) -> list[Move]:
    """Every legal move of ``agent`` at a place the recording reaches: other successors of
    each visited entry, other options of each entered node."""
    moves: list[Move] = []
    _, _, k, o = rec.ends[agent]
    for key in np.unique(k * space.n_obs + o):
        kk, oo = divmod(int(key), space.n_obs)
        cur = ctrl.next[kk, oo]
        legal = np.flatnonzero(space.init[ctrl.option, oo] & space.usable[ctrl.option])
        moves += [Move(agent, kk, oo, int(n)) for n in legal if n != cur]
    for kk in np.unique(rec.entries[agent][2]):
        into = np.concatenate([np.nonzero(ctrl.next == kk)[1], np.flatnonzero(ctrl.start == kk)])
        fits = space.usable & space.init[:, np.unique(into)].all(axis=1)
        moves += [Move(agent, int(kk), -1, int(m)) for m in np.flatnonzero(fits) if m != ctrl.option[kk]]
    return moves


def apply_move(ctrl: Controller, move: Move, space: AgentSpace, tail: int, grow: bool) -> Controller:
    """``ctrl`` with ``move`` made; ``grow``: a move into a tail node enters a copy of it."""
    option, nxt = ctrl.option.copy(), ctrl.next.copy()
    if move.obs < 0:
        option[move.node] = move.value
        nxt[move.node] = np.where(space.default[move.value] >= 0, tail + space.default[move.value], -1)
        return Controller(option, nxt, ctrl.start)
    target = move.value
    if grow and tail <= target < tail + space.n_options:
        option = np.append(option, option[target])
        nxt = np.vstack([nxt, nxt[target]])
        target = option.size - 1
    nxt[move.node, move.obs] = target
    return Controller(option, nxt, ctrl.start)


def estimate(
    rt: Runtime,
    ctrls: list[Controller],
    tails: list[int],
    spaces: list[AgentSpace],
    rec: Recording,
    moves: list[Move],
    horizon: int,
    gamma: float,
    rng: np.random.Generator,
    cfg: PolishSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """Each move's change of value when made at its place's first visit (the module
    docstring's delta, later visits as before) and its standard error.

    Every continuation runs on one node table: the current controllers, plus for agent i one
    node per option move (the node with its new option, entries into the tail); the current
    controller's continuation from a place's first visits is shared by all its moves."""
    i = moves[0].agent
    space, base = spaces[i], ctrls[i]
    size = base.option.size
    enter = np.array([m.value if m.obs >= 0 else -1 for m in moves], dtype=np.int64)
    swaps = [j for j, m in enumerate(moves) if m.obs < 0]
    enter[swaps] = size + np.arange(len(swaps))
    opts = np.array([moves[j].value for j in swaps], dtype=np.int64)
    options = [c.option for c in ctrls]
    nexts = [c.next for c in ctrls]
    options[i] = np.concatenate([base.option, opts])
    extra = np.where(space.default[opts] >= 0, tails[i] + space.default[opts], -1)
    nexts[i] = np.concatenate([base.next, extra.reshape(len(swaps), space.n_obs)])
    ctl = rt.controllers(options, nexts)
    places: dict[tuple[int, int], list[int]] = {}
    for j, m in enumerate(moves):
        places.setdefault((m.node, m.obs), []).append(j)
    delta, se = np.zeros(len(moves)), np.zeros(len(moves))
    group: list[tuple[tuple[np.ndarray, np.ndarray, int], list[int]]] = []
    rows = 0
    for (node, obs), js in places.items():
        ep, tau = _first_visits(rec, i, node, obs)
        first = (ep[: cfg.visits], tau[: cfg.visits], ep.size)  # the first ``visits`` episodes
        group.append((first, js))
        rows += first[0].size * (1 + len(js))
        if rows >= cfg.batch_rows:
            _branch(rt, ctl, i, rec, group, enter, horizon, gamma, rng, delta, se)
            group, rows = [], 0
    if group:
        _branch(rt, ctl, i, rec, group, enter, horizon, gamma, rng, delta, se)
    return delta, se


def _first_visits(rec: Recording, agent: int, node: int, obs: int) -> tuple[np.ndarray, np.ndarray]:
    """(episode, tau) of each episode's first reach of entry (node, obs), or of node ``node``
    when ``obs`` is -1."""
    if obs >= 0:
        ep, tau, k, o = rec.ends[agent]
        hit = (k == node) & (o == obs)
    else:
        ep, tau, k = rec.entries[agent]
        hit = k == node
    ep, tau = ep[hit], tau[hit]
    order = np.lexsort((tau, ep))
    ep, tau = ep[order], tau[order]
    first = np.ones(ep.size, dtype=bool)
    first[1:] = ep[1:] != ep[:-1]
    return ep[first], tau[first]


def _branch(
    rt: Runtime,
    ctl: Controllers,
    agent: int,
    rec: Recording,
    group: list[tuple[tuple[np.ndarray, np.ndarray, int], list[int]]],
    enter: np.ndarray,
    horizon: int,
    gamma: float,
    rng: np.random.Generator,
    delta: np.ndarray,
    se: np.ndarray,
) -> None:
    """Continue from the first visits of a group of places: once as recorded, once per move
    with agent ``agent`` entering ``enter[move]``; fill the moves' ``delta`` and ``se``. A
    place reached in n of the E episodes, continued from m of its first visits (the first m
    episodes, a random sample), gets delta = (n / E) * mean gain and se = (n / E) * std / sqrt(m)."""
    eps, taus, nodes, owners = [], [], [], []
    for (ep, tau, _), js in group:
        if not ep.size:
            continue
        recorded = rec.node[tau, ep]
        for j in (-1, *js):
            n = recorded.copy()
            if j >= 0:
                n[:, agent] = enter[j]
            eps.append(ep)
            taus.append(tau)
            nodes.append(n)
            owners.append(np.full(ep.size, j, dtype=np.int64))
    if not eps:
        return
    ep_all, owner = np.concatenate(eps), np.concatenate(owners)
    returns = _continue(
        rt, ctl, rec, ep_all, np.concatenate(taus), np.concatenate(nodes), horizon, gamma, rng
    )
    at = 0
    for (ep, _, reached), js in group:
        base = returns[at : at + ep.size]
        at += ep.size
        share = reached / rec.episodes
        for j in js:
            gain = returns[at : at + ep.size] - base
            at += ep.size
            if ep.size == reached:  # every visit continued: the exact per-episode form
                per = np.bincount(ep, weights=gain, minlength=rec.episodes)
                delta[j], se[j] = per.mean(), per.std(ddof=1) / np.sqrt(rec.episodes)
            elif ep.size > 1:
                delta[j], se[j] = share * gain.mean(), share * gain.std(ddof=1) / np.sqrt(ep.size)
    assert at == owner.size


def _continue(
    rt: Runtime,
    ctl: Controllers,
    rec: Recording,
    ep: np.ndarray,
    tau: np.ndarray,
    nodes: np.ndarray,
    horizon: int,
    gamma: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Discounted return from step ``tau[r]`` on of each row, started in episode ``ep[r]``'s
    recorded situation at ``tau[r]`` with nodes ``nodes[r]``; rows join the batch at their
    step."""
    order = np.argsort(tau, kind="stable")
    total = np.zeros(ep.size)
    first = int(tau.min())
    start = order[tau[order] == first]
    active = start
    s, obs = rec.s[first][ep[start]], rec.obs[first][ep[start]]
    node = np.asfortranarray(nodes[start])
    bounds = np.searchsorted(tau[order], np.arange(horizon + 1))
    for t in range(first, horizon):
        join = order[bounds[t] : bounds[t + 1]] if t > first else order[:0]
        if join.size:
            s = np.concatenate([s, rec.s[t][ep[join]]])
            obs = np.concatenate([obs, rec.obs[t][ep[join]]])
            node = np.asfortranarray(np.concatenate([node, nodes[join]]))
            active = np.concatenate([active, join])
        s, obs = np.asfortranarray(s), np.asfortranarray(obs)
        st = rt.episode_step(s, node, obs, rng, t, last=t == horizon - 1, controllers=ctl)
        total[active] += gamma**t * st.reward
        if st.ended is None:
            break
        s, obs = st.s, st.obs
    return total


def _choose(moves: list[Move], delta: np.ndarray, se: np.ndarray, cfg: PolishSettings) -> list[Move]:
    """The moves to try: z standard errors above zero, best first, one per node."""
    good = np.flatnonzero(delta > cfg.z * np.maximum(se, 1e-12))
    chosen: list[Move] = []
    used: set[int] = set()
    for j in good[np.argsort(-delta[good], kind="stable")]:
        m = moves[int(j)]
        if m.node not in used:
            chosen.append(m)
            used.add(m.node)
        if len(chosen) >= cfg.accept:
            break
    return chosen


def _confirm(
    current: list[Controller],
    chosen: list[Move],
    spaces: list[AgentSpace],
    tails: list[int],
    judge: Judge,
    purpose: int,
) -> tuple[list[Controller], float, int] | None:
    """The controllers with all chosen moves (else the best alone) when the judge finds them
    better than ``current``; None when neither is."""
    if not chosen:
        return None
    i = chosen[0].agent
    before = judge(current, purpose)
    for subset in [chosen, chosen[:1]] if len(chosen) > 1 else [chosen]:
        ctrl = current[i]
        for m in subset:
            ctrl = apply_move(ctrl, m, spaces[i], tails[i], grow=True)
        trial = [*current[:i], ctrl, *current[i + 1 :]]
        value = judge(trial, purpose)
        if value > before:
            return trial, value, len(subset)
    return None


def _cat4(parts: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
        np.concatenate([p[3] for p in parts]),
    )


def _cat3(parts: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
    )
