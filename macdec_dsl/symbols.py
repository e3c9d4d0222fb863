"""declare: AST -> :class:`Symbols`, the table of every declared name (first checking pass).

Invariants after this pass (when it reports no error): every type, set, constant, state
family, action, option and observation name is unique; enum value names are globally unique;
every family index set and parameter domain names a declared type or set; families are
expanded into flat variables (row-major over their index sets); actions and options are
grounded per agent and per parameter value.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
from dataclasses import dataclass, field

from . import ast
from .errors import DiagnosticSink
from .span import Span

AGENTS = "agents"
BOOL = "bool"
MAX_VALUES = 100_000  # values of one range type
MAX_MEMBERS = 100_000  # variables of one state family, members of one set
MAX_GROUNDINGS = 500  # parameter combinations of one action, option or rule
MAX_AGENT_CHOICES = 500  # grounded actions of one agent, and grounded options of one agent
MAX_TEAM_CHOICES = 4_000  # grounded actions and options of all agents together


@dataclass(frozen=True)
class EnumVal:
    """A static value of a finite type (agents are the values of the type ``agents``)."""

    type: str
    index: int


Static = EnumVal | int | float | bool


@dataclass
class TypeInfo:
    name: str
    values: list[str]
    kind: str  # "enum" | "bool" | "range"
    lo: int = 0

    def label(self, index: int) -> str:
        return self.values[index]


@dataclass
class SetInfo:
    name: str
    of: str  # the type whose values the set holds
    members: list[int]  # value indices in that type


@dataclass
class Family:
    name: str
    index_sets: list[str]
    type: TypeInfo
    vars: dict[tuple[int, ...], int]  # index tuple (value indices) -> flat variable id
    span: Span | None  # of the family's name in its declaration


@dataclass
class FlatVar:
    name: str
    family: str
    type: TypeInfo


@dataclass
class Grounded:
    """A grounded action or option: declaration + one value per parameter."""

    label: str
    decl: ast.ActionDecl | ast.OptionDecl
    binding: dict[str, EnumVal]


@dataclass
class ObsVar:
    name: str
    type: TypeInfo
    decl: ast.ObserveDecl


@dataclass
class Symbols:
    sink: DiagnosticSink
    domain: str = "domain"
    horizon: ast.Expr | None = None
    discount: ast.Expr | None = None
    agents: list[str] = field(default_factory=list)
    types: dict[str, TypeInfo] = field(default_factory=dict)
    sets: dict[str, SetInfo] = field(default_factory=dict)
    values: dict[str, EnumVal] = field(default_factory=dict)  # enum value name -> value
    consts: dict[str, ast.ConstDecl] = field(default_factory=dict)
    tables: dict[str, ast.TableDecl] = field(default_factory=dict)  # constant tables
    relations: dict[str, ast.RelationDecl] = field(default_factory=dict)
    defines: dict[str, ast.DefineDecl] = field(default_factory=dict)
    table_types: dict[str, TypeInfo] = field(default_factory=dict)  # of the typed tables' values
    families: dict[str, Family] = field(default_factory=dict)
    variables: list[FlatVar] = field(default_factory=list)
    action_decls: dict[str, ast.ActionDecl] = field(default_factory=dict)
    option_decls: dict[str, ast.OptionDecl] = field(default_factory=dict)
    rules: list[ast.RuleDecl] = field(default_factory=list)
    observes: list[ast.ObserveDecl] = field(default_factory=list)
    rewards: list[ast.RewardDecl] = field(default_factory=list)
    terminals: list[ast.TerminalDecl] = field(default_factory=list)  # OR-ed: the episode ends
    inits: list[ast.InitDecl] = field(default_factory=list)
    heuristics: list[ast.HeuristicDecl] = field(default_factory=list)
    actions: list[list[Grounded]] = field(default_factory=list)  # per agent
    options: list[list[Grounded]] = field(default_factory=list)  # per agent
    obs_vars: list[list[ObsVar]] = field(default_factory=list)  # per agent
    broken: set[str] = field(default_factory=set)  # names whose declaration had an error (uses stay quiet)
    # option names rejected as duplicates (their uses stay quiet)
    broken_options: set[str] = field(default_factory=set)

    # -- lookups used by later passes ---------------------------------------------------------
    def set_members(self, name: str) -> tuple[str, list[int]] | None:
        """(type name, member value indices) of a type or set name."""
        if name in self.sets:
            s = self.sets[name]
            return s.of, s.members
        if name in self.types:
            return name, list(range(len(self.types[name].values)))
        return None

    def agent_applies(self, agent: int, listed: list[str] | None) -> bool:
        if listed is None:
            return True
        name = self.agents[agent]
        for entry in listed:
            if entry == name:
                return True
            found = self.set_members(entry)
            if found and found[0] == AGENTS and agent in found[1]:
                return True
        return False

    def suggest(self, name: str, candidates: list[str]) -> str | None:
        close = difflib.get_close_matches(name, candidates, n=1, cutoff=0.6)
        return f"did you mean '{close[0]}'?" if close else None


def declare(program: ast.Program, sink: DiagnosticSink) -> Symbols:
    """Collect every declaration of ``program``; report duplicates and unknown type names."""
    sym = Symbols(sink=sink)
    sym.types[BOOL] = TypeInfo(BOOL, ["false", "true"], "bool")
    defined: dict[str, Span | None] = {}
    kinds: dict[str, str] = {}

    def define(ident: ast.Ident, what: str) -> bool:
        if ident.name in defined:
            first = defined[ident.name]
            where = f" (first defined at {first.label()})" if first else ""
            hint = None
            if "value" in (what, kinds[ident.name]):
                hint = (
                    "the values of all types share one name space, so each value name can be used only once"
                )
            elif what == "option" and kinds[ident.name] == "action":
                hint = (
                    f"only 'option {ident.name};' (without a body) may reuse an action's name: it runs "
                    f"the action '{ident.name}' for one step; give this option a name of its own"
                )
            sink.error(f"duplicate definition of '{ident.name}'{where}", ident.span, hint)
            return False
        defined[ident.name] = ident.span
        kinds[ident.name] = what
        return True

    items = program.items
    singles: dict[str, ast.Node] = {}
    for item in items:
        if isinstance(item, (ast.DomainDecl, ast.HorizonDecl, ast.DiscountDecl, ast.AgentsDecl)):
            if item.kind in singles:
                sink.error(f"'{item.kind}' is declared twice", item.span)
            singles[item.kind] = item
    if "agents" not in singles:
        domain_decl = next((i for i in items if isinstance(i, ast.DomainDecl)), None)
        sink.error(
            "the domain declares no agents",
            domain_decl.span if domain_decl and domain_decl.span else program.span and _head(program.span),
            "add e.g. 'agents r1, r2;'",
        )
    for item in items:
        if isinstance(item, ast.DomainDecl):
            sym.domain = item.name.name
        elif isinstance(item, ast.HorizonDecl):
            sym.horizon = item.value
        elif isinstance(item, ast.DiscountDecl):
            sym.discount = item.value
        elif isinstance(item, ast.AgentsDecl):
            for ident in item.names:
                if len(sym.agents) == MAX_AGENTS:
                    sink.error(
                        f"the domain declares {len(item.names):,} agents; at most {MAX_AGENTS:,} are supported",
                        ident.span,
                        "joint actions and observations grow exponentially with the team",
                    )
                    break
                if define(ident, "agent"):
                    sym.agents.append(ident.name)
    sym.types[AGENTS] = TypeInfo(AGENTS, list(sym.agents), "enum")
    for i, a in enumerate(sym.agents):
        sym.values[a] = EnumVal(AGENTS, i)

    # constants and types first (later declarations may use them before their line)
    for item in items:
        if isinstance(item, ast.ConstDecl) and define(item.name, "constant"):
            sym.consts[item.name.name] = item
        elif isinstance(item, ast.TableDecl) and define(item.name, "table"):
            sym.tables[item.name.name] = item
        elif isinstance(item, ast.RelationDecl) and define(item.name, "relation"):
            sym.relations[item.name.name] = item
        elif isinstance(item, ast.DefineDecl) and define(item.name, "definition"):
            sym.defines[item.name.name] = item
    aliases: list[ast.TypeDecl] = []  # 'type A = B;' waits until B is declared (B may come later)
    for item in items:
        if isinstance(item, ast.TypeDecl) and define(item.name, "type"):
            if isinstance(item.type, ast.NamedType) and item.type.name not in sym.types:
                aliases.append(item)
                continue
            _declare_type_decl(sym, item, define)
    while aliases:
        waiting = {alias.name.name for alias in aliases}
        ready = [
            alias
            for alias in aliases
            if isinstance(alias.type, ast.NamedType) and alias.type.name not in waiting
        ]
        if not ready:  # every remaining alias names another one: a cycle
            for alias in aliases:
                sink.error(
                    f"type '{alias.name.name}' is defined in terms of itself", alias.type.span or alias.span
                )
                sym.broken.add(alias.name.name)
            break
        for alias in ready:
            _declare_type_decl(sym, alias, define)
        aliases = [alias for alias in aliases if all(alias is not r for r in ready)]
    for item in items:
        if isinstance(item, ast.SetDecl) and define(item.name, "set"):
            base = sym.types.get(item.of)
            if base is None and item.of in sym.broken:
                sym.broken.add(item.name.name)
                continue
            if base is None:
                of = sym.sets.get(item.of)
                sink.error(
                    f"'{item.of}' is a set, not a type"
                    if of
                    else f"unknown type '{item.of}' for set '{item.name.name}'",
                    word_span(sink, item.span, item.of, ":"),
                    f"a set is a subset of a type: write 'set {item.name.name} : {of.of} = {{...}};'"
                    if of
                    else sym.suggest(item.of, list(sym.types)),
                )
                sym.broken.add(item.name.name)
                continue
            members = []
            for m in item.members:
                if m.name not in base.values:
                    sink.error(
                        f"'{m.name}' is not a value of type '{item.of}'",
                        m.span,
                        sym.suggest(m.name, base.values),
                    )
                else:
                    members.append(base.values.index(m.name))
            sym.sets[item.name.name] = SetInfo(item.name.name, item.of, members)
    for table in sym.tables.values():
        _check_columns(sym, table)
    for relation in sym.relations.values():
        _check_columns(sym, relation)
    for definition in sym.defines.values():
        _check_define_params(sym, definition)
    for item in items:
        if isinstance(item, ast.StateDecl) and define(item.name, "state variable"):
            _declare_state(sym, item, define)
        elif isinstance(item, ast.ActionDecl) and define(item.name, "action"):
            sym.action_decls[item.name.name] = item
            _check_params(sym, item)
        elif isinstance(item, ast.RuleDecl) and define(item.name, "rule"):
            if _check_params(sym, item):  # an over-budget rule is not grounded at all
                sym.rules.append(item)
        elif isinstance(item, ast.ObserveDecl) and define(item.name, "observation"):
            sym.observes.append(item)
        elif isinstance(item, ast.RewardDecl) and define(item.name, "reward"):
            sym.rewards.append(item)
        elif isinstance(item, ast.TerminalDecl):
            sym.terminals.append(item)
        elif isinstance(item, ast.InitDecl):
            sym.inits.append(item)
        elif isinstance(item, ast.HeuristicDecl):
            sym.heuristics.append(item)
    for item in items:
        if isinstance(item, ast.OptionDecl):
            if item.name.name in sym.option_decls:
                define(item.name, "option")
            elif item.name.name in defined and not (item.primitive and item.name.name in sym.action_decls):
                define(item.name, "option")
                sym.broken_options.add(item.name.name)  # its uses would only repeat the error
            else:
                sym.option_decls[item.name.name] = item
                if not (item.primitive and item.name.name in sym.action_decls):
                    _check_params(sym, item)
    for item in items:
        if isinstance(item, (ast.ActionDecl, ast.ObserveDecl, ast.OptionDecl, ast.HeuristicDecl)):
            _check_agents(sym, item)
        if isinstance(item, ast.ObserveDecl) and any(o is item for o in sym.observes):
            _obs_type(sym, item, define)  # once, so its values are checked for duplicates
    _check_choices(sym, items)
    _ground(sym)
    _check_every_agent_acts(sym, items)
    return sym


MAX_AGENTS = 256
"""The largest team a domain may declare (issue 20's budgets)."""


def _check_every_agent_acts(sym: Symbols, items: list[ast.Decl]) -> None:
    """A policy picks an action at every step, so each agent needs at least one."""
    idle = [i for i, acts in enumerate(sym.actions) if not acts]
    if not idle or any(name in sym.broken for name in sym.action_decls):
        return
    idents = {
        ident.name: ident.span for item in items if isinstance(item, ast.AgentsDecl) for ident in item.names
    }
    hint = "declare one, e.g. 'action wait;' (an action without effects changes nothing)"
    if len(idle) == len(sym.agents):
        sym.sink.error("no agent has an action", idents.get(sym.agents[0]), hint)
        return
    for i in idle:
        sym.sink.error(
            f"agent {sym.agents[i]} has no action",
            idents.get(sym.agents[i]),
            "declare one for it, e.g. 'action wait;' (an action is available to every agent unless "
            "it says 'for ...')",
        )


def word_span(sink: DiagnosticSink, span: Span | None, word: str, after: str | None = None) -> Span | None:
    """The span of ``word`` inside ``span`` (after the first ``after``), for a caret under the very name."""
    if span is None:
        return None
    text = sink.sources.get(span.file)
    if text is None:
        return span
    region = text[span.start : span.end]
    offset = 0
    if after is not None:
        found = re.search(
            rf"(?<![A-Za-z0-9_]){re.escape(after)}(?![A-Za-z0-9_])"
            if after.isidentifier()
            else re.escape(after),
            region,
        )
        if found is None:
            return span
        offset = found.end()
    match = re.compile(rf"(?<![A-Za-z0-9_]){re.escape(word)}(?![A-Za-z0-9_])").search(region, offset)
    if match is None:
        return span
    start = span.start + match.start()
    line = text.count("\n", 0, start) + 1
    column = start - (text.rfind("\n", 0, start) + 1) + 1
    return Span(
        file=span.file,
        line=line,
        column=column,
        end_line=line,
        end_column=column + len(word),
        start=start,
        end=start + len(word),
    )


def _combinations(sym: Symbols, params: list[ast.Param]) -> int | None:
    """How many groundings ``params`` have (None when a parameter set is unknown)."""
    count = 1
    for p in params:
        found = sym.set_members(p.domain)
        if found is None:
            return None
        count *= len(found[1])
    return count


def _check_params(sym: Symbols, decl: ast.ActionDecl | ast.OptionDecl | ast.RuleDecl) -> bool:
    """Parameter domains must be declared types or sets, and the groundings few enough (issue
    20's budgets: each combination is lowered separately, so 97,336 of them took minutes).
    Rules' unknown sets are reported when they are lowered; a rule is only counted here."""
    if not isinstance(decl, ast.RuleDecl):
        for p in decl.params:
            if sym.set_members(p.domain) is None:
                sym.sink.error(
                    f"unknown set '{p.domain}' for parameter '{p.name.name}'",
                    word_span(sym.sink, p.span, p.domain, "in"),
                    sym.suggest(p.domain, [*sym.types, *sym.sets]),
                )
                sym.broken.add(decl.name.name)
                return False
    count = _combinations(sym, decl.params)
    if count is not None and count > MAX_GROUNDINGS:
        sizes = [f"{len(sym.set_members(p.domain)[1]):,}" for p in decl.params]  # type: ignore[index]
        product = f" ({' x '.join(sizes)})" if len(sizes) > 1 else ""
        sym.sink.error(
            f"{decl.kind} '{decl.name.name}' has {count:,} parameter combinations{product}; "
            f"at most {MAX_GROUNDINGS:,} are supported",
            decl.name.span,
            "every combination is a separate grounded "
            + ("rule" if isinstance(decl, ast.RuleDecl) else decl.kind)
            + ": use fewer parameters or smaller sets",
        )
        sym.broken.add(decl.name.name)
        return False
    return True


def _check_choices(sym: Symbols, items: list[ast.Decl]) -> None:
    """Budgets on the grounded actions and options of each agent and of the whole team,
    counted before anything is grounded; over a budget, nothing is grounded (the declarations
    are marked broken, so their uses stay quiet)."""
    idents = {
        ident.name: ident.span for item in items if isinstance(item, ast.AgentsDecl) for ident in item.names
    }
    decls: list[ast.ActionDecl | ast.OptionDecl] = [*sym.action_decls.values(), *sym.option_decls.values()]
    sizes = {id(d): 0 if d.name.name in sym.broken else (_combinations(sym, d.params) or 0) for d in decls}
    team = 0
    over = False
    heavy: dict[str, list[tuple[str, int]]] = {"actions": [], "options": []}
    for agent, name in enumerate(sym.agents):
        counts = {}
        for what, group in (("actions", sym.action_decls), ("options", sym.option_decls)):
            counts[what] = sum(sizes[id(d)] for d in group.values() if sym.agent_applies(agent, d.agents))
        if not sym.option_decls:
            counts["options"] = counts["actions"]  # the default options: the primitive actions
        for what, n in counts.items():
            if n > MAX_AGENT_CHOICES and (what == "actions" or sym.option_decls):
                heavy[what].append((name, n))
        before, team = team, team + counts["actions"] + counts["options"]
        if before <= MAX_TEAM_CHOICES < team and not heavy["actions"] and not heavy["options"]:
            sym.sink.error(
                f"the team has more than {MAX_TEAM_CHOICES:,} grounded actions and options in all "
                f"(counting each agent's); the limit is reached at agent {name}",
                idents.get(name),
                "each parameter combination of an action or option counts, once per agent it is for",
            )
            over = True
    for what, agents in heavy.items():
        if agents:
            name, n = agents[0]
            more = len(agents) - 1
            others = (
                ""
                if not more
                else f"; so does agent {agents[1][0]}"
                if more == 1
                else f"; so do {more:,} more agents"
            )
            sym.sink.error(
                f"agent {name} has {n:,} grounded {what}; at most {MAX_AGENT_CHOICES:,} are supported{others}",
                idents.get(name),
                f"each parameter combination of an {what[:-1]} counts: use fewer parameters or smaller sets",
            )
            over = True
    if over:
        sym.broken.update(sym.action_decls)
        sym.broken.update(sym.option_decls)


def _check_agents(
    sym: Symbols, decl: ast.ActionDecl | ast.ObserveDecl | ast.OptionDecl | ast.HeuristicDecl
) -> None:
    """Every name after 'for' is an agent or a set of agents."""
    for entry in decl.agents or []:
        if entry in sym.agents or entry == AGENTS:
            continue
        found = sym.set_members(entry)
        if found is not None and found[0] == AGENTS:
            continue
        what = "" if found is None else f" ('{entry}' is a set of {found[0]} values)"
        sym.sink.error(
            f"'{entry}' is not an agent or a set of agents{what}",
            word_span(sym.sink, decl.span, entry, "for"),
            sym.suggest(entry, [AGENTS, *sym.agents, *(n for n, st in sym.sets.items() if st.of == AGENTS)]),
        )
        if not isinstance(decl, ast.HeuristicDecl):
            sym.broken.add(decl.name.name)


def _declare_type_decl(sym: Symbols, item: ast.TypeDecl, define) -> None:  # type: ignore[no-untyped-def]
    info = _declare_type(sym, item.name.name, item.type, define, allow_named=True)
    if info is None:
        sym.broken.add(item.name.name)
    if isinstance(item.type, ast.NamedType) and info is not None:
        sym.types[item.name.name] = info


def _head(span: Span) -> Span:
    return Span(file=span.file, line=1, column=1, end_line=1, end_column=2, start=0, end=1)


def _declare_type(sym: Symbols, name: str, ref: ast.TypeRef, define, allow_named: bool) -> TypeInfo | None:  # type: ignore[no-untyped-def]
    if isinstance(ref, ast.EnumType):
        labels = []
        for v in ref.values:
            if define(v, "value"):
                labels.append(v.name)
        info = TypeInfo(name, labels, "enum")
        sym.types[name] = info
        for i, label in enumerate(labels):
            sym.values[label] = EnumVal(name, i)
        return info
    if isinstance(ref, ast.BoolType):
        info = sym.types[BOOL]
        if name != BOOL:
            sym.types[name] = info
        return info
    if isinstance(ref, ast.RangeType):
        lo, hi = _const_int(sym, ref.lo, set()), _const_int(sym, ref.hi, set())
        if lo is None or hi is None:
            bad = ref.lo if lo is None else ref.hi
            if not (isinstance(bad, ast.Name) and _cyclic(sym, bad.name, set())):  # a cycle is reported once
                sym.sink.error(
                    "range bounds must be whole numbers or integer constants", bad.span or ref.span
                )
            return None
        if hi < lo:
            sym.sink.error(f"empty range {lo}..{hi}", ref.span)
            return None
        if hi - lo + 1 > MAX_VALUES:
            sym.sink.error(
                f"the range {lo}..{hi} has {hi - lo + 1:,} values (at most {MAX_VALUES:,})", ref.span
            )
            return None
        info = TypeInfo(name, [str(v) for v in range(lo, hi + 1)], "range", lo)
        sym.types[name] = info
        return info
    assert isinstance(ref, ast.NamedType)
    found = sym.types.get(ref.name)
    if found is None and ref.name in sym.broken:
        return None
    if found is None:
        sym.sink.error(f"unknown type '{ref.name}'", ref.span, sym.suggest(ref.name, list(sym.types)))
    return found


def _cyclic(sym: Symbols, name: str, visiting: set[str]) -> bool:
    """Whether constant ``name`` is (or depends on) a constant defined in terms of itself."""
    if name in visiting:
        return True
    decl = sym.consts.get(name)
    if decl is None:
        return False
    for node in _names_in(decl.value):
        if _cyclic(sym, node, visiting | {name}):
            return True
    return False


def _names_in(expr: ast.Expr) -> list[str]:
    if isinstance(expr, ast.Name):
        return [expr.name]
    if isinstance(expr, ast.Unary):
        return _names_in(expr.operand)
    if isinstance(expr, ast.Binary):
        return _names_in(expr.left) + _names_in(expr.right)
    return []


def _const_int(sym: Symbols, expr: ast.Expr, visiting: set[str]) -> int | None:
    """An integer known from the declarations alone (range bounds); None if it is not one."""
    if isinstance(expr, ast.Num) and isinstance(expr.value, int):
        return expr.value
    if isinstance(expr, ast.Name) and expr.name in sym.consts:
        if expr.name in visiting:  # a cycle; lowering the constant reports it
            return None
        return _const_int(sym, sym.consts[expr.name].value, visiting | {expr.name})
    if isinstance(expr, ast.Unary) and expr.op == "-":
        inner = _const_int(sym, expr.operand, visiting)
        return None if inner is None else -inner
    if isinstance(expr, ast.Binary) and expr.op in ("+", "-", "*"):
        a, b = _const_int(sym, expr.left, visiting), _const_int(sym, expr.right, visiting)
        if a is None or b is None:
            return None
        value = a + b if expr.op == "+" else a - b if expr.op == "-" else a * b
        return value if abs(value) <= 10**15 else None
    return None


def _declare_state(sym: Symbols, item: ast.StateDecl, define) -> None:  # type: ignore[no-untyped-def]
    name = item.name.name
    if isinstance(item.type, ast.NamedType):
        info = _declare_type(sym, name, item.type, define, allow_named=True)
    else:
        info = _declare_type(sym, f"{name}", item.type, define, allow_named=False)
    if info is None:
        sym.broken.add(name)
        return
    axes: list[list[tuple[int, str]]] = []
    for index_set in item.indices:
        found = sym.set_members(index_set)
        if found is None:
            sym.sink.error(
                f"unknown set '{index_set}' indexing '{name}'",
                word_span(sym.sink, item.span, index_set, "["),
                sym.suggest(index_set, [*sym.types, *sym.sets]),
            )
            sym.broken.add(name)
            return
        tname, members = found
        labels = sym.types[tname].values
        axes.append([(m, labels[m]) for m in members])
    size = math.prod(len(axis) for axis in axes)
    if size > MAX_MEMBERS:
        sym.sink.error(f"'{name}' has {size:,} members (at most {MAX_MEMBERS:,})", item.name.span)
        sym.broken.add(name)
        return
    family = Family(name, list(item.indices), info, {}, item.name.span or item.span)
    for combo in itertools.product(*axes):
        key = tuple(m for m, _ in combo)
        label = name if not combo else f"{name}[{', '.join(lbl for _, lbl in combo)}]"
        family.vars[key] = len(sym.variables)
        sym.variables.append(FlatVar(label, name, info))
    sym.families[name] = family


def _ground(sym: Symbols) -> None:
    """Ground actions and options per agent; the default options are the primitive actions."""
    for agent in range(len(sym.agents)):
        acts: list[Grounded] = []
        for decl in sym.action_decls.values():
            if sym.agent_applies(agent, decl.agents):
                acts.extend(_ground_decl(sym, decl))
        sym.actions.append(acts)
        opts: list[Grounded] = []
        for odecl in sym.option_decls.values():
            if sym.agent_applies(agent, odecl.agents):
                opts.extend(_ground_decl(sym, odecl))
        if not opts:
            opts = [Grounded(g.label, g.decl, g.binding) for g in acts]
        sym.options.append(opts)
        obs: list[ObsVar] = []
        for odecl2 in sym.observes:
            if sym.agent_applies(agent, odecl2.agents):
                tinfo = _obs_type(sym, odecl2)
                if tinfo is not None:
                    obs.append(ObsVar(odecl2.name.name, tinfo, odecl2))
        sym.obs_vars.append(obs)


def _obs_type(sym: Symbols, decl: ast.ObserveDecl, define=None) -> TypeInfo | None:  # type: ignore[no-untyped-def]
    key = f"observe {decl.name.name}"
    if key in sym.types:
        return sym.types[key]
    if decl.name.name in sym.broken:
        return None
    info = _declare_type(
        sym,
        decl.name.name if not isinstance(decl.type, ast.NamedType) else key,
        decl.type,
        define or (lambda ident, what: True),
        allow_named=True,
    )
    if info is not None:
        sym.types[key] = info
    else:
        sym.broken.add(decl.name.name)
    return info


def _ground_decl(sym: Symbols, decl: ast.ActionDecl | ast.OptionDecl) -> list[Grounded]:
    if decl.name.name in sym.broken:
        return []
    axes = []
    for p in decl.params:
        found = sym.set_members(p.domain)
        if found is None:
            return []
        tname, members = found
        axes.append([(p.name.name, EnumVal(tname, m), sym.types[tname].values[m]) for m in members])
    out = []
    for combo in itertools.product(*axes):
        label = decl.name.name if not combo else f"{decl.name.name}({', '.join(c[2] for c in combo)})"
        out.append(Grounded(label, decl, {c[0]: c[1] for c in combo}))
    return out


# ---- constant tables, relations and definitions (issue 21) ---------------------------------


BUILTIN_FUNCTIONS = ("does", "after", "at_start", "min", "max")


def _not_builtin(sym: Symbols, decl: ast.TableDecl | ast.RelationDecl | ast.DefineDecl, what: str) -> bool:
    """A table, relation or definition named like a builtin function could never be used."""
    if decl.name.name not in BUILTIN_FUNCTIONS:
        return True
    sym.sink.error(f"'{decl.name.name}' is a builtin function; a {what} needs another name", decl.name.span)
    sym.broken.add(decl.name.name)
    return False


def _check_columns(sym: Symbols, decl: ast.TableDecl | ast.RelationDecl) -> None:
    """The columns of a table or relation are declared types or sets (and a table's values of a
    declared type)."""
    what = "table" if isinstance(decl, ast.TableDecl) else "relation"
    if not _not_builtin(sym, decl, what):
        return
    after = decl.name.name
    for k, column in enumerate(decl.columns):
        if sym.set_members(column) is None:
            if column not in sym.broken:
                sym.sink.error(
                    f"unknown type '{column}' for column {k + 1} of {what} '{decl.name.name}'",
                    word_span(sym.sink, decl.span, column, after),
                    sym.suggest(column, [*sym.types, *sym.sets]),
                )
            sym.broken.add(decl.name.name)
            return
        after = column
    if isinstance(decl, ast.RelationDecl) and decl.symmetric:
        if len(decl.columns) != 2 or decl.columns[0] != decl.columns[1]:
            shown = ", ".join(decl.columns)
            sym.sink.error(
                f"a symmetric relation has two columns of one type, not ({shown})",
                decl.name.span,
                "symmetric: (a, b) holds whenever (b, a) does, so both columns must take the same values",
            )
            sym.broken.add(decl.name.name)
    if isinstance(decl, ast.TableDecl) and isinstance(decl.type, ast.EnumType):
        sym.sink.error(
            f"the values of table '{decl.name.name}' must be of a declared type",
            decl.type.span,
            "declare the type first: 'type NAME = {...};'",
        )
        sym.broken.add(decl.name.name)
    elif isinstance(decl, ast.TableDecl) and decl.type is not None:
        info = _declare_type(sym, f"table {decl.name.name}", decl.type, None, allow_named=True)
        if info is None:
            sym.broken.add(decl.name.name)
        else:
            sym.table_types[decl.name.name] = info


def _check_define_params(sym: Symbols, decl: ast.DefineDecl) -> None:
    """The parameter sets of a definition are declared types or sets, their names distinct."""
    _not_builtin(sym, decl, "definition")
    seen: set[str] = set()
    for p in decl.params:
        if p.name.name in seen:
            sym.sink.error(f"'{decl.name.name}' has two parameters named '{p.name.name}'", p.name.span)
            sym.broken.add(decl.name.name)
        seen.add(p.name.name)
        if sym.set_members(p.domain) is None:
            if p.domain not in sym.broken:
                sym.sink.error(
                    f"unknown set '{p.domain}' for parameter '{p.name.name}'",
                    word_span(sym.sink, p.span, p.domain, "in"),
                    sym.suggest(p.domain, [*sym.types, *sym.sets]),
                )
            sym.broken.add(decl.name.name)
