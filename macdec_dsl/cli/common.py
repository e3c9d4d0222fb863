"""Shared plumbing of the ``macdec`` commands: the typer app, exit codes, the error guard, and
the arguments and helpers several commands use."""

from __future__ import annotations

import contextlib
import errno
import functools
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn, ParamSpec, TypeVar

import typer
from rich.console import Console

from .. import __version__
from ..errors import Diagnostic, MacdecError, render_all

P = ParamSpec("P")
R = TypeVar("R")

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 3

HELP = """\
macdec: compile team tasks written in the macdec language into MacDec-POMDP models
(Amato et al., ICRA 2015) for planning with macro-actions.

Examples:

  macdec check domains/dectiger.mdp

  macdec check domains/dectiger.mdp --json

  macdec compile domains/dectiger.mdp

  macdec compile domains/dectiger.mdp -o build/dectiger.model.json --json

  macdec compile ../shared/benchmarks/dpomdp/GridSmall.dpomdp --horizon 3

  macdec solve domains/dectiger.mdp --algorithm o-dp --horizon 3

  macdec simulate domains/dectiger.mdp build/dectiger.policy.json --episodes 100000 --exact

  macdec simulate domains/dectiger.mdp heuristic --trace build/dectiger.trace.jsonl

  macdec import ../shared/benchmarks/dpomdp/dectiger.dpomdp -o build/dectiger.mdp

  macdec export domains/dectiger.mdp -o build/dectiger.dpomdp

Exit codes: 0 ok, 1 errors in the input or the environment (out of memory, an output that
cannot be written), 2 usage error, 3 internal error (set MACDEC_DEBUG=1 for its traceback).
"""

app = typer.Typer(
    name="macdec",
    help=HELP,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


# ---- shared plumbing ----------------------------------------------------------------------------


def debug() -> bool:
    return os.environ.get("MACDEC_DEBUG", "") not in ("", "0")


def stdout() -> Console:
    return Console(file=sys.stdout, highlight=False, soft_wrap=False)


def error(text: str) -> None:
    typer.echo(text, err=True)


OUT_OF_MEMORY_HINTS = {
    "solve_command": "try a lower --max-memory (Monte Carlo evaluation instead of exact), a smaller "
    "--max-trees or --horizon, or --algorithm o-mbdp",
    "simulate_command": "try fewer --episodes, a smaller --horizon, or leave out --exact",
}
"""What to try when a command runs out of memory, by the command's function (others: the default)."""
OUT_OF_MEMORY_DEFAULT = "try a smaller model or horizon, or a machine with more memory"


def out_of_memory_text(exc: MemoryError, command: str) -> str:
    """The two lines ``guarded`` prints when ``command`` raised ``exc`` (not a bug: the model or the
    settings need more memory than there is)."""
    detail = str(exc).splitlines()[0] if str(exc) else "an allocation failed"
    hint = OUT_OF_MEMORY_HINTS.get(command, OUT_OF_MEMORY_DEFAULT)
    return f"macdec: out of memory: {detail}\n({hint})"


def environment_error_text(exc: OSError) -> str | None:
    """The message of an OSError about a file of the user's environment (it names a file: a full
    disk, no permission, a read-only file system, a missing folder...), or None for any other
    OSError, which stays an internal error. Reading the inputs is checked where they are read,
    so what reaches ``guarded`` is writing an output."""
    if exc.filename is None:
        return None
    reason = exc.strerror or (errno.errorcode.get(exc.errno, "") if exc.errno else "") or str(exc)
    return f"macdec: cannot write {os.fsdecode(exc.filename)}: {reason}"


def guarded(func: Callable[P, R]) -> Callable[P, R]:
    """Map a command's failures to exit codes (see the module docstring): bad input, out of memory
    and an output that cannot be written exit 1 with one clear message; a bug exits 3."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except MacdecError as exc:
            error(exc.render())
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except (typer.Exit, typer.Abort, typer.TyperException, KeyboardInterrupt):  # typer's own exits
            raise
        except BrokenPipeError:  # the reader went away (`macdec ... | head`): stop quietly
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())  # so the interpreter's final flush cannot fail
            raise typer.Exit(0) from None
        except MemoryError as exc:  # the model (or the settings) need more memory than there is
            if debug():
                raise
            error(out_of_memory_text(exc, func.__name__))
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except OSError as exc:  # naming a file: the user's disk or permissions; else a bug
            if debug():
                raise
            text = environment_error_text(exc)
            if text is None:
                internal_error(exc)
            error(text)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except Exception as exc:  # anything else is a bug in macdec, not in the user's input
            if debug():
                raise
            internal_error(exc)

    return wrapper


def on_backend(func: Callable[P, R]) -> Callable[P, R]:
    """Run a command on the execution backend of its ``workers`` and ``ray`` options
    (macdec_dsl.backend, docs/scaling.md): started before the command loads its model (a new
    Ray instance warms its workers up meanwhile), closed when the command ends."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        from ..backend import using

        workers, ray = kwargs.get("workers"), kwargs.get("ray")
        with using(workers if isinstance(workers, int) else None, ray if isinstance(ray, str) else None):
            return func(*args, **kwargs)

    return wrapper


def internal_error(exc: BaseException) -> NoReturn:
    """Report a bug in macdec in one short line (the traceback only with MACDEC_DEBUG=1); exit 3."""
    detail = str(exc).splitlines()[0] if str(exc) else ""
    error(f"macdec: internal error: {type(exc).__name__}{': ' + detail if detail else ''}")
    error("(this is a bug in macdec; run again with MACDEC_DEBUG=1 for the traceback)")
    raise typer.Exit(EXIT_INTERNAL) from None


def version_callback(value: bool) -> None:
    if value:
        typer.echo(f"macdec {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", "-V", help="Show the version and exit.", callback=version_callback, is_eager=True
        ),
    ] = False,
) -> None:
    """macdec command line (see ``macdec --help``)."""


