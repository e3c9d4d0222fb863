"""O-MBDP's settings: the effort and the mechanisms it plans with (docs/planners.md)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class StageSettings:
    """Effort of the staged Monte Carlo planner (staged.py); its cost is about
    stages x points x (restarts + 1) x iterations x agents best responses of 2 rollout batches."""

    points: int = 2  # belief points per level below the top
    restarts: int = 1  # random starts per point, besides the heuristic's trees
    iterations: int = 2  # rounds of best responses per start
    samples: int = 100  # rollouts per root option and point
    top_restarts: int = 3  # random starts at b0 (each simulated on fresh episodes)
    top_samples: int = 400
    passes: int = 1  # planning passes; each further one takes its points from the last policy


@dataclass
class Settings:
    """Effort and mechanisms of O-MBDP (docs/planners.md). With exact evaluation of a model
    whose options last one step, points are labelled (``labels``), sampled first from the
    ``portfolio`` (or, above ``block_horizon``, from chained plans of the ``blocks``
    horizons), and up to ``passes`` - 1 improvement passes re-plan at the best policy's own
    points."""

    max_trees: int = 5
    restarts: int = 4
    iterations: int = 20
    episodes: int = 2000
    seed: int = 0
    portfolio: tuple[str, ...] = ("mdp",)  # first pass's point heuristics
    point_history: str = "options"  # what the first pass's points condition on (points.rollout)
    block_horizon: int = 10  # above it (exact one-step models) the first points are chained plans
    blocks: tuple[int, ...] = (3, 4, 5, 6)  # the short horizons chained for those points
    labels: int = 4  # exact one-step models: labelled points, labels per agent per kept tree (0: off)
    conditioned: int = 2  # first pass: history-conditioned points per kept tree and heuristic
    passes: int = 8  # exact mode: bottom-up passes (each further one at the last policy's points)
    full_work: int = 5_000_000  # kernel entries x horizon up to which the mechanisms above apply
    candidate_limit: int = 20_000
    time_limit: float | None = None
    samples: int = 200  # Monte Carlo rollouts per option and point (large models)
    flat_limit: int | None = None  # |S| x |A| above which evaluation is Monte Carlo (None: no cap)
    max_memory: int | None = None  # bytes for exact evaluation (None: memory.default_budget())
    stages: int | None = 6  # Monte Carlo mode with a heuristic: option levels planned above it
    # staged mode: worker processes (None: the running backend, macdec_dsl.backend)
    workers: int | None = None
    stage: StageSettings = field(default_factory=StageSettings)
