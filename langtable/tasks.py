"""The five Language-Table task families: sampling a task from a layout, and its success rule.

Every rule is a pure function of a `Task` and the on-table object positions
`{name: np.ndarray (2,) metres}` (a name missing from the dict has fallen off: failure).
Thresholds are those of Language-Table's own reward functions:

| family                      | goal (fixed at reset)                      | success                       |
|-----------------------------|--------------------------------------------|-------------------------------|
| block2block                 | target's start; pair starts >= 6 cm apart  | centres < 5 cm apart          |
| block2absolutelocation      | one of 9 LOCATIONS                         | < 11.5 cm (< 10 cm at centre) |
| block2relativelocation      | start + 15 cm ("slightly") or 25 cm        | < 10 cm from the goal         |
| block2blockrelativelocation | target + offset (8 cm; 4 cm/axis diagonal) | within 4 cm of the segment    |
|                             |                                            | target + [0.5, 1.1] x offset, |
|                             |                                            | target moved <= 5 cm          |
| separate                    | neighbour centroid + 10 cm away from it    | < 2.5 cm from the goal        |

Goals (relative-location, block-relative and separate) must lie inside the board shrunk by
GOAL_INSET = 8 cm; a task that is already solved at reset is never posed. `sample_task` returns
None when a layout cannot pose the family; then the env resamples the layout.

Directions use board.py's image convention: "up" = -x, "down" = +x, "left" = -y, "right" = +y.
The 9 absolute locations sit LOCATION_INSET = 5 cm inside the board edges (Language-Table puts
them on the edges; here a block pushed onto an edge would fall off, and 5 cm keeps the whole
block on the board while the 11.5 cm success disc still reaches well into the corner):

    top_left (0.20, -0.2548)    top (0.20, 0.0)     top_right (0.20, 0.2548)
    left     (0.375, -0.2548)   center (0.375, 0.0) right     (0.375, 0.2548)
    bottom_left (0.55, -0.2548) bottom (0.55, 0.0)  bottom_right (0.55, 0.2548)

Unique instructions with block8 (`enumerate_instructions(family, "block8", split)`), train +
test = all: block2block 5,600 + 3,136 = 8,736; block2absolutelocation 7,440 + 5,456 = 12,896;
block2relativelocation 41,472 + 31,104 = 72,576; block2blockrelativelocation 14,560 + 7,280 =
21,840; separate 40,128 + 14,992 = 55,120. Total 109,200 train + 61,968 test = 171,168
(Language-Table: about 30,000). tests/test_tasks.py checks these numbers.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from langtable import board, instructions, objects

FAMILIES = ("block2block", "block2absolutelocation", "block2relativelocation",
            "block2blockrelativelocation", "separate")
# families whose task names a second object (the reference block, or the neighbours to leave)
TWO_OBJECT_FAMILIES = ("block2block", "block2blockrelativelocation", "separate")



def positions(state: dict) -> dict[str, np.ndarray]:
    """On-table object centres of a scene state (env.get_state()): {name: float64 (2,) metres}."""
    return {o["name"]: np.array([o["x"], o["y"]], dtype=np.float64) for o in state["objects"]}


def parse_families(text: str) -> tuple[str, ...]:
    """A --tasks argument, "all" or a comma list of family names -> families (in the order
    given, repeats dropped); ValueError naming any unknown one."""
    if text.strip() == "all":
        return FAMILIES
    names = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    bad = [t for t in names if t not in FAMILIES]
    if bad or not names:
        raise ValueError(f"unknown task {', '.join(map(repr, bad)) or repr(text)}: "
                         f"expected 'all' or a comma list of {FAMILIES}")
    return names


# Language-Table thresholds, metres.
BLOCK2BLOCK_MIN_START = 0.06
BLOCK2BLOCK_SUCCESS = 0.05
ABSOLUTE_SUCCESS = 0.115
ABSOLUTE_CENTER_SUCCESS = 0.10
RELATIVE_NEAR, RELATIVE_FAR = 0.15, 0.25  # "slightly" and plain moves
RELATIVE_SUCCESS = 0.10
BLOCK_RELATIVE_CARDINAL, BLOCK_RELATIVE_DIAGONAL = 0.08, 0.04  # the diagonal is per axis
BLOCK_RELATIVE_SEGMENT = (0.5, 1.1)  # fractions of the offset bounding the success segment
BLOCK_RELATIVE_SUCCESS = 0.04
BLOCK_RELATIVE_MAX_DRAG = 0.05
SEPARATE_NEIGHBOUR = 0.08
SEPARATE_DISTANCE = 0.10
SEPARATE_SUCCESS = 0.025
GOAL_INSET = 0.08
LOCATION_INSET = 0.05

_STEP = {"up": (-1.0, 0.0), "down": (1.0, 0.0), "left": (0.0, -1.0), "right": (0.0, 1.0)}


def direction_vector(direction: str) -> np.ndarray:
    """One of instructions.DIRECTIONS -> (2,) with entries in {-1, 0, 1} ("up_left" -> (-1, -1))."""
    return np.sum([_STEP[d] for d in direction.split("_")], axis=0).astype(np.float64)


def _locations() -> dict[str, np.ndarray]:
    lo, hi = board.BOUNDS[0] + LOCATION_INSET, board.BOUNDS[1] - LOCATION_INSET
    rows = {"top": lo[0], "": board.CENTER[0], "bottom": hi[0]}
    cols = {"left": lo[1], "": board.CENTER[1], "right": hi[1]}
    out = {}
    for (r, x), (c, y) in itertools.product(rows.items(), cols.items()):
        out["_".join(p for p in (r, c) if p) or "center"] = np.array([x, y])
    return out


LOCATIONS: dict[str, np.ndarray] = _locations()  # name -> (2,) metres


@dataclass(frozen=True)
class Task:
    """One posed task. Points are (x, y) metres; see the module table for `goal` per family."""

    family: str
    block: str  # object name to push
    instruction: str
    goal: tuple[float, float]  # fixed at reset (block2block: the target's start position)
    target: str | None = None  # reference object (block2block, block2blockrelativelocation)
    offset: tuple[float, float] | None = None  # block2blockrelativelocation: goal - target
    target_start: tuple[float, float] | None = None  # reference object's position at reset

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown task family {self.family!r}: expected one of {FAMILIES}")
        for field in ("goal", "offset", "target_start"):
            value = getattr(self, field)
            if value is None:
                if field == "goal":
                    raise ValueError("Task.goal is required")
                continue
            # a str would iterate into digits ("34" -> (3.0, 4.0)), a bool is not a coordinate
            nums = list(value) if isinstance(value, (list, tuple, np.ndarray)) else None
            if (nums is None or len(nums) != 2 or not all(isinstance(v, (int, float, np.number))
                                                          and not isinstance(v, (bool, np.bool_)) for v in nums)
                    or not all(math.isfinite(float(v)) for v in nums)):
                raise ValueError(f"Task.{field} must be two finite numbers (metres), got {value!r}")
            xy = tuple(float(v) for v in nums)
            object.__setattr__(self, field, xy)
        needs_target = self.family in ("block2block", "block2blockrelativelocation")
        if needs_target and (self.target is None or self.target_start is None):
            raise ValueError(f"a {self.family} task needs target and target_start")
        if self.family == "block2blockrelativelocation" and self.offset is None:
            raise ValueError("a block2blockrelativelocation task needs offset")

    def to_dict(self) -> dict:
        """JSON-serialisable form (points as lists of two floats)."""
        def pt(v):
            return None if v is None else list(v)
        return {"family": self.family, "block": self.block, "instruction": self.instruction,
                "goal": pt(self.goal), "target": self.target, "offset": pt(self.offset),
                "target_start": pt(self.target_start)}

    @staticmethod
    def from_dict(d: dict) -> Task:
        """Inverse of to_dict; missing required keys or unknown keys raise ValueError."""
        if not isinstance(d, dict):
            raise ValueError(f"task spec must be a dict, got {type(d).__name__}")
        required = {"family", "block", "instruction", "goal"}
        known = required | {"target", "offset", "target_start"}
        if missing := required - d.keys():
            raise ValueError(f"task spec is missing {sorted(missing)}")
        if unknown := d.keys() - known:
            raise ValueError(f"task spec has unknown keys {sorted(unknown)}")
        return Task(**d)


def _xy(positions: dict, name: str | None) -> np.ndarray | None:
    if name is None or name not in positions:
        return None
    return np.asarray(positions[name], dtype=np.float64)


def _success_segment(t: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """block2blockrelativelocation's success segment t + [0.5, 1.1] x offset, for
    `_segment_distance`: (start a (2,) metres, a -> end (2,) metres, its squared length in m^2,
    at least 1e-18)."""
    lo, hi = BLOCK_RELATIVE_SEGMENT
    a = t + lo * offset
    ab = (t + hi * offset) - a
    return a, ab, max(np.dot(ab, ab), 1e-18)


def _segment_distance(p: np.ndarray, segment: tuple[np.ndarray, np.ndarray, float]) -> float:
    """Distance (metres) from p (2,) to a segment given as `_success_segment` returns it."""
    a, ab, length2 = segment
    t = min(max(np.dot(p - a, ab) / length2, 0.0), 1.0)
    d = p - (a + t * ab)
    return math.sqrt(d.dot(d))  # np.linalg.norm's own arithmetic for a (2,) float64


def _within(p: np.ndarray, segment: tuple[np.ndarray, np.ndarray, float]) -> bool:
    """block2blockrelativelocation's rule: is p within 4 cm of its success segment?"""
    return _segment_distance(p, segment) < BLOCK_RELATIVE_SUCCESS


