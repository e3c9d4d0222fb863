"""Parameters and instances (issue 21): ``param`` declarations, instance files and ``--set``.

A parameterised domain with its defaults compiles to the model of the same domain written
without ``param`` (plus the record of the values); an instance file or ``--set`` gives other
values, checked where they are written; every command that reads a domain takes ``--set``; the
model records the values, so a policy made for one instance is refused for another.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from macdec_dsl import pipeline
from macdec_dsl.check import run_checks
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.load import load_file, load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel, load_model
from macdec_dsl.policy import heuristic_policy, validate_policy

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()

PATROL = """\
domain patrol;
param agents g1, g2;
param horizon 4;
param type Room = {hall, lab, office};
param type Level = 0..2;
param symmetric relation door(Room, Room) = {(hall, lab), (lab, office)};
param set Watched : Room = {lab};
param const p_move = 0.9;
param const bonus(Room) = {lab: 2, else: 0};

state at[agents] : Room;
state alarm : Level;
init at = hall;
init at[g1] = lab;
init alarm = 0;
action wait;
action go(to in Room) {
  when door(at[self], to) {
    p_move -> at[self] := to;
    1 - p_move -> skip;
  }
}
rule watch {
  alarm := if exists(g in agents: exists(w in Watched: at[g] == w)) then min(alarm + 1, 2) else alarm;
}
observe where : Room = at[self];
reward watched: alarm + sum(g in agents: bonus(at[g]));
heuristic {
  when where == hall -> go(lab);
  else -> wait;
}
"""


def unparameterised(text: str) -> str:
    """The same domain without 'param': every parameter written as a plain declaration."""
    return re.sub(r"^param ", "", text, flags=re.M)


@pytest.fixture
def patrol(tmp_path: Path) -> Path:
    path = tmp_path / "patrol.mdp"
    path.write_text(PATROL, encoding="utf-8")
    return path


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def compiled(path: Path, settings: list[str] | None = None) -> CompiledModel:
    loaded = load_file(path, settings or [])
    errors = [d for d in run_checks(loaded) if d.severity == "error"]
    assert not errors, [d.message for d in errors]
    return compile_program(loaded)


def content(model: CompiledModel) -> dict[str, object]:
    """What the model computes: everything but its name, source and the record of its values."""
    return model.model_dump(mode="json", exclude={"name", "source", "source_hash", "parameters"})


def invoke(*args: str | Path) -> Result:
    return runner.invoke(app, [str(a) for a in args])


# ---- the defaults, instance files, --set ------------------------------------------------------------


def test_defaults_compile_to_the_domain_without_params(tmp_path: Path, patrol: Path) -> None:
    plain = compiled(write(tmp_path / "plain.mdp", unparameterised(PATROL)))
    model = compiled(patrol)
    assert content(model) == content(plain)
    assert plain.parameters == {}
    assert model.parameters == {
        "agents": "{g1, g2}",
        "horizon": "4",
        "Room": "{hall, lab, office}",
        "Level": "0..2",
        "door": "{(hall, lab), (lab, office)}",
        "Watched": "{lab}",
        "p_move": "0.9",
        "bonus": "{lab: 2, else: 0}",
    }
    # a model without parameters keeps its hash and its file: the record is left out when empty
    dumped = plain.model_dump(mode="json")
    assert dumped.pop("parameters") == {}
    saved = tmp_path / "plain.model.json"
    from macdec_dsl.model import save_model

    save_model(plain, saved)
    assert "parameters" not in json.loads(saved.read_text(encoding="utf-8"))
    assert load_model(saved).content_hash() == plain.content_hash()
    save_model(model, saved)
    assert load_model(saved).parameters == model.parameters
    assert load_model(saved).content_hash() == model.content_hash()


SETTINGS = """\
  agents = {g1, g2, g3};
  horizon = 6;
  Room = {hall, lab, office, store};
  Level = 0..3;
  door = {(hall, lab), (lab, office), (office, store)};
  Watched = {lab, store};
  p_move = 0.75;
  bonus = {store: 5, (lab): 1, else: 0};
