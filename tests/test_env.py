"""The Gymnasium env: API, determinism, exact state round trip, reset rules, bad input, rendering."""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import langtable
from langtable import board, codec, objects, render, tasks
from langtable.env import LanguageTableEnv, positions

ROOT = Path(__file__).resolve().parents[1]


def actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-codec.ACTION_MAX, codec.ACTION_MAX, (n, 2))


def digest(env: LanguageTableEnv, acts: np.ndarray, seed: int) -> str:
    """sha256 over every observation (pixels, effector, target, instruction) of one rollout."""
    h = hashlib.sha256()
    obs, _ = env.reset(seed=seed)
    for a in itertools.chain([None], acts):
        if a is not None:
            obs, *_ = env.step(a)
        h.update(obs["rgb"].tobytes())
        h.update(obs["effector"].tobytes())
        h.update(obs["effector_target"].tobytes())
        h.update(obs["instruction"].encode())
    h.update(json.dumps(env.get_state(), sort_keys=True).encode())
    return h.hexdigest()


def same_obs(a: dict, b: dict) -> bool:
    return (np.array_equal(a["rgb"], b["rgb"]) and a["effector"].tobytes() == b["effector"].tobytes()
            and a["effector_target"].tobytes() == b["effector_target"].tobytes()
            and a["instruction"] == b["instruction"])


def test_make_registers_and_passes_check_env():
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block4", render_mode="rgb_array")
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs["rgb"].shape == (96, 128, 3) and obs["rgb"].dtype == np.uint8
    assert obs["effector"].dtype == np.float32 and obs["effector_target"].dtype == np.float32
    assert set(info) >= {"success", "task", "instruction", "fallen", "task_spec"}
    assert info["task"] == "block2block" and info["instruction"] == obs["instruction"]
    assert codec.ACTION_MAX <= env.action_space.high[0] < codec.ACTION_MAX + 1e-9
    # the codec's float64 actions, the edges included, lie in the space as the env takes them,
    # and so do float32 ones (float32 rounds 0.05 up)
    assert all(env.action_space.contains(codec.decode(t)) for t in ("3 -2", "10 10", "-10 -10"))
    edge = np.float32(codec.ACTION_MAX)
    assert env.action_space.contains(np.array([edge, -edge], np.float32))
    assert not env.action_space.contains(np.array([np.nextafter(edge, np.float32(1)), 0], np.float32))


def test_same_seed_same_actions_identical_in_process_and_in_a_subprocess():
    acts = actions(25)
    here = digest(LanguageTableEnv(task="all"), acts, seed=7)
    assert here == digest(LanguageTableEnv(task="all"), acts, seed=7)
    assert here != digest(LanguageTableEnv(task="all"), acts, seed=8)
    script = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_env import actions, digest
        from langtable.env import LanguageTableEnv
        print(digest(LanguageTableEnv(task="all"), actions(25), seed=7))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == here


@pytest.mark.parametrize("odd", [False, True])
def test_state_round_trip_is_exact(odd):
    env = LanguageTableEnv(task="all", blocks="block8", odd_objects=odd)
    env.reset(seed=3)
    acts = actions(60, seed=1)
    for a in acts[:30]:
        env.step(a)
    state = json.loads(json.dumps(env.get_state()))  # through JSON, as a user would store it
    twin = LanguageTableEnv(task="all", blocks="block8", odd_objects=odd)
    obs_t, _ = twin.reset(options={"state": state})
    assert twin.get_state() == state
    assert twin.task == env.task
    for a in acts[30:]:
        obs, r, term, trunc, info = env.step(a)
        obs_t, r_t, term_t, trunc_t, info_t = twin.step(a)
        assert same_obs(obs, obs_t) and (r, term, trunc, info) == (r_t, term_t, trunc_t, info_t)
    assert env.get_state() == twin.get_state()


