"""The planners on models a user writes: size, time, memory and value against the heuristic.

    python bench/user_models.py [--only NAME ...] [--domain PATH ...] [--budget S]
                                [--max-rss-gib G] [--extra-args "..."] [--no-solve]
                                [--heuristic-exact-states N] [--json FILE]
                                [--write-docs [--docs FILE]]

    e.g. python bench/user_models.py --only patrol --domain domains/dectiger.mdp \
             --extra-args "--time-limit 60"

Domains: every ``bench/domains/*.mdp`` (``--only`` keeps those whose file name contains one of
the given strings), plus any ``--domain PATH`` (a ``.mdp`` or ``.dpomdp`` file). For each one:

* the model is compiled in this process (``macdec_dsl.pipeline``) for its size: states, joint
  actions, joint observations (the product over agents of their observation counts) and horizon;
* ``macdec solve FILE --json -o <tmp>/X.policy.json [--extra-args]`` runs as a child process
  (``python -m macdec_dsl``), alone, in its own process group, with its address space capped
  at ``--max-rss-gib`` (``RLIMIT_AS``, so a runaway solve fails instead of taking the machine
  down) and stopped (the whole group) after ``--budget`` seconds of wall time. Recorded: wall
  seconds, CPU seconds, the peak resident set size of that child (``ru_maxrss`` from
  ``os.wait4`` on its pid: the largest of the child and the descendants it waited for), the
  exit code, and from its JSON the planner (``auto`` picks it, ``settings["chosen_by"]``) and
  the value, ``settings["evaluation"]["mode"]`` / ``["reason"]``
  (exact or Monte Carlo evaluation, and why; ``?`` when the solver does not say) and
  ``settings["interrupted"]``;
* ``macdec simulate FILE heuristic --json`` gives the domain's heuristic's value (Monte Carlo,
  10,000 episodes, seed 0; with ``--exact`` too for models of at most
  ``--heuristic-exact-states`` states), under the same caps.

"≥ heuristic" is ``yes`` when the planned value is at least the heuristic's, ``tie (CI)`` when
it is below but within the sum of the two 95% confidence half-widths (Monte Carlo values),
``no`` otherwise. "target" is met when the solve exits 0 within 120 s and 4 GiB for models of
at most 1,000 states, 300 s and 4 GiB for larger ones.

``--write-docs`` replaces the section between ``<!-- user-models:begin -->`` and
``<!-- user-models:end -->`` in docs/benchmarks.md (appends it when absent) with the table,
the machine, the commit and the command; the rest of the file is left as it is.
``--json FILE`` also writes the raw rows.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DOMAINS = ROOT / "bench" / "domains"
DOCS = ROOT / "docs" / "benchmarks.md"
BEGIN = "<!-- user-models:begin -->"
END = "<!-- user-models:end -->"
HEADING = "## Models users write (bench/user_models.py)"
DEFAULT_BUDGET = 300.0
DEFAULT_MAX_RSS_GIB = 6.0
SMALL_STATES = 1000  # the target: <= 120 s for models this small, <= 300 s above
SMALL_SECONDS, LARGE_SECONDS = 120.0, 300.0
TARGET_RSS_GIB = 4.0
TIE_TOL = 1e-9


@dataclass
class Child:
    """One finished (or stopped) child process."""

    code: int | None = None  # exit code; negative: killed by that signal; None: not started
    wall: float = 0.0
    cpu: float = 0.0
    peak_kib: int = 0
    stdout: str = ""
    stderr: str = ""
    over_budget: bool = False


@dataclass
class Row:
    domain: str
    path: str
    states: int | None = None
    joint_actions: int | None = None
    joint_observations: int | None = None
    horizon: int | None = None
    mode: str = ""
    reason: str = ""
    interrupted: Any = None
    wall: float | None = None
    cpu: float | None = None
    peak_kib: int | None = None
    code: int | None = None
    value: float | None = None
    value_ci: float | None = None  # 95% half-width when the solve's value is Monte Carlo
    heuristic: float | None = None
    heuristic_ci: float | None = None  # None when exact
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------ children
def _limits(max_bytes: int) -> Any:
    def apply() -> None:  # runs in the child between fork and exec
        resource.setrlimit(resource.RLIMIT_AS, (max_bytes, max_bytes))

    return apply


def run_child(argv: list[str], budget: float, max_bytes: int) -> Child:
    """Run ``argv`` in its own session under an address-space cap; stop its group after
    ``budget`` s. Its rusage (peak RSS included) is its own, from ``os.wait4`` on its pid."""
    child = Child()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        started = time.perf_counter()
        proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            start_new_session=True,  # its own process group: stopped together with its workers
            preexec_fn=_limits(max_bytes),
            env={**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"},
        )
        deadline = started + budget
        try:
            # waitid(WNOWAIT) sees the exit without reaping: the group id cannot be reused
            # until the wait4 below, so killing leftover workers hits only this child's group
            while os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
                if time.perf_counter() > deadline:
                    child.over_budget = True
                    break
                time.sleep(0.05)
        finally:
            _kill_group(proc.pid)  # over budget, interrupted, or workers left by a finished child
            _, status, usage = os.wait4(proc.pid, 0)
        child.wall = time.perf_counter() - started
        child.code = os.waitstatus_to_exitcode(status)
        proc.returncode = child.code  # reaped here: Popen must not wait for it again
        if usage is not None:
            child.cpu = usage.ru_utime + usage.ru_stime
            child.peak_kib = usage.ru_maxrss  # KiB on Linux
        out.seek(0)
        err.seek(0)
        child.stdout, child.stderr = out.read(), err.read()
    return child


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def macdec(*args: str) -> list[str]:
    return [sys.executable, "-m", "macdec_dsl", *args]


def error_text(child: Child, limit: int = 200) -> str:
    """The child's error message: its last 'macdec:' / 'error' line of stderr, else the last line."""
    lines = [line.strip() for line in child.stderr.splitlines() if line.strip()]
    chosen = ""
    for line in reversed(lines):
        if line.startswith(("macdec:", "error", "Traceback")) or "Error" in line.split(":")[0]:
            chosen = line
            break
    if not chosen and lines:
        chosen = lines[-1]
    return chosen if len(chosen) <= limit else chosen[: limit - 1] + "…"


