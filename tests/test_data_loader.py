"""CotrainLoader on a synthetic dataset: well-formed examples per task, determinism, resume."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_data_store import make_dataset, synthetic_episode

from data import prompts, store
from data.loader import CotrainLoader, is_val, shift_frames
from langtable import codec
from langtable.objects import ALL_OBJECTS
from langtable.oracle import Oracle
from langtable.tasks import Task, goal_point
from model.vla import preset

ALL = {t: 1.0 for t in prompts.TASKS}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_dataset(root, episodes=80, shard_size=10)
    return root


def _episodes(n: int = 80) -> dict[str, store.Episode]:
    return {f"push task {i}": synthetic_episode(i) for i in range(n)}


def _instr(prompt: str) -> str:
    for head in ("what action should the robot take to ", "did the robot ", "take the block to "):
        if head in prompt:
            return prompt.split(head)[1].rsplit("? A:", 1)[0]
    raise AssertionError(prompt)


def _find(frame: np.ndarray, ep: store.Episode) -> int:
    hits = [t for t in range(ep.length + 1) if np.array_equal(ep.frames[t], frame)]
    assert len(hits) == 1
    return hits[0]


def test_examples_are_well_formed_and_true(ds):
    eps = _episodes()
    by_frame0 = {ep.frames[0].tobytes(): ep for ep in eps.values()}
    loader = CotrainLoader(ds, ALL, batch_size=64, seed=1, pool_shards=2, prefetch=False)
    seen = set()
    for _ in range(10):
        b = next(loader)
        assert b["frames"].shape == (64, 2, 24, 32, 3) and b["frames"].dtype == np.uint8
        assert len(b["prompt"]) == len(b["target"]) == len(b["task"]) == 64
        for f, p, y, task in zip(b["frames"], b["prompt"], b["target"], b["task"], strict=True):
            seen.add(task)
            if task == "action":
                ep = eps[_instr(p)]
                assert p == prompts.action_prompt(ep.instruction)
                t = _find(f[1], ep)
                assert _find(f[0], ep) == max(t - 1, 0)
                np.testing.assert_array_equal(codec.parse(y), ep.action[t])
                assert ep.success
            elif task == "instruction":
                ep = eps[y]
                assert p == prompts.instruction_prompt() and ep.success
                assert np.array_equal(f[0], ep.frames[0]) and np.array_equal(f[1], ep.frames[-1])
            elif task == "position":
                ep = next(e for e in eps.values() if any(np.array_equal(f[1], x) for x in e.frames))
                t = _find(f[1], ep)
                assert p == prompts.position_prompt() and y == prompts.position_answer(ep.effector[t])
                r, c = (int(v) for v in y.split(" "))
                assert 0 <= r < prompts.POS_GRID and 0 <= c < prompts.POS_GRID
            elif task == "timesteps":
                ep = next(e for e in eps.values() if any(np.array_equal(f[0], x) for x in e.frames))
                gap = _find(f[1], ep) - _find(f[0], ep)
                assert p == prompts.timesteps_prompt() and y == str(gap)
                assert 1 <= gap <= prompts.MAX_TIMESTEPS
            elif task == "goal":  # an action example's frames, asked where the named block goes
                ep = eps[_instr(p)]
                t = _find(f[1], ep)
                assert p == prompts.goal_prompt(ep.instruction) and _find(f[0], ep) == max(t - 1, 0)
                xy = ep.poses[t, :, :2].astype(np.float64)
                on = {n: q for n, q in zip(ep.names, xy, strict=True) if not np.isnan(q[0])}
                want = goal_point(Task.from_dict(ep.task), on)
                assert y == prompts.position_answer(want) and ep.success
            elif task == "counterfactual":  # an action example's frames, another instruction
                ep = next(e for e in eps.values() if any(np.array_equal(f[1], x) for x in e.frames))
                t = _find(f[1], ep)
                assert _find(f[0], ep) == max(t - 1, 0) and ep.success
                assert p == prompts.action_prompt(_instr(p)) and codec.parse(y).shape == (2,)
            elif task in ("locate", "relative"):
                ep = next(e for e in eps.values() if any(np.array_equal(f[1], x) for x in e.frames))
                t = _find(f[1], ep)
                assert _find(f[0], ep) == max(t - 1, 0)
                phrase = p.removeprefix("Q: where is the ").removesuffix("? A:").removesuffix(" from the arm")
                named = [k for k, n in enumerate(ep.names) if ALL_OBJECTS[n].phrase == phrase]
                assert len(named) == 1 and not np.isnan(ep.poses[t, named[0], 0])  # on-table only
                xy = ep.poses[t, named[0], :2].astype(np.float64)
                if task == "locate":
                    assert p == prompts.locate_prompt(phrase) and y == prompts.position_answer(xy)
                else:
                    assert p == prompts.relative_prompt(phrase)
                    assert y == prompts.relative_answer(xy, ep.effector[t])
            else:
                ep = eps[_instr(p)]
                assert p == prompts.success_prompt(ep.instruction)
                assert by_frame0[f[0].tobytes()] is ep
                t = _find(f[1], ep)
                assert t >= 1 and y == (prompts.YES if ep.success_flags[t] else prompts.NO)
            assert not is_val(ep.index)
    assert seen == set(prompts.TASKS)
    loader.close()


def test_success_task_is_balanced(ds):
    loader = CotrainLoader(ds, {"success": 1.0}, batch_size=256, seed=0, prefetch=False)
    ys = [y for _ in range(4) for y in next(loader)["target"]]
    assert set(ys) == {prompts.YES, prompts.NO}
    assert 0.4 < ys.count(prompts.YES) / len(ys) < 0.6


def test_action_chunks_pad_with_zeros_at_the_episode_end(ds):
    eps = _episodes()
    loader = CotrainLoader(ds, {"action": 1.0}, batch_size=128, seed=0, chunk=4, prefetch=False)
    padded = 0
    b = next(loader)
    for f, p, y in zip(b["frames"], b["prompt"], b["target"], strict=True):
        ep = eps[_instr(p)]
        t = _find(f[1], ep)
        chunk = codec.parse(y, k=4)
        want = np.zeros((4, 2), np.int64)
        want[:min(4, ep.length - t)] = ep.action[t:t + 4]
        np.testing.assert_array_equal(chunk, want)
        padded += t + 4 > ep.length
    assert padded > 0


def test_effector_in_prompt(ds):
    loader = CotrainLoader(ds, {"action": 1.0}, batch_size=16, seed=0, effector_in_prompt=True, prefetch=False)
    assert all(p.startswith("Q: the arm is at ") for p in next(loader)["prompt"])


def test_history_off_shows_the_current_frame_twice(ds):
    eps = _episodes()
    weights = {"action": 1.0, "position": 1.0, "locate": 1.0, "relative": 1.0, "timesteps": 1.0}
    loader = CotrainLoader(ds, weights, batch_size=64, seed=3, history=False, prefetch=False)
    moved = 0
    for _ in range(4):
        b = next(loader)
        for f, p, y, task in zip(b["frames"], b["prompt"], b["target"], b["task"], strict=True):
            if task == "timesteps":  # a two-instant task keeps its frame pair
                moved += not np.array_equal(f[0], f[1])
                continue
            np.testing.assert_array_equal(f[0], f[1])
            if task == "action":  # the label is still the one of the frame shown
                ep = eps[_instr(p)]
                np.testing.assert_array_equal(codec.parse(y), ep.action[_find(f[1], ep)])
    assert moved > 0
    assert loader.state()["config"]["history"] is False


def test_deterministic_given_seed_and_prefetch_invariant(ds):
    def take(seed, prefetch, n=12):
        loader = CotrainLoader(ds, ALL, batch_size=32, seed=seed, pool_shards=2, prefetch=prefetch)
        out = [next(loader) for _ in range(n)]
        loader.close()
        return out

    a, b, c = take(0, True), take(0, False), take(1, True)
    for x, y in zip(a, b, strict=True):
        assert x["prompt"] == y["prompt"] and x["target"] == y["target"]
        np.testing.assert_array_equal(x["frames"], y["frames"])
    assert [x["target"] for x in a] != [x["target"] for x in c]


def test_resume_continues_the_same_stream(ds):
    # pools of 2 shards (~170 frames x reuse 0.5 = ~85 examples per group, ~340 per epoch) and
    # batches of 32: group and epoch boundaries are crossed, many batches span two groups.
    kw = {"weights": ALL, "batch_size": 32, "seed": 3, "pool_shards": 2, "reuse": 0.5}
    ref = CotrainLoader(ds, **kw)
    stream = [next(ref) for _ in range(40)]
    assert ref.state()["epoch"] >= 1
    ref.close()
    for cut in (0, 5, 17):
        first = CotrainLoader(ds, **kw)
        for _ in range(cut):
            next(first)
        state = json.loads(json.dumps(first.state()))
        first.close()
        resumed = CotrainLoader(ds, **kw).restore(state)
        for want in stream[cut:cut + 8]:
            got = next(resumed)
            assert got["prompt"] == want["prompt"] and got["target"] == want["target"]
            np.testing.assert_array_equal(got["frames"], want["frames"])
        resumed.close()
    other = CotrainLoader(ds, **{**kw, "batch_size": 16})
    with pytest.raises(ValueError, match="batch_size"):
        other.restore(state)
    # a malformed state (an edited or truncated checkpoint meta) is named, not a KeyError or TypeError
    fresh = CotrainLoader(ds, **kw)
    for bad, why in (([], "expected a JSON object"), ({"version": state["version"]}, "config=None"),
                     ({**state, "epoch": None}, "epoch=None"), ({**state, "pos": -1}, "pos=-1"),
                     ({**state, "started": "yes"}, "started='yes'")):
        with pytest.raises(ValueError, match=f"loader state is malformed: .*{why}"):
            fresh.restore(bad)
    fresh.close()


def test_val_split_is_disjoint_and_hash_based(ds):
    loader = CotrainLoader(ds, {"instruction": 1.0}, batch_size=64, seed=0, split="val", prefetch=False)
    instrs = {y for _ in range(3) for y in next(loader)["target"]}
    idx = {int(s.rsplit(" ", 1)[1]) for s in instrs}
    assert idx and all(is_val(i) for i in idx)
    assert 0.02 < np.mean([is_val(i) for i in range(20000)]) < 0.08


def test_bad_arguments(ds):
    with pytest.raises(ValueError, match="unknown tasks"):
        CotrainLoader(ds, {"actions": 1.0}, 8, seed=0)
    with pytest.raises(ValueError, match="split"):
        CotrainLoader(ds, ALL, 8, seed=0, split="test")
    with pytest.raises(ValueError, match="not all zero"):
        CotrainLoader(ds, {"action": 0.0}, 8, seed=0)
    with pytest.raises(ValueError, match="counterfactual task needs chunk=1"):
        CotrainLoader(ds, {"action": 0.5, "counterfactual": 0.5}, 8, seed=0, chunk=2)


def test_counterfactual_is_the_oracles_action_for_a_task_posed_on_the_frame(ds):
    """Each counterfactual example carries (scenes=True) the task posed on its frame: a task of
    the episode's family, whose instruction is the prompt's, on the frame's stored layout, and
    the answer is what the oracle does for it there, through the oracle's env-state interface."""
    eps = _episodes()
    loader = CotrainLoader(ds, {"action": 0.5, "counterfactual": 0.5}, batch_size=64, seed=2,
                           pool_shards=2, prefetch=False, scenes=True)
    oracle, n, posed = Oracle(), 0, 0
    for _ in range(3):
        b = next(loader)
        for f, p, y, task, sc in zip(b["frames"], b["prompt"], b["target"], b["task"], b["scene"], strict=True):
            if task != "counterfactual":
                continue
            ep = next(e for e in eps.values() if any(np.array_equal(f[1], x) for x in e.frames))
            t = _find(f[1], ep)
            on = {m: q for m, q in zip(ep.names, ep.poses[t, :, :2].astype(np.float64), strict=True)
                  if not np.isnan(q[0])}
            assert sc.task.family == ep.family and p == prompts.action_prompt(sc.task.instruction)
            posed += sc.task.instruction != ep.instruction  # the episode's own when none can be posed
            assert sorted(sc.positions) == sorted(on) and all(np.array_equal(sc.positions[m], on[m]) for m in on)
            state = {"task": sc.task.to_dict(), "effector": ep.effector[t].tolist(),
                     "effector_target": ep.effector_target[t].tolist(),
                     "objects": [{"name": m, "x": float(q[0]), "y": float(q[1])} for m, q in on.items()]}
            assert y == codec.format_bins(oracle.label(state))
            n += 1
    assert n > 50 and posed > n / 3  # "separate" has no task on most synthetic layouts
    loader.close()