def test_a_state_saved_mid_push_restores_exactly():
    """Restored at every step of oracle episodes, pushes included (contacts active at the
    boundary): the next step is bit-identical. Chipmunk's bias velocities left over from the
    last substep broke this before session 35 (41 of 268 steps)."""
    from langtable.oracle import Oracle

    diverged = steps = 0
    for family, seed in (("block2block", 0), ("separate", 3)):
        env = LanguageTableEnv(task=family, blocks="block8")
        env.reset(seed=seed)
        oracle, done = Oracle(), False
        while not done and steps < 120:
            state = json.loads(json.dumps(env.get_state()))
            a = codec.from_bins(oracle.act(state))
            twin = LanguageTableEnv(task=family, blocks="block8")
            twin.reset(options={"state": state})
            obs, *_, term, trunc, _ = env.step(a)
            obs_t, *_ = twin.step(a)
            diverged += env.get_state() != twin.get_state() or not same_obs(obs, obs_t)
            steps += 1
            done = term or trunc
    assert steps > 30 and diverged == 0


def test_fallen_objects_are_removed_reported_and_round_trip():
    env = LanguageTableEnv(task="block2absolutelocation", blocks="block4")
    env.reset(seed=0)
    state = env.get_state()
    gone = state["objects"][0]["name"]
    state["objects"][0].update(x=board.X_MAX - 0.01, y=0.0, vx=1.0, vy=0.0)  # sliding off the edge
    env.reset(options={"state": state})
    obs, _, _, _, info = env.step(np.zeros(2))
    assert info["fallen"] == [gone] and gone not in env.positions()
    assert env.get_state()["fallen"] == [gone]
    assert len(env.positions()) == 3
    # a fallen object is not drawn: the image equals one rendered without it
    r = render.Renderer()
    s = env._scene
    assert np.array_equal(obs["rgb"], r.draw(s.names, s.poses(), s.effector))
    twin = LanguageTableEnv(task="block2absolutelocation", blocks="block4")
    twin.reset(options={"state": env.get_state()})
    for a in actions(10):
        assert same_obs(env.step(a)[0], twin.step(a)[0])


def test_named_object_falling_off_means_failure():
    env = LanguageTableEnv(task="block2absolutelocation", blocks="block4")
    env.reset(seed=1)
    state = env.get_state()
    for o in state["objects"]:
        if o["name"] == env.task.block:
            o.update(x=board.X_MIN + 0.005, vx=-1.0)
    env.reset(options={"state": state})
    _, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert env.task.block in info["fallen"] and not info["success"] and reward == 0.0
    assert terminated and not truncated  # a lost task ends the episode, as a failure


@pytest.mark.parametrize("which, ends", [("target", True), ("other", False)])
def test_the_reference_object_falling_off_ends_the_episode_and_another_does_not(which, ends):
    """block2block's goal is the target block: without it the task cannot succeed. Another object
    falling changes nothing. On the last step, a lost task terminates rather than truncates."""
    env = LanguageTableEnv(task="block2block", blocks="block4", max_steps=1)
    env.reset(seed=1)
    state = env.get_state()
    name = env.task.target if which == "target" else next(
        o["name"] for o in state["objects"] if o["name"] not in (env.task.block, env.task.target))
    for o in state["objects"]:
        if o["name"] == name:
            o.update(x=board.X_MIN + 0.005, vx=-1.0)
    env.reset(options={"state": state})
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert info["fallen"] == [name] and not info["success"]
    assert (terminated, truncated) == ((True, False) if ends else (False, True))


def test_reset_follows_language_table_placement():
    env = LanguageTableEnv(task="all", blocks="block8", odd_objects=True)
    lo, hi = board.BOUNDS[0] + board.RESET_INSET, board.BOUNDS[1] - board.RESET_INSET
    for seed in range(10):
        env.reset(seed=seed)
        s = env.get_state()
        eff = np.array(s["effector"])
        assert np.all((eff >= lo) & (eff <= hi)) and s["effector_target"] == s["effector"]
        xy = positions(s)
        assert list(xy) == list(objects.BLOCK_MODES["block8"]) + list(objects.ODD_OBJECTS)
        for (a, p), (b, q) in itertools.combinations(xy.items(), 2):
            ra, rb = objects.ALL_OBJECTS[a].radius, objects.ALL_OBJECTS[b].radius
            assert np.linalg.norm(p - q) >= max(board.MIN_BLOCK_SPACING, ra + rb)
        for p in xy.values():
            assert np.all((p >= lo) & (p <= hi))
            assert np.linalg.norm(p - eff) >= board.MIN_EFFECTOR_CLEARANCE
        assert env._scene.max_penetration() == 0.0
        assert not tasks.is_success(env.task, xy)


