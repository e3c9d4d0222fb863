"""O-MBDP over option stages with the heuristic as the tail (planners/staged.py).

The staged planner is what ``macdec solve`` uses on models too large for flat tensors; here it
is forced onto small models (``flat_limit=0``) so its policies can be evaluated exactly and
compared with the heuristic they are built on.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from macdec_dsl.exact import evaluate_exact
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners.ombdp import Settings, solve_ombdp
from macdec_dsl.planners.staged import tail_level
from macdec_dsl.policy import heuristic_policy, validate_policy

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
QUICK = dict(flat_limit=0, samples=100, restarts=1, iterations=3, max_trees=2, episodes=500)


def staged(name: str, horizon: int, stages: int, seed: int = 0):  # type: ignore[no-untyped-def]
    model = compile_path(DOMAINS / f"{name}.mdp")
    result = solve_ombdp(model, horizon=horizon, settings=Settings(stages=stages, seed=seed, **QUICK))
    return model, result


def test_tail_is_the_heuristic_controller() -> None:
    model = compile_path(DOMAINS / "meeting_grid.mdp")
    agent = model.agents[0]
    tail = tail_level(agent)
    assert tail.option.tolist() == list(range(len(agent.options)))
    assert agent.heuristic is not None
    assert tail.child.tolist() == agent.heuristic[1:]


@pytest.mark.parametrize("seed", [0, 1])
def test_staged_policy_beats_its_heuristic_exactly(seed: int) -> None:
    """Dec-Tiger's heuristic listens forever (-2 per step): three planned stages above it
    listen, then open the door the growls point away from."""
    name, horizon, heuristic_value = "dectiger", 6, -12.0
    model, result = staged(name, horizon, stages=3, seed=seed)
    policy = result.policy
    validate_policy(policy, model)
    assert all(a.kind == "fsc" for a in policy.agents)
    assert policy.planner["stages"] == 3 and policy.planner["tail"] == "heuristic"
    assert evaluate_exact(model, heuristic_policy(model), horizon=horizon).value == pytest.approx(
        heuristic_value
    )
    value = evaluate_exact(model, policy, horizon=horizon).value
    assert value > heuristic_value + 5.0
    # the reported value is a simulation of the returned policy on fresh episodes
    assert abs(policy.value["value"] - value) < 3.0


def test_staged_policy_runs_into_the_heuristic_nodes() -> None:
    """Below the planned stages every agent follows its heuristic: the last nodes of each
    controller are the heuristic's own option nodes, with the heuristic's successors."""
    model, result = staged("meeting_grid", 8, stages=2)
    heuristic = heuristic_policy(model)
    for agent, planned, hand in zip(model.agents, result.policy.agents, heuristic.agents, strict=True):
        hand_next = {n.option: n.next for n in hand.nodes}
        tail = [n for n in planned.nodes if n.option in hand_next and _closed(planned, n)]
        assert tail, agent.name
        for node in tail:
            assert {o: planned.nodes[c].option for o, c in node.next.items()} == {
                o: hand.nodes[c].option for o, c in hand_next[node.option].items()
            }


def _closed(policy, node) -> bool:  # type: ignore[no-untyped-def]
    """A node on a cycle (only the heuristic tail has cycles in a staged policy)."""
    seen, stack = set(), list(node.next.values())
    while stack:
        k = stack.pop()
        if policy.nodes[k] is node:
            return True
        if k in seen:
            continue
        seen.add(k)
        stack.extend(policy.nodes[k].next.values())
    return False


def test_staged_planner_is_deterministic_per_seed() -> None:
    _, first = staged("dectiger", 5, stages=2, seed=3)
    _, second = staged("dectiger", 5, stages=2, seed=3)
    assert first.policy.model_dump_json() == second.policy.model_dump_json()


def test_a_further_pass_plans_at_points_of_the_first_policy_and_the_better_is_returned() -> None:
    """passes=2: the second pass takes its points from rollouts of the first pass's policy;
    the policy returned is the pass with the higher mean on common fresh episodes, and its
    exact value is at least as good as the heuristic's by the margin of one pass."""
    from macdec_dsl.planners.ombdp import StageSettings

    model = compile_path(DOMAINS / "dectiger.mdp")
    settings = Settings(stages=3, seed=0, stage=StageSettings(passes=2), **QUICK)
    result = solve_ombdp(model, horizon=6, settings=settings)
    stats = result.stats
    assert stats["passes"] == 2 and len(stats["pass_values"]) == 2
    best = max(range(2), key=lambda j: (stats["pass_values"][j], -j))
    assert stats["pass_chosen"] == best + 1
    assert result.policy.value["value"] == pytest.approx(stats["pass_values"][best])
    assert result.policy.planner["stage_effort"]["passes"] == 2
    assert evaluate_exact(model, result.policy, horizon=6).value > -12.0 + 5.0