def plural(n: int, word: str) -> str:
    return f"{n:,} {word}" if n == 1 else f"{n:,} {word}s"


def diagnostic_json(d: Diagnostic) -> dict[str, Any]:
    data: dict[str, Any] = {"severity": d.severity, "message": d.message, "hint": d.hint}
    if d.span is not None:
        data.update(
            file=d.span.file,
            line=d.span.line,
            column=d.span.column,
            end_line=d.span.end_line,
            end_column=d.span.end_column,
        )
    if d.notes:
        data["notes"] = [
            {"message": n.message}
            | ({} if n.span is None else {"file": n.span.file, "line": n.span.line, "column": n.span.column})
            for n in d.notes
        ]
    return data


def print_json(data: Any) -> None:
    typer.echo(json.dumps(data, indent=2))


# ---- shared options of the model commands -------------------------------------------------------

ModelArg = Annotated[
    Path,
    typer.Argument(
        help="A domain (.mdp), a Dec-POMDP in the MADP format (.dpomdp, .dpomdp.gz) or a compiled model (.json).",
        metavar="MODEL",
        show_default=False,
    ),
]
SeedOpt = Annotated[
    int, typer.Option("--seed", min=0, help="Seed of the random numbers (same seed, same result).")
]


def output_path(output: Path | None, source: Path, suffix: str) -> Path:
    from .. import pipeline

    return output if output is not None else Path("build") / f"{pipeline.model_stem(source)}{suffix}"


def writable_output(path: Path) -> Path:
    """``path``, once it is known that a file can be written there; else a MacdecError (exit 1).

    Called before the long work of a command (planning, simulating, converting), so that an output
    that cannot be written fails at once, not after it: the folder is created if missing, and a
    temporary file is created in it and removed. A path that is a folder is refused. (The write
    itself can still fail later, e.g. when the disk fills up; it then leaves no file behind.)"""
    path = Path(path)
    if path.is_dir():
        raise MacdecError(f"cannot write to {path}: it is a folder")
    _probe_folder(path, path.parent)
    return path


