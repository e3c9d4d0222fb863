"""Fuzzing in CI: mutated domains, compiled models and policies are refused with a usable
error or accepted with correct values; never an internal error (issue 20).

The mutants are made and judged by ``tests/fuzzing.py``, the code of the long campaign
``bench/fuzz.py`` (>= 10,000 mutants): every bundled domain and each warehouse include (plus a
small domain using most constructs, and the all-constructs fixture) has its tokens, lines,
numbers or bytes mutated; each domain's compiled model and several policies have their JSON
mutated (numbers, types, keys dropped, values nested deeper, arrays shuffled). A fixed seed
and a fixed number of mutants per seed file keep the run derandomised and bounded in time.

A mutant fails the test when it gives an internal error (an exception other than
MacdecError: the CLI's exit 3), a source diagnostic without ``file:line:col`` or a JSON error
that does not name its file, or a silent wrong value (an accepted model whose flat tables are
not distributions, an accepted policy whose value is non-finite or out of bounds). A sample
also goes through the CLI.

``test_regressions`` keeps the inputs that crashed once, each with the error it must give.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from fuzzing import BAD, KINDS, Fuzzer, judge_source, judged
from typer.testing import CliRunner

from macdec_dsl.check import run_checks
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError, render_all
from macdec_dsl.flat import flat_tensors
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program

REPO_ROOT = Path(__file__).resolve().parent.parent
SEED = 20  # the campaign's seed is 0: CI looks at other mutants than the closing note's run
PER_SEED = {"source": 5, "model": 6, "policy": 8}  # mutants per seed file and kind

# A small valid domain with most constructs (families, ranges, sets, rules, joint init,
# match, options with parameters, heuristics with after()/at_start()), so that mutants
# reach every pass; the bundled domains cover the rest.
RICH = """\
domain rich;
horizon 4;
discount 0.9;
agents r1, r2;
type Loc = {home, shelf};
type Level = 0..2;
set Movers : agents = {r1, r2};
set Spots : Loc = {shelf};
const p_ok = 0.75;
const top = 2;
state at[agents] : Loc;
state stock : Level;
state lit : bool;
state pair[Movers, Spots] : bool;
init at = home;
init at[r2] ~ {home: 0.5, shelf: 0.5};
init stock ~ uniform;
init lit = false;
init (pair[r1, shelf], pair[r2, shelf]) ~ {(true, false): 0.5, (false, true): 0.5};
action wait;
action go(d in Loc) for Movers {
  when at[self] != d {
    p_ok -> at[self] := d;
    1 - p_ok -> skip;
  } else -> skip;
}
action take for agents {
  when at[self] == shelf and stock > 0 -> stock := stock - 1, pair[self, shelf] := not pair[self, shelf];
  else -> skip;
}
rule flip(s in Spots) {
  when count(a in agents: does(a, take)) >= 2 and pair[r1, s] -> lit := not lit;
}
observe where : Loc = at[self];
observe full : bool {
  initially -> true;
  when stock == top and does(self, wait) -> {true: 0.9, false: 0.1};
  when stock >= 1 -> true;
  else -> false;
}
reward cost: -1;
reward got: 5 when exists(a in agents: does(a, take)) and stock > 0;
reward joint: match (r1, r2) {
  (take, take) -> 2,
  (go(_), wait) -> min(1, max(stock, 0)),
  else -> if lit then 1 else 0
};
option wait;
option take;
option fetch(d in Spots) for agents {
  start when where != d;
  policy {
    when where == d -> take;
    else -> go(d);
  }
  stop when where == d;
  stop when not full with 0.5;
}
heuristic for r1 {
  when at_start() -> fetch(shelf);
  when after(fetch(_)) and full -> take;
  else -> wait;
}
heuristic for r2 {
  when where == home -> fetch(shelf);
  else -> wait;
}
"""


FIXTURES = REPO_ROOT / "tests" / "fixtures"
EXTRA = {
    "rich.mdp": RICH,
    "fixtures/all_constructs.mdp": (FIXTURES / "all_constructs.mdp").read_text(encoding="utf-8"),
    "fixtures/all_constructs_common.mdp": (FIXTURES / "all_constructs_common.mdp").read_text(
        encoding="utf-8"
    ),
}


@pytest.fixture(scope="module")
def fuzzer(tmp_path_factory: pytest.TempPathFactory) -> Fuzzer:
    return Fuzzer.create(tmp_path_factory.mktemp("fuzz"), SEED, EXTRA)


def test_every_bundled_domain_and_include_is_a_seed(fuzzer: Fuzzer) -> None:
    """Every domain (and each file it includes) is a source seed, its compiled model a model
    seed (building the fuzzer compiled them all); the extra seeds are judged as expected."""
    domains = sorted((REPO_ROOT / "domains").glob("*.mdp"))
    names = {s.name for s in fuzzer.sources}
    assert {f"domains/{p.name}" for p in domains} <= names
    for p in domains:
        for inc in re.findall(r'include "([^"]+)";', p.read_text(encoding="utf-8")):
            assert f"domains/{inc}" in names
    assert len(fuzzer.models) == len(domains) and len(fuzzer.policies) >= 2
    assert judged(judge_source, fuzzer.workdir / "rich.mdp") == ("accepted", "")
    assert judged(judge_source, fuzzer.workdir / "fixtures/all_constructs.mdp")[0] == "refused"  # syntax only


@pytest.mark.parametrize("kind", KINDS)
def test_mutants(fuzzer: Fuzzer, kind: str) -> None:
    """PER_SEED[kind] mutants of every seed file of the kind: none bad."""
    outcomes = [
        fuzzer.run(kind, seed_index * 1000 + k, seed_index)
        for seed_index in range(len(fuzzer.seeds(kind)))
        for k in range(PER_SEED[kind])
    ]
    bad = [o.summary() for o in outcomes if o.bad]
    assert not bad, "\n".join(bad)
    assert {o.status for o in outcomes} <= {"accepted", "refused"}
    assert any(o.status == "accepted" for o in outcomes)  # the mutants are not all trivially refused


SOURCE_ERROR = re.compile(r"^\S.*:\d+:\d+: (error|warning): ")


@pytest.mark.parametrize("kind", KINDS)
def test_cli_sample(fuzzer: Fuzzer, kind: str) -> None:
    """A few mutants through the CLI: exit 0 or 1 (never 3), and every error line positioned
    (sources) or naming its file (JSON); for a source the exit code agrees with the verdict."""
    runner = CliRunner()
    seeds = fuzzer.seeds(kind)
    for k in range(4):
        index = 90_000 + k
        seed = seeds[index % len(seeds)]
        outcome = fuzzer.run(kind, index)
        assert not outcome.bad, outcome.summary()
        path = fuzzer.workdir / (seed.name if kind == "source" else outcome.file)
        path.write_bytes(outcome.mutant)
        if kind == "source":
            args = ["check", str(fuzzer.workdir / seed.main)]
        elif kind == "model":
            args = ["simulate", str(path), "heuristic", "--episodes", "5", "--horizon", "20"]
        else:
            model = fuzzer.workdir / f"{seed.name.split('.')[0]}.model.json"
            args = ["simulate", str(model), str(path), "--episodes", "5", "--horizon", "20"]
        try:
            result = runner.invoke(app, args)
        finally:
            if kind == "source":
                path.write_text(seed.text, encoding="utf-8")
        output = result.output
        assert result.exit_code in (0, 1), (outcome.summary(), result.exit_code, output)
        assert "Traceback" not in output and "bug in macdec" not in output
        errors = [line for line in output.splitlines() if "error: " in line]
        if kind == "source":
            assert (result.exit_code == 0) == (outcome.status == "accepted"), (outcome.summary(), output)
            assert all(SOURCE_ERROR.match(line) for line in errors), output
        elif result.exit_code == 1:
            assert errors and all(path.name in line for line in errors), output


def run_pipeline(text: str, tmp_path: Path) -> None:
    """A regression input through the fuzzer's judge: accepted or refused, nothing bad."""
    path = tmp_path / "regression.mdp"
    path.write_text(text, encoding="utf-8")
    status, detail = judged(judge_source, path)
    assert status not in BAD, f"{status}: {detail}"


