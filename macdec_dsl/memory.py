"""memory: the planners' memory budget, sizes as people write them, and the memory in use.

Every planner decides what it can afford *before* allocating: the budget (``--max-memory``,
default :func:`default_budget`, i.e. half of the machine's RAM or 4 GiB, whichever is lower)
is compared with an estimate of the arrays an exact computation needs, and the planner
degrades (exact to Monte Carlo) or refuses with the estimate instead of failing.
"""

from __future__ import annotations

import os
import re
import resource

from .errors import MacdecError

GiB = 1 << 30
MiB = 1 << 20
DEFAULT_CAP = 4 * GiB

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": MiB, "g": GiB, "t": 1 << 40}


def machine_ram() -> int | None:
    """Physical memory of the machine in bytes (None where the OS does not tell)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def default_budget() -> int:
    """Half of the machine's RAM or 4 GiB, whichever is lower."""
    ram = machine_ram()
    return DEFAULT_CAP if ram is None else min(DEFAULT_CAP, ram // 2)


def parse_size(text: str) -> int:
    """``"4G"``, ``"512M"``, ``"1.5GiB"``, ``"2000000"`` (bytes) -> bytes."""
    match = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([kmgtKMGT]?)(?:i?[bB])?\s*", text)
    if not match:
        raise MacdecError(f"not a memory size: {text!r} (write e.g. 4G, 512M or a number of bytes)")
    value = float(match.group(1)) * _UNITS[match.group(2).lower()]
    if value < 1:
        raise MacdecError(f"the memory budget must be positive, not {text!r}")
    return int(value)


def size_text(nbytes: float) -> str:
    """Bytes as people read them: ``9.13 GiB``, ``412 MiB``, ``12 KiB``, ``1,460 GiB``."""
    if nbytes >= 1000 * GiB:
        return f"{nbytes / GiB:,.0f} GiB"
    for unit, scale in (("GiB", GiB), ("MiB", MiB), ("KiB", 1 << 10)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{int(nbytes)} B"


def rss() -> int:
    """The process's resident set size now, in bytes (its peak where /proc is absent)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class OverBudget(MacdecError):
    """An exact computation would need more memory than the budget allows."""

    def __init__(self, what: str, needed: float, budget: int) -> None:
        self.what = what
        self.needed = needed
        self.budget = budget
        super().__init__(
            f"{what} needs at least {size_text(needed)}, over the memory budget of {size_text(budget)}"
        )