"""


def test_an_instance_is_the_domain_with_its_values(tmp_path: Path, patrol: Path) -> None:
    instance = write(tmp_path / "patrol_big.mdp", f'instance patrol_big of "patrol.mdp" {{\n{SETTINGS}}}\n')
    written = unparameterised(PATROL)
    for old, new in [
        ("agents g1, g2;", "agents g1, g2, g3;"),
        ("horizon 4;", "horizon 6;"),
        ("{hall, lab, office}", "{hall, lab, office, store}"),
        ("0..2;", "0..3;"),
        ("{(hall, lab), (lab, office)}", "{(hall, lab), (lab, office), (office, store)}"),
        ("{lab};", "{lab, store};"),
        ("0.9;", "0.75;"),
        ("{lab: 2, else: 0}", "{store: 5, lab: 1, else: 0}"),
        ("domain patrol;", "domain patrol_big;"),
    ]:
        assert old in written
        written = written.replace(old, new, 1)
    plain = compiled(write(tmp_path / "written.mdp", written))
    model = compiled(instance)
    assert model.name == "patrol_big"
    assert content(model) == content(plain)
    assert model.parameters["agents"] == "{g1, g2, g3}" and model.parameters["bonus"] == (
        "{store: 5, lab: 1, else: 0}"
    )
    # --set gives the same values from the command line (a list without its braces)
    options = [
        "agents=g1,g2,g3",
        "horizon=6",
        "Room=hall,lab,office,store",
        "Level=0..3",
        "door=(hall,lab),(lab,office),(office,store)",
        "Watched=lab,store",
        "p_move=3/4",
        "bonus={store: 5, lab: 1, else: 0}",
    ]
    from_cli = compiled(patrol, options)
    assert content(from_cli) == content(plain)
    assert from_cli.parameters["p_move"] == "3 / 4"


def test_set_wins_over_the_instance_and_the_outer_instance_over_the_inner(
    tmp_path: Path, patrol: Path
) -> None:
    write(tmp_path / "three.mdp", 'instance three of "patrol.mdp" { agents = {g1, g2, g3}; p_move = 0.8; }')
    outer = write(tmp_path / "fast.mdp", 'instance fast of "three.mdp" { p_move = 1; }')
    model = compiled(outer)
    assert model.name == "fast"
    assert [a.name for a in model.agents] == ["g1", "g2", "g3"]
    assert model.parameters["p_move"] == "1"
    assert compiled(outer, ["p_move=0.5", "agents=g1"]).parameters | {} == {
        **model.parameters,
        "p_move": "0.5",
        "agents": "{g1}",
    }
    cycle = write(tmp_path / "loop.mdp", 'instance loop of "loop.mdp" { }')
    with pytest.raises(MacdecError, match="instance cycle"):
        load_file(cycle)


def test_instance_init_lines_replace_the_domains(tmp_path: Path, patrol: Path) -> None:
    def initial(text: str) -> dict[str, list[str]]:
        model = compiled(write(tmp_path / "i.mdp", f'instance i of "patrol.mdp" {{ {text} }}'))
        return {
            model.variables[g.vars[0]].name: sorted(
                model.variables[g.vars[0]].values[row[0]] for row, p in g.table if p > 0
            )
            for g in model.init
        }

    assert initial("")["at[g1]"] == ["lab"] and initial("")["at[g2]"] == ["hall"]
    # an init of the family replaces every init of it and of its members
    assert initial("init at = office;") | {} == {"at[g1]": ["office"], "at[g2]": ["office"], "alarm": ["0"]}
    # one of a member replaces that member's; the family-wide line stays
    assert initial("init at[g2] = lab;") == {"at[g1]": ["lab"], "at[g2]": ["lab"], "alarm": ["0"]}
    assert initial("init alarm ~ {1: 0.5, 2: 0.5};")["alarm"] == ["1", "2"]


def test_values_are_reported_where_they_are_written(tmp_path: Path, patrol: Path) -> None:
    instance = write(tmp_path / "bad.mdp", 'instance bad of "patrol.mdp" {\n  Watched = {lab, kitchen};\n}\n')
    loaded = load_file(instance)
    (error,) = [d for d in run_checks(loaded) if d.severity == "error"]
    assert error.span is not None and (error.span.file, error.span.line) == (str(instance), 2)
    assert "'kitchen' is not a value of type 'Room'" in error.message
    # a --set value: in its own pseudo-file, named after the option
    loaded = load_file(patrol, ["Watched=lab,kitchen"])
    (error,) = [d for d in run_checks(loaded) if d.severity == "error"]
    assert error.span is not None and error.span.file == "--set Watched" and error.span.column == 5


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("agent=g1", "'agent' is not a parameter of .*patrol.mdp"),
        ("p_seen=1", "'p_seen' is not a parameter"),
        ("alarm=1", "'alarm' is a state variable of .*, not a parameter"),
        ("p_move=lab", "'p_move' is a number, not a value of type 'Room'"),
        ("p_move=true", "'p_move' is a number, not a truth value"),
        ("p_move=0.1,0.2", "'p_move' is a constant: its value is an expression, not a list"),
        ("horizon=0..3", "'horizon' is the horizon: its value is an expression, not a range"),
        ("Room=0..3", "'Room' is an enumeration type: its value is a list of value names, not a range"),
        ("Level=a,b", "'Level' is a range type: its value is a range lo..hi, not a list"),
        (
            "agents=(g1,g2)",
            "'agents' is the list of agents: its value is a list of agent names, not a list of tuples",
        ),
        ("bonus=lab", "'bonus' is a table: its value is a list of rows"),
        ("door={lab: 1}", "'door' is a relation: its value is a list of values or tuples, not table rows"),
        ("p_move=", "--set expects NAME=VALUE"),
        ("p_move", "--set expects NAME=VALUE"),
        ("p_move=1 +", "syntax error"),
    ],
)
def test_set_mistakes_are_clear_errors(patrol: Path, option: str, message: str) -> None:
    with pytest.raises(MacdecError) as info:
        load_file(patrol, [option])
    assert re.search(message, info.value.render()), info.value.render()


def test_an_unknown_name_lists_the_parameters(patrol: Path) -> None:
    with pytest.raises(MacdecError) as info:
        load_file(patrol, ["p_mvoe=0.5"])
    text = info.value.render()
    assert "did you mean 'p_move'?" in text
    assert (
        "the parameters of" in text and "agents, horizon, Room, Level, door, Watched, p_move, bonus" in text
    )
    dectiger = ROOT / "domains" / "dectiger.mdp"
    with pytest.raises(MacdecError, match="has no parameters"):
        load_file(dectiger, ["agents=a1"])


# ---- model hashes and policies ---------------------------------------------------------------------


def test_a_policy_for_one_instance_is_refused_for_another(patrol: Path) -> None:
    a, b = compiled(patrol), compiled(patrol, ["p_move=0.8"])
    assert a.content_hash() != b.content_hash()
    policy = heuristic_policy(a)
    validate_policy(policy, a)
    with pytest.raises(MacdecError, match="different model"):
        validate_policy(policy, b)
    # a value that changes nothing computed still changes the model: it records the values
    c, d = compiled(patrol, ["Level=0..2"]), compiled(patrol, ["Level=0..3"])
    assert c.content_hash() == a.content_hash() and c.content_hash() != d.content_hash()


def test_the_hash_does_not_depend_on_where_the_command_runs(
    patrol: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = compiled(patrol, ["p_move=0.8"]).content_hash()
    monkeypatch.chdir(tmp_path)
    assert compiled(Path("patrol.mdp"), ["p_move=0.8"]).content_hash() == first


# ---- the command line ---------------------------------------------------------------------------------


def test_every_domain_command_takes_set(patrol: Path, tmp_path: Path) -> None:
    big = ["--set", "agents=g1,g2,g3", "--set", "p_move=0.8"]
    result = invoke("check", patrol, *big)
    assert result.exit_code == 0, result.output
    assert "ok: patrol (3 agents" in result.stdout and "p_move = 0.8" in result.stdout
    result = invoke("check", patrol, *big, "--json")
    assert json.loads(result.stdout)["parameters"]["agents"] == "{g1, g2, g3}"
    model_file = tmp_path / "big.model.json"
    result = invoke("compile", patrol, *big, "-o", model_file)
    assert result.exit_code == 0, result.output
    assert "parameter p_move" in result.stdout
    model = load_model(model_file)
    assert [a.name for a in model.agents] == ["g1", "g2", "g3"] and model.parameters["p_move"] == "0.8"
    policy_file = tmp_path / "big.policy.json"
    result = invoke("solve", patrol, *big, "-o", policy_file, "--quiet", "--algorithm", "o-mbdp")
    assert result.exit_code == 0, result.output
    result = invoke("simulate", patrol, policy_file, *big, "-n", "50")
    assert result.exit_code == 0, result.output
    # the policy was made for the three-guard instance: refused for the default one
    result = invoke("simulate", patrol, policy_file, "-n", "50")
    assert result.exit_code == 1 and "different model" in result.stderr
    assert "Traceback" not in result.output
    result = invoke("simulate", patrol, "heuristic", *big, "-n", "50", "--json")
    assert result.exit_code == 0, result.output
    out = tmp_path / "controllers"
    result = invoke("codegen", policy_file, "--model", patrol, *big, "-o", out)
    assert result.exit_code == 0, result.output
    header = (out / "g3.py").read_text(encoding="utf-8")
    assert "--set agents=g1,g2,g3 --set p_move=0.8" in header
    result = invoke("codegen", policy_file, "--model", patrol, *big, "-o", out, "--check")
    assert result.exit_code == 0, result.output
    result = invoke("simulate", patrol, *big, "--controllers", out, "-n", "20")
    assert result.exit_code == 0, result.output
    result = invoke("render", policy_file, "--model", patrol, *big, "-o", tmp_path / "p.dot")
    assert result.exit_code == 0, result.output
    result = invoke("export", patrol, *big, "-o", tmp_path / "big.dpomdp")
    assert result.exit_code == 0, result.output
    assert "agents: g1 g2 g3" in (tmp_path / "big.dpomdp").read_text(encoding="utf-8")
    result = invoke("format", patrol, "--set", "p_move=0.8")
    assert result.exit_code == 0, result.output
    assert "param const p_move = 0.8;" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "speed=2"], "--set speed: 'speed' is not a parameter of"),
        (["--set", "alarm=2"], "--set alarm: 'alarm' is a state variable of"),
        (
            ["--set", "p_move=hall"],
            "--set p_move:1:1: error: 'p_move' is a number, not a value of type 'Room'",
        ),
        (["--set", "oops"], "--set expects NAME=VALUE"),
        (["--set", "p_move=1", "--set", "p_move=2"], "--set p_move is given twice"),
    ],
)
@pytest.mark.parametrize("command", ["check", "compile", "solve", "simulate", "format", "export"])
def test_set_mistakes_exit_1_without_a_traceback(
    patrol: Path, tmp_path: Path, command: str, args: list[str], message: str
) -> None:
    extra = {
        "compile": ["-o", str(tmp_path / "m.json")],
        "solve": ["-o", str(tmp_path / "p.json")],
        "simulate": ["heuristic"],
        "export": ["-o", str(tmp_path / "m.dpomdp")],
    }.get(command, [])
    result = invoke(command, patrol, *extra, *args)
    assert result.exit_code == 1, result.output
    assert message in result.stderr, result.stderr
    if "not a parameter" in message:
        assert "the parameters of" in result.stderr and "p_move" in result.stderr
    assert "Traceback" not in result.output


def test_set_on_a_compiled_model_is_refused(patrol: Path, tmp_path: Path) -> None:
    model_file = tmp_path / "m.json"
    assert invoke("compile", patrol, "-o", model_file).exit_code == 0
    result = invoke("simulate", model_file, "heuristic", "--set", "p_move=0.5")
    assert result.exit_code == 1 and "is not a domain (.mdp)" in result.stderr


def test_instance_file_mistakes_are_reported_at_the_instance(patrol: Path, tmp_path: Path) -> None:
    bad = write(tmp_path / "bad.mdp", 'instance bad of "patrol.mdp" {\n  p_move = {0.5};\n}\n')
    result = invoke("check", bad)
    assert result.exit_code == 1
    assert f"{bad}:2:12: error: 'p_move' is a constant" in result.stderr
    missing = write(tmp_path / "missing.mdp", 'instance m of "nowhere.mdp" { }\n')
    result = invoke("check", missing)
    assert result.exit_code == 1 and "cannot read" in result.stderr and "Traceback" not in result.output


def test_format_writes_set_values_into_an_instance(patrol: Path, tmp_path: Path) -> None:
    instance = write(tmp_path / "i.mdp", 'instance i of "patrol.mdp" {\n  p_move = 0.5;\n}\n')
    result = invoke("format", instance, "--set", "p_move=0.25", "--set", "agents=g1")
    assert result.exit_code == 0, result.output
    assert result.stdout == 'instance i of "patrol.mdp" {\n  p_move = 0.25;\n  agents = {g1};\n}\n'
    written = write(tmp_path / "j.mdp", result.stdout)
    assert compiled(written).parameters["agents"] == "{g1}"


# ---- the documentation and the warehouse -------------------------------------------------------------


def test_the_docs_domain_and_instance_check_clean(tmp_path: Path) -> None:
    text = (ROOT / "docs" / "language.md").read_text(encoding="utf-8")
    blocks = re.findall(r"^```mdp\n(.*?)^```$", text, flags=re.M | re.S)
    (domain,) = [b for b in blocks if b.startswith("domain patrol;")]
    (instance,) = [b for b in blocks if b.startswith("instance patrol_big")]
    write(tmp_path / "patrol.mdp", domain)
    model = compiled(write(tmp_path / "patrol_big.mdp", instance))
    assert model.name == "patrol_big" and len(model.agents) == 3 and model.horizon == 40
    assert compiled(tmp_path / "patrol.mdp").parameters["agents"] == "{g1, g2}"


def test_the_warehouse_instances_load_with_the_library_api() -> None:
    for name, agents in (("warehouse_nocomm", 3), ("warehouse_nocomm2", 2)):
        model = pipeline.compile_path(ROOT / "domains" / f"{name}.mdp")
        assert model.name == name and len(model.agents) == agents
    model = pipeline.compile_path(ROOT / "domains" / "warehouse_nocomm2.mdp", ["agents=r1,r2,r3"])
    assert len(model.agents) == 3


def test_load_text_of_an_instance_reads_the_domain_beside_it(tmp_path: Path, patrol: Path) -> None:
    loaded = load_text('instance t of "patrol.mdp" { horizon = 2; }', str(tmp_path / "t.mdp"))
    assert loaded.parameters["horizon"] == "2"
    assert str(patrol) in loaded.sources
