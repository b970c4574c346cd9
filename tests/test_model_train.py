"""Training, checkpoints, resumption, NaN stop, data parallelism and the policy (tiny preset)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data import prompts
from langtable import codec, objects
from model import checkpoint as ckpt_lib
from model.policy import VLAPolicy, load_policy
from model.tokenizer import Tokenizer
from model.train import (
    NonFiniteLoss,
    TrainConfig,
    evaluate,
    loss_fn,
    make_eval_step,
    to_device,
    train,
)
from model.vla import init_params, param_shapes, preset

sys.path.insert(0, str(Path(__file__).parent))
from model_fakes import FakeLoader, examples, noisy_params  # noqa: E402

TCFG = TrainConfig(steps=8, batch=8, lr=3e-3, warmup=2, log_every=4, eval_every=8,
                   eval_batches=1, ckpt_every=4)


@pytest.fixture(scope="module")
def tok():
    return Tokenizer.build()


def _factory(kill_after=None):
    def make(split, seed):
        loader = FakeLoader(8, seed)
        if kill_after is None or split != "train":
            return loader
        return _Killed(loader, kill_after)
    return make


class _Killed:
    """Wraps a loader: raises KeyboardInterrupt on batch `after` + 1, like a kill mid-run."""

    def __init__(self, loader, after):
        self.loader, self.after = loader, after

    def state(self):
        return self.loader.state()

    def restore(self, s):
        self.loader.restore(s)

    def __iter__(self):
        for i, b in enumerate(self.loader):
            if i == self.after:
                raise KeyboardInterrupt
            yield b


def _leaves(params):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


@pytest.fixture(scope="module")
def run(tmp_path_factory, tok):
    out = tmp_path_factory.mktemp("run")
    res = train(preset("tiny"), TCFG, out, _factory(), tok=tok, progress=False)
    return out, res


def test_training_lowers_loss_and_writes_metrics(run, tok):
    out, res = run
    cfg = res["cfg"]
    batch = next(iter(FakeLoader(8, 99)))
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    arrays = to_device(tok, cfg, batch, mesh)
    fresh = init_params(cfg, TCFG.seed)
    before = float(jax.jit(lambda p, b: loss_fn(p, cfg, b)[0])(fresh, arrays))
    after = float(jax.jit(lambda p, b: loss_fn(p, cfg, b)[0])(res["params"], arrays))
    assert after < before - 0.5
    # every example weighs the same, whatever its answer's length (an instruction against "3 4"):
    # the loss is the mean of per-example means, not a mean over all answer tokens
    loss, (per_ex, _, count) = jax.jit(lambda p, b: loss_fn(p, cfg, b))(fresh, arrays)
    per_ex, count = np.asarray(per_ex), np.asarray(count)
    assert len(set(count.tolist())) > 1 and float(loss) == pytest.approx(per_ex.mean(), rel=1e-6)
    assert abs(per_ex.mean() - (per_ex * count).sum() / count.sum()) > 1e-3
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train_tasks = {r["task"] for r in rows if r["split"] == "train"}
    assert train_tasks == set(prompts.TASKS)
    val = {r["task"]: r for r in rows if r["split"] == "val"}
    assert {"loss", "token_acc", "exact", "l1_bins"} <= set(val["action"])
    assert (out / "curves.png").stat().st_size > 1000
    assert ckpt_lib.Checkpointer(out).latest_step() == 8
    devices = json.loads((out / "config.json").read_text())["devices"]
    assert devices.startswith(f"{len(jax.devices())} x ")  # for the curve's axis


def test_drawing_the_curves_is_left_out_of_the_rate_and_throttled(tmp_path, tok, monkeypatch):
    """On a fake clock (each batch takes 0.1 s, a draw of curves.png 30 s): the logged
    examples/s is the steps' alone, curves.png is not redrawn at every log step (PLOT_EVERY_S),
    and the last step always redraws it."""
    from types import SimpleNamespace

    from model import train as train_mod

    clock = SimpleNamespace(t=0.0)
    monkeypatch.setattr(train_mod, "time", SimpleNamespace(perf_counter=lambda: clock.t))
    drawn = []

    def slow_plot(metrics_path, out_png):
        drawn.append(1)
        clock.t += 30.0
        Path(out_png).write_bytes(b"png")

    class Timed(FakeLoader):
        def __iter__(self):
            for batch in super().__iter__():
                clock.t += 0.1
                yield batch

    monkeypatch.setattr(train_mod, "plot_curves", slow_plot)
    tcfg = dataclasses.replace(TCFG, steps=6, log_every=1, eval_batches=0, ckpt_every=6)
    train(preset("tiny"), tcfg, tmp_path, lambda split, seed: Timed(8, seed), tok=tok, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    rates = {r["step"]: r["examples_per_s"] for r in rows if r["split"] == "train"}
    # a row at step n logs the rate its last step (index n - 1) applied, not the next one's
    schedule = train_mod.lr_schedule(tcfg)
    assert {r["step"]: r["lr"] for r in rows} == {n: pytest.approx(float(schedule(n - 1))) for n in range(1, 7)}
    assert drawn == [1, 1]  # step 1 (the first log) and the last: 0.5 s of steps between, not 30
    # 8 examples in 0.1 s at every step; with the draw counted, step 2 would log 8 / 30.1
    assert rates == {n: pytest.approx(80.0) for n in range(1, 7)}


def test_counterfactual_examples_are_scored_as_actions(run, tok):
    """evaluate() gives the counterfactual task (an action prompt, an action answer) the
    action's exact match and L1 in bins, and the other tasks only their exact match."""
    _, res = run
    rows, frames = examples()
    raw = {"frames": frames, "prompt": [r[1] for r in rows], "target": [r[2] for r in rows],
           "task": [r[0] for r in rows]}
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    out = evaluate(res["params"], res["cfg"], tok, make_eval_step(res["cfg"]), [raw], mesh)
    assert {"exact", "l1_bins"} <= set(out["counterfactual"]) and {"exact", "l1_bins"} <= set(out["action"])
    assert "l1_bins" not in out["goal"] and out["counterfactual"]["n"] == 1


def test_bf16_matmuls_train_like_float32(run, tmp_path, tok):
    """`--set matmul_dtype=bfloat16` trains the same parameters: the same 8 steps lower the loss,
    to within 1% of the float32 run's, and the checkpoint reloads as bfloat16."""
    cfg = preset("tiny", matmul_dtype="bfloat16")
    res = train(cfg, TCFG, tmp_path / "bf16", _factory(), tok=tok, progress=False)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    arrays = to_device(tok, res["cfg"], next(iter(FakeLoader(8, 99))), mesh)

    def loss(p, c):
        return float(jax.jit(lambda p, b: loss_fn(p, c, b)[0])(p, arrays))

    f32 = run[1]
    before = loss(init_params(res["cfg"], TCFG.seed), res["cfg"])
    after, ref = loss(res["params"], res["cfg"]), loss(f32["params"], f32["cfg"])
    assert after < before - 0.5
    assert abs(after - ref) < 0.01 * ref, (after, ref)
    assert not all(np.array_equal(a, b) for a, b in zip(_leaves(res["params"]), _leaves(f32["params"]),
                                                        strict=True))  # it trained in bfloat16
    assert ckpt_lib.load(tmp_path / "bf16")[1].matmul_dtype == "bfloat16"


