"""simulate: batched Monte Carlo evaluation of a joint policy over the compiled model.

N episodes run at once as integer arrays, on the model's runtime (:mod:`macdec_dsl.runtime`:
its episode step, with the policy's nodes fused with the option tables). Execution is
decentralised: each agent's next option depends only on its own node and its own observation. The episodes
run in batches of ``batch``; batch c draws from ``numpy.random.default_rng([seed, c])`` (batch 0's
stream is ``default_rng(seed)`` itself), consumed in a fixed order, so a seed fixes every episode
(common random numbers across runs with the same seed and batch layout). The batches are the
jobs of :func:`macdec_dsl.backend.run_jobs`: on the running backend (local worker processes,
Ray), with the same results wherever they run.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .backend import current, run_jobs
from .errors import MacdecError
from .model import CompiledModel
from .overflow import ValueOverflow, check_step_rewards, check_value, located
from .policy import Controller, Policy, controllers
from .runtime import Runtime, SimulationError, kernel_wanted, obs_text, runtime_failure, runtime_of

__all__ = ["Z95", "SimResult", "SimulationError", "runtime_failure", "simulate"]

Z95 = 1.959963984540054
BATCH = 20_000
"""Episodes of one batch (one job): small enough for the machine's caches (10^6 warehouse
episodes run about 15% faster than in batches of 100,000) and to share out among workers,
large enough that the fixed cost of a step stays small. Generated controllers run in the same
batches (:mod:`macdec_dsl.run_controllers`), so both draw the same episodes."""
MAX_EPISODE_STEPS = 100_000_000
"""Episodes x horizon of one simulation (minutes at 10^6 to 10^7 agent-steps per second):
more is refused at once (:func:`check_size`)."""
STEP_AGENT_STEPS = 2_000
"""The fixed cost of one batched step on numpy (about 0.5 ms), in agent-steps: a long horizon of
few episodes is many such steps, so it runs on the compiled kernel (about 0.04 ms a step)."""


@dataclass
class SimResult:
    mean: float
    ci95: float  # half-width of the 95% confidence interval of the mean
    std: float
    episodes: int
    seconds: float  # the episodes, from the first batch sent to the last result back (workers prepared)
    agent_steps: int
    returns: np.ndarray
    traces: list[list[dict[str, Any]]] = field(default_factory=list)
    steps: np.ndarray | None = None
    """Primitive steps each episode ran: the first t whose state s_t is terminal (``terminal
    when``), else the horizon. None for a model without a terminal condition."""
    terminated: int = 0
    """Episodes that reached a terminal state before the horizon (0 without ``terminal``)."""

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
    batch: int = BATCH,
    kernel: bool | None = None,
) -> SimResult:
    """Run ``episodes`` episodes; ``trace`` > 0 records that many episodes step by step.
    A runtime model error raises :class:`SimulationError`. ``kernel``: step through the
    compiled kernel (True), numpy only (False), or as :func:`~macdec_dsl.runtime.kernel_wanted`
    decides for this run's length (None); the values are the same either way."""
    ctrls = controllers(policy, model) if isinstance(policy, Policy) else policy
    h = model.horizon if horizon is None else horizon
    check_size(episodes, h)
    gamma = model.discount if discount is None else discount
    rt = runtime_of(model)
    cost = episodes * h * len(model.agents) + h * math.ceil(episodes / batch) * STEP_AGENT_STEPS
    compiled = kernel_wanted(cost) if kernel is None else kernel
    if compiled:
        rt.use_kernel()
    elif kernel is False:
        rt.use_kernel(False)
    sizes = [(done, min(batch, episodes - done)) for done in range(0, episodes, batch)]
    if len(sizes) > 1:  # the workers hold the runtime: SimResult.seconds is the episodes' time
        current().prepare(functools.partial(_run_batch, rt, ctrls, 2, min(h, 2), gamma, trace=0))
    start = time.perf_counter()
    jobs = [
        functools.partial(_run_batch, rt, ctrls, n, h, gamma, trace=max(0, min(trace - done, n)))
        for done, n in sizes
    ]
    try:
        parts = run_jobs(jobs, (seed,))  # batch c on default_rng([seed, c]), wherever it runs
    except ValueOverflow as exc:  # at the reward in this model's domain, not the shared runtime's
        raise located(exc, model) from None
    returns = np.concatenate([np.zeros(0), *(p[0] for p in parts)])
    traces = [tr for p in parts for tr in p[1]]
    steps = np.concatenate([np.zeros(0, dtype=np.int64), *(p[2] for p in parts)])
    seconds = time.perf_counter() - start
    std = float(returns.std(ddof=1)) if episodes > 1 else 0.0
    return SimResult(
        mean=check_value(float(returns.mean()), "mean return"),
        ci95=Z95 * std / math.sqrt(episodes) if episodes > 1 else 0.0,
        std=std,
        episodes=episodes,
        seconds=seconds,
        agent_steps=episodes * h * len(model.agents),
        returns=returns,
        traces=traces,
        **ends_report(model, steps, h),
    )