def parse_json(text: str) -> dict[str, Any] | None:
    text = text.strip()
    if not text:
        return None
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        start = text.find("{")  # something printed before the JSON object
        try:
            data = json.loads(text[start:]) if start >= 0 else None
        except json.JSONDecodeError:
            return None
    return data if isinstance(data, dict) else None


# --------------------------------------------------------------------------------------- runs
def measure_size(row: Row, path: Path, horizon: int | None) -> bool:
    from macdec_dsl.errors import MacdecError
    from macdec_dsl.pipeline import load_model_any

    try:
        model = load_model_any(path, horizon)
    except MacdecError as exc:
        row.notes.append("compile failed: " + str(exc).strip().splitlines()[0])
        return False
    except Exception as exc:  # noqa: BLE001 - reported in the row
        row.notes.append(f"compile failed: {type(exc).__name__}: {exc}")
        return False
    row.states = model.n_states
    row.joint_actions = model.n_joint_actions
    row.joint_observations = math.prod(agent.n_obs for agent in model.agents)
    row.horizon = model.horizon
    return True


def solve(row: Row, path: Path, tmp: Path, args: argparse.Namespace, extra: list[str]) -> None:
    policy = tmp / f"{path.stem}.policy.json"
    child = run_child(
        macdec("solve", str(path), "--json", "-o", str(policy), *extra),
        args.budget,
        int(args.max_rss_gib * 2**30),
    )
    row.wall, row.cpu, row.peak_kib, row.code = child.wall, child.cpu, child.peak_kib, child.code
    if child.over_budget:
        row.notes.append(f"stopped: over the {args.budget:g} s budget")
        return
    data = parse_json(child.stdout)
    if child.code != 0 or data is None:
        text = error_text(child) or "no output"
        row.notes.append(f"solve exit {child.code}: {text}")
        return
    value = data.get("value")
    row.value = None if value is None else float(value)
    record = data.get("evaluation") or {}
    if record.get("kind") == "monte-carlo" and record.get("ci95") is not None:
        row.value_ci = float(record["ci95"])
    if data.get("horizon") is not None:
        row.horizon = int(data["horizon"])
    settings = data.get("settings") or {}
    evaluation = settings.get("evaluation")
    planner = str(data.get("planner", "?"))
    if isinstance(evaluation, dict):
        row.mode = f"{planner}: {evaluation.get('mode', '?')}"
        row.reason = str(evaluation.get("reason", ""))
    else:  # a planner without an evaluation decision (g-dice): how its value was measured
        row.mode = f"{planner}: {record.get('kind', '?')}"
        row.reason = str(settings.get("chosen_by", ""))
    row.interrupted = settings.get("interrupted")
    if row.interrupted:
        row.notes.append(f"interrupted: {row.interrupted}")
    if data.get("time_limited"):
        row.notes.append("time-limited")


