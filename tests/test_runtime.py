"""The runtime (macdec_dsl/runtime.py): one per model, its tables and observation encoding, and
the one episode step every Monte Carlo loop runs on, checked against the engine's separate calls
(the same values and the same draws) on every bundled domain."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from randpolicy import random_fsc

from macdec_dsl.engine import Sampler
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.observations import describe_obs
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import controllers, heuristic_policy
from macdec_dsl.runtime import Runtime, SimulationError, clear_cache, obs_labels, runtime_of
from macdec_dsl.simulate import simulate

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
NAMES = sorted(p.stem for p in DOMAINS.glob("*.mdp"))
_models: dict[str, CompiledModel] = {}


def model_of(name: str) -> CompiledModel:
    if name not in _models:
        _models[name] = compile_path(DOMAINS / f"{name}.mdp")
    return _models[name]


def legal_rows(rt: Runtime, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, observations and random legal options of ``rows`` rows a few steps in."""
    rng = np.random.default_rng(seed)
    s, obs = rt.initial(rows, rng)
    options = np.zeros((rows, rt.n_agents), dtype=np.int64)
    for i in range(rt.n_agents):
        legal = rt.inits[i][:, obs[:, i]].T & (rt.acts[i][:, obs[:, i]].T >= 0)
        options[:, i] = np.argmax(legal * rng.random(legal.shape), axis=1)
    return s, obs, options


def test_one_runtime_per_model_content() -> None:
    clear_cache()
    m = model_of("dectiger")
    rt = runtime_of(m)
    assert runtime_of(m) is rt
    assert runtime_of(m.model_copy(deep=True)) is rt  # the same content: the same runtime
    other = runtime_of(model_of("broadcast"))
    assert other is not rt and other.key == model_of("broadcast").content_hash()
    with pytest.raises(ValueError):
        rt.acts[0][0, 0] = 1  # shared tables are read only