def test_killed_run_resumes_at_same_step_and_data(run, tmp_path, tok):
    _, straight = run
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):  # dies while fetching batch 7 (checkpoint at 4)
        train(preset("tiny"), dataclasses.replace(TCFG, eval_batches=0), out,
              _factory(kill_after=6), tok=tok, progress=False)
    assert ckpt_lib.Checkpointer(out).latest_step() == 4
    with (out / "metrics.jsonl").open("a") as f:
        f.write('{"step": 7, "task": "act')  # a kill mid-append leaves a torn last row
    resumed = train(preset("tiny"), dataclasses.replace(TCFG, eval_batches=0), out,
                    _factory(), tok=tok, progress=False)
    assert resumed["step"] == 8
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]  # all parse
    assert max(r["step"] for r in rows) == 8
    for a, b in zip(_leaves(straight["params"]), _leaves(resumed["params"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    meta = ckpt_lib.Checkpointer(out).restore(8, straight["params"], _opt_like(straight))[2]
    assert meta["loader"]["n"] == 8  # the data stream continued where it stopped


def test_a_resume_mid_window_logs_the_rows_of_an_uninterrupted_run(tmp_path, tok):
    """A checkpoint between two log rows: the resumed run's first row averages the whole
    window (the partial sums travel in the checkpoint), not only the steps after the resume."""
    tcfg = dataclasses.replace(TCFG, steps=6, log_every=3, ckpt_every=2, eval_batches=0)
    train(preset("tiny"), tcfg, tmp_path / "straight", _factory(), tok=tok, progress=False)
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):  # dies fetching batch 6: the last checkpoint is step 4
        train(preset("tiny"), tcfg, out, _factory(kill_after=5), tok=tok, progress=False)
    assert ckpt_lib.Checkpointer(out).latest_step() == 4
    train(preset("tiny"), tcfg, out, _factory(), tok=tok, progress=False)

    def rows(d):
        return {(r["step"], r["task"]): r["loss"] for r in map(json.loads, (d / "metrics.jsonl").read_text().splitlines())}
    straight, resumed = rows(tmp_path / "straight"), rows(out)
    assert straight.keys() == resumed.keys() and {k[0] for k in straight} == {3, 6}
    for k, v in straight.items():
        assert resumed[k] == pytest.approx(v, rel=1e-5), k


def _opt_like(res):
    from model.train import make_optimizer

    return jax.jit(make_optimizer(TCFG.clip, TCFG.weight_decay).init)(res["params"])


def test_nan_loss_stops_and_keeps_last_good_checkpoint(run, tmp_path, tok, monkeypatch):
    import model.train as mt

    out = tmp_path / "nan"
    shutil.copytree(run[0], out)  # a finished 8-step run, checkpoints at 4 and 8
    # the NaN comes from resuming at a NaN learning rate, which a resume normally refuses
    monkeypatch.setattr(mt, "RESUME_FIXED", tuple(k for k in mt.RESUME_FIXED if k != "lr"))
    bad = dataclasses.replace(TCFG, steps=12, lr=float("nan"), eval_batches=0, ckpt_every=2)
    # step 9 turns the parameters into NaN, step 10's loss is NaN: stop before saving step 10
    with pytest.raises(NonFiniteLoss, match=r"loss is nan at step 10.*step 8"):
        train(preset("tiny"), bad, out, _factory(), tok=tok, progress=False)
    assert ckpt_lib.Checkpointer(out).latest_step() == 8


def test_checkpoint_load_export_and_errors(run, tmp_path):
    out, res = run
    params, cfg, tok = ckpt_lib.load(out)
    for a, b in zip(_leaves(params), _leaves(res["params"]), strict=True):
        np.testing.assert_array_equal(a, b)
    exp = ckpt_lib.export(params, cfg, tok, tmp_path / "export", dtype="float16")
    half, cfg2, _ = ckpt_lib.load(exp)
    assert cfg2 == cfg
    for a, b in zip(_leaves(half), _leaves(params), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-4)
    assert (exp / "params.msgpack").stat().st_size < sum(x.nbytes for x in _leaves(params)) / 1.9
    with pytest.raises(ckpt_lib.CheckpointError, match="no such file"):
        ckpt_lib.load(tmp_path / "nowhere")
    blob = (exp / "params.msgpack").read_bytes()
    (exp / "params.msgpack").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ckpt_lib.CheckpointError, match="params.msgpack.*sha256"):
        load_policy(exp)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ckpt_lib.CheckpointError, match="config.json"):
        load_policy(tmp_path / "empty")
    # an export goes only into a new, empty or export folder: with the arguments swapped, an
    # export named as RUN and the run as OUT, the run's config.json was replaced and its weights shadowed
    (exp / "MODEL_CARD.md").write_text("notes")  # an export's own notes, as the shipped folders hold
    ckpt_lib.export(params, cfg, tok, exp, dtype="float32")  # a re-export in place is fine (and mends exp)
    assert ckpt_lib.load(exp)[1] == cfg
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert ckpt_lib.main([str(exp), str(out)]) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    for foreign in ("shards", "ckpt", "results.json", "curve/curve.json"):  # a run's curve/ folder too
        folder = tmp_path / f"not_an_export_{foreign.replace('/', '_')}"
        (folder / foreign).parent.mkdir(parents=True, exist_ok=True)
        (folder / foreign).write_text("x")
        with pytest.raises(ckpt_lib.CheckpointError, match="not an export folder"):
            ckpt_lib.export(params, cfg, tok, folder)
    data = tmp_path / "dataset"  # a manifest that is not an export's
    data.mkdir()
    (data / "manifest.json").write_text('{"fingerprint": "f", "shards": {}}')
    with pytest.raises(ckpt_lib.CheckpointError, match="not an export's"):
        ckpt_lib.export(params, cfg, tok, data)
    killed = tmp_path / "killed"  # a run killed before its first checkpoint: config.json alone
    killed.mkdir()
    (killed / "config.json").write_text("{}")
    with pytest.raises(ckpt_lib.CheckpointError, match="without params.msgpack"):
        ckpt_lib.export(params, cfg, tok, killed)
    with pytest.raises(ValueError, match="is a policy export"):  # nor does a run train into an export
        train(cfg, TrainConfig(steps=1), exp, lambda split, seed: FakeLoader(8, seed), progress=False)
    assert not (exp / ".train.lock").exists()  # refused before the lock: the export is left as it was


def test_an_export_refuses_an_edited_config_or_tokenizer(tmp_path, tok):
    """manifest.json pins config.json and tokenizer.json: an edit that would drop a layer or
    remap an action token is refused; without the pin (an older export) the parameters must
    still be exactly the config's, not a subset of the file's."""
    cfg = preset("tiny", vocab_size=len(tok), layers=2)
    exp = ckpt_lib.export(init_params(cfg), cfg, tok, tmp_path / "exp")
    conf = json.loads((exp / "config.json").read_text())
    (exp / "config.json").write_text(json.dumps({**conf, "model": {**conf["model"], "layers": 1}}))
    with pytest.raises(ckpt_lib.CheckpointError, match="config.json differs from the one exported"):
        ckpt_lib.load(exp)
    manifest = json.loads((exp / "manifest.json").read_text())
    del manifest["config_sha256"]
    (exp / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ckpt_lib.CheckpointError, match="only in the file"):
        ckpt_lib.load(exp)  # flax would have dropped the second block silently
    (exp / "config.json").write_text(json.dumps(conf))
    assert ckpt_lib.load(exp)[1] == cfg
    tok_json = json.loads((exp / "tokenizer.json").read_text())
    # the same content laid out otherwise (a CRLF checkout, an indent) is the same file
    (exp / "tokenizer.json").write_text(json.dumps(tok_json, indent=2).replace("\n", "\r\n"))
    assert ckpt_lib.load(exp)[2].pieces == tok.pieces
    p = tok_json["pieces"]
    i, j = p.index("\u2581-9"), p.index("\u2581-8")
    p[i], p[j] = p[j], p[i]  # "-9" would decode as "-8"
    (exp / "tokenizer.json").write_text(json.dumps(tok_json))
    with pytest.raises(ckpt_lib.CheckpointError, match="tokenizer.json differs"):
        ckpt_lib.load(exp)


_SHARD_SCRIPT = r"""
import json, sys
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
sys.path.insert(0, sys.argv[1])
from model_fakes import FakeLoader
from model.tokenizer import Tokenizer
from model.train import make_step, to_device
from model.vla import init_params, preset
assert len(jax.devices()) == 2, jax.devices()
tok = Tokenizer.build()
cfg = preset("tiny", vocab_size=len(tok))
raw = next(iter(FakeLoader(8, 3)))
out = {}
for name, devs in (("one", jax.devices()[:1]), ("two", jax.devices())):
    mesh = Mesh(np.array(devs), ("data",))
    step, opt = make_step(cfg, mesh)
    rep = NamedSharding(mesh, PartitionSpec())
    params = jax.device_put(init_params(cfg), rep)
    state = jax.device_put(jax.jit(opt.init)(params), rep)
    batch = to_device(tok, cfg, raw, mesh)
    assert len(batch["frames"].sharding.device_set) == len(devs)
    params, state, aux = step(params, state, batch, np.float32(1e-3))
    params, state, aux2 = step(params, state, batch, np.float32(1e-3))
    out[name] = {"loss": float(aux[0]), "loss2": float(aux2[0]), "per_ex": np.asarray(aux[1]).tolist(),
                 "params": [np.asarray(x).ravel()[:50].tolist() for x in jax.tree_util.tree_leaves(params)]}
print(json.dumps(out))
"""


