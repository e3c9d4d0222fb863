"""solve: one call from a compiled model to an evaluated joint policy (what ``macdec solve`` runs).

:func:`solve` runs one of the planners,

* ``o-mbdp`` (Algorithm 2, :func:`~macdec_dsl.planners.ombdp.solve_ombdp`): memory-bounded,
  at most ``max_trees`` trees per agent and level, linear in the horizon;
* ``o-dp`` (Algorithm 1, :func:`~macdec_dsl.planners.odp.solve_odp`): exhaustive, hierarchically
  optimal, for small models;
* ``g-dice`` (:func:`~macdec_dsl.planners.gdice.solve_gdice`): cross-entropy search over
  finite-state controllers, scored by batched simulation;

chosen by name from the registry (:mod:`macdec_dsl.planners.registry`), then records the
policy's value: the planner's own when it is exact (O-DP, and O-MBDP on the exact kernel: the
tests check it equals :func:`~macdec_dsl.exact.evaluate_exact` to 1e-9) or a Monte Carlo
estimate on episodes apart from those it selected on (G-DICE, unless ``samples`` is given),
otherwise an evaluation independent of the planner's bookkeeping: exact forward
propagation when it fits the memory budget, else Monte Carlo
(:func:`~macdec_dsl.simulate.simulate`, ``samples`` episodes). It is stored in
``policy.value``::

    {"kind": "exact", "value": v, "horizon": h}
    {"kind": "monte-carlo", "mean": m, "ci95": half_width, "episodes": n, "horizon": h, "seed": s}

and the planner's settings, statistics and whether a time limit cut it short in
``policy.planner`` (``time_limited``). Wall-clock figures are left out of the policy, so the
same inputs and seed give a byte-identical policy file; the caller times the call.

Time limits. O-MBDP keeps one tree per agent and level once ``time_limit`` seconds have
passed (it always finishes). O-DP cannot shrink its work: if the limit passes before it has
finished its backups (or turns out too large to finish: its tree or joint-policy limit), it
is abandoned and O-MBDP plans with the time that is left (at least one tree per level); the
policy is then marked ``time_limited`` with ``fallback: "o-mbdp"`` and ``fallback_reason``.
O-DP is checked after each backup level: its last step, evaluating every joint policy, is
not interrupted. Without a time limit O-DP's errors are raised.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from .backend import current as current_backend
from .backend import run_jobs
from .errors import MacdecError
from .exact import DEFAULT_MAX_ROWS, evaluate_exact
from .flat import exact_feasible
from .memory import default_budget
from .model import CompiledModel, horizon_problem
from .overflow import ValueOverflow, check_value
from .planners.odp import DEFAULT_TREE_LIMIT
from .planners.registry import AUTO, PLANNERS, Request, auto_choice, auto_second
from .planners.settings import StageSettings
from .policy import Policy
from .stop import stop_requested

__all__ = ["ALGORITHMS", "DEFAULT_SAMPLES", "Progress", "evaluate", "exact_feasible", "solve"]

ALGORITHMS = (AUTO, *PLANNERS)
DEFAULT_SAMPLES = 10_000
"""Monte Carlo episodes when the model is too large for exact evaluation and none are asked for."""

Progress = Callable[[dict[str, Any]], None]
"""Called after each backup level with ``{"algorithm", "level", "levels", "trees", "value",
"elapsed"}`` (and ``pass`` where the planner makes several bottom-up passes) (``trees``: trees kept per agent; ``value``: best value found so far, or None;
with ``tries`` > 1 also ``try`` (1-based) and ``tries``, and ``elapsed`` counts within the try)."""


def _max_rows(model: CompiledModel, budget: int) -> int:
    """Rows of exact forward evaluation that fit an eighth of the memory budget (a row holds
    the state, each agent's node and observation and a probability, about twice per row kept
    in the expansion before merging, several times over in its temporaries)."""
    row = (len(model.variables) + 2 * len(model.agents) + 1) * 8
    return max(1, min(DEFAULT_MAX_ROWS, budget // (16 * 8 * row)))


def evaluate(
    model: CompiledModel,
    policy: Policy,
    horizon: int | None = None,
    samples: int | None = None,
    seed: int = 0,
    max_memory: int | None = None,
) -> dict[str, Any]:
    """The value record of ``policy`` (see the module docstring): exact when feasible within
    ``max_memory`` bytes (default: :func:`~macdec_dsl.memory.default_budget`; 0: never exact),
    else Monte Carlo with ``samples`` episodes (default :data:`DEFAULT_SAMPLES`)."""
    h = model.horizon if horizon is None else horizon
    budget = default_budget() if max_memory is None else max_memory
    if budget > 0 and exact_feasible(model):
        try:
            value = evaluate_exact(model, policy, horizon=h, max_rows=_max_rows(model, budget)).value
            return {"kind": "exact", "value": value, "horizon": h}
        except ValueOverflow:
            raise
        except MacdecError:
            pass  # too many reachable rows: estimate instead
    from .simulate import simulate

    episodes = DEFAULT_SAMPLES if samples is None else samples
    result = simulate(model, policy, episodes=episodes, seed=seed, horizon=h)
    return {
        "kind": "monte-carlo",
        "mean": result.mean,
        "ci95": result.ci95,
        "episodes": result.episodes,
        "horizon": h,
        "seed": seed,
    }


def solve(
    model: CompiledModel,
    algorithm: str = AUTO,
    horizon: int | None = None,
    max_trees: int = 5,
    seed: int = 0,
    time_limit: float | None = None,
    samples: int | None = None,
    progress: Progress | None = None,
    stages: int | None = 6,
    stage_effort: StageSettings | None = None,
    tries: int = 1,
    max_memory: int | None = None,
    tree_limit: int = DEFAULT_TREE_LIMIT,
    options: Any = None,
) -> Policy:
    """Plan with ``algorithm`` (a name of :data:`ALGORITHMS`: ``"o-mbdp"``, ``"o-dp"``,
    ``"g-dice"``, or ``"auto"``, the default, which picks one by
    :func:`~macdec_dsl.planners.registry.choose_algorithm` and records why in the policy's
    ``planner["chosen_by"]``) and evaluate the policy.

    ``horizon`` defaults to the model's; ``max_trees`` and ``seed`` are O-MBDP's (trees kept per
    agent and level; random restarts and belief points); ``time_limit`` is in seconds;
    ``samples`` is the number of Monte Carlo episodes when exact evaluation is not feasible;
    ``stages`` is the number of option levels O-MBDP plans above the heuristic on models too
    large for exact evaluation (planners/staged.py; None plans one level per step instead), and
    ``stage_effort`` that planner's search effort (points, restarts, iterations, samples,
    passes; the defaults of ``StageSettings``). ``tries`` > 1 (O-MBDP only) plans once per seed
    ``seed``, ``seed + 1``, ... and keeps the best policy (see :func:`_best_of`); a time limit
    is shared by the tries. ``max_memory`` (bytes; default
    :func:`~macdec_dsl.memory.default_budget`) decides between exact and Monte Carlo
    evaluation (O-MBDP) or refuses (O-DP); ``tree_limit`` is O-DP's bound on trees per agent;
    ``options`` is a planner's own settings (G-DICE: a
    :class:`~macdec_dsl.planners.gdice.GDiceSettings`; its seed and time limit are the ones
    given here).

    A stop request (:func:`~macdec_dsl.stop.request_stop`, Ctrl-C in the CLI) makes
    the planner finish the best complete policy it can quickly; the policy is then marked
    ``interrupted`` in its planner settings and evaluated as usual. Raises
    :class:`MacdecError` on bad settings or when the model is too large for the planner.
    """
    if algorithm not in ALGORITHMS:
        raise MacdecError(f"unknown algorithm {algorithm!r}; expected one of {', '.join(ALGORITHMS)}")
    chosen_by = None
    second = None
    if algorithm == AUTO:
        algorithm, options, chosen_by = auto_choice(model, options)
        second = auto_second(model, algorithm)
    h = model.horizon if horizon is None else horizon
    if (problem := horizon_problem(h)) is not None:
        raise MacdecError(problem)
    _positive_int(max_trees, "max_trees")
    _positive_int(tree_limit, "the tree limit")
    if samples is not None:
        _positive_int(samples, "the number of samples")
    if max_memory is not None:
        _positive_int(max_memory, "the memory budget")
    if time_limit is not None and not time_limit > 0:
        raise MacdecError(f"the time limit must be a positive number of seconds, not {time_limit!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise MacdecError(f"the seed must be a non-negative integer, not {seed!r}")
    _positive_int(tries, "the number of tries")
    if tries > 1 and not PLANNERS[algorithm].seeded:
        seeded = ", ".join(name for name, p in PLANNERS.items() if p.seeded)
        raise MacdecError(f"tries > 1 is for {seeded} only ({algorithm} does not depend on the seed)")
    job = Request(
        algorithm=algorithm,
        horizon=h,
        max_trees=max_trees,
        seed=int(seed),
        time_limit=time_limit,
        samples=samples,
        stages=stages,
        stage_effort=stage_effort,
        max_memory=default_budget() if max_memory is None else int(max_memory),
        tree_limit=tree_limit,
        options=options,
    )
    if second is not None and tries == 1 and time_limit is None:
        return _auto_best(model, job, second, chosen_by or "", progress)
    policy = _best_of(model, job, tries, progress) if tries > 1 else _solve_once(model, job, progress)
    if chosen_by is not None:
        policy.planner["chosen_by"] = chosen_by
    return policy


def _auto_best(
    model: CompiledModel, job: Request, second: str, why: str, progress: Progress | None
) -> Policy:
    """``auto`` on a small model: plan with ``job``'s planner and with ``second`` (its default
    settings) and keep the better policy, compared on the same footing (exact values where
    the model allows, else one common set of Monte Carlo episodes); ties keep the first. The
    policy records both values (``auto_values``) and why it was kept (``chosen_by``)."""
    compare_seed = int(np.random.SeedSequence([job.seed, 2]).generate_state(1)[0])
    other = replace(job, algorithm=second, options=None)
    first = _solve_once(model, job, progress)
    if stop_requested():  # asked to stop: the first planner's policy, as one planner would
        first.planner["chosen_by"] = why
        return first
    then = _solve_once(model, other, progress)
    values = []
    for policy in (first, then):
        record = policy.value or {}
        if record.get("kind") != "exact":
            record = evaluate(model, policy, job.horizon, job.samples, compare_seed, job.max_memory)
        values.append(float(record["value"] if record["kind"] == "exact" else record["mean"]))
    best, name = (then, second) if values[1] > values[0] + 1e-9 else (first, job.algorithm)
    shown = f"{job.algorithm} {values[0]:.6g}, {second} {values[1]:.6g}"
    best.planner["chosen_by"] = f"{why}; on a small model {second} planned too ({shown}): {name} kept"
    best.planner["auto_values"] = {job.algorithm: values[0], second: values[1]}
    return best


def _solve_once(model: CompiledModel, job: Request, progress: Progress | None) -> Policy:
    started = time.perf_counter()
    outcome = PLANNERS[job.algorithm].run(model, job, progress, started)
    policy, stats, fallback = outcome.policy, outcome.stats, outcome.fallback
    planner_value = policy.value
    planner = {**_untimed(policy.planner), **job.settings()}
    planner["time_limited"] = bool(fallback is not None or stats.get("time_limited", False))
    if fallback is not None:
        planner["name"] = fallback
        planner["fallback"] = fallback
        planner["odp_levels_done"] = stats.pop("odp_levels_done", 0)
        planner["fallback_reason"] = stats.pop("fallback_reason", "")
    if stop_requested():
        planner["interrupted"] = True
    planner["stats"] = _plain(_untimed(stats))
    if planner_value is not None:
        planner["planner_value"] = _plain(planner_value)
    policy.planner = planner
    policy.horizon = job.horizon
    if planner_value is not None and planner_value.get("kind") == "exact":
        # the planner computed the policy's exact value (the tests check it against evaluate_exact)
        policy.value = {"kind": "exact", "value": float(planner_value["value"]), "horizon": job.horizon}
    elif planner_value is not None and planner_value.get("kind") == "monte-carlo" and job.samples is None:
        # the planner's own estimate on fresh episodes (G-DICE: apart from its selection episodes)
        policy.value = _plain(planner_value)
    elif stop_requested():  # asked to stop: estimate at once rather than try an exact evaluation
        policy.value = evaluate(model, policy, job.horizon, job.samples, job.seed, max_memory=0)
    else:
        policy.value = evaluate(model, policy, job.horizon, job.samples, job.seed, job.max_memory)
    _check_finite(model, policy, job)
    return policy


def _check_finite(model: CompiledModel, policy: Policy, job: Request) -> None:
    """Raise :class:`~macdec_dsl.overflow.ValueOverflow` if the policy's value is not a number:
    evaluated apart from the planner, which finds the reward that overflows (and raises there)."""
    record = policy.value or {}
    value = float(record["value"] if record.get("kind") == "exact" else record.get("mean", 0.0))
    if math.isfinite(value):
        return
    evaluate(model, policy, job.horizon, job.samples, job.seed, job.max_memory)
    check_value(value, "value of the policy")


def _best_of(model: CompiledModel, job: Request, tries: int, progress: Progress | None) -> Policy:
    """Plan with seeds ``seed .. seed + tries - 1`` and keep the best policy. The policies are
    compared on the same footing: their exact values when the model is small enough, else
    their means on one common set of Monte Carlo episodes drawn apart from the episodes of the
    reported value (so the choice does not inflate it). Ties go to the earlier seed. With a time
    limit, each try gets what the earlier ones left; a try that would start after it passed (or
    after a stop request) is not run (at least one always is) and the policy is marked
    ``time_limited``. The chosen policy's ``planner`` records ``tries``, ``try_seeds``,
    ``try_values`` (the compared values) and ``try_chosen`` (1-based); its ``value`` is measured as for one try, with ``seed``.

    Without a time limit the tries are the jobs of the running backend (macdec_dsl.backend), run
    in parallel where it has several workers, with the same result; each try's progress events
    are passed on when it has finished."""
    started = time.perf_counter()
    seed, h = job.seed, job.horizon
    compare_seed = int(np.random.SeedSequence([seed, tries]).generate_state(1)[0])
    seeds: list[int] = []
    values: list[float] = []
    best: Policy | None = None
    chosen = 0
    ran = None
    if job.time_limit is None and current_backend().slots() > 1:
        jobs = [
            functools.partial(_try_job, model, replace(job, seed=s), compare_seed)
            for s in range(seed, seed + tries)
        ]
        ran = iter(run_jobs(jobs, (seed,)))
    for j in range(tries):
        left = None if job.time_limit is None else job.time_limit - (time.perf_counter() - started)
        if best is not None and ((left is not None and left <= 0) or stop_requested()):
            break
        noted = _noted(progress, {"try": j + 1, "tries": tries})
        if ran is not None:
            policy, value, events = next(ran)
            if noted is not None:
                for event in events:
                    noted(event)
        else:
            one = replace(job, seed=seed + j, time_limit=None if left is None else max(left, 1e-3))
            policy, value = _one_try(model, one, compare_seed, noted)
        seeds.append(seed + j)
        values.append(value)
        if best is None or value > values[chosen] + 1e-12:
            best, chosen = policy, j
    assert best is not None
    best.planner = {
        **best.planner,
        "seed": seed,
        "tries": tries,
        "try_seeds": seeds,
        "try_values": values,
        "try_chosen": chosen + 1,
    }
    if len(seeds) < tries:
        best.planner["time_limited"] = True
    if chosen > 0:  # measured with the chosen try's own seed: measure it as one try would
        best.value = evaluate(model, best, h, job.samples, seed, job.max_memory)
    return best


def _one_try(
    model: CompiledModel, one: Request, compare_seed: int, progress: Progress | None
) -> tuple[Policy, float]:
    """One try's policy and the value it is compared by (see :func:`_best_of`)."""
    policy = _solve_once(model, one, progress)
    record = evaluate(model, policy, one.horizon, one.samples, compare_seed, one.max_memory)
    return policy, float(record["value"] if record["kind"] == "exact" else record["mean"])


def _try_job(
    model: CompiledModel, one: Request, compare_seed: int, rng: np.random.Generator
) -> tuple[Policy, float, list[dict[str, Any]]]:
    """:func:`_one_try` as a backend job (``rng`` unused: a try draws from its own seed), with
    the progress events it reported."""
    events: list[dict[str, Any]] = []
    policy, value = _one_try(model, one, compare_seed, events.append)
    return policy, value, events


def _noted(progress: Progress | None, note: dict[str, Any]) -> Progress | None:
    """``progress`` with ``note`` added to every event."""
    if progress is None:
        return None
    report = progress
    return lambda event: report({**event, **note})


def _positive_int(value: Any, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise MacdecError(f"{what} must be a positive integer, not {value!r}")


def _untimed(value: Any) -> Any:
    """``value`` without wall-clock figures (keys ``seconds`` and ``*_seconds``, at any depth),
    so that a policy file is byte-identical for identical inputs and seeds; the CLI reports
    how long a solve took on its own output."""
    if isinstance(value, dict):
        return {
            k: _untimed(v) for k, v in value.items() if not (k == "seconds" or str(k).endswith("_seconds"))
        }
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _plain(value: Any) -> Any:
    """``value`` with numpy scalars and tuples turned into plain JSON values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