def test_shift_frames_moves_content_and_replicates_the_edge():
    x = np.arange(2 * 4 * 5 * 3, dtype=np.uint8).reshape(2, 4, 5, 3)
    np.testing.assert_array_equal(shift_frames(x, 0, 0), x)
    y = shift_frames(x, 1, -2)  # down one row, left two columns
    np.testing.assert_array_equal(y[:, 1:, :3], x[:, :3, 2:])
    np.testing.assert_array_equal(y[:, 0], y[:, 1])  # the uncovered top row repeats the edge
    np.testing.assert_array_equal(y[:, :, 3], y[:, :, 2])
    np.testing.assert_array_equal(y[:, :, 4], y[:, :, 2])
    rows, cols = np.arange(4), np.arange(5)
    for dy in range(-3, 4):
        for dx in range(-4, 5):  # against the definition: out[r, c] = x[clip(r - dy), clip(c - dx)]
            want = x[:, np.clip(rows - dy, 0, 3)[:, None], np.clip(cols - dx, 0, 4)[None, :]]
            np.testing.assert_array_equal(shift_frames(x, dy, dx), want)


def test_shift_moves_only_action_frames_and_keeps_the_stream(ds):
    kw = {"weights": ALL, "batch_size": 32, "seed": 4, "pool_shards": 2, "reuse": 0.5}
    plain, shifted = CotrainLoader(ds, **kw), CotrainLoader(ds, **kw, shift=2)
    moved = actions = 0
    extreme = False
    for _ in range(12):  # several groups
        a, b = next(plain), next(shifted)
        assert a["prompt"] == b["prompt"] and a["target"] == b["target"] and a["task"] == b["task"]
        for fa, fb, task in zip(a["frames"], b["frames"], a["task"], strict=True):
            if task != "action":
                np.testing.assert_array_equal(fa, fb)
                continue
            actions += 1
            hits = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
                    if np.array_equal(shift_frames(fa, dy, dx), fb)]
            assert hits, "an action example's frames are not a shift of at most 2 pixels"
            moved += (0, 0) not in hits
            extreme |= any(2 in (abs(dy), abs(dx)) for dy, dx in hits)
    assert actions > 30 and moved > 0.8 * actions, (moved, actions)  # 1 in 25 draws no offset
    assert extreme  # offsets reach the bound
    assert "shift" not in plain.state()["config"]  # states saved before the option still restore
    with pytest.raises(ValueError, match=r"differs in \['shift'\]"):
        CotrainLoader(ds, **kw, shift=2).restore(plain.state())
    state = json.loads(json.dumps(shifted.state()))
    want = [next(shifted) for _ in range(3)]
    resumed = CotrainLoader(ds, **kw, shift=2).restore(state)
    for w in want:
        np.testing.assert_array_equal(next(resumed)["frames"], w["frames"])
    with pytest.raises(ValueError, match="shift"):
        CotrainLoader(ds, **kw).restore(state)
    for loader in (plain, shifted, resumed):
        loader.close()
    for bad in (-1, 7, 1.5, True):  # the synthetic frames are 24 x 32: at most 6 pixels
        with pytest.raises(ValueError, match="shift="):
            CotrainLoader(ds, **kw, shift=bad)
    for option in ({"plan": "absolute"}, {"effector_in_prompt": True}):
        with pytest.raises(ValueError, match="absolute grid cells"):
            CotrainLoader(ds, **kw, shift=1, **option)


