"""The macdec abstract syntax tree: pydantic models, every node with its source span.

The tree is what the user wrote, nothing resolved: names are strings, parameterised actions
are not grounded, quantifiers are not unrolled. Spans are excluded from ``model_dump`` so
two trees parsed from differently laid-out text compare equal with ``structure(a) ==
structure(b)``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field

from .span import Span


class Node(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    span: Span | None = Field(default=None, exclude=True, repr=False)


class Ident(Node):
    """A name at the place it is defined (kept as a node so duplicates can be pointed at)."""

    kind: Literal["ident"] = "ident"
    name: str


# ---- expressions ---------------------------------------------------------------------------


class Num(Node):
    kind: Literal["num"] = "num"
    value: int | float


class Bool(Node):
    kind: Literal["bool"] = "bool"
    value: bool


class SelfRef(Node):
    """``self``: the agent whose action, observation, option or heuristic is being defined."""

    kind: Literal["self"] = "self"


class Name(Node):
    """A bare name: variable, constant, enum value, parameter, agent, action or option."""

    kind: Literal["name"] = "name"
    name: str


class Index(Node):
    """``family[i, ...]``: one member of an indexed state variable family."""

    kind: Literal["index"] = "index"
    name: str
    args: list[Expr]


class Call(Node):
    """``f(x, ...)``: a builtin (``does``, ``after``, ``min`` ...) or a parameterised action/option."""

    kind: Literal["call"] = "call"
    name: str
    args: list[Expr]


class Quant(Node):
    """``exists/forall/count/sum(x in S: body)``."""

    kind: Literal["quant"] = "quant"
    op: Literal["exists", "forall", "count", "sum"]
    var: Ident
    domain: str
    body: Expr


class Unary(Node):
    kind: Literal["unary"] = "unary"
    op: Literal["-", "not"]
    operand: Expr


BinaryOp = Literal["+", "-", "*", "/", "and", "or", "==", "!=", "<", "<=", ">", ">="]


class Binary(Node):
    kind: Literal["binary"] = "binary"
    op: BinaryOp
    left: Expr
    right: Expr


class IfExpr(Node):
    kind: Literal["if"] = "if"
    cond: Expr
    then: Expr
    other: Expr


class MatchArm(Node):
    """One arm of ``match``; ``patterns is None`` for the ``else`` arm."""

    kind: Literal["arm"] = "arm"
    patterns: list[Expr] | None
    value: Expr


class Match(Node):
    """``match (a1, a2) { (listen, _) -> e, else -> e }`` over the agents' current actions."""

    kind: Literal["match"] = "match"
    agents: list[str]
    arms: list[MatchArm]


Expr = Annotated[
    Union[Num, Bool, SelfRef, Name, Index, Call, Quant, Unary, Binary, IfExpr, Match],
    Field(discriminator="kind"),
]


# ---- distributions and case lists -----------------------------------------------------------


class DistEntry(Node):
    kind: Literal["entry"] = "entry"
    key: list[Expr]
    prob: Expr


class DistLit(Node):
    """``{v1: p1, v2: p2}``; keys of a joint distribution are tuples ``(v, w): p``."""

    kind: Literal["dist"] = "dist"
    entries: list[DistEntry]


class Uniform(Node):
    kind: Literal["uniform"] = "uniform"


Dist = Annotated[Union[DistLit, Uniform], Field(discriminator="kind")]
Value = Annotated[
    Union[Num, Bool, SelfRef, Name, Index, Call, Quant, Unary, Binary, IfExpr, Match, DistLit, Uniform],
    Field(discriminator="kind"),
]


class Case(Node):
    """One line of a case list: the first ``when`` whose condition holds wins, else ``else``."""

    kind: Literal["when", "else", "initially"]
    cond: Expr | None = None
    value: Value


# ---- effects ----------------------------------------------------------------------------------


class Assign(Node):
    kind: Literal["assign"] = "assign"
    target: Annotated[Union[Name, Index], Field(discriminator="kind")]
    value: Value


class Branch(Node):
    """``p -> x := e, ...;`` (``prob is None`` for a deterministic outcome; no assigns = skip)."""

    kind: Literal["branch"] = "branch"
    prob: Expr | None
    assigns: list[Assign]


