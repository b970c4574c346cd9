"""The argument checks the entry points share (finite and non-negative; an integer with a floor;
an output folder), so each names its own flag or field one way."""

from __future__ import annotations

import argparse
import math
import numbers
from pathlib import Path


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


def out_dir(value: str) -> str:
    """argparse type of an output folder (`--out`): refused, with the path named, when it or a
    folder above it exists as something other than a folder, before anything is written."""
    for a in (Path(value), *Path(value).parents):
        try:
            exists, is_dir = a.exists(), a.is_dir()
        except OSError as e:  # e.g. a folder above it that may not be read
            raise argparse.ArgumentTypeError(f"{value!r}: cannot check {str(a)!r} ({e.strerror})") from None
        if exists:
            if not is_dir:
                where = "" if a == Path(value) else f" ({str(a)!r} above it)"
                raise argparse.ArgumentTypeError(f"{value!r}{where} exists and is not a folder")
            break
    return value


def out_path(value: str) -> Path:
    """out_dir, as a Path."""
    return Path(out_dir(value))
