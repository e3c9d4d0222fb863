"""Named, parameterised expressions (``define NAME(p in SET, ...) = EXPR;``).

A use is expanded at compile time: the body is lowered where the use is (state, next state or
observations; with ``self`` and ``does()`` when the use may have them), each parameter bound to
its argument, seeing no local name of the use (parameters and quantifier variables of the use
stay outside). Mistakes inside an expansion are reported at the use with a note at the
definition; recursion is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from macdec_dsl.check import run_checks
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError, render_all
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel

HEAD = """
domain d;
horizon 4;
agents r1, r2;
type Room = {a, b, c};
type Level = 0..3;
state at[agents] : Room;
state level : Level;
init at = a;
init level = 0;
action wait;
action go(t in Room) { at[self] := t; }
observe where : Room = at[self];
"""


def compile_text(text: str) -> CompiledModel:
    loaded = load_text(text, "d.mdp")
    diagnostics = run_checks(loaded)
    assert not diagnostics, render_all(diagnostics, loaded.sources)
    return compile_program(loaded)


def rendered(text: str) -> str:
    try:
        loaded = load_text(text, "d.mdp")
    except MacdecError as exc:
        return exc.render()
    return render_all(run_checks(loaded), loaded.sources)


def dump(model: CompiledModel) -> dict[str, object]:
    data = model.model_dump(mode="json")
    data.pop("source_hash")
    return data


def test_a_use_compiles_like_the_expression_written_out() -> None:
    short = compile_text(
        HEAD
        + """
define both_in(r in Room) = forall(q in agents: at[q] == r);
define moving(q in agents) = does(q, go(_));
define here(r in Room) = where == r;
define half = 0.5;
rule climb { when both_in(c) and level < 3 -> level := level + 1; }
observe up : bool = exists(q in agents: moving(q)) and level > 0;
reward meet: half * count(r in Room: both_in(r)) when not moving(r1);
option go_to(t in Room) {
  start when not here(t);
  policy -> go(t);
  stop when here(t);
}
heuristic {
  when here(c) -> go_to(a);
  when here(a) and up -> go_to(b);
  else -> go_to(c);
}
"""
    )
    long = compile_text(
        HEAD
        + """
rule climb { when forall(q in agents: at[q] == c) and level < 3 -> level := level + 1; }
observe up : bool = exists(q in agents: does(q, go(_))) and level > 0;
reward meet: 0.5 * count(r in Room: forall(q in agents: at[q] == r)) when not does(r1, go(_));
option go_to(t in Room) {
  start when not where == t;
  policy -> go(t);
  stop when where == t;
}
heuristic {
  when where == c -> go_to(a);
  when where == a and up -> go_to(b);
  else -> go_to(c);
}
"""
    )
    assert dump(short) == dump(long)


def test_a_body_sees_its_parameters_not_the_names_of_the_use() -> None:
    text = (
        HEAD
        + """
define other(q in agents) = exists(r in agents: r != q and at[r] == at[q]);
define r_is_b(r in Room) = r == b;
reward x: count(r in agents: other(r));
reward y: count(r in Room: r_is_b(r));
"""
    )
    rewards = {r.name: r.value for r in compile_text(text).rewards}
    assert rewards["y"] == ["c", 1]
    # the quantifier variable 'r' of the use is not the 'r' of the body (nor is 't' of go)
    leaky = HEAD + "define bad = t == a;\naction hop(t in Room) { when bad -> at[self] := t; }\n"
    assert "undefined name 't' (in the expansion of 'bad')" in rendered(leaky)


def test_parameterless_definitions_and_constants() -> None:
    text = (
        HEAD
        + """
define two = 1 + 1;
define one = 1;
horizon two + one();
const three = two + one;
reward r: three when level == two;
"""
    )
    text = text.replace("horizon 4;\n", "")
    model = compile_text(text)
    assert model.horizon == 3
    assert model.rewards[0].value == ["if", ["==", ["+", ["s", 2], ["c", 0]], ["c", 2]], ["c", 3], ["c", 0.0]]


def test_definitions_use_definitions() -> None:
    text = (
        HEAD
        + """
define in_room(q in agents, r in Room) = at[q] == r;
define together = exists(r in Room: in_room(r1, r) and in_room(r2, r));
define score = if together then 2 else 0;
reward r: score;
"""
    )
    assert compile_text(text).rewards[0].value[0] == "if"


def test_nested_expansion_notes_each_definition() -> None:
    text = (
        HEAD
        + """
define in_room(q in agents, r in Room) = at[q] == r + 1;
define together = in_room(r1, a) and in_room(r2, a);
reward r: 1 when together;
"""
    )
    out = rendered(text)
    assert out.splitlines()[0] == (
        "d.mdp:17:18: error: the left side of '+' must be a number, but this is a value of type Room "
        "(in the expansion of 'together')"
    )
    assert "d.mdp:16:19: note: in the definition of 'together'" in out  # the use of in_room there
    assert "d.mdp:15:51: note: in the definition of 'in_room'" in out  # the mistake itself


def test_arity_and_recursion() -> None:
    out = rendered(HEAD + "define f(r in Room) = r == a;\nreward x: 1 when f(a, b) or f;\n")
    assert "error: 'f' takes 1 argument (r in Room), not 2" in out
    assert "error: 'f' takes 1 argument (r in Room), not 0" in out
    out = rendered(HEAD + "define f = g + 1;\ndefine g = h;\ndefine h = f;\nreward x: f;\n")
    assert out.count("error:") == 1
    assert "error: 'f', 'g' and 'h' are defined in terms of each other" in out
    assert "note: 'h' uses 'f' here" in out
    # a parameter shadowing a definition is not a use of it
    assert "error" not in rendered(
        HEAD + "define f(g in Room) = g == a;\ndefine g = f(b);\nreward x: 1 when g;\n"
    )


def test_duplicate_and_bad_parameters() -> None:
    out = rendered(HEAD + "define f(r in Room, r in Room) = true;\ndefine g(r in Rooms) = true;\n")
    assert "error: 'f' has two parameters named 'r'" in out
    assert "error: unknown set 'Rooms' for parameter 'r'" in out and "did you mean 'Room'?" in out
    out = rendered(HEAD + "set Ends : Room = {a, c};\ndefine f(r in Ends) = true;\nreward x: 1 when f(b);\n")
    assert "error: 'b' is not in Ends, the set of parameter 'r' of 'f'" in out
    out = rendered(HEAD + "define max(r in Room) = 1;\nrelation does(Room) = {a};\n")
    assert "error: 'max' is a builtin function; a definition needs another name" in out
    assert "error: 'does' is a builtin function; a relation needs another name" in out


def test_notes_are_in_the_json_diagnostics(tmp_path: Path) -> None:
    path = tmp_path / "d.mdp"
    path.write_text(HEAD + "define f(r in Room) = r + 1;\nreward x: f(a);\n", encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(path), "--json"])
    assert result.exit_code != 0
    data = json.loads(result.stdout)
    (diagnostic,) = data["diagnostics"]
    assert diagnostic["notes"] == [
        {"message": "in the definition of 'f'", "file": str(path), "line": 14, "column": 23}
    ]
