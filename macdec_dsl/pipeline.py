"""pipeline: the library API that the ``macdec`` command line is a thin layer over.

Each function is one stage with a typed input and output::

    load(path)             -> Loaded              (parse + include expansion)
    check(loaded)          -> list[Diagnostic]    (name resolution, types, semantics)
    compile_domain(loaded) -> CompiledModel       (grounding, unrolling, IR)
    checked_model(loaded)  -> (warnings, CompiledModel)  (check + compile, lowering once)
    compile_path(path)     -> CompiledModel       (all three; raises on any error)
    load_model_any(path)   -> CompiledModel       (.mdp, .dpomdp[.gz] or a compiled .json model)
    export_dpomdp(model)   -> Exported            (the flat Dec-POMDP as .dpomdp text)

Bad input is reported by raising :class:`~macdec_dsl.errors.MacdecError` carrying the source
texts, so ``exc.render()`` shows the offending lines. The checker and the lowering pass are
imported lazily: importing this module (and so ``macdec --help``) stays cheap.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from . import ast
from .errors import Diagnostic, MacdecError, sorted_diagnostics
from .load import Loaded, load_file

if TYPE_CHECKING:
    from .dpomdp.flat import FlatModel
    from .model import CompiledModel

__all__ = [
    "DPOMDP_HORIZON",
    "AnyModel",
    "Exported",
    "Loaded",
    "Outline",
    "check",
    "checked_model",
    "compile_domain",
    "compile_path",
    "ensure_valid",
    "errors_in",
    "export_dpomdp",
    "flat_model",
    "load",
    "load_any",
    "load_model_any",
    "model_kind",
    "model_stem",
    "outline",
]


def load(path: str | Path, settings: Sequence[str] = ()) -> Loaded:
    """Parse a domain (or instance) file and splice in its includes; ``settings`` are ``NAME=VALUE``
    texts giving the domain's parameters values (``--set``). Raises :class:`MacdecError`."""
    return load_file(path, settings)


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


def compile_path(path: str | Path, settings: Sequence[str] = ()) -> CompiledModel:
    """Load, check and compile one domain file; raises :class:`MacdecError` on any error."""
    return checked_model(load(path, settings))[1]


def checked_model(loaded: Loaded) -> tuple[list[Diagnostic], CompiledModel]:
    """Check a loaded program and compile it, lowering it once (the checks' own model): the
    warnings and the model; raises :class:`MacdecError` with every diagnostic on an error."""
    from .check import check_and_lower

    diagnostics, model = check_and_lower(loaded)
    if errors_in(diagnostics) or model is None:
        raise MacdecError(diagnostics, loaded.sources)
    return diagnostics, model


# ---- any model file: a domain, a Dec-POMDP benchmark or a compiled model ----------------------

DPOMDP_HORIZON = 2
"""The horizon given to an imported ``.dpomdp`` file (which has none of its own) by default."""

_KINDS = {".mdp": "mdp", ".dpomdp": "dpomdp", ".json": "json"}


def model_kind(path: str | Path) -> str:
    """``"mdp"`` (a domain), ``"dpomdp"`` (``.dpomdp`` / ``.dpomdp.gz``) or ``"json"`` (a compiled
    model); raises :class:`MacdecError` for any other file name."""
    name = Path(path).name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    kind = _KINDS.get(Path(name).suffix)
    if kind is None:
        raise MacdecError(
            f"{path}: unknown kind of model file; expected a domain (.mdp), a Dec-POMDP "
            "(.dpomdp or .dpomdp.gz) or a compiled model (.json)"
        )
    return kind


def model_stem(path: str | Path) -> str:
    """The file name without its model suffixes: ``x.dpomdp.gz``, ``x.model.json``, ``x.mdp`` -> ``x``."""
    name = Path(path).name
    for suffix in (".gz", ".dpomdp", ".json", ".policy", ".model", ".mdp"):
        if name.lower().endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
    return name


@dataclass(frozen=True)
class AnyModel:
    """What :func:`load_any` returns: the model, the kind of file it came from, and the
    checker's warnings (with the sources to render them) for a domain file."""

    model: CompiledModel
    kind: str
    warnings: list[Diagnostic]
    sources: dict[str, str]


