"""Board geometry: the one home of the table's size, the workspace and the image axes.

Units are metres. The board is Language-Table's workspace: x in [0.15, 0.60] (away from the
robot base), y in [-0.3048, 0.3048] (across it), about 0.45 x 0.61 m.

Image convention (used by the renderer and by every instruction that names a direction):
image rows grow with x, image columns grow with y. So "top" is small x, "bottom" is large x,
"left" is small y and "right" is large y, exactly as a user sees the rendered frame.
"""

from __future__ import annotations

import numpy as np

X_MIN, X_MAX = 0.15, 0.60
Y_MIN, Y_MAX = -0.3048, 0.3048
BOUNDS = np.array([[X_MIN, Y_MIN], [X_MAX, Y_MAX]])  # (2, 2): [min_xy, max_xy]
CENTER = BOUNDS.mean(axis=0)  # (2,)
SIZE = BOUNDS[1] - BOUNDS[0]  # (2,) metres: (0.45, 0.6096)

EFFECTOR_RADIUS = 0.0127  # m, Language-Table's cylinder tip
RESET_INSET = 0.08  # m, blocks are placed inside the workspace shrunk by this much
MIN_BLOCK_SPACING = 0.0175  # m, minimum centre distance between blocks at reset
MIN_EFFECTOR_CLEARANCE = 0.06  # m, minimum block-centre distance from the effector at reset


def inside(xy: np.ndarray, inset: float = 0.0) -> np.ndarray:
    """Whether points (..., 2) in metres lie inside the board shrunk by `inset` metres."""
    xy = np.asarray(xy, dtype=np.float64)
    lo, hi = BOUNDS[0] + inset, BOUNDS[1] - inset
    return np.all((xy >= lo) & (xy <= hi), axis=-1)


def clip(xy: np.ndarray, inset: float = 0.0) -> np.ndarray:
    """Clip points (..., 2) in metres to the board shrunk by `inset` metres."""
    return np.clip(np.asarray(xy, dtype=np.float64), BOUNDS[0] + inset, BOUNDS[1] - inset)


def to_unit(xy: np.ndarray) -> np.ndarray:
    """Metres (..., 2) -> board coordinates in [0, 1] (0 = top/left, 1 = bottom/right)."""
    return (np.asarray(xy, dtype=np.float64) - BOUNDS[0]) / SIZE


def from_unit(uv: np.ndarray) -> np.ndarray:
    """Board coordinates in [0, 1] (..., 2) -> metres."""
    return BOUNDS[0] + np.asarray(uv, dtype=np.float64) * SIZE