def _beside(p: np.ndarray, t: np.ndarray, offset: np.ndarray) -> bool:
    """block2blockrelativelocation: is p within 4 cm of the segment t + [0.5, 1.1] x offset?"""
    return _within(p, _success_segment(t, offset))


def absolute_threshold(goal) -> float:
    """Success radius (metres) for a block2absolutelocation goal: smaller at the centre."""
    cx, cy = LOCATIONS["center"]
    is_center = abs(goal[0] - cx) <= 1e-9 and abs(goal[1] - cy) <= 1e-9
    return ABSOLUTE_CENTER_SUCCESS if is_center else ABSOLUTE_SUCCESS


def goal_point(task: Task, positions: dict[str, np.ndarray]) -> np.ndarray:
    """Where the pushed block should be now, (2,) metres.

    block2block: the target's current centre; block2blockrelativelocation: the target's current
    centre + offset (the fixed goal when the target fell off); otherwise the fixed goal.
    """
    t = _xy(positions, task.target)
    if task.family == "block2block" and t is not None:
        return t
    if task.family == "block2blockrelativelocation" and t is not None:
        return t + np.asarray(task.offset)
    return np.asarray(task.goal, dtype=np.float64)


def is_success(task: Task, positions: dict[str, np.ndarray]) -> bool:
    """Language-Table's success rule for `task` on the current positions; pure."""
    p = _xy(positions, task.block)
    if p is None:
        return False
    f = task.family
    if f in ("block2block", "block2blockrelativelocation"):
        t = _xy(positions, task.target)
        if t is None:
            return False
        if f == "block2block":
            return bool(np.linalg.norm(p - t) < BLOCK2BLOCK_SUCCESS)
        if np.linalg.norm(t - np.asarray(task.target_start)) > BLOCK_RELATIVE_MAX_DRAG:
            return False
        return _beside(p, t, np.asarray(task.offset))
    dist = float(np.linalg.norm(p - np.asarray(task.goal)))
    if f == "block2absolutelocation":
        return dist < absolute_threshold(task.goal)
    if f == "block2relativelocation":
        return dist < RELATIVE_SUCCESS
    return dist < SEPARATE_SUCCESS


