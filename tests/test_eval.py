"""`langtable eval` end to end on the real env: results schema, same scenes for every policy,
vector == single-env rollouts, resume, bad input, and video round trips. Tiny runs: a few
episodes of a few families with short step limits."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from eval import run
from eval.policies import make_policy, policy_key
from eval.rollout import EnvConfig, episode_specs, rollout, split_config
from eval.video import read_video, write_gif, write_video

FAMS = ["block2block", "separate"]
CFG = EnvConfig(max_steps=20)


def _eval(tmp_path, *extra, name="out", policy="oracle"):
    out = tmp_path / name
    argv = ["--policy", policy, "--tasks", ",".join(FAMS), "--episodes", "2", "--seeds", "2",
            "--max-steps", "20", "--num-envs", "3", "--out", str(out), "--no-progress", *extra]
    assert run.main(argv) == 0
    return out, json.loads((out / "results.json").read_text())


def test_results_schema_and_outputs(tmp_path, capsys):
    out, res = _eval(tmp_path)
    for key in ("schema", "policy", "split", "env", "families", "episodes_per_family", "seeds",
                "version", "command", "summary", "overall", "throughput", "machine", "episodes"):
        assert key in res, key
    assert set(res["machine"]) == {"cpu", "isa", "cpus", "python", "packages"}  # what the throughput ran on
    assert res["machine"]["packages"]["jax"] and res["machine"]["packages"]["numpy"]
    assert res["policy"]["spec"] == "oracle" and res["split"] == "seen"
    assert res["env"]["odd_objects"] is False and res["env"]["instruction_split"] == "train"
    assert res["version"]["langtable"] and "--episodes 2" in res["command"]
    assert set(res["summary"]) == set(FAMS)
    for fam in res["summary"].values():
        for key in ("successes", "episodes", "rate", "mean", "std", "per_seed", "wilson95",
                    "mean_steps", "median_steps"):
            assert key in fam, key
        assert fam["episodes"] == 4 and 0 <= fam["rate"] <= 1 and set(fam["per_seed"]) == {"0", "1"}
        assert fam["wilson95"][0] <= fam["rate"] <= fam["wilson95"][1]
    assert res["overall"]["episodes"] == 8
    assert len(res["episodes"]) == 8
    for e in res["episodes"]:
        assert set(e) >= {"family", "seed", "episode", "env_seed", "instruction", "success", "steps"}
        assert 1 <= e["steps"] <= 20 and isinstance(e["instruction"], str) and e["instruction"]
    assert sum(e["success"] for e in res["episodes"]) == res["overall"]["successes"]
    assert res["throughput"]["env_steps"] == sum(e["steps"] for e in res["episodes"])
    assert (out / "success.png").stat().st_size > 1000
    table = (out / "table.md").read_text()
    assert "| block2block |" in table and "**mean**" in table
    assert "| separate |" in capsys.readouterr().out


def test_same_scenes_for_every_policy_and_split_settings():
    specs = episode_specs(FAMS, seeds=1, episodes=3)
    a = rollout(make_policy("oracle"), specs, CFG, num_envs=2, progress=False)
    b = rollout(make_policy("random", seed=5), specs, CFG, num_envs=3, progress=False)
    assert [r.scene_sha for r in a] == [r.scene_sha for r in b]
    assert [r.instruction for r in a] == [r.instruction for r in b]
    assert [r.final_sha for r in a] != [r.final_sha for r in b]
    assert len({r.scene_sha for r in a}) == len(specs)  # episodes differ from each other
    other = rollout(make_policy("oracle"), episode_specs(FAMS, seeds=2, episodes=3)[6:], CFG,
                    num_envs=2, progress=False)
    assert not {r.scene_sha for r in other} & {r.scene_sha for r in a}  # seed repeats differ


@pytest.mark.parametrize("spec, kw", [("oracle", {}), ("random", {}), ("oracle", {"noise": 0.01})])
def test_vector_rollout_equals_single_env_rollouts(spec, kw):
    """The same episodes whatever --num-envs; a noisy oracle's draws follow each episode, also in
    a slot that a finished episode handed on (reset_slots)."""
    specs = episode_specs(FAMS, seeds=1, episodes=3)
    single = [rollout(make_policy(spec, **kw), [s], CFG, num_envs=1, progress=False)[0] for s in specs]
    batched = rollout(make_policy(spec, **kw), specs, CFG, num_envs=4, progress=False)
    assert [r.to_dict() for r in batched] == [r.to_dict() for r in single]
    if spec == "oracle":
        assert len({r.steps for r in single}) > 1  # episodes ended at different steps


def test_the_scene_digest_covers_the_task():
    """compare pairs episodes by scene_sha: one layout posed with another instruction or goal is
    another scene, not the same one."""
    from eval.rollout import make_env, state_sha

    env = make_env("block2block", split_config("seen"))
    env.reset(seed=3)
    s = env.unwrapped.get_state()
    env.close()
    other_words = {**s, "task": {**s["task"], "instruction": s["task"]["instruction"] + " please"}}
    other_goal = {**s, "task": {**s["task"], "goal": [s["task"]["goal"][0] + 0.01, s["task"]["goal"][1]]}}
    assert len({state_sha(s), state_sha(other_words), state_sha(other_goal)}) == 3
    assert state_sha({**s, "step": 7}) == state_sha(s)  # the step count is not the scene


def test_splits_set_the_env():
    from eval.rollout import make_env

    odd = make_env("block2block", split_config("unseen_objects"))
    odd.reset(seed=0)
    names = {o["name"] for o in odd.unwrapped.get_state()["objects"]}
    assert {"pen", "banana", "puck"} <= names
    assert split_config("unseen_instructions").instruction_split == "test"
    assert split_config("seen") == EnvConfig()
    with pytest.raises(ValueError, match="unknown split"):
        split_config("train")


def test_worker_processes_give_the_same_episodes(tmp_path):
    _, one = _eval(tmp_path, name="one")
    _, two = _eval(tmp_path, "--workers", "2", name="two")
    assert two["throughput"]["workers"] == 2
    assert two["episodes"] == one["episodes"]


def test_resume_keeps_finished_episodes(tmp_path, capsys):
    out, first = _eval(tmp_path)
    lines = (out / "episodes.jsonl").read_bytes().splitlines(keepends=True)
    # keep 3 episodes and a torn fourth line, as an interrupted run leaves them
    (out / "episodes.jsonl").write_bytes(b"".join(lines[:3]) + lines[3][:17])
    with pytest.raises(SystemExit):  # no --resume: refuses to mix runs
        run.main(["--policy", "oracle", "--tasks", ",".join(FAMS), "--episodes", "2", "--out", str(out)])
    assert "already holds episodes: pass --resume" in capsys.readouterr().err
    _, res = _eval(tmp_path, "--resume")
    assert res["throughput"]["episodes_run"] == 5
    assert res["episodes"] == first["episodes"]  # same episodes, same outcomes
    kept = [json.loads(x) for x in lines[:3]]
    assert all(k in res["episodes"] for k in kept)
    stored = (out / "episodes.jsonl").read_text().splitlines()  # the torn bytes cut off, not glued on
    assert len(stored) == 8 and sorted(json.loads(x)["episode"] for x in stored) == sorted(
        e["episode"] for e in first["episodes"])
    with pytest.raises(SystemExit):  # --resume with another policy is refused, naming the policy
        run.main(["--policy", "random", "--tasks", ",".join(FAMS), "--episodes", "2", "--seeds", "2",
                  "--max-steps", "20", "--out", str(out), "--resume"])
    assert re.search(r"was run with a different policy[,:]", capsys.readouterr().err)


def test_resume_refuses_to_mix_labelled_and_unlabelled_episodes(tmp_path, capsys):
    out, _ = _eval(tmp_path)
    argv = ["--policy", "oracle", "--tasks", ",".join(FAMS), "--episodes", "2", "--seeds", "2",
            "--max-steps", "20", "--num-envs", "3", "--out", str(out), "--no-progress", "--resume"]
    with pytest.raises(SystemExit):
        run.main([*argv, "--oracle-labels"])
    assert "oracle_labels" in capsys.readouterr().err
    # a run.json from before the key existed was an unlabelled run: it resumes as one
    conf = json.loads((out / "run.json").read_text())
    del conf["oracle_labels"]
    (out / "run.json").write_text(json.dumps(conf))
    assert run.main(argv) == 0
    assert json.loads((out / "run.json").read_text())["oracle_labels"] is False


@pytest.mark.parametrize("bad, message", [
    (["--policy", "no/such/checkpoint"], "checkpoint not found"),
    (["--policy", __file__], "is a file, not a folder"),
    (["--policy", "oracle", "--execute", "3"], "apply to checkpoint policies"),  # ignored before
    (["--policy", "oracle", "--true-plan"], "apply to checkpoint policies"),
    (["--tasks", "block2moon"], "unknown task"),
    (["--split", "unseen_colours"], "unknown split"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--blocks", "block9"], "unknown block mode"),
    (["--pick", "median"], "--pick, --stick, --escape, --ensemble, --execute and --true-plan apply to checkpoint policies"),
    (["--stick", "0.5"], "--pick, --stick, --escape, --ensemble, --execute and --true-plan apply to checkpoint policies"),
    (["--ensemble", "random"], "--pick, --stick, --escape, --ensemble, --execute and --true-plan apply to checkpoint policies"),
    (["--escape", "1"], "--pick, --stick, --escape, --ensemble, --execute and --true-plan apply to checkpoint policies"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"),
      "--ensemble", "no/such/member"], "checkpoint not found: 'no/such/member'"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"),
      "--ensemble", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default")],
     "--ensemble: every member must be another checkpoint"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"), "--pick", "mode"],
     "unknown --pick 'mode'"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"), "--stick", "-1"],
     "--stick must be finite and >= 0"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"), "--escape", "nan"],
     "--escape must be finite and >= 0"),
    (["--policy-seed", "-1"], "--policy-seed must be >= 0"),
    (["--policy", str(Path(__file__).resolve().parents[1] / "model/checkpoints/default"), "--pick", "median"],
     "needs pick='argmax' or 'joint', not 'median'"),
])
def test_bad_input_is_a_clear_error_before_any_work(tmp_path, capsys, bad, message):
    out = tmp_path / "never"
    argv = ["--policy", "oracle", "--out", str(out), *bad]
    with pytest.raises(SystemExit) as e:
        run.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_directory_that_is_not_a_checkpoint_is_refused(tmp_path, capsys):
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("not a checkpoint")
    with pytest.raises(SystemExit):
        run.main(["--policy", str(junk), "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert "checkpoint" in err and str(junk) in err
    assert not (tmp_path / "never").exists()


def test_episode_videos_decode_with_one_frame_per_step(tmp_path):
    out, res = _eval(tmp_path, "--video", "3")
    mp4s = sorted((out / "videos").glob("*_s0_e*.mp4"))
    assert len(mp4s) == 3
    steps = {(e["family"], e["seed"], e["episode"]): e["steps"] for e in res["episodes"]}
    lengths = []
    for p in mp4s:
        fam, s, e = p.stem.rsplit("_", 2)
        frames = read_video(p)
        # one frame per step (with its action) + the final frame held for 1 s at 10 fps
        lengths.append(steps[fam, int(s[1:]), int(e[1:])] + 10)
        assert len(frames) == lengths[-1]
        assert frames[0].ndim == 3 and frames[0].shape[2] == 3
        assert p.read_bytes()[4:8] == b"ftyp"
    grid = read_video(out / "videos" / "grid.mp4")
    assert len(grid) == max(lengths)
    gif = out / "videos" / "grid.gif"
    assert 0 < gif.stat().st_size < 2_000_000
    assert {"videos/grid.mp4", "videos/grid.gif"} <= set(res["videos"])


@pytest.mark.parametrize("suffix", [".mp4", ".webm"])
def test_video_round_trip(tmp_path, suffix, capfd):
    rng = np.random.default_rng(0)
    frames = [np.repeat(np.repeat(rng.integers(0, 255, (9, 13, 3), dtype=np.uint8), 8, 0), 8, 1)
              for _ in range(17)]  # 72 x 104, blocky so lossy codecs keep it
    path = write_video(tmp_path / f"v{suffix}", frames)
    assert "VP80" not in capfd.readouterr().err  # FFmpeg's harmless tag warning is kept off stderr
    back = read_video(path)
    assert len(back) == 17 and back[0].shape == (72, 104, 3)
    assert np.abs(back[5].astype(int) - frames[5].astype(int)).mean() < 20
    assert not list(tmp_path.glob(".*"))  # no temporary left behind
    # two writers of one path at once each finish a whole file (they shared one temporary name);
    # a temporary left by a killed writer (its pid gone) is removed, a live writer's is not
    from eval.video import VideoWriter

    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()
    stale = tmp_path / f".w.{dead.pid}.0000.tmp{suffix}"
    stale.write_bytes(b"torn")
    other = tmp_path / f".w.{dead.pid}.{dead.pid}.0000.tmp{suffix}"  # w.PID's temporary, not w's: kept
    other.write_bytes(b"theirs")
    a, b = VideoWriter(tmp_path / f"w{suffix}"), VideoWriter(tmp_path / f"w{suffix}")
    assert not stale.exists() and other.exists()
    other.unlink()
    for i, f in enumerate(frames):
        a.write(f)
        if i < 5:
            b.write(f)
    b.close()
    a.close()
    assert len(read_video(tmp_path / f"w{suffix}")) == 17
    assert not list(tmp_path.glob(".*"))
    for bad in (frames[0][..., 0], frames[0][..., :2]):  # grey (H, W) and two channels: named
        with pytest.raises(ValueError, match=r"frames must be RGB \(H, W, 3\)"):
            write_video(tmp_path / f"bad{suffix}", [bad])


def test_webm_writer_names_a_path_it_cannot_open(tmp_path, capfd):
    from langtable.render import webm_writer

    with pytest.raises(RuntimeError, match="cannot write VP8 WebM"):
        webm_writer(tmp_path / "no" / "such" / "dir" / "v.webm", 10, (64, 48))
    print("stderr still works", file=sys.stderr)
    assert "stderr still works" in capfd.readouterr().err


def test_gif_is_shrunk_under_the_limit(tmp_path):
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (200, 300, 3), dtype=np.uint8) for _ in range(12)]
    path = write_gif(tmp_path / "noise.gif", frames, max_bytes=200_000)
    assert path.stat().st_size <= 200_000


def test_plot_groups_several_results(tmp_path, capsys):
    from eval import plot

    a, _ = _eval(tmp_path, name="a")
    b, _ = _eval(tmp_path, name="b", policy="random")
    capsys.readouterr()
    png = tmp_path / "both.png"
    assert plot.main([str(a), str(b), "--out", str(png), "--labels", "oracle,random"]) == 0
    text = capsys.readouterr().out
    assert "| family | oracle | random |" in text and "| **mean** |" in text
    assert png.stat().st_size > 1000
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "missing")])
    assert "no eval results" in capsys.readouterr().err
    for out in (tmp_path, tmp_path / "chart.txt"):  # matplotlib's own error came after the loading
        with pytest.raises(SystemExit):
            plot.main([str(a), "--out", str(out)])
        assert "give the .png file to write" in capsys.readouterr().err
    from eval.compare import main as compare_main

    with pytest.raises(SystemExit):  # before the comparison, not an IsADirectoryError after it
        compare_main([str(a), str(b), "--json", str(tmp_path)])
    assert "is a folder" in capsys.readouterr().err
    # two evals of one policy get labels that tell them apart (both read "oracle (seen)" before)
    c, _ = _eval(tmp_path, name="c")
    assert plot.default_labels([json.loads((d / "results.json").read_text()) for d in (a, b, c)],
                               [str(a), str(b), str(c / "results.json")]) == ["oracle (seen), a", "random (seen)",
                                                                            "oracle (seen), c"]
    res = json.loads((a / "results.json").read_text())  # two recipes' eval/policy folders: the parent tells
    assert plot.default_labels([res, res], ["r1/eval/policy", "r2/eval/policy"]) == [
        "oracle (seen), r1/eval/policy", "oracle (seen), r2/eval/policy"]


def test_a_killed_writers_temp_file_is_swept_by_the_next_run(tmp_path):
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "out"
    out.mkdir()
    stale = out / f".results.json.{dead.pid}.abcd1234.tmp"  # data.store.atomic_write's temp name
    stale.write_text("half")
    _eval(tmp_path, name="out", policy="random")
    assert not stale.exists()


def test_plot_draws_from_the_episodes_and_refuses_other_benchmarks(tmp_path, capsys):
    from eval import plot

    a, res = _eval(tmp_path, name="a")
    png = str(tmp_path / "p.png")
    edited = dict(res, overall={**res["overall"], "successes": res["overall"]["successes"] + 1})
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "edited.json"), "--out", png])
    assert "does not match its episodes" in capsys.readouterr().err
    # figures the counts agree with but the episodes do not: the table shows the episodes' rates
    faked = dict(res, overall={**res["overall"], "mean": 0.123456})
    (tmp_path / "faked.json").write_text(json.dumps(faked))
    assert plot.load_results(tmp_path / "faked.json")["overall"]["mean"] == res["overall"]["mean"]
    shorter, _ = _eval(tmp_path, name="short", policy="random")
    run_json = json.loads((shorter / "results.json").read_text())
    run_json["env"]["max_steps"] = 10  # as if run with --max-steps 10
    (tmp_path / "short.json").write_text(json.dumps(run_json))
    with pytest.raises(SystemExit):
        plot.main([str(a), str(tmp_path / "short.json"), "--out", png])
    assert "max_steps 20 vs 10" in capsys.readouterr().err
    assert plot.main([str(a), str(tmp_path / "short.json"), "--out", png, "--mixed-env"]) == 0
    other_split, _ = _eval(tmp_path, "--split", "unseen_instructions", name="u")
    assert plot.main([str(a), str(other_split), "--out", png]) == 0  # a split's own settings may differ


@pytest.mark.slow  # 10-20 s: JAX compiles the decoder
def test_checkpoint_policy_end_to_end(tmp_path):
    """A tiny randomly initialised exported model through `langtable eval --policy PATH`."""
    from model.checkpoint import export
    from model.tokenizer import Tokenizer
    from model.vla import init_params, preset

    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=len(tok))
    ckpt = export(init_params(cfg), cfg, tok, tmp_path / "tiny")
    out = tmp_path / "out"
    assert run.main(["--policy", str(ckpt), "--tasks", "separate", "--episodes", "3", "--seeds", "1",
                     "--max-steps", "4", "--num-envs", "2", "--video", "1", "--out", str(out),
                     "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["policy"]["class"] == "VLAPolicy" and res["policy"]["width"] == cfg.width
    assert len(res["policy"]["manifest"]["sha256"]) == 64
    assert [e["steps"] for e in res["episodes"]] == [4, 4, 4]
    assert len(read_video(out / "videos" / "separate_s0_e000.mp4")) == 4 + 10


# Runs `langtable eval` with EpisodeLog.append wrapped: right after the second finished episode
# is logged, the process SIGKILLs itself, so the kill lands at the same point on any machine.
KILL_AFTER_TWO_EPISODES = """
import os, signal, sys
from eval import run
append, logged = run.EpisodeLog.append, []
def append_then_die(self, record):
    append(self, record)
    logged.append(1)
    if len(logged) == 2:
        os.killpg(0, signal.SIGKILL)
