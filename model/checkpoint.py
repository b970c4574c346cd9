"""Checkpoints: Orbax training checkpoints in a run folder, and a compact export for shipping.

Run folder (written by `langtable train`):
    config.json        {"model": VLAConfig, "train": TrainConfig}   (written once, temp + rename)
    tokenizer.json     the vocabulary the model was trained with
    ckpt/<step>/       Orbax: items "params", "opt" (StandardSave) and "meta" (JSON: step,
                       loader state). With TrainConfig.ema, "params" is the moving average and
                       "opt" is {"opt": optimizer state, "raw": the raw parameters}. Orbax writes each step to a temporary folder and renames
                       it when complete, so a killed run never leaves a half checkpoint that
                       reads as valid.
Export folder (`export`): params.msgpack (float16 or float32 leaves, flax msgpack: no pickle),
config.json, tokenizer.json and manifest.json with the sha256 of params.msgpack.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization, traverse_util

from data.store import atomic_write, remove_stale_temps, write_json
from langtable import checks
from langtable.checks import out_dir
from model.tokenizer import SPACE, Tokenizer, integer_layout
from model.vla import VLAConfig, param_shapes

# Where the shipped policy lives (an export folder); "default" names it from any folder.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "default"
SHIPPED = "default"


def resolve(path: str | Path) -> Path:
    """A checkpoint path, with "default" as the shipped policy's folder (DEFAULT_CHECKPOINT)."""
    return DEFAULT_CHECKPOINT if str(path) == SHIPPED else Path(path)


class CheckpointError(RuntimeError):
    """A checkpoint is missing or unreadable; the message names the path and the problem."""


class Checkpointer:
    """Orbax CheckpointManager over run_dir/ckpt, synchronous (a save is complete on return)."""

    def __init__(self, run_dir: str | Path, max_to_keep: int = 3, keep_period: int | None = None):
        """keep_period: saves at multiples of it are not deleted by later saves that use the same
        keep_period (Orbax keep_period); langtable train keeps a run's value across resumes."""
        self.dir = Path(run_dir).absolute() / "ckpt"
        opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, keep_period=keep_period, create=True,
                                            enable_async_checkpointing=False)
        self.mgr = ocp.CheckpointManager(self.dir, options=opts,
                                         item_names=("params", "opt", "meta"))

    def latest_step(self) -> int | None:
        return self.mgr.latest_step()

    def save(self, step: int, params, opt_state, meta: dict) -> None:
        self.mgr.save(step, args=ocp.args.Composite(
            params=ocp.args.StandardSave(params), opt=ocp.args.StandardSave(opt_state),
            meta=ocp.args.JsonSave(meta)), force=True)
        self.mgr.wait_until_finished()

    def restore(self, step: int, params_like, opt_like):
        """-> (params, opt_state, meta) with the structure of the given (abstract) trees."""
        abstract = _here((params_like, opt_like))
        try:
            r = self.mgr.restore(step, args=ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract[0]), opt=ocp.args.StandardRestore(abstract[1]),
                meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types; name the path whatever it was
            raise CheckpointError(f"cannot restore checkpoint {self.dir / str(step)}: "
                                  f"{type(e).__name__}: {e}") from e
        return r["params"], r["opt"], r["meta"]

    def restore_params(self, step: int, params_like):
        abstract = _here(params_like)
        try:
            r = self.mgr.restore(step, args=ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            raise CheckpointError(f"cannot restore checkpoint {self.dir / str(step)}: "
                                  f"{type(e).__name__}: {e}") from e
        return r["params"]

    def close(self) -> None:
        self.mgr.close()


def _here(tree):
    """Abstract restore targets placed on this process's devices: a leaf's own sharding, else
    the first device. Without one Orbax would restore onto the devices the checkpoint was saved
    from, and a run saved data parallel over 2 devices would not load on 1 (or on a GPU)."""
    first = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def place(x):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or first)

    return jax.tree_util.tree_map(place, tree)


