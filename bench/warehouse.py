"""The warehouse scenarios: value of the heuristic vs the O-MBDP policy, and the behaviours of
the generated controllers (issue 6).

    python bench/warehouse.py [--only SCENARIO ...] [--episodes 1000] [--seed 0] [--stages 6]
                              [--restarts N] [--top-restarts N] [--passes N] [--tries N]
                              [--policies DIR] [--heuristic-only] [--json FILE] [--timeline DIR]

Scenarios: ``nocomm2`` (scenario 1, two robots), ``nocomm`` (scenario 1, three robots),
``localcomm`` (scenario 2) and ``signal`` (scenario 3), i.e. ``domains/warehouse_<name>.mdp``.
For each one:

1. compile the domain;
2. plan with O-MBDP (``macdec_dsl.solve.solve``, its default settings, ``--stages`` option
   levels above the heuristic, ``--seed``) and save the policy to
   ``build/warehouse/<scenario>.policy.json``; ``--policies DIR`` loads
   ``DIR/<scenario>.policy.json`` instead of planning, ``--heuristic-only`` takes the
   heuristic as the "planned" policy (to test the bench without planning);
3. simulate the heuristic and the planned policy (``macdec_dsl.simulate.simulate``,
   ``--sim-episodes`` = 10,000 episodes each): mean and 95% CI, and whether the intervals
   overlap;
4. generate the planned policy's controllers into ``build/warehouse/<scenario>/controllers``
   and run ``--episodes`` episodes of them (``simulate_controllers``, every episode traced);
5. measure the behaviours (``macdec_dsl.behaviour``): for every scenario the first moves
   split between the depots, a robot alone at a large box waiting, large boxes delivered
   together; for scenario 2 the signal table (signal x what the sender saw on its last depot
   visit) and the receivers' response; for scenario 3 the light table (colour set x what the
   robot saw in that depot; per colour, the share set by a robot seeing the large boxes there)
   and the response to a light seen from the waiting room.

Prints plain aligned text on stdout, progress on stderr. ``--json FILE`` writes every figure;
``--timeline DIR`` draws one controller episode per scenario (the first with a large box
delivered, else the first) to ``DIR/<scenario>.svg``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import behaviour as B  # noqa: E402  (bench/behaviour.py)

from macdec_dsl.cases import init_cases  # noqa: E402
from macdec_dsl.generate import generate  # noqa: E402
from macdec_dsl.model import CompiledModel  # noqa: E402
from macdec_dsl.pipeline import compile_path  # noqa: E402
from macdec_dsl.planners.settings import StageSettings  # noqa: E402
from macdec_dsl.policy import Policy, heuristic_policy, load_policy, save_policy, validate_policy  # noqa: E402
from macdec_dsl.run_controllers import simulate_controllers  # noqa: E402
from macdec_dsl.simulate import SimResult, simulate  # noqa: E402
from macdec_dsl.solve import solve  # noqa: E402

SCENARIOS = {
    "nocomm2": "scenario 1, no communication, 2 robots",
    "nocomm": "scenario 1, no communication, 3 robots",
    "localcomm": "scenario 2, local signals, 3 robots",
    "signal": "scenario 3, lights, 3 robots",
}
OUT = ROOT / "build" / "warehouse"
CONTENTS = ["small_box", "large_box"]  # the depot contents, drawn jointly at the start


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def value(result: SimResult) -> dict[str, Any]:
    return {"mean": result.mean, "ci95": result.ci95, "episodes": result.episodes, "seconds": result.seconds}


def plan(name: str, model: CompiledModel, args: argparse.Namespace) -> tuple[Policy, float | None, str]:
    """The planned policy, the solve seconds (a loaded policy's as stored in it, None for the
    heuristic) and where the policy came from."""
    if args.heuristic_only:
        return heuristic_policy(model), None, "heuristic (--heuristic-only)"
    if args.policies is not None:
        path = Path(args.policies) / f"{name}.policy.json"
        policy = load_policy(path)
        validate_policy(policy, model, str(path))
        stored = policy.planner.get("seconds")
        return policy, None if stored is None else float(stored), f"{path} (solve seconds as stored)"

    def progress(event: dict[str, Any]) -> None:
        if "level" not in event:  # a note (the evaluation chosen, a fallback)
            log(f"  {name}: {event.get('note', event)}")
            return
        best = event.get("value")
        attempt = f"try {event['try']}/{event['tries']}, " if "try" in event else ""
        log(
            f"  {name}: {attempt}level {event['level']}/{event['levels']}, trees {event['trees']}, "
            f"best {'-' if best is None else f'{best:.2f}'}, {event['elapsed']:.0f} s"
        )

    started = time.perf_counter()
    effort = StageSettings()
    if args.restarts is not None:
        effort.restarts = args.restarts
    if args.top_restarts is not None:
        effort.top_restarts = args.top_restarts
    if args.passes is not None:
        effort.passes = args.passes
    policy = solve(
        model,
        "o-mbdp",
        seed=args.seed,
        stages=args.stages,
        progress=progress,
        stage_effort=effort,
        tries=args.tries,
    )
    seconds = time.perf_counter() - started
    target = args.out / f"{name}.policy.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    save_policy(policy, target)
    log(f"  {name}: planned in {seconds:.1f} s, saved {target}")
    return policy, seconds, str(target)


def measures(name: str, model: CompiledModel, traces: list[list[dict[str, Any]]]) -> dict[str, Any]:
    records = B.decisions(model, traces)
    out: dict[str, Any] = {
        "first_moves_split": B.first_moves_split(records, episodes=len(traces)),
        "alone_at_large_waits": B.alone_at_large_waits(records),
        "large_deliveries_together": B.large_deliveries_together(model, traces),
        "first_options": B.crosstab(
            [d for d in records if d.first], "agent", "option", row_name="robot", col_name="first option"
        ),
    }
    if name == "localcomm":
        out["signal_table"] = B.signal_table(records)
        out["signal_response"] = B.signal_response(model, traces, records)
    if name == "signal":
        out["light_table"] = B.light_table(records)
        out["light_saw_large"] = B.light_saw_large(out["light_table"])
        out["light_response"] = B.light_response(records)
    return out


def plain(value: Any) -> Any:
    if isinstance(value, (B.Rate, B.Crosstab)):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def run(name: str, args: argparse.Namespace) -> dict[str, Any]:
    log(f"{name}: compiling domains/warehouse_{name}.mdp")
    model = compile_path(ROOT / "domains" / f"warehouse_{name}.mdp")
    heuristic = heuristic_policy(model)
    policy, solve_seconds, source = plan(name, model, args)
    log(f"{name}: simulating the heuristic and the planned policy ({args.sim_episodes} episodes each)")
    h_sim = simulate(model, heuristic, episodes=args.sim_episodes, seed=args.seed)
    p_sim = simulate(model, policy, episodes=args.sim_episodes, seed=args.seed)
    by_contents = [
        {
            "contents": case.label,
            "probability": case.probability,
            "heuristic": value(simulate(case.model, heuristic, episodes=args.sim_episodes, seed=args.seed)),
            "planned": value(simulate(case.model, policy, episodes=args.sim_episodes, seed=args.seed)),
        }
        for case in init_cases(model, CONTENTS)
    ]
    folder = args.out / name / "controllers"
    generate(policy, model, folder, command=f"python bench/warehouse.py --only {name}")
    log(f"{name}: running the generated controllers in {folder} ({args.episodes} episodes, traced)")
    c_sim = simulate_controllers(model, folder, episodes=args.episodes, seed=args.seed, trace=args.episodes)
    found = measures(name, model, c_sim.traces)
    timeline = None
    if args.timeline is not None:
        from macdec_dsl.timeline import render_timeline

        pick = 0
        for e, trace in enumerate(c_sim.traces):
            if B.large_deliveries_together(model, [trace]).hits:
                pick = e
                break
        timeline = render_timeline(
            model,
            c_sim.traces[pick],
            Path(args.timeline) / f"{name}.svg",
            title=f"warehouse_{name}: generated controllers, episode {pick}",
        )
        log(f"{name}: wrote {timeline}")
    lo_h, hi_h = h_sim.mean - h_sim.ci95, h_sim.mean + h_sim.ci95
    lo_p, hi_p = p_sim.mean - p_sim.ci95, p_sim.mean + p_sim.ci95
    return {
        "scenario": name,
        "description": SCENARIOS[name],
        "policy": source,
        "planner": policy.planner,
        "solve_seconds": solve_seconds,
        "heuristic": value(h_sim),
        "planned": value(p_sim),
        "overlap": bool(lo_h <= hi_p and lo_p <= hi_h),
        "by_contents": by_contents,
        "controllers": value(c_sim),
        "measures": found,
        "timeline": None if timeline is None else str(timeline),
    }


def pm(v: dict[str, Any]) -> str:
    return f"{v['mean']:.2f} ± {v['ci95']:.2f}"


def table(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [head, *rows]
    )


def report(results: list[dict[str, Any]], args: argparse.Namespace) -> str:
    lines = [
        f"Values (mean ± 95% CI; policies: {args.sim_episodes} episodes each; "
        f"generated controllers: {args.episodes} episodes; seed {args.seed})",
        "",
        table(
            ["scenario", "heuristic", "planned", "CIs overlap", "solve s", "controllers"],
            [
                [
                    r["scenario"],
                    pm(r["heuristic"]),
                    pm(r["planned"]),
                    "yes" if r["overlap"] else "no",
                    "-" if r["solve_seconds"] is None else f"{r['solve_seconds']:.1f}",
                    pm(r["controllers"]),
                ]
                for r in results
            ],
        ),
        "",
        "By depot contents (the same episodes per case; the value is the probability-weighted sum)",
        "",
        table(
            ["scenario", "contents", "P", "heuristic", "planned"],
            [
                [
                    r["scenario"],
                    c["contents"],
                    f"{c['probability']:.3g}",
                    pm(c["heuristic"]),
                    pm(c["planned"]),
                ]
                for r in results
                for c in r["by_contents"]
            ],
        ),
    ]
    for r in results:
        m = r["measures"]
        lines += ["", f"== {r['scenario']} ({r['description']}); policy: {r['policy']}", ""]
        split, alone, large = (
            m["first_moves_split"],
            m["alone_at_large_waits"],
            m["large_deliveries_together"],
        )
        lines += [
            table(
                ["measure", "value"],
                [
                    ["first moves to different depots (episodes)", str(split)],
                    ["alone at a large box, waits (decisions)", str(alone)],
                    ["large-box drop-offs by >= 2 robots", str(large)],
                    ["episodes with a large box delivered", f"{large.detail['episodes_with_delivery']}"],
                ],
            ),
            "",
            "first depots per episode (agent order): "
            + ", ".join(f"{k}: {v}" for k, v in split.detail["patterns"].items()),
            "alone at a large box, options chosen: "
            + (", ".join(f"{k}: {v}" for k, v in alone.detail["options"].items()) or "no such decision"),
            "",
            m["first_options"].format(),
        ]
        if "signal_table" in m:
            response = m["signal_response"]
            meaning = ", ".join(f"{k} -> {v or 'never sent'}" for k, v in response["meaning"].items())
            lines += [
                "",
                "signal sent x what the sender saw on its last depot visit (count, P(saw | signal)):",
                m["signal_table"].format(),
                "",
                "signal heard x the receiver's next depot (count, P(depot | signal)):",
                response["table"].format(),
                f"meaning (the senders' most frequent last depot): {meaning}",
                f"receiver goes where the signal means: {response['follows']}",
                f"receiver goes to the sender's last depot: {response['sender_depot']}",
                "",
                "signal heard x the receiver's next option (count, P(option | signal)):",
                response["options"].format(),
            ]
        if "light_table" in m:
            lines += [
                "",
                "light colour set x what the robot saw in that depot (count, P(saw | colour)):",
                m["light_table"].format(),
                "set by a robot seeing the large boxes there: "
                + ", ".join(f"{colour} {rate}" for colour, rate in m["light_saw_large"].items()),
                "",
                f"in the waiting room seeing a light: off_and_go to a lit depot {m['light_response']}",
                m["light_response"].detail["table"].format(),
            ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--only", nargs="+", choices=list(SCENARIOS), metavar="SCENARIO", help=", ".join(SCENARIOS)
    )
    parser.add_argument("--episodes", type=int, default=1000, help="controller episodes (traced)")
    parser.add_argument("--sim-episodes", type=int, default=10_000, help="policy simulation episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stages", type=int, default=6, help="O-MBDP option levels above the heuristic")
    parser.add_argument(
        "--restarts", type=int, help="random starts per belief point (default: the planner's)"
    )
    parser.add_argument("--top-restarts", type=int, help="random starts at b0 (default: the planner's)")
    parser.add_argument(
        "--passes",
        type=int,
        help="planning passes, points from the last pass's policy (default: the planner's)",
    )
    parser.add_argument(
        "--tries", type=int, default=1, help="plan with seeds --seed, --seed + 1, ... and keep the best"
    )
    parser.add_argument("--policies", type=Path, help="load DIR/<scenario>.policy.json instead of planning")
    parser.add_argument(
        "--heuristic-only", action="store_true", help="use the heuristic as the planned policy"
    )
    parser.add_argument("--out", type=Path, default=OUT, help="where policies and controllers go")
    parser.add_argument("--json", type=Path, help="write all figures to this file")
    parser.add_argument("--timeline", type=Path, metavar="DIR", help="draw one episode per scenario")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.sim_episodes < 2:
        parser.error("--episodes must be >= 1 and --sim-episodes >= 2")
    results = [run(name, args) for name in (args.only or list(SCENARIOS))]
    print(report(results, args))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(plain({"args": vars(args), "results": results}), indent=1, default=str) + "\n"
        )
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
