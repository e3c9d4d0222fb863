"""Belief-point heuristics besides the domain's: the centralised MDP policy, on the exact kernel.

The MBDP literature (Seuken and Zilberstein 2007; IMBDP; PBIP-IPG) samples belief points
with a portfolio of heuristics. The domain's heuristic and random legal options are rolled
out by :func:`~macdec_dsl.planners.points.rollout`; this module adds the underlying MDP's
optimal (finite-horizon) policy, which sees the state. It is solved by value iteration on
the sparse kernel and rolled out on the kernel itself, so it needs no engine and costs
O(h x kernel entries). It reaches the situations a good centralised controller creates
(in Dec-Tiger: doors opened, the tiger reset), which listen-only or random rollouts rarely
do at the right times.
"""

from __future__ import annotations

import numpy as np

from ..flat import all_states
from ..kernel import Kernel
from ..model import CompiledModel
from .common import initial_joint
from .points import Snapshot


def mdp_q_values(kernel: Kernel, horizon: int, gamma: float) -> list[np.ndarray]:
    """Q[τ] (S, A) of the underlying MDP with τ + 1 steps to go, for τ = 0..horizon-1."""
    from scipy.sparse import csr_matrix

    S, A = kernel.n_states, kernel.n_actions
    action = np.repeat(np.arange(A * S), np.diff(kernel.start)) // S
    row = action * S + kernel.state
    P = csr_matrix((kernel.prob, (row, kernel.next_state)), shape=(A * S, S))  # sums over jo
    R = np.asarray(kernel.R, dtype=float)  # (S, A)
    out: list[np.ndarray] = []
    V = np.zeros(S)
    for _ in range(horizon):
        Q = R + gamma * (P @ V).reshape(A, S).T
        out.append(Q)
        V = Q.max(axis=1)
    return out


def mdp_rollout(
    model: CompiledModel,
    kernel: Kernel,
    steps: int,
    episodes: int,
    rng: np.random.Generator,
    acts: list[np.ndarray],
    inits: list[np.ndarray],
    per_agent: bool = False,
) -> list[Snapshot]:
    """Snapshots (states, observations, joint action history) for t = 0..steps of the
    underlying MDP's optimal policy for ``steps + 1`` steps, sampled on the kernel (one-step
    options only). Each agent runs a legal option whose action under its observation is its
    part of the MDP's joint action (ties among maximising joint actions: the lowest index),
    or a uniformly drawn legal option when it has none. With ``per_agent`` the keys are each
    agent's own action and observation history, (episodes, n_agents)."""
    Q = mdp_q_values(kernel, steps + 1, model.discount)
    n = len(model.agents)
    n_act = [len(a.actions) for a in model.agents]
    strides = np.array([int(np.prod(n_act[j + 1 :])) for j in range(n)], dtype=np.int64)
    obs0, weights0 = initial_joint(model)
    S = kernel.n_states
    flat_w = weights0.ravel() / weights0.sum()
    pick = rng.choice(flat_w.size, size=episodes, p=flat_w)
    s, obs = pick % S, obs0[pick // S].copy()
    states = all_states(model)
    cum = np.cumsum(kernel.prob)
    obs_of = kernel.agent_obs()
    key = np.zeros((episodes, n) if per_agent else episodes, dtype=np.uint64)
    snapshots: list[Snapshot] = [(states[s], obs, key)]
    for t in range(steps):
        ja = np.argmax(Q[steps - t][s], axis=1)
        parts = (ja[:, None] // strides[None, :]) % np.array(n_act)[None, :]
        real = np.zeros(episodes, dtype=np.int64)
        own = np.zeros((episodes, n), dtype=np.int64)
        for i in range(n):
            option = _option_for(acts[i], inits[i], obs[:, i], parts[:, i], rng)
            own[:, i] = acts[i][option, obs[:, i]]
            real += own[:, i] * strides[i]
        if per_agent:
            key = key * np.uint64(1_000_003) + own.astype(np.uint64) + np.uint64(1)
        else:
            key = key * np.uint64(1_000_003) + real.astype(np.uint64) + np.uint64(1)
        lo = kernel.start[real * S + s]
        hi = kernel.start[real * S + s + 1]
        base = np.where(lo > 0, cum[np.maximum(lo - 1, 0)], 0.0)
        top = cum[hi - 1]
        target = base + rng.random(episodes) * (top - base)
        entry = np.clip(np.searchsorted(cum, target, side="right"), lo, hi - 1)
        s, obs = kernel.next_state[entry], obs_of[entry].copy()
        if per_agent:
            key = key * np.uint64(max(kernel.n_obs) + 1) + obs.astype(np.uint64) + np.uint64(1)
        snapshots.append((states[s], obs, key))
    return snapshots


def _option_for(
    act: np.ndarray, init: np.ndarray, obs: np.ndarray, want: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Per row: the lowest legal option taking action ``want`` under ``obs``, else a random legal one."""
    legal = init[:, obs].T  # (rows, options)
    match = legal & (act[:, obs].T == want[:, None])
    first = np.argmax(match, axis=1)
    has = match.any(axis=1)
    if has.all():
        return first
    u = rng.random(legal.shape) * legal
    return np.where(has, first, np.argmax(u, axis=1))
