"""`langtable inspect DIR --out DIR2`: what a generated dataset holds, as numbers, plots and video.

Writes to DIR2: summary.json (counts per family, success, episode-length percentiles, size),
lengths.png (episode-length histogram per family), actions.png (the 21 x 21 histogram of stored
action bins and each axis' marginal), contact_sheet.png (first and last frame of a few episodes
with their instructions) and episodes.webm (a few episodes at 10 fps, VP8: browsers play it;
the oracle's episodes, or a relabelled dataset's policy-driven rollouts).
Reads the shards' small arrays only (frames just for the sheet and the video).

`langtable inspect A --compare B` instead checks that two datasets hold the same states (every
shard both have: the same episodes, frames, poses, arm and executed actions, byte for byte) and
measures how their labels differ: mean |a - b| in bins per axis, the share of steps whose two
labels agree exactly, and each one's reversal rate (consecutive labels of an episode pointing
more than 90 degrees apart). For one DAgger rollout set labelled two ways (`generate
--label-with`), it says what the second labeller changed and that nothing else changed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from data import store
from langtable import codec
from langtable.checks import out_dir
from langtable.render import webm_writer


def scan(root: Path, manifest: dict, keep: int = 0) -> dict:
    """Per-episode family, length, success and all action bins, from every listed shard; and
    under "kept", the first `keep` episodes that sample_shards picks, frames decoded (so the
    shards they come from are read once)."""
    fams, lens, solved, actions = [], [], [], []
    picked, kept = sample_shards(manifest, keep), []
    for k in sorted(int(k) for k in manifest["shards"]):
        # checked against its entry and the manifest before anything is summarised or written:
        # a bit flip, or another dataset's shard copied in, is an error, not a count
        shard = store.read_shard(root, k, manifest["shards"][str(k)], manifest)
        if k in picked:  # its first episode, or all when fewer shards than `keep` (0 stored: none)
            per = keep if len(picked) < keep else 1
            kept += [shard.episode(e) for e in range(min(len(shard.episodes_meta), per, keep - len(kept)))]
        actions.append(shard.arrays["action"])
        for m in shard.meta["episodes_meta"]:
            fams.append(m["family"])
            lens.append(m["length"])
            solved.append(m["success"])
    return {"family": np.array(fams), "length": np.array(lens, np.int64), "success": np.array(solved, bool),
            "action": np.concatenate(actions) if actions else np.zeros((0, 2), np.int8), "kept": kept}


def summary(manifest: dict, s: dict) -> dict:
    def pct(x: np.ndarray) -> dict:
        if x.size == 0:
            return {}
        q = np.percentile(x, [0, 10, 50, 90, 100])
        return {"min": int(q[0]), "p10": float(q[1]), "median": float(q[2]), "p90": float(q[3]),
                "max": int(q[4]), "mean": float(x.mean())}

    per = {}
    for f in sorted(set(s["family"].tolist())):
        m = s["family"] == f
        per[f] = {"episodes": int(m.sum()), "success_rate": float(s["success"][m].mean()),
                  "length": pct(s["length"][m])}
    c = store.summarize(manifest)
    return {"dir_counts": c, "episodes": int(s["length"].size), "per_family": per,
            "length": pct(s["length"]), "bytes_per_episode": c["bytes"] / max(c["episodes_stored"], 1),
            "bytes_per_frame": c["bytes"] / max(c["frames"], 1),
            "zero_actions": float(np.mean(np.all(s["action"] == 0, axis=1))) if s["action"].size else 0.0}


def plot_lengths(s: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    bins = np.arange(0, max(int(s["length"].max(initial=1)), 1) + 6, 5)
    fams = sorted(set(s["family"].tolist()))
    ax.hist([s["length"][s["family"] == f] for f in fams], bins=bins, stacked=True, label=fams)
    ax.set_xlabel("episode length (steps)")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=7)
    ax.set_title("episode lengths")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_actions(action: np.ndarray, path: Path) -> None:
    import matplotlib.pyplot as plt

    edges = np.arange(-codec.N - 0.5, codec.N + 1)
    h, _, _ = np.histogram2d(action[:, 0], action[:, 1], bins=[edges, edges])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=110)
    im = axes[0].imshow(np.log10(1 + h), origin="lower", extent=(edges[0], edges[-1], edges[0], edges[-1]))
    axes[0].set_xlabel("Y bin")
    axes[0].set_ylabel("X bin")
    axes[0].set_title("log10(1 + count) of (X, Y)")
    fig.colorbar(im, ax=axes[0])
    for ax, j, name in ((axes[1], 0, "X"), (axes[2], 1, "Y")):
        ax.bar(codec.VALUES, np.bincount(action[:, j].astype(np.int64) + codec.N, minlength=2 * codec.N + 1))
        ax.set_yscale("log")
        ax.set_xlabel(f"{name} bin ({codec.BIN * 1000:.0f} mm)")
        ax.set_title(f"{name} marginal, {len(action)} steps")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def sample_shards(manifest: dict, n: int) -> set[int]:
    """The shards whose episodes the contact sheet and video show: n spread evenly over those
    that store episodes (their first episodes), or all of them when there are fewer (and then
    every episode). Shards that store none (every episode failed, without --keep-failed) are
    passed over, so a sample is empty only when the dataset is."""
    if n <= 0:
        return set()
    ks = sorted(int(k) for k, e in manifest["shards"].items() if e.get("stored", 1) > 0)
    if len(ks) <= n:
        return set(ks)
    return {ks[i] for i in np.linspace(0, len(ks) - 1, n).round().astype(int)}


def contact_sheet(eps: list[store.Episode], path: Path) -> None:
    import matplotlib.pyplot as plt

    cols = 4
    rows = -(-len(eps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 3.6, rows * 1.75), dpi=110, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, ep in zip(axes.flat, eps, strict=False):
        gap = np.full((ep.frames.shape[1], 3, 3), 255, np.uint8)
        ax.imshow(np.concatenate([ep.frames[0], gap, ep.frames[-1]], axis=1))
        ax.set_title(f"#{ep.index} {ep.family} T={ep.length} {'ok' if ep.success else 'FAIL'}\n{ep.instruction}",
                     fontsize=6)
    fig.suptitle("first | last frame", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_video(eps: list[store.Episode], path: Path, scale: int = 4, fps: int = 10) -> None:
    """Episodes one after another, upscaled, instruction overlaid; VP8 WebM."""
    h, w = eps[0].frames.shape[1:3]
    size = (w * scale, h * scale + 24)
    vw = webm_writer(path, fps, size)
    for ep in eps:
        for t, f in enumerate(ep.frames):
            img = np.full((size[1], size[0], 3), 255, np.uint8)
            img[24:] = cv2.resize(f, (size[0], size[1] - 24), interpolation=cv2.INTER_NEAREST)
            text = f"{ep.instruction}  t={t}" + ("  done" if ep.success_flags[t] else "")
            cv2.putText(img, text, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    vw.release()


STATE_ARRAYS = ("frames_z", "frame_offsets", "ep_offsets", "poses", "effector", "effector_target", "executed")


def reversals(action: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive label pairs of episodes stored back to back: (reversed, same_episode), both
    bool (n - 1,) for action (n, 2) bins and lengths (E,) steps per episode summing to n. A
    reversal is a negative dot product (more than 90 degrees apart; a "0 0" label reverses
    nothing); the pairs across an episode boundary are not same_episode."""
    a = np.asarray(action, np.int64)
    same_ep = np.ones(max(len(a) - 1, 0), bool)
    ends = np.cumsum(lengths)[:-1]  # the pair (last step of one episode, first of the next)
    same_ep[ends[(ends > 0) & (ends < len(a))] - 1] = False  # empty episodes end nowhere
    return (a[:-1] * a[1:]).sum(1) < 0, same_ep


