"""The VLA network: a ViT over each of two frames feeding a prefix-LM that writes text.

Architecture (PaliGemma's layout, at CPU scale):

    frames uint8 (B, 2, H, W, 3) -> per-frame image encoder (shared weights):
        stem (ViT patch embedding, or a light hierarchical "hMLP" conv stem of non-overlapping
        s x s convolutions), learned 2-D position embedding, `img_layers` ViT blocks,
        optional m x m token merge, projection to the text width, + a learned frame embedding
    -> [image tokens (2 N); prompt tokens; <bos> answer tokens] -> `layers` transformer blocks
    -> tied-embedding logits over the word vocabulary (model/tokenizer.py).

Why a prefix-LM and not PaLI's encoder-decoder: on a 2-core CPU the budget is FLOPs per
example, and the answer is 3 tokens ("X Y" + eos) against ~50 prefix tokens. A single stack
spends every layer on fusing pixels with words (the grounding problem, which is what fails in
the first probe), while an encoder-decoder would split depth between an encoder and a decoder
that mostly idles; one stack also means one attention mask, one KV cache and one code path for
training and decoding. The mask follows big_vision: a `mask_ar` vector (0 = prefix token with
full attention, 1 = autoregressive token) and `attention_mask` is the only place it becomes a
matrix.

Text positions are counted over valid (non-pad) tokens, so a padded prompt puts <bos> at the
same position as an unpadded one: training packs [prompt, <bos>, answer, <eos>, pad...] while
decoding uses [prompt, pad..., <bos>, generated...], and both compute the same function.

FLOPs: `flops(cfg, text_len)` counts matmul FLOPs (a multiply-add = 2) of one forward pass for
one example; training costs ~3x that (forward + backward), which is the MFLOP/example figure
we report (`train_mflop`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from numbers import Integral

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from data import prompts
from langtable import checks
from langtable.render import DEFAULT_SIZE


@dataclass(frozen=True)
class VLAConfig:
    """Network and prompt/target options. Image size in pixels (H, W)."""

    vocab_size: int = 0  # the tokenizer's size (train and checkpoint.load set it)
    image_size: tuple[int, int] = DEFAULT_SIZE  # the env's observation
    frames: int = 2
    posemb: str = "learn"  # image token positions: "learn" (a learned table) or "sincos" (fixed 2-D)
    fuse_frames: bool = False  # stack the frames' channels before the stem: one token set, not F
    # Gemma's embedding scale: token and text-position tables start at std 1/sqrt(width) and
    # enter the stream times sqrt(width) (unit scale, like the image tokens and every block's
    # output); off, they start at std 0.02 and the first block's output drowns which word is
    # where (kept for checkpoints trained that way).
    scaled_embed: bool = False
    stem: str = "conv"  # "patch" (one linear patch embedding) or "conv" (hMLP stem)
    patch: int = 16  # pixels per image token side
    conv_channels: tuple[int, ...] = (16, 32)  # conv stem: widths before the last stage
    img_width: int = 64
    img_layers: int = 0  # ViT blocks per frame before the projection (0: stem tokens only)
    img_heads: int = 2
    token_merge: int = 1  # merge m x m neighbouring image tokens (concatenate) before projecting
    width: int = 64
    layers: int = 4
    heads: int = 2
    mlp_ratio: int = 4
    max_text_len: int = 64  # prompt + <bos> + answer + <eos>
    chunk: int = 1  # actions per action target ("X1 Y1 ... Xk Yk")
    execute: int = 1  # actions of a chunk the policy executes before asking again
    effector_in_prompt: bool = False  # action prompt carries the arm's grid cell
    # The action prompt carries the arm's cell and the named objects' cells (data.prompts, the
    # cells option): the model's own `locate` answers at rollout, noisy true cells in training.
    cells: bool = False
    # The action (and position, locate, relative) inputs are frames (t-1, t); False: (t, t).
    # With the previous frame the model reads the last action off the motion between the two
    # and repeats it (the "copycat" shortcut of behaviour cloning from observation histories,
    # Wen et al. 2020): the oracle's actions change slowly, so offline loss rewards it, and
    # closed loop the arm keeps going the way it went and pushes blocks off the board. Measured
    # on the first shipped policy (history on): its answers matched the previous step's label
    # (L1 0.95 bins) twice as well as the current one (1.90). True for checkpoints without it.
    history: bool = True
    # "relative" or "absolute": the action target starts with a plan, "bR bC gR gC"
    # (data.prompts.plan_answer: where the named block and the goal are), then the action: a
    # chain of thought that makes the model name the state a privileged-state policy acts on
    # before it acts. "" (off) for checkpoints without it.
    plan: str = ""
    # Integer tokens' embeddings (tied: inputs and output logits) gain a learned projection of
    # fixed features of their value (integer_features): "7" starts next to "6", so arithmetic
    # on plan and action tokens need not be learned from 60 unrelated vectors. The projection
    # starts at zero, so a run started from a checkpoint without it begins where that one was.
    num_embed: bool = False
    # "bfloat16": every Dense multiplies in bfloat16 with float32 accumulation (matmul_bf16);
    # parameters, LayerNorms, attention, softmax, the tied output logits and the loss stay
    # float32. On this project's 2-core Xeon it is slower than float32 at `small`'s shapes
    # (README, Speed); it is meant for wider models and GPUs. Checkpoints store float32
    # parameters either way.
    matmul_dtype: str = "float32"

    def __post_init__(self):
        checks.integer("vocab_size (0: set from the tokenizer)", self.vocab_size, 0)
        if len(self.image_size) != 2:
            raise ValueError(f"image_size must be (height, width) pixels, got {self.image_size}")
        positive = ("frames", "patch", "img_width", "img_heads", "token_merge", "width", "layers", "heads",
                    "mlp_ratio", "max_text_len", "chunk", "execute")
        for name in positive:  # 0 or less divides by zero, or builds a model with no blocks
            checks.integer(name, getattr(self, name), 1)
        if self.img_layers < 0 or any(not isinstance(v, Integral) or v < 1 for v in (*self.image_size, *self.conv_channels)):
            raise ValueError(f"image_size and conv_channels must be positive integers and img_layers >= 0, "
                             f"got {self.image_size}, {self.conv_channels}, {self.img_layers}")
        for name in (*positive, "vocab_size", "img_layers"):  # numpy integers are not JSON: store ints
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("image_size", "conv_channels"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        h, w = self.image_size
        if self.posemb not in ("learn", "sincos"):
            raise ValueError(f"posemb must be 'learn' or 'sincos', got {self.posemb!r}")
        if self.stem not in ("patch", "conv"):
            raise ValueError(f"stem must be 'patch' or 'conv', got {self.stem!r}")
        if h % self.patch or w % self.patch:
            raise ValueError(f"image size {self.image_size} is not a multiple of patch {self.patch}")
        if self.stem == "conv" and self.patch % 2 ** len(self.conv_channels):
            raise ValueError(f"patch {self.patch} must be divisible by 2**{len(self.conv_channels)}")
        g = self.grid
        if g[0] % self.token_merge or g[1] % self.token_merge:
            raise ValueError(f"token grid {g} is not a multiple of token_merge {self.token_merge}")
        if self.width % self.heads or self.img_width % self.img_heads:
            raise ValueError("widths must be divisible by their head counts")
        prompts.prompt_options(self.plan, self.cells, self.effector_in_prompt)
        if self.matmul_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"matmul_dtype must be 'float32' or 'bfloat16', got {self.matmul_dtype!r}")
        if not 1 <= self.execute <= self.chunk:
            raise ValueError(f"execute must lie in [1, chunk={self.chunk}], got {self.execute}")

    @property
    def arm_in_prompt(self) -> bool:
        """The action prompt carries the arm's grid cell (effector_in_prompt, or cells with it)."""
        return prompts.prompt_options(self.plan, self.cells, self.effector_in_prompt)

    @property
    def bf16(self) -> bool:
        return self.matmul_dtype == "bfloat16"

    @property
    def grid(self) -> tuple[int, int]:
        return self.image_size[0] // self.patch, self.image_size[1] // self.patch

    @property
    def tokens_per_frame(self) -> int:
        g = self.grid
        return g[0] * g[1] // self.token_merge**2

    @property
    def token_sets(self) -> int:
        """Image-token sets the encoder emits: one per frame, or one for all with fuse_frames."""
        return 1 if self.fuse_frames else self.frames

    @property
    def image_tokens(self) -> int:
        return self.token_sets * self.tokens_per_frame

    @property
    def stem_strides(self) -> tuple[int, ...]:
        if self.stem == "patch":
            return (self.patch,)
        n = len(self.conv_channels)
        return (self.patch // 2**n,) + (2,) * n

    def replace(self, **kw) -> VLAConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> VLAConfig:
        if not isinstance(d, dict):
            raise ValueError(f"the model config must be a JSON object, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(VLAConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown VLAConfig fields {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return VLAConfig(**kw)


PRESETS: dict[str, VLAConfig] = {
    # Tests: a few training steps take seconds.
    "tiny": VLAConfig(patch=32, conv_channels=(8,), img_width=16, width=32, layers=1, heads=1,
                      img_heads=1, mlp_ratio=2, max_text_len=48),
    # The CPU default: the two frames fused into one 6-channel image, 48 image tokens of 16 x 16
    # px (the hMLP stem resolves 4 and 8 px on the way; a block is ~8 px) at fixed sin-cos
    # positions, width 64, 4 layers, MLP ratio 2: 88 train MFLOP per example at 24 text tokens,
    # 99 at 32. The first shipped policy used token_merge=2 and two token sets (12 per frame,
    # learned positions): 67-76 MFLOP, and it learned nothing in 30 CPU-minutes.
    "small": VLAConfig(patch=16, conv_channels=(16, 32), img_width=64, token_merge=1,
                       fuse_frames=True, posemb="sincos", width=64, layers=4, heads=2, mlp_ratio=2,
                       history=False),
    # GPU: 48 tokens per frame, a 4-layer ViT per frame, 8 layers of width 384.
    "base": VLAConfig(patch=16, conv_channels=(32, 64), img_width=256, img_layers=4, img_heads=4,
                      width=384, layers=8, heads=6),
}


def preset(name: str, **overrides) -> VLAConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown config preset {name!r}: expected one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides)


def attention_mask(mask_ar: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """The prefix-LM mask (big_vision): (B, S) int mask_ar, (B, S) bool valid -> (B, S, S) bool.

    Token i may attend to token j iff j is valid and cumsum(mask_ar)[j] <= cumsum(mask_ar)[i]:
    prefix tokens (mask_ar 0) see the whole prefix; each autoregressive token (mask_ar 1) sees the
    prefix, the tokens before it and itself. A decode step's row is the last row of this matrix.
    """
    cum = jnp.cumsum(mask_ar, axis=-1)
    return (cum[:, None, :] <= cum[:, :, None]) & valid[:, None, :].astype(bool)


@jax.custom_vjp
def matmul_bf16(x: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """(N, K) @ (K, M) float32 -> (N, M) float32, multiplied in bfloat16 with float32
    accumulation, forward and backward (the AMX tiles of recent Xeons, a GPU's tensor cores).
    A custom VJP so that the backward pass multiplies in bfloat16 too: JAX's own transpose of
    this dot casts the bfloat16 operands back to float32 and multiplies the float32 cotangent
    in float32 (seen in the compiled gradient)."""
    return _matmul_bf16_fwd(x, w)[0]


def _matmul_bf16_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    return jnp.dot(xb, wb, preferred_element_type=jnp.float32), (xb, wb)


def _matmul_bf16_bwd(res, g):
    xb, wb = res
    gb = g.astype(jnp.bfloat16)
    return (jnp.dot(gb, wb.T, preferred_element_type=jnp.float32),
            jnp.dot(xb.T, gb, preferred_element_type=jnp.float32))


matmul_bf16.defvjp(_matmul_bf16_fwd, _matmul_bf16_bwd)


class Dense(nn.Dense):
    """nn.Dense applied to rows flattened to 2-D: XLA:CPU's backward pass of a dense over a
    (B, T, D) input runs ~6x slower than over (B*T, D) (measured), and this is most of a step.
    bf16: the same parameters, multiplied by matmul_bf16."""

    bf16: bool = False

    @nn.compact
    def __call__(self, x):
        rows = x.reshape(-1, x.shape[-1])
        if self.bf16:
            kernel = self.param("kernel", self.kernel_init, (rows.shape[-1], self.features), self.param_dtype)
            y = matmul_bf16(rows, kernel)
            if self.use_bias:
                y = y + self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        else:
            y = super().__call__(rows)
        return y.reshape(*x.shape[:-1], self.features)


def attend(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """The attention core: q (B, heads, T, hd), k and v (B, heads, S, hd), mask (B, T, S) bool
    over keys -> (B, heads, T, hd). Heads-major operands make both matmuls plain batched ones."""
    logits = jnp.einsum("bhtd,bhsd->bhts", q, k) / math.sqrt(q.shape[-1])
    logits = jnp.where(mask[:, None], logits, jnp.finfo(logits.dtype).min)
    # softmax, normalised after the value matmul: one pass fewer over the (B, heads, T, S)
    # logits, forward and backward (the max is a constant shift and needs no gradient)
    e = jnp.exp(logits - jax.lax.stop_gradient(logits.max(-1, keepdims=True)))
    return jnp.einsum("bhts,bhsd->bhtd", e, v) / e.sum(-1, keepdims=True)


class Block(nn.Module):
    """Pre-LN transformer block. x (B, T, D); mask (B, T, S) bool over keys; optional KV cache.

    The LayerNorms feeding a Dense have no scale or bias: the Dense absorbs them exactly
    (W diag(s), b W + c), and XLA:CPU otherwise materialises the broadcast scale (~6% of a step).
    """

    width: int
    heads: int
    mlp_ratio: int
    bf16: bool = False  # Dense matmuls in bfloat16 (VLAConfig.matmul_dtype)

    @nn.compact
    def __call__(self, x, mask, cache=None, index=None):
        b, t, d = x.shape
        hd = d // self.heads
        h = nn.LayerNorm(use_scale=False, use_bias=False, name="ln1")(x)
        # heads-major (3, B, heads, T, hd) in one transpose: both attention matmuls are then
        # plain batched matmuls; with (B, T, heads, hd) operands XLA:CPU transposes around each
        # of them, forward and backward (1.6x slower attention, measured)
        qkv = Dense(3 * d, bf16=self.bf16, name="qkv")(h).reshape(b, t, 3, self.heads, hd).transpose(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        if cache is not None:  # write this step's keys/values at `index`, attend over the cache
            ck, cv = cache
            k = jax.lax.dynamic_update_slice(ck, k, (0, 0, index, 0))
            v = jax.lax.dynamic_update_slice(cv, v, (0, 0, index, 0))
        att = attend(q, k, v, mask)
        x = x + Dense(d, bf16=self.bf16, name="out")(att.transpose(0, 2, 1, 3).reshape(b, t, d))
        h = nn.LayerNorm(use_scale=False, use_bias=False, name="ln2")(x)
        h = Dense(self.mlp_ratio * d, bf16=self.bf16, name="fc1")(h)
        x = x + Dense(d, bf16=self.bf16, name="fc2")(nn.gelu(h))
        return x, (k, v)


def sincos_2d(gh: int, gw: int, width: int, temperature: float = 100.0) -> np.ndarray:
    """Fixed 2-D position embedding (MAE / big_vision "sincos2d"): (gh * gw, width) float32,
    a quarter of the channels each for sin and cos of the row and of the column, at geometric
    frequencies. Unlike a learned table at init (std 0.02), every token's grid cell is readable
    from the first step, so attention can localise before any position has been learned. The
    temperature is 100, not ViT's 10,000: our grids are 3-12 cells a side, and at 10,000 half
    the channels would be near-constant across them."""
    if width % 4:
        raise ValueError(f"sincos posemb needs a width divisible by 4, got {width}")
    rows, cols = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    omega = 1.0 / temperature ** (np.arange(width // 4) / (width // 4))
    r = rows.reshape(-1, 1) * omega
    c = cols.reshape(-1, 1) * omega
    return np.concatenate([np.sin(r), np.cos(r), np.sin(c), np.cos(c)], axis=1).astype(np.float32)


def _space_to_depth(x, s):
    """(N, H, W, C) -> (N, H/s, W/s, s*s*C): a non-overlapping s x s conv is then one matmul."""
    n, h, w, c = x.shape
    x = x.reshape(n, h // s, s, w // s, s, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(n, h // s, w // s, s * s * c)


class ImageEncoder(nn.Module):
    """uint8 frames (B, F, H, W, 3) -> image tokens (B, cfg.image_tokens, width): F x
    tokens_per_frame, or tokens_per_frame with fuse_frames (the F frames enter the stem as one
    3F-channel image)."""

    cfg: VLAConfig

    @nn.compact
    def __call__(self, frames):
        cfg = self.cfg
        b, f, hh, ww, _ = frames.shape
        if (hh, ww) != tuple(cfg.image_size) or f != cfg.frames:
            raise ValueError(f"frames {frames.shape} do not match config image_size "
                             f"{cfg.image_size} x {cfg.frames} frames")
        if cfg.fuse_frames:  # early fusion: one (H, W, 3F) image; motion is then a pixel feature
            x = frames.transpose(0, 2, 3, 1, 4).reshape(b, 1, hh, ww, 3 * f)
            f = 1
        else:
            x = frames
        x = x.reshape(b * f, hh, ww, -1).astype(jnp.float32) / 127.5 - 1.0
        widths = (cfg.img_width,) if cfg.stem == "patch" else (*cfg.conv_channels, cfg.img_width)
        for i, (s, c) in enumerate(zip(cfg.stem_strides, widths, strict=True)):
            x = Dense(c, bf16=cfg.bf16, name=f"stem{i}")(_space_to_depth(x, s))
            if i < len(widths) - 1:
                x = nn.gelu(x)
        gh, gw = cfg.grid
        x = x.reshape(b * f, gh * gw, cfg.img_width)
        if cfg.posemb == "sincos":
            x = x + sincos_2d(gh, gw, cfg.img_width)
        else:
            std = 1.0 if cfg.scaled_embed else 0.02  # unit scale, as the stem's output
            x = x + self.param("pos", nn.initializers.normal(std), (gh * gw, cfg.img_width))
        full = jnp.ones((b * f, gh * gw, gh * gw), bool)
        for i in range(cfg.img_layers):
            x, _ = Block(cfg.img_width, cfg.img_heads, cfg.mlp_ratio, cfg.bf16, name=f"vit{i}")(x, full)
        m = cfg.token_merge
        if m > 1:
            x = _space_to_depth(x.reshape(b * f, gh, gw, cfg.img_width), m)
        x = nn.LayerNorm(use_scale=False, use_bias=False, name="ln")(
            x.reshape(b, f, cfg.tokens_per_frame, -1))
        x = Dense(cfg.width, bf16=cfg.bf16, name="proj")(x)
        x = x + self.param("frame", nn.initializers.normal(0.02), (f, 1, cfg.width))
        return x.reshape(b, f * cfg.tokens_per_frame, cfg.width)


NUM_PERIODS = (4, 8, 16, 32, 64)  # integer_features' sine/cosine periods, in integer steps


def integer_features(vocab_size: int) -> np.ndarray:
    """(vocab_size, 1 + 2 * len(NUM_PERIODS)) float32: for each integer token (the tokenizer's
    integer_layout) its value / 10 and sin, cos of 2 pi value / period; zeros for other tokens."""
    from model.tokenizer import integer_layout

    first, values = integer_layout()
    v = np.asarray(values, np.float64)[:, None]
    ang = 2 * np.pi * v / np.asarray(NUM_PERIODS, np.float64)
    out = np.zeros((vocab_size, 1 + 2 * len(NUM_PERIODS)), np.float32)
    out[first:first + len(values)] = np.concatenate([v / 10, np.sin(ang), np.cos(ang)], axis=1)
    return out


class VLA(nn.Module):
    """The model. Methods: __call__ (training / uncached forward), prefill and step (decoding)."""

    cfg: VLAConfig

    def setup(self):
        cfg = self.cfg
        if cfg.vocab_size <= 0:
            raise ValueError("VLAConfig.vocab_size must be set from the tokenizer")
        self.image = ImageEncoder(cfg)
        std = 1 / math.sqrt(cfg.width) if cfg.scaled_embed else 0.02
        self.embed = nn.Embed(cfg.vocab_size, cfg.width, embedding_init=nn.initializers.normal(std))
        self.text_pos = self.param("text_pos", nn.initializers.normal(std), (cfg.max_text_len, cfg.width))
        self.blocks = [Block(cfg.width, cfg.heads, cfg.mlp_ratio, cfg.bf16) for _ in range(cfg.layers)]
        self.ln_f = nn.LayerNorm()
        if cfg.num_embed:
            self.num_proj = self.param("num_proj", nn.initializers.zeros,
                                       (1 + 2 * len(NUM_PERIODS), cfg.width))

    def _table(self):
        """The tied token embedding (V, width): learned rows, plus the numeric part."""
        e = self.embed.embedding
        if self.cfg.num_embed:
            e = e + jnp.asarray(integer_features(self.cfg.vocab_size)) @ self.num_proj
        return e

    def _logits(self, h):
        return h @ self._table().T if self.cfg.num_embed else self.embed.attend(h)

    def _text(self, tokens, pos):
        tok = jnp.take(self._table(), tokens, axis=0) if self.cfg.num_embed else self.embed(tokens)
        x = tok + jnp.take(self.text_pos, pos, axis=0)
        return x * math.sqrt(self.cfg.width) if self.cfg.scaled_embed else x

    def _run(self, frames, tokens, pos, mask_ar, valid):
        img = self.image(frames)
        b, n = img.shape[:2]
        x = jnp.concatenate([img, self._text(tokens, pos)], axis=1)
        mask = attention_mask(
            jnp.concatenate([jnp.zeros((b, n), jnp.int32), mask_ar.astype(jnp.int32)], axis=1),
            jnp.concatenate([jnp.ones((b, n), bool), valid.astype(bool)], axis=1))
        kvs = []
        for blk in self.blocks:
            x, kv = blk(x, mask)
            kvs.append(kv)
        return x[:, n:], kvs

    def __call__(self, frames, tokens, pos, mask_ar, valid):
        """frames uint8 (B, F, H, W, 3); tokens, pos, mask_ar, valid (B, L) -> logits (B, L, V)."""
        h, _ = self._run(frames, tokens, pos, mask_ar, valid)
        return self._logits(self.ln_f(h))

    def prefill(self, frames, tokens, pos, mask_ar, valid, cache_len: int):
        """Run the prefix; -> last-position logits (B, V) and per-layer (k, v) caches of
        length cache_len (B, heads, cache_len, head_dim), the prefix written at [0, S0)."""
        h, kvs = self._run(frames, tokens, pos, mask_ar, valid)
        s0 = kvs[0][0].shape[2]
        pad = [(0, 0), (0, 0), (0, cache_len - s0), (0, 0)]
        caches = [(jnp.pad(k, pad), jnp.pad(v, pad)) for k, v in kvs]
        return self._logits(self.ln_f(h[:, -1])), caches

    def step(self, token, pos, caches, key_valid, index):
        """One autoregressive token: token, pos (B,) int; key_valid (B, cache_len) bool with
        this step's slot set; index scalar cache slot -> logits (B, V), updated caches."""
        x = self._text(token[:, None], pos[:, None])
        mask = key_valid[:, None, :]
        new = []
        for blk, cache in zip(self.blocks, caches, strict=True):
            x, kv = blk(x, mask, cache=cache, index=index)
            new.append(kv)
        return self._logits(self.ln_f(x[:, 0])), new


def _init_fn(cfg: VLAConfig, key) -> dict:
    h, w = cfg.image_size
    frames = jnp.zeros((1, cfg.frames, h, w, 3), jnp.uint8)
    toks = jnp.zeros((1, 4), jnp.int32)
    return VLA(cfg).init(key, frames, toks, toks, toks, toks.astype(bool))["params"]


@functools.lru_cache(maxsize=16)
def _init_compiled(cfg: VLAConfig):
    # Eager flax init is ~10x slower than jitted on CPU, and the init program runs once, so it
    # is compiled without XLA's optimisation passes (3x faster to compile).
    return jax.jit(functools.partial(_init_fn, cfg)).lower(jax.random.PRNGKey(0)).compile(
        compiler_options={"xla_backend_optimization_level": 0})


def init_params(cfg: VLAConfig, seed: int = 0) -> dict:
    """Random parameters for cfg (float32)."""
    return _init_compiled(cfg)(jax.random.PRNGKey(seed))


def param_shapes(cfg: VLAConfig) -> dict:
    """The parameter tree of cfg as jax.ShapeDtypeStruct leaves (no computation)."""
    return jax.eval_shape(functools.partial(_init_fn, cfg), jax.random.PRNGKey(0))


def param_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))


def _block_flops(tokens: int, keys: int, width: int, mlp_ratio: int) -> float:
    dense = 2 * tokens * (4 + 2 * mlp_ratio) * width * width
    attention = 2 * 2 * tokens * keys * width  # q.k and att.v
    return dense + attention


def flops(cfg: VLAConfig, text_len: int, vocab_size: int | None = None) -> float:
    """Matmul FLOPs of one forward pass for one example with text_len text tokens."""
    v = vocab_size or cfg.vocab_size
    h, w = cfg.image_size
    total, cin, pix = 0.0, 3 * cfg.frames // cfg.token_sets, h * w
    widths = (cfg.img_width,) if cfg.stem == "patch" else (*cfg.conv_channels, cfg.img_width)
    for s, c in zip(cfg.stem_strides, widths, strict=True):
        pix //= s * s
        total += 2 * pix * s * s * cin * c
        cin = c
    n0 = cfg.grid[0] * cfg.grid[1]
    total += cfg.img_layers * _block_flops(n0, n0, cfg.img_width, cfg.mlp_ratio)
    total += 2 * cfg.tokens_per_frame * cfg.token_merge**2 * cfg.img_width * cfg.width
    total *= cfg.token_sets
    s = cfg.image_tokens + text_len
    total += cfg.layers * _block_flops(s, s, cfg.width, cfg.mlp_ratio)
    total += 2 * text_len * cfg.width * v
    return total


def train_mflop(cfg: VLAConfig, text_len: int, vocab_size: int | None = None) -> float:
    """Reported compute: MFLOP per training example = 3 x forward (forward + backward)."""
    return 3 * flops(cfg, text_len, vocab_size) / 1e6
