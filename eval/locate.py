"""Does the policy know where each object is? The `locate` co-training task, asked about every
object of the evaluation scenes, scored by the object's role in the task.

    python -m eval.locate POLICY [--episodes 30] [--tasks all] [--split seen] [--blocks block8]

For each of the first `--episodes` scenes of each family (the scenes `langtable eval` meets:
eval.rollout.env_seed, seed repeat 0, at reset), the policy's greedy answer to "Q: where is the
{object}? A:" about every object on the board is compared with the object's true cell
(data.prompts.position_cell: a 50 x 50 grid of 9 x 12 mm cells) as the L1 distance in cells.
An answer that does not parse as two integers counts as a miss. Roles:

    named   the block the instruction moves
    target  the block that sets the goal (block2block, block2blockrelativelocation)
    other   every other object

Why: the failure table says the policy pushes the named block the wrong way, most often when the
goal is another block. If it locates that block here, the failure is in acting on where it is,
not in seeing it.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from data import prompts
from eval.offline import decode_batched
from eval.rollout import SPLITS, env_seed, make_env, split_config
from langtable.objects import ALL_OBJECTS
from langtable.render import DEFAULT_SIZE
from langtable.tasks import parse_families, positions

ROLES = ("named", "target", "other")
NEAR_CELLS = 4  # "located": within 4 cells (about 4 cm) in L1


def cell_error(answer: str, truth: tuple[int, int]) -> int | None:
    """L1 distance in cells between an answer "r c" and the true (row, col); None when the
    answer does not start with two integers."""
    rc = prompts.parse_cell(answer)
    return None if rc is None else abs(rc[0] - truth[0]) + abs(rc[1] - truth[1])


def locate_scores(decoder, families: tuple[str, ...], episodes: int, split: str = "seen",
                  blocks: str = "block8", obs_size: tuple[int, int] = DEFAULT_SIZE) -> dict[str, dict[str, dict]]:
    """{family: {role: {"n", "median_cells", "located" (fraction within NEAR_CELLS),
    "unparsed"}}} over `episodes` reset scenes per family, rendered at obs_size (H, W) pixels
    (the policy's image size); decoder(frames, texts, forced) -> answers, as
    model.decode.Decoder."""
    cfg = split_config(split, blocks=blocks, obs_size=tuple(obs_size))
    out = {}
    for fam in families:
        env = make_env(fam, cfg)
        frames, texts, truth, role = [], [], [], []
        try:
            for ep in range(episodes):
                obs, _ = env.reset(seed=env_seed(fam, 0, ep))
                u = env.unwrapped
                task = u.task
                for name, xy in positions(u.get_state()).items():
                    role.append("named" if name == task.block else "target" if name == task.target else "other")
                    frames.append(np.stack([obs["rgb"], obs["rgb"]]))  # at reset both frames are now
                    texts.append(prompts.locate_prompt(ALL_OBJECTS[name].phrase))
                    truth.append(prompts.position_cell(xy))
        finally:
            env.close()
        answers = decode_batched(decoder, np.asarray(frames), texts)
        out[fam] = {}
        for r in ROLES:
            errs = [cell_error(a, t) for a, t, rr in zip(answers, truth, role, strict=True) if rr == r]
            if not errs:
                continue
            ok = np.array([e for e in errs if e is not None])
            out[fam][r] = {"n": len(errs), "unparsed": len(errs) - ok.size,
                           "median_cells": float(np.median(ok)) if ok.size else None,
                           "located": float(np.sum(ok <= NEAR_CELLS) / len(errs))}
    return out


def markdown(scores: dict[str, dict[str, dict]]) -> str:
    """The scores as a table: family | role | objects | located | median error | unparsed."""
    rows = [f"| family | role | objects | located (within {NEAR_CELLS} cells) | median error, cells | unparsed |",
            "|---|---|---|---|---|---|"]
    for fam, by_role in scores.items():
        for r, v in by_role.items():
            med = "n/a" if v["median_cells"] is None else f"{v['median_cells']:.0f}"
            rows.append(f"| {fam} | {r} | {v['n']} | {100 * v['located']:.1f}% | {med} | {v['unparsed']} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.locate", description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="a run or export folder")
    p.add_argument("--episodes", type=int, default=30, help="scenes per family")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of families")
    p.add_argument("--split", default="seen", choices=tuple(SPLITS))
    p.add_argument("--blocks", default="block8")
    p.add_argument("--json", action="store_true", help="print the scores as JSON")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    from model.policy import load_policy

    try:
        fams = parse_families(a.tasks)
        policy = load_policy(a.policy, escape=0.0)  # its decoder is used directly
        scores = locate_scores(policy.decoder, fams, a.episodes, a.split, a.blocks, policy.cfg.image_size)
    except (ValueError, OSError, RuntimeError) as e:  # bad tasks, blocks or checkpoint
        p.error(str(e))
    print(json.dumps(scores, indent=1) if a.json else markdown(scores))
    return 0


if __name__ == "__main__":
    sys.exit(main())
