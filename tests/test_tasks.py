"""Task families: success rules on constructed states, sampling, naming, enumeration, split."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from langtable import board, instructions, objects, tasks
from langtable.tasks import Task

C = board.CENTER


def layout(names, seed: int) -> dict[str, np.ndarray]:
    """Language-Table-style reset layout: uniform in the 8 cm-inset board, >1.75 cm apart."""
    rng = np.random.default_rng(seed)
    lo, hi = board.BOUNDS[0] + board.RESET_INSET, board.BOUNDS[1] - board.RESET_INSET
    out: dict[str, np.ndarray] = {}
    for n in names:
        while True:
            p = rng.uniform(lo, hi)
            if all(np.linalg.norm(p - q) > board.MIN_BLOCK_SPACING for q in out.values()):
                out[n] = p
                break
    return out


def at(**kw) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=np.float64) for k, v in kw.items()}


# ---------------------------------------------------------------------------- success rules


def test_block2block_rule():
    t = Task("block2block", "red_moon", "x", tuple(C), target="blue_cube", target_start=tuple(C))
    other = C + [0.0, 0.049]
    assert tasks.is_success(t, at(red_moon=other, blue_cube=C))
    assert not tasks.is_success(t, at(red_moon=C + [0.0, 0.0501], blue_cube=C))
    # the goal follows the target's current centre, not its start
    moved = C + [0.1, 0.0]
    assert tasks.is_success(t, at(red_moon=moved + [0.03, 0.0], blue_cube=moved))
    np.testing.assert_allclose(tasks.goal_point(t, at(red_moon=C, blue_cube=moved)), moved)
    # fallen pushed block or fallen target: failure
    assert not tasks.is_success(t, at(blue_cube=C))
    assert not tasks.is_success(t, at(red_moon=other))


@pytest.mark.parametrize("loc", list(tasks.LOCATIONS))
def test_absolute_location_rule(loc):
    g = tasks.LOCATIONS[loc]
    radius = 0.10 if loc == "center" else 0.115
    assert tasks.absolute_threshold(g) == radius
    t = Task("block2absolutelocation", "red_moon", "x", tuple(g))
    d = np.array([0.6, 0.8])  # unit vector
    assert tasks.is_success(t, at(red_moon=g + (radius - 1e-4) * d))
    assert not tasks.is_success(t, at(red_moon=g + (radius + 1e-4) * d))
    assert not tasks.is_success(t, at(blue_cube=g))


def test_locations_follow_image_convention():
    L = tasks.LOCATIONS
    assert len(L) == 9 and sum(len(v) for v in instructions.LOCATION_PHRASES.values()) == 31
    assert L["top"][0] < L["center"][0] < L["bottom"][0]  # top = small x
    assert L["left"][1] < L["center"][1] < L["right"][1]  # left = small y
    np.testing.assert_allclose(L["center"], C)
    np.testing.assert_allclose(L["top_left"], board.BOUNDS[0] + tasks.LOCATION_INSET)
    np.testing.assert_allclose(L["bottom_right"], board.BOUNDS[1] - tasks.LOCATION_INSET)
    assert set(L) == set(instructions.LOCATION_PHRASES)


def test_relative_location_rule():
    g = C + [0.0, -0.15]
    t = Task("block2relativelocation", "red_moon", "x", tuple(g))
    assert tasks.is_success(t, at(red_moon=g + [0.0999, 0.0]))
    assert not tasks.is_success(t, at(red_moon=g + [0.1001, 0.0]))
    assert not tasks.is_success(t, {})


def test_block_relative_location_rule():
    off = tasks.block_relative_offset("left")
    np.testing.assert_allclose(off, [0.0, -0.08])
    np.testing.assert_allclose(tasks.block_relative_offset("down_right"), [0.04, 0.04])
    t = Task("block2blockrelativelocation", "red_moon", "x", tuple(C + off), target="blue_cube",
             offset=tuple(off), target_start=tuple(C))

    def ok(p, target=C):
        return tasks.is_success(t, at(red_moon=p, blue_cube=target))

    assert ok(C + off)
    assert ok(C + 0.5 * off) and ok(C + 1.1 * off)
    assert ok(C + 1.1 * off + [0.0, -0.0399])  # within 4 cm past the segment's far end
    assert not ok(C + 1.1 * off + [0.0, -0.0401])
    assert ok(C + 0.8 * off + [0.0399, 0.0])  # beside the segment
    assert not ok(C + 0.8 * off + [0.0401, 0.0])
    assert not ok(C - off)  # the opposite side
    # measured from the target's current position; dragging it > 5 cm fails
    for drag, expected in ((0.049, True), (0.051, False)):
        tgt = C + [drag, 0.0]
        assert ok(tgt + off, target=tgt) is expected
        np.testing.assert_allclose(tasks.goal_point(t, at(red_moon=C, blue_cube=tgt)), tgt + off)
    assert not tasks.is_success(t, at(red_moon=C + off))  # target fell off


def test_separate_rule_and_choice():
    pos = at(red_moon=C, blue_cube=C + [0.0, 0.04], green_star=C + [0.0, 0.10],
             yellow_pentagon=C + [0.2, 0.2])
    obj, avoid, goal = tasks.separation(pos)
    # red moon's only neighbour is 4 cm away (mean 4 cm) vs blue cube's 4 and 6 cm (mean 5 cm)
    assert obj == "red_moon" and avoid == ["blue_cube"]
    np.testing.assert_allclose(goal, C + [0.0, 0.04 - 0.10])
    t = Task("separate", obj, "x", tuple(goal))
    assert tasks.is_success(t, at(red_moon=goal + [0.0249, 0.0]))
    assert not tasks.is_success(t, at(red_moon=goal + [0.0251, 0.0]))
    assert not tasks.is_success(t, {"blue_cube": goal})
    # no neighbour within 8 cm: not posable
    far = at(red_moon=C, blue_cube=C + [0.0, 0.081])
    assert tasks.separation(far) is None
    assert tasks.sample_task("separate", far, np.random.default_rng(0)) is None


# ---------------------------------------------------------------------------- sampling


def test_not_posable_returns_none():
    rng = np.random.default_rng(0)
    one = at(red_moon=C)
    for fam in ("block2block", "block2blockrelativelocation", "separate"):
        assert tasks.sample_task(fam, one, rng) is None
    close = at(red_moon=C, blue_cube=C + [0.0, 0.059])  # pair starts < 6 cm apart
    assert tasks.sample_task("block2block", close, rng) is None
    assert tasks.sample_task("block2block", at(red_moon=C, blue_cube=C + [0.0, 0.06]),
                             rng) is not None
    # a block in a corner of the goal-buffered area can only move away from the corner
    corner = board.BOUNDS[0] + tasks.GOAL_INSET + 0.005
    for _ in range(20):
        t = tasks.sample_task("block2relativelocation", at(red_moon=corner), rng)
        assert t.goal[0] >= corner[0] and t.goal[1] >= corner[1]


def test_bad_arguments():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="family"):
        tasks.sample_task("stack", at(red_moon=C), rng)
    with pytest.raises(ValueError, match="split"):
        tasks.sample_task("block2block", at(red_moon=C), rng, split="val")
    with pytest.raises(ValueError, match="unknown object"):
        tasks.sample_task("block2block", at(red_moon=C, dragon=C), rng)
    with pytest.raises(ValueError, match="finite"):
        tasks.sample_task("block2block", at(red_moon=[np.nan, 0.0]), rng)
    with pytest.raises(ValueError, match="block mode"):
        tasks.enumerate_instructions("block2block", "nchoosek", "train")


@pytest.mark.parametrize("family", tasks.FAMILIES)
def test_sample_deterministic_and_order_free(family):
    names = objects.BLOCK_MODES["block8"]
    for seed in range(5):
        pos = layout(names, seed)
        a = tasks.sample_task(family, pos, np.random.default_rng(seed))
        b = tasks.sample_task(family, dict(reversed(list(pos.items()))),
                              np.random.default_rng(seed))
        assert a == b


@pytest.mark.parametrize("mode, least", [("block4", 15), ("block8", 25)])
def test_every_family_is_posed_on_most_layouts(mode, least):
    """The property tests skip layouts where sample_task returns None: it must not return None
    for most of them (50 layouts each: every family but separate poses on all; separate, which
    needs an object with a neighbour within 8 cm and a goal on the board, on 19 and 34)."""
    for family in tasks.FAMILIES:
        posed = sum(tasks.sample_task(family, layout(objects.BLOCK_MODES[mode], seed), np.random.default_rng(seed))
                    is not None for seed in range(50))
        assert posed >= (least if family == "separate" else 50), (family, posed)


_SETS: dict = {}


def instruction_set(family, mode, split, odd=False):
    key = (family, mode, split, odd)
    if key not in _SETS:
        _SETS[key] = tasks.enumerate_instructions(family, mode, split, odd_objects=odd)
    return _SETS[key]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), family=st.sampled_from(tasks.FAMILIES),
       mode=st.sampled_from(["block4", "block8"]), split=st.sampled_from(["train", "test"]))
def test_sampled_tasks_are_valid(seed, family, mode, split):
    pos = layout(objects.BLOCK_MODES[mode], seed)
    t = tasks.sample_task(family, pos, np.random.default_rng(seed), split=split)
    if t is None:
        return
    assert t.family == family and t.block in pos
    assert not tasks.is_success(t, pos)  # never solved at reset
    assert t.instruction in instruction_set(family, mode, split)
    goal = tasks.goal_point(t, pos)
    if family in ("block2relativelocation", "block2blockrelativelocation", "separate"):
        assert board.inside(goal, inset=tasks.GOAL_INSET)
    if family == "block2block":
        assert np.linalg.norm(pos[t.block] - pos[t.target]) >= 0.06
        np.testing.assert_allclose(t.goal, pos[t.target])
    if family == "block2relativelocation":
        dist = np.linalg.norm(np.asarray(t.goal) - pos[t.block])
        assert dist == pytest.approx(0.15) or dist == pytest.approx(0.25)
    if family == "block2blockrelativelocation":
        np.testing.assert_allclose(t.target_start, pos[t.target])
        np.testing.assert_allclose(t.goal, np.asarray(t.target_start) + t.offset)
    assert Task.from_dict(json.loads(json.dumps(t.to_dict()))) == t


def test_relative_magnitudes_match_instruction():
    rng = np.random.default_rng(1)
    start = np.array([0.24, -0.21])  # near the top left: far moves down or right fit
    pos = at(red_moon=start)
    seen = set()
    for _ in range(200):
        t = tasks.sample_task("block2relativelocation", pos, rng)
        dist = round(float(np.linalg.norm(np.asarray(t.goal) - start)), 6)
        near = any(w in t.instruction for w, _ in instructions.SLIGHTLY_WORDS)
        assert dist == (0.15 if near else 0.25), t.instruction
        seen.add(dist)
    assert seen == {0.15, 0.25}


# ---------------------------------------------------------------------------- naming


def test_naming_rule():
    rng = np.random.default_rng(0)
    used4, used8 = set(), set()
    for seed in range(60):
        for mode, used in (("block4", used4), ("block8", used8)):
            pos = layout(objects.BLOCK_MODES[mode], seed)
            t = tasks.sample_task("block2absolutelocation", pos, rng)
            alts = objects.display_names(tuple(pos))[t.block]
            named = [a for a in alts if f"the {a} " in t.instruction]
            assert named, t.instruction
            used.update(named)
    # block4: every colour and shape unique -> all three forms occur; block8: full names only
    assert {"red block", "moon", "red moon"} & used4 and any(" block" in u for u in used4)
    assert any(u in objects.SHAPES for u in used4)
    assert used8 <= {objects.ALL_OBJECTS[n].phrase for n in objects.BLOCK_MODES["block8"]}
    for text in instruction_set("block2block", "block8", "train"):
        assert " block " not in text + " " and "the moon" not in text


def test_odd_objects_named_by_noun():
    names = objects.BLOCK_MODES["block4"] + tuple(objects.ODD_OBJECTS)
    rng = np.random.default_rng(3)
    seen = set()
    for seed in range(40):
        t = tasks.sample_task("block2block", layout(names, seed), rng)
        if t.block in objects.ODD_OBJECTS:
            assert f"the {t.block} " in t.instruction
            seen.add(t.block)
    assert seen
    odd = instruction_set("block2absolutelocation", "block4", "train", odd=True)
    assert "push the pen to the top left corner" in odd
    assert odd > instruction_set("block2absolutelocation", "block4", "train")


# ---------------------------------------------------------------------------- enumeration


BLOCK8_COUNTS = {  # (train, test) unique instructions with block8
    "block2block": (5600, 3136),
    "block2absolutelocation": (7440, 5456),
    "block2relativelocation": (41472, 31104),
    "block2blockrelativelocation": (14560, 7280),
    "separate": (40128, 14992),
}


def test_block8_enumeration_counts():
    counts = {f: tuple(len(instruction_set(f, "block8", s)) for s in ("train", "test"))
              for f in tasks.FAMILIES}
    print("\nblock8 unique instructions (train, test):", counts)
    assert counts == BLOCK8_COUNTS
    assert sum(tr for tr, _ in counts.values()) >= 30_000  # Language-Table: about 30,000
    assert sum(tr + te for tr, te in counts.values()) >= 30_000


def test_examples_from_the_brief():
    assert "push the red moon to the blue cube" in instruction_set("block2block", "block8", "train")
    assert "move the star next to the blue block" in instruction_set(
        "block2block", "block4", "train")
    assert "slide the yellow pentagon to the top left corner" in instruction_set(
        "block2absolutelocation", "block8", "train")
    assert "nudge the red moon slightly left" in instruction_set(
        "block2relativelocation", "block8", "train")
    assert "move the blue cube to the left of the green star" in instruction_set(
        "block2blockrelativelocation", "block8", "train")
    assert "pull the red moon apart from the group" in instruction_set("separate", "block8",
                                                                        "train")


def test_splits_disjoint_and_families_unambiguous():
    held_words = [w for w, h in instructions.HELD_OUT_VERBS if h]
    every = {}
    for f in tasks.FAMILIES:
        train = instruction_set(f, "block8", "train")
        test = instruction_set(f, "block8", "test")
        assert train and test and not train & test
        assert not any(text.split()[0] in held_words for text in train)
        every[f] = train | test
    for a in tasks.FAMILIES:  # no sentence means two different families
        for b in tasks.FAMILIES:
            if a < b:
                assert not every[a] & every[b], (a, b)


def test_split_sampling_respects_split():
    pos = layout(objects.BLOCK_MODES["block8"], 7)
    for family in tasks.FAMILIES:
        for split in ("train", "test"):
            other = instruction_set(family, "block8", "test" if split == "train" else "train")
            rng = np.random.default_rng(0)
            for _ in range(10):
                t = tasks.sample_task(family, pos, rng, split=split)
                if t is not None:
                    assert t.instruction not in other


def test_block1_has_no_two_object_families():
    for f in ("block2block", "block2blockrelativelocation", "separate"):
        assert instruction_set(f, "block1", "train") == set()
    one = instruction_set("block2absolutelocation", "block1", "train")
    assert "push the moon to the center" in one and "push the red block to the center" in one


# ---------------------------------------------------------------------------- serialisation


def test_task_json_round_trip_and_errors():
    t = Task("block2blockrelativelocation", "red_moon", "push the red moon above the blue cube",
             goal=(0.3, 0.1), target="blue_cube", offset=(-0.08, 0.0), target_start=(0.38, 0.1))
    d = json.loads(json.dumps(t.to_dict()))
    assert Task.from_dict(d) == t
    assert isinstance(Task.from_dict(d).goal, tuple)
    with pytest.raises(ValueError, match="missing"):
        Task.from_dict({"family": "separate", "block": "red_moon", "instruction": "x"})
    with pytest.raises(ValueError, match="unknown keys"):
        Task.from_dict({**d, "colour": "red"})
    with pytest.raises(ValueError, match="family"):
        Task.from_dict({**d, "family": "stack"})
    for bad in ([0.1, float("nan")], "34", 0.3, [0.3, None], [True, 0.1], [0.1, 0.2, 0.3]):
        with pytest.raises(ValueError, match=r"Task.goal must be two finite numbers \(metres\)"):
            Task.from_dict({**d, "goal": bad})
    assert Task.from_dict({**d, "goal": np.array([0.3, 0.1])}) == t  # an array is two numbers too
    with pytest.raises(ValueError, match="target"):
        Task("block2block", "red_moon", "x", (0.3, 0.1))


def _held_out_words() -> set[str]:
    lists = [instructions.HELD_OUT_VERBS, instructions.BLOCK2BLOCK_PREPOSITIONS,
             instructions.LOCATION_PREPOSITIONS, instructions.SLIGHTLY_WORDS,
             instructions.GROUP_WORDS, instructions.SEPARATE_FIXED,
             *instructions.RELATION_PHRASES.values(), *instructions.VERBS.values()]
    return {w.split(" the ")[0].split("{")[0].strip() for ws in lists for w, held in ws if held}


@pytest.mark.parametrize("family", tasks.FAMILIES)
def test_test_split_uses_held_out_words(family):
    words = _held_out_words()
    assert {"shift", "scoot", "drag", "a tad", "cluster", "isolate"} <= words
    for text in instruction_set(family, "block8", "test"):
        assert any(f" {w} " in f" {text} " for w in words), text
    for text in instruction_set(family, "block8", "train"):
        assert not any(f" {w} " in f" {text} " for w in words), text


point = st.tuples(st.floats(0.15, 0.60), st.floats(-0.3048, 0.3048)).map(np.array)


@settings(max_examples=100, deadline=None)
@given(p=point, q=point, g=point)
def test_rules_match_distances(p, q, g):
    b2b = Task("block2block", "red_moon", "x", tuple(q), target="blue_cube", target_start=tuple(q))
    assert tasks.is_success(b2b, {"red_moon": p, "blue_cube": q}) == (np.linalg.norm(p - q) < 0.05)
    for family, radius in (("block2relativelocation", 0.10), ("separate", 0.025),
                           ("block2absolutelocation", tasks.absolute_threshold(g))):
        t = Task(family, "red_moon", "x", tuple(g))
        assert tasks.is_success(t, {"red_moon": p, "blue_cube": q}) == \
            (np.linalg.norm(p - g) < radius)
    # extra objects and dict order never change a verdict
    rel = Task("block2blockrelativelocation", "red_moon", "x", tuple(q + [0.08, 0.0]),
               target="blue_cube", offset=(0.08, 0.0), target_start=tuple(q))
    a = tasks.is_success(rel, {"red_moon": p, "blue_cube": q})
    assert a == tasks.is_success(rel, {"green_star": g, "blue_cube": q, "red_moon": p})


def test_parse_families():
    from langtable.tasks import FAMILIES, parse_families

    assert parse_families("all") == FAMILIES
    assert parse_families(" separate, block2block ,separate") == ("separate", "block2block")
    for bad in ("block2moon", "block2block,moon", " , "):
        with pytest.raises(ValueError, match="unknown task"):
            parse_families(bad)


def test_fast_geometry_helpers_match_numpys_textbook_forms_to_the_bit():
    """sample_task's helpers, rewritten for speed, keep numpy's arithmetic (so layouts pose the
    same tasks as before): the segment distance equals clip + np.linalg.norm bit for bit, the
    goal box board.inside, the centre test np.allclose."""
    rng = np.random.default_rng(0)
    lo, hi = tasks.BLOCK_RELATIVE_SEGMENT
    for _ in range(2000):
        p, t = rng.uniform(board.BOUNDS[0], board.BOUNDS[1], size=(2, 2))
        off = tasks.block_relative_offset(str(rng.choice(instructions.DIRECTIONS)))
        a, b = t + lo * off, t + hi * off
        ab = b - a
        s = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-18), 0.0, 1.0)
        want = float(np.linalg.norm(p - (a + s * ab)))
        assert tasks._segment_distance(p, tasks._success_segment(t, off)) == want
        goal = rng.uniform(board.BOUNDS[0] - 0.01, board.BOUNDS[1] + 0.01)
        assert tasks._goal_ok(goal) == bool(board.inside(goal, inset=tasks.GOAL_INSET))
    for edge in (board.BOUNDS[0] + tasks.GOAL_INSET, board.BOUNDS[1] - tasks.GOAL_INSET):
        assert tasks._goal_ok(edge) and not tasks._goal_ok(np.nextafter(edge, edge + np.sign(edge - board.CENTER)))
    centre = tasks.LOCATIONS["center"]
    for g in (centre, centre + 5e-10, centre + [0.0, 2e-9], tasks.LOCATIONS["top"]):
        is_centre = np.allclose(g, centre, rtol=0.0, atol=1e-9)
        assert tasks.absolute_threshold(g) == (tasks.ABSOLUTE_CENTER_SUCCESS if is_centre else tasks.ABSOLUTE_SUCCESS)
