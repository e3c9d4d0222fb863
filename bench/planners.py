"""The planners on the standard benchmarks: value, published optimum, gap, time, memory.

    python bench/planners.py [--budget S] [--quick] [--only NAME ...] [--write-docs]

Problems: the shared MADP files (``../shared/benchmarks/dpomdp`` or ``$MACDEC_BENCHMARKS``)
Dec-Tiger, Broadcast, Recycling (γ forced to 1), GridSmall (the file's γ = 0.9) and
BoxPushing, plus the project's own DSL versions of Dec-Tiger, Broadcast and Recycling (γ = 1)
from ``domains/``, and the 3-robot warehouse (``domains/warehouse_nocomm.mdp``, its own
horizon). O-DP runs at h = 2, 3 (it refuses when over its limits; the refusal is shown);
O-MBDP (default Settings, seed 0) at h = 2..6, 10, 50, 100.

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

``--write-docs`` writes docs/benchmarks.md (the tables, the machine, the command); the section
bench/user_models.py maintains there (between ``<!-- user-models:begin -->`` and
``<!-- user-models:end -->``) is kept, at the end of the file.
"""

from __future__ import annotations

import argparse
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
    Problem("Dec-Tiger", "file", "dectiger.dpomdp", ("dectiger", "1")),
    Problem("Broadcast", "file", "broadcastChannel.dpomdp", ("broadcastChannel", "1")),
    Problem("Recycling γ=1", "file", "recycling.dpomdp", ("recycling", "1"), discount=1.0),
    Problem("GridSmall γ=0.9", "file", "GridSmall.dpomdp", ("GridSmall", "0.9 (file)")),
    Problem("BoxPushing", "file", "boxPushingUAI07.dpomdp", ("boxPushingUAI07", "1")),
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
    import subprocess

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
            ).stdout.strip()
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
        "numpy": numpy.__version__,
        "load": " ".join(f"{x:.2f}" for x in load),
        "commit": commit,
    }


def fmt_value(x: float | None) -> str:
    return "" if x is None else f"{x:.6f}".rstrip("0").rstrip(".") if abs(x) < 1e6 else f"{x:.6g}"


def gap(run: Run) -> str:
    if run.value is None or run.optimum is None:
        return ""
    d = run.optimum - run.value
    if abs(d) <= 1e-6:  # NOTES.md rounds to 6 decimals
        return "0"
    rel = f" ({100 * d / abs(run.optimum):.2f}%)" if run.optimum else ""
    return f"{d:.6g}{rel}"


def fmt_mem(kib: int | None) -> str:
    if kib is None:
        return ""
    return f"{kib / 1024:.1f}"


def fmt_time(t: float | None) -> str:
    return "" if t is None else f"{t:.2f}" if t < 100 else f"{t:.0f}"


