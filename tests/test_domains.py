"""The shipped domains: each checks clean and compiles; the classic ones reproduce the
benchmark files' flat tensors exactly; the four warehouse domains have the stated sizes, stay
factored (up to > 10^9 states) and have the scenarios' exact dynamics.

The flat tensors of dectiger / broadcast / recycling are compared with the ``.dpomdp`` files
in the shared benchmarks folder, read by the small self-contained reader below (it handles
the constructs these three files use). The state orders agree: no permutation is needed.
"""

from __future__ import annotations

import itertools
import math
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macdec_dsl import ast
from macdec_dsl.check import run_checks
from macdec_dsl.engine import Engine, Expander, Sampler
from macdec_dsl.errors import MacdecError
from macdec_dsl.flat import flat_tensors, state_index
from macdec_dsl.load import load_file
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.parse import parse

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
ALL_DOMAINS = sorted(p.name for p in DOMAINS.glob("*.mdp"))


def compiled(name: str) -> CompiledModel:
    return compile_program(load_file(DOMAINS / name))


# ============================================================================ every domain
def test_the_expected_domains_exist() -> None:
    expected = {"dectiger.mdp", "broadcast.mdp", "recycling.mdp", "meeting_grid.mdp", *WAREHOUSES}
    assert expected <= set(ALL_DOMAINS)


@pytest.mark.parametrize("name", ALL_DOMAINS)
def test_domain_checks_clean_and_compiles(name: str) -> None:
    loaded = load_file(DOMAINS / name)
    assert [d.message for d in run_checks(loaded)] == []
    model = compile_program(loaded)
    assert model.n_states >= 2
    for agent in model.agents:
        assert agent.heuristic is not None, f"{name}: agent {agent.name} has no heuristic"
        assert all(-1 not in row for row in agent.heuristic[:1]), "the heuristic must choose at the start"


# ============================================================================ .dpomdp reader
def read_dpomdp_minimal(path: Path) -> dict[str, Any]:
    """Minimal .dpomdp reader: header, ``T``/``O`` entries (single numbers, vectors, matrices,
    ``uniform``, ``identity``; later entries overwrite), ``R(s, ja)`` entries (``s'`` and
    ``jo`` both ``*``). Enough for dectiger, broadcastChannel and recycling."""
    lines = [raw.split("#", 1)[0].strip() for raw in path.read_text().splitlines()]
    lines = [line for line in lines if line]
    pos = 0
    header: dict[str, Any] = {}

    def names_or_count(text: str, prefix: str) -> list[str]:
        toks = text.split()
        if len(toks) == 1 and toks[0].isdigit():
            return [f"{prefix}{i}" for i in range(int(toks[0]))]
        return toks

    while lines[pos].partition(":")[0].strip() not in ("T", "O", "R"):
        key, _, rest = lines[pos].partition(":")
        key, rest = key.strip(), rest.strip()
        pos += 1
        if key in ("actions", "observations"):
            agents = header["agents"]
            n = int(agents) if agents.isdigit() else len(agents.split())
            rows = [rest] if rest else []
            while len(rows) < n:
                rows.append(lines[pos])
                pos += 1
            header[key] = [names_or_count(r, key[0]) for r in rows]
        elif key == "start" and not rest:
            header[key] = lines[pos]
            pos += 1
        else:
            header[key] = rest
    states = names_or_count(header["states"], "s")
    acts, obs = header["actions"], header["observations"]
    n_s = len(states)
    n_ja = math.prod(len(a) for a in acts)
    n_jo = math.prod(len(o) for o in obs)

    def indices(tok: str, names: list[str]) -> list[int]:
        if tok == "*":
            return list(range(len(names)))
        return [names.index(tok)] if tok in names else [int(tok)]

    def joint(text: str, per_agent: list[list[str]], total: int) -> list[int]:
        toks = text.split()
        if toks == ["*"]:
            return list(range(total))
        if len(toks) == 1 and len(per_agent) > 1:
            return [int(toks[0])]
        out = []
        for combo in itertools.product(*[indices(t, n) for t, n in zip(toks, per_agent, strict=True)]):
            j = 0
            for c, names in zip(combo, per_agent, strict=True):
                j = j * len(names) + c
            out.append(j)
        return out

    def matrix(rows: int, cols: int) -> np.ndarray:
        nonlocal pos
        word = lines[pos]
        if word in ("uniform", "identity"):
            pos += 1
            return np.full((rows, cols), 1.0 / cols) if word == "uniform" else np.eye(rows, cols)
        out = []
        while len(out) < rows:
            out.append([float(x) for x in lines[pos].split()])
            pos += 1
        return np.array(out)

    start = header["start"]
    if start == "uniform":
        b0 = np.full(n_s, 1.0 / n_s)
    elif len(start.split()) == n_s:
        b0 = np.array([float(x) for x in start.split()])
    else:
        b0 = np.zeros(n_s)
        b0[indices(start, states)[0]] = 1.0
    T = np.zeros((n_s, n_ja, n_s))
    O = np.zeros((n_ja, n_s, n_jo))
    R = np.zeros((n_s, n_ja))
    while pos < len(lines):
        kind, _, rest = lines[pos].partition(":")
        kind = kind.strip()
        pos += 1
        parts = [p.strip() for p in rest.split(":")]
        if kind == "T":
            ja = joint(parts[0], acts, n_ja)
            if len(parts) == 2:
                T[:, ja, :] = matrix(n_s, n_s)[:, None, :]
            elif len(parts) == 3:
                vec = matrix(1, n_s)[0]
                for s in indices(parts[1], states):
                    T[s, ja, :] = vec
            else:
                for s, s2 in itertools.product(indices(parts[1], states), indices(parts[2], states)):
                    T[s, ja, s2] = float(parts[3])
        elif kind == "O":
            ja = joint(parts[0], acts, n_ja)
            if len(parts) == 2:
                O[ja] = matrix(n_s, n_jo)
            elif len(parts) == 3:
                vec = matrix(1, n_jo)[0]
                for s2 in indices(parts[1], states):
                    O[ja, s2, :] = vec
            else:
                for a, s2 in itertools.product(ja, indices(parts[1], states)):
                    O[a, s2, joint(parts[2], obs, n_jo)] = float(parts[3])
        elif kind == "R":
            assert parts[2] == "*" and parts[3] == "*", "this reader supports R(s, ja) entries only"
            for s in indices(parts[1], states):
                R[s, joint(parts[0], acts, n_ja)] = float(parts[4])
    sign = -1.0 if header.get("values") == "cost" else 1.0
    return {
        "b0": b0,
        "T": T,
        "O": O,
        "R": sign * R,
        "discount": float(header["discount"]),
        "states": states,
        "actions": acts,
    }


