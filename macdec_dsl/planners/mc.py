"""Monte Carlo best responses for O-MBDP on models too large for flat tensors.

The same per-branch decomposition as the exact planner (ombdp.py), estimated by batched
rollouts over the compiled model:

1. *Root rollouts*: from rows drawn from the point, every legal root option m of agent i is
   run (all options in one batch) while the other agents follow their fixed trees; the
   reward until agent i's option terminates is the option's immediate value, and each
   termination is kept as a snapshot (state, observations, the others' nodes, time).
2. *Continuations*: every snapshot is continued once per kept child legal under the
   observation it ended with, all in one batch (the engine's per-call cost dominates at
   these sizes, so one call per step for every child is several times faster than one batch
   per child, even though children are then compared on independent futures).

Each terminal observation then takes the child with the best estimated continuation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..engine import Engine, Sampler
from ..model import CompiledModel
from .points import Point
from .trees import Level

TreeSpec = tuple[int, tuple[int, ...]]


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
    model: CompiledModel
    engine: Engine
    gamma: float
    acts: list[np.ndarray]
    stops: list[np.ndarray]

    @staticmethod
    def of(model: CompiledModel) -> Rollouts:
        acts = [
            np.array([o.action for o in a.options], dtype=np.int64).reshape(len(a.options), a.n_obs)
            for a in model.agents
        ]
        stops = [
            np.array([o.stop for o in a.options], dtype=float).reshape(len(a.options), a.n_obs)
            for a in model.agents
        ]
        return Rollouts(model, Engine(model), model.discount, acts, stops)

    def run(
        self,
        s: np.ndarray,
        obs: np.ndarray,
        node: np.ndarray,
        nodes: list[Nodes],
        steps: np.ndarray,
        rng: Any,
        watch: int | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run rows until their steps are used up (or, with ``watch``, until agent ``watch``'s
        option terminates). Returns discounted reward per row and, with ``watch``, the
        termination snapshots (row, state, observations, nodes, elapsed steps). The inputs
        are not modified."""
        n_rows, n = s.shape[0], len(self.model.agents)
        total = np.zeros(n_rows)
        snaps: dict[str, list[np.ndarray]] = {"row": [], "s": [], "obs": [], "node": [], "elapsed": []}
        sampler = Sampler(rng)
        # The active rows only, compacted in ascending row order (so every draw is the one a
        # full-width loop would make): their original rows, states, observations, nodes,
        # elapsed and allowed steps.
        idx = np.flatnonzero(steps > 0)
        cs = _rows(np.asfortranarray(s), idx)
        cobs, cnode, left = obs[idx], node[idx], steps[idx]
        elapsed = np.zeros(idx.size, dtype=np.int64)
        while idx.size:
            option = np.stack([nodes[i].option[cnode[:, i]] for i in range(n)], axis=1)
            a = np.stack([self.acts[i][option[:, i], cobs[:, i]] for i in range(n)], axis=1)
            total[idx] += self.gamma**elapsed * self.engine.reward(cs, a)
            elapsed += 1
            go = left > elapsed
            if not go.all():
                keep = np.flatnonzero(go)
                if keep.size == 0:
                    break
                idx, cs, cobs, cnode = idx[keep], _rows(cs, keep), cobs[keep], cnode[keep]
                left, elapsed, option, a = left[keep], elapsed[keep], option[keep], a[keep]
            _, cs, _ = self.engine.transition(cs, a, sampler)
            cobs = self.engine.sample_observations(cs, a, rng)
            u = rng.random((idx.size, n))
            ended = np.zeros(idx.size, dtype=bool)
            for i in range(n):
                term = u[:, i] < self.stops[i][option[:, i], cobs[:, i]]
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


MIN_GROUP_SAMPLES = 16  # rollouts per root option for an observation group of small weight
GROUP_BUDGET = 4  # a point's groups share samples x this many rollouts per root option


