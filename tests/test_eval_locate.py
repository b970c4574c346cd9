"""eval.locate: every object of the eval scenes is asked about, scored by its role."""

from __future__ import annotations

import pytest

from eval import locate, offline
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
    """Answers the true cell of the asked object (read from the scene it was built for), or a
    word for one object, so roles, counts and misses can be checked."""

    def __init__(self, cells_by_prompt, garble):
        self.cells, self.garble = cells_by_prompt, garble

    def __call__(self, frames, texts, forced=None):
        assert frames.shape[0] == len(texts) == offline.BATCH and forced is None
        return ["moon" if self.garble in t else self.cells.get(t, "0 0") for t in texts]


def test_roles_counts_and_misses():
    # block4 scenes: 4 objects, 1 named, 1 target in block2block, none in a location family
    fams = ("block2block", "block2absolutelocation")
    res = locate.locate_scores(TruthDecoder({}, garble="red moon"), fams, episodes=3, blocks="block4")
    b2b, absl = res["block2block"], res["block2absolutelocation"]
    assert (b2b["named"]["n"], b2b["target"]["n"], b2b["other"]["n"]) == (3, 3, 6)
    assert "target" not in absl and absl["named"]["n"] + absl["other"]["n"] == 12
    unparsed = sum(v["unparsed"] for r in res.values() for v in r.values())
    assert 0 < unparsed <= 6  # the red moon, in the scenes where it lies on the board
    for r in res.values():
        for v in r.values():
            assert 0.0 <= v["located"] <= 1 - v["unparsed"] / v["n"] + 1e-9
    assert "| block2block | target | 3 |" in locate.markdown(res)


def test_cli_on_a_tiny_checkpoint(tmp_path, capsys):
    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=len(tok))
    export(init_params(cfg), cfg, tok, tmp_path / "tiny")
    argv = [str(tmp_path / "tiny"), "--episodes", "1", "--tasks", "block2block", "--blocks", "block4", "--json"]
    assert locate.main(argv) == 0
    assert '"target"' in capsys.readouterr().out
    with pytest.raises(SystemExit):
        locate.main([str(tmp_path / "missing"), "--episodes", "1"])
