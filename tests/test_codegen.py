"""Controller codegen: golden files, equivalence with the policy, the value of the generated code
in the simulator, SMACH flavour, hostile names, atomic writes, and the pictures.

Golden files live in ``tests/golden/<case>/``; ``MACDEC_UPDATE_GOLDEN=1 pytest tests/test_codegen.py``
rewrites them (review the diff before committing).
"""

from __future__ import annotations

import ast
import functools
import math
import os
import random
import shutil
import sys
import types
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macdec_dsl import generate as gen
from macdec_dsl.check import run_checks
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.generate import Namespace, docstring, generate, ident, lit, render_files
from macdec_dsl.load import load_file, load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel
from macdec_dsl.planners.odp import solve_odp
from macdec_dsl.planners.ombdp import solve_ombdp
from macdec_dsl.policy import Policy, heuristic_policy
from macdec_dsl.render import policy_dot, render_policy
from macdec_dsl.run_controllers import load_controller, simulate_controllers
from macdec_dsl.simulate import simulate
from macdec_dsl.timeline import option_runs, render_timeline

DOMAINS = Path(__file__).resolve().parent.parent / "domains"
GOLDEN = Path(__file__).resolve().parent / "golden"
UPDATE = os.environ.get("MACDEC_UPDATE_GOLDEN", "") not in ("", "0")
Z99 = 2.5758293035489004


# ============================================================================ fixtures
@functools.cache
def model_of(domain: str) -> CompiledModel:
    return compile_program(load_file(DOMAINS / f"{domain}.mdp"))


@functools.cache
def policy_of(case: str) -> Policy:
    domain, _, planner = case.partition(":")
    model = model_of(domain)
    if planner == "odp3":
        return solve_odp(model, horizon=3).policy
    if planner == "ombdp":
        return solve_ombdp(model).policy
    return heuristic_policy(model)


def command_for(domain: str) -> str:
    return f"macdec codegen build/{domain}.policy.json --model build/{domain}.model.json -o controllers"


# golden case folder -> (domain, policy case, target)
GOLDEN_CASES = {
    "dectiger": ("dectiger", "dectiger", "python"),
    "dectiger-odp-h3": ("dectiger", "dectiger:odp3", "python"),
    "dectiger-odp-h3-smach": ("dectiger", "dectiger:odp3", "smach"),
    "broadcast": ("broadcast", "broadcast", "python"),
    "meeting_grid": ("meeting_grid", "meeting_grid", "python"),
    "recycling": ("recycling", "recycling", "python"),
    "warehouse_nocomm": ("warehouse_nocomm", "warehouse_nocomm", "python"),
    "warehouse_nocomm2": ("warehouse_nocomm2", "warehouse_nocomm2", "python"),
    "warehouse_localcomm": ("warehouse_localcomm", "warehouse_localcomm", "python"),
    "warehouse_signal": ("warehouse_signal", "warehouse_signal", "python"),
}
POLICY_CASES = [
    "dectiger",
    "dectiger:odp3",
    "broadcast",
    "broadcast:ombdp",
    "meeting_grid",
    "recycling",
    "warehouse_nocomm",
    "warehouse_localcomm",
    "warehouse_signal",
]


@functools.cache
def files_of(case: str, target: str) -> dict[str, str]:
    domain = case.partition(":")[0]
    return render_files(policy_of(case), model_of(domain), target, command_for(domain))


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str, str], Path]:
    """The generated controllers of a policy case, written to a temporary folder (cached)."""
    cache: dict[tuple[str, str], Path] = {}

    def get(case: str, target: str = "python") -> Path:
        if (case, target) not in cache:
            out = tmp_path_factory.mktemp(case.replace(":", "-") + "-" + target)
            domain = case.partition(":")[0]
            generate(policy_of(case), model_of(domain), out, target, command_for(domain))
            cache[(case, target)] = out
        return cache[(case, target)]

    return get


# ============================================================================ golden files
def test_every_bundled_domain_has_a_golden_case() -> None:
    bundled = {p.stem for p in DOMAINS.glob("*.mdp")}
    assert bundled <= {domain for domain, _, _ in GOLDEN_CASES.values()}


@pytest.mark.parametrize("folder", sorted(GOLDEN_CASES))
def test_golden(folder: str) -> None:
    _, case, target = GOLDEN_CASES[folder]
    files = files_of(case, target)
    where = GOLDEN / folder
    if UPDATE:
        where.mkdir(parents=True, exist_ok=True)
        for stale in where.iterdir():
            if stale.name not in files:
                stale.unlink()
        for name, text in files.items():
            (where / name).write_text(text, encoding="utf-8", newline="\n")
    assert where.is_dir(), f"no golden files for {folder}: run with MACDEC_UPDATE_GOLDEN=1"
    assert sorted(p.name for p in where.iterdir()) == sorted(files)
    for name, text in files.items():
        expected = (where / name).read_text(encoding="utf-8")
        assert text == expected, (
            f"{folder}/{name} differs from the golden file (MACDEC_UPDATE_GOLDEN=1 rewrites it)"
        )


