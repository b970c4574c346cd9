"""The shipped policy (model/checkpoints/default) loads, and its actions parse on a live env."""

import gymnasium as gym
import numpy as np

import langtable
from langtable import codec
from model.checkpoint import load
from model.policy import DEFAULT_CHECKPOINT, load_policy


def test_shipped_checkpoint_is_small_and_loads():
    assert DEFAULT_CHECKPOINT.is_dir(), f"no shipped policy at {DEFAULT_CHECKPOINT}"
    size = sum(p.stat().st_size for p in DEFAULT_CHECKPOINT.rglob("*") if p.is_file())
    assert size <= 20 * 2**20
    params, cfg, tok = load(DEFAULT_CHECKPOINT)
    assert cfg.vocab_size == len(tok)


def test_shipped_policy_actions_parse_on_a_live_env():
    policy = load_policy(DEFAULT_CHECKPOINT)
    env = gym.make(langtable.ENV_ID, task="all", blocks="block8")
    obs, _ = env.reset(seed=0)
    policy.reset(1)
    for _ in range(3):
        batch = {k: (np.asarray(v)[None] if k != "instruction" else [v]) for k, v in obs.items()}
        action = policy(batch)[0]
        # every action is exactly a decoded "X Y" text
        assert codec.format_bins(codec.to_bins(action)) == codec.encode(action)
        assert np.allclose(codec.quantize(action), action) and np.all(np.abs(action) <= codec.ACTION_MAX)
        obs, *_ = env.step(action)
