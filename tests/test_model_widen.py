"""model.widen: the widened model computes the source's function; noise moves it a little."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from model import checkpoint as ckpt_lib
from model import widen as widen_lib
from model.tokenizer import Tokenizer
from model.vla import VLA, param_shapes, preset

sys.path.insert(0, str(Path(__file__).parent))
from model_fakes import noisy_params  # noqa: E402

V = len(Tokenizer.build())  # num_embed lays its features over the real tokenizer's integers


def _inputs(cfg, b=3, n=12, prefix=8):
    rng = np.random.default_rng(1)
    frames = jnp.asarray(rng.integers(0, 256, (b, cfg.frames, *cfg.image_size, 3), dtype=np.uint8))
    tokens = jnp.asarray(rng.integers(0, cfg.vocab_size, (b, n)))
    pos = jnp.tile(jnp.arange(n), (b, 1))
    mask_ar = jnp.asarray(np.r_[np.zeros(prefix), np.ones(n - prefix)].astype(np.int32))[None].repeat(b, 0)
    valid = jnp.asarray(np.arange(n)[None] < np.array([[n], [n - 2], [n - 1]]))  # ragged pads
    return frames, tokens, pos, mask_ar, valid


def _logits(params, cfg):
    return np.asarray(VLA(cfg).apply({"params": params}, *_inputs(cfg)))


@pytest.mark.parametrize(("k", "variant"), [(2, {}), (3, {}), (2, {"scaled_embed": True, "fuse_frames": True}),
                                            (2, {"num_embed": True, "img_layers": 1})])
def test_widened_model_computes_the_same_logits(k, variant):
    cfg = preset("tiny", vocab_size=V, width=16, heads=2, layers=2, **variant)
    params = noisy_params(cfg)
    wide, wcfg = widen_lib.widen(params, cfg, k)
    assert (wcfg.width, wcfg.heads, wcfg.img_width) == (16 * k, 2 * k, cfg.img_width)
    want = param_shapes(wcfg)  # exactly the wider config's tree
    assert {p: v.shape for p, v in _flat(wide).items()} == {p: v.shape for p, v in _flat(want).items()}
    ref = _logits(params, cfg)
    np.testing.assert_allclose(_logits(wide, wcfg), ref, atol=2e-4 * np.abs(ref).max())


def test_noise_breaks_the_copies_and_moves_the_function_by_about_its_size():
    cfg = preset("tiny", vocab_size=V, width=16, heads=2, layers=2)
    params = noisy_params(cfg)
    ref = _logits(params, cfg)
    wide, _ = widen_lib.widen(params, cfg, 2, noise=0.0)
    noisy, wcfg = widen_lib.widen(params, cfg, 2, noise=0.01, seed=3)
    w = noisy["blocks_0"]["fc1"]["kernel"]
    assert not np.allclose(w[:16], w[16:])  # the two copies of each input row now differ
    np.testing.assert_array_equal(noisy["blocks_0"]["fc1"]["bias"], wide["blocks_0"]["fc1"]["bias"])
    moved = np.abs(_logits(noisy, wcfg) - ref).max() / np.abs(ref).max()
    assert 1e-4 < moved < 0.1
    again, _ = widen_lib.widen(params, cfg, 2, noise=0.01, seed=3)
    np.testing.assert_array_equal(again["blocks_0"]["fc1"]["kernel"], w)  # seeded


def test_bad_factor_noise_and_unknown_parameters_are_named():
    cfg = preset("tiny", vocab_size=V)
    params = noisy_params(cfg)
    assert widen_lib.widen(params, cfg, np.int64(2))[1].width == 2 * cfg.width
    for k in (1, 0, 2.0):
        with pytest.raises(ValueError, match="factor"):
            widen_lib.widen(params, cfg, k)
    with pytest.raises(ValueError, match="noise"):
        widen_lib.widen(params, cfg, 2, noise=float("nan"))
    with pytest.raises(ValueError, match="no rule for parameter 'adapter/kernel'"):
        widen_lib.widen({**params, "adapter": {"kernel": np.zeros((2, 2))}}, cfg, 2)


def test_cli_writes_a_loadable_export_with_the_same_function(tmp_path):
    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=V, width=16, heads=2)
    params = noisy_params(cfg)
    ckpt_lib.export(params, cfg, tok, tmp_path / "src", "float32", extra={"decode": {"escape": 1.0}})
    assert widen_lib.main([str(tmp_path / "src"), str(tmp_path / "wide"), "--noise", "0"]) == 0
    wide, wcfg, _ = ckpt_lib.load(tmp_path / "wide")
    # the same function decodes the same way: the source's decoding travels with it
    assert json.loads((tmp_path / "wide" / "config.json").read_text())["decode"] == {"escape": 1.0}
    assert (wcfg.width, wcfg.heads) == (32, 4)
    ref = _logits(params, cfg)
    np.testing.assert_allclose(_logits(wide, wcfg), ref, atol=2e-4 * np.abs(ref).max())
    assert widen_lib.main([str(tmp_path / "missing"), str(tmp_path / "w2")]) == 1
    assert not (tmp_path / "w2").exists()
    before = (tmp_path / "src" / "params.msgpack").read_bytes()
    assert widen_lib.main([str(tmp_path / "src"), str(tmp_path / "src")]) == 1  # never over a checkpoint
    assert (tmp_path / "src" / "params.msgpack").read_bytes() == before


def _flat(tree):
    import flax

    return {"/".join(p): v for p, v in flax.traverse_util.flatten_dict(tree).items()}


@pytest.mark.parametrize(("layers", "new", "variant"), [(1, 2, {}), (2, 3, {"fuse_frames": True}), (2, 4, {"num_embed": True})])
def test_deepened_model_computes_the_same_logits_and_its_new_blocks_learn(layers, new, variant):
    cfg = preset("tiny", vocab_size=V, width=16, heads=2, layers=layers, **variant)
    params = noisy_params(cfg)
    deep, dcfg = widen_lib.deepen(params, cfg, new)
    assert dcfg.layers == new and dcfg.replace(layers=layers) == cfg
    want = param_shapes(dcfg)
    assert {p: v.shape for p, v in _flat(deep).items()} == {p: v.shape for p, v in _flat(want).items()}
    ref = _logits(params, cfg)
    np.testing.assert_allclose(_logits(deep, dcfg), ref, atol=1e-5 * np.abs(ref).max())
    # each source block is kept in order; each new one follows its source with zero output projections
    after = widen_lib.insert_after(layers, new)
    src = [i for i in range(layers) for _ in range(1 + after.count(i))]
    for j, i in enumerate(src):
        new_block = j > 0 and src[j - 1] == i
        for name in ("qkv", "fc1", "out", "fc2"):
            got, was = deep[f"blocks_{j}"][name]["kernel"], params[f"blocks_{i}"][name]["kernel"]
            if new_block and name in ("out", "fc2"):
                assert not got.any()
            else:
                np.testing.assert_array_equal(got, was)

    # the zeroed projections get gradients at once: the new blocks are not dead
    import jax

    def loss(p):
        return jnp.sum(VLA(dcfg).apply({"params": p}, *_inputs(dcfg)) ** 2)

    g = jax.grad(loss)(jax.tree_util.tree_map(jnp.asarray, deep))
    j_new = next(j for j in range(1, new) if src[j] == src[j - 1])
    assert float(jnp.abs(g[f"blocks_{j_new}"]["fc2"]["kernel"]).max()) > 0
    assert float(jnp.abs(g[f"blocks_{j_new}"]["out"]["kernel"]).max()) > 0


def test_insert_after_spreads_the_new_blocks():
    assert widen_lib.insert_after(4, 6) == [1, 3]
    assert widen_lib.insert_after(4, 8) == [0, 1, 2, 3]
    assert widen_lib.insert_after(4, 5) == [3]


def test_bad_depths_are_named_and_the_cli_deepens(tmp_path):
    cfg = preset("tiny", vocab_size=V, width=16, heads=2, layers=2)
    params = noisy_params(cfg)
    for bad in (2, 1, 5, 3.0):
        with pytest.raises(ValueError, match="layers"):
            widen_lib.deepen(params, cfg, bad)
    ckpt_lib.export(params, cfg, Tokenizer.build(), tmp_path / "src", "float32")
    assert widen_lib.main([str(tmp_path / "src"), str(tmp_path / "deep"), "--layers", "3"]) == 0
    deep, dcfg, _ = ckpt_lib.load(tmp_path / "deep")
    assert (dcfg.width, dcfg.layers) == (16, 3)
    ref = _logits(params, cfg)
    np.testing.assert_allclose(_logits(deep, dcfg), ref, atol=1e-5 * np.abs(ref).max())
    assert widen_lib.main([str(tmp_path / "src"), str(tmp_path / "both"), "--factor", "2", "--layers", "4",
                           "--noise", "0"]) == 0
    both, bcfg, _ = ckpt_lib.load(tmp_path / "both")
    assert (bcfg.width, bcfg.layers) == (32, 4)
    assert widen_lib.main([str(tmp_path / "src"), str(tmp_path / "same"), "--factor", "1"]) == 1  # no growth asked
    assert not (tmp_path / "same").exists()
    np.testing.assert_allclose(_logits(both, bcfg), ref, atol=2e-4 * np.abs(ref).max())
