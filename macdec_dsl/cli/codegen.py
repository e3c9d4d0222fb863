"""``macdec codegen`` and ``macdec render``: controllers and pictures of a policy."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ..errors import MacdecError
from .common import (
    HEURISTIC,
    JsonOpt,
    SetOpt,
    app,
    guarded,
    load_model,
    output_path,
    print_json,
    set_args,
    writable_folder,
    writable_output,
)

PolicyOrHeuristicArg = Annotated[
    str,
    typer.Argument(
        help="A policy file (.json, from `macdec solve`), or the word 'heuristic' for the domain's "
        "hand-coded heuristic.",
        metavar="POLICY|heuristic",
        show_default=False,
    ),
]


def _policy_and_model(policy_arg: str, model_path: Path, settings: list[str] | None) -> tuple[Any, Any]:
    """The policy (or the heuristic) and the model it was made for, checked against each other."""
    from ..policy import heuristic_policy, load_policy, validate_policy

    if policy_arg == HEURISTIC:
        model = load_model(model_path, None, settings)
        return heuristic_policy(model), model
    policy = load_policy(Path(policy_arg))
    model = load_model(model_path, policy.horizon, settings)
    validate_policy(policy, model, policy_arg)
    return policy, model


@app.command("codegen")
@guarded
def codegen_command(
    policy_arg: PolicyOrHeuristicArg,
    model_path: Annotated[
        Path,
        typer.Option(
            "--model",
            "-m",
            help="The model the policy was made for: a domain (.mdp), a .dpomdp file or a compiled model (.json).",
            metavar="MODEL",
            show_default=False,
        ),
    ],
    output: Annotated[
        Path, typer.Option("--output", "-o", help="The folder to write the controllers to.", metavar="DIR")
    ] = Path("controllers"),
    settings: SetOpt = None,
    target: Annotated[
        str,
        typer.Option(
            "--target",
            help="python: a plain state machine per robot; smach: a SMACH StateMachine per robot (ROS).",
        ),
    ] = "python",
    tables: Annotated[
        bool,
        typer.Option(
            "--tables",
            help="Print every table in full (one entry per observation) instead of as decision rules.",
        ),
    ] = False,
    check: Annotated[
        bool,
        typer.Option(
            "--check",
            help="Write nothing: exit 1 if the files in DIR are not what this command would write "
            "(missing, generated for another model, or different text), 0 if they are up to date.",
        ),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Generate one stand-alone Python controller per robot (DIR/<agent>.py) and DIR/README.md.

    Each controller needs the Python standard library only: one state per policy node, named
    after its option and saying what it does; the rules that pick the next state and the
    options' functions, as exact if/return rules over the observation variables they read
    (--tables prints full tables instead); and run(robot), a loop over a robot interface.

    The files are byte-identical for identical inputs. `macdec simulate MODEL --controllers
    DIR` runs them; the command in their header plus --check tells whether they are up to
    date (exit 1 if not), for a robot repository's CI.

    Examples:

      macdec codegen build/dectiger.policy.json --model domains/dectiger.mdp -o controllers

      macdec codegen heuristic --model domains/warehouse_nocomm.mdp -o controllers --target smach

      macdec codegen build/dectiger.policy.json --model domains/dectiger.mdp -o controllers --check
    """
    import shlex

    from ..generate import TARGETS, generate, stale_files

    if target not in TARGETS:
        raise typer.BadParameter(f"expected one of {', '.join(TARGETS)}", param_hint="--target")
    if not check:
        writable_folder(output)
    policy, model = _policy_and_model(policy_arg, model_path, settings)
    args = [policy_arg, "--model", str(model_path), *set_args(settings), "-o", str(output)]
    if target != "python":
        args += ["--target", target]
    if tables:
        args.append("--tables")
    command = "macdec codegen " + " ".join(shlex.quote(a) for a in args)
    if check:
        stale = stale_files(policy, model, output, target=target, command=command, tables=tables)
        if as_json:
            print_json({"domain": model.name, "target": target, "up_to_date": not stale, "stale": stale})
        else:
            for line in stale:
                typer.echo(f"stale: {line}")
            if not stale:
                typer.echo(f"{output}: up to date")
            else:
                typer.echo(f"regenerate with: {command}")
        raise typer.Exit(1 if stale else 0)
    paths = generate(policy, model, output, target=target, command=command, tables=tables)
    if as_json:
        print_json({"domain": model.name, "target": target, "files": [str(p) for p in paths]})
        return
    for path in paths:
        typer.echo(f"wrote {path}")


@app.command("render")
@guarded
def render_command(
    policy_arg: PolicyOrHeuristicArg,
    model_path: Annotated[
        Path | None,
        typer.Option(
            "--model",
            "-m",
            help="The model the policy was made for \\[default: build/<domain>.model.json].",
            metavar="MODEL",
            show_default=False,
        ),
    ] = None,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="The picture: .svg, .png or .dot \\[default: build/<model stem>.policy.svg].",
            metavar="FILE",
            show_default=False,
        ),
    ] = None,
    settings: SetOpt = None,
) -> None:
    """Draw each robot's policy as a graph: nodes are options, edges the observations at which
    the option terminated. .dot is Graphviz source; .svg and .png are laid out by Graphviz's dot
    when it is installed, else drawn with matplotlib.

    Examples:

      macdec render build/dectiger.policy.json --model domains/dectiger.mdp -o build/dectiger.svg

      macdec render heuristic --model domains/meeting_grid.mdp -o build/meeting_grid.dot
    """
    from ..policy import load_policy
    from ..render import render_policy

    if model_path is None:
        if policy_arg == HEURISTIC:
            raise typer.BadParameter("the heuristic needs the domain", param_hint="--model")
        domain = load_policy(Path(policy_arg)).domain
        model_path = Path("build") / f"{domain}.model.json"
        if not model_path.is_file():
            raise MacdecError(f"no --model given and {model_path} does not exist; pass --model MODEL")
    target = writable_output(output_path(output, model_path, ".policy.svg"))
    policy, model = _policy_and_model(policy_arg, model_path, settings)
    typer.echo(f"wrote {render_policy(policy, model, target)}")
