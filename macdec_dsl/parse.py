"""parse: source text -> :class:`ast.Program` (syntax errors become diagnostics).

The LALR parser is built once per process from ``grammar/macdec.lark``; ``build_parser(strict=True)``
is what the tests use to fail on a new conflict.

Building the tables takes about 0.6 s, so the built parser is cached in the user's own cache
folder (``$XDG_CACHE_HOME/macdec`` or ``~/.cache/macdec``), never in the shared temp folder
where lark's own ``cache=True`` puts a pickle that anyone could plant. The cache is JSON, so a
damaged or hostile file can at worst make macdec rebuild the parser, never run code; it is only
read from a folder and file that the user owns and no one else can write.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import lark
from lark import Lark, Token, Tree, UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken
from lark.exceptions import VisitError

from . import ast
from .cache import cache_dir, is_private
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


_OPTIONS: dict[str, Any] = {
    "parser": "lalr",
    "lexer": "basic",
    "propagate_positions": True,
    "maybe_placeholders": True,
}
_CACHE_FORMAT = "macdec-parser-1"
SETTING_START = "setting_text"
"""The start symbol of the value of a ``--set NAME=VALUE`` option (its own parser, built when
first needed)."""


def build_parser(strict: bool = False, start: str = "start") -> Lark:
    """The parser; ``strict`` builds it from the grammar (no cache) and fails on any conflict.
    ``start`` is the start symbol: ``start`` (a file) or :data:`SETTING_START`."""
    grammar = grammar_path().read_text(encoding="utf-8")
    options = _OPTIONS if start == "start" else {**_OPTIONS, "start": start}
    if strict:
        return Lark(grammar, strict=True, cache=False, **options)
    key = hashlib.sha256(
        "\0".join(
            [_CACHE_FORMAT, grammar, repr(sorted(options.items())), lark.__version__, sys.version]
        ).encode()
    ).hexdigest()
    folder = cache_dir()
    cached = _load_cached(folder, key) if folder is not None else None
    if cached is not None:
        return cached
    parser = Lark(grammar, cache=False, **options)
    if folder is not None:
        _save_cached(parser, folder, key)
    return parser


def _load_cached(folder: Path, key: str) -> Lark | None:
    file = folder / f"parser-{key[:32]}.json"
    if not (is_private(folder) and is_private(file)):
        return None
    try:
        with file.open(encoding="utf-8") as f:
            stored = json.load(f)
        if not isinstance(stored, dict) or stored.get("key") != key:
            return None
        data, memo = _decode(stored["data"]), _decode(stored["memo"])
        return Lark._load_from_dict(data, memo, propagate_positions=True)
    except Exception:  # noqa: BLE001 - a damaged cache only means building the parser again
        return None


def _save_cached(parser: Lark, folder: Path, key: str) -> None:
    from lark.grammar import Rule
    from lark.lark import _LOAD_ALLOWED_OPTIONS  # what lark's own cache leaves out
    from lark.lexer import TerminalDef

    try:
        data, memo = parser.memo_serialize([TerminalDef, Rule])
        data["options"] = {n: v for n, v in data["options"].items() if n not in _LOAD_ALLOWED_OPTIONS}
        text = json.dumps({"key": key, "data": _encode(data), "memo": _encode(memo)})
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not is_private(folder):
            return
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".parser-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, folder / f"parser-{key[:32]}.json")
        except BaseException:
            os.unlink(tmp)
            raise
    except Exception:  # noqa: BLE001 - no cache (read-only home, full disk...) is only slower
        return


def _encode(value: Any) -> Any:
    """Plain JSON for lark's serialized tables, keeping tuples and non-string dict keys."""
    if isinstance(value, tuple):
        return ["t", [_encode(v) for v in value]]
    if isinstance(value, list):
        return ["l", [_encode(v) for v in value]]
    if isinstance(value, dict):
        return ["d", [[_encode(k), _encode(v)] for k, v in value.items()]]
    if value is None or isinstance(value, (str, int, float)):
        return value
    raise TypeError(f"cannot cache a {type(value).__name__}")


def _decode(value: Any) -> Any:
    if not isinstance(value, list):
        return value
    tag, items = value
    if tag == "t":
        return tuple(_decode(v) for v in items)
    if tag == "l":
        return [_decode(v) for v in items]
    if tag == "d":
        return {_decode(k): _decode(v) for k, v in items}
    raise ValueError(f"unknown tag {tag!r}")


