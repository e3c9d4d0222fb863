"""Issue 20, item 4: budgets instead of minutes of work. Groundings of actions, options and
rules, and the size of policies that simulate, codegen and render are given, are bounded; over
a bound, the command stops at once with exit 1 and the limit in the message (at file:line:col
for a domain), never a traceback.

Each reproducer is data: the edit to Dec-Tiger and the exact diagnostic line it must give.
(Times are measured in the issue's closing note, not asserted here.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from macdec_dsl import pipeline
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.generate import MAX_CODEGEN_NODES
from macdec_dsl.model import save_model
from macdec_dsl.policy import MAX_POLICY_BYTES, MAX_POLICY_NODES, heuristic_policy
from macdec_dsl.render import MAX_RENDER_NODES
from macdec_dsl.symbols import MAX_AGENT_CHOICES, MAX_GROUNDINGS, MAX_TEAM_CHOICES

ROOT = Path(__file__).resolve().parent.parent
TIGER = ROOT / "domains" / "dectiger.mdp"
AGENTS_LINE = "agents a1, a2;"  # line 10 of dectiger.mdp; the edits go right after it (line 11 on)


def tiger_with(extra: str, agents: str = AGENTS_LINE) -> str:
    text = TIGER.read_text(encoding="utf-8")
    assert AGENTS_LINE in text
    return text.replace(AGENTS_LINE, f"{agents}\n{extra}", 1)


def team(n: int) -> str:
    return "agents " + ", ".join(f"a{i}" for i in range(1, n + 1)) + ";"


# name -> (domain text, the exact first diagnostic line after "<file>:")
SOURCE_BUDGETS: dict[str, tuple[str, str]] = {
    "action with 97,336 groundings": (
        tiger_with("type Big = 0..45;\naction many(x in Big, y in Big, z in Big);"),
        "12:8: error: action 'many' has 97,336 parameter combinations (46 x 46 x 46); "
        f"at most {MAX_GROUNDINGS:,} are supported",
    ),
    "action over 0..9999": (
        tiger_with("type Big = 0..9999;\naction many(x in Big);"),
        f"12:8: error: action 'many' has 10,000 parameter combinations; at most {MAX_GROUNDINGS:,} are supported",
    ),
    "option over 0..9999": (
        tiger_with("type Big = 0..9999;\noption many(x in Big) { policy -> listen; stop when true; }"),
        f"12:8: error: option 'many' has 10,000 parameter combinations; at most {MAX_GROUNDINGS:,} are supported",
    ),
    "rule with 97,336 groundings": (
        tiger_with(
            "type Big = 0..45;\nrule many(x in Big, y in Big, z in Big) { when tiger == left -> skip; }"
        ),
        "12:6: error: rule 'many' has 97,336 parameter combinations (46 x 46 x 46); "
        f"at most {MAX_GROUNDINGS:,} are supported",
    ),
    "rule over 0..9999": (
        tiger_with("type Big = 0..9999;\nrule many(x in Big) { when tiger == left -> skip; }"),
        f"12:6: error: rule 'many' has 10,000 parameter combinations; at most {MAX_GROUNDINGS:,} are supported",
    ),
    "agent with too many actions": (
        tiger_with("type Big = 0..299;\naction m1(x in Big);\naction m2(x in Big);"),
        f"10:8: error: agent a1 has 603 grounded actions; at most {MAX_AGENT_CHOICES:,} are supported; "
        "so does agent a2",
    ),
    "agent with too many options": (
        tiger_with(
            "type Big = 0..299;\noption o1(x in Big) { policy -> listen; stop when true; }\n"
            "option o2(x in Big) { policy -> listen; stop when true; }"
        ),
        f"10:8: error: agent a1 has 600 grounded options; at most {MAX_AGENT_CHOICES:,} are supported; "
        "so does agent a2",
    ),
    "team with too many actions": (
        tiger_with("type Big = 0..197;\naction m1(x in Big);", agents=team(10)),
        f"10:44: error: the team has more than {MAX_TEAM_CHOICES:,} grounded actions and options in all "
        "(counting each agent's); the limit is reached at agent a10",
    ),
}


def run(args: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output  # stdout and stderr


@pytest.mark.parametrize("name", sorted(SOURCE_BUDGETS))
@pytest.mark.parametrize("command", ["check", "compile"])
def test_source_over_a_budget_is_refused_at_its_position(name: str, command: str, tmp_path: Path) -> None:
    text, expected = SOURCE_BUDGETS[name]
    path = tmp_path / "g.mdp"
    path.write_text(text, encoding="utf-8")
    args = [command, path] + (["-o", tmp_path / "g.json"] if command == "compile" else [])
    code, output = run(args)
    assert code == 1, output
    assert "Traceback" not in output and "internal error" not in output
    first = next(line for line in output.splitlines() if ": error: " in line)
    assert first == f"{path}:{expected}", output
    assert output.count(": error: ") == 1, output  # one error, no cascade from the refused part
    assert not (tmp_path / "g.json").exists()


def test_the_limits_themselves_are_accepted(tmp_path: Path) -> None:
    """An agent with exactly MAX_AGENT_CHOICES actions (3 of Dec-Tiger's + 497) checks clean."""
    path = tmp_path / "g.mdp"
    path.write_text(tiger_with(f"type Big = 0..{MAX_AGENT_CHOICES - 4};\naction many(x in Big);"), "utf-8")
    code, output = run(["check", path])
    assert code == 0, output


def test_bundled_domains_stay_far_below_the_budgets(domains_dir: Path) -> None:
    for path in sorted(domains_dir.glob("*.mdp")):
        model = pipeline.compile_path(path)
        per_agent = [max(len(a.actions), len(a.options)) for a in model.agents]
        assert max(per_agent) * 10 <= MAX_AGENT_CHOICES, path
        assert sum(len(a.actions) + len(a.options) for a in model.agents) * 10 <= MAX_TEAM_CHOICES, path


# -- policies ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiger_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    model = pipeline.compile_path(TIGER)
    path = tmp_path_factory.mktemp("budgets") / "tiger.model.json"
    save_model(model, path)
    return model, path


def chain_policy(model: Any, n_nodes: int, path: Path) -> Path:
    """A valid Dec-Tiger FSC of ``n_nodes`` 'listen' nodes per agent, each reachable (a cycle)."""
    data = heuristic_policy(model).model_dump(mode="json")
    for agent in data["agents"]:
        agent["start"] = {"0": 0}
        agent["nodes"] = [
            {"option": "listen", "next": {"0": (k + 1) % n_nodes, "1": (k + 1) % n_nodes}}
            for k in range(n_nodes)
        ]
    path.write_text(json.dumps(data, separators=(",", ":")), encoding="utf-8")
    return path


def policy_commands(model_path: Path, policy: Path, tmp_path: Path) -> dict[str, list[Any]]:
    return {
        "simulate": ["simulate", model_path, policy, "--episodes", "10"],
        "codegen": ["codegen", policy, "--model", model_path, "-o", tmp_path / "controllers"],
        "render": ["render", policy, "--model", model_path, "-o", tmp_path / "policy.svg"],
    }


@pytest.mark.parametrize("command", ["simulate", "codegen", "render"])
def test_policy_over_the_node_limit_is_refused(
    command: str, tiger_model: tuple[Any, Path], tmp_path: Path
) -> None:
    model, model_path = tiger_model
    per_agent = MAX_POLICY_NODES // 2 + 5_000
    policy = chain_policy(model, per_agent, tmp_path / "big.policy.json")
    code, output = run(policy_commands(model_path, policy, tmp_path)[command])
    assert code == 1, output
    assert output.strip() == (
        f"error: {policy}: the policy has {2 * per_agent:,} nodes (agent a1: {per_agent:,}); "
        f"at most {MAX_POLICY_NODES:,} are supported"
    )
    assert not list(tmp_path.glob("controllers/*")) and not (tmp_path / "policy.svg").exists()


@pytest.mark.parametrize("command", ["simulate", "codegen", "render"])
def test_policy_file_of_a_million_nodes_is_refused_before_it_is_read(
    command: str, tiger_model: tuple[Any, Path], tmp_path: Path
) -> None:
    """A policy of 10^6 nodes is a file of over 32 MiB (here: its size, a sparse file): refused
    from its size alone."""
    _, model_path = tiger_model
    policy = tmp_path / "huge.policy.json"
    with policy.open("wb") as handle:
        handle.truncate(115_556_303)  # the size of a 10^6-node Dec-Tiger policy as solve writes it
    code, output = run(policy_commands(model_path, policy, tmp_path)[command])
    assert code == 1, output
    assert output.strip() == (
        f"error: {policy}: the policy file has 115,556,303 bytes; at most {MAX_POLICY_BYTES:,} are read ({MAX_POLICY_BYTES // 2**20} MiB)"
    )


def test_codegen_refuses_more_states_than_its_limit(tiger_model: tuple[Any, Path], tmp_path: Path) -> None:
    model, model_path = tiger_model
    policy = chain_policy(model, MAX_CODEGEN_NODES + 1, tmp_path / "p.policy.json")
    code, output = run(policy_commands(model_path, policy, tmp_path)["codegen"])
    assert code == 1, output
    assert output.strip() == (
        f"error: cannot generate the controllers: agent 'a1' has {MAX_CODEGEN_NODES + 1:,} reachable policy "
        f"nodes; at most {MAX_CODEGEN_NODES:,} are supported (one state each)"
    )
    code, output = run(policy_commands(model_path, policy, tmp_path)["simulate"])
    assert code == 0, output  # simulating it is fine: it is within the policy limit


def test_render_refuses_more_nodes_than_a_picture_shows(
    tiger_model: tuple[Any, Path], tmp_path: Path
) -> None:
    model, model_path = tiger_model
    policy = chain_policy(model, MAX_RENDER_NODES + 1, tmp_path / "p.policy.json")
    for suffix in ("svg", "dot"):
        code, output = run(["render", policy, "--model", model_path, "-o", tmp_path / f"p.{suffix}"])
        assert code == 1, output
        assert output.strip() == (
            f"error: cannot draw the policy: agent a1 has {MAX_RENDER_NODES + 1:,} reachable nodes; "
            f"at most {MAX_RENDER_NODES:,} are drawn (simulate and codegen take larger policies)"
        )
        assert not (tmp_path / f"p.{suffix}").exists()
    small = chain_policy(model, 20, tmp_path / "small.policy.json")
    code, output = run(["render", small, "--model", model_path, "-o", tmp_path / "small.dot"])
    assert code == 0, output


# -- lookups at the grounding limits, and the horizon's cost in evaluate and simulate -----------
RECYCLING = ROOT / "domains" / "recycling.mdp"
LONG = 100_000  # model.MAX_HORIZON: the longest horizon a domain or --horizon may ask for


def test_patterns_find_their_groundings_by_index() -> None:
    """does() with some parameters given, all, or none ('_') finds exactly the groundings a
    scan would (the lookups are indexed: bench/limits.py times them at the limits)."""
    from macdec_dsl.load import load_text
    from macdec_dsl.lower import compile_program

    text = tiger_with(
        "type X = 0..4;\ntype Y = {p, q, r};\naction m(x in X, y in Y);\n"
        "reward some: 1 when does(a1, m(_, q));\nreward one: 1 when does(a2, m(3, r));\n"
        "reward any: 1 when does(a1, m(_, _));\n"
    )
    model = compile_program(load_text(text, "g.mdp"))
    labels = model.agents[0].actions

    def ids(name: str) -> list[str]:
        ir = next(term.value for term in model.rewards if term.name == name)
        return [labels[i] for i in ir[1][2]]  # ["if", ["a", agent, ids], 1, 0]

    assert ids("some") == [f"m({x}, q)" for x in range(5)]
    assert ids("one") == ["m(3, r)"]
    assert ids("any") == [label for label in labels if label.startswith("m(")]


def test_domain_at_the_grounding_limits_lowers() -> None:
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    from limits import limits_domain

    from macdec_dsl.load import load_text
    from macdec_dsl.lower import compile_program

    model = compile_program(load_text(limits_domain(), "limits.mdp"))
    assert [len(a.actions) for a in model.agents] == [MAX_GROUNDINGS] * 4
    assert sum(len(a.actions) + len(a.options) for a in model.agents) == MAX_TEAM_CHOICES
    assert model.agents[0].options[7].primitive and model.agents[0].options[7].action[0] == 7
    assert model.agents[3].options[7].action[0] == 7  # go(7): policy -> pick(7)


def test_exact_evaluation_counts_each_step_and_refuses_at_once() -> None:
    from macdec_dsl.exact import STEP_WORK, evaluate_exact

    model = pipeline.compile_path(RECYCLING)
    with pytest.raises(MacdecError) as info:
        evaluate_exact(model, heuristic_policy(model), horizon=LONG, max_work=200_000)
    assert str(info.value) == (
        f"error: exact evaluation of {LONG:,} steps would do more than max_work = 200,000 units of work "
        f"(each step counts {STEP_WORK}, each row it expands 1); use Monte Carlo"
    )
    assert evaluate_exact(model, heuristic_policy(model), horizon=50).rows == 4  # within the budget


def test_simulate_refuses_more_episode_steps_than_its_budget(tmp_path: Path) -> None:
    from macdec_dsl.simulate import MAX_EPISODE_STEPS

    code, output = run(["simulate", RECYCLING, "heuristic", "--horizon", LONG])  # 10,000 episodes
    assert code == 1, output
    assert output.strip() == (
        f"error: simulating 10,000 episodes of {LONG:,} steps is 1,000,000,000 episode-steps; at most "
        f"{MAX_EPISODE_STEPS:,} are simulated (MAX_EPISODE_STEPS): ask for fewer episodes or a shorter horizon"
    )


def test_long_horizon_of_few_episodes_runs_on_the_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """8 episodes of 100,000 steps are 100,000 batched steps: their fixed cost is counted, so the
    run is long enough for the compiled kernel (about 0.04 ms a step, 0.5 ms on numpy)."""
    from macdec_dsl import simulate as sim
    from macdec_dsl.runtime import KERNEL_MIN_AGENT_STEPS

    asked: list[int] = []

    class Stop(Exception):
        pass

    def wanted(cost: int) -> bool:
        asked.append(cost)
        raise Stop

    monkeypatch.setattr(sim, "kernel_wanted", wanted)
    model = pipeline.compile_path(RECYCLING)
    for episodes, horizon in [(8, LONG), (10_000, 3)]:
        with pytest.raises(Stop):
            sim.simulate(model, heuristic_policy(model), episodes=episodes, horizon=horizon)
    assert asked[0] >= KERNEL_MIN_AGENT_STEPS > asked[1]
