"""O-MBDP on a user's model whose options last several steps (tests/fixtures/rovers.mdp).

Its options have ten terminal observations each, so an exact best response would enumerate
5^10 candidate trees: O-MBDP answers those responses by Monte Carlo. The policy it returns
must still carry its exact value (the top level is valued again on the kernel), be complete
(every kept level has a tree for every observation an option may start under), and small
settings must not break the search (--max-trees 1).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from macdec_dsl.exact import evaluate_exact
from macdec_dsl.model import CompiledModel
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners.gdice import GDiceSettings
from macdec_dsl.planners.joint import cover_specs
from macdec_dsl.planners.trees import leaves
from macdec_dsl.policy import validate_policy
from macdec_dsl.solve import solve

ROVERS = Path(__file__).parent / "fixtures" / "rovers.mdp"


@pytest.fixture(scope="module")
def rovers() -> CompiledModel:
    return compile_path(ROVERS)


@pytest.mark.parametrize("horizon", [6, 7])
def test_recorded_value_is_the_policys_exact_value(rovers: CompiledModel, horizon: int) -> None:
    # before the fix: h=6 recorded -1.1197 (a Monte Carlo estimate) for a policy worth -1.2367
    policy = solve(rovers, "o-mbdp", horizon=horizon)
    assert policy.value is not None and policy.value["kind"] == "exact"
    exact = evaluate_exact(rovers, policy, horizon=horizon).value
    assert policy.value["value"] == pytest.approx(exact, abs=1e-9, rel=0.0)
    validate_policy(policy, rovers)


def test_one_tree_per_level_plans_a_complete_policy(rovers: CompiledModel) -> None:
    # before the fix: an empty candidate set ("argmax of an empty sequence"), exit 3
    policy = solve(rovers, "o-mbdp", horizon=3, max_trees=1)
    validate_policy(policy, rovers)
    assert policy.value is not None
    assert policy.value["value"] == pytest.approx(
        evaluate_exact(rovers, policy, horizon=3).value, abs=1e-9, rel=0.0
    )


def test_cover_adds_a_tree_for_every_startable_observation(rovers: CompiledModel) -> None:
    agent = rovers.agents[0]
    names = [o.name for o in agent.options]
    at_c = names.index("go_to(c)")
    kept = [(at_c, tuple([-1] * agent.n_obs))]
    extra = cover_specs(agent, kept, None)
    startable = [o for o in range(agent.n_obs) if any(opt.init[o] for opt in agent.options)]
    covered = {o for m, _ in kept + extra for o in range(agent.n_obs) if agent.options[m].init[o]}
    assert covered >= set(startable)
    # go_to(c) cannot start at c: the lowest option that can (go_to(base)) is added, once
    assert [names[m] for m, _ in extra] == ["go_to(base)"]
    # above a level, the added tree's children are the first legal trees of that level
    below = leaves(agent)
    (m, child), *_ = cover_specs(agent, kept, below)
    for t in agent.options[m].terminal:
        assert agent.options[int(below.option[child[t]])].init[t]


def test_auto_keeps_the_better_of_gdice_and_ombdp_on_a_small_model(rovers: CompiledModel) -> None:
    # rovers has no heuristic: G-DICE's controllers start at random and plan far below O-MBDP
    policy = solve(rovers, horizon=6, options=GDiceSettings(iterations=10))
    values = policy.planner["auto_values"]
    assert set(values) == {"g-dice", "o-mbdp"}
    kept = max(values, key=lambda name: values[name])
    assert values[kept] > min(values.values())
    assert policy.planner["name"] == kept
    assert policy.planner["chosen_by"].endswith(f"{kept} kept")
    assert policy.value is not None and policy.value["kind"] == "exact"
    assert policy.value["value"] == pytest.approx(values[kept], abs=1e-9)
    assert policy.value["value"] == pytest.approx(evaluate_exact(rovers, policy, horizon=6).value, abs=1e-9)
