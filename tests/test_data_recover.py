"""data/recover.py: replaying a stored episode to a step and letting the oracle finish from there."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import langtable
from data import generate as gen
from data import recover, store

SMALL = dict(tasks=("block2block", "separate"), blocks="block4", obs_size=(24, 32), shard_size=2)


def test_oracle_data_is_recoverable_from_its_first_and_last_step(tmp_path):
    cfg = gen.GenConfig(episodes=4, seed=3, max_steps=200, **SMALL)
    gen.generate(tmp_path, cfg, progress=False)
    ep = store.read_shard(tmp_path, 0).episode(0)
    assert ep.success
    env = gym.make(langtable.ENV_ID, **cfg.env_kwargs(ep.family))
    assert recover.oracle_finishes(env, ep, 0, 200)
    assert recover.oracle_finishes(env, ep, ep.length, 1)  # the replay reaches the solved state
    assert not recover.oracle_finishes(env, ep, 0, 1)  # one step from the start is not enough
    env.close()
    r = recover.recovery(tmp_path, episodes=4)
    assert r["succeeded"]["episodes"] == 4 and r["succeeded"]["oracle_success"] == 1.0
    assert r["failed"]["episodes"] == 0 and r["frames_in_failed_episodes"] == 0.0


def test_failed_random_rollouts_are_counted_and_checked(tmp_path, monkeypatch):
    cfg = gen.GenConfig(episodes=4, seed=4, max_steps=5, keep_failed=True, relabel_with="random", **SMALL)
    gen.generate(tmp_path, cfg, progress=False)
    r = recover.recovery(tmp_path, episodes=3, steps=200)
    assert r["failed"]["episodes"] == 3  # random pushes for 5 steps solve nothing here
    assert r["frames_in_failed_episodes"] == 1.0
    assert 0.0 < r["failed"]["oracle_success"] <= 1.0  # the oracle finishes from such states
    assert set(r["failed"]["per_family"]) <= set(SMALL["tasks"])
    # a failed episode is replayed to a step drawn in it (not always its start), a solved one from 0
    calls, real = [], recover.oracle_finishes
    monkeypatch.setattr(recover, "oracle_finishes", lambda env, ep, t, steps: calls.append(
        (ep.success, t, ep.length)) or real(env, ep, t, steps))
    assert recover.recovery(tmp_path, episodes=3, steps=200) == r  # seeded: the same draws
    failed = [(t, n) for ok, t, n in calls if not ok]
    assert len(failed) == 3 and all(0 <= t < n for t, n in failed) and any(t > 0 for t, _ in failed), failed


def test_label_reversals_count_pairs_within_episodes_only():
    # episode 0 (failed): right, left, left -> 1 reversal in 2 pairs; episode 1 (succeeded): left, right
    # -> 1 in 1. The pair across the episode boundary (left, left) is not counted either way.
    action = np.array([[1, 0], [-1, 0], [-1, 0], [-1, 0], [1, 0]])
    r = recover.label_reversals(np.array([3, 2]), np.array([False, True]), action)
    assert r == {"failed": 0.5, "succeeded": 1.0}
    r = recover.label_reversals(np.array([2, 3]), np.array([True, True]), np.array([[1, 0], [1, 0], [-1, 0], [0, 0], [1, 0]]))
    assert r == {"failed": None, "succeeded": 0.0}  # the boundary pair reverses but is skipped; zero is no reversal


def test_label_reversals_refuse_mismatched_arrays_and_skip_empty_episodes():
    with pytest.raises(ValueError, match="do not match"):
        recover.label_reversals(np.array([2]), np.array([True]), np.zeros((3, 2)))
    r = recover.label_reversals(np.array([0, 2]), np.array([False, True]), np.array([[1, 0], [-1, 0]]))
    assert r == {"failed": None, "succeeded": 1.0}


def test_recover_cli_names_bad_arguments(tmp_path, capsys):
    assert recover.main([str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes and --steps must be positive" in capsys.readouterr().err
    assert recover.main([str(tmp_path / "missing")]) == 2
    assert "python -m data.recover: error:" in capsys.readouterr().err
