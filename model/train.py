"""`langtable train`: co-train the VLA on the five-task mixture.

    langtable train --data DIR --config small --out runs/NAME [--steps N --batch B
        --weights action=0.5,instruction=0.125,... --eval-every N --ckpt-every N
        --set chunk=4 --set effector_in_prompt=true]

Loss: cross-entropy on the target tokens only (the answer and its <eos>), averaged over each
example's targets and then over the batch (big_vision's per-example normalisation), so a long
instruction answer does not outweigh a 3-token action. AdamW, linear warm-up then cosine decay,
global-norm clipping. Metrics (metrics.jsonl, curves.png in the run folder): per task, training
loss and token accuracy; on held-out batches loss, token accuracy and exact match of the greedy
(constrained) answer, and for the action task the L1 error in bins. Each training row's
examples_per_s is wall-clock over its log interval, evaluations and saves included and the
drawing of curves.png left out (since session 26; redrawn at most every PLOT_EVERY_S).

Resuming: rerunning the same command continues from the newest checkpoint at the same step and
data position (the loader's state is saved in each checkpoint). The learning-rate schedule is
a function of the step and of this invocation's --steps, so a rerun with a larger --steps
extends the run (the cosine tail stretches) without recompiling. A non-finite loss stops the run
with an error before anything is saved, so the last checkpoint stays the last good one.

EMA (`--ema D`, TrainConfig.ema): an exponential moving average of the parameters, updated after
every step with decay min(D, (1 + t) / (10 + t)) at step t, so it forgets its start early in a
run. It is what the run *is*: the checkpoints' "params" item holds the average (so evaluation,
export, `--init-from` and held-out metrics all use it) and the raw training parameters ride in
the "opt" item. Why: the last checkpoint of one short stage is a noisy draw (three data orders
of the shipped stage spread over 10 points; docs/research_log.md, "Is the plateau capacity?"), and an average
of its last checkpoints is not.

Distillation (`--distill STATE_BC`, TrainConfig.distill): the action task's two integer tokens
are trained toward a privileged-state teacher's distributions over -10..10 at each example's
true state (model.state_bc.Teacher; the loader hands over the states with scenes=True), mixed
with the stored label as `--distill-weight` x teacher + the rest on the label. The loss there is
the cross-entropy to that distribution (so the logged training loss of the action task includes
the teacher's entropy); every other task, and the held-out metrics, use the stored labels.

Parallelism: data parallel over every local device with a `jax.sharding.Mesh` over axis "data":
the batch is sharded along its first axis, parameters and optimizer state are replicated, and
XLA inserts the gradient all-reduce. Multi-host: start the same command on every host after
`jax.distributed.initialize(coordinator_address="host0:1234", num_processes=N, process_id=i)`
(or with no arguments on Cloud TPU / SLURM, where JAX reads them from the environment); then
`jax.devices()` spans all hosts, the mesh below covers them, each process feeds its own shard of
the global batch (give each loader seed + process_id and build the global array with
`jax.make_array_from_process_local_data`), and Orbax checkpoints collectively. JAX is the
distributed engine; nothing here is written for it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import functools
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from data import prompts
from data.loader import EmptySplitError, check_weights
from data.store import atomic_write, remove_stale_temps
from langtable import codec
from langtable.checks import out_dir
from langtable.progress import progress_bar
from langtable.provenance import machine
from model import checkpoint as ckpt_lib
from model.decode import Decoder
from model.tokenizer import BOS_ID, EOS_ID, PAD_ID, Tokenizer
from model.vla import VLA, VLAConfig, init_params, param_count, param_shapes, preset, train_mflop

EVAL_MAX_NEW = 20  # decode budget for held-out answers (the longest instruction is ~15 tokens)
DEFAULT_WEIGHTS = prompts.DEFAULT_WEIGHTS


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000
    batch: int = 128
    lr: float = 1e-3
    warmup: int = 500
    weight_decay: float = 0.01
    clip: float = 1.0
    seed: int = 0
    log_every: int = 50
    eval_every: int = 1000
    eval_batches: int = 4
    ckpt_every: int = 1000
    keep_every: int = 0  # also keep every checkpoint whose step is a multiple of this (0: last 3 only)
    ema: float = 0.0  # decay of the parameters' moving average (0: off); see the module docstring
    distill: str = ""  # a state-BC policy whose distributions are the action targets (""; off)
    distill_weight: float = 1.0  # the target is this much teacher, the rest the stored label
    shift: int = 0  # augmentation: action examples' frames move up to this many pixels (data.loader);
    #                 make_loader's train loader must apply it (checked), the val loader must not
    weights: tuple[tuple[str, float], ...] = tuple(DEFAULT_WEIGHTS.items())


LoaderFactory = Callable[[str, int], Iterator[dict]]  # (split, seed) -> batch iterator
# TrainConfig fields a resume must repeat: they shape the trajectory (ema, distill and shift
# have their own checks, with their own messages). The rest (steps, intervals) may change,
# and config.json is rewritten with them.
RESUME_FIXED = ("batch", "lr", "warmup", "weight_decay", "clip", "seed", "ema", "weights")


def _jsonable(x):
    """A value as config.json gives it back (tuples as lists), for comparing saved with new."""
    return json.loads(json.dumps(x))


def _resume_value(field: str, value):
    """A RESUME_FIXED field's value in the form a resume compares: a mixture as its weights in
    task order (so the order of --weights and explicit zeros do not count), the rest as JSON."""
    if field == "weights":
        return check_weights(dict(value)).tolist()
    return _jsonable(value)


def encode_examples(tok: Tokenizer, cfg: VLAConfig, prompts_: list[str], targets: list[str],
                    soft: tuple[np.ndarray, np.ndarray] | None = None,
                    soft_weight: float = 1.0) -> dict[str, np.ndarray]:
    """Text examples -> int arrays (B, L), L a multiple of 8 <= cfg.max_text_len.

    Layout per row: [prompt; <bos>; target; <eos>; pad]. Returns tokens, pos (positions over
    valid tokens), mask_ar (0 prompt, 1 from <bos>), valid, targets (next token) and
    loss_mask (1 where the next token belongs to the answer or is its <eos>).

    soft: a teacher's (probs float32 (B, 2, 21) over codec.VALUES, has bool (B,)); rows with
    has must be single actions "X Y". Adds soft float32 (B, L, 21), the target distribution
    over the action tokens at the two integer positions (soft_weight x probs + the rest on the
    stored label), soft_on bool (B, L) where it applies, and soft_ids int32 (B, 21), the token
    ids of -10..10.
    """
    rows = []
    for p, t in zip(prompts_, targets, strict=True):
        pi, ti = tok.encode(p), tok.encode(t)
        rows.append((pi, ti))
    n = max(len(pi) + len(ti) + 2 for pi, ti in rows)
    length = min(cfg.max_text_len, 8 * math.ceil(n / 8))
    if n > cfg.max_text_len:
        pi, ti = max(rows, key=lambda r: len(r[0]) + len(r[1]))
        raise ValueError(f"example of {len(pi) + len(ti) + 2} tokens exceeds max_text_len="
                         f"{cfg.max_text_len}: {tok.decode(pi)!r} -> {tok.decode(ti)!r}")
    b = len(rows)
    out = {k: np.zeros((b, length), np.int32) for k in ("tokens", "pos", "mask_ar", "targets")}
    out["valid"] = np.zeros((b, length), bool)
    out["loss_mask"] = np.zeros((b, length), np.float32)
    for r, (pi, ti) in enumerate(rows):
        seq = pi + [BOS_ID] + ti + [EOS_ID]
        m = len(seq)
        out["tokens"][r, :m] = seq
        out["tokens"][r, m:] = PAD_ID
        out["pos"][r, :m] = np.arange(m)
        out["mask_ar"][r, len(pi):] = 1
        out["valid"][r, :m] = True
        out["targets"][r, : m - 1] = seq[1:]
        out["loss_mask"][r, len(pi) : m - 1] = 1.0
    if soft is not None:
        probs, has = soft
        ids = np.asarray(tok.action_ids, np.int32)
        bin_of = {int(i): j for j, i in enumerate(ids)}  # token id -> its bin in codec.VALUES
        out["soft"] = np.zeros((b, length, len(ids)), np.float32)
        out["soft_on"] = np.zeros((b, length), bool)
        out["soft_ids"] = np.broadcast_to(ids, (b, len(ids))).copy()
        for r in np.flatnonzero(has):
            pi, ti = rows[r]
            if len(ti) != 2 or any(t not in bin_of for t in ti):
                raise ValueError(f"row {r}: a soft target needs a single action 'X Y' (chunk 1, no plan), "
                                 f"got {tok.decode(ti)!r} for the prompt {tok.decode(pi)!r}")
            hard = np.zeros((2, len(ids)), np.float32)
            hard[[0, 1], [bin_of[ti[0]], bin_of[ti[1]]]] = 1.0
            out["soft"][r, len(pi):len(pi) + 2] = soft_weight * probs[r] + (1.0 - soft_weight) * hard
            out["soft_on"][r, len(pi):len(pi) + 2] = True
    return out


def loss_fn(params, cfg: VLAConfig, batch):
    """-> (mean per-example loss, (per-example loss (B,), correct tokens (B,), targets (B,)))."""
    logits = VLA(cfg).apply({"params": params}, batch["frames"], batch["tokens"], batch["pos"],
                            batch["mask_ar"], batch["valid"])
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, batch["targets"])
    if "soft" in batch:  # --distill: cross-entropy to the teacher's distribution at the integers
        logp = jax.nn.log_softmax(logits)
        at = jnp.take_along_axis(logp, jnp.broadcast_to(batch["soft_ids"][:, None, :], batch["soft"].shape), -1)
        nll = jnp.where(batch["soft_on"], -(batch["soft"] * at).sum(-1), nll)
    m = batch["loss_mask"]
    count = m.sum(axis=1)
    per_ex = (nll * m).sum(axis=1) / jnp.maximum(count, 1.0)
    correct = ((logits.argmax(-1) == batch["targets"]) * m).sum(axis=1)
    return per_ex.mean(), (per_ex, correct, count)


def lr_schedule(tcfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 (step 0) to tcfg.lr at step tcfg.warmup, then cosine decay to 2% of
    it at tcfg.steps; with warmup 0, the cosine decay from tcfg.lr at step 0 (no step at lr 0)."""
    if tcfg.warmup == 0:  # before session 36 a warm-up of one step: runs made so (none kept) resume unlike
        return optax.cosine_decay_schedule(tcfg.lr, max(tcfg.steps, 1), alpha=0.02)
    return optax.warmup_cosine_decay_schedule(0.0, tcfg.lr, tcfg.warmup,
                                              max(tcfg.steps, tcfg.warmup + 1), tcfg.lr * 0.02)


