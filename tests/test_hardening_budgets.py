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
