"""The errors a model can raise only when it runs, and the state text they are shown with."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import MacdecError


class RuntimeModelError(MacdecError):
    """A problem that shows only when the model runs; ``row`` is the batch row it occurred in
    (the simulator adds the time step and the state to the message). ``source`` is the label of
    the effect that raised it (``agent:action`` or ``rule name``), where there is one."""

    def __init__(self, message: str, row: int = 0) -> None:
        self.row = row
        self.detail = message
        self.source: str | None = None
        super().__init__(message)


class RangeError(RuntimeModelError):
    """A computed value lies outside the domain of the variable it is written to; ``value`` is
    that value's index, where the raiser knows it."""

    def __init__(self, message: str, row: int = 0, value: int | None = None) -> None:
        super().__init__(message, row)
        self.value = value


class ConflictError(RuntimeModelError):
    """Two effects wrote different values to one variable in one step: ``var`` is the
    variable's index, ``writers`` the two effects' labels (``agent:action`` or ``rule name``)."""

    def __init__(
        self, message: str, row: int = 0, var: int = -1, writers: tuple[str, str] = ("", "")
    ) -> None:
        super().__init__(message, row)
        self.var = var
        self.writers = writers


class ProbabilityError(RuntimeModelError):
    """Probabilities computed during a run do not sum to 1."""


def range_error(model: Any, var: int, value: int, row: int) -> RangeError:
    v = model.variables[var]
    if v.kind == "range":
        text = f"value {value + v.offset} written to '{v.name}' is outside its domain {v.values[0]}..{v.values[-1]}"
    else:
        text = f"value index {value} written to '{v.name}' is outside its domain"
    return RangeError(text, row, value)


def describe_state(model: Any, state: np.ndarray) -> str:
    """``var=value, ...`` for one stored state row (for error messages and traces)."""
    return ", ".join(f"{v.name}={v.values[int(x)]}" for v, x in zip(model.variables, state, strict=True))