# ============================================================================ exact tensors
CLASSICS = [
    # (domain, benchmark file, horizon)
    ("dectiger.mdp", "dectiger.dpomdp", 3),
    ("broadcast.mdp", "broadcastChannel.dpomdp", 3),
    ("recycling.mdp", "recycling.dpomdp", 3),
]


@pytest.mark.benchmarks
@pytest.mark.parametrize(("domain", "bench", "horizon"), CLASSICS)
def test_flat_tensors_equal_the_benchmark_file(
    benchmarks_dir: Path, domain: str, bench: str, horizon: int
) -> None:
    ref = read_dpomdp_minimal(benchmarks_dir / "dpomdp" / bench)
    # the reader itself: proper distributions
    assert np.allclose(ref["T"].sum(axis=2), 1.0) and np.allclose(ref["O"].sum(axis=2), 1.0)
    model = compiled(domain)
    flat = flat_tensors(model)
    assert model.horizon == horizon
    assert model.discount == ref["discount"]
    assert [len(a.actions) for a in model.agents] == [len(a) for a in ref["actions"]]
    # same state order (mixed radix, last variable fastest): no permutation needed
    for name in ("T", "O", "R", "b0"):
        ours, theirs = getattr(flat, name), ref[name]
        assert ours.shape == theirs.shape, name
        assert np.allclose(ours, theirs, rtol=0.0, atol=1e-12), (name, np.abs(ours - theirs).max())


@pytest.mark.benchmarks
def test_broadcast_state_order_is_the_files(benchmarks_dir: Path) -> None:
    ref = read_dpomdp_minimal(benchmarks_dir / "dpomdp" / "broadcastChannel.dpomdp")
    assert ref["states"] == ["S00", "S01", "S10", "S11"]
    flat = flat_tensors(compiled("broadcast.mdp"))
    # state k = (queued[n1], queued[n2]) with queued[n2] fastest, false before true
    assert flat.states.tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]


@pytest.mark.benchmarks
def test_the_shared_reader_agrees_with_the_minimal_one(benchmarks_dir: Path) -> None:
    read = pytest.importorskip("macdec_dsl.dpomdp.read")
    for _, bench, _ in CLASSICS:
        ours = read_dpomdp_minimal(benchmarks_dir / "dpomdp" / bench)
        theirs = read.read_dpomdp(benchmarks_dir / "dpomdp" / bench)
        for name in ("T", "O", "R", "b0"):
            assert np.allclose(np.asarray(getattr(theirs, name)), ours[name], rtol=0.0, atol=1e-12), (
                bench,
                name,
            )


def test_recycling_reward_is_the_expectation_over_running_out() -> None:
    """Spot values of R without the file: (both low, both search big) = 5 * 0.7^2 - 10 * 0.6."""
    flat = flat_tensors(compiled("recycling.mdp"))
    # actions: 0 recharge, 1 search_small, 2 search_big; joint = a1 * 3 + a2
    assert flat.R[3, 2 * 3 + 2] == pytest.approx(5 * 0.49 - 10 * 0.6, abs=1e-12)
    assert flat.R[0, 2 * 3 + 0] == 0.0  # the big can needs both robots
    assert flat.R[1, 1 * 3 + 2] == pytest.approx(2 * 0.7 - 10 * 0.3, abs=1e-12)


