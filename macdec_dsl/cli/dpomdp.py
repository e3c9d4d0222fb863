"""``macdec import`` and ``macdec export``: the MADP Toolbox's .dpomdp format."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ..errors import MacdecError
from .common import (
    HorizonOpt,
    JsonOpt,
    ModelArg,
    SetOpt,
    app,
    error,
    guarded,
    load_model,
    output_path,
    plural,
    print_json,
    writable_output,
)

VERIFY_BUDGET = 1e8
"""``macdec import`` verifies by default when :meth:`Converted.compile_cost` is at most this."""


@app.command("import")
@guarded
def import_command(
    source: Annotated[
        Path,
        typer.Argument(
            help="A Dec-POMDP in the MADP Toolbox format (.dpomdp, .dpomdp.gz).",
            metavar="DPOMDP",
            show_default=False,
        ),
    ],
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Where to write the domain \\[default: build/<stem>.mdp].",
            show_default=False,
        ),
    ] = None,
    horizon: Annotated[
        int,
        typer.Option(
            "--horizon", min=1, help="The horizon written into the domain (a .dpomdp file has none)."
        ),
    ] = 2,
    name: Annotated[
        str | None,
        typer.Option("--name", help="Domain name \\[default: the file's stem].", show_default=False),
    ] = None,
    verify: Annotated[
        bool | None,
        typer.Option(
            "--verify/--no-verify",
            help="Compile the written text and check that its tensors equal the file's \\[default: when "
            "that takes a few seconds at most].",
            show_default=False,
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Turn a .dpomdp file into readable macdec language text that compiles to the same model.

    States become an enumeration, the dynamics one rule with a clause per distinct next-state
    distribution, each agent's observations its marginal distribution, the reward a match
    over the joint action. The joint observation probabilities must factorise over the agents.

    Examples:

      macdec import ../shared/benchmarks/dpomdp/dectiger.dpomdp -o build/dectiger.mdp

      macdec import ../shared/benchmarks/dpomdp/recycling.dpomdp --horizon 4 --json
    """
    from .. import pipeline
    from ..dpomdp.read import load_dpomdp_text, parse_dpomdp
    from ..dpomdp.to_mdp import compare_to_flat, convert
    from ..flat import DEFAULT_LIMIT
    from ..model import write_atomic

    if pipeline.model_kind(source) != "dpomdp":
        raise MacdecError(f"{source}: `macdec import` reads .dpomdp files (.dpomdp or .dpomdp.gz)")
    target = writable_output(output_path(output, source, ".mdp"))
    text, file = load_dpomdp_text(source)
    flat = parse_dpomdp(text, file)
    converted = convert(
        flat, name if name is not None else pipeline.model_stem(source), horizon, str(source), text
    )
    skipped = verify is None and converted.compile_cost(flat) > VERIFY_BUDGET
    if verify is None:  # automatic: only when compiling the text back is quick
        verify = not skipped
    elif verify and flat.n_states * flat.n_joint_actions > DEFAULT_LIMIT:
        raise MacdecError(
            f"{source}: the model is too large for tensors; it cannot be verified (--no-verify)"
        )
    difference: float | None = None
    if verify:
        difference = compare_to_flat(converted.text, flat, str(target))
        if not difference <= 1e-9:
            raise RuntimeError(f"the imported text does not reproduce the model (difference {difference:g})")
    write_atomic(target, converted.text)
    lines = converted.text.count("\n")
    data: dict[str, Any] = {
        "source": str(source),
        "output": str(target),
        "domain": converted.domain,
        "horizon": horizon,
        "agents": list(flat.agents),
        "states": flat.n_states,
        "joint_actions": flat.n_joint_actions,
        "lines": lines,
        "clauses": converted.clauses,
        "verified": difference is not None,
        "max_difference": difference,
    }
    if as_json:
        print_json(data)
        return
    check = (
        f"; compiles back to the same tensors (max difference {difference:.1e})"
        if difference is not None
        else ""
    )
    typer.echo(f"wrote {target} ({plural(lines, 'line')}, {plural(flat.n_states, 'state')}){check}")
    if skipped:
        error("note: not verified (compiling it back would take long); pass --verify to check it")


@app.command("export")
@guarded
def export_command(
    model_path: ModelArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Where to write the Dec-POMDP \\[default: build/<stem>.dpomdp].",
            show_default=False,
        ),
    ] = None,
    horizon: HorizonOpt = None,
    settings: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Write a model's flat Dec-POMDP (its primitive actions) in the MADP Toolbox .dpomdp format.

    Only for models small enough for flat tensors. Options are not part of the format: the file
    holds the primitive-action Dec-POMDP, and an informative initial observation is dropped.

    Examples:

      macdec export domains/dectiger.mdp -o build/dectiger.dpomdp

      macdec export build/dectiger.model.json --json
    """
    from .. import pipeline
    from ..model import write_atomic

    target = writable_output(output_path(output, model_path, ".dpomdp"))
    model = load_model(model_path, horizon, settings)
    exported = pipeline.export_dpomdp(model, comment=f"exported by `macdec export` from {model_path}")
    for note in exported.notes:
        error(f"note: {note}")
    write_atomic(target, exported.text)
    flat = exported.flat
    data = {
        "model": str(model_path),
        "output": str(target),
        "domain": model.name,
        "agents": list(flat.agents),
        "states": flat.n_states,
        "actions": list(flat.n_actions),
        "observations": list(flat.n_observations),
        "discount": flat.discount,
        "notes": exported.notes,
    }
    if as_json:
        print_json(data)
        return
    typer.echo(
        f"wrote {target} ({plural(flat.n_states, 'state')}, actions {' x '.join(map(str, flat.n_actions))}, "
        f"observations {' x '.join(map(str, flat.n_observations))})"
    )
