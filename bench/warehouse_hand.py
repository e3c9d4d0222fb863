"""Hand-written policies for warehouse scenarios 2 and 3, against a contents-known oracle.

    python bench/warehouse_hand.py [--only localcomm|signal] [--episodes 4000] [--seed 0] [--json FILE]

A policy is a rule ``rule(robot, memory, obs) -> (option, memory)``, applied when the robot's
last option ends (``obs``: its observation variables and ``last``, that option), turned into a
finite-state controller (``Policy`` of kind ``fsc``: a node per reachable (option, memory), its
successors over the option's terminal observations), validated and simulated. Memory: the large
boxes' depot once known (one kind seen tells where the other is), large boxes delivered, the box
in hand, depots that looked empty, a flag for the convention's one-off act. Always: a robot
holding a box delivers it; at its target depot it lifts a large box (< 2 delivered) else a small
one; seeing nothing it looks again for one step (``signal1``), then marks the depot empty and
re-targets; every trip to a depot goes through the waiting room. Policies (each robot's part: the
docstrings below): NC-A, NC-B, C-ii, C-iii on domains/warehouse_localcomm.mdp.

Scenario 3 (domains/warehouse_signal.mdp: r1 starts in depot 1, r2 in depot 2, r3 at the drop-off;
lit lights draw power) has its own rule, :func:`posts_rule`: NC-S (no lights) and L-i (a blue light
at the large boxes). There a one-step look in a depot could only be a light, so a robot that sees
nothing at its target goes to the waiting room instead (and comes back), and after two blank
looks in a row gives the depot up.

Oracle: each case of warehouse/contents.mdp made certain (the domain text with its include
replaced by that case with probability 1, compiled in memory), NC-A's rule started knowing the
large boxes' depot, case i simulated with seed + i; reported: sum_i p_i mean_i, CI
sqrt(sum_i p_i^2 ci_i^2) (independent cases, p_i = 0.5).

Prints plain aligned text on stdout, progress on stderr; ``--json FILE`` writes every figure.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from macdec_dsl import pipeline  # noqa: E402
from macdec_dsl.load import load_text  # noqa: E402
from macdec_dsl.model import Agent, CompiledModel  # noqa: E402
from macdec_dsl.observations import initial_observations  # noqa: E402
from macdec_dsl.policy import AgentPolicy, Node, Policy, validate_policy  # noqa: E402
from macdec_dsl.simulate import simulate  # noqa: E402

DOMAINS = ROOT / "domains"
SCENARIOS = {"localcomm": 2, "signal": 3}
CONTENTS = 'include "warehouse/contents.mdp";'
D1, D2 = "depot1", "depot2"
OTHER = {D1: D2, D2: D1}
HOME = {"r1": D1, "r2": D2, "r3": D1}
LOOKS = {2: ("signal1", "signal2")}
SIGNAL = {D1: "signal1", D2: "signal2"}
HEARD = {"sig1": D1, "sig2": D2}
LIGHT = {D1: "light1", D2: "light2"}


@dataclass(frozen=True)
class Memory:
    large: str | None = None  # the large boxes' depot, once known
    n_large: int = 0  # large boxes delivered (as far as this robot knows)
    carry: str | None = None  # the box in hand
    empty: frozenset[str] = frozenset()  # depots that looked empty twice
    todo: str | None = None  # C-ii: the signal to send in the waiting room
    told: bool = False  # the convention's one-off act (signal, light) is done


Obs = dict[str, Any]
Choice = tuple[str, Memory]
Target = Callable[[str, Memory, Obs], str]  # a depot, "waitroom" (wait there) or "waiting"
Hook = Callable[[str, Memory, Obs], Choice | None]
Look = Callable[[str, Memory, Obs], str]
Rule = Callable[[str, Memory, Obs], Choice]
AnyRule = Callable[[str, Any, Obs], tuple[str, Any]]  # a Rule, or posts_rule's (Posts memory)


def seen(o: Obs, kind: str) -> bool:
    return bool(o[kind] == "true")


def observe(m: Memory, o: Obs) -> Memory:
    where = o["where"]
    if where in OTHER:
        if seen(o, "see_large"):
            m = replace(m, large=where)
        elif seen(o, "see_small") and m.large is None:
            m = replace(m, large=OTHER[where])
        if seen(o, "see_large") or seen(o, "see_small"):
            m = replace(m, empty=m.empty - {where})
    if o["load"] != "empty":
        m = replace(m, carry=o["load"])
    elif m.carry is not None and o["last"] == "drop_box":
        m = replace(m, n_large=min(2, m.n_large + (m.carry == "large")), carry=None)
    return m


def work(m: Memory, pair: bool) -> str | None:
    """Once the large boxes' depot is known: it, if this robot pairs there and large boxes are
    left; else the small boxes' depot unless empty; else the large one unless empty; else None."""
    assert m.large is not None
    large, small = m.large, OTHER[m.large]
    if pair and m.n_large < 2 and large not in m.empty:
        return large
    if small not in m.empty:
        return small
    return large if large not in m.empty else None


