"""``terminal when COND;`` (issue 21): the episode ends for everyone in the states where COND holds.

The domain is tests/fixtures/terminal/errand.mdp (horizon 3, no discount): both robots ``go``
(each moves the errand on with 0.5, so it moves with q = 1 - 0.5^2 = 0.75 per step), every step
costs 1, ``at_goal`` pays 4 per step spent at pos 2, ``quit`` sets ``gave_up``; the episode is
over at pos 2 or once ``gave_up``. Every expected number is derived by hand below:

* always go, terminal: the errand is done after T steps, P(T = 2) = q^2 = 0.5625, so
  E[min(T, 3)] = 2 * 0.5625 + 3 * 0.4375 = 2.4375 steps are paid: value -2.4375 (at_goal never
  pays: pos 2 is terminal);
* always go, without the terminal lines: -3 + 4 * P(pos_2 = 2) = -3 + 4 * 0.5625 = -0.75;
* optimal, terminal: quitting at once pays the quitting step only, -1 (every policy that goes
  first pays at least 2); without the terminal lines quitting changes nothing: -0.75;
* init pos ~ {0: 0.5, 2: 0.5}, always go: half the episodes are over at t = 0 and earn
  nothing (not even the first step's cost): 0.5 * -2.4375 = -1.21875;
* discount 0.5, always go: -(1 + 0.5 * P(T > 1) + 0.25 * P(T > 2)) = -(1 + 0.5 + 0.25 * 0.4375)
  = -1.609375.
"""

from __future__ import annotations

import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macdec_dsl import ast
from macdec_dsl.ast import structure
from macdec_dsl.engine import Engine, Sampler, jit
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.format import format_program
from macdec_dsl.generate import generate
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel, load_model, save_model
from macdec_dsl.parse import parse
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.run_controllers import load_controller, simulate_controllers
from macdec_dsl.runtime import runtime_of
from macdec_dsl.simulate import simulate
from macdec_dsl.solve import solve

ERRAND = Path(__file__).resolve().parent / "fixtures" / "terminal" / "errand.mdp"
SOURCE = ERRAND.read_text(encoding="utf-8")
TERMINAL_LINES = "terminal when pos == 2;\nterminal when gave_up;\n"
Q2 = 0.75**2  # P(the errand is done after two steps)
TOL = 1e-12


def compiled(text: str = SOURCE) -> CompiledModel:
    return compile_program(load_text(text, "errand.mdp"))


def variant(old: str, new: str) -> CompiledModel:
    assert SOURCE.count(old) == 1, old
    return compiled(SOURCE.replace(old, new))


def always_go(model: CompiledModel) -> float:
    return evaluate_exact(model, heuristic_policy(model)).value


# ---- values: the exact evaluator and the planners -----------------------------------------------


def test_terminal_changes_the_exact_value_as_computed_by_hand() -> None:
    assert always_go(compiled()) == pytest.approx(-(2 * Q2 + 3 * (1 - Q2)), abs=TOL)
    assert always_go(compiled()) == pytest.approx(-2.4375, abs=TOL)
    assert always_go(variant(TERMINAL_LINES, "")) == pytest.approx(-0.75, abs=TOL)


def test_a_terminal_initial_state_earns_nothing() -> None:
    both = variant("init pos = 0;", "init pos ~ {0: 0.5, 2: 0.5};")
    assert always_go(both) == pytest.approx(-1.21875, abs=TOL)
    # without the terminal lines the pos-2 half would earn 3 * (4 - 1) = 9
    free = compiled(
        SOURCE.replace("init pos = 0;", "init pos ~ {0: 0.5, 2: 0.5};").replace(TERMINAL_LINES, "")
    )
    assert always_go(free) == pytest.approx(0.5 * 9 + 0.5 * -0.75, abs=TOL)


def test_discounted_value() -> None:
    assert always_go(variant("discount 1.0;", "discount 0.5;")) == pytest.approx(-1.609375, abs=TOL)


