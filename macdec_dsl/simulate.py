"""simulate: batched Monte Carlo evaluation of a joint policy over the compiled model.

N episodes run at once as integer arrays. Execution is decentralised: each agent's next
option depends only on its own node and its own observation. The random stream is
``numpy.random.default_rng(seed)``, consumed in a fixed order, so a seed fixes every episode
(common random numbers across runs with the same seed and batch layout).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .engine import Engine, RuntimeModelError, Sampler, describe_state
from .errors import MacdecError
from .exact import option_actions, option_stops
from .model import CompiledModel
from .policy import Controller, Policy, controllers

Z95 = 1.959963984540054


@dataclass
class SimResult:
    mean: float
    ci95: float  # half-width of the 95% confidence interval of the mean
    std: float
    episodes: int
    seconds: float
    agent_steps: int
    returns: np.ndarray
    traces: list[list[dict[str, Any]]] = field(default_factory=list)

    def interval(self, z: float = Z95) -> tuple[float, float]:
        half = z * self.std / math.sqrt(self.episodes) if self.episodes > 1 else 0.0
        return self.mean - half, self.mean + half


class SimulationError(MacdecError):
    """A runtime model error (``error``: a conflict, a value out of its domain, probabilities
    not summing to 1) met at step ``t`` of an episode, in the state and with the joint action
    described by ``state`` and ``actions``."""

    def __init__(self, error: RuntimeModelError, t: int, state: str, actions: str) -> None:
        self.error, self.t, self.state, self.actions = error, t, state, actions
        super().__init__(f"at t={t}, in state ({state}) with actions ({actions}): {error.detail}")


def runtime_failure(
    model: CompiledModel, exc: RuntimeModelError, t: int, s: np.ndarray, a: np.ndarray
) -> SimulationError:
    """The :class:`SimulationError` for ``exc``, raised by the step from states ``s`` with
    joint actions ``a`` (rows x agents) at step ``t``: the witness is the failing row."""
    row = min(exc.row, s.shape[0] - 1)
    acts = ", ".join(f"{ag.name}:{ag.actions[int(a[row, i])]}" for i, ag in enumerate(model.agents))
    return SimulationError(exc, t, describe_state(model, s[row]), acts)


def simulate(
    model: CompiledModel,
    policy: Policy | list[Controller],
    episodes: int = 10_000,
    seed: int = 0,
    horizon: int | None = None,
    discount: float | None = None,
    trace: int = 0,
    batch: int = 100_000,
) -> SimResult:
    """Run ``episodes`` episodes; ``trace`` > 0 records that many episodes step by step.
    A runtime model error raises :class:`SimulationError`."""
    ctrls = controllers(policy, model) if isinstance(policy, Policy) else policy
    h = model.horizon if horizon is None else horizon
    gamma = model.discount if discount is None else discount
    engine = Engine(model)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    returns = np.zeros(episodes)
    traces: list[list[dict[str, Any]]] = []
    done = 0
    while done < episodes:
        n = min(batch, episodes - done)
        want = max(0, min(trace - done, n))
        returns[done : done + n], tr = _run_batch(model, engine, ctrls, n, h, gamma, rng, want)
        traces.extend(tr)
        done += n
    seconds = time.perf_counter() - start
    std = float(returns.std(ddof=1)) if episodes > 1 else 0.0
    return SimResult(
        mean=float(returns.mean()),
        ci95=Z95 * std / math.sqrt(episodes) if episodes > 1 else 0.0,
        std=std,
        episodes=episodes,
        seconds=seconds,
        agent_steps=episodes * h * len(model.agents),
        returns=returns,
        traces=traces,
    )


def _run_batch(
    model: CompiledModel,
    engine: Engine,
    ctrls: list[Controller],
    n: int,
    h: int,
    gamma: float,
    rng: np.random.Generator,
    trace: int,
) -> tuple[np.ndarray, list[list[dict[str, Any]]]]:
    n_agents = len(model.agents)
    acts, stops = option_actions(model), option_stops(model)
    # flat tables indexed by option * n_obs + obs (np.take); per-agent columns kept contiguous
    n_obs = [ag.n_obs for ag in model.agents]
    act_flat = [x.ravel() for x in acts]
    stop_flat = [x.ravel() for x in stops]
    next_flat = [c.next.ravel() for c in ctrls]
    random_stop = [bool(((x > 0) & (x < 1)).any()) for x in stops]
    sampler = Sampler(rng)
    s = engine.sample_initial(n, rng)
    none = np.full((n, n_agents), -1, dtype=np.int64)
    obs = engine.sample_observations(s, none, rng, initial=True)
    nodes = np.asfortranarray(np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1))
    if (nodes < 0).any():
        i = int(np.flatnonzero((nodes < 0).any(axis=0))[0])
        raise MacdecError(
            f"the policy of agent {model.agents[i].name} has no first node for an initial observation"
        )
    total = np.zeros(n)
    traces: list[list[dict[str, Any]]] = [[] for _ in range(trace)]
    for t in range(h):
        options = np.empty((n, n_agents), dtype=np.int64, order="F")
        a = np.empty((n, n_agents), dtype=np.int64, order="F")
        for i in range(n_agents):
            options[:, i] = ctrls[i].option.take(nodes[:, i])
            a[:, i] = act_flat[i].take(options[:, i] * n_obs[i] + obs[:, i])
        if (a < 0).any():
            i = int(np.flatnonzero((a < 0).any(axis=0))[0])
            raise MacdecError(f"an option of agent {model.agents[i].name} has no action at t={t}")
        r = engine.reward(s, a)
        total += gamma**t * r
        s_next = s
        if t < h - 1:
            try:
                _, s_next, _ = engine.transition(s, a, sampler)
                obs_next = engine.sample_observations(s_next, a, rng)
            except RuntimeModelError as exc:
                raise runtime_failure(model, exc, t, s, a) from None
        for e in range(trace):
            traces[e].append(_trace_row(model, t, options[e], a[e], obs[e], float(r[e])))
        if t == h - 1:
            break
        for i in range(n_agents):
            # the option terminates with probability beta: surely at beta >= 1, never at
            # beta <= 0, and by a uniform draw (u < beta) only where 0 < beta < 1
            beta = stop_flat[i].take(options[:, i] * n_obs[i] + obs_next[:, i])
            term = beta >= 1.0
            if random_stop[i]:
                unsure = np.flatnonzero((beta > 0.0) & (beta < 1.0))
                if unsure.size:
                    term[unsure] = rng.random(unsure.size) < beta[unsure]
            if term.any():
                rows = np.flatnonzero(term)
                nxt = next_flat[i].take(nodes[rows, i] * n_obs[i] + obs_next[rows, i])
                if (nxt < 0).any():
                    raise MacdecError(
                        f"the policy of agent {model.agents[i].name} ends before the horizon (at t={t + 1})"
                    )
                nodes[rows, i] = nxt
        s, obs = s_next, obs_next
    return total, traces


def _trace_row(
    model: CompiledModel, t: int, options: np.ndarray, a: np.ndarray, obs: np.ndarray, r: float
) -> dict[str, Any]:
    from .observations import describe_obs

    return {
        "t": t,
        "agents": [
            {
                "agent": ag.name,
                "option": ag.options[int(options[i])].name,
                "action": ag.actions[int(a[i])],
                "observation": describe_obs(ag, int(obs[i])),
            }
            for i, ag in enumerate(model.agents)
        ],
        "reward": r,
    }