def nc_a(robot: str, m: Memory, o: Obs) -> str:
    """No communication: r1 -> depot 1, r2 -> depot 2, r3 -> depot 1; r3 and the robot whose depot holds the large boxes carry them, the other one the small boxes."""
    if m.large is None:
        return HOME[robot]
    return work(m, robot == "r3" or HOME[robot] == m.large) or OTHER[m.large]


def nc_b(robot: str, m: Memory, o: Obs) -> str:
    """No communication: everyone to depot 1 first; r3 with r1 (large boxes in depot 1) or r2 (in depot 2) carries them, the other one the small boxes."""
    if m.large is None:
        return D1
    return work(m, robot in (("r1", "r3") if m.large == D1 else ("r2", "r3"))) or m.large


def convention(robot: str, m: Memory, o: Obs) -> str:
    """r1 -> depot 1, r2 -> depot 2 (the one at the large boxes pairs with r3); r3 waits in the waiting room until told where the large boxes are."""
    if robot == "r3":
        return "waitroom" if m.large is None else work(m, True) or m.large
    if m.large is None:
        return HOME[robot]
    return work(m, HOME[robot] == m.large) or m.large


def hear(robot: str, m: Memory, o: Obs) -> Choice | None:
    """r3 in the waiting room hearing signal1 / signal2 goes to depot 1 / depot 2 (the large boxes)."""
    if robot == "r3" and o["heard"] in HEARD and m.large is None and o["where"] == "waiting":
        m = replace(m, large=HEARD[o["heard"]])
        return f"go_to({m.large})", m
    return None


def c_ii(robot: str, m: Memory, o: Obs) -> Choice | None:
    """r3 waits in the waiting room; r1 / r2 seeing large boxes in its depot goes back there, sends signal1 (depot 1) / signal2 (depot 2) and returns; r3 goes there."""
    if (heard := hear(robot, m, o)) is not None:
        return heard
    if robot != "r3":
        where, home = o["where"], HOME[robot]
        if where == home and seen(o, "see_large") and m.todo is None and not m.told and o["load"] == "empty":
            return "go_to(waiting)", replace(m, todo=SIGNAL[home], told=True)
        if where == "waiting" and m.todo:
            return m.todo, replace(m, todo=None)
    return None


def c_iii(robot: str, m: Memory, o: Obs) -> Choice | None:
    """r3 waits in the waiting room; r1 / r2 takes its first small box via the waiting room and signals the large boxes' depot there (signal1 / signal2); r3 goes there."""
    if (heard := hear(robot, m, o)) is not None:
        return heard
    if robot != "r3" and o["load"] == "small" and m.large is not None and not m.told:
        if o["where"] != "waiting" and o["last"] == "pick_up_small":
            return "go_to(waiting)", m
        if o["where"] == "waiting" and o["last"] == "go_to(waiting)":
            return SIGNAL[m.large], replace(m, told=True)
    return None


@dataclass(frozen=True)
class Posts:
    """Scenario 3's memory: the large boxes' depot once known, large boxes delivered, the box in
    hand, blank looks in a row at the current depot, whether this robot has set its light, its
    role once known (``"large"``: carry the large boxes; ``"small"``: the small ones) and
    whether the small boxes' depot has been given up."""

    large: str | None = None
    n_large: int = 0
    carry: str | None = None
    blank: int = 0
    lit: bool = False
    role: str | None = None
    small_done: bool = False


