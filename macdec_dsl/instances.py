"""instances: a domain's parameters, fixed by an instance file or by ``--set NAME=VALUE``.

A declaration marked ``param`` (``param agents r1, r2, r3;``, ``param const p_nav = 0.9;``,
``param type Room = {hall, lab};``, ``param horizon 40;`` ...) is a parameter: what it writes is
the default. An instance file (``instance NAME of "domain.mdp" { agents = {r1, r2}; ... }``) or
a ``--set`` option gives another value. :func:`resolve` runs after the includes are spliced in
and before any check: each parameter's declaration is replaced by one that holds its value, so
the later passes see ordinary declarations (with the spans of the values given: a mistake in a
value is reported where the value is written). The values used are returned as text, for the
compiled model to record.

What ``resolve`` itself reports: a name that is not a parameter, a value of the wrong shape or
kind (a list for a number, a range for an enumeration, ``true`` for a number ...), a parameter
set twice, an instance ``init`` that covers a joint init of the domain only in part.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from dataclasses import dataclass

from . import ast
from .errors import DiagnosticSink, MacdecError
from .format import format_expr, format_param_value
from .span import Span

SET_FILE = "--set "
"""The name given to the text of a ``--set NAME=VALUE`` option in diagnostics (``--set NAME``);
such a pseudo-file is not a source file (the source hash leaves it out: the model records the
values instead)."""

ParamBody = (
    ast.AgentsDecl
    | ast.HorizonDecl
    | ast.DiscountDecl
    | ast.TypeDecl
    | ast.SetDecl
    | ast.ConstDecl
    | ast.TableDecl
    | ast.RelationDecl
)


@dataclass(frozen=True)
class CliSetting:
    """One ``--set NAME=VALUE`` option, split (the value still text)."""

    name: str
    text: str

    @property
    def file(self) -> str:
        return f"{SET_FILE}{self.name}"


def parse_set_options(options: Sequence[str]) -> list[CliSetting]:
    """``["agents=r1,r2", "p_nav=0.8"]`` -> settings; a malformed option is a MacdecError."""
    out = []
    seen: set[str] = set()
    for option in options:
        name, eq, text = option.partition("=")
        name = name.strip()
        if not eq or not name or not text.strip():
            raise MacdecError(f"--set expects NAME=VALUE (e.g. --set horizon=20), not {option!r}")
        if name in seen:
            raise MacdecError(f"--set {name} is given twice")
        seen.add(name)
        out.append(CliSetting(name, text))
    return out


def param_name(decl: ast.ParamDecl | ParamBody) -> str:
    """The name a parameter is set by: ``agents``, ``horizon``, ``discount`` or the declared name."""
    body = decl.decl if isinstance(decl, ast.ParamDecl) else decl
    if isinstance(body, (ast.AgentsDecl, ast.HorizonDecl, ast.DiscountDecl)):
        return body.kind
    return body.name.name


def _describe(body: ParamBody) -> str:
    if isinstance(body, ast.AgentsDecl):
        return "the list of agents"
    if isinstance(body, ast.HorizonDecl):
        return "the horizon"
    if isinstance(body, ast.DiscountDecl):
        return "the discount"
    if isinstance(body, ast.TypeDecl):
        return "a range type" if isinstance(body.type, ast.RangeType) else "an enumeration type"
    if isinstance(body, ast.SetDecl):
        return f"a set of '{body.of}' values"
    if isinstance(body, ast.ConstDecl):
        return "a constant"
    if isinstance(body, ast.TableDecl):
        return "a table"
    return "a relation"


def _shape(body: ParamBody) -> str:
    """What the value of this parameter is."""
    if isinstance(body, ast.AgentsDecl):
        return "a list of agent names"
    if isinstance(body, (ast.HorizonDecl, ast.DiscountDecl, ast.ConstDecl)):
        return "an expression"
    if isinstance(body, ast.TypeDecl):
        return "a range lo..hi" if isinstance(body.type, ast.RangeType) else "a list of value names"
    if isinstance(body, ast.SetDecl):
        return f"a list of '{body.of}' values"
    if isinstance(body, ast.TableDecl):
        return "a list of rows KEY: VALUE (and else: VALUE)"
    return "a list of values or tuples"


def _written(name: str, body: ParamBody, cli: bool) -> str:
    """The parameter's default as an instance file (or ``--set``) writes it."""
    value = format_param_value(body)
    if not cli:
        return f"{name} = {value};"
    if value.startswith("{") and not isinstance(body, ast.TableDecl):
        value = value[1:-1].replace(", ", ",")  # --set agents=r1,r2
    return f"--set {name}={value}"