COLUMNS = [
    "problem",
    "h",
    "planner",
    "value",
    "optimum",
    "gap (rel.)",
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
        fmt_value(run.optimum),
        gap(run),
        fmt_time(run.wall),
        fmt_time(run.cpu),
        fmt_mem(run.peak_kib),
        run.tie,
        run.note,
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET, help="seconds per run (default 300)")
    parser.add_argument("--quick", action="store_true", help="horizons up to 6 only, no warehouse")
    parser.add_argument("--only", nargs="*", default=None, help="problems whose name contains one of these")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of the MADP comparison runs")
    parser.add_argument("--write-docs", action="store_true", help=f"write {DOCS.relative_to(ROOT)}")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 180))
    info = machine()
    notes = benchmarks_dir() / "dpomdp" / "NOTES.md"
    optima = read_optima(notes) if notes.exists() else {}
    started = time.perf_counter()
    runs: list[Run] = []
    problems = [
        p for p in PROBLEMS if args.only is None or any(s.lower() in p.name.lower() for s in args.only)
    ]
    if not (benchmarks_dir() / "dpomdp").is_dir():
        console.print(f"[yellow]no shared benchmarks at {benchmarks_dir()}: only the DSL domains[/]")
        problems = [p for p in problems if p.kind == "dsl"]
    for problem in problems:
        best = optima.get(problem.notes, {}) if problem.notes else {}
        for planner, horizons in (("O-DP", problem.odp), ("O-MBDP", problem.ombdp)):
            if args.quick:
                horizons = [h for h in horizons if 0 < h <= 6]
            last: tuple[int, float] | None = None
            skip: str | None = None
            for h in horizons:
                if skip is None and last is not None and h > 0:
                    predicted = last[1] * h / last[0]
                    if predicted > args.budget:
                        skip = f"skipped: predicted {predicted:.0f} s from h={last[0]} (linear in h) > budget"
                if skip is not None:
                    runs.append(Run(problem.name, planner, h, optimum=best.get(h), note=skip))
                    console.print(f"  {problem.name} {planner} h={h}: {skip}")
                    continue
                run = run_one(problem, planner, h, args.budget)
                if isinstance(run.h, int):
                    run.optimum = best.get(run.h)
                if problem.name.startswith("Warehouse") and run.note.startswith("refused"):
                    run.note = "not supported yet: " + run.note.split(": ", 1)[1]
                runs.append(run)
                console.print(
                    f"  {problem.name} {planner} h={run.h}: {fmt_value(run.value)} "
                    f"{fmt_time(run.wall)} s {run.tie} {run.note}"
                )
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
            madp_rows.append([name, str(h), "", f"{madp_s:.2f}", "", "", "", f"<= {target}", "failed"])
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
    madp_cols = [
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
    elapsed = time.perf_counter() - started

    table = Table(title="Planners: value, published optimum (NOTES.md), time, memory")
    for c in COLUMNS:
        table.add_column(
            c,
            overflow="fold",
            justify="right" if c in ("h", "value", "optimum", "wall s", "CPU s", "+peak RSS MiB") else "left",
        )
    for run in runs:
        table.add_row(*row_cells(run))
    console.print(table)
    if madp_rows:
        t2 = Table(
            title=f"O-DP exhaustive (prune=False) vs MADP brute force, best of {args.repeat} fresh processes"
        )
        for c in madp_cols:
            t2.add_column(c)
        for r in madp_rows:
            t2.add_row(*r)
        console.print(t2)
    console.print(f"machine: {info}; total {elapsed:.0f} s")
    if args.write_docs:
        command = "python bench/planners.py " + " ".join(sys.argv[1:] if argv is None else argv)
        text = render_docs(runs, madp_rows, madp_cols, info, command.strip(), args, elapsed)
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


def render_docs(
    runs: list[Run],
    madp_rows: list[list[str]],
    madp_cols: list[str],
    info: dict[str, str],
    command: str,
    args: argparse.Namespace,
    elapsed: float,
) -> str:
    return f"""# Planner benchmarks

Generated by `{command}` (total {elapsed:.0f} s); do not edit by hand.

## Machine

- platform: {info["platform"]}
- CPU: {info["cpu"]}, {info["cores"]} cores
- Python {info["python"]}, numpy {info["numpy"]}
- code: commit {info["commit"]}
- load average when the run started: {info["load"]} (other work on the machine inflates wall times; CPU
  time is the solve's own process time)

## How to read it

- **value**: what the planner reports for its policy at horizon h (h decision steps). **optimum**: the
  exact optimum from `../shared/benchmarks/dpomdp/NOTES.md` (MADP Toolbox, GMAA*-ICE), blank where
  none is published. **gap**: optimum − value (and relative to |optimum|).
- **tie**: `ok` when an exact evaluation of the returned policy (`macdec_dsl.exact.evaluate_exact`)
  equals the reported value within {TIE_TOL:g}; blank where the model is too large to evaluate exactly.
- **wall s / CPU s**: the solve call only, in a fresh process per run (no import or model loading).
  CPU s is that process's own time: the warehouse's staged planner also runs worker processes (one
  per core), whose time it does not include; its wall time is the figure to read.
- **+peak RSS MiB**: increase of the process's peak resident set size during the solve
  (`resource.getrusage(RUSAGE_SELF).ru_maxrss` after minus before, fresh process): a lower bound on
  the solve's peak memory, including numpy buffers.
- Problems: the shared MADP `.dpomdp` files (Recycling with γ forced to 1, GridSmall with its own
  γ = 0.9), the project's DSL domains (`domains/*.mdp`, same tensors; Recycling with γ = 1) and the
  3-robot warehouse (`domains/warehouse_nocomm.mdp`, its own horizon).
- O-DP: `solve_odp` (dominance pruning on); a refusal over its limits is shown. O-MBDP: `solve_ombdp`
  with default `Settings` (seed 0). Per-run budget {args.budget:.0f} s: a run over it is stopped and
  larger horizons of that planner and problem are skipped, as is a horizon whose time predicted
  linearly from the last finished horizon exceeds the budget.

## Results

{_md_table(COLUMNS, [row_cells(r) for r in runs])}

## O-DP exhaustive vs the MADP Toolbox brute force

O-DP with `prune=False` (every legal tree, every joint policy evaluated), best and median of
{args.repeat} fresh processes, against the MADP Toolbox's brute-force planner timed on this machine.

{_md_table(madp_cols, madp_rows)}
"""


if __name__ == "__main__":
    raise SystemExit(main())