# Inputs that once crashed (or hung) the front end, with a phrase of the diagnostic they give now.
def _edit(old: str, new: str) -> str:
    assert old in RICH
    return RICH.replace(old, new, 1)


REGRESSIONS = {
    "init by division by zero": (_edit("init lit = false;", "init stock = 1/0;"), "division by zero"),
    "huge literal written": (
        _edit("action wait;", "action wait { stock := 99999999999999999999999; }"),
        "too large",
    ),
    "huge literal added": (
        _edit("action wait;", "action wait { stock := stock + 99999999999999999999999; }"),
        "too large",
    ),
    "infinite float": (_edit("reward cost: -1;", "reward cost: 1e999;"), "too large"),
    "non-integer value of a range": (
        _edit("init lit = false;", "init lit = false; init stock = 1.5;"),
        "whole numbers",
    ),
    "constant out of a range": (_edit("action wait;", "action wait { stock := 7; }"), "outside the values"),
    "not-a-number probability": (_edit("const p_ok = 0.75;", "const p_ok = 0 * 1e999;"), "too large"),
    "negative probabilities summing to 1": (
        _edit("p_ok -> at[self] := d;", "1.5 -> at[self] := d;"),
        "not between 0 and 1",
    ),
    "deep quantifier unrolling": (
        _edit("reward cost: -1;", "type Big = 0..3000; reward cost: count(x in Big: stock > x);"),
        None,
    ),
    "long dynamic family index": (
        _edit(
            "state lit : bool;",
            "type Big = 0..2000; state lit : bool; state bits[Big] : bool;"
            " init bits = false; reward zz: if bits[stock] then 1 else 0;",
        ),
        None,
    ),
    "long match": (
        _edit(
            "reward cost: -1;",
            "reward cost: match (r1) {" + ", ".join(f"(go(home)) -> {k}" for k in range(1500)) + "};",
        ),
        None,
    ),
    "deeply nested text": (
        _edit("reward cost: -1;", "reward cost: " + "(" * 5000 + "1" + ")" * 5000 + ";"),
        None,
    ),
    "very long sum": (_edit("reward cost: -1;", "reward cost: " + "1 + " * 5000 + "1;"), "nested too deeply"),
    "huge range": (_edit("type Level = 0..2;", "type Level = 0..20000000000;"), "at most 100,000"),
    "huge family": (
        _edit(
            "state lit : bool;",
            "state lit : bool; state many[Level, Level, Level, Level, Level, Level, Level,"
            " Level, Level, Level, Level, Level, Level, Level] : bool;",
        ),
        "at most 100,000",
    ),
    "huge grounding": (
        _edit("action wait;", "type Big = 0..300; action wait(a in Big, b in Big, c in Big);"),
        "parameter combinations",
    ),
    "constant cycle in a range bound": (
        _edit("const top = 2;", "const top = bot; const bot = top; type Z = 0..top;"),
        "defined in terms of each other",
    ),
    "observation enum reusing a value": (
        _edit("observe where : Loc = at[self];", "observe where : {home, far} = far;"),
        "duplicate definition of 'home'",
    ),
    "unknown parameter set": (_edit("action wait;", "action wait(d in Lco);"), "unknown set 'Lco'"),
    "unknown agent in for": (
        _edit("option fetch(d in Spots) for agents {", "option fetch(d in Spots) for agnets {"),
        "not an agent",
    ),
    "set with no valid member": (
        _edit("set Spots : Loc = {shelf};", "set Spots : Loc = {nowhere};"),
        "not a value of type 'Loc'",
    ),
    "bare bool variable as a guard": (
        _edit("action wait;", "action wait { when lit -> lit := false; }"),
        None,
    ),
    "bare bool variable as an observation case": (
        _edit("when stock >= 1 -> true;", "when lit -> true;"),
        None,
    ),
    "negated error placeholder": (
        _edit("const top = 2;", "const top = 2; const bad = -does(self, _);"),
        "does() is only available",
    ),
    "index by a non-integer": (
        _edit(
            "state lit : bool;",
            "state lit : bool; state bits[Level] : bool; init bits = true;"
            " reward zz: if bits[1 / 2] then 1 else 0;",
        ),
        "is not in Level",
    ),
}


@pytest.mark.parametrize("case", sorted(REGRESSIONS))
def test_regressions(case: str, tmp_path: Path) -> None:
    text, phrase = REGRESSIONS[case]
    run_pipeline(text, tmp_path)
    if phrase is None:
        return
    try:
        loaded = load_text(text, "regression.mdp")
    except MacdecError as exc:
        rendered = exc.render()
    else:
        rendered = render_all(run_checks(loaded), loaded.sources)
    assert phrase in rendered, rendered


def test_bare_bool_variable_is_a_condition() -> None:
    """A bool state variable stored as 0/1 works as a guard and as an observation case."""
    text = """
    agents a1;
    state on : bool;
    init on = true;
    action off { when on -> on := false; }
    observe lit : bool { when on -> true; else -> false; }
    """
    model = compile_program(load_text(text, "bool.mdp"))
    flat = flat_tensors(model)
    assert flat.T[1, 0].tolist() == [1.0, 0.0]  # on -> off
    assert flat.T[0, 0].tolist() == [1.0, 0.0]  # off stays off
    assert flat.O[0, :, 1].tolist() == [0.0, 1.0]  # 'lit' is seen exactly when on
