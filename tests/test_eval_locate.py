"""eval.locate: every object of the eval scenes is asked about, scored by its role."""

from __future__ import annotations

import pytest

from data import prompts
from eval import locate, offline
from eval.rollout import env_seed, make_env, split_config
from langtable.env import positions
from langtable.objects import ALL_OBJECTS
from model.checkpoint import export
from model.tokenizer import Tokenizer
from model.vla import init_params, preset


def test_cell_error_parses_two_integers_or_misses():
    assert locate.cell_error("3 4", (3, 4)) == 0
    assert locate.cell_error("5 1 <eos>", (3, 4)) == 5
    assert locate.cell_error("-1 4", (3, 4)) == 4
    assert locate.cell_error("red moon", (3, 4)) is None
    assert locate.cell_error("7", (3, 4)) is None


class TruthDecoder:
    """Answers each object's true cell (a lookup built from the same scenes), or a word for one
    object, so the scoring, the roles and the misses can be checked."""

    def __init__(self, cells_by_prompt, garble):
        self.cells, self.garble = cells_by_prompt, garble

    def __call__(self, frames, texts, forced=None):
        assert frames.shape[0] == len(texts) == offline.BATCH and forced is None
        return ["moon" if self.garble in t else self.cells[t] for t in texts]


def _truth(family, blocks="block4"):
    """{locate prompt: true "r c"} of the first eval scene of `family`."""
    env = make_env(family, split_config("seen", blocks=blocks))
    env.reset(seed=env_seed(family, 0, 0))
    cells = {prompts.locate_prompt(ALL_OBJECTS[n].phrase): prompts.position_answer(xy)
             for n, xy in positions(env.unwrapped.get_state()).items()}
    env.close()
    return cells


def test_true_answers_score_zero_and_roles_are_counted():
    # block4 scenes: 4 objects; 1 named and 1 target in block2block, no target in a location family
    for fam, roles in (("block2block", (1, 1, 2)), ("block2absolutelocation", (1, 0, 3))):
        cells = _truth(fam)
        res = locate.locate_scores(TruthDecoder(cells, garble="no such object"), (fam,), episodes=1,
                                   blocks="block4")[fam]
        assert tuple(res.get(r, {"n": 0})["n"] for r in locate.ROLES) == roles
        for v in res.values():
            assert v["located"] == 1.0 and v["median_cells"] == 0 and v["unparsed"] == 0
        # a garbled answer is a miss, not a zero
        garble = next(iter(cells)).split("the ")[1].split("?")[0]
        missed = locate.locate_scores(TruthDecoder(cells, garble=garble), (fam,), episodes=1, blocks="block4")[fam]
        assert sum(v["unparsed"] for v in missed.values()) == 1
        assert sum(v["located"] * v["n"] for v in missed.values()) == pytest.approx(3)
    assert "| block2block | target | 1 | 100.0% | 0 | 0 |" in locate.markdown(
        locate.locate_scores(TruthDecoder(_truth("block2block"), "no such"), ("block2block",), 1, blocks="block4"))


def test_located_means_within_near_cells():
    """Answers NEAR_CELLS off count as located, NEAR_CELLS + 1 off do not; the median is theirs."""
    cells = _truth("block2absolutelocation")  # 4 objects: 1 named, 3 others
    far = {}
    for i, (t, rc) in enumerate(cells.items()):
        r, c = (int(v) for v in rc.split(" ")[:2])
        d = locate.NEAR_CELLS + (i % 2)  # 4, 5, 4, 5 cells off, along the row
        far[t] = f"{r + d if r + d < prompts.POS_GRID else r - d} {c}"
    res = locate.locate_scores(TruthDecoder(far, garble="no such object"), ("block2absolutelocation",), episodes=1,
                               blocks="block4")["block2absolutelocation"]
    n = sum(v["n"] for v in res.values())
    assert n == 4 and sum(v["located"] * v["n"] for v in res.values()) == pytest.approx(2)
    assert res["named"]["median_cells"] == locate.NEAR_CELLS  # the first object asked is the named one


def test_cli_on_a_tiny_checkpoint(tmp_path, capsys):
    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=len(tok))
    export(init_params(cfg), cfg, tok, tmp_path / "tiny")
    argv = [str(tmp_path / "tiny"), "--episodes", "1", "--tasks", "block2block", "--blocks", "block4", "--json"]
    assert locate.main(argv) == 0
    assert '"target"' in capsys.readouterr().out
    with pytest.raises(SystemExit):
        locate.main([str(tmp_path / "missing"), "--episodes", "1"])