def _given(value: ast.Node) -> str:
    if isinstance(value, ast.ValueList):
        if any(len(item.values) > 1 for item in value.items):
            return "a list of tuples"
        return "a list" if value.items else "an empty list"
    if isinstance(value, ast.TableValue):
        return "table rows"
    if isinstance(value, ast.RangeType):
        return "a range"
    return "an expression"


# ---- the parameters of a program ------------------------------------------------------------


def parameters_of(items: Sequence[ast.Decl]) -> dict[str, ast.ParamDecl]:
    """The program's parameters by name, in declaration order (the first of a name)."""
    found: dict[str, ast.ParamDecl] = {}
    for item in items:
        if isinstance(item, ast.ParamDecl):
            found.setdefault(param_name(item), item)
    return found


def _declared(items: Sequence[ast.Decl], name: str) -> tuple[str, Span | None] | None:
    """What ``name`` is in the program when it is declared but is no parameter (and where)."""
    words = {
        "ConstDecl": "a constant",
        "TableDecl": "a table",
        "RelationDecl": "a relation",
        "DefineDecl": "a definition",
        "TypeDecl": "a type",
        "SetDecl": "a set",
        "StateDecl": "a state variable",
        "ActionDecl": "an action",
        "RuleDecl": "a rule",
        "ObserveDecl": "an observation",
        "RewardDecl": "a reward",
        "OptionDecl": "an option",
    }
    for item in items:
        if isinstance(item, (ast.HorizonDecl, ast.DiscountDecl, ast.AgentsDecl)) and item.kind == name:
            return (f"the {name}" if name != "agents" else "the list of agents"), item.span
        if isinstance(item, ast.AgentsDecl) and any(n.name == name for n in item.names):
            return "an agent", item.span
        if isinstance(item, ast.TypeDecl) and isinstance(item.type, ast.EnumType):
            if any(v.name == name for v in item.type.values):
                return f"a value of type '{item.name.name}'", item.span
        ident = getattr(item, "name", None)
        if isinstance(ident, ast.Ident) and ident.name == name:
            return words.get(type(item).__name__, "a declaration"), item.span
    return None


def _parameters_hint(params: dict[str, ast.ParamDecl], name: str, where: str) -> str:
    if not params:
        return (
            f"{where} has no parameters: a declaration marked 'param' is one "
            "(e.g. 'param const p_slip = 0.1;' or 'param agents r1, r2;')"
        )
    close = difflib.get_close_matches(name, list(params), n=1, cutoff=0.6)
    listed = ", ".join(params)
    return (f"did you mean '{close[0]}'? " if close else "") + f"the parameters of {where} are: {listed}"


# ---- resolving ------------------------------------------------------------------------------


