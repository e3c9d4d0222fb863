"""Bad source text gives one clear, positioned error (exit 1), never an internal error; the
parser is never loaded from a shared (temp-folder) cache.

Each reproducer is data: the file's text, and what the error must say and where.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from macdec_dsl.cli import app

FIXTURES = Path(__file__).parent / "fixtures" / "hardening"
BIG = "1" + "0" * 5000
LEVEL = "domain d;\nagents a, b;\ntype L = 0..99999;\nstate level : L;\ninit level = 99999;\n"

# name -> (file text, message substring, "line:col" of the diagnostic)
REPRODUCERS: dict[str, tuple[str | bytes, str, str]] = {
    "huge horizon": (f"domain d;\nhorizon {BIG};\n", "has 5,001 digits; at most 4,300", "2:9"),
    "huge range bound": (f"domain d;\ntype T = 0..{BIG};\n", "has 5,001 digits", "2:13"),
    "huge negative bound": (f"domain d;\ntype T = -{BIG}..0;\n", "has 5,001 digits", "2:11"),
    "huge constant": (f"domain d;\nconst c = {BIG} + 1;\n", "has 5,001 digits", "2:11"),
    "NUL byte in an include": ('domain d;\ninclude "a\0b.mdp";\n', "embedded null byte", "2:1"),
    "undecodable byte": (b"domain d;\nhorizon 3; // caf\xe9\n", "byte 0xe9 is not valid UTF-8", "2:18"),
    "empty file": ("", "no agents", "1:1"),
    "comment-only file": ("// nothing here\n", "no agents", "1:1"),
    "nested too deeply": (
        "domain d;\nagents a, b;\nconst c = " + "-" * 3000 + "1;\n",
        "nested too deeply",
        "3:",
    ),
    "float literal over 2^53": (
        "domain d;\nagents a, b;\naction wait;\nreward r: -1e308;\n",
        "the number 1e308 is too large for a compiled model",
        "4:12",
    ),
    "integer literal over 2^53": (
        "domain d;\nagents a, b;\naction wait;\nreward r: -9007199254740993;\n",
        "the number 9007199254740993 is too large for a compiled model",
        "4:12",
    ),
    "infinite float literal": (
        "domain d;\nagents a, b;\naction wait;\nreward r: 1e999;\n",
        "the number 1e999 is too large for a compiled model",
        "4:11",
    ),
    "literal over 2^53 in a constant": (
        "domain d;\nagents a, b;\naction wait;\nconst big = 2e16;\nreward r: big;\n",
        "the number 2e16 is too large for a compiled model",
        "4:13",
    ),
    "option reusing an action with parameters": (
        "domain d;\nagents a, b;\ntype Door = {left, right};\naction open(d in Door);\noption open;\n",
        "'open' takes parameters (d in Door); 'option open;' reuses only an action without parameters",
        "5:8",
    ),
    "constant folded over 2^53": (
        "domain d;\nagents a, b;\naction wait;\nconst big = 1e15 * 1e15;\nreward r: big;\n",
        "this expression is the number 1e+30, too large for a compiled model",
        "5:8",
    ),
    "long sum": ("domain d;\nagents a, b;\nconst c = " + "1 + " * 3000 + "1;\n", "nested too deeply", "3:"),
    # integer arithmetic beyond 2^53 (int64 wrapped it around: 8.7e18 reported with exit 0)
    "integer reward over 2^53": (
        LEVEL + "action wait;\nreward r: level * level * level * level;\n",
        "this integer expression can reach 99,996,000,059,999,600,001 in magnitude, more than 2^53",
        "7:11",
    ),
    "integer write over 2^53": (
        LEVEL + "action up { level := min(level * level * level * level, 99999); }\n",
        "this integer expression can reach 99,996,000,059,999,600,001 in magnitude, more than 2^53",
        "6:26",
    ),
    "integer sum over 2^53": (
        LEVEL + "action wait;\nreward r: sum(x in L: level * 1000000);\n",
        "this integer expression can reach 9,999,900,000,000,000 in magnitude, more than 2^53",
        "7:11",
    ),
    "integer constant folded over 2^53": (
        "domain d;\nagents a, b;\naction wait;\nconst big = 4000000000 * 4000000000;\nreward r: big;\n",
        "this integer expression is 16,000,000,000,000,000,000, more than 2^53",
        "4:13",
    ),
    "integer stop condition over 2^53": (
        LEVEL
        + "observe seen : L = level;\naction wait;\n"
        + "option w { policy -> wait; stop when seen * seen * seen * seen > 5; }\n",
        "this integer expression can reach 99,996,000,059,999,600,001 in magnitude, more than 2^53",
        "8:38",
    ),
}


def _check(tmp_path: Path, content: str | bytes) -> tuple[int, str]:
    path = tmp_path / "model.mdp"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(path)])
    return result.exit_code, result.output + (result.stderr if result.stderr_bytes is not None else "")


@pytest.mark.parametrize("name", sorted(REPRODUCERS))
def test_reproducer_is_a_clear_positioned_error(name: str, tmp_path: Path) -> None:
    content, message, position = REPRODUCERS[name]
    code, output = _check(tmp_path, content)
    assert code == 1, output
    assert "Traceback" not in output and "internal error" not in output
    assert message in output
    assert re.search(rf"model\.mdp:{re.escape(position)}\d*: error:", output), output
    assert max(len(line) for line in output.splitlines()) < 300  # nothing huge echoed back


def test_a_number_too_large_is_one_rule_with_one_message() -> None:
    """A literal over 2^53 is reported once, where it is read (not again by the check of folded
    constants), with the hint of the folded case; 2^53 itself is a number a model holds."""
    from macdec_dsl.check import run_checks
    from macdec_dsl.load import load_text

    def errors(reward: str) -> list[str]:
        loaded = load_text(f"domain d;\nagents a, b;\naction wait;\nreward r: {reward};\n", "m.mdp")
        return [f"{d.span.line}:{d.span.column}: {d.message}; {d.hint}" for d in run_checks(loaded) if d.span]

    hint = "numbers in a model go up to 2^53 (9,007,199,254,740,992) in magnitude"
    assert errors("1e308 * 2") == [f"4:11: the number 1e308 is too large for a compiled model; {hint}"]
    assert errors("1e15 * 1e15") == [
        f"4:8: this expression is the number 1e+30, too large for a compiled model; {hint}"
    ]
    assert errors("9007199254740992") == []


def test_nested_too_deeply_points_where_the_limit_is_crossed(tmp_path: Path) -> None:
    code, output = _check(tmp_path, "domain d;\nagents a, b;\nconst c = " + "-" * 3000 + "1;\n")
    assert code == 1
    column = int(re.search(r"model\.mdp:3:(\d+):", output).group(1))  # type: ignore[union-attr]
    assert 100 < column < 3000  # inside the run of '-', not at its start or the file's start


@pytest.mark.parametrize("name", ["undecodable.mdp", "empty.mdp", "comment_only.mdp"])
def test_fixture_files_are_positioned(name: str) -> None:
    result = CliRunner().invoke(app, ["check", str(FIXTURES / name)])
    assert result.exit_code == 1
    assert re.search(rf"{re.escape(name)}:\d+:\d+: error:", result.output + result.stderr)


def test_long_line_is_cut_around_the_caret(tmp_path: Path) -> None:
    code, output = _check(tmp_path, "domain d; const c = 1;" + " " * 200_000 + "@ ;\n")
    assert code == 1
    source, caret = [line for line in output.splitlines() if " | " in line][:2]
    assert source.startswith(" 1 | ...") and "@" in source
    assert len(source) < 120 and caret.index("^") == source.index("@")


def test_long_name_is_cut_in_message_and_line(tmp_path: Path) -> None:
    code, output = _check(
        tmp_path, "domain d;\nagents a, b;\naction wait;\nreward r: " + "x" * 100_000 + ";\n"
    )
    assert code == 1 and "..." in output
    assert max(len(line) for line in output.splitlines()) < 300


def test_render_window_keeps_short_lines() -> None:
    from macdec_dsl.errors import _window

    assert _window("abc", 1, 1) == ("abc", 1, 1)
    shown, start, width = _window("x" * 50 + "ERR" + "y" * 500, 50, 3)
    assert shown[start : start + width] == "ERR" and shown.endswith("...")


_AUDIT = textwrap.dedent(
    """
    import json, sys
    opened = []
    def hook(event, args):
        if event == "open" and isinstance(args[0], (str, bytes)):
            opened.append(args[0] if isinstance(args[0], str) else args[0].decode(errors="replace"))
        if event == "pickle.find_class":
            opened.append("PICKLE:" + str(args))
    sys.addaudithook(hook)
    import macdec_dsl.parse as p
    p._parser()
    p.parse(open(sys.argv[1], encoding="utf-8").read(), "x.mdp")
    print(json.dumps(opened))
    """
)


def _opened_at_startup(cache_home: Path) -> list[str]:
    domain = Path(__file__).parent / "fixtures" / "all_constructs.mdp"
    env = {**os.environ, "XDG_CACHE_HOME": str(cache_home)}
    env.pop("MACDEC_NO_CACHE", None)
    out = subprocess.run(
        [sys.executable, "-c", _AUDIT, str(domain)], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.splitlines()[-1])


def test_no_shared_cache_is_read_at_startup(tmp_path: Path) -> None:
    import tempfile

    cache_home = tmp_path / "cache"
    for _ in range(2):  # the first run builds and saves the cache, the second one loads it
        opened = _opened_at_startup(cache_home)
        assert not [f for f in opened if f.startswith("PICKLE:")]
        # lark's shared cache is a file right in the temp folder (.lark_cache_*.tmp); files
        # further down (a checkout or a virtualenv that lives under /tmp) are not shared caches
        temp = os.path.realpath(tempfile.gettempdir())
        shared = [f for f in opened if os.path.dirname(os.path.realpath(f)) == temp]
        assert not [f for f in shared if "lark" in os.path.basename(f)], shared
    cached = list((cache_home / "macdec").glob("parser-*.json"))
    assert len(cached) == 1 and any(str(cached[0]) == f for f in opened)
    if hasattr(os, "getuid"):
        assert (cache_home / "macdec").stat().st_mode & 0o077 == 0
        assert cached[0].stat().st_mode & 0o077 == 0


def test_lark_is_built_without_its_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import lark

    from macdec_dsl import parse

    seen: list[object] = []
    real = lark.Lark.__init__

    def spy(self: lark.Lark, *args: object, **kwargs: object) -> None:
        seen.append(kwargs.get("cache", False))
        real(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(lark.Lark, "__init__", spy)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    parse.build_parser()
    parse.build_parser(strict=True)
    assert seen and all(c is False for c in seen)


def test_untrusted_or_damaged_cache_is_not_used(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from macdec_dsl import parse

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    parse.build_parser()
    (cached,) = (tmp_path / "macdec").glob("parser-*.json")
    text = "domain d; agents a, b;"
    cached.write_text("{not json", encoding="utf-8")
    assert parse.build_parser().parse(text) == parse.build_parser(strict=True).parse(text)
    if hasattr(os, "getuid"):
        parse.build_parser()  # rebuilt and saved again
        (tmp_path / "macdec").chmod(0o777)  # a folder others can write: its cache is not read
        assert parse._load_cached(tmp_path / "macdec", "x" * 64) is None


def test_compile_prints_counts_longer_than_python_prints() -> None:
    """A flat state count of thousands of digits (1,520 variables of 100,000 values) is shown as
    a power of ten, in the table and in --json, instead of Python's 4,300-digit ValueError."""
    from macdec_dsl.cli.compile import _json_count, count_text

    huge = 100_000**1520 * 2
    assert count_text(huge) == "about 10^7,600"
    assert _json_count(huge) == "about 10^7,600"
    assert count_text(12_345) == "12,345" and _json_count(12_345) == 12_345
    assert _json_count(True) is True


