"""The ``macdec`` command line: a thin typer layer over :mod:`macdec_dsl.pipeline`.

Every command is one function registered on :data:`app` and wrapped by :func:`_guarded`,
which turns failures into exit codes the same way for all of them:

* 0 success; 1 bad input (a :class:`MacdecError`, rendered with file:line:col to stderr);
* 2 usage error (typer/click's own);
* 3 internal error: one short line, the traceback only with ``MACDEC_DEBUG=1``.

A new command (simulate, solve, codegen, import, export, render) is a new function with
``@app.command(...)`` and ``@_guarded`` that calls one pipeline function and prints its result.
"""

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
from rich.table import Table
from rich.text import Text

from . import __version__
from .errors import Diagnostic, MacdecError, render_all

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


def _debug() -> bool:
    return os.environ.get("MACDEC_DEBUG", "") not in ("", "0")


def _stdout() -> Console:
    return Console(file=sys.stdout, highlight=False, soft_wrap=False)


def _error(text: str) -> None:
    typer.echo(text, err=True)


def _guarded(func: Callable[P, R]) -> Callable[P, R]:
    """Map a command's failures to exit codes (see the module docstring)."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except MacdecError as exc:
            _error(exc.render())
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except (typer.Exit, typer.Abort, typer.TyperException, KeyboardInterrupt):  # typer's own exits
            raise
        except Exception as exc:  # anything else is a bug in macdec, not in the user's input
            if _debug():
                raise
            detail = str(exc).splitlines()[0] if str(exc) else ""
            _error(f"macdec: internal error: {type(exc).__name__}{': ' + detail if detail else ''}")
            _error("(this is a bug in macdec; run again with MACDEC_DEBUG=1 for the traceback)")
            raise typer.Exit(EXIT_INTERNAL) from None

    return wrapper


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"macdec {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", "-V", help="Show the version and exit.", callback=_version_callback, is_eager=True
        ),
    ] = False,
) -> None:
    """macdec command line (see ``macdec --help``)."""


def _plural(n: int, word: str) -> str:
    return f"{n:,} {word}" if n == 1 else f"{n:,} {word}s"


def _diagnostic_json(d: Diagnostic) -> dict[str, Any]:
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


def _print_json(data: Any) -> None:
    typer.echo(json.dumps(data, indent=2))


# ---- macdec check -------------------------------------------------------------------------------

DomainArg = Annotated[
    Path, typer.Argument(help="The domain file (.mdp).", metavar="DOMAIN", show_default=False)
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]


@app.command("check")
@_guarded
def check_command(domain: DomainArg, as_json: JsonOpt = False) -> None:
    """Parse and check a domain file; report every error with its file:line:col.

    Example: macdec check domains/dectiger.mdp
    """
    from . import pipeline

    sources: dict[str, str] = {}
    loaded: pipeline.Loaded | None = None
    try:
        loaded = pipeline.load(domain)
        sources = loaded.sources
        diagnostics = pipeline.check(loaded)
    except MacdecError as exc:
        diagnostics, sources = exc.diagnostics, exc.sources or sources
    errors = pipeline.errors_in(diagnostics)
    if diagnostics:
        _error(render_all(diagnostics, sources))
    outline = pipeline.outline(loaded) if loaded is not None and not errors else None
    if as_json:
        result: dict[str, Any] = {
            "ok": not errors,
            "file": str(domain),
            "diagnostics": [_diagnostic_json(d) for d in diagnostics],
        }
        if outline is not None:
            result.update(
                domain=outline.domain, agents=outline.agents, state_variables=outline.state_variables
            )
        _print_json(result)
    if errors:
        raise typer.Exit(EXIT_BAD_INPUT)
    assert outline is not None
    if not as_json:
        typer.echo(
            f"ok: {outline.domain} ({_plural(len(outline.agents), 'agent')}, "
            f"{_plural(outline.state_variables, 'state variable')})"
        )


# ---- macdec compile -----------------------------------------------------------------------------


@app.command("compile")
@_guarded
def compile_command(
    domain: DomainArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Where to write the compiled model [default: build/<stem>.model.json].",
            show_default=False,
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Compile a domain file to a solver-ready model file and summarize its sizes.

    Example: macdec compile domains/dectiger.mdp -o build/dectiger.model.json
    """
    from . import pipeline
    from .model import save_model

    loaded = pipeline.load(domain)
    warnings = pipeline.ensure_valid(loaded)
    if warnings:
        _error(render_all(warnings, loaded.sources))
    model = pipeline.compile_domain(loaded)
    target = output if output is not None else Path("build") / f"{domain.stem}.model.json"
    save_model(model, target)
    summary = model.summary()
    if as_json:
        _print_json({**summary, "output": str(target)})
        return
    _print_summary(summary, target)


def _print_summary(summary: dict[str, Any], target: Path) -> None:
    console = _stdout()
    overview = Table(title=Text(f"{summary['domain']}"), show_header=False, title_justify="left")
    overview.add_column("what", style="bold")
    overview.add_column("value", justify="right")
    overview.add_row("agents", Text(", ".join(summary["agents"])))
    overview.add_row("state variables", Text(f"{summary['state_variables']:,}"))
    overview.add_row("states (flat)", Text(f"{summary['states']:,}"))
    overview.add_row("joint actions", Text(f"{summary['joint_actions']:,}"))
    overview.add_row("horizon", Text(str(summary["horizon"])))
    overview.add_row("discount", Text(f"{summary['discount']:g}"))
    console.print(overview)

    agents = Table(title="agents", title_justify="left")
    agents.add_column("agent")
    agents.add_column("|A_i| actions", justify="right")
    agents.add_column("|Ω_i| observations", justify="right")
    agents.add_column("options", justify="right")
    for entry in summary["per_agent"]:
        agents.add_row(
            Text(entry["agent"]),
            Text(f"{entry['actions']:,}"),
            Text(f"{entry['observations']:,}"),
            Text(f"{len(entry['options']):,}"),
        )
    console.print(agents)

    options = Table(title="options", title_justify="left")
    options.add_column("agent")
    options.add_column("option")
    options.add_column("terminal observations", justify="right")
    for entry in summary["per_agent"]:
        for option in entry["options"]:
            options.add_row(
                Text(entry["agent"]), Text(option["name"]), Text(f"{option['terminal_observations']:,}")
            )
    console.print(options)
    console.print(Text(f"wrote {target}"))
