"""Belief points for O-MBDP: (state, observation per agent) rows reached by a heuristic.

A point is a weighted set of rows (flat state, observation tuple of each agent). Rows come
from rollouts of the domain's hand-coded heuristic (or, if it has none, of agents choosing
uniformly among their legal options at every termination) from b0, stopped after t steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..engine import Engine, Sampler
from ..exact import option_actions, option_stops
from ..flat import state_index
from ..model import CompiledModel
from ..policy import controllers, heuristic_policy


@dataclass
class Point:
    states: np.ndarray  # (r, V) stored values
    flat: np.ndarray | None  # (r,) flat state index (small models)
    obs: np.ndarray  # (r, n_agents)
    weight: np.ndarray  # (r,), sums to 1
    split: bool = True  # one tree per observation of each agent, or one tree for the whole point


def rollout(model: CompiledModel, steps: int, episodes: int, rng: np.random.Generator,
            use_heuristic: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """States and observations after ``steps`` steps of the heuristic (or random legal options)."""
    engine = Engine(model)
    n_agents = len(model.agents)
    acts, stops = option_actions(model), option_stops(model)
    inits = [np.array([o.init for o in a.options], dtype=bool) for a in model.agents]
    heuristic = use_heuristic and all(a.heuristic is not None for a in model.agents)
    ctrls = controllers(heuristic_policy(model), model) if heuristic else None
    s = engine.sample_initial(episodes, rng)
    none = np.full((episodes, n_agents), -1, dtype=np.int64)
    obs = engine.sample_observations(s, none, rng, initial=True)
    if ctrls is not None:
        node = np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1)
        option = np.stack([ctrls[i].option[node[:, i]] for i in range(n_agents)], axis=1)
    else:
        node = np.zeros((episodes, n_agents), dtype=np.int64)
        option = np.stack([_random_legal(inits[i], obs[:, i], rng) for i in range(n_agents)], axis=1)
    sampler = Sampler(rng)
    for _ in range(steps):
        a = np.stack([acts[i][option[:, i], obs[:, i]] for i in range(n_agents)], axis=1)
        _, s, _ = engine.transition(s, a, sampler)
        obs = engine.sample_observations(s, a, rng)
        u = rng.random((episodes, n_agents))
        for i in range(n_agents):
            term = u[:, i] < stops[i][option[:, i], obs[:, i]]
            if not term.any():
                continue
            if ctrls is not None:
                node[term, i] = ctrls[i].next[node[term, i], obs[term, i]]
                option[term, i] = ctrls[i].option[node[term, i]]
            else:
                option[term, i] = _random_legal(inits[i], obs[term, i], rng)
    return s, obs


def _random_legal(init: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    legal = init[:, obs].T.astype(float)  # (rows, options)
    legal /= legal.sum(axis=1, keepdims=True)
    _, pick, _ = Sampler(rng).choose(legal)
    return pick


def sample_points(model: CompiledModel, steps: int, count: int, rng: np.random.Generator,
                  episodes: int = 2000, flat: bool = True) -> list[Point]:
    """``count`` points at time ``steps``: first the empirical distribution of all rollouts,
    then the distributions conditioned on each joint observation (most probable first), then
    single sampled rows if more points are wanted."""
    s, obs = rollout(model, steps, episodes, rng)
    points = [_point(model, s, obs, flat)]
    keys, inv, counts = np.unique(obs, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    if keys.shape[0] > 1:
        for k in np.argsort(-counts, kind="stable"):
            if len(points) >= count:
                break
            rows = np.flatnonzero(inv == k)
            points.append(_point(model, s[rows], obs[rows], flat))
    picks = rng.choice(episodes, size=max(0, count - len(points)), replace=True)
    for p in picks:
        points.append(_point(model, s[p:p + 1], obs[p:p + 1], flat))
    return points


def _point(model: CompiledModel, s: np.ndarray, obs: np.ndarray, flat: bool) -> Point:
    key = np.concatenate([s, obs], axis=1)
    uniq, counts = np.unique(key, axis=0, return_counts=True)
    v = s.shape[1]
    states = uniq[:, :v]
    return Point(states, state_index(model, states) if flat else None, uniq[:, v:], counts / counts.sum())