def test_action_text_table_is_codec_format_bins():
    from data.loader import action_text

    rng = np.random.default_rng(0)
    for k in (1, 2, 5):
        for _ in range(50):
            bins = rng.integers(-10, 11, (k, 2))
            assert action_text(bins) == codec.format_bins(bins)


def test_several_directories_stream_as_one(ds, tmp_path):
    other = tmp_path / "other"
    make_dataset(other, episodes=30, shard_size=10, seed=5)
    kw = {"batch_size": 64, "seed": 0, "pool_shards": 3, "reuse": 0.5, "prefetch": False}
    loader = CotrainLoader([ds, other], {"instruction": 1.0}, **kw)  # ~470 examples per epoch
    assert len(loader.shards) == 8 + 3
    seen = {y.endswith(" s5") for _ in range(12) for y in next(loader)["target"]}
    assert seen == {True, False}
    state = json.loads(json.dumps(loader.state()))
    want = next(loader)["target"]
    again = CotrainLoader([ds, other], {"instruction": 1.0}, **kw)
    assert next(again.restore(state))["target"] == want


def test_relative_answer_is_the_clipped_offset_in_units():
    arm = np.array([0.30, 0.0])
    assert prompts.relative_answer(arm + [0.06, -0.031], arm) == "2 -1"
    assert prompts.relative_answer(arm + [1.0, -1.0], arm) == "10 -10"  # clipped to the action range
    assert prompts.relative_answer(arm, arm) == "0 0"


