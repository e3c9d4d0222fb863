"""G-DICE (planners/gdice.py, planners/fleet.py): legal samples, determinism, tied values.

Small models are valued exactly, so the reported value is checked against
:func:`~macdec_dsl.exact.evaluate_exact`; on the warehouse the generated controllers
(``macdec codegen``) must earn the policy's Monte Carlo value, as in tests/test_codegen.py.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from macdec_dsl.engine import Engine
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.generate import generate
from macdec_dsl.model import CompiledModel
from macdec_dsl.observations import initial_observations
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners import gdice as G
from macdec_dsl.planners import gdice_judge as JU
from macdec_dsl.planners import gdice_sample as SM
from macdec_dsl.planners import gdice_score as SC
from macdec_dsl.planners import gdice_space as SP
from macdec_dsl.planners.common import PlanResult
from macdec_dsl.planners.odp import solve_odp
from macdec_dsl.policy import AgentPolicy, Policy, heuristic_policy, validate_policy
from macdec_dsl.run_controllers import simulate_controllers
from macdec_dsl.simulate import simulate
from macdec_dsl.stop import clear_stop, request_stop

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
Z99 = 2.5758293035489
TIE_TOL = 1e-9
DECTIGER_H3 = 5.190812  # published optimum (GMAA*-ICE)
DECTIGER_H6 = 10.381625  # published optimum: the h = 3 policy played twice
QUICK = dict(nodes=4, samples=16, episodes=40, elite=3, iterations=4)


@functools.cache
def model(name: str) -> CompiledModel:
    return compile_path(DOMAINS / f"{name}.mdp")


def plan(name: str, horizon: int, **settings: object) -> PlanResult:
    return G.solve_gdice(model(name), horizon=horizon, settings=G.GDiceSettings(**settings))  # type: ignore[arg-type]


def as_json(policy: Policy) -> str:
    """The policy without its timings (which differ from run to run)."""
    data = policy.model_dump(mode="json")
    data["planner"] = {k: v for k, v in data["planner"].items() if k != "seconds"}
    return json.dumps(data, sort_keys=True)


def spaces_of(m: CompiledModel) -> list[SP.AgentSpace]:
    firsts = initial_observations(m)
    return [SP.agent_space(a, firsts[i]) for i, a in enumerate(m.agents)]


# ------------------------------------------------------------------------------------ settings
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(nodes=0), "nodes must be a positive integer"),
        (dict(samples=4, elite=5), r"elite \(5\) must not exceed samples \(4\)"),
        (dict(learning_rate=0.0), r"learning_rate must lie in \(0, 1\]"),
        (dict(learning_rate=1.5), r"learning_rate must lie in \(0, 1\]"),
        (dict(episodes=0), "episodes must be a positive integer"),
        (dict(time_limit=0.0), "time_limit must be positive"),
        (dict(workers=0), "workers must be a positive integer"),
    ],
)
def test_bad_settings_are_refused(change: dict[str, object], message: str) -> None:
    with pytest.raises(MacdecError, match=message):
        plan("dectiger", 3, **change)


# ------------------------------------------------------------------------------------ legality
def test_every_sampled_controller_is_legal() -> None:
    """Warehouse options may start only under some observations (pick_up_small: 8 of 216):
    sampled node options, starts and every drawn transition respect the initiation sets, and
    the completed controllers pass validate_policy, with or without an embedded heuristic."""
    m = model("warehouse_nocomm2")
    spaces = spaces_of(m)
    rng = np.random.default_rng(5)
    n, count = 6, 12
    assert not spaces[0].init.all()  # some options are illegal under some observations
    for embed in (None, heuristic_policy(m)):
        for bias in (0.0, 0.9):
            agents: list[list[AgentPolicy]] = [[] for _ in range(count)]
            for i, space in enumerate(spaces):
                targets = SP.embed_targets(space, n, None if embed is None else embed.agents[i])
                dist = SP.initial_dist(space, n, bias, targets)
                sampled = SM.sample_agent(dist, space, count, rng)
                assert space.usable[sampled.option].all()
                for c in range(count):
                    option = sampled.option[c]
                    start = sampled.start[c]
                    free = start < n
                    assert space.init[option[start[free]], space.firsts[free]].all()
                    k, o = np.nonzero(space.terminal[option])
                    local = SM.draw_next(dist, space, np.tile(option, (k.size, 1)), k, o, rng)
                    to_free = local < n
                    assert space.init[option[local[to_free]], o[to_free]].all()
                    assert space.init[local[~to_free] - n, o[~to_free]].all()  # DEFAULT: the tail
                    ctrl = SP.complete(space, option, start, (k, o, local))
                    agents[c].append(SP.to_agent_policy(m.agents[i], space, ctrl))
            for c in range(count):
                policy = Policy(
                    model_hash=m.content_hash(), domain=m.name, horizon=m.horizon, agents=agents[c]
                )
                validate_policy(policy, m, f"sample {c}")


def test_unusable_options_are_never_sampled() -> None:
    """An option one of whose terminal observations admits no successor cannot be part of a
    complete controller: it is excluded (the greatest fixed point)."""
    init = np.array([[True, True], [True, False], [False, False]])
    terminal = np.array([[True, True], [True, True], [True, False]])
    # option 2 can never start; option 1 ends under observation 1, where only option 0 may start
    assert SP.usable_options(init, terminal).tolist() == [True, True, True]
    init[0, 1] = False  # nothing may start under observation 1: options 0 and 1 go, and then
    # option 2, which ends under observation 0 where only they could start, goes too
    assert SP.usable_options(init, terminal).tolist() == [False, False, False]


def test_default_controller_is_the_heuristic() -> None:
    """The tail alone (every choice DEFAULT) is the domain's heuristic, exactly."""
    m = model("dectiger")
    spaces = spaces_of(m)
    tails = [SP.default_controller(s) for s in spaces]
    assert evaluate_exact(m, tails, horizon=5).value == pytest.approx(
        evaluate_exact(m, heuristic_policy(m), horizon=5).value, abs=TIE_TOL
    )


