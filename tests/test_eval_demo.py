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
    # rerunning in place replaces the previous demo instead of refusing the directory, and so does
    # a demo folder made before demos marked theirs (recognised by the eval command it ran)
    (out / demo.MARK).unlink()
    assert demo.main(["--out", str(out), "--episodes", "1", "--max-steps", "5", "--no-progress"]) == 0
    assert json.loads((out / "results.json").read_text())["env"]["max_steps"] == 5


def test_demo_never_clears_another_evaluation_or_clears_before_its_policy_loads(tmp_path, capsys):
    import pytest

    ev = tmp_path / "myeval"  # a langtable eval's folder, named as the demo's --out by mistake
    (ev / "videos").mkdir(parents=True)
    for name in ("episodes.jsonl", "results.json", "videos/block2block_s0_e3.mp4"):
        (ev / name).write_text("mine")
    with pytest.raises(SystemExit) as e:
        demo.main(["--out", str(ev), "--episodes", "1", "--no-progress"])
    assert e.value.code == 2 and "that the demo did not write" in capsys.readouterr().err
    empty = tmp_path / "emptyckpt"
    empty.mkdir()
    (ev / demo.MARK).write_text("")  # even the demo's own folder is kept when the policy is bad
    with pytest.raises(SystemExit) as e:
        demo.main(["--out", str(ev), "--policy", str(empty), "--episodes", "1", "--no-progress"])
    assert e.value.code == 2 and "config.json" in capsys.readouterr().err
    assert all((ev / n).read_text() == "mine" for n in ("episodes.jsonl", "results.json", "videos/block2block_s0_e3.mp4"))
    # a hand-typed eval with the demo's seeds, videos and folder is still not a demo's
    (ev / demo.MARK).unlink()
    (ev / "results.json").write_text(json.dumps({"command": f"langtable eval --policy runs/train/big --episodes 100 "
                                                            f"--seeds 1 --video 5 --split unseen_objects --out {ev}"}))
    assert not demo._older_demo(ev)
    with pytest.raises(SystemExit):
        demo.main(["--out", str(ev), "--episodes", "1", "--no-progress"])
    assert "that the demo did not write" in capsys.readouterr().err and (ev / "episodes.jsonl").exists()
