"""The compiled node-table functions of :class:`macdec_dsl.engine.jit.NodeKernel` (imported only
when numba is there): each agent's action from its node and observation, and the terminations
of a step with the simulator's sparse draws, then the next nodes."""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

OK, ERROR, MORE = 0, 1, 2


@njit(cache=True, nogil=True)
def actions(nodes: Any, obs: Any, acts: Any, n_obs: Any, a: Any) -> int:  # pragma: no cover - compiled
    rows, agents = nodes.shape
    for i in range(agents):
        for r in range(rows):
            v = acts[i, nodes[r, i] * n_obs[i] + obs[r, i]]
            if v < 0:
                return i
            a[r, i] = v
    return -1


@njit(cache=True, nogil=True)
def advance(
    nodes: Any, obs: Any, stops: Any, nexts: Any, n_obs: Any, u: Any, ended: Any
) -> Any:  # pragma: no cover
    rows, agents = nodes.shape
    off = 0
    for i in range(agents):  # agent by agent, rows ascending: the numpy path's draws
        for r in range(rows):
            k = nodes[r, i] * n_obs[i] + obs[r, i]
            beta = stops[i, k]
            if beta >= 1.0:
                end = True
            elif beta > 0.0:
                if off >= u.shape[0]:
                    return MORE, i, off
                end = u[off] < beta
                off += 1
            else:
                end = False
            ended[r, i] = end
            if end:
                nxt = nexts[i, k]
                if nxt < 0:
                    return ERROR, i, off
                nodes[r, i] = nxt
    return OK, np.int64(-1), off
