"""Shared plumbing of the ``macdec`` commands: the typer app, exit codes, the error guard, and
the arguments and helpers several commands use."""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, ParamSpec, TypeVar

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

Exit codes: 0 ok, 1 errors in the input, 2 usage error, 3 internal error
(set MACDEC_DEBUG=1 for its traceback).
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


def guarded(func: Callable[P, R]) -> Callable[P, R]:
    """Map a command's failures to exit codes (see the module docstring)."""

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
        except Exception as exc:  # anything else is a bug in macdec, not in the user's input
            if debug():
                raise
            detail = str(exc).splitlines()[0] if str(exc) else ""
            error(f"macdec: internal error: {type(exc).__name__}{': ' + detail if detail else ''}")
            error("(this is a bug in macdec; run again with MACDEC_DEBUG=1 for the traceback)")
            raise typer.Exit(EXIT_INTERNAL) from None

    return wrapper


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


def load_model(path: Path, horizon: int | None) -> Any:
    """The model of any model file, with the checker's warnings of a domain shown on stderr."""
    from .. import pipeline

    loaded = pipeline.load_any(path, horizon)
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
HEURISTIC = "heuristic"
