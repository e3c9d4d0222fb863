"""Exact values of all joint combinations of option trees, bottom-up over shared subtrees.

An agent executing a tree is in a *situation*: the tree whose root option is running, plus
the current observation when the option's action depends on it. Situations of one level are
sorted by the action they take, so every joint action is a rectangular block of the joint
situation grid and the expectation over next states is one matrix product per block.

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
from dataclasses import dataclass

import numpy as np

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
    """Memoised joint value blocks for tuples of levels (see module docstring)."""

    def __init__(
        self, agents: list[Agent], T: np.ndarray, O: np.ndarray, R: np.ndarray, discount: float
    ) -> None:
        self.agents = agents
        self.n = len(agents)
        self.S = R.shape[0]
        self.R = R
        self.gamma = discount
        # M[j, jo] = (S x S') matrix T[s, j, s'] * O[j, s', jo]
        self.M = np.einsum("sjt,jto->jost", T, O)
        self.n_obs = [a.n_obs for a in agents]
        self.n_act = [len(a.actions) for a in agents]
        self.memo: dict[tuple[tuple[int, ...], int], np.ndarray] = {}
        self._sits: dict[int, Situations] = {}
        self._tables: dict[int, AgentTables] = {}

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

    def values(self, levels: tuple[Level, ...], tau: int) -> np.ndarray:
        key = (tuple(lv.uid for lv in levels), tau)
        if key not in self.memo:
            self.memo[key] = self._compute(levels, tau)
        return self.memo[key]

    def _compute(self, levels: tuple[Level, ...], tau: int) -> np.ndarray:
        tabs = [self.tables(i, lv) for i, lv in enumerate(levels)]
        sizes = [len(t.sits) for t in tabs]
        V = np.zeros((*sizes, self.S))
        strides = [math.prod(self.n_act[i + 1 :]) for i in range(self.n)]
        for acts in itertools.product(*[range(a) for a in self.n_act]):
            block = tuple(slice(*tabs[i].sits.ranges[a]) for i, a in enumerate(acts))
            if any(b.stop <= b.start for b in block):
                continue
            j = sum(a * s for a, s in zip(acts, strides, strict=True))
            V[block] = self.R[:, j]
        if tau <= 1:
            return V
        outcomes = [[0, 1] if t.can_stay else [0] for t in tabs]  # 0: terminate, 1: stay
        nexts = {}
        for combo in itertools.product(*outcomes):
            nxt = tuple(lv if e == 1 else lv.below for lv, e in zip(levels, combo, strict=True))
            if any(lv is None for lv in nxt):
                continue
            nexts[combo] = self.values(nxt, tau - 1)  # type: ignore[arg-type]
        obs_strides = [math.prod(self.n_obs[i + 1 :]) for i in range(self.n)]
        joint_blocks = []
        for acts in itertools.product(*[range(a) for a in self.n_act]):
            block = tuple(slice(*tabs[i].sits.ranges[a]) for i, a in enumerate(acts))
            if all(b.stop > b.start for b in block):
                joint_blocks.append((sum(a * s for a, s in zip(acts, strides, strict=True)), block))
        big = math.prod(sizes) * self.S
        for obs in itertools.product(*[range(o) for o in self.n_obs]):
            jo = sum(o * s for o, s in zip(obs, obs_strides, strict=True))
            W: np.ndarray | None = None
            for combo, Vn in nexts.items():
                idx, probs = [], []
                for t, e, o in zip(tabs, combo, obs, strict=True):
                    succ = t.term_next[:, o] if e == 0 else t.stay_next[:, o]
                    p = t.term_p[:, o] if e == 0 else 1.0 - t.term_p[:, o]
                    p = np.where(succ >= 0, p, 0.0)
                    idx.append(np.where(succ >= 0, succ, 0))
                    probs.append(p)
                if not all(p.any() for p in probs):
                    continue
                ones = all(bool(np.all(p == 1.0)) for p in probs)
                if Vn.size * len(joint_blocks) < big:
                    # small successor block: multiply first, then gather per joint action
                    for j, block in joint_blocks:
                        G = Vn @ self.M[j, jo].T
                        sub = G[np.ix_(*[ix[b] for ix, b in zip(idx, block, strict=True)], np.arange(self.S))]
                        if not ones:
                            sub = sub * _outer([p[b] for p, b in zip(probs, block, strict=True)])[..., None]
                        V[block] += self.gamma * sub
                    continue
                gathered = Vn[np.ix_(*idx, np.arange(self.S))]
                if not ones:
                    gathered = gathered * _outer(probs)[..., None]
                W = gathered if W is None else W + gathered
            if W is None:
                continue
            for j, block in joint_blocks:
                V[block] += self.gamma * (W[block] @ self.M[j, jo].T)
        return V


def _outer(vectors: list[np.ndarray]) -> np.ndarray:
    out = vectors[0]
    for v in vectors[1:]:
        out = np.multiply.outer(out, v)
    return out