def reversal_rate(action: np.ndarray, ep_offsets: np.ndarray) -> tuple[int, int]:
    """(reversals, pairs) of consecutive labels within each episode of one shard (its frame
    offsets ep_offsets (E + 1,): episode e has ep_offsets[e+1] - ep_offsets[e] - 1 steps)."""
    rev, same_ep = reversals(action, np.diff(ep_offsets) - 1)
    return int(rev[same_ep].sum()), int(same_ep.sum())


def compare_labels(a_root: str | Path, b_root: str | Path) -> dict:
    """Two datasets' shared shards: ValueError naming the first state that differs; else label
    agreement and reversal rates (see the module docstring), and the shards only one holds
    ("only_a", "only_b": compared nowhere)."""
    ma, mb = store.load_manifest(a_root), store.load_manifest(b_root)
    ka, kb = set(map(int, ma["shards"])), set(map(int, mb["shards"]))
    shared = sorted(ka & kb)
    if not shared:
        raise ValueError(f"{a_root} and {b_root} have no shard in common")
    diff, exact, steps = np.zeros(2), 0, 0
    rev = {"a": [0, 0], "b": [0, 0]}
    for k in shared:
        sa = store.read_shard(a_root, k, ma["shards"][str(k)], manifest=ma)
        sb = store.read_shard(b_root, k, mb["shards"][str(k)], manifest=mb)
        if [m["index"] for m in sa.episodes_meta] != [m["index"] for m in sb.episodes_meta]:
            raise ValueError(f"shard {k}: the two datasets hold different episodes")
        for name in STATE_ARRAYS:
            x, y = sa.arrays.get(name), sb.arrays.get(name)
            if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y, equal_nan=x.dtype.kind == "f")):
                raise ValueError(f"shard {k}: {name!r} differs, so the states are not the same")
        la, lb = sa.arrays["action"].astype(np.int64), sb.arrays["action"].astype(np.int64)
        diff += np.abs(la - lb).sum(0)
        exact += int((la == lb).all(1).sum())
        steps += la.shape[0]
        for key, lab in (("a", la), ("b", lb)):
            r, n = reversal_rate(lab, sa.arrays["ep_offsets"])
            rev[key][0] += r
            rev[key][1] += n
    return {"shards": len(shared), "only_a": len(ka - kb), "only_b": len(kb - ka), "steps": steps,
            "l1_bins_per_axis": (diff / max(steps, 1)).tolist(), "l1_bins": float(diff.sum() / max(2 * steps, 1)),
            "exact": exact / max(steps, 1),
            "reversals": {k: r / max(n, 1) for k, (r, n) in rev.items()}}


