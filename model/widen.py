"""Function-preserving growth of a trained VLA: wider (Net2WiderNet, Chen et al. 2016) or deeper.

`widen(params, cfg, k)` returns a model whose text stream is k times wider (width k*D, heads
k*H of the same head size) and whose logits equal the source's: every residual-stream vector
becomes k copies of itself, [x, ..., x], and every hidden unit of the MLPs and every attention
head is copied k times. Why it is exact:

- the blocks' LayerNorms have no scale or bias, and k copies of a vector have its mean and
  variance, so LN([x, x]) = [LN(x), LN(x)];
- a Dense whose input is copied k times and whose output must be copied k times takes the
  kernel tiled (k, k) and divided by k (the k copies of each input sum back to one);
- each head keeps its size, so q.k / sqrt(head_dim) is unchanged and head h's copies sit
  where the copied stream expects them ((3, heads, head_dim) is the qkv layout);
- the token table is tied to the logits: the stream's logit h.E would count k copies, so
  ln_f's scale and bias shrink by k (with `scaled_embed`, the sqrt(width) factor grows by
  sqrt(k), which the table and ln_f share out as 1/sqrt(k) each).

The image encoder (img_width) is left as it is; only its projection to the text width is
tiled. Copies receive identical gradients and would stay copies for ever, so `noise` adds
Gaussian noise of that fraction of each widened kernel's standard deviation: the function moves
by about that much (measured by the test) and training can pull the copies apart.

`deepen(params, cfg, layers)` inserts new text blocks, each a copy of the block it follows
with its two output projections (`out`, `fc2`: kernel and bias) set to zero. A pre-LN block
adds its attention and MLP outputs to the residual stream, so a block whose output
projections are zero is the identity: the logits are the source's exactly. The zeroed
projections still receive gradients (their inputs are the copied block's live features), so
the new block starts learning at the first step, as a zero-initialised residual branch does
(ReZero, Fixup); no noise is needed.

Why: the question "is the policy's plateau a capacity limit?" is then a continuation of the
shipped policy at the bigger size, not hours of training from scratch.

CLI: python -m model.widen SRC OUT [--factor 2] [--layers L] [--noise 0.01] [--seed 0] writes a
float32 export that `langtable train --init-from OUT --set width=.. --set heads=.. --set
layers=..` starts from; `--layers` alone only deepens.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import sys
from pathlib import Path

import flax
import numpy as np

from langtable import checks
from model import checkpoint as ckpt_lib
from model.vla import VLAConfig


def _tile_io(w: np.ndarray, k: int) -> np.ndarray:
    """A Dense kernel (D_in, D_out) between two copied streams -> (k D_in, k D_out)."""
    return np.tile(w, (k, k)) / k


def widen(params: dict, cfg: VLAConfig, k: int = 2, noise: float = 0.0, seed: int = 0) -> tuple[dict, VLAConfig]:
    """params of cfg -> (params, cfg) of the k-times-wider text stream, the same function
    when noise == 0. Arrays float32; the source's tree is not modified."""
    try:
        k = operator.index(k)
    except TypeError:
        raise ValueError(f"widen factor must be an integer >= 2, got {k!r}") from None
    if k < 2:
        raise ValueError(f"widen factor must be an integer >= 2, got {k!r}")
    checks.nonneg("noise", noise, "a finite fraction >= 0")
    c_e = 1 / math.sqrt(k) if cfg.scaled_embed else 1.0  # token / position tables
    c_f = 1 / (k * c_e)  # ln_f: logits = k * c_f * c_e * (ln_f(x) . E) must equal ln_f(x) . E
    flat = {"/".join(p): np.asarray(v, np.float32) for p, v in flax.traverse_util.flatten_dict(params).items()}
    out, widened = {}, set()  # widened: the kernels that get the noise
    for path, v in flat.items():
        parts = path.split("/")
        name, leaf = parts[-2] if len(parts) > 1 else "", parts[-1]
        if parts[0].startswith("blocks_"):
            if name == "qkv" and leaf == "kernel":
                d = v.shape[0]
                w = np.tile(v.reshape(d, 3, d), (k, 1, k)) / k
                v = w.reshape(k * d, 3 * k * d)
            elif name == "qkv":  # bias (3 D,)
                v = np.tile(v.reshape(3, -1), (1, k)).reshape(-1)
            elif leaf == "kernel" and name in ("out", "fc1", "fc2"):
                v = _tile_io(v, k)
            elif leaf == "bias" and name in ("out", "fc1", "fc2"):
                v = np.tile(v, k)
            else:
                raise ValueError(f"widen: no rule for parameter {path!r} (a new layer? add one)")
            if leaf == "kernel":
                widened.add(path)
        elif path in ("embed/embedding", "text_pos", "num_proj"):
            v = np.tile(v, (1, k)) * c_e
        elif path.startswith("ln_f/"):
            v = np.tile(v, k) * c_f
        elif path == "image/frame":
            v = np.tile(v, (1, 1, k))
        elif path == "image/proj/kernel":
            v = np.tile(v, (1, k))
            widened.add(path)
        elif path == "image/proj/bias":
            v = np.tile(v, k)
        elif not path.startswith(("image/stem", "image/pos", "image/vit")):
            raise ValueError(f"widen: no rule for parameter {path!r} (a new layer? add one)")
        out[path] = v
    if noise:
        rng = np.random.default_rng(seed)
        for path in sorted(widened):
            w = out[path]
            out[path] = (w + rng.normal(0.0, noise * float(w.std()), w.shape)).astype(np.float32)
    new_cfg = cfg.replace(width=k * cfg.width, heads=k * cfg.heads)
    tree = flax.traverse_util.unflatten_dict({tuple(p.split("/")): v for p, v in out.items()})
    return tree, new_cfg