def _posts_observe(m: Posts, o: Obs) -> Posts:
    where = o["where"]
    if where in OTHER and o["load"] == "empty":
        if seen(o, "see_large"):
            m = replace(m, large=where, blank=0)
        elif seen(o, "see_small"):
            m = replace(m, large=m.large or OTHER[where], blank=0)
        else:
            m = replace(m, blank=min(2, m.blank + 1))
    else:
        m = replace(m, blank=0)
    if o["load"] != "empty":
        m = replace(m, carry=o["load"])
    elif m.carry is not None and o["last"] == "drop_box":
        m = replace(m, n_large=min(2, m.n_large + (m.carry == "large")), carry=None)
    return m


def posts_rule(lights: bool, helper: bool | None = None) -> Callable[[str, Posts, Obs], tuple[str, Posts]]:
    """Scenario 3's rule, the robots at their posts: NC-S without lights, L-i with them (what each
    robot does: ``POSTS_POLICIES``). ``helper`` (default: ``lights``) makes r3 always carry the
    large boxes with their depot's poster (L-i's roles, and the oracle's)."""
    pairs_r3 = lights if helper is None else helper

    def rule(robot: str, m: Posts, o: Obs) -> tuple[str, Posts]:
        m = _posts_observe(m, o)
        where = o["where"]
        if o["load"] != "empty":
            return ("drop_box" if where == "dropoff" else "go_to(dropoff)"), m
        if lights and robot == "r3" and where == "waiting" and m.large is None:
            for d in (D1, D2):
                if o[LIGHT[d]] == "blue":
                    m = replace(m, large=d)
        if m.role is None and m.large is not None:
            if robot == "r3":
                role = "large" if pairs_r3 or m.large == D1 else "small"
            else:
                mine = HOME[robot] == m.large or (not pairs_r3 and robot == "r1")
                role = "large" if mine else "small"
            m = replace(m, role=role)
        if m.role == "large" and m.n_large >= 2:
            m = replace(m, role="small")
        if lights and robot != "r3" and where == HOME[robot] and not m.lit and m.large == where:
            return "light_on(blue)", replace(m, lit=True)
        goal: str | None
        if m.large is None:
            if robot == "r3" and lights and where != "waiting" and o["last"] is None:
                return "go_to(waiting)", m
            goal = D1 if robot == "r3" else HOME[robot]
        elif m.role == "large":
            goal = m.large if m.n_large < 2 else None
        else:
            goal = None if m.small_done else OTHER[m.large]
        if goal is None:  # nothing left to do: to depot 1 and back
            goal = D1 if where != D1 else "waiting"
        if where != goal:
            return (f"off_and_go({goal})" if where == "waiting" else f"go_to({goal})"), m
        if m.role in (None, "large") and seen(o, "see_large") and m.n_large < 2:
            return "pick_up_large", m
        if m.role in (None, "small") and seen(o, "see_small"):
            return "pick_up_small", m
        if m.blank >= 2:
            m = replace(m, small_done=True) if m.role == "small" else replace(m, n_large=2)
        return "go_to(waiting)", m

    return rule


def make_rule(scenario: int, target: Target, hook: Hook | None = None, look: Look | None = None) -> Rule:
    """The shared engine: memory update, the policy's hook, then deliver / work / look again / move."""

    def rule(robot: str, m: Memory, o: Obs) -> Choice:
        m = observe(m, o)
        if hook is not None and (chosen := hook(robot, m, o)) is not None:
            return chosen
        where = o["where"]
        if o["load"] != "empty":
            return ("drop_box" if where == "dropoff" else "go_to(dropoff)"), m
        goal = target(robot, m, o)
        if goal == "waitroom":
            return ("wait_room" if where == "waiting" else "go_to(waiting)"), m
        if where == goal:
            if seen(o, "see_large") and m.n_large < 2:
                return "pick_up_large", m
            if seen(o, "see_small"):
                return "pick_up_small", m
            if o["last"] not in LOOKS[scenario] and where not in m.empty:
                return (look(robot, m, o) if look else LOOKS[scenario][0]), m
            m = replace(m, empty=m.empty | {where})
            goal = target(robot, m, o)
            if goal == where:
                goal = OTHER[where]
            if goal == "waitroom":
                return "go_to(waiting)", m
        via = scenario == 2 and goal in OTHER and where != "waiting"  # depots only from the waiting room
        return f"go_to({'waiting' if via else goal})", m

    return rule


