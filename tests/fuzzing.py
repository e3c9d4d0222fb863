"""Mutation fuzzing of everything macdec reads: domain sources, compiled models and policies.

Shared by ``tests/test_fuzz.py`` (a short, derandomised run in CI) and ``bench/fuzz.py`` (the
long campaign). A mutant is made from a seed file by one to three mutation operators drawn from
``random.Random(f"{seed}:{kind}:{index}")``, so ``(seed, kind, index)`` reproduces it exactly;
it is then run in-process through what a user runs on such a file, and judged:

* ``accepted``: every stage succeeded and the result passed the independent checks below;
* ``refused``: a :class:`MacdecError` whose every diagnostic is usable: for a source, a
  ``file:line:col`` position in a file that was read; for a JSON file, a one-paragraph message
  naming the file;
* ``internal``: any other exception (the CLI's exit 3, "bug in macdec");
* ``unpositioned``: a source diagnostic without a position, or a JSON message that does not
  say which file or is not a short message;
* ``wrong``: accepted, but the result breaks an invariant that can be checked independently
  of the validator: a compiled domain the validator refuses, transition or observation rows
  that are not distributions, a non-finite or out-of-bounds value of a policy.

The bad statuses are ``internal``, ``unpositioned`` and ``wrong`` (and ``timeout`` in the
campaign): each outcome of one of them carries the mutant's bytes as its reproducer.
"""

from __future__ import annotations

import json
import math
import random
import re
import shutil
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from macdec_dsl.check import run_checks
from macdec_dsl.errors import Diagnostic, MacdecError, render_all
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.flat import flat_tensors
from macdec_dsl.load import load_file
from macdec_dsl.lower import compile_program
from macdec_dsl.model import MAX_HORIZON, CompiledModel, load_model, save_model
from macdec_dsl.policy import Policy, controllers, heuristic_policy, load_policy, save_policy
from macdec_dsl.simulate import simulate
from macdec_dsl.validate import validate_model

REPO_ROOT = Path(__file__).resolve().parent.parent
DOMAINS = REPO_ROOT / "domains"
KINDS = ("source", "model", "policy")
BAD = ("internal", "unpositioned", "wrong", "timeout")
FLAT_LIMIT = 5_000  # states x joint actions for which the flat tensors are built and checked
TOL = 1e-6
EVAL_STEPS = 200  # steps over which an accepted policy is evaluated

# ============================================================================ source mutations
TOKEN = re.compile(
    r"//[^\n]*"  # comment
    r'|"[^"\n]*"'  # string
    r"|[0-9]+\.[0-9]+(?:[eE][-+]?[0-9]+)?|[0-9]+(?:[eE][-+]?[0-9]+)?"  # number
    r"|[A-Za-z_][A-Za-z0-9_]*"  # name or keyword
    r"|:=|->|\.\.|==|!=|<=|>="  # two-character operators
    r"|\s+"  # layout
    r"|.",  # any other character
    re.S,
)

# Tokens that are not in the files but probe the edges: huge and non-finite numbers, zero,
# keywords and builtins where names are expected, stray brackets.
EDGE_TOKENS = [
    "0",
    "0.0",
    "-1",
    "2.5",
    "1e999",
    "99999999999999999999",
    "3000",
    "1/0",
    "true",
    "agents",
    "self",
    "_",
    "uniform",
    "not",
    "if",
    "..",
    "==",
    "(",
    ")",
    "{",
    "}",
    ",",
    ";",
    "does(self, _)",
    "at_start()",
    "after(_)",
    'include "x.mdp";',
    "forall(a in agents: true)",
]
EDGE_NUMBERS = [
    "0",
    "1",
    "-1",
    "2",
    "0.5",
    "1.0000000001",
    "46",
    "500",
    "501",
    "9999",
    "100000",
    "100001",
    "9007199254740993",
    "99999999999999999999",
    "1e308",
    "1e999",
    "1" + "0" * 4400,
]
JUNK = [
    b"\x00",
    b"\xff",
    b"\xe9",
    b"\xc3",
    b"\xef\xbb\xbf",  # a byte order mark
    "\u202e".encode(),  # right-to-left override
    "\u00e9".encode(),
    "\U0001f916".encode(),
    b"\r",
    b"\t",
    b"\x1b[2J",
    b"\\",
    b'"',
    b"/*",
    b"//",
]