def test_sharded_step_equals_single_device():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    tests = str(Path(__file__).parent)
    root = str(Path(__file__).parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT, tests], env=env, cwd=root,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    one, two = out["one"], out["two"]
    assert one["loss"] == pytest.approx(two["loss"], rel=1e-6)
    np.testing.assert_allclose(one["per_ex"], two["per_ex"], rtol=1e-5)
    assert one["loss2"] == pytest.approx(two["loss2"], rel=1e-5)  # after one update
    # Adam's first step is +-lr where |grad| >> eps; near-zero gradients (summed in another
    # order across devices) move by a small fraction of lr = 1e-3
    for a, b in zip(one["params"], two["params"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


class _CountingDecoder:
    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def __call__(self, frames, texts, forced=None, bias=None):
        self.calls += 1
        self.frames, self.bias = frames, bias
        return self.inner(frames, texts, forced, bias)


def test_escape_samples_only_where_the_arm_came_back(tok):
    """escape: no noise while each arm moves on; an arm back within ESCAPE_RADIUS of a position
    of its last ESCAPE_WINDOW calls gets temperature-scaled Gumbel noise on that call's logits
    (its row only); the draws follow (seed, episode seed), whatever the batch, and a reset slot
    starts over; off by default; bad values are refused."""
    from model.policy import ESCAPE_RADIUS, ESCAPE_WINDOW, PolicyOptionError

    cfg = preset("tiny", vocab_size=len(tok))
    params = noisy_params(cfg)
    frame = np.random.default_rng(0).integers(0, 256, (1, 96, 128, 3), dtype=np.uint8)

    def obs(eff):  # the same frame every call: a greedy policy answers the same every call
        eff = np.asarray(eff, np.float64)
        return {"rgb": np.repeat(frame, len(eff), 0), "effector": eff, "instruction": ["push the red moon left"] * len(eff)}

    greedy = VLAPolicy(params, cfg, tok)
    greedy.reset(2, seeds=[5, 6])
    first = greedy(obs([[0.3, 0.0], [0.3, 0.0]]))
    for _ in range(3):
        np.testing.assert_array_equal(greedy(obs([[0.3, 0.0], [0.3, 0.0]])), first)
    assert greedy.escapes == 0

    pol = VLAPolicy(params, cfg, tok, escape=1e3, seed=1)  # T huge: a near-uniform draw
    pol.decoder = _CountingDecoder(pol.decoder)
    pol.reset(2, seeds=[5, 6])
    moving = lambda t: [0.3, 0.1 * t]  # noqa: E731  (never within ESCAPE_RADIUS of where it was)
    np.testing.assert_array_equal(pol(obs([[0.3, 0.0], moving(0)])), first)  # nothing seen yet
    assert pol.decoder.bias is None
    drawn = []
    for t in range(1, 12):
        a = pol(obs([[0.3, 0.0], moving(t)]))  # env 0 stands still: back where it was
        b = pol.decoder.bias
        assert b.shape == (2, 2, len(tok)) and b[0].any() and not b[1].any()
        np.testing.assert_array_equal(a[1], first[1])  # the moving arm stays greedy
        drawn.append(codec.to_bins(a[0]))
    assert pol.escapes == 11 and len({tuple(d) for d in drawn}) > 3  # sampled, not one answer
    # back after a detour: within the window it counts, beyond it not
    pol.reset(1, seeds=[5])
    path = [[0.3, 0.0]] + [[0.3, 0.01 * (t + 1)] for t in range(ESCAPE_WINDOW)]
    for p in path[:-1]:
        pol(obs([p]))
    assert pol.escapes == 11
    pol(obs([[0.3, 0.0 + ESCAPE_RADIUS / 2]]))  # the first position is still in the window
    assert pol.escapes == 12
    pol.reset(1, seeds=[5])
    for p in path:
        pol(obs([p]))
    pol(obs([[0.3, 0.0]]))  # ESCAPE_WINDOW calls later: forgotten
    assert pol.escapes == 12

    def draws(p, seeds, envs):
        p.reset(len(seeds), seeds=seeds)
        return np.stack([p(obs([[0.3, 0.0]] * len(seeds)))[envs] for _ in range(6)])

    again = VLAPolicy(params, cfg, tok, escape=1e3, seed=1)
    np.testing.assert_array_equal(draws(pol, [5, 6], 0), draws(again, [7, 5], 1))  # same episode, any slot
    assert not np.array_equal(draws(pol, [5], 0), draws(pol, [9], 0))
    assert not np.array_equal(draws(pol, [5], 0), draws(VLAPolicy(params, cfg, tok, escape=1e3, seed=2), [5], 0))
    d5 = draws(pol, [5, 6], 0)
    pol.reset(2, seeds=[8, 8])
    pol(obs([[0.3, 0.0]] * 2))
    pol.reset_slots([0], [5])  # slot 0 starts episode 5 afresh
    np.testing.assert_array_equal(np.stack([pol(obs([[0.3, 0.0]] * 2))[0] for _ in range(6)]), d5)
    pol.reset(2)  # no seeds: the draws follow the slot, so two envs still draw apart
    rows = np.stack([pol(obs([[0.3, 0.0]] * 2)) for _ in range(6)])
    assert not np.array_equal(rows[1:, 0], rows[1:, 1])
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="escape must be finite and >= 0"):
            VLAPolicy(params, cfg, tok, escape=bad)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        VLAPolicy(params, cfg, tok, escape=1.0, seed=-1)
    with pytest.raises(PolicyOptionError, match="needs pick='argmax'"):
        VLAPolicy(params, cfg, tok, escape=1.0, pick="median")
    with pytest.raises(PolicyOptionError, match="escape needs a checkpoint without action chunks"):
        VLAPolicy(noisy_params(c2 := preset("tiny", vocab_size=len(tok), chunk=2, execute=2)), c2, tok, escape=1.0)


def test_policy_chunks_and_previous_frame(tok):
    cfg = preset("tiny", vocab_size=len(tok), chunk=3, execute=2)
    rng = np.random.default_rng(0)
    shapes = param_shapes(cfg)
    params = jax.tree_util.tree_map(lambda s: 0.5 * rng.standard_normal(s.shape).astype(np.float32),
                                    shapes)
    pol = VLAPolicy(params, cfg, tok)
    pol.decoder = _CountingDecoder(pol.decoder)
    pol.reset(2)
    obs = lambda: {"rgb": rng.integers(0, 256, (2, 96, 128, 3), dtype=np.uint8),  # noqa: E731
                   "effector": np.full((2, 2), 0.3), "effector_target": np.full((2, 2), 0.3),
                   "instruction": ["push the red moon to the blue cube", "move the star up"]}
    o0 = obs()
    a = pol(o0)
    assert a.shape == (2, 2) and a.dtype == np.float64
    np.testing.assert_array_equal(pol.decoder.frames[:, 0], o0["rgb"])  # first step: frame twice
    np.testing.assert_array_equal(pol.decoder.frames[:, 1], o0["rgb"])
    for _ in range(3):
        a = pol(obs())
        assert np.all(np.abs(a) <= codec.ACTION_MAX)
        np.testing.assert_array_equal(codec.quantize(a), a)
    assert pol.decoder.calls == 2  # chunks of 3, 2 executed: decode on steps 0 and 2
    with pytest.raises(ValueError, match="reset for 2 envs"):
        pol({**o0, "rgb": o0["rgb"][:1]})
    # history off: every step decodes the current frame twice, whatever came before
    pol = VLAPolicy(params, cfg.replace(chunk=1, execute=1, history=False), tok)
    pol.decoder = _CountingDecoder(pol.decoder)
    pol.reset(2)
    for _ in range(2):
        o = obs()
        pol(o)
        np.testing.assert_array_equal(pol.decoder.frames[:, 0], o["rgb"])
        np.testing.assert_array_equal(pol.decoder.frames[:, 1], o["rgb"])


def test_stick_biases_each_axis_toward_the_previous_action(tok):
    """stick: no bias before an env has acted; then -stick nats per bin from its last action on
    the action integers only; a reset env starts clean; a huge stick repeats the last action."""
    cfg = preset("tiny", vocab_size=len(tok))
    pol = VLAPolicy(noisy_params(cfg), cfg, tok, stick=0.5)
    pol.decoder = _CountingDecoder(pol.decoder)
    pol.reset(2)
    rng = np.random.default_rng(3)
    obs = lambda: {"rgb": rng.integers(0, 256, (2, 96, 128, 3), dtype=np.uint8),  # noqa: E731
                   "effector": np.full((2, 2), 0.3), "instruction": ["push the red moon left"] * 2}
    first = codec.to_bins(pol(obs()))
    assert pol.decoder.bias is None
    pol.reset_env(1)
    pol(obs())
    b = pol.decoder.bias
    assert b.shape == (2, 2, len(tok)) and not b[1].any()
    values = np.array(codec.VALUES)
    for axis in range(2):
        np.testing.assert_allclose(b[0, axis, tok.action_ids], -0.5 * np.abs(values - first[0, axis]))
    assert np.count_nonzero(b[0]) == 2 * 20  # only the action tokens, 0 at the previous value
    sticky = VLAPolicy(noisy_params(cfg), cfg, tok, stick=1e4)
    sticky.reset(2)
    a0 = sticky(obs())
    for _ in range(3):
        np.testing.assert_array_equal(sticky(obs()), a0)
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="stick must be finite and >= 0"):
            VLAPolicy(noisy_params(cfg), cfg, tok, stick=bad)
    # a plan and chunks: only the first action's two integers (after the plan's four) are
    # biased, toward the last action the env executed
    cfg = preset("tiny", vocab_size=len(tok), plan="absolute", chunk=2, execute=2)
    pol = VLAPolicy(noisy_params(cfg), cfg, tok, stick=0.5)
    pol.decoder = _CountingDecoder(pol.decoder)
    pol.reset(2)
    executed = [codec.to_bins(pol(obs())), codec.to_bins(pol(obs()))]
    assert pol.decoder.bias is None and pol.decoder.calls == 1  # the chunk's second action
    pol(obs())
    b = pol.decoder.bias
    assert b.shape == (2, 8, len(tok)) and not b[:, :4].any() and b[:, 4:6].all(axis=0).any()
    assert not b[:, 6:].any()  # the chunk's second action is not biased
    for axis in range(2):
        np.testing.assert_allclose(b[0, 4 + axis, tok.action_ids], -0.5 * np.abs(values - executed[1][0, axis]))


def test_policy_on_live_env(run):
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("langtable.env")
    import langtable  # noqa: F401  (registers the env id)

    out, _ = run
    pol = load_policy(out)
    envs = [gym.make("langtable/LanguageTable-v0", task="block2block", blocks="block4",
                     max_steps=5) for _ in range(2)]
    obs = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
    pol.reset(2)
    for _ in range(3):
        batch = {k: (np.stack([o[k] for o in obs]) if k != "instruction" else [o[k] for o in obs])
                 for k in obs[0]}
        act = pol(batch)
        assert act.shape == (2, 2)
        np.testing.assert_array_equal(codec.quantize(act), act)
        obs = [e.step(a)[0] for e, a in zip(envs, act, strict=True)]
    for e in envs:
        e.close()


def test_load_policy_execute_override(run):
    out, _ = run
    assert load_policy(out).cfg.execute == 1 and load_policy(out, execute=1).cfg.execute == 1
    with pytest.raises(ValueError, match=r"execute must lie in \[1, chunk=1\]"):
        load_policy(out, execute=2)


def test_init_from_starts_a_new_run_from_parameters(run, tmp_path, tok):
    src, res = run
    new = train(preset("tiny"), dataclasses.replace(TCFG, steps=0, eval_batches=0),
                tmp_path / "dagger", _factory(), progress=False, init_from=src)
    for a, b in zip(_leaves(new["params"]), _leaves(res["params"]), strict=True):
        np.testing.assert_array_equal(a, b)
    assert new["tok"].pieces == tok.pieces
    conf = json.loads((tmp_path / "dagger" / "config.json").read_text())
    # where the parameters came from, and which they were (a path may hold others later)
    assert conf["init_from"] == {"path": str(Path(src).resolve()), "step": 8,
                                 "weights": ckpt_lib.fingerprint(res["params"])}
    with pytest.raises(ValueError, match=r"do not fit.*'layers': \(1, 2\)"):
        train(preset("tiny", layers=2), TCFG, tmp_path / "other", _factory(), progress=False,
              init_from=src)
    # options that leave the parameters alone may change: the new run records its own config
    train(preset("tiny", history=False, chunk=2), dataclasses.replace(TCFG, steps=0, eval_batches=0),
          tmp_path / "nohist", _factory(), progress=False, init_from=src)
    model = json.loads((tmp_path / "nohist" / "config.json").read_text())["model"]
    assert model["history"] is False and model["chunk"] == 2
    # a parameter the source lacks starts from its init (num_embed's projection: zeros)
    num = train(preset("tiny", num_embed=True), dataclasses.replace(TCFG, steps=0, eval_batches=0),
                tmp_path / "num", _factory(), progress=False, init_from=src)
    assert not np.any(np.asarray(num["params"]["num_proj"]))
    np.testing.assert_array_equal(num["params"]["embed"]["embedding"], res["params"]["embed"]["embedding"])
    conf = json.loads((tmp_path / "num" / "config.json").read_text())
    assert conf["init_from"]["fresh"] == ["['num_proj']"]


