"""Success statistics of an evaluation: per family and overall, with error bars.

Two kinds of error bar, both reported:
- mean +- std over seed repeats (the paper's "90 +- 10"): each seed repeat is `episodes`
  episodes per family on scenes of their own; std uses ddof=1 (sample std), 0 for one seed.
- a Wilson 95% interval of the pooled rate (all seeds together), as the LeRobot harness reports.
The overall figure per seed is the mean of the family rates (families weigh equally).
Rates are fractions in [0, 1]; tables print percentages.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

Z95 = 1.959963984540054  # two-sided 95% normal quantile

# the fields of an episode record (eval.rollout) that the statistics and the paired test read,
# and their types: a hand-edited or foreign record is refused rather than counted
_RECORD_TYPES = {"family": str, "seed": int, "episode": int, "success": bool, "steps": int}


def check_episode(rec, where: str) -> dict:
    """An episode record (dict), or ValueError naming `where` and the bad field."""
    if not isinstance(rec, dict):
        raise ValueError(f"{where}: an episode record must be a JSON object, got {type(rec).__name__}")
    for key, kind in _RECORD_TYPES.items():
        v = rec.get(key)
        # bool is an int in Python: a seed of true, or a success of 1, is not a record's
        if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
            raise ValueError(f"{where}: episode field {key!r} must be {kind.__name__}, got {v!r}")
    if rec["steps"] < 0 or rec["seed"] < 0 or rec["episode"] < 0:
        raise ValueError(f"{where}: negative seed, episode or steps in {({k: rec[k] for k in _RECORD_TYPES})}")
    return rec


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a binomial rate; (0, 1) for n = 0."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def one_seed(v: dict) -> bool:
    """A summary entry from a single seed repeat: its std is undefined (stored as 0)."""
    return len(v.get("per_seed", {})) == 1


def mean_spread(v: dict) -> str:
    """A summary entry as "mean ± std" in %, or "mean (1 seed)" where the std is undefined."""
    return f"{_pct(v['mean'])} " + ("(1 seed)" if one_seed(v) else f"± {_pct(v['std'])}")


def _mean_std(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs, dtype=np.float64)
    if a.size == 0:
        return (float("nan"), float("nan"))
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def _fallen_per_episode(eps: list[dict]) -> float:
    """Objects knocked off the board per episode (a closed-loop policy that keeps pushing one
    way shows up here long before its success rate says why)."""
    return float(np.mean([len(e.get("fallen", [])) for e in eps])) if eps else float("nan")


def family_summary(eps: list[dict], seeds: Iterable[int]) -> dict:
    """Statistics of one family's episode records (dicts with success, steps, seed)."""
    seeds = sorted(set(seeds))
    per_seed = []
    for s in seeds:
        mine = [e for e in eps if e["seed"] == s]
        per_seed.append(sum(bool(e["success"]) for e in mine) / len(mine) if mine else float("nan"))
    succ = sum(bool(e["success"]) for e in eps)
    n = len(eps)
    mean, std = _mean_std([r for r in per_seed if not math.isnan(r)])
    steps = np.asarray([e["steps"] for e in eps], dtype=np.float64)
    ok_steps = np.asarray([e["steps"] for e in eps if e["success"]], dtype=np.float64)
    lo, hi = wilson(succ, n)
    return {
        "successes": succ, "episodes": n, "rate": succ / n if n else float("nan"),
        "mean": mean, "std": std, "per_seed": dict(zip([str(s) for s in seeds], per_seed, strict=True)),
        "wilson95": [lo, hi],
        "mean_steps": float(steps.mean()) if n else float("nan"),
        "median_steps": float(np.median(steps)) if n else float("nan"),
        "median_steps_success": float(np.median(ok_steps)) if ok_steps.size else None,
        "fallen_per_episode": _fallen_per_episode(eps),
    }


def summarize(episodes: list[dict], families: Iterable[str], seeds: Iterable[int]) -> dict:
    """{"families": {family: family_summary}, "overall": {...}} of episode records."""
    families, seeds = list(families), sorted(set(seeds))
    fams = {f: family_summary([e for e in episodes if e["family"] == f], seeds) for f in families}
    per_seed = [float(np.mean([fams[f]["per_seed"][str(s)] for f in families])) for s in seeds]
    mean, std = _mean_std([r for r in per_seed if not math.isnan(r)])
    succ = sum(v["successes"] for v in fams.values())
    n = sum(v["episodes"] for v in fams.values())
    steps = np.asarray([e["steps"] for e in episodes if e["family"] in fams], dtype=np.float64)
    lo, hi = wilson(succ, n)
    overall = {
        "successes": succ, "episodes": n, "rate": succ / n if n else float("nan"),
        "mean": mean, "std": std, "per_seed": dict(zip([str(s) for s in seeds], per_seed, strict=True)),
        "wilson95": [lo, hi],
        "mean_steps": float(steps.mean()) if n else float("nan"),
        "median_steps": float(np.median(steps)) if n else float("nan"),
        "fallen_per_episode": _fallen_per_episode([e for e in episodes if e["family"] in fams]),
    }
    return {"families": fams, "overall": overall}


def _pct(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{100 * x:.1f}"


def markdown_table(summary: dict, title: str = "") -> str:
    """family | success % (mean +- std over seeds) | Wilson 95% | episodes | median steps |
    objects fallen per episode."""
    rows = [
        "| family | success % (mean ± std over seeds) | pooled, Wilson 95% | episodes | median steps "
        "| fallen / episode |",
        "|---|---|---|---|---|---|",
    ]
    items = list(summary["families"].items()) + [("**mean**", summary["overall"])]
    for name, v in items:
        lo, hi = v["wilson95"]
        rows.append(
            f"| {name} | {mean_spread(v)} | {_pct(v['rate'])} [{_pct(lo)}, {_pct(hi)}] "
            f"| {v['episodes']} | {v['median_steps']:.0f} | {v.get('fallen_per_episode', float('nan')):.2f} |"
        )
    return (f"{title}\n\n" if title else "") + "\n".join(rows)
