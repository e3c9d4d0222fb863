"""format: :class:`ast.Program` -> canonical ``.mdp`` text (the pretty-printer).

Invariant: for every program ``p`` that :func:`macdec_dsl.parse.parse` returns,
``structure(parse(format_program(p))) == structure(p)``, and formatting is idempotent on
its own output. Comments and the original layout are not in the AST and are not preserved.

Canonical layout: 2-space indentation; declarations with a body span several lines and are
set apart by blank lines, consecutive one-line declarations of the same group (header,
types/sets/constants, state/init, or one kind) stay together. Floats are printed with ``repr`` (exact
round trip), ints as ints. Parentheses are minimal for the grammar's precedence, lowest
first: ``if-then-else < or < and < not < comparison (non-associative) < + - < * / <
unary minus < atoms``; binary operators are left-associative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from . import ast

__all__ = ["format_expr", "format_param_value", "format_program", "format_value"]

_IND = "  "

# Precedence levels and, per operator, the minimum level of its (left, right) operands.
_ATOM = 8
_LEVEL = {"or": 1, "and": 2, **dict.fromkeys(["==", "!=", "<", "<=", ">", ">="], 4)}
_LEVEL |= {"+": 5, "-": 5, "*": 6, "/": 6}
_OPERANDS = {1: (1, 2), 2: (2, 3), 4: (5, 5), 5: (5, 6), 6: (6, 7)}


def _level(e: ast.Node) -> int:
    if isinstance(e, ast.IfExpr):
        return 0
    if isinstance(e, ast.Binary):
        return _LEVEL[e.op]
    if isinstance(e, ast.Unary):
        return 3 if e.op == "not" else 7
    if isinstance(e, ast.Num) and e.value < 0:
        return 7  # reads back as unary minus: that is where it may stand unparenthesised
    return _ATOM


def _num(value: int | float) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            raise ValueError("NaN has no macdec literal")
        if math.isinf(value):
            return "1e999" if value > 0 else "-1e999"
        return repr(value)
    return str(int(value))


def _sub(e: ast.Node, minimum: int, ind: str) -> str:
    text = _expr(e, ind)
    return f"({text})" if _level(e) < minimum else text


def _args(args: Sequence[ast.Node], ind: str) -> str:
    return ", ".join(_expr(a, ind) for a in args)


def _expr(e: ast.Node, ind: str) -> str:
    if isinstance(e, ast.Num):
        return _num(e.value)
    if isinstance(e, ast.Bool):
        return "true" if e.value else "false"
    if isinstance(e, ast.SelfRef):
        return "self"
    if isinstance(e, ast.Name):
        return e.name
    if isinstance(e, ast.Index):
        return f"{e.name}[{_args(e.args, ind)}]"
    if isinstance(e, ast.Call):
        return f"{e.name}({_args(e.args, ind)})"
    if isinstance(e, ast.Quant):
        return f"{e.op}({e.var.name} in {e.domain}: {_expr(e.body, ind)})"
    if isinstance(e, ast.Unary):
        if e.op == "not":
            return "not " + _sub(e.operand, 3, ind)
        operand = _sub(e.operand, 7, ind)
        return "-" + (" " if operand.startswith("-") else "") + operand
    if isinstance(e, ast.Binary):
        lo, hi = _OPERANDS[_LEVEL[e.op]]
        return f"{_sub(e.left, lo, ind)} {e.op} {_sub(e.right, hi, ind)}"
    if isinstance(e, ast.IfExpr):
        return f"if {_expr(e.cond, ind)} then {_expr(e.then, ind)} else {_expr(e.other, ind)}"
    if isinstance(e, ast.Match):
        inner = ind + _IND
        arms = []
        for arm in e.arms:
            head = "else" if arm.patterns is None else f"({_args(arm.patterns, inner)})"
            arms.append(f"{inner}{head} -> {_expr(arm.value, inner)}")
        return f"match ({', '.join(e.agents)}) {{\n" + ",\n".join(arms) + f"\n{ind}}}"
    if isinstance(e, ast.DistLit):
        entries = []
        for entry in e.entries:
            key = _args(entry.key, ind)
            entries.append(f"{key if len(entry.key) == 1 else f'({key})'}: {_expr(entry.prob, ind)}")
        return "{" + ", ".join(entries) + "}"
    if isinstance(e, ast.Uniform):
        return "uniform"
    raise TypeError(f"not an expression or distribution: {type(e).__name__}")


def format_expr(expr: ast.Node, indent: str = "") -> str:
    """One expression or distribution (``{a: 0.5, b: 0.5}``, ``uniform``) as source text.

    ``indent`` is the indentation of the line the expression starts on; only ``match``,
    which prints one arm per line, uses it.
    """
    return _expr(expr, indent)


# ---- declarations ----------------------------------------------------------------------------


def _type(t: ast.Node) -> str:
    if isinstance(t, ast.EnumType):
        return "{" + ", ".join(v.name for v in t.values) + "}"
    if isinstance(t, ast.BoolType):
        return "bool"
    if isinstance(t, ast.RangeType):
        return f"{_expr(t.lo, '')}..{_expr(t.hi, '')}"
    if isinstance(t, ast.NamedType):
        return t.name
    raise TypeError(f"not a type: {type(t).__name__}")


def _key(values: list[ast.Expr]) -> str:
    """A key of a table or a tuple of a relation: ``a`` or ``(a, b)``."""
    text = _args(values, "")
    return text if len(values) == 1 else f"({text})"


def _head(name: ast.Ident, params: list[ast.Param], agents: list[str] | None) -> str:
    text = name.name
    if params:
        text += "(" + ", ".join(f"{p.name.name} in {p.domain}" for p in params) + ")"
    if agents is not None:
        text += " for " + ", ".join(agents)
    return text


def _cases(cases: list[ast.Case], ind: str) -> list[str]:
    inner = ind + _IND
    lines = []
    for case in cases:
        head = case.kind if case.cond is None else f"when {_expr(case.cond, inner)}"
        lines.append(f"{inner}{head} -> {_expr(case.value, inner)};")
    return ["{", *lines, ind + "}"]


def _block(head: str, body: list[str]) -> list[str]:
    """``head {`` + body lines + ``}`` (body already indented)."""
    return [f"{head} {{", *body, "}"] if body else [f"{head} {{}}"]


def _assigns(assigns: list[ast.Assign], ind: str) -> str:
    if not assigns:
        return "skip"
    return ", ".join(f"{_expr(a.target, ind)} := {_expr(a.value, ind)}" for a in assigns)


def _outcome(clause: ast.Clause, ind: str) -> list[str]:
    """The clause's outcome: ``-> assigns;`` or a ``{ p -> ...; }`` block (first line joins the head)."""
    if not clause.probabilistic:
        return [f"-> {_assigns(clause.branches[0].assigns, ind)};"]
    inner = ind + _IND
    rows = [
        f"{inner}{_expr(b.prob, inner)} -> {_assigns(b.assigns, inner)};"
        for b in clause.branches
        if b.prob is not None
    ]
    return ["{", *rows, ind + "}"]


