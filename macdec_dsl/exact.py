"""evaluate (exact): the value of a joint policy by forward propagation, for small models.

The distribution over (state, each agent's node, each agent's current observation) is pushed
step by step to the horizon; identical rows are merged after each step, so the work is
bounded by the number of reachable such tuples. The returned value is exact up to floating
point: E[sum_{t<h} gamma^t R(s_t, a_t)].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .engine import Engine, Expander
from .errors import MacdecError
from .model import CompiledModel
from .overflow import check_step_rewards, check_value
from .policy import Controller, Policy, controllers
from .runtime import decode_joint, runtime_of

__all__ = ["ExactResult", "decode_joint", "evaluate_exact", "option_actions", "option_stops"]

DEFAULT_MAX_ROWS = 5_000_000
OBS_CHUNK = 4_000_000  # dense observation probabilities computed at once
TRANSITION_CHUNK = 200_000  # rows expanded at once
EXPANSION = 2  # rows an expansion may hold before merging, per row allowed after it
DEFAULT_MAX_WORK = 2_000_000  # work of a whole evaluation (bounds its time): rows expanded + STEP_WORK a step
STEP_WORK = 250  # a step's fixed cost (its numpy calls, 1-5 ms: about as long as expanding 250 rows)


@dataclass(frozen=True)
class ExactResult:
    value: float
    reach: list[dict[int, float]]  # per agent: expected number of entries of each node (a tree: probability)
    rows: int  # largest number of distinct (state, nodes, observations) tuples reached


def option_actions(model: CompiledModel) -> list[np.ndarray]:
    """Per agent (options, n_obs): the primitive action of option m under observation o (the
    runtime's table; read only)."""
    return runtime_of(model).acts


def option_stops(model: CompiledModel) -> list[np.ndarray]:
    """Per agent (options, n_obs): the termination probability of option m after observation o
    (the runtime's table; read only)."""
    return runtime_of(model).stops


def evaluate_exact(
    model: CompiledModel,
    policy: Policy | list[Controller],
    horizon: int | None = None,
    discount: float | None = None,
    max_rows: int = DEFAULT_MAX_ROWS,
    max_work: int = DEFAULT_MAX_WORK,
) -> ExactResult:
    """The exact value of ``policy`` and how often its nodes are entered.

    Raises MacdecError (the caller estimates by Monte Carlo instead) when the distinct
    (state, nodes, observations) rows of a step pass ``max_rows``, an expansion within a
    step passes twice that, or the work over all steps passes ``max_work``: each row expanded
    counts 1 and each step :data:`STEP_WORK` (refused at once when the steps alone pass it).
    Raises :class:`~macdec_dsl.overflow.ValueOverflow` for a reward or value beyond the float
    range."""
    ctrls = controllers(policy, model) if isinstance(policy, Policy) else policy
    h = model.horizon if horizon is None else horizon
    if (h - 1) * STEP_WORK > max_work:
        raise _over_budget(max_work, h)
    gamma = model.discount if discount is None else discount
    rt = runtime_of(model)
    engine = rt.engine
    support = engine.initial_support(limit=max_rows)
    if support is None:
        raise MacdecError("the initial distribution is too large for exact evaluation; use Monte Carlo")
    s, p = support
    n_agents = len(model.agents)
    acts, stops = rt.acts, rt.stops
    none = np.full((s.shape[0], n_agents), -1, dtype=np.int64)
    o_mat = engine.observation_matrix(s, none, initial=True)
    parent, jo = np.nonzero(o_mat > 0)
    s, p = s[parent], p[parent] * o_mat[parent, jo]
    obs = rt.decode_joint(jo)
    nodes = np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1) if n_agents else none
    if (nodes < 0).any():
        i = int(np.flatnonzero((nodes < 0).any(axis=0))[0])
        raise MacdecError(
            f"the policy of agent {model.agents[i].name} has no first node for an initial observation"
        )
    reach: list[dict[int, float]] = [{} for _ in range(n_agents)]
    _record(reach, nodes, p, np.ones_like(nodes, dtype=bool))
    sizes = [len(v.values) for v in model.variables]
    act_sizes = [len(ag.actions) for ag in model.agents]
    node_sizes = [int(c.option.shape[0]) for c in ctrls]
    value, biggest, work = 0.0, s.shape[0], 0
    for t in range(h):
        a = np.stack([acts[i][ctrls[i].option[nodes[:, i]], obs[:, i]] for i in range(n_agents)], axis=1)
        if (a < 0).any():
            i = int(np.flatnonzero((a < 0).any(axis=0))[0])
            raise MacdecError(f"an option of agent {model.agents[i].name} has no action at t={t}")
        r = engine.reward(s, a)
        check_step_rewards(model, s, a, r, t)
        value += gamma**t * float(np.dot(p, r))
        if t == h - 1:
            break
        work += s.shape[0] + STEP_WORK
        if work > max_work:
            raise _over_budget(max_work)
        parent, s, w = _transition(engine, s, a, EXPANSION * max_rows)
        nodes, p, a = nodes[parent], p[parent] * w, a[parent]
        # equal (s', a, nodes) rows observe alike: merge them, then observe each distinct (a, s') once
        first, inv = _groups(np.concatenate([s, a, nodes], axis=1), sizes + act_sizes + node_sizes)
        p = np.bincount(inv, weights=p, minlength=first.shape[0])
        s, a, nodes = s[first], a[first], nodes[first]
        s, nodes, p, obs = _observe(engine, s, a, nodes, p, sizes + act_sizes, EXPANSION * max_rows)
        ended = np.zeros_like(nodes, dtype=bool)
        for i in range(n_agents):
            beta = stops[i][ctrls[i].option[nodes[:, i]], obs[:, i]]
            probs = np.stack([1.0 - beta, beta], axis=1)
            split, term, q = Expander().choose(probs)
            assert split is not None and q is not None
            s, nodes, obs, p, ended = s[split], nodes[split], obs[split], p[split] * q, ended[split]
            done = term == 1
            nxt = ctrls[i].next[nodes[done, i], obs[done, i]]
            if (nxt < 0).any():
                raise MacdecError(
                    f"the policy of agent {model.agents[i].name} ends before the horizon (at t={t + 1})"
                )
            nodes[done, i] = nxt
            ended[:, i] = done
        _record(reach, nodes, p, ended)
        first, inv = _groups(np.concatenate([s, nodes, obs], axis=1), sizes + node_sizes + engine.n_obs)
        p = np.bincount(inv, weights=p, minlength=first.shape[0])
        s, nodes, obs = s[first], nodes[first], obs[first]
        biggest = max(biggest, s.shape[0])
        if s.shape[0] > max_rows:
            raise MacdecError(f"exact evaluation exceeded {max_rows:,} rows; use Monte Carlo")
    return ExactResult(value=check_value(value, "exact value"), reach=reach, rows=biggest)