def test_plan_run_scores_the_action_and_the_plan_apart(tmp_path, tok, monkeypatch):
    """With a plan, held-out L1 is over the action part only, plan_l1 over the 4 plan integers."""
    def make(split, seed):
        return FakeLoader(8, seed, plan="absolute")
    res = train(preset("tiny", plan="absolute"), dataclasses.replace(TCFG, steps=4, eval_every=4), tmp_path,
                make, tok=tok, progress=False)
    act = res["val"]["action"]
    assert 0 <= act["l1_bins"] <= 20 and 0 <= act["plan_l1"] < prompts.POS_GRID
    pol = load_policy(tmp_path)
    assert pol.cfg.plan == "absolute"

    class Fixed:  # the decoder's answers, as the grammar shapes them: the plan, then the action
        def __call__(self, frames, texts, forced=None):
            return ["11 2 30 4 5 -6"] * len(texts)
    pol.decoder = Fixed()
    pol.reset(1)
    obs = {"rgb": np.zeros((1, 96, 128, 3), np.uint8), "effector": np.full((1, 2), 0.3),
           "instruction": ["push the red moon to the blue cube"]}
    np.testing.assert_array_equal(pol(obs)[0], codec.decode("5 -6"))
    # the scores with fixed answers: each action example answered with its own target's plan
    # moved by 1, 2, 0, 0 (plan_l1 0.75) and its action moved by +1 on X (l1_bins 0.5)
    import model.train as train_mod

    raw = next(iter(make("val", 12345)))

    def moved(target):
        w = [int(v) for v in target.split(" ")]
        return " ".join(map(str, [w[0] + 1, w[1] + 2, w[2], w[3], w[4] + 1 if w[4] < 10 else w[4] - 1, w[5]]))

    answers = [moved(t) if k in prompts.ACTION_TASKS else t for t, k in zip(raw["target"], raw["task"], strict=True)]

    class Answers:
        def __init__(self, *a, **kw):
            pass

        def __call__(self, frames, texts):
            return answers

    monkeypatch.setattr(train_mod, "Decoder", Answers)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    cfg = res["cfg"]
    out = train_mod.evaluate(res["params"], cfg, res["tok"], train_mod.make_eval_step(cfg), [raw], mesh)["action"]
    assert out["plan_l1"] == pytest.approx(0.75) and out["l1_bins"] == pytest.approx(0.5) and out["exact"] == 0.0


def test_true_plan_policy_hands_the_decoder_the_scene_plan(tok):
    gym = pytest.importorskip("gymnasium")
    import langtable  # noqa: F401  (registers the env id)
    from langtable.env import positions
    from langtable.tasks import Task

    cfg = preset("tiny", vocab_size=len(tok), plan="relative")
    params = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), param_shapes(cfg))
    with pytest.raises(ValueError, match="trained with a plan"):
        VLAPolicy(params, cfg.replace(plan=""), tok, true_plan=True)
    pol = VLAPolicy(params, cfg, tok, true_plan=True)
    assert pol.needs_states
    env = gym.make("langtable/LanguageTable-v0", task="block2block", blocks="block4", max_steps=5)
    obs, _ = env.reset(seed=3)
    pol.reset(1)
    batch = {k: (obs[k][None] if k != "instruction" else [obs[k]]) for k in obs}
    state = env.unwrapped.get_state()
    pol(batch, [state])
    want = prompts.true_plan(Task.from_dict(state["task"]), positions(state), state["effector"], "relative")
    assert pol.last_answers[0].startswith(want + " ")
    with pytest.raises(ValueError, match="needs the scene states"):
        pol(batch, None)
    env.close()


def test_cpu_devices_divide_the_batch(monkeypatch):
    from model import train as train_mod
    from model.train import cpu_devices

    assert cpu_devices(64, 2) == 2
    assert cpu_devices(63, 2) == 1  # an odd batch cannot be split over two devices
    assert cpu_devices(96, 5) == 4
    monkeypatch.setattr(train_mod, "usable_cores", lambda: 6)  # none requested: one per usable core
    assert cpu_devices(96) == 6 and cpu_devices(128) == 4 and cpu_devices(7) == 1


_CPU_DEVICES_SCRIPT = """
import os, sys
from model.train import ONE_THREAD_FLAGS, start_cpu_devices
n = start_cpu_devices(int(sys.argv[1]))
print(n, ONE_THREAD_FLAGS in os.environ.get("XLA_FLAGS", ""))
"""


@pytest.mark.parametrize("flags,want,n", [("", "2 True", 2), ("", "1 False", 1),
                                          ("--xla_force_host_platform_device_count=3", "3 False", 2)])
def test_start_cpu_devices(flags, want, n):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", **({"XLA_FLAGS": flags} if flags else {}))
    root = str(Path(__file__).parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _CPU_DEVICES_SCRIPT, str(n)], env=env, cwd=root,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split("\n")[-2] == want  # a host device count set by the user is kept


_SAVE_ON_TWO_SCRIPT = """
import sys, jax, numpy as np
from jax.sharding import NamedSharding, PartitionSpec
from model import checkpoint
from model.train import make_mesh, make_step
from model.vla import init_params, preset
cfg = preset("tiny", vocab_size=int(sys.argv[2]))
mesh = make_mesh()
assert mesh.size == 2
_, opt = make_step(cfg, mesh)
rep = NamedSharding(mesh, PartitionSpec())
params = jax.device_put(init_params(cfg), rep)
state = jax.device_put(jax.jit(opt.init)(params), rep)
checkpoint.Checkpointer(sys.argv[1]).save(5, params, state, {"step": 5})
np.save(sys.argv[1] + "/first_leaf.npy", np.asarray(jax.tree_util.tree_leaves(params)[0]))
"""


def test_checkpoint_saved_on_two_devices_restores_on_one(tmp_path, tok):
    # a run trained data parallel (langtable train's CPU default) must export and load anywhere
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    root = str(Path(__file__).parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _SAVE_ON_TWO_SCRIPT, str(tmp_path), str(len(tok))],
                       env=env, cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = preset("tiny", vocab_size=len(tok))
    assert len(jax.devices()) == 1
    params = ckpt_lib.Checkpointer(tmp_path).restore_params(5, param_shapes(cfg))
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(params)[0]),
                                  np.load(tmp_path / "first_leaf.npy"))


def test_keep_every_keeps_snapshots_beside_the_last_three(tmp_path, tok):
    tcfg = dataclasses.replace(TCFG, eval_batches=0, ckpt_every=1, keep_every=3)
    train(preset("tiny"), tcfg, tmp_path / "keep", _factory(), tok=tok, progress=False)
    assert sorted(ckpt_lib.Checkpointer(tmp_path / "keep").mgr.all_steps()) == [3, 6, 7, 8]
    # extended without repeating --keep-every: the run's own keep_every still protects 3 and 6
    train(preset("tiny"), dataclasses.replace(tcfg, steps=10, keep_every=0), tmp_path / "keep", _factory(),
          tok=tok, progress=False)
    assert sorted(ckpt_lib.Checkpointer(tmp_path / "keep").mgr.all_steps()) == [3, 6, 8, 9, 10]
    with pytest.raises(ValueError, match="multiple of ckpt_every"):
        train(preset("tiny"), dataclasses.replace(tcfg, ckpt_every=2), tmp_path / "odd", _factory(),
              tok=tok, progress=False)
    assert not (tmp_path / "odd").exists()  # refused before anything was written
    train(preset("tiny"), dataclasses.replace(tcfg, keep_every=0), tmp_path / "last3", _factory(),
          tok=tok, progress=False)
    assert sorted(ckpt_lib.Checkpointer(tmp_path / "last3").mgr.all_steps()) == [6, 7, 8]


def test_export_average_of_checkpoints(run, tmp_path):
    out, _ = run  # checkpoints at steps 4 and 8
    p4, _, _ = ckpt_lib.load(out, 4)
    p8, _, _ = ckpt_lib.load(out, 8)
    assert ckpt_lib.main([str(out), str(tmp_path / "soup"), "--average", "4,8", "--dtype", "float32"]) == 0
    soup, cfg, _ = ckpt_lib.load(tmp_path / "soup")
    for a, b, m in zip(*(jax.tree_util.tree_leaves(t) for t in (p4, p8, soup)), strict=True):
        np.testing.assert_allclose(m, (np.asarray(a) + np.asarray(b)) / 2, rtol=1e-6, atol=1e-7)
    assert json.loads((tmp_path / "soup" / "config.json").read_text())["averaged_steps"] == [4, 8]
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(p4), jax.tree_util.tree_leaves(p8), strict=True))
    for bad in ("4", "4,4", "4,x", "4,5"):  # one step, a repeat, not a number, no such checkpoint
        assert ckpt_lib.main([str(out), str(tmp_path / f"bad{bad}"), "--average", bad]) == 1
    assert not any((tmp_path / f"bad{b}").exists() for b in ("4", "4,4", "4,x", "4,5"))


