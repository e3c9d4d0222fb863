"""G-DICE's selection: candidates judged on a common footing (exactly on small models, else on
fixed episodes), the best controller kept with the bests it replaced, and the final playoff."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import MacdecError
from ..exact import evaluate_exact
from ..flat import exact_feasible
from ..model import CompiledModel
from ..policy import Controller


# ------------------------------------------------------------------------------------ judging
@dataclass
class Judge:
    """Compares candidate controllers on a common footing: the exact value on small models,
    else the mean of ``episodes`` fixed episodes (same seed for every candidate)."""

    model: CompiledModel
    horizon: int
    episodes: int
    seed: int
    exact: bool
    calls: int = 0

    def __call__(self, ctrls: list[Controller]) -> float:
        from ..simulate import simulate

        self.calls += 1
        if self.exact:
            return evaluate_exact(self.model, ctrls, horizon=self.horizon).value
        return simulate(self.model, ctrls, episodes=self.episodes, seed=self.seed, horizon=self.horizon).mean


def polish_judge(judge: Judge, seed: int) -> Callable[[list[Controller], int], float]:
    """The local search's judge (planners/polish.py): exact where ``judge`` is, else the mean of
    ``judge.episodes`` episodes seeded by (``seed``, the purpose): candidates of one purpose
    share their initial states, and each purpose has fresh ones (no selection on one set)."""
    from ..simulate import simulate

    def value(ctrls: list[Controller], purpose: int) -> float:
        judge.calls += 1
        if judge.exact:
            return evaluate_exact(judge.model, ctrls, horizon=judge.horizon).value
        fresh = purpose_seed(seed, 100 + purpose)
        return simulate(judge.model, ctrls, episodes=judge.episodes, seed=fresh, horizon=judge.horizon).mean

    return value


def make_judge(
    model: CompiledModel, h: int, episodes: int, seed: int, first: list[Controller]
) -> tuple[Judge, float]:
    """The judge (exact when the model is small and ``first`` evaluates exactly) and the
    value of ``first``."""
    judge = Judge(model, h, episodes, seed, exact=exact_feasible(model))
    if judge.exact:
        try:
            return judge, judge(first)
        except MacdecError:
            judge.exact = False
    return judge, judge(first)


# ------------------------------------------------------------------------------------- solve
@dataclass
class Best:
    """The best controller found: its controllers, where it came from and its judged value."""

    ctrls: list[Controller]
    source: str
    value: float
    shaped: bool  # free nodes then the tail (a sampled controller, or the heuristic as one)
    history: list[tuple[int, float]] = field(default_factory=list)
    visited: list[np.ndarray] | None = None  # per agent (N, O): entries its scoring episodes drew
    replaced: list[Best] = field(default_factory=list)  # the last few bests it replaced

    def replace_with(self, other: Best, keep: int) -> None:
        """Make ``other`` the best, remembering the current one among the last ``keep``."""
        old = Best(self.ctrls, self.source, self.value, self.shaped, visited=self.visited)
        self.replaced = [*self.replaced, old][-keep:] if keep > 0 else []
        self.ctrls, self.source, self.value = other.ctrls, other.source, other.value
        self.shaped, self.visited = other.shaped, other.visited
        self.history.append((int(other.history[-1][0]) if other.history else 0, other.value))


def playoff(
    model: CompiledModel, h: int, best: Best, judge: Judge, size: int, episodes: int, seed: int
) -> list[float] | None:
    """Monte Carlo only: re-judge the best and the bests it replaced on other, more episodes
    and keep the winner (ties: the current best); ``size`` 0 turns it off. Returns the
    playoff means, best first."""
    if judge.exact or not best.replaced or size <= 0:
        return None
    again = Judge(model, h, episodes, purpose_seed(seed, 5), exact=False)
    entrants = [best, *reversed(best.replaced)]
    means = [again(e.ctrls) for e in entrants]
    judge.calls += again.calls
    win = int(np.argmax(means))  # the first maximum: the current best on ties
    if win > 0:
        chosen = entrants[win]
        best.ctrls, best.source, best.value = chosen.ctrls, f"{chosen.source} (playoff)", chosen.value
        best.shaped, best.visited = chosen.shaped, chosen.visited
    return means


def purpose_seed(seed: int, purpose: int) -> int:
    """A seed of its own for one use (validation, final value) of ``seed``."""
    return int(np.random.SeedSequence([seed, purpose]).generate_state(1)[0])


def beats(returns: np.ndarray, incumbent: np.ndarray, z: float) -> bool:
    """Whether ``returns`` beat the incumbent's on the same initial states by ``z`` paired
    standard errors."""
    diff = returns - incumbent
    margin = z * float(diff.std(ddof=1)) / np.sqrt(diff.size) if diff.size > 1 else 0.0
    return bool(diff.mean() > margin)
