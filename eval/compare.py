"""`langtable compare A B`: is policy B better than policy A on the same scenes? A paired test.

Two `langtable eval` runs with the same split and settings roll out the same scenes (the
episode seeds are a hash of family, seed repeat and episode index), so their episodes pair up
one to one. Pairing removes the scenes' own difficulty from the comparison: only the
*discordant* episodes, solved by one policy and not the other, carry evidence. The
two-proportion z that treats the runs as independent samples ignores that and is conservative
when the two policies find the same scenes hard.

Reported per family and overall:
- the paired episodes, each policy's successes and the difference B - A in points;
- a 95% bootstrap interval of that difference: scenes resampled with replacement within each
  family (so the overall figure stays the mean of the family rates, as `langtable eval`
  reports it), 10,000 resamples from a fixed seed, so the same inputs print the same interval;
- the discordant counts (A only, B only) and the exact two-sided McNemar p-value (a binomial
  test of B-only among the discordant episodes at one half).

Episodes pair by (family, seed repeat, episode index) and must show the same starting scene
(`scene_sha`); runs whose env settings differ (split, blocks, max steps, image size) are
refused, since their scenes, their rules or what the policies see differ. Episodes that only
one eval holds are left out, and the command says how many. The mean row weighs families
equally, as `langtable eval` does, while its McNemar p pools the episodes; the two agree when
every family has as many paired episodes, as two complete evals of the same families do, and
the command warns when they do not.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

from eval.plot import default_labels, load_results

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value: P(a binomial(a_only + b_only, 1/2) count is at least as
    far from its centre as the smaller of the two); 1.0 with no discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n)
    return float(min(Fraction(1), 2 * tail))


def _episodes(res: dict, seeds: set[int] | None, name: str) -> dict[tuple[str, int, int], dict]:
    out = {}
    for e in res["episodes"]:
        key = (e["family"], int(e["seed"]), int(e["episode"]))
        if seeds is not None and key[1] not in seeds:
            continue
        if key in out:
            raise ValueError(f"eval {name} holds episode {key} twice")
        if not e.get("scene_sha"):
            raise ValueError(f"eval {name}: episode {key} has no scene_sha, so its scene cannot be checked")
        out[key] = e
    return out


def _env(res: dict) -> dict:
    # `task` names the families run, which may differ: the families compared are those in both.
    return {k: v for k, v in res["env"].items() if k != "task"}


def pair_episodes(res_a: dict, res_b: dict,
                  seeds: set[int] | None = None) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """({family: (n, 2) bool array of (A succeeded, B succeeded)}, {"a": k, "b": m}): the pairs
    over the episodes both results hold (families in A's order, rows sorted by seed and
    episode), and how many episodes of each result found no partner. ValueError if the runs'
    env settings differ, if a paired episode starts from another scene, or if none pair."""
    for name, res in (("A", res_a), ("B", res_b)):
        if not isinstance(res.get("env"), dict) or not isinstance(res.get("episodes"), list):
            raise ValueError(f"eval {name} is not a complete `langtable eval` result (no env or episodes)")
    env_a, env_b = _env(res_a), _env(res_b)
    if env_a != env_b:
        diff = sorted(k for k in env_a.keys() | env_b.keys() if env_a.get(k) != env_b.get(k))
        raise ValueError("the two evals ran different env settings, so their scenes or rules differ: "
                         + ", ".join(f"{k} {env_a.get(k)!r} vs {env_b.get(k)!r}" for k in diff))
    eps_a, eps_b = _episodes(res_a, seeds, "A"), _episodes(res_b, seeds, "B")
    common = sorted(eps_a.keys() & eps_b.keys(), key=lambda k: (k[1], k[2]))
    if not common:
        raise ValueError("the two evals share no episode (family, seed, episode)"
                         + (f" among seeds {sorted(seeds)}" if seeds is not None else ""))
    for key in common:
        sha_a, sha_b = eps_a[key]["scene_sha"], eps_b[key]["scene_sha"]
        if sha_a != sha_b:
            raise ValueError(f"episode {key} starts from different scenes in the two evals "
                             f"(scene_sha {sha_a} vs {sha_b}): they are not the same benchmark")
    families = list(dict.fromkeys(k[0] for k in eps_a if k in eps_b))
    pairs = {f: np.array([[bool(eps_a[k]["success"]), bool(eps_b[k]["success"])] for k in common if k[0] == f])
             for f in families}
    return pairs, {"a": len(eps_a) - len(common), "b": len(eps_b) - len(common)}


def _row(pairs: np.ndarray) -> dict:
    a_only = int((pairs[:, 0] & ~pairs[:, 1]).sum())
    b_only = int((pairs[:, 1] & ~pairs[:, 0]).sum())
    n = len(pairs)
    return {"episodes": n, "a_successes": int(pairs[:, 0].sum()), "b_successes": int(pairs[:, 1].sum()),
            "a_rate": float(pairs[:, 0].mean()), "b_rate": float(pairs[:, 1].mean()),
            "diff": float((b_only - a_only) / n), "a_only": a_only, "b_only": b_only,
            "p_mcnemar": mcnemar_exact(a_only, b_only)}


def compare(res_a: dict, res_b: dict, seeds: set[int] | None = None) -> dict:
    """Paired comparison of two `langtable eval` results (see the module docstring):
    {"families": {family: row}, "overall": row}. A row holds episodes, a_/b_successes,
    a_/b_rate, diff (B - A as a fraction), ci95 (bootstrap, fractions), a_only, b_only and
    p_mcnemar. The overall rates and diff are means over families, weighing them equally."""
    pairs, unpaired = pair_episodes(res_a, res_b, seeds)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    fams, boot = {}, []
    for f, p in pairs.items():
        d = p[:, 1].astype(np.float64) - p[:, 0]
        # resample the per-scene differences: (resamples, n) indices into this family's pairs
        draws = d[rng.integers(0, len(d), size=(BOOTSTRAP_RESAMPLES, len(d)))].mean(axis=1)
        boot.append(draws)
        row = _row(p)
        row["ci95"] = [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))]
        fams[f] = row
    overall = _row(np.concatenate(list(pairs.values())))
    for key in ("a_rate", "b_rate", "diff"):
        overall[key] = float(np.mean([fams[f][key] for f in fams]))
    mean_draws = np.mean(boot, axis=0)
    overall["ci95"] = [float(np.quantile(mean_draws, 0.025)), float(np.quantile(mean_draws, 0.975))]
    equal = len({len(p) for p in pairs.values()}) == 1
    return {"families": fams, "overall": overall, "unpaired": unpaired, "equal_families": equal}


def markdown_table(result: dict, label_a: str, label_b: str) -> str:
    """One row per family and the mean: paired episodes, both rates, B - A with its interval,
    the discordant counts and the McNemar p-value."""
    rows = [f"| family | paired episodes | A: {label_a} | B: {label_b} | B - A, points (95% bootstrap) "
            "| A only / B only | McNemar p |",
            "|---|---|---|---|---|---|---|"]
    items = list(result["families"].items()) + [("**mean**", result["overall"])]
    for name, r in items:
        lo, hi = r["ci95"]
        rows.append(f"| {name} | {r['episodes']} | {100 * r['a_rate']:.1f} ({r['a_successes']}) "
                    f"| {100 * r['b_rate']:.1f} ({r['b_successes']}) | {100 * r['diff']:+.1f} "
                    f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['a_only']} / {r['b_only']} "
                    f"| {r['p_mcnemar']:.3g} |")
    return "\n".join(rows)


def _parse_seeds(text: str) -> set[int]:
    """'6-8' or '0,2,4' (or both, comma-separated) -> a set of seed repeats."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()) or (sep and int(hi) < int(lo)):
            raise ValueError(f"--seeds {text!r}: expected numbers or rising ranges such as '6-8' or '0,2'")
        out.update(range(int(lo), int(hi) + 1) if sep else {int(lo)})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="eval output directory (or results.json) of policy A, the reference")
    p.add_argument("b", help="eval output directory (or results.json) of policy B")
    p.add_argument("--seeds", default=None, help="only these seed repeats, e.g. '6-8' (held-out seeds) or '0,1,2'")
    p.add_argument("--labels", default=None, help="two comma-separated names for A and B")
    p.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = p.parse_args(argv)
    if args.json is not None and args.json.is_dir():  # before the work, not after the table
        p.error(f"--json {args.json} is a folder: give the JSON file to write")
    try:
        seeds = _parse_seeds(args.seeds) if args.seeds else None
        res_a, res_b = load_results(args.a), load_results(args.b)
        result = compare(res_a, res_b, seeds)
    except ValueError as e:
        p.error(str(e))
    labels = [s.strip() for s in args.labels.split(",")] if args.labels else default_labels(
        [res_a, res_b], [str(args.a), str(args.b)])
    if len(labels) != 2:
        p.error(f"--labels gives {len(labels)} names; expected two (A,B)")
    print(markdown_table(result, *labels))
    o = result["overall"]
    print(f"\n{o['a_only'] + o['b_only']} of {o['episodes']} paired episodes are discordant; "
          f"B - A = {100 * o['diff']:+.1f} points, McNemar p = {o['p_mcnemar']:.3g}")
    if any(result["unpaired"].values()):
        print(f"left out, held by one eval only: {result['unpaired']['a']} episodes of A, "
              f"{result['unpaired']['b']} of B")
    if not result["equal_families"]:
        print("warning: the families have unequal paired episodes, so the mean row's difference "
              "(families weigh equally) and its McNemar p (episodes pooled) may disagree")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "labels": labels,
                                         "seeds": sorted(seeds) if seeds else None, **result}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