run.EpisodeLog.append = append_then_die
sys.exit(run.main(sys.argv[1:]))
"""


def test_killed_run_resumes_to_the_same_results(tmp_path):
    """SIGKILL a real `langtable eval` after two episodes, rerun with --resume: the same results."""
    import signal
    import subprocess
    import sys

    argv = ["--policy", "random", "--tasks", ",".join(FAMS), "--episodes", "3", "--seeds", "1",
            "--max-steps", "120", "--num-envs", "1", "--no-progress"]
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", KILL_AFTER_TWO_EPISODES, *argv, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    proc.wait(timeout=120)
    finished = (out / "episodes.jsonl").read_bytes().count(b"\n")
    assert proc.returncode == -signal.SIGKILL and finished == 2, "run was not killed after two episodes"
    assert run.main([*argv, "--out", str(out), "--resume"]) == 0
    resumed = json.loads((out / "results.json").read_text())
    assert resumed["throughput"]["episodes_run"] == 6 - finished
    assert run.main([*argv, "--out", str(tmp_path / "clean")]) == 0
    clean = json.loads((tmp_path / "clean" / "results.json").read_text())
    assert resumed["episodes"] == clean["episodes"]


SHIPPED = str(Path(__file__).resolve().parents[1] / "model/checkpoints/default")
STAGE12 = str(Path(__file__).resolve().parents[1] / "model/checkpoints/stage12")


def test_checkpoint_flags_reach_the_policy_and_the_escape_is_resolved():
    """--true-plan and --execute pass through; escape is always resolved (the checkpoint's own
    decode.escape unless --escape is given) so that run.json records what ran."""
    kw = lambda *a: run.policy_kwargs(run.build_parser().parse_args(["--out", "x", *a]))  # noqa: E731
    assert kw("--policy", STAGE12, "--true-plan", "--execute", "1") == {
        "execute": 1, "escape": 0.0, "true_plan": True}
    assert "true_plan" not in kw("--policy", STAGE12)
    assert kw("--policy", SHIPPED)["escape"] == 1.0  # the shipped config.json's decode.escape
    assert kw("--policy", SHIPPED, "--escape", "0", "--policy-seed", "3") == {"escape": 0.0}  # greedy: no draws
    assert kw("--policy", SHIPPED, "--policy-seed", "3") == {"escape": 1.0, "seed": 3}
    with pytest.raises(ValueError, match="checkpoint not found"):
        kw("--policy", "no/such/ckpt")


def test_default_names_the_shipped_policy_from_any_folder(tmp_path, monkeypatch):
    """--policy default is the shipped checkpoint wherever the command runs, and the records
    name its path; a relative path that is not there says which folder it was read from."""
    from eval.policies import check_checkpoint, resolve_spec

    monkeypatch.chdir(tmp_path)
    assert resolve_spec("default") == SHIPPED and resolve_spec("oracle") == "oracle"
    assert check_checkpoint("default") == Path(SHIPPED)
    args = run.build_parser().parse_args(["--out", "x", "--policy", "default", "--tasks", "block2block"])
    run.validate(args)
    assert args.policy == SHIPPED
    with pytest.raises(ValueError, match=f"'default' for the shipped policy, .* read from {tmp_path}"):
        check_checkpoint("model/checkpoints/default")
    args = run.build_parser().parse_args(["--out", "x", "--policy", STAGE12, "--ensemble", "default"])
    run.validate(args)
    assert args.ensemble == [SHIPPED]
    assert policy_key("default") == policy_key(SHIPPED) == str(Path(SHIPPED).resolve())
    assert policy_key("oracle") == "oracle"
    # the other tools take it too: they load through model.checkpoint / model.policy
    from model import checkpoint as ckpt_lib
    from model.policy import load_policy

    assert ckpt_lib.resolve("default") == Path(SHIPPED) and ckpt_lib.resolve("runs/x") == Path("runs/x")
    assert ckpt_lib.load("default")[1] == ckpt_lib.load(SHIPPED)[1]
    assert load_policy("default").escape == 1.0  # its config.json's decoding came with it


def test_a_state_bc_policy_takes_no_decoding(tmp_path):
    """A state-BC folder has no decoding: no escape keywords, and --escape is refused by name."""
    from model import state_bc

    bc = tmp_path / "bc"
    bc.mkdir()
    (bc / state_bc.CONFIG_FILE).write_text("{}")
    assert run.policy_kwargs(run.build_parser().parse_args(["--out", "x", "--policy", str(bc)])) == {}
    with pytest.raises(ValueError, match="state-BC policy: it has no decoding to set"):
        run.policy_kwargs(run.build_parser().parse_args(["--out", "x", "--policy", str(bc), "--escape", "1"]))


def test_a_resume_cannot_mix_decodings(tmp_path, monkeypatch):
    """A folder evaluated greedily (a run.json from before escape existed: no escape in its
    policy_kw) resumes with --escape 0, and is refused under the shipped default decoding."""
    out = tmp_path / "e"
    out.mkdir()
    env_cfg = asdict(split_config("seen", blocks="block8", max_steps=200, obs_size=(96, 128)))
    (out / "run.json").write_text(json.dumps({"policy": SHIPPED, "split": "seen", "env": env_cfg,
                                              "policy_kw": {}, "oracle_labels": False}))
    (out / "episodes.jsonl").write_text("")
    class Fake:  # the checks come before any rollout: no model is needed
        cfg = type("Cfg", (), {"image_size": (96, 128)})

    class Passed(Exception):
        pass

    monkeypatch.setattr(run, "make_policy", lambda spec, **kw: Fake())
    monkeypatch.setattr(run, "_write_json", lambda *a: (_ for _ in ()).throw(Passed()))
    base = ["--policy", SHIPPED, "--out", str(out), "--resume", "--no-progress"]
    with pytest.raises(run.UsageError, match="different policy_kw"):
        run.evaluate(run.build_parser().parse_args(base))
    with pytest.raises(Passed):  # the checks passed; run.json is written next
        run.evaluate(run.build_parser().parse_args([*base, "--escape", "0"]))
    # keyword order does not matter: an old --stick folder, and one this code wrote
    for old_kw in ({"stick": 0.5}, {"escape": 1.0, "seed": 0, "stick": 0.5}):
        conf = json.loads((out / "run.json").read_text())
        (out / "run.json").write_text(json.dumps({**conf, "policy_kw": old_kw}))
        flags = ["--stick", "0.5"] + (["--escape", "0"] if "escape" not in old_kw else [])
        with pytest.raises(Passed):
            run.evaluate(run.build_parser().parse_args([*base, *flags]))


def test_one_block_evals_run_the_one_block_families_and_refuse_the_others(tmp_path, capsys):
    """The eval's env template has task "all"; only the families asked for must be poseable."""
    out = tmp_path / "one"
    assert run.main(["--policy", "oracle", "--tasks", "block2absolutelocation", "--blocks", "block1",
                     "--episodes", "1", "--seeds", "1", "--max-steps", "20", "--out", str(out),
                     "--no-progress"]) == 0
    with pytest.raises(SystemExit):
        run.main(["--policy", "oracle", "--tasks", "all", "--blocks", "block1", "--episodes", "1",
                  "--out", str(tmp_path / "all"), "--no-progress"])
    assert "need two objects (block2block)" in capsys.readouterr().err
    assert not (tmp_path / "all").exists()


