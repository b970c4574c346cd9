"""Function-preserving widening of a trained VLA (Net2WiderNet, Chen et al. 2016).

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

Why: the question "is the policy's plateau a capacity limit?" is then a continuation of the
shipped policy at the wider size, not hours of training from scratch.

CLI: python -m model.widen SRC OUT [--factor 2] [--noise 0.01] [--seed 0] writes a float32
export that `langtable train --init-from OUT --set width=.. --set heads=..` starts from.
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
    if noise < 0 or not math.isfinite(noise):
        raise ValueError(f"noise must be a finite fraction >= 0, got {noise!r}")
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.widen",
                                 description="widen a trained policy's text stream, preserving its function")
    ap.add_argument("src", help="run or export folder")
    ap.add_argument("out", help="export folder to write (float32)")
    ap.add_argument("--factor", type=int, default=2)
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
        wide, wcfg = widen(params, cfg, args.factor, args.noise, args.seed)
        is_run = (src / "ckpt").is_dir()  # a run folder: its latest step unless --step
        step = args.step if args.step is not None or not is_run else ckpt_lib.Checkpointer(src).latest_step()
        conf = json.loads((src / "config.json").read_text())
        ckpt_lib.export(wide, wcfg, tok, out, "float32",
                        extra={"train": conf.get("train"), "source": str(src),
                               "widened_from": {"path": str(src), "step": step, "factor": args.factor,
                                                "noise": args.noise, "seed": args.seed}})
    except (ckpt_lib.CheckpointError, ValueError, OSError) as e:
        print(f"widen: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"out": str(Path(args.out)), "width": wcfg.width, "heads": wcfg.heads}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
