"""Batched decoding with a KV cache, and the action-grammar output constraint.

Layout of a decode: [image tokens; prompt padded to P; <bos>; generated...]. The prefix is run
once (`VLA.prefill`), then one token per step (`VLA.step`) against the cache; pads are
masked as keys and text positions count valid tokens only, so the result equals the
uncached forward pass (`greedy_uncached`, the reference the tests compare against).

Constraint (RT-2's): for an action prompt (data.prompts.is_action_prompt) the first n =
`len(answer_slots(tok, cfg))` steps may only emit integer tokens (a plan's 4, with cfg.plan:
its data.prompts.plan_values; then the 2k actions' -10..10) and step n only <eos>, so every action output parses with langtable.codec.parse (after
data.prompts.action_part), trained or not. Masking the other logits to -inf is the
whole mechanism. Other prompts decode the full vocabulary (never <pad>, <bos> or <unk>).

Which integer (`pick`): "argmax" takes the most likely token (greedy, the default). "median"
takes, at each integer slot of an action answer, the median of the model's distribution over
that slot's integers in value order: the smallest value whose cumulative probability reaches
1/2. The median minimises expected L1 in bins, the error the control pays for; argmax
minimises the chance of a wrong bin and, when the mass is spread over neighbouring bins, can
sit far from the middle. Every later token is conditioned on the integers picked before it,
and free-text prompts are greedy either way. "joint" takes, for a one-action answer ("X Y"),
the pair that maximises p(X) p(Y | X) over all 21 x 21 pairs (the most likely action, where
greedy takes the most likely X and then its best Y): one cached step per candidate X, batched.
Rows whose logits carry a bias (the policy's `escape` draws, `stick`) or a forced prefix keep
the sequential rule, so a sampled row is still a draw at its temperature.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from data import prompts as prompts_lib
from model.tokenizer import BOS_ID, EOS_ID, PAD_ID, UNK_ID, Tokenizer
from model.vla import VLA, VLAConfig


def encode_prompts(tok: Tokenizer, texts: list[str], length: int | None = None):
    """Prompts -> ids int32 (B, P) right-padded, lengths int32 (B,), is_action bool (B,).

    P = `length`, or the next multiple of 8 when a prompt is longer (unseen words spelled out).
    """
    ids = [tok.encode(t) for t in texts]
    longest = max(len(i) for i in ids)
    p = longest if length is None else length if longest <= length else 8 * -(-longest // 8)
    out = np.full((len(ids), p), PAD_ID, np.int32)
    for r, i in enumerate(ids):
        out[r, : len(i)] = i
    lens = np.array([len(i) for i in ids], np.int32)
    is_action = np.array([prompts_lib.is_action_prompt(t) for t in texts], bool)
    return out, lens, is_action


def answer_slots(tok: Tokenizer, cfg: VLAConfig) -> list[np.ndarray]:
    """The token ids allowed at each integer of an action answer: the plan's, then 2k actions'."""
    plan = [tok.int_ids(prompts_lib.plan_values(cfg.plan))] * prompts_lib.PLAN_INTS if cfg.plan else []
    return plan + [tok.action_ids] * (2 * cfg.chunk)


def allowed_tokens(tok: Tokenizer, slots: list[np.ndarray], steps: int) -> np.ndarray:
    """(2, steps, V) bool: row 0 free text, row 1 the action grammar (the slots' integers, then eos)."""
    v = len(tok)
    free = np.ones(v, bool)
    free[[PAD_ID, BOS_ID, UNK_ID]] = False
    table = np.zeros((2, steps, v), bool)
    table[0] = free
    for t in range(steps):
        if t < len(slots):
            table[1, t, slots[t]] = True
        elif t == len(slots):
            table[1, t, EOS_ID] = True
        else:
            table[1, t, PAD_ID] = True
    return table


PICKS = ("argmax", "median", "joint")


def ordinal_table(slots: list[np.ndarray], steps: int) -> np.ndarray:
    """(steps, K) int32: slot t's token ids in value order, -1 padded (K = the widest slot);
    rows past the integer slots are all -1. The median rule reads it."""
    k = max((len(s) for s in slots), default=1)
    table = np.full((steps, k), -1, np.int32)
    for t, s in enumerate(slots[:steps]):
        table[t, :len(s)] = s
    return table


def _median(logits, order_t):
    """(B, V) logits restricted to order_t's ids (K,), in value order -> (B,) the median's id."""
    ids = jnp.maximum(order_t, 0)
    z = jnp.where(order_t >= 0, logits[:, ids], -jnp.inf)
    cdf = jnp.cumsum(jax.nn.softmax(z, axis=-1), axis=-1)
    return ids[jnp.argmax(cdf >= 0.5, axis=-1)]


def _pick(logits, allowed_t, is_action, done, forced_t, order_t=None, bias_t=None):
    """The token under the per-example constraint (argmax; the median of the integers where
    order_t (K,) names a slot), or the forced token where forced_t >= 0; <pad> once a row has
    emitted <eos>. bias_t (B, V) is added to the logits first."""
    if bias_t is not None:
        logits = logits + bias_t
    allow = jnp.where(is_action[:, None], allowed_t[1], allowed_t[0])
    tok = jnp.argmax(jnp.where(allow, logits, -jnp.inf), axis=-1).astype(jnp.int32)
    if order_t is not None:
        slot = is_action & (order_t[0] >= 0)
        tok = jnp.where(slot, _median(logits, order_t).astype(jnp.int32), tok)
    tok = jnp.where(forced_t >= 0, forced_t, tok)
    tok = jnp.where(done, PAD_ID, tok)
    return tok, done | (tok == EOS_ID)


def _prefix(prompt, lens):
    """Prefix text [prompt padded; <bos>]: tokens, positions, mask_ar, valid, each (B, P+1)."""
    b, p = prompt.shape
    tokens = jnp.concatenate([prompt, jnp.full((b, 1), BOS_ID, jnp.int32)], axis=1)
    valid = jnp.concatenate([jnp.arange(p)[None] < lens[:, None], jnp.ones((b, 1), bool)], axis=1)
    pos = jnp.where(valid, jnp.cumsum(valid, axis=1) - 1, 0)
    mask_ar = jnp.zeros((b, p + 1), jnp.int32).at[:, p].set(1)
    return tokens, pos, mask_ar, valid


def _mixture(apply, in_axes):
    """apply(params, *args) -> (logits (B, V), caches), vmapped over an ensemble's stacked
    params (E, ...) and its caches (in_axes: 0 for those, None for shared arguments) -> (log of
    the mean of the E members' probabilities, caches (E, ...)). A mixture, not a product: a
    member that is sure cannot veto the others."""
    def mixed(*args):
        logits, caches = jax.vmap(apply, in_axes=in_axes)(*args)
        e = logits.shape[0]
        return jax.nn.logsumexp(jax.nn.log_softmax(logits, axis=-1), axis=0) - jnp.log(e), caches
    return mixed


@functools.partial(jax.jit, static_argnames=("cfg", "steps", "ensemble"))
def greedy(params, cfg: VLAConfig, allowed, frames, prompt, lens, is_action, steps: int, forced=None,
           order=None, bias=None, ensemble: bool = False, joint=None):
    """KV-cached decode -> int32 (B, steps) tokens (<pad> after <eos>).

    frames uint8 (B, F, H, W, 3); prompt int32 (B, P); lens (B,); is_action bool (B,);
    allowed (2, >=steps, V) from `allowed_tokens`; forced int32 (B, steps) or None: a token id
    to emit instead of choosing (a teacher-forced answer prefix), -1 where the model chooses;
    order (>=steps, K) from `ordinal_table` for the median rule, None for argmax; bias float32
    (B, steps, V) or None: added to step t's logits before choosing (the policy's `stick`).
    ensemble: params is E models' params stacked on a leading axis
    (model.checkpoint.stack_params), and each token is chosen from the mean of their
    distributions (`_mixture`). joint: int32 (K,) the action integers' token ids, or None: the
    "joint" pick rule for one-action answers (`_joint_pair`).
    """
    model = VLA(cfg)
    b = prompt.shape[0]
    forced = jnp.full((b, steps), -1, jnp.int32) if forced is None else forced
    tokens, pos, mask_ar, valid = _prefix(prompt, lens)
    s0 = cfg.image_tokens + tokens.shape[1]

    def prefill(p):
        return model.apply({"params": p}, frames, tokens, pos, mask_ar, valid, s0 + steps, method=VLA.prefill)

    def step(p, caches, tok, lens_t, key_valid, i):
        return model.apply({"params": p}, tok, lens_t, caches, key_valid, i, method=VLA.step)

    if ensemble:
        prefill, step = _mixture(prefill, 0), _mixture(step, (0, 0, None, None, None, None))
    logits, caches = prefill(params)
    key_valid = jnp.concatenate([jnp.ones((b, cfg.image_tokens), bool), valid,
                                 jnp.zeros((b, steps), bool)], axis=1)
    row = (lambda t: None) if order is None else (lambda t: order[t])
    add = (lambda t: None) if bias is None else (lambda t: bias[:, t])
    tok, done = _pick(logits, allowed[:, 0], is_action, jnp.zeros(b, bool), forced[:, 0], row(0), add(0))
    out = jnp.zeros((b, steps), jnp.int32).at[:, 0].set(tok)

    def body(t, carry):  # feed token t-1, pick token t
        out, caches, key_valid, done = carry
        key_valid = key_valid.at[:, s0 + t - 1].set(True)
        logits, caches = step(params, caches, out[:, t - 1], lens + t, key_valid, s0 + t - 1)
        tok, done = _pick(logits, allowed[:, t], is_action, done, forced[:, t], row(t), add(t))
        return out.at[:, t].set(tok), caches, key_valid, done

    if joint is not None:  # before the loop: the prefix's caches, only the prompt's keys valid
        pair = _joint_pair(joint, logits, caches, key_valid, lens, s0, step, params)
    out, *_ = jax.lax.fori_loop(1, steps, body, (out, caches, key_valid, done))
    if joint is None:
        return out
    free = is_action & jnp.all(forced < 0, axis=1)  # rows the rule applies to
    if bias is not None:
        free = free & jnp.all(bias == 0, axis=(1, 2))
    return out.at[:, :2].set(jnp.where(free[:, None], pair, out[:, :2]))


def _joint_pair(ids, logits0, caches, key_valid, lens, s0, step, params):
    """The "joint" rule: ids (K,) the action integers' token ids in value order; logits0 (B, V)
    the prefix's last logits, caches and key_valid the prefix's -> the token pair (B, 2) that
    maximises log p(X) + log p(Y | X), one cached step for each of the K candidate X (batched
    B * K)."""
    b, k = logits0.shape[0], ids.shape[0]
    lp0 = jax.nn.log_softmax(logits0[:, ids], axis=-1)  # (B, K)
    tiled = jax.tree_util.tree_map(lambda c: jnp.repeat(c, k, axis=0), caches)
    kv = jnp.repeat(key_valid, k, axis=0).at[:, s0].set(True)
    logits1, _ = step(params, tiled, jnp.tile(ids, b), jnp.repeat(lens + 1, k), kv, s0)
    lp1 = jax.nn.log_softmax(logits1[:, ids], axis=-1).reshape(b, k, k)  # (B, X, Y)
    best = jnp.argmax((lp0[:, :, None] + lp1).reshape(b, k * k), axis=-1)
    pair = jnp.stack([ids[best // k], ids[best % k]], axis=1).astype(jnp.int32)
    return pair


@functools.partial(jax.jit, static_argnames=("cfg",))
def _full_logits(params, cfg, frames, tokens, pos, mask_ar, valid, t):
    logits = VLA(cfg).apply({"params": params}, frames, tokens, pos, mask_ar, valid)
    return jax.lax.dynamic_index_in_dim(logits, t, axis=1, keepdims=False)


def greedy_uncached(params, cfg: VLAConfig, allowed, frames, prompt, lens, is_action, steps: int,
                    forced=None, order=None, bias=None, ensemble: bool = False):
    """Reference decode without a cache: the full forward pass at every step, over the
    sequence [prompt padded; <bos>; generated so far; not-yet-valid slots]. An ensemble's
    members run one by one, their probabilities averaged here."""
    b, p = prompt.shape
    tokens, pos, mask_ar, valid = _prefix(jnp.asarray(prompt), jnp.asarray(lens))
    grow = jnp.zeros((b, steps), jnp.int32)
    tokens = jnp.concatenate([tokens, grow], axis=1)
    pos = jnp.concatenate([pos, jnp.asarray(lens)[:, None] + 1 + jnp.arange(steps)[None]], axis=1)
    mask_ar = jnp.concatenate([mask_ar, jnp.ones_like(grow)], axis=1)
    valid = jnp.concatenate([valid, jnp.zeros((b, steps), bool)], axis=1)
    done = jnp.zeros(b, bool)
    forced = jnp.full((b, steps), -1, jnp.int32) if forced is None else jnp.asarray(forced)
    out = []
    members = ([jax.tree_util.tree_map(lambda x, i=i: x[i], params)
                for i in range(jax.tree_util.tree_leaves(params)[0].shape[0])] if ensemble else [])
    for t in range(steps):
        if ensemble:
            probs = [jax.nn.softmax(_full_logits(m, cfg, frames, tokens, pos, mask_ar, valid, p + t), axis=-1)
                     for m in members]
            logits = jnp.log(sum(probs) / len(probs))
        else:
            logits = _full_logits(params, cfg, frames, tokens, pos, mask_ar, valid, p + t)
        tok, done = _pick(logits, allowed[:, t], jnp.asarray(is_action), done, forced[:, t],
                          None if order is None else jnp.asarray(order)[t],
                          None if bias is None else jnp.asarray(bias)[:, t])
        out.append(tok)
        if t + 1 < steps:
            tokens = tokens.at[:, p + 1 + t].set(tok)
            valid = valid.at[:, p + 1 + t].set(True)
    return jnp.stack(out, axis=1)


class Decoder:
    """Text in, text out: prompts (list[str]) + frames -> decoded answers (list[str])."""

    def __init__(self, params, cfg: VLAConfig, tok: Tokenizer, max_new: int = 24,
                 prompt_len: int | None = None, pick: str = "argmax", ensemble: bool = False):
        if pick not in PICKS:
            raise ValueError(f"unknown pick rule {pick!r}: expected one of {PICKS}")
        self.params, self.cfg, self.tok, self.pick = params, cfg, tok, pick
        self.ensemble = bool(ensemble)  # params stacked (E, ...): model.checkpoint.ensemble
        self.max_new = max_new
        self.prompt_len = prompt_len  # fixed padding avoids recompiling per batch
        slots = answer_slots(tok, cfg)
        self.ints = len(slots)
        steps = max(max_new, self.ints + 1)
        self.allowed = jnp.asarray(allowed_tokens(tok, slots, steps))
        self.order = jnp.asarray(ordinal_table(slots, steps)) if pick == "median" else None
        self.joint = None
        if pick == "joint":
            if self.ints != 2 or self.ensemble:
                raise ValueError("pick 'joint' needs a one-action answer (no plan, chunk 1) and no ensemble")
            self.joint = jnp.asarray(tok.action_ids, jnp.int32)

    def ids(self, frames, texts: list[str], forced: list[str] | None = None,
            bias: np.ndarray | None = None) -> np.ndarray:
        """forced: per prompt, an answer prefix to emit as given (teacher forcing), or None.
        bias: float32 (B, steps, V) added to the logits, or None; steps is the answer's
        integers when every prompt is an action prompt, else max_new (at least the integers + 1
        where some are)."""
        prompt, lens, is_action = encode_prompts(self.tok, texts, self.prompt_len)
        # The grammar fixes an action answer's length: its integers, the forced eos left implied;
        # in a batch mixed with other tasks, at least those integers and their eos
        steps = (self.ints if is_action.all() else
                 max(self.max_new, self.ints + 1) if is_action.any() else self.max_new)
        if lens.max() + 1 + steps > self.cfg.max_text_len:
            i = int(lens.argmax())
            raise ValueError(f"prompt of {lens[i]} tokens plus {steps} answer tokens exceeds "
                             f"max_text_len={self.cfg.max_text_len}: {texts[i]!r}")
        force = np.full((len(texts), steps), -1, np.int32)
        for i, prefix in enumerate(forced or []):
            ids = self.tok.encode(prefix) if prefix else []
            if len(ids) > steps:
                raise ValueError(f"forced prefix {prefix!r} is longer than the {steps} answer tokens")
            force[i, :len(ids)] = ids
        if bias is not None and np.shape(bias) != (len(texts), steps, len(self.tok)):
            raise ValueError(f"bias has shape {np.shape(bias)}; this decode needs "
                             f"{(len(texts), steps, len(self.tok))} (prompts, answer steps, vocabulary)")
        return np.asarray(greedy(self.params, self.cfg, self.allowed, jnp.asarray(frames),
                                 jnp.asarray(prompt), jnp.asarray(lens), jnp.asarray(is_action),
                                 steps, jnp.asarray(force), self.order,
                                 None if bias is None else jnp.asarray(bias, jnp.float32),
                                 self.ensemble, self.joint))

    def __call__(self, frames, texts: list[str], forced: list[str] | None = None,
                 bias: np.ndarray | None = None) -> list[str]:
        return [self.tok.decode(row) for row in self.ids(frames, texts, forced, bias)]
