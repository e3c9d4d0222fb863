"""The compiled kernel of the sampled step (macdec_dsl/engine/jit.py) against the numpy engine,
which stays the reference: on every bundled domain the same rewards, next states and
observations, and the generator left in the same state (the same draws), step after step;
errors left to numpy, which raises them as documented."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from macdec_dsl.engine import ConflictError, Engine, Sampler, jit
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.runtime import runtime_of
from macdec_dsl.simulate import simulate

pytestmark = pytest.mark.skipif(not jit.available(), reason="numba is not installed")

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
NAMES = sorted(p.stem for p in DOMAINS.glob("*.mdp"))
SLOW = {"warehouse_localcomm", "warehouse_nocomm", "warehouse_nocomm2", "warehouse_signal"}


def random_actions(engine: Engine, obs: np.ndarray, model: object, rng: np.random.Generator) -> np.ndarray:
    """Each row's action under a random legal option of each agent."""
    rt = runtime_of(model)  # type: ignore[arg-type]
    options = np.zeros(obs.shape, dtype=np.int64)
    for i in range(rt.n_agents):
        legal = rt.inits[i][:, obs[:, i]].T & (rt.acts[i][:, obs[:, i]].T >= 0)
        options[:, i] = np.argmax(legal * rng.random(legal.shape), axis=1)
    return rt.actions(options, obs)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in NAMES])
def test_kernel_step_equals_numpy_on_every_domain(name: str) -> None:
    model = compile_path(DOMAINS / f"{name}.mdp")
    engine = runtime_of(model).engine
    kernel = jit.build(engine)
    assert kernel is not None, "every bundled domain is covered by the kernel"
    pick = np.random.default_rng(1)
    s, obs = runtime_of(model).initial(3000, pick)
    for step in range(8):
        a = random_actions(engine, obs, model, pick)
        ours = np.random.default_rng([step, 7])
        ref = np.random.default_rng([step, 7])
        if step == 3:
            kernel.guess = 1  # the uniform buffer runs short: drawn again, larger
        out = kernel.step(s, a, ours)
        assert out is not None
        r_ref = engine.reward(s, a)
        _, s_ref, _ = engine.transition(s, a, Sampler(ref))
        o_ref = engine.sample_observations(s_ref, a, ref)
        assert np.array_equal(out[0], r_ref)
        assert np.array_equal(out[1], s_ref) and out[1].flags.f_contiguous
        assert np.array_equal(out[2], o_ref)
        assert ours.bit_generator.state == ref.bit_generator.state  # the same draws
        s, obs = s_ref, o_ref
    assert kernel.fallbacks == 0


def test_other_bit_generators_get_the_same_draws() -> None:
    model = compile_path(DOMAINS / "broadcast.mdp")
    engine = runtime_of(model).engine
    kernel = jit.build(engine)
    assert kernel is not None
    s, obs = runtime_of(model).initial(500, np.random.default_rng(0))
    a = random_actions(engine, obs, model, np.random.default_rng(2))
    ours, ref = np.random.Generator(np.random.MT19937(5)), np.random.Generator(np.random.MT19937(5))
    out = kernel.step(s, a, ours)
    assert out is not None
    _, s_ref, _ = engine.transition(s, a, Sampler(ref))
    assert np.array_equal(out[1], s_ref)
    assert np.array_equal(out[2], engine.sample_observations(s_ref, a, ref))
    assert ours.random() == ref.random()


CLASH = """
domain clash; horizon 3; discount 1.0;
agents a1, a2;
state x : 0..3; init x = 1;
action one { x := 2; }
action two { x := 3; }
action same { x := 3; }
observe nothing : bool = false;
reward r: 0;
"""


def test_errors_are_left_to_numpy() -> None:
    """A conflict: the kernel gives up with the generator untouched, and the engine's step
    raises numpy's ConflictError; equal writes go through the kernel."""
    model = compile_program(load_text(CLASH))
    engine = Engine(model)
    assert engine.use_kernel()
    names = model.agents[0].actions
    s = np.array([[1], [1]], dtype=np.int64)
    clash = np.array([[names.index("one"), names.index("two")], [names.index("two"), names.index("same")]])
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    assert engine.kernel is not None and engine.kernel.step(s, clash, rng) is None
    assert rng.bit_generator.state == before
    with pytest.raises(ConflictError, match="conflicting writes to 'x'"):
        engine.sample_step(s, clash, rng)
    agree = np.array([[names.index("two"), names.index("same")]] * 2)
    _, s_next, _ = engine.sample_step(s, agree, rng)
    assert (s_next[:, 0] == 3).all()
    assert engine.kernel.fallbacks == 2  # the direct call and the engine's


