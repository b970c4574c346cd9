"""The argument checks the entry points share (finite and non-negative; an integer with a floor),
so each names its own flag or field one way."""

from __future__ import annotations

import math
import numbers


def nonneg(name: str, value: float, what: str = "finite and >= 0") -> float:
    """`value` as a float; ValueError "`name` must be `what`, got `value`" if NaN, infinite or < 0.

    `name` is what the caller's user typed (`--escape`, `stick`); `what` may add the unit
    ("a finite std in metres >= 0").
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return float(value)


def integer(name: str, value, low: int) -> int:
    """`value` as an int; ValueError "`name` must be an integer >= `low`, got `value`" for a bool
    (True is an int in Python), a float, a string or a smaller integer. numpy integers pass."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)
