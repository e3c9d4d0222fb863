"""The command line where the environment fails, not the input: progress without a terminal
(one plain line per level, with the seconds and the memory in use; notes; ``--quiet``), an
output that cannot be written (checked before the long work), out of memory and a full disk
(exit 1 with a clear message, no half-written file)."""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import typer
from test_cli_solve import TIGER_H3, TINY_DPOMDP  # the same tiny two-agent .dpomdp
from typer.testing import CliRunner, Result

from macdec_dsl import pipeline
from macdec_dsl import solve as solve_module
from macdec_dsl.cli import app, common
from macdec_dsl.cli import solve as solve_cli
from macdec_dsl.errors import MacdecError
from macdec_dsl.model import write_atomic
from macdec_dsl.policy import load_policy

runner = CliRunner()


# one progress line of O-DP on Dec-Tiger (two agents, no value before the end)
ODP_LINE = re.compile(
    r"^o-dp h=(?P<h>\d+): level (?P<level>\d+)/(?P<levels>\d+) · trees kept (?P<t1>[\d,]+), (?P<t2>[\d,]+)"
    r" · best value — · (?P<seconds>\d+\.\d\d) s · (?P<mib>[\d,]+) MiB$"
)
NO_PROC = not Path("/proc/self/statm").exists()


def invoke(*args: str | Path, env: dict[str, str] | None = None) -> Result:
    return runner.invoke(app, [str(a) for a in args], env=env)


@pytest.fixture(autouse=True)
def plain_stderr(monkeypatch: pytest.MonkeyPatch) -> None:
    """No variable that makes rich treat a pipe as a terminal, and no tracebacks instead of messages."""
    for name in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "MACDEC_DEBUG"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def dectiger(domains_dir: Path) -> Path:
    return domains_dir / "dectiger.mdp"