class Clause(Node):
    kind: Literal["clause"] = "clause"
    guard: Expr | None
    branches: list[Branch]
    probabilistic: bool


class Effect(Node):
    """``when g1 ... else when g2 ... else ...``: the first clause whose guard holds applies."""

    kind: Literal["effect"] = "effect"
    clauses: list[Clause]


# ---- declarations -------------------------------------------------------------------------------


class EnumType(Node):
    kind: Literal["enum"] = "enum"
    values: list[Ident]


class BoolType(Node):
    kind: Literal["booltype"] = "booltype"


class RangeType(Node):
    kind: Literal["range"] = "range"
    lo: Expr
    hi: Expr


class NamedType(Node):
    kind: Literal["named"] = "named"
    name: str


TypeRef = Annotated[Union[EnumType, BoolType, RangeType, NamedType], Field(discriminator="kind")]


class Param(Node):
    kind: Literal["param"] = "param"
    name: Ident
    domain: str


class DomainDecl(Node):
    kind: Literal["domain"] = "domain"
    name: Ident


class IncludeDecl(Node):
    kind: Literal["include"] = "include"
    path: str


class HorizonDecl(Node):
    kind: Literal["horizon"] = "horizon"
    value: Expr


class DiscountDecl(Node):
    kind: Literal["discount"] = "discount"
    value: Expr


class AgentsDecl(Node):
    kind: Literal["agents"] = "agents"
    names: list[Ident]


class TypeDecl(Node):
    kind: Literal["type"] = "type"
    name: Ident
    type: TypeRef


class SetDecl(Node):
    kind: Literal["set"] = "set"
    name: Ident
    of: str
    members: list[Ident]


class ConstDecl(Node):
    kind: Literal["const"] = "const"
    name: Ident
    value: Expr


class TableRow(Node):
    """``(k1, k2): value`` in a constant table; ``key is None`` for the ``else: value`` row.
    A key position may be ``_`` (any value of its column)."""

    kind: Literal["row"] = "row"
    key: list[Expr] | None
    value: Expr


class TableDecl(Node):
    """``const NAME(T1, ...) : TYPE = {(k1, ...): v, ..., else: v};``: a constant function of
    declared types (the first row whose key matches gives the value); ``type`` is None when the
    values are plain numbers."""

    kind: Literal["table"] = "table"
    name: Ident
    columns: list[str]
    type: TypeRef | None
    rows: list[TableRow]


class RelationTuple(Node):
    """One tuple of a relation, ``(a, b)`` (or a bare value for a relation of one column)."""

    kind: Literal["tuple"] = "tuple"
    values: list[Expr]


class RelationDecl(Node):
    """``[symmetric] relation NAME(T1, ...) = {(a, b), ...};``: a constant set of tuples of values
    of declared types; ``NAME(x, y)`` is true when ``(x, y)`` is one of them."""

    kind: Literal["relation"] = "relation"
    name: Ident
    columns: list[str]
    symmetric: bool = False
    tuples: list[RelationTuple]


class DefineDecl(Node):
    """``define NAME(p in SET, ...) = EXPR;``: a named expression, expanded where it is used."""

    kind: Literal["define"] = "define"
    name: Ident
    params: list[Param]
    value: Expr


class ParamDecl(Node):
    """``param DECL``: a declaration whose value is a parameter of the domain (what is written is
    the default; an instance file or ``--set`` may give another). The declaration is one of
    ``agents``, ``horizon``, ``discount``, ``type`` (an enumeration or a range), ``set``,
    ``const`` (a constant or a table) and ``relation``."""

    kind: Literal["param"] = "param"
    decl: Annotated[
        Union[AgentsDecl, HorizonDecl, DiscountDecl, TypeDecl, SetDecl, ConstDecl, TableDecl, RelationDecl],
        Field(discriminator="kind"),
    ]


class ValueList(Node):
    """``{a, b}`` or ``{(a, b), (c, d)}`` (or ``{}``): the value of a parameter that is a list of
    names or tuples (the agents, an enumeration's values, a set, a relation)."""

    kind: Literal["values"] = "values"
    items: list[RelationTuple]


