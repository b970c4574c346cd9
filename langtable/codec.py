"""The action codec: metres <-> integer bins <-> text "X Y". The single home of this concept.

An action is a delta (dx, dy) in metres added to the effector's previous target position.
Each axis is quantised to 21 integers -10..10 spanning the env's action range
[-ACTION_MAX, ACTION_MAX] = [-0.05, 0.05] m, so one bin is BIN = 0.005 m (5 mm).

Why +-5 cm and not Language-Table's +-10 cm Box: its scripted oracle never moves faster than
3.5 cm per step, so halving the range doubles the resolution of the 21 text values (5 mm bins,
as the first probe used) without losing any action a demonstration contains.

Rounding is half away from zero (0.0025 m -> 1, -0.0025 m -> -1), then clipped to [-10, 10],
so quantisation is symmetric in sign. Text is "X Y": two base-10 integers separated by one
space, no "+" sign, no padding. A chunk of k actions is "X1 Y1 X2 Y2 ... Xk Yk".
"""

from __future__ import annotations

import re

import numpy as np

N = 10  # bins per side: values -N..N
BIN = 0.005  # m per bin
ACTION_MAX = N * BIN  # 0.05 m, the env's action bound per axis
VALUES = tuple(range(-N, N + 1))  # the 21 integers an axis may take

_INT = re.compile(r"0|-?[1-9][0-9]*")  # used with fullmatch: no sign on 0, no padding, no "\n"


def to_bins(delta: np.ndarray) -> np.ndarray:
    """Metres (..., 2) -> int64 bins (..., 2) in [-10, 10] (round half away from zero, clip)."""
    d = np.asarray(delta, dtype=np.float64)
    if not np.all(np.isfinite(d)):
        raise ValueError(f"action contains NaN or inf: {d.tolist()}")
    b = np.sign(d) * np.floor(np.abs(d) / BIN + 0.5)
    return np.clip(b, -N, N).astype(np.int64)


def from_bins(bins: np.ndarray) -> np.ndarray:
    """Integer bins (..., 2) in [-10, 10] -> metres (..., 2) float64."""
    b = np.asarray(bins)
    if not np.issubdtype(b.dtype, np.integer):
        raise ValueError(f"bins must be integers, got dtype {b.dtype}")
    if np.any(np.abs(b) > N):
        raise ValueError(f"bins out of range [-{N}, {N}]: {b.tolist()}")
    return b.astype(np.float64) * BIN


def format_bins(bins: np.ndarray) -> str:
    """Bins (2,) or a chunk (k, 2) -> "X Y" or "X1 Y1 ... Xk Yk"."""
    b = np.asarray(bins).reshape(-1)
    if b.size == 0 or b.size % 2:
        raise ValueError(f"need an even, non-zero number of values, got {b.size}")
    from_bins(b)  # range and dtype check
    return " ".join(str(int(v)) for v in b)


def parse(text: str, k: int = 1) -> np.ndarray:
    """ "X Y" (k = 1) -> int64 (2,); a chunk of k actions -> int64 (k, 2).

    Raises ValueError quoting the string when it is not exactly 2k integers in [-10, 10]
    separated by single spaces.
    """
    if not isinstance(text, str):
        raise ValueError(f"action text must be a str, got {type(text).__name__}: {text!r}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k (the actions in a chunk) must be an integer >= 1, got {k!r}")
    parts = text.split(" ")
    if len(parts) != 2 * k:
        hint = (f" (a chunk of {len(parts) // 2} actions? parse(text, k={len(parts) // 2}))"
                if len(parts) % 2 == 0 and len(parts) > 2 and all(_INT.fullmatch(q) for q in parts) else "")
        raise ValueError(f"malformed action {text!r}: expected {2 * k} integers separated by single spaces{hint}")
    if not all(_INT.fullmatch(p) for p in parts):
        raise ValueError(f"malformed action {text!r}: every value must be an integer")
    if any(len(p.lstrip("+-")) > 3 for p in parts):  # before int64, which would overflow
        raise ValueError(f"malformed action {text!r}: values must lie in [-{N}, {N}]")
    vals = np.array([int(p) for p in parts], dtype=np.int64)
    if np.any(np.abs(vals) > N):
        raise ValueError(f"malformed action {text!r}: values must lie in [-{N}, {N}]")
    return vals.reshape(k, 2) if k > 1 else vals


def encode(delta: np.ndarray) -> str:
    """Metres (2,) or (k, 2) -> action text."""
    return format_bins(to_bins(delta))


def decode(text: str, k: int = 1) -> np.ndarray:
    """Action text -> metres, (2,) for k = 1 or (k, 2)."""
    return from_bins(parse(text, k))


def quantize(delta: np.ndarray) -> np.ndarray:
    """Metres -> the metres the env executes after a round trip through the bins."""
    return from_bins(to_bins(delta))
