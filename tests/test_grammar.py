"""The grammar stays conflict-free, and the parser is built once per process.

``build_parser(strict=True)`` makes lark fail on any shift/reduce or reduce/reduce conflict
and on terminals that can match the same text (checked with ``interegular``), so a grammar
change that introduces an ambiguity fails here, not in some far-away parse.
"""

from __future__ import annotations

import pytest
from lark import Lark

from macdec_dsl import parse
from macdec_dsl.errors import MacdecError

DECLARATION_WORDS = [
    "domain",
    "include",
    "horizon",
    "discount",
    "agents",
    "type",
    "set",
    "const",
    "relation",
    "symmetric",
    "define",
    "state",
    "init",
    "action",
    "rule",
    "observe",
    "reward",
    "option",
    "heuristic",
    "param",
    "instance",
]


def test_grammar_builds_in_strict_mode() -> None:
    parser = parse.build_parser(strict=True)
    assert isinstance(parser, Lark)
    assert parser.options.parser == "lalr"
    assert parser.options.lexer == "basic"


def test_strict_parser_parses_like_the_cached_one() -> None:
    text = "domain d; agents a1, a2; type Side = {left, right}; state tiger : Side;"
    assert parse.build_parser(strict=True).parse(text) == parse._parser().parse(text)


def test_the_set_value_parser_builds_in_strict_mode() -> None:
    """The value of a --set option has a start symbol (and a parser) of its own."""
    strict = parse.build_parser(strict=True, start=parse.SETTING_START)
    for value in ("r1, r2", "(a, b), (c, d)", "0..3", "{a: 1, else: 0}", "1 / 3"):
        assert strict.parse(value) == parse._setting_parser().parse(value)


def test_cached_parser_is_built_once() -> None:
    first = parse._parser()
    parse.parse("agents a1;", "one.mdp")
    parse.parse("agents a2;", "two.mdp")
    assert parse._parser() is first
    info = parse._parser.cache_info()
    assert info.currsize == 1 and info.misses <= 1


def test_every_declaration_word_is_reserved() -> None:
    assert set(DECLARATION_WORDS) <= parse.keywords()
    assert {"true", "false", "self", "uniform", "skip", "else", "when"} <= parse.keywords()


@pytest.mark.parametrize("word", sorted(parse.keywords()))
def test_reserved_word_as_a_name_gets_a_hint(word: str) -> None:
    with pytest.raises(MacdecError) as info:
        parse.parse(f"agents a1;\nconst {word} = 1;\n", "k.mdp")
    (diagnostic,) = info.value.diagnostics
    assert diagnostic.span is not None
    assert (diagnostic.span.line, diagnostic.span.column) == (2, 7)
    assert diagnostic.hint is not None and "reserved word" in diagnostic.hint
