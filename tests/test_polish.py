"""The local search over controllers (planners/polish.py): legal moves, branching estimates
that agree with exact differences, and a search that never returns a worse controller."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from macdec_dsl.exact import evaluate_exact
from macdec_dsl.model import CompiledModel
from macdec_dsl.observations import initial_observations
from macdec_dsl.pipeline import compile_path
from macdec_dsl.planners import polish as P
from macdec_dsl.planners.gdice_space import AgentSpace, agent_space, default_controller, to_agent_policy
from macdec_dsl.policy import Controller, Policy, validate_policy
from macdec_dsl.runtime import runtime_of

ROOT = Path(__file__).resolve().parent.parent


@functools.cache
def model(path: str) -> CompiledModel:
    return compile_path(ROOT / path)


def spaces_of(m: CompiledModel) -> list[AgentSpace]:
    firsts = initial_observations(m)
    return [agent_space(a, firsts[i]) for i, a in enumerate(m.agents)]


def exact(m: CompiledModel, h: int) -> P.Judge:
    return lambda ctrls, purpose: evaluate_exact(m, ctrls, horizon=h).value


def as_policy(m: CompiledModel, spaces: list[AgentSpace], ctrls: list[Controller]) -> Policy:
    agents = [to_agent_policy(a, spaces[i], ctrls[i]) for i, a in enumerate(m.agents)]
    return Policy(model_hash=m.content_hash(), domain=m.name, horizon=m.horizon, agents=agents)


def tailed(spaces: list[AgentSpace]) -> tuple[list[Controller], list[int]]:
    joint = [P.with_tail(default_controller(s), s) for s in spaces]
    return [c for c, _ in joint], [b for _, b in joint]


def test_every_move_gives_a_legal_controller() -> None:
    """Each candidate move of each agent, made with growth, is a valid policy of the model."""
    m = model("bench/domains/relay.mdp")
    spaces = spaces_of(m)
    ctrls, tails = tailed(spaces)
    rec = P.record(runtime_of(m), ctrls, 300, m.horizon, m.discount, np.random.default_rng(1))
    count = 0
    for i, space in enumerate(spaces):
        moves = P.candidate_moves(ctrls[i], space, i, rec)
        assert {mv.obs < 0 for mv in moves} == {True, False}  # both kinds occur
        for mv in moves:
            changed = P.apply_move(ctrls[i], mv, space, tails[i], grow=True)
            joint = [*ctrls[:i], changed, *ctrls[i + 1 :]]
            validate_policy(as_policy(m, spaces, joint), m, "move")
            count += 1
    assert count > 50


def test_branching_estimates_equal_exact_differences() -> None:
    """Dec-Tiger at h = 2: every place is reached at most once per episode, so each move's
    estimated change of value must match the exact difference within its standard error."""
    m = model("domains/dectiger.mdp")
    h = 2
    spaces = spaces_of(m)
    ctrls, tails = tailed(spaces)
    rt = runtime_of(m)
    rng = np.random.default_rng(3)
    rec = P.record(rt, ctrls, 4000, h, m.discount, rng)
    value = evaluate_exact(m, ctrls, horizon=h).value
    checked = 0
    for i, space in enumerate(spaces):
        moves = P.candidate_moves(ctrls[i], space, i, rec)
        delta, se = P.estimate(rt, ctrls, tails, spaces, rec, moves, h, m.discount, rng, P.PolishSettings())
        for mv, d, s in zip(moves, delta, se, strict=True):
            changed = [*ctrls[:i], P.apply_move(ctrls[i], mv, space, tails[i], grow=False), *ctrls[i + 1 :]]
            diff = evaluate_exact(m, changed, horizon=h).value - value
            assert abs(d - diff) <= 5 * s + 1e-9, (mv, d, s, diff)
            checked += abs(diff) > 1e-9
    assert checked >= 4  # moves that change the value were among them


def test_polish_improves_and_is_deterministic() -> None:
    """On an exactly judged model the search only keeps confirmed gains: its result is worth
    at least the start, exactly as judged, and the same seed gives the same controllers."""
    m = model("bench/domains/relay.mdp")
    spaces = spaces_of(m)
    start = [default_controller(s) for s in spaces]
    judge = exact(m, m.horizon)
    before = judge(start, 0)
    settings = P.PolishSettings(sweeps=2, episodes=400)
    out, log = P.polish(m, start, spaces, m.horizon, judge, 5, settings)
    again, _ = P.polish(m, start, spaces, m.horizon, judge, 5, settings)
    after = judge(out, 0)
    assert log and after == pytest.approx(log[-1]["value"], abs=1e-9)
    assert after > before + 1.0  # relay: the heuristic leaves much to gain
    assert all(
        np.array_equal(a.next, b.next) and np.array_equal(a.option, b.option)
        for a, b in zip(out, again, strict=True)
    )
    validate_policy(as_policy(m, spaces, out), m, "polished")
