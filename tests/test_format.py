"""The formatter: parse(format(p)) has p's structure, format is idempotent, docs snippets parse."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from macdec_dsl import ast
from macdec_dsl.ast import structure
from macdec_dsl.format import format_expr, format_program
from macdec_dsl.parse import keywords, parse

ROOT = Path(__file__).resolve().parent.parent
DOMAINS = sorted((ROOT / "domains").rglob("*.mdp"))  # with the include-only fragments in subfolders
FIXTURES = sorted((ROOT / "tests" / "fixtures").glob("*.mdp"))
ALL_CONSTRUCTS = ROOT / "tests" / "fixtures" / "all_constructs.mdp"
ALL_CONSTRUCTS_INSTANCE = ROOT / "tests" / "fixtures" / "all_constructs_instance.mdp"
LANGUAGE_DOC = ROOT / "docs" / "language.md"


def roundtrip(text: str) -> str:
    """Format ``text`` and check both invariants; returns the canonical text."""
    program = parse(text)
    canonical = format_program(program)
    again = parse(canonical)
    assert structure(again) == structure(program), canonical
    assert format_program(again) == canonical
    return canonical


def expr_of(text: str) -> ast.Node:
    return parse(f"const c = {text};").items[0].value  # type: ignore[union-attr]


def fmt(text: str) -> str:
    return format_expr(expr_of(text))


# ---- whole files ------------------------------------------------------------------------------


def test_there_are_domains() -> None:
    assert DOMAINS, "no domains/*.mdp found"


@pytest.mark.parametrize("path", DOMAINS + FIXTURES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_file_roundtrip(path: Path) -> None:
    roundtrip(path.read_text(encoding="utf-8"))


def test_all_constructs_fixture_covers_the_grammar() -> None:
    """Every reserved word and every AST node kind appears in the fixtures (an instance file is
    a file of its own kind: all_constructs_instance.mdp)."""
    domain = ALL_CONSTRUCTS.read_text(encoding="utf-8")
    instance = ALL_CONSTRUCTS_INSTANCE.read_text(encoding="utf-8")
    text = domain + "\n" + instance
    words = set(re.findall(r"[A-Za-z_]\w*", re.sub(r"//[^\n]*", "", text)))
    assert keywords() - words == set()
    kinds: set[str] = set()

    def walk(value: object) -> None:
        if isinstance(value, dict):
            kinds.add(str(value.get("kind")))
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)

    walk(structure(parse(domain)))
    walk(structure(parse(instance)))
    expected = {
        field.default
        for model in vars(ast).values()
        if isinstance(model, type) and issubclass(model, ast.Node) and "kind" in model.model_fields
        for field in [model.model_fields["kind"]]
        if isinstance(field.default, str)
    } | {"when", "else", "initially"}
    assert expected - kinds == set()
    for op in ["+", "-", "*", "/", "and", "or", "==", "!=", "<", "<=", ">", ">="]:
        assert f" {op} " in text, op


def test_empty_program() -> None:
    assert format_program(parse("")) == ""


def test_comments_are_dropped_layout_normalised() -> None:
    text = "// hello\ndomain   d ;  horizon 3;\n\nagents a;action  x {   }\n"
    assert roundtrip(text) == "domain d;\nhorizon 3;\n\nagents a;\n\naction x;\n"


# ---- expressions -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "(a + b) * c",
        "a - (b - c)",
        "a - b - c",
        "a / (b * c)",
        "a * b / c",
        "not (a and b)",
        "not a == b",
        "not not a",
        "(not a) == b",
        "-(x + 1)",
        "- -x",
        "-x * -y",
        "(a or b) and c",
        "a or b and c",
        "(a == b) == c",
        "a == (b == c)",
        "1 + (if c then 2 else 3) * 4",
        "(if c then 2 else 3) + 1",
        "if a then b else if c then d else e",
        "if (if a then b else c) then d else e",
        "if a or b then x + 1 else -y",
        "-(if c then 1 else 2)",
        "f(a + b, -c) + xs[i - 1, j]",
        "exists(x in S: p and q) or forall(y in agents: not r)",
        "count(x in S: does(x, open(_))) * sum(y in S: v[y])",
        "at_start()",
        "(match (a1) { (x) -> 1, else -> 2 }) + 1",
        "true != false",
        "self == a1",
        "0.1 + 1e-07 + 2.5e+20 + 3",
    ],
)
def test_expr_roundtrip(text: str) -> None:
    expr = expr_of(text)
    printed = format_expr(expr)
    assert structure(expr_of(printed)) == structure(expr), printed
    assert format_expr(expr_of(printed)) == printed


@pytest.mark.parametrize(
    ("text", "canonical"),
    [
        ("((a + b)) * c", "(a + b) * c"),
        ("a + (b + c)", "a + (b + c)"),
        ("(a + b) + c", "a + b + c"),
        ("(a * b) + c", "a * b + c"),
        ("a and (b or c)", "a and (b or c)"),
        ("(not a) and b", "not a and b"),
        ("not (a == b)", "not a == b"),
        ("-(-x)", "- -x"),
        ("(-x) * y", "-x * y"),
        ("-(x * y)", "-(x * y)"),
        ("(f(x))", "f(x)"),
        ("1.0 + 2", "1.0 + 2"),
        ("match (a1) { (x) -> 1 } + 0", "match (a1) {\n  (x) -> 1\n} + 0"),
    ],
)
def test_minimal_parentheses(text: str, canonical: str) -> None:
    assert fmt(text) == canonical


def test_negative_range_bound_reparses_as_number() -> None:
    text = roundtrip("type T = -3..-1;\nstate x : -2..n;\n")
    assert text == "type T = -3..-1;\n\nstate x : -2..n;\n"
    lo = parse(text).items[0].type.lo  # type: ignore[union-attr]
    assert isinstance(lo, ast.Num) and lo.value == -3


def test_constructed_negative_number_in_expression_parses() -> None:
    expr = ast.Binary(op="*", left=ast.Name(name="x"), right=ast.Num(value=-2))
    assert format_expr(expr) == "x * -2"
    assert format_expr(ast.Unary(op="-", operand=ast.Num(value=-2))) == "- -2"


def test_number_literals() -> None:
    assert format_expr(ast.Num(value=3)) == "3"
    assert format_expr(ast.Num(value=3.0)) == "3.0"
    assert format_expr(ast.Num(value=0.1)) == "0.1"
    assert format_expr(ast.Num(value=float("inf"))) == "1e999"
    with pytest.raises(ValueError):
        format_expr(ast.Num(value=float("nan")))


def test_distributions() -> None:
    init = parse("init (x, y[a]) ~ {(v, w): 0.25, (w, v): 1 - 0.25};").items[0]
    assert format_expr(init.value) == "{(v, w): 0.25, (w, v): 1 - 0.25}"  # type: ignore[union-attr]
    assert roundtrip("init x~uniform;") == "init x ~ uniform;\n"
    assert roundtrip("init (x, y) = z;") == "init (x, y) = z;\n"


# ---- declaration edge cases ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "canonical"),
    [
        ("observe o : T { else -> v; }", "observe o : T = v;\n"),
        ("observe o : T for a1 { else -> {v: 1}; }", "observe o : T for a1 = {v: 1};\n"),
        ("option o { policy { else -> act; } }", "option o {\n  policy -> act;\n}\n"),
        (
            "option o { policy { else -> uniform; } }",
            "option o {\n  policy {\n    else -> uniform;\n  }\n}\n",
        ),
        ("option o for a1;", "option o for a1;\n"),
        ("option o(d in L);", "option o(d in L);\n"),
        ("option o { }", "option o {}\n"),
        ("action a { }", "action a;\n"),
        ("action a for a1, S;", "action a for a1, S;\n"),
        ("action a { x := 1 ; }", "action a {\n  x := 1;\n}\n"),
        ("action a { skip; }", "action a {\n  skip;\n}\n"),
        (
            "action a { {0.5 -> x := 1; 0.5 -> skip;} }",
            "action a {\n  {\n    0.5 -> x := 1;\n    0.5 -> skip;\n  }\n}\n",
        ),
        (
            "action a { when g -> skip; else when h { 1.0 -> x := 1; } else -> y := uniform; }",
            "action a {\n  when g -> skip;\n  else when h {\n    1.0 -> x := 1;\n  }\n  else -> y := uniform;\n}\n",
        ),
        (
            "rule r { when g -> x := 1; when h -> x := 2; }",
            "rule r {\n  when g -> x := 1;\n  when h -> x := 2;\n}\n",
        ),
        ("reward r: 1 when a;", "reward r: 1 when a;\n"),
        ("heuristic for a1, a2 { else -> o; }", "heuristic for a1, a2 {\n  else -> o;\n}\n"),
        ('include "x/y.mdp";', 'include "x/y.mdp";\n'),
    ],
)
def test_declaration_forms(text: str, canonical: str) -> None:
    assert roundtrip(text) == canonical


def test_consecutive_chains_stay_separate_effects() -> None:
    program = parse(roundtrip("action a { when g -> x := 1; when h -> y := 1; else -> skip; }"))
    assert [len(e.clauses) for e in program.items[0].effects] == [1, 2]  # type: ignore[union-attr]


def test_match_indentation_follows_context() -> None:
    text = roundtrip("observe o : T { when match (a1) { (x) -> true, else -> false } -> v; else -> w; }")
    assert "  when match (a1) {\n    (x) -> true,\n    else -> false\n  } -> v;" in text


# ---- generated expressions ------------------------------------------------------------------------

_names = st.sampled_from(["x", "y", "left", "p_1", "_", "open"])
_leaves = st.one_of(
    st.integers(min_value=0, max_value=10**20).map(lambda v: ast.Num(value=v)),
    st.floats(min_value=0, allow_nan=False).map(lambda v: ast.Num(value=v)),
    st.booleans().map(lambda v: ast.Bool(value=v)),
    st.just(ast.SelfRef()),
    _names.map(lambda n: ast.Name(name=n)),
)
_ops = st.sampled_from(["+", "-", "*", "/", "and", "or", "==", "!=", "<", "<=", ">", ">="])


def _compound(sub: st.SearchStrategy[ast.Node]) -> st.SearchStrategy[ast.Node]:
    args = st.lists(sub, min_size=1, max_size=3)
    arm = st.builds(ast.MatchArm, patterns=st.none() | args, value=sub)
    return st.one_of(
        st.builds(ast.Binary, op=_ops, left=sub, right=sub),
        st.builds(ast.Unary, op=st.sampled_from(["-", "not"]), operand=sub),
        st.builds(ast.IfExpr, cond=sub, then=sub, other=sub),
        st.builds(ast.Index, name=_names, args=args),
        st.builds(ast.Call, name=_names, args=st.lists(sub, max_size=2)),
        st.builds(
            ast.Quant,
            op=st.sampled_from(["exists", "forall", "count", "sum"]),
            var=_names.map(lambda n: ast.Ident(name=n)),
            domain=st.sampled_from(["S", "agents"]),
            body=sub,
        ),
        st.builds(
            ast.Match,
            agents=st.lists(_names, min_size=1, max_size=2),
            arms=st.lists(arm, min_size=1, max_size=3),
        ),
    )


_exprs = st.recursive(_leaves, _compound, max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(_exprs)
def test_generated_expressions_roundtrip(expr: ast.Node) -> None:
    printed = format_expr(expr)
    back = expr_of(printed)
    assert structure(back) == structure(expr), printed
    assert format_expr(back) == printed


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.builds(ast.DistEntry, key=st.lists(_exprs, min_size=1, max_size=3), prob=_exprs),
        min_size=1,
        max_size=3,
    )
)
def test_generated_distributions_roundtrip(entries: list[ast.DistEntry]) -> None:
    dist = ast.DistLit(entries=entries)
    back = parse(f"init x ~ {format_expr(dist)};").items[0].value  # type: ignore[union-attr]
    assert structure(back) == structure(dist)


@pytest.mark.parametrize(
    ("text", "canonical"),
    [
        ("relation r(A) = {};", "relation r(A) = {};\n"),
        ("relation r(A) = {a, b};", "relation r(A) = {a, b};\n"),
        (
            "symmetric relation d(A, A) = {(a, b), (b, _)};",
            "symmetric relation d(A, A) = {(a, b), (b, _)};\n",
        ),
        (
            "const t(A, agents) : L = {(a, r1): x, (_, r2): y, else: z};",
            "const t(A, agents) : L = {(a, r1): x, (_, r2): y, else: z};\n",
        ),
        ("const t(A) : agents = {a: r1, else: r2};", "const t(A) : agents = {a: r1, else: r2};\n"),
        ("const t(A) : 0..3 = {a: -1 + 2};", "const t(A) : 0..3 = {a: -1 + 2};\n"),
        ("const t(A) = {a: 0.5, b: if c then 1 else 2};", "const t(A) = {a: 0.5, b: if c then 1 else 2};\n"),
        ("define f = 1;", "define f = 1;\n"),
        (
            "define f(x in A, q in agents) = x == a and does(q, go(_));",
            "define f(x in A, q in agents) = x == a and does(q, go(_));\n",
        ),
        (
            "const long_table(Loc, Loc) : Loc = {(dropoff, _): drop_door, (drop_door, dropoff): dropoff, (x, _): w};",
            "const long_table(Loc, Loc) : Loc = {\n  (dropoff, _): drop_door,\n  (drop_door, dropoff): dropoff,\n"
            "  (x, _): w\n};\n",
        ),
    ],
)
def test_table_relation_and_define_forms(text: str, canonical: str) -> None:
    assert roundtrip(text) == canonical


def test_macdec_format_prints_the_canonical_text(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from macdec_dsl.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["format", str(ALL_CONSTRUCTS)])
    assert result.exit_code == 0, result.output
    text = ALL_CONSTRUCTS.read_text(encoding="utf-8")
    assert result.stdout == format_program(parse(text))
    assert structure(parse(result.stdout)) == structure(parse(text))
    canonical = tmp_path / "c.mdp"
    canonical.write_text(result.stdout, encoding="utf-8")
    assert runner.invoke(app, ["format", str(canonical), "--check"]).exit_code == 0
    assert runner.invoke(app, ["format", str(ALL_CONSTRUCTS), "--check"]).exit_code == 1
    broken = tmp_path / "broken.mdp"
    broken.write_text("relation r(A) = {(a, b);\n", encoding="utf-8")
    failed = runner.invoke(app, ["format", str(broken)])
    assert failed.exit_code == 1 and "syntax error" in failed.output


# ---- the language documentation ------------------------------------------------------------------


def doc_blocks(kind: str) -> list[str]:
    text = LANGUAGE_DOC.read_text(encoding="utf-8")
    return re.findall(rf"^```{kind}\n(.*?)^```$", text, flags=re.M | re.S)


def test_doc_has_programs() -> None:
    assert len(doc_blocks("mdp")) >= 5


@pytest.mark.parametrize("index", range(len(doc_blocks("mdp"))) if LANGUAGE_DOC.exists() else [])
def test_doc_program_parses_and_roundtrips(index: int) -> None:
    roundtrip(doc_blocks("mdp")[index])


def test_doc_lists_every_reserved_word() -> None:
    text = LANGUAGE_DOC.read_text(encoding="utf-8")
    section = text.split("## Reserved words\n\n", 1)[1]
    listed = set(re.findall(r"`([a-z_]+)`", section.split("\n\n", 1)[0]))
    assert listed == keywords()


def test_doc_opens_with_dectiger() -> None:
    first = doc_blocks("mdp")[0]
    tiger = (ROOT / "domains" / "dectiger.mdp").read_text(encoding="utf-8")
    assert structure(parse(first)) == structure(parse(tiger))