def test_first_seed_runs_only_the_later_seed_repeats(tmp_path):
    common = ["--policy", "random", "--tasks", ",".join(FAMS), "--episodes", "2", "--max-steps", "5", "--no-progress"]
    assert run.main([*common, "--seeds", "3", "--out", str(tmp_path / "all")]) == 0
    assert run.main([*common, "--seeds", "2", "--first-seed", "1", "--video", "2", "--out", str(tmp_path / "late")]) == 0
    # the films are of the run's first seed repeat, which is 1 here (none was filmed if 0 were assumed)
    assert sorted(p.name for p in (tmp_path / "late" / "videos").glob("*_s*_e*.mp4")) == sorted(
        f"{f}_s1_e000.mp4" for f in FAMS[:2])
    every = json.loads((tmp_path / "all" / "results.json").read_text())
    late = json.loads((tmp_path / "late" / "results.json").read_text())
    assert {e["seed"] for e in late["episodes"]} == {1, 2} and late["first_seed"] == 1
    assert late["episodes"] == [e for e in every["episodes"] if e["seed"] >= 1]  # the same scenes and outcomes
    assert set(late["overall"]["per_seed"]) == {"1", "2"}
    assert late["overall"]["per_seed"] == {k: v for k, v in every["overall"]["per_seed"].items() if k != "0"}
    with pytest.raises(SystemExit):
        run.main([*common, "--first-seed", "-1", "--out", str(tmp_path / "never")])


