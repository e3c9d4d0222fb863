"""G-DICE against its targets: Dec-Tiger at h = 100 and the warehouse scenarios.

    python bench/gdice.py [--only NAME ...] [--seed 0] [--workers N] [--json FILE]
                          [--nodes N] [--samples N] [--episodes N] [--elite N]
                          [--learning-rate X] [--iterations N] [--time-limit S]
                          [--bias X] [--unvisited heuristic|sample|uniform] [--no-elitism]
                          [--final-episodes N] [--polish N] [--schedule joint|alternate|hybrid]
                          [--policies DIR]

Rows (``--only``): ``dectiger`` (domains/dectiger.mdp at h = 100, γ = 1, from the heuristic
alone), ``dectiger-init`` (the same, seeded with O-DP's h = 3 tree), ``nocomm2``, ``nocomm``,
``localcomm`` and ``signal`` (domains/warehouse_<name>.mdp, scenarios 1 with two and three
robots, 2 and 3). Every row runs :func:`macdec_dsl.planners.gdice.solve_gdice` with its
default settings unless overridden (``--bias``, ``--unvisited`` and ``--no-elitism`` set the
planner's internal :class:`~macdec_dsl.planners.gdice.Tuning`, for the ablations in
docs/gdice.md) and prints: problem, value ± 95% CI (exact values have none), target,
whether it is met, solve seconds. Run it pinned to one core with ``--workers 1`` to measure
one core; the default uses one worker per core.

Targets: Dec-Tiger, the exact value of the 6-node controller that repeats the optimal h = 3
policy (169.296813); the warehouse, the best hand-written policies: two robots −1.74
(docs/warehouse.md: split, wait at the large box, cross when one's own depot is empty),
scenario 2 4.08 (NC-A, issue 17's model) and scenario 3 42.63 (L-i) from bench/warehouse_hand.py, and for
scenario 1 with three robots the hand policy written here (:func:`nocomm_rule`, NC-A's roles
without a look-again step), simulated on 4,000 episodes. A target is ``met`` when the mean
reaches it, ``within CI`` when only the interval does.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import warehouse_hand as wh  # noqa: E402

from macdec_dsl.exact import evaluate_exact  # noqa: E402
from macdec_dsl.model import CompiledModel  # noqa: E402
from macdec_dsl.observations import initial_observations  # noqa: E402
from macdec_dsl.pipeline import compile_path  # noqa: E402
from macdec_dsl.planners.gdice import GDiceSettings, Tuning, run_gdice  # noqa: E402
from macdec_dsl.planners.gdice_space import agent_space, embed_targets, mode_controller  # noqa: E402
from macdec_dsl.planners.odp import solve_odp  # noqa: E402
from macdec_dsl.policy import Policy, save_policy  # noqa: E402

DOMAINS = ROOT / "domains"
PROBLEMS: dict[str, tuple[str, int | None, str]] = {
    "dectiger": ("dectiger", 100, "Dec-Tiger h=100, from the heuristic"),
    "dectiger-init": ("dectiger", 100, "Dec-Tiger h=100, init O-DP h=3 tree"),
    "nocomm2": ("warehouse_nocomm2", None, "warehouse 1, 2 robots"),
    "nocomm": ("warehouse_nocomm", None, "warehouse 1, 3 robots"),
    "localcomm": ("warehouse_localcomm", None, "warehouse 2, local signals"),
    "signal": ("warehouse_signal", None, "warehouse 3, lights"),
}
HAND = {"localcomm": (4.08, "NC-A"), "signal": (42.63, "L-i")}  # bench/warehouse_hand.py, 4,000 episodes


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ---- scenario 1's hand policies (their memory; bench/warehouse_hand.py's is scenario 2's) -----

D1, D2 = "depot1", "depot2"
HOME = {"r1": D1, "r2": D2, "r3": D1}


@dataclass(frozen=True)
class Memory:
    """Scenario 1: one depot holds the large boxes, the other the small ones."""

    large: str | None = None  # the large boxes' depot, once known
    n_large: int = 0  # large boxes delivered (as far as this robot knows)
    carry: str | None = None  # the box in hand
    empty: frozenset[str] = frozenset()  # depots that looked empty


Choice = tuple[str, Memory]


def observe(m: Memory, o: wh.Obs) -> Memory:
    where = o["where"]
    if where in wh.OTHER:
        if wh.seen(o, "see_large"):
            m = replace(m, large=where)
        elif wh.seen(o, "see_small") and m.large is None:
            m = replace(m, large=wh.OTHER[where])
        if wh.seen(o, "see_large") or wh.seen(o, "see_small"):
            m = replace(m, empty=m.empty - {where})
    if o["load"] != "empty":
        m = replace(m, carry=o["load"])
    elif m.carry is not None and o["last"] == "drop_box":
        m = replace(m, n_large=min(2, m.n_large + (m.carry == "large")), carry=None)
    return m


def nc_a(robot: str, m: Memory) -> str:
    """r1 -> depot 1, r2 -> depot 2, r3 -> depot 1; once the large boxes' depot is known, r3
    and the robot whose depot holds them carry them (while any are left and the depot is not
    empty), the other one the small boxes."""
    if m.large is None:
        return HOME[robot]
    large, small = m.large, wh.OTHER[m.large]
    pair = robot == "r3" or HOME[robot] == large
    if pair and m.n_large < 2 and large not in m.empty:
        return large
    if small not in m.empty:
        return small
    return large if large not in m.empty else small


def nocomm_rule(robot: str, m: Memory, o: wh.Obs) -> Choice:
    """Scenario 1, three robots, by hand: NC-A's roles (r1 -> depot 1, r2 -> depot 2, r3 ->
    depot 1; r3 and the robot whose depot holds the large boxes carry them, the other the
    small ones); a robot holding a box delivers it; at its depot it lifts a large box (fewer
    than two delivered) else a small one; seeing nothing it marks the depot empty and goes on."""
    m = observe(m, o)
    where = o["where"]
    if o["load"] != "empty":
        return ("drop_box" if where == "dropoff" else "go_to(dropoff)"), m
    goal = nc_a(robot, m)
    if where == goal:
        if wh.seen(o, "see_large") and m.n_large < 2:
            return "pick_up_large", m
        if wh.seen(o, "see_small"):
            return "pick_up_small", m
        m = replace(m, empty=m.empty | {where})
        goal = nc_a(robot, m)
        if goal == where:
            goal = wh.OTHER[where]
    return f"go_to({goal})", m


SPLIT_HOME = {"r1": "depot1", "r2": "depot2"}


def split_rule(robot: str, m: Memory, o: wh.Obs) -> Choice:
    """Scenario 1, two robots, by hand (docs/warehouse.md's best, "split"): r1 -> depot 1, r2
    -> depot 2; a robot holding a box delivers it; in a depot it waits at a large box it sees
    (lifts it with the partner), else takes a small box it sees, else goes to the other depot;
    from the drop-off back to its own depot (no memory)."""
    where = o["where"]
    if o["load"] != "empty":
        return ("drop_box" if where == "dropoff" else "go_to(dropoff)"), m
    if where in wh.OTHER:
        if wh.seen(o, "see_large"):
            return "pick_up_large", m
        if wh.seen(o, "see_small"):
            return "pick_up_small", m
        return f"go_to({wh.OTHER[where]})", m
    return f"go_to({SPLIT_HOME[robot]})", m


def hand_target(name: str, model: CompiledModel, seed: int) -> tuple[float, str]:
    if name in HAND:
        return HAND[name]
    if name in ("nocomm", "nocomm2"):
        rule, title = (nocomm_rule, "NC-A") if name == "nocomm" else (split_rule, "split")
        found = wh.evaluate(model, rule, f"{title} ({name})", 10_000, seed, Memory())
        return float(found["mean"]), f"hand {title} {found['mean']:.2f} ± {found['ci95']:.2f}"
    # Dec-Tiger: the 6-node controller repeating the optimal h = 3 policy
    tree = solve_odp(model, horizon=3).policy
    firsts = initial_observations(model)
    ctrls = []
    for i, agent in enumerate(model.agents):
        space = agent_space(agent, firsts[i])
        ctrls.append(mode_controller(space, embed_targets(space, 6, tree.agents[i])))
    return evaluate_exact(model, ctrls, horizon=100).value, "repeat the h=3 optimum (6 nodes)"


def settings_of(args: argparse.Namespace, init: Policy | None) -> tuple[GDiceSettings, Tuning]:
    settings = GDiceSettings(seed=args.seed, workers=args.workers, init=init, time_limit=args.time_limit)
    for field in (
        "nodes",
        "samples",
        "episodes",
        "elite",
        "learning_rate",
        "iterations",
        "final_episodes",
        "polish",
    ):
        if getattr(args, field) is not None:
            setattr(settings, field, getattr(args, field))
    tuning = Tuning()
    if args.bias is not None:
        tuning = replace(tuning, bias=args.bias)
    if args.unvisited is not None:
        tuning = replace(tuning, unvisited=args.unvisited)
    if args.no_elitism:
        tuning = replace(tuning, elitism=False)
    if args.schedule is not None:
        tuning = replace(tuning, schedule=args.schedule, schedules=(args.schedule,))
    return settings, tuning


def run(name: str, args: argparse.Namespace) -> dict[str, Any]:
    domain, horizon, title = PROBLEMS[name]
    model = compile_path(DOMAINS / f"{domain}.mdp")
    target, target_doc = hand_target(name, model, args.seed)
    init = solve_odp(model, horizon=3).policy if name == "dectiger-init" else None
    settings, tuning = settings_of(args, init)

    def progress(event: dict[str, Any]) -> None:
        if event["level"] % 20 == 0:
            log(f"  {name}: iteration {event['level']}/{event['levels']}, best {event['value']:.3f}")

    log(f"{name}: {title}")
    started = time.perf_counter()
    result = run_gdice(model, horizon, settings, progress, tuning)
    seconds = time.perf_counter() - started
    value = result.policy.value or {}
    exact = value.get("kind") == "exact"
    mean = float(value["value"] if exact else value["mean"])
    ci = 0.0 if exact else float(value["ci95"])
    met = "met" if mean >= target - 1e-9 else ("within CI" if mean + ci >= target else "no")
    planner = result.policy.planner
    for found in result.stats.get("searches", []):
        log(f"    {found['schedule']}: best {found['best_score']:.3f} ({found['best_source']})")
    log(f"  {name}: {mean:.3f} ± {ci:.3f} in {seconds:.1f} s ({planner['best_source']})")
    if args.policies is not None:
        args.policies.mkdir(parents=True, exist_ok=True)
        save_policy(result.policy, args.policies / f"{name}.policy.json")
    return {
        "problem": name,
        "title": title,
        "value": mean,
        "ci95": ci,
        "exact": exact,
        "target": target,
        "target_doc": target_doc,
        "meets": met,
        "seconds": seconds,
        "planning_seconds": planner["seconds"],
        "iterations_done": planner["iterations_done"],
        "best_source": planner["best_source"],
        "best_score": planner["best_score"],
        "nodes_used": result.stats["nodes_used"],
        "visited_entries": result.stats.get("visited_entries"),
        "searches": result.stats.get("searches"),
        "validations": result.stats["validations"],
        "settings": {
            k: planner[k]
            for k in ("nodes", "samples", "episodes", "elite", "learning_rate", "iterations", "polish")
        },
        "tuning": {"bias": tuning.bias, "unvisited": tuning.unvisited, "elitism": tuning.elitism},
    }


def table(rows: list[dict[str, Any]]) -> str:
    head = ["problem", "value ± ci", "target", "meets", "seconds"]
    body = [
        [
            r["title"],
            f"{r['value']:.3f} (exact)" if r["exact"] else f"{r['value']:.2f} ± {r['ci95']:.2f}",
            f"{r['target']:.3f} ({r['target_doc']})",
            r["meets"],
            f"{r['seconds']:.1f}",
        ]
        for r in rows
    ]
    widths = [max(len(x[k]) for x in [head, *body]) for k in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip() for x in [head, *body]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="+", choices=list(PROBLEMS), help="these rows only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--time-limit", type=float, default=None)
    for flag in ("nodes", "samples", "episodes", "elite", "iterations", "final-episodes", "polish"):
        parser.add_argument(f"--{flag}", type=int, default=None)
    parser.add_argument("--learning-rate", type=float, default=None)
    parser.add_argument("--bias", type=float, default=None)
    parser.add_argument("--unvisited", choices=["heuristic", "sample", "uniform"], default=None)
    parser.add_argument("--no-elitism", action="store_true")
    parser.add_argument("--schedule", choices=["joint", "alternate", "hybrid"], default=None)
    parser.add_argument("--json", type=Path, help="write every figure to this file")
    parser.add_argument(
        "--policies", type=Path, metavar="DIR", help="save each row's policy as DIR/<row>.policy.json"
    )
    args = parser.parse_args(argv)
    rows = [run(name, args) for name in (args.only or list(PROBLEMS))]
    workers = "one per core" if args.workers is None else str(args.workers)
    print(f"G-DICE (seed {args.seed}, workers {workers})\n")
    print(table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1) + "\n"
        )
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
