"""``macdec check``: the checker's diagnostics, or the domain's outline."""

from __future__ import annotations

from typing import Any

import typer

from ..errors import MacdecError, render_all
from .common import (
    EXIT_BAD_INPUT,
    DomainArg,
    JsonOpt,
    SetOpt,
    app,
    diagnostic_json,
    error,
    guarded,
    plural,
    print_json,
)


@app.command("check")
@guarded
def check_command(domain: DomainArg, settings: SetOpt = None, as_json: JsonOpt = False) -> None:
    """Parse and check a domain file (or an instance file); report every error with its file:line:col.

    Examples:

      macdec check domains/dectiger.mdp

      macdec check domains/warehouse_nocomm.mdp --set agents=r1,r2
    """
    from .. import pipeline

    sources: dict[str, str] = {}
    loaded: pipeline.Loaded | None = None
    try:
        loaded = pipeline.load(domain, settings or ())
        sources = loaded.sources
        diagnostics = pipeline.check(loaded)
    except MacdecError as exc:
        diagnostics, sources = exc.diagnostics, exc.sources or sources
    errors = pipeline.errors_in(diagnostics)
    if diagnostics:
        error(render_all(diagnostics, sources))
    outline = pipeline.outline(loaded) if loaded is not None and not errors else None
    if as_json:
        result: dict[str, Any] = {
            "ok": not errors,
            "file": str(domain),
            "diagnostics": [diagnostic_json(d) for d in diagnostics],
        }
        if outline is not None:
            result.update(
                domain=outline.domain, agents=outline.agents, state_variables=outline.state_variables
            )
            if outline.parameters:
                result["parameters"] = outline.parameters
        print_json(result)
    if errors:
        raise typer.Exit(EXIT_BAD_INPUT)
    assert outline is not None
    if not as_json:
        typer.echo(
            f"ok: {outline.domain} ({plural(len(outline.agents), 'agent')}, "
            f"{plural(outline.state_variables, 'state variable')})"
        )
        if outline.parameters:
            given = "; ".join(f"{name} = {value}" for name, value in outline.parameters.items())
            typer.echo(f"parameters: {given}")
