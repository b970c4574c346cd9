import json

import pytest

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


def test_a_step_evaluated_with_another_escape_is_evaluated_again(tmp_path):
    import argparse

    from eval.curve import _matches
    from eval.run import families_from

    results = tmp_path / "results.json"
    r = {"episodes_per_family": 10, "seeds": 1, "first_seed": 0, "split": "seen",
         "families": families_from("all"), "policy": {"escape": 0.0}}
    results.write_text(json.dumps(r))
    args = argparse.Namespace(episodes=10, seeds=1, split="seen", tasks="all", escape=0.0, blocks="block8")
    assert _matches(results, args)
    assert not _matches(results, argparse.Namespace(**{**vars(args), "escape": 1.0}))
    assert not _matches(results, argparse.Namespace(**{**vars(args), "blocks": "block4"}))
    r["policy"] = {}  # a results.json from before escape was recorded: greedy
    results.write_text(json.dumps(r))
    assert _matches(results, args)


def test_a_stopped_step_resumes_and_a_curve_with_other_blocks_is_evaluated_again(tmp_path, capsys, monkeypatch):
    """A step whose evaluation stopped (run.json, no results.json) is resumed, not remade;
    Ctrl-C in a step's evaluation ends the curve with eval's status and a resume message; a
    curve with another --blocks is not served the cached step's results."""
    from model_fakes import FakeLoader

    from eval import curve
    from eval import run as eval_run
    from model.train import TrainConfig, train
    from model.vla import preset

    run = tmp_path / "run"
    train(preset("tiny"), TrainConfig(steps=4, batch=8, warmup=1, log_every=2, eval_batches=0, ckpt_every=4),
          run, lambda split, seed: FakeLoader(8, seed), progress=False)
    argv = [str(run), "--episodes", "1", "--tasks", "block2block", "--num-envs", "1"]
    assert curve.main([*argv, "--blocks", "block4"]) == 0
    results = run / "curve" / "step_4" / "eval" / "results.json"
    first = json.loads(results.read_text())
    assert first["env"]["blocks"] == "block4"
    results.unlink()  # as if stopped after its episodes were logged
    capsys.readouterr()
    assert curve.main([*argv, "--blocks", "block4"]) == 0
    assert "resume: 1 finished episodes kept, 0 to run" in capsys.readouterr().out
    assert json.loads(results.read_text())["episodes"] == first["episodes"]
    real = eval_run.main
    monkeypatch.setattr(eval_run, "main", lambda a: 130)  # Ctrl-C inside the step's evaluation
    assert curve.main([*argv, "--blocks", "block8"]) == 130
    assert "rerun the same command to resume the curve" in capsys.readouterr().err
    monkeypatch.setattr(eval_run, "main", real)
    rows = [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]  # a slow machine's rates:
    (run / "metrics.jsonl").write_text("".join(json.dumps({**r, "examples_per_s": 1.0} if r["split"] == "train" else r)
                                               + "\n" for r in rows))  # minutes worth reading at 2 decimals
    assert curve.main([*argv, "--blocks", "block8"]) == 0
    done = json.loads(results.read_text())
    assert done["env"]["blocks"] == "block8"
    # curve.json: the step, its training minutes (from metrics.jsonl) and its evaluation's figures
    (point,) = json.loads((run / "curve" / "curve.json").read_text())
    assert point["step"] == 4 and point["minutes"] == round(training_minutes(run)[4], 2) == round(4 * 8 / 60, 2)
    assert point["mean"] == done["overall"]["mean"] and point["families"] == {
        "block2block": done["summary"]["block2block"]["mean"]}
    # a flag langtable eval would refuse is refused before a finished step's folder is removed
    for flag, bad, message in (("--episodes", "0", "--episodes must be >= 1"), ("--seeds", "0", "--seeds must be >= 1"),
                               ("--num-envs", "0", "--num-envs must be >= 1"),
                               ("--blocks", "block1", "puts one block on the table")):  # eval's own checks
        with pytest.raises(SystemExit):
            curve.main([str(run), "--tasks", "block2block", "--episodes", "1", "--num-envs", "1", flag, bad])
        assert message in capsys.readouterr().err
        assert json.loads(results.read_text()) == done


def test_curve_names_a_missing_folder_and_an_export(tmp_path, capsys):
    from eval import curve
    from model.policy import DEFAULT_CHECKPOINT

    for where, message in ((tmp_path / "nope", "no such run folder"), (DEFAULT_CHECKPOINT, "is a policy export")):
        with pytest.raises(SystemExit):
            curve.main([str(where)])
        assert message in capsys.readouterr().err
