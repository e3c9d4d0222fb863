"""``macdec solve``: plan a joint policy with O-MBDP, O-DP or G-DICE and save it."""

from __future__ import annotations

import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.text import Text

from ..planners.registry import PLANNERS
from .common import (
    HorizonOpt,
    JsonOpt,
    ModelArg,
    RayOpt,
    SeedOpt,
    SetOpt,
    WorkersOpt,
    app,
    error,
    fmt,
    guarded,
    headline,
    load_model,
    memory_in_use,
    mib,
    on_backend,
    output_path,
    print_json,
    value_text,
    writable_output,
)
from .interrupt import EXIT_INTERRUPTED, finish_early_on_ctrl_c


def _positive_seconds(value: float | None) -> float | None:
    if value is not None and not value > 0:
        raise typer.BadParameter("must be a positive number of seconds")
    return value


class Algorithm(StrEnum):
    """``auto`` and the planners of the registry (planners/registry.py), as the CLI spells them."""

    auto = "auto"
    o_mbdp = "o-mbdp"
    o_dp = "o-dp"
    g_dice = "g-dice"


class _SolveProgress:
    """The planners' progress callback, shown on stderr: per backup level (or stage) the level,
    the trees kept per agent, the best value so far, the seconds since planning started and the
    memory the process uses. On a terminal (or with FORCE_COLOR / TTY_COMPATIBLE set) a rich
    progress bar; otherwise (CI, logs, nohup, pipes) one plain line per event, e.g.::

        o-mbdp h=10: level 3/10 · trees kept 5, 5 · best value — · 0.42 s · 85 MiB

    An event with a ``note`` (e.g. how the policy will be evaluated) prints it as a line of its
    own; such an event may carry nothing else. ``quiet`` shows nothing at all."""

    def __init__(self, algorithm: str, horizon: int, quiet: bool = False) -> None:
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True, highlight=False)
        self.best: float | None = None
        self.algorithm = algorithm
        self.horizon = horizon
        self.quiet = quiet
        self.bar: Progress | None = None
        if not quiet and self.console.is_terminal:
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
        if self.quiet:
            return
        note = event.get("note")
        if note is not None:
            self._line(str(note))
        if "level" not in event:
            return
        name = "o-dp → o-mbdp" if event.get("fallback") else str(event.get("algorithm", self.algorithm))
        if "try" in event:
            name = f"{name} try {event['try']}/{event.get('tries', '?')}"
        if int(event.get("pass", 1)) > 1:
            name = f"{name} pass {event['pass']}"
        level = int(event["level"])
        levels = int(event.get("levels", self.horizon))
        unit = str(event.get("unit", "level"))
        parts = [f"{unit} {level}/{levels}"]
        if event.get("trees"):
            kept = "nodes" if unit == "iteration" else "trees kept"
            parts.append(f"{kept} {', '.join(f'{t:,}' for t in event['trees'])}")
        parts.append(f"best value {'—' if self.best is None else fmt(self.best)}")
        if event.get("elapsed") is not None:
            parts.append(f"{float(event['elapsed']):.2f} s")
        parts.append(mib(memory_in_use()))
        info = " · ".join(parts)
        description = f"{name} h={self.horizon}"
        if self.bar is None:
            self._line(f"{description}: {info}")
            return
        self.bar.update(self.task, completed=level, total=levels, description=description, info=Text(info))

    def _line(self, text: str) -> None:
        """One plain line on stderr: above the bar on a terminal, as it is (never wrapped) elsewhere."""
        if self.bar is not None:
            self.bar.console.print(Text(text))
        else:
            typer.echo(text, err=True)


def _resolve(model: Any, gdice: dict[str, Any], ombdp: dict[str, Any]) -> tuple[Algorithm, str]:
    """What ``--algorithm auto`` runs, and why: the planner whose options were given, else the
    model's (planners.registry.auto_choice; G-DICE then gets its iterations from there)."""
    from ..planners.registry import AUTO_ITERATIONS, auto_choice, auto_second

    if given := [f"--{k.replace('_', '-')}" for k, v in gdice.items() if v is not None]:
        return Algorithm.g_dice, f"auto: g-dice options given ({', '.join(given)})"
    if given := [f"--{k.replace('_', '-')}" for k, v in ombdp.items() if v is not None]:
        return Algorithm.o_mbdp, f"auto: o-mbdp options given ({', '.join(given)})"
    name, _, reason = auto_choice(model, None)
    if name == Algorithm.g_dice.value:
        gdice["iterations"] = AUTO_ITERATIONS
    if auto_second(model, name) is not None:  # solve() plans with both and says which it kept
        return Algorithm.auto, reason
    return Algorithm(name), reason


