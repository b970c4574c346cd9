"""Top-down pushing physics in pymunk: the objects, the table friction and the pusher.

Units: metres, kilograms, seconds, radians. Gravity is 0 in the plane; the table's normal force
m * G enters only through the planar friction below.

Time: the policy acts at 10 Hz (CONTROL_DT = 0.1 s); each control step runs SUBSTEPS = 20 physics
steps of DT = 0.005 s. At the fastest action (5 cm per axis, 7.1 cm diagonally, per step) the
pusher moves at most 3.5 mm per substep: far less than the pusher radius plus the half width of
the thinnest object (12.7 + 6 mm for the pen), so nothing tunnels, and a fast impact overlaps by
about that much for one substep before it is pushed apart (measured in random pushing of 8
blocks and the odd objects: under 4 mm at the end of any control step; with 10 substeps, 6 mm).

Controller: an action sets a target (clipped to the board by the env). A kinematic control body
travels in a straight line from the previous target to the new one over the control step
(velocity (target - previous) / CONTROL_DT) and lands on it exactly. The pusher, a dynamic circle
of radius board.EFFECTOR_RADIUS with infinite moment (it never spins), is dragged to the control
body by a pivot joint whose force is capped at PUSHER_MAX_FORCE and whose error correction runs
at up to PUSHER_MAX_CORRECTION m/s: it tracks the target within a few mm when free, pushes a
row of eight blocks easily, and cannot crush blocks into each other (a capped force gives way
instead of driving shapes through one another, which a kinematic pusher of infinite mass would).

Table friction (Coulomb, computed in C): each object is tied to the static body by a pivot joint
(no position correction, max force mu * m * G: the sliding friction force at the centre of mass)
and a gear joint (max torque mu * m * G * r_mean, the torque of uniform pressure over the
footprint, r_mean its mean distance from the centre of mass). An anisotropic object (the pen:
mu 0.6 along its axis, 0.03 across it, so it rolls) keeps the gear joint but replaces the pivot
by a per-body velocity function that removes mu_axis * G * DT of each body-frame velocity
component per substep; only odd objects pay for that Python call, blocks stay on the C path.
The pen's rotation meets the larger (sliding) coefficient: turning a rolling cylinder skids it.

Contacts: shape friction is ObjectSpec.friction and pymunk multiplies the two shapes' values
(as PyBullet, which Language-Table uses, does): pusher (1.0) against a block 0.5, block against
block 0.25. No elasticity. Masses come from ObjectSpec.mass spread over the convex pieces by
area; pymunk computes the centre of gravity and the moment from the pieces.

Exact state: the body origin is the centre of mass bit for bit (pieces are shifted by pymunk's
computed centre of gravity, and the body's mass and moment are then set explicitly with the
centre of gravity at the origin), so setting angle, position and velocities restores a body
exactly. pymunk also carries solver memory from one step to the next (accumulated joint and
contact impulses for warm starting, the broad-phase tree and shape ids). `Scene.step` resets all
of it at the start of every control step, so a scene is fully described by the numbers in
`SceneState` and a scene rebuilt from them evolves bit-identically to the original.
"""

from __future__ import annotations

import atexit
import functools
import gc
import math
import weakref
from dataclasses import dataclass, field

import numpy as np
import pymunk
from pymunk import batch
from pymunk._chipmunk_cffi import ffi, lib

from langtable import board, objects

G = 9.81  # m/s^2, the table's normal force per unit mass
CONTROL_DT = 0.1  # s, 10 Hz control
SUBSTEPS = 20
DT = CONTROL_DT / SUBSTEPS  # 0.005 s per physics step
ITERATIONS = 10  # pymunk solver iterations per physics step
COLLISION_SLOP = 5e-4  # m of overlap allowed before contacts push apart (pymunk's default, 0.1, is for pixels)
COLLISION_BIAS = (1.0 - 0.2) ** (1.0 / DT)  # 20% of an overlap is corrected per substep

PUSHER_MASS = 0.05  # kg (five blocks)
PUSHER_MAX_FORCE = 5.0  # N, about 100 times the sliding friction of one block
PUSHER_MAX_CORRECTION = 1.0  # m/s, fastest catch-up when the pusher lags its control body
PUSHER_ERROR_BIAS = (1.0 - 0.3) ** (1.0 / DT)  # 30% of the lag is corrected per substep
PUSHER_FRICTION = 1.0  # contact friction factor (pymunk multiplies: pusher-block = block's)

