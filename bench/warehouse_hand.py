"""Hand-written policies for warehouse scenarios 2 and 3, against a contents-known oracle.

    python bench/warehouse_hand.py [--only localcomm|signal] [--episodes 4000] [--seed 0] [--json FILE]
                                   [--start model|posts|posts-waiting|waiting]
                                   [--contents P_LARGE,P_SMALL] [--horizon H] [--no-oracle]

A policy is a rule ``rule(robot, memory, obs) -> (option, memory)``, applied when the robot's
last option ends (``obs``: its observation variables and ``last``, that option), turned into a
finite-state controller (``Policy`` of kind ``fsc``: a node per reachable (option, memory), its
successors over the option's terminal observations), validated and simulated.

Scenario 2 (domains/warehouse_localcomm.mdp, issue 17: signals from the waiting room only, each
depot's contents drawn independently: a large box, two small boxes or nothing) has the rule
:func:`engine`. Memory (:class:`Know`): what the robot last saw in each depot (large box, small
boxes, empty; unknown until it has been there), the box in hand, the signal it is to send and
the depots it has signalled, and r3's count of robots met in the waiting room without a signal.
Always: a robot holding a box delivers it; it works at its goal depot (:func:`goal`: a depot known
to hold a large box; else, for an *explorer*, one not yet seen; else small boxes; else one not yet
seen; r1 and r3 try depot 1 first, r2 depot 2), waiting at a large box and taking small boxes;
every trip to a depot goes through the waiting room; with nothing left it waits there. There is
no one-step look in a depot any more (the signals are the waiting room's), so a robot that sees
nothing leaves (and, at a large box it waited at, comes back). Policies (``LOCALCOMM_POLICIES``):
NC-A, NC-S, NC-W (silent) and C-w (the paper's signalling: the robot that sees a large box in its
depot walks to the waiting room, waits there for a robot, sends that depot's signal and goes
back; r3 waits in the waiting room and answers). ``--start`` and ``--contents`` run them on
variants of the model compiled in memory (other start positions, other contents probabilities);
``--horizon H`` simulates H steps instead of the model's 40 (a diagnostic: the horizon is
common.mdp's, shared by all scenarios).
Oracle: NC-A's roles with the contents known at t = 0, on each of the nine contents cases
(``macdec_dsl.cases.init_cases``), case i simulated with seed + i.

Scenario 3 (domains/warehouse_signal.mdp: r1 starts in depot 1, r2 in depot 2, r3 at the drop-off;
lit lights draw power) has its own rule, :func:`posts_rule`: NC-S (no lights) and L-i (a blue light
at the large boxes). There a one-step look in a depot could only be a light, so a robot that sees
nothing at its target goes to the waiting room instead (and comes back), and after two blank
looks in a row gives the depot up. Oracle: each case of warehouse/contents.mdp made certain (the
domain text with its include replaced by that case with probability 1, compiled in memory), the
rule started knowing the large boxes' depot, case i simulated with seed + i.

Both oracles report sum_i p_i mean_i, CI sqrt(sum_i p_i^2 ci_i^2) (independent cases).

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
from macdec_dsl.cases import init_cases  # noqa: E402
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
SIGNAL = {D1: "signal1", D2: "signal2"}
HEARD = {"sig1": D1, "sig2": D2}
LIGHT = {D1: "light1", D2: "light2"}


# ---- scenario 2 (domains/warehouse_localcomm.mdp): contents drawn independently per depot ----


@dataclass(frozen=True)
class Know:
    """Scenario 2's memory: what this robot knows of each depot (``known``: depot -> "large",
    "small" or "empty", as pairs; a depot not in it is unknown), the box in hand (kind, depot),
    the signal it is to send in the waiting room, the depots it has signalled, and (r3 waiting
    for a signal) how many times it met a robot in the waiting room that did not signal."""

    known: tuple[tuple[str, str], ...] = ()
    carry: tuple[str, str] | None = None
    todo: str | None = None
    told: frozenset[str] = frozenset()
    meets: int = 0


Obs = dict[str, Any]
Choice = tuple[str, Know]
Hook = Callable[[str, Know, Obs], Choice | None]
Rule = Callable[[str, Know, Obs], Choice]
AnyRule = Callable[[str, Any, Obs], tuple[str, Any]]  # a Rule, or posts_rule's (Posts memory)


def seen(o: Obs, kind: str) -> bool:
    return bool(o[kind] == "true")


def knows(m: Know, depot: str) -> str | None:
    return dict(m.known).get(depot)


def learn(m: Know, depot: str, what: str) -> Know:
    known = dict(m.known)
    known[depot] = what
    return replace(m, known=tuple(sorted(known.items())))


def look(m: Know, o: Obs) -> Know:
    """What a robot learns from one observation: an empty-handed robot in a depot sees a large
    box, small boxes or nothing; a box it holds comes from where it took it; a large box
    delivered leaves its depot empty."""
    where = o["where"]
    if where in OTHER and o["load"] == "empty":
        what = "large" if seen(o, "see_large") else "small" if seen(o, "see_small") else "empty"
        if not (what == "empty" and knows(m, where) == "large" and o["last"] == "pick_up_large"):
            m = learn(m, where, what)  # (a large box waited at and not seen: a miss, p 0.1)
    if o["load"] != "empty" and m.carry is None:
        m = replace(m, carry=(o["load"], where))
    elif o["load"] == "empty" and m.carry is not None and o["last"] == "drop_box":
        kind, depot = m.carry
        if kind == "large" and knows(m, depot) == "large":
            m = learn(m, depot, "empty")
        m = replace(m, carry=None)
    return m


ORDER = {"r1": (D1, D2), "r2": (D2, D1), "r3": (D1, D2)}


def goal(robot: str, m: Know, explorer: bool) -> str | None:
    """The depot to work at, in the robot's order (r1, r3: depot 1 first; r2: depot 2 first):
    a depot known to hold a large box; else (an explorer) one not yet seen; else one with small
    boxes; else one not yet seen; else None (nothing left that it knows of)."""
    known = dict(m.known)
    order = ORDER[robot]
    large = [d for d in order if known.get(d) == "large"]
    unseen = [d for d in order if d not in known]
    small = [d for d in order if known.get(d) == "small"]
    for group in (large, unseen if explorer else [], small, unseen):
        if group:
            return group[0]
    return None


def engine(explorers: frozenset[str], hook: Hook | None = None) -> Rule:
    """Scenario 2's rule: memory update, the policy's hook, then deliver / work / move. A robot
    holding a box delivers it; at its goal depot it waits at a large box it sees
    (``pick_up_large``), else takes a small box, else (having marked the depot empty) moves on;
    every trip to a depot goes through the waiting room; a robot with nothing left to do waits
    in the waiting room."""

    def rule(robot: str, m: Know, o: Obs) -> Choice:
        m = look(m, o)
        if hook is not None and (chosen := hook(robot, m, o)) is not None:
            return chosen
        where = o["where"]
        if o["load"] != "empty":
            return ("drop_box" if where == "dropoff" else "go_to(dropoff)"), m
        target = goal(robot, m, robot in explorers)
        if target is None:
            return ("wait_room" if where == "waiting" else "go_to(waiting)"), m
        if where == target:
            if seen(o, "see_large"):
                return "pick_up_large", m
            if seen(o, "see_small"):
                return "pick_up_small", m
            return "go_to(waiting)", m  # a large box not seen (a miss): out and back
        return f"go_to({target if where == 'waiting' else 'waiting'})", m

    return rule


def waits_for_signal(robot: str, m: Know, o: Obs, patience: int) -> Choice | None:
    """r3's part of a signalling policy: in the waiting room until it hears a signal (then to
    the depot it names) or has met ``patience`` robots there that did not signal (then it
    works as an explorer, as it does after answering a signal)."""
    if robot != "r3" or m.meets >= patience or any(v == "large" for _, v in m.known):
        return None
    if o["heard"] in HEARD and o["where"] == "waiting":
        m = replace(learn(m, HEARD[o["heard"]], "large"), meets=patience)  # answered: done waiting
        return f"go_to({HEARD[o['heard']]})", m
    if o["where"] != "waiting":
        return ("go_to(waiting)", m) if o["load"] == "empty" else None
    if o["others_here"] == "true" and o["last"] == "wait_room":
        m = replace(m, meets=m.meets + 1)
        if m.meets >= patience:
            return None
    return "wait_room", m


def sends_signal(robot: str, m: Know, o: Obs) -> Choice | None:
    """r1 / r2's part: a robot that sees a large box in depot d (empty-handed, not yet told)
    goes to the waiting room, waits there until it sees another robot, sends the signal for d
    (signal1: depot 1, signal2: depot 2) and goes back to d (its own depot only: r1 depot 1,
    r2 depot 2)."""
    if robot == "r3":
        return None
    where = o["where"]
    if where == ORDER[robot][0] and seen(o, "see_large") and o["load"] == "empty" and where not in m.told:
        return "go_to(waiting)", replace(m, todo=SIGNAL[where], told=m.told | {where})
    if where == "waiting" and m.todo is not None:
        if o["others_here"] == "true":
            return m.todo, replace(m, todo=None)
        return "wait_room", m
    return None


def signalling(patience: int) -> Hook:
    def hook(robot: str, m: Know, o: Obs) -> Choice | None:
        if robot == "r3":
            return waits_for_signal(robot, m, o, patience)
        return sends_signal(robot, m, o)

    return hook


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
    node_of: dict[tuple[str, Any], int] = {}
    order: list[tuple[str, Any]] = []

    def node(o: int, mem: Any, last: str | None) -> int:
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
    model: CompiledModel,
    rule: AnyRule,
    name: str,
    episodes: int,
    seed: int,
    memory: Any,
    horizon: int | None = None,
) -> dict[str, Any]:
    """Build, validate and simulate the controller of ``rule`` (``horizon``: simulate that many
    steps instead of the model's, a diagnostic)."""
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
    r = simulate(model, policy, episodes=episodes, seed=seed, horizon=horizon)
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


def oracle_summary(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The oracle's row: the contents cases' values weighted by their probabilities."""
    return {
        "policy": "oracle",
        "doc": "NC-A's roles, the contents known at t = 0 (a model per contents case); weighted mean over the cases.",
        "mean": sum(c["p"] * c["mean"] for c in parts),
        "ci95": math.sqrt(sum((c["p"] * c["ci95"]) ** 2 for c in parts)),
        "cases": parts,
    }


def oracle(args: argparse.Namespace) -> dict[str, Any]:
    """Scenario 3: L-i's roles without lights, started knowing the large boxes' depot, on each
    fixed-contents model (warehouse/contents.mdp's two cases)."""
    path = DOMAINS / "warehouse_signal.mdp"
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
        rule = posts_rule(lights=False, helper=True)
        part = evaluate(model, rule, f"oracle, large in {large}", args.episodes, seed, Posts(large=large))
        parts.append({**part, "case": f"large boxes in {large}", "p": p, "seed": seed})
    return oracle_summary(parts)


LOCALCOMM = DOMAINS / "warehouse_localcomm.mdp"
INDEPENDENT = DOMAINS / "warehouse" / "contents_independent.mdp"
STARTS = {  # --start: where the robots start (init lines added to the model text)
    "model": "",
    "posts": "init at[r1] = depot1; init at[r2] = depot2; init at[r3] = dropoff;",
    "posts-waiting": "init at[r1] = depot1; init at[r2] = depot2; init at[r3] = waiting;",
    "waiting": "init at[r1] = waiting; init at[r2] = waiting; init at[r3] = waiting;",
}


def localcomm_model(args: argparse.Namespace) -> CompiledModel:
    """domains/warehouse_localcomm.mdp, or (``--start``, ``--contents``) a variant of it compiled
    in memory: other start positions, other contents probabilities."""
    if args.start == "model" and args.contents is None:
        return pipeline.compile_path(LOCALCOMM)
    text = LOCALCOMM.read_text(encoding="utf-8")
    include = 'include "warehouse/contents_independent.mdp";'
    if args.contents is not None:
        p_large, p_small = (float(x) for x in args.contents.split(","))
        contents = INDEPENDENT.read_text(encoding="utf-8")
        contents = re.sub(r"const p_large = [^;]*;", f"const p_large = {p_large};", contents)
        contents = re.sub(r"const p_small = [^;]*;", f"const p_small = {p_small};", contents)
        text = text.replace(include, contents)
    text += "\n" + STARTS[args.start] + "\n"
    loaded = load_text(text, str(LOCALCOMM))
    pipeline.ensure_valid(loaded)
    return pipeline.compile_domain(loaded)


def case_knowledge(values: dict[str, str]) -> Know:
    """What a robot that knows the contents case knows (warehouse/contents_independent.mdp)."""
    m = Know()
    for depot, large, small in ((D1, "large_box[1]", "small_box[1]"), (D2, "large_box[2]", "small_box[3]")):
        here = f"in_{depot}"
        m = learn(
            m, depot, "large" if values[large] == here else "small" if values[small] == here else "empty"
        )
    return m


def localcomm_oracle(model: CompiledModel, args: argparse.Namespace) -> dict[str, Any]:
    """NC-A's roles, every robot knowing the depot contents at t = 0, on each fixed-contents
    model (the nine cases of the independent draw); weighted mean over the cases."""
    parts = []
    for i, case in enumerate(init_cases(model, ["small_box", "large_box"])):
        seed = args.seed + i
        known = case_knowledge(case.values)
        label = ", ".join(f"{d}: {v}" for d, v in known.known)
        rule = engine(frozenset({"r3"}))
        part = evaluate(case.model, rule, f"oracle, {label}", args.episodes, seed, known, args.horizon)
        parts.append({**part, "case": label, "p": case.probability, "seed": seed})
    return oracle_summary(parts)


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
# Scenario 2: name -> (explorers, hook, what each robot does).
LOCALCOMM_POLICIES: dict[str, tuple[frozenset[str], Hook | None, str]] = {
    "NC-A": (
        frozenset({"r3"}),
        None,
        "No communication: r1 -> depot 1, r2 -> depot 2 (each serves its depot, waits at a large box); r3 explores depot 1, then depot 2, helping at the first large box it sees.",
    ),
    "NC-S": (
        frozenset({"r1", "r3"}),
        None,
        "No communication: as NC-A, but r1, seeing no large box in depot 1, first looks at depot 2 (r3 takes over depot 1's small boxes).",
    ),
    "NC-W": (
        frozenset(),
        None,
        "No communication: as NC-A, but r3 takes small boxes in the first depot that has them before looking at the other one.",
    ),
    "C-w": (
        frozenset({"r3"}),
        signalling(2),
        "Signals: r1 -> depot 1, r2 -> depot 2; a robot seeing a large box in its depot goes to the waiting room, waits for a robot there, sends the signal for its depot (signal1 / signal2) and goes back; r3 waits in the waiting room, goes where a signal it hears points, and after meeting two robots there that did not signal works as in NC-A.",
    ),
}


def run(scenario: str, args: argparse.Namespace) -> list[dict[str, Any]]:
    log(f"{scenario}: compiling domains/warehouse_{scenario}.mdp")
    rows = []
    if scenario == "signal":
        model = pipeline.compile_path(DOMAINS / "warehouse_signal.mdp")
        for name, (lights, doc) in POSTS_POLICIES.items():
            found = evaluate(model, posts_rule(lights), name, args.episodes, args.seed, Posts())
            rows.append({"policy": name, "doc": doc, **found})
        log(f"{scenario}: oracle (contents fixed at t = 0)")
        rows.append(oracle(args))
    else:
        model = localcomm_model(args)
        for name, (explorers, hook, doc) in LOCALCOMM_POLICIES.items():
            rule = engine(explorers, hook)
            found = evaluate(model, rule, name, args.episodes, args.seed, Know(), args.horizon)
            rows.append({"policy": name, "doc": doc, **found})
        if not args.no_oracle:
            log(f"{scenario}: oracle (contents fixed at t = 0)")
            rows.append(localcomm_oracle(model, args))
    return [{"scenario": scenario, **r} for r in rows]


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
        f"Warehouse, hand-written policies (mean ± 95% CI, {args.episodes} episodes each, seed {args.seed}"
        + ("" if args.horizon is None else f"; scenario 2 simulated for {args.horizon} steps")
        + ")",
        "",
        table(["scenario", "policy", "value", "FSC nodes r1/r2/r3"], [row(r) for r in results]),
        "",
        "oracle = sum_i p_i mean_i, CI = sqrt(sum_i p_i^2 ci_i^2) over the contents cases (case i: seed + i):",
    ]
    for r in results:
        lines += [f"  {r['scenario']}, {c['case']} (p {c['p']:.3g}): {pm(c)}" for c in r.get("cases", [])]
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
    parser.add_argument(
        "--start",
        choices=list(STARTS),
        default="model",
        help="scenario 2: where the robots start (a variant)",
    )
    parser.add_argument(
        "--contents", metavar="P_LARGE,P_SMALL", help="scenario 2: other contents probabilities (a variant)"
    )
    parser.add_argument("--no-oracle", action="store_true", help="scenario 2: skip the oracle")
    parser.add_argument(
        "--horizon", type=int, help="scenario 2: simulate this many steps (a diagnostic; the model's is 40)"
    )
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