class _Resolver:
    def __init__(self, items: list[ast.Decl], sources: dict[str, str]) -> None:
        self.items = items
        self.sink = DiagnosticSink(sources)
        self.params = parameters_of(items)
        self.where = {
            param_name(p): k for k, p in reversed(list(enumerate(items))) if isinstance(p, ast.ParamDecl)
        }
        self.set_at: dict[str, Span | None] = {}  # parameters given a value in this file, and where

    def check_declarations(self) -> None:
        for p in self.params.values():
            body = p.decl
            if isinstance(body, ast.TypeDecl) and not isinstance(body.type, (ast.EnumType, ast.RangeType)):
                self.sink.error(
                    f"type parameter '{body.name.name}' must be an enumeration or a range",
                    body.type.span or p.span,
                    "e.g. 'param type Room = {hall, lab};' or 'param type Level = 0..3;'",
                )

    def set(self, name: str, name_span: Span | None, value: ast.Node, origin: str, cli: bool) -> None:
        """Give parameter ``name`` the value ``value`` (``origin``: the file that declares the
        parameters, for messages)."""
        if name not in self.params:
            self.unknown(name, name_span, origin, cli)
            return
        if not cli and name in self.set_at:
            first = self.set_at[name]
            where = f" (first at {first.label()})" if first is not None else ""
            self.sink.error(f"parameter '{name}' is given a value twice{where}", name_span)
            return
        self.set_at[name] = name_span
        param = self.params[name]
        body = self._replace(name, param.decl, value, cli)
        if body is not None:
            self.items[self.where[name]] = ast.ParamDecl(decl=body, span=param.span)
            self.params[name] = ast.ParamDecl(decl=body, span=param.span)

    def unknown(self, name: str, name_span: Span | None, origin: str, cli: bool) -> None:
        """``name`` is given a value but is no parameter of ``origin``."""
        declared = _declared(self.items, name)
        hint = _parameters_hint(self.params, name, origin)
        head = f"--set {name}: " if cli else ""
        if declared is not None:
            what, at = declared
            where = f" (declared at {at.label()})" if at is not None else ""
            message = f"{head}'{name}' is {what} of {origin}{where}, not a parameter"
            hint = "only a declaration marked 'param' can be given a value; " + hint
        else:
            message = f"{head}'{name}' is not a parameter of {origin}"
        self.sink.error(message, name_span, hint)

    def _wrong(
        self, name: str, body: ParamBody, value: ast.Node, cli: bool, given: str | None = None
    ) -> None:
        self.sink.error(
            f"'{name}' is {_describe(body)}: its value is {_shape(body)}, not {given or _given(value)}",
            value.span,
            f"its default: {_written(name, body, cli)}",
        )

    def _names(self, value: ast.Node, cli: bool) -> list[ast.Ident] | None:
        """The names of a list of plain names (``{a, b}``; with --set also a lone name)."""
        if cli and isinstance(value, ast.Name):
            return [ast.Ident(name=value.name, span=value.span)]
        if not isinstance(value, ast.ValueList):
            return None
        names = []
        for item in value.items:
            if len(item.values) != 1 or not isinstance(item.values[0], ast.Name):
                return None
            names.append(ast.Ident(name=item.values[0].name, span=item.values[0].span))
        return names

    def _replace(self, name: str, body: ParamBody, value: ast.Node, cli: bool) -> ParamBody | None:
        if isinstance(body, (ast.AgentsDecl, ast.SetDecl)) or (
            isinstance(body, ast.TypeDecl) and isinstance(body.type, ast.EnumType)
        ):
            names = self._names(value, cli)
            if names is None:
                self._wrong(name, body, value, cli)
                return None
            if not names:
                self._wrong(name, body, value, cli, "an empty list")
                return None
            if isinstance(body, ast.AgentsDecl):
                return ast.AgentsDecl(names=names, span=body.span)
            if isinstance(body, ast.SetDecl):
                return ast.SetDecl(name=body.name, of=body.of, members=names, span=body.span)
            return ast.TypeDecl(
                name=body.name, type=ast.EnumType(values=names, span=value.span), span=body.span
            )
        if isinstance(body, ast.TypeDecl):
            if not isinstance(body.type, ast.RangeType):
                return None  # reported by check_declarations
            if not isinstance(value, ast.RangeType):
                self._wrong(name, body, value, cli)
                return None
            return ast.TypeDecl(name=body.name, type=value, span=body.span)
        if isinstance(body, ast.RelationDecl):
            if cli and not isinstance(value, (ast.ValueList, ast.TableValue, ast.RangeType)):
                value = _lone(value)
            if not isinstance(value, ast.ValueList):
                self._wrong(name, body, value, cli)
                return None
            return ast.RelationDecl(
                name=body.name,
                columns=body.columns,
                symmetric=body.symmetric,
                tuples=value.items,
                span=body.span,
            )
        if isinstance(body, ast.TableDecl):
            if not isinstance(value, ast.TableValue):
                self._wrong(name, body, value, cli)
                return None
            return ast.TableDecl(
                name=body.name, columns=body.columns, type=body.type, rows=value.rows, span=body.span
            )
        # a constant, the horizon, the discount: an expression of the default's kind
        if isinstance(value, (ast.ValueList, ast.TableValue, ast.RangeType)):
            self._wrong(name, body, value, cli)
            return None
        expected, given = self._kind(body.value), self._kind(value)
        if isinstance(body, (ast.HorizonDecl, ast.DiscountDecl)):
            expected = NUMBER
        if expected is not None and given is not None and expected != given:
            self.sink.error(
                f"'{name}' is {expected}, not {given}",
                value.span,
                f"its default: {_written(name, body, cli)}",
            )
            return None
        if isinstance(body, ast.HorizonDecl):
            return ast.HorizonDecl(value=value, span=body.span)  # type: ignore[arg-type]
        if isinstance(body, ast.DiscountDecl):
            return ast.DiscountDecl(value=value, span=body.span)  # type: ignore[arg-type]
        return ast.ConstDecl(name=body.name, value=value, span=body.span)  # type: ignore[arg-type]

    def _kind(self, expr: ast.Node, depth: int = 0) -> str | None:
        """What a constant expression is, where that is plain from the text: a number, a truth
        value or a value of an enumeration (None: not known before the checks)."""
        if depth > 32:
            return None
        if isinstance(expr, ast.Num):
            return NUMBER
        if isinstance(expr, ast.Bool):
            return TRUTH
        if isinstance(expr, ast.Unary):
            return TRUTH if expr.op == "not" else self._kind(expr.operand, depth + 1)
        if isinstance(expr, ast.Binary):
            return NUMBER if expr.op in ("+", "-", "*", "/") else TRUTH
        if isinstance(expr, ast.IfExpr):
            return self._kind(expr.then, depth + 1) or self._kind(expr.other, depth + 1)
        if isinstance(expr, ast.Name):
            for item in self.items:
                body = item.decl if isinstance(item, ast.ParamDecl) else item
                if isinstance(body, ast.ConstDecl) and body.name.name == expr.name:
                    return self._kind(body.value, depth + 1)
                if isinstance(body, ast.AgentsDecl) and any(n.name == expr.name for n in body.names):
                    return "an agent"
                if isinstance(body, ast.TypeDecl) and isinstance(body.type, ast.EnumType):
                    if any(v.name == expr.name for v in body.type.values):
                        return f"a value of type '{body.name.name}'"
        return None

    # -- an instance's init lines and name ------------------------------------------------------
    def replace_inits(self, instance: ast.InstanceDecl) -> None:
        """The instance's init lines replace the domain's init lines of the same variables (an
        init of ``x`` covers every init of ``x`` and its members; one of ``x[i]`` covers ``x[i]``)."""
        if not instance.inits:
            return
        given = [(_target_key(t), init) for init in instance.inits for t in init.targets]
        kept: list[ast.Decl] = []
        at: int | None = None
        for item in self.items:
            if isinstance(item, ast.InitDecl):
                keys = [_target_key(t) for t in item.targets]
                hits = [next((init for g, init in given if _covers(g, k)), None) for k in keys]
                if any(hits):
                    if not all(hits):
                        init = next(h for h in hits if h is not None)
                        names = ", ".join(format_expr(t) for t in item.targets)
                        missing = ", ".join(
                            format_expr(t) for t, h in zip(item.targets, hits, strict=True) if h is None
                        )
                        where = f" at {item.span.label()}" if item.span is not None else ""
                        self.sink.error(
                            f"this init replaces the domain's joint init of ({names}){where} only in part: "
                            f"{missing} would have no initial value",
                            init.span,
                            "an instance's init replaces every init line of the variables it names: "
                            f"give all of ({names}) a value here",
                        )
                    if at is None:
                        at = len(kept)
                    continue
            kept.append(item)
        if at is None:
            at = len(kept)
        kept[at:at] = list(instance.inits)
        self.items[:] = kept

    def rename(self, instance: ast.InstanceDecl) -> None:
        decl = ast.DomainDecl(name=instance.name, span=instance.name.span)
        for k, item in enumerate(self.items):
            if isinstance(item, ast.DomainDecl):
                self.items[k] = decl
                return
        self.items.insert(0, decl)


