"""Model units: tokenizer, mask, example layout, cached vs uncached decode, the action grammar."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_fakes import noisy_params

from data import prompts
from langtable import codec
from model.checkpoint import stack_params
from model.decode import (
    Decoder,
    allowed_tokens,
    answer_slots,
    encode_prompts,
    greedy,
    greedy_uncached,
    ordinal_table,
)
from model.tokenizer import BOS_ID, EOS_ID, PAD_ID, UNK_ID, Tokenizer
from model.train import encode_examples
from model.vla import (
    VLA,
    ImageEncoder,
    VLAConfig,
    attend,
    attention_mask,
    flops,
    init_params,
    matmul_bf16,
    preset,
    train_mflop,
)


@pytest.fixture(scope="module")
def tok():
    return Tokenizer.build()


def test_tokenizer_round_trips(tok):
    texts = [prompts.action_prompt("push the red moon to the blue cube", np.array([0.3, 0.1])),
             prompts.instruction_prompt(), prompts.success_prompt("slide the star up"),
             "push the green star to the top left corner", "3 -4", "-10 10 0 0", "yes", "",
             "  two  spaces", "Weird, CASE: word?!"]
    for t in texts:
        assert tok.decode(tok.encode(t)) == t
        assert UNK_ID not in tok.encode(t)
    assert tok.decode(tok.encode("3 4", bos=True, eos=True) + [PAD_ID, 7]) == "3 4"
    assert Tokenizer.from_json(tok.to_json()).pieces == tok.pieces
    for bad in ("[]", '{"kind": "langtable-word-tokenizer", "pieces": null}',
                '{"kind": "langtable-word-tokenizer", "pieces": [1, 2]}'):
        with pytest.raises(ValueError):  # an edited file: a ValueError, not a TypeError
            Tokenizer.from_json(bad)


def test_every_answer_integer_is_one_token(tok):
    for v in prompts.answer_integers():
        ids = tok.encode(str(v))
        assert len(ids) == 1 and tok.decode(ids) == str(v)
    assert [tok.decode([i]) for i in tok.action_ids] == [str(v) for v in codec.VALUES]
    assert len(tok.encode(prompts.action_prompt("push the red moon to the blue cube"))) <= 20


def test_unseen_words_spell_out_and_stay_distinct(tok):
    a, b = tok.encode("scoot the purple banana"), tok.encode("scoot the violet banana")
    assert a != b and UNK_ID not in a + b
    assert tok.decode(a) == "scoot the purple banana"
    assert len(tok.encode("zebra")) == 1 + len("zebra")  # space marker + one token per letter
    assert tok.decode(tok.encode("héllo")) == "h\ufffdllo"  # non-ASCII: <unk>, never a crash


def test_every_prompt_word_is_one_token_of_the_shipped_vocabulary(tok):
    """Each task's prompt is spelled in whole words of the default vocabulary, and that vocabulary
    is still the shipped policy's, so a new task (goal) trains from the shipped checkpoint."""
    instr = "push the red moon to the blue cube"
    for p in (prompts.action_prompt(instr), prompts.goal_prompt(instr), prompts.locate_prompt("red moon"),
              prompts.relative_prompt("red moon"), prompts.position_prompt(), prompts.timesteps_prompt()):
        assert not any(tok.pieces[i].isalpha() and len(tok.pieces[i]) == 1 for i in tok.encode(p)), p  # none spelled out
    shipped = Tokenizer.load(Path(__file__).parents[1] / "model/checkpoints/default/tokenizer.json")
    assert shipped.pieces == tok.pieces


def test_tokenizer_json_round_trip(tok, tmp_path):
    tok.save(tmp_path / "tokenizer.json")
    again = Tokenizer.load(tmp_path / "tokenizer.json")
    assert again.pieces == tok.pieces
    (tmp_path / "bad.json").write_text('{"pieces": ["a"]}')
    with pytest.raises(ValueError, match="tokenizer"):
        Tokenizer.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="str"):
        tok.encode(3)