@pytest.mark.parametrize("name", NAMES)
def test_observation_encoding_round_trips(name: str) -> None:
    m = model_of(name)
    rt = runtime_of(m)
    for i, agent in enumerate(m.agents):
        for o in range(0, agent.n_obs, max(1, agent.n_obs // 97)):
            values = rt.decode(i, o)
            assert rt.encode(i, values) == o
            assert obs_labels(agent, o) == tuple(
                v.values[x] for v, x in zip(agent.observations, values, strict=True)
            )
            assert rt.describe(i, o) == describe_obs(agent, o)
    jo = np.arange(min(500, int(np.prod(rt.n_obs))))
    per = rt.decode_joint(jo)
    back = np.zeros_like(jo)
    for i, n in enumerate(rt.n_obs):
        back = back * n + per[:, i]
    assert (back == jo).all()


@pytest.mark.parametrize("name", NAMES)
def test_step_is_the_engine_calls_with_the_same_draws(name: str) -> None:
    """Runtime.step (one evaluation context for reward and transition) = reward, then the
    sampled transition, then the sampled observations, value for value and draw for draw."""
    rt = runtime_of(model_of(name))
    s, obs, options = legal_rows(rt, 3000, 1)
    a = rt.actions(options, obs)
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    r, s1, o1 = rt.step(s, a, rng1)
    e = rt.engine
    r2 = e.reward(s, a)
    _, s2, _ = e.transition(s, a, Sampler(rng2))
    o2 = e.sample_observations(s2, a, rng2)
    assert r is not None
    assert np.array_equal(r, r2) and np.array_equal(s1, s2) and np.array_equal(o1, o2)
    assert rng1.random() == rng2.random()  # the same number of draws


@pytest.mark.parametrize("name", NAMES)
def test_node_tables_step_like_option_tables(name: str) -> None:
    """An episode step through fused node tables acts, steps and terminates exactly as one
    through the option tables (the simulator uses the first, the rollouts the second)."""
    m = model_of(name)
    rt = runtime_of(m)
    ctrls = controllers(random_fsc(m, 3, np.random.default_rng(2)), m)
    rng = np.random.default_rng(3)
    s, obs = rt.initial(2000, rng)
    nodes = np.stack([rng.integers(0, c.option.shape[0], size=2000) for c in ctrls], axis=1)
    options = np.stack([c.option[nodes[:, i]] for i, c in enumerate(ctrls)], axis=1)
    ok = np.ones(2000, dtype=bool)
    for i in range(rt.n_agents):
        ok &= rt.acts[i][options[:, i], obs[:, i]] >= 0
    s, obs, nodes, options = s[ok], obs[ok], nodes[ok], options[ok]
    tables = rt.node_tables([c.option for c in ctrls])
    for draws in ("sparse", "dense"):
        one = rt.episode_step(s, options, obs, np.random.default_rng(9), 0, draws=draws)  # type: ignore[arg-type]
        two = rt.episode_step(s, nodes, obs, np.random.default_rng(9), 0, draws=draws, tables=tables)  # type: ignore[arg-type]
        for x, y in ((one.a, two.a), (one.reward, two.reward), (one.s, two.s), (one.obs, two.obs)):
            assert np.array_equal(x, y)
        assert one.ended is not None and two.ended is not None
        assert np.array_equal(one.ended, two.ended)
        beta = np.stack([rt.stops[i][options[:, i], one.obs[:, i]] for i in range(rt.n_agents)], axis=1)
        assert not (one.ended & (beta <= 0)).any() and one.ended[beta >= 1].all()
    last = rt.episode_step(s, options, obs, np.random.default_rng(9), 0, last=True)
    assert last.ended is None and last.s is s and np.array_equal(last.reward, rt.reward(s, last.a))


def test_sparse_terminations_draw_only_where_uncertain() -> None:
    m = model_of("warehouse_nocomm")
    rt = runtime_of(m)
    _, obs, options = legal_rows(rt, 500, 4)
    rng = np.random.default_rng(0)
    ended = rt.ended(options, obs, rng, "sparse")
    want = 0
    for i in range(rt.n_agents):
        beta = rt.stops[i][options[:, i], obs[:, i]]
        want += int(((beta > 0) & (beta < 1)).sum())
        assert ended[beta >= 1, i].all() and not ended[beta <= 0, i].any()
    fresh = np.random.default_rng(0)
    fresh.random(want)
    assert rng.random() == fresh.random()


WRITES = """
domain clash; horizon 3; discount 1.0;
agents a1, a2;
state x : 0..3; init x = 1;
action one { x := 2; }
action two { x := 3; }
observe nothing : bool = false;
reward r: 0;
"""


def test_a_runtime_error_names_the_step_state_and_actions() -> None:
    loaded = load_text(WRITES)
    m = compile_program(loaded)
    rt = runtime_of(m)
    s = np.array([[1]], dtype=np.int64)
    a = np.array([[m.agents[0].actions.index("one"), m.agents[1].actions.index("two")]])
    with pytest.raises(SimulationError, match=r"at t=4, in state \(x=1\) with actions \(a1:one, a2:two\)"):
        rt.step(s, a, np.random.default_rng(0), t=4)
    with pytest.raises(Exception, match="conflicting writes") as info:
        rt.step(s, a, np.random.default_rng(0), t=None)
    assert not isinstance(info.value, SimulationError)


@pytest.mark.parametrize("name", ["dectiger", "meeting_grid", "warehouse_signal"])
def test_simulation_is_independent_of_the_cache(name: str) -> None:
    """A runtime built afresh and a cached one simulate the same episodes."""
    m = model_of(name)
    policy = heuristic_policy(m)
    first = simulate(m, policy, episodes=300, seed=3, batch=128)
    clear_cache()
    again = simulate(m, policy, episodes=300, seed=3, batch=128)
    assert np.array_equal(first.returns, again.returns)


def test_numba_comes_with_the_project() -> None:
    """numba is a dependency of the package (pyproject.toml): wherever the project is installed
    from its own files the kernel tests (tests/test_kernel.py, test_terminal's) run; their skip
    is for a user's environment where numba fails to import, never for CI."""
    from macdec_dsl.engine import jit

    assert jit.available()


def test_a_model_changed_in_place_gets_the_runtime_of_its_new_content(repo_root: Path) -> None:
    """runtime_of finds a model's runtime by its id first: a horizon set on the same object
    afterwards (as the checks' model once was, by ``load_any --horizon``) must not keep the
    runtime of its old content; load_any sets a horizon on a copy."""
    from macdec_dsl.pipeline import load_any

    model = compile_path(repo_root / "domains" / "dectiger.mdp")
    before = runtime_of(model)
    assert before.key == model.content_hash()
    model.horizon = model.horizon + 3
    after = runtime_of(model)
    assert after is not before and after.key == model.content_hash() != before.key
    loaded = load_any(repo_root / "domains" / "dectiger.mdp", horizon=7).model
    assert loaded.horizon == 7 and runtime_of(loaded).key == loaded.content_hash()