def load_any(path: str | Path, horizon: int | None = None, settings: Sequence[str] = ()) -> AnyModel:
    """Like :func:`load_model_any`, also returning the checker's warnings of a domain file."""
    kind = model_kind(path)
    if settings and kind != "mdp":
        raise MacdecError(
            f"--set gives values to a domain's parameters, but {path} is not a domain (.mdp); "
            "set them when compiling the domain"
        )
    from .model import horizon_problem

    if horizon is not None and (problem := horizon_problem(horizon)) is not None:
        raise MacdecError(problem)
    warnings: list[Diagnostic] = []
    sources: dict[str, str] = {}
    if kind == "mdp":
        loaded = load(path, settings)
        sources = loaded.sources
        warnings, model = checked_model(loaded)
    elif kind == "dpomdp":
        from .dpomdp import dpomdp_to_model

        # the tables stay numpy arrays (no copy into lists): big files are hundreds of MB
        model = dpomdp_to_model(path, horizon=DPOMDP_HORIZON if horizon is None else horizon, as_lists=False)
    else:
        from .model import load_model

        model = load_model(path)
    if horizon is not None and horizon != model.horizon:
        # a new object, not a changed one: the checks ran (and cached a runtime for) this one
        model = model.model_copy(update={"horizon": horizon})
    return AnyModel(model=model, kind=kind, warnings=warnings, sources=sources)


def load_model_any(
    path: str | Path, horizon: int | None = None, settings: Sequence[str] = ()
) -> CompiledModel:
    """The compiled model of any model file, chosen by its name:

    * ``.mdp``: a domain, loaded, checked and compiled (errors raise :class:`MacdecError`
      carrying the sources, so ``exc.render()`` shows the offending lines);
    * ``.dpomdp`` / ``.dpomdp.gz``: a flat Dec-POMDP (MADP format), imported with horizon
      ``horizon`` (default :data:`DPOMDP_HORIZON`), its options the primitive actions;
    * ``.json``: a compiled model file (:func:`macdec_dsl.model.load_model`).

    ``horizon``, when given, becomes the model's horizon whatever the kind of file (it is part
    of the model: a policy records the hash of the model it was made for). ``settings``
    (``NAME=VALUE`` texts, a domain file only) give the domain's parameters values.
    """
    return load_any(path, horizon, settings).model


# ---- export: a model's flat Dec-POMDP ----------------------------------------------------------


def flat_model(model: CompiledModel) -> FlatModel:
    """The model's flat Dec-POMDP over its primitive actions (:func:`macdec_dsl.flat.flat_tensors`;
    raises :class:`MacdecError` when the model is too large for tensors).

    Names: agents and actions as in the model; a flat state is named by its variables' values
    joined with ``_`` (``left`` for one variable), an observation tuple likewise (``none`` for
    an agent without observation variables)."""
    import itertools

    from .dpomdp.flat import FlatModel
    from .flat import flat_tensors

    tensors = flat_tensors(model)
    states = tuple(
        "_".join(var.values[int(k)] for var, k in zip(model.variables, row, strict=True)) or "s0"
        for row in tensors.states.tolist()
    )
    observations = []
    for agent in model.agents:
        labels = [[f"{v.values[k]}" for k in range(len(v.values))] for v in agent.observations]
        observations.append(tuple("_".join(combo) or "none" for combo in itertools.product(*labels)))
    return FlatModel(
        agents=tuple(a.name for a in model.agents),
        states=states,
        actions=tuple(tuple(a.actions) for a in model.agents),
        observations=tuple(observations),
        discount=model.discount,
        b0=tensors.b0,
        T=tensors.T,
        O=tensors.O,
        R=tensors.R,
    )


@dataclass(frozen=True)
class Exported:
    """What :func:`export_dpomdp` returns: the text, the flat model it holds, and notes on what the
    format could not keep (options, an informative initial observation)."""

    text: str
    flat: FlatModel
    notes: list[str]


def export_dpomdp(model: CompiledModel, comment: str | None = None) -> Exported:
    """The model as ``.dpomdp`` text (:func:`macdec_dsl.dpomdp.write_dpomdp` of :func:`flat_model`)."""
    from .dpomdp.write import write_dpomdp
    from .planners.common import initial_joint

    flat = flat_model(model)
    notes = []
    multi = [a.name for a in model.agents if any(not o.primitive for o in a.options)]
    if multi:
        notes.append(
            f"the options of {', '.join(multi)} are not exported: a .dpomdp file holds the "
            "Dec-POMDP over the primitive actions"
        )
    obs0, _ = initial_joint(model)
    if obs0.shape[0] > 1:
        notes.append(
            "the initial observation depends on the initial state; a .dpomdp file has no initial "
            "observation, so that information is not exported"
        )
    header = f"{model.name}: {model.n_states:,} states; horizon {model.horizon} in the source model"
    text = write_dpomdp(flat, comment=header if comment is None else f"{comment}\n{header}")
    return Exported(text=text, flat=flat, notes=notes)


# ---- a cheap outline of a program, without compiling it ----------------------------------------


@dataclass(frozen=True)
class Outline:
    """What ``macdec check`` reports on success: the domain's name and its sizes."""

    domain: str
    agents: list[str]
    state_variables: int
    """State variables with families expanded (``at[agents]`` counts once per agent)."""
    parameters: dict[str, str] | None = None
    """The parameters' values (name -> value as text), when the domain has parameters."""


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
    return Outline(
        domain=domain, agents=agents, state_variables=count, parameters=dict(loaded.parameters) or None
    )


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
