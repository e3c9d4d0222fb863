"""The paper's warehouse scenarios end to end (issue 6): compile, plan with O-MBDP, generate
the controllers, run 1,000 episodes of the generated code and measure what the robots do.

The planner runs with the settings ``macdec solve`` uses (they are also bench/warehouse.py's,
which prints the full tables); planning is deterministic per seed, so the figures here are the
bench's. What is asserted is what the issue asks and the planner achieves; docs/warehouse.md
reports the rest. Scenario 2 is issue 17's model (signals from the waiting room only, the
depot contents independent per depot); there signalling does not pay (docs/warehouse.md), so
what is asserted is the model and that finding.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Any

import pytest

from macdec_dsl.cases import init_cases
from macdec_dsl.generate import generate
from macdec_dsl.model import CompiledModel
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import Policy, heuristic_policy
from macdec_dsl.run_controllers import simulate_controllers
from macdec_dsl.simulate import simulate
from macdec_dsl.solve import solve

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
sys.path.insert(0, str(DOMAINS.parent / "bench"))  # bench/warehouse_hand.py, bench/behaviour.py

import behaviour as B  # noqa: E402

EPISODES = 1000  # generated-controller episodes per scenario (the minimum)
VALUE_EPISODES = 10_000


@functools.cache
def planned(name: str) -> tuple[CompiledModel, Policy]:
    model = compile_path(DOMAINS / f"warehouse_{name}.mdp")
    return model, solve(model, "o-mbdp", seed=0, samples=VALUE_EPISODES)


@functools.cache
def controller_run(name: str, folder: str) -> tuple[CompiledModel, list[list[dict[str, Any]]]]:
    model, policy = planned(name)
    generate(policy, model, Path(folder), command="pytest tests/test_warehouse.py")
    run = simulate_controllers(model, Path(folder), episodes=EPISODES, seed=0, trace=EPISODES)
    return model, run.traces


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("warehouse")


@pytest.mark.parametrize("name", ["nocomm2", "nocomm", "localcomm", "signal"])
def test_planned_policy_beats_the_heuristic_with_separate_intervals(name: str) -> None:
    model, policy = planned(name)
    assert policy.planner["stages"] == 6 and policy.planner["tail"] == "heuristic"
    heuristic = simulate(model, heuristic_policy(model), episodes=VALUE_EPISODES, seed=0)
    mine = simulate(model, policy, episodes=VALUE_EPISODES, seed=0)
    assert mine.mean - mine.ci95 > heuristic.mean + heuristic.ci95, (mine.mean, heuristic.mean)


@pytest.mark.parametrize(("name", "min_large_drops"), [("nocomm2", 200), ("nocomm", 500)])
def test_scenario1_split_wait_and_carry_together(out_dir: Path, name: str, min_large_drops: int) -> None:
    """Each robot's first trip goes to a depot of its own (>= 90% of episodes); a robot alone
    at a large box waits; large boxes are dropped by two robots together. With two robots
    (warehouse_nocomm2's own contents: small boxes in both depots, or one large box with the
    other depot empty) the partner that finds its depot empty comes over; a large box is in a
    third of the orders only, hence fewer large drops."""
    model, traces = controller_run(name, str(out_dir / name))
    records = B.decisions(model, traces)
    split = B.first_moves_split(records, episodes=EPISODES)
    assert split.total == EPISODES and split.fraction is not None and split.fraction >= 0.9
    waits = B.alone_at_large_waits(records)
    assert waits.total >= 100 and waits.fraction is not None and waits.fraction > 0.5
    together = B.large_deliveries_together(model, traces)
    assert together.total >= min_large_drops and together.hits == together.total


def test_scenario2_contents_are_independent_per_depot() -> None:
    """Issue 17: each depot holds a large box (0.4), two small boxes (0.4) or nothing (0.2),
    independently of the other (warehouse/contents_independent.mdp): nine cases, each the
    product of its depots' probabilities."""
    model = compile_path(DOMAINS / "warehouse_localcomm.mdp")
    cases = init_cases(model, ["small_box", "large_box"])
    marginal = {"large": 0.4, "small": 0.4, "empty": 0.2}

    def holds(values: dict[str, str], depot: str, large: str, smalls: tuple[str, str]) -> str:
        here = f"in_{depot}"
        if values[large] == here:
            assert all(values[s] == "delivered" for s in smalls)  # a large box, no small ones
            return "large"
        if values[smalls[0]] == here:
            assert all(values[s] == here for s in smalls)  # two small boxes
            return "small"
        assert all(values[s] == "delivered" for s in (large, *smalls))
        return "empty"

    seen = set()
    for case in cases:
        one = holds(case.values, "depot1", "large_box[1]", ("small_box[1]", "small_box[2]"))
        two = holds(case.values, "depot2", "large_box[2]", ("small_box[3]", "small_box[4]"))
        assert case.probability == pytest.approx(marginal[one] * marginal[two], abs=1e-12)
        seen.add((one, two))
    assert len(cases) == 9 and len(seen) == 9


