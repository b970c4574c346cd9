"""`langtable generate` end to end on tiny configs: resume after kill -9, replay, union of slices,
args mismatch, failed episodes, DAgger relabelling, inspect."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import langtable
from data import store
from langtable import codec

pytest.importorskip("langtable.env")  # the sim engineer's env; these tests need the real one
from data import generate as gen  # noqa: E402
from langtable.oracle import Oracle  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CFG = gen.GenConfig(episodes=8, tasks=("block2block", "separate"), blocks="block4", seed=7,
                    obs_size=(24, 32), shard_size=2, keep_failed=True, max_steps=60)
CLI = ["--episodes", "8", "--tasks", "block2block,separate", "--blocks", "block4", "--seed", "7",
       "--obs-size", "24x32", "--shard-size", "2", "--keep-failed", "--max-steps", "60", "--quiet"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref")
    gen.generate(root, CFG, workers=1, progress=False)
    return root


def _shas(root: Path) -> dict:
    return {k: e["sha256"] for k, e in store.load_manifest(root)["shards"].items()}


# Runs the generator with store.add_shards wrapped: right after the first shard enters the
# manifest, the wrapper runs KILL. The kill is real and lands at the same point every time,
# however fast or slow the machine is.
def _kill_after_first_shard(kill: str) -> str:
    return f"""
import multiprocessing, os, signal, sys
from data import generate, store
commit = store.add_shards
def commit_then_kill(*a, **k):
    out = commit(*a, **k)
    if len(out["shards"]) == 1:
        {kill}
    return out