def tokenize(text: str) -> list[str]:
    tokens = TOKEN.findall(text)
    assert "".join(tokens) == text
    return tokens


def _kind(token: str) -> str:
    if token[0].isalpha() or token[0] == "_":
        return "name"
    if token[0].isdigit():
        return "number"
    return token


def _live(tokens: list[str]) -> list[int]:
    return [k for k, t in enumerate(tokens) if t and not t.isspace() and not t.startswith("//")]


def mutate_source(text: str, rng: random.Random) -> tuple[bytes, list[str]]:
    """One to three operators on the tokens, lines or bytes of ``text``; the mutant's bytes."""
    ops: list[str] = []
    data: bytes | None = None
    tokens = tokenize(text)
    for _ in range(rng.randint(1, 3)):
        op = rng.choice(SOURCE_OPS)
        if data is not None and op not in ("junk", "truncate"):
            op = rng.choice(["junk", "truncate"])  # after a byte-level edit, stay at byte level
        ops.append(op)
        live = _live(tokens) or [0]
        i = rng.choice(live)
        if op == "delete":
            tokens[i] = ""
        elif op == "duplicate":
            tokens[i] = f"{tokens[i]} {tokens[i]}"
        elif op == "swap":
            j = live[(live.index(i) + 1) % len(live)]
            tokens[i], tokens[j] = tokens[j], tokens[i]
        elif op == "replace":
            tokens[i] = tokens[rng.choice(live)]
        elif op == "replace_same_kind":
            pool = [k for k in live if tokens[k] and _kind(tokens[k]) == _kind(tokens[i] or "x")] or live
            tokens[i] = tokens[rng.choice(pool)]
        elif op == "edge":
            tokens[i] = rng.choice(EDGE_TOKENS)
        elif op == "number":
            numbers = [k for k in live if tokens[k][:1].isdigit()] or live
            tokens[rng.choice(numbers)] = rng.choice(EDGE_NUMBERS)
        elif op in ("delete_line", "duplicate_line", "swap_lines"):
            lines = "".join(tokens).splitlines(keepends=True) or [""]
            a, b = rng.randrange(len(lines)), rng.randrange(len(lines))
            if op == "delete_line":
                del lines[a]
            elif op == "duplicate_line":
                lines.insert(a, lines[a])
            else:
                lines[a], lines[b] = lines[b], lines[a]
            tokens = tokenize("".join(lines))
        else:
            raw = data if data is not None else "".join(tokens).encode("utf-8")
            at = rng.randrange(len(raw) + 1)
            if op == "junk":
                junk = rng.choice(JUNK) if rng.random() < 0.7 else bytes(rng.randrange(256) for _ in range(4))
                data = raw[:at] + junk + raw[at:]
            else:  # truncate
                data = raw[:at]
    return (data if data is not None else "".join(tokens).encode("utf-8")), ops


SOURCE_OPS = [
    "delete",
    "duplicate",
    "swap",
    "replace",
    "replace_same_kind",
    "edge",
    "number",
    "number",
    "delete_line",
    "duplicate_line",
    "swap_lines",
    "junk",
    "truncate",
]

# ============================================================================ JSON mutations
SCALARS: list[Any] = [
    0,
    1,
    -1,
    2,
    0.5,
    -0.5,
    1.5,
    1e-12,
    1e308,
    -1e308,
    float("nan"),
    float("inf"),
    float("-inf"),
    10**30,
    2**53 + 1,
    True,
    False,
    None,
    "",
    "x",
    "0",
    "listen",
    [],
    {},
    [0],
    {"x": 1},
]