def test_odd_objects_are_usually_the_named_object():
    env = LanguageTableEnv(task="block2relativelocation", blocks="block4", odd_objects=True)
    named = [objects.ALL_OBJECTS[env.reset(seed=s)[1]["task_spec"]["block"]].odd for s in range(20)]
    assert 0.5 < np.mean(named) < 1.0
    plain = LanguageTableEnv(task="block2relativelocation", blocks="block4")
    plain.reset(seed=0)
    assert not any(objects.ALL_OBJECTS[n].odd for n in plain.positions())


@pytest.mark.parametrize("task", ["block2block", "separate", "all"])
def test_a_family_that_needs_two_objects_is_refused_with_one_block(task):
    with pytest.raises(ValueError, match="block1.*need two objects"):
        LanguageTableEnv(task=task, blocks="block1")


def test_one_block_poses_the_location_families_and_odd_objects_give_a_second():
    for task in ("block2absolutelocation", "block2relativelocation"):
        LanguageTableEnv(task=task, blocks="block1").reset(seed=0)
    env = LanguageTableEnv(task="block2block", blocks="block1", odd_objects=True)
    env.reset(seed=0)
    assert env.task.target is not None


def test_actions_are_added_to_the_target_clipped_and_float64_exact():
    env = LanguageTableEnv(task="separate")
    env.reset(seed=0)
    state = env.get_state()
    state["effector"] = state["effector_target"] = [0.3, 0.0]
    env.reset(options={"state": state})
    a = codec.decode("3 -7")
    _, _, _, _, _ = env.step(a)
    assert env.get_state()["effector_target"] == [0.3 + a[0], 0.0 + a[1]]  # float64, no cast
    env.step([1.0, -1.0])  # out of range: clipped per axis to +-ACTION_MAX
    t = env.get_state()["effector_target"]
    assert t == [0.3 + a[0] + codec.ACTION_MAX, a[1] - codec.ACTION_MAX]
    for _ in range(20):
        env.step([codec.ACTION_MAX, codec.ACTION_MAX])  # run into the corner: clipped to the board
    assert env.get_state()["effector_target"] == [board.X_MAX, board.Y_MAX]


@pytest.mark.parametrize("bad,match", [
    ([np.nan, 0.0], "NaN or inf"), ([0.0, np.inf], "NaN or inf"), ([0.0, 0.0, 0.0], "shape"),
    ([[0.0, 0.0]], "shape"), (0.01, "shape"), (["a", "b"], "numeric"),
    ("3 2", "is text.*codec.decode"), (codec.parse("3 2"), "integers.*bins"),
    ([3, -2], "integers.*bins"), (codec.parse("3 2").tolist(), "integers.*bins"),  # a list moved 5 cm
])
def test_bad_actions_raise_value_error_naming_the_problem(bad, match):
    env = LanguageTableEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(bad)


@pytest.mark.parametrize("kwargs,match", [
    ({"task": "stack"}, "task"), ({"blocks": "block3"}, "block mode"), ({"obs_size": (200, 320)}, "obs_size"),
    ({"instruction_split": "val"}, "instruction_split"), ({"render_mode": "human"}, "render_mode"),
    ({"obs_size": 96}, "obs_size must be \\(H, W\\) integer"), ({"obs_size": (96.9, 128.9)}, "integer pixels"),
    ({"max_steps": 2.9}, "max_steps must be an integer"), ({"max_steps": "abc"}, "max_steps"),
    ({"odd_objects": "false"}, "odd_objects must be True or False"),  # truthy: odd objects, unasked
])
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LanguageTableEnv(**kwargs)


def test_numpy_settings_are_taken_and_stored_as_json_types():
    """A sweep's numpy values are settings like any other, and the state stays JSON."""
    import json
    from dataclasses import asdict

    env = LanguageTableEnv(max_steps=np.int64(50), odd_objects=np.bool_(False), obs_size=np.array([96, 128]))
    env.reset(seed=0)
    s = env.get_state()
    json.dumps(s), json.dumps(asdict(env.config))
    assert env.config.max_steps == 50 and env.config.obs_size == (96, 128) and env.config.odd_objects is False
    env.reset(options={"state": {**s, "effector": np.asarray(s["effector"]), "fallen": tuple(s["fallen"])}})


