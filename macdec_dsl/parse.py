"""parse: source text -> :class:`ast.Program` (syntax errors become diagnostics).

The LALR parser is built once per process from ``grammar/macdec.lark`` (and cached on disk
by lark); ``build_parser(strict=True)`` is what the tests use to fail on a new conflict.
"""

from __future__ import annotations

import functools
from pathlib import Path

from lark import Lark, Token, UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken
from lark.exceptions import VisitError

from . import ast
from .errors import Diagnostic, MacdecError
from .resources import grammar_path
from .span import Span
from .transform import ToAst

_TOKEN_WORDS = {
    "SEMICOLON": "';'",
    "COLON": "':'",
    "COMMA": "','",
    "LPAR": "'('",
    "RPAR": "')'",
    "LBRACE": "'{'",
    "RBRACE": "'}'",
    "LSQB": "'['",
    "RSQB": "']'",
    "EQUAL": "'='",
    "NAME": "a name",
    "INT": "an integer",
    "FLOAT": "a number",
    "STRING": "a string",
    "CMP_OP": "a comparison",
    "PLUS": "'+'",
    "MINUS": "'-'",
    "MUL_OP": "'*' or '/'",
    "TILDE": "'~'",
    "__ANON_0": "'..'",
}


def build_parser(strict: bool = False) -> Lark:
    return Lark(
        grammar_path().read_text(encoding="utf-8"),
        parser="lalr",
        lexer="basic",
        propagate_positions=True,
        maybe_placeholders=True,
        strict=strict,
        cache=not strict,
    )


@functools.cache
def _parser() -> Lark:
    return build_parser()


@functools.cache
def keywords() -> frozenset[str]:
    """The reserved words: every string terminal of the grammar that looks like a name."""
    words = set()
    for term in _parser().terminals:
        pattern = term.pattern
        if pattern.type == "str" and pattern.value.isidentifier():
            words.add(pattern.value)
    return frozenset(words)


def parse(text: str, file: str = "<input>") -> ast.Program:
    """Parse one source file. Raises :class:`MacdecError` with a positioned diagnostic."""
    try:
        tree = _parser().parse(text)
    except UnexpectedInput as exc:
        raise MacdecError(_syntax_diagnostic(exc, text, file), {file: text}) from None
    except RecursionError:
        raise MacdecError(Diagnostic(f"{file}: {TOO_DEEP}"), {file: text}) from None
    try:
        return ToAst(file).transform(tree)
    except VisitError as exc:  # a bug in the transformer, never the user's fault
        if isinstance(exc.orig_exc, RecursionError):
            raise MacdecError(Diagnostic(f"{file}: {TOO_DEEP}"), {file: text}) from None
        raise exc.orig_exc from None
    except RecursionError:
        raise MacdecError(Diagnostic(f"{file}: {TOO_DEEP}"), {file: text}) from None


TOO_DEEP = "the text is nested too deeply to be read (split long expressions into constants)"

# Words that start a declaration: after a missing ';' the parser stops at one of them.
_DECLARATION_WORDS = frozenset(
    [
        "domain",
        "include",
        "horizon",
        "discount",
        "agents",
        "type",
        "set",
        "const",
        "state",
        "init",
        "action",
        "rule",
        "observe",
        "reward",
        "option",
        "heuristic",
    ]
)

# Characters that are not in the language, with what to write instead.
_CHARACTER_HINTS = {
    "#": "comments start with '//'",
    "'": "names are written without quotes",
    '"': "strings are only used in 'include'; names are written without quotes",
    "&": "write 'and'",
    "|": "write 'or'",
    "!": "write 'not' (or '!=' for 'is not equal to')",
    "%": "there is no remainder operator",
    "≤": "write '<='",
    "≥": "write '>='",
    "≠": "write '!='",
    "→": "write '->'",
}


def parse_file(path: str | Path) -> ast.Program:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MacdecError(f"cannot read {path}: {exc}") from None
    return parse(text, str(path))


def _describe(token_type: str) -> str:
    if token_type in _TOKEN_WORDS:
        return _TOKEN_WORDS[token_type]
    if token_type.startswith("__ANON"):  # a literal the grammar does not name, e.g. ':='
        terminal = next((t for t in _parser().terminals if t.name == token_type), None)
        if terminal is not None and terminal.pattern.type == "str":
            return f"'{terminal.pattern.value}'"
    if token_type.isupper() and token_type.lower() in keywords():
        return f"'{token_type.lower()}'"
    return token_type.lower()


def _previous_token(text: str, tok: Token) -> Token | None:
    """The token just before ``tok`` (comments and whitespace skipped)."""
    prev = None
    try:
        for t in _parser().lex(text):
            if (t.start_pos or 0) >= (tok.start_pos or 0):
                break
            prev = t
    except UnexpectedInput:  # pragma: no cover - the text before the error token lexes fine
        return prev
    return prev


def _syntax_diagnostic(exc: UnexpectedInput, text: str, file: str) -> Diagnostic:
    line = getattr(exc, "line", 1) or 1
    column = getattr(exc, "column", 1) or 1
    start = getattr(exc, "pos_in_stream", 0) or 0
    width = 1
    hint = None
    if isinstance(exc, UnexpectedToken):
        tok: Token = exc.token
        try:
            accepted = set(exc.interactive_parser.accepts()) if exc.interactive_parser else set()
        except Exception:  # noqa: BLE001 - fall back to the parser's own expectation set
            accepted = set()
        accepted = accepted or set(exc.expected)
        expected = sorted({_describe(t) for t in accepted if not t.startswith("$")})
        if tok.type == "$END":
            message = "unexpected end of file"
        else:
            message = f"unexpected {str(tok)!r}"
            width = max(1, len(str(tok)))
            if str(tok) in keywords() and "NAME" in accepted:
                hint = f"'{tok}' is a reserved word and cannot be used as a name; pick another name"
        if expected:
            shown = ", ".join(expected[:8]) + (", ..." if len(expected) > 8 else "")
            message += f"; expected {shown}"
        if hint is None and "SEMICOLON" in accepted and tok.type != "$END":
            prev = _previous_token(text, tok)
            if prev is not None and (
                str(tok) in _DECLARATION_WORDS or (prev.end_line or 0) < (tok.line or 0)
            ):
                message = f"missing ';' before {str(tok)!r}"
                hint = (
                    f"add ';' at the end of line {prev.end_line}"
                    if prev.end_line != tok.line
                    else (f"add ';' after {str(prev)!r}")
                )
    elif isinstance(exc, UnexpectedCharacters):
        char = text[start] if start < len(text) else ""
        message = f"unexpected character {char!r}"
        hint = _CHARACTER_HINTS.get(char)
    elif isinstance(exc, UnexpectedEOF):
        message = "unexpected end of file"
    else:  # pragma: no cover - lark raises only the three above
        message = "syntax error"
    span = Span(
        file=file,
        line=line,
        column=column,
        end_line=line,
        end_column=column + width,
        start=start,
        end=start + width,
    )
    return Diagnostic(f"syntax error: {message}", span, "error", hint)
