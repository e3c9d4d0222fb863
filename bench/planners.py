"""The planners on the standard benchmarks: value, optimum or floor, target, time, memory.

    python bench/planners.py [--budget S] [--quick] [--targets] [--only NAME ...]
                             [--json FILE] [--from-json FILE] [--write-docs]

Problems: the shared MADP files (``../shared/benchmarks/dpomdp`` or ``$MACDEC_BENCHMARKS``)
Dec-Tiger, Broadcast, Recycling (γ forced to 1), GridSmall (the file's γ = 0.9, and again
with γ forced to 1), BoxPushing, FireFighting 2-3-3, Mars and Grid3x3corners, plus the
project's own DSL versions of Dec-Tiger, Broadcast and Recycling (γ = 1) from ``domains/``,
and the 3-robot warehouse (``domains/warehouse_nocomm.mdp``, its own horizon). O-DP runs at
h = 2, 3 (it refuses when over its limits; the refusal is shown); O-MBDP (default Settings,
seed 0) at h = 2..6, 10, 50, 100, and at the further horizons issue 15 sets targets for
(Dec-Tiger 7, 8, 9, 20; GridSmall γ = 1 7, 8; Recycling 70).

Targets (issue 15, for O-MBDP at its default settings): beside every value the optimum or
floor it is measured against, and a column "meets target". Optima come from NOTES.md's
table of exact values (GMAA*-ICE on this machine: target the optimum within 1e-6) and from
``ISSUE15_OPTIMA`` below (MASPlan optimal values table / MADP Toolbox, as quoted in issue
15: target within the issue's relative tolerance, which takes precedence over NOTES.md's
where both have the horizon). Dec-Tiger h = 20, 50, 100 have no published optimum: the
target is at least the repetition floor (``DECTIGER_FLOORS``, the exact sums of short
optima). Time: every row with h <= 10 under 10 s, every h = 100 row under 60 s (wall time
of the solve); a row that misses it does not meet its target. A value that the exact
re-evaluation does not reproduce does not either. ``--targets`` runs only the O-MBDP rows
that have a value target (and the MADP comparison, which has its own), skipping the extras.

Every run is a fresh process, one at a time. Time is the wall and CPU time of the solve call
alone (no import, no model loading). Memory is the increase of the process's peak resident
set size over the solve (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` after minus before, in
that fresh process): it counts everything the solve allocated beyond what the process had
already touched (numpy buffers included), so it is a lower bound on the solve's own peak.
A run longer than the per-run budget is stopped; larger horizons of the same planner and
problem are then skipped, and so is a horizon whose time predicted linearly from the last
finished one exceeds the budget. Values are checked against an exact evaluation of the
returned policy (macdec_dsl.exact) where the model is small enough ("tie" column).

The O-DP exhaustive runs without pruning (Dec-Tiger h = 3, Recycling h = 3) are repeated and
compared with the MADP Toolbox's brute-force planner on this machine.

``--json FILE`` also writes the results (rows, machine, command) to FILE; ``--from-json FILE``
runs nothing and reports (and with ``--write-docs`` writes the docs from) such a file.
``--write-docs`` writes docs/benchmarks.md (the tables, the machine, the command); the
sections other scripts maintain there (``KEPT_SECTIONS``, e.g. bench/user_models.py's between
``<!-- user-models:begin -->`` and ``<!-- user-models:end -->``) are kept, at the end of the file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import os
import platform
import queue
import re
import resource
import signal
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DOCS = ROOT / "docs" / "benchmarks.md"
ODP_HORIZONS = [2, 3]
OMBDP_HORIZONS = [2, 3, 4, 5, 6, 10, 50, 100]
DSL_HORIZONS = [2, 3, 4, 5, 6, 10]
DEFAULT_BUDGET = 300.0
LOAD_TIMEOUT = 300.0
EVAL_TIMEOUT = 120.0
TIE_TOL = 1e-9

# MADP Toolbox brute force (exhaustive, no pruning) on this machine, seconds; our targets
MADP = [("Dec-Tiger", 3, 14.65, 1.5), ("Recycling γ=1", 3, 65.6, 6.5)]

# Optima that NOTES.md's table of exact values lacks, or has with fewer decimals, with the
# relative tolerance issue 15 sets for O-MBDP there. Source: the MASPlan optimal values table
# / MADP Toolbox, as quoted in issue 15 (undiscounted). Keyed like NOTES.md: (file, γ label).
ISSUE15_SOURCE = "MASPlan optimal values table / MADP Toolbox, as quoted in issue 15"
ISSUE15_OPTIMA: dict[tuple[str, str], tuple[float, dict[int, float]]] = {
    ("dectiger", "1"): (
        0.03,
        {5: 7.026451, 6: 10.381625, 7: 9.9935, 8: 12.217, 9: 15.572, 10: 15.184},
    ),
    ("boxPushingUAI07", "1"): (0.01, {4: 98.593613}),
    ("GridSmall", "1"): (
        0.02,
        {2: 0.91, 3: 1.550444, 4: 2.241577, 5: 2.970496, 6: 3.717168, 7: 4.4657, 8: 5.2319},
    ),
    ("fireFighting_2_3_3", "1"): (
        0.01,
        {2: -4.383496, 3: -5.736969, 4: -6.578834, 5: -7.069874, 6: -7.175591},
    ),
    ("Mars", "1"): (0.01, {2: 5.8, 3: 9.38, 4: 10.1808}),
    ("Grid3x3corners", "1"): (0.01, {10: 4.68}),
    ("recycling", "1"): (0.001, {10: 31.863889, 50: 154.940828, 70: 216.47929}),
    ("broadcastChannel", "1"): (0.001, {100: 90.760423}),
}
# Dec-Tiger beyond h = 10: opening a door resets the tiger, so optimal short policies played
# one after another earn the sum of their optima (h3 5.190812, h4 4.802755, h5 7.026451,
# h8 12.217); the target is at least that floor, exactly (not the rounded 32.98 / 84.89 / 170.91).
DECTIGER_FLOORS: dict[int, tuple[float, str]] = {
    20: (4 * 5.190812 + 12.217, "4×h3 + h8"),
    50: (15 * 5.190812 + 7.026451, "15×h3 + h5"),
    100: (32 * 5.190812 + 4.802755, "32×h3 + h4"),
}
EXACT_TOL = 1e-6  # NOTES.md's optima are rounded to 6 decimals
TIME_TARGETS = ((10, 10.0), (100, 60.0))  # (h, s): h <= 10 under 10 s; h == 100 under 60 s


@dataclass(frozen=True)
class Target:
    ref: float  # the optimum, or the floor
    kind: str  # "optimum" (within the tolerance) or "floor" (at least ref)
    rel: float | None  # relative tolerance; None: within EXACT_TOL (or, for a floor, none)
    source: str  # "NOTES.md", "issue 15" or the floor's blocks


def time_target(h: int) -> float | None:
    if 0 < h <= TIME_TARGETS[0][0]:
        return TIME_TARGETS[0][1]
    return TIME_TARGETS[1][1] if h == TIME_TARGETS[1][0] else None


def value_target(
    key: tuple[str, str] | None, h: int, notes: dict[tuple[str, str], dict[int, float]]
) -> Target | None:
    """O-MBDP's target at (problem, h): issue 15's tolerance where it sets one, else NOTES.md's
    exact optimum within EXACT_TOL, else Dec-Tiger's repetition floor; None without any."""
    if key is None or h <= 0:
        return None
    rel, issue = ISSUE15_OPTIMA.get(key, (0.0, {}))
    if h in issue:
        return Target(issue[h], "optimum", rel, "issue 15")
    if h in notes.get(key, {}):
        return Target(notes[key][h], "optimum", None, "NOTES.md")
    if key == ("dectiger", "1") and h in DECTIGER_FLOORS:
        return Target(DECTIGER_FLOORS[h][0], "floor", None, f"floor {DECTIGER_FLOORS[h][1]}")
    return None


