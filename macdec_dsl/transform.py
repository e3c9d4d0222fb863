"""Turn lark's parse tree into the AST (run after the parse, positions propagated)."""

from __future__ import annotations

import sys
from typing import Any

from lark import Token, Transformer, v_args
from lark.tree import Meta

from . import ast
from .errors import Diagnostic, MacdecError
from .span import Span


@v_args(meta=True)
class ToAst(Transformer[Token, ast.Program]):
    """One method per grammar rule or alias; each returns an AST node carrying its span."""

    def __init__(self, file: str) -> None:
        super().__init__()
        self.file = file

    # -- spans ----------------------------------------------------------------------------
    def _span(self, meta: Meta) -> Span | None:
        if getattr(meta, "empty", True):
            return None
        return Span(
            file=self.file,
            line=meta.line,
            column=meta.column,
            end_line=meta.end_line,
            end_column=meta.end_column,
            start=meta.start_pos,
            end=meta.end_pos,
        )

    def _tok_span(self, tok: Token) -> Span:
        return Span(
            file=self.file,
            line=tok.line or 0,
            column=tok.column or 0,
            end_line=tok.end_line or 0,
            end_column=tok.end_column or 0,
            start=tok.start_pos or 0,
            end=tok.end_pos or 0,
        )

    def _int(self, tok: Token) -> int:
        """An integer literal; one too long for Python to convert is the user's error."""
        limit = sys.get_int_max_str_digits()  # 0: no limit
        digits = len(str(tok))
        if limit and digits > limit:
            raise MacdecError(
                Diagnostic(
                    f"the integer {str(tok)[:12]}... has {digits:,} digits; at most {limit:,} are allowed",
                    self._tok_span(tok),
                )
            )
        return int(tok)

    # -- top level ----------------------------------------------------------------------------
    def start(self, meta: Meta, items: list[Any]) -> ast.Program:
        span = self._span(meta)
        if span is None:  # an empty or comment-only file: its problems are reported at 1:1
            span = Span(file=self.file, line=1, column=1, end_line=1, end_column=1, start=0, end=0)
        return ast.Program(file=self.file, items=items, span=span)

    def domain_decl(self, meta: Meta, c: list[Any]) -> ast.DomainDecl:
        return ast.DomainDecl(name=c[0], span=self._span(meta))

    def include_decl(self, meta: Meta, c: list[Any]) -> ast.IncludeDecl:
        return ast.IncludeDecl(path=str(c[0])[1:-1], span=self._span(meta))

    def horizon_decl(self, meta: Meta, c: list[Any]) -> ast.HorizonDecl:
        return ast.HorizonDecl(value=c[0], span=self._span(meta))

    def discount_decl(self, meta: Meta, c: list[Any]) -> ast.DiscountDecl:
        return ast.DiscountDecl(value=c[0], span=self._span(meta))

    def agents_decl(self, meta: Meta, c: list[Any]) -> ast.AgentsDecl:
        return ast.AgentsDecl(names=c[0], span=self._span(meta))

    def type_decl(self, meta: Meta, c: list[Any]) -> ast.TypeDecl:
        return ast.TypeDecl(name=c[0], type=c[1], span=self._span(meta))

    def set_decl(self, meta: Meta, c: list[Any]) -> ast.SetDecl:
        return ast.SetDecl(name=c[0], of=c[1], members=c[2], span=self._span(meta))

    def const_decl(self, meta: Meta, c: list[Any]) -> ast.ConstDecl:
        return ast.ConstDecl(name=c[0], value=c[1], span=self._span(meta))

    def table_decl(self, meta: Meta, c: list[Any]) -> ast.TableDecl:
        return ast.TableDecl(name=c[0], columns=c[1], type=c[2], rows=c[3:], span=self._span(meta))

    def columns(self, meta: Meta, c: list[Any]) -> list[str]:
        return [str(x) for x in c]

    def table_row(self, meta: Meta, c: list[Any]) -> ast.TableRow:
        return ast.TableRow(key=_as_list(c[0]), value=c[1], span=self._span(meta))

    def table_else(self, meta: Meta, c: list[Any]) -> ast.TableRow:
        return ast.TableRow(key=None, value=c[0], span=self._span(meta))

    def relation_decl(self, meta: Meta, c: list[Any], symmetric: bool = False) -> ast.RelationDecl:
        tuples = [ast.RelationTuple(values=_as_list(t), span=_key_span(t)) for t in c[2:] if t is not None]
        return ast.RelationDecl(
            name=c[0], columns=c[1], symmetric=symmetric, tuples=tuples, span=self._span(meta)
        )

    def symmetric_relation_decl(self, meta: Meta, c: list[Any]) -> ast.RelationDecl:
        return self.relation_decl(meta, c, symmetric=True)

    def define_decl(self, meta: Meta, c: list[Any]) -> ast.DefineDecl:
        params = list(c[1]) if len(c) == 3 else []
        return ast.DefineDecl(name=c[0], params=params, value=c[-1], span=self._span(meta))

    # -- parameters and instances -------------------------------------------------------------
    def param_decl(self, meta: Meta, c: list[Any]) -> ast.ParamDecl:
        return ast.ParamDecl(decl=c[0], span=self._span(meta))

    def instance_decl(self, meta: Meta, c: list[Any]) -> ast.InstanceDecl:
        settings = [x for x in c[2:] if isinstance(x, ast.Setting)]
        inits = [x for x in c[2:] if isinstance(x, ast.InitDecl)]
        return ast.InstanceDecl(
            name=c[0], domain=str(c[1])[1:-1], settings=settings, inits=inits, span=self._span(meta)
        )

    def setting(self, meta: Meta, c: list[Any]) -> ast.Setting:
        return ast.Setting(name=c[0], value=c[1], span=self._span(meta))

    def setting_name(self, meta: Meta, c: list[Any]) -> ast.Ident:
        return ast.Ident(name=str(c[0]), span=self._tok_span(c[0]))

    def empty_values(self, meta: Meta, c: list[Any]) -> ast.ValueList:
        return ast.ValueList(items=[], span=self._span(meta))

    def value_list(self, meta: Meta, c: list[Any]) -> ast.ValueList:
        items = [ast.RelationTuple(values=_as_list(t), span=_key_span(t)) for t in c]
        return ast.ValueList(items=items, span=self._span(meta))

    bare_values = value_list

    def bare_tuple(self, meta: Meta, c: list[Any]) -> ast.ValueList:
        span = self._span(meta)
        return ast.ValueList(items=[ast.RelationTuple(values=list(c), span=span)], span=span)

    def table_rows(self, meta: Meta, c: list[Any]) -> ast.TableValue:
        return ast.TableValue(rows=list(c), span=self._span(meta))

    def setting_text(self, meta: Meta, c: list[Any]) -> Any:
        return c[0]

    def state_decl(self, meta: Meta, c: list[Any]) -> ast.StateDecl:
        if len(c) == 3:
            return ast.StateDecl(name=c[0], indices=c[1], type=c[2], span=self._span(meta))
        return ast.StateDecl(name=c[0], indices=[], type=c[1], span=self._span(meta))

    def index_sets(self, meta: Meta, c: list[Any]) -> list[str]:
        return [str(x) for x in c]

    # -- types ----------------------------------------------------------------------------------
    def enum_type(self, meta: Meta, c: list[Any]) -> ast.EnumType:
        return ast.EnumType(values=c[0], span=self._span(meta))

    def bool_type(self, meta: Meta, c: list[Any]) -> ast.BoolType:
        return ast.BoolType(span=self._span(meta))

    def range_type(self, meta: Meta, c: list[Any]) -> ast.RangeType:
        return ast.RangeType(lo=c[0], hi=c[1], span=self._span(meta))

    def named_type(self, meta: Meta, c: list[Any]) -> ast.NamedType:
        return ast.NamedType(name=str(c[0]), span=self._span(meta))

    def signed_int(self, meta: Meta, c: list[Any]) -> ast.Num:
        value = self._int(c[-1])
        return ast.Num(value=-value if len(c) == 2 else value, span=self._span(meta))

    def agents_set(self, meta: Meta, c: list[Any]) -> str:
        return "agents"

    def agents_type(self, meta: Meta, c: list[Any]) -> ast.NamedType:
        return ast.NamedType(name="agents", span=self._span(meta))

    # -- init --------------------------------------------------------------------------------------
    def init_value(self, meta: Meta, c: list[Any]) -> ast.InitDecl:
        return ast.InitDecl(targets=_as_list(c[0]), value=c[1], span=self._span(meta))

    init_dist = init_value

    def init_tuple(self, meta: Meta, c: list[Any]) -> list[Any]:
        return list(c)

    # -- actions and effects ---------------------------------------------------------------------
    def action_decl(self, meta: Meta, c: list[Any]) -> ast.ActionDecl:
        name, params, agents, effects = _split_decl(c)
        return ast.ActionDecl(name=name, params=params, agents=agents, effects=effects, span=self._span(meta))

    def rule_decl(self, meta: Meta, c: list[Any]) -> ast.RuleDecl:
        name, params, _agents, effects = _split_decl(c)
        return ast.RuleDecl(name=name, params=params, effects=effects, span=self._span(meta))

    def params(self, meta: Meta, c: list[Any]) -> _Params:
        return _Params(c)

    def param(self, meta: Meta, c: list[Any]) -> ast.Param:
        return ast.Param(name=c[0], domain=str(c[1]), span=self._span(meta))

    def for_agents(self, meta: Meta, c: list[Any]) -> _Agents:
        return _Agents(str(x) for x in c)

    def no_effects(self, meta: Meta, c: list[Any]) -> _Effects:
        return _Effects()

    def effect_body(self, meta: Meta, c: list[Any]) -> _Effects:
        return _Effects(c)

    def unguarded(self, meta: Meta, c: list[Any]) -> ast.Effect:
        span = self._span(meta)
        branch = ast.Branch(prob=None, assigns=c[0], span=span)
        clause = ast.Clause(guard=None, branches=[branch], probabilistic=False, span=span)
        return ast.Effect(clauses=[clause], span=span)

    def unguarded_branches(self, meta: Meta, c: list[Any]) -> ast.Effect:
        span = self._span(meta)
        clause = ast.Clause(guard=None, branches=c[0], probabilistic=True, span=span)
        return ast.Effect(clauses=[clause], span=span)

    def chain(self, meta: Meta, c: list[Any]) -> ast.Effect:
        first = self._clause(meta, c[0], c[1])
        return ast.Effect(clauses=[first, *c[2:]], span=self._span(meta))

    def else_when(self, meta: Meta, c: list[Any]) -> ast.Clause:
        return self._clause(meta, c[0], c[1])

    def else_outcome(self, meta: Meta, c: list[Any]) -> ast.Clause:
        return self._clause(meta, None, c[0])

    def _clause(self, meta: Meta, guard: Any, outcome: Any) -> ast.Clause:
        if isinstance(outcome, _Branches):
            return ast.Clause(guard=guard, branches=list(outcome), probabilistic=True, span=self._span(meta))
        branch = ast.Branch(prob=None, assigns=outcome, span=self._span(meta))
        return ast.Clause(guard=guard, branches=[branch], probabilistic=False, span=self._span(meta))

    def branches(self, meta: Meta, c: list[Any]) -> _Branches:
        return _Branches(c)

    def branch(self, meta: Meta, c: list[Any]) -> ast.Branch:
        return ast.Branch(prob=c[0], assigns=c[1], span=self._span(meta))

    def assigns(self, meta: Meta, c: list[Any]) -> list[ast.Assign]:
        return list(c)

    def skip(self, meta: Meta, c: list[Any]) -> list[ast.Assign]:
        return []

    def assign_value(self, meta: Meta, c: list[Any]) -> ast.Assign:
        return ast.Assign(target=c[0], value=c[1], span=self._span(meta))

    assign_dist = assign_value

    # -- distributions and cases ------------------------------------------------------------------
    def dist(self, meta: Meta, c: list[Any]) -> ast.DistLit:
        return ast.DistLit(entries=c, span=self._span(meta))

    def uniform(self, meta: Meta, c: list[Any]) -> ast.Uniform:
        return ast.Uniform(span=self._span(meta))

    def dist_entry(self, meta: Meta, c: list[Any]) -> ast.DistEntry:
        return ast.DistEntry(key=_as_list(c[0]), prob=c[1], span=self._span(meta))

    def key_tuple(self, meta: Meta, c: list[Any]) -> list[Any]:
        return _Key(c, self._span(meta))

    def observe_decl(self, meta: Meta, c: list[Any]) -> ast.ObserveDecl:
        agents = c[2] if isinstance(c[2], _Agents) else None
        return ast.ObserveDecl(name=c[0], type=c[1], agents=agents, cases=c[-1], span=self._span(meta))

    def obs_single(self, meta: Meta, c: list[Any]) -> list[ast.Case]:
        return [ast.Case(kind="else", value=c[0], span=self._span(meta))]

    def cases(self, meta: Meta, c: list[Any]) -> list[ast.Case]:
        return list(c)

    def case_when(self, meta: Meta, c: list[Any]) -> ast.Case:
        return ast.Case(kind="when", cond=c[0], value=c[1], span=self._span(meta))

    def case_else(self, meta: Meta, c: list[Any]) -> ast.Case:
        return ast.Case(kind="else", value=c[0], span=self._span(meta))

    def case_initially(self, meta: Meta, c: list[Any]) -> ast.Case:
        return ast.Case(kind="initially", value=c[0], span=self._span(meta))

    # -- rewards, options, heuristic -------------------------------------------------------------
    def reward_decl(self, meta: Meta, c: list[Any]) -> ast.RewardDecl:
        return ast.RewardDecl(name=c[0], value=c[1], span=self._span(meta))

    def reward_when(self, meta: Meta, c: list[Any]) -> ast.RewardDecl:
        return ast.RewardDecl(name=c[0], value=c[1], when=c[2], span=self._span(meta))

    def terminal_decl(self, meta: Meta, c: list[Any]) -> ast.TerminalDecl:
        return ast.TerminalDecl(cond=c[0], span=self._span(meta))

    def option_decl(self, meta: Meta, c: list[Any]) -> ast.OptionDecl:
        name, params, agents, body = _split_decl(c)
        fields: dict[str, Any] = {"primitive": True}
        if isinstance(body, _OptionBody):
            fields = {"primitive": False, "start": [], "policy": [], "stops": []}
            for key, value in body:
                if key == "policy":
                    if fields["policy"]:
                        raise MacdecError(
                            Diagnostic(f"option '{name.name}' has more than one policy", self._span(meta))
                        )
                    fields["policy"] = value
                else:
                    fields[key].append(value)
        return ast.OptionDecl(name=name, params=params, agents=agents, span=self._span(meta), **fields)

    def option_primitive(self, meta: Meta, c: list[Any]) -> None:
        return None

    def option_body(self, meta: Meta, c: list[Any]) -> _OptionBody:
        return _OptionBody(c)

    def option_start(self, meta: Meta, c: list[Any]) -> tuple[str, Any]:
        return ("start", c[0])

    def option_policy(self, meta: Meta, c: list[Any]) -> tuple[str, Any]:
        return ("policy", c[0])

    def option_policy_single(self, meta: Meta, c: list[Any]) -> tuple[str, Any]:
        return ("policy", [ast.Case(kind="else", value=c[0], span=self._span(meta))])

    def option_stop(self, meta: Meta, c: list[Any]) -> tuple[str, Any]:
        return ("stops", ast.Stop(cond=c[0], span=self._span(meta)))

    def option_stop_prob(self, meta: Meta, c: list[Any]) -> tuple[str, Any]:
        return ("stops", ast.Stop(cond=c[0], prob=c[1], span=self._span(meta)))

    def heuristic_decl(self, meta: Meta, c: list[Any]) -> ast.HeuristicDecl:
        agents = c[0] if isinstance(c[0], _Agents) else None
        return ast.HeuristicDecl(agents=agents, cases=c[-1], span=self._span(meta))

    # -- expressions -----------------------------------------------------------------------------------
    def if_then_else(self, meta: Meta, c: list[Any]) -> ast.IfExpr:
        return ast.IfExpr(cond=c[0], then=c[1], other=c[2], span=self._span(meta))

    def or_op(self, meta: Meta, c: list[Any]) -> ast.Binary:
        return ast.Binary(op="or", left=c[0], right=c[1], span=self._span(meta))

    def and_op(self, meta: Meta, c: list[Any]) -> ast.Binary:
        return ast.Binary(op="and", left=c[0], right=c[1], span=self._span(meta))

    def not_op(self, meta: Meta, c: list[Any]) -> ast.Unary:
        return ast.Unary(op="not", operand=c[0], span=self._span(meta))

    def compare(self, meta: Meta, c: list[Any]) -> ast.Binary:
        return ast.Binary(op=str(c[1]), left=c[0], right=c[2], span=self._span(meta))  # type: ignore[arg-type]

    arith = compare

    def neg(self, meta: Meta, c: list[Any]) -> ast.Unary:
        return ast.Unary(op="-", operand=c[1], span=self._span(meta))

    def number(self, meta: Meta, c: list[Any]) -> ast.Num:
        tok = c[0]
        value: int | float = self._int(tok) if tok.type == "INT" else float(tok)
        return ast.Num(value=value, span=self._span(meta))

    def true(self, meta: Meta, c: list[Any]) -> ast.Bool:
        return ast.Bool(value=True, span=self._span(meta))

    def false(self, meta: Meta, c: list[Any]) -> ast.Bool:
        return ast.Bool(value=False, span=self._span(meta))

    def self_ref(self, meta: Meta, c: list[Any]) -> ast.SelfRef:
        return ast.SelfRef(span=self._span(meta))

    def name(self, meta: Meta, c: list[Any]) -> ast.Name:
        return ast.Name(name=str(c[0]), span=self._span(meta))

    def indexed(self, meta: Meta, c: list[Any]) -> ast.Index:
        return ast.Index(name=str(c[0]), args=c[1:], span=self._span(meta))

    def call(self, meta: Meta, c: list[Any]) -> ast.Call:
        args = [a for a in c[1:] if a is not None]
        return ast.Call(name=str(c[0]), args=args, span=self._span(meta))

    def quantifier(self, meta: Meta, c: list[Any]) -> ast.Quant:
        return ast.Quant(op=c[0], var=c[1], domain=str(c[2]), body=c[3], span=self._span(meta))

    def quant_kind(self, meta: Meta, c: list[Any]) -> str:
        return str(c[0])

    def match(self, meta: Meta, c: list[Any]) -> ast.Match:
        return ast.Match(agents=c[0], arms=c[1:], span=self._span(meta))

    def match_case(self, meta: Meta, c: list[Any]) -> ast.MatchArm:
        return ast.MatchArm(patterns=c[:-1], value=c[-1], span=self._span(meta))

    def match_else(self, meta: Meta, c: list[Any]) -> ast.MatchArm:
        return ast.MatchArm(patterns=None, value=c[0], span=self._span(meta))

    # -- names -------------------------------------------------------------------------------------------
    def ident(self, meta: Meta, c: list[Any]) -> ast.Ident:
        return ast.Ident(name=str(c[0]), span=self._tok_span(c[0]))

    def ident_list(self, meta: Meta, c: list[Any]) -> list[ast.Ident]:
        return list(c)

    def name_list(self, meta: Meta, c: list[Any]) -> list[str]:
        return [str(x) for x in c]


class _Params(list[ast.Param]):
    pass


class _Agents(list[str]):
    pass


class _Effects(list[ast.Effect]):
    pass


class _Branches(list[ast.Branch]):
    pass


class _OptionBody(list[tuple[str, Any]]):
    pass


class _Key(list[Any]):
    """A parenthesised key ``(a, b)`` (of a distribution, table or relation), with its span."""

    def __init__(self, items: list[Any], span: Span | None) -> None:
        super().__init__(items)
        self.span = span


def _key_span(key: Any) -> Span | None:
    return key.span if isinstance(key, _Key) else getattr(key, "span", None)


def _as_list(x: Any) -> list[Any]:
    return list(x) if isinstance(x, list) else [x]


def _split_decl(c: list[Any]) -> tuple[ast.Ident, list[ast.Param], list[str] | None, Any]:
    name = c[0]
    params: list[ast.Param] = []
    agents: list[str] | None = None
    for part in c[1:-1]:
        if isinstance(part, _Params):
            params = list(part)
        elif isinstance(part, _Agents):
            agents = list(part)
    body = c[-1]
    if isinstance(body, _Effects):
        body = list(body)
    return name, params, agents, body