def insert_after(old: int, new: int) -> list[int]:
    """Which source blocks the deepened model's new blocks follow: new - old of them, spread
    evenly (4 -> 6: after blocks 1 and 3; 4 -> 8: after every block)."""
    n = new - old
    return [round((j + 1) * old / n) - 1 for j in range(n)]


def deepen(params: dict, cfg: VLAConfig, layers: int) -> tuple[dict, VLAConfig]:
    """params of cfg -> (params, cfg) with `layers` text blocks, the same function exactly.
    New blocks copy the block before them with out and fc2 zeroed; up to twice the depth."""
    try:
        layers = operator.index(layers)
    except TypeError:
        raise ValueError(f"deepen: layers must be an integer, got {layers!r}") from None
    if not cfg.layers < layers <= 2 * cfg.layers:
        raise ValueError(f"deepen: layers must be in ({cfg.layers}, {2 * cfg.layers}] for a "
                         f"{cfg.layers}-layer source, got {layers}")
    after = insert_after(cfg.layers, layers)
    out = {k: v for k, v in params.items() if not k.startswith("blocks_")}
    j = 0
    for i in range(cfg.layers):
        block = params[f"blocks_{i}"]
        if set(block) != {"qkv", "out", "fc1", "fc2"}:
            raise ValueError(f"deepen: no rule for block parameters {sorted(block)} (a new layer? add one)")
        for zeroed in [()] + [("out", "fc2")] * after.count(i):  # the block, then its identity copies
            out[f"blocks_{j}"] = {n: {leaf: np.zeros_like(v, np.float32) if n in zeroed else np.asarray(v, np.float32)
                                      for leaf, v in d.items()} for n, d in block.items()}
            j += 1
    return out, cfg.replace(layers=layers)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.widen",
                                 description="widen or deepen a trained policy's text stream, preserving its function")
    ap.add_argument("src", help="run or export folder")
    ap.add_argument("out", help="export folder to write (float32)")
    ap.add_argument("--factor", type=int, default=None,
                    help="width multiple (default 2, or 1 when --layers is given: deepen only)")
    ap.add_argument("--layers", type=int, default=None,
                    help="text blocks of the result (identity blocks inserted; up to twice the source's)")
    ap.add_argument("--noise", type=float, default=0.01,
                    help="symmetry-breaking noise, as a fraction of each kernel's std")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step", type=int, default=None, help="checkpoint step of a run (default: latest)")
    args = ap.parse_args(argv)
    src, out = Path(args.src), Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        print(f"widen: {out} exists and is not an empty folder; choose a new OUT", file=sys.stderr)
        return 1
    try:
        params, cfg, tok = ckpt_lib.load(src, args.step)
        factor = args.factor if args.factor is not None else (1 if args.layers else 2)
        if factor == 1 and args.layers is None:
            raise ValueError("--factor 1 without --layers changes nothing; give --layers L to deepen")
        wide, wcfg = widen(params, cfg, factor, args.noise, args.seed) if factor != 1 else (params, cfg)
        if args.layers is not None:
            wide, wcfg = deepen(wide, wcfg, args.layers)
        is_run = (src / "ckpt").is_dir()  # a run folder: its latest step unless --step
        step = args.step if args.step is not None or not is_run else ckpt_lib.Checkpointer(src).latest_step()
        conf = json.loads((src / "config.json").read_text())
        ckpt_lib.export(wide, wcfg, tok, out, "float32",
                        extra={**({"decode": conf["decode"]} if "decode" in conf else {}),  # its decoding too
                               "train": conf.get("train"), "source": str(src),
                               "widened_from": {"path": str(src), "step": step, "factor": factor,
                                                "layers": wcfg.layers, "noise": args.noise if factor != 1 else 0.0,
                                                "seed": args.seed}})
    except (ckpt_lib.CheckpointError, ValueError, OSError) as e:
        print(f"widen: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"out": str(Path(args.out)), "width": wcfg.width, "heads": wcfg.heads, "layers": wcfg.layers}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
