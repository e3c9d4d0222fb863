"""Belief points for O-MBDP: (state, observation per agent) rows reached by a heuristic.

A point is a weighted set of rows (flat state, observation tuple of each agent). Rows come
from rollouts of the domain's hand-coded heuristic (or, if it has none, of agents choosing
uniformly among their legal options at every termination) from b0, stopped after t steps.
With random options, an episode in which an agent observes something no option starts under
stops there (its state stays as it was). The same rollouts search for runtime errors at check
time (check/reachable.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..engine import Sampler
from ..flat import state_index
from ..model import CompiledModel
from ..policy import Controller, Policy, controllers, heuristic_policy
from ..runtime import runtime_of

Snapshot = tuple[np.ndarray, np.ndarray, np.ndarray]
"""A rollout at one step: states, observations, and the history key of every row."""


@dataclass
class Point:
    states: np.ndarray  # (r, V) stored values
    flat: np.ndarray | None  # (r,) flat state index (small models)
    obs: np.ndarray  # (r, n_agents)
    weight: np.ndarray  # (r,), sums to 1
    split: bool = True  # one tree per observation of each agent, or one tree for the whole point
    mass: float = 1.0  # probability of the rollouts this point stands for (ranks the trees)
    label: np.ndarray | None = None  # (r, n_agents): what each agent knows (None: its observation)
    memo: dict[Any, Any] = field(
        default_factory=dict, repr=False, compare=False
    )  # joint.py's per-point tables

    def keys(self) -> np.ndarray:
        """(r, n_agents): the key each agent's tree is chosen by at each row: its label when
        the point has labels, else its current observation."""
        return self.obs if self.label is None else self.label


def rollout(
    model: CompiledModel,
    steps: int,
    episodes: int,
    rng: np.random.Generator,
    use_heuristic: bool = True,
    starts: list[int] | None = None,
    policy: Policy | None = None,
    history: str = "options",
    per_agent: bool = False,
    ctrls: list[Controller] | None = None,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """For t = 0..steps: states, observations and a hash of the joint option history after t
    steps of ``policy`` (default: the heuristic, or random legal options). One run serves every
    level. With ``starts``, the number of options started is appended for every step (the
    first included). A runtime model error raises :class:`~macdec_dsl.simulate.SimulationError`
    (with the step, the state and the joint action).

    ``history`` says what the third array keys: ``"options"``, the joint option history;
    ``"observations"``, the joint option and observation history; ``"nodes"`` (with a
    policy), the joint node of the policy that ran the step before (what the agents knew as
    the policy uses it, before the step's observation); ``ctrls`` gives the policy as
    controllers directly. With ``per_agent`` the third array is
    (episodes, n_agents): each agent's own history (or node) alone."""
    rt = runtime_of(model)
    n_agents = rt.n_agents
    inits = rt.inits
    heuristic = use_heuristic and all(a.heuristic is not None for a in model.agents)
    if policy is None and heuristic:
        policy = heuristic_policy(model)
    if ctrls is None:
        ctrls = controllers(policy, model) if policy is not None else None
    s, obs = rt.initial(episodes, rng)
    if ctrls is not None:
        node = np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1)
        option = np.stack([ctrls[i].option[node[:, i]] for i in range(n_agents)], axis=1)
    else:
        node = np.zeros((episodes, n_agents), dtype=np.int64)
        option = np.stack([_random_legal(inits[i], obs[:, i], rng) for i in range(n_agents)], axis=1)
    # with random options, an episode stops where an agent observes something no option starts
    # under (its state stays as it was: nothing legal comes after)
    stuck = (option < 0).any(axis=1)
    n_opts = [len(a.options) for a in model.agents]
    by_nodes = history == "nodes" and ctrls is not None
    with_obs = history == "observations"
    n_nodes = [int(c.option.shape[0]) for c in ctrls] if ctrls is not None else []
    key = np.zeros((episodes, n_agents) if per_agent else episodes, dtype=np.uint64)
    snapshots = [(s, obs, key)]
    if starts is not None:
        starts.append(episodes * n_agents)
    for t in range(steps):
        if not by_nodes and per_agent:
            key = key * np.uint64(1_000_003) + option.astype(np.uint64) + np.uint64(1)
        elif not by_nodes:
            code = np.zeros(episodes, dtype=np.uint64)
            for i in range(n_agents):
                code = code * np.uint64(n_opts[i]) + option[:, i].astype(np.uint64)
            key = key * np.uint64(1_000_003) + code + np.uint64(1)
        a = rt.actions(option, obs)
        live = np.flatnonzero(~stuck) if stuck.any() else None
        s_live, a_live = (s, a) if live is None else (s[live], a[live])
        _, s_next, obs_next = rt.step(s_live, a_live, rng, t, reward=False)
        if live is not None:  # the stopped episodes keep their state and observations
            moved, seen = s_next, obs_next
            s_next, obs_next = np.array(s, order="F"), obs.copy()
            s_next[live], obs_next[live] = moved, seen
        s, obs = s_next, obs_next
        if by_nodes:  # the joint node that ran the step: what the agents knew before observing
            key = node.astype(np.uint64) if per_agent else _node_key(node, n_nodes)
        ended = rt.ended(option, obs, rng, "dense")
        for i in range(n_agents):
            term = ended[:, i] & ~stuck
            if starts is not None:
                starts.append(int(term.sum()))
            if not term.any():
                continue
            if ctrls is not None:
                node[term, i] = ctrls[i].next[node[term, i], obs[term, i]]
                option[term, i] = ctrls[i].option[node[term, i]]
            else:
                option[term, i] = _random_legal(inits[i], obs[term, i], rng)
                stuck |= option[:, i] < 0
        if with_obs and per_agent:
            key = key * np.uint64(max(rt.n_obs) + 1) + obs.astype(np.uint64) + np.uint64(1)
        elif with_obs:
            for i in range(n_agents):
                key = key * np.uint64(rt.n_obs[i] + 1) + obs[:, i].astype(np.uint64) + np.uint64(1)
        snapshots.append((s, obs, key))
    return snapshots


