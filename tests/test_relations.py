"""Constant relations and tables (``relation``, ``symmetric relation``, ``const f(T) : V = {...}``).

They are compiled away: a use with constant arguments folds to a constant, one with arguments
known only at run time becomes a chain of equality tests, so the compiled model, the engine and
the generated controllers hold no table. The tests compare a domain written with them against
the same domain written out by hand (same flat tensors, same option tables), and run the
simulator, the exact evaluator and generated controllers on one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from macdec_dsl.check import run_checks
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.flat import flat_tensors
from macdec_dsl.generate import generate
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.run_controllers import simulate_controllers
from macdec_dsl.simulate import simulate

HEAD = """
domain patrol;
horizon 6;
discount 0.9;
agents r1, r2;
type Room = {a, b, c, d};
type Steps = 0..3;
state at[agents] : Room;
init at[r1] = a;
init at[r2] ~ {c: 0.5, d: 0.5};
action wait;
observe where : Room = at[self];
"""

WITH_RELATIONS = (
    HEAD
    + """
symmetric relation door(Room, Room) = {(a, b), (b, c), (c, d)};
const hop(Room, Room) : Room = {
  (a, _): b,
  (b, a): a, (b, _): c,
  (c, d): d, (c, _): b,
  (d, _): c
};
const cost(Room) = {a: 1, b: 2.5, else: 0};
const far(Room, Room) : Steps = {(a, d): 3, (d, a): 3, (a, c): 2, (c, a): 2, (b, d): 2, (d, b): 2, else: 1};
action go(t in Room) {
  when door(at[self], t) {
    0.9 -> at[self] := t;
    0.1 -> skip;
  }
}
action step(t in Room) {
  when at[self] != t -> at[self] := hop(at[self], t);
}
observe close : bool = at[r1] == at[r2] or door(at[r1], at[r2]);
observe gap : Steps = if at[r1] == at[r2] then 0 else far(at[r1], at[r2]);
reward walk: -sum(q in agents: cost(at[q]));
reward apart: -far(at[r1], at[r2]) when at[r1] != at[r2];
reward hop_b: 1 when hop(at[r1], d) == b;
option go_to(t in Room) {
  start when where != t and (where == b or not door(where, t));
  policy -> step(t);
  stop when where == t or close;
}
option next_to(t in Room) {
  start when door(where, t);
  policy -> go(t);
  stop when where == t or gap <= far(b, c);
}
heuristic {
  when door(where, b) -> next_to(b);
  when where == a or where == b -> go_to(c);
  else -> go_to(a);
}
"""
)

WRITTEN_OUT = (
    HEAD
    + """
action go(t in Room) {
  when (at[self] == a and t == b) or (at[self] == b and t == a) or (at[self] == b and t == c)
       or (at[self] == c and t == b) or (at[self] == c and t == d) or (at[self] == d and t == c) {
    0.9 -> at[self] := t;
    0.1 -> skip;
  }
}
action step(t in Room) {
  when at[self] != t -> at[self] :=
         if at[self] == a then b
    else if at[self] == b then (if t == a then a else c)
    else if at[self] == c then (if t == d then d else b)
    else c;
}
observe close : bool = at[r1] == at[r2] or exists(x in Room: exists(y in Room:
  at[r1] == x and at[r2] == y and ((x == a and y == b) or (x == b and y == a) or (x == b and y == c)
  or (x == c and y == b) or (x == c and y == d) or (x == d and y == c))));
observe gap : Steps = if at[r1] == at[r2] then 0
  else if (at[r1] == a and at[r2] == d) or (at[r1] == d and at[r2] == a) then 3
  else if (at[r1] == a and at[r2] == c) or (at[r1] == c and at[r2] == a)
          or (at[r1] == b and at[r2] == d) or (at[r1] == d and at[r2] == b) then 2
  else 1;
reward walk: -sum(q in agents: if at[q] == a then 1 else if at[q] == b then 2.5 else 0);
reward apart: -(if (at[r1] == a and at[r2] == d) or (at[r1] == d and at[r2] == a) then 3
  else if (at[r1] == a and at[r2] == c) or (at[r1] == c and at[r2] == a)
          or (at[r1] == b and at[r2] == d) or (at[r1] == d and at[r2] == b) then 2
  else 1) when at[r1] != at[r2];