@pytest.mark.parametrize("plan", ["relative", "absolute"])
def test_plan_targets_name_the_block_and_the_goal_before_the_action(ds, plan):
    eps = _episodes()
    loader = CotrainLoader(ds, {"action": 1.0}, batch_size=64, seed=2, history=False, plan=plan, prefetch=False)
    b = next(loader)
    families = set()
    for f, p, y in zip(b["frames"], b["prompt"], b["target"], strict=True):
        ep = eps[_instr(p)]
        t = _find(f[1], ep)
        task = Task.from_dict(ep.task)
        families.add(task.family)
        xy = ep.poses[t, :, :2].astype(np.float64)
        block = xy[ep.names.index(task.block)]
        goal = goal_point(task, dict(zip(ep.names, xy, strict=True)))  # block2block: the target now
        assert y.startswith(prompts.plan_answer(block, goal, ep.effector[t].astype(np.float64), plan) + " ")
        np.testing.assert_array_equal(codec.parse(prompts.action_part(y, plan)), ep.action[t])
    assert families == {"block2block", "separate"}
    assert loader.state()["config"]["plan"] == plan
    assert "plan" not in CotrainLoader(ds, {"action": 1.0}, batch_size=8, seed=2, prefetch=False).state()["config"]


def test_action_part_drops_the_plan_and_names_a_short_answer():
    assert prompts.action_part("1 -2 3 4 5 -6", "relative") == "5 -6"
    assert prompts.action_part("5 -6", "") == "5 -6"
    with pytest.raises(ValueError, match="fewer than the 4 plan integers"):
        prompts.action_part("1 2", "absolute")
    with pytest.raises(ValueError, match="malformed action"):  # a double space still fails to parse
        codec.parse(prompts.action_part("1 2 3 4 5  6", "relative"))
    with pytest.raises(ValueError, match="unknown plan 'polar'"):
        prompts.plan_answer(np.zeros(2), np.zeros(2), np.zeros(2), "polar")
    with pytest.raises(ValueError, match="unknown plan 'yes'"):
        preset("tiny", plan="yes")