def test_a_resume_after_the_checkpoint_changed_is_refused(tmp_path, capsys):
    """run.json records the weights' fingerprint: a folder whose checkpoint was re-exported (or
    trained on) since is not resumed as the same policy, so no results mix two sets of weights."""
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(SHIPPED, ckpt)
    argv = ["--policy", str(ckpt), "--tasks", "block2block", "--episodes", "1", "--seeds", "1",
            "--max-steps", "3", "--workers", "1", "--no-progress", "--out", str(tmp_path / "ev")]
    assert run.main(argv) == 0
    first = json.loads((tmp_path / "ev" / "run.json").read_text())["weights"]
    assert first and json.loads((tmp_path / "ev" / "results.json").read_text())["policy"]["weights"] == first
    argv[argv.index("--episodes") + 1] = "2"
    assert run.main([*argv, "--resume"]) == 0  # the same weights: resumed
    shutil.rmtree(ckpt)
    shutil.copytree(STAGE12, ckpt)  # the same path, other weights
    with pytest.raises(SystemExit):
        run.main([*argv, "--resume"])
    assert "the checkpoint's parameters changed since" in capsys.readouterr().err


def test_ctrl_c_with_workers_keeps_episodes_and_leaves_nothing_behind(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) in a 2-worker eval:
    exit 130, the finished episodes kept, a resume hint, no traceback from any process and no
    'leaked semaphore' warning (a terminated worker's tqdm lock was one)."""
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "ev"
    argv = ["--policy", "oracle", "--tasks", "all", "--episodes", "200", "--seeds", "1",
            "--workers", "2", "--num-envs", "2", "--out", str(out)]
    # Python leaves SIGINT ignored if it started ignored (a shell's `&` does that): restore
    # the KeyboardInterrupt handler explicitly, then run the CLI's main
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"from eval.run import main; sys.exit(main({argv!r}))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    jsonl = out / "episodes.jsonl"
    try:
        deadline = time.monotonic() + 300
        while not (jsonl.exists() and jsonl.read_bytes().count(b"\n")) and proc.poll() is None:
            assert time.monotonic() < deadline, "no episode finished"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:  # whatever failed above, leave no eval (nor its daemon workers) running
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert proc.returncode == 130, err
    kept = jsonl.read_bytes().count(b"\n")
    assert 1 <= kept < 1000 and f"the {kept} finished episodes" in err and "--resume" in err
    assert "Traceback" not in err and "leaked" not in err, err


def test_resume_refuses_what_it_cannot_check(tmp_path, capsys):
    """--resume of a folder whose run.json is gone or corrupt, or whose records are edited
    (a success of "no" counted as one before), is refused with the reason; so is compare."""
    base = ["--policy", "random", "--tasks", "block2block", "--blocks", "block4", "--episodes", "2",
            "--seeds", "1", "--max-steps", "5", "--num-envs", "2", "--no-progress"]
    out = tmp_path / "ev"
    assert run.main([*base, "--out", str(out)]) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (out / "run.json").rename(tmp_path / "run.json")
    with pytest.raises(SystemExit):
        run.main([*base, "--out", str(out), "--resume"])
    assert "no run.json" in capsys.readouterr().err
    for bad in ("{", '{"policy": "random", "split": "seen", "policy_kw": null}'):  # a traceback for the second
        (out / "run.json").write_text(bad)
        with pytest.raises(SystemExit):
            run.main([*base, "--out", str(out), "--resume"])
        assert "run.json is corrupt" in capsys.readouterr().err
    (tmp_path / "run.json").rename(out / "run.json")
    rec = json.loads(lines[0])
    (out / "episodes.jsonl").write_text("\n".join([json.dumps({**rec, "success": "no"}), lines[1]]) + "\n")
    with pytest.raises(SystemExit):
        run.main([*base, "--out", str(out), "--resume"])
    assert "line 1: episode field 'success' must be bool, got 'no'" in capsys.readouterr().err
    from eval.compare import main as compare_main

    res = json.loads((out / "results.json").read_text())
    res["episodes"][0]["steps"] = -5
    (tmp_path / "edited.json").write_text(json.dumps(res))
    with pytest.raises(SystemExit):
        compare_main([str(out), str(tmp_path / "edited.json")])
    assert "episodes[0]: negative seed, episode or steps" in capsys.readouterr().err


def test_an_ensemble_resumes_under_any_name_of_its_members(tmp_path, monkeypatch):
    """Members are recorded by their resolved paths, as --policy is: a resume that names the
    shipped member "default", absolutely or relatively is the same evaluation."""
    monkeypatch.chdir(Path(SHIPPED).parents[2])  # the repository root
    base = ["--policy", STAGE12, "--tasks", "block2block", "--blocks", "block4", "--episodes", "1",
            "--seeds", "2", "--max-steps", "3", "--workers", "1", "--num-envs", "1", "--no-progress",
            "--out", str(tmp_path / "ens")]
    assert run.main([*base, "--ensemble", "default", "--seeds", "1"]) == 0
    assert run.main([*base, "--ensemble", "model/checkpoints/default", "--resume"]) == 0
    r = json.loads((tmp_path / "ens" / "results.json").read_text())
    assert len(r["episodes"]) == 2
    conf = json.loads((tmp_path / "ens" / "run.json").read_text())
    assert conf["policy_kw"]["ensemble"] == [str(Path(SHIPPED).resolve())]