def test_soup_of_runs_and_exports(run, tmp_path, tok):
    """--soup: the mean of several runs' or exports' latest parameters; a soup of checkpoints
    with another model config or tokenizer is refused with the path named, and nothing is written."""
    out, res = run
    p4, cfg, _ = ckpt_lib.load(out, 4)
    ckpt_lib.export(p4, cfg, tok, tmp_path / "at4", dtype="float32")
    assert ckpt_lib.main([str(out), str(tmp_path / "soup"), "--soup", str(tmp_path / "at4"),
                          "--dtype", "float32"]) == 0
    soup, _, _ = ckpt_lib.load(tmp_path / "soup")
    for a, b, m in zip(*(jax.tree_util.tree_leaves(t) for t in (res["params"], p4, soup)), strict=True):
        np.testing.assert_allclose(m, (np.asarray(a) + np.asarray(b)) / 2, rtol=1e-6, atol=1e-7)
    assert json.loads((tmp_path / "soup" / "config.json").read_text())["soup"] == [str(out), str(tmp_path / "at4")]
    ckpt_lib.export(p4, dataclasses.replace(cfg, execute=1, chunk=2), tok, tmp_path / "other_cfg")
    ckpt_lib.export(p4, cfg, Tokenizer([*tok.pieces[:-2], tok.pieces[-1], tok.pieces[-2]]), tmp_path / "other_tok")
    for bad, why in (("other_cfg", "another model config"), ("other_tok", "another tokenizer")):
        with pytest.raises(ckpt_lib.CheckpointError, match=f"{bad}.*{why}"):
            ckpt_lib.soup([out, tmp_path / bad])
        assert ckpt_lib.main([str(out), str(tmp_path / f"s_{bad}"), "--soup", str(tmp_path / bad)]) == 1
        assert not (tmp_path / f"s_{bad}").exists()
    with pytest.raises(ckpt_lib.CheckpointError, match=r"'chunk': \(2, 1\)"):  # which field differs
        ckpt_lib.soup([out, tmp_path / "other_cfg"])
    with pytest.raises(ckpt_lib.CheckpointError, match=r"no step 3; its steps are \[4, 8\]"):
        ckpt_lib.load(out, 3)
    with pytest.raises(ckpt_lib.CheckpointError, match="two or more distinct"):
        ckpt_lib.soup([out, out])
    # the decoding travels with the weights: --escape writes it, a re-export keeps it, and a
    # chunked model cannot take it
    assert ckpt_lib.main([str(out), str(tmp_path / "esc"), "--escape", "0.5"]) == 0
    assert json.loads((tmp_path / "esc" / "config.json").read_text())["decode"] == {"escape": 0.5}
    assert ckpt_lib.main([str(tmp_path / "esc"), str(tmp_path / "esc32"), "--dtype", "float32"]) == 0
    assert json.loads((tmp_path / "esc32" / "config.json").read_text())["decode"] == {"escape": 0.5}
    assert "decode" not in json.loads((tmp_path / "soup" / "config.json").read_text())
    assert ckpt_lib.main([str(tmp_path / "other_cfg"), str(tmp_path / "chunked"), "--escape", "1"]) == 1
    assert not (tmp_path / "chunked").exists()
    # an ensemble stacks the same members on a leading axis, with the same refusals
    stacked, _, _ = ckpt_lib.ensemble([out, tmp_path / "at4"])
    for a, b, e in zip(*(jax.tree_util.tree_leaves(t) for t in (res["params"], p4, stacked)), strict=True):
        np.testing.assert_allclose(e, np.stack([a, b]), rtol=1e-6, atol=1e-7)
    with pytest.raises(ckpt_lib.CheckpointError, match="ensemble: .*other_cfg.*another model config"):
        ckpt_lib.ensemble([out, tmp_path / "other_cfg"])
    from model.policy import load_policy
    with pytest.raises(ValueError, match="latest step: give no step"):
        load_policy(out, step=4, ensemble=[tmp_path / "at4"])
    # a policy that is an ensemble of an export and its copy acts as the export alone
    shutil.copytree(tmp_path / "at4", tmp_path / "at4_copy")
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 256, (6, 96, 128, 3), dtype=np.uint8), "effector": rng.uniform(-0.2, 0.2, (6, 2)),
           "instruction": ["push the red moon to the blue cube", "slide the star up"] * 3}
    acts = []
    for pol in (load_policy(tmp_path / "at4"), load_policy(tmp_path / "at4", ensemble=[tmp_path / "at4_copy"])):
        pol.reset(6)
        acts.append(pol(obs))
    np.testing.assert_array_equal(*acts)
    with pytest.raises(ValueError, match="an ensemble of 2 needs params stacked"):
        type(pol)(p4, cfg, tok, ensemble=("at4_copy",))


def test_ema_is_the_runs_parameters_and_resumes_exactly(run, tmp_path, tok):
    from model.train import ema_decay, ema_update

    assert ema_decay(0.999, 0) == pytest.approx(0.1) and ema_decay(0.999, 10**6) == 0.999
    avg = ema_update({"w": np.zeros(3, np.float32)}, {"w": np.ones(3, np.float32)}, 0.75)
    np.testing.assert_allclose(avg["w"], 0.25)

    _, plain = run
    tcfg = dataclasses.replace(TCFG, eval_batches=0, ema=0.9)
    straight = train(preset("tiny"), tcfg, tmp_path / "ema", _factory(), tok=tok, progress=False)
    with pytest.raises(KeyboardInterrupt):  # killed while fetching batch 7 (checkpoint at 4)
        train(preset("tiny"), tcfg, tmp_path / "killed", _factory(kill_after=6), tok=tok, progress=False)
    resumed = train(preset("tiny"), tcfg, tmp_path / "killed", _factory(), tok=tok, progress=False)
    loaded, _, _ = ckpt_lib.load(tmp_path / "ema")  # what eval, export and --init-from read
    for a, b, c in zip(*(_leaves(t) for t in (straight["params"], resumed["params"], loaded)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-7)
    # the average trails the raw parameters, and EMA leaves the training itself alone
    ck = ckpt_lib.Checkpointer(tmp_path / "ema")
    _, both, meta = ck.restore(8, plain["params"], {"opt": _opt_like(plain), "raw": plain["params"]})
    assert meta["ema"] == 0.9
    for raw, want in zip(_leaves(both["raw"]), _leaves(plain["params"]), strict=True):
        np.testing.assert_allclose(raw, want, rtol=1e-5, atol=1e-6)
    assert any(not np.allclose(a, r) for a, r in zip(_leaves(loaded), _leaves(both["raw"]), strict=True))
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="decay must be in"):
            train(preset("tiny"), dataclasses.replace(tcfg, ema=bad), tmp_path / "bad", _factory(),
                  tok=tok, progress=False)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="ema=0.9, not 0.0: an EMA run resumes only with"):
        train(preset("tiny"), dataclasses.replace(tcfg, ema=0.0, steps=10), tmp_path / "ema", _factory(),
              tok=tok, progress=False)


@pytest.mark.parametrize("data, message", [(",{ds}", "an empty dataset path"),
                                           ("no/such/data", "no dataset at no/such/data"),
                                           ("{ds}", "has format None")])
def test_train_cli_names_a_bad_data_path_before_making_the_run(tmp_path, capsys, data, message):
    from model.train import main

    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "manifest.json").write_text("{}")  # not a dataset's manifest
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        main(["--data", data.format(ds=ds), "--out", str(out), "--config", "tiny", "--cpu-devices", "1"])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("flags, message", [(["--steps", "0"], "--steps 0: must be at least 1"),
                                            (["--set", "cells=true", "--weights", "action=1"],
                                             "give the locate task a weight"),
                                            (["--log-every", "0"], "--log-every 0: must be at least 1"),
                                            (["--batch", "-2"], "--batch -2: must be at least 1"),
                                            (["--lr", "nan"], "--lr nan: must be finite and > 0")])
def test_train_cli_refuses_empty_or_impossible_schedules(tmp_path, capsys, flags, message):
    from model.train import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        main(["--data", str(tmp_path), "--out", str(out), "--config", "tiny", *flags])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_train_cli_shift_reaches_the_train_loader_only(tmp_path, capsys, monkeypatch):
    from test_data_store import make_dataset

    import model.train as mt

    make_dataset(tmp_path / "ds", episodes=80, shard_size=10)  # 24 x 32 frames: shifts of 0 to 6; a val split
    out = tmp_path / "run"
    base = ["--data", str(tmp_path / "ds"), "--out", str(out), "--config", "tiny", "--cpu-devices", "1",
            "--set", "image_size=24,32", "--set", "patch=8"]
    for bad, message in (("-1", "--shift -1: must be from 0 to 6"), ("7", "--shift 7: must be from 0 to 6")):
        with pytest.raises(SystemExit) as e:
            mt.main([*base, "--shift", bad])
        assert e.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        mt.main([*base, "--shift", "1", "--set", "effector_in_prompt=true"])
    assert "absolute grid cells" in capsys.readouterr().err
    assert not out.exists()

    seen = {}

    def fake_train(cfg, tcfg, out, make_loader, **kw):
        seen.update(tcfg=tcfg, train=make_loader("train", 0).shift, val=make_loader("val", 0).shift,
                    provenance=kw["provenance"])
        return {"step": 0, "trained": 0, "val": {}}

    monkeypatch.setattr(mt, "train", fake_train)
    assert mt.main([*base, "--shift", "2"]) == 0
    assert (seen["tcfg"].shift, seen["train"], seen["val"]) == (2, 2, 0)
    # config.json records the machine: a run's minutes mean nothing without it
    assert seen["provenance"]["machine"]["cpus"] >= 1
    assert seen["provenance"]["command"] == ["langtable", "train", *base, "--shift", "2"]


def test_a_run_resumes_only_with_its_own_shift(tmp_path, tok):
    """train() refuses to resume with another --shift, and to run with a loader that does not
    shift as TrainConfig says."""
    import types

    tcfg = TrainConfig(steps=1, batch=4, warmup=1, log_every=1, eval_every=100, ckpt_every=1)
    out = tmp_path / "run"
    train(preset("tiny"), tcfg, out, _factory(), tok=tok, progress=False)
    with pytest.raises(ValueError, match="trained with --shift 0, not 2"):
        train(preset("tiny"), dataclasses.replace(tcfg, steps=2, shift=2), out, _factory(), tok=tok, progress=False)

    def unshifted(split, seed):
        return types.SimpleNamespace(shift=0)

    with pytest.raises(ValueError, match="shift=2, but the train loader shifts by 0"):
        train(preset("tiny"), dataclasses.replace(tcfg, shift=2), tmp_path / "new", unshifted, tok=tok, progress=False)


