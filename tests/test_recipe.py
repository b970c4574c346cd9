"""model.recipe: the model card's commands, resumption, failures, the probe's step count."""

import ast
import dataclasses
import json
import os
import re
from pathlib import Path

import pytest

from model import recipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _at_the_repository_root(monkeypatch):
    """The card's paths (model/checkpoints/stage11) are the repository's, as the recipe's are."""
    monkeypatch.chdir(ROOT)


def card_block() -> list[str]:
    """The commands of the model card's recipe block (the first bash block), comments dropped
    and continuation lines joined."""
    text = (ROOT / "model/checkpoints/default/MODEL_CARD.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    joined = re.sub(r"\\\n\s*", "", block)
    return [ln.strip() for ln in joined.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def test_the_card_lists_the_recipes_commands():
    """The card shows the recipe's one command and, under it, exactly what it runs."""
    lines = card_block()
    assert lines[0] == "python -m model.recipe --out runs/recipe"
    want = [recipe.shell_line(s) for s in recipe.plan(recipe.RecipeConfig())]
    assert lines[1:] == want


def test_defaults_are_the_cards_recipe():
    steps = recipe.plan(recipe.RecipeConfig())
    names = [s.name for s in steps]
    assert names == ["data", "weak", "weak-export", "dagger", "run_s1_12000", "run_s2_12000",
                     "run_s1_3000", "run_s2_3000", "export"]
    export = steps[-1].argv  # the shipped soup's order: long_s1, long_s2, ctl_s1, ctl_s2
    assert export[:5] == ("python", "-m", "model.checkpoint", "runs/recipe/train/run_s1_12000",
                          "runs/recipe/exp/policy")
    assert export[5:] == ("--soup", "runs/recipe/train/run_s2_12000", "runs/recipe/train/run_s1_3000",
                          "runs/recipe/train/run_s2_3000", "--escape", "1.0")  # the shipped decoding
    greedy = recipe.plan(recipe.RecipeConfig(escape=0.0))[-1].argv
    assert greedy == export[:-2]
    assert dict(steps[0].env) == {"JAX_PLATFORMS": "cpu"}  # generation leaves a GPU to training


def test_growing_sets_the_model_and_starts_the_runs_from_the_grown_init():
    cfg = recipe.RecipeConfig(widen=4, layers=6, runs=((1, None),), minutes=3, eval_seeds=2)
    steps = {s.name: s for s in recipe.plan(cfg)}
    assert steps["grow"].argv[-4:] == ("--factor", "4", "--layers", "6")
    run = steps["run_s1_auto"].argv
    assert run[run.index("--init-from") + 1] == "runs/recipe/exp/init"
    sets = [run[i + 1] for i, a in enumerate(run) if a == "--set"]
    assert sets == ["width=256", "heads=8", "layers=6"]  # stage 11: width 64, 2 heads
    assert run[run.index("--steps") + 1] == "AUTO"
    probe = steps["probe"].argv
    assert probe[probe.index("--steps") + 1] == str(recipe.PROBE_STEPS)
    assert recipe.model_sets(recipe.RecipeConfig()) == []  # stage 11 is `small`
    assert "--keep-every" not in probe
    assert list(steps)[-2:] == ["export", "eval"] and "--soup" not in steps["export"].argv


@pytest.mark.parametrize("kw, msg", [
    (dict(runs=((1, None),)), "needs --minutes"),
    (dict(minutes=30), "sizes SEED:auto runs only"),  # silently ignored before
    (dict(runs=((1, 3000), (1, 3000))), "repeated"),
    (dict(runs=()), "at least one"),
    (dict(batch=0), "--batch must be >= 1"),
    (dict(widen=0), "--widen must be >= 1"),
    (dict(eval_seeds=-1), "--eval-seeds must be an integer >= 0"),  # failed at step 5, hours in, before
    (dict(layers=-2), "--layers must be an integer >= 0"),
    (dict(lr=float("nan")), "--lr must be finite"),
    (dict(episodes=40), "no validation episode"),  # step 1 failed naming train's --eval-batches
])
def test_config_refuses_bad_settings(kw, msg):
    with pytest.raises(ValueError, match=msg):
        recipe.RecipeConfig(**kw)


def test_parse_runs():
    assert recipe.parse_runs("1:3000,2:auto") == ((1, 3000), (2, None))
    for bad in ("1", "a:3000", "1:0", "1:lots"):
        with pytest.raises(ValueError, match="bad --runs entry"):
            recipe.parse_runs(bad)


def test_num_writes_flags_as_the_card_does():
    assert [recipe.num(x) for x in (3e-4, 1e-3, 0.01, 0.5, 2.5e-5)] == ["3e-4", "1e-3", "0.01", "0.5", "2.5e-5"]
    for x in (0.0123456789, 1.23456789e-4, 3.0000001e-4):  # six significant digits would round these
        assert float(recipe.num(x)) == x, recipe.num(x)


# The steps are fork + exec'd at once: JAX's warning about forking a process that imported it
# (other tests did) does not apply, and the recipe itself never imports JAX.
FORK_OK = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")


@FORK_OK
def test_execute_skips_done_steps_and_names_a_failure(tmp_path, capsys):
    marker = tmp_path / "done.txt"
    marker.write_text("x")
    ran = tmp_path / "ran.txt"
    steps = [recipe.Step("skipped", ("python", "-c", f"open({str(ran)!r}, 'w').write('no')"), done=str(marker)),
             recipe.Step("ok", ("python", "-c", f"open({str(ran)!r}, 'a').write('yes')")),
             recipe.Step("bad", ("python", "-c", "import sys; print('the reason'); sys.exit(3)"))]
    with pytest.raises(RuntimeError, match=r"step 'bad' failed \(exit 3\)[\s\S]*the reason"):
        recipe.execute(steps, tmp_path / "logs")
    assert ran.read_text() == "yes"
    pid = tmp_path / "pid.txt"
    slow = recipe.Step("slow", ("python", "-c", f"import os, time; open({str(pid)!r}, 'w').write(str(os.getpid())); "
                                "time.sleep(60)"))
    late = recipe.Step("bad", ("python", "-c", f"import os, sys, time\nwhile not os.path.exists({str(pid)!r}): "
                               "time.sleep(0.05)\nsys.exit(3)"))
    with pytest.raises(RuntimeError, match="step 'bad' failed"):
        recipe.execute([slow, late], tmp_path / "logs2", parallel=2)
    with pytest.raises(ProcessLookupError):  # the failure's partner was stopped, not left running
        os.kill(int(pid.read_text()), 0)
    assert "skipped: done" in capsys.readouterr().out
    assert (tmp_path / "logs/ok.log").read_text().startswith("$ python -c")


def test_probe_rate_and_auto_steps(tmp_path):
    rows = [{"step": 10, "split": "train", "task": "action", "examples_per_s": 50.0},
            {"step": 20, "split": "train", "task": "action", "examples_per_s": 900.0},
            {"step": 20, "split": "val", "task": "action", "loss": 1.0}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert recipe.probe_rate(tmp_path) == 900.0  # the first row holds compilation
    cfg = recipe.RecipeConfig(runs=((1, None),), minutes=2, batch=100)
    assert recipe.auto_steps(cfg, 900.0) == int(0.9 * 120 * 900 / 100)
    one_step = [rows[0], {**rows[0], "task": "position"}]  # two rows, one logged step
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in one_step))
    with pytest.raises(RuntimeError, match=r"at 1 step\(s\)"):
        recipe.probe_rate(tmp_path)


def test_cli_refuses_a_depth_the_grow_step_would_refuse(capsys):
    for bad in ("4", "9"):  # stage 11 has 4 text blocks: deepening goes to 5-8
        assert recipe.main(["--layers", bad, "--dry-run"]) == 2
        assert f"--layers {bad}: must be in (4, 8]" in capsys.readouterr().err
    assert recipe.main(["--layers", "6", "--dry-run"]) == 0


def test_cli_refuses_a_missing_init(tmp_path, capsys, monkeypatch):
    assert recipe.main(["--init", str(tmp_path / "nope"), "--dry-run"]) == 2
    assert "no config.json" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path)  # the card's relative paths need the repository's root
    assert recipe.main(["--dry-run"]) == 2
    assert "run the recipe from the repository's root" in capsys.readouterr().err


