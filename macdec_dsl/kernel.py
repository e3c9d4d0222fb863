"""kernel: CompiledModel -> sparse P(s', o | s, a) and R(s, a), built within a memory budget.

The exact planners need, for every state s and joint action a, the joint distribution of the
next state s' and the joint observation o. Dense, that is a (A, O, S, S) product that no
user model of a few hundred states fits in (49 x 400 x 250 x 250 floats is 9 GiB); but it
is sparse: a few successors per (s, a), a few observations per (a, s'). The kernel stores
only the positive entries:

* entries are sorted by (joint action, state, joint observation, next state);
* the entries of (a, s) are ``start[a * S + s] : start[a * S + s + 1]``;
* ``state``, ``next_state``, ``obs`` (joint observation index, last agent fastest) and
  ``prob`` are parallel arrays over the entries.

Built in chunks with the engine's exact expansion (the simulator's semantics). Before any
allocation a lower bound (every (s, a) has at least one entry) is compared with the budget;
while building, the bytes held are counted, and :class:`~macdec_dsl.memory.OverBudget` is
raised as soon as they pass it, so the build never holds much more than the budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .engine import Expander
from .flat import all_joint_actions, all_states, state_index
from .memory import OverBudget
from .model import CompiledModel
from .runtime import runtime_of

CHUNK_ELEMENTS = 4_000_000  # float64 elements of one dense observation chunk
CHUNK_ROWS = 20_000  # (state, joint action) rows expanded at once
ENTRY_BYTES = 4 * 8  # next state, observation, probability, state
ROW_BYTES = 2 * 8  # start offset and reward per (s, a)


@dataclass(frozen=True)
class Kernel:
    n_states: int
    n_actions: int  # joint actions
    n_obs: tuple[int, ...]  # observation tuples per agent
    start: np.ndarray  # (A * S + 1,)
    state: np.ndarray  # (K,)
    next_state: np.ndarray  # (K,)
    obs: np.ndarray  # (K,) joint observation
    prob: np.ndarray  # (K,)
    R: np.ndarray  # (S, A)

    @property
    def entries(self) -> int:
        return int(self.prob.shape[0])

    @property
    def nbytes(self) -> int:
        arrays = (self.start, self.state, self.next_state, self.obs, self.prob, self.R)
        return sum(int(a.nbytes) for a in arrays)

    def agent_obs(self) -> np.ndarray:
        """(K, agents): each entry's observation tuple per agent (decoded once, then cached)."""
        cached = self.__dict__.get("_agent_obs")
        if cached is None:
            from .exact import decode_joint

            cached = decode_joint(self.obs, list(self.n_obs))
            object.__setattr__(self, "_agent_obs", cached)
        return cached

    def action_range(self, a: int) -> tuple[int, int]:
        """Entries of joint action ``a`` (all states), sorted by (state, observation, next state)."""
        return int(self.start[a * self.n_states]), int(self.start[(a + 1) * self.n_states])

    def rows(self, a: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Entry indices of the pairs (a[k], s[k]), concatenated in order, and the pair of each
        as a second array: ``(entries, pair)``."""
        key = np.asarray(a, dtype=np.int64) * self.n_states + np.asarray(s, dtype=np.int64)
        lo, hi = self.start[key], self.start[key + 1]
        counts = hi - lo
        pair = np.repeat(np.arange(key.shape[0]), counts)
        offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        return np.stack([lo[pair] + offsets, pair])


def lower_bound(model: CompiledModel) -> int:
    """Bytes the kernel needs at the very least: one entry per (state, joint action)."""
    return model.n_states * model.n_joint_actions * (ENTRY_BYTES + ROW_BYTES)


def build_kernel(model: CompiledModel, budget: int) -> Kernel:
    """The kernel of ``model``; raises OverBudget when it needs more than ``budget`` bytes."""
    what = "the exact transition-observation kernel"
    if lower_bound(model) > budget:
        raise OverBudget(what, lower_bound(model), budget)
    engine = runtime_of(model).engine
    S, A = model.n_states, model.n_joint_actions
    n_obs = tuple(engine.n_obs)
    states, actions = all_states(model), all_joint_actions(model)
    held = S * states.shape[1] * 8 + A * (S + 1) * 8 * 3
    # observations: for every (a, s') the positive joint observations, CSR over a * S + s'
    jo_total = math.prod(n_obs)
    chunk = max(1 << 14, min(CHUNK_ELEMENTS, budget // 64))  # temporaries: a small share of the budget
    per = max(1, chunk // max(jo_total, 1))
    o_count = np.zeros(A * S, dtype=np.int64)
    o_obs: list[np.ndarray] = []
    o_prob: list[np.ndarray] = []
    for lo in range(0, A * S, per):
        rows = np.arange(lo, min(lo + per, A * S))
        matrix = engine.observation_matrix(states[rows % S], actions[rows // S])
        r, o = np.nonzero(matrix > 0)
        o_count[rows] = np.bincount(r, minlength=rows.shape[0])
        o_obs.append(o.astype(np.int64))
        o_prob.append(matrix[r, o])
        held += r.shape[0] * 16
        if held > budget:
            raise OverBudget(what, held, budget)
    obs_of = np.concatenate(o_obs) if o_obs else np.zeros(0, dtype=np.int64)
    p_of = np.concatenate(o_prob) if o_prob else np.zeros(0)
    o_start = np.concatenate([[0], np.cumsum(o_count)])
    # transitions, joined with the observations of their (a, s')
    start = np.zeros(A * S + 1, dtype=np.int64)
    R = np.zeros((S, A))
    parts: list[tuple[np.ndarray, ...]] = []
    total = 0
    per = max(64, min(CHUNK_ROWS, chunk // 64))
    for lo in range(0, A * S, per):
        rows = np.arange(lo, min(lo + per, A * S))  # row = a * S + s
        s_rows, a_rows = states[rows % S], actions[rows // S]
        R[rows % S, rows // S] = engine.reward(s_rows, a_rows)
        parent, s_next, weight = engine.transition(s_rows, a_rows, Expander())
        nxt = state_index(model, s_next)
        key, inv = np.unique(parent * S + nxt, return_inverse=True)  # merge equal successors
        p_t = np.bincount(inv.ravel(), weights=weight, minlength=key.shape[0])
        row, nxt = rows[key // S], key % S
        ao = (row // S) * S + nxt
        counts = o_count[ao]
        k = np.repeat(np.arange(key.shape[0]), counts)
        offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        src = o_start[ao][k] + offsets
        e_row, e_next, e_obs, e_p = row[k], nxt[k], obs_of[src], p_t[k] * p_of[src]
        keep = e_p > 0
        e_row, e_next, e_obs, e_p = e_row[keep], e_next[keep], e_obs[keep], e_p[keep]
        order = np.lexsort((e_next, e_obs, e_row))
        e_row, e_next, e_obs, e_p = e_row[order], e_next[order], e_obs[order], e_p[order]
        np.add.at(start, e_row + 1, 1)
        parts.append((e_row % S, e_next, e_obs, e_p))
        total += e_p.shape[0]
        if held + total * ENTRY_BYTES > budget:
            raise OverBudget(what, held + total * ENTRY_BYTES, budget)
    start = np.cumsum(start)
    cat = [np.concatenate([p[j] for p in parts]) for j in range(4)] if parts else [np.zeros(0)] * 4
    return Kernel(
        n_states=S,
        n_actions=A,
        n_obs=n_obs,
        start=start,
        state=cat[0].astype(np.int64),
        next_state=cat[1].astype(np.int64),
        obs=cat[2].astype(np.int64),
        prob=cat[3].astype(float),
        R=R,
    )