def test_several_terminal_declarations_are_or_ed() -> None:
    model = compiled()
    assert model.terminal_state is not None and model.terminal_state.text == "pos == 2 or gave_up"
    rt = runtime_of(model)
    pos, gave_up = model.var_index("pos"), model.var_index("gave_up")
    s = np.zeros((4, 2), dtype=np.int64)
    s[:, pos] = [0, 2, 1, 1]
    s[:, gave_up] = [0, 0, 1, 0]
    over = rt.over(s)
    assert over is not None and over.tolist() == [False, True, True, False]
    assert runtime_of(variant(TERMINAL_LINES, "")).over(s) is None


@pytest.mark.parametrize("algorithm", ["o-dp", "o-mbdp", "g-dice"])
def test_planners_find_that_quitting_is_best(algorithm: str) -> None:
    policy = solve(compiled(), algorithm)
    assert policy.value is not None and policy.value["kind"] == "exact"
    assert policy.value["value"] == pytest.approx(-1.0, abs=TOL)


def test_odp_without_terminal_keeps_going() -> None:
    policy = solve(variant(TERMINAL_LINES, ""), "o-dp")
    assert policy.value is not None and policy.value["value"] == pytest.approx(-0.75, abs=TOL)


def test_no_state_is_added_and_terminal_states_are_absorbing() -> None:
    """The terminal states themselves are made absorbing: the state space keeps its size."""
    model = compiled()
    assert model.n_states == 3 * 2 and [v.name for v in model.variables] == ["pos", "gave_up"]
    engine = Engine(model)
    s = np.array([[2, 0], [1, 1], [1, 0]], dtype=np.int64)  # done, abandoned, running
    quit_go = np.array([[1, 0]] * 3, dtype=np.int64)  # r1 quits, r2 goes
    assert engine.reward(s, quit_go).tolist() == [0.0, 0.0, -1.0]
    _, s_next, _ = engine.transition(
        np.repeat(s, 200, axis=0), np.repeat(quit_go, 200, axis=0), Sampler(np.random.default_rng(0))
    )
    assert (s_next[:200] == [2, 0]).all() and (s_next[200:400] == [1, 1]).all()
    assert (s_next[400:, 1] == 1).all()  # the running one is abandoned now


# ---- the simulator ------------------------------------------------------------------------------


def test_simulator_agrees_and_reports_where_episodes_ended() -> None:
    model = compiled()
    n = 20_000
    result = simulate(model, heuristic_policy(model), episodes=n, seed=3, trace=5)
    assert abs(result.mean - -2.4375) < 4 * result.std / math.sqrt(n)
    assert result.steps is not None and set(np.unique(result.steps).tolist()) <= {2, 3}
    assert float(result.steps.mean()) == pytest.approx(-result.mean, abs=TOL)  # one cost per step run
    sd = math.sqrt(n * Q2 * (1 - Q2))
    assert abs(result.terminated - n * Q2) < 4 * sd
    assert result.terminated == int((result.steps < 3).sum())
    for trace, steps in zip(result.traces, result.steps, strict=False):
        assert len(trace) == steps
        assert [row.get("over", False) for row in trace] == [False] * (len(trace) - 1) + [steps < 3]


def test_simulator_episodes_over_at_the_start() -> None:
    model = variant("init pos = 0;", "init pos ~ {0: 0.5, 2: 0.5};")
    result = simulate(model, heuristic_policy(model), episodes=4000, seed=1, trace=20)
    assert result.steps is not None
    assert np.array_equal(result.returns == 0, result.steps == 0)
    assert abs(float((result.steps == 0).mean()) - 0.5) < 4 * math.sqrt(0.25 / 4000)
    assert all(len(t) == s for t, s in zip(result.traces, result.steps[:20], strict=True))


def test_without_terminal_nothing_is_reported() -> None:
    model = variant(TERMINAL_LINES, "")
    result = simulate(model, heuristic_policy(model), episodes=100, seed=1)
    assert result.steps is None and result.terminated == 0
    assert "terminal_when" not in model.summary()