def test_bad_state_raises():
    env = LanguageTableEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0])
    env.reset(seed=0)
    s = env.get_state()
    with pytest.raises(ValueError, match="version"):
        env.reset(options={"state": {**s, "version": 99}})
    with pytest.raises(ValueError, match="unknown object"):
        env.reset(options={"state": {**s, "objects": [{**s["objects"][0], "name": "teapot"}]}})
    with pytest.raises(ValueError, match="non-finite"):
        env.reset(options={"state": {**s, "effector": [float("nan"), 0.0]}})
    with pytest.raises(ValueError, match="effector_target at \\[5.0, 5.0\\] m, off the board"):
        env.reset(options={"state": {**s, "effector_target": [5.0, 5.0]}})
    with pytest.raises(ValueError, match="object .* off the board"):
        env.reset(options={"state": {**s, "objects": [{**s["objects"][0], "x": -1.0}]}})
    with pytest.raises(ValueError, match="step must be an integer >= 0"):
        env.reset(options={"state": {**s, "step": -3}})
    with pytest.raises(ValueError, match="unknown reset option.*'stat'"):
        env.reset(options={"stat": s})  # a typo must not silently give a random scene
    with pytest.raises(ValueError, match="reset options must be a dict"):
        env.reset(options=["state"])
    on_table = [o["name"] for o in s["objects"]]
    absent = next(n for n in objects.ALL_OBJECTS if n not in on_table)
    for name in ("nosuch", absent):  # a task about an object the scene does not hold
        with pytest.raises(ValueError, match=f"task names '{name}' as its block, which is neither on the table"):
            env.reset(options={"state": {**s, "task": {**s["task"], "block": name}}})
    with pytest.raises(ValueError, match="as fallen: a fallen object must be a known one"):
        env.reset(options={"state": {**s, "fallen": [on_table[0]]}})
    # states get_state never writes (each restored without a word before)
    o0 = s["objects"][0]
    for bad, message in [({"version": True}, "version"),
                          ({"objects": {"a": 1}}, "list of objects"),
                          ({"objects": [{**o0, "x": "0.3"}]}, "must be numbers"),
                          ({"fallen": None}, "list of object names"),
                          ({"effector": None}, "effector must be two numbers"),
                          ({"task": {**s["task"], "block": None}}, "no block to move"),
                          ({"task": {**s["task"], "instruction": 42}}, "not one the env can observe"),
                          ({"task": {**s["task"], "instruction": "x" * 600}}, "not one the env can observe")]:
        with pytest.raises(ValueError, match=message):
            env.reset(options={"state": {**s, **bad}})
    one = LanguageTableEnv(task="separate" if s["task"]["family"] != "separate" else "block2block")
    with pytest.raises(ValueError, match="but this env runs"):
        one.reset(options={"state": s})
    env.reset(options={"state": s})  # the state itself restores
    block = s["task"]["block"]  # and so does one whose named block has fallen (an episode that failed)
    gone = {**s, "objects": [o for o in s["objects"] if o["name"] != block], "fallen": [block]}
    env.reset(options={"state": gone})
    assert env.get_state()["fallen"] == [block]


def test_rendering_colours_sizes_and_render_frame():
    env = LanguageTableEnv(task="block2block", blocks="block4", obs_size=(180, 320), render_mode="rgb_array")
    obs, _ = env.reset(seed=2)
    img = obs["rgb"]
    assert img.shape == (180, 320, 3)
    r = env._renderer
    for name, xy in env.positions().items():
        if name.endswith("moon"):  # the moon's centre of mass lies in its hollow
            continue
        row, col = np.rint(r.to_pixels(xy)).astype(int)
        assert tuple(img[row, col]) == objects.ALL_OBJECTS[name].rgb
    corner = np.rint(r.to_pixels(board.BOUNDS[0] + 0.005)).astype(int)
    assert tuple(img[corner[0], corner[1]]) == render.TABLE_RGB
    assert abs(r.scale * board.SIZE[0] - 180) < 1e-9  # uniform scale: the board fills the height
    frame = env.render()
    assert frame.shape[1] == 4 * 320 and frame.shape[0] > 4 * 180 and frame.dtype == np.uint8
    assert not np.array_equal(frame[4 * 180:], np.full_like(frame[4 * 180:], frame[-1, -1]))  # text


