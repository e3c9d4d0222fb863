"""Fuzzing the front end: mutated domains are rejected with diagnostics, never with a crash.

The bundled domains (and a small domain using most constructs) are cut into tokens with a
simple regex; hypothesis deletes, duplicates, swaps and replaces tokens (a replacement is
another token of the same file), and the whole pipeline must then either succeed or raise
:class:`MacdecError`: load, the checks, and for a clean result the compiler and (for small
models) the flat tensors. Any other exception is a bug in macdec.

``test_regressions`` keeps the inputs that crashed once, each with the error it must give.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from macdec_dsl.check import run_checks
from macdec_dsl.errors import MacdecError, render_all
from macdec_dsl.flat import flat_tensors
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program

REPO_ROOT = Path(__file__).resolve().parent.parent
FLAT_LIMIT = 5000  # states x joint actions for which the flat tensors are built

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

TOKEN = re.compile(
    r"//[^\n]*"  # comment
    r'|"[^"\n]*"'  # string
    r"|[0-9]+\.[0-9]+(?:[eE][-+]?[0-9]+)?|[0-9]+(?:[eE][-+]?[0-9]+)?"  # number
    r"|[A-Za-z_][A-Za-z0-9_]*"  # name or keyword
    r"|:=|->|\.\.|==|!=|<=|>="  # two-character operators
    r"|\s+"  # layout
    r"|.",  # any other character
    re.S,
)


def tokenize(text: str) -> list[str]:
    tokens = TOKEN.findall(text)
    assert "".join(tokens) == text
    return tokens


def kind(token: str) -> str:
    if token[0].isalpha() or token[0] == "_":
        return "name"
    if token[0].isdigit():
        return "number"
    return token


def _seeds() -> dict[str, str]:
    """File name (as the loader sees it; includes resolve beside it) -> text."""
    seeds = {
        f"domains/{p.name}": p.read_text(encoding="utf-8")
        for p in sorted((REPO_ROOT / "domains").glob("*.mdp"))
    }
    fixture = REPO_ROOT / "tests" / "fixtures" / "all_constructs.mdp"
    if fixture.exists():
        seeds[str(fixture)] = fixture.read_text(encoding="utf-8")
    seeds["rich.mdp"] = RICH
    return seeds


SEEDS = _seeds()
TOKENS = {name: tokenize(text) for name, text in SEEDS.items()}


def run_pipeline(text: str, file: str) -> None:
    """Everything a user can run on a domain; only MacdecError may come out."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            loaded = load_text(text, file)
            diagnostics = run_checks(loaded)
            assert all(d.message for d in diagnostics)
            render_all(diagnostics, loaded.sources)
            if any(d.severity == "error" for d in diagnostics):
                return
            model = compile_program(loaded)  # the checks passed, so this must too
            if model.n_states * model.n_joint_actions <= FLAT_LIMIT:
                flat_tensors(model)
        except MacdecError as exc:
            exc.render()


@st.composite
def mutants(draw: st.DrawFn) -> tuple[str, str]:
    name = draw(st.sampled_from(sorted(SEEDS)))
    tokens = list(TOKENS[name])
    for _ in range(draw(st.integers(1, 3))):
        live = [k for k, t in enumerate(tokens) if t and not t.isspace() and not t.startswith("//")]
        i = draw(st.sampled_from(live))
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "replace", "replace_same_kind"]))
        if op == "delete":
            tokens[i] = ""
        elif op == "duplicate":
            tokens[i] = f"{tokens[i]} {tokens[i]}"
        elif op == "swap":
            j = live[(live.index(i) + 1) % len(live)]
            tokens[i], tokens[j] = tokens[j], tokens[i]
        else:
            pool = [k for k in live if op == "replace" or kind(tokens[k]) == kind(tokens[i])]
            tokens[i] = tokens[draw(st.sampled_from(pool))]
    return name, "".join(tokens)


def test_seeds_are_valid() -> None:
    """The mutants start from domains the checker accepts (all_constructs is syntax-only)."""
    for name, text in SEEDS.items():
        if "all_constructs" in name:
            continue
        loaded = load_text(text, name)
        assert not [d for d in run_checks(loaded) if d.severity == "error"], name


@settings(
    max_examples=1500,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(mutants())
def test_mutated_domains_fail_only_with_macdec_error(mutant: tuple[str, str]) -> None:
    name, text = mutant
    run_pipeline(text, name)


# Tokens that are not in the files but probe the edges: huge and non-finite numbers, zero,
# keywords and builtins where names are expected, stray brackets.
EDGE_TOKENS = [
    "0",
    "0.0",
    "-1",
    "2.5",
    "1e999",
    "99999999999999999999",
    "3000",
    "1/0",
    "true",
    "agents",
    "self",
    "_",
    "uniform",
    "not",
    "if",
    "..",
    "==",
    "(",
    ")",
    "{",
    "}",
    ",",
    ";",
    "does(self, _)",
    "at_start()",
    "after(_)",
]


@st.composite
def edge_mutants(draw: st.DrawFn) -> tuple[str, str]:
    name = draw(st.sampled_from(sorted(SEEDS)))
    tokens = list(TOKENS[name])
    for _ in range(draw(st.integers(1, 2))):
        live = [k for k, t in enumerate(tokens) if t and not t.isspace() and not t.startswith("//")]
        tokens[draw(st.sampled_from(live))] = draw(st.sampled_from(EDGE_TOKENS))
    return name, "".join(tokens)


@settings(
    max_examples=400,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(edge_mutants())
def test_edge_tokens_fail_only_with_macdec_error(mutant: tuple[str, str]) -> None:
    name, text = mutant
    run_pipeline(text, name)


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
def test_regressions(case: str) -> None:
    text, phrase = REGRESSIONS[case]
    run_pipeline(text, "regression.mdp")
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