def make_optimizer(clip: float, weight_decay: float) -> optax.GradientTransformation:
    """AdamW without its learning rate: the step multiplies by -lr, which it takes as an
    argument, so the schedule (and a resumed run's longer one) never forces a recompile."""
    decay_mask = lambda p: jax.tree_util.tree_map(lambda x: x.ndim >= 2, p)  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(clip), optax.scale_by_adam(),
                       optax.add_decayed_weights(weight_decay, mask=decay_mask))


@functools.lru_cache(maxsize=8)  # one compiled step per (config, optimizer, mesh) per process
def make_step(cfg: VLAConfig, mesh: Mesh, clip: float = 1.0, weight_decay: float = 0.01):
    """-> (jitted step (params, opt_state, batch, lr) -> (params, opt_state, aux), optimizer)."""
    rep = NamedSharding(mesh, PartitionSpec())
    opt = make_optimizer(clip, weight_decay)

    def step(params, opt_state, batch, lr):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, cfg, batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates)
        return params, opt_state, (loss, *aux)

    return jax.jit(step, out_shardings=(rep, rep, None), donate_argnums=(0, 1)), opt


def ema_decay(ema: float, step: int) -> float:
    """The EMA's decay after `step` steps of this run: ramps up as (1 + t) / (10 + t) to `ema`."""
    return min(ema, (1.0 + step) / (10.0 + step))


@functools.partial(jax.jit, donate_argnums=(0,))
def ema_update(avg, params, decay):
    """avg <- decay * avg + (1 - decay) * params, leaf by leaf."""
    return jax.tree_util.tree_map(lambda a, p: decay * a + (1.0 - decay) * p, avg, params)


def all_finite(tree) -> bool:
    return all(bool(np.isfinite(np.asarray(x)).all()) for x in jax.tree_util.tree_leaves(tree))


@functools.lru_cache(maxsize=8)
def make_eval_step(cfg: VLAConfig):
    return jax.jit(lambda params, batch: loss_fn(params, cfg, batch)[1])


