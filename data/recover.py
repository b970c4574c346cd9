"""`python -m data.recover DIR`: can the oracle finish from the states a dataset's episodes visit?

A check of relabelled (DAgger) data: if the oracle cannot finish the task from the states a
policy drove the scene into, its labels there teach a detour that leads nowhere. For a sample
of failed episodes it replays each to a uniformly drawn step (its initial state, then the
executed actions: bit-identical, see langtable/env.py), runs the noise-free oracle from there
for at most `--steps` steps and records whether the task is solved. Successful episodes are
checked from step 0, a sanity row: it should match the oracle's own success rate.

Prints a JSON object: per kind ("failed", "succeeded") the episodes checked, the oracle's
success fraction from there, per family; and, over all episodes (from the shards' small
arrays), the fraction of frames that belong to failed episodes and how often consecutive
labels reverse (cosine < 0), per kind: labels that flip back and forth along a trajectory are
hard to fit from one frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from data import store
from data.generate import GenConfig, object_poses
from data.inspect import reversals, scan
from langtable import codec
from langtable.oracle import Oracle


def executed_actions(ep: store.Episode) -> np.ndarray:
    """(length, 2) metres: what was stepped (the labels, when nothing else was stored)."""
    return ep.executed if ep.executed is not None else codec.from_bins(ep.action.astype(np.int64))


def oracle_finishes(env, ep: store.Episode, t: int, steps: int) -> bool:
    """Replay `ep` to step t on `env`, then run the noise-free oracle for up to `steps` steps.

    `env` must allow t + steps steps (its max_steps). Raises ValueError when the replay does not
    reach the stored poses of step t (data made by other env code or config)."""
    env.reset(options={"state": ep.initial_state})
    for a in executed_actions(ep)[:t]:
        env.step(a)
    reached = object_poses(env.unwrapped.get_state(), list(ep.names))
    if not np.array_equal(reached, ep.poses[t], equal_nan=True):
        raise ValueError(f"episode {ep.index}: replaying {t} steps does not reach the stored poses; "
                         "the data was made by other env code or config")
    oracle = Oracle()
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(codec.from_bins(oracle.act(env.unwrapped.get_state())))
        if info["success"]:
            return True
        if terminated or truncated:
            return False
    return False


def label_reversals(lengths: np.ndarray, success: np.ndarray, action: np.ndarray) -> dict[str, float | None]:
    """Per kind, the fraction of consecutive label pairs (within an episode) whose cosine is < 0.

    lengths (E,) steps per episode, success (E,) bool, action (sum(lengths), 2) bins in episode
    order (data.inspect.scan's arrays). A zero label counts as no reversal."""
    if int(np.sum(lengths)) != len(action) or len(lengths) != len(success):
        raise ValueError(f"label_reversals: {len(lengths)} lengths summing to {int(np.sum(lengths))}, "
                         f"{len(success)} success flags and {len(action)} actions do not match")
    reversed_, same_ep = reversals(action, lengths)
    ok = np.repeat(success, lengths)[:-1]
    out: dict[str, float | None] = {}
    for kind, mask in (("failed", ~ok), ("succeeded", ok)):
        m = same_ep & mask
        out[kind] = float(reversed_[m].mean()) if m.any() else None
    return out


def recovery(root: str | Path, episodes: int = 150, steps: int = 200, seed: int = 0) -> dict:
    """Check up to `episodes` failed and `episodes` successful episodes (shards in a seeded order)."""
    import gymnasium as gym

    import langtable

    root = Path(root)
    manifest = store.load_manifest(root)
    cfg = GenConfig.from_args(manifest["args"])
    rng = np.random.default_rng(seed)
    found: dict[str, list[tuple[str, bool]]] = {"failed": [], "succeeded": []}
    envs: dict[str, object] = {}
    for k in rng.permutation(sorted(int(k) for k in manifest["shards"])):
        shard = store.read_shard(root, int(k))
        for e, meta in enumerate(shard.episodes_meta):
            kind = "succeeded" if meta["success"] else "failed"
            if len(found[kind]) >= episodes:
                continue  # decode only the episodes that are checked
            ep = shard.episode(e)
            if ep.family not in envs:  # no step limit of its own: the replay plus `steps` oracle steps
                envs[ep.family] = gym.make(langtable.ENV_ID, **{**cfg.env_kwargs(ep.family),
                                                                "max_steps": cfg.max_steps + steps})
            t = int(rng.integers(ep.length)) if kind == "failed" else 0
            found[kind].append((ep.family, oracle_finishes(envs[ep.family], ep, t, steps)))
        if all(len(v) >= episodes for v in found.values()):
            break
    for env in envs.values():
        env.close()
    s = scan(root, manifest)
    out: dict = {"dataset": str(root), "frames_in_failed_episodes":
                 float((s["length"][~s["success"]] + 1).sum() / max((s["length"] + 1).sum(), 1)),
                 "label_reversals": label_reversals(s["length"], s["success"], s["action"])}
    for kind, rows in found.items():
        fams = sorted({f for f, _ in rows})
        out[kind] = {"episodes": len(rows),
                     "oracle_success": float(np.mean([ok for _, ok in rows])) if rows else None,
                     "per_family": {f: float(np.mean([ok for g, ok in rows if g == f])) for f in fams}}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data.recover", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", help="dataset directory (made by langtable generate)")
    p.add_argument("--episodes", type=int, default=150, help="failed (and successful) episodes to check")
    p.add_argument("--steps", type=int, default=200, help="oracle steps allowed from the replayed state")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    try:
        if a.episodes < 1 or a.steps < 1:
            raise ValueError("--episodes and --steps must be positive")
        print(json.dumps(recovery(a.dir, a.episodes, a.steps, a.seed), indent=1))
    except (ValueError, FileNotFoundError, store.ManifestError, store.CorruptShardError) as e:
        print(f"python -m data.recover: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