# ============================================================================ meeting grid
def test_meeting_grid_sizes_and_options() -> None:
    model = compiled("meeting_grid.mdp")
    assert model.n_states == 3**4
    assert model.n_joint_actions == 25
    agent = model.agents[0]
    assert agent.n_obs == 3 * 3 * 2
    names = [o.name for o in agent.options]
    assert names == [
        "go_to(top, left)",
        "go_to(top, right)",
        "go_to(bottom, left)",
        "go_to(bottom, right)",
        "centre",
        "wait",
    ]

    def obs(row: int, col: int, together: bool) -> int:  # (my_row, my_col, together), last fastest
        return (row * 3 + col) * 2 + int(together)

    top_left = agent.options[0]
    assert not top_left.primitive
    assert not top_left.init[obs(0, 0, False)] and top_left.init[obs(2, 2, False)]
    assert top_left.stop[obs(0, 0, False)] == 1.0 and top_left.stop[obs(1, 1, True)] == 1.0
    assert top_left.stop[obs(1, 1, False)] == 0.0
    actions = model.agents[0].actions
    assert actions[top_left.action[obs(2, 2, False)]] == "north"
    assert actions[top_left.action[obs(0, 2, False)]] == "west"
    wait = agent.options[5]
    assert wait.stop[obs(1, 1, False)] == 0.5 and wait.stop[obs(1, 1, True)] == 0.1
    # heuristic: at the start r1 (in the top-left corner) waits, elsewhere go to the corner
    assert agent.options[agent.heuristic[0][obs(0, 0, False)]].name == "wait"
    assert agent.options[agent.heuristic[0][obs(2, 2, False)]].name == "go_to(top, left)"


def test_meeting_grid_flat_model() -> None:
    model = compiled("meeting_grid.mdp")
    flat = flat_tensors(model)
    assert np.allclose(flat.T.sum(axis=2), 1.0) and np.allclose(flat.O.sum(axis=2), 1.0)
    # variables row[r1], row[r2], col[r1], col[r2] (last fastest)
    # start: r1 at (0, 0); r2 at (0, 2), (2, 0) or (2, 2)
    assert [v.name for v in model.variables] == ["row[r1]", "row[r2]", "col[r1]", "col[r2]"]
    assert np.flatnonzero(flat.b0).tolist() == [2, 18, 20]
    assert np.allclose(flat.b0[[2, 18, 20]], 1 / 3)
    # r1 north (blocked), r2 west from (0, 2): r2 reaches (0, 1) w.p. 0.8
    s = 2  # (row r1, row r2, col r1, col r2) = (0, 0, 0, 2)
    ja = 0 * 5 + 2  # (north, west): actions north, south, west, east, stay
    assert flat.T[s, ja, 1] == pytest.approx(0.8)
    assert flat.T[s, ja, 2] == pytest.approx(0.2)
    # reward 1 when together (state (0, 0, 0, 0) = 0), minus the effort of moving
    assert flat.R[0, 4 * 5 + 4] == 1.0
    assert flat.R[0, 0] == pytest.approx(1 - 0.1)


