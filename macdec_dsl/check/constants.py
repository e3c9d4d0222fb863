"""constants: every number of the compiled model is one a model file may hold (issue 20).

The validator refuses a numeric constant of magnitude over 2^53 (:data:`macdec_dsl.validate.
MAX_CONST`: the engine computes in int64 and float64). A number literal over it is reported
where it is read (``lower.Lowerer._x_num``, the same rule and message); this pass finds the
constant expressions that fold to such a number (``1e15 * 1e15``), which would otherwise check
and compile into a model file that is then refused when loaded. The error is at the
declaration whose expression folded to it.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from .. import ast
from ..errors import DiagnosticSink
from ..load import Loaded
from ..lower import TOO_LARGE_HINT, SourceMap
from ..model import CompiledModel, action_label, rule_label
from ..span import Span
from ..validate import _number


def _too_large(ir: Any) -> float | int | None:
    """The first constant of ``ir`` a model file may not hold (None when there is none)."""
    stack = [ir]
    while stack:
        node = stack.pop()
        if isinstance(node, list):
            if (
                len(node) == 2
                and node[0] == "c"
                and type(node[1]) in (int, float)
                and _number(node[1]) is None
            ):
                return node[1]
            stack.extend(node)
    return None


def _effect_irs(effects: list[Any]) -> Iterator[Any]:
    for eff in effects:
        for clause in eff.clauses:
            yield clause.guard
            for branch in clause.branches:
                yield branch.prob
                for write in branch.writes:
                    yield write.value


def _nodes(root: ast.Node) -> Iterator[ast.Node]:
    stack: list[Any] = [root]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Node):
            yield node
            stack.extend(getattr(node, name) for name in type(node).model_fields if name != "span")
        elif isinstance(node, (list, tuple)):
            stack.extend(node)


def _terminal_too_large(loaded: Loaded, model: CompiledModel) -> list[tuple[float | int, ast.Node | None]]:
    """The terminal condition's too-large number, at its declaration (the one holding the
    literal, else the first): it is reported there only, though every reward and effect holds
    it too (:func:`macdec_dsl.lower.make_absorbing`)."""
    end = model.terminal_state
    if end is None or (x := _too_large(end.cond)) is None:
        return []
    decls = [item for item in loaded.program.items if isinstance(item, ast.TerminalDecl)]
    holding = [
        d for d in decls if any(isinstance(n, ast.Num) and _number(n.value) is None for n in _nodes(d))
    ]
    return [(x, (holding + decls)[0] if decls else None)]


def check_constants(
    loaded: Loaded, model: CompiledModel, source_map: SourceMap, sink: DiagnosticSink
) -> None:
    named: dict[tuple[str, str], ast.Node] = {}
    by_span: dict[Span, ast.Node] = {}
    for item in loaded.program.items:
        name = getattr(item, "name", None)
        if isinstance(name, ast.Ident):
            named.setdefault((item.kind, name.name), item)
            if name.span is not None:
                by_span.setdefault(name.span, item)
    found: list[tuple[float | int, ast.Node | None]] = _terminal_too_large(loaded, model)
    for term in model.rewards if not found else []:  # (the rest holds the terminal condition too)
        if (x := _too_large(term.value)) is not None:
            found.append((x, named.get(("reward", term.name))))
    sources: list[tuple[str, list[Any]]] = [
        (action_label(model.agents[ae.agent].name, model.agents[ae.agent].actions[ae.action]), ae.effects)
        for ae in model.action_effects
    ]
    sources += [(rule_label(rule.name), rule.effects) for rule in model.rules]
    for label, effects in sources if not found else []:
        for ir in _effect_irs(effects):
            if (x := _too_large(ir)) is not None:
                span = source_map.effects.get(label)
                found.append((x, by_span.get(span) if span is not None else None))
                break
    for fn in model.observations:
        irs = [case.value for case in fn.cases] + [case.cond for case in fn.cases] + [fn.initial]
        if fn.members and (x := next((v for v in map(_too_large, irs) if v is not None), None)) is not None:
            agent, k = fn.members[0]
            found.append((x, named.get(("observe", model.agents[agent].observations[k].name))))
    reported: set[int] = set()
    for x, decl in found:
        if id(decl) in reported:
            continue
        reported.add(id(decl))
        span = None if decl is None else (decl.name.span if hasattr(decl, "name") else decl.span)
        if span is None:  # not found (it cannot happen for a language domain): the file's start
            span = Span(file=loaded.program.file, line=1, column=1, end_line=1, end_column=2, start=0, end=1)
        sink.error(
            f"this expression is the number {x:g}, too large for a compiled model", span, TOO_LARGE_HINT
        )