NUMBER = "a number"
TRUTH = "a truth value (true or false)"


def _target_key(target: ast.Name | ast.Index) -> tuple[str, str | None]:
    return (target.name, None) if isinstance(target, ast.Name) else (target.name, format_expr(target))


def _covers(given: tuple[str, str | None], domain: tuple[str, str | None]) -> bool:
    return given[0] == domain[0] and (given[1] is None or given[1] == domain[1])


def resolve(
    items: list[ast.Decl],
    instances: Sequence[tuple[ast.InstanceDecl, str]],
    settings: Sequence[CliSetting],
    sources: dict[str, str],
    main: str,
) -> tuple[list[ast.Decl], dict[str, str]]:
    """The program's declarations with every parameter's value in place, and those values as
    text (in declaration order). ``instances`` are the instance files on the way from the main
    file to the domain, each with the path of the file it names (the innermost first: an outer
    instance's values win); ``settings`` the ``--set`` options (they win over the instances),
    whose texts are added to ``sources``. Raises MacdecError with every problem found."""
    from .parse import parse_setting

    resolver = _Resolver(list(items), sources)
    resolver.check_declarations()
    for instance, domain in instances:
        resolver.set_at.clear()  # each file gives a parameter one value; an outer file overrides
        for setting in instance.settings:
            resolver.set(setting.name.name, setting.name.span, setting.value, domain, cli=False)
    for option in settings:
        sources[option.file] = option.text
        resolver.sink.sources[option.file] = option.text
        if option.name not in resolver.params:  # before parsing the value: the name is the mistake
            resolver.unknown(option.name, None, main, cli=True)
            continue
        try:
            value = parse_setting(option.text, option.file)
        except MacdecError as exc:  # at the value's own pseudo-file: "--set NAME:1:3: error: ..."
            for d in exc.diagnostics:
                resolver.sink.add(d)
            continue
        resolver.set(option.name, None, value, main, cli=True)
    for instance, _ in instances:
        resolver.replace_inits(instance)
    if instances:
        resolver.rename(instances[-1][0])
    resolver.sink.raise_if_errors()
    values: dict[str, str] = {}
    out: list[ast.Decl] = []
    for item in resolver.items:
        if isinstance(item, ast.ParamDecl):
            values.setdefault(param_name(item), format_param_value(item.decl))
            out.append(item.decl)
        else:
            out.append(item)
    return out, values


