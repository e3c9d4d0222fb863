"""G-DICE: graph-based direct cross-entropy search over finite-state controllers.

Omidshafiei, Agha-mohammadi, Amato, Liu, How and Vian (ICRA 2016), and the macro-action
version in Amato et al. (JAIR 2019). Each agent gets a controller of ``nodes`` *free* nodes;
a node runs an option, and when that option terminates under the agent's observation o the
agent moves to the node chosen by (node, o). The search keeps, per agent,

* ``option[k]``: a distribution over the options node k runs;
* ``next[k, o]``: a distribution over the node entered from node k after observation o;
* ``start[o0]``: a distribution over the first node under each initial observation o0;

and each iteration (1) samples ``samples`` joint controllers, (2) scores each by the mean
discounted return of ``episodes`` episodes, all controllers in one batch (planners/fleet.py)
on common initial states, (3) takes the ``elite`` best and moves every distribution toward
the elite's frequencies, ``p <- (1 - learning_rate) p + learning_rate f``, and (4) keeps the
best controller found, re-scored on one fixed set of episodes (or exactly, on small models),
so the noise maximum of a batch does not win.

Design decisions (measured in bench/gdice.py, written up in docs/gdice.md):

* **Default node.** Besides the free nodes every controller has a fixed *tail*: the domain's
  heuristic as a controller (node m runs option m, then the heuristic's next option; where
  the domain has no heuristic, or its choice is illegal, the first legal option). Every
  ``next`` and ``start`` distribution has one more category, DEFAULT: enter the tail node of
  the heuristic's choice after the node's option under o. So the heuristic itself is a
  controller of the search space (all DEFAULT), and DEFAULT is always legal.
* **Legality (the sampling rule).** A node's option is fixed per sampled controller. The
  distribution of ``next[k, o]`` (and ``start[o0]``) is restricted to DEFAULT and the free
  nodes whose option may start under o (``option.init[o]``) and renormalised; if those carry
  no mass, DEFAULT is taken. Options that cannot be used in a complete controller (one of
  their terminal observations admits no usable successor) are never sampled. Hence every
  sampled controller is legal, and so is the policy extracted from it.
* **Lazy transitions.** Observations at termination can be many (1,944 per robot in warehouse
  scenario 3), so a (node, o) entry is drawn only when an episode first needs it (fleet.py).
  The entries drawn are exactly the visited ones: only they are updated from the elite (an
  entry no elite visited keeps its distribution), and a node's option distribution is
  updated only from elite controllers that entered the node.
* **Unvisited entries.** The returned controller takes DEFAULT (the heuristic's choice) at
  every (node, o) its scoring episodes never visited, instead of a random successor.
* **Bias.** Where the domain has a heuristic (or an ``init`` policy is given) it is embedded
  in the free nodes (its first ``nodes`` nodes, breadth first from the start): the initial
  distributions put weight ``bias`` on the embedded choice (DEFAULT where it has none; a
  leaf of an ``init`` policy tree continues at its root, so a finite plan is repeated) and
  spread the rest uniformly. The heuristic controller, the ``init`` policy and the embedded
  ``init`` (every embedded choice taken) are judged before the first iteration, so the
  result is never worse than them on the selection episodes.
* **Elitism.** The best controller so far is scored as one more sample of every iteration,
  on the same initial states, and may be elite. The iteration's best sample is judged only
  when it beats it there by two paired standard errors.
* **Playoff.** On large models the final best and the last few bests it replaced are judged
  again on other, more episodes, and the winner is returned (the maximum of many
  comparisons on one validation set is optimistic); its value is then estimated on fresh
  episodes again.

Invariants: every controller sampled, scored, compared or returned passes
:func:`~macdec_dsl.policy.validate_policy` (kind ``fsc``, reachable nodes only, every terminal
observation of a node's option covered by a node legal under it); everything random flows from
``seed`` (job j of iteration t gets a generator seeded by (seed, 8, t, j), see
planners/workers.py) and the number of jobs per iteration is fixed, so the result does not
depend on the number of worker processes.
"""

from __future__ import annotations

