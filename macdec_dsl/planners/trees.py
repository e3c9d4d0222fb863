"""Option trees per agent, level by level, and the exhaustive backup that builds them.

A level-k tree is a root option with, for each terminal observation o of that option, a
child: a level-(k-1) tree whose root option is legal under o. Level-1 trees are leaves (one
per option). Trees of one level are stored as arrays: ``option[t]`` and ``child[t, o]``
(index into the previous level, -1 where o is not terminal), so subtrees are shared and a
whole policy DAG is a set of small tables.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import MacdecError
from ..memory import size_text
from ..model import Agent

_uids = itertools.count()

TreeSpec = tuple[int, tuple[int, ...]]
"""A tree one level above a kept level: (root option, kept child per observation or -1)."""


@dataclass(eq=False)
class Level:
    """A set of trees of one agent whose children all lie in ``below`` (None for leaves)."""

    option: np.ndarray  # (n,) option index of each tree's root
    child: np.ndarray  # (n, n_obs) index into ``below``, -1 where not terminal
    below: Level | None = None
    depth: int = 1
    uid: int = field(default_factory=lambda: next(_uids))

    def __len__(self) -> int:
        return int(self.option.shape[0])

    def subset(self, keep: np.ndarray | list[int]) -> Level:
        keep = np.asarray(keep, dtype=np.int64)
        return Level(self.option[keep], self.child[keep], self.below, self.depth)


def leaves(agent: Agent) -> Level:
    n = len(agent.options)
    return Level(np.arange(n, dtype=np.int64), np.full((n, agent.n_obs), -1, dtype=np.int64))


def legal_children(agent: Agent, previous: Level) -> list[np.ndarray]:
    """Per observation o: the previous-level trees whose root option may start under o."""
    init = np.array([o.init for o in agent.options], dtype=bool)  # (options, obs)
    return [np.flatnonzero(init[previous.option, o]) for o in range(agent.n_obs)]


def backup_count(agent: Agent, previous: Level) -> int:
    """How many trees an exhaustive backup of ``previous`` would generate (exact, big int)."""
    legal = legal_children(agent, previous)
    return sum(math.prod(len(legal[o]) for o in opt.terminal) for opt in agent.options)


def backup(agent: Agent, previous: Level, limit: int, max_bytes: int | None = None) -> Level:
    """Every legal level-(k+1) tree over ``previous`` (refuses above ``limit`` trees, or when
    their tables would take more than ``max_bytes``)."""
    count = backup_count(agent, previous)
    if count > limit:
        raise MacdecError(
            f"an exhaustive backup for agent {agent.name} would generate {count:,} trees "
            f"(limit {limit:,}); use --algorithm o-mbdp or raise --tree-limit"
        )
    need = count * (agent.n_obs + 1) * 8
    if max_bytes is not None and need > max_bytes:
        raise MacdecError(
            f"an exhaustive backup for agent {agent.name} would generate {count:,} trees, whose "
            f"tables need {size_text(need)} (memory budget {size_text(max_bytes)}); use --algorithm "
            "o-mbdp or raise --max-memory"
        )
    legal = legal_children(agent, previous)
    options, children = [], []
    for m, opt in enumerate(agent.options):
        branches = [legal[o] for o in opt.terminal]
        if any(len(b) == 0 for b in branches):
            continue
        combos = np.array(list(itertools.product(*branches)), dtype=np.int64).reshape(-1, len(branches))
        child = np.full((combos.shape[0], agent.n_obs), -1, dtype=np.int64)
        child[:, opt.terminal] = combos
        options.append(np.full(combos.shape[0], m, dtype=np.int64))
        children.append(child)
    if not options:
        return Level(
            np.zeros(0, dtype=np.int64),
            np.zeros((0, agent.n_obs), dtype=np.int64),
            previous,
            previous.depth + 1,
        )
    return Level(np.concatenate(options), np.concatenate(children), previous, previous.depth + 1)
