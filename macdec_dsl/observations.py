"""observations: what each agent can observe, from the compiled model alone.

:func:`describe_obs` writes an observation index as its variables' values; and
:func:`initial_observations` gives, per agent, the observation tuples possible at t = 0 (the
options that may start an agent's policy depend on them). Used by the checks, the planners,
the policies and the simulators; it needs no front end (no AST), so solving a model imports
none.
"""

from __future__ import annotations

import math

import numpy as np

from .engine import Engine
from .model import Agent, CompiledModel
from .runtime import obs_text, runtime_of

SAMPLED_INITIAL_STATES = 4096
CHUNK_CELLS = 4_000_000  # rows x observation tuples evaluated at once


def describe_obs(agent: Agent, index: int) -> str:
    """``(var=value, ...)``: observation ``index`` of ``agent`` as text."""
    return obs_text(agent, index)


def _obs_support(engine: Engine, model: CompiledModel, states: np.ndarray, agent: int) -> np.ndarray:
    """Boolean mask of the agent's observation tuples that have positive probability at t = 0."""
    sizes = engine.obs_sizes[agent]
    n_obs = math.prod(sizes)
    mask = np.zeros(n_obs, dtype=bool)
    if not sizes:
        mask[:] = True
        return mask
    step = max(1, CHUNK_CELLS // max(1, n_obs))
    for lo in range(0, states.shape[0], step):
        s = states[lo : lo + step]
        rows = s.shape[0]
        env = {
            "s": s,
            "n": s,
            "a": np.full((rows, len(model.agents)), -1, dtype=np.int64),
            "tables": engine.tables,
        }
        joint = np.ones((rows, *sizes), dtype=bool)
        for fn in model.observations:
            mine = [pos for pos, (i, _) in enumerate(fn.members) if i == agent]
            if not mine:
                continue
            dims = [engine.obs_sizes[i][k] for i, k in fn.members]
            probs = engine._obs_function(fn, env, rows, math.prod(dims), True).reshape(rows, *dims)
            others = tuple(1 + pos for pos in range(len(dims)) if pos not in mine)
            support = (probs.sum(axis=others) if others else probs) > 0  # rows x my members (fn order)
            slots = [fn.members[pos][1] for pos in mine]
            order = np.argsort(slots)
            support = np.transpose(support, [0, *(1 + order)])
            shape = [rows] + [1] * len(sizes)
            for k in sorted(slots):
                shape[1 + k] = sizes[k]
            joint &= support.reshape(shape)
        mask |= joint.reshape(rows, -1).any(axis=0)
    return mask


def initial_observations(model: CompiledModel, agents: list[int] | None = None) -> list[np.ndarray]:
    """Per agent (indexed by agent), a boolean mask of the observation tuples possible at t = 0.

    ``agents`` names the agents a caller needs; the others get an all-False mask. Exact per
    initial state (an agent's observation variables may be correlated through the state), and
    computed per agent, so nothing of the size of the joint observation space is built. With
    more than ``SAMPLED_INITIAL_STATES`` initial states, a fixed-seed sample of them is used."""
    engine = runtime_of(model).engine
    support = engine.initial_support(limit=SAMPLED_INITIAL_STATES)
    if support is None:
        states = engine.sample_initial(SAMPLED_INITIAL_STATES, np.random.default_rng(0))
    else:
        states = support[0]
    wanted = range(len(model.agents)) if agents is None else set(agents)
    return [
        _obs_support(engine, model, states, i) if i in wanted else np.zeros(a.n_obs, dtype=bool)
        for i, a in enumerate(model.agents)
    ]