@dataclass(frozen=True)
class Problem:
    name: str
    kind: str  # "file" (.dpomdp) or "dsl" (.mdp)
    path: str  # file name in the shared dpomdp folder, or in domains/
    notes: tuple[str, str] | None  # (file, γ label) of its row in NOTES.md
    discount: float | None = None  # forced discount, None = the source's
    odp: list[int] = field(default_factory=lambda: list(ODP_HORIZONS))
    ombdp: list[int] = field(default_factory=lambda: list(OMBDP_HORIZONS))


PROBLEMS = [
    Problem(
        "Dec-Tiger",
        "file",
        "dectiger.dpomdp",
        ("dectiger", "1"),
        ombdp=sorted({*OMBDP_HORIZONS, 7, 8, 9, 20}),
    ),
    Problem("Broadcast", "file", "broadcastChannel.dpomdp", ("broadcastChannel", "1")),
    Problem(
        "Recycling γ=1",
        "file",
        "recycling.dpomdp",
        ("recycling", "1"),
        discount=1.0,
        ombdp=sorted({*OMBDP_HORIZONS, 70}),
    ),
    Problem("GridSmall γ=0.9", "file", "GridSmall.dpomdp", ("GridSmall", "0.9 (file)")),
    Problem(
        "GridSmall γ=1",
        "file",
        "GridSmall.dpomdp",
        ("GridSmall", "1"),
        discount=1.0,
        ombdp=sorted({*OMBDP_HORIZONS, 7, 8}),
    ),
    Problem("BoxPushing", "file", "boxPushingUAI07.dpomdp", ("boxPushingUAI07", "1")),
    Problem("FireFighting 2-3-3", "file", "fireFighting_2_3_3.dpomdp", ("fireFighting_2_3_3", "1")),
    Problem("Mars", "file", "Mars.dpomdp", ("Mars", "1")),
    Problem("Grid3x3corners", "file", "Grid3x3corners.dpomdp", ("Grid3x3corners", "1")),
    Problem("Dec-Tiger (DSL)", "dsl", "dectiger.mdp", ("dectiger", "1"), ombdp=list(DSL_HORIZONS)),
    Problem("Broadcast (DSL)", "dsl", "broadcast.mdp", ("broadcastChannel", "1"), ombdp=list(DSL_HORIZONS)),
    Problem(
        "Recycling γ=1 (DSL)",
        "dsl",
        "recycling.mdp",
        ("recycling", "1"),
        discount=1.0,
        ombdp=list(DSL_HORIZONS),
    ),
    Problem("Warehouse (3 robots)", "dsl", "warehouse_nocomm.mdp", None, odp=[], ombdp=[0]),  # 0: own horizon
]


