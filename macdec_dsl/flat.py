"""tensors: CompiledModel -> flat T, O, R, b0 (for exact planners on small models).

State index: mixed radix over the variables' stored values, last variable fastest. Joint
action index: last agent fastest. Joint observation index: last agent fastest, and within
an agent its observation tuple index (last variable fastest). Built with the same engine
as the simulator (exact expansion), so both share one semantics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .engine import Expander
from .errors import MacdecError
from .model import CompiledModel
from .runtime import runtime_of

DEFAULT_LIMIT = 2_000_000  # |S| * |A| rows expanded at once


@dataclass(frozen=True)
class FlatTensors:
    T: np.ndarray  # (S, JA, S')
    O: np.ndarray  # (JA, S', JO)
    R: np.ndarray  # (S, JA)
    b0: np.ndarray  # (S,)
    states: np.ndarray  # (S, V) stored values of each flat state


def all_states(model: CompiledModel) -> np.ndarray:
    sizes = [len(v.values) for v in model.variables]
    if not sizes:
        return np.zeros((1, 0), dtype=np.int64)
    grids = np.meshgrid(*[np.arange(n) for n in sizes], indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)


def all_joint_actions(model: CompiledModel) -> np.ndarray:
    sizes = [len(a.actions) for a in model.agents]
    grids = np.meshgrid(*[np.arange(n) for n in sizes], indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)


def state_index(model: CompiledModel, s: np.ndarray) -> np.ndarray:
    sizes = [len(v.values) for v in model.variables]
    idx = np.zeros(s.shape[0], dtype=np.int64)
    for k, n in enumerate(sizes):
        idx = idx * n + s[:, k]
    return idx


def flat_tensors(model: CompiledModel, limit: int = DEFAULT_LIMIT) -> FlatTensors:
    n_s, n_a = model.n_states, model.n_joint_actions
    if n_s * n_a > limit:
        raise MacdecError(
            f"the flat model is too large for tensors: {n_s:,} states x {n_a:,} joint actions "
            f"(limit {limit:,} pairs)"
        )
    engine = runtime_of(model).engine
    states = all_states(model)
    actions = all_joint_actions(model)
    s_rows = np.repeat(states, n_a, axis=0)
    a_rows = np.tile(actions, (n_s, 1))
    parent, s_next, weight = engine.transition(s_rows, a_rows, Expander())
    rows = np.zeros((n_s * n_a, n_s))
    np.add.at(rows, (parent, state_index(model, s_next)), weight)
    T = rows.reshape(n_s, n_a, n_s)
    R = engine.reward(s_rows, a_rows).reshape(n_s, n_a)
    o_s = np.tile(states, (n_a, 1))
    o_a = np.repeat(actions, n_s, axis=0)
    n_jo = math.prod(engine.n_obs)
    O = engine.observation_matrix(o_s, o_a).reshape(n_a, n_s, n_jo)  # (JA, S', JO)
    support = engine.initial_support()
    assert support is not None
    b0 = np.zeros(n_s)
    np.add.at(b0, state_index(model, support[0]), support[1])
    return FlatTensors(T=T, O=O, R=R, b0=b0, states=states)


def exact_feasible(model: CompiledModel) -> bool:
    """Whether exact evaluation of a policy is worth trying (|S| x |joint A| within the flat
    limit; it still falls back to Monte Carlo when the reachable rows pass its memory share)."""
    return model.n_states * model.n_joint_actions <= DEFAULT_LIMIT