def _named(ep: store.Episode) -> store.Episode:
    """An episode whose instruction names its block and the reference object (the cells option)."""
    return dataclasses.replace(ep, instruction=f"push the red moon to the blue cube {ep.index}")


def test_cells_write_the_arm_and_the_named_objects_cells(tmp_path):
    from data.loader import noisy_cells

    make_dataset(tmp_path, episodes=40, shard_size=10, edit=_named)
    kw = {"weights": {"action": 1.0, "locate": 1.0}, "batch_size": 64, "seed": 2, "pool_shards": 2, "prefetch": False}
    loader = CotrainLoader(tmp_path, **kw, cells=True)
    eps = {ep.index: ep for ep in (_named(synthetic_episode(i)) for i in range(40))}
    exact = seen = 0
    for _ in range(4):
        b = next(loader)
        for frames, p, task in zip(b["frames"], b["prompt"], b["task"], strict=True):
            if task != "action":
                assert "arm at" not in p
                continue
            ep = eps[int(_instr(p).rsplit(" ", 1)[1])]
            t = _find(frames[1], ep)
            head = p.split(". what action")[0]
            want = (f"Q: arm at {prompts.position_answer(ep.effector[t].astype(np.float64))}, "
                    f"block at {prompts.position_answer(ep.poses[t, 0, :2].astype(np.float64))}, "
                    f"other at {prompts.position_answer(ep.poses[t, 1, :2].astype(np.float64))}")
            seen += 1
            exact += head == want
            arm = want.split(", block")[0]
            assert head.startswith(arm + ", block at ") and ", other at " in head  # the arm's cell is never noisy
    # noise moves some cells (CELL_JITTER per coordinate, CELL_SWAP per object), most stay
    assert 0.2 < exact / seen < 0.6, (exact, seen)
    state = json.loads(json.dumps(loader.state()))
    want = [next(loader)["prompt"] for _ in range(2)]
    resumed = CotrainLoader(tmp_path, **kw, cells=True).restore(state)
    assert [next(resumed)["prompt"] for _ in range(2)] == want  # the noise resumes with the stream
    with pytest.raises(ValueError, match="cells"):
        CotrainLoader(tmp_path, **kw).restore(state)
    with pytest.raises(ValueError, match="absolute grid cells"):
        CotrainLoader(tmp_path, **kw, cells=True, shift=1)
    with pytest.raises(ValueError, match="not both"):
        CotrainLoader(tmp_path, **kw, cells=True, effector_in_prompt=True)
    for each in (loader, resumed):
        each.close()

    cells = {"a": (10, 10), "b": (30, 40)}
    rng = np.random.default_rng(0)
    draws = [noisy_cells(["a", "gone"], cells, (5, 6), rng) for _ in range(4000)]
    swapped = np.mean([d[0] == (30, 40) for d in draws])
    assert 0.04 < swapped < 0.08  # CELL_SWAP = 0.06
    assert all(abs(d[0][0] - 10) <= 1 and abs(d[0][1] - 10) <= 1 for d in draws if d[0] != (30, 40))
    assert {d[1] for d in draws} <= {(r, c) for r in (4, 5, 6) for c in (5, 6, 7)} | set(cells.values())
    edge = [noisy_cells(["a"], {"a": (0, 49)}, (0, 0), rng)[0] for _ in range(200)]
    assert all(0 <= r < prompts.POS_GRID and 0 <= c < prompts.POS_GRID for r, c in edge)