def _containers(data: Any, rng: random.Random, want: Callable[[Any], bool]) -> tuple[Any, Any] | None:
    """A random (container, key) whose value satisfies ``want``, found by random descent."""
    for _ in range(30):
        parent, key, node, depth = None, None, data, 0
        while True:
            if parent is not None and want(node) and rng.random() < min(0.35, 0.08 * depth):
                return parent, key  # rarely at the top: the format's own keys are few
            depth += 1
            if isinstance(node, dict) and node:
                key = rng.choice(list(node))
            elif isinstance(node, list) and node:
                key = rng.randrange(len(node))
            else:
                break
            parent, node = node, node[key]
        if parent is not None and want(node):
            return parent, key
    return None


def _is_number(x: Any) -> bool:
    return type(x) in (int, float)


def _nested(value: Any, depth: int, rng: random.Random) -> Any:
    for _ in range(depth):
        value = [value] if rng.random() < 0.5 else {"x": value}
    return value


def mutate_json(data: Any, rng: random.Random) -> tuple[Any, list[str]]:
    """One to three operators on a parsed JSON value (mutated in place; also returned)."""
    ops: list[str] = []
    for _ in range(rng.randint(1, 3)):
        op = rng.choice(JSON_OPS)
        ops.append(op)
        if op == "number":
            spot = _containers(data, rng, _is_number)
            if spot is None:
                continue
            parent, key = spot
            x = parent[key]
            parent[key] = rng.choice(
                [
                    x + 1,
                    x - 1,
                    -x,
                    x * 2,
                    x / 2,
                    x + 1e-7,
                    0,
                    rng.choice([s for s in SCALARS if _is_number(s)]),
                    rng.randint(-5, 50),
                ]
            )
        elif op == "type":
            spot = _containers(data, rng, lambda _: True)
            if spot is not None:
                parent, key = spot
                parent[key] = rng.choice(SCALARS)
        elif op == "drop_key":
            spot = _containers(data, rng, lambda v: isinstance(v, dict) and bool(v))
            if spot is not None:
                target = spot[0][spot[1]]
                del target[rng.choice(list(target))]
            elif isinstance(data, dict) and data:
                del data[rng.choice(list(data))]
        elif op == "extra_key":
            spot = _containers(data, rng, lambda v: isinstance(v, dict))
            target = spot[0][spot[1]] if spot is not None else data
            if isinstance(target, dict):
                target[rng.choice(["x", "next", "option", "0", "-1", "7"])] = rng.choice(SCALARS)
        elif op == "nest":
            spot = _containers(data, rng, lambda _: True)
            if spot is not None:
                parent, key = spot
                depth = rng.choice([1, 1, 2, 3, 127, 129, 179, 181, 300])
                parent[key] = _nested(parent[key], depth, rng)
        elif op in ("shuffle", "drop_item", "duplicate_item"):
            spot = _containers(data, rng, lambda v: isinstance(v, list) and bool(v))
            if spot is None:
                continue
            items = spot[0][spot[1]]
            if op == "shuffle":
                rng.shuffle(items)
            elif op == "drop_item":
                del items[rng.randrange(len(items))]
            else:
                k = rng.randrange(len(items))
                items.insert(k, json.loads(json.dumps(items[k])))
        else:  # swap two subtrees
            a = _containers(data, rng, lambda _: True)
            b = _containers(data, rng, lambda _: True)
            if a is not None and b is not None:
                va, vb = a[0][a[1]], b[0][b[1]]
                if va is not vb and not _contains(va, vb) and not _contains(vb, va):
                    a[0][a[1]], b[0][b[1]] = vb, va
    return data, ops


def _contains(outer: Any, inner: Any) -> bool:
    stack = [outer]
    while stack:
        node = stack.pop()
        if node is inner:
            return True
        if isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return False


JSON_OPS = [
    "number",
    "number",
    "number",
    "type",
    "drop_key",
    "extra_key",
    "nest",
    "shuffle",
    "drop_item",
    "duplicate_item",
    "swap",
]