def read_run_files(path: Path) -> tuple[VLAConfig, Tokenizer, dict]:
    """config.json and tokenizer.json of a run or export folder, with errors naming the file."""
    cfg_path, tok_path = path / "config.json", path / "tokenizer.json"
    for p in (cfg_path, tok_path):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {path}: missing {p.name}")
    try:
        conf = json.loads(cfg_path.read_text())
        cfg = VLAConfig.from_dict(conf["model"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path}: corrupt config.json ({e})") from e
    try:
        tok = Tokenizer.load(tok_path)
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path}: corrupt tokenizer.json ({e})") from e
    if len(tok) != cfg.vocab_size:
        raise CheckpointError(f"checkpoint {path}: tokenizer has {len(tok)} tokens but the "
                              f"config says vocab_size={cfg.vocab_size}")
    if cfg.num_embed:  # model.vla.integer_features reads each integer token's value from this code's layout
        first, values = integer_layout()
        if tok.pieces[first:first + len(values)] != [SPACE + str(v) for v in values]:
            raise CheckpointError(f"checkpoint {path}: its tokenizer's integer tokens are not in this code's "
                                  "layout (model.tokenizer.integer_layout), so num_embed would read them as "
                                  "other values: use the code version that made it")
    return cfg, tok, conf


def load(path: str | Path, step: int | None = None):
    """A run folder (latest Orbax step, or `step`) or an export folder -> (params, cfg, tok).

    Params come back as float32 numpy/jax arrays whatever precision they were stored in.
    "default" is the shipped policy (`resolve`).
    """
    path = resolve(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path}: no such file or directory")
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path}: not a directory (expected a run or export folder)")
    cfg, tok, _ = read_run_files(path)
    like = param_shapes(cfg)
    if (path / "params.msgpack").is_file():
        if step is not None:  # else --step / --average would export the one set of weights it holds
            raise CheckpointError(f"checkpoint {path}: an export folder holds one set of weights and "
                                  f"no steps (got step {step}); give the run folder it was exported from")
        params = _read_export(path, like)
    elif (path / "ckpt").is_dir():
        ck = Checkpointer(path)
        step = ck.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"checkpoint {path}: ckpt/ holds no completed step")
        if step not in ck.mgr.all_steps():
            raise CheckpointError(f"checkpoint {path}: no step {step}; its steps are {sorted(ck.mgr.all_steps())}")
        params = ck.restore_params(step, like)
        ck.close()
    else:
        raise CheckpointError(f"checkpoint {path}: neither params.msgpack nor ckpt/ found")
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params), cfg, tok


def _json_sha256(path: Path) -> str:
    """sha256 of a JSON file's content in canonical form (sorted keys, no whitespace): what it
    says, not how it is laid out, so that a checkout that rewrites line endings (git's autocrlf
    on Windows) still loads, while any edit of a value is caught."""
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path.parent}: unreadable {path.name} ({e})") from e
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# the files an export's manifest.json pins besides params.msgpack (exports made before session
# 34 pin the parameters only, and load as before)
PINNED = ("config.json", "tokenizer.json")


def _param_keys(tree) -> set[str]:
    return set(traverse_util.flatten_dict(tree, sep="/")) if isinstance(tree, dict) else set()


