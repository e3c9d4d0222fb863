"""Shared pieces of the planners: their result, initial observations, policy extraction."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..flat import state_index
from ..model import CompiledModel
from ..policy import AgentPolicy, Node, Policy
from ..runtime import decode_joint, runtime_of
from .trees import Level


def synchronous(model: CompiledModel) -> bool:
    """Whether every option of every agent lasts exactly one step (a Dec-POMDP's actions)."""
    return all(all(p >= 1.0 for p in o.stop) for a in model.agents for o in a.options)


@dataclass
class PlanResult:
    policy: Policy
    value: float
    stats: dict[str, Any] = field(default_factory=dict)


def initial_joint(model: CompiledModel) -> tuple[np.ndarray, np.ndarray]:
    """P0 as (joint initial observation, per-agent observations, weight over flat states).

    Returns ``(obs, weights)``: obs (K, n_agents) distinct initial observation tuples and
    weights (K, |S|) with weights[k, s] = P(s0 = s, o0 = obs[k])."""
    engine = runtime_of(model).engine
    support = engine.initial_support()
    assert support is not None
    s0, p0 = support
    none = np.full((s0.shape[0], len(model.agents)), -1, dtype=np.int64)
    o_mat = engine.observation_matrix(s0, none, initial=True)
    flat = state_index(model, s0)
    rows, jo = np.nonzero(o_mat > 0)
    keys, inv = np.unique(jo, return_inverse=True)
    weights = np.zeros((keys.shape[0], model.n_states))
    np.add.at(weights, (inv, flat[rows]), p0[rows] * o_mat[rows, jo])
    return decode_joint(keys, engine.n_obs), weights


def best_roots(
    U: dict[tuple[int, ...], np.ndarray], starts: list[list[int]]
) -> tuple[list[dict[int, int]], float]:
    """Choose, per agent, one root tree per possible initial observation, maximising
    sum over joint initial observations of U[obs][t_1(o_1), ..., t_n(o_n)].

    With one initial observation per agent this is an argmax; otherwise the choices of all
    agents but the last are enumerated and the last agent's best response decomposes per
    initial observation (exact)."""
    n = len(starts)
    if all(len(s) == 1 for s in starts):
        key = tuple(s[0] for s in starts)
        flat = int(np.argmax(U[key]))
        idx = np.unravel_index(flat, U[key].shape)
        return [{starts[i][0]: int(idx[i])} for i in range(n)], float(U[key].ravel()[flat])
    best: tuple[float, list[dict[int, int]]] | None = None
    sizes = next(iter(U.values())).shape
    head = [list(itertools.product(range(sizes[i]), repeat=len(starts[i]))) for i in range(n - 1)]
    for choice in itertools.product(*head):
        total = 0.0
        last: dict[int, int] = {}
        for o_last in starts[-1]:
            acc = np.zeros(sizes[-1])
            for key, u in U.items():
                if key[-1] != o_last:
                    continue
                sel = tuple(choice[i][starts[i].index(key[i])] for i in range(n - 1))
                acc = acc + u[sel]
            pick = int(np.argmax(acc))
            last[o_last] = pick
            total += float(acc[pick])
        if best is None or total > best[0] + 1e-12:
            roots = [{o: choice[i][j] for j, o in enumerate(starts[i])} for i in range(n - 1)] + [last]
            best = (total, roots)
    assert best is not None
    return best[1], best[0]


def extract_policy(
    model: CompiledModel,
    levels: list[list[Level]],
    roots: list[dict[int, int]],
    planner: dict[str, Any],
    value: dict[str, Any] | None,
    tail: bool = False,
) -> Policy:
    """Turn chosen top-level trees into policy DAGs (one node per distinct (level, tree)).

    ``levels[i]`` is agent i's chain, bottom first; its last level holds the roots. Without
    ``tail`` the bottom level's trees are leaves and the result is a ``tree`` policy. With
    ``tail`` the bottom level is the heuristic's controller (planners/staged.py): its nodes
    point into itself, the result is an ``fsc``, and initial observations without a root
    start the heuristic."""
    from ..observations import initial_observations

    firsts = initial_observations(model) if tail else None
    agents = []
    for i, agent in enumerate(model.agents):
        chain = levels[i]
        node_of: dict[tuple[int, int], int] = {}
        nodes: list[Node] = []
        pending: list[tuple[int, int]] = []

        def visit(
            k: int,
            t: int,
            node_of: dict[tuple[int, int], int] = node_of,
            pending: list[tuple[int, int]] = pending,
            nodes: list[Node] = nodes,
        ) -> int:
            if (k, t) not in node_of:
                node_of[(k, t)] = len(nodes)
                nodes.append(Node(option="", next={}))
                pending.append((k, t))
            return node_of[(k, t)]

        start = {o: visit(len(chain) - 1, t) for o, t in roots[i].items()}
        if firsts is not None:
            table = agent.heuristic
            assert table is not None
            for first in np.flatnonzero(firsts[i]).tolist():
                if first not in start and table[0][first] >= 0:
                    start[first] = visit(0, int(table[0][first]))
        while pending:
            k, t = pending.pop()
            level = chain[k]
            m = int(level.option[t])
            nxt = {}
            if tail or k > 0:
                below = max(k - 1, 0)
                for o in agent.options[m].terminal:
                    if level.child[t, o] >= 0:
                        nxt[int(o)] = visit(below, int(level.child[t, o]))
            nodes[node_of[(k, t)]] = Node(option=agent.options[m].name, next=nxt)
        agents.append(AgentPolicy(agent=agent.name, kind="fsc" if tail else "tree", start=start, nodes=nodes))
    return Policy(
        model_hash=model.content_hash(),
        domain=model.name,
        horizon=model.horizon,
        agents=agents,
        planner=planner,
        value=value,
    )