@pytest.mark.parametrize("name", ["dectiger", "meeting_grid", "recycling"])
def test_simulation_with_the_kernel_is_the_numpy_simulation(name: str) -> None:
    model = compile_path(DOMAINS / f"{name}.mdp")
    policy = heuristic_policy(model)
    plain = simulate(model, policy, episodes=700, seed=4, batch=300, kernel=False)
    fast = simulate(model, policy, episodes=700, seed=4, batch=300, kernel=True)
    assert runtime_of(model).engine.kernel is not None
    assert np.array_equal(plain.returns, fast.returns)
    runtime_of(model).use_kernel(False)


def test_compiled_controllers_raise_as_numpy_does() -> None:
    """A policy ending before the horizon: the same error, with or without the kernel."""
    from randpolicy import random_policy

    from macdec_dsl.errors import MacdecError

    model = compile_path(DOMAINS / "dectiger.mdp")
    short = random_policy(model, 1, np.random.default_rng(0))
    messages = []
    for kernel in (False, True):
        with pytest.raises(MacdecError, match=r"ends before the horizon \(at t=1\)") as info:
            simulate(model, short, episodes=50, seed=0, kernel=kernel)
        messages.append(str(info.value))
    assert messages[0] == messages[1]
    runtime_of(model).use_kernel(False)


def test_planners_that_simulate_use_the_kernel_and_plan_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    """plan_on_kernel: on for a plan of unknown length or of 2e7 agent-steps and more, off for
    shorter ones and with MACDEC_KERNEL=0; the staged O-MBDP plan is the same either way."""
    from macdec_dsl.runtime import KERNEL_MIN_AGENT_STEPS, plan_on_kernel
    from macdec_dsl.solve import solve

    monkeypatch.delenv("MACDEC_KERNEL", raising=False)
    model = compile_path(DOMAINS / "warehouse_nocomm2.mdp")
    rt = runtime_of(model)
    rt.use_kernel(False)
    assert not plan_on_kernel(model, KERNEL_MIN_AGENT_STEPS - 1) and rt.engine.kernel is None
    settings = {"stages": 1, "samples": 200, "horizon": 12}
    fast = solve(model, algorithm="o-mbdp", **settings)  # the staged planner: on
    assert rt.engine.kernel is not None
    monkeypatch.setenv("MACDEC_KERNEL", "0")
    assert not plan_on_kernel(model)
    rt.use_kernel(False)
    plain = solve(model, algorithm="o-mbdp", **settings)
    assert rt.engine.kernel is None
    assert fast.model_dump() == plain.model_dump()


def test_the_kernel_leaves_a_buffered_32_bit_draw_as_numpy_does() -> None:
    """PCG64 keeps the unused half of a 64-bit output after a 32-bit draw (``choice``,
    ``integers``); drawing uniforms leaves it, and so must the kernel's step. (It did not:
    ``advance()`` dropped it, so O-MBDP planned rovers at h=6 -1.2367 on numpy and -5.2982 with
    MACDEC_KERNEL=1.)"""
    model = compile_path(Path(__file__).parent / "fixtures" / "rovers.mdp")
    states = {}
    for kernel in (False, True):
        engine = Engine(model)
        assert engine.use_kernel(kernel) is kernel
        rng = np.random.default_rng(7)
        s, obs = engine.sample_initial(64, rng), None
        rng.integers(0, 10, dtype=np.int32)  # leaves half an output buffered
        assert rng.bit_generator.state["has_uint32"] == 1
        a = np.zeros((64, len(model.agents)), dtype=np.int64)
        _, s, obs = engine.sample_step(s, a, rng)
        states[kernel] = (rng.bit_generator.state, rng.integers(0, 2**31, size=4, dtype=np.int32), s, obs)
    plain, fast = states[False], states[True]
    assert fast[0] == plain[0]
    assert np.array_equal(fast[1], plain[1])
    assert np.array_equal(fast[2], plain[2]) and np.array_equal(fast[3], plain[3])