def ends_report(model: CompiledModel, steps: np.ndarray, h: int) -> dict[str, Any]:
    """The :class:`SimResult` fields on where episodes ended (none without ``terminal``)."""
    if model.terminal_state is None:
        return {}
    return {"steps": steps, "terminated": int((steps < h).sum())}


class EpisodeEnds:
    """Where the episodes of a batch end (the domain's ``terminal when``): ``steps[e]`` is the
    first t whose state s_t is terminal, the horizon ``h`` until one is met. Without a terminal
    condition every episode runs to the horizon and nothing is evaluated."""

    def __init__(self, rt: Runtime, s: np.ndarray, h: int) -> None:
        self.rt, self.h = rt, h
        self.steps = np.full(s.shape[0], h, dtype=np.int64)
        self.active = rt.model.terminal_state is not None
        self.record(s, 0)

    def live(self, e: int, t: int) -> bool:
        """Whether episode ``e`` still runs at step ``t`` (its state s_t is not terminal)."""
        return bool(self.steps[e] > t)

    def record(self, s: np.ndarray, t: int) -> np.ndarray:
        """Note the states s_t of step ``t``; returns the rows whose episode ends there."""
        over = self.rt.over(s) if self.active else None
        if over is None:
            return np.zeros(0, dtype=np.int64)
        new = np.flatnonzero(over & (self.steps == self.h))
        self.steps[new] = t
        return new

    @property
    def all_over(self) -> bool:
        """Every episode of the batch has ended (the remaining steps would earn nothing)."""
        return self.active and bool((self.steps < self.h).all())


def check_size(episodes: int, horizon: int) -> None:
    """Refuse a simulation of more than :data:`MAX_EPISODE_STEPS` episode-steps, before any work."""
    if episodes * horizon > MAX_EPISODE_STEPS:
        raise MacdecError(
            f"simulating {episodes:,} episodes of {horizon:,} steps is {episodes * horizon:,} episode-steps; "
            f"at most {MAX_EPISODE_STEPS:,} are simulated (MAX_EPISODE_STEPS): ask for fewer episodes or a "
            "shorter horizon"
        )


def _run_batch(
    rt: Runtime,
    ctrls: list[Controller],
    n: int,
    h: int,
    gamma: float,
    rng: np.random.Generator,
    trace: int,
) -> tuple[np.ndarray, list[list[dict[str, Any]]], np.ndarray]:
    """Returns, traces and steps run (:class:`EpisodeEnds`) of ``n`` episodes. An episode's
    trace stops at the step that reached a terminal state (that row says ``"over": true``)."""
    model = rt.model
    n_agents = rt.n_agents
    s, obs = rt.initial(n, rng)
    ends = EpisodeEnds(rt, s, h)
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
        check_step_rewards(model, s, step.a, step.reward, t)
        total += gamma**t * step.reward
        for e in range(trace):
            if ends.live(e, t):
                options = [int(ctrls[i].option[traced[e, i]]) for i in range(n_agents)]
                traces[e].append(_trace_row(model, t, options, step.a[e], obs[e], float(step.reward[e])))
        if step.ended is None:
            break
        if trace:
            traced = nodes[:trace].copy()
        s, obs = step.s, step.obs
        for e in ends.record(s, t + 1):
            if e < trace:
                traces[e][-1]["over"] = True
        if ends.all_over:
            break
    return total, traces, ends.steps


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