def heuristic(row: Row, path: Path, args: argparse.Namespace, horizon_args: list[str]) -> None:
    exact = row.states is not None and row.states <= args.heuristic_exact_states
    argv = macdec("simulate", str(path), "heuristic", "--json", *horizon_args)
    child = run_child(argv + (["--exact"] if exact else []), args.budget, int(args.max_rss_gib * 2**30))
    if exact and (child.code != 0 or child.over_budget):  # exact too costly: Monte Carlo alone
        child = run_child(argv, args.budget, int(args.max_rss_gib * 2**30))
    data = parse_json(child.stdout)
    if child.over_budget or child.code != 0 or data is None:
        why = f"over the {args.budget:g} s budget" if child.over_budget else error_text(child)
        row.notes.append(f"heuristic: {why}")
        return
    if data.get("exact") is not None:
        row.heuristic, row.heuristic_ci = float(data["exact"]), None
    else:
        row.heuristic, row.heuristic_ci = float(data["mean"]), float(data["ci95"])


def beats(row: Row) -> str:
    if row.value is None or row.heuristic is None:
        return ""
    if row.value >= row.heuristic - TIE_TOL:
        return "yes"
    noise = (row.value_ci or 0.0) + (row.heuristic_ci or 0.0)
    return "tie (CI)" if noise > 0 and row.value >= row.heuristic - noise else "no"


def target(row: Row) -> str:
    if row.code is None or row.states is None:
        return ""
    seconds = SMALL_SECONDS if row.states <= SMALL_STATES else LARGE_SECONDS
    ok = row.code == 0 and row.wall is not None and row.wall <= seconds
    ok = ok and row.peak_kib is not None and row.peak_kib <= TARGET_RSS_GIB * 2**20
    return "yes" if ok else "no"


# ------------------------------------------------------------------------------------- output
def fmt_int(x: int | None) -> str:
    return "" if x is None else f"{x:,}"


def fmt_value(x: float | None, ci: float | None = None) -> str:
    if x is None:
        return ""
    text = f"{x:.4f}" if abs(x) < 1e6 else f"{x:.6g}"
    return text if ci is None else f"{text} ± {ci:.4f}"


COLUMNS = [
    "domain",
    "states",
    "joint actions",
    "joint obs.",
    "h",
    "mode",
    "wall s",
    "CPU s",
    "peak RSS MiB",
    "value",
    "heuristic",
    "≥ heuristic",
    "target",
    "notes",
]


def cells(row: Row) -> list[str]:
    mode = row.mode + (f" ({row.reason})" if row.reason else "")
    notes = list(row.notes)
    if row.code not in (None, 0) and not any(n.startswith("solve exit") for n in notes):
        notes.append(f"exit {row.code}")
    return [
        row.domain,
        fmt_int(row.states),
        fmt_int(row.joint_actions),
        fmt_int(row.joint_observations),
        "" if row.horizon is None else str(row.horizon),
        mode,
        "" if row.wall is None else f"{row.wall:.1f}",
        "" if row.cpu is None else f"{row.cpu:.1f}",
        "" if row.peak_kib is None else f"{row.peak_kib / 1024:.0f}",
        fmt_value(row.value, row.value_ci),
        fmt_value(row.heuristic, row.heuristic_ci),
        beats(row),
        target(row),
        "; ".join(notes),
    ]


def markdown(rows: list[Row]) -> str:
    def esc(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "|".join("---" for _ in COLUMNS) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in cells(row)) + " |" for row in rows]
    return "\n".join(lines)


def machine() -> dict[str, str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    def git(*args: str) -> str:
        try:
            done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True)
            return done.stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    if git("status", "--porcelain", "--", "macdec_dsl"):
        commit += " + uncommitted changes in macdec_dsl/"
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "load": " ".join(f"{x:.2f}" for x in load),
        "commit": commit,
    }


def section(rows: list[Row], info: dict[str, str], command: str, args: argparse.Namespace) -> str:
    extra = f" {args.extra_args}" if args.extra_args else ""
    solves = (
        "- no solves (`--no-solve`): sizes and heuristic values only"
        if args.no_solve
        else f"- each solve: `macdec solve FILE --json{extra}`, one at a time, capped at "
        f"{args.max_rss_gib:g} GiB of address space and stopped after {args.budget:g} s"
    )
    return "\n".join(
        [
            BEGIN,
            HEADING,
            "",
            f"Generated by `{command}`; do not edit by hand.",
            "",
            f"- machine: {info['platform']}, {info['cpu']}, {info['cores']} cores, Python {info['python']}; "
            f"load average at the start {info['load']}",
            f"- code: commit {info['commit']}",
            solves,
            "- the models: `bench/domains/*.mdp` (each file's header says what it models and its shape); "
            "joint obs. is the product of the agents' observation counts",
            "- **mode**: the solver's `settings.evaluation.mode` (and reason), `?` where it does not say; "
            "**value**: the solve's value (± its 95% CI when Monte Carlo); **heuristic**: the domain's "
            "`heuristic` simulated (`macdec simulate FILE heuristic`, 10,000 episodes, ± 95% CI; exact "
            f"without ±, for models of at most {args.heuristic_exact_states:,} states)",
            "- **wall s / CPU s / peak RSS MiB**: the whole `macdec solve` process (import and compile "
            "included); peak RSS is `ru_maxrss` of that child from `os.wait4` (the largest of it and the "
            "workers it waited for)",
            "- **≥ heuristic**: yes / tie (CI): below but within the two CI half-widths / no; "
            f"**target**: exit 0 within {SMALL_SECONDS:g} s and {TARGET_RSS_GIB:g} GiB for at most "
            f"{SMALL_STATES:,} states, {LARGE_SECONDS:g} s and {TARGET_RSS_GIB:g} GiB above",
            "",
            markdown(rows),
            END,
        ]
    )


