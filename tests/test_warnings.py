"""Golden warnings: every ``tests/warnings/NAME.mdp`` checks without error and renders exactly
``NAME.expected`` (the style of ``tests/invalid``: ``file:line:col: warning: message``, the
source line, a caret and an optional hint). A warning does not stop ``compile``.

To regenerate after a deliberate change of wording, run with ``MACDEC_UPDATE_GOLDEN=1`` and
review the diff of the ``.expected`` files by eye.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from macdec_dsl import pipeline
from macdec_dsl.check import run_checks
from macdec_dsl.errors import render_all
from macdec_dsl.load import load_file

REPO_ROOT = Path(__file__).resolve().parent.parent
WARNINGS = Path("tests") / "warnings"
FIXTURES = sorted(p.stem for p in (REPO_ROOT / WARNINGS).glob("*.mdp"))
UPDATE = os.environ.get("MACDEC_UPDATE_GOLDEN") == "1"


@pytest.fixture(autouse=True)
def _at_repo_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO_ROOT)


def test_there_are_fixtures() -> None:
    assert FIXTURES


@pytest.mark.parametrize("name", FIXTURES)
def test_warnings_match_golden(name: str) -> None:
    path = (WARNINGS / f"{name}.mdp").as_posix()
    loaded = load_file(path)
    diagnostics = run_checks(loaded)
    assert diagnostics and all(d.severity == "warning" for d in diagnostics), path
    assert all(d.span is not None and d.span.file == path for d in diagnostics)
    text = render_all(diagnostics, loaded.sources)
    expected_path = REPO_ROOT / WARNINGS / f"{name}.expected"
    if UPDATE:
        expected_path.write_text(text + "\n", encoding="utf-8")
    assert expected_path.exists(), f"missing {expected_path}; run with MACDEC_UPDATE_GOLDEN=1"
    assert text + "\n" == expected_path.read_text(encoding="utf-8")


@pytest.mark.parametrize("name", FIXTURES)
def test_a_warning_does_not_stop_compiling(name: str) -> None:
    path = (WARNINGS / f"{name}.mdp").as_posix()
    loaded = pipeline.load(path)
    assert pipeline.ensure_valid(loaded) == pipeline.check(loaded)
    assert pipeline.compile_path(path).agents
