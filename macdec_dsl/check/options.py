"""Checks on the compiled option and heuristic tables (they need the observation space)."""

from __future__ import annotations

import numpy as np

from ..engine import Engine
from ..errors import DiagnosticSink
from ..lower import SourceMap
from ..model import Agent, CompiledModel

SAMPLED_INITIAL_STATES = 4096


def describe_obs(agent: Agent, index: int) -> str:
    if not agent.observations:
        return "()"
    parts = []
    for var in reversed(agent.observations):
        n = len(var.values)
        parts.append(f"{var.name}={var.values[index % n]}")
        index //= n
    return "(" + ", ".join(reversed(parts)) + ")"


def check_options(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink) -> None:
    """Each option must be legal somewhere, able to terminate, and defined where it may run."""
    for i, agent in enumerate(model.agents):
        for m, opt in enumerate(agent.options):
            if opt.primitive:
                continue
            span = source_map.options.get((i, m))
            init = np.array(opt.init, dtype=bool)
            stop = np.array(opt.stop)
            action = np.array(opt.action)
            who = f"option '{opt.name}' of agent {agent.name}"
            if not init.any():
                sink.error(f"{who} is legal under no observation (its start condition never holds)", span)
            if not (stop > 0).any():
                sink.error(f"{who} can never terminate (no stop condition holds for any observation)", span)
            may_run = init | (stop < 1)
            missing = np.flatnonzero(may_run & (action < 0))
            if missing.size:
                sink.error(
                    f"{who} has no action for observation {describe_obs(agent, int(missing[0]))}"
                    + (f" and {missing.size - 1} more" if missing.size > 1 else ""),
                    span,
                    "add an 'else ->' case to its policy",
                )


def initial_observations(model: CompiledModel) -> list[np.ndarray]:
    """Per agent, a boolean mask of the observation tuples possible at t = 0."""
    engine = Engine(model)
    support = engine.initial_support(limit=SAMPLED_INITIAL_STATES)
    if support is None:
        states = engine.sample_initial(SAMPLED_INITIAL_STATES, np.random.default_rng(0))
    else:
        states = support[0]
    no_action = np.full((states.shape[0], len(model.agents)), -1, dtype=np.int64)
    joint = engine.observation_matrix(states, no_action, initial=True).sum(axis=0)
    shape = engine.n_obs
    joint = joint.reshape(shape) if shape else joint
    masks = []
    for i in range(len(model.agents)):
        axes = tuple(k for k in range(len(shape)) if k != i)
        masks.append(joint.sum(axis=axes) > 0 if axes else joint > 0)
    return masks


def check_heuristics(model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink) -> None:
    """The heuristic must pick a legal option at the start and after every terminal observation."""
    if not any(a.heuristic is not None for a in model.agents):
        return
    try:
        starts = initial_observations(model)
    except Exception:  # noqa: BLE001 - a broken model has its own diagnostics already
        return
    for i, agent in enumerate(model.agents):
        if agent.heuristic is None:
            continue
        span = source_map.heuristics.get(i)
        reported = 0
        for node, row in enumerate(agent.heuristic):
            if node == 0:
                observed = np.flatnonzero(starts[i])
                after = "at the start"
            else:
                observed = np.array(agent.options[node - 1].terminal, dtype=np.int64)
                after = f"after '{agent.options[node - 1].name}'"
            for o in observed:
                pick = row[int(o)]
                where = f"{after} under observation {describe_obs(agent, int(o))}"
                if pick < 0:
                    sink.error(f"the heuristic of agent {agent.name} picks no option {where}", span,
                               "add an 'else ->' case")
                    reported += 1
                elif not agent.options[pick].init[int(o)]:
                    sink.error(
                        f"the heuristic of agent {agent.name} picks option '{agent.options[pick].name}' {where}, "
                        "where it cannot start",
                        span,
                    )
                    reported += 1
                if reported >= 3:
                    return