# ------------------------------------------------------------------------------------ optima
def benchmarks_dir() -> Path:
    configured = os.environ.get("MACDEC_BENCHMARKS")
    return (Path(configured).expanduser() if configured else ROOT.parent / "shared" / "benchmarks").resolve()


def read_optima(notes: Path) -> dict[tuple[str, str], dict[int, float]]:
    """NOTES.md's table of exact optima, plus its 'Longer horizons, γ = 1' line."""
    out: dict[tuple[str, str], dict[int, float]] = {}
    text = notes.read_text(encoding="utf-8")
    header: list[int] | None = None
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0] == "file":
            header = [int(c[2:]) for c in cells[2:]]
            continue
        if header is None or len(cells) < 3 or set(cells[0]) <= {"-"}:
            continue
        row = out.setdefault((cells[0], cells[1]), {})
        for h, c in zip(header, cells[2:], strict=False):
            if c:
                row[h] = float(c)
    longer = re.search(r"Longer horizons, γ = 1:(.*)", text)
    if longer:
        for segment in longer.group(1).split(";"):
            name = re.match(r"\s*(\w+)", segment)
            if name:
                for h, v in re.findall(r"h=(\d+): (-?[\d.]+\d)", segment):
                    out.setdefault((name.group(1), "1"), {})[int(h)] = float(v)
    return out


# ------------------------------------------------------------------------------------- child
def _load(problem: Problem) -> Any:
    if problem.kind == "file":
        from macdec_dsl.dpomdp import dpomdp_to_model

        model = dpomdp_to_model(benchmarks_dir() / "dpomdp" / problem.path)
    else:
        from macdec_dsl.pipeline import compile_path

        model = compile_path(ROOT / "domains" / problem.path)
    if problem.discount is not None:
        model.discount = problem.discount
    return model


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def _child(problem: Problem, planner: str, h: int, prune: bool, out: Any) -> None:
    os.setsid()  # its own process group: the parent stops the solve and its workers together
    try:
        from macdec_dsl.errors import MacdecError
        from macdec_dsl.planners.odp import solve_odp
        from macdec_dsl.planners.ombdp import Settings, solve_ombdp

        model = _load(problem)
        horizon = model.horizon if h == 0 else h
        exact_ok = model.n_states * model.n_joint_actions <= 2_000_000
        out.put(("ready", horizon, model.n_states))
        started = time.perf_counter()

        def progress(info: dict[str, Any]) -> None:
            out.put(("progress", info.get("level"), time.perf_counter() - started))

        peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            if planner == "O-DP":
                result = solve_odp(model, horizon, prune=prune, progress=progress)
            else:
                result = solve_ombdp(model, horizon, Settings(seed=0), progress=progress)
        except MacdecError as exc:
            out.put(
                ("refused", str(exc).splitlines()[0].removeprefix("error: "), time.perf_counter() - wall0)
            )
            return
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak0
        stats = result.stats
        note = []
        if stats.get("pruned"):
            note.append(f"pruned {stats['pruned']}")
        if stats.get("time_limited"):
            note.append("time-limited")
        if not exact_ok:
            note.append("Monte Carlo (estimate)")
        out.put(("done", result.value, wall, cpu, peak, ", ".join(note)))
        if exact_ok:
            from macdec_dsl.exact import evaluate_exact

            exact = evaluate_exact(model, result.policy, horizon=horizon).value
            out.put(("exact", exact))
        else:
            out.put(("no-exact",))  # too large to evaluate exactly: the tie column stays blank
    except Exception as exc:  # noqa: BLE001 - reported as the row's note
        import traceback

        where = traceback.extract_tb(exc.__traceback__)[-1]
        out.put(("error", f"{type(exc).__name__}: {exc} (at {Path(where.filename).name}:{where.lineno})"))