def _over_budget(max_work: int, steps: int | None = None) -> MacdecError:
    what = "exact evaluation" if steps is None else f"exact evaluation of {steps:,} steps"
    return MacdecError(
        f"{what} would do more than max_work = {max_work:,} units of work (each step counts "
        f"{STEP_WORK}, each row it expands 1); use Monte Carlo"
    )


def _record(reach: list[dict[int, float]], nodes: np.ndarray, p: np.ndarray, entered: np.ndarray) -> None:
    for i in range(nodes.shape[1]):
        m = entered[:, i]
        if not m.any():
            continue
        ids, inv = np.unique(nodes[m, i], return_inverse=True)
        sums = np.bincount(inv, weights=p[m])
        for node, q in zip(ids, sums, strict=True):
            reach[i][int(node)] = reach[i].get(int(node), 0.0) + float(q)


def _groups(rows: np.ndarray, sizes: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of an int matrix whose column k takes values below sizes[k]: the index of
    each group's first row (groups in ascending row order) and every row's group. Rows are
    keyed by one mixed-radix integer when the product of the sizes fits in int64 (a 1-D sort,
    far faster than sorting rows)."""
    if math.prod(sizes) < 2**62:
        key = np.zeros(rows.shape[0], dtype=np.int64)
        for k, n in enumerate(sizes):
            key = key * n + rows[:, k]
        _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    else:
        _, first, inv = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    return first, inv.ravel()


def _too_many(rows: int) -> MacdecError:
    return MacdecError(f"exact evaluation would expand {rows:,} rows in one step; use Monte Carlo")


def _transition(
    engine: Engine, s: np.ndarray, a: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact expansion of every row, in chunks, refused once it passes ``limit`` rows."""
    parts = []
    total = 0
    for lo in range(0, s.shape[0], TRANSITION_CHUNK):
        parent, s2, w = engine.transition(
            s[lo : lo + TRANSITION_CHUNK], a[lo : lo + TRANSITION_CHUNK], Expander()
        )
        total += parent.shape[0]
        if total > limit:
            raise _too_many(total)
        parts.append((parent + lo, s2, w))
    return tuple(np.concatenate([part[k] for part in parts]) for k in range(3))  # type: ignore[return-value]


def _observe(
    engine: Engine,
    s: np.ndarray,
    a: np.ndarray,
    nodes: np.ndarray,
    p: np.ndarray,
    sizes: list[int],
    limit: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split every row by the joint observations it may receive (in chunks of distinct (s', a)
    pairs, so the dense observation matrix stays small): rows (s, nodes, p) and observations."""
    first, inv = _groups(np.concatenate([s, a], axis=1), sizes)
    per = max(1, OBS_CHUNK // max(1, math.prod(engine.n_obs)))
    pair_parts, jo_parts, q_parts = [], [], []
    for lo in range(0, first.shape[0], per):
        sel = first[lo : lo + per]
        o_mat = engine.observation_matrix(s[sel], a[sel])
        r, jo = np.nonzero(o_mat > 0)
        pair_parts.append(r + lo)
        jo_parts.append(jo)
        q_parts.append(o_mat[r, jo])
    pair, jo, q = np.concatenate(pair_parts), np.concatenate(jo_parts), np.concatenate(q_parts)
    start = np.concatenate([[0], np.cumsum(np.bincount(pair, minlength=first.shape[0]))])
    counts = (start[1:] - start[:-1])[inv]
    if int(counts.sum()) > limit:
        raise _too_many(int(counts.sum()))
    row = np.repeat(np.arange(s.shape[0]), counts)
    entry = start[inv][row] + np.arange(row.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    return s[row], nodes[row], p[row] * q[entry], decode_joint(jo[entry], engine.n_obs)
