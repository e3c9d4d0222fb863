"""Policies: per agent a controller over the agent's options, as a versioned JSON file.

A controller is a set of nodes; each node names one of the agent's options and maps the
observation at which that option terminated to the next node. ``start`` maps the initial
observation to the first node. Two forms share this type:

* ``tree``: an acyclic policy DAG (shared subtrees stored once), as the planners build; a
  node without children is a leaf (the policy ends there; it must not end before the horizon).
* ``fsc``: a finite-state controller (cycles allowed), e.g. the domain's heuristic.

Invariants checked by :func:`validate_policy`: each ``next`` key is a terminal observation of
the node's option and every terminal observation is covered (unless the node is a leaf);
every node entered under observation o is legal under o (o in its option's initiation set);
a ``tree`` has no cycle; the policy names the model hash it was made for.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import MacdecError
from .model import CompiledModel, horizon_problem, read_json, shown, write_atomic

FORMAT = "macdec-policy"
VERSION = 1
MAX_POLICY_NODES = 100_000
"""Nodes of all agents' controllers together in a policy file (issue 20's budgets: a policy of
10^6 nodes took a minute and 5 GB to load; the planners' policies have hundreds)."""
MAX_POLICY_BYTES = 32 * 2**20
"""The largest policy file read (checked before it is read)."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Node(Strict):
    option: str
    next: dict[int, int] = Field(default_factory=dict)


class AgentPolicy(Strict):
    agent: str
    kind: Literal["tree", "fsc"]
    start: dict[int, int]
    nodes: list[Node]


class Policy(Strict):
    format: Literal["macdec-policy"] = "macdec-policy"
    version: int = VERSION
    model_hash: str
    domain: str
    horizon: int
    agents: list[AgentPolicy]
    planner: dict[str, Any] = Field(default_factory=dict)
    value: dict[str, Any] | None = None


class Controller:
    """A policy of one agent as numpy tables, for the evaluator and the simulator.

    ``option[node]`` is the option index; ``next[node, obs]`` the next node (-1: none);
    ``start[obs]`` the first node (-1: none)."""

    def __init__(self, option: np.ndarray, next_: np.ndarray, start: np.ndarray) -> None:
        self.option = option
        self.next = next_
        self.start = start


def controllers(policy: Policy, model: CompiledModel) -> list[Controller]:
    out = []
    for ap, agent in zip(policy.agents, model.agents, strict=True):
        names = {o.name: k for k, o in enumerate(agent.options)}
        option = np.array([names[n.option] for n in ap.nodes], dtype=np.int64)
        nxt = np.full((max(1, len(ap.nodes)), agent.n_obs), -1, dtype=np.int64)
        for k, n in enumerate(ap.nodes):
            for o, child in n.next.items():
                nxt[k, o] = child
        start = np.full(agent.n_obs, -1, dtype=np.int64)
        for o, node in ap.start.items():
            start[o] = node
        out.append(Controller(option, nxt, start))
    return out


def validate_policy(policy: Policy, model: CompiledModel, where: str = "policy") -> None:
    """Raise MacdecError unless the policy fits the model (see module invariants)."""
    problems: list[str] = []
    if policy.model_hash != model.content_hash():
        problems.append("it was made for a different model (model hash mismatch); re-solve or recompile")
    if [a.agent for a in policy.agents] != [a.name for a in model.agents]:
        problems.append(
            f"its agents {shown([a.agent for a in policy.agents], 200)} are not the model's "
            f"{shown([a.name for a in model.agents], 200)}"
        )
    else:
        for ap, agent in zip(policy.agents, model.agents, strict=True):
            problems += _agent_problems(ap, agent)
    if problems:
        raise MacdecError(f"{where}: invalid policy: " + "; ".join(shown(p, 300) for p in problems[:5]))


def _agent_problems(ap: AgentPolicy, agent: Any) -> list[str]:
    problems: list[str] = []
    names = {o.name: k for k, o in enumerate(agent.options)}
    n_nodes = len(ap.nodes)
    who = f"agent {agent.name}"

    def entered(node: int, obs: int, ctx: str) -> None:
        if not 0 <= node < n_nodes:
            problems.append(f"{who}: {ctx} points to missing node {node}")
            return
        if not 0 <= obs < agent.n_obs:
            problems.append(f"{who}: {ctx} uses observation {obs} outside the observation space")
            return
        option = names.get(ap.nodes[node].option)
        if option is not None and not agent.options[option].init[obs]:
            problems.append(
                f"{who}: node {node} ({ap.nodes[node].option}) is entered under observation {obs}, where it cannot start"
            )

    for obs, first in ap.start.items():
        entered(first, obs, f"start[{obs}]")
    for k, item in enumerate(ap.nodes):
        if item.option not in names:
            problems.append(f"{who}: node {k} names unknown option {shown(repr(item.option))}")
            continue
        terminal = set(agent.options[names[item.option]].terminal)
        if item.next:
            extra = set(item.next) - terminal
            missing = terminal - set(item.next)
            if extra:
                problems.append(f"{who}: node {k} branches on non-terminal observation(s) {sorted(extra)}")
            if missing:
                problems.append(
                    f"{who}: node {k} ({item.option}) does not cover terminal observation(s) {sorted(missing)}"
                )
        for obs, child in item.next.items():
            entered(child, obs, f"node {k} -> {obs}")
    if ap.kind == "tree" and not problems and _has_cycle(ap):
        problems.append(f"{who}: a policy tree must not contain a cycle (use kind 'fsc')")
    return problems


def _has_cycle(ap: AgentPolicy) -> bool:
    indeg = [0] * len(ap.nodes)
    for n in ap.nodes:
        for c in n.next.values():
            indeg[c] += 1
    queue = deque(k for k, d in enumerate(indeg) if d == 0)
    seen = 0
    while queue:
        k = queue.popleft()
        seen += 1
        for c in ap.nodes[k].next.values():
            indeg[c] -= 1
            if indeg[c] == 0:
                queue.append(c)
    return seen != len(ap.nodes)


def heuristic_policy(model: CompiledModel, initial_obs: list[np.ndarray] | None = None) -> Policy:
    """The domain's hand-coded heuristic as an ``fsc`` policy (one node per reachable option)."""
    from .observations import initial_observations

    if any(a.heuristic is None for a in model.agents):
        missing = [a.name for a in model.agents if a.heuristic is None]
        raise MacdecError(f"the domain has no heuristic for agent(s) {', '.join(missing)}")
    starts = initial_obs if initial_obs is not None else initial_observations(model)
    agents = []
    for i, agent in enumerate(model.agents):
        table = agent.heuristic
        assert table is not None
        node_of: dict[int, int] = {}
        order: list[int] = []
        start: dict[int, int] = {}
        for first in np.flatnonzero(starts[i]):
            o = int(first)
            pick = table[0][o]
            if pick < 0:
                raise MacdecError(f"the heuristic of agent {agent.name} picks no option at the start")
            start[o] = _node_for(pick, node_of, order)
        nodes: list[Node] = []
        k = 0
        while k < len(order):
            option = order[k]
            nxt: dict[int, int] = {}
            for o in agent.options[option].terminal:
                pick = table[option + 1][o]
                if pick < 0:
                    raise MacdecError(
                        f"the heuristic of agent {agent.name} picks no option after {agent.options[option].name}"
                    )
                nxt[int(o)] = _node_for(pick, node_of, order)
            nodes.append(Node(option=agent.options[option].name, next=nxt))
            k += 1
        agents.append(AgentPolicy(agent=agent.name, kind="fsc", start=start, nodes=nodes))
    return Policy(
        model_hash=model.content_hash(),
        domain=model.name,
        horizon=model.horizon,
        agents=agents,
        planner={"name": "heuristic"},
    )