import copy
import functools
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ..errors import MacdecError
from ..exact import evaluate_exact
from ..model import CompiledModel
from ..observations import initial_observations
from ..policy import Controller, Policy, controllers, heuristic_policy, validate_policy
from ..runtime import plan_on_kernel, runtime_of
from ..stop import Deadline, stop_requested
from .common import PlanResult
from .context import Progress
from .gdice_judge import Best, Judge, beats, make_judge, playoff, polish_judge, purpose_seed
from .gdice_sample import Sampled, draw_next, sample_agent, update_dist
from .gdice_score import Search, controllers_of, merge_drawn, score_block
from .gdice_space import (
    NO_ENTRIES,
    AgentSpace,
    Dist,
    agent_space,
    complete,
    embed_targets,
    initial_dist,
    mode_controller,
    to_agent_policy,
)
from .ombdp import solve_ombdp
from .polish import PolishSettings, polish
from .settings import Settings
from .workers import run_jobs


@dataclass
class GDiceSettings:
    """G-DICE's effort and seed (see the module docstring).

    ``nodes`` free nodes per agent; ``samples`` joint controllers per iteration, each scored on
    ``episodes`` episodes; the ``elite`` best move the distributions with ``learning_rate``;
    at most ``iterations`` iterations or ``time_limit`` seconds (the running iteration is
    finished); ``workers`` processes (None: the running backend, macdec_dsl.backend; the result does not depend on it);
    ``init``: a policy to start from (embedded in the initial distributions and scored as a
    candidate); ``final_episodes``: fresh episodes for the reported value on large models."""

    nodes: int = 12
    samples: int = 60
    episodes: int = 100
    elite: int = 6
    learning_rate: float = 0.2
    iterations: int = 100
    seed: int = 0
    time_limit: float | None = None
    workers: int | None = None
    init: Policy | None = None
    final_episodes: int = 10_000
    polish: int = 12


@dataclass(frozen=True)
class Tuning:
    """Knobs below the public settings, measured in bench/gdice.py.

    ``bias``: initial weight of the embedded heuristic (or init) choice; ``unvisited``: what the
    returned controller does at a (node, o) its scoring episodes never visited ("heuristic":
    DEFAULT; "sample": a draw from the final distribution, as plain G-DICE's sample would
    hold; "uniform": a uniform legal successor); the search itself is the same for all three;
    ``validation_episodes``: fixed episodes on which candidates are compared (large models);
    ``jobs``: scoring jobs per iteration (fixed, so results do not depend on the workers);
    ``elitism``: the best controller so far is scored as one more sample of every iteration
    (and may be elite); ``validate_z``: the iteration's best sample is judged only when its score beats the best
    controller's, run on the same initial states, by this many paired standard errors;
    ``playoff``: on large models the best controller and the last ``playoff`` bests it
    replaced are compared again at the end on ``playoff_episodes`` other fixed episodes (the
    winner's curse of many comparisons on the same validation episodes); ``ramp``: the scoring horizon grows geometrically from ``ramp_start`` steps to the horizon
    over this fraction of the iterations (0: always the full horizon); ``polish_episodes``:
    episodes recorded per agent step of the local search; under a time limit the searches get
    1 - ``polish_share`` of it and the local search the rest."""

    bias: float = 0.9
    unvisited: Literal["heuristic", "sample", "uniform"] = "heuristic"
    validation_episodes: int = 2000
    jobs: int = 2
    elitism: bool = True
    validate_z: float = 2.0
    ramp: float = 0.0
    ramp_start: int = 3
    playoff: int = 4
    playoff_episodes: int = 10_000
    schedule: Literal["joint", "alternate", "hybrid"] = "joint"
    schedules: tuple[Literal["joint", "alternate", "hybrid"], ...] = ("joint", "alternate")
    short_plans: int = 3
    polish_episodes: int = 2000
    polish_share: float = 0.5


