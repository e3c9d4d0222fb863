"""The planning context of O-MBDP and its staged mode, and the vocabulary of joint trees.

A *tree spec* ``(m, children)`` is a tree one level above a kept level: root option m, then
under terminal observation o the kept tree ``children[o]`` (-1 where none). An agent's
*choice* at a point maps each key (its observation, or its label: ``Point.keys``) to a spec;
a *joint* choice is one per agent.

Invariants of :class:`PlanContext`: exactly one of ``blocks`` (exact evaluation on the
sparse kernel) and ``rollouts`` (Monte Carlo) is set when a best response runs (the exact
planner may add ``rollouts`` when an agent has too many candidates to enumerate);
``acts[i][m, o]`` and ``inits[i][m, o]`` are agent i's option tables; ``chains`` holds the
levels built so far in the running pass (bottom first), which Monte Carlo rollouts follow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..kernel import Kernel
from ..model import CompiledModel
from ..stop import Deadline
from .blocks import BlockValues
from .common import synchronous
from .points import Point
from .rollouts import Rollouts
from .settings import Settings
from .trees import Level, TreeSpec

Choice = dict[int, TreeSpec]
Joint = list[Choice]
Progress = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class Query:
    """A best-response question: agent ``i``'s best trees at ``point`` with ``k`` steps to go,
    built over the ``kept`` levels (leaves when ``first_level``), the others' trees ``fixed``."""

    i: int
    fixed: Joint
    kept: list[Level]
    k: int
    point: Point
    first_level: bool


class BestResponse(Protocol):
    """A best-response strategy: agent ``q.i``'s choice at the point and the joint value it
    reaches (exact, or estimated by rollouts). Strategies: ``respond_exact.respond_sync``,
    ``respond_exact.respond_enumerated``, ``mc.MonteCarlo``; ``search.respond_any`` picks one."""

    def __call__(self, ctx: PlanContext, q: Query) -> tuple[Choice, float]: ...


@dataclass
class PlanContext:
    """What a planning step reads and the little it remembers between steps."""

    model: CompiledModel
    settings: Settings
    rng: np.random.Generator
    deadline: Deadline
    acts: list[np.ndarray]  # per agent (options, n_obs): the primitive action of option m under o
    inits: list[np.ndarray]  # per agent (options, n_obs): option m may start under o
    sync: bool  # every option lasts one step
    blocks: BlockValues | None = None
    rollouts: Rollouts | None = None
    chains: list[list[Level]] = field(default_factory=list)
    heur_index: list[dict[int, int]] = field(default_factory=list)  # staged: option -> kept tree
    cache: dict[Any, Any] = field(default_factory=dict)  # the exact response's value block
    children: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)  # joint.legal_children
    top_estimated: bool = False  # the top level's value is a Monte Carlo estimate (search.best_joint)

    @staticmethod
    def create(
        model: CompiledModel,
        settings: Settings,
        deadline: Deadline,
        blocks: BlockValues | None = None,
        rollouts: Rollouts | None = None,
    ) -> PlanContext:
        return PlanContext(
            model=model,
            settings=settings,
            rng=np.random.default_rng(settings.seed),
            deadline=deadline,
            acts=[np.array([o.action for o in a.options], dtype=np.int64) for a in model.agents],
            inits=[np.array([o.init for o in a.options], dtype=bool) for a in model.agents],
            sync=synchronous(model),
            blocks=blocks,
            rollouts=rollouts,
        )

    @property
    def exact(self) -> BlockValues:
        """The exact value blocks (raises if the context plans by Monte Carlo)."""
        assert self.blocks is not None, "exact evaluation asked of a Monte Carlo context"
        return self.blocks

    @property
    def kernel(self) -> Kernel:
        return self.exact.kernel

    def simulator(self) -> Rollouts:
        """The batched rollouts (created on first use)."""
        if self.rollouts is None:
            self.rollouts = Rollouts.of(self.model)
        return self.rollouts
