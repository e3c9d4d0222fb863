"""pipeline: the library API that the ``macdec`` command line is a thin layer over.

Each function is one stage with a typed input and output::

    load(path)             -> Loaded              (parse + include expansion)
    check(loaded)          -> list[Diagnostic]    (name resolution, types, semantics)
    compile_domain(loaded) -> CompiledModel       (grounding, unrolling, IR)
    compile_path(path)     -> CompiledModel       (all three; raises on any error)

Bad input is reported by raising :class:`~macdec_dsl.errors.MacdecError` carrying the source
texts, so ``exc.render()`` shows the offending lines. The checker and the lowering pass are
imported lazily: importing this module (and so ``macdec --help``) stays cheap.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from . import ast
from .errors import Diagnostic, MacdecError, sorted_diagnostics
from .load import Loaded, load_file

if TYPE_CHECKING:
    from .model import CompiledModel

__all__ = [
    "Loaded",
    "Outline",
    "check",
    "compile_domain",
    "compile_path",
    "ensure_valid",
    "errors_in",
    "load",
    "outline",
]


def load(path: str | Path) -> Loaded:
    """Parse a domain file and splice in its includes. Raises :class:`MacdecError`."""
    return load_file(path)


def check(loaded: Loaded) -> list[Diagnostic]:
    """All static diagnostics (errors and warnings) of a loaded program, sorted by position."""
    from .check import run_checks

    return sorted_diagnostics(run_checks(loaded))


def errors_in(diagnostics: Iterable[Diagnostic]) -> list[Diagnostic]:
    return [d for d in diagnostics if d.severity == "error"]


def ensure_valid(loaded: Loaded) -> list[Diagnostic]:
    """Run :func:`check`; raise :class:`MacdecError` (with every diagnostic) if any is an error.

    Returns the warnings when there is no error, so a caller can show them.
    """
    diagnostics = check(loaded)
    if errors_in(diagnostics):
        raise MacdecError(diagnostics, loaded.sources)
    return diagnostics


def compile_domain(loaded: Loaded) -> CompiledModel:
    """Lower a checked program to the numeric :class:`~macdec_dsl.model.CompiledModel`."""
    from .lower import compile_program

    try:
        return compile_program(loaded)
    except MacdecError as exc:
        if exc.sources:
            raise
        raise MacdecError(exc.diagnostics, loaded.sources) from None


def compile_path(path: str | Path) -> CompiledModel:
    """Load, check and compile one domain file; raises :class:`MacdecError` on any error."""
    loaded = load(path)
    ensure_valid(loaded)
    return compile_domain(loaded)


# ---- a cheap outline of a program, without compiling it ----------------------------------------


@dataclass(frozen=True)
class Outline:
    """What ``macdec check`` reports on success: the domain's name and its sizes."""

    domain: str
    agents: list[str]
    state_variables: int
    """State variables with families expanded (``at[agents]`` counts once per agent)."""


def outline(loaded: Loaded) -> Outline:
    """Name, agents and number of (expanded) state variables of a loaded program.

    Computed from the syntax tree: index sets are resolved through ``agents``, types and
    ``set`` declarations, and range bounds through integer constants. A family whose index
    sets cannot be resolved (which the checker reports) counts as one variable.
    """
    program = loaded.program
    domain = Path(program.file).stem
    agents: list[str] = []
    consts: dict[str, ast.Expr] = {}
    types: dict[str, ast.TypeRef] = {}
    sets: dict[str, int] = {}
    states: list[ast.StateDecl] = []
    for item in program.items:
        if isinstance(item, ast.DomainDecl):
            domain = item.name.name
        elif isinstance(item, ast.AgentsDecl):
            agents.extend(ident.name for ident in item.names)
        elif isinstance(item, ast.ConstDecl):
            consts[item.name.name] = item.value
        elif isinstance(item, ast.TypeDecl):
            types[item.name.name] = item.type
        elif isinstance(item, ast.SetDecl):
            sets[item.name.name] = len(item.members)
        elif isinstance(item, ast.StateDecl):
            states.append(item)
    sizer = _Sizer(len(agents), consts, types, sets)
    count = 0
    for state in states:
        members = 1
        for index in state.indices:
            size = sizer.set_size(index)
            if size is None:
                members = 1
                break
            members *= size
        count += members
    return Outline(domain=domain, agents=agents, state_variables=count)


class _Sizer:
    def __init__(
        self,
        n_agents: int,
        consts: dict[str, ast.Expr],
        types: dict[str, ast.TypeRef],
        sets: dict[str, int],
    ) -> None:
        self.n_agents = n_agents
        self.consts = consts
        self.types = types
        self.sets = sets

    def set_size(self, name: str, depth: int = 0) -> int | None:
        if name == "agents":
            return self.n_agents
        if name in self.sets:
            return self.sets[name]
        if name in self.types and depth < 32:
            return self.type_size(self.types[name], depth + 1)
        if name == "bool":
            return 2
        return None

    def type_size(self, ref: ast.TypeRef, depth: int) -> int | None:
        if isinstance(ref, ast.EnumType):
            return len(ref.values)
        if isinstance(ref, ast.BoolType):
            return 2
        if isinstance(ref, ast.RangeType):
            lo, hi = self.const_int(ref.lo, depth), self.const_int(ref.hi, depth)
            if lo is None or hi is None:
                return None
            return max(0, hi - lo + 1)
        return self.set_size(ref.name, depth)

    def const_int(self, expr: ast.Expr, depth: int) -> int | None:
        value = self._fold(expr, depth)
        if isinstance(value, bool) or value is None:
            return None
        if isinstance(value, float):
            return int(value) if value.is_integer() else None
        return value

    def _fold(self, expr: ast.Expr, depth: int) -> int | float | None:
        if depth > 32:
            return None
        if isinstance(expr, ast.Num):
            return expr.value
        if isinstance(expr, ast.Name) and expr.name in self.consts:
            return self._fold(self.consts[expr.name], depth + 1)
        if isinstance(expr, ast.Unary) and expr.op == "-":
            inner = self._fold(expr.operand, depth + 1)
            return None if inner is None else -inner
        if isinstance(expr, ast.Binary) and expr.op in ("+", "-", "*"):
            left, right = self._fold(expr.left, depth + 1), self._fold(expr.right, depth + 1)
            if left is None or right is None:
                return None
            if expr.op == "+":
                return left + right
            if expr.op == "-":
                return left - right
            return left * right
        return None
