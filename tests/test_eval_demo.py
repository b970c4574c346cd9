"""`langtable demo --episodes 1` end to end: table, browser-playable videos and a GIF."""

from __future__ import annotations

import json

from eval import demo
from eval.video import read_video


def test_demo_one_episode_per_family(tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo.main(["--out", str(out), "--episodes", "1", "--max-steps", "40", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "| **mean** |" in text and "GIF:" in text
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 5 and res["seeds"] == 1
    assert res["command"].startswith("langtable eval --policy")
    mp4s = [out / v for v in res["videos"] if v.endswith(".mp4") and "grid" not in v]
    assert len(mp4s) == 5
    assert len(read_video(out / "videos" / "grid.mp4")) == max(e["steps"] for e in res["episodes"]) + 10
    assert 0 < (out / "videos" / "grid.gif").stat().st_size < 2_000_000
    # rerunning in place replaces the previous demo instead of refusing the directory
    assert demo.main(["--out", str(out), "--episodes", "1", "--max-steps", "5", "--no-progress"]) == 0
    assert json.loads((out / "results.json").read_text())["env"]["max_steps"] == 5
