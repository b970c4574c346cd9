"""The scripted oracle: a pushing policy for all five task families, deciding from state alone.

Each step it reads the scene state (env.get_state()), re-derives everything it needs and emits a
quantised action (integer bins, see codec.py); no phase or plan is kept between calls, so it can
label any state, including those a learned policy drives the scene into (DAgger relabelling).

The plan, re-derived every step:
1. Block sub-goal: the task's goal point (tasks.goal_point); when another object sits on the
   straight block path, a waypoint beside that object instead (the block is steered around it).
2. Push line: unit vector u from the block to its sub-goal. The pusher pushes from the contact
   point p - c u (c = pusher-to-block-centre distance while pushing).
3. Phase by geometry: if the pusher is behind the block on the push line (lateral error small,
   distance behind within a window) it pushes: it aims one step ahead on the line through the
   block centre, which also corrects the line as the block drifts. Otherwise it approaches the
   pre-push point p - (c + gap) u, detouring around any object (the pushed one included) that
   lies on its straight path, so it does not knock other blocks.
4. Speed: at most `max_step` per step (3.5 cm, Language-Table's cap), slowing down to
   `gain` x the remaining distance near the goal.
5. The action is the desired next target minus the current target (Language-Table semantics:
   deltas add to the previous target), starting from the measured effector so the target never
   runs away from a blocked pusher; then quantised to bins.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from langtable import board, codec
from langtable.objects import ALL_OBJECTS
from langtable.tasks import Task, goal_point, is_success, positions


@dataclass(frozen=True)
class OracleConfig:
    """Lengths in metres (per control step where noted)."""

    max_step: float = 0.035  # speed cap per step
    min_step: float = 0.006  # slowest push step
    gain: float = 0.7  # push step = gain x remaining distance, within [min_step, max_step]
    gap: float = 0.03  # pre-push point distance behind the contact point
    press: float = 0.004  # contact distance is this much inside the block's inscribed size
    align_tol: float = 0.010  # lateral error allowed to start pushing
    push_tol: float = 0.018  # lateral error allowed while already in contact
    contact_tol: float = 0.010  # in contact: at most this much farther behind the block than c
    push_near: float = 0.015  # pushing allowed from this much nearer than c behind the block ...
    push_far: float = 0.012  # ... to this much farther than the pre-push point (c + gap)
    clearance: float = 0.010  # margin around objects on the pusher's and the block's path
    block2block_stop: float = 0.03  # block2block: aim to stop this far from the target's centre
    noise: float = 0.0  # std of Gaussian noise on executed actions, metres (0: off)


@functools.cache
def _inner_radius(name: str) -> float:
    """A push contact size: the mean of the footprint's bounding radius and its nearest vertex's
    distance from the centre (not the inscribed radius: for a regular polygon that is the
    bounding radius, so a cube's contact size is its bounding radius; the labels of every
    dataset rest on this formula, so it stays)."""
    spec = ALL_OBJECTS[name]
    pts = np.concatenate([np.asarray(p) for p in spec.polygons])
    return 0.5 * (spec.radius + float(np.min(np.hypot(pts[:, 0], pts[:, 1]))))


_RING = 8  # waypoints per obstacle in the visibility graph
_REACHED = 1.2 * codec.BIN  # a waypoint this close counts as reached
_CORRIDOR = 0.08  # m: discs farther than this from the straight segment are left out
_RING_DIRS = np.stack([np.cos(np.arange(_RING) * 2 * np.pi / _RING), np.sin(np.arange(_RING) * 2 * np.pi / _RING)], 1)
_RING_COS = np.cos(np.pi / _RING)  # a ring octagon's inradius / circumradius
_INF = float("inf")

# Both distance functions below share one formula: segment a -> b crosses the disc (c, r) when
# the point of the segment closest to c, a + s (b - a) with s clipped to [0, 1], lies closer
# than r. They are written operation for operation in the same order (floats are not
# associative), so the scalar and the vectorised one agree to the bit, and so do the oracle's
# labels with those of the datasets made before (tests/test_oracle.py checks both against one
# whole-array reference).


def _segment_d2(a: tuple[float, float], b: tuple[float, float], cx: list[float], cy: list[float]) -> list[float]:
    """Squared distances (m^2) from m disc centres (cx, cy) to one segment a -> b (metres).

    Plain Python floats: for one segment and a few discs, cheaper than numpy's per-call cost.
    """
    ax, ay = a
    abx, aby = b[0] - ax, b[1] - ay
    length2 = max(abx * abx + aby * aby, 1e-12)
    d2 = []
    for x, y in zip(cx, cy, strict=True):
        s = min(max(((x - ax) * abx + (y - ay) * aby) / length2, 0.0), 1.0)
        dx, dy = (ax + s * abx) - x, (ay + s * aby) - y
        d2.append(dx * dx + dy * dy)
    return d2


def _pairs_d2(nodes: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Squared distances (m^2) from each disc centre to every segment nodes[i] -> nodes[j]:
    nodes (n, 2), centres (m, 2) metres -> (m, n * n), pair (i, j) at column i * n + j.

    Discs outermost, so each numpy loop runs over the n * n pairs, not over the few discs.
    """
    x, y = nodes[:, 0], nodes[:, 1]
    n = len(x)
    abx = (x[None, :] - x[:, None]).ravel()
    aby = (y[None, :] - y[:, None]).ravel()
    ax, ay = np.repeat(x, n), np.repeat(y, n)
    length2 = np.maximum(abx * abx + aby * aby, 1e-12)
    cx, cy = centres[:, :1], centres[:, 1:]
    s = (cx - ax) * abx
    s += (cy - ay) * aby
    s /= length2
    np.clip(s, 0.0, 1.0, out=s)
    dx = s * abx
    dx += ax
    dx -= cx
    dy = s * aby
    dy += ay
    dy -= cy
    dx *= dx
    dy *= dy
    dx += dy
    return dx


