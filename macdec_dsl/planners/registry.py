"""The planners :func:`macdec_dsl.solve.solve` can run, by name: one registry of peers.

A planner takes the validated :class:`Request` and returns an :class:`Outcome`: the policy
(with its planner settings and, where the planner computed it, its value), the planner's
statistics, and the planner it fell back to, if any. It reports progress as events of one
shape (:func:`event`), which the CLI shows. ``solve`` then records the settings and values
every planner shares (solve.py), so a new planner is one entry here.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Protocol

from ..errors import MacdecError
from ..model import CompiledModel
from ..policy import Policy
from ..stop import Deadline, Stopped, stop_requested
from .common import synchronous
from .context import Progress
from .settings import Settings, StageSettings


@dataclass(frozen=True)
class Request:
    """Everything one solve was asked for, validated."""

    algorithm: str
    horizon: int
    max_trees: int
    seed: int
    time_limit: float | None
    samples: int | None
    stages: int | None
    stage_effort: StageSettings | None
    max_memory: int
    tree_limit: int
    options: Any = None  # the planner's own settings (e.g. GDiceSettings), None for its defaults

    def settings(self) -> dict[str, Any]:
        """What the policy's planner settings record of the request."""
        return {
            "algorithm": self.algorithm,
            "horizon": self.horizon,
            "max_trees": self.max_trees,
            "seed": self.seed,
            "time_limit": self.time_limit,
            "max_memory": self.max_memory,
        }


@dataclass
class Outcome:
    policy: Policy
    stats: dict[str, Any]
    fallback: str | None = None  # the planner that made the policy instead (and why, in stats)


class Planner(Protocol):
    name: str
    summary: str  # one line for --help
    seeded: bool  # its result depends on the seed (so several tries can be compared)

    def run(
        self, model: CompiledModel, request: Request, progress: Progress | None, started: float
    ) -> Outcome: ...


def event(algorithm: str, h: int, started: float, data: dict[str, Any]) -> dict[str, Any]:
    """A planner's progress report as the event ``solve`` passes on (see solve.Progress)."""
    if "note" in data and "level" not in data:
        return {"algorithm": algorithm, "note": str(data["note"]), "elapsed": time.perf_counter() - started}
    out: dict[str, Any] = {} if "pass" not in data else {"pass": int(data["pass"])}
    if "unit" in data:
        out["unit"] = str(data["unit"])  # what a level counts, when not backup levels
    return out | {
        "algorithm": algorithm,
        "level": int(data.get("level", 0)),
        "levels": int(data.get("levels", h)),
        "trees": [int(t) for t in data.get("trees", [])],
        "value": data.get("value"),
        "elapsed": time.perf_counter() - started,
    }


def _reporter(
    name: str, request: Request, started: float, progress: Progress | None, note: dict[str, Any] | None = None
) -> Progress:
    def report(data: dict[str, Any]) -> None:
        if progress is not None:
            progress({**event(name, request.horizon, started, data), **(note or {})})

    return report


class OMBDP:
    name = "o-mbdp"
    summary = "memory-bounded DP over option trees (Algorithm 2): any size, linear in the horizon"
    seeded = True

    def run(
        self, model: CompiledModel, request: Request, progress: Progress | None, started: float
    ) -> Outcome:
        return self.plan(model, request, progress, started, request.time_limit)

    def plan(
        self,
        model: CompiledModel,
        request: Request,
        progress: Progress | None,
        started: float,
        time_limit: float | None,
        note: dict[str, Any] | None = None,
    ) -> Outcome:
        """O-MBDP with ``time_limit`` seconds; ``note`` is added to every progress event."""
        from .ombdp import solve_ombdp

        settings = Settings(
            max_trees=request.max_trees,
            seed=request.seed,
            time_limit=time_limit,
            stages=request.stages,
            max_memory=request.max_memory,
        )
        if request.stage_effort is not None:
            settings.stage = request.stage_effort
        report = _reporter(self.name, request, started, progress, note)
        result = solve_ombdp(model, horizon=request.horizon, settings=settings, progress=report)
        return Outcome(result.policy, dict(result.stats))


