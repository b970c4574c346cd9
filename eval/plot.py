"""`langtable plot DIR1 DIR2 ...`: success per family, one bar group per family, one bar per result.

Each DIR holds a results.json from `langtable eval`. Bars are the mean over seed repeats,
error bars the std over them. Also prints one markdown table with a column per result.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from eval.metrics import check_episode, mean_spread, one_seed, summarize
from eval.rollout import SPLITS


def load_results(path: str | Path) -> dict:
    """results.json of an eval directory (or the file itself); ValueError if it is not one."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    if not p.exists():
        raise ValueError(f"no eval results at {str(path)!r} (expected DIR/results.json from `langtable eval`)")
    try:
        res = json.loads(p.read_text())
    except ValueError as e:
        raise ValueError(f"{p} is not valid JSON: {e}") from e
    if not isinstance(res, dict) or not str(res.get("schema", "")).startswith("langtable.eval/"):
        raise ValueError(f"{p} is not a `langtable eval` results file")
    for key, kind in (("policy", dict), ("families", list), ("episodes", list), ("env", dict),
                      ("summary", dict), ("overall", dict), ("split", str)):
        if not isinstance(res.get(key), kind):
            raise ValueError(f"{p}: field {key!r} is missing or not a {kind.__name__} (an edited or partial results file)")
    for i, e in enumerate(res["episodes"]):
        check_episode(e, f"{p}: episodes[{i}]")
    # the bars are drawn from the episodes, not from the stored figures: a summary that
    # disagrees with the episodes it summarises is an edited file, not a result
    seeds = sorted({e["seed"] for e in res["episodes"]})
    fresh = summarize(res["episodes"], res["families"], seeds)
    stored = {**res["summary"], "overall": res["overall"]}
    for name, v in {**fresh["families"], "overall": fresh["overall"]}.items():
        s = stored.get(name)
        counts = (s.get("successes"), s.get("episodes")) if isinstance(s, dict) else None
        if counts != (v["successes"], v["episodes"]):
            raise ValueError(f"{p}: the stored summary of {name!r} ({counts}) does not match its episodes "
                             f"({v['successes']} successes of {v['episodes']}): an edited results file")
    return {**res, "summary": fresh["families"], "overall": fresh["overall"]}


def env_mismatch(results: list[dict]) -> list[str]:
    """The env settings, other than the family and those a split sets, on which results
    differ ("max_steps 200 vs 100", ...): bars side by side should be the same benchmark."""
    def env(res):
        own = set(SPLITS.get(res["split"], {})) | {"task"}
        return {k: v for k, v in res["env"].items() if k not in own}

    first, out = env(results[0]), []
    for res in results[1:]:
        other = env(res)
        out += [f"{k} {first.get(k)!r} vs {other.get(k)!r}" for k in sorted(first.keys() | other.keys())
                if first.get(k) != other.get(k)]
    return list(dict.fromkeys(out))


def default_label(res: dict) -> str:
    return f"{Path(str(res['policy']['spec'])).name} ({res['split']})"


def default_labels(results: list[dict], dirs: list[str]) -> list[str]:
    """default_label of each result; where two would read the same (one policy decoded two ways,
    say), each of those also names its eval folder (or results.json's folder)."""
    base = [default_label(r) for r in results]
    parts = [(Path(d).parent if Path(d).suffix == ".json" else Path(d)).resolve().parts for d in dirs]
    out = []
    for i, b in enumerate(base):
        same = [j for j, c in enumerate(base) if c == b and parts[j] != parts[i]]
        k = 1  # the fewest trailing folder names that tell this eval from the others labelled alike
        while same and k < len(parts[i]) and any(parts[j][-k:] == parts[i][-k:] for j in same):
            k += 1
        out.append(f"{b}, {'/'.join(parts[i][-k:])}" if same else b)
    return out


def plot_success(results: list[dict], path: str | Path, labels: list[str] | None = None,
                 title: str = "Language-Table success per family") -> Path:
    """Grouped bar chart PNG: x = families (+ mean), one bar per result, error bar = std."""
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt
    import numpy as np

    labels = labels or [default_label(r) for r in results]
    families = list(dict.fromkeys(f for r in results for f in r["families"]))
    groups = families + ["mean"]
    width = 0.8 / len(results)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(groups)), 3.8), dpi=120)
    x = np.arange(len(groups))
    for k, (res, label) in enumerate(zip(results, labels, strict=True)):
        stats = [res["summary"].get(f) for f in families] + [res["overall"]]
        mean = [100 * s["mean"] if s else math.nan for s in stats]
        # one seed repeat: no spread to draw (its stored std is 0, not a measured zero)
        std = [100 * s["std"] if s and not one_seed(s) else math.nan for s in stats]
        ax.bar(x - 0.4 + width * (k + 0.5), mean, width, yerr=std, capsize=2, label=label)
    ax.set_xticks(x, [g.replace("block2", "b2").replace("relativelocation", "relloc")
                      .replace("absolutelocation", "absloc") for g in groups], fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success % (mean ± std over seeds)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def comparison_table(results: list[dict], labels: list[str]) -> str:
    """family | label1 | label2 ... with success % mean ± std over seeds."""
    families = list(dict.fromkeys(f for r in results for f in r["families"]))
    head = "| family | " + " | ".join(labels) + " |"
    rows = [head, "|---" * (len(labels) + 1) + "|"]

    def cell(s):
        return "n/a" if s is None else mean_spread(s)

    for f in families:
        rows.append(f"| {f} | " + " | ".join(cell(r["summary"].get(f)) for r in results) + " |")
    rows.append("| **mean** | " + " | ".join(cell(r["overall"]) for r in results) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable plot", description=__doc__)
    p.add_argument("dirs", nargs="+", help="eval output directories (or results.json files)")
    p.add_argument("--out", type=Path, default=Path("success.png"),
                   help="PNG to write (default: success.png in the current directory)")
    p.add_argument("--labels", default=None, help="comma-separated bar labels, one per DIR")
    p.add_argument("--title", default="Language-Table success per family")
    p.add_argument("--mixed-env", action="store_true",
                   help="plot results whose env settings (block mode, max_steps, image size) differ; "
                        "refused by default (the split's own settings may always differ)")
    args = p.parse_args(argv)
    if args.out.suffix.lower() != ".png" or args.out.is_dir():
        p.error(f"--out {args.out}: give the .png file to write")
    if args.out.parent.exists() and not args.out.parent.is_dir():
        p.error(f"--out {args.out}: {args.out.parent} is a file, not a folder")
    try:
        results = [load_results(d) for d in args.dirs]
    except ValueError as e:
        p.error(str(e))
    mismatch = env_mismatch(results)
    if mismatch and not args.mixed_env:
        p.error("the results ran different env settings, so their bars are not the same benchmark: "
                + ", ".join(mismatch) + " (--mixed-env plots them anyway)")
    labels = [s.strip() for s in args.labels.split(",")] if args.labels else default_labels(results, args.dirs)
    if len(labels) != len(results):
        p.error(f"--labels gives {len(labels)} labels for {len(results)} results")
    plot_success(results, args.out, labels, args.title)
    print(comparison_table(results, labels))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