def test_golden_files_are_ruff_clean() -> None:
    """The generator lays code out as ``ruff format`` does, and the rules pass ``ruff check``
    (ruff is a test dependency: this always runs)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    for args in (["check", "--no-cache"], ["format", "--check", "--no-cache"]):
        command = [sys.executable, "-m", "ruff", *args, str(GOLDEN)]
        done = subprocess.run(command, cwd=root, capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr


def test_output_is_byte_identical_and_written_as_rendered(tmp_path: Path) -> None:
    model, policy = model_of("dectiger"), policy_of("dectiger:odp3")
    a = generate(policy, model, tmp_path / "a", command="x")
    b = generate(policy, model, tmp_path / "b", command="x")
    assert [p.name for p in a] == ["a1.py", "a2.py", "README.md"]
    files = render_files(policy, model, "python", "x")
    for pa, pb in zip(a, b, strict=True):
        assert pa.read_bytes() == pb.read_bytes() == files[pa.name].encode()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [
        "README.md",
        "a1.py",
        "a2.py",
    ]  # no temp left


def test_header_docstring_names_everything() -> None:
    source = files_of("dectiger:odp3", "python")["a1.py"]
    doc = ast.get_docstring(ast.parse(source))
    assert doc is not None
    for needle in (
        "domain:      dectiger",
        "agent:       a1",
        "planner:     o-dp (horizon=3, prune=True, tree_limit=200000)\n",
        "value:       5.190812",
        "horizon:     3",
        "model hash:  " + model_of("dectiger").content_hash(),
        "regenerate:  " + command_for("dectiger"),
    ):
        assert needle in doc
    tree = ast.parse(source)
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert imported <= {"__future__", "dataclasses", "enum", "random", "collections.abc", "typing"}


def test_planner_line_has_settings_but_no_timings() -> None:
    planner = {
        "name": "o-mbdp",
        "horizon": 14,
        "algorithm": "o-mbdp",
        "seed": 0,
        "time_limit": None,
        "time_limited": False,
        "stage_effort": {"points": 2, "samples": 100},
        "evaluation": {"mode": "exact", "reason": "fits"},
        "seconds": 12.5,
        "stats": {"seconds": 12.1, "trees_per_level": [[3, 7]]},
        "planner_value": {"kind": "exact", "value": 1.0},
        "tries": 2,
        "try_seeds": [0, 1],
        "try_values": [1.0, 0.5],
        "try_chosen": 1,
    }
    assert (
        gen.planner_text(planner)
        == "o-mbdp (horizon=14, seed=0, stage_effort=(points=2, samples=100), tries=2)"
    )
    assert gen.planner_text({"name": "heuristic"}) == "heuristic"
    assert gen.planner_text({}) == "unknown"
    fallback = {"name": "o-dp", "algorithm": "o-mbdp", "fallback": "o-dp", "time_limited": True}
    assert gen.planner_text(fallback) == "o-dp (algorithm=o-mbdp, time_limited=True)"


# the targets for the paper's domains (lines per robot module)
GOLDEN_MAX_LINES = {"warehouse_signal": 1500, "warehouse_nocomm": 800, "dectiger": 380}


@pytest.mark.parametrize("folder", sorted(GOLDEN_MAX_LINES))
def test_golden_modules_are_compact(folder: str) -> None:
    for path in sorted((GOLDEN / folder).glob("*.py")):
        lines = path.read_text(encoding="utf-8").count("\n")
        assert lines <= GOLDEN_MAX_LINES[folder], (path.name, lines)


def test_docs_excerpt_is_the_golden_controller() -> None:
    """docs/controllers.md quotes tests/golden/warehouse_signal/r1.py: every python block of it
    is a piece of that file, as it is now."""
    doc = (Path(__file__).resolve().parent.parent / "docs" / "controllers.md").read_text(encoding="utf-8")
    golden = (GOLDEN / "warehouse_signal" / "r1.py").read_text(encoding="utf-8")
    blocks = [b.split("```", 1)[0] for b in doc.split("```python\n")[1:]]
    assert len(blocks) >= 4
    for block in blocks:
        assert block in golden, block[:200]
    assert f"| `warehouse_signal` (1,944 observations) | 59,535 | {golden.count(chr(10))} |" in doc


# ============================================================================ rules
def _random_table(rng: random.Random) -> tuple[list[int], list[int], list[bool] | None]:
    dims = [rng.choice([1, 2, 2, 3, 4]) for _ in range(rng.randrange(0, 5))]
    n = math.prod(dims)
    if rng.random() < 0.5:  # a structured table: a function of a few variables, as in a policy
        depends = [k for k in range(len(dims)) if rng.random() < 0.5]
        values = {}
        codes = []
        for index in range(n):
            rest, key = index, []
            for k in reversed(range(len(dims))):
                rest, v = divmod(rest, dims[k])
                if k in depends:
                    key.append(v)
            codes.append(values.setdefault(tuple(key), rng.randrange(4)))
    else:
        codes = [rng.randrange(rng.choice([1, 2, 5])) for _ in range(n)]
    care = None
    if rng.random() < 0.4:
        care = [rng.random() < 0.6 for _ in range(n)]
        care[rng.randrange(n)] = True
    return codes, dims, care


def test_decision_rules_are_exact_small_and_deterministic() -> None:
    from macdec_dsl.rules import DONT_CARE, decision_rules, evaluate, support

    rng = random.Random(19)
    for _ in range(200):
        codes, dims, care = _random_table(rng)
        rules = decision_rules(codes, dims, care)
        got = evaluate(rules, dims)
        for index, code in enumerate(codes):
            if care is None or care[index]:
                assert got[index] == code
        assert rules == decision_rules(list(codes), list(dims), None if care is None else list(care))
        masked = [c if care is None or care[k] else DONT_CARE for k, c in enumerate(codes)]
        assert set(rules.support) == {c.var for r in rules.rules for c in r.conditions} or not rules.rules
        assert rules.support == support(np.array(masked), dims)
        for rule in rules.rules:
            assert [c.var for c in rule.conditions] == sorted({c.var for c in rule.conditions})
            for c in rule.conditions:
                assert 0 < len(c.values) < dims[c.var]
    # a constant: no rule at all; one variable that matters: one rule
    assert decision_rules([3, 3, 3, 3], [2, 2]).rules == ()
    one = decision_rules([0, 1, 0, 1], [2, 2])
    assert one.support == (1,) and len(one.rules) == 1
    # where nothing matters but one observation, the rules read nothing
    assert decision_rules([0, 1, 2, 3], [2, 2], [False, True, False, False]).support == ()
    with pytest.raises(ValueError, match="no observation"):
        decision_rules([0, 1], [2], [False, False])


def _golden_module(folder: str, model: CompiledModel, agent_index: int) -> types.ModuleType:
    return load_controller(GOLDEN / folder / f"{gen.module_names(model)[agent_index]}.py")


def _check_against_policy(module: types.ModuleType, model: CompiledModel, policy: Policy) -> int:
    """Every (state, observation) of every agent: the module's rules pick what the policy does
    (and raise where it has no branch); every option function is the model's table. Returns the
    number of pairs compared."""
    compared = 0
    agent_index = [a.name for a in model.agents].index(module.AGENT)
    agent, ap = model.agents[agent_index], policy.agents[agent_index]
    observations = [module.Observation.from_index(o) for o in range(agent.n_obs)]
    states = {s.value: s for s in module.State}
    assert sorted(states) == gen.reachable_nodes(ap)
    for o, obs in enumerate(observations):
        if o in ap.start:
            assert module.first_state(obs) is states[ap.start[o]]
        else:
            with pytest.raises(ValueError, match="no first option"):
                module.first_state(obs)
        compared += 1
    for k, state in states.items():
        node = ap.nodes[k]
        assert module.OPTION_OF[state] == node.option
        rules = module.TRANSITIONS[state]
        assert (rules is None) == (not node.next)
        if rules is None:
            continue
        for o, obs in enumerate(observations):
            if o in node.next:
                assert rules(obs) is states[node.next[o]], (k, o)
            else:
                with pytest.raises(ValueError, match="cannot terminate"):
                    rules(obs)
            compared += 1
    for option in agent.options:
        spec = module.OPTIONS[option.name]
        for o, obs in enumerate(observations):
            assert spec.applicable(obs) == option.init[o]
            assert spec.stop_probability(obs) == option.stop[o]
            if option.action[o] >= 0:
                assert spec.action(obs) == agent.actions[option.action[o]]
            else:
                with pytest.raises(ValueError, match="no action"):
                    spec.action(obs)
    return compared


@pytest.mark.parametrize("folder", sorted(GOLDEN_CASES))
def test_golden_rules_are_the_policy_on_every_observation(folder: str) -> None:
    """The checked-in compact controllers, exhaustively: every state and every observation."""
    domain, case, _ = GOLDEN_CASES[folder]
    model, policy = model_of(domain), policy_of(case)
    for agent_index, agent in enumerate(model.agents):
        module = _golden_module(folder, model, agent_index)
        pairs = _check_against_policy(module, model, policy)
        assert pairs == agent.n_obs * (
            1
            + sum(
                1
                for k in gen.reachable_nodes(policy.agents[agent_index])
                if policy.agents[agent_index].nodes[k].next
            )
        )


@pytest.mark.parametrize("case", ["dectiger:odp3", "meeting_grid", "warehouse_nocomm"])
def test_rules_and_full_tables_agree(case: str, tmp_path: Path) -> None:
    """--tables prints START / TRANSITIONS in full; the compact module agrees with them on every
    (state, observation)."""
    domain = case.partition(":")[0]
    model, policy = model_of(domain), policy_of(case)
    generate(policy, model, tmp_path / "tables", command="x", tables=True)
    generate(policy, model, tmp_path / "rules", command="x")
    for module_name in gen.module_names(model):
        full = load_controller(tmp_path / "tables" / f"{module_name}.py")
        compact = load_controller(tmp_path / "rules" / f"{module_name}.py")
        assert isinstance(full.TRANSITIONS[next(iter(full.State))], dict)
        _check_against_policy(full_as_rules(full), model, policy)
        agent = model.agents[[a.name for a in model.agents].index(compact.AGENT)]
        for o in range(agent.n_obs):
            obs_full, obs_compact = full.Observation.from_index(o), compact.Observation.from_index(o)
            start = full.START.get(obs_full)
            if start is None:
                with pytest.raises(ValueError):
                    compact.first_state(obs_compact)
            else:
                assert compact.first_state(obs_compact).name == start.name
            for state in full.State:
                table, rules = full.TRANSITIONS[state], compact.TRANSITIONS[compact.State[state.name]]
                if not table:
                    assert rules is None
                elif obs_full in table:
                    assert rules(obs_compact).name == table[obs_full].name
                else:
                    with pytest.raises(ValueError, match="cannot terminate"):
                        rules(obs_compact)


def full_as_rules(module: types.ModuleType) -> types.ModuleType:
    """A --tables module seen through the compact interface (first_state, TRANSITIONS as rules)."""
    view = types.ModuleType(module.__name__ + "_rules")
    view.__dict__.update(module.__dict__)

    def first_state(obs: Any) -> Any:
        if obs not in module.START:
            raise ValueError(f"no first option for the initial observation ({obs})")
        return module.START[obs]

    def rules_of(table: dict[Any, Any]) -> Callable[[Any], Any] | None:
        if not table:
            return None

        def rules(obs: Any) -> Any:
            if obs not in table:
                raise ValueError("cannot terminate")
            return table[obs]

        return rules

    view.first_state = first_state
    view.TRANSITIONS = {state: rules_of(table) for state, table in module.TRANSITIONS.items()}
    return view


# ============================================================================ equivalence
@pytest.mark.parametrize("case", POLICY_CASES)
def test_controller_picks_the_policy_options(case: str, written: Callable[[str, str], Path]) -> None:
    """Random observation sequences: the generated Controller follows the Policy object."""
    domain = case.partition(":")[0]
    model, policy = model_of(domain), policy_of(case)
    folder = written(case, "python")
    rng = random.Random(7)
    for agent_index, (agent, ap) in enumerate(zip(model.agents, policy.agents, strict=True)):
        module = load_controller(folder / f"{gen.module_names(model)[agent_index]}.py")
        assert module.AGENT == agent.name
        for _ in range(60):
            controller = module.Controller()
            o = rng.choice(sorted(ap.start))
            node = ap.start[o]
            assert controller.start(module.Observation.from_index(o)) == ap.nodes[node].option
            for _ in range(25):
                branches = ap.nodes[node].next
                if not branches:
                    assert (
                        controller.option_terminated(
                            module.Observation.from_index(rng.randrange(agent.n_obs))
                        )
                        is None
                    )
                    assert controller.option is None
                    break
                o = rng.choice(sorted(branches))
                node = branches[o]
                assert controller.option_terminated(module.Observation.from_index(o)) == ap.nodes[node].option
                assert controller.option == ap.nodes[node].option


@pytest.mark.parametrize("case", ["dectiger", "meeting_grid", "warehouse_nocomm"])
def test_option_functions_are_the_model_tables(case: str, written: Callable[[str, str], Path]) -> None:
    model = model_of(case)
    folder = written(case, "python")
    for agent_index, agent in enumerate(model.agents):
        module = load_controller(folder / f"{gen.module_names(model)[agent_index]}.py")
        for option in agent.options:
            spec = module.OPTIONS[option.name]
            assert spec.primitive == option.primitive
            for o in range(agent.n_obs):
                obs = module.Observation.from_index(o)
                assert obs.index == o
                assert spec.applicable(obs) == option.init[o]
                assert spec.stop_probability(obs) == option.stop[o]
                if option.action[o] >= 0:
                    assert spec.action(obs) == agent.actions[option.action[o]]
                else:
                    with pytest.raises(ValueError, match="no action"):
                        spec.action(obs)


def test_observation_type(written: Callable[[str, str], Path]) -> None:
    folder = written("meeting_grid", "python")
    module = load_controller(folder / "r1.py")
    obs = module.Observation.from_values(my_row=2, my_col="1", together=True)
    assert obs == module.Observation(
        my_row=module.MyRow.v2, my_col=module.MyCol.v1, together=module.Together.true
    )
    assert str(obs) == "my_row=2, my_col=1, together=true"
    assert module.Observation.from_index(obs.index) == obs
    with pytest.raises(ValueError, match="not a value"):
        module.Observation.from_values(my_row=3, my_col=0, together=False)
    with pytest.raises(TypeError, match="from_values"):
        module.Observation(my_row="2", my_col=module.MyCol.v1, together=module.Together.true)
    with pytest.raises(AttributeError):
        obs.my_row = module.MyRow.v0
    controller = module.Controller()
    with pytest.raises(RuntimeError, match="start"):
        controller.option_terminated(obs)
    with pytest.raises(ValueError, match="no first option"):
        controller.start(module.Observation.from_values(my_row=1, my_col=1, together=False))


# ============================================================================ run(robot)
class ScriptedRobot:
    """A one-agent world: observations come from a script; actions are recorded."""

    def __init__(self, module: types.ModuleType, script: list[int]) -> None:
        self.module, self.script, self.actions = module, list(script), []  # type: list[str]
        self.now = self.script.pop(0)

    def observe(self) -> Any:
        return self.module.Observation.from_index(self.now)

    def execute(self, action: str) -> None:
        self.actions.append(action)
        self.now = self.script.pop(0)


class OwnOptionsRobot(ScriptedRobot):
    def __init__(self, module: types.ModuleType, script: list[int], steps: int) -> None:
        super().__init__(module, script)
        self.steps, self.ran = steps, []  # type: int, list[tuple[str, int]]

    def run_option(self, name: str, max_steps: int) -> int:
        self.ran.append((name, max_steps))
        taken = min(self.steps, max_steps)
        for _ in range(taken):
            self.execute("own:" + name)
        return taken


def test_run_follows_the_policy_and_honours_the_horizon(written: Callable[[str, str], Path]) -> None:
    policy = policy_of("dectiger:odp3")
    module = load_controller(written("dectiger:odp3", "python") / "a1.py")
    ap = policy.agents[0]
    rng = random.Random(3)
    for _ in range(20):
        script = [0] + [rng.randrange(2) for _ in range(10)]
        robot = ScriptedRobot(module, script)
        started = module.run(robot, rng=random.Random(0))
        node, expected = ap.start[script[0]], []
        for t in range(policy.horizon):
            expected.append(ap.nodes[node].option)
            if t + 1 < policy.horizon:
                node = ap.nodes[node].next[script[t + 1]]
        assert started == expected
        assert robot.actions == expected  # primitive options: one step each, action = option name
    # a longer horizon than the tree: the policy ends, run() stops early
    robot = ScriptedRobot(module, [0] * 20)
    assert len(module.run(robot, horizon=10)) == 3
    # the robot's own option controllers: the horizon cuts the last option off
    grid = load_controller(written("meeting_grid", "python") / "r2.py")
    first = grid.Observation.from_values(my_row=2, my_col=2, together=False).index
    corner = grid.Observation.from_values(my_row=0, my_col=0, together=False).index
    robot = OwnOptionsRobot(grid, [first] + [corner] * 40, steps=5)
    started = grid.run(robot, horizon=12)
    assert robot.ran == [("go_to(top, left)", 12), ("wait", 7), ("wait", 2)]
    assert started == ["go_to(top, left)", "wait", "wait"]
    assert len(robot.actions) == 12
    # an option the robot ends where the model says it cannot: a clear error, not a silent guess
    robot = OwnOptionsRobot(grid, [first] * 40, steps=5)
    with pytest.raises(ValueError, match="cannot terminate under observation"):
        grid.run(robot)


def test_model_options_run_step_by_step(written: Callable[[str, str], Path]) -> None:
    """Without run_option, the option's own policy drives the robot until its stop probability fires."""
    grid = load_controller(written("meeting_grid", "python") / "r2.py")

    class GridRobot:
        def __init__(self) -> None:
            self.row, self.col, self.actions = 2, 2, []  # type: int, int, list[str]

        def observe(self) -> Any:
            together = self.row == 0 and self.col == 0
            return grid.Observation.from_values(my_row=self.row, my_col=self.col, together=together)

        def execute(self, action: str) -> None:
            self.actions.append(action)
            self.row -= action == "north"
            self.col -= action == "west"

    robot = GridRobot()
    started = grid.run(robot, horizon=12, rng=random.Random(1))
    assert robot.actions[:4] == ["north", "north", "west", "west"]
    assert started[:2] == ["go_to(top, left)", "wait"]
    assert len(robot.actions) == 12


