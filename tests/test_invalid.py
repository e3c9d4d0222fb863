"""Golden diagnostics: every ``tests/invalid/NAME.mdp`` renders exactly ``NAME.expected``.

Each fixture holds one kind of mistake (``three_mistakes.mdp`` holds three, all of which must
be reported). The expected text is what a user sees: ``file:line:col: error: message``, the
source line, a caret under the offending text and an optional ``= hint:``. Paths are relative
to the repository root, where the test runs.

To regenerate after a deliberate change of wording, run with ``MACDEC_UPDATE_GOLDEN=1`` and
review the diff of the ``.expected`` files by eye.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from macdec_dsl import pipeline
from macdec_dsl.check import run_checks
from macdec_dsl.errors import Diagnostic, MacdecError, render_all
from macdec_dsl.load import load_file, load_text
from macdec_dsl.lower import compile_program

REPO_ROOT = Path(__file__).resolve().parent.parent
INVALID = Path("tests") / "invalid"
FIXTURES = sorted(p.stem for p in (REPO_ROOT / INVALID).glob("*.mdp"))
UPDATE = os.environ.get("MACDEC_UPDATE_GOLDEN") == "1"


@pytest.fixture(autouse=True)
def _at_repo_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO_ROOT)


def diagnose(path: str) -> tuple[list[Diagnostic], str]:
    """What the checker says about one file: its diagnostics and their rendered text.

    Only :class:`MacdecError` may escape the loader; anything else fails the test."""
    try:
        loaded = load_file(path)
    except MacdecError as exc:
        return exc.diagnostics, exc.render()
    diagnostics = run_checks(loaded)
    return diagnostics, render_all(diagnostics, loaded.sources)


@pytest.mark.parametrize("name", FIXTURES)
def test_diagnostics_match_golden(name: str) -> None:
    path = (INVALID / f"{name}.mdp").as_posix()
    diagnostics, text = diagnose(path)
    assert any(d.severity == "error" for d in diagnostics), f"{path} has no error"
    expected_path = REPO_ROOT / INVALID / f"{name}.expected"
    if UPDATE:
        expected_path.write_text(text + "\n", encoding="utf-8")
    assert expected_path.exists(), f"missing {expected_path}; run with MACDEC_UPDATE_GOLDEN=1"
    assert text + "\n" == expected_path.read_text(encoding="utf-8")


@pytest.mark.parametrize("name", FIXTURES)
def test_every_error_has_a_position(name: str) -> None:
    diagnostics, _ = diagnose((INVALID / f"{name}.mdp").as_posix())
    for d in diagnostics:
        assert d.span is not None, f"{name}: no position for {d.message!r}"
        assert d.span.file.startswith(INVALID.as_posix() + "/")  # relative, as passed to the loader


@pytest.mark.parametrize("name", FIXTURES)
def test_library_api_raises_only_macdec_error(name: str) -> None:
    """The CLI-free API reports the same mistakes by raising MacdecError, never anything else."""
    path = (INVALID / f"{name}.mdp").as_posix()
    diagnostics, text = diagnose(path)
    with pytest.raises(MacdecError) as info:
        pipeline.compile_path(path)
    assert info.value.render() == text
    try:
        loaded = load_file(path)
    except MacdecError:
        return
    try:  # the compiler alone skips the option and heuristic checks, but must not crash either
        compile_program(loaded)
    except MacdecError as exc:
        assert exc.diagnostics and all(d in diagnostics for d in exc.diagnostics)


@pytest.mark.parametrize(("name", "count"), [("three_mistakes", 3), ("mistakes_everywhere", 9)])
def test_every_mistake_is_reported(name: str, count: int) -> None:
    """One mistake per declaration: the passes collect them all, each at its own line."""
    diagnostics, _ = diagnose((INVALID / f"{name}.mdp").as_posix())
    errors = [d for d in diagnostics if d.severity == "error"]
    assert len(errors) == count
    lines = [d.span.line for d in errors if d.span is not None]
    assert len(set(lines)) == count


def test_no_duplicate_diagnostics() -> None:
    """A mistake in a declaration shared by several agents is reported once, not per agent."""
    for name in FIXTURES:
        diagnostics, _ = diagnose((INVALID / f"{name}.mdp").as_posix())
        keys = [(d.message, d.span, d.hint) for d in diagnostics]
        assert len(keys) == len(set(keys)), name


def test_load_text_reports_syntax_errors_as_macdec_error() -> None:
    with pytest.raises(MacdecError) as info:
        load_text("agents a1 a2;", "inline.mdp")
    assert re.match(r"inline\.mdp:1:11: error: syntax error", info.value.render())


def test_unreadable_file_is_macdec_error(tmp_path: Path) -> None:
    with pytest.raises(MacdecError):
        load_file(tmp_path / "missing.mdp")
    binary = tmp_path / "binary.mdp"
    binary.write_bytes(b"\xff\xfe\x00agents")
    with pytest.raises(MacdecError):
        load_file(binary)