@dataclass
class Run:
    problem: str
    planner: str
    h: int | str
    value: float | None = None
    optimum: float | None = None
    wall: float | None = None
    cpu: float | None = None
    peak_kib: int | None = None
    tie: str = ""
    note: str = ""
    target: Target | None = None  # O-MBDP's value target (optimum/floor and tolerance)
    time_limit: float | None = None  # O-MBDP's time target, seconds of wall time
    floor: bool = False  # ``optimum`` is Dec-Tiger's repetition floor, not an optimum


def run_one(problem: Problem, planner: str, h: int, budget: float, prune: bool = True) -> Run:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    # not a daemon: the staged planner runs its points on worker processes of its own
    proc = ctx.Process(target=_child, args=(problem, planner, h, prune, q), daemon=False)
    proc.start()
    run = Run(problem.name, planner, h)
    last_level: tuple[Any, float] | None = None
    try:
        msg = _get(q, proc, LOAD_TIMEOUT)
        if msg is None or msg[0] != "ready":
            run.note = _describe(msg, "failed while loading")
            return run
        run.h = msg[1]
        deadline = time.monotonic() + budget
        while True:
            msg = _get(q, proc, max(0.0, deadline - time.monotonic()))
            if msg is None:
                where = (
                    f"; reached level {last_level[0]} of {run.h} after {last_level[1]:.0f} s"
                    if last_level
                    else ""
                )
                run.note = f"stopped: over the {budget:.0f} s budget{where}"
                return run
            if msg[0] == "progress":
                last_level = (msg[1], msg[2])
                continue
            break
        if msg[0] == "refused":
            run.note = f"refused ({msg[2]:.1f} s): {msg[1]}"
            return run
        if msg[0] != "done":
            run.note = _describe(msg, "failed")
            return run
        _, run.value, run.wall, run.cpu, run.peak_kib, run.note = msg
        while True:
            msg = _get(q, proc, EVAL_TIMEOUT)
            if msg is None or msg[0] != "progress":
                break
        if msg is not None and msg[0] == "exact":
            assert run.value is not None
            run.tie = "ok" if abs(msg[1] - run.value) <= TIE_TOL else f"MISMATCH: exact {msg[1]:.9g}"
        elif msg is not None and msg[0] != "no-exact":
            run.tie = _describe(msg, "evaluation failed")
        return run
    finally:
        if proc.is_alive():
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.join()


def _get(q: Any, proc: Any, timeout: float) -> tuple[Any, ...] | None:
    end = time.monotonic() + timeout
    while True:
        try:
            return q.get(timeout=min(1.0, max(0.01, end - time.monotonic())))  # type: ignore[no-any-return]
        except queue.Empty:
            if time.monotonic() >= end:
                return None
            if not proc.is_alive():
                try:
                    return q.get(timeout=1.0)  # type: ignore[no-any-return]
                except queue.Empty:
                    return ("error", f"process exited with code {proc.exitcode}")


def _describe(msg: tuple[Any, ...] | None, what: str) -> str:
    if msg is None:
        return f"{what}: timed out"
    return f"{what}: {msg[1]}" if msg[0] == "error" else f"{what}: unexpected {msg[0]}"


# --------------------------------------------------------------------------------------- main
def _git(*args: str) -> str:
    import subprocess

    try:
        return subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def current_commit() -> str:
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    if _git("status", "--porcelain", "--", "macdec_dsl"):
        commit += " + uncommitted changes in macdec_dsl/"
    return commit


