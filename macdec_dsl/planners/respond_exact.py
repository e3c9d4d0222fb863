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
    choice: Choice = {}
    total = 0.0
    for g, rows in point_groups(point, i).items():
        w = point.weight[rows]
        s_rows = point.flat[rows]
        opts = np.flatnonzero(legal_options(ctx.inits[i], point, i, rows))
        roots, children = {}, {}
        for j in others:  # the others' trees per row: option (rows,), children (rows, n_obs_j)
            roots[j], children[j] = trees_per_row(fixed[j], point, j, rows)
        ja_other = np.zeros(rows.size, dtype=np.int64)
        for j in others:
            ja_other += ctx.acts[j][roots[j], point.obs[rows, j]] * a_strides[j]
        ja = ctx.acts[i][opts][:, point.obs[rows, i]] * a_strides[i] + ja_other[None, :]  # (legal, rows)
        score = np.full(n_opt, -np.inf)
        score[opts] = (kernel.R[s_rows[None, :], ja] * w[None, :]).sum(axis=1)
        child = np.full((n_opt, agent.n_obs), -1, dtype=np.int64)
        if not first_level and opts.size:
            Q = _continuations(kernel, Vm, sits, children, others, i, n_obs, ja, s_rows, w)
            Q = Q.reshape(opts.size, agent.n_obs, -1)  # (legal options, o, own situations)
            G = np.where(
                child_sit[None, :, :] >= 0,
                np.take_along_axis(Q, np.maximum(child_sit, 0)[None, :, :].repeat(opts.size, 0), axis=2),
                -np.inf,
            )  # (legal options, o, kept trees)
            best_child = np.argmax(G, axis=2)
            best_value = np.take_along_axis(G, best_child[:, :, None], axis=2)[:, :, 0]
            cont = np.where(terminal[opts], best_value, 0.0).sum(axis=1)
            score[opts] = score[opts] + blocks.gamma * cont
            child[opts] = np.where(terminal[opts], best_child, -1)
        m = int(np.argmax(score))
        choice[g] = (m, tuple(int(c) for c in child[m]))
        total += float(score[m])
    return choice, total


def _continuations(
    kernel: Kernel,
    Vm: np.ndarray,
    sits: list[Any],
    children: dict[int, np.ndarray],
    others: list[int],
    i: int,
    n_obs: list[int],
    ja: np.ndarray,
    s_rows: np.ndarray,
    w: np.ndarray,
) -> np.ndarray:
    """Q[(option, o), sigma] = sum over rows r and kernel entries (s', jo) of (s_r, ja[option, r])
    of w_r P(s', jo) V[others' child situations under their part of jo, sigma, s'], where agent
    i observes o (its part of jo). Chunked over (option, row) pairs."""
    from scipy.sparse import csr_matrix

    n_rows = ja.shape[1]
    X = Vm.shape[-1]
    obs_of = kernel.agent_obs()
    Q = np.zeros((ja.shape[0] * n_obs[i], X))
    pair_a, pair_s = ja.ravel(), np.tile(s_rows, ja.shape[0])
    lo_e = kernel.start[pair_a * kernel.n_states + pair_s]
    mean = float((kernel.start[pair_a * kernel.n_states + pair_s + 1] - lo_e).mean())
    per = max(1, int(CHUNK_ENTRIES // max(1.0, X * max(1.0, mean))))
    for lo in range(0, pair_a.shape[0], per):
        ent, pair = kernel.rows(pair_a[lo : lo + per], pair_s[lo : lo + per])
        if not ent.size:
            continue
        pair = pair + lo
        opt, r = pair // n_rows, pair % n_rows
        o_all = obs_of[ent]
        index: list[Any] = []
        for j in others:
            cj = children[j][r, o_all[:, j]]
            sit = sits[j].of[np.maximum(cj, 0), o_all[:, j]]
            index.append(np.where(cj >= 0, sit, 0))
        vals = Vm[(*index, kernel.next_state[ent])]  # (entries, own situations)
        weight = kernel.prob[ent] * w[r]
        key = opt * n_obs[i] + o_all[:, i]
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
        pick = int(np.argmax(scores))
        choice[g] = (int(cand.option[pick]), tuple(int(c) for c in cand.child[pick]))
        total += float(scores[pick])
    blocks.forget({lv.uid for j, lv in enumerate(levels) if j != i})
    return choice, total