def best_response_mc(
    ctx: Any,
    i: int,
    fixed: list[dict[int, TreeSpec]],
    kept: list[Level],
    k: int,
    point: Point,
    first_level: bool,
    chains: list[list[Level]],
    samples: int,
) -> tuple[dict[int, TreeSpec], float]:
    """Monte Carlo best response of agent i at ``point`` with ``k`` steps to go.

    Every observation group of the point (one tree each) and every legal root option in it
    are rolled out in one batch, and all their continuations in a second one. A group's
    rollouts per option are its share of ``samples`` x GROUP_BUDGET (at least
    MIN_GROUP_SAMPLES), so points with many groups cost about as much as points with few."""
    from .ombdp import _groups, _legal, _tree_for

    model = ctx.model
    roll: Rollouts = ctx.rollouts
    n = len(model.agents)
    agent = model.agents[i]
    rng = ctx.rng
    base = [Nodes.build(chains[j], model.agents[j].n_obs) for j in range(n)]
    groups = _groups(point, i)
    budget = samples * min(len(groups), GROUP_BUDGET)
    # one pair per (group, legal root option); rows of the batch per pair
    pairs: list[tuple[int, int]] = []
    pair_rows: list[np.ndarray] = []
    for g, rows in groups.items():
        w = point.weight[rows]
        count = samples if len(groups) == 1 else max(MIN_GROUP_SAMPLES, round(budget * float(w.sum())))
        pick = rows[rng.choice(rows.size, size=count, p=w / w.sum())]
        for option in np.flatnonzero(_legal(ctx.inits[i], point, i, rows)):
            pairs.append((g, int(option)))
            pair_rows.append(pick)
    pick_all = np.concatenate(pair_rows)
    pair_of_row = np.repeat(np.arange(len(pairs)), [r.size for r in pair_rows])
    per_pair = np.array([r.size for r in pair_rows], dtype=float)
    # scratch nodes: this agent's bare root options, the others' fixed trees
    nodes = list(base)
    node0 = np.zeros((pick_all.size, n), dtype=np.int64)
    roots = sorted({m for _, m in pairs})
    nodes[i], ids = base[i].extend([(m, tuple([-1] * agent.n_obs)) for m in roots], None)
    node0[:, i] = np.array([ids[roots.index(pairs[p][1])] for p in pair_of_row], dtype=np.int64)
    picked, back = np.unique(pick_all, return_inverse=True)  # trees looked up per point row
    for j in range(n):
        if j == i:
            continue
        trees = [_tree_for(fixed[j], point, j, int(r)) for r in picked]
        specs = sorted(set(trees))
        nodes[j], ids = base[j].extend(specs, None if first_level else kept[j])
        where = {spec: ids[x] for x, spec in enumerate(specs)}
        node0[:, j] = np.array([where[t] for t in trees], dtype=np.int64)[back]
    s = point.states[pick_all]
    obs = point.obs[pick_all]
    steps = np.full(s.shape[0], k, dtype=np.int64)
    immediate, snap = roll.run(s, obs, node0, nodes, steps, rng, watch=i)
    score = np.bincount(pair_of_row, weights=immediate, minlength=len(pairs)) / per_pair
    children = np.full((len(pairs), agent.n_obs), -1, dtype=np.int64)
    if not first_level and snap["row"].size:
        p_of_snap = pair_of_row[snap["row"]]
        o_snap = snap["obs"][:, i]
        cand_ok = ctx.inits[i][kept[i].option][:, o_snap].T  # (snapshots, kept trees)
        value = np.zeros((len(pairs), agent.n_obs, len(kept[i])))
        seen = np.zeros((len(pairs), agent.n_obs, len(kept[i])), dtype=bool)
        # every (snapshot, legal child) pair continued in one batch: one engine call per
        # step for all children (the per-call cost dominates at these batch sizes)
        srow, c_of = np.nonzero(cand_ok)
        if srow.size:
            nd = snap["node"][srow].copy()
            nd[:, i] = base[i].offsets[kept[i].uid] + c_of
            cont, _ = roll.run(snap["s"][srow], snap["obs"][srow], nd, nodes, k - snap["elapsed"][srow], rng)
            cont = cont * roll.gamma ** snap["elapsed"][srow]
            np.add.at(value, (p_of_snap[srow], o_snap[srow], c_of), cont)
            seen[p_of_snap[srow], o_snap[srow], c_of] = True
        if seen.any():
            value = np.where(seen, value, -np.inf)
            best_c = np.argmax(value, axis=2)
            best_v = np.take_along_axis(value, best_c[:, :, None], axis=2)[:, :, 0]
            score = score + np.where(np.isfinite(best_v), best_v, 0.0).sum(axis=1) / per_pair
            children = np.where(np.isfinite(best_v), best_c, -1)
    choice: dict[int, TreeSpec] = {}
    total = 0.0
    for g, rows in groups.items():
        mine = [p for p, (gg, _) in enumerate(pairs) if gg == g]
        if not mine:
            continue
        best = int(max(mine, key=lambda p: (float(score[p]), -p)))
        m = int(pairs[best][1])
        child = np.full(agent.n_obs, -1, dtype=np.int64)
        if not first_level:
            for o in agent.options[m].terminal:
                c = int(children[best, o])
                child[o] = c if c >= 0 else _default_child(ctx, i, kept[i], m, int(o))
        choice[g] = (m, tuple(int(x) for x in child))
        total += float(score[best]) * float(point.weight[rows].sum())
    return choice, total


def _default_child(ctx: Any, i: int, kept: Level, m: int, o: int) -> int:
    """The child for a branch no rollout reached: the heuristic's next tree where the planner
    keeps one (staged mode), else the first legal kept tree."""
    table = ctx.model.agents[i].heuristic
    index = ctx.heur_index
    if table is not None and index:
        c = index[i].get(int(table[m + 1][o]), -1)
        if c >= 0 and ctx.inits[i][kept.option[c], o]:
            return int(c)
    ok = np.flatnonzero(ctx.inits[i][kept.option, o])
    return int(ok[0]) if ok.size else -1
