"""The bench scripts stay runnable: each imports (its helpers are the names it uses), and the
hand-written targets bench/gdice.py compares G-DICE with are the values docs/gdice.md quotes.
(A change to bench/warehouse_hand.py once left bench/gdice.py calling helpers it no longer had.)"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from macdec_dsl.pipeline import compile_path

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
SCRIPTS = sorted(p.stem for p in BENCH.glob("*.py") if "__main__" in p.read_text(encoding="utf-8"))


@pytest.fixture(scope="module", autouse=True)
def bench_on_path() -> Iterator[None]:
    sys.path.insert(0, str(BENCH))
    yield
    sys.path.remove(str(BENCH))


@pytest.mark.parametrize("name", SCRIPTS)
def test_bench_script_imports(name: str) -> None:
    module = importlib.import_module(name)
    assert callable(getattr(module, "main", None)), f"bench/{name}.py has no main()"


@pytest.mark.parametrize(
    ("name", "label"),
    [("nocomm2", "hand split -1.78 ± 0.07"), ("nocomm", "hand NC-A 28.15 ± 0.32")],
)
def test_gdice_hand_targets_are_the_documented_ones(name: str, label: str) -> None:
    gdice = importlib.import_module("gdice")
    _, text = gdice.hand_target(name, compile_path(ROOT / "domains" / f"warehouse_{name}.mdp"), 0)
    assert text == label
    figure = " ".join(label.split()[-3:]).replace("-", "\N{MINUS SIGN}")  # "−1.78 ± 0.07"
    assert figure in (ROOT / "docs" / "gdice.md").read_text(encoding="utf-8")
