"""randpolicy: random LEGAL joint policies of a compiled model (for tests and benchmarks).

:func:`random_policy` builds, per agent, a random policy DAG of kind ``tree``, level by level:

* level 0 is entered through ``start``, one entry per observation tuple possible at t = 0
  (:func:`macdec_dsl.observations.initial_observations`);
* a node at level k < depth - 1 has a child for every terminal observation of its option, and
  the child's option is legal (in its initiation set) under that observation;
* nodes at level depth - 1 are leaves.

Every option runs for at least one primitive step, so ``depth >= horizon`` guarantees that the
policy never ends before the horizon. ``width`` caps the number of distinct nodes per level:
once a level holds ``width`` nodes, a new edge reuses a random existing node of that level
that is legal under the edge's observation (subtrees are then shared, the policy is a DAG;
edges only go from level k to level k + 1, so it stays acyclic). Without a cap the tree grows
as (terminal observations) ** depth.

Options are drawn only among those that can be continued legally down to the last level
("viable" at that level): an option whose terminal observation admits no legal option can
only be a leaf. If some initial observation admits no viable option, no legal policy of that
depth exists and :class:`MacdecError` is raised.

:func:`random_fsc` builds a random legal finite-state controller (kind ``fsc``, cycles allowed).
"""

from __future__ import annotations

import numpy as np

from macdec_dsl.errors import MacdecError
from macdec_dsl.model import Agent, CompiledModel
from macdec_dsl.policy import AgentPolicy, Node, Policy


def _legal(agent: Agent) -> np.ndarray:
    """(options x observations) initiation mask."""
    return np.array([o.init for o in agent.options], dtype=bool).reshape(len(agent.options), agent.n_obs)


def _viable_levels(agent: Agent, depth: int) -> list[np.ndarray]:
    """viable[k][m]: option m can head a legal subtree spanning levels k .. depth-1."""
    legal = _legal(agent)
    n_opt = len(agent.options)
    viable: list[np.ndarray] = [np.zeros(n_opt, dtype=bool) for _ in range(depth)]
    viable[depth - 1][:] = True
    for k in range(depth - 2, -1, -1):
        below: np.ndarray = legal[viable[k + 1]].any(
            axis=0
        )  # observations under which some viable option starts
        for m, opt in enumerate(agent.options):
            viable[k][m] = all(below[o] for o in opt.terminal)
    return viable


def _viable_forever(agent: Agent) -> np.ndarray:
    """Options that can be continued legally forever (greatest fixed point), for controllers."""
    legal = _legal(agent)
    viable: np.ndarray = np.ones(len(agent.options), dtype=bool)
    while True:
        below: np.ndarray = legal[viable].any(axis=0)  # all False when nothing is viable
        new = np.array(
            [bool(viable[m]) and all(below[o] for o in opt.terminal) for m, opt in enumerate(agent.options)],
            dtype=np.bool_,
        )
        if (new == viable).all():
            return viable
        viable = new


def _pick(rng: np.random.Generator, candidates: np.ndarray) -> int:
    ids = np.flatnonzero(candidates)
    return int(ids[rng.integers(len(ids))])


def initial_masks(model: CompiledModel) -> list[np.ndarray]:
    """Per agent, the boolean mask of observation tuples possible at t = 0
    (:func:`macdec_dsl.observations.initial_observations`)."""
    from macdec_dsl.observations import initial_observations

    return [np.asarray(mask, dtype=bool) for mask in initial_observations(model)]


