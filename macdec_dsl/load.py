"""load: a domain file path -> one flattened :class:`ast.Program` plus the source texts.

``include "common.mdp";`` is replaced by the included file's declarations (paths relative to
the including file; cycles are an error). Spans keep their own file names, so diagnostics
point into the file where the text is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from . import ast
from .errors import Diagnostic, MacdecError
from .parse import parse, read_source
from .span import Span


@dataclass
class Loaded:
    program: ast.Program
    sources: dict[str, str] = field(default_factory=dict)


def load_text(text: str, file: str = "<input>") -> Loaded:
    loaded = Loaded(program=ast.Program(file=file, items=[]), sources={file: text})
    program = _parse_into(loaded, text, file)
    items = _expand(loaded, program, Path(file).parent, [Path(file).resolve()])
    loaded.program = ast.Program(file=file, items=items, span=program.span)
    return loaded


def load_file(path: str | Path) -> Loaded:
    path = Path(path)
    return load_text(_read(path, None), str(path))


def _read(path: Path, span: Span | None) -> str:
    return read_source(path, span)


def _parse_into(loaded: Loaded, text: str, file: str) -> ast.Program:
    loaded.sources[file] = text
    try:
        return parse(text, file)
    except MacdecError as exc:
        raise MacdecError(exc.diagnostics, loaded.sources) from None


def _expand(loaded: Loaded, program: ast.Program, base: Path, stack: list[Path]) -> list[ast.Decl]:
    items: list[ast.Decl] = []
    for item in program.items:
        if not isinstance(item, ast.IncludeDecl):
            items.append(item)
            continue
        try:
            target = (base / item.path).resolve()
        except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
            raise MacdecError(
                Diagnostic(f"cannot read {item.path!r}: {exc}", item.span), loaded.sources
            ) from None
        if target in stack:
            raise MacdecError(
                Diagnostic(f"include cycle: {item.path} includes itself", item.span), loaded.sources
            )
        try:
            text = _read(target, item.span)
        except MacdecError as exc:
            raise MacdecError(exc.diagnostics, {**loaded.sources, **exc.sources}) from None
        shown = str(base / item.path)
        sub = _parse_into(loaded, text, shown)
        items.extend(_expand(loaded, sub, target.parent, [*stack, target]))
    return items
