"""``macdec compile``: a domain (or a .dpomdp) to a model file, with its sizes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table
from rich.text import Text

from ..errors import MacdecError, render_all
from .common import (
    HorizonOpt,
    JsonOpt,
    SetOpt,
    app,
    error,
    guarded,
    print_json,
    stdout,
    writable_output,
)

CompileInputArg = Annotated[
    Path,
    typer.Argument(
        help="The domain file (.mdp), or a Dec-POMDP in the MADP format (.dpomdp, .dpomdp.gz) to import.",
        metavar="DOMAIN",
        show_default=False,
    ),
]


@app.command("compile")
@guarded
def compile_command(
    domain: CompileInputArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Where to write the compiled model \\[default: build/<stem>.model.json]. Dense tables of "
            "an imported .dpomdp go to an .npz file beside it.",
            show_default=False,
        ),
    ] = None,
    horizon: HorizonOpt = None,
    settings: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Compile a domain file (or import a .dpomdp file) to a solver-ready model file and summarize its sizes.

    Examples:

      macdec compile domains/dectiger.mdp -o build/dectiger.model.json

      macdec compile ../shared/benchmarks/dpomdp/broadcastChannel.dpomdp --horizon 3 --json

      macdec compile domains/warehouse_nocomm.mdp --set agents=r1,r2 -o build/two.model.json
    """
    from .. import pipeline
    from ..model import save_model, tables_path

    if pipeline.model_kind(domain) == "json":
        raise MacdecError(f"{domain} is already a compiled model; compile a domain (.mdp) or a .dpomdp file")
    target = writable_output(
        output if output is not None else Path("build") / f"{pipeline.model_stem(domain)}.model.json"
    )
    loaded = pipeline.load_any(domain, horizon, settings or ())
    if loaded.warnings:
        error(render_all(loaded.warnings, loaded.sources))
    model = loaded.model
    save_model(model, target)
    summary = model.summary()
    extra: dict[str, Any] = {"kind": loaded.kind, "source": str(domain), "output": str(target)}
    if model.tables:
        extra["tables_file"] = str(tables_path(target))
    if as_json:
        print_json({**{k: _json_count(v) for k, v in summary.items()}, **extra})
        return
    _print_summary(summary, target)
    if model.tables:
        stdout().print(Text(f"wrote {tables_path(target)} (dense tables)"))


COUNT_DIGITS = 4000  # counts with more digits are shown as a power of ten (Python prints at most 4,300)


def count_text(n: int) -> str:
    """``n`` with thousands separators, or "about 10^k" when it is too long to print."""
    if isinstance(n, int) and n.bit_length() > COUNT_DIGITS * 3.32:
        return f"about 10^{int(n.bit_length() * math.log10(2)):,}"
    return f"{n:,}"


def _json_count(value: Any) -> Any:
    """A count too long for JSON's printer as its text (see :func:`count_text`)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > COUNT_DIGITS * 3.32:
        return count_text(value)
    return value


def _print_summary(summary: dict[str, Any], target: Path) -> None:
    console = stdout()
    overview = Table(title=Text(f"{summary['domain']}"), show_header=False, title_justify="left")
    overview.add_column("what", style="bold")
    overview.add_column("value", justify="right")
    overview.add_row("agents", Text(", ".join(summary["agents"])))
    overview.add_row("state variables", Text(f"{summary['state_variables']:,}"))
    overview.add_row("states (flat)", Text(count_text(summary["states"])))
    overview.add_row("joint actions", Text(count_text(summary["joint_actions"])))
    overview.add_row("horizon", Text(str(summary["horizon"])))
    overview.add_row("discount", Text(f"{summary['discount']:g}"))
    if "terminal_when" in summary:
        overview.add_row("episode ends when", Text(summary["terminal_when"]))
    for name, value in summary.get("parameters", {}).items():
        overview.add_row(f"parameter {name}", Text(value))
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
