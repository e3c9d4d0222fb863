"""Throughput of the batched Monte Carlo simulator, against a plain one-episode-at-a-time loop,
and its memory on a long run.

    python bench/simulate.py [--agent-steps N] [--loop-agent-steps M] [--batch B] [--profile]
                             [--memory-episodes E] [--memory-domain D] [DOMAIN ...]

For each domain (default: the 3-robot warehouses domains/warehouse_nocomm.mdp and
warehouse_signal.mdp, Dec-Tiger and the meeting grid) it runs the domain's heuristic policy with
``simulate.simulate`` (N agent-steps in all, i.e. N / (horizon x agents) episodes, in batches of
B) twice, on the numpy engine (the reference) and on the compiled kernel (engine/jit.py; after a
warm-up run that compiles it, or loads it from the cache), checks that both give the same
returns, and runs a plain Python loop that runs one episode at a time through the same runtime
with batch size 1 per step. It prints agent-steps per second (episodes x horizon x agents /
time) of each, the ratio of the batched rate to the loop's, and the rate before issue 18
(``BEFORE``: this bench's figures at b4d3b8a, the same machine kind, one core) beside the
targets. Rates are given by wall time and
by the process's CPU time (on a shared machine the CPU rate is the steadier one). Run it on one
core: ``taskset -c 0 python bench/simulate.py``. ``--profile`` prints the top of a cProfile of
each batched run.

Memory: ``--memory-episodes`` (default 10^7; 0 skips) episodes of ``macdec simulate -n`` on
``--memory-domain`` (default Dec-Tiger) run in a child process, whose peak RSS is printed (the
simulator keeps one return per episode, 8 bytes, and one batch of episodes at a time).

Targets (issue 18): >= 1e7 agent-steps/s on the 3-robot warehouses (stretch 3e7), >= 50x the
plain loop.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from macdec_dsl.model import CompiledModel  # noqa: E402
from macdec_dsl.pipeline import compile_path  # noqa: E402
from macdec_dsl.policy import Policy, controllers, heuristic_policy  # noqa: E402
from macdec_dsl.runtime import runtime_of  # noqa: E402
from macdec_dsl.simulate import simulate  # noqa: E402

DEFAULT_DOMAINS = ["warehouse_nocomm.mdp", "warehouse_signal.mdp", "dectiger.mdp", "meeting_grid.mdp"]
WAREHOUSES = {"warehouse_nocomm", "warehouse_signal"}
TARGET_RATE = 1e7
STRETCH_RATE = 3e7
TARGET_RATIO = 50.0
BEFORE = {  # batched agent-steps/s (CPU time) before issue 18, at b4d3b8a, one core, batch 10k
    # (this bench's batched run, best of three, on a machine shared by four sessions)
    "warehouse_nocomm": 2.78e6,
    "warehouse_signal": 3.09e6,
    "dectiger": 1.64e7,
    "meeting_grid": 1.46e7,
}


def plain_loop(
    model: CompiledModel, policy: Policy, episodes: int, seed: int = 0
) -> tuple[np.ndarray, float]:
    """One episode at a time, one step at a time, through the runtime with batch size 1.

    Same semantics as simulate._run_batch: per-agent asynchronous termination, the next node
    chosen from the observation at which the option terminated, options cut off at the horizon.
    Returns (the episodes' returns, seconds)."""
    rt = runtime_of(model)
    ctrls = controllers(policy, model)
    rng = np.random.default_rng(seed)
    n_agents, h, gamma = len(model.agents), model.horizon, model.discount
    returns = np.zeros(episodes)
    start = time.perf_counter()
    for e in range(episodes):
        s, obs0 = rt.initial(1, rng)
        obs = [int(o) for o in obs0[0]]
        nodes = [int(ctrls[i].start[obs[i]]) for i in range(n_agents)]
        ret = 0.0
        for t in range(h):
            options = [int(ctrls[i].option[nodes[i]]) for i in range(n_agents)]
            a = np.array([[rt.acts[i][options[i], obs[i]] for i in range(n_agents)]], dtype=np.int64)
            if t == h - 1:
                ret += gamma**t * float(rt.reward(s, a)[0])
                break
            r, s, o = rt.step(s, a, rng, t)
            assert r is not None
            ret += gamma**t * float(r[0])
            obs = [int(x) for x in o[0]]
            for i in range(n_agents):
                if rng.random() < rt.stops[i][options[i], obs[i]]:
                    nodes[i] = int(ctrls[i].next[nodes[i], obs[i]])
        returns[e] = ret
    return returns, time.perf_counter() - start


def bench(
    path: Path, agent_steps: int, loop_agent_steps: int, batch: int, profile: bool
) -> dict[str, object]:
    model = compile_path(path)
    policy = heuristic_policy(model)
    steps_per_episode = model.horizon * len(model.agents)
    episodes = max(2, agent_steps // steps_per_episode)
    loop_episodes = max(2, loop_agent_steps // steps_per_episode)
    out: dict[str, object] = {
        "domain": path.stem,
        "agents": len(model.agents),
        "horizon": model.horizon,
        "states": model.n_states,
        "episodes": episodes,
    }
    returns = []
    for kernel in (False, True):  # numpy (the reference), then the compiled kernel
        compile_s = time.perf_counter()
        simulate(model, policy, episodes=min(1000, episodes), seed=1, batch=batch, kernel=kernel)  # warm up
        compile_s = time.perf_counter() - compile_s
        if kernel and runtime_of(model).engine.kernel is None:
            print(
                f"note: no compiled kernel for {path.name} (numba missing or a construct it does not cover)"
            )
            break
        if profile:
            prof = cProfile.Profile()
            prof.enable()
        cpu = time.process_time()
        res = simulate(model, policy, episodes=episodes, seed=0, batch=batch, kernel=kernel)
        cpu = time.process_time() - cpu
        if profile:
            prof.disable()
            text = io.StringIO()
            pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(25)
            print(f"--- cProfile of the batched run on {path.name}, kernel={kernel} (sorted by own time) ---")
            print(text.getvalue())
        tag = "kernel" if kernel else "numpy"
        out[f"{tag}_wall"] = res.agent_steps / res.seconds
        out[f"{tag}_cpu"] = res.agent_steps / max(cpu, 1e-9)
        if kernel:
            out["warm_up"] = compile_s
        out["batched_mean"], out["batched_ci"] = res.mean, res.ci95
        returns.append(res.returns)
    out["identical"] = len(returns) == 2 and bool(np.array_equal(returns[0], returns[1]))
    runtime_of(model).use_kernel(False)
    loop_returns, loop_seconds = plain_loop(model, policy, loop_episodes)
    loop_rate = loop_episodes * steps_per_episode / loop_seconds
    best = max(float(out.get("kernel_wall", 0.0)), float(out["numpy_wall"]))  # type: ignore[arg-type]
    out |= {
        "loop_episodes": loop_episodes,
        "loop_rate": loop_rate,
        "loop_mean": float(loop_returns.mean()),
        "loop_ci": 1.96 * float(loop_returns.std(ddof=1)) / np.sqrt(loop_episodes),
        "ratio": best / loop_rate,
    }
    return out


MEASURED = """
import resource, sys
from macdec_dsl.cli import app
sys.argv = ["macdec", *sys.argv[1:]]
try:
    app()
except SystemExit as exc:
    code = exc.code
else:
    code = 0
try:  # this process's own peak (ru_maxrss also counts the parent it was started from)
    with open("/proc/self/status") as status:
        peak = next(int(ln.split()[1]) for ln in status if ln.startswith("VmHWM:"))
except (OSError, StopIteration):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(f"peak-rss-kib {peak}", file=sys.stderr)
sys.exit(code)
"""


def memory_run(domain: Path, episodes: int) -> tuple[float, float, str]:
    """``macdec simulate DOMAIN heuristic -n EPISODES`` in a child process: (its peak RSS in
    MiB, seconds, the command's last output line)."""
    cmd = [sys.executable, "-c", MEASURED, "simulate", str(domain), "heuristic", "-n", str(episodes)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"macdec simulate failed ({done.returncode}):\n{done.stdout}{done.stderr}")
    peaks = [ln.split()[1] for ln in done.stderr.splitlines() if ln.startswith("peak-rss-kib ")]
    peak = int(peaks[-1]) / 1024 if peaks else float("nan")  # KiB on Linux
    lines = [ln for ln in done.stdout.splitlines() if ln.strip()]
    return peak, seconds, lines[-1] if lines else ""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument(
        "domains",
        nargs="*",
        help="domain files (default: warehouse_nocomm, warehouse_signal, dectiger, meeting_grid)",
    )
    parser.add_argument("--agent-steps", type=float, default=5e6, help="batched run size (agent-steps)")
    parser.add_argument(
        "--loop-agent-steps", type=float, default=5e3, help="plain loop run size (agent-steps)"
    )
    parser.add_argument("--batch", type=int, default=10_000, help="episodes per batch (10k is fastest here)")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument(
        "--memory-episodes", type=float, default=1e7, help="episodes of the memory run (0: skip it)"
    )
    parser.add_argument("--memory-domain", default=str(ROOT / "domains" / "dectiger.mdp"))
    args = parser.parse_args(argv)
    paths = [Path(d) for d in args.domains] or [ROOT / "domains" / d for d in DEFAULT_DOMAINS]
    rows = []
    for path in paths:
        if not path.exists():
            print(f"note: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path} is absent; skipped")
            continue
        rows.append(bench(path, int(args.agent_steps), int(args.loop_agent_steps), args.batch, args.profile))
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    from rich.console import Console
    from rich.table import Table

    table = Table(title="Monte Carlo simulator throughput (heuristic policy, one core; agent-steps/s)")
    for col in (
        "domain",
        "agents",
        "h",
        "states",
        "episodes (batched / loop)",
        "before (CPU)",
        "numpy (CPU)",
        "kernel (CPU)",
        "kernel (wall)",
        "speed-up (CPU)",
        "same returns",
        "plain loop",
        "ratio",
        "batched mean ± ci95",
        "loop mean ± ci95",
    ):
        table.add_column(col, justify="right")

    def rate(x: object) -> str:
        return "-" if x is None else f"{x:.3g}"

    for r in rows:
        before = BEFORE.get(str(r["domain"]))
        fast = r.get("kernel_cpu", r["numpy_cpu"])
        table.add_row(
            str(r["domain"]),
            str(r["agents"]),
            str(r["horizon"]),
            f"{r['states']:,}",
            f"{r['episodes']:,} / {r['loop_episodes']:,}",
            rate(before),
            rate(r["numpy_cpu"]),
            rate(r.get("kernel_cpu")),
            rate(r.get("kernel_wall")),
            "-" if before is None else f"{fast / before:.1f}x",  # type: ignore[operator]
            "yes" if r["identical"] else ("-" if "kernel_cpu" not in r else "NO"),
            rate(r["loop_rate"]),
            f"{r['ratio']:.0f}x",
            f"{r['batched_mean']:.4f} ± {r['batched_ci']:.4f}",
            f"{r['loop_mean']:.4f} ± {r['loop_ci']:.4f}",
        )
    Console(width=260).print(table)
    for r in rows:
        best = max(float(r.get("kernel_cpu", 0.0)), float(r["numpy_cpu"]))  # type: ignore[arg-type]
        wall = max(float(r.get("kernel_wall", 0.0)), float(r["numpy_wall"]))  # type: ignore[arg-type]
        if r["domain"] in WAREHOUSES:
            verdict = "met" if best >= TARGET_RATE else "NOT met"
            verdict += " (stretch 3e7 met)" if best >= STRETCH_RATE else ""
        else:
            verdict = "(no rate target)"
        ok_ratio = r["ratio"] >= TARGET_RATIO  # type: ignore[operator]
        warm = ""
        if "warm_up" in r:
            warm = f"; kernel warm-up {r['warm_up']:.1f} s (its compilation, or its load from the cache)"
        print(
            f"{r['domain']}: {best:.3g} agent-steps/s CPU ({wall:.3g} wall) against the target 1e7: "
            f"{verdict}; ratio {r['ratio']:.0f}x against 50x: {'met' if ok_ratio else 'NOT met'}{warm}"
        )
    print(f"peak RSS of this process: {peak_self:.0f} MiB")
    if args.memory_episodes > 0:
        domain = Path(args.memory_domain)
        peak, seconds, last = memory_run(domain, int(args.memory_episodes))
        print(
            f"memory: macdec simulate {domain.name} heuristic -n {int(args.memory_episodes):,}: "
            f"peak RSS {peak:.0f} MiB, {seconds:.1f} s ({last.strip()})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
