"""The compiled model: a numeric artifact with explicit index tables and no AST inside.

Everything a solver, simulator or code generator needs is here, in integers and floats:

* ``variables``: the flat list of state variables (families expanded: ``at[r1]``), each with
  its value labels; a state is one integer per variable (the value's index), batched as a
  2-D ``int64`` array ``(batch, n_vars)``. Range values are stored as ``value - lo``.
* ``agents``: per agent its grounded primitive actions, its observation variables (an
  observation tuple is indexed mixed-radix, last variable fastest), and its options as tables
  over the observation tuples (initiation mask, action, termination probability).
* Dynamics, observations and rewards as expression IR (see :mod:`macdec_dsl.ir`) evaluated
  with numpy by :mod:`macdec_dsl.engine`.

Invariants (checked by ``validate``): every index in an IR node or table is in range;
probabilities in tables lie in [0, 1]; ``terminal`` is exactly ``{o : stop[o] > 0}``.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import MacdecError

FORMAT = "macdec-model"
VERSION = 1
MAX_HORIZON = 100_000
"""The longest horizon macdec plans or simulates, in primitive steps: every step of it is
simulated, evaluated or planned, so a longer one would run for hours (issue 20's budgets)."""


def horizon_problem(horizon: object) -> str | None:
    """Why ``horizon`` is not a usable horizon (None when it is)."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        return f"the horizon must be a positive integer, not {shown(repr(horizon))}"
    if horizon > MAX_HORIZON:
        return f"the horizon {shown(f'{horizon:,}')} is over the limit of {MAX_HORIZON:,} primitive steps"
    return None


IR = Any  # a JSON value: nested lists, see macdec_dsl.ir


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class Variable(Strict):
    name: str
    family: str
    values: list[str]
    offset: int = 0  # numeric value = stored index + offset (ranges); 0 for enums/bools
    kind: Literal["enum", "bool", "range"]


class Option(Strict):
    """An option of one agent as tables over that agent's observation tuples."""

    name: str  # grounded label, e.g. "go_to(depot1)"
    primitive: bool
    init: list[bool]
    action: list[int]  # primitive action index per observation tuple, -1 where undefined
    stop: list[float]  # termination probability after receiving each observation tuple
    terminal: list[int]  # observation tuples with stop > 0, ascending


class ObsVariable(Strict):
    name: str
    values: list[str]


class Agent(Strict):
    name: str
    actions: list[str]
    observations: list[ObsVariable]
    options: list[Option]
    heuristic: list[list[int]] | None = None
    """Heuristic policy as a finite-state controller: ``heuristic[node][obs]`` is the next
    option; node 0 is the start (fed the initial observation), node k+1 is "option k just
    terminated". -1 marks a combination the heuristic does not define."""

    @property
    def n_obs(self) -> int:
        return math.prod(len(v.values) for v in self.observations)


class Write(Strict):
    var: int
    value: IR  # value IR (stored index) or a distribution IR ["dist"|"uniform", ...]


class Branch(Strict):
    prob: IR  # probability IR; ["c", 1.0] for a deterministic outcome
    writes: list[Write]


class Clause(Strict):
    guard: IR | None
    branches: list[Branch]


class Effect(Strict):
    """The first clause whose guard holds applies; one of its branches is drawn."""

    clauses: list[Clause]


class ActionEffects(Strict):
    agent: int
    action: int
    effects: list[Effect]


class RuleEffects(Strict):
    name: str
    effects: list[Effect]


def action_label(agent: str, action: str) -> str:
    """How errors name an agent's action effects: ``r1:move(depot1)``."""
    return f"{agent}:{action}"


def rule_label(name: str) -> str:
    """How errors name a rule's effects: ``rule push(r1, dropoff)``."""
    return f"rule {name}"


class ObsCase(Strict):
    cond: IR | None
    value: IR


class ObsFunction(Strict):
    """Observation variables ``members`` = [(agent, obs var index), ...], drawn jointly.

    The value of a case is over the product of the members' domains (mixed radix, last member
    fastest); a language ``observe`` has one member, an imported correlated joint observation
    has one member per agent. First matching case, evaluated in the next state s'.
    ``initial`` is used at t = 0 (evaluated on s0 with no action); None means "evaluate the
    cases on s0 with no action taken"."""

    members: list[tuple[int, int]]
    cases: list[ObsCase]
    initial: IR | None = None


class InitGroup(Strict):
    """A joint distribution over ``vars``: rows of (value indices, probability)."""

    vars: list[int]
    table: list[tuple[list[int], float]]


class RewardTerm(Strict):
    name: str
    value: IR


class TerminalState(Strict):
    """The states where the episode is over (``terminal when COND;``): ``cond`` is condition IR
    over the state (``["s", v]`` references, no action), ``text`` its source text.

    The compiler has already made these states absorbing and reward-free in the IR (every
    effect clause and every reward term is guarded by ``not cond``), so the engine, the exact
    evaluator and the planners need nothing more; the simulators read ``cond`` to report when
    an episode ended and to tell the controllers that the task is over."""

    cond: IR
    text: str


class CompiledModel(Strict):
    """See the module docstring. ``tables`` holds dense arrays referenced by ``["tab"]`` and
    ``["dtab"]`` IR nodes (imported flat models); they are saved in an ``.npz`` beside the JSON."""

    format: Literal["macdec-model"] = "macdec-model"
    version: int = VERSION
    name: str
    source: str
    source_hash: str
    horizon: int
    discount: float
    variables: list[Variable]
    agents: list[Agent]
    init: list[InitGroup]
    action_effects: list[ActionEffects]
    rules: list[RuleEffects]
    observations: list[ObsFunction]
    rewards: list[RewardTerm]
    tables: dict[str, Any] = {}
    terminal_state: TerminalState | None = None
    """Where the episode ends early (see :class:`TerminalState`); None for a domain without
    ``terminal`` (and then left out of the file and of the hash)."""
    parameters: dict[str, str] = {}
    """The values of the domain's parameters the model was built with (name -> value as source
    text, e.g. ``{"agents": "{r1, r2}"}``); empty for a domain without parameters (and then left
    out of the file and of the hash, which a policy records: models of two instances differ)."""

    # -- sizes -----------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Exact size of the flat state space (a Python big integer)."""
        return math.prod(len(v.values) for v in self.variables)

    @property
    def n_joint_actions(self) -> int:
        return math.prod(len(a.actions) for a in self.agents)

    def var_index(self, name: str) -> int:
        for i, v in enumerate(self.variables):
            if v.name == name:
                return i
        raise KeyError(name)

    def content_hash(self) -> str:
        """Hash of the compiled content; policies record it to refuse a mismatched model.

        Dense tables are hashed by their bytes (as float64, with their shapes), never turned into
        lists, so the hash is cheap for big imported models and the same whether ``tables``
        holds nested lists or numpy arrays (a model saved with an ``.npz`` sidecar and loaded
        back has the hash it had in memory). A model without tables hashes its JSON dump."""
        # ``source`` (the path the model was compiled from) is left out: the same domain compiled
        # from another folder is the same model
        unset = _unset(self)
        if not self.tables:
            data = self.model_dump(mode="json", exclude={"source", *unset})
        else:
            data = self.model_dump(mode="json", exclude={"tables", "source", *unset})
            data["tables"] = {name: _table_digest(value) for name, value in sorted(self.tables.items())}
        blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()

    def summary(self) -> dict[str, Any]:
        return {
            "domain": self.name,
            "horizon": self.horizon,
            "discount": self.discount,
            "agents": [a.name for a in self.agents],
            "state_variables": len(self.variables),
            "states": self.n_states,
            "joint_actions": self.n_joint_actions,
            "per_agent": [
                {
                    "agent": a.name,
                    "actions": len(a.actions),
                    "observations": a.n_obs,
                    "options": [
                        {"name": o.name, "terminal_observations": len(o.terminal)} for o in a.options
                    ],
                }
                for a in self.agents
            ],
            "source_hash": self.source_hash,
            **({"parameters": dict(self.parameters)} if self.parameters else {}),
            **({"terminal_when": self.terminal_state.text} if self.terminal_state else {}),
        }


def _unset(model: CompiledModel) -> set[str]:
    """The optional fields ``model`` leaves unset: left out of its file and its hash, so models of
    domains that do not use them keep the hash (and the file) they had before the fields existed."""
    return ({"parameters"} if not model.parameters else set()) | (
        {"terminal_state"} if model.terminal_state is None else set()
    )


def _table_digest(value: Any) -> dict[str, Any]:
    arr = np.ascontiguousarray(np.asarray(value, dtype=np.float64))
    return {
        "shape": list(arr.shape),
        "sha256": hashlib.sha256(arr.reshape(-1).view(np.uint8).data).hexdigest(),
    }


TABLES_KEY = "tables_file"
"""JSON key naming the ``.npz`` sidecar that holds ``model.tables`` (file name and sha256)."""


def tables_path(path: str | Path) -> Path:
    """The sidecar of a model file: ``x.model.json`` -> ``x.model.npz`` (same folder)."""
    path = Path(path)
    return path.with_suffix(".npz") if path.suffix == ".json" else path.with_name(path.name + ".npz")


def save_model(model: CompiledModel, path: str | Path) -> None:
    """Write the model as versioned JSON, atomically (no half-written file on error).

    Dense tables (imported flat models) are not put in the JSON: they go to an ``.npz`` file
    beside it (:func:`tables_path`, ``numpy.savez_compressed``, float64), which the JSON names
    together with its sha256; :func:`load_model` refuses a sidecar whose hash differs. The
    sidecar is written (atomically) before the JSON that references it.
    """
    path = Path(path)
    data = model.model_dump(mode="json", exclude={"tables"} | _unset(model))
    if model.tables:
        sidecar = tables_path(path)
        arrays: dict[str, Any] = {
            name: np.asarray(value, dtype=np.float64) for name, value in model.tables.items()
        }
        with _replacing(sidecar) as handle:
            np.savez_compressed(handle, **arrays)  # float64 arrays: nothing is pickled
        data[TABLES_KEY] = {"file": sidecar.name, "sha256": _file_sha256(sidecar)}
    text = json.dumps(data, sort_keys=False, separators=(",", ":"))
    write_atomic(path, text + "\n")


def load_model(path: str | Path) -> CompiledModel:
    """Load and validate a model file (and its ``.npz`` table sidecar); never runs code from the file."""
    path = Path(path)
    data = read_json(path, "model")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MacdecError(f"{path} is not a macdec model file")
    if type(data.get("version")) is not int or data.get("version") != VERSION:
        raise MacdecError(
            f"{path}: model format version {shown(data.get('version'))} is not supported (expected {VERSION})"
        )
    ref = data.pop(TABLES_KEY, None)
    tables = _load_tables(path, ref) if ref is not None else None
    if tables is not None and data.get("tables"):
        raise MacdecError(f"{path}: invalid model file: tables given both inline and in {ref['file']}")
    try:
        # strict: no coercion (``true`` is not 1, ``3.0`` or ``"3"`` is not an integer); through
        # JSON so that arrays are accepted where the schema has tuples
        model = CompiledModel.model_validate_json(json.dumps(data), strict=True)
    except ValidationError as exc:
        raise MacdecError(
            f"{path}: invalid model file: {exc.errors()[0]['msg']} at {shown(exc.errors()[0]['loc'], 120)}"
        ) from None
    if tables is not None:
        model.tables = tables
    from .validate import validate_model

    validate_model(model, str(path))
    return model


MAX_JSON_DEPTH = 180
"""Deepest nesting of lists and objects accepted in a model or policy file (expressions are at
most ``validate.MAX_IR_DEPTH`` deep; real files stay far below)."""


def shown(value: Any, limit: int = 60) -> str:
    """``value`` as a message shows a value read from a file: ``str``, cut to ``limit`` characters."""
    text = str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_json(
    path: Path, what: str, max_bytes: int | None = None, precheck: Callable[[Any], None] | None = None
) -> Any:
    """The JSON value of the file ``path`` (a ``what`` file), refused with a MacdecError when it
    cannot be read or parsed, is larger than ``max_bytes`` (checked before reading) or is nested
    more than MAX_JSON_DEPTH deep (no RecursionError). ``precheck`` sees the parsed value first
    (for budgets that are cheaper to check than the depth)."""
    too_deep = False
    try:
        if max_bytes is not None and (size := path.stat().st_size) > max_bytes:
            raise MacdecError(
                f"{path}: the {what} file has {size:,} bytes; at most {max_bytes:,} are read"
                f" ({max_bytes / 2**20:g} MiB)"
            )
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # ValueError: not JSON, not UTF-8, a 4,300-digit integer
        why = shown(exc, 300)
        if "integer string conversion" in why:
            why = "it holds an integer of more than 4,300 digits"
        raise MacdecError(f"cannot read {what} {path}: {why}") from None
    except RecursionError:  # the parser's own limit (about 1,000 levels)
        too_deep = True
    if not too_deep and precheck is not None:
        precheck(data)
    if too_deep or json_depth(data, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise MacdecError(f"{path}: invalid {what} file: JSON nested more than {MAX_JSON_DEPTH} levels deep")
    return data


def json_depth(data: Any, limit: int) -> int:
    """Nesting depth of a JSON value (a scalar has depth 0), computed level by level without
    recursion; the walk stops as soon as the depth exceeds ``limit``."""
    deepest = 0
    level = [data] if isinstance(data, (list, dict)) else []
    while level:
        deepest += 1
        if deepest > limit:
            return deepest
        below: list[Any] = []
        for value in level:
            items = value.values() if isinstance(value, dict) else value
            below.extend([item for item in items if isinstance(item, (list, dict))])
        level = below
    return deepest


def _load_tables(path: Path, ref: Any) -> dict[str, np.ndarray]:
    """The tables of the sidecar named by ``ref`` ({"file", "sha256"}), checked against its hash."""
    if (
        not isinstance(ref, dict)
        or set(ref) != {"file", "sha256"}
        or not isinstance(ref["file"], str)
        or not isinstance(ref["sha256"], str)
    ):
        raise MacdecError(f"{path}: invalid model file: {TABLES_KEY} must be {{'file': name, 'sha256': hex}}")
    name = ref["file"]
    if not name or Path(name).name != name or name in (".", ".."):
        raise MacdecError(
            f"{path}: invalid model file: table file {name!r} must be a file name beside the model"
        )
    sidecar = path.parent / name
    try:
        blob = sidecar.read_bytes()
    except OSError as exc:
        raise MacdecError(f"cannot read the tables of model {path}: {exc}") from None
    if hashlib.sha256(blob).hexdigest() != ref["sha256"]:
        raise MacdecError(f"{sidecar} does not match model {path} (sha256 differs); recompile the model")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
            tables = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise MacdecError(f"{sidecar}: invalid table file: {exc}") from None
    for key, arr in tables.items():
        if arr.dtype.kind not in "fiub":
            raise MacdecError(f"{sidecar}: table {key!r} is not numeric ({arr.dtype})")
        arr.setflags(write=False)
    return tables


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


FILE_MODE = 0o644


@contextmanager
def _replacing(path: Path) -> Iterator[BinaryIO]:
    """A binary temp file beside ``path`` that replaces it (mode 0o644) when the block succeeds;
    on any error the temp file is removed and ``path`` is left as it was. An OSError of the file
    system (full disk, no permission, read-only, a missing or unwritable folder) is raised naming
    ``path`` itself, not the temp file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise _naming(exc, path) from exc
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException as exc:
        with suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno is not None:
            raise _naming(exc, path) from exc
        raise


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` (same errno, hence same subclass) about ``path``."""
    return OSError(exc.errno, exc.strerror or os.strerror(exc.errno or 0), str(path))


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically: all of it or nothing; the file gets mode 0o644."""
    with _replacing(Path(path)) as handle:
        handle.write(text.encode("utf-8"))