def test_a_resume_repeats_the_trajectory_settings_and_config_json_follows_the_rest(tmp_path, tok):
    """A resume with another learning rate (or warm-up, clip, ...) is refused, so config.json
    never describes a run that did not happen; more steps and other intervals are taken, and
    config.json is rewritten with them. Bad weights are refused before the folder is made."""
    tcfg = TrainConfig(steps=1, batch=4, warmup=1, log_every=1, eval_every=100, ckpt_every=1)
    out = tmp_path / "run"
    train(preset("tiny"), tcfg, out, _factory(), tok=tok, progress=False)
    for change in (dict(lr=0.5), dict(warmup=3), dict(clip=0.5), dict(weight_decay=0.0)):
        with pytest.raises(ValueError, match=f"trained with other settings .*'{next(iter(change))}'"):
            train(preset("tiny"), dataclasses.replace(tcfg, steps=2, **change), out, _factory(), tok=tok,
                  progress=False)
    # a resume that a later check refuses (here the loader: another --data) rewrites nothing
    def other_data(split, seed):
        loader = FakeLoader(8, seed)

        def restore(state):
            raise ValueError("loader state is from a different loader config")
        loader.restore = restore
        return loader

    before = (out / "config.json").read_text()
    with pytest.raises(ValueError, match="different loader config"):
        train(preset("tiny"), dataclasses.replace(tcfg, steps=2), out, other_data, tok=tok, progress=False)
    assert (out / "config.json").read_text() == before
    # the same mixture in another order, with an explicit zero, is the same mixture
    same = dataclasses.replace(tcfg, steps=2, log_every=2, weights=(*reversed(tcfg.weights), ("goal", 0.0)))
    train(preset("tiny"), same, out, _factory(), tok=tok, progress=False)
    saved = json.loads((out / "config.json").read_text())["train"]
    assert (saved["steps"], saved["log_every"], saved["lr"]) == (2, 2, tcfg.lr)
    # a resume on another device layout trains on, says so, and config.json records from which step
    conf = json.loads((out / "config.json").read_text())
    ckpt_lib.write_json(out / "config.json", {**conf, "devices": "4 x cpu, 4 cores"})  # as if made elsewhere
    train(preset("tiny"), dataclasses.replace(same, steps=3), out, _factory(), tok=tok, progress=False)
    conf = json.loads((out / "config.json").read_text())
    assert conf["devices"] == "4 x cpu, 4 cores"
    from model import train as train_mod

    assert conf["resumed_on"] == [{"step": 2, "devices": train_mod.device_summary()}]
    train(preset("tiny"), dataclasses.replace(same, steps=4), out, _factory(), tok=tok, progress=False)
    assert len(json.loads((out / "config.json").read_text())["resumed_on"]) == 1  # the same layout again
    conf = json.loads((out / "config.json").read_text())
    conf.pop("resumed_on")
    conf.pop("devices")  # a run from before devices were recorded: nothing to compare with
    ckpt_lib.write_json(out / "config.json", conf)
    train(preset("tiny"), dataclasses.replace(same, steps=5), out, _factory(), tok=tok, progress=False)
    assert "resumed_on" not in json.loads((out / "config.json").read_text())
    # kept snapshots: a resume keeps the run's period (or none given), never another one
    kept = tmp_path / "kept"
    train(preset("tiny"), dataclasses.replace(tcfg, keep_every=2), kept, _factory(), tok=tok, progress=False)
    for change, message in ((dict(keep_every=3), "keeps the checkpoints at multiples of 2 steps"),
                            (dict(ckpt_every=4), "keep_every=2 .* must be a multiple of ckpt_every=4")):
        with pytest.raises(ValueError, match=message):
            train(preset("tiny"), dataclasses.replace(tcfg, steps=4, **change), kept, _factory(), tok=tok,
                  progress=False)
    for weights in ((("action", -1.0),), (("action", 0.0),), (("action", 1.0), ("locate", float("nan")))):
        with pytest.raises(ValueError, match="task weights must be finite, non-negative and not all zero"):
            train(preset("tiny"), dataclasses.replace(tcfg, weights=weights), tmp_path / "bad", _factory(),
                  tok=tok, progress=False)
    assert not (tmp_path / "bad").exists()


def test_parse_weights_names_the_bad_entry():
    from model.train import parse_weights

    assert parse_weights("action=0.8,locate=0.2") == {"action": 0.8, "locate": 0.2}
    with pytest.raises(ValueError, match="bad --weights entry 'action=abc': W must be a number"):
        parse_weights("action=abc")
    with pytest.raises(ValueError, match="bad --weights entry 'nosuch=1'"):
        parse_weights("nosuch=1")
    with pytest.raises(ValueError, match="--weights action=-1: task weights must be finite"):
        parse_weights("action=-1")
    with pytest.raises(ValueError, match="action is given twice"):  # the last one silently won
        parse_weights("action=1,action=2")


def test_moves_and_extrapolated_soup(run, tmp_path, tok, capsys):
    """model.moves measures each run's move from the init and the cosines between moves;
    --base/--scale exports init + scale x (soup - init), and scale 1 is the soup itself."""
    from model import moves

    init = {"w": np.zeros(3, np.float32), "b": np.ones(1, np.float32)}
    runs = [{"w": np.array([3.0, 0, 0], np.float32), "b": np.array([1.0 + 4], np.float32)},
            {"w": np.array([0, 2.0, 0], np.float32), "b": np.ones(1, np.float32)}]
    res = moves.moves(init, runs)
    np.testing.assert_allclose(res["norms"], [5.0, 2.0])
    np.testing.assert_allclose(res["cosines"], [[1, 0], [0, 1]], atol=1e-12)
    with pytest.raises(ValueError, match="not moved"):
        moves.moves(init, [init, runs[0]])

    out, res_run = run
    p4, cfg, _ = ckpt_lib.load(out, 4)
    ckpt_lib.export(p4, cfg, tok, tmp_path / "at4", dtype="float32")
    ckpt_lib.export(noisy_params(cfg), cfg, tok, tmp_path / "init", dtype="float32")
    capsys.readouterr()
    assert moves.main([str(tmp_path / "init"), str(out), str(tmp_path / "at4")]) == 0
    printed = json.loads(capsys.readouterr().out.splitlines()[-1])
    init_p, _, _ = ckpt_lib.load(tmp_path / "init")
    want = [np.linalg.norm(moves.flat(t) - moves.flat(init_p)) for t in (res_run["params"], p4)]
    np.testing.assert_allclose(printed["norms"], want, rtol=1e-6)
    for scale in (1.0, 2.0):
        assert ckpt_lib.main([str(out), str(tmp_path / f"x{scale}"), "--soup", str(tmp_path / "at4"),
                              "--base", str(tmp_path / "init"), "--scale", str(scale), "--dtype", "float32"]) == 0
    x1, _, _ = ckpt_lib.load(tmp_path / "x1.0")
    x2, _, _ = ckpt_lib.load(tmp_path / "x2.0")
    for a, b, i, s1, s2 in zip(*(jax.tree_util.tree_leaves(t) for t in (res_run["params"], p4, init_p, x1, x2)), strict=True):
        soup = (np.asarray(a) + np.asarray(b)) / 2
        np.testing.assert_allclose(s1, soup, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s2, np.asarray(i) + 2 * (soup - np.asarray(i)), rtol=1e-5, atol=1e-5)
    assert json.loads((tmp_path / "x2.0" / "config.json").read_text())["extrapolated"]["scale"] == 2.0
    for bad in (["--scale", "2"], ["--base", str(tmp_path / "init"), "--scale", "nan"]):
        with pytest.raises(SystemExit):
            ckpt_lib.main([str(out), str(tmp_path / "bad"), *bad])
    assert not (tmp_path / "bad").exists()


