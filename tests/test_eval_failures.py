"""eval/failures.py: push angles from object positions, failure modes, and their record in a
real evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval import failures, run
from langtable.tasks import Task

# the target has moved since reset: block2block aims at its current centre, not at task.goal
B2B = Task("block2block", "red_moon", "push the red moon to the blue cube", goal=(0.3, 0.3),
           target="blue_cube", target_start=(0.3, 0.3))
B2BREL = Task("block2blockrelativelocation", "red_moon", "push the red moon left of the blue cube",
              goal=(0.3, 0.2), target="blue_cube", offset=(0.0, -0.1), target_start=(0.3, 0.3))
ABS = Task("block2absolutelocation", "red_moon", "push the red moon to the top left", goal=(0.2, -0.2))


def _pos(block, target=(0.4, 0.1), other=(0.5, -0.2)):
    return {"red_moon": np.array(block, float), "blue_cube": np.array(target, float),
            "green_star": np.array(other, float)}


def test_push_angle_is_measured_against_the_goal_direction():
    before = _pos((0.3, 0.1))
    toward, other = failures.step_push(B2B, before, _pos((0.32, 0.1)))  # +x: straight at the target
    assert toward == pytest.approx(0.0, abs=1e-6) and not other
    away, _ = failures.step_push(B2B, before, _pos((0.28, 0.1)))
    assert away == pytest.approx(180.0)
    side, _ = failures.step_push(B2B, before, _pos((0.3, 0.12)))
    assert side == pytest.approx(90.0)
    # the location families aim at the fixed goal, not at an object
    diag, _ = failures.step_push(ABS, _pos((0.3, -0.1)), _pos((0.29, -0.11)))
    assert diag == pytest.approx(0.0, abs=1e-6)
    # relative to a block: the target's current centre (0.4, 0.1) + offset (0, -0.1) = (0.4, 0.0)
    rel, _ = failures.step_push(B2BREL, _pos((0.3, 0.0)), _pos((0.32, 0.0)))
    assert rel == pytest.approx(0.0, abs=1e-6)
    # the goal direction is read before the step: the target moving during it does not count
    moved, other = failures.step_push(B2B, before, _pos((0.32, 0.1), target=(0.4, 0.3)))
    assert moved == pytest.approx(0.0, abs=1e-6) and other


def test_small_moves_falls_and_other_objects():
    before = _pos((0.3, 0.1))
    assert failures.step_push(B2B, before, _pos((0.305, 0.1)))[0] is None  # under MIN_MOVE_M
    fell = _pos((0.3, 0.1))
    del fell["red_moon"]
    assert failures.step_push(B2B, before, fell) == (None, False)  # gone: not a push
    angle, other = failures.step_push(B2B, before, _pos((0.3, 0.1), other=(0.5, -0.23)))
    assert angle is None and other


def test_tracker_and_modes():
    t = failures.PushTracker(B2B)
    for dx in (0.02, 0.02, -0.02):  # twice toward the target, once away: median 0 degrees
        t.step(_pos((0.3, 0.1)), _pos((0.3 + dx, 0.1)))
    rec = t.record()
    chance = rec.pop("aim_chance")
    assert rec == {"pushes": 3, "push_angle": 0.0, "other_pushes": 0, "lost": False, "reversals": 0,
                   "action_pairs": 0,  # no actions given: none counted
                   "aimed_at": None, "aimed_angle": None, "aimed_elsewhere": False,  # net move 2 cm: no aim
                   "first_aimed_at": None, "first_aimed_angle": None, "first_aimed_elsewhere": False,
                   "first_aim_step": None, "goal_start_m": pytest.approx(0.1), "closest_m": pytest.approx(0.08),
                   "closest_step": 1, "oracle_steps": None, "oracle_l1": None, "oracle_off": None}
    assert chance == failures.aim_chance(_pos((0.3, 0.1)), "red_moon", "blue_cube")
    distractor_fell = _pos((0.3, 0.1))
    del distractor_fell["green_star"]
    t.step(_pos((0.3, 0.1)), distractor_fell)
    assert not t.record()["lost"]
    target_fell = _pos((0.3, 0.1))
    del target_fell["blue_cube"]
    t.step(_pos((0.3, 0.1)), target_fell)
    assert t.record()["lost"]
    base = {"family": "block2block", "success": False, "fallen": []}
    assert failures.failure_mode({**base, "success": True, **rec}) == "success"
    assert failures.failure_mode({**base, **rec}) == "right_way"
    assert failures.failure_mode({**base, "pushes": 4, "push_angle": 120.0, "other_pushes": 0}) == "wrong_way"
    assert failures.failure_mode({**base, "pushes": 0, "push_angle": None, "other_pushes": 2}) == "never_pushed"
    assert failures.failure_mode(base) == "unrecorded"  # a record from before push tracking
    eps = [{**base, "pushes": 4, "push_angle": 120.0, "fallen": ["red_moon"]},  # old record: any fall
           {**base, "pushes": 2, "push_angle": 10.0, "fallen": ["green_star"], "lost": False,
            "reversals": 3, "action_pairs": 10},
           {**base, "pushes": 0, "push_angle": None, "reversals": 1, "action_pairs": 10,
            "aimed_at": "green_star", "aimed_angle": 2.0, "aimed_elsewhere": True, "aim_chance": 0.25},
           {**base, "success": True, "pushes": 5, "push_angle": 10.0},
           {**base, "family": "separate"}]
    s = failures.failure_summary(eps, ["block2block", "separate"])
    assert s["block2block"] == {"episodes": 4, "failures": 3, "never_pushed": 1, "wrong_way": 1, "right_way": 1,
                                "unrecorded": 0, "fell": 1, "push_angle_success": 10.0, "push_angle_failure": 65.0,
                                "reversals_success": None, "reversals_failure": 0.2, "aimed_elsewhere": 1,
                                "aimed_elsewhere_chance": 0.25, "aim_recorded": 1, "aimed_elsewhere_from_first": 0,
                                "first_aimed_elsewhere_failure": 0, "first_aimed_elsewhere_success": 0,
                                "first_aim_recorded": 0, "halfway": 0, "closest_recorded": 0,
                                "oracle": {"success": None, "failure": None}}
    assert s["all"]["failures"] == 4 and s["all"]["unrecorded"] == 1
    table = failures.markdown_failures(s)
    assert "| block2block | 3 of 4 | 1 (33%) | 1 (33%) | 1 (33%) | 1 (33%) | 1 (33%) / 0.2 | 10° / 65° | n/a / 20.0% |" in table
    assert "| separate | 1 of 1 | 0 (0%) | 0 (0%) | 0 (0%) | 0 (0%) | n/a |" in table  # no aim recorded: n/a
    assert "before push tracking" in table


def test_aim_names_the_object_the_net_move_points_at():
    start = _pos((0.3, 0.1))  # the target blue_cube at (0.4, 0.1) is +x; green_star at (0.5, -0.2)
    assert failures.aim(start, "red_moon", np.array([0.35, 0.1])) == ("blue_cube", 0.0)
    star_dir = np.array([0.2, -0.3]) / np.hypot(0.2, -0.3)
    name, angle = failures.aim(start, "red_moon", np.array([0.3, 0.1]) + 0.1 * star_dir)
    assert name == "green_star" and angle == pytest.approx(0.0, abs=1e-6)
    assert failures.aimed_elsewhere(name, angle, "blue_cube")
    assert not failures.aimed_elsewhere("blue_cube", 0.0, "blue_cube")  # the target is not elsewhere
    assert not failures.aimed_elsewhere("green_star", failures.AIM_DEG + 1, "blue_cube")  # too far off
    assert failures.aimed_elsewhere("green_star", 3.0, None)  # a location family: any object
    assert failures.aim(start, "red_moon", np.array([0.32, 0.1])) == (None, None)  # under AIM_MIN_M
    assert failures.aim(start, "red_moon", None) == (None, None)  # off the board at the end
    # a move away from both objects points at the nearer one in angle, far off
    name, angle = failures.aim(start, "red_moon", np.array([0.3, 0.2]))
    assert name == "blue_cube" and angle == pytest.approx(90.0)


def test_aim_chance_is_the_share_of_directions_pointing_at_a_non_target():
    start = _pos((0.3, 0.1))
    # two objects more than 2 * AIM_DEG apart in bearing: each owns a 2 * AIM_DEG arc
    arc = 2 * failures.AIM_DEG / 360
    assert failures.aim_chance(start, "red_moon", "blue_cube") == pytest.approx(arc, abs=1e-3)
    assert failures.aim_chance(start, "red_moon", None) == pytest.approx(2 * arc, abs=1e-3)
    assert failures.aim_chance({"red_moon": np.zeros(2)}, "red_moon", None) == 0.0  # nothing to aim at
    assert failures.aim_chance({}, "red_moon", None) is None
    # it agrees with aim() on every direction of its grid
    rng = np.random.default_rng(0)
    for _ in range(5):
        sc = {n: rng.uniform(-0.3, 0.3, 2) for n in ("red_moon", "blue_cube", "green_star", "red_cube", "blue_star")}
        rays = np.radians(np.arange(0, 3600, 7) / 10.0)
        hits = [failures.aimed_elsewhere(*failures.aim(sc, "red_moon", sc["red_moon"] + 0.1 * np.array(
            [np.cos(t), np.sin(t)])), "blue_cube") for t in rays]
        assert failures.aim_chance(sc, "red_moon", "blue_cube") == pytest.approx(np.mean(hits), abs=0.01)


def test_first_aim_tells_a_wrong_block_chosen_at_the_start_from_one_drifted_into():
    star_dir = (np.array([0.5, -0.2]) - np.array([0.3, 0.1])) / np.hypot(0.2, 0.3)

    def track(path):
        t = failures.PushTracker(B2B)
        prev = np.array([0.3, 0.1])
        for p in path:
            t.step(_pos(prev), _pos(p))
            prev = np.asarray(p)
        return t.record()

    start = np.array([0.3, 0.1])
    # 2 cm toward the target, then 2 more: first 3 cm reached at step 2, at the target
    drift = track([start + (0.02, 0), start + (0.04, 0), start + (0.04, 0) + 0.2 * star_dir])
    assert (drift["first_aimed_at"], drift["first_aim_step"], drift["first_aimed_elsewhere"]) == ("blue_cube", 2, False)
    assert drift["first_aimed_angle"] == pytest.approx(0.0, abs=1e-6)
    assert drift["aimed_at"] == "green_star" and drift["aimed_elsewhere"]  # drifted there later
    chosen = track([start + 0.04 * star_dir, start + 0.15 * star_dir])
    assert chosen["first_aim_step"] == 1 and chosen["first_aimed_elsewhere"] and chosen["aimed_elsewhere"]
    base = {"family": "block2block", "success": False, "fallen": [], "pushes": 2, "push_angle": 90.0}
    s = failures.failure_summary([{**base, **drift}, {**base, **chosen}, {**base, **chosen, "success": True}],
                                 ["block2block"])["block2block"]
    assert (s["aimed_elsewhere"], s["aimed_elsewhere_from_first"]) == (2, 1)
    assert (s["first_aimed_elsewhere_failure"], s["first_aimed_elsewhere_success"], s["first_aim_recorded"]) == (1, 1, 3)
    assert "| 2 (100%) / " in failures.markdown_failures({"block2block": s}) and " / 1 |" in failures.markdown_failures(
        {"block2block": s})


def test_closest_approach_says_whether_a_failure_came_halfway_first():
    t = failures.PushTracker(B2B)  # the target blue_cube sits at (0.4, 0.1), 10 cm away
    for x in (0.33, 0.36, 0.30, 0.2):  # 4 cm from it at step 2, then back past the start
        t.step(_pos((0.3, 0.1)), _pos((x, 0.1)))
    rec = t.record()
    assert rec["goal_start_m"] == pytest.approx(0.1) and rec["closest_step"] == 2
    assert rec["closest_m"] == pytest.approx(0.04)
    base = {"family": "block2block", "success": False, "fallen": [], "pushes": 4, "push_angle": 90.0}
    far = {**rec, "closest_m": 0.06}  # 6 of 10 cm left: not halfway
    s = failures.failure_summary([{**base, **rec}, {**base, **far}, base], ["block2block"])["block2block"]
    assert (s["halfway"], s["closest_recorded"]) == (1, 2)
    assert failures.markdown_failures({"block2block": s}).splitlines()[-1].endswith("| 1 (33%) |")


def test_oracle_labels_are_pooled_per_phase():
    t = failures.PushTracker(B2B)
    here = _pos((0.3, 0.1))
    for k in range(12):  # steps 0-9 fall in the first phase, 10-11 in the second
        label = np.array([3, 0])
        action = np.array([3, 1]) if k < 10 else np.array([-2, 0])  # then it turns back
        t.label(action, label)
        t.step(here, here)
    rec = t.record()
    assert rec["oracle_steps"] == [10, 2, 0, 0, 0]
    assert rec["oracle_l1"] == pytest.approx([5.0, 5.0, 0, 0, 0]) and rec["oracle_off"] == [0, 2, 0, 0, 0]
    base = {"family": "block2block", "success": False, "fallen": []}
    pooled = failures.failure_summary([{**base, **rec}, {**base, **rec, "success": True}, base],
                                      ["block2block"])["block2block"]["oracle"]
    assert pooled["failure"] == {"episodes": 1, "steps": [10, 2, 0, 0, 0], "l1": [0.5, 2.5, None, None, None],
                                 "off": [0.0, 1.0, None, None, None]}
    table = failures.markdown_oracle(failures.failure_summary([{**base, **rec}], ["block2block"]))
    assert "| block2block | 1 failures | 0.50 / 0% (10) | 2.50 / 100% (2) | - | - | - |" in table
    assert "steps 0-9 | steps 10-19" in table and "steps 80+" in table
    assert failures.markdown_oracle(failures.failure_summary([base], ["block2block"])) == ""


def test_tracker_counts_action_reversals():
    t = failures.PushTracker(B2B)
    for a in ((0.01, 0.0), (-0.01, 0.001), (-0.01, 0.0), (0.0, 0.0), (0.0, 0.01), (0.001, -0.01)):
        t.step(_pos((0.3, 0.1)), _pos((0.3, 0.1)), np.array(a))
    # reversed: 1 -> 2 and 5 -> 6; a zero action reverses nothing and nothing reverses it
    assert (t.record()["reversals"], t.record()["action_pairs"]) == (2, 5)


def test_evaluation_records_pushes_and_the_oracle_pushes_toward_the_goal(tmp_path):
    argv = ["--policy", "oracle", "--tasks", "block2block,separate", "--episodes", "2", "--seeds", "1",
            "--blocks", "block4", "--max-steps", "120", "--num-envs", "2", "--no-progress", "--out", str(tmp_path)]
    assert run.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    for e in res["episodes"]:
        assert e["success"] and e["pushes"] > 0 and e["push_angle"] < failures.WRONG_WAY_DEG, e
        assert e["action_pairs"] == e["steps"] - 1 and 0 <= e["reversals"] <= e["action_pairs"]
        assert 0 <= e["aim_chance"] < 1 and not e["aimed_elsewhere"], e  # the oracle aims at its goal
        assert e["first_aim_step"] is None or 1 <= e["first_aim_step"] <= e["steps"], e
        if e["family"] == "block2block" and e["aimed_at"] is not None:
            assert e["aimed_angle"] <= failures.AIM_DEG
    assert res["failures"]["all"]["failures"] == 0
    assert "How the failures failed" in (tmp_path / "table.md").read_text()
    assert "against the oracle's labels" not in (tmp_path / "table.md").read_text()  # not asked for
    assert all(e["oracle_steps"] is None for e in res["episodes"])
    # the approach angles come from the rebuilt scenes, which must be the evaluated ones
    angles = failures.episode_approach_angles(res)
    assert len(angles) == len(res["episodes"]) == 4 and all(0 <= a <= 180 for a in angles)
    assert failures.main([str(tmp_path)]) == 0
    bad = res["episodes"][-1]
    bad["scene_sha"] = "0" * 16
    with pytest.raises(ValueError, match=f"{bad['family']} episode {bad['episode']} .*is not the evaluated 0000"):
        failures.episode_approach_angles(res)
    assert failures.main([str(tmp_path / "missing")]) == 1


def test_oracle_labels_of_the_oracles_own_rollout_agree_and_the_random_policys_do_not(tmp_path):
    common = ["--tasks", "block2block", "--episodes", "2", "--seeds", "1", "--blocks", "block4", "--max-steps", "30",
              "--num-envs", "2", "--no-progress", "--oracle-labels"]
    assert run.main(["--policy", "oracle", *common, "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    for e in res["episodes"]:  # the noiseless oracle executes its own label
        assert sum(e["oracle_steps"]) == e["steps"] and sum(e["oracle_l1"]) == 0 and sum(e["oracle_off"]) == 0, e
    assert "against the oracle's labels" in (tmp_path / "o" / "table.md").read_text()
    assert run.main(["--policy", "random", *common, "--out", str(tmp_path / "r")]) == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    o = res["failures"]["all"]["oracle"]["failure"]
    assert o["episodes"] == 2 and sum(o["steps"]) == 60 and o["l1"][0] > 1.0 and 0.2 < o["off"][0] < 0.8


def test_approach_angle_is_zero_behind_the_block_and_180_in_front():
    pos = _pos((0.3, 0.1))  # block2block's goal is the blue cube at (0.4, 0.1): the push line is +x
    assert failures.approach_angle(B2B, np.array([0.2, 0.1]), pos) == pytest.approx(0.0, abs=1e-6)
    assert failures.approach_angle(B2B, np.array([0.45, 0.1]), pos) == pytest.approx(180.0, abs=1e-6)
    assert failures.approach_angle(B2B, np.array([0.3, 0.0]), pos) == pytest.approx(90.0, abs=1e-6)
    assert failures.approach_angle(ABS, np.array([0.3, 0.1]), pos) is None  # the arm is on the block
    del pos["red_moon"]
    assert failures.approach_angle(B2B, np.array([0.2, 0.1]), pos) is None  # fell off
    eps = [{"family": "block2block", "success": s} for s in (True, False, True, True, False)]
    eps.append({"family": "separate", "success": True})  # not a listed family: in no row
    table = failures.approach_table(eps, [10.0, 20.0, 180.0, 45.0, None, 10.0], ["block2block"])
    assert "| block2block | 50% (2) | 100% (1) | - | 100% (1) |" in table  # 45 opens the second bin
    assert "| **all** | 50% (2) | 100% (1) | - | 100% (1) |" in table
    assert "(1 episodes without an angle" in table
