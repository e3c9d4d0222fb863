"""``macdec format``: a domain file in the canonical layout (:mod:`macdec_dsl.format`)."""

from __future__ import annotations

from typing import Annotated

import typer

from .common import EXIT_BAD_INPUT, DomainArg, SetOpt, app, error, guarded


@app.command("format")
@guarded
def format_command(
    domain: DomainArg,
    check: Annotated[
        bool,
        typer.Option(
            "--check", help="Print nothing; exit with 1 when the file is not in the canonical layout."
        ),
    ] = False,
    settings: SetOpt = None,
) -> None:
    """Print a domain file (or an instance file) in the canonical layout (2-space indentation,
    minimal parentheses).

    The file itself is formatted, its includes are not spliced in. Comments are not kept, so
    the output is printed, never written over the file. With --set the values are written in:
    as the defaults of the file's own 'param' declarations, or as an instance file's settings.

    Examples:

      macdec format domains/dectiger.mdp --check

      macdec format domains/warehouse_nocomm.mdp --set agents=r1,r2
    """
    from ..format import format_program
    from ..parse import parse, read_source

    text = read_source(domain)
    program = parse(text, str(domain))
    if settings:
        from ..instances import parse_set_options, program_file_settings
        from ..load import load_file

        declared = load_file(domain, settings).declared  # the values are checked here
        program = program_file_settings(program, parse_set_options(settings), declared)
    canonical = format_program(program)
    if check:
        if canonical != text:
            error(f"{domain}: not in the canonical layout (run 'macdec format {domain}' to see it)")
            raise typer.Exit(EXIT_BAD_INPUT)
        return
    typer.echo(canonical, nl=False)
