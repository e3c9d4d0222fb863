"""lower: checked AST + :class:`Symbols` -> :class:`CompiledModel` (names resolved, typed).

This is the expression pass of the checker too: it resolves every name (undefined names get a
"did you mean"), types every expression, folds constants, unrolls quantifiers, grounds
parameters and reports all problems to the sink instead of stopping at the first one.
Invariants of its output: IR nodes reference only existing variables, agents, actions and
options; write targets are concrete variables; constant distributions sum to 1.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from . import ast, bounds, model
from .errors import DiagnosticSink, Note
from .format import format_expr
from .instances import SET_FILE
from .ir import evaluate, is_const
from .load import Loaded
from .span import Span
from .symbols import AGENTS, BOOL, EnumVal, Grounded, Static, Symbols, TypeInfo, declare, word_span
from .validate import MAX_CONST, _number

ANY = "?"  # the type of an expression that already produced an error
PROB_TOL = 1e-9
TOO_LARGE_HINT = f"numbers in a model go up to 2^53 ({MAX_CONST:,}) in magnitude"
OVERFLOW_HINT = (
    "arithmetic on whole numbers is exact (int64) and must stay within 2^53 for every value of the "
    "variables it reads; compute in floats instead (a float first: '1.0 * x * y'), or keep the operands smaller"
)
CHAIN_LIMIT = 64
MAX_TABLE = 1_000_000  # rows of one table built at compile time (joint init, option tables)  # longer if-chains and folds are built as balanced trees (recursion depth)


@dataclass(frozen=True)
class Bound:
    """A parameter of a definition, bound to the (lowered) argument of its use."""

    ir: Any
    type: str


@dataclass(frozen=True)
class Ctx:
    where: Literal["pre", "next", "obs", "const"]
    agent: int | None = None
    bindings: dict[str, Static | Bound] = field(default_factory=dict)
    actions: bool = False  # does() / match allowed
    heuristic: bool = False  # after() / at_start() allowed

    def bind(self, name: str, value: Static | Bound) -> Ctx:
        return replace(self, bindings={**self.bindings, name: value})


@dataclass(frozen=True)
class Column:
    """A column of a table or relation: the type or set named, its type and member indices."""

    name: str
    info: TypeInfo
    members: list[int]


@dataclass
class RelationInfo:
    columns: list[Column]
    tuples: list[tuple[int, ...]]  # value indices, in declaration order (mirrors after their tuple)


@dataclass
class TableInfo:
    columns: list[Column]
    type: str  # of the values ("num" for an untyped table)
    rows: list[tuple[list[int | None], Any]]  # key (value indices, None = any) -> constant value IR
    default: Any | None  # the 'else' value


WILD = -1  # a '_' in a key of a table or relation


@dataclass
class SourceMap:
    """Spans of compiled parts, for the checks that run on the compiled tables."""

    options: dict[tuple[int, int], Span | None] = field(default_factory=dict)  # the option's name
    heuristics: dict[int, Span | None] = field(default_factory=dict)
    heuristic_cases: dict[int, list[Span | None]] = field(default_factory=dict)
    heuristic_picks: dict[int, np.ndarray] = field(default_factory=dict)  # [node, obs] -> case index or -1
    broken: set[tuple[int, int]] = field(default_factory=set)  # options whose lowering reported errors
    broken_heuristics: set[int] = field(default_factory=set)  # agents whose heuristic reported errors
    # the declaration of each effect source, by the engine's label ("r1:move(depot1)", "rule push(r1)")
    effects: dict[str, Span | None] = field(default_factory=dict)


def vtype(info: TypeInfo) -> str:
    return "num" if info.kind == "range" else info.name


class GroundingIndex:
    """One agent's grounded actions (or options) by label, by name, and by the values of the
    parameters a pattern gives (one index per name and set of given positions, built on first
    use): a lookup costs what it finds, not a scan of all groundings (up to
    ``symbols.MAX_AGENT_CHOICES`` of them, looked up once per grounding that uses them)."""

    def __init__(self, candidates: list[Grounded]) -> None:
        self.candidates = candidates
        self.labels: dict[str, int] = {}
        self.named: dict[str, list[int]] = {}
        for i, g in enumerate(candidates):
            self.labels.setdefault(g.label, i)
            self.named.setdefault(g.decl.name.name, []).append(i)
        self._by_values: dict[tuple[str, tuple[int, ...]], dict[tuple[int, ...], list[int]]] = {}

    def matching(self, name: str, params: list[str], wanted: list[int | None]) -> list[int]:
        """The groundings of ``name`` (in order) whose parameter ``params[k]`` has the value
        index ``wanted[k]`` (None: any value)."""
        given = tuple(k for k, w in enumerate(wanted) if w is not None)
        if not given:
            return list(self.named.get(name, []))
        by_values = self._by_values.get((name, given))
        if by_values is None:
            by_values = self._by_values[(name, given)] = {}
            for i in self.named.get(name, []):
                binding = self.candidates[i].binding
                by_values.setdefault(tuple(binding[params[k]].index for k in given), []).append(i)
        return list(by_values.get(tuple(wanted[k] for k in given), []))  # type: ignore[misc]


def compile_program(loaded: Loaded) -> model.CompiledModel:
    """Compile a loaded program; raises MacdecError with every diagnostic found."""
    sink = DiagnosticSink(dict(loaded.sources))
    result = lower_program(loaded, sink)
    sink.raise_if_errors()
    assert result is not None
    return result[0]


def lower_program(loaded: Loaded, sink: DiagnosticSink) -> tuple[model.CompiledModel, SourceMap] | None:
    try:
        sym = declare(loaded.program, sink)
        if sink.errors and not sym.agents:
            return None
        lowerer = Lowerer(sym, sink)
        compiled = lowerer.run(loaded)
        return compiled, lowerer.source_map
    except RecursionError:
        sink.error(TOO_DEEP, None, "split it into constants or several declarations")
        return None
    finally:
        _dedupe(sink)


TOO_DEEP = "an expression is nested too deeply for the compiler"


def _dedupe(sink: DiagnosticSink) -> None:
    """Drop repeated diagnostics (one declaration is checked once per agent it applies to)."""
    seen: set[tuple[str, Span | None, str | None, str]] = set()
    kept = []
    for d in sink.items:
        key = (d.message, d.span, d.hint, d.severity)
        if key not in seen:
            seen.add(key)
            kept.append(d)
    sink.items[:] = kept


class Lowerer:
    def __init__(self, sym: Symbols, sink: DiagnosticSink) -> None:
        self.sym = sym
        self.sink = sink
        self.source_map = SourceMap()
        self._const_cache: dict[str, tuple[Any, str]] = {}
        self._const_stack: list[str] = []
        self._reported: set[tuple[str, Span | None, str | None, tuple[Note, ...]]] = set()
        self.attempts = 0  # errors found, counting the repeats that error() leaves out
        self._obs_too_large: set[int] = set()
        self._expansions: list[
            tuple[Span | None, ast.DefineDecl]
        ] = []  # uses being expanded, outermost first
        self._cyclic: set[str] = set()  # definitions that use themselves (reported)
        self._relations: dict[str, RelationInfo | None] = {}
        self._tables: dict[str, TableInfo | None] = {}
        self._groundings: dict[int, GroundingIndex] = {}  # by id() of an agent's list of groundings
        self._bounds = bounds.Bounds(self.leaf_interval)
        self._overflows: set[tuple[Span | None, tuple[Span | None, ...]]] = set()  # places reported

    def error(
        self, message: str, span: Span | None, hint: str | None = None, notes: tuple[Note, ...] = ()
    ) -> None:
        """Report once: a declaration shared by several agents or parameter values is lowered
        once per grounding, but its mistake is one mistake.

        A mistake inside the expansion of a definition is reported at the use (the outermost
        one, in the user's declaration), with a note at each definition on the way down."""
        self.attempts += 1
        if self._expansions:
            chain = self._expansions
            inner = [use for use, _ in chain[1:]] + [span]
            notes = (
                tuple(
                    Note(f"in the definition of '{decl.name.name}'", at)
                    for (_, decl), at in zip(chain, inner, strict=True)
                )
                + notes
            )
            message = f"{message} (in the expansion of '{chain[0][1].name.name}')"
            span = chain[0][0]
        key = (message, span, hint, notes)
        if key in self._reported:
            return
        self._reported.add(key)
        self.sink.error(message, span, hint, notes)

    def warning(self, message: str, span: Span | None, hint: str | None = None) -> None:
        key = ("warning: " + message, span, hint, ())
        if key not in self._reported:
            self._reported.add(key)
            self.sink.warning(message, span, hint)

    def leaf_interval(self, ir: list[Any]) -> bounds.Interval:
        """The values a state variable (``s``, ``n``, ``g``) or an observation variable (``o``,
        of any agent: the largest) holds, as stored (indices from 0)."""
        sym = self.sym
        op = ir[0]
        if op in ("s", "n") and isinstance(ir[1], int) and 0 <= ir[1] < len(sym.variables):
            return 0, len(sym.variables[ir[1]].type.values) - 1, True
        if op == "g" and isinstance(ir[1], list) and ir[1]:
            return 0, max(len(sym.variables[v].type.values) for v in ir[1]) - 1, True
        if op == "o":
            sizes = [len(obs[ir[1]].type.values) for obs in sym.obs_vars if ir[1] < len(obs)]
            return 0, max(sizes, default=1) - 1, True
        return bounds.UNKNOWN

    def bounded(self, ir: Any, span: Span | None) -> bool:
        """Whether every integer sub-expression of ``ir`` (just built for the expression at
        ``span``; its operands were checked when they were built) stays within 2^53 for every
        value of the variables it reads (:mod:`macdec_dsl.bounds`); if not, it is reported once
        per place (not once per grounding: the bound may differ with the parameters)."""
        found = self._bounds.first_too_large(ir)
        if found is None:
            return True
        key = (span, tuple(use for use, _ in self._expansions))
        if key in self._overflows:
            self.attempts += 1
            return False
        self._overflows.add(key)
        self.error(
            f"this integer expression {bounds.reach(found[1])}, more than 2^53 ({MAX_CONST:,})",
            span,
            OVERFLOW_HINT,
        )
        return False

    def text_of(self, span: Span | None) -> str | None:
        """The source text of a one-line span (for messages that quote the user's code)."""
        if span is None or span.line != span.end_line:
            return None
        source = self.sink.sources.get(span.file)
        return None if source is None else source[span.start : span.end]

    # ================================================================== program
    def run(self, loaded: Loaded) -> model.CompiledModel:
        sym = self.sym
        for name, decl in sym.consts.items():  # every constant is checked, used or not
            self.const_value(name, decl.name.span)
        for name in sym.relations:  # and every relation and table
            self.relation(name)
        for name in sym.tables:
            self.table(name)
        self.check_define_cycles()
        horizon = self.static_number(sym.horizon, "horizon", default=1)
        if not (isinstance(horizon, int) and not isinstance(horizon, bool)) or horizon < 1:
            self.error(
                f"the horizon must be a positive whole number of primitive steps, not {horizon:g}",
                sym.horizon.span if sym.horizon else None,
            )
            horizon = 1
        elif horizon > model.MAX_HORIZON:
            self.error(
                f"the horizon {horizon:,} is over the limit of {model.MAX_HORIZON:,} primitive steps "
                "(every step is simulated and planned)",
                sym.horizon.span if sym.horizon else None,
            )
            horizon = 1
        discount = float(self.static_number(sym.discount, "discount", default=1.0))
        if not 0.0 < discount <= 1.0:
            self.error(
                f"the discount must lie in (0, 1], not {discount}",
                sym.discount.span if sym.discount else None,
            )
        variables = [
            model.Variable(
                name=v.name,
                family=v.family,
                values=v.type.values,
                offset=v.type.lo,
                kind=v.type.kind,  # type: ignore[arg-type]
            )
            for v in sym.variables
        ]
        agents = []
        for i, name in enumerate(sym.agents):
            obs = [model.ObsVariable(name=o.name, values=o.type.values) for o in sym.obs_vars[i]]
            agents.append(
                model.Agent(
                    name=name, actions=[g.label for g in sym.actions[i]], observations=obs, options=[]
                )
            )
        action_effects = []
        for i in range(len(sym.agents)):
            for a, g in enumerate(sym.actions[i]):
                ctx = Ctx("pre", agent=i, bindings={**g.binding}, actions=True)
                effects = self.lower_effects(g.decl.effects, ctx)  # type: ignore[union-attr]
                if effects:
                    action_effects.append(model.ActionEffects(agent=i, action=a, effects=effects))
                    self.source_map.effects[model.action_label(sym.agents[i], g.label)] = g.decl.name.span
        rules = []
        for rule in sym.rules:
            for binding, label in self.ground_params(rule.name.name, rule.params):
                ctx = Ctx("pre", bindings={**binding}, actions=True)
                rules.append(model.RuleEffects(name=label, effects=self.lower_effects(rule.effects, ctx)))
                self.source_map.effects[model.rule_label(label)] = rule.name.span
        observations = self.lower_observations()
        rewards = []
        for r in sym.rewards:
            ctx = Ctx("pre", actions=True)
            value = self.expect(r.value, ctx, "num", "a reward")
            if r.when is not None:
                value = fold(
                    ["if", self.expect(r.when, ctx, BOOL, "the test after 'when'"), value, ["c", 0.0]]
                )
            rewards.append(model.RewardTerm(name=r.name.name, value=value))
        terminal = self.lower_terminal()
        init = self.lower_init()
        source = loaded.sources.get(loaded.program.file, "")
        # the hash names included files relative to the main file and the main file not at all,
        # so it depends neither on where the checkout lives nor on the main file's name (a
        # byte-identical copy is the same model; generated controllers and policies record it)
        digest = hashlib.sha256()
        base = os.path.dirname(loaded.program.file)

        def rel(fname: str) -> str:
            if fname == loaded.program.file:
                return ""
            return os.path.relpath(fname, base or ".").replace(os.sep, "/")

        for fname in sorted(loaded.sources, key=rel):
            if fname.startswith(SET_FILE):  # a --set value: the model records it in ``parameters``
                continue
            digest.update(rel(fname).encode() + b"\0" + loaded.sources[fname].encode() + b"\0")
        compiled = model.CompiledModel(
            name=sym.domain,
            source=loaded.program.file,
            source_hash=digest.hexdigest(),
            horizon=int(horizon),
            discount=discount,
            variables=variables,
            agents=agents,
            init=init,
            action_effects=action_effects,
            rules=rules,
            observations=observations,
            rewards=rewards,
            terminal_state=terminal,
            parameters=dict(loaded.parameters),
        )
        del source
        if terminal is not None:
            make_absorbing(compiled, terminal.cond)
        for i, agent in enumerate(compiled.agents):
            agent.options = self.lower_options(i, agent)
        for i, agent in enumerate(compiled.agents):
            agent.heuristic = self.lower_heuristic(i, agent)
        return compiled

    def static_number(self, expr: ast.Expr | None, what: str, default: float) -> float | int:
        if expr is None:
            return default
        ir, t = self.lower_expr(expr, Ctx("const"))
        if t == ANY:
            return default
        if t != "num" or not is_const(ir):
            self.error(f"the {what} must be a constant number", expr.span)
            return default
        value = ir[1]
        return int(value) if isinstance(value, (int, np.integer)) else float(value)

    def ground_params(self, name: str, params: list[ast.Param]) -> list[tuple[dict[str, Static], str]]:
        axes = []
        for p in params:
            found = self.sym.set_members(p.domain)
            if found is None:
                self.error(
                    f"unknown set '{p.domain}' for parameter '{p.name.name}'",
                    word_span(self.sink, p.span, p.domain, "in"),
                    self.sym.suggest(p.domain, [*self.sym.types, *self.sym.sets]),
                )
                return []
            tname, members = found
            axes.append([(p.name.name, EnumVal(tname, m), self.sym.types[tname].values[m]) for m in members])
        out: list[tuple[dict[str, Static], str]] = []
        for combo in itertools.product(*axes):
            label = name if not combo else f"{name}({', '.join(c[2] for c in combo)})"
            out.append(({c[0]: c[1] for c in combo}, label))
        return out

    # ================================================================== expressions
    def expect(self, expr: ast.Expr, ctx: Ctx, want: str, what: str) -> Any:
        ir, t = self.lower_expr(expr, ctx)
        if t == ANY:  # already reported; a placeholder of the wanted type keeps folding sound
            return ["c", False] if want == BOOL else ["c", 0]
        if want == "num" and t == BOOL:
            return fold(["int", ir])
        if t != want:
            text = self.text_of(expr.span)
            hint = None
            if (
                want == BOOL
                and t == "num"
                and text is not None
                and len(text) <= 40
                and not isinstance(expr, ast.Num)
            ):
                hint = f"compare the number with something, e.g. '{text} > 0'"
            self.error(
                f"{what} must be {describe(want)}, but this is {describe(t)}",
                expr.span,
                hint,
                self.defined_as(expr, t),
            )
        return ir

    def defined_as(self, expr: ast.Expr, t: str) -> tuple[Note, ...]:
        """A note at the definition that ``expr`` uses, if it is one (for a wrong type at a use)."""
        name = expr.name if isinstance(expr, (ast.Name, ast.Call)) else None
        decl = self.sym.defines.get(name) if name is not None else None
        if decl is None or (isinstance(expr, ast.Name) and name in self.sym.families):
            return ()
        return (Note(f"'{decl.name.name}' is defined here, as {describe(t)}", decl.value.span),)

    def lower_expr(self, e: ast.Expr, ctx: Ctx) -> tuple[Any, str]:
        method = getattr(self, f"_x_{e.kind}")
        return method(e, ctx)  # type: ignore[no-any-return,unused-ignore]

    def _x_num(self, e: ast.Num, ctx: Ctx) -> tuple[Any, str]:
        """A number literal: at most ``validate.MAX_CONST`` (2^53) in magnitude, the largest
        number a model file holds (a constant expression folded to a larger one is reported by
        ``check.constants``)."""
        if _number(e.value) is None:
            text = self.text_of(e.span) or f"{e.value:g}"
            self.error(
                f"the number {model.shown(text)} is too large for a compiled model", e.span, TOO_LARGE_HINT
            )
            return ["c", 0], ANY
        return ["c", e.value], "num"

    def _x_bool(self, e: ast.Bool, ctx: Ctx) -> tuple[Any, str]:
        return ["c", e.value], BOOL

    def _x_self(self, e: ast.SelfRef, ctx: Ctx) -> tuple[Any, str]:
        if ctx.agent is None:
            self.error(
                "'self' is only meaningful inside a per-agent declaration (action, observe, option, heuristic)",
                e.span,
                "name the agent (e.g. r1), or quantify over agents: exists(a in agents: ...)",
            )
            return ["c", 0], ANY
        return ["c", ctx.agent], AGENTS

    def static_ir(self, value: Static) -> tuple[Any, str]:
        if isinstance(value, EnumVal):
            info = self.sym.types[value.type]
            if info.kind == "range":
                return ["c", value.index + info.lo], "num"
            return ["c", value.index], vtype(info)
        if isinstance(value, bool):
            return ["c", value], BOOL
        return ["c", value], "num"

    def _x_name(self, e: ast.Name, ctx: Ctx) -> tuple[Any, str]:
        name = e.name
        sym = self.sym
        if name in ctx.bindings:
            bound = ctx.bindings[name]
            if isinstance(bound, Bound):
                return bound.ir, bound.type
            return self.static_ir(bound)
        if name == "_":
            self.error("'_' (any) can only be used in an action or option pattern", e.span)
            return ["c", 0], ANY
        if name in sym.consts:
            return self.const_value(name, e.span)
        if ctx.where == "obs" and ctx.agent is not None:
            for k, ov in enumerate(sym.obs_vars[ctx.agent]):
                if ov.name == name:
                    ir: Any = ["o", k]
                    if ov.type.kind == "range":
                        ir = fold(["+", ir, ["c", ov.type.lo]])
                        if not self.bounded(ir, e.span):
                            return ["c", 0], ANY
                    return ir, vtype(ov.type)
        if name in sym.families:
            fam = sym.families[name]
            if fam.index_sets:
                self.error(f"'{name}' is indexed by {', '.join(fam.index_sets)}: write {name}[...]", e.span)
                return ["c", 0], ANY
            return self.var_ref(fam.vars[()], fam.type, ctx, e.span)
        if name in sym.values:
            return self.static_ir(sym.values[name])
        if name in sym.defines:
            return self.expand(sym.defines[name], [], e, ctx)
        if name in sym.relations or name in sym.tables:
            found = sym.relations.get(name) or sym.tables[name]
            self.error(
                f"'{name}' is a {'relation' if name in sym.relations else 'table'} of "
                f"{plural(len(found.columns), 'column')}: write {name}({', '.join(found.columns)})",
                e.span,
            )
            return ["c", 0], ANY
        if any(o.name == name for obs in sym.obs_vars for o in obs):
            if ctx.where == "obs":
                self.error(f"'{name}' is not an observation of agent {sym.agents[ctx.agent or 0]}", e.span)
            else:
                self.error(
                    f"'{name}' is an observation; here only state variables are in scope",
                    e.span,
                    "observations are used in options and heuristics",
                )
            return ["c", 0], ANY
        if name in sym.action_decls or name in sym.option_decls:
            self.error(
                f"'{name}' is an action or option, not a value",
                e.span,
                "test what an agent does with does(agent, action)",
            )
            return ["c", 0], ANY
        if name in sym.broken:  # its declaration was reported
            self.attempts += 1
            return ["c", 0], ANY
        self.error(f"undefined name '{name}'", e.span, self.sym.suggest(name, self.names_in_scope(ctx)))
        return ["c", 0], ANY

    def names_in_scope(self, ctx: Ctx) -> list[str]:
        sym = self.sym
        names = [
            *ctx.bindings,
            *sym.consts,
            *sym.values,
            *(n for n, d in sym.defines.items() if not d.params),
        ]
        if ctx.agent is not None:
            names.append("self")
        if ctx.where in ("pre", "next"):
            names += list(sym.families)
        if ctx.where == "obs" and ctx.agent is not None:
            names += [o.name for o in sym.obs_vars[ctx.agent]]
        return names

    def const_value(self, name: str, span: Span | None) -> tuple[Any, str]:
        if name in self._const_cache:
            return self._const_cache[name]
        if name in self._const_stack:
            cycle = self._const_stack[self._const_stack.index(name) :]
            if len(cycle) == 1:
                self.error(f"constant '{name}' is defined in terms of itself", span)
            else:
                names = ", ".join(f"'{c}'" for c in cycle[:-1]) + f" and '{cycle[-1]}'"
                self.error(f"constants {names} are defined in terms of each other", span)
            return ["c", 0], ANY
        self._const_stack.append(name)
        decl = self.sym.consts[name]
        ir, t = self.lower_expr(decl.value, Ctx("const"))
        self._const_stack.pop()
        if t != ANY and not is_const(ir):
            self.error(f"constant '{name}' must have a value known before the run", decl.value.span)
            t = ANY
        self._const_cache[name] = (ir, t)
        return ir, t

    def var_ref(self, var: int, info: TypeInfo, ctx: Ctx, span: Span | None) -> tuple[Any, str]:
        if ctx.where in ("obs", "const"):
            label = self.sym.variables[var].family
            if ctx.where == "obs":
                where = "a heuristic" if ctx.heuristic else "an option"
                self.error(
                    f"state variable '{label}' cannot be used in {where}: a robot does not know the state",
                    span,
                    "options and heuristics see only the agent's own observation variables "
                    "(declared with 'observe')",
                )
            else:
                self.error(
                    f"state variable '{label}' cannot be used here: this value must be known before the run",
                    span,
                )
            return ["c", 0], ANY
        ir: Any = ["s" if ctx.where == "pre" else "n", var]
        if info.kind == "range":
            ir = fold(["+", ir, ["c", info.lo]])
            if not self.bounded(ir, span):
                return ["c", 0], ANY
        return ir, vtype(info)

    def _x_index(self, e: ast.Index, ctx: Ctx) -> tuple[Any, str]:
        fam = self.sym.families.get(e.name)
        if fam is None and e.name in {**self.sym.relations, **self.sym.tables, **self.sym.defines}:
            self.error(
                f"'{e.name}' is not a state variable: write {e.name}(...), with parentheses",
                word_span(self.sink, e.span, e.name),
            )
            return ["c", 0], ANY
        if fam is None:
            if e.name not in self.sym.broken:
                self.error(
                    f"undefined state variable '{e.name}'",
                    word_span(self.sink, e.span, e.name),
                    self.sym.suggest(e.name, list(self.sym.families)),
                )
            self.attempts += 1
            return ["c", 0], ANY
        if len(e.args) != len(fam.index_sets):
            if not fam.index_sets:
                self.error(f"'{e.name}' is not indexed: write just '{e.name}'", e.span)
            else:
                self.error(
                    f"'{e.name}' takes {plural(len(fam.index_sets), 'index', 'indexes')} "
                    f"({', '.join(fam.index_sets)}), not {len(e.args)}",
                    e.span,
                )
            return ["c", 0], ANY
        choices: list[list[tuple[int, Any]]] = []  # per axis: (member, condition IR)
        for arg, index_set in zip(e.args, fam.index_sets, strict=True):
            tname, members = self.sym.set_members(index_set) or (AGENTS, [])
            want = vtype(self.sym.types[tname])
            if tname == AGENTS and self.not_an_agent(arg, ctx):
                return ["c", 0], ANY
            ir, t = self.lower_expr(arg, ctx)
            if t == ANY:
                return ["c", 0], ANY
            if t != want:
                self.error(
                    f"'{e.name}' is indexed by {index_set}, so this index must be {describe(want)}, "
                    f"but it is {describe(t)}",
                    arg.span,
                )
                return ["c", 0], ANY
            if is_const(ir):
                info = self.sym.types[tname]
                value = whole(ir[1])
                raw = None if value is None else value - info.lo
                if raw is None or raw not in members:
                    shown = info.values[raw] if raw is not None and 0 <= raw < len(info.values) else ir[1]
                    self.error(f"'{shown}' is not in {index_set}, the index set of '{e.name}'", arg.span)
                    return ["c", 0], ANY
                choices.append([(raw, ["c", True])])
            else:
                lo = self.sym.types[tname].lo
                choices.append([(m, ["==", ir, ["c", m + lo]]) for m in members])
        combos = list(itertools.product(*choices))
        if not combos:  # an index set without members (already reported)
            return ["c", 0], ANY
        if len(combos) == 1:
            key = tuple(m for m, _ in combos[0])
            return self.var_ref(fam.vars[key], fam.type, ctx, e.span)
        result: Any = None
        out_t = vtype(fam.type)
        if len(combos) > CHAIN_LIMIT:
            arms = []
            for combo in combos:
                ref, out_t = self.var_ref(fam.vars[tuple(m for m, _ in combo)], fam.type, ctx, e.span)
                if out_t == ANY:
                    return ref, ANY
                arms.append((fold_all("and", [c for _, c in combo]), ref))
            return first_true(arms), out_t
        for combo in reversed(combos):
            key = tuple(m for m, _ in combo)
            ref, out_t = self.var_ref(fam.vars[key], fam.type, ctx, e.span)
            if out_t == ANY:
                return ref, ANY
            if result is None:
                result = ref
            else:
                cond = fold_all("and", [c for _, c in combo])
                result = fold(["if", cond, ref, result])
        return result, out_t

    def _x_call(self, e: ast.Call, ctx: Ctx) -> tuple[Any, str]:
        name = e.name
        if name == "does":
            if not ctx.actions:
                self.error(
                    "does() is only available where actions are known (effects, observations, rewards)",
                    e.span,
                )
                return ["c", False], ANY
            if len(e.args) != 2:
                self.error(
                    f"does() takes an agent and an action pattern, e.g. does(self, move(_)), "
                    f"not {plural(len(e.args), 'argument')}",
                    e.span,
                )
                return ["c", False], ANY
            agent = self.static_agent(e.args[0], ctx)
            if agent is None:
                return ["c", False], ANY
            return self.action_test(agent, e.args[1], ctx), BOOL
        if name == "after":
            if not ctx.heuristic:
                self.error("after() is only available in a heuristic", e.span)
                return ["c", False], ANY
            if len(e.args) != 1:
                self.error(
                    f"after() takes one option pattern, e.g. after(go_to(_)), "
                    f"not {plural(len(e.args), 'argument')}",
                    e.span,
                )
                return ["c", False], ANY
            assert ctx.agent is not None
            ids = self.match_grounded(self.sym.options[ctx.agent], e.args[0], ctx, "option")
            return (["after", ids] if ids is not None else ["c", False]), BOOL
        if name == "at_start":
            if not ctx.heuristic:
                self.error("at_start() is only available in a heuristic", e.span)
                return ["c", False], ANY
            if e.args:
                self.error(f"at_start() takes no arguments, not {len(e.args)}", e.span)
            return ["first"], BOOL
        if name in ("min", "max"):
            if len(e.args) != 2:
                self.error(f"{name}() takes two numbers, not {len(e.args)}", e.span)
                return ["c", 0], ANY
            a = self.expect(e.args[0], ctx, "num", f"an argument of {name}()")
            b = self.expect(e.args[1], ctx, "num", f"an argument of {name}()")
            return fold([name, a, b]), "num"
        if name in self.sym.defines:
            return self.expand(self.sym.defines[name], e.args, e, ctx)
        if name in self.sym.relations:
            relation = self.relation(name)
            if relation is None:  # its declaration was reported
                self.attempts += 1
                return ["c", False], ANY
            return self.lookup_relation(relation, e, ctx)
        if name in self.sym.tables:
            found = self.table(name)
            if found is None:
                self.attempts += 1
                return ["c", 0], ANY
            return self.lookup_table(found, e, ctx)
        if name in self.sym.action_decls or name in self.sym.option_decls:
            self.error(
                f"'{name}(...)' is an action or option, not a value",
                e.span,
                "test what an agent does with does(agent, action)",
            )
            return ["c", 0], ANY
        if name in self.sym.broken:  # a definition, table or relation whose declaration was reported
            self.attempts += 1
            return ["c", 0], ANY
        declared = [*self.sym.defines, *self.sym.relations, *self.sym.tables]
        self.error(
            f"unknown function '{name}'",
            word_span(self.sink, e.span, name),
            self.sym.suggest(name, ["does", "after", "at_start", "min", "max", *declared])
            or "the functions are does(), min(), max(), and after() and at_start() in a heuristic"
            + (", and the domain's definitions, tables and relations" if declared else ""),
        )
        return ["c", 0], ANY

    def not_an_agent(self, expr: ast.Expr, ctx: Ctx) -> bool:
        """Report a name where an agent is expected that names nothing at all, listing the agents."""
        if not isinstance(expr, ast.Name) or self.resolves(expr.name, ctx):
            return False
        agents = self.sym.agents
        shown = ", ".join(agents[:-1]) + f" and {agents[-1]}" if len(agents) > 1 else agents[0]
        if len(agents) > 8:
            shown = ", ".join(agents[:6]) + f", ... ({len(agents)} agents)"
        candidates = [*agents, *(n for n, v in ctx.bindings.items() if self.agent_valued(v))]
        if ctx.agent is not None:
            candidates.insert(0, "self")
        close = difflib.get_close_matches(expr.name, candidates, n=1, cutoff=0.5)
        self.error(
            f"undefined name '{expr.name}': the agents are {shown}",
            expr.span,
            f"did you mean '{close[0]}'?" if close else None,
        )
        return True

    def agent_valued(self, value: Static | Bound) -> bool:
        if isinstance(value, Bound):
            return value.type == AGENTS
        return isinstance(value, EnumVal) and value.type == AGENTS

    def resolves(self, name: str, ctx: Ctx) -> bool:
        """Whether ``name`` means something here (a wrong meaning is reported when it is lowered)."""
        sym = self.sym
        return (
            name in ctx.bindings
            or name == "_"
            or name in sym.broken
            or any(
                name in names
                for names in (
                    sym.consts,
                    sym.families,
                    sym.values,
                    sym.defines,
                    sym.relations,
                    sym.tables,
                    sym.action_decls,
                    sym.option_decls,
                )
            )
            or any(o.name == name for obs in sym.obs_vars for o in obs)
        )

    def static_agent(self, expr: ast.Expr, ctx: Ctx) -> int | None:
        if self.not_an_agent(expr, ctx):
            return None
        ir, t = self.lower_expr(expr, ctx)
        if t == ANY:
            return None
        if t != AGENTS or not is_const(ir):
            self.error(
                "the agent must be known statically: an agent name, 'self' or a quantified agent", expr.span
            )
            return None
        return int(ir[1])

    def match_grounded(
        self, candidates: list[Grounded], pattern: ast.Expr, ctx: Ctx, what: str
    ) -> list[int] | None:
        """Indices of the grounded actions/options matching a pattern; args must be static."""
        if isinstance(pattern, ast.Name):
            pname, args = pattern.name, None
        elif isinstance(pattern, ast.Call):
            pname, args = pattern.name, pattern.args
        else:
            self.error(f"expected an {what} pattern such as move(_)", pattern.span)
            return None
        index = self.grounding_index(candidates)
        named = index.named.get(pname, [])
        if not named and (
            pname in self.sym.broken or (what == "option" and pname in self.sym.broken_options)
        ):
            self.attempts += 1
            return None
        if not named:
            known = sorted(index.named)
            everyone = self.sym.actions if what == "action" else self.sym.options
            elsewhere = [
                self.sym.agents[a] for a, gs in enumerate(everyone) if pname in self.grounding_index(gs).named
            ]
            if elsewhere:
                self.error(
                    f"{what} '{pname}' is only available to {', '.join(elsewhere)}",
                    pattern.span,
                    self.sym.suggest(pname, known),
                )
            else:
                self.error(f"unknown {what} '{pname}'", pattern.span, self.sym.suggest(pname, known))
            return None
        decl = candidates[named[0]].decl
        if args is None:
            args = [ast.Name(name="_")] * len(decl.params) if decl.params else []
            if decl.params and isinstance(pattern, ast.Name) and what == "action" and ctx.where != "obs":
                pass
        if len(args) != len(decl.params):
            wanted_args = ", ".join(f"{p.name.name} in {p.domain}" for p in decl.params)
            self.error(
                f"{what} '{pname}' takes {plural(len(decl.params), 'argument')}"
                + (f" ({wanted_args})" if wanted_args else "")
                + f", not {len(args)}",
                pattern.span,
            )
            return None
        wanted: list[int | None] = []
        for arg, param in zip(args, decl.params, strict=True):
            if isinstance(arg, ast.Name) and arg.name == "_":
                wanted.append(None)
                continue
            ir, t = self.lower_expr(arg, ctx)
            if t == ANY:
                return None
            tname = (self.sym.set_members(param.domain) or (AGENTS, []))[0]
            want = vtype(self.sym.types[tname])
            value = whole(ir[1]) if is_const(ir) else None
            if t != want or value is None:
                self.error(
                    f"the argument '{param.name.name}' of '{pname}' must be {describe(want)} known "
                    "before the run (a value, a constant or a parameter)",
                    arg.span,
                )
                return None
            wanted.append(value - self.sym.types[tname].lo)
        return index.matching(pname, [p.name.name for p in decl.params], wanted)

    def grounding_index(self, candidates: list[Grounded]) -> GroundingIndex:
        """The index of one agent's grounded actions or options, built on first use."""
        index = self._groundings.get(id(candidates))
        if index is None or index.candidates is not candidates:
            index = self._groundings[id(candidates)] = GroundingIndex(candidates)
        return index

    def action_test(self, agent: int, pattern: ast.Expr, ctx: Ctx) -> Any:
        ids = self.match_grounded(self.sym.actions[agent], pattern, ctx, "action")
        if ids is None:
            return ["c", False]
        if not ids:
            return ["c", False]
        return ["a", agent, ids]

    def _x_quant(self, e: ast.Quant, ctx: Ctx) -> tuple[Any, str]:
        found = self.sym.set_members(e.domain)
        if found is None:
            self.error(
                f"unknown set '{e.domain}'",
                word_span(self.sink, e.span, e.domain, "in"),
                self.sym.suggest(e.domain, [*self.sym.types, *self.sym.sets]),
            )
            return ["c", 0], ANY
        tname, members = found
        parts = []
        for m in members:
            inner = ctx.bind(e.var.name, EnumVal(tname, m))
            if e.op in ("exists", "forall", "count"):
                parts.append(self.expect(e.body, inner, BOOL, f"the body of {e.op}()"))
            else:
                parts.append(self.expect(e.body, inner, "num", "the body of sum()"))
        if e.op == "exists":
            return fold_all("or", parts, default=False), BOOL
        if e.op == "forall":
            return fold_all("and", parts, default=True), BOOL
        if e.op == "count":
            return fold_all("+", [fold(["int", p]) for p in parts], default=0), "num"
        total = fold_all("+", parts, default=0)
        if not self.bounded(total, e.span):
            return ["c", 0], ANY
        return total, "num"

    def _x_unary(self, e: ast.Unary, ctx: Ctx) -> tuple[Any, str]:
        if e.op == "-":
            return fold(["neg", self.expect(e.operand, ctx, "num", "the operand of '-'")]), "num"
        return fold(["not", self.expect(e.operand, ctx, BOOL, "the operand of 'not'")]), BOOL

    def _x_binary(self, e: ast.Binary, ctx: Ctx) -> tuple[Any, str]:
        op = e.op
        if op in ("and", "or"):
            a = self.expect(e.left, ctx, BOOL, f"the left side of '{op}'")
            b = self.expect(e.right, ctx, BOOL, f"the right side of '{op}'")
            return fold([op, a, b]), BOOL
        if op in ("+", "-", "*", "/", "<", "<=", ">", ">="):
            a = self.expect(e.left, ctx, "num", f"the left side of '{op}'")
            b = self.expect(e.right, ctx, "num", f"the right side of '{op}'")
            if op == "/" and is_const(b) and b[1] == 0:
                self.error("division by zero", e.right.span)
                return ["c", 0], ANY
            out = fold([op, a, b])
            if op in "+-*" and not self.bounded(out, e.span):
                return ["c", 0], ANY
            return out, ("num" if op in "+-*/" else BOOL)
        a, ta = self.lower_expr(e.left, ctx)
        b, tb = self.lower_expr(e.right, ctx)
        if ANY in (ta, tb):
            return ["c", False], ANY
        if ta != tb and {ta, tb} != {"num", BOOL}:
            self.error(
                f"cannot compare {describe(ta)} with {describe(tb)}",
                e.span,
                notes=self.defined_as(e.left, ta) + self.defined_as(e.right, tb),
            )
            return ["c", False], ANY
        return fold([op, a, b]), BOOL

    def _x_if(self, e: ast.IfExpr, ctx: Ctx) -> tuple[Any, str]:
        c = self.expect(e.cond, ctx, BOOL, "the test after 'if'")
        a, ta = self.lower_expr(e.then, ctx)
        b, tb = self.lower_expr(e.other, ctx)
        if ANY in (ta, tb):
            return ["c", 0], ANY
        if ta != tb:
            self.error(
                f"both branches of 'if' must have one type, not {describe(ta)} and {describe(tb)}", e.span
            )
            return ["c", 0], ANY
        return fold(["if", c, a, b]), ta

    def _x_match(self, e: ast.Match, ctx: Ctx) -> tuple[Any, str]:
        if not ctx.actions:
            self.error("match over actions is only available in effects, observations and rewards", e.span)
            return ["c", 0], ANY
        agents = []
        for name in e.agents:
            agent = self.static_agent(ast.Name(name=name, span=e.span), ctx)
            if agent is None:
                return ["c", 0], ANY
            agents.append(agent)
        result: Any = ["c", 0]
        out_t = "num"
        arms = list(e.arms)
        if arms and arms[-1].patterns is None:
            result, out_t = self.lower_expr(arms[-1].value, ctx)
            arms = arms[:-1]
        tested: list[tuple[Any, Any]] = []  # (condition, value), last arm first
        for arm in reversed(arms):
            if arm.patterns is None:
                self.error("'else' must be the last arm of a match", arm.span)
                continue
            if len(arm.patterns) != len(agents):
                self.error(
                    f"this arm has {plural(len(arm.patterns), 'pattern')} for "
                    f"{plural(len(agents), 'agent')} ({', '.join(e.agents)})",
                    arm.span,
                )
                continue
            conds = [
                self.action_test(agent, pat, ctx)
                for agent, pat in zip(agents, arm.patterns, strict=True)
                if not (isinstance(pat, ast.Name) and pat.name == "_")
            ]
            value, t = self.lower_expr(arm.value, ctx)
            if t == BOOL and out_t == "num":
                value, t = fold(["int", value]), "num"
            if t != out_t and ANY not in (t, out_t):
                self.error(
                    f"match arms must have one type, not {describe(t)} and {describe(out_t)}", arm.value.span
                )
            tested.append((fold_all("and", conds, default=True), value))
        if len(tested) > CHAIN_LIMIT:
            return first_true([*reversed(tested), (["c", True], result)]), out_t
        for cond, value in tested:
            result = fold(["if", cond, value, result])
        return result, out_t

    # ================================================================== tables, relations, definitions
    def columns(self, names: list[str]) -> list[Column] | None:
        out = []
        for name in names:
            found = self.sym.set_members(name)
            if found is None:  # reported by declare
                return None
            out.append(Column(name, self.sym.types[found[0]], found[1]))
        return out

    def column_value(self, expr: ast.Expr, column: Column, k: int, owner: str) -> int | None:
        """The value index of one entry of a key or tuple (WILD for '_'); None after an error."""
        if isinstance(expr, ast.Name) and expr.name == "_":
            return WILD
        ir, t = self.lower_expr(expr, Ctx("const"))
        if t == ANY:
            return None
        info = column.info
        want = vtype(info)
        where = f"column {k + 1} of {owner}"
        if t != want:
            if isinstance(expr, ast.Name) and expr.name in self.sym.values:
                self.error(
                    f"'{expr.name}' is not a value of {column.name} ({where})",
                    expr.span,
                    f"it is {describe(t)}; {self.value_list(column)}",
                )
            else:
                self.error(f"{where} takes {describe(want)}, but this is {describe(t)}", expr.span)
            return None
        if not is_const(ir):
            self.error(f"an entry of {owner} must be known before the run", expr.span)
            return None
        value = whole(ir[1])
        raw = None if value is None else value - info.lo
        if raw is None or raw not in column.members:
            shown = info.values[raw] if raw is not None and 0 <= raw < len(info.values) else f"{ir[1]:g}"
            self.error(
                f"'{shown}' is not a value of {column.name} ({where})", expr.span, self.value_list(column)
            )
            return None
        return raw

    def value_list(self, column: Column) -> str:
        labels = [column.info.values[m] for m in column.members]
        if column.info.kind == "range" and column.name in self.sym.types:
            return f"the values of {column.name} are {labels[0]}..{labels[-1]}" if labels else ""
        shown = ", ".join(labels[:8]) + (f", ... ({len(labels)} values)" if len(labels) > 8 else "")
        return f"the values of {column.name} are {shown}"

    def key_label(self, columns: list[Column], key: tuple[int, ...] | list[int | None]) -> str:
        labels = [
            "_" if v is None or v == WILD else c.info.values[v] for c, v in zip(columns, key, strict=True)
        ]
        return labels[0] if len(labels) == 1 else f"({', '.join(labels)})"

    def relation(self, name: str) -> RelationInfo | None:
        """The tuples of relation ``name`` (built once; its mistakes are reported then)."""
        if name in self._relations:
            return self._relations[name]
        decl = self.sym.relations[name]
        columns = None if name in self.sym.broken else self.columns(decl.columns)
        if columns is None:
            self._relations[name] = None
            return None
        owner = f"relation '{name}'"
        given: dict[tuple[int, ...], Span | None] = {}
        for tup in decl.tuples:
            if len(tup.values) != len(columns):
                self.error(
                    f"this tuple has {plural(len(tup.values), 'value')}, but {owner} has "
                    f"{plural(len(columns), 'column')} ({', '.join(decl.columns)})",
                    tup.span,
                )
                continue
            maybe = [
                self.column_value(v, c, k, owner)
                for k, (v, c) in enumerate(zip(tup.values, columns, strict=True))
            ]
            values = [v for v in maybe if v is not None]
            if len(values) != len(maybe):
                continue
            axes = [c.members if v == WILD else [v] for v, c in zip(values, columns, strict=True)]
            expanded = list(itertools.product(*axes))
            if len(given) + len(expanded) > MAX_TABLE:
                self.error(f"{owner} has more than {MAX_TABLE:,} tuples", tup.span)
                break
            fresh = [t for t in expanded if t not in given]
            if not fresh:
                first = given[expanded[0]]
                at = f" (at {first.label()})" if first else ""
                mirror = expanded[0][::-1]
                symmetric = decl.symmetric and len(expanded) == 1 and mirror != expanded[0]
                why = (
                    f"the relation is symmetric, so {self.key_label(columns, mirror)}{at} already gives it"
                    if symmetric and given.get(mirror) is first
                    else f"it is already given{at}"
                )
                self.warning(
                    f"duplicate tuple {self.key_label(columns, expanded[0])} in {owner}: {why}",
                    tup.span,
                    "remove it",
                )
            for t in fresh:
                given.setdefault(t, tup.span)
                if decl.symmetric:
                    given.setdefault(t[::-1], tup.span)
        info = RelationInfo(columns, list(given))
        self._relations[name] = info
        return info

    def table(self, name: str) -> TableInfo | None:
        """The rows of constant table ``name`` (built once; its mistakes are reported then)."""
        if name in self._tables:
            return self._tables[name]
        decl = self.sym.tables[name]
        columns = None if name in self.sym.broken else self.columns(decl.columns)
        if columns is None:
            self._tables[name] = None
            return None
        owner = f"table '{name}'"
        value_type = self.sym.table_types.get(name)
        want = "num" if value_type is None else vtype(value_type)
        cells = math.prod(len(c.members) for c in columns)
        if cells > MAX_TABLE:
            self.error(f"{owner} has {cells:,} keys (at most {MAX_TABLE:,})", decl.name.span)
            self._tables[name] = None
            return None
        filled: dict[tuple[int, ...], Span | None] = {}
        rows: list[tuple[list[int | None], Any]] = []
        default = None
        for n, row in enumerate(decl.rows):
            value = self.expect(row.value, Ctx("const"), want, f"a value of {owner}")
            if value_type is not None:
                value = self.in_range(value, value_type, row.value.span, owner)
            if not is_const(value):
                self.error(f"a value of {owner} must be known before the run", row.value.span)
                value = ["c", 0]
            if row.key is None:
                if n != len(decl.rows) - 1:
                    self.error(f"'else' must be the last entry of {owner}", row.span)
                default = value
                continue
            if len(row.key) != len(columns):
                self.error(
                    f"this key has {plural(len(row.key), 'value')}, but {owner} has "
                    f"{plural(len(columns), 'column')} ({', '.join(decl.columns)})",
                    row.span,
                )
                continue
            maybe = [
                self.column_value(v, c, k, owner)
                for k, (v, c) in enumerate(zip(row.key, columns, strict=True))
            ]
            key = [v for v in maybe if v is not None]
            if len(key) != len(maybe):
                continue
            pattern: list[int | None] = [None if v == WILD else v for v in key]
            axes = [c.members if v == WILD else [v] for v, c in zip(key, columns, strict=True)]
            fresh = [t for t in itertools.product(*axes) if t not in filled]
            if not fresh:
                first = next((filled[t] for t in itertools.product(*axes)), None)
                self.warning(
                    f"duplicate key {self.key_label(columns, pattern)} in {owner}: "
                    + ("it is already given" if None not in pattern else "earlier entries give all its keys")
                    + (f" (at {first.label()})" if first and None not in pattern else ""),
                    row.span,
                    "the first entry whose key matches gives the value; remove this one",
                )
            for t in fresh:
                filled[t] = row.span
            rows.append((pattern, value))
        if default is None and len(filled) < cells:
            missing = [t for t in itertools.product(*[c.members for c in columns]) if t not in filled]
            more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
            self.error(
                f"{owner} has no value for {self.key_label(columns, missing[0])}{more}",
                decl.name.span,
                "add an entry for it, or a last entry 'else: VALUE' for every key not listed",
            )
            self._tables[name] = None  # its uses stay quiet
            return None
        info = TableInfo(columns, want, rows, default)
        self._tables[name] = info
        return info

    def lookup_args(
        self, e: ast.Call, columns: list[Column], owner: str, ctx: Ctx
    ) -> list[tuple[Any, Column]] | None:
        """The lowered arguments of a use of a table or relation (type-checked), or None."""
        if len(e.args) != len(columns):
            self.error(
                f"{owner} takes {plural(len(columns), 'argument')} "
                f"({', '.join(c.name for c in columns)}), not {len(e.args)}",
                e.span,
            )
            return None
        out = []
        for k, (arg, column) in enumerate(zip(e.args, columns, strict=True)):
            if column.info.name == AGENTS and self.not_an_agent(arg, ctx):
                return None
            ir, t = self.lower_expr(arg, ctx)
            if t == ANY:
                return None
            want = vtype(column.info)
            if t != want:
                self.error(
                    f"argument {k + 1} of {owner} must be {describe(want)}"
                    + (f" (in {column.name})" if column.name != column.info.name else "")
                    + f", but this is {describe(t)}",
                    arg.span,
                    f"{owner} is over ({', '.join(c.name for c in columns)})",
                )
                return None
            out.append((ir, column))
        return out

    def arg_index(self, ir: Any, column: Column) -> int | None:
        """The value index of a constant argument (None if it is not one of the type's values)."""
        value = whole(ir[1])
        raw = None if value is None else value - column.info.lo
        return raw if raw is not None and 0 <= raw < len(column.info.values) else None

    def arg_test(self, ir: Any, column: Column, index: int) -> Any:
        return fold(["==", ir, self.static_ir(EnumVal(column.info.name, index))[0]])

    def possible(self, ir: Any, t: str, ctx: Ctx) -> set[int] | None:
        """The value indices a dynamic argument may take, when the compiler knows them."""
        if t != "num":
            info = self.sym.types[t] if t in self.sym.types else None
            return None if info is None else set(range(len(info.values)))
        node, offset = ir, 0
        if isinstance(node, list) and node[0] == "+" and is_const(node[2]):
            node, offset = node[1], node[2][1]
        info = None
        if isinstance(node, list) and node[0] in ("s", "n"):
            info = self.sym.variables[int(node[1])].type
        elif isinstance(node, list) and node[0] == "o" and ctx.agent is not None:
            info = self.sym.obs_vars[ctx.agent][int(node[1])].type
        if info is None or info.kind != "range" or offset != info.lo:
            return None
        return set(range(len(info.values)))

    def lookup_relation(self, relation: RelationInfo, e: ast.Call, ctx: Ctx) -> tuple[Any, str]:
        """``name(x, ...)``: true when the arguments are one of the tuples (an OR of equalities)."""
        args = self.lookup_args(e, relation.columns, f"relation '{e.name}'", ctx)
        if args is None:
            return ["c", False], ANY
        fixed = {k: self.arg_index(ir, c) for k, (ir, c) in enumerate(args) if is_const(ir)}
        terms = []
        for tup in relation.tuples:
            if any(tup[k] != v for k, v in fixed.items()):
                continue
            terms.append(
                fold_all(
                    "and",
                    [self.arg_test(ir, c, tup[k]) for k, (ir, c) in enumerate(args) if k not in fixed],
                    default=True,
                )
            )
        return fold_all("or", terms, default=False), BOOL

    def lookup_table(self, found: TableInfo, e: ast.Call, ctx: Ctx) -> tuple[Any, str]:
        """``name(x, ...)``: the value of the first row whose key matches, as a chain of tests on
        the arguments that are not known before the run (in row order; a row that adds no key is
        left out; the last one is not tested when the rows cover every value the arguments take)."""
        owner = f"table '{e.name}'"
        args = self.lookup_args(e, found.columns, owner, ctx)
        if args is None:
            return ["c", 0], ANY
        fixed: dict[int, int] = {}
        for k, (ir, column) in enumerate(args):
            if not is_const(ir):
                continue
            index = self.arg_index(ir, column)
            if index is None or index not in column.members:
                shown = column.info.values[index] if index is not None else f"{ir[1]:g}"
                if found.default is None:
                    self.error(
                        f"'{shown}' is not a value of {column.name}, column {k + 1} of {owner}",
                        e.args[k].span,
                        self.value_list(column),
                    )
                    return ["c", 0], ANY
                return found.default, found.type
            fixed[k] = index
        dynamic = [k for k in range(len(args)) if k not in fixed]
        inside = {}  # per dynamic argument: known to take only values of its column
        for k in dynamic:
            ir, column = args[k]
            values = self.possible(ir, vtype(column.info), ctx)
            inside[k] = values is not None and values <= set(column.members)
        covered: set[tuple[int, ...]] = set()
        cells = math.prod(len(args[k][1].members) for k in dynamic)
        arms: list[tuple[Any, Any]] = []
        for pattern, value in found.rows:
            if any(pattern[k] is not None and pattern[k] != v for k, v in fixed.items()):
                continue
            axes: list[list[int]] = []
            for k in dynamic:
                index = pattern[k]
                axes.append(args[k][1].members if index is None else [index])
            fresh = {t for t in itertools.product(*axes) if t not in covered}
            if not fresh:
                continue
            covered |= fresh
            tests = []
            for k in dynamic:
                ir, column = args[k]
                index = pattern[k]
                if index is not None:
                    tests.append(self.arg_test(ir, column, index))
                elif not inside[k]:  # '_' is any value of the column, not any value at all
                    tests.append(fold_all("or", [self.arg_test(ir, column, m) for m in column.members]))
            arms.append((fold_all("and", tests, default=True), value))
            if is_const(arms[-1][0]) and arms[-1][0][1]:
                break
        total = all(inside.values()) and len(covered) == cells
        if arms and is_const(arms[-1][0]) and arms[-1][0][1]:
            pass
        elif found.default is not None:
            arms.append((["c", True], found.default))
        elif total and arms:
            pass  # the last arm covers what is left: it is not tested
        else:
            self.error(
                f"{owner} has no value for some arguments this use may take",
                e.span,
                "its keys do not cover every value of the arguments; add a last entry 'else: VALUE' to the table",
            )
            return ["c", 0], ANY
        if len(arms) > CHAIN_LIMIT:
            return first_true(arms), found.type
        result = arms[-1][1]
        for cond, value in reversed(arms[:-1]):
            result = fold(["if", cond, value, result])
        return result, found.type

    def expand(self, decl: ast.DefineDecl, args: list[ast.Expr], use: ast.Node, ctx: Ctx) -> tuple[Any, str]:
        """A use of a definition: the body lowered with each parameter bound to its argument (in
        the use's context, but seeing none of its local names)."""
        name = decl.name.name
        if name in self.sym.broken or name in self._cyclic:  # reported at the definition
            self.attempts += 1
            return ["c", 0], ANY
        if len(args) != len(decl.params):
            wanted = ", ".join(f"{p.name.name} in {p.domain}" for p in decl.params)
            self.error(
                f"'{name}' takes {plural(len(decl.params), 'argument')}"
                + (f" ({wanted})" if wanted else "")
                + f", not {len(args)}",
                use.span,
            )
            return ["c", 0], ANY
        bound: dict[str, Static | Bound] = {}
        for arg, param in zip(args, decl.params, strict=True):
            found = self.sym.set_members(param.domain)
            assert found is not None  # else the definition is broken
            column = Column(param.domain, self.sym.types[found[0]], found[1])
            if column.info.name == AGENTS and self.not_an_agent(arg, ctx):
                return ["c", 0], ANY
            ir, t = self.lower_expr(arg, ctx)
            if t == ANY:
                return ["c", 0], ANY
            want = vtype(column.info)
            if want == "num" and t == BOOL:
                ir, t = fold(["int", ir]), "num"
            if t != want:
                self.error(
                    f"the argument '{param.name.name}' of '{name}' must be {describe(want)}"
                    + (f" (in {param.domain})" if param.domain != column.info.name else "")
                    + f", but this is {describe(t)}",
                    arg.span,
                    notes=(Note(f"the parameter '{param.name.name}' of '{name}'", param.span),),
                )
                return ["c", 0], ANY
            if is_const(ir):
                index = self.arg_index(ir, column)
                if index is None or index not in column.members:
                    shown = column.info.values[index] if index is not None else f"{ir[1]:g}"
                    self.error(
                        f"'{shown}' is not in {param.domain}, the set of parameter '{param.name.name}' of '{name}'",
                        arg.span,
                        notes=(Note(f"the parameter '{param.name.name}' of '{name}'", param.span),),
                    )
                    return ["c", 0], ANY
            bound[param.name.name] = Bound(ir, t)
        if any(d is decl for _, d in self._expansions):  # a cycle check_define_cycles missed
            self.error(f"'{name}' is defined in terms of itself", use.span)
            return ["c", 0], ANY
        self._expansions.append((use.span, decl))
        try:
            return self.lower_expr(decl.value, replace(ctx, bindings=bound))
        finally:
            self._expansions.pop()

    def check_define_cycles(self) -> None:
        """A definition may not use itself, directly or through others: report each cycle once."""
        defines = self.sym.defines
        uses = {
            name: _define_uses(d.value, {p.name.name for p in d.params}, defines)
            for name, d in defines.items()
        }
        state: dict[str, int] = {}  # 1: on the stack, 2: done
        stack: list[tuple[str, Span | None]] = []  # (definition, the use that led to the next one)

        def visit(name: str) -> None:
            state[name] = 1
            for callee, span in uses[name]:
                stack.append((name, span))
                if state.get(callee) == 1:
                    start = next(i for i, (n, _) in enumerate(stack) if n == callee)
                    self.report_cycle(stack[start:])
                elif callee not in state:
                    visit(callee)
                stack.pop()
            state[name] = 2

        for name in defines:
            if name not in state:
                visit(name)

    def report_cycle(self, cycle: list[tuple[str, Span | None]]) -> None:
        names = [n for n, _ in cycle]
        if any(n in self._cyclic for n in names):
            return
        self._cyclic.update(names)
        first = self.sym.defines[names[0]]
        if len(names) == 1:
            message = f"'{names[0]}' is defined in terms of itself"
        else:
            shown = ", ".join(f"'{n}'" for n in names[:-1]) + f" and '{names[-1]}'"
            message = f"{shown} are defined in terms of each other"
        notes = tuple(
            Note(f"'{n}' uses '{names[(k + 1) % len(names)]}' here", span)
            for k, (n, span) in enumerate(cycle)
        )
        self.attempts += 1
        self.sink.error(
            message,
            first.name.span,
            "a definition is expanded where it is used, so it cannot be recursive; write the cases "
            "out, or use a quantifier (sum, count, exists, forall)",
            notes,
        )

    # ================================================================== values & distributions
    def lower_value(self, value: ast.Value, target: TypeInfo, ctx: Ctx, what: str) -> Any:
        """A stored-index value IR, or a distribution IR, for a variable of type ``target``."""
        want = vtype(target)
        if isinstance(value, ast.Uniform):
            return ["uniform"]
        if isinstance(value, ast.DistLit):
            entries = []
            probs_const = True
            total = 0.0
            for entry in value.entries:
                if len(entry.key) != 1:
                    self.error("a tuple key needs a joint target: init (x, y) ~ {...}", entry.span)
                    probs_const = False  # the sum of the other entries means nothing
                    continue
                key = self.stored(
                    self.in_range(
                        self.expect(entry.key[0], ctx, want, f"a value of {what}"),
                        target,
                        entry.key[0].span,
                        what,
                    ),
                    target,
                    entry.key[0].span,
                )
                prob = self.expect(entry.prob, ctx, "num", "a probability")
                if is_const(prob):
                    total += float(prob[1])
                    if not 0.0 <= float(prob[1]) <= 1.0:
                        self.error(f"probability {prob[1]:g} is not between 0 and 1", entry.prob.span)
                else:
                    probs_const = False
                entries.append([key, prob])
            if probs_const:
                self.check_sum(total, value.span)
            return ["dist", entries]
        return self.stored(
            self.in_range(self.expect(value, ctx, want, what), target, value.span, what), target, value.span
        )

    def in_range(self, ir: Any, target: TypeInfo, span: Span | None, what: str) -> Any:
        """A constant value for a range type must be one of its whole numbers (checked statically)."""
        if target.kind != "range" or not is_const(ir):
            return ir
        value = whole(ir[1])
        hi = target.lo + len(target.values) - 1
        if value is None:
            self.error(f"{what} takes whole numbers, not {ir[1]:g}", span)
        elif not target.lo <= value <= hi:
            self.error(f"{value} is outside the values of {what} ({target.lo}..{hi})", span)
        else:
            return ir
        return ["c", target.lo]

    def stored(self, ir: Any, target: TypeInfo, span: Span | None = None) -> Any:
        if not (target.kind == "range" and target.lo):
            return ir
        out = fold(["-", ir, ["c", target.lo]])
        return out if self.bounded(out, span) else ["c", 0]

    def check_sum(self, total: float, span: Span | None, hint: str | None = None) -> None:
        if not abs(total - 1.0) <= PROB_TOL:  # also catches NaN
            self.error(f"the probabilities sum to {total:g}, not 1", span, hint)

    # ================================================================== effects
    def lower_effects(self, effects: list[ast.Effect], ctx: Ctx) -> list[model.Effect]:
        out = []
        for effect in effects:
            clauses = []
            for clause in effect.clauses:
                guard = (
                    None
                    if clause.guard is None
                    else as_condition(self.expect(clause.guard, ctx, BOOL, "the test after 'when'"))
                )
                if guard is not None and is_const(guard) and not guard[1]:
                    continue
                branches = []
                total, all_const = 0.0, True
                for branch in clause.branches:
                    prob: Any = (
                        ["c", 1.0]
                        if branch.prob is None
                        else self.expect(branch.prob, ctx, "num", "a probability")
                    )
                    if is_const(prob):
                        total += float(prob[1])
                        if branch.prob is not None and not 0.0 <= float(prob[1]) <= 1.0:
                            self.error(f"probability {prob[1]:g} is not between 0 and 1", branch.prob.span)
                    else:
                        all_const = False
                    branches.append(model.Branch(prob=prob, writes=self.lower_writes(branch.assigns, ctx)))
                if clause.probabilistic and all_const and clause.branches:
                    rest = 1.0 - total
                    hint = (
                        f"if nothing happens the rest of the time, add '{rest:g} -> skip;'"
                        if PROB_TOL < rest <= 1.0
                        else None
                    )
                    self.check_sum(total, outcomes_span(clause) or clause.span, hint)
                clauses.append(
                    model.Clause(
                        guard=None if guard is not None and is_const(guard) else guard, branches=branches
                    )
                )
                if guard is None or is_const(guard):
                    break  # an always-true clause ends the chain
            if clauses:
                out.append(model.Effect(clauses=clauses))
        return out

    def lower_writes(self, assigns: list[ast.Assign], ctx: Ctx) -> list[model.Write]:
        writes: list[model.Write] = []
        seen: set[int] = set()
        for assign in assigns:
            var = self.static_target(assign.target, ctx)
            if var is None:
                continue
            written = f"'{self.text_of(assign.target.span) or self.sym.variables[var].name}'"
            if var in seen:
                self.error(f"{written} is written twice in one outcome", assign.span)
            seen.add(var)
            info = self.sym.variables[var].type
            value = self.lower_value(assign.value, info, ctx, written)
            writes.append(model.Write(var=var, value=value))
        return writes

    def static_target(self, target: ast.Name | ast.Index, ctx: Ctx) -> int | None:
        ir, t = self.lower_expr(target, ctx)
        if t == ANY:
            return None
        node = ir
        if isinstance(node, list) and node and node[0] == "+" and is_const(node[2]):
            node = node[1]  # range offset
        if isinstance(node, list) and node and node[0] == "s":
            return int(node[1])
        if isinstance(target, ast.Name) or target.name not in self.sym.families:
            self.error(f"'{target.name}' is not a state variable, so it cannot be assigned", target.span)
            return None
        self.error(
            f"cannot write '{self.text_of(target.span) or target.name}': the variable written must be "
            "known statically, but this one depends on the state",
            target.span,
            "an index of a written variable may use only values, constants, parameters and 'self'; "
            "use 'when' cases to choose the variable",
        )
        return None

    # ================================================================== observations
    def lower_observations(self) -> list[model.ObsFunction]:
        out = []
        sym = self.sym
        for i in range(len(sym.agents)):
            for k, ov in enumerate(sym.obs_vars[i]):
                ctx = Ctx("next", agent=i, actions=True)
                cases: list[model.ObsCase] = []
                initial = None
                decl = ov.decl
                if not decl.cases or decl.cases[-1].kind != "else":
                    if i == 0 or not self.reported(decl):
                        self.error(
                            f"observation '{ov.name}' needs a final 'else' case",
                            decl.name.span or decl.span,
                            "it gives the observation in the states that no 'when' case covers",
                        )
                for case in decl.cases:
                    if case.kind == "initially":
                        init_ctx = replace(ctx, actions=False)
                        initial = self.lower_value(case.value, ov.type, init_ctx, f"observation '{ov.name}'")
                        continue
                    cond = (
                        None
                        if case.cond is None
                        else as_condition(self.expect(case.cond, ctx, BOOL, "the test after 'when'"))
                    )
                    value = self.lower_value(case.value, ov.type, ctx, f"observation '{ov.name}'")
                    cases.append(model.ObsCase(cond=cond, value=value))
                out.append(model.ObsFunction(members=[(i, k)], cases=cases, initial=initial))
        return out

    def reported(self, decl: ast.ObserveDecl) -> bool:
        return any(d.span == decl.span for d in self.sink.items)

    # ================================================================== initial state
    def lower_terminal(self) -> model.TerminalState | None:
        """The OR of the ``terminal when`` conditions (read over the state like a reward's test:
        no actions, no ``self``, no observations), or None without any (or when they are all
        constantly false)."""
        decls = self.sym.terminals
        if not decls:
            return None
        parts = [
            as_condition(self.expect(d.cond, Ctx("pre"), BOOL, "the test after 'terminal when'"))
            for d in decls
        ]
        cond = fold_all("or", parts)
        if is_const(cond) and not cond[1]:
            return None
        if is_const(cond):
            always = next((d for d, part in zip(decls, parts, strict=True) if is_const(part)), decls[0])
            self.warning(
                "the terminal condition always holds: every episode is over before its first step",
                always.cond.span,
                "nothing is ever earned; a condition over the state says when the task is done",
            )
        either = decls[0].cond
        for d in decls[1:]:
            either = ast.Binary(op="or", left=either, right=d.cond)
        return model.TerminalState(cond=cond, text=format_expr(either))

    def lower_init(self) -> list[model.InitGroup]:
        sym = self.sym
        by_var: dict[int, tuple[int, model.InitGroup, Span | None]] = {}  # var -> (specificity, group, where)
        joint: list[tuple[model.InitGroup, Span | None]] = []
        attempted: set[int] = set()  # variables with an init declaration (even a wrong one)
        for decl in sym.inits:
            for target in decl.targets:
                if target.name in sym.families:  # a wrong init is its own error, not a missing one
                    fam = sym.families[target.name]
                    if isinstance(target, ast.Index) or not fam.index_sets:
                        var = self.static_target(target, Ctx("pre"))
                        attempted.update(fam.vars.values() if var is None else [var])
                    else:
                        attempted.update(fam.vars.values())
            if len(decl.targets) > 1:
                group = self.lower_joint_init(decl)
                if group is None:
                    continue
                for v in group.vars:  # a joint init overrides a family-wide one (it is more specific)
                    single = by_var[v][2] if v in by_var and by_var[v][0] == 1 else None
                    first = single or next((w for g, w in joint if v in g.vars), None)
                    if single is not None or any(v in g.vars for g, _ in joint):
                        self.error(
                            f"'{sym.variables[v].name}' is initialised twice",
                            decl.span,
                            f"it is also initialised at {first.label()}" if first else None,
                        )
                joint.append((group, decl.span))
                continue
            target = decl.targets[0]
            if (
                isinstance(target, ast.Name)
                and target.name in sym.families
                and sym.families[target.name].index_sets
            ):
                fam = sym.families[target.name]
                specificity, var_ids = 0, list(fam.vars.values())
                what = f"'{fam.name}'"
            else:
                var = self.static_target(target, Ctx("pre"))
                if var is None:
                    continue
                specificity, var_ids = 1, [var]
                what = f"'{sym.variables[var].name}'"
            for var in var_ids:
                info = sym.variables[var].type
                ir = self.lower_value(decl.value, info, Ctx("const"), what)
                table = self.const_table(ir, info, decl.value.span)
                if table is None:
                    continue
                previous = by_var.get(var)
                in_joint = next((w for g, w in joint if var in g.vars), None) if specificity == 1 else None
                if in_joint is not None:
                    self.error(
                        f"'{sym.variables[var].name}' is initialised twice",
                        decl.span,
                        f"it is also initialised at {in_joint.label()}",
                    )
                if previous is not None and previous[0] == specificity:
                    self.error(
                        f"'{sym.variables[var].name}' is initialised twice",
                        decl.span,
                        f"it is also initialised at {previous[2].label()}" if previous[2] else None,
                    )
                if previous is None or previous[0] <= specificity:
                    by_var[var] = (specificity, model.InitGroup(vars=[var], table=table), decl.span)
        groups = [by_var[v][1] for v in sorted(by_var)] + [g for g, _ in joint]
        covered = set(by_var) | {v for g, _ in joint for v in g.vars} | attempted
        missing: dict[str, list[str]] = {}
        for v, flat in enumerate(sym.variables):
            if v not in covered:
                missing.setdefault(flat.family, []).append(flat.name)
        for family, names in missing.items():
            fam = sym.families[family]
            example = fam.type.values[0]
            if len(names) == len(fam.vars):
                self.error(
                    f"state variable '{family}' has no initial value",
                    fam.span,
                    f"add e.g. 'init {family} = {example};'",
                )
            else:
                shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
                self.error(
                    f"state variable '{family}' has no initial value for {shown}",
                    fam.span,
                    f"add e.g. 'init {names[0]} = {example};'",
                )
        return groups

    def const_table(self, ir: Any, info: TypeInfo, span: Span | None) -> list[tuple[list[int], float]] | None:
        n = len(info.values)
        if isinstance(ir, list) and ir and ir[0] == "uniform":
            return [([i], 1.0 / n) for i in range(n)]
        if isinstance(ir, list) and ir and ir[0] == "dist":
            probs = [0.0] * n
            for key, prob in ir[1]:
                if not (is_const(key) and is_const(prob)):
                    self.error("an initial distribution must be constant", span)
                    return None
                k = whole(key[1])
                if k is None or not 0 <= k < n:
                    self.error(
                        f"value {key[1] if k is None else k + info.lo} is outside the type of the variable",
                        span,
                    )
                    return None
                probs[k] += float(prob[1])
            return [([i], p) for i, p in enumerate(probs) if p > 0]
        if not is_const(ir):
            self.error("an initial value must be constant", span)
            return None
        k = whole(ir[1])
        if k is None or not 0 <= k < n:
            self.error(
                f"value {ir[1] if k is None else k + info.lo} is outside the type of the variable", span
            )
            return None
        return [([k], 1.0)]

    def lower_joint_init(self, decl: ast.InitDecl) -> model.InitGroup | None:
        vars_: list[int] = []
        for target in decl.targets:
            var = self.static_target(target, Ctx("pre"))
            if var is None:
                return None
            if var in vars_:
                self.error(
                    f"'{self.sym.variables[var].name}' appears twice in this joint initial value", target.span
                )
                return None
            vars_.append(var)
        infos = [self.sym.variables[v].type for v in vars_]
        if isinstance(decl.value, ast.Uniform):
            if math.prod(len(i.values) for i in infos) > MAX_TABLE:
                self.error(
                    f"this joint uniform distribution has more than {MAX_TABLE:,} combinations", decl.span
                )
                return None
            combos = list(itertools.product(*[range(len(i.values)) for i in infos]))
            return model.InitGroup(vars=vars_, table=[(list(c), 1.0 / len(combos)) for c in combos])
        if not isinstance(decl.value, ast.DistLit):
            self.error(
                "a joint initial assignment needs a distribution: init (x, y) ~ {(a, b): 1.0};", decl.span
            )
            return None
        rows: dict[tuple[int, ...], float] = {}
        total = 0.0
        for entry in decl.value.entries:
            if len(entry.key) != len(vars_):
                self.error(
                    f"this key has {plural(len(entry.key), 'value')} for {plural(len(vars_), 'variable')}",
                    entry.span,
                )
                return None
            key = []
            for k_expr, info in zip(entry.key, infos, strict=True):
                ir = self.expect(k_expr, Ctx("const"), vtype(info), "a value")
                ir = self.stored(self.in_range(ir, info, k_expr.span, "this variable"), info, k_expr.span)
                if not is_const(ir):
                    return None
                key.append(int(ir[1]))
            prob = self.expect(entry.prob, Ctx("const"), "num", "a probability")
            if not is_const(prob):
                return None
            if not 0.0 <= float(prob[1]) <= 1.0:
                self.error(f"probability {prob[1]:g} is not between 0 and 1", entry.prob.span)
            total += float(prob[1])
            rows[tuple(key)] = rows.get(tuple(key), 0.0) + float(prob[1])
        self.check_sum(total, decl.value.span)
        return model.InitGroup(vars=vars_, table=[(list(k), p) for k, p in rows.items() if p > 0])

    # ================================================================== options and heuristic
    def obs_tuples(self, agent: model.Agent) -> np.ndarray:
        sizes = [len(v.values) for v in agent.observations]
        if not sizes:
            return np.zeros((1, 0), dtype=np.int64)
        grids = np.meshgrid(*[np.arange(s) for s in sizes], indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)

    def lower_options(self, i: int, agent: model.Agent) -> list[model.Option]:
        if agent.n_obs > MAX_TABLE:
            obs_decls = self.sym.obs_vars[i]
            self.error(
                f"agent {agent.name} has {agent.n_obs:,} combinations of observations; option tables "
                f"support at most {MAX_TABLE:,}",
                obs_decls[0].decl.span if obs_decls else None,
            )
            self._obs_too_large.add(i)
            return []
        obs = self.obs_tuples(agent)
        n = obs.shape[0]
        env = {"obs": obs}
        out = []
        for m, g in enumerate(self.sym.options[i]):
            decl = g.decl
            ctx = Ctx("obs", agent=i, bindings=dict(g.binding))
            self.source_map.options[(i, m)] = decl.name.span or decl.span
            attempts = self.attempts
            if isinstance(decl, ast.ActionDecl) or decl.primitive:
                primitive = self.primitive_action(i, g, decl.name.span or decl.span)
                out.append(
                    model.Option(
                        name=g.label,
                        primitive=True,
                        init=[True] * n,
                        action=[primitive] * n,
                        stop=[1.0] * n,
                        terminal=list(range(n)),
                    )
                )
                continue
            init = np.ones(n, dtype=bool)
            if decl.start:
                init = np.zeros(n, dtype=bool)
                for start in decl.start:
                    init |= table(
                        self.expect(start, ctx, BOOL, "the test after 'start when'"), env, n
                    ).astype(bool)
            action = np.full(n, -1, dtype=np.int64)
            undecided = np.ones(n, dtype=bool)
            for case in decl.policy:
                if case.kind == "initially":
                    self.error("'initially' is not allowed in an option policy", case.span)
                    continue
                cond = (
                    np.ones(n, dtype=bool)
                    if case.cond is None
                    else table(self.expect(case.cond, ctx, BOOL, "the test after 'when'"), env, n).astype(
                        bool
                    )
                )
                ids = self.policy_action(i, case.value, ctx)
                if ids is None:
                    continue
                pick = undecided & cond
                action[pick] = ids
                undecided &= ~cond
            stop = np.zeros(n)
            open_ = np.ones(n, dtype=bool)
            for s in decl.stops:
                cond = table(self.expect(s.cond, ctx, BOOL, "the test after 'stop when'"), env, n).astype(
                    bool
                )
                prob = (
                    np.ones(n)
                    if s.prob is None
                    else table(self.expect(s.prob, ctx, "num", "a stop probability"), env, n)
                )
                pick = open_ & cond
                bad = pick & ~((prob >= 0) & (prob <= 1))  # also NaN
                if s.prob is not None and bad.any():
                    self.error(
                        "a stop probability must be between 0 and 1, but this one is "
                        f"{float(prob[np.flatnonzero(bad)[0]]):g}",
                        s.prob.span,
                    )
                    prob = np.clip(np.nan_to_num(prob), 0.0, 1.0)
                stop[pick] = prob[pick] if np.ndim(prob) else prob
                open_ &= ~cond
            if self.attempts != attempts:
                self.source_map.broken.add((i, m))
            out.append(
                model.Option(
                    name=g.label,
                    primitive=False,
                    init=[bool(x) for x in init],
                    action=[int(x) for x in action],
                    stop=[float(x) for x in stop],
                    terminal=[int(o) for o in np.flatnonzero(stop > 0)],
                )
            )
        return out

    def primitive_action(self, i: int, g: Grounded, span: Span | None) -> int:
        found = self.grounding_index(self.sym.actions[i]).labels.get(g.label)
        if found is not None:
            return found
        action = self.sym.action_decls.get(g.decl.name.name)
        if action is not None and action.name.name in self.sym.broken:  # reported at the action
            self.attempts += 1
            return 0
        if action is not None and self.sym.agent_applies(i, action.agents):
            message, hint = reuse_mismatch(g, action)
            self.error(message, span, hint)
            return 0
        having = [
            self.sym.agents[a]
            for a, acts in enumerate(self.sym.actions)
            if g.label in self.grounding_index(acts).labels
        ]
        self.error(
            f"'{g.label}' is not a primitive action" + (f" of agent {self.sym.agents[i]}" if having else ""),
            span,
            self.sym.suggest(g.decl.name.name, sorted({a.decl.name.name for a in self.sym.actions[i]}))
            or "'option NAME;' runs the primitive action NAME for one step; declare the action first",
        )
        return 0

    def policy_action(self, i: int, value: ast.Value, ctx: Ctx) -> int | None:
        if not isinstance(value, (ast.Name, ast.Call)):
            self.error("an option policy picks a primitive action, e.g. move(depot1)", value.span)
            return None
        ids = self.match_grounded(self.sym.actions[i], value, ctx, "action")
        if ids is None:
            return None
        if len(ids) != 1:
            self.error("the policy must name exactly one action (no '_')", value.span)
            return None
        return ids[0]

    def lower_heuristic(self, i: int, agent: model.Agent) -> list[list[int]] | None:
        decls = [h for h in self.sym.heuristics if self.sym.agent_applies(i, h.agents)]
        if not decls:
            return None
        if len(decls) > 1:
            first = decls[0].span
            self.error(
                f"agent {agent.name} has more than one heuristic",
                decls[1].span,
                f"the first one is at {first.label()}" if first else None,
            )
        decl = decls[0]
        if i in self._obs_too_large:
            return None
        attempts = self.attempts
        self.source_map.heuristics[i] = decl.span
        self.source_map.heuristic_cases[i] = [c.span for c in decl.cases]
        obs = self.obs_tuples(agent)
        n_obs, n_nodes = obs.shape[0], len(agent.options) + 1
        if n_obs * n_nodes > MAX_TABLE:
            self.error(
                f"the heuristic of agent {agent.name} needs a table of {n_obs * n_nodes:,} entries "
                f"(options + 1) x observations; at most {MAX_TABLE:,} are supported",
                decl.span,
            )
            self.source_map.broken_heuristics.add(i)
            return None
        node = np.repeat(np.arange(n_nodes), n_obs)
        env = {"obs": np.tile(obs, (n_nodes, 1)), "last": node - 1, "first": node == 0}
        size = n_nodes * n_obs
        pick = np.full(size, -1, dtype=np.int64)
        picked_by = np.full(size, -1, dtype=np.int64)
        undecided = np.ones(size, dtype=bool)
        ctx = Ctx("obs", agent=i, heuristic=True)
        for k, case in enumerate(decl.cases):
            if case.kind == "initially":
                self.error("use 'when at_start() -> ...' instead of 'initially' in a heuristic", case.span)
                continue
            cond = (
                np.ones(size, dtype=bool)
                if case.cond is None
                else table(self.expect(case.cond, ctx, BOOL, "the test after 'when'"), env, size).astype(bool)
            )
            if not isinstance(case.value, (ast.Name, ast.Call)):
                self.error("a heuristic picks an option, e.g. go_to(depot1)", case.value.span)
                continue
            ids = self.match_grounded(self.sym.options[i], case.value, ctx, "option")
            if ids is None:
                continue
            if len(ids) != 1:
                self.error("the heuristic must name exactly one option (no '_')", case.value.span)
                continue
            chosen = undecided & cond
            pick[chosen] = ids[0]
            picked_by[chosen] = k
            undecided &= ~cond
        self.source_map.heuristic_picks[i] = picked_by.reshape(n_nodes, n_obs)
        if self.attempts != attempts:
            self.source_map.broken_heuristics.add(i)
        return [[int(x) for x in row] for row in pick.reshape(n_nodes, n_obs)]


def _define_uses(
    node: Any, local: set[str], defines: dict[str, ast.DefineDecl]
) -> list[tuple[str, Span | None]]:
    """The definitions an expression uses (names not shadowed by a parameter or quantifier)."""
    out: list[tuple[str, Span | None]] = []
    if isinstance(node, ast.Name) and node.name in defines and node.name not in local:
        out.append((node.name, node.span))
    elif isinstance(node, ast.Call) and node.name in defines:
        out.append((node.name, node.span))
    elif isinstance(node, ast.Match):
        out += [(a, node.span) for a in node.agents if a in defines and a not in local]
    if isinstance(node, ast.Quant):
        return out + _define_uses(node.body, local | {node.var.name}, defines)
    if isinstance(node, ast.Node):
        for name in type(node).model_fields:
            if name != "span":
                out += _define_uses(getattr(node, name), local, defines)
    elif isinstance(node, list):
        for item in node:
            out += _define_uses(item, local, defines)
    return out


def outcomes_span(clause: ast.Clause) -> Span | None:
    """From the first to the last probabilistic outcome of a clause (what a wrong sum is about)."""
    first, last = clause.branches[0].span, clause.branches[-1].span
    if first is None or last is None:
        return None
    return first.model_copy(
        update={"end_line": last.end_line, "end_column": last.end_column, "end": last.end}
    )


BOOL_OPS = frozenset(["==", "!=", "<", "<=", ">", ">=", "and", "or", "not", "a", "after", "first"])


def make_absorbing(compiled: model.CompiledModel, cond: Any) -> None:
    """Make the states where ``cond`` holds terminal, in place: every reward term is 0 there and
    every effect clause's guard is AND-ed with ``not cond``, so nothing changes in them.

    Invariant: in a terminal state no reward is earned and the next state is the state itself,
    so it stays terminal; hence ``cond(s_t)`` says whether the episode ended before step t,
    with no extra state variable (the state space keeps its size). Everything that evaluates
    the IR (engine, compiled kernel, exact evaluator, planners, flat tensors) inherits this."""
    live = fold(["not", cond])
    for term in compiled.rewards:
        term.value = fold(["if", cond, ["c", 0.0], term.value])
    sources = [ae.effects for ae in compiled.action_effects] + [rule.effects for rule in compiled.rules]
    for effects in sources:
        for effect in effects:
            for clause in effect.clauses:
                clause.guard = live if clause.guard is None else fold(["and", live, clause.guard])


def as_condition(ir: Any) -> Any:
    """A condition IR whose value is boolean: a bool state variable (or an 'if' choosing one)
    evaluates to its stored index 0/1, which the engine must not use as a mask."""
    if is_const(ir) or not isinstance(ir, list) or not ir or ir[0] in BOOL_OPS:
        return ir
    return ["==", ir, ["c", 1]]


def first_true(arms: list[tuple[Any, Any]]) -> Any:
    """``if c1 then v1 else if c2 then v2 ... else vn`` (the last condition is not tested), as a
    balanced tree of depth O(log n) instead of a chain of depth n."""
    if len(arms) == 1:
        return arms[0][1]
    mid = len(arms) // 2
    left, right = arms[:mid], arms[mid:]
    return fold(["if", fold_all("or", [c for c, _ in left]), first_true(left), first_true(right)])


def whole(value: Any) -> int | None:
    """The integer a folded constant stands for, or None if it is not a finite whole number."""
    if isinstance(value, (bool, np.bool_, int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        return int(value)
    return None


def plural(n: int, word: str, words: str | None = None) -> str:
    return f"{n} {word if n == 1 else (words or word + 's')}"


def reuse_mismatch(g: Grounded, action: ast.ActionDecl) -> tuple[str, str]:
    """Message and hint for a one-step option ``g`` (``option NAME...;``) that is not one of
    the groundings of the action NAME it reuses: their parameters differ."""
    name = action.name.name
    params = ", ".join(f"{p.name.name} in {p.domain}" for p in action.params)
    fix = f"'option {name}({params});'" if params else f"'option {name};'"
    if not g.decl.params:
        return (
            f"'{name}' takes parameters ({params}); 'option {name};' reuses only an action without parameters",
            f"write {fix} to make each grounding of '{name}' a one-step option",
        )
    if not action.params:
        return f"the action '{name}' takes no parameters", f"write {fix}"
    given = ", ".join(f"{p.name.name} in {p.domain}" for p in g.decl.params)
    return (
        f"the parameters of the one-step option '{name}' ({given}) do not match the action's ({params})",
        f"give the option the action's parameters: {fix}",
    )


def table(ir: Any, env: dict[str, Any], n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(evaluate(ir, env)), (n,)).copy()


def describe(t: str) -> str:
    if t == "num":
        return "a number"
    if t == BOOL:
        return "a condition (true/false)"
    if t == AGENTS:
        return "an agent"
    return f"a value of type {t}"


def fold(node: list[Any]) -> Any:
    """Evaluate ``node`` now if all its operands are constants (same code as the engine)."""
    if node[0] in ("s", "n", "a", "aidx", "o", "after", "first", "g", "tab"):
        return node
    args = node[1:]
    if node[0] == "if":
        if is_const(args[0]):
            return args[1] if args[0][1] else args[2]
        return node
    if node[0] == "and":
        for a, b in ((args[0], args[1]), (args[1], args[0])):
            if is_const(a):
                return b if a[1] else ["c", False]
    if node[0] == "or":
        for a, b in ((args[0], args[1]), (args[1], args[0])):
            if is_const(a):
                return ["c", True] if a[1] else b
    if all(is_const(a) for a in args):
        if node[0] in EXACT and all(type(a[1]) is int for a in args):
            return ["c", EXACT[node[0]](*(a[1] for a in args))]  # exact, never wrapped in int64
        value = evaluate(node, {})
        return ["c", np.asarray(value).item()]
    return node


EXACT: dict[str, Callable[..., int]] = {
    "+": lambda x, y: x + y,
    "-": lambda x, y: x - y,
    "*": lambda x, y: x * y,
    "neg": lambda x: -x,
}
"""Integer operations folded in Python integers: a result over 2^53 is then refused where it is
made (``Lowerer.bounded``), not wrapped around to a wrong value."""


def fold_all(op: str, parts: list[Any], default: Any = None) -> Any:
    if not parts:
        return ["c", default]
    if len(parts) > CHAIN_LIMIT:  # a balanced tree: the engine evaluates IR recursively
        mid = len(parts) // 2
        return fold([op, fold_all(op, parts[:mid]), fold_all(op, parts[mid:])])
    result = parts[0]
    for p in parts[1:]:
        result = fold([op, result, p])
    return result


_ = math
