"""Top-down rendering with OpenCV: headless, anti-aliased, straight to the target resolution.

Image convention (board.py): rows grow with x, columns with y, so "top" is small x and "left"
is small y. The scale is uniform (pixels per metre equal on both axes): the board fills the
image along its tighter axis and is centred along the other, the margin drawn as floor. At the
default observation size, 96 x 128 (H x W), that is 210 px/m (a 4 cm block is 8 px wide); at
Language-Table's 180 x 320 it is 400 px/m.

Speed: each object's outline (the union of its convex pieces) is computed once; a frame is a
copy of a pre-drawn background, one vectorised transform of every outline vertex, one
`cv2.fillPoly` per object and one `cv2.circle` for the pusher, all with cv2.LINE_AA and 4 bits
of sub-pixel precision. Colours are ObjectSpec.rgb; images are RGB uint8.
"""

from __future__ import annotations

import functools
import os
import sys

import cv2
import numpy as np

from langtable import board, objects, physics

DEFAULT_SIZE = (96, 128)  # (H, W) pixels, the observation default
MAX_SIZE = (180, 320)  # Language-Table's camera
TABLE_RGB = (226, 222, 212)
FLOOR_RGB = (92, 88, 84)
PUSHER_RGB = (150, 150, 158)
PUSHER_RIM_RGB = (70, 70, 76)
_SHIFT = 4  # fractional bits of the fixed-point vertex coordinates OpenCV draws with
_ONE = 1 << _SHIFT


def _key(p) -> tuple[float, float]:
    return (round(float(p[0]), 9), round(float(p[1]), 9))


def outline(polygons: tuple[np.ndarray, ...]) -> np.ndarray:
    """The boundary (V, 2) of a union of convex pieces that meet along shared edges.

    Edges that two pieces share (traversed in opposite directions) cancel; the rest chain into
    one loop. Drawing this single polygon avoids the faint seams that anti-aliasing draws
    between adjacent pieces.
    """
    edges = []
    for p in polygons:
        pts = [_key(v) for v in p]
        edges += list(zip(pts, pts[1:] + pts[:1], strict=True))
    present = set(edges)
    boundary = [(a, b) for a, b in edges if (b, a) not in present]
    nxt = dict(boundary)
    if len(nxt) != len(boundary):
        raise ValueError("pieces do not form a simple outline")
    start = boundary[0][0]
    loop, v = [start], nxt[start]
    while v != start:
        loop.append(v)
        v = nxt[v]
    if len(loop) != len(boundary):
        raise ValueError("pieces form more than one outline")
    return np.array(loop, dtype=np.float64)


@functools.cache
def object_outline(name: str) -> np.ndarray:
    """(V, 2) metres, body frame: the outline of object `name` as simulated."""
    return outline(physics.footprint(name).polygons)