reward hop_b: 1 when at[r1] == a;
option go_to(t in Room) {
  start when where != t and (where == b or not ((where == a and t == b) or (where == b and t == a)
       or (where == b and t == c) or (where == c and t == b) or (where == c and t == d) or (where == d and t == c)));
  policy -> step(t);
  stop when where == t or close;
}
option next_to(t in Room) {
  start when (where == a and t == b) or (where == b and t == a) or (where == b and t == c)
       or (where == c and t == b) or (where == c and t == d) or (where == d and t == c);
  policy -> go(t);
  stop when where == t or gap <= 1;
}
heuristic {
  when where == a or where == c -> next_to(b);
  when where == a or where == b -> go_to(c);
  else -> go_to(a);
}
"""
)


def compile_text(text: str, name: str = "patrol.mdp") -> CompiledModel:
    loaded = load_text(text, name)
    diagnostics = run_checks(loaded)
    assert not diagnostics, [d.message for d in diagnostics]
    return compile_program(loaded)


def errors_of(text: str) -> list[str]:
    try:
        loaded = load_text(text, "x.mdp")
    except MacdecError as exc:
        return [d.message for d in exc.diagnostics]
    return [d.message for d in run_checks(loaded) if d.severity == "error"]


def test_relations_and_tables_compile_to_the_written_out_model() -> None:
    short, long = compile_text(WITH_RELATIONS), compile_text(WRITTEN_OUT)
    assert not short.tables  # compiled away: no table for the engine or the generated code
    a, b = flat_tensors(short), flat_tensors(long)
    for field in ("b0", "T", "O", "R"):
        assert np.allclose(getattr(a, field), getattr(b, field)), field
    for x, y in zip(short.agents, long.agents, strict=True):
        assert x.options == y.options
        assert x.heuristic == y.heuristic


def test_constant_arguments_fold_to_constants() -> None:
    model = compile_text(WITH_RELATIONS)
    by_name = {r.name: r.value for r in model.rewards}
    # hop(at[r1], d): the rows with a constant second key are kept in order, the last one untested
    assert by_name["hop_b"] == [
        "if",
        [
            "==",
            [
                "if",
                ["==", ["s", 0], ["c", 0]],
                ["c", 1],
                [
                    "if",
                    ["==", ["s", 0], ["c", 1]],
                    ["c", 2],
                    ["if", ["==", ["s", 0], ["c", 2]], ["c", 3], ["c", 2]],
                ],
            ],
            ["c", 1],
        ],
        ["c", 1],
        ["c", 0.0],
    ]
    text = (
        WITH_RELATIONS + "const k = far(a, d) + cost(b);\nreward fixed: k + (if door(b, a) then 1 else 0);\n"
    )
    rewards = {r.name: r.value for r in compile_text(text).rewards}
    assert rewards["fixed"] == ["c", 6.5]


def test_symmetric_relation_holds_both_ways_and_tables_take_the_first_match() -> None:
    text = (
        HEAD
        + """
symmetric relation door(Room, Room) = {(a, b), (b, c)};
relation one_way(Room, Room) = {(a, b)};
relation big(Room) = {c, d};
relation any_from(Room, Room) = {(a, _)};
const first(Room, Room) = {(a, _): 1, (a, b): 2, (_, b): 3, else: 4};
reward t1: (if door(b, a) then 1 else 0) + (if door(c, b) then 10 else 0) + (if door(a, c) then 100 else 0);
reward t2: (if one_way(a, b) then 1 else 0) + (if one_way(b, a) then 10 else 0);
reward t3: (if big(c) then 1 else 0) + (if big(a) then 10 else 0) + (if any_from(a, d) then 100 else 0);
reward t4: first(a, b) * 1000 + first(c, b) * 100 + first(d, d) * 10 + first(a, c);
"""
    )
    loaded = load_text(text, "x.mdp")
    (warning,) = run_checks(loaded)  # (a, b) is covered by (a, _) already
    assert warning.severity == "warning" and warning.message.startswith(
        "duplicate key (a, b) in table 'first'"
    )
    rewards = {r.name: r.value for r in compile_program(loaded).rewards}
    assert rewards["t1"] == ["c", 11]
    assert rewards["t2"] == ["c", 1]
    assert rewards["t3"] == ["c", 101]
    assert rewards["t4"] == ["c", 1341]


def test_relations_over_sets_and_agents() -> None:
    text = (
        HEAD
        + """
set Ends : Room = {a, d};
relation home(agents, Ends) = {(r1, a), (r2, d)};
const partner(agents) : agents = {r1: r2, r2: r1};
observe home_here : bool = home(self, at[self]);
reward together: 1 when at[partner(r1)] == at[r2];
reward homes: count(q in agents: home(q, at[q]));
"""
    )
    model = compile_text(text)
    home = next(o for o in model.observations if o.members == [(0, 1)])
    assert home.cases[0].value == ["==", ["n", 0], ["c", 0]]  # only (r1, a): a test on r1's room
    rewards = {r.name: r.value for r in model.rewards}
    assert rewards["together"][1] == ["==", ["s", 1], ["s", 1]]


def test_a_lookup_outside_a_set_column_needs_an_else() -> None:
    text = (
        HEAD
        + """