@pytest.mark.slow
def test_the_recipe_runs_end_to_end_at_toy_size(tmp_path):
    """Every step for real, tiny: grown init, a fixed and an auto run, the soup, an eval; then a
    rerun finds everything done and keeps the auto runs' step count."""
    out = tmp_path / "r"
    argv = ["--out", str(out), "--episodes", "200", "--weak-steps", "20", "--dagger-episodes", "20",
            "--runs", "1:20,2:auto", "--minutes", "0.2", "--widen", "2", "--batch", "16", "--eval-seeds", "1"]
    assert recipe.main(argv) == 0
    fixed = json.loads((out / "train/auto_steps.json").read_text())
    assert fixed["steps"] >= 1 and fixed["probe_examples_per_s"] > 0
    policy = json.loads((out / "exp/policy/config.json").read_text())
    assert policy["model"]["width"] == 128
    assert json.loads((out / "eval/policy/results.json").read_text())["overall"]["episodes"] == 250
    assert recipe.main(argv) == 0
    assert json.loads((out / "train/auto_steps.json").read_text()) == fixed


def test_pinnable_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3, 1, 2}, raising=False)
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: None, raising=False)
    assert recipe.pinnable_cores(1) is None  # one step at a time keeps every core
    assert recipe.pinnable_cores(2) == [(1,), (2,)]
    assert recipe.pinnable_cores(3) == [(1,), (2,), (3,)]
    assert recipe.pinnable_cores(4) is None  # fewer cores than steps: not pinned
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert recipe.pinnable_cores(2) == [tuple(range(8)), tuple(range(8, 16))]  # room for the loader
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(5)), raising=False)
    assert recipe.pinnable_cores(2) == [(0, 1), (2, 3)]  # equal shares: the odd core is left over
    assert [recipe.cpu_list(c) for c in ((0,), (8, 9, 10), (1, 3))] == ["0", "8-10", "1,3"]