def test_each_object_is_drawn_where_its_physics_polygons_are():
    """The drawn outline of every object, odd ones included, at random angles, covers the
    pixels of its pymunk polygons in world coordinates and no more than their antialiased edge
    (a rotation drawn the wrong way round, or a shape drawn off its body, fails)."""
    import cv2

    env = LanguageTableEnv(task="block2block", blocks="block8", odd_objects=True, obs_size=(180, 320))
    env.reset(seed=4)
    scene, r = env._scene, render.Renderer(render.MAX_SIZE)  # large: edge pixels weigh little
    h, w = render.MAX_SIZE
    away = np.array([board.X_MAX + 1.0, 0.0])  # the pusher off the picture
    rng = np.random.default_rng(0)
    for body, name in zip(scene.bodies, scene.names, strict=True):
        body.angle = float(rng.uniform(-np.pi, np.pi))
        body.position = tuple(board.CENTER)
        one = [sh for sh in scene.shapes if sh.body is body]
        want = np.zeros((h, w), np.uint8)
        for sh in one:
            world = np.array([body.local_to_world(v) for v in sh.get_vertices()])
            cv2.fillPoly(want, [np.rint(r.to_pixels(world)[:, ::-1]).astype(np.int32)], 1)
        pose = np.array([[*board.CENTER, body.angle]])
        got = (r.draw((name,), pose, away) != r.draw((), np.zeros((0, 3)), away)).any(-1)
        near = cv2.dilate(want, np.ones((3, 3), np.uint8)).astype(bool)  # antialiased edges: 1 pixel
        want = want.astype(bool)
        missed, extra = (want & ~got).sum() / want.sum(), (got & ~near).sum() / got.sum()
        assert missed < 0.03 and extra < 0.03, (name, body.angle, missed, extra)
    env.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_runs_and_matches_single_envs(mode):
    # gymnasium 1.x reads Text observations from shared memory only once (blank instructions),
    # so async vector envs need shared_memory=False; spawn, not fork, because other tests have
    # started JAX's threads in this process by now (a forked child may deadlock on their locks)
    kwargs = {"shared_memory": False, "context": "spawn"} if mode == "async" else {}
    venv = gym.make_vec(langtable.ENV_ID, num_envs=2, vectorization_mode=mode, vector_kwargs=kwargs,
                        task="block2absolutelocation", blocks="block4")
    single = [LanguageTableEnv(task="block2absolutelocation", blocks="block4") for _ in range(2)]
    obs, info = venv.reset(seed=[5, 6])
    ref = [e.reset(seed=s)[0] for e, s in zip(single, [5, 6], strict=True)]
    acts = actions(3)
    for a in acts:
        obs, *_ = venv.step(np.stack([a, -a]))
        ref = [single[0].step(a)[0], single[1].step(-a)[0]]
    venv.close()
    for i in range(2):
        assert np.array_equal(obs["rgb"][i], ref[i]["rgb"])
        assert obs["instruction"][i] == ref[i]["instruction"]


@pytest.mark.parametrize("split", ["train", "test"])
def test_nchoosek_scenes_come_from_their_split(split):
    env = LanguageTableEnv(task="block2absolutelocation", blocks="nchoosek", block_split=split)
    for seed in range(3):
        env.reset(seed=seed)
        names = tuple(sorted(env.positions()))
        assert objects.NCHOOSEK_RANGE[0] <= len(names) <= objects.NCHOOSEK_RANGE[1]
        assert objects.nchoosek_split(names) == split


def test_an_env_left_open_exits_without_a_pymunk_traceback():
    """pymunk frees a space from a cffi callback; one alive at the interpreter's teardown (an
    env never closed, in a script that imported JAX) printed a traceback. physics frees the
    live scenes at exit instead."""
    script = textwrap.dedent("""
        import jax  # noqa: F401  (the teardown order that showed it)
        from langtable.env import LanguageTableEnv
        env = LanguageTableEnv()
        env.reset(seed=0)
        env.step([0.01, 0.0])
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert "Exception ignored" not in r.stderr, r.stderr
