import json

from eval.curve import checkpoint_steps, training_minutes


def test_training_minutes_and_checkpoint_steps(tmp_path):
    run = tmp_path / "run"
    (run / "ckpt" / "200").mkdir(parents=True)
    (run / "ckpt" / "200" / "_CHECKPOINT_METADATA").write_text("{}")
    (run / "snapshots" / "100").mkdir(parents=True)
    (run / "snapshots" / "100" / "_CHECKPOINT_METADATA").write_text("{}")
    (run / "ckpt" / "300.orbax-checkpoint-tmp").mkdir()  # unfinished: ignored
    (run / "config.json").write_text(json.dumps({"train": {"batch": 60}}))
    rows = [{"step": 100, "split": "train", "task": t, "examples_per_s": 100.0} for t in ("action", "position")]
    rows += [{"step": 200, "split": "train", "task": "action", "examples_per_s": 50.0},
             {"step": 200, "split": "val", "task": "action", "loss": 1.0}]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    assert list(checkpoint_steps(run)) == [100, 200]
    minutes = training_minutes(run)
    assert minutes[100] == 1.0  # 100 steps x 60 examples / 100 per s = 60 s
    assert minutes[200] == 3.0  # + 100 x 60 / 50 = 120 s