def program_file_settings(
    program: ast.Program, settings: Sequence[CliSetting], declared: dict[str, ast.ParamDecl]
) -> ast.Program:
    """``program`` (one file, as parsed) with the ``--set`` values written in: into its own
    ``param`` declarations (a domain file) or its settings (an instance file; a setting not yet
    there is added). ``declared`` are the parameters of the domain as declared (see
    :attr:`macdec_dsl.load.Loaded.declared`): the values are checked by loading the file with
    them first; what this adds is only where to write them."""
    from .parse import parse_setting

    if not settings:
        return program
    values = {s.name: parse_setting(s.text, s.file) for s in settings}
    items = list(program.items)
    if items and isinstance(items[0], ast.InstanceDecl):
        instance = items[0]
        written = []
        for setting in instance.settings:
            name = setting.name.name
            if name in values and name in declared:
                written_value = _as_written(values.pop(name), declared[name].decl)
                setting = ast.Setting(name=setting.name, value=written_value, span=setting.span)
            written.append(setting)
        for name, value in values.items():
            if name in declared:
                written.append(
                    ast.Setting(name=ast.Ident(name=name), value=_as_written(value, declared[name].decl))
                )
        items[0] = ast.InstanceDecl(
            name=instance.name,
            domain=instance.domain,
            settings=written,
            inits=instance.inits,
            span=instance.span,
        )
        return ast.Program(file=program.file, items=items, span=program.span)
    resolver = _Resolver(items, {})
    for name, value in values.items():
        if name not in resolver.params:
            raise MacdecError(
                f"--set {name}: the parameter '{name}' is declared in a file that {program.file} includes, "
                "not in the file itself; format that file, or an instance file that sets it"
            )
        resolver.set(name, None, value, program.file, cli=True)
    resolver.sink.raise_if_errors()
    return ast.Program(file=program.file, items=resolver.items, span=program.span)


def _as_written(value: ast.Node, body: ParamBody) -> ast.SettingValue:
    """A ``--set`` value as an instance file writes it: a lone name or tuple of a list-valued
    parameter in braces."""
    listed = isinstance(body, (ast.AgentsDecl, ast.SetDecl, ast.RelationDecl)) or (
        isinstance(body, ast.TypeDecl) and isinstance(body.type, ast.EnumType)
    )
    if listed and not isinstance(value, (ast.ValueList, ast.TableValue, ast.RangeType)):
        return _lone(value)
    return value  # type: ignore[return-value]


def _lone(value: ast.Node) -> ast.ValueList:
    """``{value}``: a list of one (a lone name or tuple given to ``--set``)."""
    item = ast.RelationTuple(values=[value], span=value.span)  # type: ignore[list-item]
    return ast.ValueList(items=[item], span=value.span)


__all__ = [
    "SET_FILE",
    "CliSetting",
    "param_name",
    "parameters_of",
    "parse_set_options",
    "program_file_settings",
    "resolve",
]
