"""The ``macdec`` command line: a thin typer layer over :mod:`macdec_dsl.pipeline`.

Every command is one function registered on :data:`app` and wrapped by :func:`_guarded`,
which turns failures into exit codes the same way for all of them:

* 0 success; 1 bad input (a :class:`MacdecError`, rendered with file:line:col to stderr);
* 2 usage error (typer/click's own);
* 3 internal error: one short line, the traceback only with ``MACDEC_DEBUG=1``.

A new command (simulate, solve, codegen, import, export, render) is a new function with
``@app.command(...)`` and ``@_guarded`` that calls one pipeline function and prints its result.

Every command that writes a file writes it atomically (a temporary file renamed into place), so
a failure never leaves a half-written file; with ``--json`` the result is one JSON object on
stdout, and diagnostics, notes and progress go to stderr.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from . import __version__
from .errors import Diagnostic, MacdecError, render_all

if TYPE_CHECKING:  # the commands import what they run lazily, so `macdec --help` stays cheap
    from .model import CompiledModel
    from .simulate import SimResult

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
        except BrokenPipeError:  # the reader went away (`macdec ... | head`): stop quietly
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())  # so the interpreter's final flush cannot fail
            raise typer.Exit(0) from None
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


CompileInputArg = Annotated[
    Path,
    typer.Argument(
        help="The domain file (.mdp), or a Dec-POMDP in the MADP format (.dpomdp, .dpomdp.gz) to import.",
        metavar="DOMAIN",
        show_default=False,
    ),
]
HorizonOpt = Annotated[
    int | None,
    typer.Option(
        "--horizon",
        min=1,
        help="Horizon in primitive steps \\[default: the model's; 2 for a .dpomdp file, which has none].",
        show_default=False,
    ),
]


@app.command("compile")
@_guarded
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
    as_json: JsonOpt = False,
) -> None:
    """Compile a domain file (or import a .dpomdp file) to a solver-ready model file and summarize its sizes.

    Examples:

      macdec compile domains/dectiger.mdp -o build/dectiger.model.json

      macdec compile ../shared/benchmarks/dpomdp/broadcastChannel.dpomdp --horizon 3 --json
    """
    from . import pipeline
    from .model import save_model, tables_path

    if pipeline.model_kind(domain) == "json":
        raise MacdecError(f"{domain} is already a compiled model; compile a domain (.mdp) or a .dpomdp file")
    loaded = pipeline.load_any(domain, horizon)
    if loaded.warnings:
        _error(render_all(loaded.warnings, loaded.sources))
    model = loaded.model
    target = output if output is not None else Path("build") / f"{pipeline.model_stem(domain)}.model.json"
    save_model(model, target)
    summary = model.summary()
    extra: dict[str, Any] = {"kind": loaded.kind, "source": str(domain), "output": str(target)}
    if model.tables:
        extra["tables_file"] = str(tables_path(target))
    if as_json:
        _print_json({**summary, **extra})
        return
    _print_summary(summary, target)
    if model.tables:
        _stdout().print(Text(f"wrote {tables_path(target)} (dense tables)"))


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


def _output_path(output: Path | None, source: Path, suffix: str) -> Path:
    from . import pipeline

    return output if output is not None else Path("build") / f"{pipeline.model_stem(source)}{suffix}"


def _load_model(path: Path, horizon: int | None) -> Any:
    """The model of any model file, with the checker's warnings of a domain shown on stderr."""
    from . import pipeline

    loaded = pipeline.load_any(path, horizon)
    if loaded.warnings:
        _error(render_all(loaded.warnings, loaded.sources))
    return loaded.model


def _fmt(x: float) -> str:
    return f"{x:.6f}"


def _value_text(value: dict[str, Any] | None) -> str:
    if not value:
        return "value unknown"
    if value.get("kind") == "exact":
        return f"{_fmt(value['value'])} (exact)"
    return (
        f"{_fmt(value['mean'])} ± {_fmt(value['ci95'])} (Monte Carlo, 95% CI, {value['episodes']:,} episodes)"
    )


def _headline(value: dict[str, Any] | None) -> float | None:
    """The one number of a value record: the exact value or the Monte Carlo mean."""
    if not value:
        return None
    return float(value["value"] if value.get("kind") == "exact" else value["mean"])


