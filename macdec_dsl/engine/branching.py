"""How a transition chooses among branches: one drawn per row (:class:`Sampler`), or every
branch kept with its probability (:class:`Expander`)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Brancher(ABC):
    """Chooses among branches with given probabilities; see the module docstring."""

    exact = False

    @abstractmethod
    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        """Return (parent rows or None, chosen branch per row, probability per row or None)."""


class Sampler(Brancher):
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        cum = np.cumsum(probs, axis=1)
        u = self.rng.random(probs.shape[0]) * cum[:, -1]
        idx = (u[:, None] >= cum).sum(axis=1)
        return None, np.minimum(idx, probs.shape[1] - 1), None


class Expander(Brancher):
    exact = True

    def choose(self, probs: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        parent, idx = np.nonzero(probs > 0)
        return parent, idx, probs[parent, idx]
