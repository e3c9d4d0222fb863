"""Exact best responses of O-MBDP on the sparse kernel (ombdp.py's module docstring).

* :func:`respond_sync`: every option lasts one step. Given the others' trees, an agent's
  value is separable in its children: once its root option terminates under observation o it
  follows child c(o), and those events are disjoint, so each branch is maximised on its own.
* :func:`respond_enumerated`: options may last several steps. The agent's candidate trees
  (every option x a kept tree per terminal observation) are enumerated and valued exactly
  against the others' fixed trees by the value blocks (blocks.py).

Both return the agent's choice and the joint value at the point; ties go to the lowest
option / child index.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import MacdecError
from ..kernel import Kernel
from .context import Choice, PlanContext, Query
from .joint import legal_options, level_from_specs, point_groups, tree_for, trees_per_row
from .trees import Level, backup, backup_count, leaves


def respond_sync(ctx: PlanContext, q: Query) -> tuple[Choice, float]:
    """Exact best response when every option lasts one step (see module docstring).

    For each legal option m and observation o, Q[m, o, sigma] is the expected value of
    continuing in situation sigma of the kept level below, summed over the kernel's entries
    (s', joint observation) of every point row's (state, joint action); each branch takes its
    best legal child independently."""
    i, fixed, kept, k, point, first_level = q.i, q.fixed, q.kept, q.k, q.point, q.first_level
    model, blocks = ctx.model, ctx.exact
    kernel: Kernel = blocks.kernel
    n = len(model.agents)
    agent = model.agents[i]
    n_act = [len(a.actions) for a in model.agents]
    n_obs = [a.n_obs for a in model.agents]
    a_strides = np.array([int(np.prod(n_act[j + 1 :])) for j in range(n)], dtype=np.int64)
    others = [j for j in range(n) if j != i]
    assert point.flat is not None
    n_opt = len(agent.options)
    terminal = np.zeros((n_opt, agent.n_obs), dtype=bool)
    for m, opt in enumerate(agent.options):
        terminal[m, opt.terminal] = True
    if not first_level:
        key = (i, k, tuple(lv.uid for lv in kept))
        if key not in ctx.cache:
            V = blocks.values(tuple(kept), k - 1)
            sits = [blocks.sits(j, kept[j]) for j in range(n)]
            legal_child = ctx.inits[i][kept[i].option].T  # (obs, kept trees)
            child_sit = np.where(legal_child, sits[i].of.T, -1)  # (obs, kept trees)
            ctx.cache.clear()
            ctx.cache[key] = (np.ascontiguousarray(np.moveaxis(V, i, -1)), sits, child_sit)
        Vm, sits, child_sit = ctx.cache[key]  # Vm: (..others' situations.., s', own situations)
    # Every (group, legal option) pair of the point at once: pair p runs option pair_opt[p]
    # at the rows of group pair_group[p]; "pair rows" are the (pair, point row) combinations.
    groups = list(point_groups(point, i).items())
    every = np.arange(point.obs.shape[0])
    children: dict[int, np.ndarray] = {}
    ja_other = np.zeros(every.size, dtype=np.int64)
    for j in others:  # the others' trees per row: option (rows,), children (rows, n_obs_j)
        root_j, children[j] = trees_per_row(fixed[j], point, j, every)
        ja_other += ctx.acts[j][root_j, point.obs[:, j]] * a_strides[j]
    legal = [np.flatnonzero(legal_options(ctx.inits[i], point, i, rows)) for _, rows in groups]
    pair_opt = np.concatenate([opts for opts in legal]).astype(np.int64)
    pair_group = np.repeat(np.arange(len(groups)), [opts.size for opts in legal])
    n_pairs = pair_opt.size
    prr = np.concatenate([np.tile(rows, opts.size) for (_, rows), opts in zip(groups, legal, strict=True)])
    prp = np.repeat(np.arange(n_pairs), [groups[gi][1].size for gi in pair_group]).astype(np.int64)
    ja = ctx.acts[i][pair_opt[prp], point.obs[prr, i]] * a_strides[i] + ja_other[prr]
    w, s_rows = point.weight[prr], point.flat[prr]
    score = np.bincount(prp, weights=kernel.R[s_rows, ja] * w, minlength=n_pairs)
    child = np.full((n_pairs, agent.n_obs), -1, dtype=np.int64)
    if not first_level and n_pairs:
        Q = _continuations(kernel, Vm, sits, children, others, i, n_obs, (ja, s_rows, w, prp, prr), n_pairs)
        Q = Q.reshape(n_pairs, agent.n_obs, -1)  # (pairs, o, own situations)
        G = np.where(
            child_sit[None, :, :] >= 0,
            np.take_along_axis(Q, np.maximum(child_sit, 0)[None, :, :].repeat(n_pairs, 0), axis=2),
            -np.inf,
        )  # (pairs, o, kept trees)
        best_child = np.argmax(G, axis=2)
        best_value = np.take_along_axis(G, best_child[:, :, None], axis=2)[:, :, 0]
        term = terminal[pair_opt]
        score = score + blocks.gamma * np.where(term, best_value, 0.0).sum(axis=1)
        child = np.where(term, best_child, -1)
    choice: Choice = {}
    total = 0.0
    start = 0
    for (g, _), opts in zip(groups, legal, strict=True):
        if not opts.size:  # nothing legal: as the per-group argmax over -inf did
            choice[g] = (0, tuple([-1] * agent.n_obs))
            total += -np.inf
            continue
        best = start + int(np.argmax(score[start : start + opts.size]))  # ties: the lowest option
        choice[g] = (int(pair_opt[best]), tuple(int(c) for c in child[best]))
        total += float(score[best])
        start += opts.size
    return choice, total


def _continuations(
    kernel: Kernel,
    Vm: np.ndarray,
    sits: list[Any],
    children: dict[int, np.ndarray],
    others: list[int],
    i: int,
    n_obs: list[int],
    pair_rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    n_pairs: int,
) -> np.ndarray:
    """Q[(pair, o), sigma] = sum over the pair's rows r and the kernel entries (s', jo) of
    (s_r, a_r) of w_r P(s', jo) V[others' child situations under their part of jo, sigma, s'],
    where agent i observes o (its part of jo). ``pair_rows`` = (joint action, state, weight,
    pair, point row) per pair row; chunked over them."""
    from scipy.sparse import csr_matrix

    pair_a, pair_s, pair_w, pair_of, row_of = pair_rows
    X = Vm.shape[-1]
    obs_of = kernel.agent_obs()
    Q = np.zeros((n_pairs * n_obs[i], X))
    lo_e = kernel.start[pair_a * kernel.n_states + pair_s]
    mean = float((kernel.start[pair_a * kernel.n_states + pair_s + 1] - lo_e).mean()) if pair_a.size else 0.0
    per = max(1, int(CHUNK_ENTRIES // max(1.0, X * max(1.0, mean))))
    for lo in range(0, pair_a.shape[0], per):
        ent, at = kernel.rows(pair_a[lo : lo + per], pair_s[lo : lo + per])
        if not ent.size:
            continue
        at = at + lo
        r = row_of[at]
        o_all = obs_of[ent]
        index: list[Any] = []
        for j in others:
            cj = children[j][r, o_all[:, j]]
            sit = sits[j].of[np.maximum(cj, 0), o_all[:, j]]
            index.append(np.where(cj >= 0, sit, 0))
        vals = Vm[(*index, kernel.next_state[ent])]  # (entries, own situations)
        weight = kernel.prob[ent] * pair_w[at]
        key = pair_of[at] * n_obs[i] + o_all[:, i]
        if X <= DENSE_SITUATIONS:  # one bincount over (key, situation) cells: no sparse matrix set-up
            cell = (key[:, None] * X + np.arange(X)[None, :]).ravel()
            Q += np.bincount(cell, weights=(weight[:, None] * vals).ravel(), minlength=Q.size).reshape(
                Q.shape
            )
        else:
            Q += csr_matrix((weight, (key, np.arange(ent.size))), shape=(Q.shape[0], ent.size)) @ vals
    return Q


CHUNK_ENTRIES = 4_000_000


DENSE_SITUATIONS = 64  # up to this many own situations, Q is summed by one bincount


def respond_enumerated(ctx: PlanContext, q: Query) -> tuple[Choice, float]:
    """Best response by enumerating this agent's candidates (options may last several steps)."""
    i, fixed, kept, k, point, first_level = q.i, q.fixed, q.kept, q.k, q.point, q.first_level
    model, blocks = ctx.model, ctx.exact
    n = len(model.agents)
    agent = model.agents[i]
    if first_level:
        cand = leaves(agent)
    else:
        count = backup_count(agent, kept[i])
        if count > ctx.settings.candidate_limit:
            raise MacdecError(
                f"O-MBDP would enumerate {count:,} candidate trees for agent {agent.name} "
                f"(limit {ctx.settings.candidate_limit:,}); lower --max-trees"
            )
        cand = backup(agent, kept[i], ctx.settings.candidate_limit)
    levels: list[Level] = []
    maps: list[dict[int, int]] = []
    for j in range(n):
        if j == i:
            levels.append(cand)
            maps.append({})
            continue
        specs = sorted(set(fixed[j].values()))
        levels.append(level_from_specs(model.agents[j], specs, None if first_level else kept[j]))
        maps.append(
            {int(o): specs.index(tree_for(fixed[j], point, j, r)) for r, o in enumerate(point.obs[:, j])}
        )
    V = blocks.values(tuple(levels), k)
    sit = [blocks.sits(j, levels[j]) for j in range(n)]
    assert point.flat is not None
    choice: Choice = {}
    total = 0.0
    for g, rows in point_groups(point, i).items():
        legal = legal_options(ctx.inits[i], point, i, rows)[cand.option]
        for r in rows:
            legal &= sit[i].of[:, point.obs[r, i]] >= 0
        scores = np.zeros(len(cand))
        for r in rows:
            idx: list[Any] = []
            for j in range(n):
                if j == i:
                    idx.append(np.where(legal, sit[i].of[:, point.obs[r, i]], 0))
                else:
                    oj = int(point.obs[r, j])
                    idx.append(np.full(len(cand), sit[j].of[maps[j][oj], oj]))
            idx.append(np.full(len(cand), point.flat[r]))
            scores += point.weight[r] * V[tuple(idx)]
        scores = np.where(legal, scores, -np.inf)
        if not len(cand):  # no candidate at all: as the argmax over -inf of a legal-less group
            choice[g] = (0, tuple([-1] * agent.n_obs))
            total += -np.inf
            continue
        pick = int(np.argmax(scores))
        choice[g] = (int(cand.option[pick]), tuple(int(c) for c in cand.child[pick]))
        total += float(scores[pick])
    blocks.forget({lv.uid for lv in levels})  # built for this response only
    return choice, total