def json_bytes(data: Any, rng: random.Random) -> tuple[bytes, list[str]]:
    """The mutant as file bytes; now and then damaged as text (truncated, a junk byte)."""
    text = json.dumps(data, separators=(",", ":")).encode("utf-8")
    roll = rng.random()
    if roll < 0.05:
        return text[: rng.randrange(len(text) + 1)], ["truncate"]
    if roll < 0.08:
        at = rng.randrange(len(text) + 1)
        return text[:at] + rng.choice(JUNK) + text[at:], ["junk"]
    if roll < 0.10:  # an integer longer than Python's parser takes (4,300 digits)
        numbers = list(re.finditer(rb"(?<![\w.])[0-9]+(?![\w.])", text))
        if numbers:
            m = rng.choice(numbers)
            return text[: m.start()] + b"1" + b"0" * 4400 + text[m.end() :], ["huge_int"]
    return text, []


# ============================================================================ outcomes
@dataclass
class Outcome:
    kind: str
    seed: str  # the seed file (relative name)
    index: int
    ops: list[str]
    status: str  # accepted | refused | internal | unpositioned | wrong | timeout
    detail: str = ""
    seconds: float = 0.0
    mutant: bytes = b""
    file: str = ""  # the mutated file's name as the run saw it

    @property
    def bad(self) -> bool:
        return self.status in BAD

    def summary(self) -> str:
        return (
            f"{self.kind} #{self.index} of {self.seed} ({'+'.join(self.ops)}): {self.status}: {self.detail}"
        )

    def as_json(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "mutant"}
        if self.bad:
            out["mutant"] = self.mutant.decode("utf-8", errors="backslashreplace")
        return out


class Timeout(BaseException):
    """Raised (by the campaign's alarm) when one mutant runs too long; not an ``Exception``, so
    no ``except Exception`` on the way swallows it."""


