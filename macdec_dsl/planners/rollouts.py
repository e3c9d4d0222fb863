"""Batched rollouts of option trees on the compiled model (the Monte Carlo planners' simulator).

Every row of a batch is one episode: a state, each agent's current observation and node.
Nodes of all of an agent's trees (the kept levels plus scratch nodes for the trees being
compared) live in one :class:`Nodes` table, so one engine call per step advances every row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..engine import Engine
from ..model import CompiledModel
from ..runtime import Runtime, runtime_of
from .trees import Level, TreeSpec


@dataclass
class Nodes:
    """All trees of one agent as one node table (kept levels plus scratch nodes)."""

    option: np.ndarray  # (N,)
    child: np.ndarray  # (N, n_obs) global node ids, -1 where none
    offsets: dict[int, int]  # level uid -> global id of its first tree

    @staticmethod
    def build(levels: list[Level], n_obs: int) -> Nodes:
        options, children, offsets = [], [], {}
        start = 0
        for lv in levels:
            offsets[lv.uid] = start
            base = offsets.get(lv.below.uid, 0) if lv.below is not None else 0
            options.append(lv.option)
            children.append(np.where(lv.child >= 0, lv.child + base, -1))
            start += len(lv)
        return Nodes(
            np.concatenate(options) if options else np.zeros(0, dtype=np.int64),
            np.concatenate(children) if children else np.zeros((0, n_obs), dtype=np.int64),
            offsets,
        )

    def extend(self, specs: list[TreeSpec], below: Level | None) -> tuple[Nodes, list[int]]:
        """Append scratch nodes for ``specs`` (children index ``below``); returns their ids."""
        base = self.offsets.get(below.uid, 0) if below is not None else 0
        n_obs = self.child.shape[1]
        opt = np.array([m for m, _ in specs], dtype=np.int64)
        ch = np.array([c for _, c in specs], dtype=np.int64).reshape(len(specs), n_obs)
        ch = np.where(ch >= 0, ch + base, -1)
        ids = list(range(len(self.option), len(self.option) + len(specs)))
        return Nodes(np.concatenate([self.option, opt]), np.concatenate([self.child, ch]), self.offsets), ids


@dataclass
class Rollouts:
    """The model's runtime and the discount the rollouts use."""

    runtime: Runtime
    gamma: float

    @staticmethod
    def of(model: CompiledModel) -> Rollouts:
        return Rollouts(runtime_of(model), model.discount)

    @property
    def model(self) -> CompiledModel:
        return self.runtime.model

    @property
    def engine(self) -> Engine:
        return self.runtime.engine

    def run(
        self,
        s: np.ndarray,
        obs: np.ndarray,
        node: np.ndarray,
        nodes: list[Nodes],
        steps: np.ndarray,
        rng: np.random.Generator,
        watch: int | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run rows until their steps are used up (or, with ``watch``, until agent ``watch``'s
        option terminates). Returns discounted reward per row and, with ``watch``, the
        termination snapshots (row, state, observations, nodes, elapsed steps). The inputs
        are not modified."""
        rt = self.runtime
        n_rows, n = s.shape[0], rt.n_agents
        total = np.zeros(n_rows)
        snaps: dict[str, list[np.ndarray]] = {"row": [], "s": [], "obs": [], "node": [], "elapsed": []}
        # The active rows only, compacted in ascending row order (so every draw is the one a
        # full-width loop would make): their original rows, states, observations, nodes,
        # elapsed and allowed steps.
        idx = np.flatnonzero(steps > 0)
        cs = _rows(np.asfortranarray(s), idx)
        cobs, cnode, left = obs[idx], node[idx], steps[idx]
        elapsed = np.zeros(idx.size, dtype=np.int64)
        while idx.size:
            option = np.stack([nodes[i].option[cnode[:, i]] for i in range(n)], axis=1)
            a = rt.actions(option, cobs)
            weight = self.gamma**elapsed
            elapsed += 1
            go = left > elapsed
            if not go.all():  # the rows whose steps are used up: their last reward, no step
                last = np.flatnonzero(~go)
                total[idx[last]] += weight[last] * rt.reward(_rows(cs, last), a[last])
                keep = np.flatnonzero(go)
                if keep.size == 0:
                    break
                idx, cs, cobs, cnode = idx[keep], _rows(cs, keep), cobs[keep], cnode[keep]
                left, elapsed, option, a = left[keep], elapsed[keep], option[keep], a[keep]
                weight = weight[keep]
            r, cs, cobs = rt.step(cs, a, rng, t=None)  # the reward with the step (one pass)
            assert r is not None
            total[idx] += weight * r
            terms = rt.ended(option, cobs, rng, "dense")
            ended = np.zeros(idx.size, dtype=bool)
            for i in range(n):
                term = terms[:, i]
                if i == watch:
                    ended = term
                    continue
                if term.any():
                    nxt = nodes[i].child[cnode[term, i], cobs[term, i]]
                    cnode[term, i] = np.where(nxt >= 0, nxt, cnode[term, i])
            if watch is not None and ended.any():
                snaps["row"].append(idx[ended])
                snaps["s"].append(np.ascontiguousarray(cs[ended]))
                snaps["obs"].append(cobs[ended].copy())
                snaps["node"].append(cnode[ended].copy())
                snaps["elapsed"].append(elapsed[ended].copy())
                keep = np.flatnonzero(~ended)
                idx, cs, cobs, cnode = idx[keep], _rows(cs, keep), cobs[keep], cnode[keep]
                left, elapsed = left[keep], elapsed[keep]
        out = {
            k: (
                np.concatenate(v)
                if v
                else np.zeros(
                    (0,) if k in ("row", "elapsed") else (0, s.shape[1] if k == "s" else n), dtype=np.int64
                )
            )
            for k, v in snaps.items()
        }
        return total, out


def _rows(s: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``s[rows]`` in Fortran order, gathered column by column (one copy, no re-layout)."""
    out = np.empty((rows.size, s.shape[1]), dtype=s.dtype, order="F")
    for j in range(s.shape[1]):
        np.take(s[:, j], rows, out=out[:, j])
    return out