ONE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def usable_cores() -> int:
    """Cores this process may use: sched_getaffinity honours taskset and container limits;
    macOS has only cpu_count."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def device_summary() -> str:
    """What trains, for the run's config.json and its plots: "2 x cpu, 2 cores" or
    "1 x NVIDIA H100 80GB HBM3"."""
    devs = jax.devices()
    if devs[0].platform == "cpu":
        return f"{len(devs)} x cpu, {usable_cores()} cores"
    return f"{len(devs)} x {devs[0].device_kind}"


def cpu_devices(batch: int, requested: int = 0) -> int:
    """XLA:CPU devices for a data-parallel run of `batch`: `requested`, or (0) one per core this
    process may use, lowered until it divides the batch."""
    n = max(1, requested or usable_cores())
    while batch % n:
        n -= 1
    return n


def start_cpu_devices(n: int) -> int:
    """Before JAX's first operation: run XLA:CPU as n devices of one thread each, so a step is
    data parallel over the cores (make_mesh) rather than threading each small op over them.

    At width 64 most of a step is small ops, which split badly across threads: on the 2-core
    machine one single-threaded device per core trains 1.12-1.2x faster than one device using both
    cores (`langtable bench-model --cpu-devices 1` against the default). Leaves JAX as it is
    (and returns its device count) when n <= 1, when XLA_FLAGS already sets a host device
    count, or when JAX has already started."""
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and "xla_force_host_platform_device_count" not in flags:
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # backends already initialised (an in-process caller)
            return len(jax.devices())
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {ONE_THREAD_FLAGS}".strip()
    return len(jax.devices())


def make_mesh() -> Mesh:
    return Mesh(np.array(jax.devices()), ("data",))


def to_device(tok: Tokenizer, cfg: VLAConfig, raw: dict, mesh: Mesh, soft_weight: float = 1.0) -> dict:
    """A loader batch -> the model's arrays, sharded along the batch over the mesh; raw["soft"]
    (a Teacher's output), when present, becomes soft action targets (encode_examples)."""
    arrays = encode_examples(tok, cfg, raw["prompt"], raw["target"], raw.get("soft"), soft_weight)
    arrays["frames"] = np.asarray(raw["frames"], np.uint8)
    n = arrays["frames"].shape[0]
    if n % mesh.size:
        raise ValueError(f"batch size {n} is not divisible by the {mesh.size} devices")
    shard = NamedSharding(mesh, PartitionSpec("data"))
    return {k: jax.device_put(v, shard) for k, v in arrays.items()}


def _action_scores(answers: list[str], targets: list[str], cfg: VLAConfig) -> tuple[list, list]:
    """Exact match and L1 in bins of the actions (a plan's integers are left out)."""
    exact, l1 = [], []
    for a, t in zip(answers, targets, strict=True):
        want = codec.parse(prompts.action_part(t, cfg.plan), cfg.chunk)
        got = codec.parse(prompts.action_part(a, cfg.plan), cfg.chunk)  # the constraint makes it parse
        exact.append(float(np.array_equal(got, want)))
        l1.append(float(np.abs(got - want).mean()))
    return exact, l1


def eval_decode_shape(raw: dict, cfg: VLAConfig, tok: Tokenizer) -> tuple[int, int]:
    """(prompt_len, max_new) that decode a held-out batch: EVAL_MAX_NEW answer tokens and the
    prompts padded to a multiple of 8 (one compiled shape), as far as max_text_len allows; where
    it does not (a long prompt on a short model), fewer, but never less than the batch's longest
    answer and one token past it. ValueError when even that does not fit."""
    need = min(EVAL_MAX_NEW, max(len(tok.encode(t)) for t in raw["target"]) + 1)
    longest = max(len(tok.encode(p)) for p in raw["prompt"])
    for prompt_len in (max(32, 8 * math.ceil(longest / 8)), longest):  # the padding must not take the answer's room
        max_new = min(EVAL_MAX_NEW, cfg.max_text_len - prompt_len - 1)  # EVAL_MAX_NEW wherever it fits
        if max_new >= need:
            return prompt_len, max_new
    raise ValueError(f"held-out evaluation: a batch's longest prompt ({longest} tokens) and longest answer "
                     f"({need - 1}) need max_text_len >= {longest + need + 1}, the model has "
                     f"{cfg.max_text_len}: give --set max_text_len={longest + need + 1} or --eval-batches 0")


def evaluate(params, cfg, tok, eval_step, batches: list[dict], mesh) -> dict[str, dict]:
    """Held-out metrics per task: loss, token_acc, exact (greedy answer == target), l1_bins.

    Each batch is decoded at once (the constraint applies per example), at a fixed prompt
    padding so that the decoder compiles once.
    """
    acc: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for raw in batches:
        arrays = to_device(tok, cfg, raw, mesh)
        per_ex, correct, count = (np.asarray(x) for x in eval_step(params, arrays))
        prompt_len, max_new = eval_decode_shape(raw, cfg, tok)
        dec = Decoder(params, cfg, tok, max_new=max_new, prompt_len=prompt_len)
        answers = dec(np.asarray(raw["frames"]), list(raw["prompt"]))
        for i, task in enumerate(raw["task"]):
            a = acc[task]
            a["loss"].append(per_ex[i])
            a["correct"].append(correct[i])
            a["count"].append(count[i])
            if task in prompts.ACTION_TASKS:
                exact, l1 = _action_scores([answers[i]], [raw["target"][i]], cfg)
                a["exact"] += exact
                a["l1_bins"] += l1
                if cfg.plan:  # how well it found the block and the goal (REL_UNIT steps or cells)
                    got, want = (np.array(s.split(" ")[:prompts.PLAN_INTS], np.int64)
                                 for s in (answers[i], raw["target"][i]))
                    a["plan_l1"].append(float(np.abs(got - want).mean()))
            else:
                a["exact"].append(float(answers[i] == raw["target"][i]))
    out = {}
    for task, a in acc.items():
        m = {"loss": float(np.mean(a["loss"])),
             "token_acc": float(np.sum(a["correct"]) / max(np.sum(a["count"]), 1)),
             "exact": float(np.mean(a["exact"])), "n": len(a["loss"])}
        for k in ("l1_bins", "plan_l1"):
            if a[k]:
                m[k] = float(np.mean(a[k]))
        out[task] = m
    return out


def train_rates(metrics_path: Path) -> dict[int, float]:
    """{logged step: examples/s} from metrics.jsonl's training rows (one row per task per logged
    step, all with the same rate)."""
    rows = [json.loads(r) for r in _metric_rows(Path(metrics_path))]  # a live run's may be torn
    return {r["step"]: r["examples_per_s"] for r in rows if r.get("split") == "train" and r.get("examples_per_s")}


# curves.png is redrawn at a log step at most this often (and at the last step): a fast GPU
# logging every 50 steps would otherwise spend much of its time drawing
PLOT_EVERY_S = 30.0


def plot_curves(metrics_path: Path, out_png: Path) -> None:
    """Loss per task (train and held-out) and held-out action exact match / L1 against step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(r) for r in _metric_rows(metrics_path)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    series: dict[tuple, list] = defaultdict(list)
    for r in rows:
        series[(r["split"], r["task"])].append(r)
    colors = {t: f"C{i}" for i, t in enumerate(prompts.TASKS)}  # one colour per task, both splits
    for (split, task), rs in sorted(series.items()):
        steps = [r["step"] for r in rs]
        c = colors.get(task, "k")
        axes[0].plot(steps, [r["loss"] for r in rs], ("-" if split == "train" else "o--"),
                     color=c, label=f"{task} ({split})")
        if split == "val":
            axes[1].plot(steps, [r["exact"] for r in rs], "o-", color=c, label=task)
            if task in prompts.ACTION_TASKS:
                axes[2].plot(steps, [r["l1_bins"] for r in rs], "o-", color=c, label=f"{task} L1 (bins)")
    axes[0].set(xlabel="step", ylabel="loss", yscale="log", title="loss per task")
    axes[1].set(xlabel="step", ylabel="exact match", ylim=(0, 1), title="held-out exact match")
    axes[2].set(xlabel="step", ylabel="bins", title="held-out action L1")
    for ax in axes:
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = out_png.with_name(out_png.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out_png)


class NonFiniteLoss(RuntimeError):
    pass


# Parameters that an option adds (VLAConfig.num_embed) and that may start from their init when
# --init-from's source lacks them; any other mismatch is an error (a new layer is not a fit).
OPTION_PARAMS = {"['num_proj']"}


@contextlib.contextmanager
def _save_uninterrupted():
    """Ctrl-C during a checkpoint save is held until the save is done, then delivered to the
    handler there was (KeyboardInterrupt, or nothing where SIGINT is ignored): an interrupt
    inside Orbax's save left a half-written step folder and its threads' errors."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = []
    old = signal.signal(signal.SIGINT, lambda *a: held.append(1))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if held:
        signal.raise_signal(signal.SIGINT)


def _shapes(tree) -> dict[str, tuple[int, ...]]:
    return {jax.tree_util.keystr(k): tuple(v.shape) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _load_init(init_from: str | Path, cfg: VLAConfig, seed: int) -> tuple[dict, Tokenizer, dict]:
    """--init-from: (its parameters fitted to cfg, its tokenizer, the origin config.json records)."""
    init_params_from, cfg_init, tok = ckpt_lib.load(init_from)
    # Only the parameters must fit: options that leave them alone (history, chunk,
    # effector_in_prompt, cells, plan) may change between a run and the one it starts, and
    # parameters the source lacks (num_embed's projection) start from their init.
    theirs_p = _shapes(init_params_from)
    want = _shapes(param_shapes(cfg.replace(vocab_size=len(tok))))
    fresh = sorted(set(want) - set(theirs_p))
    if any(want.get(k) != v for k, v in theirs_p.items()) or not set(fresh) <= OPTION_PARAMS:
        theirs, ours = cfg_init.to_dict(), cfg.to_dict()
        diff = {k: (v, ours[k]) for k, v in theirs.items() if k != "vocab_size" and ours[k] != v}
        raise ValueError(f"--init-from {init_from}: its parameters do not fit the requested model "
                         f"(config fields that differ, theirs vs requested: {diff})")
    if fresh:
        base = flax.traverse_util.flatten_dict(init_params(cfg.replace(vocab_size=len(tok)), seed))
        base.update(flax.traverse_util.flatten_dict(init_params_from))
        init_params_from = flax.traverse_util.unflatten_dict(base)
    src = ckpt_lib.resolve(init_from)  # "default": the shipped policy
    is_run = (src / "ckpt").is_dir()  # a run folder: its latest step was loaded
    # the weights themselves, not only a path that may hold others later (a re-export)
    origin = {"path": str(src.resolve()),
              "step": ckpt_lib.Checkpointer(src).latest_step() if is_run else None,
              "weights": ckpt_lib.fingerprint(init_params_from),
              **({"fresh": fresh} if fresh else {})}
    return init_params_from, tok, origin


def _resume_init(out: Path, conf: dict, init_from: str | Path | None, cfg: VLAConfig, seed: int) -> dict | None:
    """The parameters a resumed run starts from when it holds no checkpoint yet (killed before
    its first): its recorded --init-from's, checked to be the same weights, else None (its
    checkpoint, or a run from scratch, decides). ValueError when --init-from names another
    folder than config.json records, or the recorded one holds other weights now."""
    origin = conf.get("init_from")  # {"path", "step", "weights"}; runs before b864cfc: no weights
    if init_from is not None and (origin is None or ckpt_lib.resolve(init_from).resolve() != Path(origin["path"]).resolve()):
        raise ValueError(f"{out} was started from {origin['path'] if origin else 'scratch'}; --init-from "
                         f"{init_from} differs: resume with the run's own --init-from, or use a new --out")
    if origin is None or ((out / "ckpt").is_dir() and ckpt_lib.Checkpointer(out).latest_step() is not None):
        return None
    params, _, _ = _load_init(origin["path"], cfg, seed)
    if origin.get("weights") is not None and ckpt_lib.fingerprint(params) != origin["weights"]:
        raise ValueError(f"{out} was started from {origin['path']}, which holds other weights now "
                         "(trained on or re-exported since) and no checkpoint of this run exists yet: "
                         "use a new --out")
    return params


def _check_resume(out: Path, cfg: VLAConfig, tcfg: TrainConfig, teacher) -> tuple:
    """A resume of the run in `out`: -> (its model config, tokenizer, config.json, tcfg with its
    kept period, whether config.json takes new steps or intervals). ValueError naming what
    differs from the run's own settings (a run resumes only with them)."""
    cfg_saved, tok, conf = ckpt_lib.read_run_files(out)
    if cfg_saved.replace(vocab_size=0) != cfg.replace(vocab_size=0):
        ours, theirs = cfg.to_dict(), cfg_saved.to_dict()
        diff = {k: (theirs[k], ours[k]) for k in ours if k != "vocab_size" and theirs[k] != ours[k]}
        raise ValueError(f"{out} holds a run with a different model config (saved vs now: {diff}): to "
                         "resume it, rerun its own command (--config and every --set it had), or use a new --out")
    cfg = cfg_saved
    saved = conf.get("train", {})
    saved_ema = saved.get("ema", 0.0)
    if bool(saved_ema) != bool(tcfg.ema):  # the checkpoints' layout depends on EMA on or off
        raise ValueError(f"{out} was trained with ema={saved_ema}, not {tcfg.ema}: an EMA run "
                         "resumes only with --ema > 0, another run only without it; use a new --out")
    # the teacher is its file's fingerprint, not its path (a moved folder resumes)
    was = (conf.get("teacher"), saved.get("distill_weight", 1.0) if conf.get("teacher") else None)
    now = (teacher and teacher.fingerprint, tcfg.distill_weight if teacher else None)
    if was != now:
        def say(t, w):
            return f"teacher {t}, weight {w}" if t else "no teacher"
        raise ValueError(f"{out} was trained with {say(*was)} (--distill {saved.get('distill', '')!r}), "
                         f"not {say(*now)} (--distill {tcfg.distill!r}): a distillation run resumes only "
                         "with the same teacher file and --distill-weight; use a new --out")
    if saved.get("shift", 0) != tcfg.shift:
        raise ValueError(f"{out} was trained with --shift {saved.get('shift', 0)}, not {tcfg.shift}: "
                         "a run resumes only with its own augmentation; use a new --out")
    # the rest of what shapes the trajectory must match too, or config.json would describe
    # a run that did not happen (the loader refuses batch, seed and weights itself, later)
    now_d = dataclasses.asdict(tcfg)
    changed = {k: (saved[k], now_d[k]) for k in RESUME_FIXED
               if k in saved and _resume_value(k, saved[k]) != _resume_value(k, now_d[k])}
    if changed:
        raise ValueError(f"{out} was trained with other settings (saved vs now: {changed}): a run resumes "
                         "only with its own (rerun its command with every flag it had: a flag left out "
                         "takes its default); change only --steps and the logging, evaluation and "
                         "checkpoint intervals, or use a new --out")
    # a resume that does not repeat --keep-every must not let Orbax delete the kept snapshots,
    # and another period would: Orbax applies the new one to the snapshots already kept
    kept = saved.get("keep_every", 0)
    if kept and tcfg.keep_every not in (0, kept):
        raise ValueError(f"{out} keeps the checkpoints at multiples of {kept} steps: a resume keeps "
                         f"that period (--keep-every {kept}, or none given), not {tcfg.keep_every}; "
                         "use a new --out")
    tcfg = dataclasses.replace(tcfg, keep_every=tcfg.keep_every or kept)
    if tcfg.keep_every % tcfg.ckpt_every:
        raise ValueError(f"keep_every={tcfg.keep_every} (this run's) must be a multiple of "
                         f"ckpt_every={tcfg.ckpt_every}")
    # config.json takes the new steps and intervals once the resume has been accepted (below)
    rewrite = _jsonable(dataclasses.asdict(tcfg)) != _jsonable(saved)
    return cfg, tok, conf, tcfg, rewrite


LOCK_FILE = ".train.lock"


@contextlib.contextmanager
def sole_writer(out: Path):
    """Hold an exclusive lock on OUT/.train.lock while a run trains: a second `langtable train`
    into the folder (a "resume" while the first still runs) is refused, not interleaved with it
    (its checkpoints and metrics rows mixed into one run). A folder made here that holds nothing
    else afterwards (the run failed its checks) is removed again."""
    made, had_lock = not out.exists(), (out / LOCK_FILE).exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with open(out / LOCK_FILE, "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                who = f.read().strip() or "its pid unknown"
                raise ValueError(f"another langtable train is writing {out} ({who}): let it finish or stop "
                                 "it, then rerun to resume") from None
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()}\n")
            f.flush()
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
    finally:  # a run that never started (no config.json) leaves no lock file, nor a folder it made
        if not had_lock and not (out / "config.json").exists():
            (out / LOCK_FILE).unlink(missing_ok=True)
            if made and not any(out.iterdir()):
                out.rmdir()


def train(cfg: VLAConfig, tcfg: TrainConfig, out: str | Path, make_loader: LoaderFactory,
          tok: Tokenizer | None = None, progress: bool = True,
          init_from: str | Path | None = None, provenance: dict | None = None) -> dict:
    """Train (or resume) into `out`, the one writer there (sole_writer). make_loader(split, seed)
    -> iterator of loader batches with .state()/.restore() for resumption. init_from: a run or
    export folder whose parameters (and tokenizer) start a new run, e.g. a DAgger round on
    relabelled data; the optimizer and the data stream start fresh. provenance: extra facts for
    config.json (the data, the command). Returns a summary dict (final step, last metrics)."""
    _check_args(tcfg, Path(out))  # before the lock: a refused run writes nothing into OUT
    with sole_writer(Path(out)):
        return _train(cfg, tcfg, out, make_loader, tok, progress, init_from, provenance)


def _check_args(tcfg: TrainConfig, out: Path) -> None:
    """The checks that need no data or weights, ValueError naming the setting."""
    if not 0.0 <= tcfg.ema < 1.0:
        raise ValueError(f"ema={tcfg.ema}: the moving average's decay must be in [0, 1) (0: off)")
    check_weights(dict(tcfg.weights))
    if tcfg.keep_every % tcfg.ckpt_every:
        raise ValueError(f"keep_every={tcfg.keep_every} must be a multiple of ckpt_every={tcfg.ckpt_every}")
    if ckpt_lib.is_export(out):
        raise ValueError(f"--out {out} is a policy export (params.msgpack, no ckpt/), not a run folder: "
                         "train into a new --out (to start from it: --init-from it)")


def _train(cfg: VLAConfig, tcfg: TrainConfig, out: str | Path, make_loader: LoaderFactory,
           tok: Tokenizer | None, progress: bool, init_from: str | Path | None, provenance: dict | None) -> dict:
    teacher = None
    if tcfg.distill:
        if not 0.0 < tcfg.distill_weight <= 1.0:
            raise ValueError(f"distill_weight={tcfg.distill_weight}: the teacher's share of the target "
                             "must be in (0, 1]")
        if cfg.chunk != 1 or cfg.plan:
            raise ValueError("--distill labels single actions: it needs chunk=1 and no plan "
                             f"(got chunk={cfg.chunk}, plan={cfg.plan!r})")
        from model.state_bc import Teacher
        teacher = Teacher(tcfg.distill)
    init_params_from, origin = None, None
    if init_from is not None and not (Path(out) / "config.json").exists():
        init_params_from, tok, origin = _load_init(init_from, cfg, tcfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # what a killed write left (its pid in the name, gone)
    conf_path = out / "config.json"
    if conf_path.exists():  # resuming: the run's own config and tokenizer win, and must agree
        cfg, tok, conf, tcfg, rewrite = _check_resume(out, cfg, tcfg, teacher)
        init_params_from = _resume_init(out, conf, init_from, cfg, tcfg.seed)
    else:
        rewrite = False
        tok = tok or Tokenizer.build()
        cfg = cfg.replace(vocab_size=len(tok))
        # written once the data has loaded (below): a run that fails on its data must not leave
        # a config.json that a later run with other data would resume as its own provenance
        conf = {"model": cfg.to_dict(), "train": dataclasses.asdict(tcfg), "init_from": origin,
                "devices": device_summary(), "teacher": teacher and teacher.fingerprint, **(provenance or {})}

    mesh = make_mesh()
    rep = NamedSharding(mesh, PartitionSpec())
    step_fn, opt = make_step(cfg, mesh, tcfg.clip, tcfg.weight_decay)
    schedule = lr_schedule(tcfg)
    eval_step = make_eval_step(cfg)
    params = jax.device_put(init_params_from if init_params_from is not None
                            else init_params(cfg, tcfg.seed), rep)
    opt_state = jax.device_put(jax.jit(opt.init)(params), rep)  # eager init compiles per leaf
    avg = jax.device_put(jax.tree_util.tree_map(jnp.copy, params), rep) if tcfg.ema else None
    loader = make_loader("train", tcfg.seed)
    if getattr(loader, "shift", 0) != tcfg.shift:  # a run must not claim an augmentation it does not do
        raise ValueError(f"shift={tcfg.shift}, but the train loader shifts by {getattr(loader, 'shift', 0)}")
    # The held-out batches are drawn once (a fixed seed), so every evaluation scores the same
    # examples and a missing validation split fails now rather than mid-run.
    val_batches = []
    if tcfg.eval_batches:
        try:
            val_batches = [b for _, b in zip(range(tcfg.eval_batches), make_loader("val", 12345),
                                             strict=False)]
        except EmptySplitError as e:
            raise EmptySplitError(f"{e}, or train without held-out evaluation (--eval-batches 0)") from None
        for b in val_batches:  # now, not at the first evaluation (after config.json and hours of steps)
            eval_decode_shape(b, cfg, tok)
    # the checkpoint folder only once the data has loaded: a run that fails on it leaves none
    ck = ckpt_lib.Checkpointer(out, keep_period=tcfg.keep_every or None)
    start = ck.latest_step() or 0
    if start:
        if tcfg.ema:  # "params" holds the average, "opt" the optimizer and the raw parameters
            avg, both, meta = ck.restore(start, avg, {"opt": opt_state, "raw": params})
            opt_state, params = both["opt"], both["raw"]
            avg = jax.device_put(avg, rep)
        else:
            params, opt_state, meta = ck.restore(start, params, opt_state)
        params, opt_state = jax.device_put((params, opt_state), rep)
        if meta.get("loader") is not None and hasattr(loader, "restore"):
            loader.restore(meta["loader"])
        print(f"resuming {out} from step {start}", file=sys.stderr)
    if (out / "metrics.jsonl").exists():  # drop rows a killed run logged past its checkpoint (all of
        # them when it died before its first), and a torn last one
        keep = [r for r in _metric_rows(out / "metrics.jsonl") if json.loads(r)["step"] <= start]
        atomic_write(out / "metrics.jsonl", "".join(r + "\n" for r in keep).encode())
    metrics_path = out / "metrics.jsonl"

    def log(rows: list[dict]) -> None:
        with metrics_path.open("a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")

    if not conf_path.exists():  # a new run whose data loaded: tokenizer first, config.json marks it
        tok.save(out / "tokenizer.json")
        ckpt_lib.write_json(conf_path, conf)
    else:
        # a resume on other devices (another --cpu-devices, core count or accelerator) trains on,
        # but its float bits differ from an uninterrupted run's: config.json says from which step
        now = device_summary()
        was = (conf.get("resumed_on") or [{"devices": conf.get("devices")}])[-1]["devices"]
        moved = was is not None and now != was  # a config.json from before devices were recorded: unknown
        if moved:
            print(f"warning: {out} trained on {was} up to step {start} and resumes on {now}: from here its "
                  "float bits differ from a run made on one layout (config.json records it)", file=sys.stderr)
            conf = {**conf, "resumed_on": [*conf.get("resumed_on", []), {"step": start, "devices": now}]}
        if rewrite or moved:  # more steps or other intervals, accepted by every check above
            ckpt_lib.write_json(conf_path, {**conf, "train": dataclasses.asdict(tcfg)})

    def run_eval(step: int) -> dict:
        res = evaluate(params if avg is None else avg, cfg, tok, eval_step, val_batches, mesh)
        log([{"step": step, "split": "val", "task": t, **m} for t, m in sorted(res.items())])
        return res

    def save(step: int) -> None:
        if not all_finite(params):
            last = ck.latest_step()
            raise NonFiniteLoss(f"parameters became non-finite by step {step}; not saving. The last "
                                f"good checkpoint is {'step ' + str(last) if last else 'none'} in {ck.dir}")
        state = loader.state() if hasattr(loader, "state") else None
        # with the window's partial sums: a resume logs the same rows as an uninterrupted run
        meta = {"step": step, "loader": state, "log_sums": {t: v.tolist() for t, v in sums.items()}}
        with _save_uninterrupted():
            if avg is None:
                ck.save(step, params, opt_state, meta)
            else:
                ck.save(step, avg, {"opt": opt_state, "raw": params}, {**meta, "ema": tcfg.ema})

    bar = progress_bar(tcfg.steps, "train", progress, initial=start, unit="step")
    sums: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(4))  # loss, correct, count, n
    if start:
        sums.update({t: np.asarray(v, np.float64) for t, v in (meta.get("log_sums") or {}).items()})
    t0, seen, last_val = time.perf_counter(), 0, {}
    if start and tcfg.eval_batches and (start % tcfg.eval_every == 0 or start == tcfg.steps):
        # a step is saved before it is evaluated: a run stopped during that evaluation has it to do
        if not any(r["step"] == start for r in _val_rows(metrics_path)):
            last_val = run_eval(start)
    last_plot = -math.inf
    it = iter(loader)
    step = start
    try:
        while step < tcfg.steps:
            raw = next(it)
            if teacher is not None:
                if "scene" not in raw:
                    raise ValueError("--distill needs the loader's scenes (CotrainLoader(scenes=True))")
                raw = {**raw, "soft": teacher(raw["scene"])}
            batch = to_device(tok, cfg, raw, mesh, tcfg.distill_weight)
            lr = jnp.float32(schedule(step))
            params, opt_state, (loss, per_ex, correct, count) = step_fn(params, opt_state, batch, lr)
            loss = float(loss)
            if not math.isfinite(loss):
                last = ck.latest_step()
                raise NonFiniteLoss(
                    f"loss is {loss} at step {step + 1}; stopping without saving. The last good "
                    f"checkpoint is {'step ' + str(last) + ' in ' + str(ck.dir) if last else 'none'}"
                    "; lower --lr or raise warm-up and rerun to resume from it.")
            if avg is not None:
                avg = ema_update(avg, params, jnp.float32(ema_decay(tcfg.ema, step)))
            step += 1
            seen += len(raw["task"])
            per_ex, correct, count = np.asarray(per_ex), np.asarray(correct), np.asarray(count)
            for i, task in enumerate(raw["task"]):
                sums[task] += (per_ex[i], correct[i], count[i], 1)
            bar.update(1)
            if step % tcfg.log_every == 0 or step == tcfg.steps:
                dt = time.perf_counter() - t0
                rows = [{"step": step, "split": "train", "task": t, "loss": s[0] / s[3],
                         "token_acc": s[1] / max(s[2], 1), "examples_per_s": seen / dt,
                         "lr": float(lr)}  # the rate the row's last step applied
                        for t, s in sorted(sums.items())]
                log(rows)
                bar.set_postfix(loss=f"{loss:.3f}", ex_s=f"{seen / dt:.0f}")
                sums.clear()
                t0, seen = time.perf_counter(), 0
            if step % tcfg.ckpt_every == 0 or step == tcfg.steps:
                save(step)  # first: an evaluation that fails leaves the step saved, not lost
            if tcfg.eval_batches and (step % tcfg.eval_every == 0 or step == tcfg.steps):
                last_val = run_eval(step)
            if step == tcfg.steps or (step % tcfg.log_every == 0
                                      and time.perf_counter() - last_plot >= PLOT_EVERY_S):
                t_plot = time.perf_counter()
                plot_curves(metrics_path, out / "curves.png")
                last_plot = time.perf_counter()
                t0 += last_plot - t_plot  # drawing is not training: keep it out of the rate
    except BaseException:
        # failing anyway (Ctrl-C, a bad shard): stop the loader's decoding thread, and let a
        # checkpoint manager interrupted mid-save not replace the run's own error with its own
        bar.close()
        for close in (getattr(loader, "close", None), ck.close):
            if close is not None:
                with contextlib.suppress(Exception):
                    close()
        raise
    bar.close()
    ck.close()
    if hasattr(loader, "close"):
        loader.close()
    if step == start and not last_val:  # nothing trained (a finished run resumed): its last held-out rows
        last_val = _last_val(metrics_path)
    return {"step": step, "trained": step - start, "val": last_val,
            "params": params if avg is None else avg, "cfg": cfg, "tok": tok}


def _val_rows(path: Path) -> list[dict]:
    """metrics.jsonl's held-out rows ([] without the file)."""
    return [r for r in map(json.loads, _metric_rows(path)) if r.get("split") == "val"] if path.exists() else []


def _last_val(path: Path) -> dict:
    """{task: metrics} of metrics.jsonl's last held-out evaluation ({} when it has none)."""
    val = _val_rows(path)
    last = max((r["step"] for r in val), default=None)
    return {r["task"]: {k: v for k, v in r.items() if k not in ("step", "split", "task")}
            for r in val if r["step"] == last}


def _metric_rows(path: Path) -> list[str]:
    """metrics.jsonl's complete rows; a last row cut short by a kill (no newline, or not JSON)
    is dropped, a bad row before it is a ValueError naming the file and line."""
    rows = path.read_text().split("\n")
    out = []
    for i, r in enumerate(rows):
        if not r.strip():
            continue
        try:
            row = json.loads(r)
            if not isinstance(row, dict) or not isinstance(row.get("step"), int):
                raise ValueError("no integer step")
        except ValueError as e:
            if i == len(rows) - 1:  # after the last newline: the torn last append
                break
            raise ValueError(f"{path}: line {i + 1} is not a metrics row ({e})") from None
        out.append(r)
    return out


def parse_weights(s: str) -> dict[str, float]:
    """--weights TASK=W,... -> {task: weight}, checked as the loader checks a mixture."""
    out = {}
    for part in s.split(","):
        name, _, val = part.partition("=")
        if name not in prompts.TASKS or not val:
            raise ValueError(f"bad --weights entry {part!r}: expected TASK=W with TASK in {prompts.TASKS}")
        if name in out:
            raise ValueError(f"--weights {s}: {name} is given twice")
        try:
            out[name] = float(val)
        except ValueError:
            raise ValueError(f"bad --weights entry {part!r}: W must be a number") from None
    try:
        check_weights(out)
    except ValueError as e:
        raise ValueError(f"--weights {s}: {e}") from None
    return out


def parse_overrides(items: list[str]) -> dict:
    """--set FIELD=VALUE items -> VLAConfig overrides: ints, floats, strings, booleans as
    true/false (or 1/0, yes/no), tuples as 1,2,3. format_override writes a value back."""
    fields = {f.name: f for f in dataclasses.fields(VLAConfig)}
    out = {}
    for item in items:
        key, _, val = item.partition("=")
        if key not in fields or not val:
            raise ValueError(f"bad --set {item!r}: expected FIELD=VALUE, FIELD one of {sorted(fields)}")
        if key == "vocab_size":
            raise ValueError(f"bad --set {item!r}: vocab_size is the tokenizer's, not a setting")
        default = getattr(VLAConfig(), key)
        try:
            if isinstance(default, bool):
                if val.lower() not in _BOOLS:
                    raise ValueError(f"expected one of {sorted(_BOOLS)}")
                out[key] = _BOOLS[val.lower()]
            elif isinstance(default, tuple):
                out[key] = tuple(int(v) for v in val.split(","))
            else:
                out[key] = type(default)(val)
        except ValueError as e:
            raise ValueError(f"bad --set {item!r}: {key} takes {_KIND[type(default)]} ({e})") from None
    return out


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
_KIND = {bool: "true or false", tuple: "integers joined by commas", int: "an integer",
         float: "a number", str: "a string"}


def format_override(value) -> str:
    """A VLAConfig value as `--set` writes it: the inverse of parse_overrides (tuples as 1,2,3)."""
    if isinstance(value, (tuple, list)):
        return ",".join(str(x) for x in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="langtable train", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True,
                    help="dataset folder (langtable generate), or several joined by commas, streamed "
                         "as one (DAgger: the oracle data plus relabelled rollouts)")
    ap.add_argument("--config", default="small", help="model preset: tiny, small, base")
    ap.add_argument("--out", required=True, type=out_dir, help="run folder (rerun to resume)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (logs and metrics.jsonl only)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a model config field, e.g. chunk=4 or effector_in_prompt=true")
    ap.add_argument("--steps", type=int, default=TrainConfig.steps,
                    help="optimizer steps in all (a rerun with more continues; default %(default)s)")
    ap.add_argument("--batch", type=int, default=TrainConfig.batch, help="examples per step (default %(default)s)")
    ap.add_argument("--lr", type=float, default=TrainConfig.lr,
                    help="peak learning rate, after warm-up, before the cosine decay (default %(default)s)")
    ap.add_argument("--warmup", type=int, default=TrainConfig.warmup,
                    help="steps of linear warm-up (default %(default)s)")
    ap.add_argument("--weights", default=",".join(f"{k}={v}" for k, v in DEFAULT_WEIGHTS.items()),
                    metavar="TASK=W,...",
                    help=f"the co-training mixture, each task's relative share of a batch; tasks: {', '.join(prompts.TASKS)} "
                         "(default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="parameter init and data order (default %(default)s)")
    ap.add_argument("--log-every", type=int, default=TrainConfig.log_every,
                    help="steps between training rows in metrics.jsonl (default %(default)s)")
    ap.add_argument("--eval-every", type=int, default=TrainConfig.eval_every,
                    help="steps between held-out evaluations (default %(default)s)")
    ap.add_argument("--eval-batches", type=int, default=TrainConfig.eval_batches,
                    help="held-out batches per evaluation (0: none; default %(default)s)")
    ap.add_argument("--ckpt-every", type=int, default=TrainConfig.ckpt_every,
                    help="steps between checkpoints (default %(default)s)")
    ap.add_argument("--keep-every", type=int, default=TrainConfig.keep_every,
                    help="besides the last 3 checkpoints, keep those at multiples of N steps "
                         "(learning curves over a long run)")
    ap.add_argument("--ema", type=float, default=TrainConfig.ema, metavar="DECAY",
                    help="keep a moving average of the parameters with this decay (e.g. 0.999) and "
                         "checkpoint it as the run's parameters (0: off)")
    ap.add_argument("--distill", default="", metavar="STATE_BC",
                    help="train the action task on this state-BC policy's distributions over the bins "
                         "at each example's true state (langtable state-bc), not on the stored labels")
    ap.add_argument("--distill-weight", type=float, default=TrainConfig.distill_weight, metavar="W",
                    help="with --distill, the target is W x the teacher's distribution + (1 - W) x "
                         "the stored label (0 < W <= 1)")
    ap.add_argument("--shift", type=int, default=TrainConfig.shift, metavar="PX",
                    help="augment: move each training action example's two frames by a random offset "
                         "of up to PX pixels per axis, at most a quarter of the frame's shorter side "
                         "(0: off; not with plan=absolute or effector_in_prompt; a resume needs the same PX)")
    ap.add_argument("--cpu-devices", type=int, default=0,
                    help="on a CPU: data parallel over N single-threaded devices (0: one per core, "
                         "lowered to divide --batch; 1: one device threading over every core)")
    ap.add_argument("--init-from", default=None,
                    help="start a new run from this run/export folder's parameters (fine-tuning, DAgger)")
    args = ap.parse_args(argv)
    for flag, v, least in (("--steps", args.steps, 1), ("--batch", args.batch, 1), ("--warmup", args.warmup, 0),
                           ("--log-every", args.log_every, 1), ("--eval-every", args.eval_every, 1),
                           ("--eval-batches", args.eval_batches, 0), ("--ckpt-every", args.ckpt_every, 1),
                           ("--keep-every", args.keep_every, 0), ("--cpu-devices", args.cpu_devices, 0)):
        if v < least:
            ap.error(f"{flag} {v}: must be at least {least}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        ap.error(f"--lr {args.lr}: must be finite and > 0")
    start_cpu_devices(cpu_devices(args.batch, args.cpu_devices))
    if not 0.0 <= args.ema < 1.0:
        ap.error(f"--ema {args.ema}: the decay must be in [0, 1) (0: off)")
    if not 0.0 < args.distill_weight <= 1.0:
        ap.error(f"--distill-weight {args.distill_weight}: must be in (0, 1]")
    if args.distill_weight != TrainConfig.distill_weight and not args.distill:
        ap.error("--distill-weight applies only with --distill")
    if args.distill:
        from model.state_bc import is_state_bc
        if not is_state_bc(args.distill):
            ap.error(f"--distill {args.distill}: not a state-BC policy folder (langtable state-bc)")
    try:
        weights = parse_weights(args.weights)
        cfg = preset(args.config, **parse_overrides(args.set))
    except ValueError as e:
        ap.error(str(e))
    if cfg.cells and not weights.get("locate", 0.0) > 0:
        ap.error("cells writes the model's own locate answers into the action prompt at rollout: give the "
                 "locate task a weight (e.g. --weights action=0.8,locate=0.1,position=0.1)")
    if args.shift and (cfg.plan == "absolute" or cfg.arm_in_prompt):
        ap.error("--shift moves the frames but not the absolute grid cells that plan=absolute, "
                 "effector_in_prompt and cells put in the action example")
    tcfg = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup,
                       seed=args.seed, log_every=args.log_every, eval_every=args.eval_every,
                       eval_batches=args.eval_batches, ckpt_every=args.ckpt_every,
                       keep_every=args.keep_every, ema=args.ema, distill=args.distill,
                       distill_weight=args.distill_weight, shift=args.shift, weights=tuple(weights.items()))
    from data import store
    from data.loader import CotrainLoader, max_shift

    data = [d.strip() for d in args.data.split(",")]
    if not all(data):
        ap.error(f"--data {args.data!r}: an empty dataset path (give DIR or DIR,DIR,...)")
    seen = {}
    for d in data:  # before the run folder is made: a typo must not leave a half-made run
        try:
            m = store.load_manifest(d)
        except (FileNotFoundError, store.ManifestError) as e:
            ap.error(f"--data: {e}")
        # one folder twice would weigh its episodes double, unsaid (two folders with the same args
        # may hold other shards, or another policy's relabelling: those are allowed)
        if (where := Path(d).resolve()) in seen:
            ap.error(f"--data: {d} and {seen[where]} are the same dataset folder")
        seen[where] = d
        if tuple(m["args"]["obs_size"]) != tuple(cfg.image_size):
            h, w = m["args"]["obs_size"]
            ap.error(f"--data: {d}'s frames are {h} x {w} pixels, the model's image_size is "
                     f"{cfg.image_size[0]} x {cfg.image_size[1]}: give --set image_size={h},{w} or data of that size")
        if not 0 <= args.shift <= max_shift(m["args"]["obs_size"]):
            ap.error(f"--shift {args.shift}: must be from 0 to {max_shift(m['args']['obs_size'])} pixels for "
                     f"{d}'s {m['args']['obs_size']} frames")

    def make_loader(split: str, seed: int):
        return CotrainLoader(data, weights, batch_size=tcfg.batch, seed=seed, split=split,
                             chunk=cfg.chunk, effector_in_prompt=cfg.effector_in_prompt, history=cfg.history,
                             plan=cfg.plan, cells=cfg.cells, scenes=bool(args.distill) and split == "train",
                             shift=tcfg.shift if split == "train" else 0)

    tok = Tokenizer.build()
    print(f"model {args.config}: {param_count(init_params(cfg.replace(vocab_size=len(tok)))):,} "
          f"params, {train_mflop(cfg, 24, len(tok)):.1f} train MFLOP/example, "
          f"{len(jax.devices())} device(s)", file=sys.stderr)
    try:
        res = train(cfg, tcfg, args.out, make_loader, tok=tok, init_from=args.init_from, progress=not args.no_progress,
                    provenance={"data": data, "machine": machine(),
                                "command": ["langtable", "train", *(sys.argv[1:] if argv is None else argv)]})
    except NonFiniteLoss as e:
        print(f"langtable train: {e}", file=sys.stderr)
        return 1
    except (ValueError, store.CorruptShardError, ckpt_lib.CheckpointError) as e:
        # bad input met once the run starts (a corrupt shard, a dataset without validation
        # episodes, a resume with other settings): one line naming it, and where it was raised
        # in case it is a bug instead; the run folder keeps its last checkpoint and resumes
        # once the input is fixed
        where = traceback.extract_tb(e.__traceback__)[-1]
        print(f"langtable train: error: {e} ({type(e).__name__} at {Path(where.filename).name}:{where.lineno})",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        try:
            last = ckpt_lib.Checkpointer(args.out).latest_step() if (Path(args.out) / "ckpt").is_dir() else None
        except Exception:  # noqa: BLE001 (whatever orbax raises, the message below still helps)
            last = None
        kept = f"its last checkpoint is step {last}" if last else "no checkpoint was saved yet"
        print(f"\nlangtable train: interrupted; {kept} in {args.out}: rerun the same command to resume "
              "from it (an unfinished save is discarded)", file=sys.stderr)
        return 130
    if not res["trained"]:
        print(f"langtable train: {args.out} is already at step {res['step']} of --steps {tcfg.steps}: nothing "
              "to train (a larger --steps trains on); its last held-out figures follow", file=sys.stderr)
    print(json.dumps({"step": res["step"], "val": res["val"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
