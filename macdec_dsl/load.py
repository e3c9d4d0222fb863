"""load: a domain file path -> one flattened :class:`ast.Program` plus the source texts.

``include "common.mdp";`` is replaced by the included file's declarations (paths relative to
the including file; cycles are an error). Spans keep their own file names, so diagnostics
point into the file where the text is.

An instance file (``instance NAME of "domain.mdp" { ... }``) loads the domain it names (path
relative to the instance file; it may itself be an instance) with the instance's values; the
``settings`` (``--set NAME=VALUE`` options) come last. Every parameter then holds its value
(:func:`macdec_dsl.instances.resolve`): the program has no ``param`` declaration left.
"""

from __future__ import annotations

from collections.abc import Sequence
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
    parameters: dict[str, str] = field(default_factory=dict)
    """The value of each parameter the program was built with, as text (``{"agents": "{r1, r2}"}``),
    in declaration order; the compiled model records them."""
    declared: dict[str, ast.ParamDecl] = field(default_factory=dict)
    """The parameters as the domain declares them (with their defaults)."""


def load_text(text: str, file: str = "<input>", settings: Sequence[str] = ()) -> Loaded:
    """Load source text named ``file`` (includes and an instance's domain are read beside it);
    ``settings`` are ``NAME=VALUE`` texts, as given to ``--set``."""
    from .instances import parameters_of, parse_set_options, resolve

    options = parse_set_options(settings)
    loaded = Loaded(program=ast.Program(file=file, items=[]), sources={file: text})
    items, span, instances = _load(loaded, text, file, Path(file).parent, [Path(file).resolve()])
    loaded.declared = parameters_of(items)
    items, loaded.parameters = resolve(items, instances, options, loaded.sources, file)
    loaded.program = ast.Program(file=file, items=items, span=span)
    return loaded


def load_file(path: str | Path, settings: Sequence[str] = ()) -> Loaded:
    path = Path(path)
    return load_text(_read(path, None), str(path), settings)


def _load(
    loaded: Loaded, text: str, file: str, base: Path, stack: list[Path]
) -> tuple[list[ast.Decl], Span | None, list[tuple[ast.InstanceDecl, str]]]:
    """The declarations of a file (includes spliced in; for an instance file, those of its
    domain), its span, and the instance files on the way (innermost first, each with the path
    of the file it names)."""
    program = _parse_into(loaded, text, file)
    first = program.items[0] if program.items else None
    if not isinstance(first, ast.InstanceDecl):
        return _expand(loaded, program, base, stack), program.span, []
    target = _target(loaded, base, first.domain, first.span)
    if target in stack:
        raise MacdecError(
            Diagnostic(f"instance cycle: {first.domain} is an instance of this file", first.span),
            loaded.sources,
        )
    try:
        domain_text = _read(target, first.span)
    except MacdecError as exc:
        raise MacdecError(exc.diagnostics, {**loaded.sources, **exc.sources}) from None
    shown = str(base / first.domain)
    items, _, instances = _load(loaded, domain_text, shown, target.parent, [*stack, target])
    return items, program.span, [*instances, (first, shown)]


def _target(loaded: Loaded, base: Path, path: str, span: Span | None) -> Path:
    try:
        return (base / path).resolve()
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise MacdecError(Diagnostic(f"cannot read {path!r}: {exc}", span), loaded.sources) from None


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
        target = _target(loaded, base, item.path, item.span)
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
        if sub.items and isinstance(sub.items[0], ast.InstanceDecl):
            raise MacdecError(
                Diagnostic(
                    f"{item.path} is an instance file: it cannot be included",
                    item.span,
                    hint=f"an instance is loaded on its own; to build on it, write an instance of it "
                    f"('instance NAME of \"{item.path}\" {{ ... }}')",
                ),
                loaded.sources,
            )
        items.extend(_expand(loaded, sub, target.parent, [*stack, target]))
    return items
