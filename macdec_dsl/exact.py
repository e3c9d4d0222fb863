"""evaluate (exact): the value of a joint policy by forward propagation, for small models.

The distribution over (state, each agent's node, each agent's current observation) is pushed
step by step to the horizon; identical rows are merged after each step, so the work is
bounded by the number of reachable such tuples. The returned value is exact up to floating
point: E[sum_{t<h} gamma^t R(s_t, a_t)].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .engine import Engine, Expander
from .errors import MacdecError
from .model import CompiledModel
from .policy import Controller, Policy, controllers

DEFAULT_MAX_ROWS = 5_000_000


@dataclass(frozen=True)
class ExactResult:
    value: float
    reach: list[dict[int, float]]  # per agent: expected number of entries of each node (a tree: probability)
    rows: int  # largest number of distinct (state, nodes, observations) tuples reached


def option_actions(model: CompiledModel) -> list[np.ndarray]:
    return [
        np.array([o.action for o in a.options], dtype=np.int64).reshape(len(a.options), a.n_obs)
        for a in model.agents
    ]


def option_stops(model: CompiledModel) -> list[np.ndarray]:
    return [
        np.array([o.stop for o in a.options], dtype=float).reshape(len(a.options), a.n_obs)
        for a in model.agents
    ]


def decode_joint(jo: np.ndarray, n_obs: list[int]) -> np.ndarray:
    """Joint observation index -> per-agent observation tuple index (last agent fastest)."""
    out = np.zeros((jo.shape[0], len(n_obs)), dtype=np.int64)
    rest = jo.copy()
    for i in range(len(n_obs) - 1, -1, -1):
        out[:, i] = rest % n_obs[i]
        rest //= n_obs[i]
    return out


def evaluate_exact(
    model: CompiledModel,
    policy: Policy | list[Controller],
    horizon: int | None = None,
    discount: float | None = None,
    max_rows: int = DEFAULT_MAX_ROWS,
) -> ExactResult:
    ctrls = controllers(policy, model) if isinstance(policy, Policy) else policy
    h = model.horizon if horizon is None else horizon
    gamma = model.discount if discount is None else discount
    engine = Engine(model)
    support = engine.initial_support(limit=max_rows)
    if support is None:
        raise MacdecError("the initial distribution is too large for exact evaluation; use Monte Carlo")
    s, p = support
    n_agents = len(model.agents)
    acts, stops = option_actions(model), option_stops(model)
    none = np.full((s.shape[0], n_agents), -1, dtype=np.int64)
    o_mat = engine.observation_matrix(s, none, initial=True)
    parent, jo = np.nonzero(o_mat > 0)
    s, p = s[parent], p[parent] * o_mat[parent, jo]
    obs = decode_joint(jo, engine.n_obs)
    nodes = np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1) if n_agents else none
    if (nodes < 0).any():
        i = int(np.flatnonzero((nodes < 0).any(axis=0))[0])
        raise MacdecError(
            f"the policy of agent {model.agents[i].name} has no first node for an initial observation"
        )
    reach: list[dict[int, float]] = [{} for _ in range(n_agents)]
    _record(reach, nodes, p, np.ones_like(nodes, dtype=bool))
    value, biggest = 0.0, s.shape[0]
    for t in range(h):
        a = np.stack([acts[i][ctrls[i].option[nodes[:, i]], obs[:, i]] for i in range(n_agents)], axis=1)
        if (a < 0).any():
            i = int(np.flatnonzero((a < 0).any(axis=0))[0])
            raise MacdecError(f"an option of agent {model.agents[i].name} has no action at t={t}")
        value += gamma**t * float(np.dot(p, engine.reward(s, a)))
        if t == h - 1:
            break
        parent, s, w = engine.transition(s, a, Expander())
        nodes, p, a = nodes[parent], p[parent] * w, a[parent]
        o_mat = engine.observation_matrix(s, a)
        parent, jo = np.nonzero(o_mat > 0)
        s, nodes, p = s[parent], nodes[parent], p[parent] * o_mat[parent, jo]
        obs = decode_joint(jo, engine.n_obs)
        ended = np.zeros_like(nodes, dtype=bool)
        for i in range(n_agents):
            beta = stops[i][ctrls[i].option[nodes[:, i]], obs[:, i]]
            probs = np.stack([1.0 - beta, beta], axis=1)
            split, term, q = Expander().choose(probs)
            assert split is not None and q is not None
            s, nodes, obs, p, ended = s[split], nodes[split], obs[split], p[split] * q, ended[split]
            done = term == 1
            nxt = ctrls[i].next[nodes[done, i], obs[done, i]]
            if (nxt < 0).any():
                raise MacdecError(
                    f"the policy of agent {model.agents[i].name} ends before the horizon (at t={t + 1})"
                )
            nodes[done, i] = nxt
            ended[:, i] = done
        _record(reach, nodes, p, ended)
        s, nodes, obs, p = _merge(s, nodes, obs, p)
        biggest = max(biggest, s.shape[0])
        if s.shape[0] > max_rows:
            raise MacdecError(f"exact evaluation exceeded {max_rows:,} rows; use Monte Carlo")
    return ExactResult(value=value, reach=reach, rows=biggest)


def _record(reach: list[dict[int, float]], nodes: np.ndarray, p: np.ndarray, entered: np.ndarray) -> None:
    for i in range(nodes.shape[1]):
        m = entered[:, i]
        if not m.any():
            continue
        ids, inv = np.unique(nodes[m, i], return_inverse=True)
        sums = np.bincount(inv, weights=p[m])
        for node, q in zip(ids, sums, strict=True):
            reach[i][int(node)] = reach[i].get(int(node), 0.0) + float(q)


def _merge(s: np.ndarray, nodes: np.ndarray, obs: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, ...]:
    key = np.concatenate([s, nodes, obs], axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    probs = np.bincount(inv.ravel(), weights=p, minlength=uniq.shape[0])
    v, n = s.shape[1], nodes.shape[1]
    return uniq[:, :v], uniq[:, v : v + n], uniq[:, v + n :], probs