def test_scenario2_signals_only_in_the_waiting_room(out_dir: Path) -> None:
    """Issue 17: "the signaling macro-actions are applicable in the waiting room" (their
    initiation sets), so every signal the generated controllers send, and every hearing, is
    in the waiting room."""
    model, traces = controller_run("localcomm", str(out_dir / "localcomm"))
    where = model.agents[0].observations[0]
    for option in model.agents[0].options:
        if option.name in ("signal1", "signal2"):
            starts = {
                where.values[k // (len(option.init) // len(where.values))]
                for k, ok in enumerate(option.init)
                if ok
            }
            assert starts == {"waiting"}, option.name
    records = B.decisions(model, traces)
    sent = [d for d in records if d.option in ("signal1", "signal2")]
    assert sent and all(d.obs["where"] == "waiting" for d in sent)
    for trace in traces:
        for row in trace:
            for i, x in enumerate(row["agents"]):
                obs = B.observation_values(model.agents[i], x["observation"])
                assert obs["heard"] == "silence" or obs["where"] == "waiting"


def test_scenario2_hand_signalling_is_below_the_best_silent_policy() -> None:
    """Issue 17's question, measured (bench/warehouse_hand.py): on this model the hand-written
    signalling policy C-w (a robot that sees a large box in its depot walks to the waiting
    room, signals that depot and goes back; r3 waits there and follows) is worth less than the
    best hand-written silent policy NC-A, with separate 95% intervals."""
    import warehouse_hand as hand

    model = compile_path(DOMAINS / "warehouse_localcomm.mdp")
    value = {}
    for name in ("NC-A", "C-w"):
        explorers, hook, _ = hand.LOCALCOMM_POLICIES[name]
        value[name] = hand.evaluate(model, hand.engine(explorers, hook), name, 2000, 0, hand.Know())
    silent, signals = value["NC-A"], value["C-w"]
    assert silent["mean"] - silent["ci95"] > signals["mean"] + signals["ci95"], value


def test_scenario3_a_colour_means_large_boxes_here_and_lights_are_answered(out_dir: Path) -> None:
    """The planner's convention (which colour is its choice; with seed 0 it is blue): one colour
    is set (>= 100 times) almost only (>= 80%) by a robot that sees the large boxes in that
    depot; most robots in the waiting room that see a light turn it off and go to a lit depot.
    (With seed 0 the other colour, red, mostly follows seeing nothing: docs/warehouse.md.)"""
    model, traces = controller_run("signal", str(out_dir / "signal"))
    records = B.decisions(model, traces)
    saw_large = B.light_saw_large(B.light_table(records))
    used = {colour: rate for colour, rate in saw_large.items() if rate.total >= 100}
    assert used, saw_large
    large = max(used, key=lambda colour: used[colour].fraction or 0.0)
    assert (used[large].fraction or 0.0) >= 0.8, saw_large
    response = B.light_response(records)
    assert response.total >= 100 and response.fraction is not None and response.fraction > 0.5