def machine() -> dict[str, str]:
    import numpy

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = current_commit()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "affinity": str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "",
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "load": " ".join(f"{x:.2f}" for x in load),
        "commit": commit,
    }


def fmt_value(x: float | None) -> str:
    return "" if x is None else f"{x:.6f}".rstrip("0").rstrip(".") if abs(x) < 1e6 else f"{x:.6g}"


def fmt_reference(run: Run) -> str:
    if run.optimum is None:
        return ""
    return f"{fmt_value(run.optimum)} (floor)" if run.floor else fmt_value(run.optimum)


def gap(run: Run) -> str:
    if run.value is None or run.optimum is None:
        return ""
    d = run.optimum - run.value
    if abs(d) <= EXACT_TOL:  # NOTES.md rounds to 6 decimals
        return "0"
    rel = f" ({100 * d / abs(run.optimum):.2f}%)" if run.optimum else ""
    return f"{d:.6g}{rel}"


def fmt_mem(kib: int | None) -> str:
    if kib is None:
        return ""
    return f"{kib / 1024:.1f}"


def fmt_time(t: float | None) -> str:
    return "" if t is None else f"{t:.2f}" if t < 100 else f"{t:.0f}"


def target_text(run: Run) -> str:
    t = run.target
    parts = []
    if t is not None:
        if t.kind == "floor":
            parts.append(f"≥ floor ({t.source.removeprefix('floor ')})")
        elif t.rel is None:
            parts.append(f"optimum ±{EXACT_TOL:g} ({t.source})")
        else:
            parts.append(f"within {100 * t.rel:g}% ({t.source})")
    if run.time_limit is not None:
        parts.append(f"< {run.time_limit:g} s")
    return ", ".join(parts)


def has_target(run: Run) -> bool:
    return run.target is not None or run.time_limit is not None


def value_misses(run: Run) -> list[str]:
    """What the value misses of its target (empty: met, or no value target)."""
    t, misses = run.target, []
    if t is None or run.value is None:
        return ["no value"] if t is not None else []
    d = run.value - t.ref
    if t.kind == "floor":
        if run.value < t.ref - EXACT_TOL:
            misses.append(f"value {d:.6g} below the floor")
    elif t.rel is None:
        if abs(d) > EXACT_TOL:
            misses.append(f"value {d:+.6g} off the optimum")
    elif abs(d) > t.rel * abs(t.ref):
        misses.append(f"value {100 * d / abs(t.ref):+.2f}% off (> {100 * t.rel:g}%)")
    if run.tie.startswith("MISMATCH"):
        misses.append("value not reproduced by the exact evaluation")
    return misses


def meets(run: Run) -> str:
    """'yes', or 'no: ...' with what missed; '' for a row without a target."""
    if not has_target(run):
        return ""
    if run.value is None:
        return f"no: {run.note.split(':', 1)[0] or 'no value'}"
    misses = value_misses(run)
    value_ok = not misses
    if run.time_limit is not None and (run.wall is None or run.wall >= run.time_limit):
        misses.append(f"time {fmt_time(run.wall)} s > {run.time_limit:g} s")
    if not misses:
        return "yes"
    if value_ok and run.target is not None:
        return f"no: value ok, {misses[0]}"
    return "no: " + "; ".join(misses)


COLUMNS = [
    "problem",
    "h",
    "planner",
    "value",
    "optimum / floor",
    "gap (rel.)",
    "target",
    "meets target",
    "wall s",
    "CPU s",
    "+peak RSS MiB",
    "tie",
    "note",
]


def row_cells(run: Run) -> list[str]:
    return [
        run.problem,
        str(run.h),
        run.planner,
        fmt_value(run.value),
        fmt_reference(run),
        gap(run),
        target_text(run),
        meets(run),
        fmt_time(run.wall),
        fmt_time(run.cpu),
        fmt_mem(run.peak_kib),
        run.tie,
        run.note,
    ]


MADP_COLS = [
    "problem",
    "h",
    "value",
    "MADP brute force s",
    "O-DP no pruning s (best)",
    "median s",
    "CPU s (best)",
    "speed-up",
    "target",
]