# ============================================================================ value tied to the code
def _within(estimate: float, half_width: float, exact: float) -> bool:
    return abs(estimate - exact) <= half_width


@pytest.mark.slow
@pytest.mark.parametrize(
    ("case", "episodes"), [("dectiger:odp3", 20_000), ("broadcast:ombdp", 20_000), ("meeting_grid", 20_000)]
)
def test_generated_code_has_the_planned_value(
    case: str, episodes: int, written: Callable[[str, str], Path]
) -> None:
    domain = case.partition(":")[0]
    model, policy = model_of(domain), policy_of(case)
    exact = evaluate_exact(model, policy).value
    result = simulate_controllers(model, written(case, "python"), episodes=episodes, seed=11)
    half = Z99 * result.std / math.sqrt(result.episodes)
    assert _within(result.mean, half, exact), (result.mean, half, exact)
    if case == "dectiger:odp3":
        assert exact == pytest.approx(5.190812, abs=1e-6)


@pytest.mark.slow
def test_generated_warehouse_matches_the_policy_monte_carlo(written: Callable[[str, str], Path]) -> None:
    model, policy = model_of("warehouse_nocomm"), policy_of("warehouse_nocomm")
    code = simulate_controllers(model, written("warehouse_nocomm", "python"), episodes=1500, seed=5)
    planned = simulate(model, policy, episodes=6000, seed=6)
    half = Z99 * math.hypot(code.std / math.sqrt(code.episodes), planned.std / math.sqrt(planned.episodes))
    assert _within(code.mean, half, planned.mean), (code.mean, planned.mean, half)


