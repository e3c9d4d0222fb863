"""fleet: one batched Monte Carlo simulation of many finite-state controllers at once.

G-DICE (planners/gdice.py) scores dozens of sampled joint controllers per iteration; running
them one :func:`macdec_dsl.simulate.simulate` call each would pay the engine's per-call cost
dozens of times per step. Here all of them run in one batch:

* Per agent, every controller of the batch lives in one *global node table*
  (:class:`NodeTable`): ``option[g]`` is the option node ``g`` runs and ``next[g, o]`` the
  global node entered when that option terminates under observation ``o``. A controller is a
  range of global ids (nodes may also be shared between controllers, e.g. a common tail).
* Each episode row carries its controller index (``controller[row]``, used to aggregate the
  returns) and, per agent, its current global node.
* An entry ``next[g, o] == -1`` met at a termination is *drawn on demand*: the distinct missing
  (node, observation) pairs of the step are passed to ``draw(agent, nodes, obs, rng)``, whose
  answers are stored in the table. Each entry is thus drawn at most once per run, and only
  entries some episode visits are drawn: lazy sampling, equal in distribution to drawing the
  whole table first (the entries are independent), at the cost of the visited entries only
  (a warehouse controller has 1,944 observations per node, of which a few dozen are visited).

The step is the model's runtime's (runtime.py: ``actions``, ``step``, its node tables), the
one episode step of every simulation; terminations are drawn as the simulator's "sparse"
draws (a uniform only where 0 < beta < 1), agent by agent with that agent's on-demand node
draws, so a controller scores here what it scores in :func:`macdec_dsl.simulate.simulate`,
up to sampling noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import MacdecError
from ..model import CompiledModel
from ..runtime import runtime_of

Draw = Callable[[int, np.ndarray, np.ndarray, np.random.Generator], np.ndarray]
"""``draw(agent, nodes, obs, rng)``: the next global node for each distinct missing pair."""


@dataclass
class NodeTable:
    """One agent's controllers as global nodes: ``option`` (G,), ``next`` (G, n_obs), -1 where
    undefined (non-terminal observations) or still to be drawn."""

    option: np.ndarray
    next: np.ndarray


def run_fleet(
    model: CompiledModel,
    nodes: list[NodeTable],
    start: np.ndarray,
    s0: np.ndarray,
    obs0: np.ndarray,
    horizon: int,
    gamma: float,
    rng: np.random.Generator,
    draw: Draw | None = None,
) -> np.ndarray:
    """Discounted return of every row: rows start in states ``s0`` (rows, variables) with
    initial observations ``obs0`` (rows, agents) at global nodes ``start`` (rows, agents) and
    run ``horizon`` steps of the model's runtime (runtime.py, the one episode step).
    ``nodes[i].next`` is filled in place where ``draw`` is called."""
    rt = runtime_of(model)
    n_rows, n_agents = s0.shape[0], len(model.agents)
    n_obs = [a.n_obs for a in model.agents]
    tables = rt.node_tables([t.option for t in nodes])
    next_flat = [np.ascontiguousarray(t.next).reshape(-1) for t in nodes]
    node = np.array(start, dtype=np.int64, order="F", copy=True)
    s = np.asfortranarray(s0)
    obs = np.asfortranarray(obs0)
    total = np.zeros(n_rows)
    for t in range(horizon):
        a = rt.actions(node, obs, t, tables)
        if t == horizon - 1:
            total += gamma**t * rt.reward(s, a)
            break
        r, s, obs = rt.step(s, a, rng, t)
        assert r is not None  # rewards asked for
        total += gamma**t * r
        for i in range(n_agents):  # terminations and next nodes agent by agent (the draws' order)
            beta = tables.stops[i].take(node[:, i] * n_obs[i] + obs[:, i])
            term = beta >= 1.0
            if tables.random_stop[i]:
                unsure = np.flatnonzero((beta > 0.0) & (beta < 1.0))
                if unsure.size:
                    term[unsure] = rng.random(unsure.size) < beta[unsure]
            rows = np.flatnonzero(term)
            if rows.size:
                keys = node[rows, i] * n_obs[i] + obs[rows, i]
                nxt = next_flat[i].take(keys)
                missing = nxt < 0
                if missing.any():
                    nxt[missing] = _drawn(next_flat[i], keys[missing], n_obs[i], i, rng, draw, model)
                node[rows, i] = nxt
    for i in range(n_agents):
        nodes[i].next = next_flat[i].reshape(nodes[i].next.shape)
    return total


def _drawn(
    table: np.ndarray,
    keys: np.ndarray,
    n_obs: int,
    agent: int,
    rng: np.random.Generator,
    draw: Draw | None,
    model: CompiledModel,
) -> np.ndarray:
    """Draw the distinct missing entries ``keys`` (node * n_obs + obs), store them, and return
    the entry of every key."""
    if draw is None:
        raise MacdecError(f"the policy of agent {model.agents[agent].name} ends before the horizon")
    distinct, back = np.unique(keys, return_inverse=True)
    values = np.asarray(draw(agent, distinct // n_obs, distinct % n_obs, rng), dtype=np.int64)
    if (values < 0).any():
        raise MacdecError(f"the policy of agent {model.agents[agent].name} ends before the horizon")
    table[distinct] = values
    return values[back]