def decode(agent: Agent, index: int) -> Obs:
    values: Obs = {}
    for var in reversed(agent.observations):
        values[var.name] = var.values[index % len(var.values)]
        index //= len(var.values)
    return values


def agent_fsc(agent: Agent, first: np.ndarray, rule: AnyRule, memory: Any) -> AgentPolicy:
    """One robot's controller: a node per reachable (option, memory), from the t = 0 observations."""
    index = {opt.name: k for k, opt in enumerate(agent.options)}
    obs = [decode(agent, k) for k in range(agent.n_obs)]
    node_of: dict[Choice, int] = {}
    order: list[Choice] = []

    def node(o: int, mem: Memory, last: str | None) -> int:
        choice = rule(agent.name, mem, {**obs[o], "last": last})
        if choice[0] not in index or not agent.options[index[choice[0]]].init[o]:
            raise ValueError(f"{agent.name}: {choice[0]} not applicable under {obs[o]} ({choice[1]})")
        if choice not in node_of:
            node_of[choice] = len(order)
            order.append(choice)
        return node_of[choice]

    start = {int(o): node(int(o), memory, None) for o in np.flatnonzero(first)}
    nodes: list[Node] = []
    while len(nodes) < len(order):
        option, mem = order[len(nodes)]
        nxt = {o: node(o, mem, option) for o in agent.options[index[option]].terminal}
        nodes.append(Node(option=option, next=nxt))
    return AgentPolicy(agent=agent.name, kind="fsc", start=start, nodes=nodes)


def evaluate(
    model: CompiledModel, rule: AnyRule, name: str, episodes: int, seed: int, memory: Any
) -> dict[str, Any]:
    """Build, validate and simulate the controller of ``rule``."""
    first = initial_observations(model)
    agents = [agent_fsc(a, first[i], rule, memory) for i, a in enumerate(model.agents)]
    policy = Policy(
        model_hash=model.content_hash(),
        domain=model.name,
        horizon=model.horizon,
        agents=agents,
        planner={"name": "hand", "policy": name},
    )
    validate_policy(policy, model, name)
    r = simulate(model, policy, episodes=episodes, seed=seed)
    log(f"  {name}: {r.mean:.2f} ± {r.ci95:.2f} ({r.seconds:.1f} s)")
    return dict(mean=r.mean, ci95=r.ci95, std=r.std, seconds=r.seconds, nodes=[len(a.nodes) for a in agents])


def contents_cases() -> tuple[str, list[tuple[str, float, str]]]:
    """warehouse/contents.mdp's init head and its cases (tuple, probability, large boxes' depot)."""
    text = (DOMAINS / "warehouse" / "contents.mdp").read_text(encoding="utf-8")
    found = re.search(r"init\s*(\([^)]*\))\s*~\s*\{(.*?)\}\s*;", text, re.DOTALL)
    if found is None:
        raise SystemExit("domains/warehouse/contents.mdp: no `init (...) ~ {...};` found")
    names = [n.strip() for n in found[1].strip("()").split(",")]
    cases = []
    for values, p in re.findall(r"(\([^)]*\))\s*:\s*([0-9.]+)", found[2]):
        where = dict(zip(names, (v.strip() for v in values.strip("()").split(",")), strict=True))
        cases.append((values, float(p), where["large_box[1]"].removeprefix("in_")))
    return found[1], cases


def oracle(scenario: str, args: argparse.Namespace) -> dict[str, Any]:
    """NC-A's rule, started knowing the large boxes' depot, on each fixed-contents model."""
    path = DOMAINS / f"warehouse_{scenario}.mdp"
    text = path.read_text(encoding="utf-8")
    if text.count(CONTENTS) != 1:
        raise SystemExit(f"{path}: expected exactly one `{CONTENTS}`")
    head, cases = contents_cases()
    parts = []
    for i, (values, p, large) in enumerate(cases):
        loaded = load_text(text.replace(CONTENTS, f"init {head} ~ {{ {values}: 1.0 }};"), str(path))
        pipeline.ensure_valid(loaded)
        model = pipeline.compile_domain(loaded)
        seed = args.seed + i
        if scenario == "signal":
            rule: AnyRule = posts_rule(lights=False, helper=True)
            memory: Any = Posts(large=large)
        else:
            rule, memory = make_rule(SCENARIOS[scenario], nc_a), Memory(large=large)
        part = evaluate(model, rule, f"oracle, large in {large}", args.episodes, seed, memory)
        parts.append({**part, "large": large, "p": p, "seed": seed})
    return {
        "policy": "oracle",
        "doc": "NC-A's roles, the contents known at t = 0 (a model per contents case); weighted mean over the cases.",
        "mean": sum(c["p"] * c["mean"] for c in parts),
        "ci95": math.sqrt(sum((c["p"] * c["ci95"]) ** 2 for c in parts)),
        "cases": parts,
    }


