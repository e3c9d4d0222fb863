"""Exact values of all joint combinations of option trees, bottom-up over shared subtrees.

An agent executing a tree is in a *situation*: the tree whose root option is running, plus
the current observation when the option's action depends on it. Situations of one level are
sorted by the action they take, so every joint action is a rectangular block of the joint
situation grid; the expectation over next states and observations runs on the sparse kernel
(:mod:`macdec_dsl.kernel`) of that joint action.

``values(levels, tau)`` is V[sigma_1, ..., sigma_n, s]: the expected discounted reward of the
next ``tau`` steps when agent i is in situation sigma_i of its level ``levels[i]`` and the
state is s. It is computed from the blocks one step shorter (an agent whose option
terminates moves to a child situation one level down; one whose option continues stays) and
memoised, so the value of a joint subtree tuple is computed once and reused by every
combination that contains it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exact import decode_joint
from ..kernel import Kernel
from ..memory import OverBudget
from ..model import Agent
from .trees import Level

CHUNK_ELEMENTS = 8_000_000  # bound on temporaries, in float64 elements


@dataclass
class Situations:
    tree: np.ndarray  # (m,) tree index in the level
    obs: np.ndarray  # (m,) current observation, -1 when the action does not depend on it
    action: np.ndarray  # (m,) sorted ascending
    ranges: list[tuple[int, int]]  # per primitive action: [start, end) of its situations
    of: np.ndarray  # (trees, n_obs) situation of tree t entered/continuing under o (-1: none)

    def __len__(self) -> int:
        return int(self.tree.shape[0])


def situations(agent: Agent, level: Level) -> Situations:
    acts = np.array([o.action for o in agent.options], dtype=np.int64)
    init = np.array([o.init for o in agent.options], dtype=bool)
    stop = np.array([o.stop for o in agent.options], dtype=float)
    rows: list[tuple[int, int, int]] = []  # (action, tree, obs)
    for t in range(len(level)):
        m = int(level.option[t])
        running = np.flatnonzero(init[m] | (stop[m] < 1))
        actions = acts[m, running]
        if running.size and np.all(actions == actions[0]):
            rows.append((int(actions[0]), t, -1))
        else:
            rows.extend((int(acts[m, o]), t, int(o)) for o in running)
    rows.sort()
    arr = np.array(rows, dtype=np.int64).reshape(-1, 3)
    of = np.full((len(level), agent.n_obs), -1, dtype=np.int64)
    for k, (_, t, o) in enumerate(rows):
        if o < 0:
            of[t, :] = k
        else:
            of[t, o] = k
    ranges = []
    for a in range(len(agent.actions)):
        lo = int(np.searchsorted(arr[:, 0], a, side="left"))
        hi = int(np.searchsorted(arr[:, 0], a, side="right"))
        ranges.append((lo, hi))
    return Situations(arr[:, 1].copy(), arr[:, 2].copy(), arr[:, 0].copy(), ranges, of)


@dataclass
class AgentTables:
    """Successor tables of one agent's situations at one level (towards the level below)."""

    sits: Situations
    term_p: np.ndarray  # (m, n_obs) probability the root option terminates after o'
    term_next: np.ndarray  # (m, n_obs) situation of the child (level - 1), -1 if none
    stay_next: np.ndarray  # (m, n_obs) situation of the same tree under o', -1 if none
    can_stay: bool


def agent_tables(agent: Agent, level: Level, sits: Situations, below: Situations | None) -> AgentTables:
    stop = np.array([o.stop for o in agent.options], dtype=float)
    opt = level.option[sits.tree]
    term_p = stop[opt]  # (m, n_obs)
    n_obs = agent.n_obs
    if below is None:
        term_next = np.full((len(sits), n_obs), -1, dtype=np.int64)
    else:
        child = level.child[sits.tree]  # (m, n_obs)
        safe = np.where(child >= 0, child, 0)
        term_next = np.where(child >= 0, below.of[safe, np.arange(n_obs)[None, :]], -1)
    stay_next = sits.of[sits.tree]  # (m, n_obs)
    stay_next = np.where(term_p < 1, stay_next, -1)
    return AgentTables(sits, term_p, term_next, stay_next, bool((term_p < 1).any()))


