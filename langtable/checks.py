"""The finite-and-non-negative argument check the entry points share, so each names its own flag one way."""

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