# ---- macdec solve -------------------------------------------------------------------------------


def _positive_seconds(value: float | None) -> float | None:
    if value is not None and not value > 0:
        raise typer.BadParameter("must be a positive number of seconds")
    return value


class Algorithm(StrEnum):
    o_mbdp = "o-mbdp"
    o_dp = "o-dp"


class _SolveProgress:
    """A rich progress bar on stderr fed by the planners' progress callback: backup level, trees
    kept per agent, best value so far. Drawn only when stderr is a terminal (or FORCE_COLOR is
    set), so logs and pipes stay clean."""

    def __init__(self, algorithm: str, horizon: int) -> None:
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True, highlight=False)
        self.best: float | None = None
        self.algorithm = algorithm
        self.horizon = horizon
        self.bar: Progress | None = None
        if self.console.is_terminal:
            self.bar = Progress(
                SpinnerColumn(),
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                console=self.console,
            )
            self.task = self.bar.add_task(f"{algorithm} h={horizon}", total=horizon, info="starting")

    def __enter__(self) -> _SolveProgress:
        if self.bar is not None:
            self.bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()

    def __call__(self, event: dict[str, Any]) -> None:
        value = event.get("value")
        if value is not None and (self.best is None or value > self.best):
            self.best = float(value)
        if self.bar is None:
            return
        name = "o-dp → o-mbdp" if event.get("fallback") else event.get("algorithm", self.algorithm)
        if "try" in event:
            name = f"{name} try {event['try']}/{event['tries']}"
        trees = ", ".join(f"{t:,}" for t in event.get("trees", []))
        best = "—" if self.best is None else _fmt(self.best)
        info = f"level {event['level']}/{event['levels']} · trees kept {trees} · best value {best}"
        self.bar.update(
            self.task,
            completed=event["level"],
            total=event["levels"],
            description=f"{name} h={self.horizon}",
            info=Text(info),
        )