WAREHOUSE_PLANNED = (
    Path(__file__).resolve().parent / "fixtures" / "policies" / "warehouse_nocomm.h14.policy.json"
)


def test_generated_warehouse_runs_the_planned_policy(tmp_path: Path) -> None:
    """The controllers generated from an O-MBDP warehouse policy earn that policy's Monte Carlo
    value (the policy is stored: planning it takes minutes; see make_warehouse_policy.py)."""
    from macdec_dsl.policy import load_policy

    model = model_of("warehouse_nocomm")
    policy = load_policy(WAREHOUSE_PLANNED, model)
    assert policy.planner["name"] == "o-mbdp" and policy.horizon == 14
    out = tmp_path / "controllers"
    generate(policy, model, out, target="python", command="macdec codegen (test)")
    code = simulate_controllers(model, out, episodes=1500, seed=5, horizon=policy.horizon)
    planned = simulate(model, policy, episodes=6000, seed=6, horizon=policy.horizon)
    assert planned.std > 0  # the policy does something stochastic within 14 steps
    half = Z99 * math.hypot(code.std / math.sqrt(code.episodes), planned.std / math.sqrt(planned.episodes))
    assert _within(code.mean, half, planned.mean), (code.mean, planned.mean, half)


def test_simulate_refuses_foreign_or_missing_controllers(
    tmp_path: Path, written: Callable[[str, str], Path]
) -> None:
    with pytest.raises(MacdecError, match="different model"):
        simulate_controllers(
            model_of("dectiger").model_copy(update={"horizon": 4}), written("dectiger", "python"), episodes=10
        )
    with pytest.raises(MacdecError, match="no generated controller"):
        simulate_controllers(model_of("broadcast"), written("dectiger", "python"), episodes=10)
    (tmp_path / "a1.py").write_text((written("dectiger", "python") / "a1.py").read_text())
    with pytest.raises(MacdecError, match="no generated controller"):
        simulate_controllers(model_of("dectiger"), tmp_path, episodes=10)
    with pytest.raises(MacdecError, match="no Controller"):
        simulate_controllers(model_of("dectiger"), written("dectiger:odp3", "smach"), episodes=10)