_POSE_COLUMNS = [1, 2, 0]  # x, y, angle out of a batch record (angle, x, y, vx, vy, w)
_FIELDS = batch.BodyFields.ANGLE | batch.BodyFields.POSITION | batch.BodyFields.VELOCITY | batch.BodyFields.ANGULAR_VELOCITY
_LAYOUT = batch.get_body_layout(_FIELDS)
if [_LAYOUT[f][0] for f in (batch.BodyFields.ANGLE, batch.BodyFields.POSITION, batch.BodyFields.VELOCITY,
                            batch.BodyFields.ANGULAR_VELOCITY)] != [0, 1, 3, 5]:
    raise ImportError("pymunk.batch packs body records differently than physics.py expects")


@dataclass(frozen=True)
class Footprint:
    """An object's pieces in the body frame (centre of mass at the origin) and its mass data."""

    polygons: tuple[np.ndarray, ...]  # convex pieces, each (V, 2) metres, counter-clockwise
    mass: float  # kg
    moment: float  # kg m^2 about the centre of mass
    r_mean: float  # m, mean distance of the footprint area from the centre of mass


@functools.cache
def footprint(name: str) -> Footprint:
    """The simulated footprint of object `name` (objects.ALL_OBJECTS), shifted so that pymunk's
    centre of gravity is the origin."""
    spec = objects.ALL_OBJECTS[name]
    areas = [pymunk.area_for_poly(p) for p in spec.polygons]
    body = pymunk.Body()
    pieces = [pymunk.Poly(body, p, radius=0.0) for p in spec.polygons]
    for piece, a in zip(pieces, areas, strict=True):
        piece.mass = spec.mass * a / sum(areas)
    space = pymunk.Space()
    space.add(body, *pieces)  # pymunk accumulates a body's mass once its shapes are in a space
    cog, moment = np.array(body.center_of_gravity), float(body.moment)
    polys = tuple(np.asarray(p, dtype=np.float64) - cog for p in spec.polygons)
    return Footprint(polys, spec.mass, moment, _mean_radius(polys))


def _mean_radius(polys: tuple[np.ndarray, ...], n: int = 128) -> float:
    """Mean distance from the origin over the union of convex polygons (grid quadrature)."""
    pts = np.concatenate(polys)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    g = np.stack(np.meshgrid(*(np.linspace(a, b, n) for a, b in zip(lo, hi, strict=True))), -1)
    g = g.reshape(-1, 2)
    inside = np.zeros(len(g), dtype=bool)
    for p in polys:
        e = np.roll(p, -1, axis=0) - p  # counter-clockwise edges
        cross = e[None, :, 0] * (g[:, None, 1] - p[None, :, 1]) - e[None, :, 1] * (g[:, None, 0] - p[None, :, 0])
        inside |= np.all(cross >= 0, axis=1)
    return float(np.linalg.norm(g[inside], axis=1).mean())


@dataclass
class SceneState:
    """Everything that determines a scene's future, in plain numbers.

    names: on-table objects in creation order; poses (n, 3) x, y, angle (m, rad; x, y the centre
    of mass); velocities (n, 3) vx, vy (m/s) and w (rad/s); effector / effector_vel / target (2,).
    """

    names: tuple[str, ...]
    poses: np.ndarray
    velocities: np.ndarray
    effector: np.ndarray
    effector_vel: np.ndarray
    target: np.ndarray
    fallen: list[str] = field(default_factory=list)


def _anisotropic_velocity_func(mu_along: float, mu_across: float):
    """Coulomb friction with a different coefficient along the body x axis and across it."""
    d_along, d_across = mu_along * G, mu_across * G

    def velocity_func(body: pymunk.Body, gravity, damping: float, dt: float) -> None:
        pymunk.Body.update_velocity(body, gravity, damping, dt)
        c, s = body.rotation_vector
        vx, vy = body.velocity
        along, across = vx * c + vy * s, vy * c - vx * s
        along = math.copysign(max(abs(along) - d_along * dt, 0.0), along)
        across = math.copysign(max(abs(across) - d_across * dt, 0.0), across)
        body.velocity = (along * c - across * s, along * s + across * c)

    return velocity_func


# Scenes still alive when the interpreter exits. pymunk frees a space from a cffi callback, and
# one that lives until the interpreter's own teardown (an env never closed; more often with JAX
# imported) finds pymunk's ffi gone and prints a traceback; freeing them at exit, while pymunk
# is still whole, does not.
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _free_live_scenes() -> None:
    for scene in list(_LIVE):
        scene.__dict__.clear()  # its space, bodies, shapes and joints
    gc.collect()