def _node_key(node: np.ndarray, sizes: list[int]) -> np.ndarray:
    key = np.zeros(node.shape[0], dtype=np.uint64)
    for i, size in enumerate(sizes):
        key = key * np.uint64(size) + node[:, i].astype(np.uint64)
    return key


def _random_legal(init: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn legal option per row; -1 where no option starts under the observation."""
    legal = init[:, obs].T.astype(float)  # (rows, options)
    count = legal.sum(axis=1, keepdims=True)
    none = count[:, 0] == 0
    legal[none], count[none] = 1.0, legal.shape[1]  # a placeholder draw, so the draws stay aligned
    _, pick, _ = Sampler(rng).choose(legal / count)
    pick[none] = -1
    return pick


def sample_points(
    model: CompiledModel,
    snapshot: tuple[np.ndarray, np.ndarray, np.ndarray],
    count: int,
    rng: np.random.Generator,
    flat: bool = True,
    conditioned: int | None = None,
) -> list[Point]:
    """Points at time ``steps``: the empirical distribution of all rollouts; then up to
    ``conditioned`` (default 2 * ``count``) distributions conditioned on a joint history
    (most probable first);
    then ``count`` single sampled rows, which give diversity where the others agree. Within
    a point each agent gets one tree per observation it may hold, so trees are chosen for
    what that agent knows."""
    s, obs, history = snapshot
    episodes = s.shape[0]
    points = [_point(model, s, obs, flat)]
    keys, inv, counts = np.unique(history, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    if keys.shape[0] > 1:
        for k in np.argsort(-counts, kind="stable")[: 2 * count if conditioned is None else conditioned]:
            rows = np.flatnonzero(inv == k)
            points.append(_point(model, s[rows], obs[rows], flat, rows.size / episodes))
    for p in rng.choice(episodes, size=count, replace=True):
        points.append(_point(model, s[p : p + 1], obs[p : p + 1], flat, 1.0 / episodes))
    return points


def _point(model: CompiledModel, s: np.ndarray, obs: np.ndarray, flat: bool, mass: float = 1.0) -> Point:
    key = np.concatenate([s, obs], axis=1)
    uniq, counts = np.unique(key, axis=0, return_counts=True)
    v = s.shape[1]
    states = uniq[:, :v]
    return Point(
        states, state_index(model, states) if flat else None, uniq[:, v:], counts / counts.sum(), mass=mass
    )


def labelled_point(
    model: CompiledModel,
    snapshot: tuple[np.ndarray, np.ndarray, np.ndarray],
    labels: int,
    flat: bool = True,
) -> Point:
    """The whole distribution of a snapshot taken with per-agent keys (``rollout(...,
    per_agent=True)``) as one point whose trees are chosen per *label*: an agent's label is
    its own history (or policy node) with its current observation, for its ``labels`` most
    frequent such pairs; the rarer ones share a label per current observation. Choosing the
    best joint trees at this point is choosing, for every agent, a tree for each thing it may
    know at that step, against the others' choices for what they know: a decentralised
    choice, where points conditioned on a joint history let each agent choose knowing the
    others' histories."""
    s, obs, key = snapshot
    n = obs.shape[1]
    label = np.zeros_like(obs)
    for i in range(n):
        pair = np.stack(
            [
                key[:, i].astype(np.int64, copy=False)
                if key.dtype != np.uint64
                else key[:, i].view(np.int64),
                obs[:, i],
            ],
            axis=1,
        )
        uniq, inv, counts = np.unique(pair, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        order = np.argsort(-counts, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        top = rank[inv] < labels
        label[:, i] = np.where(top, obs.max() + 1 + rank[inv], obs[:, i])  # rare pairs: by observation
    key_rows = np.concatenate([s, obs, label], axis=1)
    uniq, counts = np.unique(key_rows, axis=0, return_counts=True)
    v = s.shape[1]
    states = uniq[:, :v]
    return Point(
        states,
        state_index(model, states) if flat else None,
        uniq[:, v : v + n],
        counts / counts.sum(),
        label=uniq[:, v + n :],
    )


def chained(parts: list[list[Controller]]) -> list[Controller]:
    """Controllers that run finite-horizon tree policies one after the other: where a node
    of part j has no next node under an observation (a leaf), part j + 1 starts at its root
    for that observation (or, for an observation it has no root for, its first root)."""
    out = []
    for i in range(len(parts[0])):
        options, nexts, offset = [], [], 0
        offsets = []
        for part in parts:
            offsets.append(offset)
            offset += int(part[i].option.shape[0])
        for j, part in enumerate(parts):
            c = part[i]
            nxt = np.where(c.next >= 0, c.next + offsets[j], -1)
            if j + 1 < len(parts):
                start = parts[j + 1][i].start
                first = int(start[start >= 0][0])
                restart = np.where(start >= 0, start, first) + offsets[j + 1]
                nxt = np.where(c.next >= 0, nxt, restart[None, :])
            options.append(c.option)
            nexts.append(nxt)
        out.append(Controller(np.concatenate(options), np.concatenate(nexts), parts[0][i].start.copy()))
    return out


def single_rows(
    model: CompiledModel, snapshot: Snapshot, count: int, rng: np.random.Generator
) -> list[Point]:
    """``count`` single sampled rows of a snapshot (diversity where the mixtures agree)."""
    s, obs, _ = snapshot
    episodes = s.shape[0]
    out = []
    for r in rng.choice(episodes, size=count, replace=True):
        states = s[r : r + 1]
        out.append(Point(states, state_index(model, states), obs[r : r + 1], np.ones(1), mass=1.0 / episodes))
    return out