def _effect(effect: ast.Effect, ind: str) -> list[str]:
    lines: list[str] = []
    for i, clause in enumerate(effect.clauses):
        if clause.guard is None and i == 0:
            if not clause.probabilistic:
                lines.append(f"{ind}{_assigns(clause.branches[0].assigns, ind)};")
                continue
            head = ""
        elif clause.guard is None:
            head = "else "
        else:
            head = ("else " if i else "") + f"when {_expr(clause.guard, ind)} "
        first, *rest = _outcome(clause, ind)
        lines.append(f"{ind}{head}{first}")
        lines.extend(rest)
    return lines


def _effects(effects: list[ast.Effect]) -> list[str]:
    return [line for effect in effects for line in _effect(effect, _IND)]


def _option(d: ast.OptionDecl) -> list[str]:
    head = "option " + _head(d.name, d.params, d.agents)
    if d.primitive:
        return [head + ";"]
    body = [f"{_IND}start when {_expr(c, _IND)};" for c in d.start]
    if d.policy:
        only = d.policy[0]
        if (
            len(d.policy) == 1
            and only.kind == "else"
            and not isinstance(only.value, (ast.DistLit, ast.Uniform))
        ):
            body.append(f"{_IND}policy -> {_expr(only.value, _IND)};")
        else:
            first, *rest = _cases(d.policy, _IND)
            body += [f"{_IND}policy {first}", *rest]
    for stop in d.stops:
        prob = "" if stop.prob is None else f" with {_expr(stop.prob, _IND)}"
        body.append(f"{_IND}stop when {_expr(stop.cond, _IND)}{prob};")
    return _block(head, body)


