"""stop: when planning ends early, on a time limit or on request (Ctrl-C).

A request is process-wide (:func:`request_stop`, set by the CLI's SIGINT handler or by any
thread of a library user) and is read by every planner at its natural checkpoints (between
levels, belief points, restarts and joint-action blocks). A planner that sees it finishes the
cheapest complete policy it can from what it has (O-MBDP: one tree per remaining level with a
single alternation; the staged planner: the top over the levels built; O-DP: hands over to
O-MBDP), so the result is always a complete, valid policy, marked ``interrupted``.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass, field

# shared memory, so that worker processes forked by the staged planner see a request too
_requested = multiprocessing.RawValue("b", 0)


def request_stop() -> None:
    """Ask the running planner to finish with the best complete policy it has."""
    _requested.value = 1


def stop_requested() -> bool:
    return bool(_requested.value)


def clear_stop() -> None:
    _requested.value = 0


class Stopped(Exception):
    """Raised at a checkpoint to abandon work that cannot be cut short (O-DP's search)."""


@dataclass
class Deadline:
    """A time limit (seconds from ``started``, None for none) or a stop request."""

    limit: float | None = None
    started: float = field(default_factory=time.perf_counter)

    def due(self, reserve: float = 0.0) -> bool:
        """Whether to stop now: a stop request, or less than ``reserve`` seconds left (e.g. the
        duration of the last level, so that a level that cannot finish in time is not begun)."""
        if stop_requested():
            return True
        return self.limit is not None and time.perf_counter() - self.started + reserve > self.limit

    def remaining(self) -> float | None:
        return None if self.limit is None else self.limit - (time.perf_counter() - self.started)

    def scaled(self, share: float) -> Deadline:
        """A deadline with ``share`` of this one's limit, from the same start."""
        return self if self.limit is None else Deadline(self.limit * share, self.started)

    def check(self) -> None:
        """Raise :class:`Stopped` when due (a checkpoint of work that cannot be shortened)."""
        if self.due():
            raise Stopped