# ---------------------------------------------------------------------------- sampling


def _choice(rng: np.random.Generator, items: list):
    return items[int(rng.integers(len(items)))]


def _name(rng: np.random.Generator, names: dict[str, tuple[str, ...]], obj: str) -> str:
    return _choice(rng, list(names[obj]))


_GOAL_LO, _GOAL_HI = (board.BOUNDS[0] + GOAL_INSET).tolist(), (board.BOUNDS[1] - GOAL_INSET).tolist()


def _goal_ok(goal: np.ndarray) -> bool:
    """board.inside(goal, inset=GOAL_INSET) for one point, in Python floats (called ~500 times
    per posed task)."""
    return bool(_GOAL_LO[0] <= goal[0] <= _GOAL_HI[0] and _GOAL_LO[1] <= goal[1] <= _GOAL_HI[1])


def block_relative_offset(direction: str) -> np.ndarray:
    """block2blockrelativelocation offset (2,) metres for one of instructions.DIRECTIONS."""
    diagonal = "_" in direction
    return direction_vector(direction) * (BLOCK_RELATIVE_DIAGONAL if diagonal
                                          else BLOCK_RELATIVE_CARDINAL)


def separation(positions: dict[str, np.ndarray]) -> tuple[str, list[str], np.ndarray] | None:
    """Language-Table's 'separate' choice: the object whose neighbours within 8 cm are closest.

    Returns (object, its neighbours closest first, goal (2,) metres) or None when no object has
    a neighbour within SEPARATE_NEIGHBOUR. The goal lies SEPARATE_DISTANCE from the neighbours'
    centroid, on the side of the object (the centroid -> object direction).
    """
    names = sorted(positions)
    xy = {n: np.asarray(positions[n], dtype=np.float64) for n in names}
    best = None
    for n in names:
        near = sorted((float(np.linalg.norm(xy[n] - xy[m])), m) for m in names if m != n)
        near = [(d, m) for d, m in near if d < SEPARATE_NEIGHBOUR]
        if near:
            score = float(np.mean([d for d, _ in near]))
            if best is None or score < best[0]:
                best = (score, n, [m for _, m in near])
    if best is None:
        return None
    _, obj, avoid = best
    centroid = np.mean([xy[m] for m in avoid], axis=0)
    away = xy[obj] - centroid
    away = away / max(float(np.linalg.norm(away)), 1e-12)
    return obj, avoid, centroid + SEPARATE_DISTANCE * away