def _rows(rows: list[ast.TableRow]) -> list[str]:
    return [f"{'else' if row.key is None else _key(row.key)}: {_expr(row.value, _IND)}" for row in rows]


def format_value(value: ast.Node) -> str:
    """The value of a setting in an instance file (one line): an expression, a list ``{a, b}`` or
    ``{(a, b)}``, table rows ``{k: v, else: v}`` or a range ``lo..hi``."""
    if isinstance(value, ast.ValueList):
        return "{" + ", ".join(_key(t.values) for t in value.items) + "}"
    if isinstance(value, ast.TableValue):
        return "{" + ", ".join(_rows(value.rows)) + "}"
    if isinstance(value, ast.RangeType):
        return _type(value)
    return _expr(value, "")


def format_param_value(decl: ast.Node) -> str:
    """The value a parameter's declaration gives, as a setting would write it (one line): the
    agents ``{r1, r2}``, a constant's expression, a type's values ``{a, b}`` or ``0..3``, a set's
    members, a relation's tuples, a table's rows."""
    if isinstance(decl, ast.AgentsDecl):
        return "{" + ", ".join(n.name for n in decl.names) + "}"
    if isinstance(decl, (ast.HorizonDecl, ast.DiscountDecl, ast.ConstDecl)):
        return _expr(decl.value, "")
    if isinstance(decl, ast.TypeDecl):
        return _type(decl.type)
    if isinstance(decl, ast.SetDecl):
        return "{" + ", ".join(m.name for m in decl.members) + "}"
    if isinstance(decl, ast.RelationDecl):
        return "{" + ", ".join(_key(t.values) for t in decl.tuples) + "}"
    if isinstance(decl, ast.TableDecl):
        return "{" + ", ".join(_rows(decl.rows)) + "}"
    raise TypeError(f"not a parameter's declaration: {type(decl).__name__}")


def _instance(d: ast.InstanceDecl) -> list[str]:
    body = [f"{_IND}{s.name.name} = {format_value(s.value)};" for s in d.settings]
    body += [_IND + line for init in d.inits for line in _decl(init)]
    return _block(f'instance {d.name.name} of "{d.domain}"', body)


