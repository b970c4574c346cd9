import gymnasium as gym
import numpy as np
import pytest

import langtable
from langtable import codec
from langtable.oracle import Oracle, plan_next
from langtable.tasks import FAMILIES


def _rollout(family: str, seed: int, oracle: Oracle, max_steps: int = 200):
    env = gym.make(langtable.ENV_ID, task=family, blocks="block8", max_steps=max_steps)
    env.reset(seed=seed)
    texts, info = [], {"success": False}
    for _ in range(max_steps):
        text = oracle.act_text(env.unwrapped.get_state())
        texts.append(text)
        _, _, terminated, truncated, info = env.step(codec.decode(text))
        if terminated or truncated:
            break
    env.close()
    return bool(info["success"]), texts


@pytest.mark.parametrize("family", FAMILIES)
def test_oracle_solves_fixed_seeds(family):
    wins = [_rollout(family, seed, Oracle())[0] for seed in range(6)]
    assert sum(wins) >= 5, f"{family}: {wins}"


def test_oracle_actions_are_valid_text_and_deterministic():
    ok1, a = _rollout("block2block", 3, Oracle())
    ok2, b = _rollout("block2block", 3, Oracle())
    assert a == b
    for text in a:
        assert codec.parse(text).shape == (2,)


def test_oracle_is_stateless():
    """The same state gives the same action whatever the oracle saw before."""
    env = gym.make(langtable.ENV_ID, task="separate", blocks="block8")
    env.reset(seed=1)
    seasoned = Oracle()
    for _ in range(5):
        env.step(codec.from_bins(seasoned.act(env.unwrapped.get_state())))
    state = env.unwrapped.get_state()
    assert seasoned.act(state).tolist() == Oracle().act(state).tolist()


def test_noise_is_seeded():
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block8")
    env.reset(seed=0)
    s = env.unwrapped.get_state()
    a = [Oracle(noise=0.01, seed=7).act(s).tolist() for _ in range(2)]
    assert a[0] == a[1]


def test_plan_goes_around_a_disc_and_straight_when_free():
    start, goal = np.array([0.3, -0.1]), np.array([0.3, 0.1])
    free = plan_next(start, goal, np.array([[0.5, 0.0]]), np.array([0.03]))
    assert np.allclose(free, goal)
    way = plan_next(start, goal, np.array([[0.3, 0.0]]), np.array([0.03]))
    assert abs(way[0] - 0.3) > 0.03  # steps sideways around the disc


def test_noise_perturbs_the_executed_action_but_never_the_label():
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block8")
    env.reset(seed=2)
    s = env.unwrapped.get_state()
    noisy = Oracle(noise=0.02, seed=3)
    pairs = [noisy.act_and_label(s) for _ in range(20)]
    clean = Oracle().act(s).tolist()
    assert all(label.tolist() == clean for _, label in pairs)
    assert any(executed.tolist() != clean for executed, _ in pairs)