def _read_export(path: Path, like):
    blob_path = path / "params.msgpack"
    blob = blob_path.read_bytes()
    try:
        manifest = json.loads((path / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: missing or corrupt manifest.json ({e})") from e
    if not isinstance(manifest, dict):
        raise CheckpointError(f"checkpoint {path}: corrupt manifest.json (not a JSON object)")
    if hashlib.sha256(blob).hexdigest() != manifest.get("sha256"):
        raise CheckpointError(f"checkpoint {blob_path}: sha256 mismatch (corrupt or truncated file)")
    for name in PINNED:  # an edited config could drop a layer, or history change what it sees
        want = manifest.get(f"{name.split('.')[0]}_sha256")
        if want is not None and _json_sha256(path / name) != want:
            raise CheckpointError(f"checkpoint {path}: {name} differs from the one exported with these "
                                  "parameters (sha256 in manifest.json): restore it, or export again")
    try:
        tree = serialization.msgpack_restore(blob)
        target = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), like)
        got, want = _param_keys(tree), _param_keys(serialization.to_state_dict(target))
        if got != want:  # from_state_dict would drop the file's extra leaves without a word
            raise ValueError(f"the file's parameters are not the config's: only in the file "
                             f"{sorted(got - want)[:4]}, only in the config {sorted(want - got)[:4]}")
        params = serialization.from_state_dict(target, tree)
    except Exception as e:
        raise CheckpointError(f"checkpoint {blob_path}: unreadable parameters ({e})") from e
    for a, s in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(like), strict=True):
        if tuple(a.shape) != tuple(s.shape):
            raise CheckpointError(f"checkpoint {blob_path}: parameter shape {a.shape} does not "
                                  f"match the config's {s.shape}")
    return params


EXPORT_FILES = ("params.msgpack", "config.json", "tokenizer.json", "manifest.json")


def is_export(path: str | Path) -> bool:
    """Whether `path` is an export folder (its weights in params.msgpack, no run's ckpt/)."""
    return (Path(path) / "params.msgpack").is_file() and not (Path(path) / "ckpt").is_dir()


def check_export_folder(out: Path) -> None:
    """CheckpointError unless `out` is missing, empty or an export's own folder: its files
    (EXPORT_FILES), temporaries a killed write left, and notes (a model card, *.md). Anything else
    (a run's ckpt/, a dataset's shards/, an evaluation, any subfolder) means another kind of
    folder, named by mistake (the two arguments swapped, say), which an export would wreck: a
    run's config.json replaced, its weights shadowed (`load` reads params.msgpack first). So is a
    manifest that is not an export's, or a config.json without params.msgpack (a run killed
    before its first checkpoint; an export writes its weights first)."""
    if not out.is_dir():
        return
    foreign = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir()
                     if p.is_dir() or not (p.name in EXPORT_FILES or p.name.endswith((".tmp", ".md"))))
    if (out / "config.json").is_file() and not (out / "params.msgpack").is_file():
        foreign.append("config.json without params.msgpack (a run?)")
    manifest = out / "manifest.json"
    if manifest.is_file():
        try:
            ours = "dtype" in json.loads(manifest.read_text())
        except (OSError, ValueError):
            ours = False
        if not ours:
            foreign.append("manifest.json (not an export's)")
    if foreign:
        raise CheckpointError(f"export folder {str(out)!r} holds {', '.join(foreign[:4])}"
                              f"{' ...' if len(foreign) > 4 else ''}: it is not an export folder (a run, a "
                              "dataset, an evaluation?); name a new folder (RUN first, then OUT)")


def export(params, cfg: VLAConfig, tok: Tokenizer, out: str | Path, dtype: str = "float16",
           extra: dict | None = None) -> Path:
    """Write a compact, self-contained policy folder (float16 halves the size)."""
    if dtype not in ("float16", "float32"):
        raise ValueError(f"export dtype must be float16 or float32, got {dtype!r}")
    out = Path(out)
    check_export_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # what a killed write left (its pid in the name, gone)
    host = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), params)
    blob = serialization.msgpack_serialize(serialization.to_state_dict(host))
    atomic_write(out / "params.msgpack", blob)
    write_json(out / "config.json", {"model": cfg.to_dict(), **(extra or {})})
    tok.save(out / "tokenizer.json")
    write_json(out / "manifest.json", {"sha256": hashlib.sha256(blob).hexdigest(), "dtype": dtype,
                                       "bytes": len(blob),
                                       **{f"{n.split('.')[0]}_sha256": _json_sha256(out / n) for n in PINNED}})
    return out