def write_docs(docs: Path, text: str) -> None:
    current = docs.read_text(encoding="utf-8") if docs.exists() else ""
    start, stop = current.find(BEGIN), current.find(END)
    if start >= 0 and stop > start:
        updated = current[:start] + text + current[stop + len(END) :]
    else:
        updated = current.rstrip("\n") + ("\n\n" if current else "") + text + "\n"
    docs.write_text(updated, encoding="utf-8")


# --------------------------------------------------------------------------------------- main
def domains(args: argparse.Namespace) -> list[Path]:
    found = sorted(DOMAINS.glob("*.mdp"))
    if args.only is not None:
        found = [p for p in found if any(s.lower() in p.stem.lower() for s in args.only)]
    extra = [Path(p).resolve() for p in args.domain]
    missing = [p for p in extra if not p.exists()]
    if missing:
        raise SystemExit(f"no such file: {', '.join(map(str, missing))}")
    return found + [p for p in extra if p not in found]


def label(path: Path) -> str:
    try:
        return str(path.relative_to(DOMAINS).with_suffix(""))
    except ValueError:
        try:
            return str(path.relative_to(ROOT))
        except ValueError:
            return str(path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--only", nargs="*", default=None, help="domains whose file name contains one of these"
    )
    parser.add_argument(
        "--domain", action="append", default=[], metavar="PATH", help="also this model file (repeatable)"
    )
    parser.add_argument(
        "--budget", type=float, default=DEFAULT_BUDGET, help="wall seconds per child run (default 300)"
    )
    parser.add_argument(
        "--max-rss-gib",
        type=float,
        default=DEFAULT_MAX_RSS_GIB,
        help="address-space cap of each child, GiB (default 6)",
    )
    parser.add_argument("--extra-args", default="", help='passed to macdec solve, e.g. "--time-limit 60"')
    parser.add_argument(
        "--heuristic-exact-states",
        type=int,
        default=SMALL_STATES,
        help="evaluate the heuristic exactly too up to this many states (default 1000)",
    )
    parser.add_argument("--no-solve", action="store_true", help="sizes and heuristic values only")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the rows as JSON")
    parser.add_argument("--write-docs", action="store_true", help="update the section in --docs")
    parser.add_argument("--docs", type=Path, default=DOCS, help=f"default {DOCS.relative_to(ROOT)}")
    args = parser.parse_args(argv)

    extra = shlex.split(args.extra_args)
    horizon_parser = argparse.ArgumentParser(add_help=False)
    horizon_parser.add_argument("--horizon", type=int, default=None)
    horizon = horizon_parser.parse_known_args(extra)[0].horizon
    horizon_args = [] if horizon is None else ["--horizon", str(horizon)]

    paths = domains(args)
    if not paths:
        print("no domains selected", file=sys.stderr)
        return 2
    info = machine()
    rows: list[Row] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="user-models-") as tmp:
        for path in paths:
            row = Row(label(path), str(path))
            rows.append(row)
            print(f"{row.domain}: compiling", file=sys.stderr, flush=True)
            if not measure_size(row, path, horizon):
                continue
            print(
                f"{row.domain}: {row.states:,} states, {row.joint_actions:,} joint actions, "
                f"{row.joint_observations:,} joint observations, horizon {row.horizon}",
                file=sys.stderr,
                flush=True,
            )
            if not args.no_solve:
                solve(row, path, Path(tmp), args, extra)
                print(
                    f"{row.domain}: solve exit {row.code} in {row.wall:.1f} s, "
                    f"peak {(row.peak_kib or 0) / 1024:.0f} MiB, value {fmt_value(row.value, row.value_ci)}",
                    file=sys.stderr,
                    flush=True,
                )
            heuristic(row, path, args, horizon_args)
    print(markdown(rows))
    print(f"\n(total {time.perf_counter() - started:.0f} s; commit {info['commit']})", file=sys.stderr)
    if args.json is not None:
        args.json.write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n", encoding="utf-8")
    if args.write_docs:
        command = "python bench/user_models.py" + "".join(f" {shlex.quote(a)}" for a in argv)
        write_docs(args.docs, section(rows, info, command, args))
        print(f"wrote {args.docs}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