@pytest.mark.skipif(not jit.available(), reason="numba is not installed")
def test_kernel_agrees_with_numpy() -> None:
    model = compiled()
    engine = runtime_of(model).engine
    kernel = jit.build(engine)
    assert kernel is not None
    pick = np.random.default_rng(5)
    s = np.asfortranarray(np.stack([pick.integers(0, 3, 3000), pick.integers(0, 2, 3000)], axis=1))
    for step in range(6):
        a = pick.integers(0, 2, (3000, 2))
        ours, ref = np.random.default_rng([step, 9]), np.random.default_rng([step, 9])
        out = kernel.step(s, a, ours)
        assert out is not None
        _, s_ref, _ = engine.transition(s, a, Sampler(ref))
        assert np.array_equal(out[0], engine.reward(s, a))
        assert np.array_equal(out[1], s_ref)
        assert np.array_equal(out[2], engine.sample_observations(s_ref, a, ref))
        assert ours.bit_generator.state == ref.bit_generator.state
        s = out[1]
    policy = heuristic_policy(model)
    fast = simulate(model, policy, episodes=3000, seed=2, kernel=True)
    slow = simulate(model, policy, episodes=3000, seed=2, kernel=False)
    assert fast.steps is not None and slow.steps is not None
    assert np.array_equal(fast.returns, slow.returns) and np.array_equal(fast.steps, slow.steps)


# ---- the generated controllers --------------------------------------------------------------------


@pytest.fixture(scope="module")
def controllers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model = compiled()
    out = tmp_path_factory.mktemp("errand")
    generate(heuristic_policy(model), model, out, "python", command="macdec codegen (test)")
    return out


def test_generated_controllers_report_the_task_over(controllers: Path) -> None:
    model = compiled()
    n = 4000
    result = simulate_controllers(model, controllers, episodes=n, seed=7, trace=5)
    assert abs(result.mean - -2.4375) < 4 * result.std / math.sqrt(n)
    assert result.steps is not None and abs(result.terminated - n * Q2) < 4 * math.sqrt(n * Q2 * (1 - Q2))
    for trace, steps in zip(result.traces, result.steps, strict=False):
        assert len(trace) == steps and trace[-1].get("over", False) == (steps < 3)


class Robot:
    """A robot that stays at pos 0 and reports the task over after ``over_after`` steps (never
    with None)."""

    def __init__(self, module: Any, over_after: int | None) -> None:
        self.module, self.over_after = module, over_after
        self.actions: list[str] = []

    def observe(self) -> Any:
        return self.module.Observation.from_values(seen=0)

    def execute(self, action: str) -> None:
        self.actions.append(action)

    def task_over(self) -> bool:
        return self.over_after is not None and len(self.actions) >= self.over_after


def test_controller_task_over(controllers: Path) -> None:
    module = load_controller(controllers / "r1.py")
    assert module.TERMINAL == "pos == 2 or gave_up"
    c = module.Controller()
    assert c.start(module.Observation.from_values(seen=0)) == "go" and c.over is False
    c.task_over()
    assert c.over is True and c.option is None
    with pytest.raises(RuntimeError, match="the task is over"):
        c.option_terminated(module.Observation.from_values(seen=1))
    assert c.start(module.Observation.from_values(seen=0)) == "go" and c.over is False  # a new episode
    # run(): the robot's task_over() stops it; a robot without one runs to the horizon
    assert module.run(Robot(module, 1), rng=random.Random(0)) == ["go"]
    assert module.run(Robot(module, 2), rng=random.Random(0)) == ["go", "go"]
    assert module.run(Robot(module, None), rng=random.Random(0)) == ["go", "go", "go"]
    readme = (controllers / "README.md").read_text(encoding="utf-8")
    assert "task_over()" in readme and "`pos == 2 or gave_up`" in readme


