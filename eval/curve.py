"""Learning curve: closed-loop success against training minutes, for every checkpoint of a run.

    python -m eval.curve runs/train/NAME --episodes 10 [--seeds 1] [--split seen]

Checkpoints are the run's Orbax steps in RUN/ckpt/<step> and any copies kept in
RUN/snapshots/<step> (train keeps the last 3, and with --keep-every N every N-th step). Each
one is exported (float16, as it would ship) to RUN/curve/step_<N>/policy and evaluated with
`langtable eval` (same scenes for every step, decoded with --escape: 0, greedy, by default; the
shipped policy's exports decode with 1.0) into RUN/curve/step_<N>/eval. Training minutes come from the run's metrics.jsonl
(steps x batch / logged examples per second). Writes RUN/curve/curve.json and curve.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path


def checkpoint_steps(run: Path) -> dict[int, Path]:
    """{step: Orbax step folder} over RUN/ckpt and RUN/snapshots (completed steps only)."""
    found = {}
    for sub in ("snapshots", "ckpt"):
        for d in sorted((run / sub).glob("*")):
            if d.name.isdigit() and (d / "_CHECKPOINT_METADATA").exists():
                found[int(d.name)] = d
    return dict(sorted(found.items()))


def training_minutes(run: Path) -> dict[int, float]:
    """{logged step: cumulative training minutes} from metrics.jsonl's train rows."""
    from model.train import train_rates

    batch = json.loads((run / "config.json").read_text())["train"]["batch"]
    rates = train_rates(run / "metrics.jsonl")
    minutes, total, prev = {0: 0.0}, 0.0, 0
    for step in sorted(rates):
        total += (step - prev) * batch / rates[step] / 60
        minutes[step], prev = total, step
    return minutes


def _minutes_at(minutes: dict[int, float], step: int) -> float:
    return minutes[max(s for s in minutes if s <= step)]


def _matches(results: Path, args: argparse.Namespace) -> bool:
    """Whether an earlier evaluation of a step used the same protocol."""
    from eval.run import families_from

    if not results.exists():
        return False
    r = json.loads(results.read_text())
    return ((r["episodes_per_family"], r["seeds"], r.get("first_seed", 0), r["split"], r["families"],
             r["policy"].get("escape", 0.0), r.get("env", {}).get("blocks", "block8"))
            == (args.episodes, args.seeds, 0, args.split, families_from(args.tasks), args.escape, args.blocks))


def eval_argv(args: argparse.Namespace, policy: Path | str, out: Path | str) -> list[str]:
    """The `langtable eval` arguments that score one step's export `policy` into `out`."""
    return ["--policy", str(policy), "--tasks", args.tasks, "--blocks", args.blocks,
            "--episodes", str(args.episodes), "--seeds", str(args.seeds), "--split", args.split,
            "--out", str(out), "--num-envs", str(args.num_envs), "--escape", str(args.escape),
            "--no-progress"]


def evaluate_step(run: Path, step: int, folder: Path, dest: Path, args: argparse.Namespace) -> int:
    """Export a step to dest/policy and evaluate it into dest/eval; an evaluation that was
    stopped (its run.json written, no results.json) is resumed, unless `langtable eval` refuses
    the resume (other settings), and then made afresh. -> eval's exit status."""
    from eval import run as eval_run

    argv = eval_argv(args, dest / "policy", dest / "eval")
    # the export's manifest.json is written last: with it, the policy folder is complete
    if (dest / "eval" / "run.json").exists() and (dest / "policy" / "manifest.json").exists():
        try:
            return eval_run.main([*argv, "--resume"])
        except SystemExit as e:  # a usage error: the stopped evaluation's settings differ (named above)
            if e.code != 2:
                raise
            print(f"python -m eval.curve: evaluating step {step} afresh", file=sys.stderr)
    shutil.rmtree(dest, ignore_errors=True)
    export_step(run, step, folder, dest / "policy")
    return eval_run.main(argv)