def check_settings(settings: GDiceSettings, horizon: int) -> None:
    """Raise MacdecError on settings G-DICE cannot run with."""
    for name in ("nodes", "samples", "episodes", "elite", "final_episodes"):
        value = getattr(settings, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise MacdecError(f"g-dice: {name} must be a positive integer, not {value!r}")
    for name in ("iterations", "polish"):
        value = getattr(settings, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise MacdecError(f"g-dice: {name} must be an integer, not {value!r}")
        if value < 0:
            raise MacdecError(f"g-dice: {name} must be >= 0, not {value}")
    if settings.elite > settings.samples:
        raise MacdecError(f"g-dice: elite ({settings.elite}) must not exceed samples ({settings.samples})")
    rate = settings.learning_rate
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not 0 < rate <= 1:
        raise MacdecError(f"g-dice: learning_rate must lie in (0, 1], not {rate!r}")
    if settings.time_limit is not None and not settings.time_limit > 0:
        raise MacdecError(f"g-dice: time_limit must be positive seconds, not {settings.time_limit!r}")
    if settings.workers is not None and (isinstance(settings.workers, bool) or settings.workers < 1):
        raise MacdecError(f"g-dice: workers must be a positive integer or None, not {settings.workers!r}")
    if horizon < 1:
        raise MacdecError(f"g-dice: the horizon must be positive, not {horizon}")


def solve_gdice(
    model: CompiledModel,
    horizon: int | None = None,
    settings: GDiceSettings | None = None,
    progress: Progress | None = None,
) -> PlanResult:
    """Plan with G-DICE (see the module docstring) and return the best controller found as an
    ``fsc`` policy, valued exactly on small models, else on ``final_episodes`` fresh episodes."""
    return run_gdice(model, horizon, settings, progress, Tuning())


def run_gdice(
    model: CompiledModel,
    horizon: int | None,
    settings: GDiceSettings | None,
    progress: Progress | None,
    tuning: Tuning,
) -> PlanResult:
    """:func:`solve_gdice` with the knobs of :class:`Tuning` (bench/gdice.py measures them)."""
    started = time.perf_counter()
    cfg = settings or GDiceSettings()
    h = model.horizon if horizon is None else horizon
    check_settings(cfg, h)
    deadline = Deadline(cfg.time_limit, started)
    firsts = initial_observations(model)
    spaces = [agent_space(a, firsts[i]) for i, a in enumerate(model.agents)]
    rows = len(tuning.schedules) * cfg.iterations * (cfg.samples + 1) * cfg.episodes
    plan_on_kernel(model, rows * h * len(model.agents))
    ctx = Search(model, runtime_of(model).engine, spaces, cfg.nodes, h, model.discount)
    embed, candidates = _starting_points(model, spaces, cfg.init, cfg.nodes)
    judge, first_value = make_judge(
        model, h, tuning.validation_episodes, purpose_seed(cfg.seed, 3), candidates[0][1]
    )
    best = Best(candidates[0][1], candidates[0][0], first_value, True, [(0, first_value)])
    skipped: dict[str, str] = {}
    for name, ctrls in candidates[1:]:
        try:
            value = judge(ctrls)
        except MacdecError as exc:  # e.g. a policy tree shorter than the horizon: embedded only
            skipped[name] = str(exc)
            continue
        if value > best.value:
            best.replace_with(Best(ctrls, name, value, False, [(0, value)]), tuning.playoff)
    if cfg.init is None and judge.exact and tuning.short_plans > 0:
        seeded = _short_plans(model, spaces, cfg, h, judge, tuning.short_plans)
        if seeded is not None and seeded[3] > best.value:
            name, embed, mode, value = seeded
            best.replace_with(Best(mode, name, value, True, [(0, value)]), tuning.playoff)
    targets = [
        embed_targets(space, cfg.nodes, None if embed is None else embed.agents[i])
        for i, space in enumerate(spaces)
    ]
    dists = [initial_dist(space, cfg.nodes, tuning.bias, t) for space, t in zip(spaces, targets, strict=True)]
    if cfg.init is not None:  # the init policy as the search's initial mode, a candidate too
        mode = [mode_controller(space, t) for space, t in zip(spaces, targets, strict=True)]
        value = judge(mode)
        if value > best.value:
            best.replace_with(Best(mode, "init (embedded)", value, True, [(0, value)]), tuning.playoff)
    searches = []
    search_deadline = deadline.scaled(1.0 - tuning.polish_share) if cfg.polish > 0 else deadline
    for j, schedule in enumerate(tuning.schedules):
        left = search_deadline.remaining()
        remaining = None if left is None else max(left, 0.0) / (len(tuning.schedules) - j)
        searches.append(
            _search(
                ctx,
                cfg,
                replace(tuning, schedule=schedule),
                copy.deepcopy(dists),
                copy.deepcopy(best),
                judge,
                j,
                Deadline(remaining),
                progress,
            )
        )
    outcomes = [
        {"schedule": sch, "iterations_done": x.done, "best_score": x.best.value, "best_source": x.best.source}
        for sch, x in zip(tuning.schedules, searches, strict=True)
    ]
    win = max(range(len(searches)), key=lambda j: (searches[j].best.value, -j))  # ties: the first
    best, dists = searches[win].best, searches[win].dists
    others = [x.best for j, x in enumerate(searches) if j != win]
    best.replaced = (
        [*others, *best.replaced][-max(tuning.playoff, len(others)) :] if tuning.playoff > 0 else []
    )
    done = sum(x.done for x in searches)
    playoff_means = playoff(model, h, best, judge, tuning.playoff, tuning.playoff_episodes, cfg.seed)
    final = refill(spaces, dists, best, tuning.unvisited, np.random.default_rng([cfg.seed, 11]))
    polished = None
    if cfg.polish > 0 and not stop_requested():
        effort = PolishSettings(sweeps=cfg.polish, episodes=tuning.polish_episodes)
        report = (
            None if progress is None else _polish_progress(progress, cfg, tuning, len(spaces), best.value)
        )
        final, moves = polish(
            model, final, spaces, h, polish_judge(judge, cfg.seed), cfg.seed, effort, deadline, report
        )
        polished = {"sweeps": cfg.polish, "before": best.value, "steps": moves}
    result = _result(model, cfg, tuning, spaces, best, final, judge, h, done, started)
    result.stats["searches"] = outcomes  # before the playoff
    if polished is not None:
        result.stats["polish"] = polished
    if skipped:
        result.stats["candidates_skipped"] = skipped
    if playoff_means is not None:
        result.stats["playoff_means"] = playoff_means
    return result


@dataclass
class Found:
    """One search's outcome: its best controller, its final distributions, iterations run."""

    best: Best
    dists: list[Dist]
    done: int


def _search(
    ctx: Search,
    cfg: GDiceSettings,
    tuning: Tuning,
    dists: list[Dist],
    best: Best,
    judge: Judge,
    stream: int,
    deadline: Deadline,
    progress: Progress | None,
) -> Found:
    """Up to ``cfg.iterations`` iterations of one schedule, on random stream ``stream``."""
    done = 0
    levels = _levels(cfg, tuning, len(ctx.spaces))
    for it in range(cfg.iterations):
        if deadline.due():
            break
        _iterate(ctx, cfg, tuning, dists, best, judge, stream, it)
        done = it + 1
        if progress is not None:
            progress(
                {
                    "level": stream * cfg.iterations + done,
                    "levels": levels,
                    "trees": [cfg.nodes] * len(ctx.spaces),
                    "value": best.value,
                }
            )
    return Found(best, dists, done)


def _levels(cfg: GDiceSettings, tuning: Tuning, n_agents: int) -> int:
    """Progress steps of a solve: the searches' iterations, then the local search's agent steps."""
    return cfg.iterations * len(tuning.schedules) + cfg.polish * n_agents


def _polish_progress(
    progress: Progress, cfg: GDiceSettings, tuning: Tuning, n_agents: int, value: float
) -> Callable[[int, int, float | None], None]:
    """The local search's progress as G-DICE's progress events (after the searches' levels)."""
    done = cfg.iterations * len(tuning.schedules)

    def report(step: int, steps: int, found: float | None) -> None:
        event = {
            "level": done + step,
            "levels": _levels(cfg, tuning, n_agents),
            "trees": [cfg.nodes] * n_agents,
        }
        progress({**event, "value": value if found is None else found})

    return report


def _short_plans(
    model: CompiledModel,
    spaces: list[AgentSpace],
    cfg: GDiceSettings,
    h: int,
    judge: Judge,
    longest: int,
) -> tuple[str, Policy, list[Controller], float] | None:
    """Small models: O-MBDP's plans for the horizons 1..``longest`` (below ``h``), each repeated
    as a controller of the search's shape (a leaf continues at the root), judged at ``h``;
    the best as (name, plan, controller, value), or None when none could be made."""
    found: tuple[str, Policy, list[Controller], float] | None = None
    for short in range(1, min(longest, h - 1) + 1):
        try:
            plan = solve_ombdp(model, horizon=short, settings=Settings(seed=cfg.seed, workers=1)).policy
            targets = [embed_targets(s, cfg.nodes, plan.agents[i]) for i, s in enumerate(spaces)]
            mode = [mode_controller(s, t) for s, t in zip(spaces, targets, strict=True)]
            value = judge(mode)
        except MacdecError:
            continue
        if found is None or value > found[3]:
            found = (f"O-MBDP h={short} plan, repeated", plan, mode, value)
    return found


def _starting_points(
    model: CompiledModel, spaces: list[AgentSpace], init: Policy | None, nodes: int
) -> tuple[Policy | None, list[tuple[str, list[Controller]]]]:
    """The policy embedded in the initial distributions (init, else the heuristic, else none)
    and the candidates scored before the first iteration: the tail alone (as a controller of
    the search's shape, every choice DEFAULT), then the init policy."""
    has_heuristic = all(a.heuristic is not None for a in model.agents)
    tails = [
        complete(
            s, np.full(nodes, int(np.argmax(s.usable)), dtype=np.int64), nodes + s.first_default, NO_ENTRIES
        )
        for s in spaces
    ]
    candidates = [("heuristic" if has_heuristic else "default", tails)]
    embed = heuristic_policy(model) if has_heuristic else None
    if init is not None:
        validate_policy(init, model, "g-dice init policy")
        candidates.append(("init", controllers(init, model)))
        embed = init
    return embed, candidates


def _iterate(
    ctx: Search,
    cfg: GDiceSettings,
    tuning: Tuning,
    dists: list[Dist],
    best: Best,
    judge: Judge,
    stream: int,
    it: int,
) -> None:
    """One cross-entropy iteration: sample, score (in jobs), update, keep the best."""
    rng = np.random.default_rng([cfg.seed, 7, stream, it])
    n = cfg.nodes
    sampled = [sample_agent(d, s, cfg.samples, rng) for d, s in zip(dists, ctx.spaces, strict=True)]
    focus = _focus(tuning, it, cfg.iterations, len(dists)) if best.shaped else None
    frozen = tuple(focus is not None and i != focus for i in range(len(dists)))
    for i, c in enumerate(best.ctrls):
        if frozen[i]:  # every sample of this agent is the best controller's part
            first = c.start[ctx.spaces[i].firsts]
            sampled[i] = Sampled(np.tile(c.option[:n], (cfg.samples, 1)), np.tile(first, (cfg.samples, 1)))
    known: tuple[int, list[np.ndarray]] | None = None
    if best.shaped and (tuning.elitism or focus is not None):  # the best so far: one more sample
        sampled = [
            Sampled(
                np.concatenate([smp.option, c.option[None, :n]]),
                np.concatenate([smp.start, c.start[space.firsts][None, :]]),
            )
            for smp, c, space in zip(sampled, best.ctrls, ctx.spaces, strict=True)
        ]
        known = (cfg.samples, [c.next[:n] for c in best.ctrls])
    total = cfg.samples + (known is not None)
    s0 = ctx.engine.sample_initial(cfg.episodes, rng)
    none = np.full((cfg.episodes, len(ctx.spaces)), -1, dtype=np.int64)
    obs0 = ctx.engine.sample_observations(s0, none, rng, initial=True)
    horizon = scoring_horizon(ctx.horizon, it, cfg.iterations, tuning)
    bounds = [int(b) for b in np.linspace(0, total, min(tuning.jobs, total) + 1).round()]
    reference = None if known is not None else best.ctrls
    jobs = [
        functools.partial(
            score_block,
            ctx,
            horizon,
            dists,
            sampled,
            lo,
            hi,
            s0,
            obs0,
            reference if j == 0 else None,
            known,
            frozen,
        )
        for j, (lo, hi) in enumerate(itertools.pairwise(bounds))
    ]
    results = run_jobs(jobs, (cfg.seed, 8, stream, it), cfg.workers)
    returns = np.concatenate([r.returns for r in results])
    incumbent = returns[known[0]] if known is not None else results[0].reference
    assert incumbent is not None
    scores = returns.mean(axis=1)
    elite = np.argsort(-scores, kind="stable")[: cfg.elite]
    drawn = [merge_drawn([r.drawn[i] for r in results], bounds[:-1]) for i in range(len(dists))]
    top = int(elite[0])
    if (known is None or top != known[0]) and beats(returns[top], incumbent, tuning.validate_z):
        ctrls, visited = controllers_of(ctx, sampled, drawn, top)
        value = judge(ctrls)
        if value > best.value:
            found = Best(ctrls, f"iteration {it + 1}", value, True, [(it + 1, value)], visited)
            best.replace_with(found, tuning.playoff)
    for i, dist in enumerate(dists):
        if not frozen[i]:
            update_dist(dist, sampled[i], drawn[i], elite, cfg.learning_rate)


def _focus(tuning: Tuning, it: int, iterations: int, n_agents: int) -> int | None:
    """The agent whose distributions iteration ``it`` samples while the others play the best
    controller's parts (None: every agent samples; see ``Tuning.schedule``)."""
    if tuning.schedule == "joint" or n_agents < 2:
        return None
    if tuning.schedule == "hybrid":  # joint for the first half, then alternating
        if it < iterations // 2:
            return None
        it -= iterations // 2
    phase = it % (n_agents + 1)
    return None if phase == 0 else phase - 1


def scoring_horizon(horizon: int, it: int, iterations: int, tuning: Tuning) -> int:
    """The horizon samples are scored with at iteration ``it`` (see ``Tuning.ramp``)."""
    span = tuning.ramp * iterations
    if span <= 0 or it >= span or tuning.ramp_start >= horizon:
        return horizon
    return min(horizon, round(tuning.ramp_start * (horizon / tuning.ramp_start) ** (it / span)))


def refill(
    spaces: list[AgentSpace],
    dists: list[Dist],
    best: Best,
    mode: str,
    rng: np.random.Generator,
) -> list[Controller]:
    """The best controller with its unvisited free entries drawn anew (the ablation of the
    DEFAULT rule): from the final distributions (``"sample"``, what plain G-DICE's complete
    sample would hold there) or uniformly among the legal successors (``"uniform"``)."""
    if mode == "heuristic" or best.visited is None or not best.shaped:
        return best.ctrls
    out = []
    for space, dist, ctrl, seen in zip(spaces, dists, best.ctrls, best.visited, strict=True):
        n = seen.shape[0]
        option = ctrl.option[:n]
        k, o = np.nonzero(space.terminal[option] & ~seen)
        use = dist if mode == "sample" else Dist(dist.option, np.ones_like(dist.next), dist.start)
        nxt = ctrl.next.copy()
        nxt[k, o] = draw_next(use, space, np.tile(option, (k.size, 1)), k, o, rng)
        out.append(Controller(ctrl.option, nxt, ctrl.start))
    return out


def _result(
    model: CompiledModel,
    cfg: GDiceSettings,
    tuning: Tuning,
    spaces: list[AgentSpace],
    best: Best,
    final: list[Controller],
    judge: Judge,
    h: int,
    done: int,
    started: float,
) -> PlanResult:
    """The best controller (``final``: as completed for the result) as a validated policy with
    its value record and planner settings."""
    from ..simulate import simulate

    agents = [to_agent_policy(a, spaces[i], final[i]) for i, a in enumerate(model.agents)]
    policy = Policy(model_hash=model.content_hash(), domain=model.name, horizon=h, agents=agents)
    validate_policy(policy, model, "g-dice result")
    planning = time.perf_counter() - started
    if judge.exact:
        value = evaluate_exact(model, policy, horizon=h).value
        policy.value = {"kind": "exact", "value": value, "horizon": h}
    else:
        seed = purpose_seed(cfg.seed, 4)
        sim = simulate(model, policy, episodes=cfg.final_episodes, seed=seed, horizon=h)
        value = sim.mean
        policy.value = {
            "kind": "monte-carlo",
            "mean": sim.mean,
            "ci95": sim.ci95,
            "episodes": sim.episodes,
            "horizon": h,
            "seed": seed,
        }
    time_limited = done < cfg.iterations * len(tuning.schedules)
    policy.planner = {
        "name": "g-dice",
        "nodes": cfg.nodes,
        "samples": cfg.samples,
        "episodes": cfg.episodes,
        "elite": cfg.elite,
        "learning_rate": cfg.learning_rate,
        "iterations": cfg.iterations,
        "seed": cfg.seed,
        "time_limit": cfg.time_limit,
        "init": cfg.init is not None,
        "polish": cfg.polish,
        "iterations_done": done,
        "best_score": best.value,
        "best_source": best.source,
        "selection": {
            "kind": "exact" if judge.exact else "monte-carlo",
            "episodes": None if judge.exact else judge.episodes,
        },
        "unvisited": tuning.unvisited,
        "bias": tuning.bias,
        "schedules": list(tuning.schedules),
        "time_limited": time_limited,
        "interrupted": time_limited and stop_requested(),
        "seconds": planning,
    }
    stats = {
        "iterations_done": done,
        "validations": judge.calls,
        "best_history": [[k, v] for k, v in best.history],
        "planning_seconds": planning,
        "seconds": time.perf_counter() - started,
        "nodes_used": [len(a.nodes) for a in agents],
        "visited_entries": None if best.visited is None else [int(v.sum()) for v in best.visited],
    }
    return PlanResult(policy=policy, value=float(value), stats=stats)