# name -> (target, hook, look); the hook's docstring (else the target's) says what each robot does.
POLICIES: dict[str, dict[str, tuple[Target, Hook | None, Look | None]]] = {
    "localcomm": {
        "NC-A": (nc_a, None, None),
        "NC-B": (nc_b, None, None),
        "C-ii": (convention, c_ii, None),
        "C-iii": (convention, c_iii, None),
    },
}
# Scenario 3: name -> (lights, what each robot does).
POSTS_POLICIES = {
    "NC-S": (
        False,
        "No lights: r1 -> depot 1, r2 -> depot 2, r3 -> depot 1; r1 and r3 carry the large boxes if they are in depot 1, else r1 crosses to carry them with r2 and r3 takes the small boxes in depot 1.",
    ),
    "L-i": (
        True,
        "The poster that sees the large boxes sets its light blue and waits there; r3 goes to the waiting room, turns a blue light off and goes there (else to depot 1); the other poster takes the small boxes.",
    ),
}


def run(scenario: str, args: argparse.Namespace) -> list[dict[str, Any]]:
    log(f"{scenario}: compiling domains/warehouse_{scenario}.mdp")
    model = pipeline.compile_path(DOMAINS / f"warehouse_{scenario}.mdp")
    rows = []
    if scenario == "signal":
        for name, (lights, doc) in POSTS_POLICIES.items():
            found = evaluate(model, posts_rule(lights), name, args.episodes, args.seed, Posts())
            rows.append({"policy": name, "doc": doc, **found})
    for name, (target, hook, look) in POLICIES.get(scenario, {}).items():
        rule = make_rule(SCENARIOS[scenario], target, hook, look)
        found = evaluate(model, rule, name, args.episodes, args.seed, Memory())
        rows.append({"policy": name, "doc": (hook or target).__doc__, **found})
    log(f"{scenario}: oracle (contents fixed at t = 0)")
    return [{"scenario": scenario, **r} for r in [*rows, oracle(scenario, args)]]


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def table(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [head, *rows]
    )


def pm(v: dict[str, Any]) -> str:
    return f"{v['mean']:.2f} ± {v['ci95']:.2f}"


def report(results: list[dict[str, Any]], args: argparse.Namespace) -> str:
    def row(r: dict[str, Any]) -> list[str]:
        nodes = "/".join(map(str, r["nodes"])) if "nodes" in r else "-"
        return [f"{r['scenario']} ({SCENARIOS[r['scenario']]})", r["policy"], pm(r), nodes]

    lines = [
        f"Warehouse, hand-written policies (mean ± 95% CI, {args.episodes} episodes each, seed {args.seed})",
        "",
        table(["scenario", "policy", "value", "FSC nodes r1/r2/r3"], [row(r) for r in results]),
        "",
        "oracle = sum_i p_i mean_i, CI = sqrt(sum_i p_i^2 ci_i^2) over the contents cases (case i: seed + i):",
    ]
    for r in results:
        lines += [
            f"  {r['scenario']}, large boxes in {c['large']} (p {c['p']}): {pm(c)}"
            for c in r.get("cases", [])
        ]
    docs = {r["policy"]: r["doc"] for r in sorted(results, key=lambda r: r["policy"] == "oracle")}
    return "\n".join([*lines, "", *(f"{name}: {doc}" for name, doc in docs.items())])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", choices=list(SCENARIOS), help="one scenario")
    parser.add_argument("--episodes", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write all figures to this file")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes must be >= 2")
    started = time.perf_counter()
    results = [r for name in ([args.only] if args.only else list(SCENARIOS)) for r in run(name, args)]
    print(report(results, args))
    log(f"done in {time.perf_counter() - started:.1f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"args": vars(args), "results": results}, indent=1, default=str) + "\n"
        )
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