def summary(runs: list[Run], madp_rows: list[list[str]]) -> str:
    targeted = [r for r in runs if has_target(r)]
    met = sum(meets(r) == "yes" for r in targeted)
    valued = [r for r in targeted if r.target is not None]
    text = (
        f"meets target: {met} of {len(targeted)} rows with a target "
        f"({sum(meets(r) == 'yes' for r in valued)} of {len(valued)} with a value target; "
        f"{sum(not value_misses(r) for r in valued)} of {len(valued)} on value alone)"
    )
    if madp_rows:
        text += (
            f"; MADP comparison: {sum(r[-1].endswith(': met') for r in madp_rows)} of {len(madp_rows)} met"
        )
    return text


def collect(args: argparse.Namespace, console: Any) -> tuple[list[Run], list[list[str]]]:
    """Run the selected rows (and the MADP comparison), one fresh process each."""
    notes = benchmarks_dir() / "dpomdp" / "NOTES.md"
    optima = read_optima(notes) if notes.exists() else {}
    runs: list[Run] = []
    problems = [
        p for p in PROBLEMS if args.only is None or any(s.lower() in p.name.lower() for s in args.only)
    ]
    if not (benchmarks_dir() / "dpomdp").is_dir():
        console.print(f"[yellow]no shared benchmarks at {benchmarks_dir()}: only the DSL domains[/]")
        problems = [p for p in problems if p.kind == "dsl"]
    for problem in problems:
        for planner, horizons in (("O-DP", problem.odp), ("O-MBDP", problem.ombdp)):
            if args.quick:
                horizons = [h for h in horizons if 0 < h <= 6]
            if args.targets:  # only O-MBDP rows with a value target (the issue's table)
                horizons = [
                    h for h in horizons if planner == "O-MBDP" and value_target(problem.notes, h, optima)
                ]
            last: tuple[int, float] | None = None
            skip: str | None = None
            for h in horizons:
                if skip is None and last is not None and h > 0:
                    predicted = last[1] * h / last[0]
                    if predicted > args.budget:
                        skip = f"skipped: predicted {predicted:.0f} s from h={last[0]} (linear in h) > budget"
                if skip is not None:
                    run = Run(problem.name, planner, h, note=skip)
                else:
                    run = run_one(problem, planner, h, args.budget)
                if isinstance(run.h, int):
                    ref = value_target(problem.notes, run.h, optima)
                    if ref is not None:
                        run.optimum, run.floor = ref.ref, ref.kind == "floor"
                    if planner == "O-MBDP":  # the targets are O-MBDP's (default settings)
                        run.target, run.time_limit = ref, time_target(run.h)
                if problem.name.startswith("Warehouse") and run.note.startswith("refused"):
                    run.note = "not supported yet: " + run.note.split(": ", 1)[1]
                runs.append(run)
                console.print(
                    f"  {problem.name} {planner} h={run.h}: {fmt_value(run.value)} "
                    f"{fmt_time(run.wall)} s {run.tie} {run.note} [{meets(run) or 'no target'}]",
                    markup=False,
                )
                if skip is not None:
                    continue
                if run.wall is not None and run.wall > 0.05:
                    last = (int(run.h), run.wall)
                elif run.note.startswith("stopped"):
                    skip = f"skipped: h={run.h} went over the budget"
                elif run.note.startswith("refused"):
                    skip = f"skipped: refused at h={run.h}"

    # O-DP exhaustive (no pruning) against MADP's brute force
    madp_rows = []
    by_name = {p.name: p for p in PROBLEMS}
    for name, h, madp_s, target in MADP:
        if name not in {p.name for p in problems}:
            continue
        times, cpus, value = [], [], None
        for _ in range(args.repeat):
            run = run_one(by_name[name], "O-DP", h, args.budget, prune=False)
            if run.wall is None:
                break
            times.append(run.wall)
            cpus.append(run.cpu or 0.0)
            value = run.value
        if not times:
            madp_rows.append([name, str(h), "", f"{madp_s:.2f}", "", "", "", "", f"<= {target}: failed"])
            continue
        best_t = min(times)
        madp_rows.append(
            [
                name,
                str(h),
                fmt_value(value),
                f"{madp_s:.2f}",
                f"{best_t:.2f}",
                f"{statistics.median(times):.2f}",
                f"{min(cpus):.2f}",
                f"{madp_s / best_t:.1f}x",
                f"<= {target}: {'met' if best_t <= target else 'MISSED'}",
            ]
        )
        console.print(f"  MADP comparison {name} h={h}: {times}")
    return runs, madp_rows