def test_dry_run_shows_the_cores_side_by_side_runs_get(monkeypatch, capsys):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(4)), raising=False)
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: None, raising=False)
    assert recipe.main(["--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    runs = [ln for ln in lines if "--out runs/recipe/train/run_" in ln]
    assert [ln.split(" langtable")[0] for ln in runs] == ["taskset -c 0-1", "taskset -c 2-3"] * 2
    assert all(not ln.startswith("taskset") for ln in lines if ln not in runs)
    assert [ln.split("taskset -c 0-1 ")[-1].split("taskset -c 2-3 ")[-1] for ln in lines] == \
        [recipe.shell_line(s) for s in recipe.plan(recipe.RecipeConfig())]
    assert recipe.main(["--dry-run", "--parallel", "1"]) == 0
    assert "taskset" not in capsys.readouterr().out


@FORK_OK
@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two cores to pin to")
def test_parallel_steps_run_on_a_share_of_the_cores_each(tmp_path):
    show = ("python", "-c", "import os; print('cores', sorted(os.sched_getaffinity(0)))")
    steps = [recipe.Step(f"s{i}", show) for i in range(3)]
    recipe.execute(steps, tmp_path, parallel=2)
    seen = [(tmp_path / f"s{i}.log").read_text() for i in range(3)]
    cores = [ast.literal_eval(log.split("cores ")[1].strip()) for log in seen]
    share = len(os.sched_getaffinity(0)) // 2
    assert all(len(c) == share for c in cores)
    assert not set(cores[0]) & set(cores[1])  # the first two ran side by side on their own cores
    assert all(log.startswith("$ taskset -c ") for log in seen)
    recipe.execute([recipe.Step("lone", show)], tmp_path, parallel=2)  # fewer steps than --parallel
    lone = (tmp_path / "lone.log").read_text()
    assert not lone.startswith("$ taskset")
    assert ast.literal_eval(lone.split("cores ")[1].strip()) == sorted(os.sched_getaffinity(0))


def test_a_rerun_with_other_flags_is_refused_and_a_killed_grow_is_cleared(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(recipe, "execute", lambda steps, logs, parallel=1, cores=None: ran.extend(s.name for s in steps))
    out = tmp_path / "r"
    (out / "exp/init").mkdir(parents=True)
    (out / "exp/init/.params.msgpack.99999.abcd.tmp").write_text("half")  # a grow step killed mid-export
    cfg = recipe.RecipeConfig(out=str(out), widen=2, runs=((1, 10),))
    recipe.run(cfg)
    assert not (out / "exp/init").exists() and "grow" in ran
    recipe.run(dataclasses.replace(cfg, workers=8, eval_seeds=3))  # how it runs may change
    with pytest.raises(ValueError, match=r"other flags .*'lr': \(0.0003, 0.001\)"):
        recipe.run(dataclasses.replace(cfg, lr=1e-3))
    with pytest.raises(ValueError, match="'runs'"):
        recipe.run(dataclasses.replace(cfg, runs=((1, 10), (2, 10))))
    # the same folders named otherwise are the same recipe (a string comparison refused them)
    recipe.run(dataclasses.replace(cfg, out=str(out) + "/", init=str(Path(cfg.init).resolve())))
    with pytest.raises(ValueError, match="'init'"):
        recipe.run(dataclasses.replace(cfg, init="model/checkpoints/stage12"))


def test_the_probe_is_timed_on_the_share_of_the_cores_a_run_gets(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(4)), raising=False)
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: None, raising=False)
    calls = []
    monkeypatch.setattr(recipe, "execute", lambda steps, logs, parallel=1, cores=None: calls.append(
        ([s.name for s in steps], parallel, cores)))
    monkeypatch.setattr(recipe, "probe_rate", lambda run_dir: 100.0)
    cfg = recipe.RecipeConfig(out=str(tmp_path / "r"), runs=((1, None), (2, None)), minutes=1)
    recipe.run(cfg)
    assert (["probe"], 1, (0, 1)) in calls  # the runs go two at a time, on cores 0-1 and 2-3
    assert (["run_s1_auto", "run_s2_auto"], 2, None) in calls
    (probe,) = [ln for ln in recipe.dry_run(cfg) if "train/probe" in ln]  # --dry-run shows it
    assert probe.startswith("taskset -c 0-1 ")
    one = dataclasses.replace(cfg, out=str(tmp_path / "one"), runs=((1, None),))
    calls.clear()
    recipe.run(one)
    assert (["probe"], 1, None) in calls  # a lone run keeps every core, and so does its probe


def test_an_init_made_with_another_preset_gets_its_model_without_growing(tmp_path):
    """--init need not be `small`: the runs are told its model (here a 6-layer, patch-8 one)."""
    from model.vla import PRESETS

    init = tmp_path / "init"
    init.mkdir()
    model = PRESETS["small"].replace(layers=6, patch=8, conv_channels=(16,), history=True).to_dict()
    (init / "config.json").write_text(json.dumps({"model": model}))
    cfg = recipe.RecipeConfig(init=str(init), runs=((1, 10),))
    run = recipe.run_step(cfg, 1, 10).argv
    sets = [run[i + 1] for i, a in enumerate(run) if a == "--set"]
    assert sets == ["layers=6", "patch=8", "conv_channels=16", "history=true"]
    from model.train import parse_overrides

    assert PRESETS["small"].replace(**parse_overrides(sets)).to_dict() == model
    model = PRESETS["small"].replace(stem="patch", conv_channels=(), matmul_dtype="bfloat16").to_dict()
    (init / "config.json").write_text(json.dumps({"model": model}))
    with pytest.raises(ValueError, match=r"\['conv_channels'\] is empty"):
        recipe.run_step(cfg, 1, 10)
    model["conv_channels"] = [16, 32]
    (init / "config.json").write_text(json.dumps({"model": model}))
    run = recipe.run_step(cfg, 1, 10).argv
    assert [run[i + 1] for i, a in enumerate(run) if a == "--set"] == ["stem=patch", "matmul_dtype=bfloat16"]
