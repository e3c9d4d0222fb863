"""macdec_dsl.behaviour: exact counts on hand-written traces, and the heuristic controllers of
the two-robot warehouse measured by simulation."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from macdec_dsl.generate import generate
from macdec_dsl.model import CompiledModel
from macdec_dsl.observations import describe_obs
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.run_controllers import simulate_controllers

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import behaviour as B

DOMAINS = Path(__file__).resolve().parent.parent / "domains"


@pytest.fixture(scope="module")
def models() -> dict[str, CompiledModel]:
    return {
        name: compile_path(DOMAINS / f"warehouse_{name}.mdp")
        for name in ("nocomm2", "nocomm", "localcomm", "signal")
    }


def obs(model: CompiledModel, i: int, **values: str) -> str:
    """The observation text of agent i: the given values, the first value of every other
    variable (where=depot1, see_small=false, load=empty, heard=silence, light1=dark...)."""
    agent = model.agents[i]
    index = 0
    for var in agent.observations:
        value = values.pop(var.name, var.values[0])
        index = index * len(var.values) + var.values.index(value)
    assert not values, f"unknown observation variables {sorted(values)}"
    text = describe_obs(agent, index)
    assert B.observation_values(agent, index) == B.observation_values(agent, text)
    return text


def row(model: CompiledModel, t: int, *entries: tuple[str, str, bool, dict[str, str]]) -> dict[str, Any]:
    """One trace row; per agent (option, action, started, observation values)."""
    return {
        "t": t,
        "agents": [
            {
                "agent": model.agents[i].name,
                "option": option,
                "action": action,
                "observation": obs(model, i, **values),
                "started": started,
                "state": option,
            }
            for i, (option, action, started, values) in enumerate(entries)
        ],
        "reward": -1.0,
    }


def go(depot: str, where: str = "dropoff", started: bool = True) -> tuple[str, str, bool, dict[str, str]]:
    return (f"go_to({depot})", f"move({depot})", started, {"where": where})


# ---- generic ---------------------------------------------------------------------------------


def test_observation_values_decodes_index_and_text(models: dict[str, CompiledModel]) -> None:
    agent = models["localcomm"].agents[0]
    text = obs(models["localcomm"], 0, where="waiting", heard="sig2", load="small")
    assert B.observation_values(agent, text) == {
        "where": "waiting",
        "see_small": "false",
        "see_large": "false",
        "load": "small",
        "others_here": "false",
        "heard": "sig2",
    }
    with pytest.raises(Exception, match="does not belong"):
        B.observation_values(models["nocomm2"].agents[0], text)


def test_decisions_records_starts_previous_visit_and_team(models: dict[str, CompiledModel]) -> None:
    m = models["nocomm2"]
    trace = [
        row(m, 0, go("depot1"), go("depot2")),
        row(m, 1, go("depot1", "depot1", False), go("depot2", "drop_door", False)),
        row(
            m,
            2,
            ("pick_up_large", "pick_large", True, {"where": "depot1", "see_large": "true"}),
            go("depot2", "waiting", False),
        ),
        row(
            m,
            3,
            ("pick_up_small", "pick_small", True, {"where": "depot1", "see_small": "true"}),
            go("depot2", "hall_e", False),
        ),
        row(m, 4, go("depot2", "d1_door"), go("depot2", "d2_door", False)),
    ]
    recs = B.decisions(m, [trace])
    assert [(d.agent, d.t, d.option, d.previous) for d in recs] == [
        ("r1", 0, "go_to(depot1)", None),
        ("r2", 0, "go_to(depot2)", None),
        ("r1", 2, "pick_up_large", "go_to(depot1)"),
        ("r1", 3, "pick_up_small", "pick_up_large"),
        ("r1", 4, "go_to(depot2)", "pick_up_small"),
    ]
    first, _, wait, small, leave = recs
    assert first.first and first.visit is None and first.seen == "no depot yet"
    assert wait.obs["see_large"] == "true" and wait.team == {"r1": "pick_up_large", "r2": "go_to(depot2)"}
    assert wait.team_where == {"r1": "depot1", "r2": "waiting"} and wait.team_started == frozenset({"r1"})
    assert small.visit == B.Visit("depot1", True, True, True, False, 1, 3)
    assert leave.visit == small.visit and leave.seen == "depot1: small+large"
    assert len(leave.history) == 5 and leave.history[1]["where"] == "depot1"
    # without "started" (policy traces) an option starts where it changes
    for r in trace:
        for e in r["agents"]:
            del e["started"]
    assert [(d.agent, d.t) for d in B.decisions(m, [trace])] == [(d.agent, d.t) for d in recs]


def test_crosstab_counts_and_frequencies() -> None:
    records = [{"a": "x", "b": 1}, {"a": "x", "b": 2}, {"a": "x", "b": 2}, {"a": "y", "b": 2}]
    table = B.crosstab(records, "a", "b", rows=["x", "y", "z"])
    assert table.rows == ["x", "y", "z"] and table.cols == ["1", "2"]
    assert (table.count("x", "2"), table.count("z", "1"), table.total) == (2, 0, 4)
    assert table.row_freq("x", "2") == pytest.approx(2 / 3) and table.row_freq("z", "1") == 0.0
    assert table.col_freq("y", "2") == pytest.approx(1 / 3)
    assert table.to_dict()["counts"] == {"x": {"1": 1, "2": 2}, "y": {"1": 0, "2": 1}, "z": {"1": 0, "2": 0}}
    assert table.format().startswith("a \\ b") and "2 (67%)" in table.format()
    empty = B.crosstab([], lambda r: r, lambda r: r)
    assert empty.total == 0 and "no events" in empty.format()


# ---- scenario 1 --------------------------------------------------------------------------------


def test_first_moves_split_two_and_three_robots(models: dict[str, CompiledModel]) -> None:
    m2 = models["nocomm2"]
    traces = [
        [row(m2, 0, go("depot1"), go("depot2"))],  # split
        [row(m2, 0, go("depot1"), go("depot1"))],  # not split
        [
            row(m2, 0, ("pick_up_small", "wait", True, {"where": "dropoff"}), go("depot2")),
            row(m2, 1, go("depot1", "dropoff"), go("depot2", "drop_door", False)),  # split, later start
        ],
    ]
    rate = B.first_moves_split(B.decisions(m2, traces))
    assert (rate.hits, rate.total, rate.fraction) == (2, 3, pytest.approx(2 / 3))
    assert rate.detail["patterns"] == {"depot1,depot1": 1, "depot1,depot2": 2}
    four = B.first_moves_split(B.decisions(m2, traces), episodes=4)  # episode 3: no record at all
    assert (four.hits, four.total, four.detail["patterns"]["-,-"]) == (2, 4, 1)

    m3 = models["nocomm"]
    traces3 = [
        [row(m3, 0, go("depot1"), go("depot1"), go("depot2"))],
        [row(m3, 0, go("depot2"), go("depot2"), go("depot2"))],
    ]
    rate3 = B.first_moves_split(B.decisions(m3, traces3))
    assert (rate3.hits, rate3.total) == (1, 2)

    ml = models["localcomm"]
    traces_l = [
        [
            row(ml, 0, go("waiting"), go("waiting"), go("waiting")),
            row(ml, 1, go("depot1", "waiting"), go("depot2", "waiting"), go("waiting", "drop_door", False)),
        ]
    ]
    rate_l = B.first_moves_split(B.decisions(ml, traces_l))
    assert (rate_l.hits, rate_l.detail["patterns"]) == (1, {"depot1,depot2,-": 1})
    assert B.first_moves_split([]).total == 0 and B.first_moves_split([]).fraction is None


def test_alone_at_large_waits(models: dict[str, CompiledModel]) -> None:
    m = models["nocomm2"]
    large = {"where": "depot2", "see_large": "true"}
    trace = [
        row(m, 0, ("pick_up_large", "pick_large", True, large), ("pick_up_large", "pick_large", True, large)),
        row(
            m,
            1,
            ("go_to(depot1)", "move(depot1)", True, large),  # alone, leaves
            ("pick_up_large", "pick_large", True, {**large, "others_here": "true"}),  # not alone
        ),
        row(
            m,
            2,
            ("pick_up_large", "pick_large", True, {**large, "load": "small"}),  # not empty-handed
            ("pick_up_large", "pick_large", True, {"where": "depot2"}),  # sees no large box
        ),
    ]
    rate = B.alone_at_large_waits(B.decisions(m, [trace]))
    assert (rate.hits, rate.total) == (2, 3)
    assert rate.detail["options"] == {"go_to(depot1)": 1, "pick_up_large": 2}
    assert B.alone_at_large_waits([]).total == 0


def test_large_deliveries_together(models: dict[str, CompiledModel]) -> None:
    m = models["nocomm"]
    at = {"where": "dropoff", "load": "large"}
    drop = ("drop_box", "drop", True, at)
    idle = ("go_to(depot1)", "move(depot1)", True, {"where": "dropoff"})
    traces = [
        [
            row(m, 0, drop, idle, ("drop_box", "wait", True, at)),  # one drops: an attempt, alone
            row(m, 1, drop, idle, drop),  # two drop: a delivery
            row(m, 2, ("drop_box", "drop", True, {"where": "dropoff", "load": "small"}), idle, idle),
        ],
        [row(m, 0, drop, drop, drop)],
        [row(m, 0, idle, idle, idle)],
    ]
    rate = B.large_deliveries_together(m, traces)
    assert (rate.hits, rate.total) == (2, 3)
    assert rate.detail == {
        "deliveries": 2,
        "lone_attempts": 1,
        "episodes_with_delivery": 2,
        "episodes": 3,
        "by_robots": {"1": 1, "2": 1, "3": 1},
    }
    assert B.large_deliveries_together(m, []).total == 0


# ---- scenario 2 --------------------------------------------------------------------------------


def test_signal_table_and_response(models: dict[str, CompiledModel]) -> None:
    m = models["localcomm"]
    room = {"where": "waiting"}
    wait = ("wait_room", "wait", False, room)
    episode1 = [
        row(
            m, 0, ("pick_up_large", "pick_large", True, {"where": "depot1", "see_large": "true"}), wait, wait
        ),
        row(m, 1, go("waiting", "depot1"), wait, wait),
        row(m, 2, ("signal1", "send1", True, room), wait, go("depot2", "hall_e")),
        # r2 hears signal 1 from r1 (same place); r3 elsewhere hears nothing
        row(m, 3, ("wait_room", "wait", True, room), go("depot1", "waiting"), go("depot2", "d2_door", False)),
    ]
    episode2 = [
        row(
            m, 0, wait, wait, ("pick_up_small", "pick_small", True, {"where": "depot2", "see_small": "true"})
        ),
        row(m, 1, wait, wait, go("waiting", "depot2")),
        row(m, 2, wait, wait, ("signal2", "send2", True, room)),
        row(
            m,
            3,
            ("wait_room", "wait", False, {**room, "heard": "sig2"}),  # hears, keeps waiting: no move
            ("go_to(dropoff)", "move(dropoff)", True, {**room, "heard": "sig2"}),
            ("signal1", "send1", True, room),  # signal 1 from a robot last in depot 2
        ),
        row(
            m,
            4,
            ("wait_room", "wait", False, {**room, "heard": "sig1"}),
            ("go_to(depot1)", "move(depot1)", True, {**room, "heard": "sig1"}),
            ("wait_room", "wait", True, room),
        ),
        row(m, 5, ("go_to(depot2)", "move(depot2)", True, room), go("depot1", "hall_w", False), wait),
    ]
    episode1[3]["agents"][1]["observation"] = obs(m, 1, where="waiting", heard="sig1")
    traces = [episode1, episode2]
    recs = B.decisions(m, traces)
    table = B.signal_table(recs)
    assert table.rows == ["signal1", "signal2"]
    assert table.counts == {
        "signal1": {"depot1: large": 1, "depot2: small": 1},
        "signal2": {"depot2: small": 1},
    }
    assert table.col_freq("signal1", "depot2: small") == 0.5
    response = B.signal_response(m, traces, recs)
    assert response["meaning"] == {"signal1": "depot1", "signal2": "depot2"}  # depot1 wins the tie by order
    t = response["table"]
    # hearings: ep1 r2 sig1 -> depot1; ep2 r1 sig2 -> (hears sig1 at t=4) none; r2 sig2 -> (hears sig1) none;
    # ep2 r1 sig1 -> depot2; ep2 r2 sig1 -> depot1
    assert t.counts == {"signal1": {"depot1": 2, "depot2": 1}, "signal2": {"none": 2}}
    assert (response["follows"].hits, response["follows"].total) == (2, 5)
    assert (response["sender_depot"].hits, response["sender_depot"].total) == (2, 5)


def test_signal_measures_without_signals(models: dict[str, CompiledModel]) -> None:
    m = models["nocomm2"]
    traces = [[row(m, 0, go("depot1"), go("depot2"))]]
    recs = B.decisions(m, traces)
    table = B.signal_table(recs)
    assert table.total == 0 and table.rows == ["signal1", "signal2"]
    response = B.signal_response(m, traces, recs)
    assert response["table"].total == 0 and response["follows"].total == 0
    assert response["meaning"] == {"signal1": None, "signal2": None}
    assert B.light_table(recs).total == 0 and B.light_response(recs).total == 0


# ---- scenario 3 --------------------------------------------------------------------------------


def test_light_table_and_response(models: dict[str, CompiledModel]) -> None:
    m = models["signal"]
    large1 = {"where": "depot1", "see_large": "true"}
    small2 = {"where": "depot2", "see_small": "true"}
    trace = [
        row(
            m,
            0,
            ("pick_up_large", "pick_large", True, large1),
            ("light_on(red)", "set_light(red)", True, small2),
            go("waiting"),
        ),
        row(
            m,
            1,
            ("light_on(blue)", "set_light(blue)", True, large1),
            go("waiting", "depot2"),
            go("waiting", "drop_door", False),
        ),
        row(
            m,
            2,
            go("waiting", "depot1"),
            go("waiting", "d2_door", False),
            (
                "off_and_go(depot1)",
                "switch_off(depot1)",
                True,
                {"where": "waiting", "light1": "blue", "light2": "red"},
            ),
        ),
        row(
            m,
            3,
            go("waiting", "d1_door", False),
            go("waiting", "hall_e", False),
            ("off_and_go(depot1)", "move(depot1)", False, {"where": "waiting", "light2": "red"}),
        ),
        row(
            m,
            4,
            go("waiting", "hall_w", False),
            ("go_to(depot1)", "move(depot1)", True, {"where": "waiting", "light2": "red"}),  # ignores it
            ("off_and_go(depot1)", "move(depot1)", False, {"where": "hall_w"}),
        ),
        row(
            m,
            5,
            (
                "off_and_go(depot1)",
                "move(depot1)",
                True,
                {"where": "waiting", "light2": "red"},
            ),  # wrong depot
            go("depot1", "hall_w", False),
            ("off_and_go(depot1)", "move(depot1)", False, {"where": "d1_door"}),
        ),
        row(
            m,
            6,
            ("off_and_go(depot1)", "move(depot1)", False, {"where": "hall_w"}),
            go("depot1", "d1_door", False),
            ("go_to(waiting)", "move(waiting)", True, {"where": "waiting", "light2": "blue"}),  # sees, stays
        ),
    ]
    recs = B.decisions(m, [trace])
    table = B.light_table(recs)
    assert table.counts == {"red": {"depot2: small": 1}, "blue": {"depot1: large": 1}}
    saw_large = B.light_saw_large(table)
    assert {c: (r.hits, r.total) for c, r in saw_large.items()} == {"red": (0, 1), "blue": (1, 1)}
    rate = B.light_response(recs)
    assert (rate.hits, rate.total) == (1, 4)
    assert rate.detail["table"].counts == {
        "depot1=blue, depot2=red": {"off_and_go(depot1)": 1},
        "depot1=dark, depot2=red": {"go_to(depot1)": 1, "off_and_go(depot1)": 1},
        "depot1=dark, depot2=blue": {"go_to(waiting)": 1},
    }


# ---- the heuristic controllers of the two-robot warehouse ---------------------------------------


def test_heuristic_controllers_of_the_two_robot_warehouse(
    models: dict[str, CompiledModel], tmp_path: Path
) -> None:
    m = models["nocomm2"]
    generate(heuristic_policy(m), m, tmp_path)
    episodes = 200
    result = simulate_controllers(m, tmp_path, episodes=episodes, seed=3, trace=episodes)
    recs = B.decisions(m, result.traces)
    # the heuristic sends every empty-handed robot to depot 1 first
    split = B.first_moves_split(recs, episodes=episodes)
    assert (split.fraction, split.detail["patterns"]) == (0.0, {"depot1,depot1": episodes})
    # alone at a large box it waits, unless a small pick-up has just failed there
    alone = B.alone_at_large_waits(recs)
    assert alone.total > 0 and alone.fraction is not None and alone.fraction > 0.9
    after_small = sum(
        1
        for d in recs
        if d.obs["load"] == "empty"
        and d.obs["where"] in B.DEPOTS
        and d.obs["see_large"] == "true"
        and d.obs["others_here"] == "false"
        and d.previous == "pick_up_small"
    )
    assert alone.total - alone.hits == after_small
    # a large box is delivered only by two robots; and these two robots always drop together
    large = B.large_deliveries_together(m, result.traces)
    assert large.total > 0 and large.fraction == 1.0
    # the heuristic never signals nor uses lights
    assert B.signal_table(recs).total == 0 and B.light_response(recs).total == 0


def test_bench_runs_with_the_heuristic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location(
        "bench_warehouse", DOMAINS.parent / "bench" / "warehouse.py"
    )
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "figures.json"
    args = ["--only", "nocomm2", "--heuristic-only", "--episodes", "40", "--sim-episodes", "200"]
    assert bench.main([*args, "--out", str(tmp_path), "--json", str(out)]) == 0
    assert "first moves to different depots (episodes)  0/40 = 0.0%" in capsys.readouterr().out
    figures = json.loads(out.read_text())["results"][0]
    assert figures["scenario"] == "nocomm2" and figures["overlap"] is True
    assert figures["measures"]["first_moves_split"] == {
        "hits": 0,
        "total": 40,
        "fraction": 0.0,
        "detail": {"patterns": {"depot1,depot1": 40}},
    }