def fingerprint(params) -> str:
    """The parameters' identity: sha256 (first 16 hex digits) over every leaf's path, dtype,
    shape and bytes, in tree order. What an evaluation or a relabelling records of the weights
    it ran, so that a resume after the folder changed (trained on, re-exported) is refused."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _mean(trees: list) -> dict:
    return jax.tree_util.tree_map(lambda *xs: np.mean(np.stack(xs), 0, dtype=np.float32), *trees)


def average(path: str | Path, steps: list[int]):
    """The mean of a run's parameters at `steps` (a "model soup" of one run's checkpoints)
    -> (params float32, cfg, tok). Why: measured on three draws of the shipped stage, the
    average of its last three checkpoints varies by 0.4 points between runs, where the last
    checkpoint alone varies by 10 (docs/research_log.md, "Is the plateau capacity?")."""
    if len(steps) < 2 or len(set(steps)) != len(steps):
        raise CheckpointError(f"average: give two or more distinct steps, got {steps}")
    loaded = [load(path, step) for step in steps]
    return _mean([params for params, _, _ in loaded]), loaded[0][1], loaded[0][2]


def load_alike(paths: list[str | Path], what: str) -> list:
    """load() each of two or more distinct runs or exports, each at its latest step; they must
    share the model config (matmul_dtype included) and the tokenizer. what names the caller
    in the errors."""
    if len(paths) < 2 or len({str(resolve(p).resolve()) for p in paths}) != len(paths):
        raise CheckpointError(f"{what}: give two or more distinct runs or exports, got {[str(p) for p in paths]}")
    loaded = [load(p) for p in paths]
    for p, (_, c, t) in zip(paths[1:], loaded[1:], strict=True):
        check_alike(loaded[0][1], loaded[0][2], c, t, f"{what}: {p}", paths[0])
    return loaded


def check_alike(cfg: VLAConfig, tok: Tokenizer, other_cfg: VLAConfig, other_tok: Tokenizer, who: str,
                than: str | Path) -> None:
    """CheckpointError "<who> has another model config / tokenizer than <than>" unless alike."""
    if other_cfg != cfg:
        ours, theirs = cfg.to_dict(), other_cfg.to_dict()
        diff = {k: (theirs[k], ours[k]) for k in ours if theirs.get(k) != ours[k]}
        raise CheckpointError(f"{who} has another model config than {than} (fields that differ, "
                              f"{who}'s vs {than}'s: {diff})")
    if other_tok.pieces != tok.pieces:
        raise CheckpointError(f"{who} has another tokenizer than {than}")


def stack_params(trees: list):
    """Parameter trees of one structure -> one tree of float32 leaves (E, ...): an ensemble's
    params for model.decode.greedy(..., ensemble=True)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs).astype(np.float32), *trees)


def soup(paths: list[str | Path]):
    """The mean of several runs' (or exports') parameters, each at its latest step: a uniform
    model soup (Wortsman et al. 2022) of runs fine-tuned from one init -> (params float32, cfg,
    tok). They must share the model config (matmul_dtype included) and the tokenizer. Why: two
    data orders of one 3,000-step stage from stage 11 scored 65.3 and 55.5%, and their mean
    68.5%; four, 55.5-65.3% alone and 69.8% as a soup, which is stage 12 (docs/research_log.md, "Which states
    hold the shipped figure?")."""
    loaded = load_alike(paths, "soup")
    return _mean([params for params, _, _ in loaded]), loaded[0][1], loaded[0][2]


def ensemble(paths: list[str | Path]):
    """Several runs' (or exports') parameters stacked on a new leading axis, for decoding from
    the mean of their distributions (model.decode.greedy's ensemble) -> (params float32 (E,
    ...), cfg, tok); the same checks as `soup`. Unlike a soup, the members need not share an
    init, and a decode costs E forward passes."""
    loaded = load_alike(paths, "ensemble")
    return stack_params([p for p, _, _ in loaded]), loaded[0][1], loaded[0][2]


def extrapolate(base, params, scale: float):
    """base + scale * (params - base), leaf by leaf, float32: scale 1 gives params back, and
    scale > 1 goes further along the move from base (for a soup: its runs' mean move)."""
    if not np.isfinite(scale):
        raise CheckpointError(f"extrapolate: scale must be finite, got {scale}")
    return jax.tree_util.tree_map(
        lambda b, p: (np.asarray(b, np.float32) + scale * (np.asarray(p, np.float32) - np.asarray(b, np.float32))),
        base, params)


