"""Checker gaps of issue 21 (each also has a golden fixture in tests/invalid or tests/warnings):
an option named like an action, the heuristic check after options it never picks, an unknown
name where an agent is expected, and the warning for an option that never stops from where it
can start (a static rule that stays silent whenever it cannot be sure)."""

from __future__ import annotations

import pytest

from macdec_dsl.check import run_checks
from macdec_dsl.errors import Diagnostic
from macdec_dsl.load import load_text

ROBOTS = """
domain robots;
agents r1, r2;
type Loc = {dock, shelf};
state at[agents] : Loc;
state door : bool;
init at = dock;
init door = false;
action go(d in Loc) { at[self] := d; }
action open { door := true; }
action stay;
"""


def diagnose(text: str) -> list[Diagnostic]:
    return run_checks(load_text(text, "x.mdp"))


def test_option_named_like_an_action_is_one_error() -> None:
    text = (
        ROBOTS
        + """
observe where : Loc = at[self];
option stay { policy -> stay; stop when true; }
heuristic { when after(stay) -> stay; else -> stay; }
"""
    )
    (error,) = diagnose(text)
    assert error.message.startswith("duplicate definition of 'stay'")
    assert error.hint is not None and "only 'option stay;'" in error.hint
    assert not diagnose(text.replace("option stay { policy -> stay; stop when true; }", "option stay;"))


def test_heuristic_is_not_checked_after_options_it_never_picks() -> None:
    text = (
        ROBOTS
        + """
observe where : Loc = at[self];
option pause { policy -> stay; stop when true; }
option go_to(d in Loc) { start when where != d; policy -> go(d); stop when where == d; }
heuristic {
  when at_start() -> go_to(shelf);
  when after(go_to(shelf)) -> go_to(dock);
  when after(go_to(dock)) -> go_to(shelf);
}
"""
    )
    assert not diagnose(text)
    # once it picks 'pause', what follows 'pause' is checked
    picked = text.replace("when at_start() -> go_to(shelf);", "when at_start() -> pause;")
    messages = [d.message for d in diagnose(picked)]
    assert messages and all("after 'pause' stops" in m for m in messages)


@pytest.mark.parametrize(
    ("use", "suggestion"),
    [("does(r3, go(_))", "r2"), ("at[robot1] == dock", "r1"), ("does(slef, go(_))", "self")],
)
def test_unknown_agent_names_list_the_agents(use: str, suggestion: str) -> None:
    where = "reward" if "slef" not in use else "observe"
    text = ROBOTS + (f"reward x: 1 when {use};\n" if where == "reward" else f"observe o : bool = {use};\n")
    (error,) = diagnose(text)
    name = use.split("(")[1].split(",")[0] if "(" in use else "robot1"
    assert error.message == f"undefined name '{name}': the agents are r1 and r2"
    assert error.hint == f"did you mean '{suggestion}'?"


STUCK = (
    ROBOTS
    + """
observe where : Loc = at[self];
option fetch {
  policy -> open;
  stop when where == shelf;
}
"""
)


def stuck_warnings(text: str) -> list[str]:
    diagnostics = diagnose(text)
    assert not [d for d in diagnostics if d.severity == "error"], diagnostics
    return [d.message for d in diagnostics if d.severity == "warning"]


def test_an_option_whose_policy_never_reaches_its_stop_is_warned_about() -> None:
    (message,) = stuck_warnings(STUCK)
    assert message.startswith("option 'fetch' never stops if it starts where the agent observes (where=dock)")


@pytest.mark.parametrize(
    "change",
    [
        ("policy -> open;", "policy -> go(shelf);"),  # the policy moves
        ("policy -> open;", "policy { when where == dock -> open; else -> go(shelf); }"),
        (
            "observe where : Loc = at[self];",
            "observe where : Loc { when true -> {dock: 0.9, shelf: 0.1}; else -> dock; }",
        ),
        (
            "observe where : Loc = at[self];",
            "observe where : Loc { when does(self, open) -> shelf; else -> at[self]; }",
        ),
        ("observe where : Loc = at[self];", "observe where : Loc { initially -> shelf; else -> at[self]; }"),
        ("stop when where == shelf;", "stop when where == shelf;\n  stop when true with 0.1;"),
        ("stop when where == shelf;", "start when where == shelf;\n  stop when where == shelf;"),
        ("action stay;", "action stay;\nrule drift { when door -> at[r1] := shelf, at[r2] := shelf; }"),
    ],
)
def test_the_warning_stays_silent_when_the_stop_may_be_reached(change: tuple[str, str]) -> None:
    assert change[0] in STUCK
    assert stuck_warnings(STUCK.replace(change[0], change[1])) == []


def test_the_warning_names_only_the_agents_it_concerns() -> None:
    text = STUCK.replace("observe where : Loc = at[self];", "observe where : Loc = at[r2];")
    (message,) = stuck_warnings(text)  # r1 sees r2 (who moves); r2 running fetch does not
    assert "(of agent r2)" in message
