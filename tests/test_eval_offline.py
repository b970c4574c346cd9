"""eval.offline: offline action agreement and the copycat test, with scripted stand-in policies."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from test_data_store import make_dataset, synthetic_episode

from data import store
from data.loader import is_val
from eval import offline
from langtable import codec
from model.vla import preset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_dataset(root, episodes=200, shard_size=20)
    return root


class CopycatDecoder:
    """Answers the action that moved the first frame to the second (a lookup of the synthetic
    episodes' frames), "0 0" when both frames are the same: a perfect copycat."""

    def __init__(self, episodes):
        self.moved = {}
        for ep in episodes:
            for t in range(ep.length):
                self.moved[ep.frames[t].tobytes() + ep.frames[t + 1].tobytes()] = ep.action[t]

    def __call__(self, frames, texts, forced=None):
        assert forced is None  # a copycat policy has no plan to be handed
        assert len(texts) == offline.BATCH and frames.shape[0] == offline.BATCH  # one compiled shape
        return [codec.format_bins(self.moved.get(a.tobytes() + b.tobytes(), np.zeros(2, np.int64)))
                for a, b in frames]


def _policy(history: bool):
    eps = [synthetic_episode(i) for i in range(200)]
    return SimpleNamespace(cfg=preset("tiny", history=history), decoder=CopycatDecoder(eps))


def test_a_copycat_is_caught(ds):
    res = offline.agreement(_policy(True), ds, 5, ("block2block", "separate"))
    assert res["episodes"] == 5 and res["steps"] > 5
    assert res["vs_previous_label"] == 0.0  # it repeats the last action exactly
    assert res["without_history"] == pytest.approx(res["answer_zero"])  # and knows nothing else
    assert res["as_trained"] > res["vs_previous_label"] and res["copycat"]


def test_a_copycat_of_the_executed_motion_is_caught_on_relabelled_data(tmp_path):
    """On DAgger or noisy data the frames move by the executed action, not the label: a policy
    that repeats that motion is a copycat, though it matches no previous label."""
    rng = np.random.default_rng(5)

    def relabelled(ep):  # executed: the label's motion replaced by another, in metres
        ep.executed = codec.from_bins(rng.integers(-10, 11, ep.action.shape))
        return ep

    make_dataset(tmp_path, episodes=200, shard_size=20, edit=relabelled)
    eps = [store.read_shard(tmp_path, k).episode(e) for k in range(10) for e in range(20)]
    decoder = CopycatDecoder(eps)  # repeats the stored frames' motion: executed, as bins
    decoder.moved = {key: codec.to_bins(ep.executed[t]) for ep in eps for t in range(ep.length)
                     for key in [ep.frames[t].tobytes() + ep.frames[t + 1].tobytes()]}
    res = offline.agreement(SimpleNamespace(cfg=preset("tiny", history=True), decoder=decoder), tmp_path, 5,
                            ("block2block", "separate"))
    assert res["vs_previous_motion"] == 0.0 and res["vs_previous_label"] > 1.0
    assert res["copycat"]  # vs_previous_label < as_trained alone did not catch it


def test_the_first_step_is_shown_its_own_frame_twice(ds):
    """At t = 0 there is no previous frame: the policy sees frame 0 twice, never a later one.
    Each decode call holds one episode's steps in order, so its first row is a step 0."""
    firsts = []

    def decoder(frames, texts, forced=None):
        firsts.append(frames[0])
        return ["0 0"] * len(texts)

    res = offline.agreement(SimpleNamespace(cfg=preset("tiny", history=True), decoder=decoder), ds, 3, ("separate",))
    assert res["episodes"] == 3 and len(firsts) >= 3
    assert all((f[0] == f[1]).all() for f in firsts)


def test_history_off_sees_the_current_frame_twice(ds):
    res = offline.agreement(_policy(False), ds, 5, ("block2block", "separate"))
    assert res["as_trained"] == res["without_history"] == pytest.approx(res["answer_zero"])
    assert not res["copycat"]


def test_only_solved_validation_episodes_of_the_families(ds):
    eps = [synthetic_episode(i) for i in range(200)]
    want = [e for e in eps if is_val(e.index) and e.success and e.family == "separate"]
    res = offline.agreement(_policy(True), ds, 1000, ("separate",))
    assert res["episodes"] == len(want) > 0
    assert res["steps"] == sum(e.length for e in want)
    # the failed ones are counted, not silently dropped (on DAgger data they hold labels too)
    failed = [e for e in eps if is_val(e.index) and not e.success and e.family == "separate"]
    assert res["skipped_failed"] == len(failed)
    with pytest.raises(ValueError, match="no solved validation episodes"):
        offline.agreement(_policy(True), ds, 5, ("block2absolutelocation",))
    both = offline.agreement(_policy(True), ds, 1000, ("separate",), with_failed=True)
    assert failed and both["episodes"] == len(want) + len(failed) and both["skipped_failed"] == 0
    assert both["steps"] == sum(e.length for e in want + failed) and both["with_failed"]


class PlanEchoDecoder:
    """Ignores the frames; answers the forced plan, then its first two integers as the action."""

    def __init__(self):
        self.forced = []

    def __call__(self, frames, texts, forced=None):
        if forced is None:  # its own plan: nothing known
            return ["0 0 0 0 0 0"] * len(texts)
        assert len(forced) == len(texts)
        self.forced += forced
        return [f"{p} {' '.join(p.split(' ')[:2])}" for p in forced]


def test_plan_checkpoints_are_handed_the_true_plan(ds):
    from data import prompts
    from langtable.tasks import Task

    dec = PlanEchoDecoder()
    pol = SimpleNamespace(cfg=preset("tiny", history=False, plan="relative"), decoder=dec)
    res = offline.agreement(pol, ds, 3, ("block2block", "separate"))
    assert res["true_plan"] == res["true_plan_blank_frames"]  # it never looked at the frames
    assert res["as_trained"] == pytest.approx(res["answer_zero"])
    eps = [e for e in (synthetic_episode(i) for i in range(200))
           if is_val(e.index) and e.success and e.length >= 2][:3]
    ep = eps[0]
    xy = ep.poses[0, :, :2].astype(np.float64)
    want = prompts.true_plan(Task.from_dict(ep.task), dict(zip(ep.names, xy, strict=True)),
                             ep.effector[0].astype(np.float64), "relative")
    assert dec.forced[0] == want


def test_a_bad_pick_is_named_before_any_checkpoint_is_read(tmp_path, capsys):
    with pytest.raises(SystemExit):
        offline.main([str(tmp_path / "no_such_checkpoint"), "--data", str(tmp_path), "--pick", "mode"])
    assert "invalid choice: 'mode'" in capsys.readouterr().err


def test_an_out_folder_is_refused_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit):
        offline.main([str(tmp_path / "no_such_checkpoint"), "--data", str(tmp_path), "--out", str(tmp_path)])
    assert f"--out {tmp_path} is a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # not "no solved validation episodes: generate more"
        offline.main([str(tmp_path / "no_such_checkpoint"), "--data", str(tmp_path), "--episodes", "0"])
    assert "--episodes must be >= 1, got 0" in capsys.readouterr().err


def test_a_state_bc_policy_is_named_as_such(tmp_path, capsys):
    from model import state_bc

    state_bc.save(tmp_path / "sbc", [(np.ones((22, 4), np.float32), np.zeros(4, np.float32))], {"config": {}})
    with pytest.raises(SystemExit):  # "missing config.json" before
        offline.main([str(tmp_path / "sbc"), "--data", str(tmp_path)])
    assert "is a state-BC policy" in capsys.readouterr().err