def simulate_heuristic(
    model: CompiledModel, episodes: int, rng: np.random.Generator, check: Any = None, first: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """Run every agent's heuristic controller with sampled dynamics; returns (returns, last states).
    ``first``, a list, receives the initial states."""
    engine = Engine(model)
    n = len(model.agents)
    s = engine.sample_initial(episodes, rng)
    if first is not None:
        first.append(s.copy())
    o = engine.sample_observations(s, np.full((episodes, n), -1), rng, initial=True)
    current = np.array([[model.agents[i].heuristic[0][o[e, i]] for i in range(n)] for e in range(episodes)])
    total = np.zeros(episodes)
    for t in range(model.horizon):
        a = np.array(
            [
                [model.agents[i].options[current[e, i]].action[o[e, i]] for i in range(n)]
                for e in range(episodes)
            ]
        )
        assert (a >= 0).all()
        total += model.discount**t * engine.reward(s, a)
        _, s, _ = engine.transition(s, a, Sampler(rng))
        if check is not None:
            check(s)
        o = engine.sample_observations(s, a, rng)
        for e, i in itertools.product(range(episodes), range(n)):
            option = model.agents[i].options[current[e, i]]
            if rng.random() < option.stop[o[e, i]]:
                nxt = model.agents[i].heuristic[current[e, i] + 1][o[e, i]]
                assert nxt >= 0 and model.agents[i].options[nxt].init[o[e, i]]
                current[e, i] = nxt
    return total, s


def test_meeting_grid_heuristic_meets() -> None:
    model = compiled("meeting_grid.mdp")
    returns, last = simulate_heuristic(model, 200, np.random.default_rng(0))
    rows, cols = last[:, [0, 1]], last[:, [2, 3]]
    together = (rows[:, 0] == rows[:, 1]) & (cols[:, 0] == cols[:, 1])
    assert together.mean() > 0.8
    assert returns.mean() > 3.0


# ============================================================================ warehouse
# The paper's three warehouse scenarios: scenario 1 with three robots (warehouse_nocomm) and
# two (warehouse_nocomm2), scenario 2 (warehouse_localcomm), scenario 3 (warehouse_signal).
# They share domains/warehouse/common.mdp (map, boxes, dynamics, observations, rewards). The two
# scenario-1 files are instances of one domain, domains/warehouse/scenario1.mdp (the team is its
# parameter), which includes roam.mdp (its heuristic), which includes moves.mdp (go_to; also
# included by scenario 3).
# The three-robot scenarios take their depot contents from domains/warehouse/contents.mdp;
# warehouse_nocomm2 replaces them with its own.
WAREHOUSES = [
    "warehouse_nocomm.mdp",
    "warehouse_nocomm2.mdp",
    "warehouse_localcomm.mdp",
    "warehouse_signal.mdp",
]
FRAGMENTS = sorted(p.relative_to(DOMAINS).as_posix() for p in DOMAINS.glob("*/*.mdp"))
INSTANCE_DOMAINS = ["warehouse/scenario1.mdp"]  # in a subfolder: domains of instances only


def _instance_of(name: str) -> str | None:
    """The domain file an instance file names (relative to domains/), None for a domain file."""
    items = parse((DOMAINS / name).read_text(encoding="utf-8")).items
    if items and isinstance(items[0], ast.InstanceDecl):
        return (Path(name).parent / items[0].domain).as_posix()
    return None


def test_the_warehouse_fragments_are_included_and_not_domains() -> None:
    """Every file in a subfolder of domains/ is an include-only fragment, spliced into a bundled
    domain (so test_domain_checks_clean_and_compiles covers it) and no domain itself, or the
    domain of bundled instances."""
    assert FRAGMENTS == [
        "warehouse/common.mdp",
        "warehouse/contents.mdp",
        "warehouse/contents_independent.mdp",
        "warehouse/moves.mdp",
        "warehouse/roam.mdp",
        "warehouse/scenario1.mdp",
    ]
    sources = [*ALL_DOMAINS, *INSTANCE_DOMAINS, "warehouse/roam.mdp"]
    included = {
        (Path(name).parent / item.path).as_posix()
        for name in sources
        for item in parse((DOMAINS / name).read_text(encoding="utf-8")).items
        if isinstance(item, ast.IncludeDecl)
    }
    instances_of = {_instance_of(name) for name in ALL_DOMAINS} - {None}
    assert instances_of == set(INSTANCE_DOMAINS)
    assert set(FRAGMENTS) <= included | instances_of
    for fragment in FRAGMENTS:
        if fragment in INSTANCE_DOMAINS:
            continue
        items = parse((DOMAINS / fragment).read_text(encoding="utf-8")).items
        assert not any(isinstance(item, (ast.DomainDecl, ast.AgentsDecl)) for item in items), fragment
    for name in WAREHOUSES:  # the shared definitions are included, not copied
        domain = _instance_of(name) or name
        text = (DOMAINS / domain).read_text(encoding="utf-8")
        assert 'include "warehouse/common.mdp";' in text or 'include "common.mdp";' in text
        assert "rule push" not in text and "observe where" not in text


def test_the_two_scenario_1_warehouses_are_instances_of_one_domain() -> None:
    """warehouse_nocomm (three robots) and warehouse_nocomm2 (two, with depot contents of its
    own) differ only in the team and the initial contents: their domain's parameter and an
    init line of the instance."""
    assert _instance_of("warehouse_nocomm.mdp") == _instance_of("warehouse_nocomm2.mdp")
    three, two = compiled("warehouse_nocomm.mdp"), compiled("warehouse_nocomm2.mdp")
    assert three.parameters == {"agents": "{r1, r2, r3}"}
    assert two.parameters == {"agents": "{r1, r2}"}
    assert three.content_hash() != two.content_hash()
    # the same domain with the two-robot team and the three-robot contents, from --set
    loaded = load_file(DOMAINS / "warehouse_nocomm.mdp", ["agents=r1,r2"])
    assert [d for d in run_checks(loaded) if d.severity == "error"] == []
    set_two = compile_program(loaded)
    assert [a.name for a in set_two.agents] == ["r1", "r2"] and set_two.parameters == two.parameters
    assert set_two.variables == two.variables and set_two.init != two.init
    assert set_two.action_effects == two.action_effects and set_two.rules == two.rules


def warehouse_state(model: CompiledModel, **values: str) -> np.ndarray:
    """A state like the initial ones (all at the drop-off, empty-handed; traction false) with
    these depot contents, which the tests below rely on: small boxes 1-3 in depot 1, small box
    4 and large boxes 1-2 in depot 2; then variables overridden by keyword: at_r1="depot1",
    small_box_1="carried", traction="true", ..."""
    engine = Engine(model)
    support = engine.initial_support()
    assert support is not None
    s = support[0][0].copy()
    contents = {"small_box_1": "in_depot1", "small_box_2": "in_depot1", "small_box_3": "in_depot1"}
    contents |= {"small_box_4": "in_depot2", "large_box_1": "in_depot2", "large_box_2": "in_depot2"}
    s[model.var_index("traction")] = model.variables[model.var_index("traction")].values.index("false")
    for key, label in (contents | values).items():
        family, _, index = key.rpartition("_")
        var = model.var_index(f"{family}[{index}]" if family else key)
        s[var] = model.variables[var].values.index(label)
    return s[None, :]


def warehouse_next(
    model: CompiledModel, s: np.ndarray, actions: list[str], show_traction: bool = False
) -> list[tuple[dict[str, str], float]]:
    """The exact successor distribution, as (changed variables, probability); the coin
    `traction` (redrawn every step) is summed out unless ``show_traction``."""
    a = np.array([[model.agents[i].actions.index(name) for i, name in enumerate(actions)]])
    _, nxt, w = Engine(model).transition(s, a, Expander())
    out: dict[tuple[tuple[str, str], ...], float] = {}
    for row, p in zip(nxt, w, strict=True):
        changed = tuple(
            (v.name, v.values[row[k]])
            for k, v in enumerate(model.variables)
            if row[k] != s[0, k] and (show_traction or v.name != "traction")
        )
        out[changed] = out.get(changed, 0.0) + float(p)
    return sorted(((dict(k), pytest.approx(p)) for k, p in out.items()), key=lambda x: -x[1].expected)


def warehouse_obs(model: CompiledModel, s_next: np.ndarray, actions: list[str]) -> list[dict[str, str]]:
    """Every robot's observation after the joint action ``actions`` led to ``s_next``, decoded
    (only the deterministic variables are compared: see_small / see_large are noisy in a depot)."""
    a = np.array([[model.agents[i].actions.index(name) for i, name in enumerate(actions)]])
    o = Engine(model).sample_observations(s_next, a, np.random.default_rng(0))
    out = []
    for i, agent in enumerate(model.agents):
        index, decoded = int(o[0, i]), {}
        for var in reversed(agent.observations):
            index, k = divmod(index, len(var.values))
            decoded[var.name] = var.values[k]
        out.append({k: v for k, v in decoded.items() if k not in ("see_small", "see_large")})
    return out


def obs_index(model: CompiledModel, **values: str) -> int:
    """A robot's observation index from its values (every variable given; last fastest)."""
    index = 0
    for var in model.agents[0].observations:
        index = index * len(var.values) + var.values.index(values[var.name])
    return index


# (domain, flat states, joint actions, observations per robot, options per robot)
WAREHOUSE_SIZES = [
    ("warehouse_nocomm.mdp", 9**3 * 3**3 * 4**4 * 4**2 * 2, 7**3, 9 * 2 * 2 * 3 * 2, 6),
    ("warehouse_nocomm2.mdp", 9**2 * 3**2 * 4**4 * 4**2 * 2, 7**2, 9 * 2 * 2 * 3 * 2, 6),
    ("warehouse_localcomm.mdp", 9**3 * 3**3 * 4**4 * 4**2 * 2, 10**3, 9 * 2 * 2 * 3 * 2 * 3, 10),
    ("warehouse_signal.mdp", 9**3 * 3**3 * 4**4 * 4**2 * 2 * 3**2, 12**3, 9 * 2 * 2 * 3 * 2 * 3 * 3, 11),
]


@pytest.mark.parametrize(("name", "states", "joint", "obs", "options"), WAREHOUSE_SIZES)
def test_warehouse_size_is_exact_and_compile_stays_factored(
    name: str, states: int, joint: int, obs: int, options: int
) -> None:
    loaded = load_file(DOMAINS / name)
    compile_program(loaded)  # warm up
    tracemalloc.start()
    model = compile_program(loaded)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # the numbers stated in the domains' top comments
    text = (DOMAINS / name).read_text(encoding="utf-8")
    assert f"= {states:,}" in text and f"= {obs:,}." in text
    assert model.n_states == states
    assert model.n_joint_actions == joint
    assert [a.n_obs for a in model.agents] == [obs] * len(model.agents)
    assert [len(a.options) for a in model.agents] == [options] * len(model.agents)
    assert model.horizon == 40 and model.discount == 0.98
    # nothing of the flat model's size (one byte per state-action pair would exceed it)
    assert peak < 32 * 2**20 < model.n_states * model.n_joint_actions
    with pytest.raises(MacdecError, match="too large"):
        flat_tensors(model)


def test_warehouse_sizes() -> None:
    assert [s[1] for s in WAREHOUSE_SIZES] == [161_243_136, 5_971_968, 161_243_136, 1_451_188_224]
    assert WAREHOUSE_SIZES[-1][1] >= 10**9


@pytest.mark.parametrize("name", WAREHOUSES)
def test_warehouse_initial_distribution_is_correlated(name: str) -> None:
    model = compiled(name)
    support = Engine(model).initial_support()
    assert support is not None
    states, probs = support
    boxes = [model.var_index(f"small_box[{b}]") for b in range(1, 5)] + [
        model.var_index(f"large_box[{b}]") for b in (1, 2)
    ]
    traction = model.var_index("traction")
    contents: dict[tuple[int, ...], float] = {}
    for row, p in zip(states, probs, strict=True):
        contents[tuple(row[boxes].tolist())] = contents.get(tuple(row[boxes].tolist()), 0.0) + float(p)
    if name == "warehouse_nocomm2.mdp":  # its own contents (3 = delivered: not in the order)
        assert contents == {
            (3, 3, 3, 3, 0, 3): pytest.approx(1 / 6),  # large box 1 in depot 1, depot 2 empty
            (3, 3, 3, 3, 3, 1): pytest.approx(1 / 6),  # large box 2 in depot 2, depot 1 empty
            (0, 0, 1, 1, 3, 3): pytest.approx(2 / 3),  # two small boxes in each depot
        }
    elif name == "warehouse_localcomm.mdp":  # warehouse/contents_independent.mdp: per depot
        # a large box 0.4, two small boxes 0.4, nothing 0.2, the depots independent
        d1 = {"large": ((3, 3), 0), "small": ((0, 0), 3), "none": ((3, 3), 3)}
        d2 = {"large": ((3, 3), 1), "small": ((1, 1), 3), "none": ((3, 3), 3)}
        p = {"large": 0.4, "small": 0.4, "none": 0.2}
        expected = {
            (*d1[a][0], *d2[b][0], d1[a][1], d2[b][1]): pytest.approx(p[a] * p[b]) for a in p for b in p
        }
        assert contents == expected and len(expected) == 9
    else:  # warehouse/contents.mdp
        assert contents == {
            (1, 1, 1, 1, 0, 0): pytest.approx(0.5),  # small boxes in depot 2, large in depot 1
            (0, 0, 0, 0, 1, 1): pytest.approx(0.5),  # the mirror image
        }
    assert probs[states[:, traction] == 1].sum() == pytest.approx(0.8)


def test_warehouse_large_box_needs_two_robots() -> None:
    model = compiled("warehouse_nocomm.mdp")  # first initial state: large boxes 1, 2 in depot 2
    s = warehouse_state(model, at_r1="depot2", at_r2="depot2", at_r3="depot1")
    assert warehouse_next(model, s, ["pick_large", "wait", "wait"]) == [({}, 1.0)]
    lifted = {"holding[r1]": "large", "holding[r2]": "large", "large_box[1]": "carried"}
    assert warehouse_next(model, s, ["pick_large", "pick_large", "wait"]) == [(lifted, 1.0)]
    # carrying: moves only when both holders push the same way, and then only with traction
    c = warehouse_state(
        model, at_r1="depot2", at_r2="depot2", holding_r1="large", holding_r2="large", large_box_1="carried"
    )
    moved = {"at[r1]": "d2_door", "at[r2]": "d2_door"}
    for traction in ("true", "false"):
        t = c.copy()
        t[0, model.var_index("traction")] = int(traction == "true")
        assert warehouse_next(model, t, ["move(dropoff)", "wait", "wait"]) == [({}, 1.0)]
        assert warehouse_next(model, t, ["move(dropoff)", "move(depot1)", "wait"]) == [({}, 1.0)]
        both = [(moved, 1.0)] if traction == "true" else [({}, 1.0)]
        assert warehouse_next(model, t, ["move(dropoff)", "move(dropoff)", "wait"]) == both
    # the coin is redrawn every step: true with p_push = 0.8
    assert warehouse_next(model, c, ["wait", "wait", "wait"], show_traction=True) == [
        ({"traction": "true"}, 0.8),
        ({}, 0.2),
    ]
    # delivering: two holders drop at the drop-off together
    d = warehouse_state(model, holding_r1="large", holding_r2="large", large_box_1="carried")
    assert warehouse_next(model, d, ["drop", "wait", "wait"]) == [({}, 1.0)]
    assert warehouse_next(model, d, ["drop", "drop", "wait"]) == [
        ({"holding[r1]": "empty", "holding[r2]": "empty", "large_box[1]": "delivered"}, 1.0)
    ]
    drop, wait = model.agents[0].actions.index("drop"), model.agents[0].actions.index("wait")
    r = Engine(model).reward(np.repeat(d, 2, axis=0), np.array([[drop, drop, wait], [drop, wait, wait]]))
    assert r.tolist() == [-1.0 + 40.0, -1.0]


def test_warehouse_small_boxes_and_jams() -> None:
    model = compiled("warehouse_nocomm.mdp")  # first initial state: small boxes 1-3 in depot 1
    s = warehouse_state(model, at_r1="depot1", at_r2="depot1", small_box_1="carried", holding_r3="small")
    taken = {"holding[r1]": "small", "small_box[2]": "carried"}
    assert warehouse_next(model, s, ["pick_small", "wait", "wait"]) == [(taken, 1.0)]
    assert warehouse_next(model, s, ["pick_small", "pick_small", "wait"]) == [({}, 1.0)]  # jam
    # r3 delivers its small box (the first carried one is marked delivered)
    assert warehouse_next(model, s, ["wait", "wait", "drop"]) == [
        ({"holding[r3]": "empty", "small_box[1]": "delivered"}, 1.0)
    ]
    # navigation is noisy for a robot alone (the traction coin does not matter to it)
    assert warehouse_next(model, s, ["move(dropoff)", "wait", "wait"]) == [
        ({"at[r1]": "d1_door"}, 0.9),
        ({}, 0.1),
    ]
    # the corridor centre is on every route: from the drop-off to depot 2 in five steps
    here, route = warehouse_state(model), []
    at_r1 = model.var_index("at[r1]")
    for _ in range(5):
        step = warehouse_next(model, here, ["move(depot2)", "wait", "wait"])
        assert [p for _, p in step] == [0.9, 0.1] and step[1][0] == {}
        route.append(step[0][0]["at[r1]"])
        here = here.copy()
        here[0, at_r1] = model.variables[at_r1].values.index(route[-1])
    assert route == ["drop_door", "waiting", "hall_e", "d2_door", "depot2"]


def test_warehouse_others_here_is_another_robot_at_my_location() -> None:
    model = compiled("warehouse_nocomm2.mdp")
    s = warehouse_state(model, at_r1="hall_w", at_r2="hall_w")
    assert [o["others_here"] for o in warehouse_obs(model, s, ["wait", "wait"])] == ["true", "true"]
    s = warehouse_state(model, at_r1="hall_w", at_r2="waiting")
    obs = warehouse_obs(model, s, ["wait", "wait"])
    assert obs == [
        {"where": "hall_w", "load": "empty", "others_here": "false"},
        {"where": "waiting", "load": "empty", "others_here": "false"},
    ]


def test_warehouse_localcomm_signals_are_heard_only_at_the_same_location() -> None:
    model = compiled("warehouse_localcomm.mdp")  # the signal options' actions: send1, send2
    s = warehouse_state(model, at_r1="waiting", at_r2="waiting", at_r3="hall_e")
    heard = [o["heard"] for o in warehouse_obs(model, s, ["send1", "wait", "wait"])]
    assert heard == ["silence", "sig1", "silence"]  # not by the sender, not from next door
    heard = [o["heard"] for o in warehouse_obs(model, s, ["send2", "send1", "send2"])]
    assert heard == ["sig1", "sig2", "silence"]
    heard = [o["heard"] for o in warehouse_obs(model, s, ["wait", "wait", "send1"])]
    assert heard == ["silence", "silence", "silence"]
    # a signal has no effect on the state
    assert warehouse_next(model, s, ["send1", "send2", "send1"]) == [({}, 1.0)]


def test_warehouse_localcomm_depots_only_from_the_waiting_room() -> None:
    model = compiled("warehouse_localcomm.mdp")
    options = {o.name: o for o in model.agents[0].options}
    base = {
        "see_small": "false",
        "see_large": "false",
        "load": "empty",
        "others_here": "false",
        "heard": "silence",
    }
    for where in model.agents[0].observations[0].values:
        o = obs_index(model, **base, where=where)
        assert bool(options["go_to(depot1)"].init[o]) == (where == "waiting"), where
        assert bool(options["go_to(depot2)"].init[o]) == (where == "waiting"), where
        assert bool(options["go_to(waiting)"].init[o]) == (where != "waiting"), where
        assert bool(options["wait_room"].init[o]) == (where == "waiting"), where
        assert not options["go_to(dropoff)"].init[o]
        assert options["go_to(dropoff)"].init[obs_index(model, **{**base, "load": "small"}, where=where)] == (
            where != "dropoff"
        )
    wait_room = options["wait_room"]
    alone = obs_index(model, **base, where="waiting")
    company = obs_index(model, **{**base, "others_here": "true"}, where="waiting")
    called = obs_index(model, **{**base, "heard": "sig2"}, where="waiting")
    assert (wait_room.stop[alone], wait_room.stop[company], wait_room.stop[called]) == (0.0, 1.0, 1.0)


def test_warehouse_signal_lights() -> None:
    model = compiled("warehouse_signal.mdp")
    s = warehouse_state(model, at_r1="depot1", at_r2="waiting", at_r3="depot2")
    # switched on only from the depot itself; off wins; blue and red together change nothing
    assert warehouse_next(model, s, ["set_light(blue)", "wait", "wait"]) == [({"light[depot1]": "blue"}, 1.0)]
    assert warehouse_next(model, s, ["set_light(red)", "wait", "set_light(blue)"]) == [
        ({"light[depot1]": "red", "light[depot2]": "blue"}, 1.0)
    ]
    # ... not from the waiting room
    assert warehouse_next(model, s, ["wait", "set_light(red)", "wait"]) == [({}, 1.0)]
    lit = warehouse_state(
        model, at_r1="depot1", at_r2="waiting", at_r3="depot1", light_depot1="red", light_depot2="blue"
    )
    assert warehouse_next(model, lit, ["set_light(blue)", "wait", "set_light(red)"]) == [({}, 1.0)]
    assert warehouse_next(model, lit, ["set_light(blue)", "wait", "wait"]) == [({}, 1.0)]  # keeps its colour
    # switching off is the first step toward that depot (made with p_nav = 0.9)
    assert warehouse_next(model, lit, ["set_light(blue)", "switch_off(depot1)", "wait"]) == [
        ({"at[r2]": "hall_w", "light[depot1]": "dark"}, 0.9),
        ({"light[depot1]": "dark"}, pytest.approx(0.1)),
    ]
    # switched off only from the waiting room
    assert warehouse_next(model, lit, ["switch_off(depot2)", "wait", "wait"]) == [({}, 1.0)]
    # seen only from the waiting room
    obs = warehouse_obs(model, lit, ["wait", "wait", "wait"])
    assert [(o["light1"], o["light2"]) for o in obs] == [("dark", "dark"), ("red", "blue"), ("dark", "dark")]
    # off_and_go: from the waiting room, first the light (if it is on), then the move
    options = {o.name: o for o in model.agents[0].options}
    actions = model.agents[0].actions
    base = {"see_small": "false", "see_large": "false", "load": "empty", "others_here": "false"}
    go1 = options["off_and_go(depot1)"]
    on = obs_index(model, **base, where="waiting", light1="blue", light2="dark")
    off = obs_index(model, **base, where="waiting", light1="dark", light2="red")
    corridor = obs_index(model, **base, where="hall_w", light1="dark", light2="dark")
    assert go1.init[on] and go1.init[off] and not go1.init[corridor]
    assert actions[go1.action[on]] == "switch_off(depot1)"
    assert actions[go1.action[off]] == "move(depot1)"
    assert actions[go1.action[corridor]] == "move(depot1)"
    light = options["light_on(blue)"]
    in_depot = obs_index(model, **base, where="depot2", light1="dark", light2="dark")
    assert light.init[in_depot] and not light.init[on] and light.stop[in_depot] == 1.0
    assert options["go_to(depot1)"].init[corridor]  # depots from anywhere in scenario 3


def test_warehouse_signal_posts_and_light_power() -> None:
    """Scenario 3's own rules: the robots start at their posts (r1 in depot 1, r2 in depot 2, r3
    at the drop-off) and every lit light costs 0.2 per step, on top of the -1 per step."""
    model = compiled("warehouse_signal.mdp")
    support = Engine(model).initial_support()
    assert support is not None
    states, probs = support
    at = [model.var_index(f"at[{r}]") for r in ("r1", "r2", "r3")]
    where = model.variables[at[0]].values
    assert {tuple(where[v] for v in row[at]) for row in states} == {("depot1", "depot2", "dropoff")}
    assert float(np.sum(probs)) == pytest.approx(1.0)
    s = warehouse_state(model, at_r1="depot1", at_r2="waiting", at_r3="depot2")
    idle = np.array([[model.agents[i].actions.index("wait") for i in range(3)]])
    for lights, expected in ((("dark", "dark"), -1.0), (("blue", "dark"), -1.2), (("red", "blue"), -1.4)):
        lit = s.copy()
        for d, v in zip(("depot1", "depot2"), lights, strict=True):
            k = model.var_index(f"light[{d}]")
            lit[0, k] = model.variables[k].values.index(v)
        assert Engine(model).reward(lit, idle)[0] == pytest.approx(expected)


@pytest.mark.parametrize(
    ("name", "min_large", "min_small", "min_return"),
    [
        ("warehouse_nocomm.mdp", 1.0, 1.5, 10.0),
        ("warehouse_nocomm2.mdp", 0.2, 1.5, -5.0),  # a large box in a third of the orders only
        # independent contents: 0.9 large and 1.6 small boxes ordered per episode on average;
        # a robot that delivers nothing ends near -27.7 (the -1 per step)
        ("warehouse_localcomm.mdp", 0.3, 1.2, -4.0),
        ("warehouse_signal.mdp", 0.5, 1.0, 5.0),  # through the waiting room: slower
    ],
)
def test_warehouse_heuristic_delivers_and_keeps_invariants(
    name: str, min_large: float, min_small: float, min_return: float
) -> None:
    model = compiled(name)
    holding = [model.var_index(f"holding[{a.name}]") for a in model.agents]
    small = [model.var_index(f"small_box[{b}]") for b in range(1, 5)]
    large = [model.var_index(f"large_box[{b}]") for b in (1, 2)]
    empty, small_load, large_load = 0, 1, 2
    carried, delivered = 2, 3

    def check(s: np.ndarray) -> None:
        # one carried small box per robot holding one; a large box is carried by >= 2 robots
        assert ((s[:, holding] == small_load).sum(1) == (s[:, small] == carried).sum(1)).all()
        carriers = (s[:, holding] == large_load).sum(1)
        in_transit = (s[:, large] == carried).sum(1)
        assert ((carriers >= 2) == (in_transit == 1)).all() and ((carriers == 0) == (in_transit == 0)).all()
        assert (s[:, holding] >= empty).all()

    first: list[np.ndarray] = []
    returns, last = simulate_heuristic(model, 60, np.random.default_rng(3), check, first)
    # boxes delivered during the episode (warehouse_nocomm2: a box not in the order starts delivered)
    fresh = first[0] != delivered
    assert ((last[:, large] == delivered) & fresh[:, large]).sum(1).mean() > min_large
    assert ((last[:, small] == delivered) & fresh[:, small]).sum(1).mean() > min_small
    assert returns.mean() > min_return


def test_states_helper_round_trip() -> None:
    model = compiled("broadcast.mdp")
    flat = flat_tensors(model)
    assert state_index(model, flat.states).tolist() == list(range(model.n_states))