@app.command("solve")
@_guarded
def solve_command(
    model_path: ModelArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Where to write the policy \\[default: build/<stem>.policy.json].",
            show_default=False,
        ),
    ] = None,
    algorithm: Annotated[
        Algorithm,
        typer.Option(
            "--algorithm",
            "-a",
            help="o-mbdp: memory-bounded DP (scalable); o-dp: exhaustive option-based DP (optimal, small models).",
            case_sensitive=False,
        ),
    ] = Algorithm.o_mbdp,
    max_trees: Annotated[
        int, typer.Option("--max-trees", min=1, help="O-MBDP: trees kept per agent after each backup.")
    ] = 5,
    horizon: HorizonOpt = None,
    seed: SeedOpt = 0,
    time_limit: Annotated[
        float | None,
        typer.Option(
            "--time-limit",
            callback=_positive_seconds,
            help="Seconds. O-MBDP keeps one tree per level once it passes; O-DP, if it passes (or O-DP "
            "is too large), hands over to O-MBDP for the rest. The policy is marked time_limited.",
            show_default=False,
        ),
    ] = None,
    samples: Annotated[
        int | None,
        typer.Option(
            "--samples",
            min=1,
            help="Monte Carlo episodes to evaluate the policy when exact evaluation is not feasible "
            "\\[default: 10,000].",
            show_default=False,
        ),
    ] = None,
    stages: Annotated[
        int,
        typer.Option(
            "--stages",
            min=1,
            help="O-MBDP on models too large for flat tensors, with a heuristic: option levels "
            "planned on top of the heuristic, which runs after them.",
        ),
    ] = 6,
    passes: Annotated[
        int,
        typer.Option(
            "--passes",
            min=1,
            help="With --stages: planning passes; each further one plans at belief points drawn from "
            "the last pass's policy, and the best pass is kept (each costs as much as the first).",
        ),
    ] = 1,
    tries: Annotated[
        int,
        typer.Option(
            "--tries",
            min=1,
            help="O-MBDP: plan once per seed (--seed, --seed + 1, ...) and keep the best policy, "
            "compared exactly or on common fresh episodes (each try costs a solve).",
        ),
    ] = 1,
    as_json: JsonOpt = False,
) -> None:
    """Compute a joint policy with O-MBDP or O-DP, evaluate it, and write it as a policy file.

    The value is exact when the flat model is small enough, else a Monte Carlo estimate ± its
    95% confidence interval. A progress bar on stderr shows the backup level, the trees kept
    and the best value so far.

    Examples:

      macdec solve domains/dectiger.mdp --algorithm o-dp --horizon 3

      macdec solve domains/dectiger.mdp --max-trees 3 --horizon 10 -o build/tiger10.policy.json

      macdec solve ../shared/benchmarks/dpomdp/GridSmall.dpomdp --horizon 3 --time-limit 60 --json

      macdec solve domains/warehouse_nocomm2.mdp --stages 6 --samples 2000 --json

      macdec solve domains/warehouse_localcomm.mdp --stages 6 --passes 2

      macdec solve domains/warehouse_signal.mdp --tries 5
    """
    from .planners.ombdp import StageSettings
    from .policy import save_policy
    from .solve import solve

    model = _load_model(model_path, horizon)
    h = model.horizon if horizon is None else horizon
    target = _output_path(output, model_path, ".policy.json")
    with _SolveProgress(algorithm.value, h) as progress:
        policy = solve(
            model,
            algorithm=algorithm.value,
            horizon=h,
            max_trees=max_trees,
            seed=seed,
            time_limit=time_limit,
            samples=samples,
            progress=progress,
            stages=stages,
            stage_effort=StageSettings(passes=passes),
            tries=tries,
        )
    save_policy(policy, target)
    planner = policy.planner
    if planner.get("fallback"):
        _error(
            f"note: O-DP did not finish ({planner.get('fallback_reason', 'time limit')}); O-MBDP planned instead"
        )
    elif planner.get("time_limited"):
        _error("note: the time limit passed; the rest was planned with one tree per level")
    if as_json:
        _print_json(
            {
                "model": str(model_path),
                "domain": model.name,
                "output": str(target),
                "algorithm": algorithm.value,
                "planner": planner.get("name", algorithm.value),
                "horizon": h,
                "value": _headline(policy.value),
                "evaluation": policy.value,
                "time_limited": bool(planner.get("time_limited", False)),
                "seconds": planner.get("seconds"),
                "settings": planner,
            }
        )
        return
    used = planner.get("name", algorithm.value)
    typer.echo(f"{model.name}: {used}, horizon {h}: value {_value_text(policy.value)}")
    if "tries" in planner:
        kept = planner["try_seeds"][planner["try_chosen"] - 1]
        compared = ", ".join(_fmt(v) for v in planner["try_values"])
        ran = len(planner["try_seeds"])
        typer.echo(
            f"best of {ran} {'try' if ran == 1 else 'tries'}: seed {kept} (compared values {compared})"
        )
    typer.echo(f"planned in {planner.get('seconds', 0.0):.2f} s; wrote {target}")


# ---- macdec simulate ----------------------------------------------------------------------------

HEURISTIC = "heuristic"


