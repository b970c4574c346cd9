"""Physics sanity: pushes, friction, odd objects, tunnelling, and random-action properties."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from langtable import board, codec, objects, physics
from langtable.env import LanguageTableEnv

# Largest overlap a contact may show: two bodies closing at twice the fastest (diagonal) pusher
# speed for one substep, plus the allowed slop (7.6 mm). pymunk's default slop (0.1 m, meant for
# pixels), a missing contact or a tunnelling pusher fail it by centimetres.
MAX_STEP = codec.ACTION_MAX * math.sqrt(2)
MAX_OVERLAP = 2 * MAX_STEP / physics.SUBSTEPS + physics.COLLISION_SLOP


def make_scene(names, poses, effector) -> physics.Scene:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    eff = np.asarray(effector, dtype=np.float64)
    return physics.Scene(physics.SceneState(tuple(names), poses, np.zeros_like(poses), eff, np.zeros(2), eff))


def push(scene: physics.Scene, delta, steps: int, settle: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Move the target by `delta` per step for `steps` steps, then hold it for `settle` steps.
    Returns (object poses, effector) after every step."""
    target, out = scene.target.copy(), []
    for i in range(steps + settle):
        if i < steps:
            target = board.clip(target + np.asarray(delta, dtype=np.float64))
        assert scene.step(target) == []
        out.append((scene.poses(), scene.effector))
    return out


@pytest.mark.parametrize("name", sorted(objects.ALL_OBJECTS))
def test_footprint_centre_of_mass_is_the_body_origin(name):
    fp = physics.footprint(name)
    body = pymunk.Body()
    pieces = [pymunk.Poly(body, [tuple(v) for v in p]) for p in fp.polygons]
    for piece in pieces:
        piece.density = 1.0
    space = pymunk.Space()
    space.add(body, *pieces)
    assert np.linalg.norm(body.center_of_gravity) < 1e-12
    assert fp.mass == objects.ALL_OBJECTS[name].mass and fp.moment > 0 and fp.r_mean > 0


@pytest.mark.parametrize("name,angle", [("blue_cube", 0.0), ("red_pentagon", math.pi / 2),
                                        ("green_star", math.pi / 2), ("puck", 0.0)])
def test_centred_push_moves_the_object_along_the_push_then_it_stops(name, angle):
    # each shape turned so that it is mirror-symmetric about the push line
    scene = make_scene([name], [[0.32, 0.0, angle]], [0.25, 0.0])
    start = scene.poses()[0]
    traj = push(scene, [0.02, 0.0], 6, settle=1)
    moved = traj[-1][0][0] - start
    assert moved[0] > 0.05  # pushed along +x ...
    assert abs(moved[1]) < 1e-6 and abs(moved[2]) < 1e-6  # ... and nowhere else
    # the pusher is held still; table friction stops the object well before it drifts off
    traj = push(scene, [0.0, 0.0], 0, settle=10)
    assert np.abs(scene.velocities()).max() == 0.0
    # (the puck glides on, a little: test_puck_glides_farther_than_a_block measures how far)
    assert scene.poses()[0][0] - traj[0][0][0][0] < (0.01 if name == "puck" else 0.002)


def test_puck_glides_farther_than_a_block():
    def glide(name):
        scene = make_scene([name], [[0.3, 0.0, 0.0]], [0.24, 0.0])
        push(scene, [0.03, 0.0], 3)
        x_release = scene.poses()[0][0]
        # withdraw the pusher and let the object coast
        push(scene, [-0.05, 0.0], 2, settle=20)
        return scene.poses()[0][0] - x_release
    assert glide("puck") > 2 * glide("blue_cube")


def test_pen_rolls_across_its_axis_much_farther_than_along_it():
    # the same push (pusher 2 cm from the pen's surface, 8 cm of travel) across and along the axis
    half_len, half_w = 0.065, 0.006
    gap = 0.02 + board.EFFECTOR_RADIUS
    across = make_scene(["pen"], [[0.35, 0.0, 0.0]], [0.35, -(half_w + gap)])
    along = make_scene(["pen"], [[0.35, 0.0, 0.0]], [0.35 - (half_len + gap), 0.0])
    push(across, [0.0, 0.02], 4, settle=20)
    push(along, [0.02, 0.0], 4, settle=20)
    d_across = across.poses()[0][1] - 0.0
    d_along = along.poses()[0][0] - 0.35
    assert d_along > 0.03  # it does move when pushed along its axis ...
    assert d_across > 1.5 * d_along  # ... but keeps rolling when pushed across it
    assert abs(across.poses()[0][2]) < 1e-9  # a centred push does not turn it


