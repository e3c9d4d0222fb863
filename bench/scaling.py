"""Scaling of the execution backends (macdec_dsl/backend, docs/scaling.md): local worker
processes and Ray, on this machine.

    python bench/scaling.py [--episodes N] [--repeat R] [--cpus C] [--no-simulate] [--no-warm]
                            [--no-plan] [--plan-domain D] [--quiet-wait S] [--json FILE]

Simulation: ``macdec simulate domains/warehouse_nocomm.mdp heuristic -n N --json`` (default
10^6 episodes, seed 0) as a whole process, with ``--workers 1``, ``--workers C`` (default 2),
``--ray auto --workers 1`` and ``--ray auto --workers C`` (a new local Ray instance per run,
as a user's command starts one), the runs of one round interleaved, ``--repeat`` rounds
(default 3). The figure compared is the simulation's own time (the ``seconds`` of --json: the
episodes, from the first batch sent to the last result back, on workers prepared beforehand
by ``Backend.prepare``: forked workers inherit the parent's runtime and loaded kernel, each
Ray worker builds its own before the clock starts). Compiling the domain, starting Ray and
preparing its workers are in the process's wall time, given apart. Speed-ups are against ``--workers 1``, by the medians over rounds and by the
minima (on a shared machine other work only adds time, so the minima are the steadier); the
Ray path's overhead per episode is (Ray - local workers, C each) / N; the values of all the
runs must be identical. ``--report FILE`` prints the tables of a ``--json FILE`` again.

Warm: the same simulation from one Python process (``--no-warm`` skips it), on one local
worker, C local workers and a local Ray instance of C CPUs kept up between the runs, after a
first run that warmed Ray's workers up: the Ray path's steady cost per episode.

Planning: ``macdec solve domains/warehouse_signal.mdp --algorithm o-mbdp`` (scenario 3 of the
paper, its default six stages, seed 0) with ``--workers C`` and with ``--ray auto --workers
C``, ``--repeat`` rounds (at least 2 for the plan), compared by the planning seconds of
--json (Ray's start excluded) and checked to give the same policy value.

Targets (issue 23): 2 workers >= 1.8x one on 2 cores; Ray local >= 1.6x; the plan through Ray
no more than 15% slower than through local workers. The machine may be shared: before each run
the bench waits (up to ``--quiet-wait`` seconds, default 60) for it to be 90% idle and prints
the idle share it saw, and every figure is the median of the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SIM_DOMAIN = ROOT / "domains" / "warehouse_nocomm.mdp"
PLAN_DOMAIN = ROOT / "domains" / "warehouse_signal.mdp"
TARGETS = {"local": 1.8, "ray": 1.6, "plan": 1.15}


def macdec(*args: str) -> tuple[dict[str, Any], float]:
    """The --json output of ``macdec ARGS`` run as a process, and its wall seconds."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "macdec_dsl", *args, "--json"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"macdec {' '.join(args)} failed ({done.returncode}):\n{done.stderr}")
    return json.loads(done.stdout), wall


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def idle_share(seconds: float = 2.0) -> float:
    """The share of the machine's CPU time that was idle over the next ``seconds`` (Linux)."""

    def sample() -> tuple[int, int]:
        with open("/proc/stat", encoding="ascii") as handle:
            fields = [int(x) for x in handle.readline().split()[1:9]]
        return fields[3] + fields[4], sum(fields)

    idle0, total0 = sample()
    time.sleep(seconds)
    idle1, total1 = sample()
    return (idle1 - idle0) / max(1, total1 - total0)


def wait_quiet(most: float) -> str:
    """Wait up to ``most`` seconds for the machine to be at least 90% idle; what was seen."""
    deadline = time.perf_counter() + most
    idle = idle_share()
    while idle < 0.9 and time.perf_counter() < deadline:
        idle = idle_share()
    return f"{idle:.0%} idle"