def plan_next(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """First waypoint of the shortest path from start to goal around discs (a visibility graph).

    Only discs within _CORRIDOR (8 cm) of the straight start -> goal segment are planned
    around, so a long detour may graze one farther out (about 1 in 1,000 random queries);
    re-planning every step corrects it, and the labels of every dataset rest on this rule.

    start, goal (2,) metres; discs: centres (m, 2), radii (m,). Discs that contain the start or
    the goal shrink to leave it just outside (the pusher may already touch a block, a goal may
    sit beside one): such an object is still passed around, not pushed through.
    A shortest path is consistent from step to step, so re-planning every step does not
    oscillate between detours. Returns the goal itself when the straight segment is free.
    """
    # shrink so that start and goal lie outside each disc's ring octagon, not only the disc,
    # else the chords from the start to the neighbouring ring points clip the disc
    near = np.minimum(np.hypot(*(centres - start).T), np.hypot(*(centres - goal).T))
    radii = np.minimum(radii, (near - 2e-3) * _RING_COS - 1e-3)
    # only discs near the straight segment can lie on a shortest path worth taking
    a, b = (float(start[0]), float(start[1])), (float(goal[0]), float(goal[1]))
    cx, cy, r = centres[:, 0].tolist(), centres[:, 1].tolist(), radii.tolist()
    d2 = _segment_d2(a, b, cx, cy)
    keep = [i for i, ri in enumerate(r) if ri > 0.005 and d2[i] < (ri + _CORRIDOR) * (ri + _CORRIDOR)]
    if not any(d2[i] < r[i] * r[i] for i in keep):
        return goal
    centres, radii = centres[keep], radii[keep]
    # ring points just outside each disc, so that the polygon between them clears the disc
    ring = (centres[:, None, :] + (radii[:, None, None] / _RING_COS + 1e-3) * _RING_DIRS[None]).reshape(-1, 2)
    outside = (np.hypot(ring[:, None, 0] - centres[None, :, 0], ring[:, None, 1] - centres[None, :, 1]) >= radii[None]).all(1)
    ring = ring[outside & board.inside(ring)]
    nodes = np.concatenate([start[None], goal[None], ring])  # node 0 start, node 1 goal
    n = len(nodes)
    weight = np.hypot(nodes[:, None, 0] - nodes[None, :, 0], nodes[:, None, 1] - nodes[None, :, 1])
    weight[(_pairs_d2(nodes, centres) < (radii * radii)[:, None]).any(0).reshape(n, n)] = np.inf
    hop = _first_hop(weight.tolist())
    return goal if hop is None else nodes[hop]  # None: no free path, push on and let physics sort it out


def _first_hop(w: list[list[float]]) -> int | None:
    """The start's next node on a shortest path to the goal: w (n, n) edge lengths in metres
    (inf: blocked; node 0 the start, node 1 the goal) -> node index, or None when no path.

    Dijkstra from the goal. Lists, not arrays: a graph of ~30 nodes costs numpy more in calls
    than in arithmetic. A settled node's distance never decreases again (weights are >= 0), so
    only the unsettled ones are relaxed, and each pass relaxes them from u and finds the next u
    in the same loop, the first of the nearest as argmin picks. It stops when the start is
    picked (nothing is relaxed from it) or nothing left is reachable.
    """
    n = len(w)
    dist = [_INF] * n
    dist[1] = 0.0
    todo = [0] + list(range(2, n))  # unsettled, in index order
    u, du = 1, 0.0
    while u > 0:  # u = 0: the start was picked; u = -1: nothing left is reachable
        wu, nxt, dn = w[u], -1, _INF
        for v in todo:
            d = du + wu[v]
            if d < dist[v]:
                dist[v] = d
            if dist[v] < dn:
                nxt, dn = v, dist[v]
        if nxt > 0:
            todo.remove(nxt)
        u, du = nxt, dn
    if dist[0] == _INF:
        return None
    # the cheapest first hop; the start itself, or a waypoint within about a bin, is reached
    # already (else quantisation stalls there); all costs inf: node 0, as argmin gives
    best, hop = _INF, 0
    for i in range(1, n):
        cost = w[0][i] + dist[i]
        if cost < best and (i == 1 or w[0][i] >= _REACHED):
            best, hop = cost, i
    return hop


class Oracle:
    """Scripted pusher. `act(state)` -> int64 bins (2,); `act_text(state)` -> "X Y"."""

    def __init__(self, config: OracleConfig | None = None, seed: int | None = None, noise: float | None = None):
        cfg = config or OracleConfig()
        if noise is not None:
            cfg = dataclasses.replace(cfg, noise=float(noise))
        self.config = cfg
        self._rng = np.random.default_rng(seed)

    def desired_delta(self, state: dict) -> np.ndarray:
        """The unquantised action (2,) metres for a scene state."""
        return self.delta_for(Task.from_dict(state["task"]), positions(state),
                              np.asarray(state["effector"], dtype=np.float64),
                              np.asarray(state["effector_target"], dtype=np.float64))

    def delta_for(self, task: Task, pos: dict[str, np.ndarray], effector: np.ndarray,
                  target: np.ndarray) -> np.ndarray:
        """desired_delta from the parts of a state it reads: the task, the on-table object
        centres {name: (2,) metres}, the effector and its target (2,) metres. Lets a stored
        frame be labelled for a task other than its episode's (data.loader's counterfactual)."""
        cfg = self.config
        if task.block not in pos or is_success(task, pos):
            return np.zeros(2)
        p = pos[task.block]
        r_block = ALL_OBJECTS[task.block].radius
        goal = np.asarray(goal_point(task, pos), dtype=np.float64)

        # 1. block sub-goal around objects on the block's path (not the object it must reach)
        others = [n for n in pos if n != task.block and not (task.family == "block2block" and n == task.target)]
        centres = np.array([pos[n] for n in others]).reshape(-1, 2)
        radii = np.array([r_block + ALL_OBJECTS[n].radius + cfg.clearance for n in others])
        sub_goal = plan_next(p, goal, centres, radii)
        to_goal = sub_goal - p
        dist = float(np.linalg.norm(to_goal))
        if dist < 1e-6:
            return np.zeros(2)
        u = to_goal / dist

        # 2-3. push if behind the block on the push line, else approach the pre-push point
        c = board.EFFECTOR_RADIUS + _inner_radius(task.block) - cfg.press
        rel = effector - p
        behind = -float(rel @ u)
        lateral = abs(float(u[0] * rel[1] - u[1] * rel[0]))
        in_contact = behind < c + cfg.contact_tol
        tol = cfg.push_tol if in_contact else cfg.align_tol
        if lateral < tol and c - cfg.push_near < behind < c + cfg.gap + cfg.push_far:
            # block2block succeeds while the blocks are still apart: stop short of the target
            slack = cfg.block2block_stop if task.family == "block2block" else 0.0
            remaining = max(float(np.linalg.norm(goal - p)) - slack, 0.0)
            step = float(np.clip(cfg.gain * remaining, cfg.min_step, cfg.max_step))
            desired = p - c * u + step * u
        else:
            pre_push = board.clip(p - (c + cfg.gap) * u)
            centres = np.array(list(pos.values()))
            radii = np.array([ALL_OBJECTS[n].radius + board.EFFECTOR_RADIUS + cfg.clearance for n in pos])
            desired = plan_next(effector, pre_push, centres, radii)

        # 4-5. speed cap, measured effector as the base, delta on the previous target
        move = desired - effector
        norm = float(np.linalg.norm(move))
        if norm > cfg.max_step:
            move *= cfg.max_step / norm
        return np.clip(effector + move - target, -codec.ACTION_MAX, codec.ACTION_MAX)

    def act_and_label(self, state: dict) -> tuple[np.ndarray, np.ndarray]:
        """(bins to execute, clean bins to store as the label), int64 (2,) each.

        With noise (DART-style data diversity) the executed action is the clean one plus seeded
        Gaussian noise, re-quantised; the label stays the clean action for the state reached.
        """
        delta = self.desired_delta(state)
        clean = codec.to_bins(delta)
        if self.config.noise <= 0:
            return clean, clean
        noisy = delta + self._rng.normal(0.0, self.config.noise, size=2)
        return codec.to_bins(np.clip(noisy, -codec.ACTION_MAX, codec.ACTION_MAX)), clean

    def act(self, state: dict) -> np.ndarray:
        """Bins to execute (noisy when noise > 0)."""
        return self.act_and_label(state)[0]

    def label(self, state: dict) -> np.ndarray:
        """The clean oracle action for a state (never noisy): the DAgger / dataset label."""
        return codec.to_bins(self.desired_delta(state))

    def act_text(self, state: dict) -> str:
        return codec.format_bins(self.act(state))