def test_ctrl_c_during_a_checkpoint_save_is_held_until_it_is_done():
    import os
    import signal

    from model.train import _save_uninterrupted

    before = signal.getsignal(signal.SIGINT)  # SIG_IGN where the suite runs in the background
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a foreground process
        done = []
        with pytest.raises(KeyboardInterrupt):
            with _save_uninterrupted():
                os.kill(os.getpid(), signal.SIGINT)  # delivered here, held
                done.append("the save finished")
        assert done == ["the save finished"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
        with _save_uninterrupted():  # no Ctrl-C: nothing raised
            pass
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a process that ignores SIGINT goes on ignoring it
        with _save_uninterrupted():
            os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_train_cli_says_how_to_resume_when_interrupted(tmp_path, capsys, monkeypatch):
    from test_data_store import make_dataset

    from model import train as train_mod

    make_dataset(tmp_path / "ds", episodes=4, shard_size=4)

    def interrupted(*a, **kw):
        raise KeyboardInterrupt
    monkeypatch.setattr(train_mod, "train", interrupted)
    code = train_mod.main(["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--config", "tiny",
                           "--cpu-devices", "1", "--steps", "2", "--batch", "4", "--set", "image_size=24,32", "--set", "patch=8"])
    err = capsys.readouterr().err
    assert code == 130 and "interrupted; no checkpoint was saved yet" in err and "rerun the same command" in err
    assert "Traceback" not in err


def test_a_finished_run_resumed_says_so_and_prints_its_last_held_out_figures(tmp_path, capsys):
    from test_data_store import make_dataset

    from model.train import main

    make_dataset(tmp_path / "ds", episodes=80, shard_size=10)  # with validation episodes
    base = ["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--config", "tiny", "--cpu-devices", "1",
            "--steps", "2", "--batch", "4", "--eval-batches", "1", "--no-progress",
            "--set", "image_size=24,32", "--set", "patch=8"]
    assert main(base) == 0
    first = capsys.readouterr()
    assert "nothing to train" not in first.err
    assert main(base) == 0
    again = capsys.readouterr()
    assert "is already at step 2 of --steps 2: nothing to train" in again.err
    got, want = json.loads(again.out), json.loads(first.out)
    assert got == want and got["val"], got  # the run's own last evaluation, not {}


def test_train_cli_reports_a_dataset_without_validation_episodes_cleanly(tmp_path, capsys):
    """Bad input met once the run starts is a one-line error with exit code 2, not a traceback."""
    from test_data_store import make_dataset

    from model.train import main

    make_dataset(tmp_path / "ds", episodes=10, shard_size=10)  # 1 in 20 episodes is val: none here
    base = ["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--config", "tiny", "--cpu-devices", "1",
            "--steps", "2", "--batch", "4", "--set", "image_size=24,32", "--set", "patch=8"]  # the dataset's frames
    code = main(base)
    err = capsys.readouterr().err
    assert code == 2 and "langtable train: error:" in err and "no 'val' episodes" in err
    assert "or train without held-out evaluation (--eval-batches 0)" in err
    assert "Traceback" not in err
    # nothing that a later run would take for this one's provenance
    assert not (tmp_path / "run" / "config.json").exists()
    assert not (tmp_path / "run" / "ckpt").exists()  # nor an empty checkpoint folder
    twice = [*base, "--data", f"{tmp_path / 'ds'},{tmp_path / 'ds'}/"]
    with pytest.raises(SystemExit):  # the same episodes twice would weigh them double
        main(twice)
    assert "are the same dataset" in capsys.readouterr().err
    shutil.copytree(tmp_path / "ds", tmp_path / "ds2")  # same args, another folder: another slice, say
    assert main([*base, "--data", f"{tmp_path / 'ds'},{tmp_path / 'ds2'}", "--eval-batches", "0",
                 "--out", str(tmp_path / "run2")]) == 0
    # the way round it names works, in the same folder
    assert main([*base, "--eval-batches", "0"]) == 0


def test_set_overrides_round_trip_and_name_bad_values():
    """format_override writes what parse_overrides reads, for every kind of VLAConfig field."""
    from model.train import format_override, parse_overrides
    from model.vla import PRESETS

    cfg = PRESETS["small"].replace(layers=6, patch=8, conv_channels=(16,), history=True, plan="relative")
    want = {k: v for k, v in cfg.to_dict().items() if k != "vocab_size" and v not in ((), [])}
    got = parse_overrides([f"{k}={format_override(v)}" for k, v in want.items()])
    assert PRESETS["small"].replace(**got) == cfg
    assert parse_overrides(["history=0", "num_embed=YES"]) == {"history": False, "num_embed": True}
    for item, message in [("history=flase", "history takes true or false"),
                          ("layers=six", "layers takes an integer"),
                          ("conv_channels=16,x", "conv_channels takes integers joined by commas"),
                          ("depth=3", "FIELD one of"), ("layers=", "expected FIELD=VALUE"),
                          ("vocab_size=5", "the tokenizer's")]:
        with pytest.raises(ValueError, match=message):
            parse_overrides([item])
    # sizes the model cannot have are the config's error, not a ZeroDivisionError or a run
    for bad, message in [({"layers": -1}, "layers must be an integer >= 1"),
                         ({"patch": 0}, "patch must be an integer >= 1"),
                         ({"heads": 0}, "heads must be an integer >= 1"),
                         ({"conv_channels": (-1,)}, "conv_channels must be positive"),
                         ({"image_size": (96, 128, 3)}, "image_size must be")]:
        with pytest.raises(ValueError, match=message):
            PRESETS["tiny"].replace(**bad)


def test_cells_policy_writes_its_own_locate_answers_into_the_action_prompt(tok):
    gym = pytest.importorskip("gymnasium")
    import langtable  # noqa: F401  (registers the env id)

    cfg = preset("tiny", vocab_size=len(tok), cells=True)
    params = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), param_shapes(cfg))
    pol = VLAPolicy(params, cfg, tok)
    assert pol.needs_states
    env = gym.make("langtable/LanguageTable-v0", task="block2block", blocks="block4", max_steps=5)
    obs, _ = env.reset(seed=3)
    batch = {k: (obs[k][None] if k != "instruction" else [obs[k]]) for k in obs}
    state = env.unwrapped.get_state()
    pol.reset(1)
    pol(batch, [state])  # the real decoders, zero weights: any answer parses or falls back
    assert pol.last_answers[0] is not None

    asked, said = [], []

    class Locator:  # the block's answer parses, the reference's does not
        def __call__(self, frames, texts):
            asked.extend(texts)
            return ["12 70", "moon"] * (len(texts) // 2)

    class Decoder:
        def __call__(self, frames, texts, forced=None, bias=None):
            said.extend(texts)
            return ["1 -2"] * len(texts)

    pol.locator, pol.decoder = Locator(), Decoder()
    pol.reset(1)
    before = pol.unparsed  # counted over the policy's life, as escapes are
    np.testing.assert_array_equal(pol(batch, [state])[0], codec.decode("1 -2"))
    task = state["task"]
    phrase = {n: objects.ALL_OBJECTS[n].phrase for n in (task["block"], task["target"])}
    assert asked == [prompts.locate_prompt(phrase[task["block"]]), prompts.locate_prompt(phrase[task["target"]])]
    eff = np.asarray(state["effector"])
    arm = prompts.position_cell(eff)
    # out-of-grid columns are clipped; an unparsed answer stands at the arm's cell and is counted
    assert said == [prompts.action_prompt(obs["instruction"], eff, [(12, prompts.POS_GRID - 1), arm])]
    assert pol.unparsed == before + 1
    with pytest.raises(ValueError, match="needs the scene states"):
        pol(batch, None)
    gone = {**state, "objects": [o for o in state["objects"] if o["name"] != task["target"]], "fallen": [task["target"]]}  # a named object off the table stands at the arm, as in training
    said[:] = []
    pol.reset(1)
    pol(batch, [gone])
    assert said == [prompts.action_prompt(obs["instruction"], eff, [(12, prompts.POS_GRID - 1), arm])]
    truth = VLAPolicy(params, cfg, tok, true_plan=True)  # the diagnostic: the scene's own cells
    truth.decoder, said[:] = Decoder(), []
    truth.reset(1)
    truth(batch, [state])
    pos = {o["name"]: np.array([o["x"], o["y"]]) for o in state["objects"]}
    assert said == [prompts.action_prompt(obs["instruction"], eff, [prompts.position_cell(pos[task["block"]]),
                                                                     prompts.position_cell(pos[task["target"]])])]
    with pytest.raises(ValueError, match="not both"):
        cfg.replace(effector_in_prompt=True)
    env.close()


def test_an_export_has_no_steps_and_default_exports_like_its_folder(run, tmp_path, monkeypatch):
    """An export folder holds one set of weights: a step, or an average of steps, is refused
    (it would export those weights under a false `averaged_steps`). "default" exports as the
    shipped folder does, from any working directory, and counts as that folder in a soup."""
    out, _ = run
    exp = ckpt_lib.export(*ckpt_lib.load(out), tmp_path / "export", dtype="float32")
    with pytest.raises(ckpt_lib.CheckpointError, match="export folder holds one set of weights and no steps"):
        ckpt_lib.load(exp, 4)
    for flags in (["--step", "4"], ["--average", "4,8"]):
        assert ckpt_lib.main([str(exp), str(tmp_path / "bad"), *flags]) == 1
        assert not (tmp_path / "bad").exists()
    monkeypatch.chdir(tmp_path)
    assert ckpt_lib.main(["default", str(tmp_path / "shipped")]) == 0
    again, _, _ = ckpt_lib.load(tmp_path / "shipped")
    ref, _, _ = ckpt_lib.load("default")
    for a, b in zip(_leaves(again), _leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
    assert json.loads((tmp_path / "shipped" / "config.json").read_text())["decode"] == {"escape": 1.0}
    with pytest.raises(ckpt_lib.CheckpointError, match="two or more distinct"):
        ckpt_lib.soup(["default", ckpt_lib.DEFAULT_CHECKPOINT])


def test_a_config_json_of_the_wrong_shape_is_named_corrupt(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(ckpt_lib.DEFAULT_CHECKPOINT / "tokenizer.json", bad)
    for conf in ({"model": []}, {"model": "small"}, {}):
        (bad / "config.json").write_text(json.dumps(conf))
        with pytest.raises(ckpt_lib.CheckpointError, match="corrupt config.json"):
            ckpt_lib.load(bad)


def test_an_init_from_run_killed_before_its_first_checkpoint_resumes_from_its_init(run, tmp_path, tok):
    """config.json exists from step 0 on: a rerun of an --init-from run that died before its
    first checkpoint starts from the recorded init again (it trained from a random init), and
    refuses a source whose weights changed or another --init-from."""
    src, _ = run
    cfg = dataclasses.replace(TCFG, eval_batches=0)
    straight = train(preset("tiny"), cfg, tmp_path / "straight", _factory(), progress=False, init_from=src)
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):  # dies while fetching batch 3, before the checkpoint at 4
        train(preset("tiny"), cfg, out, _factory(kill_after=2), progress=False, init_from=src)
    assert (out / "config.json").exists() and ckpt_lib.Checkpointer(out).latest_step() is None
    for again in (dict(init_from=src), {}):  # the same command, or without --init-from
        shutil.rmtree(out / "ckpt", ignore_errors=True)
        resumed = train(preset("tiny"), cfg, out, _factory(), progress=False, **again)
        for a, b in zip(_leaves(straight["params"]), _leaves(resumed["params"]), strict=True):
            np.testing.assert_array_equal(a, b)
        shutil.rmtree(out / "ckpt")
    with pytest.raises(ValueError, match="--init-from .* differs"):
        train(preset("tiny"), cfg, out, _factory(), progress=False, init_from=tmp_path / "straight")
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    conf = json.loads((moved / "config.json").read_text())
    conf["init_from"]["weights"] = "0" * 16  # as if the source had been re-exported since
    (moved / "config.json").write_text(json.dumps(conf))
    with pytest.raises(ValueError, match="holds other weights now"):
        train(preset("tiny"), cfg, moved, _factory(), progress=False)


def test_train_cli_refuses_data_of_another_frame_size_before_making_the_run(tmp_path, capsys):
    from data import generate
    from model.train import main

    ds = tmp_path / "ds64"
    assert generate.main(["--out", str(ds), "--episodes", "2", "--tasks", "block2block", "--blocks", "block4",
                          "--obs-size", "64x64", "--max-steps", "3", "--keep-failed", "--workers", "1",
                          "--quiet"]) == 0
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        main(["--data", str(ds), "--out", str(out), "--config", "tiny", "--cpu-devices", "1"])
    assert e.value.code == 2
    assert "frames are 64 x 64 pixels, the model's image_size is 96 x 128" in capsys.readouterr().err
    assert not out.exists()  # so the corrected command (--set image_size=64,64) starts afresh


def test_the_schedule_warms_up_linearly_and_without_warm_up_starts_at_the_peak():
    from model import train as train_mod

    warm = train_mod.lr_schedule(TrainConfig(steps=10, warmup=2, lr=1e-3))
    assert [float(warm(i)) for i in range(3)] == pytest.approx([0.0, 5e-4, 1e-3])
    assert float(warm(10)) == pytest.approx(2e-5)
    cold = train_mod.lr_schedule(TrainConfig(steps=10, warmup=0, lr=1e-3))
    assert float(cold(0)) == pytest.approx(1e-3) and float(cold(10)) == pytest.approx(2e-5)
    assert float(train_mod.lr_schedule(TrainConfig(steps=1, warmup=0, lr=1e-3))(0)) == pytest.approx(1e-3)


def test_held_out_scores_are_computed_from_the_answers(run, tok, monkeypatch):
    """evaluate()'s exact match and L1 in bins, with the decoder's answers fixed: "0 0" for every
    action-like example (L1 = the target's mean absolute bin), the target itself for the rest."""
    from model import train as train_mod

    _, res = run
    rows, frames = examples()
    raw = {"frames": frames, "prompt": [r[1] for r in rows], "target": [r[2] for r in rows],
           "task": [r[0] for r in rows]}
    actionish = [t in prompts.ACTION_TASKS for t in raw["task"]]
    answers = ["0 0" if a else t for a, t in zip(actionish, raw["target"], strict=True)]

    class Fixed:
        def __init__(self, *a, **kw):
            pass

        def __call__(self, frames, texts):
            assert texts == raw["prompt"]
            return answers

    monkeypatch.setattr(train_mod, "Decoder", Fixed)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    out = evaluate(res["params"], res["cfg"], tok, make_eval_step(res["cfg"]), [raw], mesh)
    for task in ("action", "counterfactual"):
        bins = [codec.parse(t) for t, k in zip(raw["target"], raw["task"], strict=True) if k == task]
        assert out[task]["l1_bins"] == pytest.approx(np.mean([np.abs(b).mean() for b in bins]))
        assert out[task]["exact"] == np.mean([not b.any() for b in bins])
    assert all(out[t]["exact"] == 1.0 for t in out if t not in prompts.ACTION_TASKS)


def test_held_out_decoding_fits_the_answers_not_a_fixed_budget(tok):
    """A batch whose prompt is long (a cells prompt on `tiny`'s 48 tokens) is decoded with fewer than
    20 answer tokens, but room for its longest answer and one more (20 crashed the first
    evaluation); a batch that cannot fit is named when the run starts."""
    from model.train import eval_decode_shape

    cfg = preset("tiny", vocab_size=len(tok))
    long = "Q: arm at 10 20, red moon at 30 40, blue cube at 5 6. what action should the robot take to push the red moon?"
    n = len(tok.encode(long))
    assert 24 < n < cfg.max_text_len - 4, n
    prompt_len, max_new = eval_decode_shape({"prompt": [long, "Q: where is the red moon? A:"],
                                              "target": ["3 4", "1 2"]}, cfg, tok)
    assert len(tok.encode("3 4")) + 1 <= max_new < 20 and n <= prompt_len and prompt_len + 1 + max_new <= cfg.max_text_len
    # where the old budget fits, it is kept (the same answers, so the same held-out figures)
    assert eval_decode_shape({"prompt": ["Q: where is the red moon? A:"], "target": ["1 2"]},
                             preset("small", vocab_size=len(tok)), tok) == (32, 20)
    with pytest.raises(ValueError, match="--set max_text_len="):
        eval_decode_shape({"prompt": [long], "target": [" ".join(["word"] * 30)]}, cfg, tok)


def test_a_second_trainer_into_the_same_folder_is_refused(tmp_path, tok):
    """While one run holds its folder, another `train` there (a 'resume' while it still runs) is
    refused by name; once it is done, a resume goes on; a run that fails its checks leaves no folder."""
    from model.train import LOCK_FILE, sole_writer

    out = tmp_path / "run"
    cfg, tcfg = preset("tiny"), TrainConfig(steps=2, batch=8, warmup=1, eval_batches=0, ckpt_every=2)
    with sole_writer(out):  # the first trainer, still running
        with pytest.raises(ValueError, match=f"another langtable train is writing {out} \\(pid {os.getpid()}\\)"):
            train(cfg, tcfg, out, lambda split, seed: FakeLoader(8, seed), progress=False)
    assert train(cfg, tcfg, out, lambda split, seed: FakeLoader(8, seed), progress=False)["step"] == 2
    assert (out / LOCK_FILE).exists() and (out / "ckpt").is_dir()
    with pytest.raises(ValueError, match="ema="):
        train(cfg, dataclasses.replace(tcfg, ema=2.0), tmp_path / "bad", lambda s, d: FakeLoader(8, d), progress=False)
    assert not (tmp_path / "bad").exists()
    (tmp_path / "mine").mkdir()  # a folder of the user's, refused on the data: no lock file left in it
    with pytest.raises(ValueError):
        train(cfg, tcfg, tmp_path / "mine", lambda split, seed: (_ for _ in ()).throw(ValueError("no data")),
              progress=False)
    assert list((tmp_path / "mine").iterdir()) == []


def test_a_num_embed_checkpoint_needs_the_codes_integer_layout(tmp_path, tok):
    """num_embed reads each integer token's value from this code's layout: a tokenizer whose
    integers sit elsewhere (another version's) is refused, not read as shifted values."""
    cfg = preset("tiny", vocab_size=len(tok), num_embed=True)
    ckpt_lib.export(init_params(cfg), cfg, tok, tmp_path / "ok")
    assert ckpt_lib.load(tmp_path / "ok")[1].num_embed
    pieces = list(tok.pieces)
    pieces.insert(4, pieces.pop(pieces.index("▁Q:")))  # a word before the integers: each one id later
    ckpt_lib.export(init_params(cfg), cfg, Tokenizer(pieces), tmp_path / "shifted")
    with pytest.raises(ckpt_lib.CheckpointError, match="not in this code's layout"):
        ckpt_lib.load(tmp_path / "shifted")


def test_weight_decay_spares_biases_and_norms():
    """AdamW's decay applies to matrices only: with zero gradients a matrix shrinks by the decay,
    a bias or a scale (1-d) does not move."""
    from model.train import make_optimizer

    opt = make_optimizer(clip=1.0, weight_decay=0.5)
    params = {"w": jnp.ones((2, 3)), "b": jnp.ones(3)}
    updates, _ = opt.update(jax.tree_util.tree_map(jnp.zeros_like, params), opt.init(params), params)
    np.testing.assert_allclose(updates["w"], 0.5 * np.ones((2, 3)))
    np.testing.assert_allclose(updates["b"], np.zeros(3))


def test_the_ema_ramps_its_decay_with_the_runs_steps(tmp_path, monkeypatch):
    """Each step's average uses ema_decay(ema, step) for that step (0, 1, 2, ...), not a constant."""
    import model.train as mt

    seen, real = [], mt.ema_update
    monkeypatch.setattr(mt, "ema_update", lambda avg, params, decay: seen.append(float(decay)) or real(avg, params, decay))
    mt.train(preset("tiny"), TrainConfig(steps=4, batch=8, warmup=1, eval_batches=0, ckpt_every=4, ema=0.9),
             tmp_path / "run", lambda split, seed: FakeLoader(8, seed), progress=False)
    assert seen == pytest.approx([mt.ema_decay(0.9, t) for t in range(4)]) and len(set(seen)) == 4


def test_a_run_stopped_during_a_steps_evaluation_evaluates_it_on_resume(tmp_path, monkeypatch):
    """A step is saved before it is evaluated; stopped during that evaluation, the resumed run
    evaluates it first, so its held-out rows are an uninterrupted run's."""
    import model.train as mt

    tcfg = TrainConfig(steps=8, batch=8, warmup=1, eval_batches=1, eval_every=4, ckpt_every=4, log_every=4)
    make = lambda split, seed: FakeLoader(8, seed)  # noqa: E731
    whole = mt.train(preset("tiny"), tcfg, tmp_path / "whole", make, progress=False)
    calls, real = [], mt.evaluate

    def stopped_at_step_8(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(mt, "evaluate", stopped_at_step_8)
    with pytest.raises(KeyboardInterrupt):
        mt.train(preset("tiny"), tcfg, tmp_path / "cut", make, progress=False)
    monkeypatch.setattr(mt, "evaluate", real)
    resumed = mt.train(preset("tiny"), tcfg, tmp_path / "cut", make, progress=False)

    def val_rows(run):
        return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["split"] == "val"]

    assert [r["step"] for r in val_rows(tmp_path / "cut")] == [r["step"] for r in val_rows(tmp_path / "whole")]
    assert {r["step"] for r in val_rows(tmp_path / "cut")} == {4, 8} and resumed["val"] == whole["val"]