def test_fleet_scores_what_exact_evaluation_gives() -> None:
    """Eight random Dec-Tiger controllers scored in one batch (20,000 episodes each, drawn on
    demand) agree with the exact values of the controllers they drew."""
    m = model("dectiger")
    spaces = spaces_of(m)
    n, count, episodes, h = 5, 8, 20_000, 4
    ctx = SC.Search(m, Engine(m), spaces, n, h, m.discount)
    rng = np.random.default_rng(1)
    dists = [SP.initial_dist(s, n, 0.0, SP.embed_targets(s, n, None)) for s in spaces]
    sampled = [SM.sample_agent(d, s, count, rng) for d, s in zip(dists, spaces, strict=True)]
    s0 = ctx.engine.sample_initial(episodes, rng)
    obs0 = ctx.engine.sample_observations(s0, np.full((episodes, 2), -1), rng, initial=True)
    block = SC.score_block(ctx, h, dists, sampled, 0, count, s0, obs0, None, None, (False, False), rng)
    for c in range(count):
        ctrls, _ = SC.controllers_of(ctx, sampled, block.drawn, c)
        exact = evaluate_exact(m, ctrls, horizon=h).value
        returns = block.returns[c]
        half = Z99 * returns.std(ddof=1) / math.sqrt(returns.size)
        assert abs(returns.mean() - exact) <= half + 1e-9, (c, returns.mean(), exact, half)


# ------------------------------------------------------------------------ small model, exact
def test_dectiger_policy_is_valid_deterministic_and_exactly_valued() -> None:
    result = plan("dectiger", 3, **QUICK)
    m = model("dectiger")
    validate_policy(result.policy, m)
    assert all(a.kind == "fsc" for a in result.policy.agents)
    assert result.policy.value is not None and result.policy.value["kind"] == "exact"
    exact = evaluate_exact(m, result.policy, horizon=3).value
    assert result.policy.value["value"] == pytest.approx(exact, abs=TIE_TOL)
    assert result.value == pytest.approx(exact, abs=TIE_TOL)
    planner = result.policy.planner
    assert planner["name"] == "g-dice" and planner["nodes"] == QUICK["nodes"]
    assert planner["schedules"] == ["joint", "alternate"]
    assert planner["iterations_done"] == 2 * QUICK["iterations"]  # one search per schedule
    again = plan("dectiger", 3, **QUICK)
    assert as_json(again.policy) == as_json(result.policy)
    forked = plan("dectiger", 3, workers=2, **QUICK)
    assert as_json(forked.policy) == as_json(result.policy)
    other = plan("dectiger", 3, seed=1, **QUICK)
    validate_policy(other.policy, m)


def test_dectiger_h3_reaches_the_optimum() -> None:
    """From uniform distributions (no bias toward the heuristic, which only listens), the
    search finds listen, listen, open the other door when both listens agreed: the published
    optimum (with this seed; the search is deterministic per seed)."""
    settings = G.GDiceSettings(
        nodes=10, samples=200, episodes=500, elite=20, learning_rate=0.1, iterations=90, workers=1
    )
    result = G.run_gdice(model("dectiger"), 3, settings, None, G.Tuning(bias=0.0))
    assert result.policy.value is not None
    assert result.policy.value["value"] == pytest.approx(DECTIGER_H3, abs=1e-6)


def test_an_init_tree_is_repeated_and_never_lost() -> None:
    """Seeded with O-DP's h = 3 tree, the search's initial mode repeats it: at h = 6 that is
    the published optimum, and the result is never worse than the seed."""
    m = model("dectiger")
    init = solve_odp(m, horizon=3).policy
    result = plan("dectiger", 6, init=init, **{**QUICK, "nodes": 6})
    validate_policy(result.policy, m)
    assert result.value == pytest.approx(DECTIGER_H6, abs=1e-6)
    assert evaluate_exact(m, result.policy, horizon=6).value == pytest.approx(DECTIGER_H6, abs=1e-6)
    assert "init" in result.stats["candidates_skipped"]  # the tree itself ends before h = 6


