"""The built wheel works on its own: data folders inside the package, the console script runs.

Builds the wheel, installs it (no download: ``--no-deps --no-index`` into a venv that sees the
system site-packages for the dependencies) and runs ``macdec`` from a folder outside the
checkout, so nothing can be picked up from the source tree by accident.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

TIMEOUT = 600


def _run(
    args: list[str | Path], cwd: Path, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )


def _clean_env() -> dict[str, str]:
    """The environment minus what could point the installed copy back at the checkout."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MACDEC_DEBUG", "PYTHONHOME")}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory, repo_root: Path) -> Path:
    out = tmp_path_factory.mktemp("dist")
    if importlib.util.find_spec("build") is not None:
        args: list[str | Path] = [sys.executable, "-m", "build", "--wheel", "--outdir", out]
        if importlib.util.find_spec("hatchling") is not None:
            args.append("--no-isolation")  # the backend is installed: build without fetching one
        args.append(repo_root)
    else:
        args = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--wheel-dir", out, repo_root]
    proc = _run(args, cwd=repo_root, env=_clean_env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    [built] = sorted(out.glob("macdec-*.whl"))
    return built


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory, wheel: Path) -> Path:
    """A venv with the wheel installed; its dependencies come from the system site-packages."""
    root = tmp_path_factory.mktemp("venv") / "env"
    proc = _run(
        [sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", root],
        cwd=root.parent,
    )
    assert proc.returncode == 0, proc.stderr
    python = root / "bin" / "python"
    # pip itself is visible through the system site-packages and installs into the venv
    proc = _run(
        [python, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", "--ignore-installed", wheel],
        cwd=root.parent,
        env=_clean_env(),
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (root / "bin" / "macdec").is_file()
    return root


@pytest.fixture
def outside(tmp_path: Path, domains_dir: Path) -> Path:
    """A working folder outside the checkout, with a copy of the Dec-Tiger domain."""
    shutil.copy(domains_dir / "dectiger.mdp", tmp_path / "dectiger.mdp")
    return tmp_path


def test_wheel_carries_data_folders_inside_the_package(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert "macdec_dsl/grammar/macdec.lark" in names
    assert "macdec_dsl/codegen/README.md" in names
    assert "macdec_dsl/__init__.py" in names
    assert "macdec_dsl/cli/__init__.py" in names and "macdec_dsl/cli/solve.py" in names
    assert not any(n.startswith(("grammar/", "codegen/", "tests/", "domains/")) for n in names)
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    with zipfile.ZipFile(wheel) as archive:
        assert "macdec = macdec_dsl.cli:app" in archive.read(entry_points).decode()


def test_installed_package_is_the_wheel_not_the_checkout(venv: Path, outside: Path) -> None:
    code = "import macdec_dsl, macdec_dsl.resources as r; print(macdec_dsl.__file__); print(r.grammar_path())"
    proc = _run([venv / "bin" / "python", "-c", code], cwd=outside, env=_clean_env())
    assert proc.returncode == 0, proc.stderr
    package_file, grammar = proc.stdout.split()
    assert Path(package_file).resolve().is_relative_to(venv.resolve())
    assert Path(grammar).resolve().is_relative_to(venv.resolve())


def test_installed_macdec_version(venv: Path, outside: Path) -> None:
    from macdec_dsl import __version__

    proc = _run([venv / "bin" / "macdec", "--version"], cwd=outside, env=_clean_env())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"macdec {__version__}"


def test_installed_macdec_reports_syntax_errors(venv: Path, outside: Path) -> None:
    bad = outside / "bad.mdp"
    bad.write_text("domain bad;\nagents a1 a2;\n", encoding="utf-8")
    proc = _run([venv / "bin" / "macdec", "check", bad.name], cwd=outside, env=_clean_env())
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "bad.mdp:2:11: error: syntax error" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_installed_macdec_checks_dectiger(venv: Path, outside: Path) -> None:
    proc = _run([venv / "bin" / "macdec", "check", "dectiger.mdp"], cwd=outside, env=_clean_env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("ok: dectiger")