def writable_folder(path: Path) -> Path:
    """``path``, once it is known that files can be written in that folder (created if missing);
    else a MacdecError (exit 1). See :func:`writable_output`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise MacdecError(f"cannot write to {path}: it is a file, not a folder")
    _probe_folder(path, path)
    return path


def _probe_folder(path: Path, folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        where = os.fsdecode(exc.filename) if exc.filename is not None else str(folder)
        raise MacdecError(
            f"cannot write to {path}: cannot create the folder {where} ({exc.strerror or exc})"
        ) from None
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".macdec-probe-", suffix=".tmp")
    except OSError as exc:
        raise MacdecError(
            f"cannot write to {path}: cannot create a file in {folder} ({exc.strerror or exc})"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):  # created but not removable: writable all the same
        os.unlink(probe)


def memory_in_use() -> int | None:
    """The memory the process uses now, in bytes: its resident set size from /proc/self/statm, or
    where there is no /proc the peak resident size (getrusage); None when neither is available."""
    try:
        with open("/proc/self/statm", encoding="ascii") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
    except ImportError:  # Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if sys.platform == "darwin" else int(peak) * 1024  # bytes on macOS, KiB elsewhere


def mib(n_bytes: int | None) -> str:
    """``85 MiB`` (``? MiB`` when unknown)."""
    return "? MiB" if n_bytes is None else f"{n_bytes / 2**20:,.0f} MiB"


def load_model(path: Path, horizon: int | None, settings: list[str] | None = None) -> Any:
    """The model of any model file, with the checker's warnings of a domain shown on stderr;
    ``settings`` are the ``--set NAME=VALUE`` options (a domain file only)."""
    from .. import pipeline

    loaded = pipeline.load_any(path, horizon, settings or ())
    if loaded.warnings:
        error(render_all(loaded.warnings, loaded.sources))
    return loaded.model


def fmt(x: float) -> str:
    return f"{x:.6f}"


def value_text(value: dict[str, Any] | None) -> str:
    if not value:
        return "value unknown"
    if value.get("kind") == "exact":
        return f"{fmt(value['value'])} (exact)"
    return (
        f"{fmt(value['mean'])} ± {fmt(value['ci95'])} (Monte Carlo, 95% CI, {value['episodes']:,} episodes)"
    )


def headline(value: dict[str, Any] | None) -> float | None:
    """The one number of a value record: the exact value or the Monte Carlo mean."""
    if not value:
        return None
    return float(value["value"] if value.get("kind") == "exact" else value["mean"])


# ---- arguments and options of several commands ------------------------------------------------

DomainArg = Annotated[
    Path, typer.Argument(help="The domain file (.mdp).", metavar="DOMAIN", show_default=False)
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]
HorizonOpt = Annotated[
    int | None,
    typer.Option(
        "--horizon",
        min=1,
        help="Horizon in primitive steps \\[default: the model's; 2 for a .dpomdp file, which has none].",
        show_default=False,
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="NAME=VALUE",
        help="Give the domain's parameter NAME (a declaration marked 'param') the value VALUE, over "
        "the default and an instance file's value; repeatable. A list leaves out its braces: "
        "--set agents=r1,r2 --set p_nav=0.8 --set Level=0..5.",
        show_default=False,
    ),
]

WorkersOpt = Annotated[
    int | None,
    typer.Option(
        "--workers",
        min=1,
        help="Worker processes for the parallel parts (simulation batches, planner jobs, --tries) "
        "\\[default: one per core; 1: none]; with --ray auto, the CPUs of a new local Ray instance. "
        "The results do not depend on it.",
        show_default=False,
    ),
]
RayOpt = Annotated[
    str | None,
    typer.Option(
        "--ray",
        metavar="ADDRESS",
        help="Run the parallel parts as Ray tasks: on the cluster at ADDRESS (HOST:6379, "
        "ray://HOST:10001), or 'auto': the cluster RAY_ADDRESS names or `ray start` started on this "
        "machine, else a new local instance (docs/scaling.md; needs pip install 'macdec[ray]').",
        show_default=False,
    ),
]


def set_args(settings: list[str] | None) -> list[str]:
    """The ``--set`` options again, as command-line arguments (for a command to print)."""
    return [arg for setting in settings or [] for arg in ("--set", setting)]


HEURISTIC = "heuristic"
