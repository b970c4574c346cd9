"""`langtable demo`: roll out the shipped policy on a few episodes of each family.

    langtable demo --out runs/demo [--episodes N] [--policy PATH]

Prints the success table and writes a browser-playable video per family (H.264 MP4), a grid
video of all of them and a GIF, with no dataset and no training. The policy is the checkpoint
shipped in the repo (`DEFAULT_CHECKPOINT`); while none is shipped it falls back to the scripted
oracle and says so.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from eval import run
from eval.policies import decoding_kwargs
from langtable.checks import out_path
from langtable.env import MAX_STEPS
from model.policy import DEFAULT_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]
# files a previous demo in the same directory left; removed so the demo can be rerun in place
_OUTPUTS = ("episodes.jsonl", "run.json", "results.json", "table.md", "success.png")
MARK = "demo.txt"  # written by the demo into its --out: the one kind of eval folder it may clear


def shipped_policy() -> str | None:
    """The shipped checkpoint path (model.policy.DEFAULT_CHECKPOINT) when it exists, else None."""
    return str(DEFAULT_CHECKPOINT) if DEFAULT_CHECKPOINT.exists() else None


# the flags, in order, of the eval every demo before demo.txt ran (then --no-progress, or not)
_DEMO_FLAGS = ("--policy", "--tasks", "--episodes", "--seeds", "--split", "--max-steps", "--out", "--video",
               "--num-envs")


def _older_demo(out: Path) -> bool:
    """Whether `out` holds a demo's finished evaluation from before the demo marked its folders:
    results.json's command is exactly the eval a demo ran (its flags in its order; all families,
    one seed, one video each, into this folder), which a hand-typed eval does not spell so."""
    try:
        argv = shlex.split(json.loads((out / "results.json").read_text())["command"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    rest = argv[2:-1] if argv[-1:] == ["--no-progress"] else argv[2:]
    if argv[:2] != ["langtable", "eval"] or tuple(rest[0::2]) != _DEMO_FLAGS or len(rest) != 2 * len(_DEMO_FLAGS):
        return False
    value = dict(zip(rest[0::2], rest[1::2], strict=True))
    return (value["--tasks"], value["--seeds"], value["--video"], Path(value["--out"])) == (
        "all", "1", str(len(run.families_from("all"))), out)


def _clear(out: Path) -> None:
    """Remove a previous demo's outputs from out; ValueError when out holds a `langtable eval`'s
    results that no demo wrote (rerun in place is the demo's, never another evaluation's)."""
    if not (out / MARK).exists() and not _older_demo(out) and any((out / name).exists() for name in _OUTPUTS):
        raise ValueError(f"--out {str(out)!r} holds a langtable eval's results that the demo did not write: "
                         "name another folder (the demo replaces only its own outputs)")
    for name in _OUTPUTS:
        (out / name).unlink(missing_ok=True)
    videos = out / "videos"
    if videos.is_dir():  # only the names `langtable eval` gives its videos
        for p in [*videos.glob("*_s*_e*.mp4"), videos / "grid.mp4", videos / "grid.gif"]:
            p.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=out_path, default="runs/demo", help="output directory")  # a str: argparse checks it
    p.add_argument("--episodes", type=int, default=5, help="episodes per task family (default %(default)s: 25 in all, a small sample; the benchmark is langtable eval)")
    p.add_argument("--policy", default=None, help="checkpoint path, 'oracle' or 'random' (default: the shipped checkpoint)")
    p.add_argument("--split", default="seen", help=f"one of {tuple(run.SPLITS)}")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="steps before an episode is cut off (default %(default)s)")
    p.add_argument("--num-envs", type=int, default=10, help="envs stepped as one policy batch (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    note = ""
    policy = args.policy
    if policy is None:
        policy = shipped_policy()
        if policy is None:
            policy = "oracle"
            note = (f"note: no shipped checkpoint at {DEFAULT_CHECKPOINT.relative_to(REPO)} yet, "
                    "so this demo runs the scripted oracle (the ceiling), not a learned policy")
    if note:
        print(note)
    print(f"langtable demo: policy {policy}, {args.episodes} episode(s) per family, split {args.split}")
    families = run.families_from("all")
    ev_argv = [
        "--policy", policy, "--tasks", "all", "--episodes", str(args.episodes), "--seeds", "1",
        "--split", args.split, "--max-steps", str(args.max_steps), "--out", str(args.out),
        "--video", str(len(families)), "--num-envs", str(args.num_envs),
    ] + (["--no-progress"] if args.no_progress else [])
    ev = run.build_parser().parse_args(ev_argv)
    try:
        run.validate(ev)
        if policy not in run.SPECS:  # its config.json read now: a bad checkpoint clears nothing
            decoding_kwargs(policy, None)
        _clear(args.out)
    except ValueError as e:
        p.error(str(e))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / MARK).write_text("written by langtable demo, which may replace this folder's evaluation\n")
    t0 = time.perf_counter()
    try:
        res = run.evaluate(ev, argv=ev_argv, log=print)  # results name the equivalent eval command
    except run.UsageError as e:
        p.error(str(e))
    videos = [v for v in res["videos"] if v.endswith(".mp4")]
    gif = [v for v in res["videos"] if v.endswith(".gif")]
    print(f"\nvideos (H.264, play in a browser): {', '.join(str(args.out / v) for v in videos)}")
    if gif:
        print(f"GIF: {args.out / gif[0]}")
    if note:
        print(note)
    print(f"demo took {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
