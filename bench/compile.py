"""Compile-time benchmark: the largest warehouse (scenario 3, 1,451,188,224 flat states) compiled N times.

Usage: python bench/compile.py [N] [domain.mdp]

Prints the flat state count, the compile time (best / median over N runs, parsing excluded
and included) and the peak memory traced during one compile (tracemalloc). Targets: a compile
in under 1 s, and peak memory far below |S| bytes (nothing of the flat state space's size is
built).
"""

from __future__ import annotations

import statistics
import sys
import time
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from macdec_dsl.check import run_checks  # noqa: E402
from macdec_dsl.load import load_file  # noqa: E402
from macdec_dsl.lower import compile_program  # noqa: E402

TARGET_SECONDS = 1.0


def main(argv: list[str]) -> int:
    runs = int(argv[1]) if len(argv) > 1 else 20
    domain = Path(argv[2]) if len(argv) > 2 else REPO / "domains" / "warehouse_signal.mdp"
    loaded = load_file(domain)
    model = compile_program(loaded)  # warm-up (imports, caches)

    compile_times, full_times, check_times = [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        compile_program(loaded)
        compile_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        compile_program(load_file(domain))
        full_times.append(time.perf_counter() - t0)
    for _ in range(max(1, runs // 4)):
        t0 = time.perf_counter()
        diagnostics = run_checks(loaded)
        check_times.append(time.perf_counter() - t0)

    tracemalloc.start()
    compile_program(load_file(domain))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    run_checks(loaded)
    _, check_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    n_states = model.n_states
    print(f"domain            {domain.name} ({len(model.agents)} agents)")
    print(f"flat states       {n_states:,} ({n_states:.3e})")
    print(f"joint actions     {model.n_joint_actions:,}")
    print(f"observations      {', '.join(str(a.n_obs) for a in model.agents)} per agent")
    print(f"runs              {runs}")
    print(
        f"compile           best {min(compile_times) * 1e3:.1f} ms, median {statistics.median(compile_times) * 1e3:.1f} ms"
    )
    print(
        f"parse + compile   best {min(full_times) * 1e3:.1f} ms, median {statistics.median(full_times) * 1e3:.1f} ms"
    )
    print(
        f"all checks        best {min(check_times) * 1e3:.1f} ms, median {statistics.median(check_times) * 1e3:.1f} ms"
        f" ({len(diagnostics)} diagnostics)"
    )
    print(
        f"peak memory       parse + compile {peak / 2**20:.2f} MiB, checks {check_peak / 2**20:.2f} MiB"
        f" (|S| bytes = {n_states / 2**20:,.0f} MiB; ratio {n_states / peak:,.0f}x)"
    )
    ok = statistics.median(full_times) < TARGET_SECONDS and peak < n_states / 100
    print(
        "target            " + ("met" if ok else "MISSED") + f" (< {TARGET_SECONDS:g} s, peak << |S| bytes)"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