def test_smach_controllers_compile_with_a_task_over_outcome(tmp_path: Path) -> None:
    model = compiled()
    for tables in (False, True):
        out = tmp_path / str(tables)
        generate(heuristic_policy(model), model, out, "smach", command="x", tables=tables)
        text = (out / "r1.py").read_text(encoding="utf-8")
        assert 'TASK_OVER = "task_over"' in text and "outcomes=[END, HORIZON_REACHED, TASK_OVER]" in text


def test_generated_code_is_ruff_clean(tmp_path: Path) -> None:
    import subprocess
    import sys

    model = compiled()
    for target in ("python", "smach"):
        for tables in (False, True):
            generate(heuristic_policy(model), model, tmp_path / f"{target}{tables}", target, "x", tables)
    for args in (["check", "--no-cache"], ["format", "--check", "--no-cache"]):
        done = subprocess.run(
            [sys.executable, "-m", "ruff", *args, str(tmp_path)], capture_output=True, text=True
        )
        assert done.returncode == 0, done.stdout + done.stderr


# ---- the language: parsing, formatting, the model file ---------------------------------------------


def test_format_roundtrip() -> None:
    text = "agents a;\n\nstate x : 0..3;\n\nterminal when x == 3 or (if x > 1 then true else false);\nterminal   when\n  x==0 ;\n"
    program = parse(text)
    decls = [d for d in program.items if isinstance(d, ast.TerminalDecl)]
    assert len(decls) == 2
    canonical = format_program(program)
    assert canonical.endswith(
        "\n\nterminal when x == 3 or (if x > 1 then true else false);\nterminal when x == 0;\n"
    )
    again = parse(canonical)
    assert structure(again) == structure(program) and format_program(again) == canonical
    assert format_program(parse(SOURCE)).count("terminal when ") == 2


def test_model_file_keeps_the_terminal_condition(tmp_path: Path) -> None:
    model = compiled()
    save_model(model, tmp_path / "m.json")
    back = load_model(tmp_path / "m.json")
    assert back.terminal_state == model.terminal_state and back.content_hash() == model.content_hash()
    assert model.summary()["terminal_when"] == "pos == 2 or gave_up"


def test_models_without_terminal_keep_their_file_and_hash(tmp_path: Path) -> None:
    model = variant(TERMINAL_LINES, "")
    save_model(model, tmp_path / "m.json")
    assert "terminal_state" not in json.loads((tmp_path / "m.json").read_text(encoding="utf-8"))
    copy = model.model_copy(update={"terminal_state": compiled().terminal_state})
    assert copy.content_hash() != model.content_hash()


def test_a_model_file_whose_terminal_reads_actions_is_refused(tmp_path: Path) -> None:
    model = compiled()
    assert model.terminal_state is not None
    data = json.loads(json.dumps(model.model_dump(mode="json")))
    data["terminal_state"]["cond"] = ["a", 0, [1]]
    (tmp_path / "bad.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(MacdecError, match="terminal: the condition may read only the state"):
        load_model(tmp_path / "bad.json")


def test_cli_reports_the_task_over(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from macdec_dsl.cli import app

    runner = CliRunner()
    done = runner.invoke(app, ["simulate", str(ERRAND), "heuristic", "-n", "2000", "--json"])
    assert done.exit_code == 0, done.output
    data = json.loads(done.output)
    assert data["mean_steps"] == pytest.approx(-data["mean"], abs=TOL)
    assert abs(data["terminated"] - 2000 * Q2) < 4 * math.sqrt(2000 * Q2 * (1 - Q2))
    done = runner.invoke(app, ["simulate", str(ERRAND), "heuristic", "-n", "10", "--seed", "1"])
    assert "task over (terminal when pos == 2 or gave_up): " in done.output
    done = runner.invoke(app, ["compile", str(ERRAND), "-o", str(tmp_path / "m.json"), "--json"])
    assert json.loads(done.output)["terminal_when"] == "pos == 2 or gave_up"