class BlockValues:
    """Memoised joint value blocks for tuples of levels (see module docstring).

    The expectation over (next state, joint observation) runs on the sparse kernel: per joint
    action, the kernel's entries are grouped by (state, joint observation); the successor
    block is first contracted with each group's next-state probabilities (a sparse product,
    ``H[g, child situations]``), then gathered at every situation's successors. Work and
    memory grow with the kernel's entries, never with |S|^2 x |O|. Blocks are refused with
    :class:`~macdec_dsl.memory.OverBudget` when the memo would pass ``budget`` bytes."""

    def __init__(
        self, agents: list[Agent], kernel: Kernel, discount: float, budget: int | None = None
    ) -> None:
        self.agents = agents
        self.n = len(agents)
        self.kernel = kernel
        self.S = kernel.n_states
        self.R = kernel.R
        self.gamma = discount
        self.budget = budget
        self.n_obs = [a.n_obs for a in agents]
        self.n_act = [len(a.actions) for a in agents]
        self.memo: dict[tuple[tuple[int, ...], int], np.ndarray] = {}
        self._sits: dict[int, Situations] = {}
        self._tables: dict[int, AgentTables] = {}
        self._groups: dict[int, _ActionGroups] = {}
        self.check: Callable[[], None] | None = None  # called between joint-action blocks; may raise

    def sits(self, i: int, level: Level) -> Situations:
        if level.uid not in self._sits:
            self._sits[level.uid] = situations(self.agents[i], level)
        return self._sits[level.uid]

    def tables(self, i: int, level: Level) -> AgentTables:
        if level.uid not in self._tables:
            below = self.sits(i, level.below) if level.below is not None else None
            self._tables[level.uid] = agent_tables(self.agents[i], level, self.sits(i, level), below)
        return self._tables[level.uid]

    def forget(self, uids: set[int]) -> None:
        """Drop everything computed for levels with these uids."""
        for uid in uids:
            self._sits.pop(uid, None)
            self._tables.pop(uid, None)
        self.memo = {key: v for key, v in self.memo.items() if not uids & set(key[0])}

    def block_bytes(self, levels: tuple[Level, ...]) -> int:
        """Bytes of one value block of these levels."""
        return math.prod(len(self.sits(i, lv)) for i, lv in enumerate(levels)) * self.S * 8

    def held_bytes(self) -> int:
        return sum(int(v.nbytes) for v in self.memo.values())

    def values(self, levels: tuple[Level, ...], tau: int) -> np.ndarray:
        key = (tuple(lv.uid for lv in levels), tau)
        if key not in self.memo:
            if self.budget is not None:
                need = self.held_bytes() + self.kernel.nbytes + 2 * self.block_bytes(levels)
                if need > self.budget:
                    sizes = " x ".join(f"{len(self.sits(i, lv)):,}" for i, lv in enumerate(levels))
                    raise OverBudget(
                        f"a value block of {sizes} situations x {self.S:,} states", need, self.budget
                    )
            self.memo[key] = self._compute(levels, tau)
        return self.memo[key]

    def _groups_of(self, j: int) -> _ActionGroups:
        if j not in self._groups:
            self._groups[j] = _ActionGroups.of(self.kernel, j)
        return self._groups[j]

    def _compute(self, levels: tuple[Level, ...], tau: int) -> np.ndarray:
        tabs = [self.tables(i, lv) for i, lv in enumerate(levels)]
        sizes = [len(t.sits) for t in tabs]
        V = np.zeros((*sizes, self.S))
        strides = [math.prod(self.n_act[i + 1 :]) for i in range(self.n)]
        joint_blocks = []
        for acts in itertools.product(*[range(a) for a in self.n_act]):
            block = tuple(slice(*tabs[i].sits.ranges[a]) for i, a in enumerate(acts))
            if all(b.stop > b.start for b in block):
                j = sum(a * s for a, s in zip(acts, strides, strict=True))
                joint_blocks.append((j, block))
                V[block] = self.R[:, j]
        if tau <= 1:
            return V
        outcomes = [[0, 1] if t.can_stay else [0] for t in tabs]  # 0: terminate, 1: stay
        nexts = {}
        for combo in itertools.product(*outcomes):
            nxt = tuple(lv if e == 1 else lv.below for lv, e in zip(levels, combo, strict=True))
            if any(lv is None for lv in nxt):
                continue
            Vn = self.values(nxt, tau - 1)  # type: ignore[arg-type]
            # (S', child situations), C-ordered once: the sparse products below need it so
            flat = np.ascontiguousarray(Vn.reshape(Vn.size // self.S, self.S).T)
            nexts[combo] = (Vn.shape[:-1], flat)
        for j, block in joint_blocks:
            if self.check is not None:
                self.check()
            groups = self._groups_of(j)
            if groups.size == 0:
                continue
            x = math.prod(b.stop - b.start for b in block)
            for combo, (child_shape, flat_next) in nexts.items():
                succ = [t.term_next if e == 0 else t.stay_next for t, e in zip(tabs, combo, strict=True)]
                prob = [t.term_p if e == 0 else 1.0 - t.term_p for t, e in zip(tabs, combo, strict=True)]
                succ = [sc[b] for sc, b in zip(succ, block, strict=True)]
                prob = [np.where(sc >= 0, p[b], 0.0) for sc, p, b in zip(succ, prob, block, strict=True)]
                if not all(p.any() for p in prob):
                    continue
                ones = all(bool(np.all(p == 1.0)) for p in prob)
                y = flat_next.shape[1]
                step = max(1, CHUNK_ELEMENTS // max(x, y, 1))
                for g0 in range(0, groups.size, step):
                    g1 = min(g0 + step, groups.size)
                    H = np.asarray(groups.P[g0:g1] @ flat_next)  # (groups, child situations)
                    H = H.reshape(g1 - g0, *child_shape)
                    obs = groups.obs[g0:g1]
                    shape = [1] * self.n + [g1 - g0]
                    index: list[np.ndarray] = [np.arange(g1 - g0).reshape(shape)]
                    weight: np.ndarray | None = None
                    for i in range(self.n):
                        cut = [1] * self.n + [g1 - g0]
                        cut[i] = succ[i].shape[0]
                        index.append(np.maximum(succ[i][:, obs[:, i]], 0).reshape(cut))
                        if not ones:
                            w = prob[i][:, obs[:, i]].reshape(cut)
                            weight = w if weight is None else weight * w
                    gathered = H[tuple(index)]
                    if weight is not None:
                        gathered = gathered * weight
                    seg, s_ids = groups.segments(g0, g1)
                    where: tuple[Any, ...] = (*block, s_ids)
                    V[where] += self.gamma * np.add.reduceat(gathered, seg, axis=-1)
        return V


@dataclass
class _ActionGroups:
    """The kernel's entries of one joint action grouped by (state, joint observation): ``P`` is
    the sparse (groups x S') matrix of next-state probabilities, ``state`` and ``obs`` (per
    agent) name each group; groups are sorted by state."""

    P: Any
    state: np.ndarray
    obs: np.ndarray

    @property
    def size(self) -> int:
        return int(self.state.shape[0])

    @staticmethod
    def of(kernel: Kernel, j: int) -> _ActionGroups:
        from scipy.sparse import csr_matrix

        lo, hi = kernel.action_range(j)
        jo_total = math.prod(kernel.n_obs)
        key = kernel.state[lo:hi] * jo_total + kernel.obs[lo:hi]
        cuts = np.flatnonzero(np.diff(key)) + 1
        firsts = np.concatenate([[0], cuts]).astype(np.int64) if hi > lo else np.zeros(0, dtype=np.int64)
        indptr = np.concatenate([firsts, [hi - lo]]).astype(np.int64)
        P = csr_matrix(
            (kernel.prob[lo:hi], kernel.next_state[lo:hi], indptr), shape=(firsts.shape[0], kernel.n_states)
        )
        state = kernel.state[lo:hi][firsts]
        obs = decode_joint(kernel.obs[lo:hi][firsts], list(kernel.n_obs))
        return _ActionGroups(P, state, obs)

    def segments(self, g0: int, g1: int) -> tuple[np.ndarray, np.ndarray]:
        """Within groups g0..g1: where each state's run starts (local) and the states."""
        st = self.state[g0:g1]
        seg = np.concatenate([[0], np.flatnonzero(np.diff(st)) + 1]).astype(np.int64)
        return seg, st[seg]
