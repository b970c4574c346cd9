"""data/prompts.py: the cells option's prompt and the objects an instruction names."""

from __future__ import annotations

import numpy as np
import pytest

from data import prompts
from langtable import objects, tasks
from langtable.env import sample_layout


def test_named_objects_are_the_tasks_block_then_its_reference():
    rng = np.random.default_rng(0)
    for mode in ("block8", "block4"):
        names = objects.BLOCK_MODES[mode]
        checked = 0
        for i in range(300):
            _, poses = sample_layout(names, rng)
            task = tasks.sample_task(tasks.FAMILIES[i % 5], {n: poses[j, :2] for j, n in enumerate(names)}, rng,
                                     split=("train", "test")[i % 2])
            if task is None:
                continue
            got = prompts.named_objects(task.instruction, names)
            want = [task.block] + ([task.target] if task.target else [])
            # separate names its neighbours after the block; the others name exactly these
            assert got[:len(want)] == want if task.family == "separate" else got == want, (task.instruction, got)
            checked += 1
        assert checked > 250


def test_named_objects_read_whole_phrases_in_order():
    names = ("red_moon", "blue_cube", "green_star")  # one of each colour and shape: short names exist
    assert prompts.named_objects("push the moon to the blue cube", names) == ["red_moon", "blue_cube"]
    assert prompts.named_objects("push the green block next to the red moon", names) == ["green_star", "red_moon"]
    assert prompts.named_objects("push the red moonstone left", names) == []  # whole words only
    assert prompts.named_objects("move the star up", names) == ["green_star"]
    many = "separate the red moon from the blue cube and the green star"
    assert prompts.named_objects(many, names) == ["red_moon", "blue_cube"]  # at most CELL_WORDS


def test_action_prompt_with_cells():
    eff = np.array([0.3, 0.1])
    r, c = prompts.position_cell(eff)
    p = prompts.action_prompt("push the red moon to the blue cube", eff, [(3, 4), (40, 49)])
    assert p == (f"Q: arm at {r} {c}, block at 3 4, other at 40 49. "
                 "what action should the robot take to push the red moon to the blue cube? A:")
    assert prompts.is_action_prompt(p)
    assert prompts.action_prompt("move the star up", eff, []) == f"Q: arm at {r} {c}. what action should the robot take to move the star up? A:"
    with pytest.raises(ValueError, match="needs the effector"):
        prompts.action_prompt("x", None, [(1, 2)])
    with pytest.raises(ValueError, match="at most 2"):
        prompts.action_prompt("x", eff, [(1, 2)] * 3)


def test_parse_cell():
    assert prompts.parse_cell("12 7") == (12, 7)
    assert prompts.parse_cell("12 7 <eos>") == (12, 7)
    assert prompts.parse_cell("12") is None and prompts.parse_cell("red moon") is None


def test_position_cell_refuses_a_position_that_is_not_finite():
    assert prompts.position_cell(np.array([0.0, 0.0])) == prompts.position_cell(np.zeros(2))
    for bad in ([np.nan, 0.1], [0.1, np.inf]):
        with pytest.raises(ValueError, match="position must be finite"):
            prompts.position_cell(np.array(bad))
        with pytest.raises(ValueError, match="position must be finite"):
            prompts.action_prompt("push the red moon to the blue cube", np.array(bad))