def _gdice_settings(model: Any, given: dict[str, Any], samples: int | None) -> Any:
    """GDiceSettings from the options given (the rest: its defaults); ``--init`` is loaded and
    checked against the model."""
    import dataclasses

    from ..planners.gdice import GDiceSettings
    from ..policy import load_policy

    fields = {k: v for k, v in given.items() if v is not None and k != "init"}
    if samples is not None:
        fields["samples"] = samples
    if given.get("init") is not None:
        fields["init"] = load_policy(given["init"], model)
    return dataclasses.replace(GDiceSettings(), **fields)


@app.command("solve")
@guarded
@on_backend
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
            help="auto: o-mbdp where every option lasts one step, g-dice where options last several "
            "(o-mbdp when an o-mbdp option is given, g-dice when a g-dice option is); "
            + "; ".join(f"{name}: {planner.summary}" for name, planner in PLANNERS.items())
            + ".",
            case_sensitive=False,
        ),
    ] = Algorithm.auto,
    max_trees: Annotated[
        int | None,
        typer.Option(
            "--max-trees",
            min=1,
            help="O-MBDP: trees kept per agent after each backup \\[default: 5].",
            show_default=False,
        ),
    ] = None,
    horizon: HorizonOpt = None,
    settings: SetOpt = None,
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
            help="o-mbdp, o-dp: Monte Carlo episodes to evaluate the policy when exact evaluation is "
            "not feasible \\[default: 10,000]. g-dice: joint controllers sampled per iteration "
            "\\[default: 60].",
            show_default=False,
        ),
    ] = None,
    stages: Annotated[
        int | None,
        typer.Option(
            "--stages",
            min=1,
            help="O-MBDP on models too large for flat tensors, with a heuristic: option levels "
            "planned on top of the heuristic, which runs after them \\[default: 6].",
            show_default=False,
        ),
    ] = None,
    passes: Annotated[
        int | None,
        typer.Option(
            "--passes",
            min=1,
            help="With --stages: planning passes; each further one plans at belief points drawn from "
            "the last pass's policy, and the best pass is kept (each costs as much as the first) "
            "\\[default: 1].",
            show_default=False,
        ),
    ] = None,
    tries: Annotated[
        int,
        typer.Option(
            "--tries",
            min=1,
            help="O-MBDP: plan once per seed (--seed, --seed + 1, ...) and keep the best policy, "
            "compared exactly or on common fresh episodes (each try costs a solve).",
        ),
    ] = 1,
    max_memory: Annotated[
        str | None,
        typer.Option(
            "--max-memory",
            metavar="SIZE",
            help="Memory budget for exact planning, e.g. 4G or 512M \\[default: half the RAM or 4G, "
            "whichever is lower]. O-MBDP evaluates exactly when its kernel fits, else by Monte Carlo; "
            "O-DP refuses with its estimate.",
            show_default=False,
        ),
    ] = None,
    tree_limit: Annotated[
        int,
        typer.Option(
            "--tree-limit", min=1, help="O-DP: most trees per agent an exhaustive backup may build."
        ),
    ] = 200_000,
    nodes: Annotated[
        int | None,
        typer.Option(
            "--nodes", min=1, help="g-dice: controller nodes per robot \\[default: 12].", show_default=False
        ),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            "--episodes",
            min=1,
            help="g-dice: episodes scoring each sampled controller \\[default: 100].",
            show_default=False,
        ),
    ] = None,
    elite: Annotated[
        int | None,
        typer.Option(
            "--elite",
            min=1,
            help="g-dice: best controllers the distributions move toward \\[default: 6].",
            show_default=False,
        ),
    ] = None,
    learning_rate: Annotated[
        float | None,
        typer.Option(
            "--learning-rate",
            min=0.0,
            max=1.0,
            help="g-dice: step toward the elite, in (0, 1] \\[default: 0.2].",
            show_default=False,
        ),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(
            "--iterations",
            min=1,
            help="g-dice: most iterations per search \\[default: 100].",
            show_default=False,
        ),
    ] = None,
    polish: Annotated[
        int | None,
        typer.Option(
            "--polish",
            min=0,
            help="g-dice: sweeps of local search over the agents after the searches (0: none) \\[default: 12].",
            show_default=False,
        ),
    ] = None,
    init: Annotated[
        Path | None,
        typer.Option(
            "--init",
            metavar="POLICY",
            help="g-dice: a policy file to start from (e.g. an o-mbdp result); it is a candidate too.",
            show_default=False,
        ),
    ] = None,
    workers: WorkersOpt = None,
    ray: RayOpt = None,
    as_json: JsonOpt = False,
    quiet: Annotated[
        bool,
        typer.Option(
            "--quiet", "-q", help="No progress on stderr (no bar, lines or notes); errors are still shown."
        ),
    ] = False,
) -> None:
    """Compute a joint policy with O-MBDP, O-DP or G-DICE, evaluate it, and write it as a policy file.

    The value is exact when the flat model is small enough, else a Monte Carlo estimate ± its
    95% confidence interval. A progress bar on stderr shows the backup level (G-DICE: the
    iteration), the trees kept (G-DICE: the nodes) and the best value so far.

    Examples:

      macdec solve domains/dectiger.mdp --algorithm o-dp --horizon 3

      macdec solve domains/dectiger.mdp --max-trees 3 --horizon 10 -o build/tiger10.policy.json

      macdec solve ../shared/benchmarks/dpomdp/GridSmall.dpomdp --horizon 3 --time-limit 60 --json

      macdec solve domains/warehouse_nocomm2.mdp --stages 6 --samples 2000 --json

      macdec solve domains/warehouse_nocomm.mdp --set agents=r1,r2 --stages 6

      macdec solve domains/warehouse_localcomm.mdp --stages 6 --passes 2

      macdec solve domains/warehouse_signal.mdp --tries 5

      macdec solve domains/warehouse_signal.mdp --algorithm g-dice --nodes 12 --time-limit 120

      macdec solve domains/dectiger.mdp --algorithm g-dice --horizon 100 --init build/tiger.policy.json

      macdec solve domains/warehouse_signal.mdp --tries 4 --ray auto
    """
    from ..memory import parse_size
    from ..planners.settings import StageSettings
    from ..policy import save_policy
    from ..solve import solve

    budget = None if max_memory is None else parse_size(max_memory)
    model = load_model(model_path, horizon, settings)
    h = model.horizon if horizon is None else horizon
    target = writable_output(output_path(output, model_path, ".policy.json"))
    gdice: dict[str, Any] = {"nodes": nodes, "episodes": episodes, "elite": elite}
    gdice |= {"learning_rate": learning_rate, "iterations": iterations, "polish": polish, "init": init}
    ombdp: dict[str, Any] = {"max_trees": max_trees, "stages": stages, "passes": passes}
    chosen_by = None
    if algorithm is Algorithm.auto:
        algorithm, chosen_by = _resolve(model, gdice, ombdp)
    options = None
    if algorithm in (Algorithm.g_dice, Algorithm.auto):  # auto here: g-dice and o-mbdp (_resolve)
        options = _gdice_settings(model, gdice, samples)
        samples = None  # g-dice's --samples counts controllers; the value is its own estimate
    elif given := [f"--{k.replace('_', '-')}" for k, v in gdice.items() if v is not None]:
        error(
            f"macdec: {', '.join(given)} {'is a g-dice option' if len(given) == 1 else 'are g-dice options'}"
        )
        raise typer.Exit(2)
    started = time.perf_counter()
    with _SolveProgress(algorithm.value, h, quiet) as progress, finish_early_on_ctrl_c(quiet):
        policy = solve(
            model,
            algorithm=algorithm.value,
            horizon=h,
            max_trees=5 if max_trees is None else max_trees,
            seed=seed,
            time_limit=time_limit,
            samples=samples,
            progress=progress,
            stages=6 if stages is None else stages,
            stage_effort=StageSettings(passes=1 if passes is None else passes),
            tries=tries,
            max_memory=budget,
            tree_limit=tree_limit,
            options=options,
        )
    seconds = time.perf_counter() - started  # on the output only: the policy file has no timings
    if chosen_by is not None and algorithm is not Algorithm.auto:  # else solve() recorded it
        policy.planner["chosen_by"] = chosen_by
    save_policy(policy, target)
    planner = policy.planner
    if planner.get("interrupted"):
        error(f"macdec: interrupted: wrote the best complete policy found so far to {target}")
    elif quiet:
        pass
    elif planner.get("fallback"):
        error(
            f"note: O-DP did not finish ({planner.get('fallback_reason', 'time limit')}); O-MBDP planned instead"
        )
    elif planner.get("time_limited"):
        error("note: the time limit passed; planning finished early (one tree per remaining level)")
    if as_json:
        print_json(
            {
                "model": str(model_path),
                "domain": model.name,
                "output": str(target),
                "algorithm": algorithm.value,
                "planner": planner.get("name", algorithm.value),
                "horizon": h,
                "value": headline(policy.value),
                "evaluation": policy.value,
                "time_limited": bool(planner.get("time_limited", False)),
                "interrupted": bool(planner.get("interrupted", False)),
                "seconds": seconds,
                "settings": planner,
            }
        )
        if planner.get("interrupted"):
            raise typer.Exit(EXIT_INTERRUPTED)
        return
    used = planner.get("name", algorithm.value)
    typer.echo(f"{model.name}: {used}, horizon {h}: value {value_text(policy.value)}")
    if "tries" in planner:
        kept = planner["try_seeds"][planner["try_chosen"] - 1]
        compared = ", ".join(fmt(v) for v in planner["try_values"])
        ran = len(planner["try_seeds"])
        typer.echo(
            f"best of {ran} {'try' if ran == 1 else 'tries'}: seed {kept} (compared values {compared})"
        )
    typer.echo(f"planned in {seconds:.2f} s; wrote {target}")
    if planner.get("interrupted"):
        raise typer.Exit(EXIT_INTERRUPTED)
