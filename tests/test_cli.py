"""The ``macdec`` command line: help, version, check, compile, exit codes (0/1/2/3)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from macdec_dsl import __version__, pipeline
from macdec_dsl.cli import app

runner = CliRunner()

BAD_SYNTAX = """\
domain broken;
agents a1, a2
type Side = {left, right};
"""

# `tigr` is not a declared state variable: a check error, not a syntax error.
BAD_NAME = """\
domain misspelt;
agents a1, a2;
type Side = {left, right};
state tiger : Side;
init tigr ~ uniform;
"""


@pytest.fixture
def dectiger(domains_dir: Path) -> Path:
    return domains_dir / "dectiger.mdp"


@pytest.fixture
def bad_syntax(tmp_path: Path) -> Path:
    path = tmp_path / "broken.mdp"
    path.write_text(BAD_SYNTAX, encoding="utf-8")
    return path


def invoke(*args: str | Path, env: dict[str, str] | None = None) -> Result:
    return runner.invoke(app, [str(a) for a in args], env=env)


# ---- help and version ---------------------------------------------------------------------------


def test_help_lists_commands_and_examples() -> None:
    result = invoke("--help")
    assert result.exit_code == 0, result.output
    assert "Examples" in result.stdout
    assert "macdec check domains/dectiger.mdp" in result.stdout
    assert "macdec compile domains/dectiger.mdp" in result.stdout
    for command in ("check", "compile"):
        assert command in result.stdout


@pytest.mark.parametrize("command", ["check", "compile"])
def test_command_help(command: str) -> None:
    result = invoke(command, "--help")
    assert result.exit_code == 0, result.output
    assert "DOMAIN" in result.stdout


@pytest.mark.parametrize("flag", ["--version", "-V"])
def test_version(flag: str) -> None:
    result = invoke(flag)
    assert result.exit_code == 0
    assert result.stdout.strip() == f"macdec {__version__}"


# ---- usage errors: exit 2 -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["check"],  # missing argument
        ["check", "domains/dectiger.mdp", "--no-such-option"],
        ["no-such-command"],
        ["compile"],
    ],
)
def test_usage_errors_exit_2(args: list[str]) -> None:
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output


# ---- check ----------------------------------------------------------------------------------------


def test_check_good_file(dectiger: Path) -> None:
    result = invoke("check", dectiger)
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == "ok: dectiger (2 agents, 1 state variable)"
    assert result.stderr == ""


def test_check_good_file_json(dectiger: Path) -> None:
    result = invoke("check", dectiger, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["ok"] is True
    assert data["domain"] == "dectiger"
    assert data["agents"] == ["a1", "a2"]
    assert data["state_variables"] == 1
    assert data["diagnostics"] == []


def test_check_syntax_error_points_at_file_line_col(bad_syntax: Path) -> None:
    result = invoke("check", bad_syntax)
    assert result.exit_code == 1
    # the missing ';' after `agents a1, a2` is noticed at the next token: line 3, column 1
    assert f"{bad_syntax}:3:1: error: syntax error" in result.stderr
    assert " 3 | type Side = {left, right};" in result.stderr
    assert "^" in result.stderr
    assert "Traceback" not in result.output
    assert result.stdout == ""


def test_check_syntax_error_json(bad_syntax: Path) -> None:
    result = invoke("check", bad_syntax, "--json")
    assert result.exit_code == 1
    data = json.loads(result.stdout)
    assert data["ok"] is False
    [diagnostic] = data["diagnostics"]
    assert diagnostic["severity"] == "error"
    assert (diagnostic["file"], diagnostic["line"], diagnostic["column"]) == (str(bad_syntax), 3, 1)
    assert f"{bad_syntax}:3:1:" in result.stderr  # the rendered text still goes to stderr


def test_check_semantic_error_points_at_file_line_col(tmp_path: Path) -> None:
    path = tmp_path / "misspelt.mdp"
    path.write_text(BAD_NAME, encoding="utf-8")
    result = invoke("check", path)
    assert result.exit_code == 1, result.output
    assert f"{path}:5:6: error" in result.stderr
    assert "Traceback" not in result.output


def test_check_missing_file_is_an_input_error(tmp_path: Path) -> None:
    result = invoke("check", tmp_path / "nowhere.mdp")
    assert result.exit_code == 1
    assert "cannot read" in result.stderr
    assert "Traceback" not in result.output


def test_check_error_in_included_file_names_that_file(tmp_path: Path) -> None:
    (tmp_path / "common.mdp").write_text("type Side = {left, right}\n", encoding="utf-8")
    main = tmp_path / "main.mdp"
    main.write_text('domain inc;\ninclude "common.mdp";\n', encoding="utf-8")
    result = invoke("check", main)
    assert result.exit_code == 1
    assert "common.mdp:" in result.stderr
    assert "Traceback" not in result.output


# ---- internal errors: exit 3 --------------------------------------------------------------------


def _explode(path: object, *settings: object) -> object:
    raise RuntimeError("boom\nsecond line")


def test_internal_error_is_one_short_line(monkeypatch: pytest.MonkeyPatch, dectiger: Path) -> None:
    monkeypatch.delenv("MACDEC_DEBUG", raising=False)
    monkeypatch.setattr(pipeline, "load", _explode)
    result = invoke("check", dectiger)
    assert result.exit_code == 3
    assert "internal error: RuntimeError: boom" in result.stderr
    assert "second line" not in result.stderr
    assert "Traceback" not in result.output


def test_internal_error_with_debug_reraises(monkeypatch: pytest.MonkeyPatch, dectiger: Path) -> None:
    monkeypatch.setattr(pipeline, "load", _explode)
    result = invoke("check", dectiger, env={"MACDEC_DEBUG": "1"})
    assert isinstance(result.exception, RuntimeError)


# ---- compile --------------------------------------------------------------------------------------


def test_compile_writes_model_and_summary(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from macdec_dsl.model import load_model

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out" / "x.model.json"
    result = invoke("compile", dectiger, "-o", out, env={"COLUMNS": "120"})
    assert result.exit_code == 0, result.output
    assert out.is_file()
    model = load_model(out)
    assert model.name == "dectiger"
    assert model.n_states == 2
    for text in ("dectiger", "state variables", "states", "a1", "a2", "listen", "open(left)", str(out)):
        assert text in result.stdout, text
    assert not (tmp_path / "build").exists()


def test_compile_default_output_path(dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = invoke("compile", dectiger)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "build" / "dectiger.model.json").is_file()


def test_compile_json_summary(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "dectiger.model.json"
    result = invoke("compile", dectiger, "--output", out, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["domain"] == "dectiger"
    assert summary["horizon"] == 3
    assert summary["discount"] == 1.0
    assert summary["agents"] == ["a1", "a2"]
    assert summary["state_variables"] == 1
    assert summary["states"] == 2
    assert summary["joint_actions"] == 9
    assert summary["output"] == str(out)
    for agent in summary["per_agent"]:
        assert agent["actions"] == 3  # listen, open(left), open(right)
        assert agent["observations"] == 2  # hear: left / right
        # no options declared: each primitive action is a one-step option, ending anywhere
        names = sorted(o["name"] for o in agent["options"])
        assert names == ["listen", "open(left)", "open(right)"]
        assert all(o["terminal_observations"] == 2 for o in agent["options"])
    assert out.is_file()


def test_compile_bad_file_exits_1_and_writes_nothing(bad_syntax: Path, tmp_path: Path) -> None:
    out = tmp_path / "never.model.json"
    result = invoke("compile", bad_syntax, "-o", out)
    assert result.exit_code == 1
    assert f"{bad_syntax}:3:1: error" in result.stderr
    assert not out.exists()


def test_compile_path_raises_with_sources(bad_syntax: Path) -> None:
    from macdec_dsl.errors import MacdecError

    with pytest.raises(MacdecError) as info:
        pipeline.compile_path(bad_syntax)
    assert str(bad_syntax) in info.value.sources
    assert f"{bad_syntax}:3:1:" in info.value.render()


# ---- a real process -------------------------------------------------------------------------------


def test_python_dash_m_check(repo_root: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "MACDEC_DEBUG"}
    proc = subprocess.run(
        [sys.executable, "-m", "macdec_dsl", "check", "domains/dectiger.mdp"],
        cwd=repo_root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok: dectiger (2 agents")


# ---- the README says what CI does, and its tour is a valid domain -------------------------------


def test_readme_setup_commands_match_ci(repo_root: Path) -> None:
    readme = (repo_root / "README.md").read_text(encoding="utf-8")
    ci = (repo_root / ".ci" / "run").read_text(encoding="utf-8")
    main = (
        "pip install . && macdec solve domains/dectiger.mdp --algorithm o-dp -o build/dectiger.policy.json"
        " && macdec codegen build/dectiger.policy.json --model domains/dectiger.mdp -o controllers"
        " && macdec simulate domains/dectiger.mdp build/dectiger.policy.json --controllers controllers --exact"
    )
    assert main in readme
    assert "pip install -e '.[test]' && python -m pytest -q" in readme
    assert "\npython -m pytest -q\n" in ci


def test_readme_tour_checks(repo_root: Path, tmp_path: Path) -> None:
    readme = (repo_root / "README.md").read_text(encoding="utf-8")
    tour = readme.split("## A ten-line tour", 1)[1].split("```", 2)[1]
    lines = [line for line in tour.strip("\n").splitlines() if line.strip()]
    assert len(lines) == 10
    path = tmp_path / "tour.mdp"
    path.write_text(tour, encoding="utf-8")
    result = invoke("check", path)
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("ok: fetch (2 agents, 3 state variables)")


def test_a_closed_pipe_ends_a_command_quietly() -> None:
    """`macdec ... | head`: the reader closing the pipe is not an internal error."""
    import subprocess
    import sys

    script = (
        "import sys, typer\n"
        "from macdec_dsl.cli.common import guarded\n"
        "@guarded\n"
        "def command():\n"
        "    raise BrokenPipeError(32, 'Broken pipe')\n"
        "try:\n"
        "    command()\n"
        "except typer.Exit as e:\n"
        "    sys.stderr.write(f'exit {e.exit_code}')\n"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    assert run.returncode == 0
    assert run.stderr == "exit 0"