@pytest.mark.parametrize(
    "args",
    [
        ["check", "{big}"],
        ["solve", "{tiger}", "--horizon", "1000000000", "-o", "{out}"],
        ["simulate", "{tiger}", "heuristic", "--horizon", "100001"],
    ],
)
def test_a_horizon_over_the_limit_is_refused_at_once(args: list[str], tmp_path: Path) -> None:
    """Item 4's first budget: horizon 10^9 was minutes of work; now every command refuses a
    horizon over MAX_HORIZON before doing any, with the limit in the message."""
    from typer.testing import CliRunner

    from macdec_dsl.cli import app
    from macdec_dsl.model import MAX_HORIZON

    tiger = Path(__file__).resolve().parent.parent / "domains" / "dectiger.mdp"
    big = tmp_path / "big.mdp"
    big.write_text(
        tiger.read_text(encoding="utf-8").replace("horizon 3;", "horizon 1000000000;"), encoding="utf-8"
    )
    argv = [a.format(big=big, tiger=tiger, out=tmp_path / "p.json") for a in args]
    result = CliRunner().invoke(app, argv)
    assert result.exit_code == 1, result.output
    assert f"over the limit of {MAX_HORIZON:,} primitive steps" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "p.json").exists()
    if args[0] == "check":
        assert f"{big}:7:9: error" in result.output


def test_a_team_over_the_limit_is_refused_at_its_first_extra_agent(tmp_path: Path) -> None:
    """20,000 agents ran for minutes; now the agent past MAX_AGENTS is an error, with its position."""
    from typer.testing import CliRunner

    from macdec_dsl.cli import app
    from macdec_dsl.symbols import MAX_AGENTS

    tiger = Path(__file__).resolve().parent.parent / "domains" / "dectiger.mdp"
    names = ", ".join(f"a{i}" for i in range(MAX_AGENTS + 10))
    many = tmp_path / "many.mdp"
    many.write_text(
        tiger.read_text(encoding="utf-8").replace("agents a1, a2;", f"agents {names};"), encoding="utf-8"
    )
    result = CliRunner().invoke(app, ["check", str(many)])
    assert result.exit_code == 1, result.output
    column = len("agents ") + len(", ".join(f"a{i}" for i in range(MAX_AGENTS))) + 3
    assert (
        f"{many}:10:{column}: error: the domain declares {MAX_AGENTS + 10:,} agents; at most {MAX_AGENTS:,}"
        in (result.output)
    )