# ============================================================================ SMACH
class FakeSmach(types.ModuleType):
    """Enough of smach to build and run a StateMachine, checking it the way SMACH would."""

    def __init__(self) -> None:
        super().__init__("smach")
        fake = self
        fake.runs: list[list[tuple[str, str | None]]] = []

        class State:
            def __init__(self, outcomes: list[str], input_keys: Any = (), output_keys: Any = ()) -> None:
                self._outcomes = list(outcomes)

            def get_registered_outcomes(self) -> list[str]:
                return self._outcomes

        class StateMachine(State):
            _open: list[Any] = []

            def __init__(self, outcomes: list[str]) -> None:
                super().__init__(outcomes)
                self.states: dict[str, Any] = {}
                self.transitions: dict[str, dict[str, str]] = {}
                self.initial: str | None = None

            def __enter__(self) -> Any:
                StateMachine._open.append(self)
                return self

            def __exit__(self, *exc: object) -> None:
                StateMachine._open.pop()

            @staticmethod
            def add(label: str, state: Any, transitions: dict[str, str] | None = None) -> None:
                machine = StateMachine._open[-1]
                assert label not in machine.states, f"duplicate state {label}"
                machine.states[label] = state
                machine.transitions[label] = dict(transitions or {})
                machine.initial = machine.initial or label

            def check_consistency(self) -> None:
                for label, state in self.states.items():
                    assert set(state.get_registered_outcomes()) == set(self.transitions[label]), label
                    for target in self.transitions[label].values():
                        assert target in self.states or target in self._outcomes, (label, target)

            def execute(self, userdata: Any = None) -> str:
                self.check_consistency()
                label, path = self.initial, []
                while True:
                    assert label is not None
                    state = self.states[label]
                    outcome = state.execute(None)
                    assert outcome in state.get_registered_outcomes()
                    path.append((label, getattr(state, "option", None)))
                    target = self.transitions[label][outcome]
                    if target in self._outcomes:
                        fake.runs.append(path)
                        return target
                    label = target

        self.State = State
        self.StateMachine = StateMachine


