"""simulate: batched Monte Carlo evaluation of a joint policy over the compiled model.

N episodes run at once as integer arrays, on the model's runtime (:mod:`macdec_dsl.runtime`:
its episode step, with the policy's nodes fused with the option tables). Execution is
decentralised: each agent's next option depends only on its own node and its own observation. The random stream is
``numpy.random.default_rng(seed)``, consumed in a fixed order, so a seed fixes every episode
(common random numbers across runs with the same seed and batch layout).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MacdecError
from .model import CompiledModel
from .policy import Controller, Policy, controllers
from .runtime import Runtime, SimulationError, kernel_wanted, obs_text, runtime_failure, runtime_of

__all__ = ["Z95", "SimResult", "SimulationError", "runtime_failure", "simulate"]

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


def simulate(
    model: CompiledModel,
    policy: Policy | list[Controller],
    episodes: int = 10_000,
    seed: int = 0,
    horizon: int | None = None,
    discount: float | None = None,
    trace: int = 0,
    batch: int = 100_000,
    kernel: bool | None = None,
) -> SimResult:
    """Run ``episodes`` episodes; ``trace`` > 0 records that many episodes step by step.
    A runtime model error raises :class:`SimulationError`. ``kernel``: step through the
    compiled kernel (True), numpy only (False), or as :func:`~macdec_dsl.runtime.kernel_wanted`
    decides for this run's length (None); the values are the same either way."""
    ctrls = controllers(policy, model) if isinstance(policy, Policy) else policy
    h = model.horizon if horizon is None else horizon
    gamma = model.discount if discount is None else discount
    rt = runtime_of(model)
    compiled = kernel_wanted(episodes * h * len(model.agents)) if kernel is None else kernel
    if compiled:
        rt.use_kernel()
    elif kernel is False:
        rt.use_kernel(False)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    returns = np.zeros(episodes)
    traces: list[list[dict[str, Any]]] = []
    done = 0
    while done < episodes:
        n = min(batch, episodes - done)
        want = max(0, min(trace - done, n))
        returns[done : done + n], tr = _run_batch(rt, ctrls, n, h, gamma, rng, want)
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
    rt: Runtime,
    ctrls: list[Controller],
    n: int,
    h: int,
    gamma: float,
    rng: np.random.Generator,
    trace: int,
) -> tuple[np.ndarray, list[list[dict[str, Any]]]]:
    model = rt.model
    n_agents = rt.n_agents
    s, obs = rt.initial(n, rng)
    nodes = np.asfortranarray(np.stack([ctrls[i].start[obs[:, i]] for i in range(n_agents)], axis=1))
    if (nodes < 0).any():
        i = int(np.flatnonzero((nodes < 0).any(axis=0))[0])
        raise MacdecError(
            f"the policy of agent {model.agents[i].name} has no first node for an initial observation"
        )
    total = np.zeros(n)
    traces: list[list[dict[str, Any]]] = [[] for _ in range(trace)]
    traced = nodes[:trace].copy()  # the traced rows' nodes while their step runs
    ctl = rt.controllers([c.option for c in ctrls], [c.next for c in ctrls])
    for t in range(h):
        step = rt.episode_step(s, nodes, obs, rng, t, last=t == h - 1, controllers=ctl)
        total += gamma**t * step.reward
        for e in range(trace):
            options = [int(ctrls[i].option[traced[e, i]]) for i in range(n_agents)]
            traces[e].append(_trace_row(model, t, options, step.a[e], obs[e], float(step.reward[e])))
        if step.ended is None:
            break
        if trace:
            traced = nodes[:trace].copy()
        s, obs = step.s, step.obs
    return total, traces


def _trace_row(
    model: CompiledModel, t: int, options: list[int], a: np.ndarray, obs: np.ndarray, r: float
) -> dict[str, Any]:
    return {
        "t": t,
        "agents": [
            {
                "agent": ag.name,
                "option": ag.options[int(options[i])].name,
                "action": ag.actions[int(a[i])],
                "observation": obs_text(ag, int(obs[i])),
            }
            for i, ag in enumerate(model.agents)
        ],
        "reward": r,
    }