def simulate_rounds(episodes: int, cpus: int, repeat: int, quiet: float) -> dict[str, Any]:
    configs = {
        "1 local worker": ["--workers", "1"],
        f"{cpus} local workers": ["--workers", str(cpus)],
        "Ray local, 1 CPU": ["--ray", "auto", "--workers", "1"],
        f"Ray local, {cpus} CPUs": ["--ray", "auto", "--workers", str(cpus)],
    }
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in configs}
    for r in range(repeat):
        print(f"simulate round {r + 1}/{repeat} ({load()})", file=sys.stderr, flush=True)
        for name, extra in configs.items():
            before = wait_quiet(quiet)
            out, wall = macdec("simulate", str(SIM_DOMAIN), "heuristic", "-n", str(episodes), *extra)
            runs[name].append((out["seconds"], wall, out["mean"]))
            print(f"  {name}: {out['seconds']:.2f} s ({wall:.1f} s wall; before: {before})", file=sys.stderr)
    return {"episodes": episodes, "cpus": cpus, "runs": runs}


def warm_rounds(episodes: int, cpus: int, repeat: int, quiet: float) -> dict[str, Any]:
    """The same simulation from one Python process, on backends kept up between runs: Ray's
    workers are warm (the model shipped and unpickled, numba loaded) after a first run."""
    sys.path.insert(0, str(ROOT))
    from macdec_dsl import backend
    from macdec_dsl.backend.local import Local
    from macdec_dsl.backend.raycluster import RayBackend
    from macdec_dsl.pipeline import compile_path
    from macdec_dsl.policy import heuristic_policy
    from macdec_dsl.simulate import simulate

    model = compile_path(SIM_DOMAIN)
    policy = heuristic_policy(model)
    ray = RayBackend("auto", cpus)
    configs = {
        "1 local worker": Local(1),
        f"{cpus} local workers": Local(cpus),
        f"Ray local, {cpus} CPUs": ray,
    }
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in configs}
    try:
        with backend.use(ray):
            simulate(model, policy, episodes=episodes)  # warm the workers up
        for r in range(repeat):
            print(f"warm round {r + 1}/{repeat} ({load()})", file=sys.stderr, flush=True)
            for name, where in configs.items():
                before = wait_quiet(quiet)
                with backend.use(where):
                    result = simulate(model, policy, episodes=episodes)
                runs[name].append((result.seconds, result.seconds, result.mean))
                print(f"  {name}: {result.seconds:.2f} s (before: {before})", file=sys.stderr, flush=True)
    finally:
        ray.close()
    return {"episodes": episodes, "cpus": cpus, "runs": runs}


def plan_rounds(domain: Path, cpus: int, repeat: int, quiet: float) -> dict[str, Any]:
    configs = {
        f"{cpus} local workers": ["--workers", str(cpus)],
        f"Ray local, {cpus} CPUs": ["--ray", "auto", "--workers", str(cpus)],
    }
    out_dir = ROOT / "build" / "scaling"
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in configs}
    for r in range(max(2, repeat)):
        print(f"plan round {r + 1} ({load()})", file=sys.stderr, flush=True)
        for k, (name, extra) in enumerate(configs.items()):
            target = out_dir / f"plan{k}.policy.json"
            args = ["solve", str(domain), "--algorithm", "o-mbdp", "--quiet", "-o", str(target), *extra]
            before = wait_quiet(quiet)
            out, wall = macdec(*args)
            runs[name].append((out["seconds"], wall, out["value"]))
            print(f"  {name}: {out['seconds']:.1f} s ({wall:.1f} s wall; before: {before})", file=sys.stderr)
    return {"domain": str(domain.relative_to(ROOT)), "cpus": cpus, "runs": runs}


def median(values: list[float]) -> float:
    return statistics.median(values)


def table(runs: dict[str, list[list[float]]], unit: str, targets: dict[int, str], wall: bool) -> list[str]:
    """One markdown table: per backend the median and min-max seconds, the speed-ups against
    the first row by medians and by minima (noise on a shared machine only adds time), the
    target, the process's wall seconds (``wall``) and the value."""
    names = list(runs)
    secs = {name: [r[0] for r in runs[name]] for name in names}
    base = secs[names[0]]
    head = f"| backend | {unit} s, median (min-max) | speed-up (medians) | speed-up (minima) | target |"
    head += " process wall s |" * wall + " value |"
    lines = [head, "|---" * (6 + wall) + "|"]
    for k, name in enumerate(names):
        row = f"| {name} | {median(secs[name]):.2f} ({min(secs[name]):.2f}-{max(secs[name]):.2f}) | "
        row += f"{median(base) / median(secs[name]):.2f}x | {min(base) / min(secs[name]):.2f}x | {targets.get(k, '')} |"
        row += f" {median([r[1] for r in runs[name]]):.1f} |" * wall
        lines.append(row + f" {runs[name][0][2]:.6g} |")
    values = {r[2] for name in names for r in runs[name]}
    lines += [
        "",
        f"same value on every backend and run: {'yes' if len(values) == 1 else f'NO: {sorted(values)}'}",
    ]
    return lines