def main(argv: list[str] | None = None) -> int:
    """python -m model.checkpoint RUN OUT [--dtype float16] [--step N | --average N,M,... |
    --soup OTHER [OTHER ...]] [--base INIT --scale A] [--escape T]: export a run for shipping."""
    ap = argparse.ArgumentParser(prog="python -m model.checkpoint",
                                 description="export a training run as a compact policy folder")
    ap.add_argument("run", help="run folder (langtable train --out)")
    ap.add_argument("out", type=out_dir, help="export folder to write")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    which.add_argument("--average", default=None, metavar="N,M,...",
                       help="export the mean of the parameters at these steps (kept checkpoints)")
    which.add_argument("--soup", nargs="+", default=None, metavar="OTHER",
                       help="export the mean of RUN's and these runs' or exports' parameters, each "
                            "at its latest step (runs fine-tuned from one init, same config)")
    ap.add_argument("--base", default=None, metavar="INIT",
                    help="with --scale: the runs' common init; export INIT + SCALE x (result - INIT)")
    ap.add_argument("--scale", type=float, default=None, metavar="A",
                    help="with --base: how far along the move from INIT to go (1: the result itself)")
    ap.add_argument("--dtype", default="float16", choices=("float16", "float32"))
    ap.add_argument("--escape", type=float, default=None, metavar="T",
                    help="the decoding the export is meant to run with: config.json's decode.escape, "
                         "the loop-escape temperature model.policy.load_policy then uses by default")
    args = ap.parse_args(argv)
    if (args.base is None) != (args.scale is None):
        ap.error("--base and --scale go together")
    if args.scale is not None and not np.isfinite(args.scale):
        ap.error(f"--scale must be finite, got {args.scale}")
    if args.escape is not None:
        try:
            checks.nonneg("--escape", args.escape)
        except ValueError as e:
            ap.error(str(e))
    try:
        check_export_folder(Path(args.out))  # before the weights are read: a swapped pair fails at once
        if args.average is not None:
            try:
                steps = [int(x) for x in args.average.split(",")]
            except ValueError:
                raise CheckpointError(f"--average takes a comma list of steps, got {args.average!r}") from None
            params, cfg, tok = average(args.run, steps)
        elif args.soup is not None:
            params, cfg, tok = soup([args.run, *args.soup])
        else:
            params, cfg, tok = load(args.run, args.step)
        if args.base is not None:
            base, base_cfg, base_tok = load(args.base)
            check_alike(cfg, tok, base_cfg, base_tok, f"--base {args.base}", args.run)
            params = extrapolate(base, params, args.scale)
    except CheckpointError as e:
        print(f"export: {e}", file=sys.stderr)
        return 1
    conf = json.loads((resolve(args.run) / "config.json").read_text())  # "default": the shipped folder
    extra = {"train": conf.get("train"), "source": str(args.run)}
    if args.average is not None:
        extra["averaged_steps"] = steps
    if args.soup is not None:
        extra["soup"] = [str(args.run), *args.soup]
    if args.base is not None:
        extra["extrapolated"] = {"base": str(args.base), "scale": args.scale}
    # the decoding travels with the weights: --escape, else what RUN's own config.json says
    decode = {"escape": args.escape} if args.escape is not None else conf.get("decode")
    if decode is not None:
        if decode.get("escape") and cfg.chunk != 1:
            print(f"export: --escape needs a model without action chunks; {args.run} has chunk={cfg.chunk}",
                  file=sys.stderr)
            return 1
        extra["decode"] = decode
    out = export(params, cfg, tok, args.out, args.dtype, extra=extra)
    size = (out / "params.msgpack").stat().st_size
    print(f"exported {args.run} -> {out} ({args.dtype}, {size / 1e6:.2f} MB of parameters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