def sample_task(family: str, positions: dict[str, np.ndarray], rng: np.random.Generator,
                split: str = "train") -> Task | None:
    """Pose a task of `family` on the layout `positions` ({name: (2,) metres}), or None.

    Meanings are drawn uniformly among those the layout allows (the same distribution as
    Language-Table's draw-and-reject), then the object phrases by the naming rule and a phrasing
    of instruction split `split`. Uses only `rng`, and sorts names, so the result does not
    depend on the dict's order.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown task family {family!r}: expected one of {FAMILIES}")
    if split not in instructions.SPLITS:
        raise ValueError(f"unknown instruction split {split!r}: expected one of "
                         f"{instructions.SPLITS}")
    names = sorted(positions)
    xy = {n: np.asarray(positions[n], dtype=np.float64) for n in names}
    if not names or any(v.shape != (2,) or not np.all(np.isfinite(v)) for v in xy.values()):
        raise ValueError("positions must map object names to finite (2,) arrays")
    unknown = [n for n in names if n not in objects.ALL_OBJECTS]
    if unknown:
        raise ValueError(f"unknown object names {unknown}")
    phrases = objects.display_names(names)

    def pose(task: Task, phrasings: list) -> Task | None:
        if is_success(task, positions):
            return None
        text = _choice(rng, instructions.select(phrasings, split))
        return Task(**{**task.to_dict(), "instruction": text})

    if family == "block2block":
        pairs = [(a, b) for a, b in itertools.permutations(names, 2)
                 if np.linalg.norm(xy[a] - xy[b]) >= BLOCK2BLOCK_MIN_START]
        if not pairs:
            return None
        a, b = _choice(rng, pairs)
        task = Task(family, a, "", tuple(xy[b]), target=b, target_start=tuple(xy[b]))
        return pose(task, instructions.block2block(_name(rng, phrases, a), _name(rng, phrases, b)))

    if family == "block2absolutelocation":
        radius = {loc: absolute_threshold(g) for loc, g in LOCATIONS.items()}
        options = [(a, loc) for a, loc in itertools.product(names, LOCATIONS)
                   if np.linalg.norm(xy[a] - LOCATIONS[loc]) >= radius[loc]]
        if not options:
            return None
        a, loc = _choice(rng, options)
        task = Task(family, a, "", tuple(LOCATIONS[loc]))
        return pose(task, instructions.block2absolutelocation(_name(rng, phrases, a), loc))

    if family == "block2relativelocation":
        moves = {}  # (direction, near) -> the move (2,) metres, computed once per call
        for d, near in itertools.product(instructions.DIRECTIONS, (True, False)):
            v = direction_vector(d)
            moves[d, near] = (RELATIVE_NEAR if near else RELATIVE_FAR) * v / np.linalg.norm(v)
        options = []
        for a, d, near in itertools.product(names, instructions.DIRECTIONS, (True, False)):
            goal = xy[a] + moves[d, near]
            if _goal_ok(goal):
                options.append((a, d, near, goal))
        if not options:
            return None
        a, d, near, goal = _choice(rng, options)
        task = Task(family, a, "", tuple(goal))
        return pose(task, instructions.block2relativelocation(_name(rng, phrases, a), d, near))

    if family == "block2blockrelativelocation":
        offsets = {d: block_relative_offset(d) for d in instructions.DIRECTIONS}
        # per (reference, direction), once: is the goal on the board, and the success segment
        segments = {(b, d): _success_segment(xy[b], off) for b in names for d, off in offsets.items()
                    if _goal_ok(xy[b] + off)}
        options = [(a, b, d) for a, b in itertools.permutations(names, 2) for d in offsets
                   if (b, d) in segments and not _within(xy[a], segments[b, d])]
        if not options:
            return None
        a, b, d = _choice(rng, options)
        off = offsets[d]
        task = Task(family, a, "", tuple(xy[b] + off), target=b, offset=tuple(off),
                    target_start=tuple(xy[b]))
        return pose(task, instructions.block2blockrelativelocation(
            _name(rng, phrases, a), _name(rng, phrases, b), d))

    picked = separation(positions)
    if picked is None:
        return None
    a, avoid, goal = picked
    if not _goal_ok(goal):
        return None
    task = Task(family, a, "", tuple(goal))
    return pose(task, instructions.separate(_name(rng, phrases, a),
                                            [_name(rng, phrases, m) for m in avoid],
                                            everyone_else=len(avoid) == len(names) - 1))


# ---------------------------------------------------------------------------- enumeration


def _scenes(mode: str, odd_objects: bool) -> list[tuple[str, ...]]:
    if mode == "block1":
        scenes = [(n,) for n in sorted(objects.BLOCKS)]
    elif mode in objects.BLOCK_MODES:
        scenes = [objects.BLOCK_MODES[mode]]
    else:
        raise ValueError(f"cannot enumerate instructions for block mode {mode!r}: expected "
                         f"'block1' or one of {sorted(objects.BLOCK_MODES)}")
    if odd_objects:
        scenes = [s + tuple(objects.ODD_OBJECTS) for s in scenes]
    return scenes


def _scene_phrasings(family: str, scene: tuple[str, ...]):
    phrases = objects.display_names(scene)
    alts = [(n, p) for n in scene for p in phrases[n]]
    if family == "block2block":
        for (a, pa), (b, pb) in itertools.product(alts, alts):
            if a != b:
                yield from instructions.block2block(pa, pb)
    elif family == "block2absolutelocation":
        for (_, pa), loc in itertools.product(alts, LOCATIONS):
            yield from instructions.block2absolutelocation(pa, loc)
    elif family == "block2relativelocation":
        for (_, pa), d, near in itertools.product(alts, instructions.DIRECTIONS, (True, False)):
            yield from instructions.block2relativelocation(pa, d, near)
    elif family == "block2blockrelativelocation":
        for (a, pa), (b, pb), d in itertools.product(alts, alts, instructions.DIRECTIONS):
            if a != b:
                yield from instructions.block2blockrelativelocation(pa, pb, d)
    elif family == "separate":
        for a in scene:
            others = [n for n in scene if n != a]
            for pa in phrases[a]:
                for k in range(1, len(others) + 1):
                    everyone = k == len(others)
                    if k > 3:  # neighbours are not named, only grouped
                        yield from instructions.separate(pa, others[:k], everyone)
                        continue
                    for avoid in itertools.permutations(others, k):
                        for names in itertools.product(*(phrases[m] for m in avoid)):
                            yield from instructions.separate(pa, names, everyone)
    else:
        raise ValueError(f"unknown task family {family!r}: expected one of {FAMILIES}")


def enumerate_instructions(family: str, mode: str, split: str,
                           odd_objects: bool = False) -> set[str]:
    """Every instruction `sample_task` can produce for `family` in scenes of block `mode`.

    mode: "block1" (the union over the 16 one-block scenes), "block4" or "block8";
    odd_objects adds the pen, banana and puck to every scene. split: "train" or "test".
    """
    out: set[str] = set()
    for scene in _scenes(mode, odd_objects):
        out.update(instructions.select(list(_scene_phrasings(family, scene)), split))
    return out