@pytest.fixture
def fake_smach(monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeSmach]:
    fake = FakeSmach()
    monkeypatch.setitem(sys.modules, "smach", fake)
    yield fake


def test_smach_module_compiles_and_loads_without_smach(written: Callable[[str, str], Path]) -> None:
    source = (written("dectiger:odp3", "smach") / "a1.py").read_text()
    compile(source, "a1.py", "exec")
    sys.modules.pop("smach", None)
    module = load_controller(written("dectiger:odp3", "smach") / "a1.py")
    assert "smach" not in sys.modules
    assert callable(module.build_state_machine)


def test_smach_machine_builds_and_runs_the_policy(
    fake_smach: FakeSmach, written: Callable[[str, str], Path]
) -> None:
    policy = policy_of("dectiger:odp3")
    ap = policy.agents[0]
    module = load_controller(written("dectiger:odp3", "smach") / "a1.py")
    for script in ([0, 0, 0, 0], [0, 0, 1, 1], [0, 1, 1, 0], [0, 1, 0, 1]):
        robot = ScriptedRobot(module, script + [0] * 5)
        assert module.run(robot, rng=random.Random(0)) == "horizon"
        path = fake_smach.runs[-1]
        assert path[0] == ("START", None)
        node, expected = ap.start[script[0]], []
        for t in range(3):
            expected.append(ap.nodes[node].option)
            if t < 2:
                node = ap.nodes[node].next[script[t + 1]]
        assert [option for _, option in path[1:]] == expected
        assert robot.actions == expected
    # a horizon past the tree's depth: the leaf's outcome leads to "end"
    robot = ScriptedRobot(module, [0] * 10)
    assert module.run(robot, horizon=5) == "end"


def test_smach_validation_catches_broken_machines() -> None:
    model, policy = model_of("dectiger"), policy_of("dectiger:odp3")
    spec = gen.build_spec(policy, model, 0, "smach", "x", "a1")
    gen.validate_spec(spec)
    broken = dict(spec, states=[dict(s) for s in spec["states"]])
    broken["states"][0] = dict(
        broken["states"][0],
        branches=[dict(b, target_label=lit("nowhere")) for b in broken["states"][0]["branches"]],
    )
    with pytest.raises(MacdecError, match="unknown state"):
        gen.validate_spec(broken)
    orphan = dict(spec, states=[*spec["states"], dict(spec["states"][-1], label=lit("orphan"))])
    with pytest.raises(MacdecError, match="cannot be reached"):
        gen.validate_spec(orphan)
    twice = dict(spec, states=[*spec["states"], spec["states"][-1]])
    with pytest.raises(MacdecError, match="not unique"):
        gen.validate_spec(twice)


# ============================================================================ safety
EVIL = '"\'\'\'"""\\\n__import__("os").system("echo PWNED")#\u202e\x00 ) : ;'

HOSTILE_MDP = '''\
// A hostile domain: "quotes", 'single', """triple""", \\backslash, __import__('os').system('echo pwned')
// */ #!/bin/sh -- ${HOME} `rm -rf /` {{ spec }} {% raw %}

domain __import__;
horizon 3;
discount 1.0;

agents class, def;

type Side = {None, True, lambda, __class__};
state tiger : Side;
init tiger ~ uniform;

action listen;
action open(door in Side);  // __import__("os").system("x")

rule reset {
  when exists(a in agents: does(a, open(_))) -> tiger := uniform;
}

observe import : Side {
  initially -> None;
  when forall(a in agents: does(a, listen)) -> tiger;
  else -> uniform;
}

reward table: if forall(a in agents: does(a, open(None))) and tiger != None then 10 else -1;

option return {
  policy -> listen;
  stop when import == None with 0.5;
  stop when import != None;
}

option yield {
  policy -> open(None);
  stop when import == import;
}

heuristic {
  when import == True -> yield;
  else -> return;
}
'''


@functools.cache
def hostile_models() -> tuple[CompiledModel, CompiledModel]:
    loaded = load_text(HOSTILE_MDP, "hostile.mdp")
    assert [d.message for d in run_checks(loaded)] == []
    parsed = compile_program(loaded)
    evil = parsed.model_copy(deep=True)
    evil.name = "dom" + EVIL
    evil.agents[0].name = "class" + EVIL
    evil.agents[1].name = "CLASS" + EVIL  # differs only in case: the file names must not clash
    for agent in evil.agents:
        agent.observations[0].name = "import" + EVIL
        agent.observations[0].values = [v + EVIL for v in agent.observations[0].values[:-1]] + ["__class__"]
        agent.options[0].name = "return" + EVIL
        agent.options[1].name = "yield\n" + EVIL
        agent.actions = [a + EVIL for a in agent.actions]
    return parsed, evil


