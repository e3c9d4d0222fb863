"""The errors a model can raise only when it runs (defined in macdec_dsl.errors, where the IR's
reference semantics raise them too), and the state text they are shown with."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConflictError, ProbabilityError, RangeError, RuntimeModelError

__all__ = [
    "ConflictError",
    "ProbabilityError",
    "RangeError",
    "RuntimeModelError",
    "describe_state",
    "range_error",
]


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
