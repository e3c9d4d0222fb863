"""The Monte Carlo best response of O-MBDP and its staged mode (models too large for the kernel).

The same per-branch decomposition as the exact responses (respond_exact.py), estimated by
batched rollouts over the compiled model (rollouts.py):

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

import numpy as np

from .context import Choice, PlanContext, Query
from .joint import first_legal, flat_to_states, legal_options, point_groups, tree_for
from .rollouts import Nodes
from .trees import Level


@dataclass(frozen=True)
class MonteCarlo:
    """The Monte Carlo strategy with ``samples`` rollouts per root option (a BestResponse)."""

    samples: int

    def __call__(self, ctx: PlanContext, q: Query) -> tuple[Choice, float]:
        return best_response_mc(ctx, q, self.samples)


MIN_GROUP_SAMPLES = 16  # rollouts per root option for an observation group of small weight


GROUP_BUDGET = 4  # a point's groups share samples x this many rollouts per root option


def best_response_mc(ctx: PlanContext, q: Query, samples: int) -> tuple[Choice, float]:
    """Monte Carlo best response of agent q.i at ``q.point`` with ``q.k`` steps to go; the
    others follow their fixed trees, then the levels of ``ctx.chains``.

    Every observation group of the point (one tree each) and every legal root option in it
    are rolled out in one batch, and all their continuations in a second one. A group's
    rollouts per option are its share of ``samples`` x GROUP_BUDGET (at least
    MIN_GROUP_SAMPLES), so points with many groups cost about as much as points with few."""
    i, fixed, kept, k, point, first_level = q.i, q.fixed, q.kept, q.k, q.point, q.first_level
    if point.states.shape[1] == 0:  # an exact-mode point: its stored states, once
        point.states = flat_to_states(ctx.model, point)
    chains = ctx.chains
    model = ctx.model
    roll = ctx.simulator()
    n = len(model.agents)
    agent = model.agents[i]
    rng = ctx.rng
    base = [Nodes.build(chains[j], model.agents[j].n_obs) for j in range(n)]
    groups = point_groups(point, i)
    budget = samples * min(len(groups), GROUP_BUDGET)
    # one pair per (group, legal root option); rows of the batch per pair
    pairs: list[tuple[int, int]] = []
    pair_rows: list[np.ndarray] = []
    for g, rows in groups.items():
        w = point.weight[rows]
        count = samples if len(groups) == 1 else max(MIN_GROUP_SAMPLES, round(budget * float(w.sum())))
        pick = rows[rng.choice(rows.size, size=count, p=w / w.sum())]
        for option in np.flatnonzero(legal_options(ctx.inits[i], point, i, rows)):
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
        trees = [tree_for(fixed[j], point, j, int(r)) for r in picked]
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
    choice: Choice = {}
    total = 0.0
    by_group: dict[int, list[int]] = {}
    for p, (g, _) in enumerate(pairs):
        by_group.setdefault(g, []).append(p)
    defaults: dict[int, np.ndarray] = {}
    for g, rows in groups.items():
        mine = by_group.get(g)
        if not mine:
            continue
        best = int(max(mine, key=lambda p: (float(score[p]), -p)))
        m = int(pairs[best][1])
        child = np.full(agent.n_obs, -1, dtype=np.int64)
        if not first_level:
            if m not in defaults:
                defaults[m] = default_children(ctx, i, kept[i], m)
            term = np.asarray(agent.options[m].terminal, dtype=np.int64)
            reached = children[best, term]
            child[term] = np.where(reached >= 0, reached, defaults[m][term])
        choice[g] = (m, tuple(child.tolist()))
        total += float(score[best]) * float(point.weight[rows].sum())
    return choice, total


def default_children(ctx: PlanContext, i: int, kept: Level, m: int) -> np.ndarray:
    """Per observation o, the child after root option ``m`` for a branch no rollout reached:
    the heuristic's next tree where the planner keeps one (staged mode) and it may start
    under o, else the first kept tree that may, else -1."""
    legal = ctx.inits[i][kept.option]  # (kept trees, n_obs)
    out = first_legal(ctx.inits[i], kept)
    table = ctx.model.agents[i].heuristic
    index = ctx.heur_index
    if table is not None and index and index[i]:
        nxt = np.asarray(table[m + 1], dtype=np.int64)
        tree_of = np.full(max(index[i]) + 1, -1, dtype=np.int64)
        tree_of[list(index[i])] = list(index[i].values())
        c = np.where((nxt >= 0) & (nxt < tree_of.size), tree_of[np.clip(nxt, 0, tree_of.size - 1)], -1)
        ok = np.flatnonzero(c >= 0)
        ok = ok[legal[c[ok], ok]]
        out[ok] = c[ok]
    return out