@pytest.mark.parametrize("which", [0, 1], ids=["keywords", "quotes-newlines-import"])
def test_hostile_names_compile_and_behave(which: int, tmp_path: Path, fake_smach: FakeSmach) -> None:
    model = hostile_models()[which]
    policy = heuristic_policy(model)
    paths = generate(policy, model, tmp_path / "python", command="macdec codegen " + EVIL)
    names = [p.name for p in paths]
    assert len({n.casefold() for n in names}) == len(names)
    for path in paths[:-1]:
        source = path.read_text(encoding="utf-8")
        tree = ast.parse(source)
        doc = ast.get_docstring(tree)
        assert doc is not None and "__import__" in doc  # as text, quoted
        # nothing from the domain became code: the only calls are to names the template defines
        called = {
            n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
        }
        assert "__import__" not in called and "system" not in called
        assert not any(isinstance(n, ast.Attribute) and n.attr == "system" for n in ast.walk(tree))
    module = load_controller(paths[0])
    assert module.AGENT == model.agents[0].name and module.DOMAIN == model.name
    assert set(module.OPTIONS) == {o.name for o in model.agents[0].options}
    exact = evaluate_exact(model, policy).value
    result = simulate_controllers(model, tmp_path / "python", episodes=8000, seed=2)
    assert _within(result.mean, Z99 * result.std / math.sqrt(result.episodes), exact)
    assert (tmp_path / "python" / "README.md").read_text(encoding="utf-8").count("\n") > 10
    # the smach flavour and the pictures survive the same names
    smach_paths = generate(policy, model, tmp_path / "smach", target="smach")
    smach_module = load_controller(smach_paths[0])
    robot = ScriptedRobot(smach_module, [0] * 10)
    assert smach_module.run(robot) == "horizon"
    dot = render_policy(policy, model, tmp_path / "p.dot").read_text(encoding="utf-8")
    assert "digraph" in dot
    ET.parse(render_policy(policy, model, tmp_path / "p.svg"))
    trace = simulate_controllers(model, tmp_path / "python", episodes=1, seed=0, trace=1).traces[0]
    ET.parse(render_timeline(model, trace, tmp_path / "t.svg"))


def test_identifiers() -> None:
    assert ident("go_to(top, left)") == "go_to_top_left"
    assert ident("0") == "x0" and ident("0", "v") == "v0" and ident("-1", "v") == "minus_1"
    assert ident("__import__('os')") == "import_os"
    assert ident("") == "x" and ident("  ") == "x"
    ns = Namespace({"Observation"})
    assert ns.alloc("class") == "class_2"
    assert ns.alloc("Observation") == "Observation_2"
    assert ns.alloc("list") == "list_2"  # a builtin
    assert ns.alloc("a", ("_x", "_y")) == "a"
    assert ns.alloc("a", ("_x",)) == "a_2"
    assert ns.alloc("a_2", ("_x",)) == "a_2_2"  # a_2_x is taken
    files = Namespace(casefold=True)
    assert files.alloc("R1") == "R1" and files.alloc("r1") == "r1_2"


def test_literals_and_docstrings_round_trip() -> None:
    for text in [EVIL, "", '"', "\\", "'''", '"""', "a\nb\n", "\u2028\u202e\x00\x7f", "é ü 中"]:
        assert ast.literal_eval(lit(text)) == text
        assert "\n" not in lit(text)
        value = ast.literal_eval(docstring(text))
        assert value.rstrip("\n") == text.rstrip("\n") if "\n" in text else value == text
    assert lit("plain") == '"plain"'
    with pytest.raises(TypeError):
        lit(object())
    with pytest.raises(MacdecError):
        lit(float("nan"))


def test_templates_refuse_raw_strings() -> None:
    env = gen._environment()
    assert env.from_string("{{ x }}").render(x=lit("a")) == '"a"'
    with pytest.raises(TypeError, match="raw str"):
        env.from_string("{{ x }}").render(x="__import__('os')")
    with pytest.raises(Exception, match="undefined"):
        env.from_string("{{ missing }}").render()


def test_nothing_is_written_when_generation_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model, policy = model_of("dectiger"), policy_of("dectiger:odp3")
    out = tmp_path / "controllers"
    generate(policy, model, out, command="first")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    calls = []

    def failing(source: str, filename: str, target: str) -> None:
        calls.append(filename)
        if len(calls) == 2:
            raise AssertionError("boom")

    monkeypatch.setattr(gen, "check_source", failing)
    with pytest.raises(AssertionError, match="boom"):
        generate(policy, model, out, command="second")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(MacdecError, match="unknown codegen target"):
        generate(policy, model, out, target="cpp")
    wrong = policy.model_copy(update={"model_hash": "0" * 64})
    with pytest.raises(MacdecError, match="different model"):
        generate(wrong, model, out)


