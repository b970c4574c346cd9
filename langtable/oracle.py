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

import functools
from dataclasses import dataclass

import numpy as np

from langtable import board, codec
from langtable.env import positions
from langtable.objects import ALL_OBJECTS
from langtable.tasks import Task, goal_point, is_success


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
    clearance: float = 0.010  # margin around objects on the pusher's and the block's path
    block2block_stop: float = 0.03  # block2block: aim to stop this far from the target's centre
    noise: float = 0.0  # std of Gaussian noise on executed actions, metres (0: off)


@functools.cache
def _inner_radius(name: str) -> float:
    """A push contact size: mean of the footprint's inscribed and bounding radius."""
    spec = ALL_OBJECTS[name]
    pts = np.concatenate([np.asarray(p) for p in spec.polygons])
    return 0.5 * (spec.radius + float(np.min(np.hypot(pts[:, 0], pts[:, 1]))))


_RING = 8  # waypoints per obstacle in the visibility graph
_REACHED = 1.2 * codec.BIN  # a waypoint this close counts as reached
_CORRIDOR = 0.08  # m: discs farther than this from the straight segment are left out
_RING_DIRS = np.stack([np.cos(np.arange(_RING) * 2 * np.pi / _RING), np.sin(np.arange(_RING) * 2 * np.pi / _RING)], 1)


def _blocked(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray, per_disc: bool = False) -> np.ndarray:
    """Whether segments a[i]->b[j] cross discs: a (n, 2), b (k, 2), discs (m,) -> bool (n, k),
    or (n, k, m) with per_disc."""
    ab = b[None, :, :] - a[:, None, :]  # (n, k, 2)
    length2 = np.maximum((ab**2).sum(-1), 1e-12)
    rel = centres[None, None, :, :] - a[:, None, None, :]  # (n, 1, m, 2)
    s = np.clip((rel * ab[:, :, None, :]).sum(-1) / length2[:, :, None], 0.0, 1.0)  # (n, k, m)
    closest = a[:, None, None, :] + s[..., None] * ab[:, :, None, :]
    d2 = ((closest - centres[None, None]) ** 2).sum(-1)
    hit = d2 < radii[None, None] ** 2
    return hit if per_disc else hit.any(-1)


def plan_next(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """First waypoint of the shortest path from start to goal around discs (a visibility graph).

    start, goal (2,) metres; discs: centres (m, 2), radii (m,). Discs that contain the start or
    the start or the goal shrink to leave it just outside (the pusher may already touch a
    block, a goal may sit beside one): such an object is still passed around, not pushed
    through.
    A shortest path is consistent from step to step, so re-planning every step does not
    oscillate between detours. Returns the goal itself when the straight segment is free.
    """
    # shrink so that start and goal lie outside each disc's ring octagon, not only the disc,
    # else the chords from the start to the neighbouring ring points clip the disc
    near = np.minimum(np.hypot(*(centres - start).T), np.hypot(*(centres - goal).T))
    radii = np.minimum(radii, (near - 2e-3) * np.cos(np.pi / _RING) - 1e-3)
    # only discs near the straight segment can lie on a shortest path worth taking
    keep = (radii > 0.005) & (_blocked(start[None], goal[None], centres, radii + _CORRIDOR, per_disc=True)[0, 0])
    centres, radii = centres[keep], radii[keep]
    if len(centres) == 0 or not _blocked(start[None], goal[None], centres, radii)[0, 0]:
        return goal
    # ring points just outside each disc, so that the polygon between them clears the disc
    ring = (centres[:, None, :] + (radii[:, None, None] / np.cos(np.pi / _RING) + 1e-3) * _RING_DIRS[None]).reshape(-1, 2)
    outside = (np.hypot(ring[:, None, 0] - centres[None, :, 0], ring[:, None, 1] - centres[None, :, 1]) >= radii[None]).all(1)
    ring = ring[outside & board.inside(ring)]
    nodes = np.concatenate([start[None], goal[None], ring])  # node 0 start, node 1 goal
    n = len(nodes)
    weight = np.hypot(nodes[:, None, 0] - nodes[None, :, 0], nodes[:, None, 1] - nodes[None, :, 1])
    weight[_blocked(nodes, nodes, centres, radii)] = np.inf
    # Dijkstra from the goal, so the answer is the start's best neighbour
    dist = np.full(n, np.inf)
    dist[1] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[u]) or u == 0:
            break
        done[u] = True
        dist = np.minimum(dist, dist[u] + weight[u])
    if not np.isfinite(dist[0]):
        return goal  # no free path: push on and let the physics sort it out
    cost = weight[0] + dist
    # the start itself, or a waypoint within about a bin: reached (else quantisation stalls there)
    cost[2:][weight[0, 2:] < _REACHED] = np.inf
    cost[0] = np.inf
    return nodes[int(np.argmin(cost))]


class Oracle:
    """Scripted pusher. `act(state)` -> int64 bins (2,); `act_text(state)` -> "X Y"."""

    def __init__(self, config: OracleConfig | None = None, seed: int | None = None, noise: float | None = None):
        cfg = config or OracleConfig()
        if noise is not None:
            cfg = OracleConfig(**{**cfg.__dict__, "noise": float(noise)})
        self.config = cfg
        self._rng = np.random.default_rng(seed)

    def desired_delta(self, state: dict) -> np.ndarray:
        """The unquantised action (2,) metres for a scene state."""
        cfg = self.config
        task = Task.from_dict(state["task"])
        pos = positions(state)
        effector = np.asarray(state["effector"], dtype=np.float64)
        target = np.asarray(state["effector_target"], dtype=np.float64)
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
        in_contact = behind < c + 0.01
        tol = cfg.push_tol if in_contact else cfg.align_tol
        if lateral < tol and c - 0.015 < behind < c + cfg.gap + 0.012:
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
