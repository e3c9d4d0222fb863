"""Shared fixtures: where the repository, its domains and the shared benchmark files are.

Tests marked ``@pytest.mark.benchmarks`` need the Dec-POMDP benchmark files (``.dpomdp``) kept
outside the repository, in ``../shared/benchmarks`` beside the checkout or wherever the
``MACDEC_BENCHMARKS`` environment variable points; they are skipped when that folder is missing.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS_ENV = "MACDEC_BENCHMARKS"
BENCHMARKS_MISSING = "shared benchmarks folder not found (set MACDEC_BENCHMARKS)"


def find_benchmarks_dir() -> Path | None:
    """The shared benchmarks folder (it holds ``dpomdp/``), or None when it is not there."""
    configured = os.environ.get(BENCHMARKS_ENV)
    candidate = Path(configured).expanduser() if configured else REPO_ROOT.parent / "shared" / "benchmarks"
    return candidate.resolve() if candidate.is_dir() else None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if find_benchmarks_dir() is not None:
        return
    skip = pytest.mark.skip(reason=BENCHMARKS_MISSING)
    for item in items:
        if item.get_closest_marker("benchmarks") is not None:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def domains_dir() -> Path:
    return REPO_ROOT / "domains"


@pytest.fixture(scope="session")
def benchmarks_dir() -> Path:
    """The shared benchmarks folder; skips the test when it is missing."""
    found = find_benchmarks_dir()
    if found is None:
        pytest.skip(BENCHMARKS_MISSING)
    return found
