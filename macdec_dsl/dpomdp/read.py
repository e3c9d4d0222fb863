"""read_dpomdp: the MADP Toolbox ``.dpomdp`` text format -> :class:`FlatModel`.

A hand-written, line-aware reader. The format (documented by MADP's ``example.dpomdp``) is
newline sensitive: every header field and every entry starts a line, a single number stays
on its line, and vectors, matrices, ``uniform`` and ``identity`` start on the next line.
Fields inside a line are separated by ``:``; inside a field, tokens by white space.

Header (each field once, in this order)::

    agents: 2 | <names>            discount: 0.95          values: reward | cost
    states: 4 | <names>
    start: <state>  |  start:\\n<vector>|uniform  |  start include: <states>  |  start exclude: <states>
    actions:\\n<count or names of agent 1>\\n...     observations:\\n<count or names>\\n...

Entries, in any number and order (``ja``/``jo``: one name, index or ``*`` per agent, or one
joint index, or a single ``*``; ``s``/``s'``: a name, an index or ``*``)::

    T: ja : s : s' : p      T: ja : s :\\n<|S| probs>      T: ja :\\n<|S|x|S| matrix>|uniform|identity
    O: ja : s' : jo : p     O: ja : s' :\\n<|JO| probs>    O: ja :\\n<|S|x|JO| matrix>|uniform
    R: ja : s : s' : jo : r R: ja : s : s' :\\n<|JO| rewards>   R: ja : s :\\n<|S|x|JO| matrix>

Semantics follow MADP: a later T/O entry overwrites an earlier one; an R entry with ``s'`` and
``jo`` both ``*`` *sets* R(s, ja), otherwise it *adds* the expectation of its reward over the
T (and, with a specific ``jo``, O) read so far; ``values: cost`` negates R. Every problem is
reported as a :class:`MacdecError` whose span points at the offending token.

Speed: entry lines are split with ``str.split`` (no per-token regex); field texts are
resolved once and cached, so a 6 MB file with 190 000 entries reads in about a second.
Token columns are recomputed only when an error is reported.
"""

from __future__ import annotations

import difflib
import gzip
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from ..errors import Diagnostic, MacdecError
from ..span import Span
from .flat import (
    FlatModel,
    default_action_names,
    default_agent_names,
    default_observation_names,
    default_state_names,
)

__all__ = ["ROW_TOLERANCE", "load_dpomdp_text", "parse_dpomdp", "read_dpomdp"]

ROW_TOLERANCE = 1e-6
HEADER_ORDER = ("agents", "discount", "values", "states", "start", "actions", "observations")
_ORDER_HINT = "header fields come once each, in this order: " + ", ".join(HEADER_ORDER)

_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\Z")
_INT = re.compile(r"\d+\Z")
_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_\-]*\Z")
_TOKEN = re.compile(r"[^\s:]+|:")
_WORD = re.compile(r"\S+")

ANY = slice(None)  # a single '*': all values (and, for s'/jo in R entries, "not specified")
Sel = int | slice | np.ndarray


