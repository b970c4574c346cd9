"""model.state_bc: features, training on generated oracle data, saving, and the eval policy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data import generate as gen
from data import prompts
from eval import policies
from eval.rollout import EnvConfig, episode_specs, rollout
from langtable import codec
from langtable.tasks import Task
from model import state_bc


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sbc_data")
    cfg = gen.GenConfig(episodes=24, tasks=("block2block", "separate"), blocks="block4", seed=3,
                        obs_size=(24, 32), shard_size=8, max_steps=60)
    gen.generate(root, cfg, workers=1, progress=False)
    return root


def test_features_are_relative_and_padded():
    task = Task(family="block2block", block="red_moon", instruction="push the red moon to the blue cube",
                goal=(0.4, 0.1), target="blue_cube", target_start=(0.4, 0.1))
    pos = {"red_moon": np.array([0.3, 0.0]), "blue_cube": np.array([0.4, 0.1])}
    f = state_bc.features(np.array([0.35, -0.05]), np.array([0.36, -0.05]), pos, task) / state_bc.FEATURE_SCALE
    assert f.shape == (8 + 2 * state_bc.NEIGHBOURS,) and f.dtype == np.float32
    np.testing.assert_allclose(f[2:4], [0.01, 0.0], atol=1e-7)  # target - arm
    np.testing.assert_allclose(f[4:6], [-0.05, 0.05], atol=1e-7)  # block - arm
    np.testing.assert_allclose(f[6:8], [0.1, 0.1], atol=1e-7)  # goal (the target's centre) - block
    np.testing.assert_allclose(f[8:10], [0.1, 0.1], atol=1e-7)  # the one neighbour, then zeros
    assert not f[10:].any()


def test_each_steps_features_are_those_of_the_state_its_action_was_taken_in(data):
    """Replayed from its initial state, the first solved episode's rows are the states before
    each stored action, paired with that action (not the next frame's state)."""
    from data import store
    from langtable.env import LanguageTableEnv

    x, bins, _ = state_bc.dataset_features(data)
    man = store.load_manifest(data)
    shard = store.read_shard(data, 0, man["shards"]["0"], manifest=man)
    e = next(i for i, m in enumerate(shard.episodes_meta) if m["success"])
    ep = shard.episode(e)
    env = LanguageTableEnv(task=ep.family, blocks=man["args"]["blocks"], obs_size=tuple(man["args"]["obs_size"]))
    env.reset(options={"state": ep.initial_state})
    for t, a in enumerate(ep.action):
        np.testing.assert_allclose(x[t], state_bc.state_features(env.unwrapped.get_state()), atol=1e-5)
        assert (bins[t] == a).all()
        env.step(codec.from_bins(a.astype(np.int64)))
    env.close()


def test_trains_saves_and_acts_in_the_env(data, tmp_path):
    x, bins, val = state_bc.dataset_features(data)
    assert len(x) == len(bins) == len(val) and x.shape[1] == 8 + 2 * state_bc.NEIGHBOURS
    assert np.abs(bins).max() <= codec.N
    cfg = state_bc.StateBCConfig(steps=300, batch=128)
    params = state_bc.train(cfg, x, bins, log=None)
    fit = np.abs(state_bc.predict(params, x) - bins).mean()
    assert fit < 0.6 * np.abs(bins).mean()  # far better than answering "0 0" on its own data
    state_bc.save(tmp_path / "p", params, {"config": {"steps": 300}})
    assert json.loads((tmp_path / "p" / state_bc.CONFIG_FILE).read_text())["config"]["steps"] == 300
    pol = policies.make_policy(str(tmp_path / "p"))
    assert isinstance(pol, state_bc.StateBCPolicy) and pol.needs_states
    assert pol.state_only and policies.make_policy("oracle").state_only  # --label-with takes them
    specs = episode_specs(["separate"], 1, 2)
    res = list(rollout(pol, specs, EnvConfig(blocks="block4", max_steps=5, obs_size=(24, 32)),
                       num_envs=2, progress=False))
    assert len(res) == 2
    with pytest.raises(ValueError, match="needs the scene states"):
        pol({}, None)
    with pytest.raises(ValueError, match="takes no options"):
        policies.make_policy(str(tmp_path / "p"), execute=2)


def test_a_broken_save_is_a_clear_error(tmp_path):
    (tmp_path / state_bc.CONFIG_FILE).write_text("{}")
    with pytest.raises(ValueError, match="not a readable state-BC policy"):
        policies.make_policy(str(tmp_path))


def test_a_save_killed_over_an_older_one_does_not_look_complete(tmp_path, monkeypatch):
    import jax.numpy as jnp

    from data import store

    old = [(jnp.ones((22, 4)), jnp.zeros(4))]
    state_bc.save(tmp_path, old, {"config": {"features": "full"}})
    assert state_bc.is_state_bc(tmp_path)
    real, writes = store.atomic_write, []

    def killed_after_the_params(path, data):
        writes.append(path.name)
        if path.name == state_bc.CONFIG_FILE:
            raise KeyboardInterrupt  # the kill, between the two writes
        real(path, data)

    monkeypatch.setattr(store, "atomic_write", killed_after_the_params)
    with pytest.raises(KeyboardInterrupt):
        state_bc.save(tmp_path, [(jnp.ones((4, 4)), jnp.zeros(4))], {"config": {"features": "plan_relative"}})
    assert writes == [state_bc.PARAMS_FILE, state_bc.CONFIG_FILE]
    assert not state_bc.is_state_bc(tmp_path)  # not the old config beside the new parameters


def test_plan_features_are_the_plan_integers(data, tmp_path):
    task = Task(family="block2block", block="red_moon", instruction="push the red moon to the blue cube",
                goal=(0.4, 0.1), target="blue_cube", target_start=(0.4, 0.1))
    pos = {"red_moon": np.array([0.3, 0.0]), "blue_cube": np.array([0.4, 0.1])}
    arm = np.array([0.36, -0.06])
    rel = state_bc.features(arm, arm, pos, task, "plan_relative")
    np.testing.assert_allclose(rel * 10, [-2, 2, 3, 3])  # block - arm, goal - block, in 3 cm steps
    ab = state_bc.features(arm, arm, pos, task, "plan_absolute")
    assert ab.shape == (6,)
    want = prompts.plan_answer(pos["red_moon"], pos["blue_cube"], arm, "absolute").split(" ")
    np.testing.assert_allclose(ab * 10, [*map(int, want), *prompts.position_cell(arm)])
    with pytest.raises(ValueError, match="unknown state-BC features"):
        state_bc.features(arm, arm, pos, task, "pixels")
    x, bins, _ = state_bc.dataset_features(data, "plan_relative")
    assert x.shape[1] == 4
    cfg = state_bc.StateBCConfig(steps=50, batch=64, features="plan_relative")
    state_bc.save(tmp_path / "p", state_bc.train(cfg, x, bins, log=None), {"config": {"features": "plan_relative"}})
    pol = policies.make_policy(str(tmp_path / "p"))
    res = list(rollout(pol, episode_specs(["separate"], 1, 1), EnvConfig(blocks="block4", max_steps=3, obs_size=(24, 32)),
                       num_envs=1, progress=False))
    assert pol.kind == "plan_relative" and len(res) == 1


def test_hidden_widths_are_checked(capsys):
    with pytest.raises(SystemExit):
        state_bc.main(["--data", "x", "--out", "y", "--hidden", "64,zero"])
    assert "--hidden must be positive integers" in capsys.readouterr().err


def test_data_of_validation_episodes_only_is_refused_by_name(tmp_path, capsys):
    ds = tmp_path / "val_only"  # episode 70 is a validation episode (data.loader.is_val), alone in its shard
    assert gen.main(["--out", str(ds), "--episodes", "71", "--shards", "70:71", "--shard-size", "1",
                     "--tasks", "block2block", "--blocks", "block4", "--obs-size", "24x32", "--keep-failed",
                     "--max-steps", "200", "--workers", "1", "--quiet"]) == 0
    with pytest.raises(SystemExit) as e:
        state_bc.main(["--data", str(ds), "--out", str(tmp_path / "sbc"), "--steps", "5"])
    assert e.value.code == 2 and "are in held-out (validation) episodes, none to train on" in capsys.readouterr().err


def test_the_cli_records_its_held_out_figures(tmp_path):
    data = tmp_path / "ds"  # enough episodes that some are validation ones (70, 75, 76, 84, 85)
    gen.generate(data, gen.GenConfig(episodes=90, tasks=("separate",), blocks="block4", seed=3, obs_size=(24, 32),
                                     shard_size=30, max_steps=60), workers=1, progress=False)
    assert state_bc.main(["--data", str(data), "--out", str(tmp_path / "p"), "--steps", "30"]) == 0
    held = json.loads((tmp_path / "p" / state_bc.CONFIG_FILE).read_text())["held_out"]
    x, bins, val = state_bc.dataset_features(data)
    assert val.any() and held["steps"] == int(val.sum())
    params, _ = state_bc.load(tmp_path / "p")
    pred = state_bc.predict(params, x[val])
    assert held["l1_bins"] == pytest.approx(float(np.abs(pred - bins[val]).mean()))
    assert held["exact"] == pytest.approx(float((pred == bins[val]).all(1).mean()))
    assert 1 / 21 <= held["p_argmax"] <= 1 and 0 <= held["entropy_nats"] <= np.log(21)