class Renderer:
    """Draws scenes at one image size. `draw(names, poses, effector)` -> uint8 (H, W, 3)."""

    def __init__(self, size: tuple[int, int] = DEFAULT_SIZE):
        h, w = int(size[0]), int(size[1])
        if h < 8 or w < 8:
            raise ValueError(f"image size must be at least 8 x 8 pixels, got {size}")
        self.size = (h, w)
        self.scale = min(h / board.SIZE[0], w / board.SIZE[1])  # px per metre
        # pixel centres sit at integer coordinates, so the board's top-left corner is at -0.5
        self.origin = (np.array([h, w]) - self.scale * board.SIZE) / 2 - 0.5  # (row, col) px
        self.background = np.empty((h, w, 3), dtype=np.uint8)
        self.background[:] = FLOOR_RGB
        corners = np.array([[board.X_MIN, board.Y_MIN], [board.X_MIN, board.Y_MAX],
                            [board.X_MAX, board.Y_MAX], [board.X_MAX, board.Y_MIN]])
        cv2.fillPoly(self.background, [self._fixed(corners)], TABLE_RGB, cv2.LINE_AA, _SHIFT)
        self._layout: tuple[tuple[str, ...], tuple] | None = None
        self._row0, self._col0 = self.origin / self.scale  # the origin in metres

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Metres (..., 2) -> (row, col) pixel coordinates (..., 2), float."""
        return (np.asarray(xy, dtype=np.float64) - board.BOUNDS[0]) * self.scale + self.origin

    def _fixed(self, xy: np.ndarray) -> np.ndarray:
        """Metres (V, 2) -> int32 fixed-point (V, 2) in OpenCV's (x = col, y = row) order."""
        rc = self.to_pixels(xy)
        return np.rint(rc[:, ::-1] * _ONE).astype(np.int32)

    def _prepare(self, names: tuple[str, ...]) -> tuple:
        if self._layout is None or self._layout[0] != names:
            outlines = [object_outline(n) for n in names]
            verts = np.concatenate(outlines) if outlines else np.zeros((0, 2))
            owner = np.repeat(np.arange(len(names)), [len(o) for o in outlines])
            ends = np.cumsum([len(o) for o in outlines])
            spans = [(int(e - len(o)), int(e)) for o, e in zip(outlines, ends, strict=True)]
            colors = [tuple(int(c) for c in objects.ALL_OBJECTS[n].rgb) for n in names]
            self._layout = (names, (verts[:, 0].copy(), verts[:, 1].copy(), owner, spans, colors))
        return self._layout[1]

    def draw(self, names: tuple[str, ...], poses: np.ndarray, effector: np.ndarray) -> np.ndarray:
        """Render on-table objects `names` at `poses` (n, 3: x, y, angle, metres and radians)
        and the pusher at `effector` (2,) metres. Returns a new uint8 (H, W, 3) RGB image."""
        img = self.background.copy()
        names = tuple(names)
        k = self.scale * _ONE
        if names:
            vx, vy, owner, spans, colors = self._prepare(names)
            poses = np.asarray(poses, dtype=np.float64)
            c, s = np.cos(poses[:, 2])[owner], np.sin(poses[:, 2])[owner]
            # fixed-point (col, row) = ((y, x) - board min) * scale + origin, times 2^shift
            pts = np.empty((len(vx), 2), dtype=np.float64)
            pts[:, 1] = vx * c - vy * s + (poses[owner, 0] - board.X_MIN + self._row0)
            pts[:, 0] = vx * s + vy * c + (poses[owner, 1] - board.Y_MIN + self._col0)
            pts *= k
            pts = np.rint(pts).astype(np.int32)
            for (a, b), color in zip(spans, colors, strict=True):
                cv2.fillPoly(img, [pts[a:b]], color, cv2.LINE_AA, _SHIFT)
        r, col = self.to_pixels(effector)
        center = (int(round(col * _ONE)), int(round(r * _ONE)))
        radius = board.EFFECTOR_RADIUS * k
        cv2.circle(img, center, int(round(radius)), PUSHER_RIM_RGB, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, center, int(round(radius * 0.7)), PUSHER_RGB, -1, cv2.LINE_AA, _SHIFT)
        return img


def wrap_text(text: str, width_px: int, scale: float, thick: int = 1) -> list[str]:
    """`text` cut at spaces into lines at most width_px pixels wide in OpenCV's Hershey simplex
    font at `scale` (a longer single word keeps its own line); [] for blank text."""
    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cur and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] > width_px:
            lines.append(cur)
            cur = word
        else:
            cur = trial
    return lines + [cur] if cur else lines


def annotate(frame: np.ndarray, text: str, band: int | None = None) -> np.ndarray:
    """`frame` (H, W, 3) with a banner below it holding `text` (word-wrapped), RGB uint8."""
    h, w = frame.shape[:2]
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, max(0.4, w / 900), 1
    lines = wrap_text(text, w - 16, scale, thick)
    line_h = cv2.getTextSize("Ag", font, scale, thick)[0][1] + 10
    band = band or max(line_h * 2, line_h * len(lines)) + 8
    out = np.zeros((h + band, w, 3), dtype=np.uint8)
    out[:h] = frame
    out[h:] = (24, 24, 28)
    for i, line in enumerate(lines):
        cv2.putText(out, line, (8, h + 6 + line_h * (i + 1) - 6), font, scale, (240, 240, 240), thick, cv2.LINE_AA)
    return out


def webm_writer(path: str | os.PathLike, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    """An opened OpenCV VP8 WebM writer for frames of `size` (W, H) pixels; RuntimeError if it
    cannot open. While it opens, FFmpeg writes "tag 0x30385056/'VP80' is not supported ..." to the
    process's stderr although the file it makes is valid, so stderr's file descriptor is pointed
    at the null device for the open alone (a real failure still raises, below)."""
    sys.stderr.flush()
    try:
        saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    except OSError:  # no descriptor 2 to quiet: open as is
        saved = null = None
    try:
        if saved is not None:
            os.dup2(null, 2)
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), float(fps), tuple(size))
    finally:
        if saved is not None:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(null)
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV cannot write VP8 WebM to {str(path)!r}")
    return vw