@functools.cache
def _parser() -> Lark:
    return build_parser()


@functools.cache
def _setting_parser() -> Lark:
    return build_parser(start=SETTING_START)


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
    result = _parse(text, file, _parser())
    assert isinstance(result, ast.Program)
    return result


def parse_setting(text: str, file: str) -> ast.Node:
    """Parse the value of a ``--set NAME=VALUE`` option (``file`` names it in diagnostics): what an
    instance file's setting may hold, where a list may leave out its braces (``r1, r2``)."""
    return _parse(text, file, _setting_parser())


def _parse(text: str, file: str, parser: Lark) -> Any:
    try:
        tree = parser.parse(text)
    except UnexpectedInput as exc:
        raise MacdecError(_syntax_diagnostic(exc, text, file), {file: text}) from None
    except RecursionError as exc:
        raise MacdecError(_too_deep(exc, file), {file: text}) from None
    try:
        return ToAst(file).transform(tree)
    except VisitError as exc:
        if isinstance(exc.orig_exc, RecursionError):
            raise MacdecError(_too_deep(exc.orig_exc, file), {file: text}) from None
        if isinstance(exc.orig_exc, MacdecError):  # the user's error found while building the AST
            raise MacdecError(exc.orig_exc.diagnostics, {file: text}) from None
        raise exc.orig_exc from None  # a bug in the transformer, never the user's fault
    except RecursionError as exc:
        raise MacdecError(_too_deep(exc, file), {file: text}) from None


def _too_deep(exc: BaseException, file: str) -> Diagnostic:
    """The "nested too deeply" error, at the innermost tree node being read when Python's stack
    ran out, that is, where the depth limit was crossed (else at 1:1)."""
    span = Span(file=file, line=1, column=1, end_line=1, end_column=2, start=0, end=1)
    tb = exc.__traceback__
    while tb is not None:
        node = tb.tb_frame.f_locals.get("tree")
        meta = getattr(node, "_meta", None)  # lark creates ``meta`` on first access
        if isinstance(node, Tree) and meta is not None and not getattr(meta, "empty", True):
            span = Span(
                file=file,
                line=meta.line,
                column=meta.column,
                end_line=meta.line,
                end_column=meta.column + 1,
                start=meta.start_pos,
                end=meta.start_pos + 1,
            )
        tb = tb.tb_next
    return Diagnostic(TOO_DEEP, span)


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
        "relation",
        "symmetric",
        "define",
        "state",
        "init",
        "action",
        "rule",
        "observe",
        "reward",
        "terminal",
        "option",
        "heuristic",
        "param",
    ]
)

# Characters that are not in the language, with what to write instead.
_CHARACTER_HINTS = {
    "#": "comments start with '//'",
    "'": "names are written without quotes",
    '"': "strings are only used in 'include' and 'instance'; names are written without quotes",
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
    return parse(read_source(path), str(path))


def read_source(path: Path, span: Span | None = None) -> str:
    """The text of a source file; one that cannot be read is a :class:`MacdecError` (at ``span``,
    the include that names it, if given; an undecodable byte is reported at its own position)."""
    try:
        data = path.read_bytes()
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise MacdecError(Diagnostic(f"cannot read {_shorten(str(path))}: {reason}", span)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        before = data[: exc.start].decode("utf-8", errors="replace")
        line = before.count("\n") + 1
        column = len(before) - (before.rfind("\n") + 1) + 1
        offset = len(before)
        text = data.decode("utf-8", errors="replace")
        at = Span(
            file=str(path),
            line=line,
            column=column,
            end_line=line,
            end_column=column + 1,
            start=offset,
            end=offset + 1,
        )
        message = f"cannot read {path}: byte 0x{data[exc.start]:02x} is not valid UTF-8"
        raise MacdecError(Diagnostic(message, at, hint="save the file as UTF-8"), {str(path): text}) from None


def _shorten(text: str, limit: int = 80) -> str:
    """``text``, cut in the middle with '...' when longer than ``limit`` characters."""
    if len(text) <= limit:
        return text
    half = (limit - 3) // 2
    return text[:half] + "..." + text[-half:]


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
            message = f"unexpected {_shorten(str(tok))!r}"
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
                message = f"missing ';' before {_shorten(str(tok))!r}"
                hint = (
                    f"add ';' at the end of line {prev.end_line}"
                    if prev.end_line != tok.line
                    else (f"add ';' after {_shorten(str(prev))!r}")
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
