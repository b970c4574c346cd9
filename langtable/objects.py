"""The object set as data: the 16 Language-Table blocks, the block modes and the odd objects.

Every footprint is a tuple of convex polygons (concave shapes are compounds) in the body frame,
in metres, shifted so that the area centroid is the body origin. With uniform density the
centre of gravity is therefore the origin and an object's position is its centre of mass. The
banana's centroid lies off its material (it is a curved arc), which is the point: a push at
the material is off-centre. Masses and moments are computed by pymunk from these shapes.

Table friction (`table_friction`) is the planar Coulomb coefficient against the table along
the body's x axis and across it: equal for blocks; for the pen, rolling across its axis is
nearly free while sliding along it is not.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import math
from dataclasses import dataclass

import numpy as np

Polygon = tuple[tuple[float, float], ...]

COLORS: dict[str, tuple[int, int, int]] = {  # RGB, uint8
    "red": (214, 48, 49),
    "blue": (38, 101, 214),
    "green": (46, 164, 79),
    "yellow": (242, 196, 15),
}
SHAPES = ("moon", "cube", "star", "pentagon")
BLOCK_MASS = 0.01  # kg (Language-Table)
BLOCK_FRICTION = 0.5  # contact friction between shapes (Language-Table)
BLOCK_TABLE_FRICTION = 0.5  # planar friction against the table


@dataclass(frozen=True)
class ObjectSpec:
    """One pushable object. Lengths in metres, mass in kg, colour RGB uint8."""

    name: str  # unique id, e.g. "red_moon", "pen"
    color: str  # colour word used in instructions ("" when the noun alone names it)
    shape: str  # noun used in instructions ("moon", "pen", ...)
    polygons: tuple[Polygon, ...]  # convex pieces, centroid at origin
    rgb: tuple[int, int, int]
    mass: float = BLOCK_MASS
    friction: float = BLOCK_FRICTION
    table_friction: tuple[float, float] = (BLOCK_TABLE_FRICTION, BLOCK_TABLE_FRICTION)
    odd: bool = False  # unseen-object-dynamics objects, never in default training scenes

    @functools.cached_property
    def radius(self) -> float:
        """Bounding radius about the origin, metres."""
        return max(math.hypot(x, y) for poly in self.polygons for x, y in poly)

    @property
    def phrase(self) -> str:
        """Full name, always unambiguous: "red moon", "pen"."""
        return f"{self.color} {self.shape}".strip()


def _area_centroid(polys: list[list[tuple[float, float]]]) -> tuple[float, np.ndarray]:
    total, moment = 0.0, np.zeros(2)
    for poly in polys:
        p = np.asarray(poly)
        q = np.roll(p, -1, axis=0)
        cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
        a = cross.sum() / 2
        c = ((p + q) * cross[:, None]).sum(axis=0) / (6 * a)
        total += a
        moment += a * c
    return total, moment / total


def _centered(polys: list[list[tuple[float, float]]]) -> tuple[Polygon, ...]:
    """Shift polygons so the area centroid is the origin; orient counter-clockwise."""
    _, c = _area_centroid(polys)
    out = []
    for poly in polys:
        p = np.asarray(poly) - c
        q = np.roll(p, -1, axis=0)
        if (p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]).sum() < 0:
            p = p[::-1]
        out.append(tuple((round(float(x), 6), round(float(y), 6)) for x, y in p))
    return tuple(out)


def _regular(n: int, r: float, phase: float = 0.0) -> list[tuple[float, float]]:
    return [(r * math.cos(phase + 2 * math.pi * i / n), r * math.sin(phase + 2 * math.pi * i / n)) for i in range(n)]


def _arc(mid_radius: float, thickness: float, span_deg: float, pieces: int, taper: float) -> list:
    """A curved band (crescent) as `pieces` convex quads; ends taper to `taper` x thickness."""
    span = math.radians(span_deg)
    angles = [math.pi - span / 2 + span * i / pieces for i in range(pieces + 1)]
    quads = []
    for a0, a1 in itertools.pairwise(angles):
        pts = []
        for a, sgn in ((a0, -1), (a1, -1), (a1, 1), (a0, 1)):
            # thickness is largest mid-arc and shrinks toward the tips
            w = thickness * (taper + (1 - taper) * math.cos((a - math.pi) / (span / 2) * math.pi / 2))
            r = mid_radius + sgn * w / 2
            pts.append((r * math.cos(a), r * math.sin(a)))
        quads.append(pts)
    return quads


def _star(r_out: float, r_in: float) -> list:
    """Five-point star: a central pentagon and five triangular points (all convex)."""
    inner = _regular(5, r_in, math.pi / 2 + math.pi / 5)
    outer = _regular(5, r_out, math.pi / 2)
    pieces = [inner]
    for i in range(5):
        pieces.append([inner[(i - 1) % 5], outer[i], inner[i]][::-1])
    return pieces


FOOTPRINTS: dict[str, tuple[Polygon, ...]] = {
    "cube": _centered([[(-0.019, -0.019), (0.019, -0.019), (0.019, 0.019), (-0.019, 0.019)]]),
    "pentagon": _centered([_regular(5, 0.022, math.pi / 2)]),
    "star": _centered(_star(0.025, 0.012)),
    "moon": _centered(_arc(0.014, 0.014, 200, 6, 0.35)),
}

BLOCKS: dict[str, ObjectSpec] = {
    f"{c}_{s}": ObjectSpec(name=f"{c}_{s}", color=c, shape=s, polygons=FOOTPRINTS[s], rgb=COLORS[c])
    for c in COLORS
    for s in SHAPES
}

ODD_OBJECTS: dict[str, ObjectSpec] = {
    # long and thin; rolls across its axis (body y) almost freely, slides along it (body x)
    "pen": ObjectSpec(
        name="pen", color="", shape="pen",
        polygons=_centered([[(-0.065, -0.006), (0.065, -0.006), (0.065, 0.006), (-0.065, 0.006)]]),
        rgb=(120, 60, 170), mass=0.008, table_friction=(0.6, 0.03), odd=True,
    ),
    # a curved arc: its centre of mass lies in the hollow, off the material
    "banana": ObjectSpec(
        name="banana", color="", shape="banana",
        polygons=_centered(_arc(0.06, 0.022, 110, 8, 0.4)),
        rgb=(250, 225, 80), mass=0.02, odd=True,
    ),
    # a light disc on a slippery base: it glides far after a push
    "puck": ObjectSpec(
        name="puck", color="", shape="puck",
        polygons=_centered([_regular(16, 0.02)]),
        rgb=(40, 40, 40), mass=0.01, table_friction=(0.08, 0.08), odd=True,
    ),
}

ALL_OBJECTS: dict[str, ObjectSpec] = {**BLOCKS, **ODD_OBJECTS}

BLOCK_MODES: dict[str, tuple[str, ...]] = {
    "block4": ("red_moon", "blue_cube", "green_star", "yellow_pentagon"),
    "block8": (
        "red_moon", "red_pentagon", "blue_moon", "blue_cube",
        "green_cube", "green_star", "yellow_star", "yellow_pentagon",
    ),
}
MODES = ("block1", "block4", "block8", "nchoosek")
NCHOOSEK_RANGE = (4, 10)  # inclusive sizes of N-choose-K subsets


def nchoosek_split(subset: tuple[str, ...]) -> str:
    """The fixed 90/10 split of N-choose-K subsets: "train" or "test", by a hash of the names."""
    key = ",".join(sorted(subset)).encode()
    return "test" if int(hashlib.sha256(key).hexdigest(), 16) % 10 == 0 else "train"


def sample_blocks(mode: str, rng: np.random.Generator, split: str = "train") -> tuple[str, ...]:
    """The block names of one scene for a block mode (sorted for block1/nchoosek)."""
    if mode in BLOCK_MODES:
        return BLOCK_MODES[mode]
    names = sorted(BLOCKS)
    if mode == "block1":
        return (names[int(rng.integers(len(names)))],)
    if mode == "nchoosek":
        if split not in ("train", "test"):
            raise ValueError(f"unknown split {split!r}: expected 'train' or 'test'")
        lo, hi = NCHOOSEK_RANGE
        while True:
            k = int(rng.integers(lo, hi + 1))
            subset = tuple(sorted(rng.choice(names, size=k, replace=False).tolist()))
            if nchoosek_split(subset) == split:
                return subset
    raise ValueError(f"unknown block mode {mode!r}: expected one of {MODES}")


def display_names(names: tuple[str, ...] | list[str]) -> dict[str, tuple[str, ...]]:
    """Language-Table's naming rule for the objects of one scene.

    "red block" when red is unique among the blocks, "moon" when moon is unique, and the full
    "red moon" always. Returns {object name: its unambiguous phrases, the full name first};
    callers choose among the alternatives. Odd objects are named by their noun.
    """
    specs = [ALL_OBJECTS[n] for n in names]
    colors = [s.color for s in specs if not s.odd]
    shapes = [s.shape for s in specs if not s.odd]
    out = {}
    for s in specs:
        alts = [s.phrase]
        if not s.odd:
            if colors.count(s.color) == 1:
                alts.append(f"{s.color} block")
            if shapes.count(s.shape) == 1:
                alts.append(s.shape)
        out[s.name] = tuple(alts)
    return out