def save_json(path: Path, results: dict[str, Any]) -> None:
    data = dict(results, runs=[dataclasses.asdict(r) for r in results["runs"]])
    path.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def load_json(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    runs = []
    for r in data["runs"]:
        target = r.pop("target", None)
        runs.append(Run(**r, target=Target(**target) if target else None))
    data["runs"] = runs
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET, help="seconds per run (default 300)")
    parser.add_argument("--quick", action="store_true", help="horizons up to 6 only, no warehouse")
    parser.add_argument(
        "--targets",
        action="store_true",
        help="only the O-MBDP rows with a value target (issue 15), and the MADP comparison",
    )
    parser.add_argument("--only", nargs="*", default=None, help="problems whose name contains one of these")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of the MADP comparison runs")
    parser.add_argument(
        "--json", type=Path, default=None, metavar="FILE", help="also write the results to FILE"
    )
    parser.add_argument(
        "--from-json", type=Path, default=None, metavar="FILE", help="run nothing: report the results in FILE"
    )
    parser.add_argument("--write-docs", action="store_true", help=f"write {DOCS.relative_to(ROOT)}")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 180))
    if args.from_json is not None:
        results = load_json(args.from_json)
        console.print(f"results of `{results['command']}` read from {args.from_json}")
    else:
        command = "python bench/planners.py " + " ".join(sys.argv[1:] if argv is None else argv)
        command = " ".join(a for a in command.split() if not a.startswith("--write-docs")).strip()
        info = machine()
        started = time.perf_counter()
        runs, madp_rows = collect(args, console)
        end_commit = current_commit()
        if end_commit != info["commit"]:
            info["commit"] += f" at the start, {end_commit} at the end"
        results = {
            "command": command,
            "elapsed": time.perf_counter() - started,
            "info": info,
            "budget": args.budget,
            "repeat": args.repeat,
            "runs": runs,
            "madp_rows": madp_rows,
        }
        if args.json is not None:
            save_json(args.json, results)
            console.print(f"wrote {args.json}")
    runs, madp_rows, info = results["runs"], results["madp_rows"], results["info"]

    table = Table(title="Planners: value, optimum or floor, target, time, memory")
    for c in COLUMNS:
        table.add_column(
            c,
            overflow="fold",
            justify="right"
            if c in ("h", "value", "optimum / floor", "wall s", "CPU s", "+peak RSS MiB")
            else "left",
        )
    for run in runs:
        table.add_row(*row_cells(run))
    console.print(table)
    if madp_rows:
        t2 = Table(
            title=f"O-DP exhaustive (prune=False) vs MADP brute force, best of {results['repeat']} fresh processes"
        )
        for c in MADP_COLS:
            t2.add_column(c)
        for r in madp_rows:
            t2.add_row(*r)
        console.print(t2)
    console.print(summary(runs, madp_rows), markup=False)
    console.print(f"machine: {info}; total {results['elapsed']:.0f} s", markup=False)
    if args.write_docs:
        text = render_docs(results, args.from_json)
        old = DOCS.read_text(encoding="utf-8") if DOCS.exists() else ""
        DOCS.write_text(keep_sections(text, old), encoding="utf-8")
        console.print(f"wrote {DOCS.relative_to(ROOT)}")
    return 0


KEPT_SECTIONS = ("user-models", "stopping")  # maintained by bench/user_models.py and bench/stopping.py


def keep_sections(text: str, old: str) -> str:
    """``text`` with the sections other scripts maintain in ``old`` (the file being replaced),
    each between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``, appended in that order."""
    for name in KEPT_SECTIONS:
        begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
        start = old.find(begin)
        stop = old.find(end, start + 1) if start >= 0 else -1
        if start >= 0 and stop >= 0:
            text = text.rstrip("\n") + "\n\n" + old[start : stop + len(end)] + "\n"
    return text


