"""The flat (enumerated) Dec-POMDP: named index sets and dense float64 tensors.

This is what a ``.dpomdp`` file holds and what :func:`macdec_dsl.dpomdp.read.read_dpomdp`
returns. Shapes (``S`` states, ``JA`` joint actions, ``JO`` joint observations)::

    b0  (S,)            initial state distribution
    T   (S, JA, S')     P(s' | s, ja)
    O   (JA, S', JO)    P(jo | ja, s')
    R   (S, JA)         expected immediate reward (already negated for ``values: cost``)

Joint actions and joint observations are mixed-radix indices over the agents' individual
indices with the LAST agent varying fastest (two agents: ``a1 * |A2| + a2``), as in the MADP
Toolbox. The arrays are read-only views (not copies) of the arrays passed in; build a new
model to change one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

START_KINDS = ("vector", "uniform", "state", "include", "exclude")


def default_names(prefix: str, n: int) -> tuple[str, ...]:
    """The names given to items declared by count only (``states: 4`` -> s0 .. s3)."""
    return tuple(f"{prefix}{i}" for i in range(n))


def default_agent_names(n: int) -> tuple[str, ...]:
    """Agents are numbered from 1 (``agent1``, ``agent2``), as diagnostics count them."""
    return tuple(f"agent{i + 1}" for i in range(n))


def default_state_names(n: int) -> tuple[str, ...]:
    return default_names("s", n)


def default_action_names(n: int) -> tuple[str, ...]:
    return default_names("a", n)


def default_observation_names(n: int) -> tuple[str, ...]:
    return default_names("o", n)


def joint_index(components: Sequence[int], sizes: Sequence[int]) -> int:
    """Mixed-radix index of per-agent components, last agent fastest."""
    if len(components) != len(sizes):
        raise ValueError(f"expected {len(sizes)} components, got {len(components)}")
    index = 0
    for c, n in zip(components, sizes, strict=True):
        if not 0 <= c < n:
            raise ValueError(f"component {c} out of range 0..{n - 1}")
        index = index * n + int(c)
    return index


def components(index: int, sizes: Sequence[int]) -> tuple[int, ...]:
    """Inverse of :func:`joint_index`."""
    total = math.prod(sizes)
    if not 0 <= index < total:
        raise ValueError(f"joint index {index} out of range 0..{total - 1}")
    out = []
    for n in reversed(sizes):
        index, c = divmod(index, n)
        out.append(c)
    return tuple(reversed(out))


def component_table(sizes: Sequence[int]) -> np.ndarray:
    """``(prod(sizes), len(sizes))`` int64 array: row j holds the components of joint index j."""
    grids = np.unravel_index(np.arange(math.prod(sizes)), tuple(sizes))  # C order: last fastest
    return np.stack(grids, axis=1).astype(np.int64)


def _frozen_array(x: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A read-only float64 view of ``x`` (no copy when ``x`` already is a float64 array:
    the tensors of big files are hundreds of MB)."""
    arr = np.asarray(x, dtype=np.float64).view()
    if arr.shape != shape:
        raise ValueError(f"{what} has shape {arr.shape}, expected {shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class FlatModel:
    """An enumerated Dec-POMDP (see the module docstring for the tensor layout)."""

    agents: tuple[str, ...]
    states: tuple[str, ...]
    actions: tuple[tuple[str, ...], ...]  # per agent
    observations: tuple[tuple[str, ...], ...]  # per agent
    discount: float
    b0: np.ndarray
    T: np.ndarray
    O: np.ndarray
    R: np.ndarray
    start_kind: str = "vector"
    """How the source gave the start distribution: vector | uniform | state | include | exclude
    (information only; ``b0`` is the distribution)."""
    values: str = "reward"
    """The source's ``values:`` field; ``R`` is always a reward (costs are negated on reading)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "agents", tuple(str(a) for a in self.agents))
        set_(self, "states", tuple(str(s) for s in self.states))
        set_(self, "actions", tuple(tuple(str(a) for a in acts) for acts in self.actions))
        set_(self, "observations", tuple(tuple(str(o) for o in obs) for obs in self.observations))
        set_(self, "discount", float(self.discount))
        n = len(self.agents)
        if n < 1:
            raise ValueError("a model needs at least one agent")
        if len(self.actions) != n or len(self.observations) != n:
            raise ValueError("actions and observations must be given for every agent")
        if self.start_kind not in START_KINDS:
            raise ValueError(f"start_kind must be one of {START_KINDS}")
        if self.values not in ("reward", "cost"):
            raise ValueError("values must be 'reward' or 'cost'")
        S, JA, JO = self.n_states, self.n_joint_actions, self.n_joint_observations
        set_(self, "b0", _frozen_array(self.b0, (S,), "b0"))
        set_(self, "T", _frozen_array(self.T, (S, JA, S), "T"))
        set_(self, "O", _frozen_array(self.O, (JA, S, JO), "O"))
        set_(self, "R", _frozen_array(self.R, (S, JA), "R"))

    # -- sizes -------------------------------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_actions(self) -> tuple[int, ...]:
        return tuple(len(a) for a in self.actions)

    @property
    def n_observations(self) -> tuple[int, ...]:
        return tuple(len(o) for o in self.observations)

    @property
    def n_joint_actions(self) -> int:
        return math.prod(self.n_actions)

    @property
    def n_joint_observations(self) -> int:
        return math.prod(self.n_observations)

    # -- joint indices -----------------------------------------------------------------------------
    def joint_action(self, comps: Sequence[int]) -> int:
        return joint_index(comps, self.n_actions)

    def action_components(self, ja: int) -> tuple[int, ...]:
        return components(ja, self.n_actions)

    def joint_observation(self, comps: Sequence[int]) -> int:
        return joint_index(comps, self.n_observations)

    def observation_components(self, jo: int) -> tuple[int, ...]:
        return components(jo, self.n_observations)

    def joint_action_table(self) -> np.ndarray:
        return component_table(self.n_actions)

    def joint_observation_table(self) -> np.ndarray:
        return component_table(self.n_observations)

    def joint_action_label(self, ja: int) -> str:
        return " ".join(self.actions[i][c] for i, c in enumerate(self.action_components(ja)))

    def joint_observation_label(self, jo: int) -> str:
        return " ".join(self.observations[i][c] for i, c in enumerate(self.observation_components(jo)))

    # -- comparisons and analysis ------------------------------------------------------------------
    def same_as(self, other: FlatModel) -> bool:
        """Names, discount and every tensor exactly equal (``np.array_equal``)."""
        return (
            self.agents == other.agents
            and self.states == other.states
            and self.actions == other.actions
            and self.observations == other.observations
            and self.discount == other.discount
            and all(np.array_equal(getattr(self, k), getattr(other, k)) for k in ("b0", "T", "O", "R"))
        )

    def observation_marginals(self) -> list[np.ndarray]:
        """Per agent i the marginal O_i(o_i | ja, s') as an ``(JA, S', |O_i|)`` array."""
        JA, S = self.n_joint_actions, self.n_states
        full = self.O.reshape((JA, S, *self.n_observations))
        out = []
        for i in range(self.n_agents):
            axes = tuple(2 + k for k in range(self.n_agents) if k != i)
            out.append(full.sum(axis=axes))
        return out

    def observation_factorisation_error(self) -> float:
        """max |O(jo|ja,s') - prod_i O_i(o_i|ja,s')|; 0 (up to rounding) when O factorises."""
        JA, S = self.n_joint_actions, self.n_states
        prod = np.ones((JA, S, 1))
        for m in self.observation_marginals():
            prod = (prod[..., :, None] * m[..., None, :]).reshape(JA, S, -1)
        return float(np.max(np.abs(prod - self.O))) if self.O.size else 0.0

    def observation_factorises(self, tol: float = 1e-9) -> bool:
        return self.observation_factorisation_error() <= tol