class Verdict(Exception):
    """Raised inside a judge to end it with a status."""

    def __init__(self, status: str, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


def _internal(exc: BaseException) -> Verdict:
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
    return Verdict("internal", f"{type(exc).__name__}: {str(exc)[:300]}{where}")


def _positioned(diagnostics: list[Diagnostic], files: set[str]) -> str | None:
    """The first diagnostic without a usable position, rendered; None when all have one."""
    for d in diagnostics:
        span = d.span
        if span is None or span.file not in files or span.line < 1 or span.column < 1:
            return f"{'no position' if span is None else span.label()}: {d.message[:200]}"
    return None


def _clear(message: str, path: Path) -> str | None:
    """Why a JSON file's error message is not a clear one (None when it is)."""
    if not message.strip():
        return "empty message"
    if path.name not in message:
        return f"does not name the file: {message[:200]}"
    if len(message) > 2_000 or "Traceback" in message or " object at 0x" in message:
        return f"not a short message: {message[:200]}"
    return None


def _stochastic(name: str, table: np.ndarray) -> None:
    """Rows of ``table`` (last axis) must be distributions."""
    if not np.isfinite(table).all() or (table < -TOL).any():
        raise Verdict("wrong", f"{name}: a non-finite or negative probability")
    sums = table.sum(axis=-1)
    if not np.allclose(sums, 1.0, atol=TOL):
        bad = float(sums.ravel()[np.argmax(np.abs(sums.ravel() - 1.0))])
        raise Verdict("wrong", f"{name}: a row sums to {bad!r}")


def check_model_values(model: CompiledModel) -> tuple[float, float] | None:
    """The invariants of an accepted model, checked without the validator: discount and
    horizon, and (for a small model) the flat tensors. Returns (min, max) reward when known."""
    if not (isinstance(model.discount, (int, float)) and 0.0 <= model.discount <= 1.0):
        raise Verdict("wrong", f"discount {model.discount!r} accepted")
    if not (type(model.horizon) is int and 1 <= model.horizon <= MAX_HORIZON):
        raise Verdict("wrong", f"horizon {model.horizon!r} accepted")
    if model.n_states * model.n_joint_actions > FLAT_LIMIT:
        return None
    try:
        flat = flat_tensors(model)
    except MacdecError:
        return None  # a runtime error of the model (e.g. a value outside its domain), reported
    _stochastic("initial distribution", flat.b0[None, :])
    _stochastic("transition table", flat.T)
    _stochastic("observation table", flat.O)
    if not np.isfinite(flat.R).all():
        raise Verdict("wrong", "a non-finite reward")
    return float(flat.R.min()), float(flat.R.max())


def check_policy_values(model: CompiledModel, policy: Policy, bounds: tuple[float, float] | None) -> None:
    """An accepted policy: its controllers build, its exact value (small models) and a short
    simulation are finite and within horizon x the reward range (over at most ``EVAL_STEPS``
    steps: a mutated horizon of 100,000 is legal, and evaluating it is minutes of work)."""
    controllers(policy, model)
    steps = min(model.horizon, EVAL_STEPS)
    values = []
    if bounds is not None:
        try:
            values.append(evaluate_exact(model, policy, horizon=steps, max_work=200_000).value)
        except MacdecError:
            pass
    try:
        values.append(simulate(model, policy, episodes=8, seed=0, horizon=steps).mean)
    except MacdecError:
        pass
    for value in values:
        if not math.isfinite(value):
            raise Verdict("wrong", f"policy value {value!r}")
        if bounds is not None:
            lo, hi = bounds
            if not (min(0.0, lo) * steps - TOL <= value <= max(0.0, hi) * steps + TOL):
                raise Verdict("wrong", f"policy value {value!r} outside {steps} x [{lo}, {hi}]")


def _quiet() -> Any:
    class Quiet:
        def __enter__(self) -> None:
            self.err = np.seterr(all="ignore")
            self.cm = warnings.catch_warnings()
            self.cm.__enter__()
            warnings.simplefilter("ignore")

        def __exit__(self, *exc: object) -> None:
            self.cm.__exit__(*exc)
            np.seterr(**self.err)

    return Quiet()


# ============================================================================ the fuzzer
@dataclass
class SourceSeed:
    name: str  # relative to the work folder, e.g. domains/warehouse/common.mdp
    main: str  # the file loaded (the same, or the domain that includes it)
    text: str


@dataclass
class JsonSeed:
    name: str
    text: str
    model: CompiledModel | None = None  # policies: the model they are for
    bounds: tuple[float, float] | None = None


@dataclass
class Fuzzer:
    """Seeds copied into ``workdir`` (mutants are written there, one at a time)."""

    workdir: Path
    seed: int = 0
    sources: list[SourceSeed] = field(default_factory=list)
    models: list[JsonSeed] = field(default_factory=list)
    policies: list[JsonSeed] = field(default_factory=list)

    @classmethod
    def create(cls, workdir: Path, seed: int = 0, extra: dict[str, str] | None = None) -> Fuzzer:
        """Seeds: every bundled domain and each file it includes; ``extra`` maps more file names
        (relative to ``workdir``) to their text: each one that no other includes is a domain."""
        fz = cls(workdir=workdir, seed=seed)
        shutil.copytree(DOMAINS, workdir / "domains", dirs_exist_ok=True)
        for name, text in (extra or {}).items():
            (workdir / name).parent.mkdir(parents=True, exist_ok=True)
            (workdir / name).write_text(text, encoding="utf-8")
        mains = sorted(p.name for p in DOMAINS.glob("*.mdp"))
        files = [f"domains/{m}" for m in mains]
        included = {
            str(Path(name).parent / inc)
            for name, text in (extra or {}).items()
            for inc in re.findall(r'include "([^"]+)";', text)
        }
        files += sorted(name for name in extra or {} if name not in included)
        includes: dict[str, str] = {}
        for main in files:
            text = (workdir / main).read_text(encoding="utf-8")
            fz.sources.append(SourceSeed(main, main, text))
            for inc in re.findall(r'include "([^"]+)";', text):
                includes.setdefault(str(Path(main).parent / inc), main)
        for inc, main in sorted(includes.items()):
            fz.sources.append(SourceSeed(inc, main, (workdir / inc).read_text(encoding="utf-8")))
        with _quiet():
            for main in mains:
                model = compile_program(load_file(workdir / "domains" / main))
                path = workdir / f"{Path(main).stem}.model.json"
                save_model(model, path)
                bounds = check_model_values(model)
                fz.models.append(JsonSeed(path.name, path.read_text(encoding="utf-8"), None, bounds))
                if all(a.heuristic is not None for a in model.agents):
                    policy = heuristic_policy(model)
                    ppath = workdir / f"{Path(main).stem}.heuristic.policy.json"
                    save_policy(policy, ppath)
                    fz.policies.append(JsonSeed(ppath.name, ppath.read_text(encoding="utf-8"), model, bounds))
            tiger = next(s for s in fz.models if s.name.startswith("dectiger"))
            model = load_model(workdir / tiger.name)
            fz.policies.append(JsonSeed("dectiger.o-dp.policy.json", _tiger_tree(model), model, tiger.bounds))
        return fz

    def seeds(self, kind: str) -> list[Any]:
        return {"source": self.sources, "model": self.models, "policy": self.policies}[kind]

    def rng(self, kind: str, index: int) -> random.Random:
        return random.Random(f"{self.seed}:{kind}:{index}")

    def run(self, kind: str, index: int, seed_index: int | None = None) -> Outcome:
        """Mutant ``index`` of ``kind`` (of seed ``seed_index``, by default ``index`` round-robin)."""
        seeds = self.seeds(kind)
        seed = seeds[(index if seed_index is None else seed_index) % len(seeds)]
        rng = self.rng(kind, index)
        start = time.perf_counter()
        if kind == "source":
            mutant, ops = mutate_source(seed.text, rng)
            outcome = Outcome(kind, seed.name, index, ops, "", mutant=mutant, file=seed.name)
        else:
            data, ops = mutate_json(json.loads(seed.text), rng)
            mutant, more = json_bytes(data, rng)
            outcome = Outcome(
                kind, seed.name, index, ops + more, "", mutant=mutant, file=f"mutant.{seed.name}"
            )
        judges: dict[str, Callable[[], str]] = {
            "source": lambda: self._judge_source(seed, mutant),
            "model": lambda: self._judge_model(self.workdir / outcome.file, mutant),
            "policy": lambda: self._judge_policy(self.workdir / outcome.file, mutant, seed),
        }
        judge = judges[kind]
        try:
            with _quiet():
                outcome.status = judge()
        except Verdict as v:
            outcome.status, outcome.detail = v.status, v.detail
        except Exception as exc:  # noqa: BLE001 - any other exception is the finding
            v = _internal(exc)
            outcome.status, outcome.detail = v.status, v.detail
        except Timeout:
            outcome.status, outcome.detail = "timeout", "ran longer than the campaign's limit"
        outcome.seconds = time.perf_counter() - start
        return outcome

    # -- judges ---------------------------------------------------------------------------
    def _judge_source(self, seed: SourceSeed, mutant: bytes) -> str:
        target = self.workdir / seed.name
        target.write_bytes(mutant)
        try:
            return judge_source(self.workdir / seed.main)
        finally:
            target.write_text(seed.text, encoding="utf-8")

    def _judge_model(self, path: Path, mutant: bytes) -> str:
        path.write_bytes(mutant)
        return judge_model(path)

    def _judge_policy(self, path: Path, mutant: bytes, seed: JsonSeed) -> str:
        path.write_bytes(mutant)
        assert seed.model is not None
        return judge_policy(path, seed.model, seed.bounds)


# ============================================================================ judges
def judged(judge: Callable[..., str], *args: Any) -> tuple[str, str]:
    """(status, detail) of ``judge(*args)``: its status, or the verdict it ended with."""
    try:
        with _quiet():
            return judge(*args), ""
    except Verdict as v:
        return v.status, v.detail
    except Exception as exc:  # noqa: BLE001 - any other exception is the finding
        v = _internal(exc)
        return v.status, v.detail


def judge_source(main: Path) -> str:
    """What ``macdec check`` and ``macdec compile`` do with the domain ``main``, judged."""
    try:
        loaded = load_file(main)
    except MacdecError as exc:
        _require_positions(exc.diagnostics, exc.sources, exc)
        return "refused"
    files = set(loaded.sources)
    try:
        diagnostics = run_checks(loaded)
    except MacdecError as exc:
        _require_positions(exc.diagnostics, {**loaded.sources, **exc.sources}, exc)
        return "refused"
    missing = _positioned(diagnostics, files)
    if missing is not None:
        raise Verdict("unpositioned", missing)
    render_all(diagnostics, loaded.sources)
    if any(d.severity == "error" for d in diagnostics):
        return "refused"
    try:
        model = compile_program(loaded)  # the checks passed, so this must too
    except MacdecError as exc:
        _require_positions(exc.diagnostics, {**loaded.sources, **exc.sources}, exc)
        return "refused"
    try:
        validate_model(model, str(main))
    except MacdecError as exc:
        raise Verdict("wrong", f"the compiler made a model its validator refuses: {exc}") from None
    _check_heuristic(model, check_model_values(model))
    return "accepted"


def _check_heuristic(model: CompiledModel, bounds: tuple[float, float] | None) -> None:
    """The domain's heuristic, when it has one, evaluates to a finite value within bounds."""
    if all(a.heuristic is not None for a in model.agents):
        try:
            policy = heuristic_policy(model)
        except MacdecError:
            return
        check_policy_values(model, policy, bounds)


def _require_positions(diagnostics: list[Diagnostic], sources: dict[str, str], exc: MacdecError) -> None:
    missing = _positioned(diagnostics, set(sources))
    if missing is not None or not diagnostics:
        raise Verdict("unpositioned", missing or f"an error without diagnostics: {exc}")
    exc.render()


def judge_model(path: Path) -> str:
    """What ``macdec simulate MODEL heuristic --exact`` does with the model file ``path``, judged."""
    try:
        model = load_model(path)
    except MacdecError as exc:
        why = _clear(str(exc), path)
        if why is not None:
            raise Verdict("unpositioned", why) from None
        return "refused"
    _check_heuristic(model, check_model_values(model))
    return "accepted"


def judge_policy(path: Path, model: CompiledModel, bounds: tuple[float, float] | None) -> str:
    """What ``macdec simulate MODEL POLICY --exact`` does with the policy file ``path``, judged."""
    try:
        policy = load_policy(path, model)
    except MacdecError as exc:
        why = _clear(str(exc), path)
        if why is not None:
            raise Verdict("unpositioned", why) from None
        return "refused"
    check_policy_values(model, policy, bounds)
    return "accepted"


def _tiger_tree(model: CompiledModel) -> str:
    """Dec-Tiger's optimal horizon-3 policy tree (as `macdec solve --algorithm o-dp` writes it,
    planner statistics left out), built by hand: listen, listen, then open the door opposite
    to the side heard twice, else listen."""
    nodes: list[dict[str, Any]] = [
        {"option": "listen", "next": {"0": 1, "1": 2}},
        {"option": "listen", "next": {"0": 5, "1": 3}},
        {"option": "listen", "next": {"0": 3, "1": 4}},
        {"option": "listen", "next": {}},
        {"option": "open(left)", "next": {}},
        {"option": "open(right)", "next": {}},
    ]
    data = {
        "format": "macdec-policy",
        "version": 1,
        "model_hash": model.content_hash(),
        "domain": model.name,
        "horizon": 3,
        "agents": [
            {"agent": a.name, "kind": "tree", "start": {"0": 0}, "nodes": nodes} for a in model.agents
        ],
        "planner": {"name": "o-dp"},
        "value": None,
    }
    return json.dumps(data)


def tally(outcomes: Iterator[Outcome] | list[Outcome]) -> dict[str, Any]:
    """Counts by kind and status, as the campaign prints them."""
    counts: dict[str, Any] = {"mutants": 0, "by_kind": {k: 0 for k in KINDS}}
    for status in ("accepted", "refused", *BAD):
        counts[status] = 0
    for o in outcomes:
        counts["mutants"] += 1
        counts["by_kind"][o.kind] += 1
        counts[o.status] += 1
    return counts
