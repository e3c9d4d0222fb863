"""The exact evaluator and the batched Monte Carlo simulator agree (DESIGN: "Both must agree").

For random models written as language text (tests/randmodels.py) and for the bundled small
domains, a random legal policy is evaluated both ways; the Monte Carlo mean must lie within
its 99.9% interval (z = 3.29) of the exact value, with an absolute slack of 1e-9 for
policies whose return has no variance. Seeds are fixed and hypothesis is derandomized, so
the outcome is deterministic.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from randmodels import RandomModel, random_models
from randpolicy import random_fsc, random_policy
from test_evaluate import TINY  # multi-step options, a probabilistic stop, a start condition

from macdec_dsl.exact import evaluate_exact
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.pipeline import check, compile_path, errors_in
from macdec_dsl.policy import Policy, heuristic_policy, validate_policy
from macdec_dsl.simulate import simulate

Z999 = 3.29
SLACK = 1e-9
DOMAINS = Path(__file__).resolve().parent.parent / "domains"


def assert_agree(
    model: CompiledModel, policy: Policy, episodes: int, seed: int, horizon: int | None = None
) -> None:
    validate_policy(policy, model)
    exact = evaluate_exact(model, policy, horizon=horizon).value
    sim = simulate(model, policy, episodes=episodes, seed=seed, horizon=horizon)
    half = Z999 * sim.std / math.sqrt(sim.episodes)
    assert abs(sim.mean - exact) <= half + SLACK, (
        f"Monte Carlo {sim.mean:.6f} +- {half:.6f} (99.9%, {episodes} episodes) disagrees with exact {exact:.6f}"
    )


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    rm=random_models(), seed=st.integers(0, 2**31 - 1), fsc=st.booleans(), width=st.sampled_from([None, 2])
)
def test_random_models_agree(rm: RandomModel, seed: int, fsc: bool, width: int | None) -> None:
    loaded = load_text(rm.text, "rand.mdp")
    assert not errors_in(check(loaded)), rm.text
    model = compile_program(loaded)
    rng = np.random.default_rng(seed)
    if fsc:
        policy = random_fsc(model, int(rng.integers(1, 4)), rng)
    else:
        policy = random_policy(model, rm.horizon, rng, width=width)
    assert_agree(model, policy, episodes=20_000, seed=seed)


def bundled(name: str) -> CompiledModel:
    return compile_path(DOMAINS / name)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("horizon", [2, 5])
def test_tiny_options_agree(seed: int, horizon: int) -> None:
    model = compile_program(load_text(TINY, "tiny.mdp"))
    rng = np.random.default_rng(seed)
    assert_agree(
        model, random_policy(model, horizon, rng, width=3), episodes=30_000, seed=seed, horizon=horizon
    )
    assert_agree(model, random_fsc(model, 2, rng), episodes=30_000, seed=seed + 100, horizon=horizon)


DOMAIN_CASES = [
    ("dectiger.mdp", 3),
    ("dectiger.mdp", 5),
    ("broadcast.mdp", 4),
    ("recycling.mdp", 4),
    ("meeting_grid.mdp", None),
]


@pytest.mark.parametrize("name,horizon", DOMAIN_CASES)
@pytest.mark.parametrize("seed", [11, 12])
def test_bundled_domains_agree(name: str, horizon: int | None, seed: int) -> None:
    model = bundled(name)
    h = model.horizon if horizon is None else horizon
    rng = np.random.default_rng(seed)
    # width caps the DAG so deep policies of domains with many observations stay small
    assert_agree(model, random_policy(model, h, rng, width=4), episodes=30_000, seed=seed, horizon=h)
    assert_agree(model, random_fsc(model, 3, rng), episodes=30_000, seed=seed + 1000, horizon=h)
    if seed == 11 and all(a.heuristic is not None for a in model.agents):
        assert_agree(model, heuristic_policy(model), episodes=30_000, seed=seed + 2000, horizon=h)