# ============================================================================ pictures
@pytest.mark.parametrize("case", ["dectiger:odp3", "broadcast:ombdp", "meeting_grid", "warehouse_nocomm"])
def test_render_dot_and_svg(case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    domain = case.partition(":")[0]
    model, policy = model_of(domain), policy_of(case)
    dot = render_policy(policy, model, tmp_path / "p.dot").read_text(encoding="utf-8")
    assert dot == policy_dot(policy, model) and dot.startswith("digraph")
    for ap in policy.agents:
        for node in ap.nodes:
            assert node.option in dot
        assert f"agent {ap.agent}" in dot
    monkeypatch.setattr("macdec_dsl.render.shutil.which", lambda name: None)  # the matplotlib drawing
    svg = render_policy(policy, model, tmp_path / "p.svg")
    root = ET.parse(svg).getroot()
    assert root.tag.endswith("svg")
    text = "".join(root.itertext())
    for ap in policy.agents:
        for node in ap.nodes:
            assert node.option in text
    assert render_policy(policy, model, tmp_path / "p.svg").read_bytes() == svg.read_bytes()


@pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz's dot is not installed")
def test_render_svg_with_graphviz(tmp_path: Path) -> None:
    model, policy = model_of("dectiger"), policy_of("dectiger:odp3")
    root = ET.parse(render_policy(policy, model, tmp_path / "p.svg")).getroot()
    assert "listen" in "".join(root.itertext())


def test_render_refuses_unknown_formats(tmp_path: Path) -> None:
    model, policy = model_of("dectiger"), policy_of("dectiger")
    with pytest.raises(MacdecError, match="svg"):
        render_policy(policy, model, tmp_path / "p.pdf")
    with pytest.raises(MacdecError, match="svg"):
        render_timeline(model, [{"t": 0, "agents": [], "reward": 0.0}], tmp_path / "t.txt")
    with pytest.raises(MacdecError, match="empty"):
        render_timeline(model, [], tmp_path / "t.svg")


@pytest.mark.parametrize("case", ["meeting_grid", "warehouse_nocomm"])
def test_timeline(case: str, tmp_path: Path, written: Callable[[str, str], Path]) -> None:
    model = model_of(case)
    trace = simulate_controllers(model, written(case, "python"), episodes=1, seed=4, trace=1).traces[0]
    assert len(trace) == model.horizon
    svg = render_timeline(model, trace, tmp_path / "episode.svg")
    text = "".join(ET.parse(svg).getroot().itertext())
    for agent in model.agents:
        assert agent.name in text
        for _, _, option in option_runs(trace, model.agents.index(agent)):
            assert option in text
    assert (render_timeline(model, trace, tmp_path / "episode.png").read_bytes()[:8]) == b"\x89PNG\r\n\x1a\n"
    # a trace from the policy simulator (no "started" marks) draws too
    policy_trace = simulate(model, policy_of(case), episodes=1, seed=4, trace=1).traces[0]
    ET.parse(render_timeline(model, policy_trace, tmp_path / "policy.svg"))


def test_option_runs_split_on_restarts() -> None:
    def row(t: int, option: str, started: bool | None) -> dict[str, Any]:
        entry: dict[str, Any] = {"agent": "a", "option": option}
        if started is not None:
            entry["started"] = started
        return {"t": t, "agents": [entry], "reward": 0.0}

    trace = [row(0, "x", True), row(1, "x", False), row(2, "x", True), row(3, "y", True)]
    assert option_runs(trace, 0) == [(0, 2, "x"), (2, 3, "x"), (3, 4, "y")]
    plain = [row(0, "x", None), row(1, "x", None), row(2, "y", None)]
    assert option_runs(plain, 0) == [(0, 2, "x"), (2, 3, "y")]


# ============================================================================ command line
def test_command_line(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from macdec_dsl.cli import app

    runner = CliRunner()

    def run(*args: object) -> str:
        result = runner.invoke(app, [str(a) for a in args])
        assert result.exit_code == 0, result.output
        return result.output

    run("codegen", "heuristic", "--model", DOMAINS / "meeting_grid.mdp", "-o", tmp_path / "controllers")
    assert sorted(p.name for p in (tmp_path / "controllers").iterdir()) == ["README.md", "r1.py", "r2.py"]
    doc = ast.get_docstring(ast.parse((tmp_path / "controllers" / "r1.py").read_text()))
    assert doc is not None and "regenerate:  macdec codegen heuristic --model" in doc
    out = run(
        "simulate",
        DOMAINS / "meeting_grid.mdp",
        "heuristic",
        "--controllers",
        tmp_path / "controllers",
        "-n",
        "2000",
        "--exact",
        "--timeline",
        tmp_path / "episode.svg",
    )
    assert "generated controllers" in out and "exact value: 5.94" in out
    ET.parse(tmp_path / "episode.svg")
    run("render", "heuristic", "--model", DOMAINS / "meeting_grid.mdp", "-o", tmp_path / "policy.dot")
    assert "go_to(top, left)" in (tmp_path / "policy.dot").read_text()
    bad = runner.invoke(
        app, ["codegen", "heuristic", "--model", str(DOMAINS / "dectiger.mdp"), "--target", "cpp"]
    )
    assert bad.exit_code == 2


def test_command_line_check_and_tables(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from macdec_dsl.cli import app

    runner = CliRunner()
    model = DOMAINS / "meeting_grid.mdp"
    out = tmp_path / "controllers"
    args = ["codegen", "heuristic", "--model", str(model), "-o", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    fresh = runner.invoke(app, [*args, "--check"])
    assert fresh.exit_code == 0 and "up to date" in fresh.output
    assert runner.invoke(app, [*args, "--check", "--json"]).output.count('"up_to_date": true') == 1
    # a hand edit, a missing file, a controller nobody generates any more
    r1 = out / "r1.py"
    r1.write_text(
        r1.read_text(encoding="utf-8").replace("return State.wait", "return State.go_to_top_left", 1)
    )
    (out / "r2.py").unlink()
    (out / "r9.py").write_text('"""Controller of agent \'r9\' in domain \'x\', generated by macdec."""\n')
    (out / "helper.py").write_text("# the robot's own code\n")
    stale = runner.invoke(app, [*args, "--check"])
    assert stale.exit_code == 1
    assert "r1.py: differs from the generated text from line" in stale.output
    assert "r2.py: missing" in stale.output
    assert "r9.py: a controller this command does not generate" in stale.output
    assert "helper.py" not in stale.output
    assert "regenerate with: macdec codegen heuristic" in stale.output
    assert not (out / "r2.py").exists()  # --check writes nothing
    # generated for another model: the hash says so
    other = compile_program(load_file(model)).model_copy(update={"discount": 0.5})
    generate(heuristic_policy(other), other, tmp_path / "other", command="x")
    problems = gen.stale_files(
        heuristic_policy(model_of("meeting_grid")), model_of("meeting_grid"), tmp_path / "other", command="x"
    )
    assert any("generated for a different model (model hash" in p for p in problems), problems
    (out / "r9.py").unlink()
    # --tables: the full tables, and the regenerate command says so
    assert runner.invoke(app, [*args, "--tables"]).exit_code == 0
    source = r1.read_text(encoding="utf-8")
    assert "TRANSITIONS: dict[State, dict[Observation, State]]" in source and "def first_state" not in source
    assert f"regenerate:  macdec codegen heuristic --model {model} -o {out} --tables" in source
    assert runner.invoke(app, [*args, "--tables", "--check"]).exit_code == 0
    assert runner.invoke(app, [*args, "--check"]).exit_code == 1