class ODP:
    """Exhaustive O-DP. With a time limit, a search that cannot finish in it (or at all: the
    tree limit or the memory budget) is abandoned and O-MBDP plans with the time that is left."""

    name = "o-dp"
    summary = "exhaustive DP over option trees (Algorithm 1): hierarchically optimal, small models"
    seeded = False

    def run(
        self, model: CompiledModel, request: Request, progress: Progress | None, started: float
    ) -> Outcome:
        from .odp import solve_odp

        done = {"levels": 1}
        deadline = Deadline(request.time_limit, started)
        forward = _reporter(self.name, request, started, progress)

        def report(data: dict[str, Any]) -> None:
            done["levels"] = int(data.get("level", done["levels"]))
            forward(data)

        h = request.horizon
        try:
            result = solve_odp(
                model,
                horizon=h,
                tree_limit=request.tree_limit,
                max_memory=request.max_memory,
                progress=report,
                check=deadline.check,
            )
        except Stopped:
            if stop_requested():
                reason = f"interrupted after {done['levels']} of {h} levels"
            else:
                reason = (
                    f"the time limit ({request.time_limit:g} s) passed after {done['levels']} of {h} levels"
                )
        except MacdecError as exc:
            if request.time_limit is None:
                raise
            # too large to finish at all (tree limit or memory): with a time limit, the user
            # asked for the best policy in that time, which O-MBDP gives
            reason = exc.diagnostics[0].message if exc.diagnostics else str(exc)
        else:
            return Outcome(result.policy, dict(result.stats))
        remaining = (
            None
            if request.time_limit is None
            else max(request.time_limit - (time.perf_counter() - started), 1e-9)
        )
        out = OMBDP().plan(model, request, progress, started, remaining, note={"fallback": "o-mbdp"})
        out.stats["odp_levels_done"] = done["levels"]
        out.stats["fallback_reason"] = reason
        out.fallback = "o-mbdp"
        return out


class GDice:
    """G-DICE: cross-entropy search over finite-state controllers (gdice.py). Its settings
    come from ``request.options`` (a GDiceSettings; None: the defaults), with the request's
    seed and time limit."""

    name = "g-dice"
    summary = "cross-entropy search over finite-state controllers (G-DICE): large models, long horizons"
    seeded = True

    def run(
        self, model: CompiledModel, request: Request, progress: Progress | None, started: float
    ) -> Outcome:
        from .gdice import GDiceSettings, solve_gdice

        options = request.options if request.options is not None else GDiceSettings()
        if not isinstance(options, GDiceSettings):
            raise MacdecError(f"g-dice takes GDiceSettings, not {type(options).__name__}")
        settings = dataclasses.replace(options, seed=request.seed, time_limit=request.time_limit)
        forward = _reporter(self.name, request, started, progress)
        result = solve_gdice(
            model,
            horizon=request.horizon,
            settings=settings,
            progress=lambda e: forward({**e, "unit": "iteration"}),
        )
        return Outcome(result.policy, dict(result.stats))


PLANNERS: dict[str, Planner] = {p.name: p for p in (OMBDP(), ODP(), GDice())}
"""Every planner by the name ``solve`` and ``macdec solve --algorithm`` know it by."""

AUTO = "auto"
"""Not a planner: ``solve``'s default, which picks one by :func:`choose_algorithm`."""

AUTO_ITERATIONS = 60
"""G-DICE's iterations per search under ``auto`` (it runs two searches; its own default, 200, takes minutes on models of some
10^4 states; on the five bench/domains models 60 iterations reach what 60 s do, within 0.02,
in 15-45 s on one core). An iteration count, not a time limit, keeps the result the same on
every machine."""


def auto_choice(model: CompiledModel, options: Any) -> tuple[str, Any, str]:
    """``auto`` resolved: the planner, its settings (``options`` unless G-DICE was picked
    without any: then :data:`AUTO_ITERATIONS` iterations), and why (as the policy records it)."""
    name, reason = choose_algorithm(model)
    if name == GDice.name and options is None:
        from .gdice import GDiceSettings

        options = GDiceSettings(iterations=AUTO_ITERATIONS)
        reason += f" ({AUTO_ITERATIONS} iterations)"
    return name, options, f"auto: {reason}"


AUTO_BOTH_PAIRS = 20_000
"""On models of at most this many (state, joint action) pairs where ``auto`` picks G-DICE,
O-MBDP (which plans them on the exact kernel) is run too and the better policy kept
(:func:`auto_second`, ``solve``)."""


def auto_second(model: CompiledModel, name: str) -> str | None:
    """The planner ``auto`` runs beside ``name`` and keeps the better of, or None: O-MBDP
    beside G-DICE on models of at most :data:`AUTO_BOTH_PAIRS` (state, joint action) pairs.
    Neither planner wins everywhere where options last several steps (docs/planners.md, "Which
    planner by default"), and on such models both are cheap: a model a user writes without a
    heuristic (tests/fixtures/rovers.mdp) is planned -2.01 by G-DICE and 5.64 by O-MBDP."""
    if name == GDice.name and model.n_states * model.n_joint_actions <= AUTO_BOTH_PAIRS:
        return OMBDP.name
    return None


def choose_algorithm(model: CompiledModel) -> tuple[str, str]:
    """The planner ``auto`` runs, and why (docs/planners.md, "Which planner by default").

    Where every option lasts one step (a Dec-POMDP), O-MBDP plans exactly and reaches the
    published optima; G-DICE's product distributions rarely find the joint moves those models
    need (Dec-Tiger). Where options last several steps, G-DICE's controllers beat O-MBDP's
    on 6 of 10 measured models (tied on one), by more than they lose on the others."""
    if synchronous(model):
        return OMBDP.name, "every option lasts one step: O-MBDP plans exactly"
    return GDice.name, "options last several steps: G-DICE searches finite-state controllers"
