"""Batching logic of eval/rollout.py on a tiny fake env whose episodes end at different steps.

The real-env versions of these checks are in test_eval.py; this one isolates the scheduler:
continuous batching (policies with reset_slots) and waves (policies without) must both give
every episode exactly the actions a one-env rollout gives it.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from eval import rollout as R
from eval.metrics import markdown_table, summarize, wilson
from eval.policies import RandomPolicy, reset_policy
from langtable.tasks import Task


class FakeEnv:
    """Episode length 1..11 steps from the seed; success iff the summed x action is positive."""

    def __init__(self, family: str, cfg: R.EnvConfig):
        self.family, self.max_steps, self.unwrapped = family, cfg.max_steps, self

    def reset(self, seed=None, options=None):
        rng = np.random.default_rng(seed)
        self.seed, self.length, self.t = seed, int(rng.integers(1, 12)), 0
        self.pos = rng.uniform(-1, 1, size=2)
        self.total = np.zeros(2)
        return self._obs(), {}

    def _obs(self):
        return {"rgb": np.full((4, 6, 3), self.t, np.uint8), "effector": self.pos + self.total,
                "effector_target": self.pos + self.total, "instruction": f"{self.family} {self.seed}"}

    def step(self, action):
        self.t += 1
        self.total = self.total + np.asarray(action)
        terminated = self.t >= self.length and self.total[0] > 0
        truncated = not terminated and self.t >= min(self.length, self.max_steps)
        return self._obs(), float(terminated), terminated, truncated, {"success": terminated, "fallen": []}

    @property
    def task(self):  # the block moves with the effector; its goal is far along +x
        return Task("block2absolutelocation", "red_moon", self.family, goal=(9.0, 0.0))

    def positions(self):
        return {"red_moon": self.pos + self.total}

    def get_state(self):
        return {"objects": [], "effector": (self.pos + self.total).tolist(), "task": {"seed": self.seed}, "step": self.t}

    def render(self):
        return np.full((8, 12, 3), 10 * self.t % 256, np.uint8)

    def close(self):
        pass


class CountingPolicy:
    """Stateful: its action depends on how many steps this slot has seen since its reset and on
    the instruction, and it checks the slot shows one episode between resets. `slots=False`
    hides reset_slots, forcing waves."""

    def __init__(self):
        self.count: list[int] = []
        self.instr: list[str | None] = []

    def reset(self, n):
        self.count, self.instr = [0] * n, [None] * n

    def __call__(self, obs, states):
        out = []
        for i, ins in enumerate(obs["instruction"]):
            assert self.instr[i] in (None, ins), "a slot mixed two episodes without a reset"
            self.instr[i] = ins
            self.count[i] += 1
            out.append([((zlib.crc32(ins.encode()) % 7) - 3 + self.count[i]) * 0.005, 0.005 * (self.count[i] % 3 - 1)])
        return np.asarray(out)


class SlotCountingPolicy(CountingPolicy):
    def reset_slots(self, slots, seeds):
        for i in slots:
            self.count[i], self.instr[i] = 0, None


@pytest.fixture
def fake_env(monkeypatch):
    monkeypatch.setattr(R, "make_env", FakeEnv)


SPECS = R.episode_specs(["a", "b"], seeds=2, episodes=6)


@pytest.mark.parametrize("make", [RandomPolicy, CountingPolicy, SlotCountingPolicy])
def test_vector_equals_single_env_with_ragged_episodes(fake_env, make):
    cfg = R.EnvConfig(max_steps=9)
    single = R.rollout(make(), SPECS, cfg, num_envs=1, progress=False)
    assert len({r.steps for r in single}) > 3  # episodes really end at different times
    for n in (3, 5, 24):
        batched = R.rollout(make(), SPECS, cfg, num_envs=n, progress=False)
        assert [r.to_dict() for r in batched] == [r.to_dict() for r in single]


def test_every_episode_yielded_once_and_steps_bounded(fake_env):
    runner = R.BatchRollout(SlotCountingPolicy(), R.EnvConfig(max_steps=4), num_envs=4, progress=False)
    keys = [(r.family, r.seed, r.episode, r.steps) for r in runner.run(SPECS)]
    assert sorted(k[:3] for k in keys) == sorted(s.key for s in SPECS)
    assert all(1 <= k[3] <= 4 for k in keys)
    assert runner.stats.env_steps == sum(k[3] for k in keys)


def test_env_seed_depends_on_episode_identity_only():
    assert R.env_seed("separate", 1, 7) == R.env_seed("separate", 1, 7)
    seeds = {R.env_seed(f, s, e) for f in ("a", "b") for s in range(3) for e in range(50)}
    assert len(seeds) == 300
    assert R.env_seed("separate", 1, 7) == 2954359498  # fixed forever: results files name it


def test_random_policy_per_episode_seeding():
    p, q = RandomPolicy(seed=3), RandomPolicy(seed=3)
    reset_policy(p, [11, 12])
    reset_policy(q, [12])
    obs2, obs1 = {"instruction": ["x", "y"]}, {"instruction": ["y"]}
    a, b = p(obs2, None), q(obs1, None)
    assert np.array_equal(a[1], b[0])
    assert np.all(np.abs(a) <= 0.05) and np.allclose(a / 0.005, np.round(a / 0.005))
    p.reset(4)  # no seeds: each slot still draws its own stream, reproducibly
    unseeded = np.stack([p({"instruction": ["x"] * 4}, None) for _ in range(6)], axis=1)  # (4, 6, 2)
    assert len({u.tobytes() for u in unseeded}) == 4
    q.reset(4)
    assert np.array_equal(np.stack([q({"instruction": ["x"] * 4}, None) for _ in range(6)], axis=1), unseeded)


def test_policy_bad_action_shape_is_an_error(fake_env):
    class Bad:
        def reset(self, n):
            pass

        def __call__(self, obs, states):
            return np.zeros((1, 3))

    with pytest.raises(ValueError, match="shape"):
        R.rollout(Bad(), SPECS[:2], R.EnvConfig(), num_envs=2, progress=False)

    class Bins(Bad):  # the oracle's integer bins returned as the action: 5 cm steps, silently, before
        def __call__(self, obs, states):
            return np.full((len(obs["instruction"]), 2), -7, np.int64)

    with pytest.raises(ValueError, match="int64 actions, which look like action bins"):
        R.rollout(Bins(), SPECS[:2], R.EnvConfig(), num_envs=2, progress=False)


def test_wilson_and_seed_std():
    lo, hi = wilson(45, 50)
    assert 0.78 < lo < 0.80 and 0.95 < hi < 0.97  # textbook values 0.786, 0.957
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == pytest.approx(1.0)
    eps = [{"family": "a", "seed": s, "episode": e, "success": e < k, "steps": 10 + e}
           for s, k in enumerate((2, 3, 4)) for e in range(5)]
    summ = summarize(eps, ["a"], range(3))
    fam = summ["families"]["a"]
    assert fam["successes"] == 9 and fam["episodes"] == 15
    assert fam["mean"] == pytest.approx(0.6) and fam["std"] == pytest.approx(0.2)
    assert summ["overall"]["mean"] == pytest.approx(0.6)
    eps[0]["fallen"] = ["red_moon", "blue_cube"]  # records without the key count as none fallen
    summ = summarize(eps, ["a"], range(3))
    assert summ["families"]["a"]["fallen_per_episode"] == pytest.approx(2 / 15)
    assert summ["overall"]["fallen_per_episode"] == pytest.approx(2 / 15)
    assert markdown_table(summ).splitlines()[-1].endswith("| 0.13 |")