@app.command("simulate")
@_guarded
def simulate_command(
    model_path: ModelArg,
    policy_arg: Annotated[
        str | None,
        typer.Argument(
            help="A policy file (.json, from `macdec solve`), or the word 'heuristic' for the domain's "
            "hand-coded heuristic; optional with --controllers (then it is the reference for --exact).",
            metavar="[POLICY|heuristic]",
            show_default=False,
        ),
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, help="Episodes to run.")] = 10_000,
    seed: SeedOpt = 0,
    horizon: Annotated[
        int | None,
        typer.Option(
            "--horizon",
            min=1,
            help="Steps per episode \\[default: the policy's horizon, or the model's for the heuristic].",
            show_default=False,
        ),
    ] = None,
    exact: Annotated[
        bool, typer.Option("--exact", help="Also compute the exact value (when the model is small enough).")
    ] = False,
    trace: Annotated[
        Path | None,
        typer.Option(
            "--trace",
            help="Write the first episodes step by step to this JSON-lines file (one object per step: "
            "episode, t, each agent's option, action and observation, reward).",
            metavar="FILE.jsonl",
            show_default=False,
        ),
    ] = None,
    trace_episodes: Annotated[
        int, typer.Option("--trace-episodes", min=1, help="Episodes written by --trace.")
    ] = 3,
    controllers: Annotated[
        Path | None,
        typer.Option(
            "--controllers",
            help="Run the controllers generated by `macdec codegen` in this folder (each fed only its "
            "own robot's observations) instead of a policy object.",
            metavar="DIR",
            show_default=False,
        ),
    ] = None,
    timeline: Annotated[
        Path | None,
        typer.Option(
            "--timeline",
            help="Draw the first episode as a timeline (one row per robot, a bar per option) to this "
            ".svg or .png file.",
            metavar="FILE.svg",
            show_default=False,
        ),
    ] = None,
    by: Annotated[
        str | None,
        typer.Option(
            "--by",
            help="Also report the value in each case of the initial draw these state variables or "
            "families belong to (comma-separated, e.g. large_box): the same episodes and seed per case.",
            metavar="VARS",
            show_default=False,
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Run a joint policy (or the domain's heuristic, or generated controllers) on the model many
    times; report its value.

    Prints the mean return ± the half-width of its 95% confidence interval and the speed
    (episodes and agent-steps per second); --exact adds the exact value of the policy. The policy
    (or the controllers) must have been made for this model (its model hash is checked).
    --controllers runs the generated code itself, so its value is the value of what the robots run.

    Examples:

      macdec simulate domains/dectiger.mdp build/dectiger.policy.json --episodes 100000 --exact

      macdec simulate domains/dectiger.mdp heuristic --seed 7 --trace build/tiger.trace.jsonl

      macdec simulate domains/dectiger.mdp build/dectiger.policy.json --controllers controllers --exact

      macdec simulate domains/warehouse_nocomm.mdp --controllers controllers --timeline build/episode.svg

      macdec simulate domains/warehouse_localcomm.mdp heuristic --by large_box
    """
    from .cases import init_cases
    from .exact import evaluate_exact
    from .model import write_atomic
    from .policy import heuristic_policy, load_policy, validate_policy
    from .simulate import simulate

    policy = None
    if controllers is not None:
        from .run_controllers import controllers_horizon

        planned = controllers_horizon(controllers)
        model = _load_model(model_path, planned)
        h = planned if horizon is None else horizon
        if policy_arg == HEURISTIC:
            policy = heuristic_policy(model)
        elif policy_arg is not None:
            policy = load_policy(Path(policy_arg))
            validate_policy(policy, model, policy_arg)
    elif policy_arg is None:
        raise typer.BadParameter("give a POLICY (or 'heuristic'), or --controllers DIR", param_hint="POLICY")
    elif policy_arg == HEURISTIC:
        model = _load_model(model_path, horizon)
        policy = heuristic_policy(model)
        h = model.horizon
    else:
        policy = load_policy(Path(policy_arg))
        # the policy names the model it was made for, horizon included (a .dpomdp file has none)
        model = _load_model(model_path, policy.horizon)
        validate_policy(policy, model, policy_arg)
        h = policy.horizon if horizon is None else horizon
    cases = None if by is None else init_cases(model, [n.strip() for n in by.split(",") if n.strip()])
    traced = min(trace_episodes, episodes) if trace is not None else 0
    if timeline is not None:
        traced = max(traced, 1)

    def run(on: CompiledModel, traced: int = 0) -> SimResult:
        if controllers is not None:
            from .run_controllers import simulate_controllers

            return simulate_controllers(
                on, controllers, episodes=episodes, seed=seed, horizon=h, trace=traced, made_for=model
            )
        assert policy is not None
        return simulate(on, policy, episodes=episodes, seed=seed, horizon=h, trace=traced)

    def exactly(on: CompiledModel) -> tuple[float | None, str | None]:
        if policy is None:
            return None, "no policy given (pass POLICY or 'heuristic' beside --controllers)"
        try:
            return evaluate_exact(on, policy, horizon=h).value, None
        except MacdecError as exc:
            return None, exc.diagnostics[0].message if exc.diagnostics else str(exc)

    result = run(model, traced)
    exact_value, exact_error = exactly(model) if exact else (None, None)
    by_case: list[dict[str, Any]] = []
    for case in cases or []:
        part = run(case.model)
        row: dict[str, Any] = {"case": case.label, "values": case.values, "probability": case.probability}
        row |= {"mean": part.mean, "ci95": part.ci95}
        if exact:
            row["exact"] = exactly(case.model)[0]
        by_case.append(row)
    if trace is not None:
        lines = [
            json.dumps({"episode": e, **row}, separators=(",", ":"))
            for e, steps in enumerate(result.traces[: min(trace_episodes, episodes)])
            for row in steps
        ]
        write_atomic(trace, "\n".join(lines) + ("\n" if lines else ""))
    if timeline is not None:
        from .timeline import render_timeline

        render_timeline(model, result.traces[0], timeline)
    seconds = max(result.seconds, 1e-9)
    data: dict[str, Any] = {
        "model": str(model_path),
        "policy": policy_arg,
        "controllers": None if controllers is None else str(controllers),
        "domain": model.name,
        "horizon": h,
        "episodes": result.episodes,
        "seed": seed,
        "mean": result.mean,
        "ci95": result.ci95,
        "std": result.std,
        "seconds": result.seconds,
        "episodes_per_second": result.episodes / seconds,
        "agent_steps": result.agent_steps,
        "agent_steps_per_second": result.agent_steps / seconds,
        "trace": None if trace is None else str(trace),
        "timeline": None if timeline is None else str(timeline),
    }
    if exact:
        data["exact"] = exact_value
        if exact_error is not None:
            data["exact_error"] = exact_error
    if cases is not None:
        data["by_case"] = by_case
    if as_json:
        _print_json(data)
        return
    what = f"generated controllers in {controllers}" if controllers is not None else "policy"
    typer.echo(
        f"value: {_fmt(result.mean)} ± {_fmt(result.ci95)} "
        f"(95% CI; {result.episodes:,} episodes of {h} steps, seed {seed}; {what})"
    )
    if exact:
        typer.echo(
            f"exact value: {_fmt(exact_value)}"
            if exact_value is not None
            else f"exact value: not computed ({exact_error})"
        )
    for row in by_case:
        exact_text = "" if row.get("exact") is None else f"; exact {_fmt(row['exact'])}"
        typer.echo(
            f"  {row['case']} (probability {row['probability']:.6g}): "
            f"{_fmt(row['mean'])} ± {_fmt(row['ci95'])}{exact_text}"
        )
    typer.echo(
        f"speed: {data['episodes_per_second']:,.0f} episodes/s, "
        f"{data['agent_steps_per_second']:,.0f} agent-steps/s ({result.seconds:.2f} s)"
    )
    if trace is not None:
        typer.echo(f"wrote {trace} ({_plural(min(trace_episodes, episodes), 'episode')})")
    if timeline is not None:
        typer.echo(f"wrote {timeline}")


# ---- macdec codegen / render ---------------------------------------------------------------------

PolicyOrHeuristicArg = Annotated[
    str,
    typer.Argument(
        help="A policy file (.json, from `macdec solve`), or the word 'heuristic' for the domain's "
        "hand-coded heuristic.",
        metavar="POLICY|heuristic",
        show_default=False,
    ),
]


def _policy_and_model(policy_arg: str, model_path: Path) -> tuple[Any, Any]:
    """The policy (or the heuristic) and the model it was made for, checked against each other."""
    from .policy import heuristic_policy, load_policy, validate_policy

    if policy_arg == HEURISTIC:
        model = _load_model(model_path, None)
        return heuristic_policy(model), model
    policy = load_policy(Path(policy_arg))
    model = _load_model(model_path, policy.horizon)
    validate_policy(policy, model, policy_arg)
    return policy, model


@app.command("codegen")
@_guarded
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
    target: Annotated[
        str,
        typer.Option(
            "--target",
            help="python: a plain state machine per robot; smach: a SMACH StateMachine per robot (ROS).",
        ),
    ] = "python",
    as_json: JsonOpt = False,
) -> None:
    """Generate one stand-alone Python controller per robot (DIR/<agent>.py) and DIR/README.md.

    Each controller needs the Python standard library only: one state per policy node, named
    after its option; the options' initiation sets, low-level policies and termination as plain
    functions; and run(robot), a loop over an interface the robot provides. The files are
    byte-identical for identical inputs; check them with `macdec simulate MODEL --controllers DIR`.

    Examples:

      macdec codegen build/dectiger.policy.json --model domains/dectiger.mdp -o controllers

      macdec codegen heuristic --model domains/warehouse_nocomm.mdp -o controllers --target smach
    """
    import shlex

    from .generate import TARGETS, generate

    if target not in TARGETS:
        raise typer.BadParameter(f"expected one of {', '.join(TARGETS)}", param_hint="--target")
    policy, model = _policy_and_model(policy_arg, model_path)
    args = [policy_arg, "--model", str(model_path), "-o", str(output)]
    if target != "python":
        args += ["--target", target]
    command = "macdec codegen " + " ".join(shlex.quote(a) for a in args)
    paths = generate(policy, model, output, target=target, command=command)
    if as_json:
        _print_json({"domain": model.name, "target": target, "files": [str(p) for p in paths]})
        return
    for path in paths:
        typer.echo(f"wrote {path}")


@app.command("render")
@_guarded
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
) -> None:
    """Draw each robot's policy as a graph: nodes are options, edges the observations at which
    the option terminated. .dot is Graphviz source; .svg and .png are laid out by Graphviz's dot
    when it is installed, else drawn with matplotlib.

    Examples:

      macdec render build/dectiger.policy.json --model domains/dectiger.mdp -o build/dectiger.svg

      macdec render heuristic --model domains/meeting_grid.mdp -o build/meeting_grid.dot
    """
    from .policy import load_policy
    from .render import render_policy

    if model_path is None:
        if policy_arg == HEURISTIC:
            raise typer.BadParameter("the heuristic needs the domain", param_hint="--model")
        domain = load_policy(Path(policy_arg)).domain
        model_path = Path("build") / f"{domain}.model.json"
        if not model_path.is_file():
            raise MacdecError(f"no --model given and {model_path} does not exist; pass --model MODEL")
    policy, model = _policy_and_model(policy_arg, model_path)
    target = _output_path(output, model_path, ".policy.svg")
    typer.echo(f"wrote {render_policy(policy, model, target)}")


# ---- macdec import / export ---------------------------------------------------------------------

VERIFY_BUDGET = 1e8
"""``macdec import`` verifies by default when :meth:`Converted.compile_cost` is at most this."""


@app.command("import")
@_guarded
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
    from . import pipeline
    from .dpomdp.read import load_dpomdp_text, parse_dpomdp
    from .dpomdp.to_mdp import compare_to_flat, convert
    from .flat import DEFAULT_LIMIT
    from .model import write_atomic

    if pipeline.model_kind(source) != "dpomdp":
        raise MacdecError(f"{source}: `macdec import` reads .dpomdp files (.dpomdp or .dpomdp.gz)")
    text, file = load_dpomdp_text(source)
    flat = parse_dpomdp(text, file)
    converted = convert(
        flat, name if name is not None else pipeline.model_stem(source), horizon, str(source), text
    )
    target = _output_path(output, source, ".mdp")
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
        _print_json(data)
        return
    check = (
        f"; compiles back to the same tensors (max difference {difference:.1e})"
        if difference is not None
        else ""
    )
    typer.echo(f"wrote {target} ({_plural(lines, 'line')}, {_plural(flat.n_states, 'state')}){check}")
    if skipped:
        _error("note: not verified (compiling it back would take long); pass --verify to check it")


@app.command("export")
@_guarded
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
    as_json: JsonOpt = False,
) -> None:
    """Write a model's flat Dec-POMDP (its primitive actions) in the MADP Toolbox .dpomdp format.

    Only for models small enough for flat tensors. Options are not part of the format: the file
    holds the primitive-action Dec-POMDP, and an informative initial observation is dropped.

    Examples:

      macdec export domains/dectiger.mdp -o build/dectiger.dpomdp

      macdec export build/dectiger.model.json --json
    """
    from . import pipeline
    from .model import write_atomic

    model = _load_model(model_path, horizon)
    exported = pipeline.export_dpomdp(model, comment=f"exported by `macdec export` from {model_path}")
    for note in exported.notes:
        _error(f"note: {note}")
    target = _output_path(output, model_path, ".dpomdp")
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
        _print_json(data)
        return
    typer.echo(
        f"wrote {target} ({_plural(flat.n_states, 'state')}, actions {' x '.join(map(str, flat.n_actions))}, "
        f"observations {' x '.join(map(str, flat.n_observations))})"
    )