def random_agent_tree(
    agent: Agent, initial: np.ndarray, depth: int, rng: np.random.Generator, width: int | None = None
) -> AgentPolicy:
    """One agent's random legal policy DAG; see the module docstring."""
    if depth < 1:
        raise MacdecError("a policy needs at least one option level (depth >= 1)")
    legal = _legal(agent)
    viable = _viable_levels(agent, depth)
    nodes: list[Node] = []
    levels: list[list[int]] = [[] for _ in range(depth)]

    def node_at(level: int, obs: int) -> int:
        ok = legal[:, obs] & viable[level]
        if not ok.any():
            raise MacdecError(
                f"agent {agent.name}: no option is legal under observation {obs} at level {level} "
                f"and can be continued to depth {depth}"
            )
        if width is not None and len(levels[level]) >= width:
            reusable = [k for k in levels[level] if legal[_index(agent, nodes[k].option), obs]]
            if reusable:
                return reusable[int(rng.integers(len(reusable)))]
        nodes.append(Node(option=agent.options[_pick(rng, ok)].name))
        levels[level].append(len(nodes) - 1)
        return len(nodes) - 1

    start = {int(o): node_at(0, int(o)) for o in np.flatnonzero(initial)}
    for level in range(depth - 1):
        for k in list(levels[level]):
            opt = agent.options[_index(agent, nodes[k].option)]
            nodes[k].next = {int(o): node_at(level + 1, int(o)) for o in opt.terminal}
    return AgentPolicy(agent=agent.name, kind="tree", start=start, nodes=nodes)


def _index(agent: Agent, name: str) -> int:
    for m, o in enumerate(agent.options):
        if o.name == name:
            return m
    raise KeyError(name)


def random_policy(
    model: CompiledModel, depth: int, rng: np.random.Generator, width: int | None = None
) -> Policy:
    """A random legal joint policy: per agent a ``tree`` of ``depth`` option levels.

    ``depth >= model.horizon`` guarantees the policy reaches the horizon; ``width`` caps the
    nodes per level (sharing subtrees) so that deep policies stay small."""
    initial = initial_masks(model)
    agents = [random_agent_tree(agent, initial[i], depth, rng, width) for i, agent in enumerate(model.agents)]
    return Policy(
        model_hash=model.content_hash(),
        domain=model.name,
        horizon=model.horizon,
        agents=agents,
        planner={"name": "random", "depth": depth, "width": width},
    )


def random_agent_fsc(
    agent: Agent, initial: np.ndarray, n_nodes: int, rng: np.random.Generator
) -> AgentPolicy:
    """One agent's random legal controller with ``n_nodes`` nodes (more if legality needs them)."""
    if n_nodes < 1:
        raise MacdecError("a controller needs at least one node")
    legal = _legal(agent)
    viable = _viable_forever(agent)
    if not viable.any():
        raise MacdecError(f"agent {agent.name}: no option can be continued legally forever")
    nodes = [Node(option=agent.options[_pick(rng, viable)].name) for _ in range(n_nodes)]
    option_of = [_index(agent, n.option) for n in nodes]

    def enter(obs: int) -> int:
        ok = [k for k in range(len(nodes)) if legal[option_of[k], obs]]
        if ok:
            return ok[int(rng.integers(len(ok)))]
        cand = legal[:, obs] & viable
        if not cand.any():
            raise MacdecError(
                f"agent {agent.name}: no option that can run forever is legal under observation {obs}"
            )
        m = _pick(rng, cand)
        nodes.append(Node(option=agent.options[m].name))
        option_of.append(m)
        return len(nodes) - 1

    start = {int(o): enter(int(o)) for o in np.flatnonzero(initial)}
    k = 0
    while k < len(nodes):  # nodes appended by enter() are wired too
        nodes[k].next = {int(o): enter(int(o)) for o in agent.options[option_of[k]].terminal}
        k += 1
    return AgentPolicy(agent=agent.name, kind="fsc", start=start, nodes=nodes)


def random_fsc(model: CompiledModel, n_nodes: int, rng: np.random.Generator) -> Policy:
    """A random legal joint finite-state controller (kind ``fsc``), ``n_nodes`` nodes per agent
    (plus any node needed so that every observation an edge is taken under has a legal target)."""
    initial = initial_masks(model)
    agents = [random_agent_fsc(agent, initial[i], n_nodes, rng) for i, agent in enumerate(model.agents)]
    return Policy(
        model_hash=model.content_hash(),
        domain=model.name,
        horizon=model.horizon,
        agents=agents,
        planner={"name": "random-fsc", "nodes": n_nodes},
    )
