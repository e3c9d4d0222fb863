"""Exact values of specific, hand-computed joint policies; reach probabilities; policy files.

Every expected number below is derived by hand from the domain's numbers, in the comment and
in the arithmetic of the test itself, never taken from the evaluator's output.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from randpolicy import initial_masks, random_fsc, random_policy

from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import (
    AgentPolicy,
    Node,
    Policy,
    heuristic_policy,
    load_policy,
    save_policy,
    validate_policy,
)
from macdec_dsl.simulate import simulate

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
TOL = 1e-9

# A tree spec is (option name, {observation index: spec}); reusing one spec OBJECT in several
# places makes the nodes shared (a DAG), which is how the planners store policies.
Spec = tuple[str, dict[int, Any]]


def agent_tree(agent: str, start: dict[int, Spec]) -> AgentPolicy:
    nodes: list[Node] = []
    memo: dict[int, int] = {}

    def build(spec: Spec) -> int:
        if id(spec) in memo:
            return memo[id(spec)]
        option, children = spec
        k = len(nodes)
        nodes.append(Node(option=option))
        memo[id(spec)] = k
        nodes[k].next = {o: build(c) for o, c in children.items()}
        return k

    return AgentPolicy(agent=agent, kind="tree", start={o: build(s) for o, s in start.items()}, nodes=nodes)


def joint(model: CompiledModel, *agents: AgentPolicy) -> Policy:
    return Policy(
        model_hash=model.content_hash(), domain=model.name, horizon=model.horizon, agents=list(agents)
    )


def value(model: CompiledModel, policy: Policy, horizon: int | None = None) -> float:
    validate_policy(policy, model)
    return evaluate_exact(model, policy, horizon=horizon).value


# ============================================================================ Dec-Tiger
# Observation hear: left = 0, right = 1; the initial observation is always `left` (initially).
# Both listening: each agent hears the tiger's side with 0.85, independently. Opening resets.
L, R = 0, 1
P = 0.85
Q = 1 - P


@pytest.fixture(scope="module")
def tiger() -> CompiledModel:
    return compile_path(DOMAINS / "dectiger.mdp")


def listen_tree(depth: int) -> Spec:
    spec: Spec = ("listen", {})
    for _ in range(depth - 1):
        spec = ("listen", {L: spec, R: spec})
    return spec


def both(model: CompiledModel, spec: Spec) -> Policy:
    return joint(model, agent_tree("a1", {L: spec}), agent_tree("a2", {L: spec}))


@pytest.mark.parametrize("h", [1, 2, 3, 4, 5])
def test_dectiger_always_listen(tiger: CompiledModel, h: int) -> None:
    # (listen, listen) costs -2 every step whatever the tiger does.
    assert value(tiger, heuristic_policy(tiger), horizon=h) == pytest.approx(-2 * h, abs=TOL)
    assert value(tiger, both(tiger, listen_tree(h)), horizon=h) == pytest.approx(-2 * h, abs=TOL)


def test_dectiger_h2_optimum_is_listen_listen(tiger: CompiledModel) -> None:
    # The published optimum at h = 2 is -4.000000: listen twice.
    assert value(tiger, both(tiger, listen_tree(2)), horizon=2) == pytest.approx(-4.0, abs=TOL)


def test_dectiger_h2_listen_then_open_opposite(tiger: CompiledModel) -> None:
    # t=0 listen-listen: -2. t=1 each agent opens the door opposite to what it heard; by symmetry
    # take tiger = left: each opens right (correct) w.p. P, left w.p. Q, independently.
    # E = 20 P^2 - 50 Q^2 - 100 * 2PQ = 14.45 - 1.125 - 25.5 = -12.175; total -14.175.
    spec: Spec = ("listen", {L: ("open(right)", {}), R: ("open(left)", {})})
    expected = -2 + 20 * P * P - 50 * Q * Q - 100 * 2 * P * Q
    assert expected == pytest.approx(-14.175, abs=1e-12)
    assert value(tiger, both(tiger, spec), horizon=2) == pytest.approx(expected, abs=TOL)


def test_dectiger_h1_one_opens(tiger: CompiledModel) -> None:
    # a1 opens left, a2 listens: -101 if the tiger is left, 9 if right: 0.5 * (-101 + 9) = -46.
    p = joint(tiger, agent_tree("a1", {L: ("open(left)", {})}), agent_tree("a2", {L: ("listen", {})}))
    assert value(tiger, p, horizon=1) == pytest.approx(-46.0, abs=TOL)


def test_dectiger_h2_open_resets_the_tiger(tiger: CompiledModel) -> None:
    # Both open right at t=0: 0.5 * (-50) + 0.5 * 20 = -15. The tiger is placed uniformly again,
    # and after an opening the observation is uniform noise, so at t=1 each agent opens the door
    # opposite to what it heard, which is a fair coin independent of the tiger: each joint
    # action has probability 1/4: (20 - 50 - 100 - 100) / 4 per tiger side = -57.5.
    spec: Spec = ("open(right)", {L: ("open(right)", {}), R: ("open(left)", {})})
    expected = 0.5 * (-50) + 0.5 * 20 + (20 - 50 - 100 - 100) / 4
    assert value(tiger, both(tiger, spec), horizon=2) == pytest.approx(expected, abs=TOL)


def h3_policy() -> Spec:
    # listen, listen, then open the door opposite to the side heard twice; listen if mixed.
    mixed: Spec = ("listen", {})  # shared by the (L, R) and (R, L) branches: a DAG
    return (
        "listen",
        {
            L: ("listen", {L: ("open(right)", {}), R: mixed}),
            R: ("listen", {L: mixed, R: ("open(left)", {})}),
        },
    )


def test_dectiger_h3_listen_listen_open(tiger: CompiledModel) -> None:
    # t=0, t=1: listen-listen, -2 each. The tiger does not move. Take tiger = left (symmetric):
    # per agent, independently: heard L twice a = P^2 = 0.7225 -> open right (correct),
    # R twice b = Q^2 = 0.0225 -> open left (tiger), mixed c = 2PQ = 0.255 -> listen.
    a, b, c = P * P, Q * Q, 2 * P * Q
    t2 = (
        20 * a * a  # both open right: 20 * 0.52200625 = 10.440125
        - 50 * b * b  # both open left (the tiger): -50 * 0.00050625 = -0.0253125
        - 100 * 2 * a * b  # open different doors: -200 * 0.01625625 = -3.25125
        + 9 * 2 * a * c  # one opens right, the other listens: 18 * 0.1842375 = 3.316275
        - 101 * 2 * b * c  # one opens left (tiger), the other listens: -202 * 0.0057375 = -1.158975
        - 2 * c * c  # both listen: -2 * 0.065025 = -0.13005
    )
    expected = -2 - 2 + t2
    assert expected == pytest.approx(5.1908125, abs=1e-12)
    assert expected == pytest.approx(5.190812, abs=1e-6)  # the published optimum at h = 3
    assert value(tiger, both(tiger, h3_policy()), horizon=3) == pytest.approx(expected, abs=TOL)


def test_dectiger_h3_reach(tiger: CompiledModel) -> None:
    # Nodes in build order: 0 root, 1 after L, 2 L-L (open right), 3 mixed (shared), 4 after R,
    # 5 R-R (open left). Hearing: P(L) = 1/2 at t=1; P(LL) = (P^2 + Q^2)/2 = 0.3725;
    # P(LR) = P(RL) = PQ = 0.1275, so the shared mixed node is entered with 2PQ = 0.255.
    policy = both(tiger, h3_policy())
    result = evaluate_exact(tiger, policy, horizon=3)
    expected = {0: 1.0, 1: 0.5, 2: (P * P + Q * Q) / 2, 3: 2 * P * Q, 4: 0.5, 5: (P * P + Q * Q) / 2}
    for reach in result.reach:
        assert set(reach) == set(expected)
        for node, q in expected.items():
            assert reach[node] == pytest.approx(q, abs=1e-12)


# ============================================================================ layered policies
def layered(model: CompiledModel, names: list[list[str]]) -> Policy:
    """Per agent a chain of option levels (a DAG): level k's node branches on every terminal
    observation of its option to the single node of level k + 1; start covers every initial
    observation. Open-loop in the options, but termination (and so timing) is still per agent."""
    init = initial_masks(model)
    agents = []
    for i, (agent, levels) in enumerate(zip(model.agents, names, strict=True)):
        index = {o.name: m for m, o in enumerate(agent.options)}
        nodes = [Node(option=n) for n in levels]
        for k in range(len(levels) - 1):
            nodes[k].next = {o: k + 1 for o in agent.options[index[levels[k]]].terminal}
        start = {int(o): 0 for o in np.flatnonzero(init[i])}
        agents.append(AgentPolicy(agent=agent.name, kind="tree", start=start, nodes=nodes))
    return joint(model, *agents)


# ============================================================================ Broadcast Channel
# Start: both buffers full. A node that sends alone while holding a message delivers it (+1).
# After a send n1's buffer refills with 0.9; a waiting node with an empty buffer refills with
# its arrival rate (n1: 0.9). The initial observation is channel noise: both values possible.
@pytest.fixture(scope="module")
def broadcast() -> CompiledModel:
    return compile_path(DOMAINS / "broadcast.mdp")


def test_broadcast_heuristic(broadcast: CompiledModel) -> None:
    # n1 always sends, n2 always waits: t=0 delivers 1; afterwards n1 holds a message w.p. 0.9.
    assert initial_masks(broadcast)[0].tolist() == [True, True]
    for h in (1, 2, 3, 4):
        expected = 1 + 0.9 * (h - 1)
        assert value(broadcast, heuristic_policy(broadcast), horizon=h) == pytest.approx(expected, abs=TOL)


def test_broadcast_published_optima(broadcast: CompiledModel) -> None:
    # h=2: n1 sends then n2 sends (n2 kept its message by waiting): 1 + 1 = 2.000000.
    p2 = layered(broadcast, [["send", "wait"], ["wait", "send"]])
    assert value(broadcast, p2, horizon=2) == pytest.approx(2.0, abs=TOL)
    # h=3: send/wait/send for n1, wait/send/wait for n2. n1 holds a message at t=2 unless it
    # failed to refill twice: 1 - 0.1 * 0.1 = 0.99; total 1 + 1 + 0.99 = 2.990000 (published).
    p3 = layered(broadcast, [["send", "wait", "send"], ["wait", "send", "wait"]])
    expected = 1 + 1 + (0.9 + 0.1 * 0.9)
    assert expected == pytest.approx(2.99, abs=1e-12)
    assert value(broadcast, p3, horizon=3) == pytest.approx(expected, abs=TOL)


# ============================================================================ Recycling Robots
@pytest.fixture(scope="module")
def recycling() -> CompiledModel:
    return compile_path(DOMAINS / "recycling.mdp")


def test_recycling_heuristic(recycling: CompiledModel) -> None:
    # Search small when high, recharge when low: a robot never searches while low, so no
    # rescue penalty and the cans factor (1 - p_out) is 1: reward = 2 per robot that is high.
    # P(high): t0 1, t1 0.7 (drains w.p. 0.3), t2 0.7 * 0.7 + 0.3 (recharged) = 0.79. gamma 0.9.
    p_high = [1.0, 0.7, 0.7 * 0.7 + 0.3 * 1.0]
    expected = sum(0.9**t * 2 * 2 * p_high[t] for t in range(3))
    assert expected == pytest.approx(9.0796, abs=1e-12)
    assert value(recycling, heuristic_policy(recycling)) == pytest.approx(expected, abs=TOL)


def test_recycling_big_can_twice(recycling: CompiledModel) -> None:
    # Both search the big can twice. t0 (both high): 5. Each battery drops to low w.p. 0.5,
    # independently. t1: cans 5 * E[1 - 0.3 [low]]^2 = 5 * 0.85^2 = 3.6125; rescue
    # -10 * (0.3 * 0.5 + 0.3 * 0.5) = -3; discounted by 0.9: 0.55125. Total 5.55125.
    t1 = 5 * (1 - 0.3 * 0.5) ** 2 - 10 * 2 * (0.3 * 0.5)
    expected = 5 + 0.9 * t1
    assert expected == pytest.approx(5.55125, abs=1e-12)
    p = layered(recycling, [["search_big", "search_big"], ["search_big", "search_big"]])
    assert value(recycling, p, horizon=2) == pytest.approx(expected, abs=TOL)


# ============================================================================ Meeting in a grid
# r1 starts at (0,0) and waits there (stay: no effort). r2 starts in (0,2), (2,0) or (2,2) with
# 1/3 each and drives to the top-left corner with go_to(top, left), one move per step (success
# 0.8, effort -0.05 per step moving); it stops on arrival (together with r1), then waits.
# From (0,2) or (2,0) it needs 2 successful moves, from (2,2) 4. Meeting pays 1 per step in
# the pre-state; discount 0.95.
@pytest.fixture(scope="module")
def grid() -> CompiledModel:
    return compile_path(DOMAINS / "meeting_grid.mdp")


@pytest.mark.parametrize("h", [3, 4])
def test_meeting_grid_drive_to_corner(grid: CompiledModel, h: int) -> None:
    g = 0.95
    near = 2 / 3  # r2 starts two moves away
    # P(r2 has arrived by step t) from a near corner: at least 2 successes in t trials.
    arrived = {0: 0.0, 1: 0.0, 2: 0.8**2, 3: 0.8**2 + 2 * 0.8 * 0.2 * 0.8}  # 0.64, 0.896
    meet = sum(g**t * near * arrived[t] for t in range(h))
    # r2 moves (effort) at step t unless it has arrived; from the far corner it never arrives.
    effort = sum(g**t * -0.05 * (near * (1 - arrived[t]) + (1 - near)) for t in range(h))
    expected = meet + effort
    assert expected == pytest.approx({3: 0.261695, 4: 0.75657185}[h], abs=1e-9)
    p = layered(grid, [["wait"] * h, ["go_to(top, left)"] + ["wait"] * (h - 1)])
    result = evaluate_exact(grid, p, horizon=h)
    assert result.value == pytest.approx(expected, abs=TOL)
    # r2 enters its first wait node at the step after it arrives (t <= h - 1)
    assert result.reach[1][1] == pytest.approx(near * arrived[h - 1], abs=1e-12)


# ============================================================================ a tiny model with real options
# Multi-step option with a probabilistic stop, a start condition, a per-agent action.
TINY = """
domain tiny;
horizon 2;
discount 1.0;
agents a1, a2;
type Pos = {lo, hi};
type Seen = {see_lo, see_hi};
state x : Pos;
init x ~ {lo: 0.25, hi: 0.75};
action push for a1 { x := if x == lo then hi else lo; }
action wait;
observe o : Seen {
  when x == lo -> {see_lo: 0.75, see_hi: 0.25};
  else -> see_hi;
}
reward high: 1 when x == hi;
reward effort: -0.5 when does(a1, push);
option toggle for a1 {
  start when o == see_lo;
  policy -> push;
  stop when true;
}
option idle for agents {
  policy -> wait;
  stop when o == see_hi;
  stop when o == see_lo with 0.5;
}
"""
LO, HI = 0, 1  # see_lo, see_hi


@pytest.fixture(scope="module")
def tiny() -> CompiledModel:
    return compile_program(load_text(TINY, "tiny.mdp"))


def tiny_policy(model: CompiledModel) -> Policy:
    # a1: toggle when it first sees lo, else idle; after toggle: idle; after idle: toggle if it
    # sees lo (legal there), idle if it sees hi. a2 idles throughout.
    a1 = agent_tree(
        "a1",
        {
            LO: ("toggle", {LO: ("idle", {}), HI: ("idle", {})}),
            HI: ("idle", {LO: ("toggle", {}), HI: ("idle", {})}),
        },
    )
    a2_leaf: Spec = ("idle", {})
    a2_root: Spec = ("idle", {LO: a2_leaf, HI: a2_leaf})
    a2 = agent_tree("a2", {LO: a2_root, HI: a2_root})
    return joint(model, a1, a2)


def test_tiny_hand_value_and_reach(tiny: CompiledModel) -> None:
    # s0: x = lo w.p. 1/4, hi w.p. 3/4. a1 sees lo w.p. 3/4 when x = lo, always hi when x = hi.
    p_lo0 = 0.25
    p_push0 = p_lo0 * 0.75  # a1 toggles at t=0: 0.1875
    t0 = (1 - p_lo0) * 1 - 0.5 * p_push0  # 0.75 - 0.09375
    p_hi1 = (1 - p_lo0) + p_push0  # pushing from lo gives hi: 0.9375
    # a1 idles at t=0 iff it saw hi: x0 = lo (0.25 * 0.25 = 0.0625) or x0 = hi (0.75).
    # idle stops w.p. 1/2 on seeing lo (only possible from x1 = lo, i.e. x0 = lo: 0.75), and
    # then toggle pushes at t=1; otherwise idle continues (wait) or a1 idles.
    p_idle_lo = p_lo0 * 0.25  # 0.0625
    p_push1 = p_idle_lo * 0.75 * 0.5  # 0.0234375
    t1 = p_hi1 * 1 - 0.5 * p_push1
    expected = t0 + t1
    assert expected == pytest.approx(1.58203125, abs=1e-12)
    policy = tiny_policy(tiny)
    result = evaluate_exact(tiny, policy)
    assert result.value == pytest.approx(expected, abs=TOL)
    # a1 nodes: 0 toggle, 1 toggle->lo idle, 2 toggle->hi idle, 3 idle, 4 idle->lo toggle,
    # 5 idle->hi idle. After a push x1 = hi, so node 1 is never entered.
    p_idle_hi = (1 - p_lo0) + p_idle_lo * 0.25  # idle stops on hi: 0.75 + 0.015625
    a1 = {0: p_push0, 2: p_push0, 3: 1 - p_push0, 4: p_push1, 5: p_idle_hi}
    assert set(result.reach[0]) == set(a1)
    for node, q in a1.items():
        assert result.reach[0][node] == pytest.approx(q, abs=1e-12)
    # a2 (nodes 0 root, 1 leaf): its idle stops unless it sees lo (x1 = lo: 0.0625) and does not
    # stop (1/2): 1 - 0.0625 * 0.75 * 0.5.
    assert result.reach[1] == pytest.approx({0: 1.0, 1: 1 - p_idle_lo * 0.75 * 0.5}, abs=1e-12)


# ============================================================================ policy files
def test_policy_round_trip(tmp_path: Path, tiger: CompiledModel) -> None:
    policy = random_policy(tiger, 3, np.random.default_rng(7))
    path = tmp_path / "p.policy.json"
    save_policy(policy, path)
    data = json.loads(path.read_text(encoding="utf-8"))  # plain JSON text
    assert data["format"] == "macdec-policy" and data["version"] == 1
    loaded = load_policy(path, tiger)
    assert loaded == policy
    assert evaluate_exact(tiger, loaded).value == evaluate_exact(tiger, policy).value


def test_load_never_unpickles(tmp_path: Path, tiger: CompiledModel, monkeypatch: pytest.MonkeyPatch) -> None:
    policy = both(tiger, listen_tree(3))
    path = tmp_path / "p.policy.json"
    save_policy(policy, path)

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("load_policy used pickle")

    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "Unpickler", forbidden)
    assert load_policy(path, tiger) == policy
    # A pickle of the same policy is refused, not executed.
    bad = tmp_path / "p.pickle"
    bad.write_bytes(pickle.dumps(policy.model_dump()))
    with pytest.raises(MacdecError, match=r"cannot read policy|is not a macdec policy file"):
        load_policy(bad, tiger)


def test_invalid_illegal_child(tiny: CompiledModel) -> None:
    # toggle starts only when a1 sees lo; entering it under hi is illegal.
    a1 = agent_tree("a1", {LO: ("idle", {LO: ("idle", {}), HI: ("toggle", {})}), HI: ("idle", {})})
    a2 = agent_tree("a2", {LO: ("idle", {}), HI: ("idle", {})})
    with pytest.raises(
        MacdecError, match=r"node 2 \(toggle\) is entered under observation 1, where it cannot start"
    ):
        validate_policy(joint(tiny, a1, a2), tiny)
    a1 = agent_tree("a1", {LO: ("idle", {}), HI: ("toggle", {})})  # illegal at the start too
    with pytest.raises(
        MacdecError, match=r"node 1 \(toggle\) is entered under observation 1, where it cannot start"
    ):
        validate_policy(joint(tiny, a1, a2), tiny)


def test_invalid_missing_terminal_observation(tiger: CompiledModel) -> None:
    spec: Spec = ("listen", {L: ("listen", {})})  # no branch for `right`
    with pytest.raises(
        MacdecError, match=r"agent a1: node 0 \(listen\) does not cover terminal observation\(s\) \[1\]"
    ):
        validate_policy(both(tiger, spec), tiger)


def test_invalid_non_terminal_branch(tiny: CompiledModel) -> None:
    tiny2 = compile_program(load_text(TINY.replace("stop when o == see_lo with 0.5;", ""), "tiny2.mdp"))
    a1 = agent_tree("a1", {LO: ("idle", {LO: ("idle", {}), HI: ("idle", {})}), HI: ("idle", {})})
    a2 = agent_tree("a2", {LO: ("idle", {}), HI: ("idle", {})})
    with pytest.raises(MacdecError, match=r"node 0 branches on non-terminal observation\(s\) \[0\]"):
        validate_policy(joint(tiny2, a1, a2), tiny2)


def test_invalid_model_hash(tmp_path: Path, tiger: CompiledModel, tiny: CompiledModel) -> None:
    policy = both(tiger, listen_tree(2)).model_copy(update={"model_hash": "0" * 64})
    with pytest.raises(MacdecError, match="made for a different model \\(model hash mismatch\\)"):
        validate_policy(policy, tiger)
    # the same through a file, and a policy of another model
    path = tmp_path / "p.policy.json"
    save_policy(both(tiger, listen_tree(2)), path)
    with pytest.raises(MacdecError, match="model hash mismatch"):
        load_policy(path, tiny)


def test_invalid_cycle_in_tree(tiger: CompiledModel) -> None:
    loop = AgentPolicy(
        agent="a1", kind="tree", start={L: 0}, nodes=[Node(option="listen", next={L: 0, R: 0})]
    )
    other = agent_tree("a2", {L: listen_tree(2)})
    with pytest.raises(
        MacdecError, match=r"agent a1: a policy tree must not contain a cycle \(use kind 'fsc'\)"
    ):
        validate_policy(joint(tiger, loop, other), tiger)
    # as a controller the same loop is fine: always listen
    fsc = loop.model_copy(update={"kind": "fsc"})
    policy = joint(tiger, fsc, fsc.model_copy(update={"agent": "a2"}))
    assert value(tiger, policy, horizon=4) == pytest.approx(-8.0, abs=TOL)


def test_policy_that_ends_too_early(tiger: CompiledModel) -> None:
    with pytest.raises(MacdecError, match="ends before the horizon"):
        evaluate_exact(tiger, both(tiger, listen_tree(2)), horizon=3)


# ============================================================================ random legal policies
@pytest.mark.parametrize("name", sorted(p.name for p in DOMAINS.glob("*.mdp")))
def test_random_policies_are_legal(name: str) -> None:
    model = compile_path(DOMAINS / name)
    rng = np.random.default_rng(3)
    tree = random_policy(model, model.horizon, rng, width=4)
    validate_policy(tree, model)
    assert all(a.kind == "tree" for a in tree.agents)
    fsc = random_fsc(model, 3, rng)
    validate_policy(fsc, model)
    assert all(a.kind == "fsc" and len(a.nodes) >= 3 for a in fsc.agents)
    # depth >= horizon: the tree reaches the horizon (the simulator raises otherwise)
    simulate(model, tree, episodes=200, seed=0)
