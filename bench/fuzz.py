"""The long fuzzing campaign of issue 20: mutated domain sources, compiled models and policies.

Usage: python bench/fuzz.py [--mutants N] [--seed S] [--json FILE] [--timeout SECONDS]
                            [--kinds source,model,policy]

Runs N mutants (default 10,000) in-process, split over the kinds (half sources, a quarter
each models and policies), made and judged by ``tests/fuzzing.py`` (the same code as the CI
test ``tests/test_fuzz.py``): every bundled domain and warehouse include, each domain's
compiled model, and policies (each domain's heuristic, Dec-Tiger's optimal tree). Prints the
counts: mutants by kind, accepted, refused with a position, internal errors, silent wrong
values, diagnostics without a position, timeouts; with --json, also every bad mutant with
its bytes (the reproducer) and the slowest ones. Exits 1 when any bad count is not 0.

A mutant is reproduced by (seed, kind, index): ``Fuzzer.run(kind, index)`` with the same seed.
Pin it to one core for comparable times: ``taskset -c 1 python bench/fuzz.py``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from fuzzing import BAD, KINDS, Fuzzer, Outcome, Timeout, tally  # noqa: E402

SHARE = {"source": 2, "model": 1, "policy": 1}
LABELS = [
    ("accepted", "accepted"),
    ("refused", "refused with a position / clear message"),
    ("internal", "internal errors"),
    ("wrong", "silent wrong values"),
    ("unpositioned", "diagnostics without a position"),
    ("timeout", "timeouts"),
]


def plan(total: int, kinds: list[str]) -> list[tuple[str, int]]:
    """(kind, index) of every mutant, the kinds interleaved in their shares."""
    weights = {k: SHARE[k] for k in kinds}
    out: list[tuple[str, int]] = []
    counters = dict.fromkeys(kinds, 0)
    cycle = [k for k in kinds for _ in range(weights[k])]
    while len(out) < total:
        for k in cycle:
            if len(out) == total:
                break
            out.append((k, counters[k]))
            counters[k] += 1
    return out


def _alarm(signum: int, frame: Any) -> None:
    raise Timeout


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mutants", type=int, default=10_000, help="mutants in all (default 10,000)")
    parser.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    parser.add_argument("--json", type=Path, help="write the counts and the bad mutants here")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds one mutant may take")
    parser.add_argument(
        "--kinds", default=",".join(KINDS), help="comma-separated subset of source,model,policy"
    )
    args = parser.parse_args(argv)
    kinds = [k for k in args.kinds.split(",") if k]
    if not kinds or any(k not in KINDS for k in kinds):
        parser.error(f"--kinds takes a comma-separated subset of {','.join(KINDS)}")

    outcomes: list[Outcome] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="macdec-fuzz-") as tmp:
        fz = Fuzzer.create(Path(tmp), args.seed)
        seeds = {k: len(fz.seeds(k)) for k in kinds}
        print(f"seed {args.seed}: {args.mutants:,} mutants of {seeds} seed files", flush=True)
        signal.signal(signal.SIGALRM, _alarm)
        for n, (kind, index) in enumerate(plan(args.mutants, kinds), 1):
            signal.setitimer(signal.ITIMER_REAL, args.timeout)
            try:
                outcome = fz.run(kind, index)
            except Timeout:  # fired outside the judge itself
                outcome = Outcome(kind, "?", index, [], "timeout", "ran longer than the campaign's limit")
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            outcomes.append(outcome)
            if outcome.bad:
                print(f"  BAD {outcome.summary()}", flush=True)
            if n % 500 == 0:
                c = tally(outcomes)
                print(
                    f"  {n:,} mutants, {time.perf_counter() - started:.0f} s: "
                    + ", ".join(f"{s} {c[s]:,}" for s, _ in LABELS),
                    flush=True,
                )
    seconds = time.perf_counter() - started
    counts = tally(outcomes)
    by_kind = {k: tally([o for o in outcomes if o.kind == k]) for k in kinds}

    print(f"\n{counts['mutants']:,} mutants in {seconds:.0f} s (seed {args.seed})")
    print("  by kind: " + ", ".join(f"{k} {counts['by_kind'][k]:,}" for k in kinds))
    width = max(len(label) for _, label in LABELS)
    for status, label in LABELS:
        per = ", ".join(f"{k} {by_kind[k][status]:,}" for k in kinds)
        print(f"  {label:<{width}}  {counts[status]:>7,}   ({per})")
    slowest = sorted(outcomes, key=lambda o: o.seconds, reverse=True)[:10]
    print("  slowest: " + "; ".join(f"{o.kind} #{o.index} {o.seed} {o.seconds:.1f} s" for o in slowest[:3]))
    bad = [o for o in outcomes if o.bad]
    if args.json is not None:
        report = {
            "seed": args.seed,
            "mutants": args.mutants,
            "seconds": round(seconds, 1),
            "counts": counts,
            "by_kind": by_kind,
            "bad": [o.as_json() for o in bad],
            "slowest": [o.as_json() for o in slowest],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 1 if any(counts[s] for s in BAD) else 0


if __name__ == "__main__":
    sys.exit(main())
