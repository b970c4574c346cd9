"""Offline action agreement of a checkpoint on held-out episodes, and the copycat test.

    langtable offline POLICY --data DIR [--episodes 40] [--tasks all] [--with-failed] [--out FILE.json]

For every step t of the first `--episodes` solved validation episodes (data.loader.is_val) of
the dataset (failed ones are skipped and counted, `skipped_failed`: on relabelled DAgger data
the figures are then those of the rollouts that succeeded; `--with-failed` scores them too, as
the loader trains on every relabelled step, success or not), the policy's constrained greedy answer to the action prompt is compared with the
oracle's labels, as L1 in bins per axis:

- `as_trained`: the input the policy sees in closed loop (frames (t-1, t), or (t, t) when its
  config has history off) against the label of step t: the usual held-out figure;
- `vs_previous_label`: the same answers against the label of step t-1 (t >= 1);
- `vs_previous_motion`: against the action executed at step t-1, the motion between the two
  frames (t >= 1): the previous label on oracle data, the policy's or a noisy action on
  relabelled (DAgger) or noisy data, whose stored `executed` differs from the labels;
- `without_history`: frames (t, t) against the label of step t;
- `repeat_previous_label`, `answer_zero`: what answering the previous label, or "0 0", scores.

For a checkpoint trained with a plan (model.vla.VLAConfig.plan), the decoder is also handed
each step's true plan (data.prompts.true_plan of the stored scene, a forced answer prefix):

- `true_plan`: the action written after the true plan, real frames;
- `true_plan_blank_frames`: the same with all-zero frames. Near `answer_zero` or worse, the
  action does not read the plan: it comes from the pixels alone.

A policy that sees the previous frame and scores better against the previous motion than
against the current label (both over steps t >= 1, where there is a motion to read) reads the
last action off the frames and repeats it: the copycat shortcut (`copycat`,
model.vla.VLAConfig.history). It looks good offline and drifts in closed loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from data import prompts, store
from data.loader import is_val
from langtable import codec
from langtable.tasks import Task, parse_families
from model.decode import PICKS

BATCH = 64  # one compiled decoder shape: episodes are cut into padded batches of this size


def _pad(xs: list[str], n: int) -> list[str]:
    return xs + [xs[-1]] * n


def decode_batched(decoder, frames: np.ndarray, texts: list[str], forced: list[str] | None = None) -> list[str]:
    """frames (n, 2, H, W, 3), n prompts (and forced answer prefixes) -> n answers, decoded in
    padded batches of BATCH."""
    out = []
    for a in range(0, len(texts), BATCH):
        f, t = frames[a:a + BATCH], texts[a:a + BATCH]
        pad = BATCH - len(t)  # the last batch repeats its last row: one compiled shape
        f = np.concatenate([f, np.repeat(f[-1:], pad, 0)]) if pad else f
        fo = None if forced is None else _pad(forced[a:a + BATCH], pad)
        out += decoder(f, _pad(t, pad), fo)[:len(t)]
    return out


def _answers(decoder, frames: np.ndarray, texts: list[str], cfg, forced: list[str] | None = None) -> np.ndarray:
    """frames (n, 2, H, W, 3), n prompts (and forced answer prefixes) -> bins (n, 2) of the
    first action of each answer."""
    out = decode_batched(decoder, frames, texts, forced)
    return np.stack([codec.parse(prompts.action_part(s, cfg.plan), cfg.chunk).reshape(-1, 2)[0] for s in out])


def agreement(policy, data: str | Path, episodes: int, families: tuple[str, ...],
              with_failed: bool = False) -> dict:
    """The figures of the module docstring, over `episodes` held-out episodes of `families`
    (solved ones only unless `with_failed`)."""
    cfg, dec = policy.cfg, policy.decoder
    man = store.load_manifest(data)
    err = {k: [] for k in ("as_trained", "vs_previous_label", "vs_previous_motion", "without_history",
                           "repeat_previous_label", "answer_zero",
                           *(("true_plan", "true_plan_blank_frames") if cfg.plan else ()))}
    used = skipped = 0
    for k in sorted(int(k) for k in man["shards"]):
        if used >= episodes:
            break
        sh = store.read_shard(data, k, man["shards"][str(k)], manifest=man)
        for e, meta in enumerate(sh.episodes_meta):
            if used >= episodes:
                break
            if not is_val(meta["index"]) or meta["family"] not in families:
                continue
            if not meta["success"] and not with_failed:
                skipped += 1
                continue
            ep = sh.episode(e)
            n = ep.length
            if n < 2:
                continue
            cur = ep.frames[:n]
            prev = np.concatenate([cur[:1], cur[:-1]])
            # a cells checkpoint is scored given the true cells (its rollouts write its own answers)
            texts = [prompts.action_prompt(ep.instruction, ep.effector[t].astype(np.float64)
                                           if cfg.arm_in_prompt else None,
                                           prompts.true_cells(ep.instruction, ep.names,
                                                              store.object_positions(ep.poses[t], ep.names),
                                                              ep.effector[t]) if cfg.cells else None)
                     for t in range(n)]
            seen = _answers(dec, np.stack([prev if cfg.history else cur, cur], 1), texts, cfg)
            lab = ep.action.astype(np.int64)
            err["as_trained"].append(np.abs(seen - lab))
            err["vs_previous_label"].append(np.abs(seen[1:] - lab[:-1]))
            moved = lab[:-1] if ep.executed is None else codec.to_bins(ep.executed[:-1]).astype(np.int64)
            err["vs_previous_motion"].append(np.abs(seen[1:] - moved))
            err["without_history"].append(np.abs((seen if not cfg.history else
                                                  _answers(dec, np.stack([cur, cur], 1), texts, cfg)) - lab))
            err["repeat_previous_label"].append(np.abs(lab[:-1] - lab[1:]))
            err["answer_zero"].append(np.abs(lab))
            if cfg.plan:
                plans = [prompts.true_plan(Task.from_dict(meta["task"]), store.object_positions(ep.poses[t], ep.names),
                                           ep.effector[t].astype(np.float64), cfg.plan) for t in range(n)]
                shown = np.stack([prev if cfg.history else cur, cur], 1)
                err["true_plan"].append(np.abs(_answers(dec, shown, texts, cfg, plans) - lab))
                err["true_plan_blank_frames"].append(
                    np.abs(_answers(dec, np.zeros_like(shown), texts, cfg, plans) - lab))
            used += 1
    if used == 0:
        which = "validation episodes" if with_failed else f"solved validation episodes ({skipped} failed ones skipped)"
        raise ValueError(f"{data}: no {which} of {list(families)} "
                         "(1 in 20 episode indices go to val: generate more episodes)")
    res = {k: float(np.concatenate(v).mean()) for k, v in err.items()}
    res.update(episodes=used, with_failed=with_failed, skipped_failed=skipped, steps=int(sum(len(v) for v in err["as_trained"])),
               history=cfg.history)
    current = np.concatenate([e[1:] for e in err["as_trained"]]).mean()  # as_trained over the steps t >= 1
    res["copycat"] = bool(cfg.history and res["vs_previous_motion"] < float(current))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable offline", description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="a run or export folder")
    p.add_argument("--data", required=True, help="dataset folder (langtable generate)")
    p.add_argument("--episodes", type=int, default=40, help="held-out episodes to score")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of families")
    p.add_argument("--pick", default="argmax", choices=PICKS, help="how each action integer is decoded")
    p.add_argument("--with-failed", action="store_true",
                   help="score failed episodes too (default: solved ones only; on relabelled DAgger data the "
                        "failed rollouts' steps are training labels as well)")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    if a.out is not None and Path(a.out).is_dir():
        p.error(f"--out {a.out} is a folder: give the JSON file to write (e.g. {Path(a.out) / 'offline.json'})")
    from model.policy import load_policy
    from model.state_bc import is_state_bc

    if is_state_bc(a.policy):
        p.error(f"{a.policy} is a state-BC policy, which reads the scene state, not a prompt: offline "
                "scores a VLA checkpoint's answers (langtable state-bc prints its own held-out figures)")
    try:
        fams = parse_families(a.tasks)
        res = agreement(load_policy(a.policy, pick=a.pick, escape=0.0), a.data, a.episodes, fams, a.with_failed)
    except (ValueError, OSError, RuntimeError) as e:  # bad tasks, checkpoint or shard
        p.error(str(e))
    res.update(policy=a.policy, data=a.data, tasks=list(fams), pick=a.pick)
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        store.atomic_write(Path(a.out), text.encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