def test_progress_events_and_stop_request() -> None:
    events: list[dict[str, object]] = []
    G.solve_gdice(model("dectiger"), 3, G.GDiceSettings(**QUICK), progress=events.append)  # type: ignore[arg-type]
    steps = 8 + 2 * G.GDiceSettings().polish  # two searches of 4, then a local search sweep per agent
    assert [e["level"] for e in events] == list(range(1, steps + 1))
    assert all(e["levels"] == steps and e["trees"] == [4, 4] for e in events)
    assert all(isinstance(e["value"], float) for e in events)
    request_stop()
    try:
        stopped = plan("dectiger", 3, **QUICK)
    finally:
        clear_stop()
    assert stopped.policy.planner["iterations_done"] == 0
    assert stopped.policy.planner["time_limited"] and stopped.policy.planner["interrupted"]
    assert stopped.policy.planner["best_source"] == "heuristic"
    validate_policy(stopped.policy, model("dectiger"))


# ---------------------------------------------------------------------------------- warehouse
@pytest.mark.slow
def test_warehouse_controllers_earn_the_policy_value(tmp_path: Path) -> None:
    """Two-robot warehouse, reduced settings: legal, deterministic across worker counts,
    valued on fresh episodes with a CI, and the generated code earns that value."""
    m = model("warehouse_nocomm2")
    settings = dict(nodes=6, samples=12, episodes=30, elite=3, iterations=3, final_episodes=3000)
    result = plan("warehouse_nocomm2", m.horizon, **settings)
    policy = result.policy
    validate_policy(policy, m)
    assert policy.value is not None and policy.value["kind"] == "monte-carlo"
    assert policy.value["episodes"] == 3000 and policy.value["ci95"] > 0
    again = plan("warehouse_nocomm2", m.horizon, workers=2, **settings)
    assert as_json(again.policy) == as_json(policy)
    heuristic = simulate(m, heuristic_policy(m), episodes=3000, seed=policy.value["seed"])
    # never worse than the heuristic beyond noise (it is a candidate on the selection episodes)
    assert (
        policy.value["mean"] > heuristic.mean - Z99 * math.hypot(policy.value["ci95"], heuristic.ci95) / 1.96
    )
    out = tmp_path / "controllers"
    generate(policy, m, out, target="python", command="macdec codegen (test)")
    code = simulate_controllers(m, out, episodes=1500, seed=5)
    planned = simulate(m, policy, episodes=6000, seed=6)
    half = Z99 * math.hypot(code.std / math.sqrt(code.episodes), planned.std / math.sqrt(planned.episodes))
    assert abs(code.mean - planned.mean) <= half, (code.mean, planned.mean, half)


def test_alternating_schedule_samples_one_agent_against_the_best() -> None:
    """Schedule "alternate": iteration t samples agent (t mod (n + 1)) - 1 only (none: all);
    the other agents play the best controller's parts and their distributions stay put."""
    assert [G._focus(G.Tuning(schedule="alternate"), t, 8, 2) for t in range(6)] == [None, 0, 1, None, 0, 1]
    assert [G._focus(G.Tuning(schedule="joint"), t, 8, 2) for t in range(3)] == [None, None, None]
    m = model("warehouse_nocomm2")
    firsts = initial_observations(m)
    spaces = [SP.agent_space(a, firsts[i]) for i, a in enumerate(m.agents)]
    n = 4
    ctx = SC.Search(m, Engine(m), spaces, n, m.horizon, m.discount)
    cfg = G.GDiceSettings(nodes=n, samples=6, episodes=10, elite=2, workers=1)
    tuning = G.Tuning(schedule="alternate")
    dists = [SP.initial_dist(s, n, 0.5, SP.embed_targets(s, n, None)) for s in spaces]
    tails = [SP.complete(s, np.zeros(n, dtype=np.int64), n + s.first_default, SP.NO_ENTRIES) for s in spaces]
    judge = JU.Judge(m, m.horizon, 50, 1, exact=False)
    best = JU.Best(tails, "heuristic", judge(tails), True, [(0, 0.0)])
    before = [(d.option.copy(), d.next.copy(), d.start.copy()) for d in dists]
    G._iterate(ctx, cfg, tuning, dists, best, judge, 0, 1)  # t = 1: agent 0 only
    now = [(d.option, d.next, d.start) for d in dists]
    assert any(not np.array_equal(got, want) for got, want in zip(now[0], before[0], strict=True))
    assert all(np.array_equal(got, want) for got, want in zip(now[1], before[1], strict=True))