def _decl(d: ast.Node) -> list[str]:
    """The lines of one top-level declaration (no trailing newline)."""
    if isinstance(d, ast.ParamDecl):
        first, *rest = _decl(d.decl)
        return ["param " + first, *rest]
    if isinstance(d, ast.InstanceDecl):
        return _instance(d)
    if isinstance(d, ast.DomainDecl):
        return [f"domain {d.name.name};"]
    if isinstance(d, ast.IncludeDecl):
        return [f'include "{d.path}";']
    if isinstance(d, (ast.HorizonDecl, ast.DiscountDecl)):
        return [f"{d.kind} {_expr(d.value, '')};"]
    if isinstance(d, ast.AgentsDecl):
        return ["agents " + ", ".join(n.name for n in d.names) + ";"]
    if isinstance(d, ast.TypeDecl):
        return [f"type {d.name.name} = {_type(d.type)};"]
    if isinstance(d, ast.SetDecl):
        return [f"set {d.name.name} : {d.of} = {{{', '.join(m.name for m in d.members)}}};"]
    if isinstance(d, ast.ConstDecl):
        return [f"const {d.name.name} = {_expr(d.value, '')};"]
    if isinstance(d, ast.TableDecl):
        head = f"const {d.name.name}({', '.join(d.columns)})"
        if d.type is not None:
            head += f" : {_type(d.type)}"
        rows = _rows(d.rows)
        one_line = f"{head} = {{{', '.join(rows)}}};"
        if len(one_line) <= 100 and "\n" not in one_line:
            return [one_line]
        return [f"{head} = {{", ",\n".join(_IND + row for row in rows), "};"]
    if isinstance(d, ast.RelationDecl):
        head = ("symmetric " if d.symmetric else "") + f"relation {d.name.name}({', '.join(d.columns)})"
        tuples = ", ".join(_key(t.values) for t in d.tuples)
        one_line = f"{head} = {{{tuples}}};"
        if len(one_line) <= 100:
            return [one_line]
        return [f"{head} = {{", ",\n".join(f"{_IND}{_key(t.values)}" for t in d.tuples), "};"]
    if isinstance(d, ast.DefineDecl):
        return [f"define {_head(d.name, d.params, None)} = {_expr(d.value, '')};"]
    if isinstance(d, ast.StateDecl):
        index = f"[{', '.join(d.indices)}]" if d.indices else ""
        return [f"state {d.name.name}{index} : {_type(d.type)};"]
    if isinstance(d, ast.InitDecl):
        targets = _args(d.targets, "")
        if len(d.targets) != 1:
            targets = f"({targets})"
        op = "~" if isinstance(d.value, (ast.DistLit, ast.Uniform)) else "="
        return [f"init {targets} {op} {_expr(d.value, '')};"]
    if isinstance(d, (ast.ActionDecl, ast.RuleDecl)):
        head = f"{d.kind} " + _head(d.name, d.params, getattr(d, "agents", None))
        return _block(head, _effects(d.effects)) if d.effects else [head + ";"]
    if isinstance(d, ast.ObserveDecl):
        head = f"observe {d.name.name} : {_type(d.type)}"
        if d.agents is not None:
            head += " for " + ", ".join(d.agents)
        if len(d.cases) == 1 and d.cases[0].kind == "else":
            return [f"{head} = {_expr(d.cases[0].value, '')};"]
        first, *rest = _cases(d.cases, "")
        return [f"{head} {first}", *rest]
    if isinstance(d, ast.RewardDecl):
        when = "" if d.when is None else f" when {_expr(d.when, '')}"
        return [f"reward {d.name.name}: {_expr(d.value, '')}{when};"]
    if isinstance(d, ast.TerminalDecl):
        return [f"terminal when {_expr(d.cond, '')};"]
    if isinstance(d, ast.OptionDecl):
        return _option(d)
    if isinstance(d, ast.HeuristicDecl):
        head = "heuristic" + ("" if d.agents is None else " for " + ", ".join(d.agents))
        first, *rest = _cases(d.cases, "")
        return [f"{head} {first}", *rest]
    raise TypeError(f"not a declaration: {type(d).__name__}")


_GROUP = {**dict.fromkeys(["domain", "include", "horizon", "discount"], "header")}
_GROUP |= {"set": "type", "const": "type", "relation": "type", "table": "type", "init": "state"}


def format_program(program: ast.Program) -> str:
    """The whole program as canonical source text, ending in a newline ("" if empty)."""
    out: list[str] = []
    previous: tuple[str, bool] | None = None
    for item in program.items:
        lines = "\n".join(_decl(item)).split("\n")
        group = (_GROUP.get(item.kind, item.kind), len(lines) == 1)
        if previous is not None and not (group == previous and group[1]):
            out.append("")
        out.extend(lines)
        previous = group
    return "\n".join(out) + "\n" if out else ""