def _md_table(cols: list[str], rows: list[list[str]]) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def render_docs(results: dict[str, Any], from_json: Path | None = None) -> str:
    runs: list[Run] = results["runs"]
    madp_rows: list[list[str]] = results["madp_rows"]
    info: dict[str, str] = results["info"]
    elapsed: float = results["elapsed"]
    source = f" (written from its results file, `--from-json {from_json.name}`)" if from_json else ""
    floors = "; ".join(
        f"h={h}: {v:.6f} = {how.replace('h3', '5.190812').replace('h4', '4.802755').replace('h5', '7.026451').replace('h8', '12.217')}"
        for h, (v, how) in DECTIGER_FLOORS.items()
    )
    madp = ""
    if madp_rows:
        madp = f"""
## O-DP exhaustive vs the MADP Toolbox brute force

O-DP with `prune=False` (every legal tree, every joint policy evaluated), best and median of
{results["repeat"]} fresh processes, against the MADP Toolbox's brute-force planner timed on this machine.

{_md_table(MADP_COLS, madp_rows)}
"""
    affinity = info.get("affinity", "")
    cores = f"{info['cores']} cores" + (
        f" ({affinity} available to the run)" if affinity and affinity != info["cores"] else ""
    )
    return f"""# Planner benchmarks

Generated by `{results["command"]}`{source} (total {elapsed:.0f} s); do not edit by hand.

## Machine

- platform: {info["platform"]}
- CPU: {info["cpu"]}, {cores}
- Python {info["python"]}, numpy {info["numpy"]}
- code: commit {info["commit"]}
- load average when the run started: {info["load"]} (other work on the machine inflates wall times; CPU
  time is the solve's own process time)

## How to read it

- **value**: what the planner reports for its policy at horizon h (h decision steps). **optimum /
  floor**: the exact optimum, from `../shared/benchmarks/dpomdp/NOTES.md`'s table of exact values
  (MADP Toolbox, GMAA*-ICE on this machine, and its "Longer horizons" line) or, where NOTES.md lacks
  it or has fewer decimals, from the table in `bench/planners.py` ({ISSUE15_SOURCE}); for Dec-Tiger
  at h = 20, 50, 100, which have no published optimum, the repetition floor (opening a door resets
  the tiger, so optimal short policies played one after another earn the sum of their optima):
  {floors}. Blank where none is known. **gap**: optimum (or floor) − value, and relative to it.
- **target** and **meets target** (issue 15; for O-MBDP at its default settings, O-DP rows have
  none): Dec-Tiger h = 5..10 within 3% of the optimum, h = 20, 50, 100 at least the exact floor
  above (not its rounding 32.98 / 84.89 / 170.91; with {EXACT_TOL:g} slack for the 6-decimal
  optima it sums); BoxPushing h = 4 within 1% (≥ 97.6); GridSmall with γ = 1 h = 2..8 within 2%;
  FireFighting 2-3-3 h = 2..6, Mars h = 2..4 and Grid3x3corners h = 10 within 1%; Recycling
  (γ = 1) h = 10, 50, 70 and Broadcast h = 100 within 0.1%; every other horizon NOTES.md has an
  exact optimum for: that optimum within {EXACT_TOL:g}. Time: every row with h ≤ 10 under 10 s
  and every h = 100 row under 60 s (wall time of the solve). A row meets its target when the value
  is within its tolerance, the exact re-evaluation reproduces it (tie) and the time is under its
  limit; otherwise the column says what missed (`no: value ok, time 12.3 s > 10 s`). Rows with no
  value target show the time target alone where one applies.
- **tie**: `ok` when an exact evaluation of the returned policy (`macdec_dsl.exact.evaluate_exact`)
  equals the reported value within {TIE_TOL:g}; blank where the model is too large to evaluate exactly.
- **wall s / CPU s**: the solve call only, in a fresh process per run (no import or model loading).
  CPU s is that process's own time: the warehouse's staged planner also runs worker processes (one
  per core), whose time it does not include; its wall time is the figure to read.
- **+peak RSS MiB**: increase of the process's peak resident set size during the solve
  (`resource.getrusage(RUSAGE_SELF).ru_maxrss` after minus before, fresh process): a lower bound on
  the solve's peak memory, including numpy buffers.
- Problems: the shared MADP `.dpomdp` files (Recycling with γ forced to 1, GridSmall with its own
  γ = 0.9 and again with γ forced to 1), the project's DSL domains (`domains/*.mdp`, same tensors;
  Recycling with γ = 1; the targets of the file they mirror) and the 3-robot warehouse
  (`domains/warehouse_nocomm.mdp`, its own horizon). `--targets` runs only the O-MBDP rows with a
  value target (and the MADP comparison); without it the extras (O-DP, further horizons, the
  warehouse) run too.
- O-DP: `solve_odp` (dominance pruning on); a refusal over its limits is shown. O-MBDP: `solve_ombdp`
  with default `Settings` (seed 0). Per-run budget {results["budget"]:.0f} s: a run over it is stopped and
  larger horizons of that planner and problem are skipped, as is a horizon whose time predicted
  linearly from the last finished horizon exceeds the budget.

## Results

{_md_table(COLUMNS, [row_cells(r) for r in runs])}

{summary(runs, madp_rows)}.
{madp}"""


if __name__ == "__main__":
    raise SystemExit(main())