def _node_for(option: int, node_of: dict[int, int], order: list[int]) -> int:
    """The FSC node of ``option``, created on first use (nodes numbered in discovery order)."""
    if option not in node_of:
        node_of[option] = len(order)
        order.append(option)
    return node_of[option]


def save_policy(policy: Policy, path: str | Path) -> None:
    text = json.dumps(policy.model_dump(mode="json"), indent=1, sort_keys=False)
    write_atomic(Path(path), text + "\n")


def _check_size(data: Any, path: Path) -> None:
    """Refuse a policy of more than MAX_POLICY_NODES nodes before anything walks all of them."""
    agents = data.get("agents") if isinstance(data, dict) else None
    if not isinstance(agents, list):
        return  # not a policy: the format checks say so
    sizes = [
        (len(a["nodes"]), str(a.get("agent"))[:40])
        for a in agents
        if isinstance(a, dict) and isinstance(a.get("nodes"), list)
    ]
    total = sum(n for n, _ in sizes)
    if total > MAX_POLICY_NODES:
        largest, who = max(sizes, key=lambda size: size[0])
        raise MacdecError(
            f"{path}: the policy has {total:,} nodes (agent {who}: {largest:,}); "
            f"at most {MAX_POLICY_NODES:,} are supported"
        )


def load_policy(path: str | Path, model: CompiledModel | None = None) -> Policy:
    """Load and validate a policy file (JSON only: loading never runs code)."""
    path = Path(path)
    data = read_json(path, "policy", MAX_POLICY_BYTES, lambda d: _check_size(d, path))
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MacdecError(f"{path} is not a macdec policy file")
    if type(data.get("version")) is not int or data.get("version") != VERSION:
        raise MacdecError(
            f"{path}: policy format version {shown(data.get('version'))} is not supported (expected {VERSION})"
        )
    try:
        policy = Policy.model_validate_json(json.dumps(data), strict=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise MacdecError(f"{path}: invalid policy file: {err['msg']} at {shown(err['loc'], 120)}") from None
    if policy.horizon < 1:
        raise MacdecError(f"{path}: invalid policy file: horizon {shown(policy.horizon)} must be >= 1")
    if (problem := horizon_problem(policy.horizon)) is not None:
        raise MacdecError(f"{path}: invalid policy file: {problem}")
    if model is not None:
        validate_policy(policy, model, str(path))
    return policy