def export_step(run: Path, step: int, folder: Path, out: Path) -> Path:
    """Export one Orbax step (from ckpt/ or snapshots/) as a float16 policy folder."""
    from model import checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in ("config.json", "tokenizer.json"):
            shutil.copy(run / name, tmp / name)
        shutil.copytree(folder, tmp / "ckpt" / str(step))
        params, cfg, tok = checkpoint.load(tmp, step)
    return checkpoint.export(params, cfg, tok, out, dtype="float16", extra={"step": step})


def plot(points: list[dict], path: Path, title: str, devices: str | None = None) -> None:
    """devices: what trained (config.json's "devices", written by langtable train); runs made
    before it was recorded get no hardware on the axis rather than a guess."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    xs = [p["minutes"] for p in points]
    for fam in points[0]["families"]:
        ax.plot(xs, [100 * p["families"][fam] for p in points], marker=".", lw=1, alpha=0.6, label=fam)
    ax.plot(xs, [100 * p["mean"] for p in points], marker="o", lw=2.5, color="black", label="mean")
    ax.set_xlabel(f"training minutes ({devices})" if devices else "training minutes")
    ax.set_ylabel("closed-loop success %")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from eval.rollout import SPLITS

    ap = argparse.ArgumentParser(prog="python -m eval.curve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="training run folder (langtable train --out)")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per family per seed")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--split", default="seen", choices=tuple(SPLITS))
    ap.add_argument("--blocks", default="block8")
    ap.add_argument("--tasks", default="all", help="'all' or a comma list of families")
    ap.add_argument("--num-envs", type=int, default=25)
    ap.add_argument("--escape", type=float, default=0.0, metavar="T",
                    help="loop-escape temperature of every step's decoding (0: greedy; the shipped "
                         "policy's exports use 1.0, so a curve of a run meant to ship that way wants 1.0)")
    args = ap.parse_args(argv)
    from eval import run as eval_run

    if not args.run.is_dir():
        ap.error(f"{args.run}: no such run folder")
    from model.checkpoint import is_export

    if is_export(args.run):
        ap.error(f"{args.run} is a policy export (one set of weights, no steps): give the run folder "
                 "it was exported from (langtable train --out)")
    try:  # eval's own checks, before any step's folder is removed for re-evaluation (the run
        # folder stands in for the steps' exports, which are made later: only its existence is read)
        eval_run.validate(eval_run.build_parser().parse_args(eval_argv(args, args.run, args.run / "curve")))
    except ValueError as e:
        ap.error(str(e))

    steps = checkpoint_steps(args.run)
    if not steps:
        ap.error(f"{args.run}: no completed checkpoints in ckpt/ or snapshots/")
    minutes = training_minutes(args.run)
    points = []
    for step, folder in steps.items():
        dest = args.run / "curve" / f"step_{step}"
        results = dest / "eval" / "results.json"
        if not _matches(results, args):  # finished steps are kept: rerunning resumes the curve
            if results.exists():  # evaluated with other settings: made again
                shutil.rmtree(dest)
            rc = evaluate_step(args.run, step, folder, dest, args)
            if rc:
                print(f"python -m eval.curve: step {step}'s evaluation stopped (exit {rc}); rerun the same "
                      "command to resume the curve from there", file=sys.stderr)
                return rc
        r = json.loads(results.read_text())
        points.append({"step": step, "minutes": round(_minutes_at(minutes, step), 2),
                       "mean": r["overall"]["mean"], "std": r["overall"]["std"],
                       "families": {f: r["summary"][f]["mean"] for f in r["families"]}})
        print(f"step {step}: {points[-1]['minutes']:.1f} min, success {100 * points[-1]['mean']:.1f}%")
    out = args.run / "curve"
    (out / "curve.json").write_text(json.dumps(points, indent=1))
    decoding = f", escape {args.escape:g}" if args.escape else ""
    plot(points, out / "curve.png", f"{args.run.name}: {args.split}, {args.episodes} episodes x "
         f"{args.seeds} seeds per family per checkpoint{decoding}",
         json.loads((args.run / "config.json").read_text()).get("devices"))
    print(f"wrote {out / 'curve.json'} and {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