class TableValue(Node):
    """``{k: v, ..., else: v}``: the value of a table parameter."""

    kind: Literal["rows"] = "rows"
    rows: list[TableRow]


SettingValue = Annotated[
    Union[
        Num,
        Bool,
        SelfRef,
        Name,
        Index,
        Call,
        Quant,
        Unary,
        Binary,
        IfExpr,
        Match,
        ValueList,
        TableValue,
        RangeType,
    ],
    Field(discriminator="kind"),
]


class Setting(Node):
    """``NAME = VALUE;`` in an instance file: the value of the domain's parameter ``NAME``."""

    kind: Literal["setting"] = "setting"
    name: Ident
    value: SettingValue


class InstanceDecl(Node):
    """``instance NAME of "domain.mdp" { NAME = VALUE; ...; init ...; }``: the domain file with
    these parameter values, named ``NAME``; its ``init`` lines replace the domain's init lines of
    the same variables."""

    kind: Literal["instance"] = "instance"
    name: Ident
    domain: str
    settings: list[Setting]
    inits: list[InitDecl]


class StateDecl(Node):
    kind: Literal["state"] = "state"
    name: Ident
    indices: list[str]
    type: TypeRef


class InitDecl(Node):
    """``init x = v;``, ``init x ~ dist;``, ``init (x, y) ~ {(v, w): p};``.

    ``init fam = v`` (no index) sets every member of the family ``fam``.
    """

    kind: Literal["init"] = "init"
    targets: list[Annotated[Union[Name, Index], Field(discriminator="kind")]]
    value: Value


class ActionDecl(Node):
    kind: Literal["action"] = "action"
    name: Ident
    params: list[Param]
    agents: list[str] | None
    effects: list[Effect]


class RuleDecl(Node):
    """A joint interaction rule: effects computed from the pre-state and the joint action."""

    kind: Literal["rule"] = "rule"
    name: Ident
    params: list[Param]
    effects: list[Effect]


class ObserveDecl(Node):
    kind: Literal["observe"] = "observe"
    name: Ident
    type: TypeRef
    agents: list[str] | None
    cases: list[Case]


class RewardDecl(Node):
    kind: Literal["reward"] = "reward"
    name: Ident
    value: Expr
    when: Expr | None = None


class TerminalDecl(Node):
    """``terminal when COND;``: the episode is over, for every agent, in the states where
    ``cond`` (a condition over the state) holds."""

    kind: Literal["terminal"] = "terminal"
    cond: Expr


class Stop(Node):
    kind: Literal["stop"] = "stop"
    cond: Expr
    prob: Expr | None = None


class OptionDecl(Node):
    """An option (macro-action). ``primitive`` options (``option listen;``) run one step."""

    kind: Literal["option"] = "option"
    name: Ident
    params: list[Param]
    agents: list[str] | None
    primitive: bool
    start: list[Expr] = []
    policy: list[Case] = []
    stops: list[Stop] = []


class HeuristicDecl(Node):
    kind: Literal["heuristic"] = "heuristic"
    agents: list[str] | None
    cases: list[Case]


Decl = Annotated[
    Union[
        DomainDecl,
        IncludeDecl,
        HorizonDecl,
        DiscountDecl,
        AgentsDecl,
        TypeDecl,
        SetDecl,
        ConstDecl,
        TableDecl,
        RelationDecl,
        DefineDecl,
        StateDecl,
        InitDecl,
        ActionDecl,
        RuleDecl,
        ObserveDecl,
        RewardDecl,
        TerminalDecl,
        OptionDecl,
        HeuristicDecl,
        ParamDecl,
        InstanceDecl,
    ],
    Field(discriminator="kind"),
]


class Program(Node):
    """One parsed source file, declarations in source order."""

    kind: Literal["program"] = "program"
    file: str
    items: list[Decl]


for _model in list(globals().values()):
    if isinstance(_model, type) and issubclass(_model, Node) and _model is not Node:
        _model.model_rebuild()


def structure(node: Node) -> dict[str, Any]:
    """The node without spans or file name: what the round-trip tests compare."""
    data = node.model_dump()
    data.pop("file", None)
    return data