@pytest.fixture
def events(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """The progress events the planner sends during `macdec solve` (the real solve runs)."""
    seen: list[dict[str, Any]] = []
    real = solve_module.solve

    def spy(*args: Any, progress: Callable[[dict[str, Any]], None] | None = None, **kwargs: Any) -> Any:
        assert progress is not None

        def record(event: dict[str, Any]) -> None:
            seen.append(dict(event))
            progress(event)

        return real(*args, progress=record, **kwargs)

    monkeypatch.setattr(solve_module, "solve", spy)
    return seen


@pytest.fixture
def no_planner(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The planner and the model loaders, each recording that it was called (the tests assert never)."""
    called: list[str] = []

    def fail(name: str) -> Callable[..., Any]:
        def run(*args: object, **kwargs: object) -> Any:
            called.append(name)
            raise AssertionError(f"{name} ran although the output cannot be written")

        return run

    monkeypatch.setattr(solve_module, "solve", fail("solve"))
    monkeypatch.setattr(pipeline, "load_any", fail("load_any"))
    monkeypatch.setattr("macdec_dsl.dpomdp.read.load_dpomdp_text", fail("load_dpomdp_text"))
    return called


def progress_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if ODP_LINE.match(line)]


# ---- progress without a terminal -----------------------------------------------------------------


def test_progress_line_format(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(solve_cli, "memory_in_use", lambda: 85 * 2**20 + 12345)
    with solve_cli._SolveProgress("o-mbdp", 10) as progress:
        assert progress.bar is None  # stderr is not a terminal
        progress({"note": "evaluation: exact (the flat model has 2 states)"})
        progress(
            {
                "algorithm": "o-mbdp",
                "level": 3,
                "levels": 10,
                "trees": [5, 5],
                "value": None,
                "elapsed": 0.4213,
            }
        )
        progress(
            {
                "algorithm": "o-mbdp",
                "level": 4,
                "levels": 10,
                "trees": [5, 1234],
                "value": -3.5,
                "elapsed": 1.0,
            }
        )
        progress(
            {"algorithm": "o-mbdp", "level": 5, "levels": 10, "trees": [5, 5], "value": -7.0, "elapsed": 2.5}
        )
        progress({"algorithm": "o-mbdp", "level": 1, "levels": 2, "trees": [2, 2], "value": None, "elapsed": 0.1,
                  "fallback": "o-mbdp"})  # fmt: skip
        progress({"algorithm": "o-mbdp", "level": 2, "levels": 10, "trees": [1], "value": None, "elapsed": 3.0,
                  "try": 2, "tries": 5, "note": "try 2 of 5: seed 1"})  # fmt: skip
        progress({"level": 6, "trees": [], "note": "evaluation: Monte Carlo (10,000 episodes)"})
    captured = capsys.readouterr()
    assert captured.out == ""
    assert (
        captured.err.splitlines()
        == [
            "evaluation: exact (the flat model has 2 states)",
            "o-mbdp h=10: level 3/10 · trees kept 5, 5 · best value — · 0.42 s · 85 MiB",
            "o-mbdp h=10: level 4/10 · trees kept 5, 1,234 · best value -3.500000 · 1.00 s · 85 MiB",
            "o-mbdp h=10: level 5/10 · trees kept 5, 5 · best value -3.500000 · 2.50 s · 85 MiB",  # the best so far
            "o-dp → o-mbdp h=10: level 1/2 · trees kept 2, 2 · best value -3.500000 · 0.10 s · 85 MiB",
            "try 2 of 5: seed 1",
            "o-mbdp try 2/5 h=10: level 2/10 · trees kept 1 · best value -3.500000 · 3.00 s · 85 MiB",
            "evaluation: Monte Carlo (10,000 episodes)",
            # missing keys: the planner's algorithm, the horizon as levels; no trees, no seconds
            "o-mbdp h=10: level 6/10 · best value -3.500000 · 85 MiB",
        ]
    )


def test_progress_quiet_prints_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    with solve_cli._SolveProgress("o-dp", 3, quiet=True) as progress:
        progress({"note": "evaluation: exact"})
        progress(
            {"algorithm": "o-dp", "level": 2, "levels": 3, "trees": [27, 27], "value": 1.5, "elapsed": 0.2}
        )
    assert progress.best == 1.5  # still tracked
    assert capsys.readouterr() == ("", "")


@pytest.mark.skipif(NO_PROC, reason="no /proc/self/statm")
def test_memory_in_use_is_the_resident_size() -> None:
    with open("/proc/self/statm", encoding="ascii") as handle:
        resident = int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    used = common.memory_in_use()
    assert used is not None and 2**20 < used
    assert abs(used - resident) < 64 * 2**20  # the same reading, a moment later
    assert common.mib(85 * 2**20) == "85 MiB" and common.mib(3 * 2**30) == "3,072 MiB"
    assert common.mib(None) == "? MiB"


def test_memory_in_use_without_proc(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins
    import resource

    real_open = builtins.open

    def no_proc(file: Any, *args: Any, **kwargs: Any) -> Any:
        if str(file).startswith("/proc/"):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", no_proc)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    expected = peak if sys.platform == "darwin" else peak * 1024
    assert common.memory_in_use() == expected


def test_cli_solve_prints_one_line_per_level(
    dectiger: Path, tmp_path: Path, events: list[dict[str, Any]]
) -> None:
    out = tmp_path / "tiger.policy.json"
    result = invoke("solve", dectiger, "--algorithm", "o-dp", "--horizon", "3", "-o", out, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["value"] == pytest.approx(TIGER_H3, abs=1e-6)  # stdout stays JSON
    lines = result.stderr.splitlines()
    assert len(lines) == len(events) >= 1  # one line per event, nothing else
    for line, event in zip(lines, events, strict=True):
        match = ODP_LINE.match(line)
        assert match is not None, line
        assert match["h"] == "3" and match["levels"] == "3"
        assert int(match["level"]) == event["level"]
        assert [int(match["t1"].replace(",", "")), int(match["t2"].replace(",", ""))] == event["trees"]
        assert match["seconds"] == f"{event['elapsed']:.2f}"
        assert int(match["mib"].replace(",", "")) > 0
    levels = [int(ODP_LINE.match(line)["level"]) for line in lines]  # type: ignore[index]
    assert levels == sorted(set(levels)) and levels[-1] == 3  # increasing, ends at the last level
    assert load_policy(out).value == json.loads(result.stdout)["evaluation"]


def test_cli_solve_prints_the_planners_notes(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = solve_module.solve

    def announcing(*args: Any, progress: Callable[[dict[str, Any]], None], **kwargs: Any) -> Any:
        progress({"note": "evaluation: exact (2 states, 9 joint actions)"})
        policy = real(*args, progress=progress, **kwargs)
        progress({"note": "evaluated in 0.01 s"})
        return policy

    monkeypatch.setattr(solve_module, "solve", announcing)
    result = invoke("solve", dectiger, "-a", "o-dp", "--horizon", "2", "-o", tmp_path / "p.json")
    assert result.exit_code == 0, result.output
    lines = result.stderr.splitlines()
    assert lines[0] == "evaluation: exact (2 states, 9 joint actions)"
    assert lines[-1] == "evaluated in 0.01 s"
    assert progress_lines(result.stderr) == lines[1:-1]
    assert ODP_LINE.match(lines[-2])["level"] == "2"  # type: ignore[index]
    assert "evaluation" not in result.stdout and "level" not in result.stdout


@pytest.mark.parametrize("flag", ["--quiet", "-q"])
def test_cli_solve_quiet_prints_nothing_on_stderr(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flag: str
) -> None:
    real = solve_module.solve
    sent: list[dict[str, Any]] = []

    def announcing(*args: Any, progress: Callable[[dict[str, Any]], None], **kwargs: Any) -> Any:
        def record(event: dict[str, Any]) -> None:
            sent.append(event)
            progress(event)

        record({"note": "evaluation: exact"})
        return real(*args, progress=record, **kwargs)

    monkeypatch.setattr(solve_module, "solve", announcing)
    out = tmp_path / "p.json"
    result = invoke("solve", dectiger, "-a", "o-dp", "--horizon", "3", "-o", out, flag, "--json")
    assert result.exit_code == 0, result.output
    assert len(sent) >= 2  # the note and at least one level were sent, and not shown
    assert result.stderr == ""
    assert json.loads(result.stdout)["value"] == pytest.approx(TIGER_H3, abs=1e-6)
    assert load_policy(out).planner["name"] == "o-dp"


def test_quiet_still_shows_errors(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "never.json"
    result = invoke("solve", dectiger, "-a", "o-dp", "--horizon", "5", "-o", out, "-q")
    assert result.exit_code == 1
    assert "o-mbdp" in result.stderr and "error" in result.stderr
    assert not out.exists()


def test_subprocess_progress_on_a_pipe(repo_root: Path, tmp_path: Path) -> None:
    """A real process whose stderr is a pipe (as under CI, nohup or `2> log`)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MACDEC_DEBUG", "FORCE_COLOR", "TTY_COMPATIBLE")}
    out = tmp_path / "tiger2.policy.json"
    proc = subprocess.run(
        [sys.executable, "-m", "macdec_dsl", "solve", str(repo_root / "domains" / "dectiger.mdp"),
         "--algorithm", "o-dp", "--horizon", "2", "-o", str(out), "--json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["value"] == pytest.approx(-4.0)
    lines = proc.stderr.splitlines()
    assert lines and all(ODP_LINE.match(line) for line in lines), proc.stderr
    last = ODP_LINE.match(lines[-1])
    assert last is not None and (last["level"], last["levels"], last["t1"], last["t2"]) == (
        "2",
        "2",
        "27",
        "27",
    )
    assert "\x1b" not in proc.stderr  # no terminal control codes in a log


# ---- an output that cannot be written: refused before the work ---------------------------------


@pytest.mark.skipif(NO_PROC, reason="no /proc")
def test_solve_to_proc_fails_at_once(dectiger: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    called: list[str] = []
    monkeypatch.setattr(solve_module, "solve", lambda *a, **k: called.append("solve"))
    result = invoke("solve", dectiger, "-o", "/proc/x.json")
    assert result.exit_code == 1, result.output
    assert result.stderr == (
        "error: cannot write to /proc/x.json: cannot create a file in /proc (No such file or directory)\n"
    )
    assert called == []  # the planner never ran
    assert not Path("/proc/x.json").exists()
    assert result.stdout == ""


def test_solve_to_a_folder_fails_at_once(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    called: list[str] = []
    monkeypatch.setattr(solve_module, "solve", lambda *a, **k: called.append("solve"))
    folder = tmp_path / "out"
    folder.mkdir()
    result = invoke("solve", dectiger, "-o", folder)
    assert result.exit_code == 1, result.output
    assert result.stderr == f"error: cannot write to {folder}: it is a folder\n"
    assert called == []  # the planner never ran
    assert folder.is_dir() and list(folder.iterdir()) == []


def test_solve_below_a_file_fails_at_once(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    called: list[str] = []
    monkeypatch.setattr(solve_module, "solve", lambda *a, **k: called.append("solve"))
    blocker = tmp_path / "file"
    blocker.write_text("not a folder\n", encoding="utf-8")
    result = invoke("solve", dectiger, "-o", blocker / "sub" / "p.json")
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith(
        f"error: cannot write to {blocker / 'sub' / 'p.json'}: cannot create the folder"
    )
    assert "Not a directory" in result.stderr or "File exists" in result.stderr
    assert called == []
    assert blocker.read_text(encoding="utf-8") == "not a folder\n"


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (["compile", "{dectiger}", "-o", "{bad}"], "folder"),
        (["export", "{dectiger}", "-o", "{bad}"], "folder"),
        (["import", "{tiny}", "-o", "{bad}"], "folder"),
        (["simulate", "{dectiger}", "heuristic", "--trace", "{bad}"], "folder"),
        (["simulate", "{dectiger}", "heuristic", "--timeline", "{bad}"], "folder"),
        (["render", "heuristic", "--model", "{dectiger}", "-o", "{bad}"], "folder"),
        (["codegen", "heuristic", "--model", "{dectiger}", "-o", "{file}"], "file"),
    ],
)
def test_every_command_checks_its_output_first(
    command: list[str], reason: str, dectiger: Path, tmp_path: Path, no_planner: list[str]
) -> None:
    tiny = tmp_path / "tiny.dpomdp"
    tiny.write_text(TINY_DPOMDP, encoding="utf-8")
    bad = tmp_path / "existing"
    bad.mkdir()
    file = tmp_path / "a-file"
    file.write_text("x\n", encoding="utf-8")
    args = [a.format(dectiger=dectiger, tiny=tiny, bad=bad, file=file) for a in command]
    result = invoke(*args)
    assert result.exit_code == 1, result.output
    target = bad if reason == "folder" else file
    expected = "it is a folder" if reason == "folder" else "it is a file, not a folder"
    assert result.stderr == f"error: cannot write to {target}: {expected}\n"
    assert no_planner == []  # nothing was loaded, converted or planned
    assert list(bad.iterdir()) == [] and file.read_text(encoding="utf-8") == "x\n"


def test_writable_output_creates_the_folders_and_leaves_no_probe(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "p.json"
    assert common.writable_output(target) == target
    assert (tmp_path / "a" / "b").is_dir()
    assert list((tmp_path / "a" / "b").iterdir()) == []  # the probe file is gone
    assert not target.exists()
    assert common.writable_folder(tmp_path / "c") == tmp_path / "c"
    assert list((tmp_path / "c").iterdir()) == []
    with pytest.raises(MacdecError, match="it is a folder"):
        common.writable_output(tmp_path / "c")


# ---- out of memory, a full disk: exit 1 with a clear message ------------------------------------


def test_solve_out_of_memory_is_not_a_bug(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def huge(*args: object, **kwargs: object) -> None:
        raise MemoryError(
            "Unable to allocate 9.13 GiB for an array with shape (49, 400, 250, 250) and data type float64"
        )

    monkeypatch.setattr(solve_module, "solve", huge)
    out = tmp_path / "never.json"
    result = invoke("solve", dectiger, "-o", out)
    assert result.exit_code == 1
    lines = result.stderr.splitlines()
    assert lines[0] == (
        "macdec: out of memory: Unable to allocate 9.13 GiB for an array with shape (49, 400, 250, 250) "
        "and data type float64"
    )
    assert lines[1].startswith("(try a lower --max-memory") and "--max-trees" in lines[1]
    assert len(lines) == 2 and "internal error" not in result.stderr and "Traceback" not in result.output
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_out_of_memory_in_another_command(dectiger: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def huge(*args: object, **kwargs: object) -> None:
        raise MemoryError

    monkeypatch.setattr("macdec_dsl.simulate.simulate", huge)
    result = invoke("simulate", dectiger, "heuristic", "--episodes", "10")
    assert result.exit_code == 1
    assert result.stderr.splitlines() == [
        "macdec: out of memory: an allocation failed",
        f"({common.OUT_OF_MEMORY_HINTS['simulate_command']})",
    ]


class _FullDisk:
    """A file whose writes stop halfway with ENOSPC, like a disk filling up."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle

    def __enter__(self) -> _FullDisk:
        return self

    def __exit__(self, *exc: object) -> None:
        self.handle.close()

    def write(self, data: bytes) -> int:
        self.handle.write(data[: len(data) // 2])
        self.handle.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_solve_on_a_full_disk_exits_1_and_leaves_no_file(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_fdopen = os.fdopen
    monkeypatch.setattr("macdec_dsl.model.os.fdopen", lambda fd, *a, **k: _FullDisk(real_fdopen(fd, *a, **k)))
    out = tmp_path / "p" / "tiger.policy.json"
    out.parent.mkdir()
    out.write_text("the previous policy\n", encoding="utf-8")
    result = invoke("solve", dectiger, "-a", "o-dp", "--horizon", "2", "-o", out, "--quiet")
    assert result.exit_code == 1, result.output
    assert result.stderr == f"macdec: cannot write {out}: No space left on device\n"
    assert result.stdout == ""
    assert out.read_text(encoding="utf-8") == "the previous policy\n"  # left as it was
    assert sorted(p.name for p in out.parent.iterdir()) == ["tiger.policy.json"]  # no temp file


def test_write_atomic_names_the_target_and_cleans_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_fdopen = os.fdopen
    monkeypatch.setattr("macdec_dsl.model.os.fdopen", lambda fd, *a, **k: _FullDisk(real_fdopen(fd, *a, **k)))
    target = tmp_path / "x.txt"
    with pytest.raises(OSError) as info:
        write_atomic(target, "some text\n")
    assert (info.value.errno, info.value.filename) == (errno.ENOSPC, str(target))
    assert list(tmp_path.iterdir()) == []


def _run_guarded(exc: BaseException) -> int:
    @common.guarded
    def command() -> None:
        raise exc

    try:
        command()
    except typer.Exit as stop:
        return stop.exit_code
    raise AssertionError("guarded did not exit")


@pytest.mark.parametrize(
    ("exc", "code", "message"),
    [
        (PermissionError(errno.EACCES, "Permission denied", "out/p.json"), 1, "macdec: cannot write out/p.json: Permission denied"),
        (OSError(errno.EROFS, "Read-only file system", "/mnt/p.json"), 1, "macdec: cannot write /mnt/p.json: Read-only file system"),
        (FileNotFoundError(errno.ENOENT, "No such file or directory", "gone/p.svg"), 1, "macdec: cannot write gone/p.svg: No such file or directory"),
        (OSError(errno.EIO, "Input/output error"), 3, "macdec: internal error: OSError: [Errno 5] Input/output error"),
        (ConnectionResetError("reset"), 3, "macdec: internal error: ConnectionResetError: reset"),
    ],
)  # fmt: skip
def test_guarded_os_errors(exc: OSError, code: int, message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert _run_guarded(exc) == code
    assert capsys.readouterr().err.splitlines()[0] == message


def test_guarded_memory_error_with_debug_keeps_the_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MACDEC_DEBUG", "1")
    with pytest.raises(MemoryError):
        _run_guarded(MemoryError("big"))