class Scene:
    """One pymunk space holding the on-table objects, the pusher and its control body."""

    def __init__(self, state: SceneState):
        _LIVE.add(self)
        self.names: tuple[str, ...] = tuple(state.names)
        self.fallen: list[str] = list(state.fallen)
        self.space = space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.iterations = ITERATIONS
        space.collision_slop = COLLISION_SLOP
        space.collision_bias = COLLISION_BIAS
        static = space.static_body

        self.bodies: list[pymunk.Body] = []
        self.shapes: list[pymunk.Shape] = []
        # (constraint, kind, max_force): kind "pivot" or "gear"; re-initialised every control step
        self._joints: list[tuple[pymunk.Constraint, str, float]] = []
        poses = np.asarray(state.poses, dtype=np.float64).reshape(-1, 3)
        vels = np.asarray(state.velocities, dtype=np.float64).reshape(-1, 3)
        for name, pose, vel in zip(self.names, poses, vels, strict=True):
            spec, fp = objects.ALL_OBJECTS[name], footprint(name)
            body = pymunk.Body(fp.mass, fp.moment)
            body.angle = float(pose[2])  # angle first, then position (origin = centre of mass anyway)
            body.position = (float(pose[0]), float(pose[1]))
            body.velocity = (float(vel[0]), float(vel[1]))
            body.angular_velocity = float(vel[2])
            shapes = [pymunk.Poly(body, [tuple(v) for v in p], radius=0.0) for p in fp.polygons]
            for sh in shapes:
                sh.friction = spec.friction
            space.add(body, *shapes)
            mu_along, mu_across = spec.table_friction
            normal = fp.mass * G
            if mu_along == mu_across:
                self._add_joint(pymunk.PivotJoint(static, body, (0, 0), (0, 0)), "pivot", mu_along * normal)
            else:
                body.velocity_func = _anisotropic_velocity_func(mu_along, mu_across)
            mu_turn = max(mu_along, mu_across)
            self._add_joint(pymunk.GearJoint(static, body, 0.0, 1.0), "gear", mu_turn * normal * fp.r_mean)
            self.bodies.append(body)
            self.shapes.extend(shapes)

        self.pusher = pymunk.Body(PUSHER_MASS, math.inf)
        self.pusher.position = tuple(map(float, state.effector))
        self.pusher.velocity = tuple(map(float, state.effector_vel))
        tip = pymunk.Circle(self.pusher, board.EFFECTOR_RADIUS)
        tip.friction = PUSHER_FRICTION
        self.control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.control.position = tuple(map(float, state.target))
        space.add(self.pusher, tip, self.control)
        self.shapes.append(tip)
        self._add_joint(pymunk.PivotJoint(self.control, self.pusher, (0, 0), (0, 0)), "drag", PUSHER_MAX_FORCE)
        self.target = np.array(state.target, dtype=np.float64)
        self._plan: tuple | None = None
        self._buffer = batch.Buffer()
        self._read()

    def _add_joint(self, joint: pymunk.Constraint, kind: str, max_force: float) -> None:
        self._configure(joint, kind, max_force)
        self.space.add(joint)
        self._joints.append((joint, kind, max_force))

    @staticmethod
    def _configure(joint: pymunk.Constraint, kind: str, max_force: float) -> None:
        c = joint._constraint
        lib.cpConstraintSetMaxForce(c, max_force)
        if kind == "drag":
            lib.cpConstraintSetMaxBias(c, PUSHER_MAX_CORRECTION)
            lib.cpConstraintSetErrorBias(c, PUSHER_ERROR_BIAS)
        else:  # friction: resist velocity only, never pull back toward the anchor
            lib.cpConstraintSetMaxBias(c, 0.0)

    def _reset_solver_memory(self) -> None:
        """Forget pymunk's warm-start impulses, cached contacts, broad-phase history and bias
        velocities.

        After this the space is a function of the bodies' positions and velocities alone,
        identical to a freshly built one: shapes are re-inserted in creation order with fresh
        ids (dropping their contact arbiters and rebuilding the tree), and joints are
        re-initialised in place (their accumulated impulse is the only memory they hold).
        Chipmunk integrates positions first in a step, with the bias velocities (its overlap
        correction) that the previous step's solver left: a zero-length position update
        (p + (v + v_bias) * 0 = p) clears them, or a state saved during a push would restore to
        other bits (session 35: 41 of 268 oracle steps diverged one step after a restore).
        """
        if self._plan is None:
            self._plan = self._solver_reset_plan()
        sp, shapes, joints, bodies = self._plan
        for b in bodies:
            lib.cpBodyUpdatePosition(b, 0.0)
        remove_shape, add_shape = lib.cpSpaceRemoveShape, lib.cpSpaceAddShape
        remove_joint, add_joint = lib.cpSpaceRemoveConstraint, lib.cpSpaceAddConstraint
        set_force, set_bias = lib.cpConstraintSetMaxForce, lib.cpConstraintSetMaxBias
        for sh in shapes:
            remove_shape(sp, sh)
        for j in joints:
            remove_joint(sp, j[0])
        lib.cpSpaceSetShapeIDCounter(sp, 0)
        lib.cpSpaceSetTimestamp(sp, 0)
        lib.cpSpaceSetCurrentTimeStep(sp, 0.0)
        for sh in shapes:
            add_shape(sp, sh)
        for c, init, typed, a, b, max_force, max_bias, error_bias in joints:
            if init is lib.cpGearJointInit:
                init(typed, a, b, 0.0, 1.0)
            else:
                init(typed, a, b, (0.0, 0.0), (0.0, 0.0))
            set_force(c, max_force)
            set_bias(c, max_bias)
            if error_bias is not None:
                lib.cpConstraintSetErrorBias(c, error_bias)
            add_joint(sp, c)

    def _solver_reset_plan(self) -> tuple:
        """The raw pymunk handles `_reset_solver_memory` works on (built once per scene)."""
        joints = []
        for joint, kind, max_force in self._joints:
            c = joint._constraint
            if kind == "gear":
                init, typed = lib.cpGearJointInit, ffi.cast("cpGearJoint *", c)
            else:
                init, typed = lib.cpPivotJointInit, ffi.cast("cpPivotJoint *", c)
            drag = kind == "drag"
            joints.append((c, init, typed, joint.a._body, joint.b._body, max_force,
                           PUSHER_MAX_CORRECTION if drag else 0.0, PUSHER_ERROR_BIAS if drag else None))
        return (self.space._space, [sh._shape for sh in self.shapes], joints,
                [b._body for b in (*self.bodies, self.pusher)])

    def step(self, target: np.ndarray) -> list[str]:
        """Advance one control step toward `target` (2,) metres (already clipped to the board).

        Returns the names of objects whose centre left the board during this step; they stay
        in this scene: the caller continues with `without(fallen)`.
        """
        self._reset_solver_memory()
        target = np.asarray(target, dtype=np.float64)
        prev = self.target
        self.control.position = (float(prev[0]), float(prev[1]))
        self.control.velocity = (float((target[0] - prev[0]) / CONTROL_DT), float((target[1] - prev[1]) / CONTROL_DT))
        sp, cp_step = self.space._space, lib.cpSpaceStep
        self.space.step(DT)  # pymunk's wrapper once (it checks new bodies), then the C call
        for _ in range(SUBSTEPS - 1):
            cp_step(sp, DT)
        self.control.position = (float(target[0]), float(target[1]))
        self.control.velocity = (0.0, 0.0)
        self.target = target.copy()
        self._read()
        xy = self._data[: len(self.names), 1:3]
        out = ((xy < board.BOUNDS[0]) | (xy > board.BOUNDS[1])).any(axis=1)
        return [n for n, o in zip(self.names, out, strict=True) if o] if out.any() else []

    def _read(self) -> None:
        """Fetch every body's angle, position, velocity and angular velocity in one C call."""
        buf = self._buffer
        buf.clear()
        batch.get_space_bodies(self.space, _FIELDS, buf)
        data = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 6)
        if len(data) != len(self.names) + 3:  # the objects, the pusher, the control body, the static body
            raise RuntimeError(f"pymunk reported {len(data)} bodies, expected {len(self.names) + 3}")
        self._data = data.copy()  # rows: angle, x, y, vx, vy, w

    def poses(self) -> np.ndarray:
        """(n, 3) float64: x, y (centre of mass, m) and angle (rad) of each on-table object."""
        return self._data[: len(self.names)][:, _POSE_COLUMNS]

    def velocities(self) -> np.ndarray:
        """(n, 3) float64: vx, vy (m/s) and w (rad/s) of each on-table object."""
        return self._data[: len(self.names), 3:6].copy()

    @property
    def effector(self) -> np.ndarray:
        """(2,) float64 metres: the pusher's centre."""
        return self._data[len(self.names), 1:3].copy()

    def state(self) -> SceneState:
        return SceneState(
            names=self.names, poses=self.poses(), velocities=self.velocities(),
            effector=self.effector, effector_vel=self._data[len(self.names), 3:5].copy(),
            target=self.target.copy(), fallen=list(self.fallen),
        )

    def without(self, gone: list[str]) -> Scene:
        """A new scene without the objects in `gone` (recorded as fallen), all else unchanged."""
        s = self.state()
        keep = np.array([n not in gone for n in s.names], dtype=bool)
        return Scene(SceneState(
            names=tuple(n for n, k in zip(s.names, keep, strict=True) if k),
            poses=s.poses[keep], velocities=s.velocities[keep], effector=s.effector,
            effector_vel=s.effector_vel, target=s.target, fallen=s.fallen + list(gone),
        ))

    def max_penetration(self) -> float:
        """Deepest overlap (m, >= 0) between shapes of different bodies: a diagnostic for tests."""
        depth = 0.0
        for sh in self.shapes:
            for info in self.space.shape_query(sh):
                if info.shape is not None and info.shape.body is not sh.body:
                    for p in info.contact_point_set.points:
                        depth = max(depth, -p.distance)
        return depth
