"""The one error type of macdec and the one renderer of its diagnostics.

Every stage reports problems as :class:`Diagnostic` values; a stage that cannot go on raises
:class:`MacdecError` carrying all the diagnostics it collected. ``render`` turns them into

    file:line:col: error: message
      3 | init tigr ~ uniform;
        |      ^^^^
      = hint: ...
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal

from .span import Span

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Note:
    """A second place a diagnostic is about (e.g. the definition a use expands), shown below it."""

    message: str
    span: Span | None = None


@dataclass(frozen=True)
class Diagnostic:
    """One finding about the input, with the span it is about (if any)."""

    message: str
    span: Span | None = None
    severity: Severity = "error"
    hint: str | None = None
    notes: tuple[Note, ...] = ()


class MacdecError(Exception):
    """Raised by every library stage on bad input; ``render()`` gives the user's text."""

    def __init__(
        self,
        diagnostics: Diagnostic | Iterable[Diagnostic] | str,
        sources: Mapping[str, str] | None = None,
    ) -> None:
        if isinstance(diagnostics, str):
            diagnostics = [Diagnostic(diagnostics)]
        elif isinstance(diagnostics, Diagnostic):
            diagnostics = [diagnostics]
        self.diagnostics: list[Diagnostic] = list(diagnostics)
        self.sources: dict[str, str] = dict(sources or {})
        super().__init__(self.render())

    def render(self) -> str:
        return render_all(self.diagnostics, self.sources)


@dataclass
class DiagnosticSink:
    """Collects diagnostics across passes; ``raise_if_errors`` stops the pipeline."""

    sources: dict[str, str] = field(default_factory=dict)
    items: list[Diagnostic] = field(default_factory=list)

    def error(
        self, message: str, span: Span | None = None, hint: str | None = None, notes: tuple[Note, ...] = ()
    ) -> None:
        self.items.append(Diagnostic(message, span, "error", hint, notes))

    def warning(
        self, message: str, span: Span | None = None, hint: str | None = None, notes: tuple[Note, ...] = ()
    ) -> None:
        self.items.append(Diagnostic(message, span, "warning", hint, notes))

    def add(self, diagnostic: Diagnostic) -> None:
        self.items.append(diagnostic)

    @property
    def errors(self) -> list[Diagnostic]:
        return [d for d in self.items if d.severity == "error"]

    def raise_if_errors(self) -> None:
        if self.errors:
            raise MacdecError(sorted_diagnostics(self.items), self.sources)


def sorted_diagnostics(items: Iterable[Diagnostic]) -> list[Diagnostic]:
    def key(d: Diagnostic) -> tuple[str, int, int]:
        if d.span is None:
            return ("", 0, 0)
        return (d.span.file, d.span.start, d.span.end)

    return sorted(items, key=key)


SHOWN_WIDTH = 100  # characters of a source line shown; a longer line is cut around the caret
_LONG_QUOTED = re.compile(r"'([^'\s][^'\n]{59,}[^'\s])'")  # a quoted name: no space at either end


def _cut(text: str, limit: int = 60) -> str:
    half = (limit - 3) // 2
    return text if len(text) <= limit else text[:half] + "..." + text[-half:]


def render(diagnostic: Diagnostic, sources: Mapping[str, str]) -> str:
    """Render one diagnostic: header line, then the source line with a caret under the span,
    the hint, and each note the same way (``file:line:col: note: ...``, line, caret).

    A long quoted name in the message and a long source line are cut (with '...'), so one
    diagnostic stays a few short lines whatever the input."""
    lines = _located(diagnostic.severity, diagnostic.message, diagnostic.span, sources)
    if diagnostic.hint:
        lines.append(f"  = hint: {_LONG_QUOTED.sub(lambda m: repr(_cut(m.group(1))), diagnostic.hint)}")
    for note in diagnostic.notes:
        lines += _located("note", note.message, note.span, sources)
    return "\n".join(lines)


def _located(severity: str, said: str, span: Span | None, sources: Mapping[str, str]) -> list[str]:
    """``file:line:col: severity: said``, then the source line with a caret under ``span``."""
    message = _LONG_QUOTED.sub(lambda m: f"'{_cut(m.group(1))}'", said)
    if span is None:
        lines = [f"{severity}: {message}"]
    else:
        lines = [f"{span.label()}: {severity}: {message}"]
        text = sources.get(span.file)
        if text is not None:
            source_lines = text.splitlines()
            if 1 <= span.line <= len(source_lines):
                line_text = source_lines[span.line - 1].expandtabs(1)
                number = str(span.line)
                gutter = " " * len(number)
                width = (
                    span.end_column - span.column
                    if span.end_line == span.line
                    else len(line_text) - span.column + 1
                )
                start = span.column - 1
                shown, start, width = _window(line_text, start, max(1, width))
                lines.append(f" {number} | {shown}")
                lines.append(f" {gutter} | {' ' * start}{'^' * width}")
    return lines


def _window(line: str, start: int, width: int) -> tuple[str, int, int]:
    """At most about :data:`SHOWN_WIDTH` characters of ``line`` around the caret at ``start``
    (0-based) of ``width`` characters: the text shown, and the caret's start and width in it."""
    if len(line) <= SHOWN_WIDTH:
        return line, start, width
    lo = max(0, min(start - SHOWN_WIDTH // 3, len(line) - SHOWN_WIDTH))
    hi = min(len(line), lo + SHOWN_WIDTH)
    prefix = "..." if lo > 0 else ""
    suffix = "..." if hi < len(line) else ""
    caret = max(0, min(start, hi) - lo)
    return prefix + line[lo:hi] + suffix, len(prefix) + caret, max(1, min(width, hi - lo - caret))


def render_all(diagnostics: Iterable[Diagnostic], sources: Mapping[str, str]) -> str:
    items = list(diagnostics)
    body = "\n".join(render(d, sources) for d in items)
    errors = sum(1 for d in items if d.severity == "error")
    if errors > 1:
        body += f"\n{errors} errors"
    return body


# ---- errors a model raises only when it runs (the IR's semantics, ir.py; the engine) ----


class RuntimeModelError(MacdecError):
    """A problem that shows only when the model runs; ``row`` is the batch row it occurred in
    (the simulator adds the time step and the state to the message). ``source`` is the label of
    the effect that raised it (``agent:action`` or ``rule name``), where there is one."""

    def __init__(self, message: str, row: int = 0) -> None:
        self.row = row
        self.detail = message
        self.source: str | None = None
        super().__init__(message)


class RangeError(RuntimeModelError):
    """A computed value lies outside the domain of the variable it is written to; ``value`` is
    that value's index, where the raiser knows it."""

    def __init__(self, message: str, row: int = 0, value: int | None = None) -> None:
        super().__init__(message, row)
        self.value = value


class ConflictError(RuntimeModelError):
    """Two effects wrote different values to one variable in one step: ``var`` is the
    variable's index, ``writers`` the two effects' labels (``agent:action`` or ``rule name``)."""

    def __init__(
        self, message: str, row: int = 0, var: int = -1, writers: tuple[str, str] = ("", "")
    ) -> None:
        super().__init__(message, row)
        self.var = var
        self.writers = writers


class ProbabilityError(RuntimeModelError):
    """Probabilities computed during a run do not sum to 1."""