# -- loading ---------------------------------------------------------------------------------------
def load_dpomdp_text(source: str | os.PathLike[str] | bytes, file: str | None = None) -> tuple[str, str]:
    """The text of a ``.dpomdp`` source and the file name to report it under.

    ``source`` is a path (``str`` without a newline, or a ``PathLike``), the text itself (a
    ``str`` with a newline) or raw bytes. Gzip data (``.gz`` files) is decompressed.
    """
    if isinstance(source, str) and "\n" in source:
        return source, file or "<dpomdp>"
    if isinstance(source, bytes):
        data, name = source, file or "<dpomdp>"
    else:
        path = Path(source)
        name = file or str(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise MacdecError(Diagnostic(f"cannot read {path}: {exc.strerror or exc}")) from None
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise MacdecError(Diagnostic(f"cannot decompress {name}: {exc}")) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MacdecError(Diagnostic(f"{name} is not UTF-8 text: {exc}")) from None
    return text, name


def read_dpomdp(source: str | os.PathLike[str] | bytes, file: str | None = None) -> FlatModel:
    """Read a ``.dpomdp`` file (path, text or bytes; ``.gz`` allowed) into a :class:`FlatModel`.

    ``file`` names the source in diagnostics (default: the path, or ``<dpomdp>`` for text).
    """
    text, name = load_dpomdp_text(source, file)
    return parse_dpomdp(text, name)


def parse_dpomdp(text: str, file: str = "<dpomdp>") -> FlatModel:
    return _Parser(text, file).parse()


# -- helpers ---------------------------------------------------------------------------------------
def _block(sel: Sel) -> Sel:
    """An int selector as a length-1 slice, so block reads and writes keep every axis."""
    return slice(sel, sel + 1) if isinstance(sel, int) else sel


def _index(sels: Sequence[Sel], shape: tuple[int, ...]) -> Any:
    """A numpy index selecting the outer product of ``sels``, one axis per selector."""
    blocks = [_block(s) for s in sels]
    if sum(isinstance(s, np.ndarray) for s in blocks) <= 1:
        return tuple(blocks)
    arrays = [np.arange(n)[s] if isinstance(s, slice) else s for s, n in zip(blocks, shape, strict=False)]
    return np.ix_(*arrays)


def _joint_product(parts: Sequence[Sequence[int]], sizes: Sequence[int]) -> np.ndarray:
    idx = np.zeros(1, dtype=np.int64)
    for part, n in zip(parts, sizes, strict=True):
        idx = (idx[:, None] * n + np.asarray(part, dtype=np.int64)[None, :]).ravel()
    return idx


class _Domain:
    """One named index set (the states, or one agent's actions or observations)."""

    def __init__(self, kind: str, names: tuple[str, ...], declared: bool, owner: str = "") -> None:
        self.kind = kind  # "state", "action", "observation"
        self.names = names
        self.size = len(names)
        self.owner = owner  # "agent 1 (name)" for actions and observations
        self.index = {n: i for i, n in enumerate(names)} if declared else {}


# -- the parser ------------------------------------------------------------------------------------
class _Parser:
    def __init__(self, text: str, file: str) -> None:
        self.text = text
        self.file = file
        self.lines = text.splitlines()
        self.i = 0  # index of the next line to read
        self._starts: list[int] | None = None
        self._caches: dict[str, dict[str, object]] = {}

    # -- diagnostics -------------------------------------------------------------------------------
    def _line_start(self, lineno: int) -> int:
        if self._starts is None:
            starts = [0]
            for line in self.text.splitlines(keepends=True):
                starts.append(starts[-1] + len(line))
            self._starts = starts
        return self._starts[min(lineno - 1, len(self._starts) - 1)]

    def span(self, lineno: int, col0: int, length: int) -> Span:
        start = self._line_start(lineno) + col0
        length = max(1, length)
        return Span(
            file=self.file,
            line=lineno,
            column=col0 + 1,
            end_line=lineno,
            end_column=col0 + 1 + length,
            start=start,
            end=start + length,
        )

    def fail(
        self, message: str, lineno: int | None = None, col0: int = 0, length: int = 1, hint: str | None = None
    ) -> NoReturn:
        span = self.span(lineno, col0, length) if lineno is not None else None
        raise MacdecError(Diagnostic(message, span, hint=hint), {self.file: self.text})

    def raw(self, lineno: int) -> str:
        if not 1 <= lineno <= len(self.lines):
            return ""
        line = self.lines[lineno - 1]
        cut = line.find("#")
        return line if cut < 0 else line[:cut]

    def tokens(self, lineno: int) -> list[tuple[str, int]]:
        """(text, 0-based column) of every token of a line; ``:`` is a token of its own."""
        return [(m.group(), m.start()) for m in _TOKEN.finditer(self.raw(lineno))]

    def fail_line(self, message: str, lineno: int, hint: str | None = None) -> NoReturn:
        raw = self.raw(lineno)
        body = raw.strip()
        self.fail(message, lineno, raw.find(body) if body else 0, len(body), hint)

    def fail_end(self, message: str, lineno: int, hint: str | None = None) -> NoReturn:
        """An error about something missing at the end of a line."""
        raw = self.raw(lineno).rstrip()
        self.fail(message, lineno, len(raw), 1, hint)

    def field_bounds(self, lineno: int, field: int) -> tuple[int, int]:
        """Start and end column of the ``field``-th ``:``-separated field of a line."""
        raw = self.raw(lineno)
        pos = 0
        for _ in range(field):
            pos = raw.index(":", pos) + 1
        end = raw.find(":", pos)
        return pos, len(raw) if end < 0 else end

    def fail_field(
        self, message: str, lineno: int, field: int, tok: int | None = None, hint: str | None = None
    ) -> NoReturn:
        """Fail at token ``tok`` of a field (the whole field if None or missing; its end if empty)."""
        raw = self.raw(lineno)
        start, end = self.field_bounds(lineno, field)
        words = list(_WORD.finditer(raw, start, end))
        if tok is not None and tok < len(words):
            m = words[tok]
            self.fail(message, lineno, m.start(), m.end() - m.start(), hint)
        if words:
            self.fail(message, lineno, words[0].start(), words[-1].end() - words[0].start(), hint)
        self.fail(message, lineno, max(0, start - 1), 1, hint)  # the ':' opening the empty field

    # -- lines ---------------------------------------------------------------------------------------
    def next_line(self) -> tuple[int, str] | None:
        """The next line with content (comments and blank lines skipped), stripped."""
        lines = self.lines
        i, n = self.i, len(lines)
        while i < n:
            s = lines[i]
            i += 1
            if "#" in s:
                s = s[: s.index("#")]
            s = s.strip()
            if s:
                self.i = i
                return i, s
        self.i = i
        return None

    def last_lineno(self) -> int:
        return max(1, len(self.lines))

    # -- header ----------------------------------------------------------------------------------
    def field(self, name: str) -> tuple[int, list[tuple[str, int]], str]:
        """Read the header line ``name: ...``; return its line number, value tokens and form."""
        got = self.next_line()
        if got is None:
            self.fail_end(f"unexpected end of file: expected '{name}:'", self.last_lineno(), _ORDER_HINT)
        lineno = got[0]
        toks = self.tokens(lineno)
        word, col = toks[0]
        if word != name:
            if word in ("T", "O", "R") and len(toks) > 1 and toks[1][0] == ":":
                self.fail(
                    f"expected '{name}:' before the first {word}: entry", lineno, col, len(word), _ORDER_HINT
                )
            self.fail(f"expected '{name}:', found '{word}'", lineno, col, len(word), _ORDER_HINT)
        form = ":"
        rest = toks[1:]
        if name == "start" and rest and rest[0][0] in ("include", "exclude"):
            form = rest[0][0]
            rest = rest[1:]
        if not rest or rest[0][0] != ":":
            after = rest[0][1] if rest else col + len(word)
            self.fail(f"expected ':' after '{name}{'' if form == ':' else ' ' + form}'", lineno, after, 1)
        values = rest[1:]
        for tok, c in values:
            if tok == ":":
                self.fail(f"unexpected ':' in the '{name}:' field", lineno, c, 1)
        return lineno, values, form

    def names_or_count(
        self, lineno: int, toks: list[tuple[str, int]], what: str
    ) -> tuple[tuple[str, ...], bool]:
        """A count (names generated) or a list of names; returns (names, declared)."""
        if not toks:
            self.fail_end(f"expected the number of {what}s or their names", lineno)
        if len(toks) == 1 and _INT.match(toks[0][0]):
            n = int(toks[0][0])
            if n < 1:
                self.fail(f"the number of {what}s must be at least 1", lineno, toks[0][1], len(toks[0][0]))
            return _DEFAULTS[what](n), False
        seen: dict[str, int] = {}
        for tok, col in toks:
            if not _IDENT.match(tok):
                self.fail(
                    f"'{tok}' is not a valid {what} name",
                    lineno,
                    col,
                    len(tok),
                    "names start with a letter, followed by letters, digits, '-' or '_'; "
                    "or give a single number: the count",
                )
            if tok in seen:
                self.fail(f"duplicate {what} name '{tok}'", lineno, col, len(tok))
            seen[tok] = col
        return tuple(t for t, _ in toks), True

    def number(self, lineno: int, tok: tuple[str, int], what: str) -> float:
        text, col = tok
        if not _NUM.match(text):
            self.fail(f"expected a number for {what}, found '{text}'", lineno, col, len(text))
        return float(text)

    def header(self) -> None:
        lineno, toks, _ = self.field("agents")
        agents, declared = self.names_or_count(lineno, toks, "agent")
        self.agents = agents
        self.agents_named = declared
        n = len(agents)

        lineno, toks, _ = self.field("discount")
        if len(toks) != 1:
            if not toks:
                self.fail_end("expected the discount factor", lineno)
            self.fail("expected one number: the discount factor", lineno, toks[1][1], len(toks[1][0]))
        discount = self.number(lineno, toks[0], "the discount")
        if not 0.0 <= discount <= 1.0:
            self.fail(
                f"the discount must lie in [0, 1], found {toks[0][0]}", lineno, toks[0][1], len(toks[0][0])
            )
        self.discount = discount

        lineno, toks, _ = self.field("values")
        if len(toks) != 1 or toks[0][0] not in ("reward", "cost"):
            if not toks:
                self.fail_end("expected 'reward' or 'cost'", lineno)
            bad = toks[0] if toks[0][0] not in ("reward", "cost") else toks[1]
            self.fail(f"expected 'reward' or 'cost', found '{bad[0]}'", lineno, bad[1], len(bad[0]))
        self.values = toks[0][0]

        lineno, toks, _ = self.field("states")
        states, declared = self.names_or_count(lineno, toks, "state")
        self.sdom = _Domain("state", states, declared)
        self.S = len(states)

        self.start()

        self.adoms = self.per_agent("actions", "action")
        self.odoms = self.per_agent("observations", "observation")
        self.A = tuple(d.size for d in self.adoms)
        self.Ob = tuple(d.size for d in self.odoms)
        self.JA = int(np.prod(self.A))
        self.JO = int(np.prod(self.Ob))
        assert len(self.adoms) == n

    def per_agent(self, field: str, what: str) -> list[_Domain]:
        lineno, toks, _ = self.field(field)
        if toks:
            self.fail(
                f"the {what}s of each agent go on the lines after '{field}:', one line per agent",
                lineno,
                toks[0][1],
                len(toks[0][0]),
            )
        doms = []
        for k, agent in enumerate(self.agents):
            owner = f"agent {k + 1} ({agent})" if self.agents_named else f"agent {k + 1}"
            got = self.next_line()
            if got is None:
                self.fail_end(f"unexpected end of file: expected the {what}s of {owner}", self.last_lineno())
            line_k = got[0]
            toks_k = self.tokens(line_k)
            if any(t == ":" for t, _ in toks_k):
                self.fail(
                    f"expected the {what}s of {owner} on this line (a count or names), found '{toks_k[0][0]}'",
                    line_k,
                    toks_k[0][1],
                    len(toks_k[0][0]),
                    f"'{field}:' is followed by one line per agent ({len(self.agents)} agents)",
                )
            names, declared = self.names_or_count(line_k, toks_k, what)
            doms.append(_Domain(what, names, declared, owner))
        return doms

    def start(self) -> None:
        lineno, toks, form = self.field("start")
        S = self.S
        b0 = np.zeros(S)
        if form == ":" and not toks:
            got = self.next_line()
            if got is None:
                self.fail_end("expected the start distribution on the line after 'start:'", lineno)
            line2, body = got
            if body == "uniform":
                b0[:] = 1.0 / S
                self.start_kind = "uniform"
            else:
                b0 = self.numbers(line2, body, S, "the start distribution", prob=True)
                self.start_kind = "vector"
                total = float(b0.sum())
                if abs(total - 1.0) > ROW_TOLERANCE:
                    self.fail_line(f"the start distribution sums to {total:.10g}, not 1", line2)
        elif form == ":":
            if len(toks) > 1:
                if all(_NUM.match(t) for t, _ in toks):
                    self.fail(
                        "a start vector goes on the line after 'start:'",
                        lineno,
                        toks[0][1],
                        toks[-1][1] + len(toks[-1][0]) - toks[0][1],
                    )
                self.fail(
                    "expected one start state after 'start:'",
                    lineno,
                    toks[1][1],
                    len(toks[1][0]),
                    "use 'start include: s1 s2 ...' for a uniform start over several states",
                )
            b0[self.state_token(lineno, toks[0])] = 1.0
            self.start_kind = "state"
        else:
            if not toks:
                self.fail_end(f"expected the states to {form} after 'start {form}:'", lineno)
            chosen = {self.state_token(lineno, t) for t in toks}
            support = sorted(chosen) if form == "include" else [s for s in range(S) if s not in chosen]
            if not support:
                self.fail(
                    "'start exclude:' excludes every state",
                    lineno,
                    toks[0][1],
                    toks[-1][1] + len(toks[-1][0]) - toks[0][1],
                )
            b0[support] = 1.0 / len(support)
            self.start_kind = form
        self.b0 = b0

    def state_token(self, lineno: int, tok: tuple[str, int]) -> int:
        text, col = tok
        got = self.resolve(self.sdom, text)
        if isinstance(got, str):
            self.fail(got, lineno, col, len(text), self.names_hint(self.sdom, text))
        return got

    # -- references --------------------------------------------------------------------------------
    def resolve(self, dom: _Domain, text: str) -> int | str:
        """Index of a name or index in ``dom``, or an error message."""
        i = dom.index.get(text)
        if i is not None:
            return i
        owner = f" of {dom.owner}" if dom.owner else ""
        if _INT.match(text):
            i = int(text)
            if i < dom.size:
                return i
            return (
                f"{dom.kind} index {i} is out of range: {dom.owner or 'there'} {'has' if dom.owner else 'are'} "
                f"{dom.size} {dom.kind}s (0..{dom.size - 1})"
            )
        if _IDENT.match(text):
            return f"unknown {dom.kind} '{text}'{owner}"
        return f"expected a {dom.kind} name, index or '*'{owner}, found '{text}'"

    def names_hint(self, dom: _Domain, text: str) -> str | None:
        if _INT.match(text):
            return None
        if not dom.index:
            of = f" of {dom.owner}" if dom.owner else ""
            return f"the {dom.kind}s{of} are declared by count: refer to them by index (0..{dom.size - 1})"
        close = difflib.get_close_matches(text, dom.names, n=1)
        if close:
            return f"did you mean '{close[0]}'?"
        if dom.size <= 12:
            return "known: " + ", ".join(dom.names)
        return None

    def state_sel(self, fields: list[str], k: int, lineno: int) -> Sel:
        text = fields[k]
        cache = self._caches.setdefault("state", {})
        got = cache.get(text)
        if got is not None:
            return got  # type: ignore[return-value]
        words = text.split()
        if len(words) != 1:
            if not words:
                self.fail_field("expected a state (a name, an index or '*')", lineno, k)
            self.fail_field(f"expected one state, found {len(words)} words", lineno, k, 1)
        word = words[0]
        if word == "*":
            sel: Sel = ANY
        else:
            r = self.resolve(self.sdom, word)
            if isinstance(r, str):
                self.fail_field(r, lineno, k, 0, self.names_hint(self.sdom, word))
            sel = r
        cache[text] = sel
        return sel

    def joint_sel(self, fields: list[str], k: int, lineno: int, obs: bool) -> Sel:
        text = fields[k]
        cache = self._caches.setdefault("jo" if obs else "ja", {})
        got = cache.get(text)
        if got is not None:
            return got  # type: ignore[return-value]
        doms = self.odoms if obs else self.adoms
        sizes = self.Ob if obs else self.A
        total = self.JO if obs else self.JA
        what = "joint observation" if obs else "joint action"
        item = "observation" if obs else "action"
        words = text.split()
        n = len(doms)
        sel: Sel
        if not words:
            self.fail_field(
                f"expected a {what}", lineno, k, hint=f"one {item} per agent, a joint index or '*'"
            )
        if len(words) == 1 and words[0] == "*":
            sel = ANY
        elif len(words) == 1 and n > 1:
            word = words[0]
            if not _INT.match(word):
                self.fail_field(
                    f"'{word}' is not a {what}: give one {item} per agent ({n}) or a joint index",
                    lineno,
                    k,
                    0,
                )
            sel = int(word)
            if sel >= total:
                self.fail_field(
                    f"{what} index {sel} is out of range: there are {total} (0..{total - 1})", lineno, k, 0
                )
        elif len(words) != n:
            self.fail_field(
                f"a {what} has one {item} per agent ({n}), found {len(words)}",
                lineno,
                k,
                hint="or give a single joint index or '*'",
            )
        else:
            comps: list[int | None] = []
            for j, (word, dom) in enumerate(zip(words, doms, strict=True)):
                if word == "*":
                    comps.append(None)
                    continue
                r = self.resolve(dom, word)
                if isinstance(r, str):
                    self.fail_field(r, lineno, k, j, self.names_hint(dom, word))
                comps.append(r)
            if all(c is not None for c in comps):
                idx = 0
                for c, size in zip(comps, sizes, strict=True):
                    idx = idx * size + c  # type: ignore[operator]
                sel = idx
            else:
                parts = [range(size) if c is None else [c] for c, size in zip(comps, sizes, strict=True)]
                sel = _joint_product(parts, sizes)
        cache[text] = sel
        return sel

    def value(self, fields: list[str], k: int, lineno: int, prob: bool) -> float:
        text = fields[k]
        cache = self._caches.setdefault("prob" if prob else "real", {})
        got = cache.get(text)
        if got is not None:
            return got  # type: ignore[return-value]
        what = "a probability" if prob else "a reward"
        words = text.split()
        if len(words) != 1:
            if not words:
                self.fail_field(f"expected {what} after the last ':'", lineno, k)
            self.fail_field(f"expected one number ({what}), found {len(words)} words", lineno, k, 1)
        if not _NUM.match(words[0]):
            self.fail_field(f"expected {what}, found '{words[0]}'", lineno, k, 0)
        v = float(words[0])
        if prob and not 0.0 <= v <= 1.0:
            self.fail_field(f"probability {words[0]} is outside [0, 1]", lineno, k, 0)
        cache[text] = v
        return v

    # -- vectors and matrices ----------------------------------------------------------------------
    def numbers(self, lineno: int, body: str, n: int, what: str, prob: bool) -> np.ndarray:
        words = body.split()
        try:
            if not all(_NUM.match(w) for w in words):
                raise ValueError
            vals = np.array([float(w) for w in words], dtype=np.float64)
        except ValueError:
            for text, col in self.tokens(lineno):
                if not _NUM.match(text):
                    self.fail(f"expected a number in {what}, found '{text}'", lineno, col, len(text))
            raise
        if len(vals) != n:
            toks = self.tokens(lineno)
            if len(vals) > n:
                text, col = toks[n]
                self.fail(
                    f"too many numbers in {what}: expected {n}, found {len(vals)}", lineno, col, len(text)
                )
            self.fail_end(f"too few numbers in {what}: expected {n}, found {len(vals)}", lineno)
        if prob:
            bad = np.flatnonzero((vals < 0.0) | (vals > 1.0))
            if bad.size:
                text, col = self.tokens(lineno)[int(bad[0])]
                self.fail(f"probability {text} is outside [0, 1]", lineno, col, len(text))
        return vals

    def block(
        self, entry_line: int, rows: int | None, cols: int, what: str, prob: bool, keywords: tuple[str, ...]
    ) -> np.ndarray | str:
        """The vector (rows None) or matrix on the lines after an entry, or a keyword."""
        shape = f"{cols} numbers" if rows is None else f"a {rows} x {cols} matrix"
        allowed = " or ".join([shape, *(f"'{k}'" for k in keywords)])
        got = self.next_line()
        if got is None:
            self.fail_end(f"expected {allowed} on the line after this entry", entry_line)
        lineno, body = got
        if body in keywords:
            return body
        if body in ("uniform", "identity"):
            self.fail_line(f"'{body}' is not allowed here: expected {allowed}", lineno)
        if body.split(":", 1)[0].strip() in ("T", "O", "R") and ":" in body:
            self.fail_line(
                f"expected {allowed} for the entry on line {entry_line}, found a new entry", lineno
            )
        if rows is None:
            return self.numbers(lineno, body, cols, what, prob)
        out = np.empty((rows, cols))
        for r in range(rows):
            if r:
                got = self.next_line()
                if got is None:
                    self.fail_end(f"{what}: expected {rows} rows, found {r}", self.last_lineno())
                lineno, body = got
                if ":" in body or not _NUM.match(body.split()[0]):
                    self.fail_line(f"{what}: expected {rows} rows of {cols} numbers, found {r}", lineno)
            out[r] = self.numbers(lineno, body, cols, f"row {r + 1} of {what}", prob)
        return out

    # -- entries -------------------------------------------------------------------------------------
    def entries(self) -> None:
        S, JA, JO = self.S, self.JA, self.JO
        # zeros + fill: touching every page once up front is ~10x cheaper than faulting the
        # pages in one scattered write at a time (fireFighting_2_4_3: T is 525 MB)
        self.T = np.zeros((S, JA, S))
        self.T.fill(0.0)
        self.O = np.zeros((JA, S, JO))
        self.O.fill(0.0)
        self.R = np.zeros((S, JA))
        self.t_line = np.zeros((S, JA), dtype=np.int64)
        self.o_line = np.zeros((JA, S), dtype=np.int64)
        t_entry, o_entry, r_entry = self.t_entry, self.o_entry, self.r_entry
        while True:
            got = self.next_line()
            if got is None:
                return
            lineno, body = got
            fields = body.split(":")
            head = fields[0].rstrip()
            if head == "T" and len(fields) > 1:
                t_entry(lineno, fields)
            elif head == "O" and len(fields) > 1:
                o_entry(lineno, fields)
            elif head == "R" and len(fields) > 1:
                r_entry(lineno, fields)
            else:
                self.unexpected(lineno, body)

    def unexpected(self, lineno: int, body: str) -> NoReturn:
        toks = self.tokens(lineno)
        word, col = toks[0]
        if word in HEADER_ORDER:
            self.fail(f"'{word}:' appears again or out of order", lineno, col, len(word), _ORDER_HINT)
        if _NUM.match(word) or word in ("uniform", "identity"):
            self.fail_line(
                "unexpected numbers: this line belongs to no entry",
                lineno,
                "a vector or matrix follows an entry that ends with ':' (and has the expected number of rows)",
            )
        self.fail(f"expected a 'T:', 'O:' or 'R:' entry, found '{word}'", lineno, col, len(word))

    def form(self, lineno: int, fields: list[str], kind: str, full: int) -> int:
        """Number of fields given before the block or value: ``full`` for a single entry."""
        n = len(fields) - 1
        if n > full:
            start, _ = self.field_bounds(lineno, full + 1)
            self.fail(f"too many ':' in the {kind}: entry", lineno, start - 1, 1, _FORMS[kind])
        if n == full:
            return full
        if fields[n].strip() == "":  # ends with ':': a block entry
            return n - 1
        if n == 1:  # 'T: ja' without the trailing colon: the matrix form
            return 1
        self.fail_end(f"expected ':' at the end of this {kind}: entry", lineno, _FORMS[kind])

    def t_entry(self, lineno: int, fields: list[str]) -> None:
        if len(fields) == 5:  # fast path: T: ja : s : s' : p
            ja = self.joint_sel(fields, 1, lineno, False)
            s = self.state_sel(fields, 2, lineno)
            s2 = self.state_sel(fields, 3, lineno)
            p = self.value(fields, 4, lineno, True)
            if type(ja) is int and type(s) is int and type(s2) is int:
                self.T[s, ja, s2] = p
                self.t_line[s, ja] = lineno
            else:
                self.T[_index((s, ja, s2), self.T.shape)] = p
                self.t_line[_index((s, ja), self.t_line.shape)] = lineno
            return
        given = self.form(lineno, fields, "T", 4)
        ja = self.joint_sel(fields, 1, lineno, False)
        S = self.S
        if given == 2:  # T: ja : s :  + row
            s = self.state_sel(fields, 2, lineno)
            row = self.block(lineno, None, S, "the transition row", True, ("uniform",))
            vals = np.full(S, 1.0 / S) if isinstance(row, str) else row
            self.T[_index((s, ja, ANY), self.T.shape)] = vals
            self.t_line[_index((s, ja), self.t_line.shape)] = lineno
            return
        mat = self.block(lineno, S, S, "the transition matrix", True, ("uniform", "identity"))
        if isinstance(mat, str):
            mat = np.eye(S) if mat == "identity" else np.full((S, S), 1.0 / S)
        self.T[_index((ANY, ja, ANY), self.T.shape)] = mat[:, None, :]
        self.t_line[_index((ANY, ja), self.t_line.shape)] = lineno

    def o_entry(self, lineno: int, fields: list[str]) -> None:
        if len(fields) == 5:  # O: ja : s' : jo : p
            ja = self.joint_sel(fields, 1, lineno, False)
            s2 = self.state_sel(fields, 2, lineno)
            jo = self.joint_sel(fields, 3, lineno, True)
            p = self.value(fields, 4, lineno, True)
            if type(ja) is int and type(s2) is int and type(jo) is int:
                self.O[ja, s2, jo] = p
                self.o_line[ja, s2] = lineno
            else:
                self.O[_index((ja, s2, jo), self.O.shape)] = p
                self.o_line[_index((ja, s2), self.o_line.shape)] = lineno
            return
        given = self.form(lineno, fields, "O", 4)
        ja = self.joint_sel(fields, 1, lineno, False)
        S, JO = self.S, self.JO
        if given == 2:  # O: ja : s' :  + row
            s2 = self.state_sel(fields, 2, lineno)
            row = self.block(lineno, None, JO, "the observation row", True, ("uniform",))
            vals = np.full(JO, 1.0 / JO) if isinstance(row, str) else row
            self.O[_index((ja, s2, ANY), self.O.shape)] = vals
            self.o_line[_index((ja, s2), self.o_line.shape)] = lineno
            return
        mat = self.block(lineno, S, JO, "the observation matrix", True, ("uniform",))
        if isinstance(mat, str):
            mat = np.full((S, JO), 1.0 / JO)
        self.O[_index((ja, ANY, ANY), self.O.shape)] = mat[None, :, :]
        self.o_line[_index((ja, ANY), self.o_line.shape)] = lineno

    def r_entry(self, lineno: int, fields: list[str]) -> None:
        n = len(fields) - 1
        given = 5 if n == 5 else self.form(lineno, fields, "R", 5)
        if given < 2:
            self.fail_end("an R: entry needs a start state: 'R: ja : s : ...'", lineno, _FORMS["R"])
        ja = self.joint_sel(fields, 1, lineno, False)
        s = self.state_sel(fields, 2, lineno)
        tt, oo = self.T, self.O
        if given == 5:  # R: ja : s : s' : jo : r
            s2 = self.state_sel(fields, 3, lineno)
            jo = self.joint_sel(fields, 4, lineno, True)
            r = self.value(fields, 5, lineno, False)
            if isinstance(s2, slice) and isinstance(jo, slice):  # R(s, ja) := r
                self.R[_index((s, ja), self.R.shape)] = r
                return
            if isinstance(jo, slice):  # specific s': R += T(s'|s,ja) r
                add = tt[_index((s, ja, s2), tt.shape)][..., 0] * r
            else:  # specific jo: R += sum_s' T(s'|s,ja) sum_jo O(jo|ja,s') r
                tb = tt[_index((s, ja, s2), tt.shape)]
                ob = oo[_index((ja, s2, jo), oo.shape)]
                if ob.shape[-1] == 1 and tb.shape[-1] == 1:
                    add = (tb[..., 0] * ob[None, :, 0, 0]) * r
                else:
                    add = (tb * ob.sum(axis=-1)[None]).sum(axis=-1) * r
            self.R[_index((s, ja), self.R.shape)] += add
            return
        JO = self.JO
        if given == 3:  # R: ja : s : s' :  + row over jo
            s2 = self.state_sel(fields, 3, lineno)
            row = self.block(lineno, None, JO, "the reward row", False, ())
            assert isinstance(row, np.ndarray)
            mat = np.broadcast_to(row, (self.S, JO))
        else:  # R: ja : s :  + matrix over (s', jo)
            s2 = ANY
            block = self.block(lineno, self.S, JO, "the reward matrix", False, ())
            assert isinstance(block, np.ndarray)
            mat = block
        tb = tt[_index((s, ja, s2), tt.shape)]  # (ns, nja, ns2)
        ob = oo[_index((ja, s2, ANY), oo.shape)]  # (nja, ns2, JO)
        m = mat[_block(s2)] if not isinstance(s2, slice) else mat
        expect = (ob * m[None, :, :]).sum(axis=-1)  # (nja, ns2)
        self.R[_index((s, ja), self.R.shape)] += (tb * expect[None]).sum(axis=-1)

    # -- checks --------------------------------------------------------------------------------------
    def check_rows(self) -> None:
        t_sum = self.T.sum(axis=2)  # (S, JA)
        bad = np.argwhere(np.abs(t_sum - 1.0) > ROW_TOLERANCE)
        if bad.size:
            s, ja = (int(x) for x in bad[0])
            self.row_error(
                f"transition probabilities T(· | s={self.sdom.names[s]}, ja={self.ja_label(ja)})",
                float(t_sum[s, ja]),
                int(self.t_line[s, ja]),
                len(bad),
                "P(s' | s, ja)",
            )
        o_sum = self.O.sum(axis=2)  # (JA, S)
        bad = np.argwhere(np.abs(o_sum - 1.0) > ROW_TOLERANCE)
        if bad.size:
            ja, s2 = (int(x) for x in bad[0])
            self.row_error(
                f"observation probabilities O(· | ja={self.ja_label(ja)}, s'={self.sdom.names[s2]})",
                float(o_sum[ja, s2]),
                int(self.o_line[ja, s2]),
                len(bad),
                "P(jo | ja, s')",
            )

    def row_error(self, what: str, total: float, lineno: int, count: int, row: str) -> NoReturn:
        more = f"; {count - 1} more row{'s' if count > 2 else ''} are off too" if count > 1 else ""
        hint = f"each row {row} must sum to 1 (tolerance {ROW_TOLERANCE:g}){more}"
        if lineno == 0:
            self.fail(f"{what} are never specified (they sum to 0)", None, hint=hint)
        self.fail_line(f"{what} sum to {total:.10g}, not 1 (last set by this entry)", lineno, hint)

    def ja_label(self, ja: int) -> str:
        comps = []
        for dom in reversed(self.adoms):
            ja, c = divmod(ja, dom.size)
            comps.append(dom.names[c])
        return " ".join(reversed(comps))

    # -- driver --------------------------------------------------------------------------------------
    def parse(self) -> FlatModel:
        self.header()
        self.entries()
        self.check_rows()
        R = -self.R if self.values == "cost" else self.R
        return FlatModel(
            agents=self.agents,
            states=self.sdom.names,
            actions=tuple(d.names for d in self.adoms),
            observations=tuple(d.names for d in self.odoms),
            discount=self.discount,
            b0=self.b0,
            T=self.T,
            O=self.O,
            R=R + 0.0,  # no -0.0 from negating zeros
            start_kind=self.start_kind,
            values=self.values,
        )


_DEFAULTS = {
    "agent": default_agent_names,
    "state": default_state_names,
    "action": default_action_names,
    "observation": default_observation_names,
}

_FORMS = {
    "T": "forms: 'T: ja : s : s' : p', 'T: ja : s :' + a row, 'T: ja :' + a matrix, 'uniform' or 'identity'",
    "O": "forms: 'O: ja : s' : jo : p', 'O: ja : s' :' + a row, 'O: ja :' + a matrix or 'uniform'",
    "R": "forms: 'R: ja : s : s' : jo : r', 'R: ja : s : s' :' + a row over jo, 'R: ja : s :' + a matrix",
}