def test_a_spun_pen_stops_turning_as_a_block_does():
    """The pen rolls across its axis almost freely, but turning it on the table drags it along its
    length too: its turning friction is the larger of its two coefficients (with the smaller, a
    4 rad/s spin turned it 1.2 rad over a second, against a block's 0.04)."""
    def turned(name):
        eff = np.array([0.2, 0.25])  # the pusher well away
        poses, vel = np.array([[0.35, 0.0, 0.0]]), np.array([[0.0, 0.0, 4.0]])
        scene = physics.Scene(physics.SceneState((name,), poses, vel, eff, np.zeros(2), eff))
        for _ in range(10):
            scene.step(eff)
        assert scene.velocities()[0][2] == 0.0  # stopped within the second
        return abs(scene.poses()[0][2])
    assert turned("pen") < 3 * turned("blue_cube")


def test_off_centre_push_turns_the_banana_and_a_centred_one_does_not():
    turns = {}
    for offset in (0.0, 0.03):
        scene = make_scene(["banana"], [[0.35, 0.0, 0.0]], [0.25, offset])
        push(scene, [0.02, 0.0], 6)
        turns[offset] = scene.poses()[0][2]
    assert abs(turns[0.0]) < 1e-9
    assert abs(turns[0.03]) > 0.2


@pytest.mark.parametrize("name,angle", [("pen", math.pi / 2), ("red_moon", 0.0), ("red_moon", math.pi / 2),
                                        ("red_moon", math.pi), ("green_star", 0.3), ("blue_cube", 0.7)])
@pytest.mark.parametrize("direction", [(1.0, 0.0), (1.0, 1.0)])
def test_nothing_tunnels_through_the_pusher_at_full_speed(name, angle, direction):
    # a head-on push at the centre: the object is turned with the push direction
    d = np.array(direction) / np.linalg.norm(direction)
    start = np.array([0.35, 0.0]) - 0.12 * d
    scene = make_scene([name], [[0.35, 0.0, angle + math.atan2(d[1], d[0])]], start)
    delta = np.array(direction) * codec.ACTION_MAX  # the fastest action along that direction
    traj = push(scene, delta, 4)
    for poses, eff in traj:
        assert (poses[0][:2] - eff) @ d > 0  # the object stays ahead of the pusher
        assert scene.max_penetration() <= MAX_OVERLAP
    assert (traj[-1][0][0][:2] - np.array([0.35, 0.0])) @ d > 0.05


def test_pusher_tracks_its_target_when_free():
    scene = make_scene(["blue_cube"], [[0.55, 0.25, 0.0]], [0.25, -0.2])
    delta = np.array([codec.ACTION_MAX, codec.ACTION_MAX])
    for i, (_, eff) in enumerate(push(scene, delta, 5)):
        assert np.linalg.norm(eff - (np.array([0.25, -0.2]) + (i + 1) * delta)) < 1e-3


def test_pusher_moves_a_row_of_blocks():
    names = objects.BLOCK_MODES["block4"]
    poses = [[0.30 + 0.06 * i, 0.0, 0.0] for i in range(4)]
    scene = make_scene(names, poses, [0.24, 0.0])
    push(scene, [0.03, 0.0], 7)
    assert np.all(scene.poses()[:, 0] - np.array(poses)[:, 0] > 0.02)
    assert np.linalg.norm(scene.effector - scene.target) < 0.02


AIMS = st.lists(st.tuples(st.integers(0, 10), st.floats(-1, 1), st.floats(-1, 1)), min_size=5, max_size=25)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16), odd=st.booleans(), aims=AIMS)
def test_random_pushes_keep_the_scene_sane(seed, odd, aims):
    """Drive the pusher at objects (plus noise): no NaN, no deep overlap, nothing lost."""
    env = LanguageTableEnv(task="block2absolutelocation", blocks="block8", odd_objects=odd)
    env.reset(seed=seed)
    everyone = set(env._scene.names)
    for k, nx, ny in aims:
        pos = env.positions()
        aim = list(pos.values())[k % len(pos)]
        a = np.clip(aim - env._scene.target + 0.03 * np.array([nx, ny]), -codec.ACTION_MAX, codec.ACTION_MAX)
        obs, *_, info = env.step(a)
        scene = env._scene
        data = np.concatenate([scene.poses().ravel(), scene.velocities().ravel(), scene.effector])
        assert np.all(np.isfinite(data))
        assert set(scene.names) | set(info["fallen"]) == everyone
        assert not set(scene.names) & set(info["fallen"])
        assert np.all(board.inside(scene.poses()[:, :2]))
        assert scene.max_penetration() <= MAX_OVERLAP
        assert object_overlap(scene) <= MAX_OVERLAP


def object_overlap(scene: physics.Scene) -> float:
    """Deepest overlap between two objects (pusher excluded), metres."""
    depth = 0.0
    for sh in scene.shapes:
        if sh.body is scene.pusher:
            continue
        for info in scene.space.shape_query(sh):
            other = info.shape
            if other is not None and other.body is not sh.body and other.body is not scene.pusher:
                depth = max([depth] + [-p.distance for p in info.contact_point_set.points])
    return depth