store.add_shards = commit_then_kill
sys.exit(generate.main(sys.argv[1:]))
"""


KILL_AFTER_FIRST_SHARD = _kill_after_first_shard("os.killpg(0, signal.SIGKILL)")  # itself and its workers


def test_resume_after_kill_matches_uninterrupted_run(tmp_path, reference):
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-c", KILL_AFTER_FIRST_SHARD, "--out", str(out), "--workers", "2", *CLI],
                            cwd=REPO, start_new_session=True, stderr=subprocess.PIPE)
    err = proc.communicate(timeout=120)[1].decode()[-2000:]
    assert proc.returncode == -signal.SIGKILL, err
    done = sorted(p.name for p in (out / store.SHARD_DIR).glob("shard-*.npz"))
    assert 1 <= len(done) < 4, (done, err)  # interrupted after the first shard landed
    assert store.load_manifest(out)["counts"]["shards_done"] == 1  # the other worker's may be unlisted
    assert gen.main(["--out", str(out), "--workers", "1", *CLI]) == 0
    assert _shas(out) == _shas(reference)
    for k in range(4):
        assert store.shard_path(out, k).read_bytes() == store.shard_path(reference, k).read_bytes()
    c = store.load_manifest(out)["counts"]
    assert c["episodes_stored"] == 8 and c["shards_done"] == 4
    idx = [m["index"] for k in range(4) for m in store.read_shard(out, k).episodes_meta]
    assert idx == list(range(8))  # none duplicated, none missing
    assert not [p for p in out.rglob("*.tmp")]


# the workers (kill -9, as the OOM killer would), not the generator: their shards are lost for certain
KILL_THE_WORKERS = _kill_after_first_shard(
    "[os.kill(child.pid, signal.SIGKILL) for child in multiprocessing.active_children()]")


def test_killed_workers_stop_the_run_with_a_resume_message_not_a_hang(tmp_path, reference):
    """multiprocessing.Pool replaced a dead worker and dropped its shard: the run waited forever."""
    out = tmp_path / "ds"
    proc = subprocess.run([sys.executable, "-c", KILL_THE_WORKERS, "--out", str(out), "--workers", "2", *CLI],
                          cwd=REPO, capture_output=True, timeout=120)
    err = proc.stderr.decode()
    assert proc.returncode == 1, err[-2000:]
    assert "a generation worker died (exit code [-9]" in err and "rerun the same command" in err
    assert 1 <= store.load_manifest(out)["counts"]["shards_done"] < 4
    assert gen.main(["--out", str(out), "--workers", "2", *CLI]) == 0  # the resume makes the rest
    assert _shas(out) == _shas(reference)
    # with thousands of shards still queued (more than a pipe holds) it exits too, not waiting on
    # the job queue's feeder thread at exit
    many = ["--episodes", "3000", "--shard-size", "1", "--tasks", "block2block", "--blocks", "block4",
            "--obs-size", "24x32", "--max-steps", "3", "--keep-failed", "--quiet"]
    proc = subprocess.run([sys.executable, "-c", KILL_THE_WORKERS, "--out", str(tmp_path / "many"), "--workers", "2",
                           *many], cwd=REPO, capture_output=True, timeout=120)
    err = proc.stderr.decode()
    assert proc.returncode == 1 and "shards (" in err and "not made" in err, err[-2000:]


def test_replay_reproduces_stored_frames_and_states(reference):
    shard = store.read_shard(reference, 0)
    for e in range(len(shard.episodes_meta)):
        ep = shard.episode(e)
        env = gym.make(langtable.ENV_ID, **CFG.env_kwargs(ep.family))
        obs, _ = env.reset(options={"state": ep.initial_state})
        np.testing.assert_array_equal(obs["rgb"], ep.frames[0])
        for t, bins in enumerate(ep.action):
            obs, _, terminated, truncated, info = env.step(codec.from_bins(bins.astype(np.int64)))
            np.testing.assert_array_equal(obs["rgb"], ep.frames[t + 1])
            np.testing.assert_array_equal(obs["effector"].astype(np.float32), ep.effector[t + 1])
            assert info["success"] == ep.success_flags[t + 1]
        state = env.unwrapped.get_state()
        got = np.array([[o["x"], o["y"], o["angle"]] for o in state["objects"]], np.float32)
        on_table = ~np.isnan(ep.poses[-1, :, 0])
        np.testing.assert_array_equal(got, ep.poses[-1][on_table])
        assert terminated or truncated
        env.close()


def test_union_of_slices_is_the_same_dataset(tmp_path, reference):
    a, b = tmp_path / "a", tmp_path / "b"
    gen.generate(a, CFG, workers=1, shards="0:1", progress=False)
    gen.generate(b, CFG, workers=1, shards="1:4", progress=False)
    assert sorted(store.load_manifest(a)["shards"]) == ["0"]
    for p in (b / store.SHARD_DIR).glob("shard-*.npz"):
        shutil.copy(p, a / store.SHARD_DIR / p.name)
    gen.generate(a, CFG, workers=1, progress=False)  # adopts the copied shards, generates nothing
    assert _shas(a) == _shas(reference)
    codes = {k: e["code"] for k, e in store.load_manifest(a)["shards"].items()}
    assert codes["1"]["adopted"] and codes["3"]["git_commit"] is None  # copied in: its code unknown
    assert "adopted" not in codes["0"] and set(codes["0"]) <= set(codes["1"])  # made here: its commit


def test_other_args_are_refused(reference, capsys):
    argv = ["--out", str(reference), "--workers", "1", *CLI]
    argv[argv.index("7")] = "8"  # --seed 8
    assert gen.main(argv) == 2
    err = capsys.readouterr().err
    assert "different args" in err and "seed: manifest 7 vs now 8" in err


def test_failed_episodes_kept_only_when_asked(tmp_path):
    short = gen.GenConfig(episodes=2, tasks=("block2block",), blocks="block4", obs_size=(24, 32), max_steps=2,
                          shard_size=2)
    m = gen.generate(tmp_path / "drop", short, progress=False)
    assert m["counts"]["episodes_stored"] == 0
    m = gen.generate(tmp_path / "keep", gen.GenConfig(**{**short.__dict__, "keep_failed": True}), progress=False)
    assert m["counts"]["episodes_stored"] == 2 and m["counts"]["successes"] == 0
    ep = store.read_shard(tmp_path / "keep", 0).episode(0)
    assert ep.length == 2 and not ep.success_flags.any()


def test_relabel_with_random_stores_oracle_labels(tmp_path):
    cfg = gen.GenConfig(episodes=2, tasks=("block2block",), blocks="block4", obs_size=(24, 32), max_steps=8,
                        shard_size=2, keep_failed=True, relabel_with="random")
    gen.generate(tmp_path, cfg, progress=False)
    ep = store.read_shard(tmp_path, 0).episode(0)
    assert ep.executed is not None and ep.executed.shape == (ep.length, 2)
    env = gym.make(langtable.ENV_ID, **cfg.env_kwargs(ep.family))
    env.reset(options={"state": ep.initial_state})
    oracle = Oracle(noise=0.0)
    for t in range(ep.length):
        np.testing.assert_array_equal(oracle.act(env.unwrapped.get_state()), ep.action[t])
        obs, *_ = env.step(ep.executed[t])
        np.testing.assert_array_equal(obs["rgb"], ep.frames[t + 1])
    env.close()


def test_relabel_in_batches_matches_one_episode_at_a_time(tmp_path, monkeypatch):
    # episodes that share policy batches (3 slots, refilled) must each be the episode they would be alone
    # beta 0.8 lets the oracle finish some episodes early: ragged ends, so slots refill at different steps
    base = dict(episodes=7, tasks=("block2block", "separate"), blocks="block4", obs_size=(24, 32), max_steps=40,
                keep_failed=True, relabel_with="random", relabel_beta=0.8)
    monkeypatch.setattr(gen, "RELABEL_SLOTS", 3)
    gen.generate(tmp_path / "wave", gen.GenConfig(**base, shard_size=7), progress=False, workers=1)
    gen.generate(tmp_path / "solo", gen.GenConfig(**base, shard_size=1), progress=False, workers=1)
    wave = store.read_shard(tmp_path / "wave", 0)
    assert [wave.episode(i).index for i in range(7)] == list(range(7))
    assert len({wave.episode(i).length for i in range(7)}) > 2  # the refills really are staggered
    for i in range(7):
        a, b = wave.episode(i), store.read_shard(tmp_path / "solo", i).episode(0)
        assert a.index == b.index == i and a.family == b.family
        for field in ("frames", "action", "executed", "effector", "poses", "success_flags"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_relabel_beta_mixes_oracle_steps_into_the_rollout(tmp_path):
    base = dict(episodes=4, tasks=("block2block",), blocks="block4", obs_size=(24, 32), max_steps=10,
                shard_size=4, keep_failed=True, relabel_with="random")
    gen.generate(tmp_path / "b1", gen.GenConfig(**base, relabel_beta=1.0), progress=False)
    gen.generate(tmp_path / "b5", gen.GenConfig(**base, relabel_beta=0.5), progress=False)
    oracle_steps = []
    for name in ("b1", "b5"):
        shard = store.read_shard(tmp_path / name, 0)
        eps = [shard.episode(i) for i in range(len(shard.episodes_meta))]
        same = np.concatenate([np.all(codec.from_bins(ep.action.astype(np.int64)) == ep.executed, axis=1) for ep in eps])
        oracle_steps.append(same.mean())
    assert oracle_steps[0] == 1.0  # beta 1: every step executes the oracle's label
    assert 0.2 < oracle_steps[1] < 0.9  # beta 0.5: a mixture (a random action rarely equals the label)
    m = store.load_manifest(tmp_path / "b5")
    assert m["args"]["relabel_beta"] == 0.5 and "--relabel-beta 0.5" in store.generate_command(m["args"], "d")
    assert "relabel_beta" not in gen.GenConfig(**base).to_args()  # older manifests' args stay as they were


def test_label_with_a_state_teacher_stores_its_labels(tmp_path, monkeypatch):
    """--label-with: the teacher (given each visited scene state) labels the rollout in place of
    the oracle; the manifest and its resume command name it; a teacher needs states and a policy."""
    from eval import policies

    class Teacher:  # stands in for a state-BC policy: an action that is a function of the state
        needs_states = True
        state_only = True

        def reset(self, n):
            pass

        def __call__(self, obs, states):
            return np.array([[0.0, 0.0] if s is None else [0.03 * np.sin(60 * s["effector"][0]), -0.01]
                             for s in states])

    real = policies.make_policy
    monkeypatch.setattr(policies, "make_policy", lambda spec, **kw: Teacher() if spec == "teacher" else real(spec, **kw))
    cfg = gen.GenConfig(episodes=3, tasks=("block2block",), blocks="block4", obs_size=(24, 32), max_steps=6,
                        shard_size=3, keep_failed=True, relabel_with="random", label_with="teacher")
    gen.generate(tmp_path / "d", cfg, progress=False, workers=1)
    shard = store.read_shard(tmp_path / "d", 0)
    for i in range(3):
        ep = shard.episode(i)
        eff = ep.effector[:ep.length].astype(np.float64)
        want = codec.to_bins(np.stack([0.03 * np.sin(60 * eff[:, 0]), np.full(ep.length, -0.01)], 1))
        np.testing.assert_array_equal(ep.action, want)
        assert len(set(ep.action[:, 0].tolist())) > 1  # the labels follow the state
    m = store.load_manifest(tmp_path / "d")
    assert m["args"]["label_with"] == "teacher" and "--label-with teacher" in store.generate_command(m["args"], "d")
    with pytest.raises(ValueError, match="--label-with needs --relabel-with"):
        gen.GenConfig(episodes=1, tasks=("block2block",), label_with="teacher")
    monkeypatch.setattr(Teacher, "state_only", False)  # reads the states, acts from pixels (a cells VLA)
    with pytest.raises(ValueError, match="a teacher must read the scene state alone"):
        gen.generate(tmp_path / "e", cfg, progress=False, workers=1)
    assert not (tmp_path / "e").exists()


def test_relabel_runs_waves_for_a_policy_that_cannot_reset_one_slot(tmp_path, monkeypatch):
    from eval import policies

    class WholeBatchOnly:  # like the state-BC policy: reset(n) and __call__, no reset_env / reset_slots
        def reset(self, n):
            self.n = n

        def __call__(self, obs, states):
            assert len(obs["instruction"]) == self.n
            return np.full((self.n, 2), 0.01)

    monkeypatch.setattr(policies, "make_policy", lambda spec, **kw: WholeBatchOnly())
    monkeypatch.setattr(policies, "decoding_kwargs", lambda *a, **k: {})  # no checkpoint to read
    monkeypatch.setattr(gen, "RELABEL_SLOTS", 2)
    cfg = gen.GenConfig(episodes=5, tasks=("block2block",), blocks="block4", obs_size=(24, 32), max_steps=4,
                        shard_size=5, keep_failed=True, relabel_with="stand-in")
    m = gen.generate(tmp_path, cfg, progress=False, workers=1)
    assert m["counts"]["episodes_stored"] == 5
    shard = store.read_shard(tmp_path, 0)
    assert all(np.all(shard.episode(i).executed == 0.01) for i in range(5))


def test_bad_relabel_beta_is_refused(tmp_path, capsys):
    assert gen.main(["--out", str(tmp_path / "d"), "--episodes", "2", "--relabel-beta", "0.5"]) == 2
    assert "--relabel-beta needs --relabel-with" in capsys.readouterr().err
    assert gen.main(["--out", str(tmp_path / "d"), "--episodes", "2", "--relabel-with", "random", "--relabel-beta", "1.5"]) == 2
    assert "--relabel-beta must be in [0, 1]" in capsys.readouterr().err
    # --noise does nothing to relabel rollouts: a warning (datasets made so before still resume)
    assert gen.main(["--out", str(tmp_path / "d"), "--episodes", "2", "--relabel-with", "random", "--noise", "0.01",
                     "--workers", "1", "--max-steps", "3", "--quiet"]) == 0
    assert "warning: --noise applies to oracle episodes, not to --relabel-with rollouts" in capsys.readouterr().err


def test_inspect_writes_its_outputs(reference, tmp_path, monkeypatch, capsys):
    from data import inspect

    read, real = [], store.read_shard
    monkeypatch.setattr(store, "read_shard", lambda root, k, *a, **kw: read.append(k) or real(root, k, *a, **kw))
    assert inspect.main([str(reference), "--out", str(tmp_path), "--sheet", "4", "--video", "2"]) == 0
    assert sorted(read) == sorted(set(read))  # each shard read (and checksummed) once
    manifest = store.load_manifest(reference)
    kept = inspect.scan(reference, manifest, keep=3)["kept"]
    picked = sorted(inspect.sample_shards(manifest, 3))
    if len(manifest["shards"]) >= 3:  # one episode from each of the spread shards
        firsts = [store.read_shard(reference, k, manifest["shards"][str(k)], manifest).episode(0) for k in picked[:3]]
        assert [e.instruction for e in kept] == [e.instruction for e in firsts]
    assert len(kept) == 3
    # shards where every episode failed and none was kept store no episodes: skipped, not an IndexError
    sparse = tmp_path / "sparse"
    gen.generate(sparse, dataclasses.replace(CFG, episodes=6, shard_size=1, keep_failed=False, max_steps=12),
                 workers=1, progress=False)
    stored = [e["stored"] for e in store.load_manifest(sparse)["shards"].values()]
    assert 0 in stored and sum(stored) > 0, stored
    assert inspect.main([str(sparse), "--out", str(tmp_path / "sparse_plots"), "--sheet", "2", "--video", "0"]) == 0
    for name in ("summary.json", "lengths.png", "actions.png", "contact_sheet.png", "episodes.webm"):
        assert (tmp_path / name).stat().st_size > 0, name
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["episodes"] == 8 and set(s["per_family"]) <= {"block2block", "separate"}
    capsys.readouterr()
    assert inspect.main([str(reference), "--out", str(tmp_path / "plots"), "--sheet", "1", "--video", "0"]) == 0
    assert not (tmp_path / "plots" / "episodes.webm").exists()  # --video 0 (an IndexError before)
    assert capsys.readouterr().out.splitlines()[-1].endswith("/plots/summary.json lengths.png actions.png contact_sheet.png")
    # the sample is drawn from the shards that store episodes: where every shard an index spread
    # picks stores none, the sheet and the video still show the episodes there are
    few = tmp_path / "few"
    gen.generate(few, gen.GenConfig(episodes=12, tasks=("block2block", "separate"), blocks="block4", seed=7,
                                    obs_size=(24, 32), shard_size=1, max_steps=6), workers=1, progress=False)
    stored = {int(k): e["stored"] for k, e in store.load_manifest(few)["shards"].items()}
    assert [k for k, n in sorted(stored.items()) if n] == [5], stored  # an index spread picks 0, 3, 6, 9
    assert inspect.sample_shards(store.load_manifest(few), 4) == {k for k, n in stored.items() if n}
    assert inspect.main([str(few), "--out", str(tmp_path / "few_plots"), "--sheet", "4", "--video", "4"]) == 0


def test_a_foreign_or_flipped_shard_is_refused_before_anything_is_written(reference, tmp_path, capsys):
    """inspect summarised shards without their checksums (a foreign shard's episodes were counted);
    a manifest edited by hand is refused by name; the loader refuses another dataset's shard."""
    from data import inspect

    other = tmp_path / "other"
    gen.generate(other, dataclasses.replace(CFG, seed=CFG.seed + 1), workers=1, shards="1:2", progress=False)
    mixed = tmp_path / "mixed"
    shutil.copytree(reference, mixed)
    shutil.copy(other / store.SHARD_DIR / "shard-00001.npz", mixed / store.SHARD_DIR / "shard-00001.npz")
    assert inspect.main([str(mixed), "--out", str(tmp_path / "insp")]) == 2
    assert "shard-00001.npz" in capsys.readouterr().err and not (tmp_path / "insp" / "summary.json").exists()
    man = json.loads((reference / store.MANIFEST).read_text())
    entry = man["shards"]["1"]
    shutil.copytree(reference, tmp_path / "relisted")
    # the foreign shard listed with its own size and checksum: the shard's meta gives it away
    data = (other / store.SHARD_DIR / "shard-00001.npz").read_bytes()
    man["shards"]["1"] = {**entry, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (tmp_path / "relisted" / store.SHARD_DIR / "shard-00001.npz").write_bytes(data)
    (tmp_path / "relisted" / store.MANIFEST).write_text(json.dumps(man))
    with pytest.raises(store.CorruptShardError, match="not this dataset's shard 1.*fingerprint"):
        store.read_shard(tmp_path / "relisted", 1, man["shards"]["1"], man)
    with pytest.raises(store.CorruptShardError, match="its manifest entry says 999"):  # counts trusted before
        store.read_shard(reference, 0, {**man["shards"]["0"], "stored": 999})
    for edit, message in [(lambda m: m["shards"].update({"-1": entry}), "shard key '-1'"),
                          (lambda m: m["shards"]["0"].update(stored="999"), "mistypes"),
                          (lambda m: m.update(fingerprint="deadbeef"), "fingerprint does not match"),
                          (lambda m: m.pop("args"), "'args' is missing"),
                          (lambda m: m.update(shards=None), "'shards' is missing"),
                          (lambda m: m.update(num_shards="2"), "num_shards is '2'"),
                          (lambda m: m["shards"]["0"].update(episodes=[0, 99]), "entry says"),
                          (lambda m: m["shards"]["0"].update(families={"juggle": 1}), "families must map")]:
        m = json.loads((reference / store.MANIFEST).read_text())
        edit(m)
        (tmp_path / "relisted" / store.MANIFEST).write_text(json.dumps(m))
        with pytest.raises(store.ManifestError, match=message):
            store.load_manifest(tmp_path / "relisted")
    # counts are derived: edited ones (or a hand-made subset's) are redone from the entries, with a warning
    m = json.loads((reference / store.MANIFEST).read_text())
    m["counts"]["successes"] = "x"
    (tmp_path / "relisted" / store.MANIFEST).write_text(json.dumps(m))
    with pytest.warns(UserWarning, match="counts do not match its shard entries"):
        assert store.load_manifest(tmp_path / "relisted")["counts"] == store.load_manifest(reference)["counts"]


def test_a_negative_seed_is_refused_before_anything_is_written(tmp_path, capsys):
    argv = ["--out", str(tmp_path / "d"), "--workers", "1", *CLI]
    argv[argv.index("7")] = "-1"  # --seed -1
    assert gen.main(argv) == 2
    assert "--seed must be an integer >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # it wrote a manifest locked to seed -1 before


def test_bad_relabel_policy_fails_fast(tmp_path, capsys):
    argv = ["--out", str(tmp_path / "d"), "--workers", "2", *CLI, "--relabel-with", str(tmp_path / "no_such_ckpt")]
    assert gen.main(argv) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_loader_on_generated_data_is_well_formed(reference):
    from data import prompts
    from data.loader import CotrainLoader

    loader = CotrainLoader(reference, {t: 1.0 for t in prompts.TASKS if t != "counterfactual"}, batch_size=32,
                           seed=0, chunk=2, prefetch=False)
    for _ in range(4):
        b = next(loader)
        assert b["frames"].shape == (32, 2, 24, 32, 3)
        for p, y, task in zip(b["prompt"], b["target"], b["task"], strict=True):
            if task == "action":
                assert prompts.is_action_prompt(p) and codec.parse(y, k=2).shape == (2, 2)
            elif task == "position":
                assert all(0 <= int(v) < prompts.POS_GRID for v in y.split(" "))
            elif task == "timesteps":
                assert 1 <= int(y) <= prompts.MAX_TIMESTEPS
            elif task == "success":
                assert y in (prompts.YES, prompts.NO) and p.startswith("Q: did the robot ")
            elif task == "locate":
                assert p.startswith("Q: where is the ") and p.endswith("? A:")
                assert all(0 <= int(v) < prompts.POS_GRID for v in y.split(" "))
            elif task == "relative":
                assert p.endswith(" from the arm? A:")
                assert all(-codec.N <= int(v) <= codec.N for v in y.split(" "))
            elif task == "goal":
                assert p.startswith("Q: where should the robot take the block to ") and p.endswith("? A:")
                assert all(0 <= int(v) < prompts.POS_GRID for v in y.split(" "))
            else:
                assert task == "instruction" and y and p == prompts.instruction_prompt()


def test_stored_frames_hold_what_the_oracle_needs_to_label_them(reference):
    """The counterfactual task's premise, on real oracle data: the oracle, given a stored frame's
    arm, target and (float32) object centres, gives the stored label for the episode's own
    task, so a task posed on that frame gets the label the oracle would give live."""
    from data import prompts
    from data.loader import CotrainLoader
    from langtable.oracle import Oracle

    loader = CotrainLoader(reference, {"action": 0.5, "counterfactual": 0.5}, batch_size=64, seed=0,
                           prefetch=False, scenes=True)
    shards = store.load_manifest(reference)["shards"]
    own = {prompts.action_prompt(e["instruction"]) for k in shards for e in store.read_shard(reference, int(k)).episodes_meta}
    oracle, counts = Oracle(), {"action": 0, "counterfactual": 0, "new instruction": 0}
    for _ in range(3):
        b = next(loader)
        for p, y, task, sc in zip(b["prompt"], b["target"], b["task"], b["scene"], strict=True):
            assert prompts.is_action_prompt(p) and p == prompts.action_prompt(sc.task.instruction)
            assert y == codec.format_bins(codec.to_bins(oracle.delta_for(sc.task, sc.positions, sc.effector, sc.target)))
            counts[task] += 1
            if task == "counterfactual":
                counts["new instruction"] += p not in own
    assert counts["action"] > 50 and counts["counterfactual"] > 50
    assert counts["new instruction"] > counts["counterfactual"] / 2
    loader.close()


def test_regenerate_hint_restores_a_corrupt_shard(tmp_path, reference):
    import shlex

    root = tmp_path / "ds"
    shutil.copytree(reference, root)
    p = store.shard_path(root, 1)
    p.write_bytes(p.read_bytes()[:500])
    from data.loader import CotrainLoader

    with pytest.raises(store.CorruptShardError) as err:
        CotrainLoader(root, {"action": 1.0}, 4, seed=0)
    cmd = str(err.value).split("regenerate it with: ")[1]
    rm, gen_cmd = cmd.split(" && ")
    assert shlex.split(rm) == ["rm", "-f", str(p)]
    p.unlink()
    argv = shlex.split(gen_cmd)
    assert argv[:2] == ["langtable", "generate"]
    assert gen.main([*argv[2:], "--workers", "1", "--quiet"]) == 0
    assert _shas(root) == _shas(reference)
    assert p.read_bytes() == store.shard_path(reference, 1).read_bytes()


def test_resume_regenerates_a_shard_that_fails_its_checksum(tmp_path, reference, capsys):
    """A listed shard of the right size whose bytes were changed is not taken as done: a rerun
    regenerates it, says so, and the dataset is byte-identical to the reference again."""
    root = tmp_path / "ds"
    shutil.copytree(reference, root)
    p = store.shard_path(root, 2)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte flipped
    p.write_bytes(bytes(data))
    assert gen.missing_shards(root, store.load_manifest(root), list(range(store.num_shards(CFG.to_args())))) == [2]
    assert f"{p} does not match its manifest entry" in capsys.readouterr().err
    gen.generate(root, CFG, workers=1, progress=False)
    assert _shas(root) == _shas(reference)


def test_inspect_compare_checks_the_states_and_measures_the_labels(tmp_path, capsys):
    import dataclasses

    from test_data_store import make_dataset, synthetic_episode

    from data import inspect

    make_dataset(tmp_path / "a", episodes=20)
    steady = lambda e: dataclasses.replace(e, action=np.tile(np.int8([1, 0]), (e.length, 1)))  # noqa: E731
    make_dataset(tmp_path / "b", episodes=20, edit=steady)
    r = inspect.compare_labels(tmp_path / "a", tmp_path / "b")
    eps = [synthetic_episode(i) for i in range(20)]
    acts = np.concatenate([e.action for e in eps]).astype(np.int64)
    pairs = [(x, y) for e in eps for x, y in zip(e.action[:-1].astype(int), e.action[1:].astype(int), strict=True)]
    assert r["shards"] == 2 and r["steps"] == len(acts) and r["only_a"] == r["only_b"] == 0
    np.testing.assert_allclose(r["l1_bins_per_axis"], np.abs(acts - [1, 0]).mean(0))
    assert r["exact"] == pytest.approx((acts == [1, 0]).all(1).mean())
    assert r["reversals"]["a"] == pytest.approx(np.mean([x @ y < 0 for x, y in pairs]))
    assert r["reversals"]["b"] == 0.0
    assert inspect.main([str(tmp_path / "a"), "--compare", str(tmp_path / "b")]) == 0
    assert "same states in 2 shards" in capsys.readouterr().out
    moved = lambda e: dataclasses.replace(e, poses=e.poses + np.float32(0.01))  # noqa: E731
    make_dataset(tmp_path / "c", episodes=20, edit=moved)
    with pytest.raises(ValueError, match="'poses' differs"):
        inspect.compare_labels(tmp_path / "a", tmp_path / "c")
    assert inspect.main([str(tmp_path / "a"), "--compare", str(tmp_path / "c")]) == 2
    make_dataset(tmp_path / "d", episodes=10, edit=steady)  # one shard of a's two
    assert inspect.compare_labels(tmp_path / "a", tmp_path / "d")["only_a"] == 1
    assert inspect.main([str(tmp_path / "a"), "--compare", str(tmp_path / "d")]) == 0
    assert "not compared: 1 shards only in" in capsys.readouterr().err


def test_relabel_escape_is_resolved_recorded_and_refused_where_it_cannot_apply(tmp_path):
    """--relabel-escape: a checkpoint's own decode.escape unless given; 0 for random; recorded in
    the manifest's args (and its regenerate command) only when nonzero; refused without a
    checkpoint to decode."""
    root = Path(__file__).resolve().parents[1] / "model" / "checkpoints"
    assert gen.relabel_escape(str(root / "default"), None) == 1.0  # the shipped export's decoding
    assert gen.relabel_escape(str(root / "default"), 0.0) == 0.0
    assert gen.relabel_escape(str(root / "stage12"), None) == 0.0  # an export without one
    assert gen.relabel_escape("random", None) == 0.0 and gen.relabel_escape(None, None) == 0.0
    with pytest.raises(ValueError, match="applies to a checkpoint --relabel-with, not 'random'"):
        gen.relabel_escape("random", 1.0)
    bc = tmp_path / "bc"
    bc.mkdir()
    from model import state_bc
    (bc / state_bc.CONFIG_FILE).write_text("{}")
    with pytest.raises(ValueError, match="state-BC policy: it has no decoding"):
        gen.relabel_escape(str(bc), 1.0)
    assert gen.relabel_escape(str(bc), None) == 0.0  # a state-BC relabel policy still works as before
    from eval import policies
    assert policies.decoding_kwargs(bc, 0.0) == {} and policies.decoding_kwargs(bc, None) == {}
    for plain in ("random", "oracle"):  # no checkpoint decoding: no flag in the regenerate command
        cmd = store.generate_command(gen.GenConfig(episodes=2, tasks=("block2block",), relabel_with=plain).to_args(), "d")
        assert "--relabel-escape" not in cmd
    base = dict(episodes=2, tasks=("block2block",), blocks="block4", relabel_with=str(root / "default"))
    args = gen.GenConfig(**base, relabel_escape=1.0).to_args()
    assert args["relabel_escape"] == 1.0 and gen.GenConfig.from_args(args).relabel_escape == 1.0
    assert "--relabel-escape 1.0" in store.generate_command(args, "d")
    assert "relabel_escape" not in gen.GenConfig(**base).to_args()  # older manifests' args stay
    assert "--relabel-escape 0.0" in store.generate_command(gen.GenConfig(**base).to_args(), "d")
    with pytest.raises(ValueError, match="--relabel-escape needs --relabel-with"):
        gen.GenConfig(episodes=2, tasks=("block2block",), relabel_escape=1.0)


def test_bad_out_or_shards_are_refused_before_anything_is_written(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    for out in (afile, afile / "sub"):
        with pytest.raises(SystemExit) as e:
            gen.main(["--out", str(out), "--episodes", "2"])
        assert e.value.code == 2 and "exists and is not a folder" in capsys.readouterr().err
    out = tmp_path / "d"
    for bad in ("3:1", "abc"):
        assert gen.main(["--out", str(out), "--episodes", "5", "--shards", bad]) == 2
        assert "--shards" in capsys.readouterr().err
        assert not out.exists()  # no manifest left to block the folder
    assert gen.main(["--out", str(out), "--episodes", "2", "--workers", "1", "--quiet"]) == 0
    sbc = tmp_path / "state_bc"  # a policy folder named as --out: refused, nothing written into it
    sbc.mkdir()
    (sbc / "state_bc.json").write_text("{}")
    assert gen.main(["--out", str(sbc), "--episodes", "2", "--workers", "1", "--quiet"]) == 2
    assert "not a dataset" in capsys.readouterr().err and sorted(p.name for p in sbc.iterdir()) == ["state_bc.json"]


def test_a_relabelling_resumed_after_its_checkpoint_changed_is_refused(tmp_path):
    """The relabelling policy's weights are recorded beside the args: a resume at the same path
    with other weights (re-exported, trained on) would label the other shards with another
    policy, and is refused."""
    root = Path(__file__).resolve().parents[1] / "model" / "checkpoints"
    ckpt = tmp_path / "ckpt"
    shutil.copytree(root / "default", ckpt)
    cfg = gen.GenConfig(episodes=4, tasks=("block2block",), blocks="block4", seed=3, max_steps=3,
                        shard_size=2, keep_failed=True, relabel_with=str(ckpt))
    gen.generate(tmp_path / "ds", cfg, workers=1, shards="0:1", progress=False)
    weights = store.load_manifest(tmp_path / "ds")["weights"]
    assert set(weights) == {"relabel_with"}
    shutil.rmtree(ckpt)
    shutil.copytree(root / "stage12", ckpt)
    with pytest.raises(store.ManifestError, match="made with other weights at the same path"):
        gen.generate(tmp_path / "ds", cfg, workers=1, progress=False)
    assert len(store.load_manifest(tmp_path / "ds")["shards"]) == 1


def test_a_relabelling_resumes_under_any_name_of_its_checkpoint(tmp_path, monkeypatch):
    """"default", the shipped folder's absolute path and a relative one name the same checkpoint:
    a resume under another of them goes on (as `langtable eval --resume` does); another
    checkpoint is refused."""
    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(repo)
    base = dict(episodes=6, tasks=("block2block",), blocks="block4", seed=3, max_steps=3, shard_size=2,
                keep_failed=True)
    ds = tmp_path / "ds"
    gen.generate(ds, gen.GenConfig(**base, relabel_with="default"), workers=1, shards="0:1", progress=False)
    absolute = str(repo / "model" / "checkpoints" / "default")
    gen.generate(ds, gen.GenConfig(**base, relabel_with=absolute), workers=1, shards="1:2", progress=False)
    gen.generate(ds, gen.GenConfig(**base, relabel_with="model/checkpoints/default"), workers=1, progress=False)
    manifest = store.load_manifest(ds)
    assert len(manifest["shards"]) == 3 and manifest["args"]["relabel_with"] == "default"
    for k in range(3):  # every shard is this dataset's, whichever name made it (as the loader reads them)
        store.read_shard(ds, k, manifest["shards"][str(k)], manifest)
    with pytest.raises(store.ManifestError, match="different args"):
        gen.generate(ds, gen.GenConfig(**base, relabel_with="model/checkpoints/stage12"), workers=1, progress=False)
