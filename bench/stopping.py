"""Stopping early: how closely ``--time-limit`` is kept, and how fast Ctrl-C leaves a policy.

    python bench/stopping.py [--only NAME ...] [--limit S] [--after S] [--write-docs]

For every planner path (per-step exact O-MBDP, the staged Monte Carlo planner, O-DP handing
over to O-MBDP, per-step Monte Carlo O-MBDP) one model that takes much longer than the limit:

* ``macdec solve MODEL --time-limit S --json`` in a fresh process: the planner's own seconds
  (``settings.seconds``: planning, without start-up, loading and the final evaluation)
  against the limit, and the policy's evaluation;
* ``macdec solve MODEL`` with SIGINT sent ``--after`` seconds after the first progress line:
  the seconds from the signal to the process's exit, its exit code (130 expected) and whether
  the policy file it wrote loads, validates and is marked ``interrupted``.

Each run is alone; wall times on a loaded machine are longer. ``--write-docs`` puts the table
in docs/benchmarks.md between ``<!-- stopping:begin -->`` and ``<!-- stopping:end -->``.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "benchmarks" / "dpomdp"


@dataclass(frozen=True)
class Case:
    name: str
    path: Path
    args: tuple[str, ...]


CASES = [
    Case(
        "per-step exact O-MBDP (Dec-Tiger h=100, max-trees 8)",
        ROOT / "domains/dectiger.mdp",
        ("--horizon", "100", "--max-trees", "8"),
    ),
    Case(
        "staged Monte Carlo (bench/domains/patrol.mdp)",
        ROOT / "bench/domains/patrol.mdp",
        ("--algorithm", "o-mbdp"),
    ),
    Case(
        "O-DP -> O-MBDP (Recycling h=5)",
        SHARED / "recycling.dpomdp",
        ("--algorithm", "o-dp", "--horizon", "5"),
    ),
    Case(
        "per-step Monte Carlo O-MBDP (Dec-Tiger .dpomdp, no heuristic, h=30, 600-byte budget)",
        SHARED / "dectiger.dpomdp",
        ("--algorithm", "o-mbdp", "--horizon", "30", "--max-memory", "600"),
    ),
]


def solve_cmd(case: Case, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "macdec_dsl", "solve", str(case.path), *case.args, "-o", str(out), *extra]


def time_limited(case: Case, limit: float, tmp: Path) -> str:
    out = tmp / "limited.policy.json"
    proc = subprocess.run(
        solve_cmd(case, out, "--time-limit", str(limit), "--json", "-q"), capture_output=True, text=True
    )
    if proc.returncode != 0:
        return f"exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}"
    data = json.loads(proc.stdout)
    seconds = data["seconds"]
    return f"{seconds:.2f} s for a {limit:g} s limit ({100 * (seconds - limit) / limit:+.1f}%), value {data['value']:.4f}"


def interrupted(case: Case, after: float, tmp: Path) -> str:
    from macdec_dsl import pipeline
    from macdec_dsl.policy import load_policy

    out = tmp / "interrupted.policy.json"
    proc = subprocess.Popen(solve_cmd(case, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    for line in proc.stderr:
        if " level " in line:
            break
    time.sleep(after)
    if proc.poll() is not None:
        return "finished before the signal"
    sent = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    proc.communicate()
    latency = time.perf_counter() - sent
    try:
        horizon = next(
            (int(a) for k, a in zip(case.args, case.args[1:], strict=False) if k == "--horizon"), None
        )
        model = pipeline.load_any(case.path, horizon).model
        policy = load_policy(out, model)
        state = "valid, interrupted" if policy.planner.get("interrupted") else "valid, not marked"
    except Exception as exc:  # noqa: BLE001 - reported in the table
        state = f"not valid: {exc}"
    return f"exit {proc.returncode} {latency:.2f} s after SIGINT; policy {state}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--limit", type=float, default=10.0, help="the --time-limit (seconds)")
    parser.add_argument("--after", type=float, default=3.0, help="SIGINT this long after the first level")
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    lines = ["| path | --time-limit | Ctrl-C |", "|---|---|---|"]
    print("\n".join(lines))
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        for case in CASES:
            if args.only and not any(o in case.name for o in args.only):
                continue
            if not case.path.exists():
                lines.append(f"| {case.name} | missing {case.path} | |")
            else:
                limited, stopped = time_limited(case, args.limit, tmp), interrupted(case, args.after, tmp)
                lines.append(f"| {case.name} | {limited} | {stopped} |")
            print(lines[-1], flush=True)
    if args.write_docs:
        write_docs(lines, args)


def write_docs(lines: list[str], args: argparse.Namespace) -> None:
    """Put the table in docs/benchmarks.md between its markers (appended when absent)."""
    import os
    import platform

    docs = ROOT / "docs" / "benchmarks.md"
    begin, end = "<!-- stopping:begin -->", "<!-- stopping:end -->"
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    text = "\n".join(
        [
            begin,
            "## Stopping early (bench/stopping.py)",
            "",
            f"Generated by `python bench/stopping.py --limit {args.limit:g} --after {args.after:g} "
            f"--write-docs` (commit {commit}, {platform.platform()}, {os.cpu_count()} cores, other work "
            "running). Time-limit column: the planner's own seconds (`settings.seconds`, without start-up, "
            "loading and the final evaluation) against the limit. Ctrl-C column: SIGINT "
            f"{args.after:g} s after the first progress line; seconds from the signal to the exit, and "
            "whether the policy written loads, validates and is marked `interrupted`. A planner that stops "
            "finishes the levels left with one tree and one point each: the overshoot is that, a fraction "
            "of a second to two seconds whatever the limit.",
            "",
            *lines,
            end,
        ]
    )
    current = docs.read_text(encoding="utf-8") if docs.exists() else ""
    start, stop = current.find(begin), current.find(end)
    if start >= 0 and stop > start:
        current = current[:start] + text + current[stop + len(end) :]
    else:
        current = current.rstrip("\n") + "\n\n" + text + "\n"
    docs.write_text(current, encoding="utf-8")


if __name__ == "__main__":
    main()
