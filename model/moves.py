"""How far runs fine-tuned from one init moved, and how much their moves share.

    python -m model.moves INIT RUN RUN [RUN ...]

Prints the L2 norm of INIT's parameters, of each run's move (its parameters minus INIT's,
all leaves as one vector) and the cosine between each pair of moves. Why: if any two moves
have cosine rho, the mean of n runs (a soup) keeps the shared part, of squared size rho, and
shrinks the rest to (1 - rho) / n, so once n is near (1 - rho) / rho more runs change little
(docs/research_log.md, "The soup's ceiling").
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from model import checkpoint as ckpt_lib


def flat(params) -> np.ndarray:
    """A parameter tree -> one float64 vector of all its leaves (tree order)."""
    return np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(params)])


def moves(init, runs: list, names: list[str] | None = None) -> dict:
    """init: a parameter tree; runs: trees of the same structure (names: theirs, for errors)
    -> {"init_norm": float, "norms": [per run], "cosines": n x n list}, all of the moves run - init."""
    base = flat(init)
    d = np.stack([flat(r) - base for r in runs])
    norms = np.linalg.norm(d, axis=1)
    if not norms.all():
        i = int(np.argmin(norms))
        raise ValueError(f"{names[i] if names else f'run {i}'} has not moved from the init: no direction to compare")
    cos = (d @ d.T) / np.outer(norms, norms)
    return {"init_norm": float(np.linalg.norm(base)), "norms": norms.tolist(), "cosines": cos.tolist()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.moves", description=__doc__.splitlines()[0],
                                 usage="python -m model.moves [-h] INIT RUN RUN [RUN ...]")
    ap.add_argument("init", help="the runs' common init (run or export folder)")
    ap.add_argument("runs", nargs="+", help="two or more runs or exports fine-tuned from it (latest step)")
    args = ap.parse_args(argv)
    if len(args.runs) < 2:
        ap.error("give two or more runs to compare")
    try:
        loaded = ckpt_lib.load_alike([args.init, *args.runs], "model.moves")
        res = moves(loaded[0][0], [p for p, _, _ in loaded[1:]], args.runs)
    except (ckpt_lib.CheckpointError, ValueError) as e:
        print(e, file=sys.stderr)
        return 1
    print(f"init norm {res['init_norm']:.3f}")
    for path, n in zip(args.runs, res["norms"], strict=True):
        print(f"move of {path}: {n:.3f}")
    off = [c for i, row in enumerate(res["cosines"]) for j, c in enumerate(row) if i < j]
    print(f"pairwise cosines of the moves: min {min(off):.2f}, median {float(np.median(off)):.2f}, max {max(off):.2f}")
    print(json.dumps({"runs": args.runs, **res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