def test_attention_mask_prefix_lm():
    mask_ar = jnp.array([[0, 0, 0, 1, 1, 1]])
    valid = jnp.array([[1, 1, 0, 1, 1, 0]], bool)  # a padded prompt slot and a trailing pad
    m = np.asarray(attention_mask(mask_ar, valid))[0]
    assert m.shape == (6, 6)
    want = np.array([[1, 1, 0, 0, 0, 0],   # prefix: full attention over the valid prefix
                     [1, 1, 0, 0, 0, 0],
                     [1, 1, 0, 0, 0, 0],
                     [1, 1, 0, 1, 0, 0],   # <bos>: prefix and itself
                     [1, 1, 0, 1, 1, 0],   # answer: causal
                     [1, 1, 0, 1, 1, 0]], bool)
    np.testing.assert_array_equal(m, want)


def test_attend_is_masked_softmax_attention_and_its_gradient():
    """The attention core (normalised after the value matmul) against the textbook form, values
    and gradients, with a prefix-LM mask that leaves some rows one key."""
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.standard_normal((2, 3, 5, 4), np.float32)) for _ in range(3))
    mask = attention_mask(jnp.array([[0, 0, 1, 1, 1], [0, 1, 1, 1, 1]]), jnp.ones((2, 5), bool))

    def textbook(q, k, v, mask):
        logits = jnp.einsum("bhtd,bhsd->bhts", q, k) / 2.0 + jnp.where(mask[:, None], 0.0, -jnp.inf)
        return jnp.einsum("bhts,bhsd->bhtd", jax.nn.softmax(logits, axis=-1), v)

    np.testing.assert_allclose(attend(q, k, v, mask), textbook(q, k, v, mask), rtol=1e-5, atol=1e-6)
    loss = [jax.grad(lambda q, k, v, f=f: (f(q, k, v, mask) ** 3).sum(), argnums=(0, 1, 2))
            for f in (attend, textbook)]
    for a, b in zip(loss[0](q, k, v), loss[1](q, k, v), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_encode_prompts_pads_to_the_length_asked_unless_a_prompt_is_longer(tok):
    texts = ["Q: where is the arm? A:", "Q: did the robot push the red moon? A:"]
    longest = max(len(tok.encode(t)) for t in texts)
    assert encode_prompts(tok, texts)[0].shape == (2, longest)
    assert encode_prompts(tok, texts, longest + 3)[0].shape == (2, longest + 3)  # not rounded up to 8
    ids, lens, _ = encode_prompts(tok, texts, longest - 1)  # too short: the next multiple of 8
    assert ids.shape == (2, 8 * -(-longest // 8)) and list(lens) == [len(tok.encode(t)) for t in texts]


def test_encode_examples_layout(tok):
    cfg = preset("tiny", vocab_size=len(tok))
    ex = encode_examples(tok, cfg, ["Q: where is the arm? A:", "Q: did the robot x? A:"],
                         ["12 30", "yes"])
    p0 = len(tok.encode("Q: where is the arm? A:"))
    assert ex["tokens"].shape[1] % 8 == 0
    assert ex["tokens"][0, p0] == BOS_ID and ex["mask_ar"][0, : p0].sum() == 0
    assert ex["mask_ar"][0, p0] == 1
    got = ex["targets"][0][ex["loss_mask"][0] > 0]
    np.testing.assert_array_equal(got, tok.encode("12 30") + [EOS_ID])
    assert ex["loss_mask"][1].sum() == 2  # "yes" + <eos>
    np.testing.assert_array_equal(ex["pos"][0, : p0 + 4], np.arange(p0 + 4))
    with pytest.raises(ValueError, match="max_text_len"):
        encode_examples(tok, cfg, ["word " * 60], ["1 2"])


def test_presets_and_flops(tok):
    v = len(tok)
    mf = {n: train_mflop(preset(n), 24, v) for n in ("tiny", "small", "base")}
    assert mf["tiny"] < mf["small"] < mf["base"]
    assert train_mflop(preset("small"), 24, v) == pytest.approx(3 * flops(preset("small"), 24, v) / 1e6)
    cfg = preset("small", chunk=4, execute=2, effector_in_prompt=True, vocab_size=v)
    assert VLAConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="execute"):
        preset("small", chunk=2, execute=3)
    with pytest.raises(ValueError, match="preset"):
        preset("huge")
    with pytest.raises(ValueError, match="posemb"):
        preset("small", posemb="rope")


def test_sincos_posemb_tells_every_cell_apart():
    from model.vla import sincos_2d
    pe = sincos_2d(6, 8, 64)
    assert pe.shape == (48, 64) and pe.dtype == np.float32
    d = np.linalg.norm(pe[:, None] - pe[None], axis=-1)
    assert d[~np.eye(48, dtype=bool)].min() > 0.1  # distinct cells, distinct codes
    assert d[0, 1] < d[0, 7]  # nearer cells, nearer codes
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_2d(6, 8, 30)


@pytest.mark.parametrize("variant", [{}, {"fuse_frames": True, "posemb": "sincos", "scaled_embed": True},
                                     {"num_embed": True, "plan": "absolute"}])
def test_cached_decode_equals_uncached(tok, variant):
    cfg = preset("tiny", vocab_size=len(tok), chunk=2, **variant)
    params = noisy_params(cfg)
    rng = np.random.default_rng(0)
    texts = [prompts.action_prompt("push the red moon to the blue cube"),
             prompts.instruction_prompt(), prompts.position_prompt(),
             prompts.action_prompt("slide the star up", np.array([0.4, 0.1]))]
    frames = jnp.asarray(rng.integers(0, 256, (4, 2, 96, 128, 3), dtype=np.uint8))
    prompt, lens, is_action = encode_prompts(tok, texts, 28)
    ints = len(answer_slots(tok, cfg))
    steps = ints + 3
    allowed = jnp.asarray(allowed_tokens(tok, answer_slots(tok, cfg), steps))
    args = (params, cfg, allowed, frames, jnp.asarray(prompt), jnp.asarray(lens),
            jnp.asarray(is_action), steps)
    cached = np.asarray(greedy(*args))
    ref = np.asarray(greedy_uncached(*args))
    np.testing.assert_array_equal(cached, ref)
    assert len(set(cached[1].tolist())) > 1  # the free-text rows made real choices
    assert cached[0, ints] == EOS_ID and cached[0, ints + 1] == PAD_ID  # the integers, <eos>, then pads


def test_ensemble_decode_is_the_mean_of_its_members_distributions(tok):
    """An ensemble (params stacked on a leading axis) decodes from the mean of its members'
    probabilities: cached equals the uncached reference, which averages member by member; an
    ensemble of one model twice decodes as that model; two different members give a third answer
    on some rows."""
    cfg = preset("tiny", vocab_size=len(tok), chunk=2)
    a, b = noisy_params(cfg), noisy_params(cfg, seed=1)
    rng = np.random.default_rng(0)
    texts = [prompts.action_prompt("push the red moon to the blue cube"), prompts.instruction_prompt()] * 4
    frames = jnp.asarray(rng.integers(0, 256, (8, 2, 96, 128, 3), dtype=np.uint8))
    prompt, lens, is_action = encode_prompts(tok, texts, 28)
    steps = len(answer_slots(tok, cfg)) + 3
    allowed = jnp.asarray(allowed_tokens(tok, answer_slots(tok, cfg), steps))
    args = (cfg, allowed, frames, jnp.asarray(prompt), jnp.asarray(lens), jnp.asarray(is_action), steps)

    def stack(*trees):
        return stack_params(list(trees))

    one = {k: np.asarray(greedy(p, *args)) for k, p in (("a", a), ("b", b))}
    twice = np.asarray(greedy(stack(a, a), *args, ensemble=True))
    np.testing.assert_array_equal(twice, one["a"])
    both = np.asarray(greedy(stack(a, b), *args, ensemble=True))
    np.testing.assert_array_equal(both, np.asarray(greedy_uncached(stack(a, b), *args, ensemble=True)))
    assert not np.array_equal(one["a"], one["b"])
    assert (both != one["a"]).any() and (both != one["b"]).any()
    # the median rule and a logit bias act on the mixture the same way, cached or not
    order = jnp.asarray(ordinal_table(answer_slots(tok, cfg), steps))
    bias = jnp.asarray(rng.normal(0, 2, (8, steps, len(tok))), jnp.float32)
    kw = {"order": order, "bias": bias, "ensemble": True}
    np.testing.assert_array_equal(np.asarray(greedy(stack(a, b), *args, **kw)),
                                  np.asarray(greedy_uncached(stack(a, b), *args, **kw)))


def test_fused_frames_one_token_set_that_sees_both_frames(tok):
    split, fused = (preset("tiny", vocab_size=len(tok), fuse_frames=f) for f in (False, True))
    assert fused.image_tokens == split.image_tokens // 2 == split.tokens_per_frame
    assert flops(fused, 24) < flops(split, 24)
    rng = np.random.default_rng(0)
    frames = jnp.asarray(rng.integers(0, 256, (2, 2, 96, 128, 3), dtype=np.uint8))
    enc = ImageEncoder(fused)
    params = enc.init(jax.random.PRNGKey(0), frames)
    out = np.asarray(enc.apply(params, frames))
    assert out.shape == (2, fused.image_tokens, fused.width)
    swapped = np.asarray(enc.apply(params, frames[:, ::-1]))
    assert not np.allclose(out, swapped)  # the order of the frames (motion) is visible


def _conv_stem(params, frames, cfg):
    """The stem as what it claims to be: stride-s convolutions over each token set's image
    (the fused image's channels frame-major), GELU between -> (B * sets, gh * gw, img_width)."""
    b, f, h, w, _ = frames.shape
    img = frames.transpose(0, 2, 3, 1, 4).reshape(b, 1, h, w, 3 * f) if cfg.fuse_frames else frames
    x = img.reshape(-1, h, w, img.shape[-1]).astype(jnp.float32) / 127.5 - 1.0
    n = len(cfg.stem_strides)
    for i, s in enumerate(cfg.stem_strides):
        k, bias = params[f"stem{i}"]["kernel"], params[f"stem{i}"]["bias"]
        k = k.reshape(s, s, x.shape[-1], k.shape[-1])
        x = jax.lax.conv_general_dilated(x, k, (s, s), "VALID",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                         precision=jax.lax.Precision.HIGHEST) + bias
        if i < n - 1:
            x = jax.nn.gelu(x)
    return x.reshape(x.shape[0], -1, x.shape[-1])


@pytest.mark.parametrize("fuse,stem", [(True, "conv"), (False, "conv"), (True, "patch"), (False, "patch")])
def test_stem_is_its_strided_convolutions(tok, fuse, stem):
    """The space-to-depth matmuls compute the non-overlapping convolutions the docstring
    names, over the fused image's frame-major channels or over each frame."""
    cfg = preset("tiny", vocab_size=len(tok), fuse_frames=fuse, stem=stem,
                 conv_channels=(8, 12), patch=32)
    frames = np.random.default_rng(1).integers(0, 256, (3, 2, 96, 128, 3), dtype=np.uint8)
    enc = ImageEncoder(cfg)
    params = enc.init(jax.random.PRNGKey(0), frames)
    noise = np.random.default_rng(2)  # biases start at zero: make them count
    params = jax.tree_util.tree_map(lambda a: a + 0.1 * noise.standard_normal(a.shape, np.float32),
                                    params)
    _, inter = enc.apply(params, frames, capture_intermediates=True, mutable=["intermediates"])
    last = f"stem{len(cfg.stem_strides) - 1}"
    got = np.asarray(inter["intermediates"][last]["__call__"][0])
    ref = np.asarray(_conv_stem(params["params"], jnp.asarray(frames), cfg))
    np.testing.assert_allclose(got.reshape(ref.shape), ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("chunk,plan", [(1, ""), (4, ""), (1, "relative"), (2, "absolute"), (4, "relative")])
def test_constrained_decoding_always_parses(tok, chunk, plan):
    """Untrained (random) weights: every action answer still parses, also where it is longer
    than max_new (4 plan + 8 action integers against 10) in a batch mixed with another task's
    prompt, as training's eval decodes; other tasks are free."""
    rng = np.random.default_rng(chunk)
    cfg = preset("tiny", vocab_size=len(tok), chunk=chunk, execute=1, plan=plan)
    texts = [prompts.action_prompt(s) for s in
             ("push the red moon to the blue cube", "scoot the zebra leftwards", "move it")]
    texts.append(prompts.instruction_prompt())
    frames = rng.integers(0, 256, (4, 2, 96, 128, 3), dtype=np.uint8)
    free = set()
    for seed in range(3):
        dec = Decoder(noisy_params(cfg, seed), cfg, tok, max_new=10, prompt_len=40)
        answers = dec(frames, texts)
        assert answers[:3] == dec(frames[:3], texts[:3])  # the same answers without the other task
        for answer in answers[:3]:
            words = answer.split(" ")
            assert len(words) == len(answer_slots(tok, cfg))
            if plan:  # the plan's integers come from its own range
                assert {int(w) for w in words[:4]} <= set(prompts.plan_values(plan))
            assert codec.parse(prompts.action_part(answer, plan), chunk).size == 2 * chunk
        free.add(answers[3])
    assert not all(_parses(a, chunk) for a in free)  # the constraint, not luck, made them parse


def _parses(text, chunk):
    try:
        codec.parse(text, chunk)
        return True
    except ValueError:
        return False


def test_integer_features_follow_the_tokenizer_layout(tok):
    """integer_features reads token values from integer_layout: it must be where build put them."""
    from model.tokenizer import integer_layout
    from model.vla import integer_features
    first, values = integer_layout()
    np.testing.assert_array_equal(tok.int_ids(values), first + np.arange(len(values)))
    f = integer_features(len(tok))
    np.testing.assert_allclose(f[tok.int_ids([7, -3])][:, 0], [0.7, -0.3], rtol=1e-6)
    assert not f[: first].any() and not f[first + len(values):].any()  # words carry no value
    assert len({tuple(r) for r in f[first:first + len(values)]}) == len(values)  # all distinct


def test_forced_prefix_is_emitted_and_the_rest_decoded(tok):
    """Teacher forcing at decode time (eval --true-plan): the forced integers come out as given,
    the action after them still obeys the grammar, and cached equals uncached."""
    cfg = preset("tiny", vocab_size=len(tok), plan="relative")
    params = noisy_params(cfg)
    dec = Decoder(params, cfg, tok, prompt_len=40)
    frames = np.random.default_rng(0).integers(0, 256, (2, 2, 96, 128, 3), dtype=np.uint8)
    texts = [prompts.action_prompt("push the red moon to the blue cube")] * 2
    out = dec(frames, texts, forced=["3 -4 10 0", None])
    assert out[0].startswith("3 -4 10 0 ") and len(out[0].split(" ")) == 6
    assert codec.parse(prompts.action_part(out[1], "relative")).shape == (2,)
    prompt, lens, is_action = encode_prompts(tok, texts, 40)
    force = np.full((2, 6), -1, np.int32)
    force[0, :4] = tok.encode("3 -4 10 0")
    args = (params, cfg, dec.allowed, jnp.asarray(frames), jnp.asarray(prompt), jnp.asarray(lens),
            jnp.asarray(is_action), 6, jnp.asarray(force))
    np.testing.assert_array_equal(np.asarray(greedy(*args)), np.asarray(greedy_uncached(*args)))
    with pytest.raises(ValueError, match="longer than the 6 answer tokens"):
        dec(frames, texts, forced=["1 2 3 4 5 6 7", None])


def test_median_pick_takes_the_middle_of_the_integers(tok):
    """The median rule: the smallest value whose cumulative probability reaches 1/2, where argmax
    takes the mode; cached equals uncached; free text stays greedy; a bad rule is named."""
    from model.decode import _median, ordinal_table

    order = jnp.asarray([5, 7, 2, 9, -1])  # ids in value order, -1 padding
    logits = jnp.full((1, 12), -50.0).at[0, jnp.asarray([5, 7, 2, 9])].set(jnp.log(jnp.asarray([0.4, 0.15, 0.15, 0.3])))
    logits = logits.at[0, 11].set(10.0)  # an id outside the slot never counts
    assert int(_median(logits, order)[0]) == 7  # cdf 0.40, 0.55: the second value; argmax: the first
    assert ordinal_table([np.array([4, 5]), np.array([6, 7, 8])], 4).tolist() == [
        [4, 5, -1], [6, 7, 8], [-1, -1, -1], [-1, -1, -1]]

    cfg = preset("tiny", vocab_size=len(tok), chunk=2)
    params = noisy_params(cfg)
    frames = np.random.default_rng(1).integers(0, 256, (3, 2, 96, 128, 3), dtype=np.uint8)
    texts = [prompts.action_prompt("push the red moon to the blue cube"),
             prompts.action_prompt("slide the star up"), prompts.instruction_prompt()]
    med = Decoder(params, cfg, tok, max_new=8, prompt_len=40, pick="median")
    greedy_ = Decoder(params, cfg, tok, max_new=8, prompt_len=40)
    got, want = med(frames, texts), greedy_(frames, texts)
    assert got[2] == want[2]  # free text is greedy under either rule
    for a in got[:2]:
        assert codec.parse(a, 2).size == 4
    many = np.random.default_rng(2).integers(0, 256, (16, 2, 96, 128, 3), dtype=np.uint8)
    acts = [prompts.action_prompt("push the red moon to the blue cube")] * 16
    assert med(many, acts) != greedy_(many, acts)  # the rule is used: some answers differ
    prompt, lens, is_action = encode_prompts(tok, texts, 40)
    bias = np.random.default_rng(3).normal(0, 2, (3, 8, len(tok))).astype(np.float32)
    args = (params, cfg, med.allowed, jnp.asarray(frames), jnp.asarray(prompt), jnp.asarray(lens),
            jnp.asarray(is_action), 8, None, med.order, jnp.asarray(bias))  # the median rule and a bias
    np.testing.assert_array_equal(np.asarray(greedy(*args)), np.asarray(greedy_uncached(*args)))
    with pytest.raises(ValueError, match=r"bias has shape \(3, 2, "):
        med(frames, texts, bias=bias[:, :2])
    with pytest.raises(ValueError, match="unknown pick rule 'mode'"):
        Decoder(params, cfg, tok, pick="mode")


def test_joint_pick_is_the_most_likely_action_pair(tok):
    """The joint rule: each action row gets argmax over (X, Y) of log p(X) + log p(Y | X), scored
    here by the uncached full forward pass for every X; free text, forced and biased rows keep
    the sequential rule; a model whose answer is not one action is refused."""
    cfg = preset("tiny", vocab_size=len(tok))
    params = noisy_params(cfg)
    rng = np.random.default_rng(4)
    n = 12
    frames = rng.integers(0, 256, (n, 2, 96, 128, 3), dtype=np.uint8)
    texts = [prompts.action_prompt(t) for t in ("push the red moon to the blue cube", "slide the star up",
                                               "move the green star to the top left corner")] * 4
    joint = Decoder(params, cfg, tok, prompt_len=40, pick="joint")
    greedy_ = Decoder(params, cfg, tok, prompt_len=40)
    got, seq = joint(frames, texts), greedy_(frames, texts)
    ids = np.asarray(tok.action_ids)
    model = VLA(cfg)
    forward = jax.jit(lambda *a: model.apply({"params": params}, *a))  # one compile per prompt length
    for b in range(n):
        p = tok.encode(texts[b])
        toks = np.array([p + [BOS_ID, int(x)] for x in ids], np.int32)
        mask_ar = np.zeros_like(toks)
        mask_ar[:, len(p):] = 1
        pos = np.tile(np.arange(toks.shape[1], dtype=np.int32), (len(ids), 1))
        logits = np.asarray(forward(np.repeat(frames[b:b + 1], len(ids), 0), toks, pos, mask_ar,
                                    np.ones_like(toks, bool)))
        score = (jax.nn.log_softmax(logits[0, len(p), ids])[:, None]
                 + jax.nn.log_softmax(logits[:, len(p) + 1][:, ids], axis=-1))
        x, y = np.unravel_index(int(np.argmax(score)), score.shape)
        assert codec.parse(got[b]).tolist() == [codec.VALUES[x], codec.VALUES[y]]
    assert got != seq  # the rule is used: some pairs differ from greedy X then Y
    # a biased row (the policy's escape draws) and a forced prefix keep the sequential rule
    bias = np.zeros((n, 2, len(tok)), np.float32)
    bias[0] = rng.normal(0, 3, (2, len(tok)))
    assert joint(frames, texts, bias=bias)[0] == greedy_(frames, texts, bias=bias)[0]
    assert joint(frames, texts, bias=bias)[1:] == got[1:]
    assert joint(frames, texts, forced=["3"] + [None] * (n - 1))[0].split()[0] == "3"
    free = [prompts.instruction_prompt()] + texts[1:]
    assert joint(frames, free)[0] == greedy_(frames, free)[0]
    with pytest.raises(ValueError, match="one-action answer"):
        Decoder(params, preset("tiny", vocab_size=len(tok), chunk=2), tok, pick="joint")
    # the policy names what does not fit as an option error (the checkpoint itself is fine)
    from model.policy import PolicyOptionError, VLAPolicy

    chunked = preset("tiny", vocab_size=len(tok), chunk=2)
    with pytest.raises(PolicyOptionError, match="pick 'joint' scores one-action answers"):
        VLAPolicy(noisy_params(chunked), chunked, tok, pick="joint")
    with pytest.raises(PolicyOptionError, match="pick 'joint' and stick do not combine"):
        VLAPolicy(params, cfg, tok, pick="joint", stick=0.5)
    assert VLAPolicy(params, cfg, tok, pick="joint", escape=1.0).escape == 1.0


def test_bf16_matmul_and_its_gradients_follow_float32():
    """matmul_bf16's custom VJP gives the float32 product's value and both gradients to
    bfloat16's precision (8 bits of mantissa: a relative error near 2**-8 per operand)."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((40, 24), np.float32))
    w = jnp.asarray(rng.standard_normal((24, 16), np.float32))
    g = jnp.asarray(rng.standard_normal((40, 16), np.float32))

    def loss(f):
        return lambda x, w: jnp.sum(f(x, w) * g)

    exact = jax.grad(loss(lambda a, b: jnp.dot(a, b, precision="highest")), argnums=(0, 1))(x, w)
    got = jax.grad(loss(matmul_bf16), argnums=(0, 1))(x, w)
    for e, a in zip(exact, got, strict=True):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, e, rtol=0.05, atol=0.05 * float(jnp.abs(e).max()))
    # the backward multiplies in bfloat16 too: its products are exactly the bfloat16 ones,
    # the cotangent cast as well (JAX's own gradient would multiply it in float32)
    bf = jnp.bfloat16
    want = (jnp.dot(g.astype(bf), w.astype(bf).T, preferred_element_type=jnp.float32),
            jnp.dot(x.astype(bf).T, g.astype(bf), preferred_element_type=jnp.float32))
    for w_, a in zip(want, got, strict=True):
        np.testing.assert_array_equal(a, w_)
    np.testing.assert_allclose(matmul_bf16(x, w), x @ w, atol=0.1)


def test_bf16_model_shares_parameters_and_decodes_like_float32(tok):
    """matmul_dtype changes how the Dense layers multiply, not the parameters: the same init,
    logits that differ a little (every Dense of the image encoder and the blocks is in bfloat16),
    and mostly the same greedy tokens from the same (noisy) parameters."""
    cfg = preset("tiny", vocab_size=len(tok))
    cb = cfg.replace(matmul_dtype="bfloat16")
    a, b = init_params(cfg), init_params(cb)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                    jax.tree_util.tree_leaves(b), strict=True))
    params = noisy_params(cfg)
    rng = np.random.default_rng(0)
    texts = [prompts.action_prompt("push the red moon to the blue cube"), prompts.instruction_prompt()] * 4
    frames = jnp.asarray(rng.integers(0, 256, (8, 2, 96, 128, 3), dtype=np.uint8))
    prompt, lens, is_action = encode_prompts(tok, texts, 28)
    steps = 6
    allowed = jnp.asarray(allowed_tokens(tok, answer_slots(tok, cfg), steps))
    out = [np.asarray(greedy(params, c, allowed, frames, jnp.asarray(prompt), jnp.asarray(lens),
                             jnp.asarray(is_action), steps)) for c in (cfg, cb)]
    assert (out[0] == out[1]).mean() >= 0.8
    args = (frames, jnp.asarray(rng.integers(0, len(tok), (8, 20)), jnp.int32),
            jnp.tile(jnp.arange(20), (8, 1)), jnp.zeros((8, 20), bool), jnp.ones((8, 20), bool))
    logits = [np.asarray(VLA(c).apply({"params": params}, *args)) for c in (cfg, cb)]
    assert not np.array_equal(*logits)  # the bfloat16 path ran
    np.testing.assert_allclose(*logits, atol=0.05 * float(np.abs(logits[0]).max()))
    # the flag reaches the image encoder, not only the blocks
    enc = [np.asarray(ImageEncoder(c).apply({"params": params["image"]}, frames)) for c in (cfg, cb)]
    assert not np.array_equal(*enc)
    with pytest.raises(ValueError, match="matmul_dtype"):
        preset("tiny", matmul_dtype="float16")