def inspect(root: str | Path, out: str | Path, n_sheet: int = 12, n_video: int = 4) -> dict:
    """The summary dict (also DIR2/summary.json), with "written": the file names made in out."""
    import matplotlib

    matplotlib.use("Agg")
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = store.load_manifest(root)
    s = scan(root, manifest, keep=max(n_sheet, n_video))
    if s["length"].size == 0:
        raise ValueError(f"{root} stores no episodes yet")
    result = summary(manifest, s)
    (out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    plot_lengths(s, out / "lengths.png")
    plot_actions(s["action"], out / "actions.png")
    eps = s["kept"]
    written = ["summary.json", "lengths.png", "actions.png"]
    if n_sheet:  # 0 of either: that one is not made
        contact_sheet(eps[:n_sheet], out / "contact_sheet.png")
        written.append("contact_sheet.png")
    if n_video:
        write_video(eps[:n_video], out / "episodes.webm")
        written.append("episodes.webm")
    return {**result, "written": written}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable inspect", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", help="dataset directory (made by langtable generate)")
    p.add_argument("--out", default=None, type=out_dir, help="where the plots go (default DIR/inspect)")
    p.add_argument("--sheet", type=int, default=12, help="episodes on the contact sheet")
    p.add_argument("--video", type=int, default=4, help="episodes in the video")
    p.add_argument("--compare", default=None, metavar="DIR_B",
                   help="check that DIR_B holds DIR's states and compare their labels (no plots)")
    a = p.parse_args(argv)
    if a.sheet < 0 or a.video < 0:
        p.error(f"--sheet and --video count episodes: >= 0 (0 makes none), got {a.sheet} and {a.video}")
    if a.compare:
        try:
            r = compare_labels(a.dir, a.compare)
        except (ValueError, FileNotFoundError, store.ManifestError, store.CorruptShardError) as e:
            print(f"langtable inspect: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps({"a": a.dir, "b": a.compare, **r}, indent=1))
        print(f"same states in {r['shards']} shards ({r['steps']} steps); labels differ by {r['l1_bins']:.2f} "
              f"bins per axis, agree exactly on {r['exact']:.1%}; reversals {r['reversals']['a']:.1%} (a) "
              f"vs {r['reversals']['b']:.1%} (b)")
        if r["only_a"] or r["only_b"]:
            print(f"warning: not compared: {r['only_a']} shards only in {a.dir}, {r['only_b']} only in "
                  f"{a.compare} (unfinished generation?)", file=sys.stderr)
        return 0
    try:
        out = a.out or out_dir(str(Path(a.dir) / "inspect"))
    except argparse.ArgumentTypeError as e:
        print(f"langtable inspect: error: {e}", file=sys.stderr)
        return 2
    try:
        r = inspect(a.dir, out, a.sheet, a.video)
    except (ValueError, FileNotFoundError, store.ManifestError, store.CorruptShardError) as e:
        print(f"langtable inspect: error: {e}", file=sys.stderr)
        return 2
    c = r["dir_counts"]
    print(f"{a.dir}: {c['episodes_stored']} episodes ({c['shards_done']}/{c['shards_total']} shards), "
          f"{c['frames']} frames, {c['bytes'] / 1e6:.1f} MB = {r['bytes_per_episode'] / 1e3:.1f} kB/episode, "
          f"{r['bytes_per_frame'] / 1e3:.2f} kB/frame")
    print(f"{'family':<30} {'episodes':>8} {'success':>8} {'median T':>8} {'p90 T':>6}")
    for f, v in r["per_family"].items():
        print(f"{f:<30} {v['episodes']:>8} {v['success_rate']:>8.1%} {v['length']['median']:>8.0f} "
              f"{v['length']['p90']:>6.0f}")
    print(f"wrote {out}/{' '.join(r['written'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
