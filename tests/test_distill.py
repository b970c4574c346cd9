"""Distillation from a state-BC teacher (`langtable train --distill`): the loader's scenes, the
teacher's distributions, the soft-target loss and a short training run that resumes."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from data import generate as gen
from data.loader import CotrainLoader
from langtable import codec
from model import state_bc
from model.tokenizer import Tokenizer
from model.train import TrainConfig, encode_examples, loss_fn, to_device, train
from model.vla import init_params, preset

WEIGHTS = {"action": 0.7, "position": 0.3}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill_data")
    cfg = gen.GenConfig(episodes=24, tasks=("block2block", "separate"), blocks="block4", seed=5,
                        shard_size=8, max_steps=40)
    gen.generate(root, cfg, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def teacher_dir(data, tmp_path_factory):
    x, bins, val = state_bc.dataset_features(data)
    params = state_bc.train(state_bc.StateBCConfig(steps=200, batch=128), x, bins, log=None)
    out = tmp_path_factory.mktemp("teacher")
    state_bc.save(out, params, {"config": dataclasses.asdict(state_bc.StateBCConfig(steps=200))})
    return out


@pytest.fixture(scope="module")
def tok():
    return Tokenizer.build()


def _batches(data, scenes: bool, n: int = 3, prefetch: bool = False):
    loader = CotrainLoader(data, WEIGHTS, batch_size=16, seed=1, scenes=scenes, prefetch=prefetch)
    return [loader.next_batch() for _ in range(n)]


def test_scenes_leave_the_stream_alone_and_hold_each_action_state(data):
    plain, with_scenes = _batches(data, False), _batches(data, True, prefetch=True)
    # a restored loader with scenes continues the same stream, scenes included
    loader = CotrainLoader(data, WEIGHTS, batch_size=16, seed=1, scenes=True)
    loader.next_batch()
    again = CotrainLoader(data, WEIGHTS, batch_size=16, seed=1, scenes=True).restore(loader.state())
    for x, y in zip(with_scenes[1:], (again.next_batch(), again.next_batch()), strict=True):
        assert x["target"] == y["target"]
        assert all((s is None and t is None) or np.array_equal(s.positions[s.task.block], t.positions[t.task.block])
                   for s, t in zip(x["scene"], y["scene"], strict=True))
    for a, b in zip(plain, with_scenes, strict=True):
        assert a["prompt"] == b["prompt"] and a["target"] == b["target"]
        np.testing.assert_array_equal(a["frames"], b["frames"])
        assert "scene" not in a and len(b["scene"]) == len(b["task"])
        for task, scene in zip(b["task"], b["scene"], strict=True):
            assert (scene is None) == (task != "action")
    # each scene is a state of the dataset: its features are one of dataset_features' rows,
    # and that row's stored label is the example's target
    x, bins, _ = state_bc.dataset_features(data)
    rows = [(s, t) for b in with_scenes for s, t in zip(b["scene"], b["target"], strict=True) if s is not None]
    assert rows
    for s, target in rows:
        f = state_bc.features(s.effector, s.target, s.positions, s.task)
        hit = np.flatnonzero(np.abs(x - f).max(1) < 1e-6)
        assert hit.size and any(np.array_equal(bins[i], codec.parse(target)) for i in hit)


def test_teacher_distributions_match_the_policy(data, teacher_dir):
    teacher = state_bc.Teacher(teacher_dir)
    scenes = [s for b in _batches(data, True) for s in b["scene"]]
    probs, has = teacher(scenes)
    assert probs.shape == (len(scenes), 2, len(codec.VALUES)) and has.tolist() == [s is not None for s in scenes]
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
    x = np.stack([state_bc.features(s.effector, s.target, s.positions, s.task) for s in scenes if s is not None])
    np.testing.assert_array_equal(probs[has].argmax(-1) - codec.N, state_bc.predict(teacher.params, x))
    with pytest.raises(ValueError, match="not a readable state-BC policy"):
        state_bc.Teacher(data)


def test_soft_targets_mix_teacher_and_label_and_one_hot_equals_hard(data, tok):
    raw = _batches(data, True, 1)[0]
    cfg = preset("tiny").replace(vocab_size=len(tok))
    has = np.array([s is not None for s in raw["scene"]])
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(len(codec.VALUES)), size=(len(has), 2)).astype(np.float32)
    out = encode_examples(tok, cfg, raw["prompt"], raw["target"], (probs, has), soft_weight=0.25)
    assert out["soft_on"].sum() == 2 * has.sum()
    for r in np.flatnonzero(has):
        at = np.flatnonzero(out["soft_on"][r])
        hard = codec.parse(raw["target"][r]) + codec.N
        want = 0.25 * probs[r]
        want[[0, 1], hard] += 0.75
        np.testing.assert_allclose(out["soft"][r, at], want, rtol=1e-6)
        # the soft positions are the two integer tokens of the answer
        np.testing.assert_array_equal(out["targets"][r, at], np.asarray(tok.action_ids)[hard])
    # a teacher that is sure of the stored label gives exactly the hard loss
    onehot = np.zeros_like(probs)
    for r in np.flatnonzero(has):
        onehot[r, [0, 1], codec.parse(raw["target"][r]) + codec.N] = 1.0
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    params = init_params(cfg, 0)
    hard = loss_fn(params, cfg, to_device(tok, cfg, raw, mesh))[0]
    soft = loss_fn(params, cfg, to_device(tok, cfg, {**raw, "soft": (onehot, has)}, mesh))[0]
    spread = loss_fn(params, cfg, to_device(tok, cfg, {**raw, "soft": (probs, has)}, mesh))[0]
    np.testing.assert_allclose(float(soft), float(hard), rtol=1e-6)
    assert abs(float(spread) - float(hard)) > 1e-3
    with pytest.raises(ValueError, match="needs a single action"):
        i = int(np.flatnonzero(~has)[0])
        encode_examples(tok, cfg, raw["prompt"], raw["target"], (probs, np.arange(len(has)) == i))


def test_distilled_run_trains_resumes_and_refuses_another_teacher(data, teacher_dir, tmp_path, tok, monkeypatch):
    from model import train as train_mod
    from model.state_bc import Teacher

    tcfg = TrainConfig(steps=4, batch=8, lr=3e-3, warmup=1, log_every=2, eval_every=4,
                       ckpt_every=2, eval_batches=0, distill=str(teacher_dir), distill_weight=0.75)
    batches, real = [], train_mod.to_device

    def recorded(tok_, cfg_, raw, mesh, weight=1.0):
        batches.append((raw, weight))
        return real(tok_, cfg_, raw, mesh, weight)

    monkeypatch.setattr(train_mod, "to_device", recorded)

    def make(split, seed):
        return CotrainLoader(data, WEIGHTS, batch_size=8, seed=seed, split=split,
                             history=False, scenes=split == "train", prefetch=False)

    cfg = preset("tiny").replace(history=False)
    res = train(cfg, tcfg, tmp_path / "run", make, tok=tok, progress=False)
    # every training batch carries the teacher's distributions at its true scenes, and the weight
    assert len(batches) == 4
    teacher = Teacher(str(teacher_dir))
    for raw, weight in batches:
        probs, has = teacher(raw["scene"])
        np.testing.assert_array_equal(raw["soft"][0], probs)
        np.testing.assert_array_equal(raw["soft"][1], has)
        assert has.any() and weight == 0.75
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert res["step"] == 4 and {r["task"] for r in rows} == {"action", "position"}
    assert all(np.isfinite(r["loss"]) for r in rows)
    moved = tmp_path / "teacher_copy"  # the same file elsewhere: the same teacher
    shutil.copytree(teacher_dir, moved)
    more = train(cfg, dataclasses.replace(tcfg, steps=6, distill=str(moved)), tmp_path / "run", make, tok=tok,
                 progress=False)
    assert more["step"] == 6
    x, bins, _ = state_bc.dataset_features(data)
    other = tmp_path / "other_teacher"
    state_bc.save(other, state_bc.train(state_bc.StateBCConfig(steps=20, batch=64, seed=1), x, bins, log=None),
                  {"config": {}})
    for change in ({"distill": ""}, {"distill": str(other)}, {"distill_weight": 0.5}):
        with pytest.raises(ValueError, match="a distillation run resumes only with the same teacher"):
            train(cfg, dataclasses.replace(tcfg, steps=8, **change), tmp_path / "run", make, tok=tok,
                  progress=False)
    # a run from before --distill (no "teacher" in its config) resumes without one
    plain = dataclasses.replace(tcfg, distill="")
    train(cfg, plain, tmp_path / "plain", make, tok=tok, progress=False)
    conf = json.loads((tmp_path / "plain" / "config.json").read_text())
    del conf["teacher"]
    (tmp_path / "plain" / "config.json").write_text(json.dumps(conf))
    assert train(cfg, dataclasses.replace(plain, steps=6), tmp_path / "plain", make, tok=tok, progress=False)["step"] == 6
    with pytest.raises(ValueError, match="no teacher"):
        train(cfg, dataclasses.replace(tcfg, steps=8), tmp_path / "plain", make, tok=tok, progress=False)
    with pytest.raises(ValueError, match="needs the loader's scenes"):
        train(cfg, tcfg, tmp_path / "noscenes", lambda split, seed: CotrainLoader(
            data, WEIGHTS, batch_size=8, seed=seed, split=split, history=False, prefetch=False),
            tok=tok, progress=False)
    for bad, match in ((dataclasses.replace(tcfg, distill_weight=0.0), "share of the target"),
                       (dataclasses.replace(tcfg, distill=str(data)), "not a readable state-BC")):
        with pytest.raises(ValueError, match=match):
            train(cfg, bad, tmp_path / "bad", make, tok=tok, progress=False)
    with pytest.raises(ValueError, match="chunk=1 and no plan"):
        train(cfg.replace(chunk=2), tcfg, tmp_path / "bad2", make, tok=tok, progress=False)