def overhead(runs: dict[str, list[list[float]]], ray: str, local: str, n: int) -> str:
    """The Ray path's seconds over local workers', per episode (medians and minima)."""
    by_median = median([r[0] for r in runs[ray]]) - median([r[0] for r in runs[local]])
    by_min = min(r[0] for r in runs[ray]) - min(r[0] for r in runs[local])
    return f"{by_median / n * 1e6:.2f} µs by medians, {by_min / n * 1e6:.2f} µs by minima ({by_median:.2f} s a run)"


def report(sim: dict[str, Any] | None, warm: dict[str, Any] | None, plan: dict[str, Any] | None) -> list[str]:
    lines: list[str] = []
    if sim is not None:
        n, runs = sim["episodes"], sim["runs"]
        names = list(runs)
        lines += [
            f"macdec simulate {SIM_DOMAIN.relative_to(ROOT)} heuristic -n {n:,} ({len(runs[names[0]])} rounds)",
            "",
        ]
        lines += table(
            runs, "simulation", {1: f">= {TARGETS['local']}", 3: f">= {TARGETS['ray']}"}, wall=True
        )
        startup = median([r[1] - r[0] for r in runs[names[2]]]) - median(
            [r[1] - r[0] for r in runs[names[0]]]
        )
        lines += [
            f"Ray overhead per episode, a new local instance per command (workers prepared): "
            f"{overhead(runs, names[3], names[1], n)}",
            f"Ray's start and its workers' preparation, outside the simulation (a new local instance): "
            f"{startup:.1f} s a command",
        ]
    if warm is not None:
        n, runs = warm["episodes"], warm["runs"]
        names = list(runs)
        lines += [
            "",
            f"the same from one process, backends kept up, Ray's workers warm ({len(runs[names[0]])} rounds)",
            "",
        ]
        lines += table(
            runs, "simulation", {1: f">= {TARGETS['local']}", 2: f">= {TARGETS['ray']}"}, wall=False
        )
        lines.append(f"Ray overhead per episode, workers warm: {overhead(runs, names[2], names[1], n)}")
    if plan is not None:
        runs = plan["runs"]
        names = list(runs)
        lines += [
            "",
            f"macdec solve {plan['domain']} --algorithm o-mbdp (scenario 3, seed 0; {len(runs[names[0]])} rounds)",
            "",
        ]
        lines += table(runs, "planning", {1: f"Ray / local <= {TARGETS['plan']}"}, wall=True)
        ratio = median([r[0] for r in runs[names[1]]]) / median([r[0] for r in runs[names[0]]])
        lines.append(f"Ray / local planning time: {ratio:.3f} (medians)")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--no-plan", action="store_true")
    parser.add_argument("--no-simulate", action="store_true")
    parser.add_argument("--no-warm", action="store_true")
    parser.add_argument(
        "--report", type=Path, default=None, help="print the tables of a --json file, run nothing"
    )
    parser.add_argument("--plan-domain", type=Path, default=PLAN_DOMAIN)
    parser.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    parser.add_argument(
        "--quiet-wait", type=float, default=60.0, help="seconds to wait for a 90%% idle machine before a run"
    )
    args = parser.parse_args()
    if args.report is not None:
        saved = json.loads(args.report.read_text())
        print("\n".join(report(saved["simulate"], saved["warm"], saved["plan"])))
        return
    quiet = args.quiet_wait
    sim = None if args.no_simulate else simulate_rounds(args.episodes, args.cpus, args.repeat, quiet)
    warm = None if args.no_warm else warm_rounds(args.episodes, args.cpus, args.repeat, quiet)
    plan = None if args.no_plan else plan_rounds(args.plan_domain.resolve(), args.cpus, args.repeat, quiet)
    print("\n".join(report(sim, warm, plan)))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"simulate": sim, "warm": warm, "plan": plan}, indent=2))


if __name__ == "__main__":
    main()