set Ends : Room = {a, d};
const depth(Ends) = {a: 1, d: 2};
reward r: depth(at[r1]);
"""
    )
    assert errors_of(text) == ["table 'depth' has no value for some arguments this use may take"]
    assert not errors_of(text.replace("d: 2}", "d: 2, else: 0}"))
    # '_' is any value of the column (a set here), not any room
    anywhere = (
        HEAD + "set Ends : Room = {a, d};\nconst end(Ends) = {_: 1, else: 0};\nreward r: end(at[r1]);\n"
    )
    assert compile_text(anywhere).rewards[0].value == [
        "if",
        ["or", ["==", ["s", 0], ["c", 0]], ["==", ["s", 0], ["c", 3]]],
        ["c", 1],
        ["c", 0],
    ]
    assert errors_of(
        HEAD + "set Ends : Room = {a, d};\nconst depth(Ends) = {a: 1, d: 2};\nreward r: depth(b);\n"
    ) == ["'b' is not a value of Ends, column 1 of table 'depth'"]


def test_more_mistakes_are_reported_where_they_are() -> None:
    assert errors_of(HEAD + "relation r(Room) = {a};\nreward x: r;\n") == [
        "'r' is a relation of 1 column: write r(Room)"
    ]
    assert errors_of(HEAD + "relation r(Room) = {a};\nreward x: 1 when r[a];\n") == [
        "'r' is not a state variable: write r(...), with parentheses"
    ]
    assert errors_of(HEAD + "const t(Room) = {a: 1, else: 0, b: 2};\n") == [
        "'else' must be the last entry of table 't'"
    ]
    assert errors_of(HEAD + "const t(Room) : Room = {a: 1, else: b};\n") == [
        "a value of table 't' must be a value of type Room, but this is a number"
    ]
    assert errors_of(HEAD + "const t(Room) : {x, y} = {else: x};\n") == [
        "the values of table 't' must be of a declared type"
    ]
    assert errors_of(HEAD + "relation r(Room, Room) = {(a, at[r1])};\n") == [
        "state variable 'at' cannot be used here: this value must be known before the run"
    ]
    assert errors_of(HEAD + "relation r(Room) = {a};\nrelation r(Room) = {b};\n")[0].startswith(
        "duplicate definition of 'r'"
    )
    assert errors_of(HEAD + "relation r(Room) = {e};\n") == ["undefined name 'e'"]


def test_simulator_exact_evaluator_and_generated_controllers_agree(tmp_path: Path) -> None:
    model = compile_text(WITH_RELATIONS)
    policy = heuristic_policy(model)
    exact = evaluate_exact(model, policy).value
    sim = simulate(model, policy, episodes=20_000, seed=3)
    assert abs(sim.mean - exact) <= 3 * sim.std / math.sqrt(sim.episodes) + 1e-9
    generate(policy, model, tmp_path, "python", "test")
    ran = simulate_controllers(model, tmp_path, episodes=20_000, seed=3)
    assert abs(ran.mean - exact) <= 3 * ran.std / math.sqrt(ran.episodes) + 1e-9
    written_out = compile_text(WRITTEN_OUT)
    assert evaluate_exact(written_out, heuristic_policy(written_out)).value == pytest.approx(exact, abs=1e-12)


ROOT = Path(__file__).resolve().parent.parent


def test_meeting_grid_compiles_to_the_model_written_out() -> None:
    """domains/meeting_grid.mdp uses tables and definitions; the same domain written out (the
    fixture, its earlier text) gives the same compiled model: only the source hash differs."""
    from macdec_dsl.load import load_file

    now = compile_program(load_file(ROOT / "domains" / "meeting_grid.mdp"))
    before = compile_program(load_file(ROOT / "tests" / "fixtures" / "meeting_grid_written_out.mdp"))
    assert now.model_dump(exclude={"source", "source_hash"}) == before.model_dump(
        exclude={"source", "source_hash"}
    )


def test_the_docs_examples_of_tables_relations_and_definitions_check_clean() -> None:
    import re

    text = (ROOT / "docs" / "language.md").read_text(encoding="utf-8")
    blocks = [
        b
        for b in re.findall(r"^```mdp\n(.*?)^```$", text, flags=re.M | re.S)
        if "relation" in b or "define" in b
    ]
    assert len(blocks) >= 2
    for block in blocks:
        compile_text(block, "doc.mdp")
