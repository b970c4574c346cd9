"""The episode store: round trips, checksums, corrupt shards, schema versions, no pickle.

Uses synthetic episodes (no env needed); `make_dataset` is shared with test_data_loader.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from data import store
from data.loader import CotrainLoader
from langtable.tasks import Task

HW = (24, 32)
NAMES = ["red_moon", "blue_cube", "green_star"]
FAMILIES = ("block2block", "separate")


def synthetic_episode(i: int, seed: int = 0, solved: bool | None = None) -> store.Episode:
    """Episode i: T in 3..12 steps, frames with a moving square, unique instruction "task i"."""
    rng = np.random.default_rng([seed, i])
    T = int(rng.integers(3, 13))
    solved = bool(rng.random() < 0.8) if solved is None else solved
    frames = np.full((T + 1, *HW, 3), 230, np.uint8)
    eff = (np.cumsum(rng.uniform(-0.01, 0.01, (T + 1, 2)), axis=0) + [0.37, 0.0]).astype(np.float32)
    for t in range(T + 1):
        r, c = int(3 + 15 * t / (T + 1)), int(rng.integers(0, HW[1] - 6))
        cv2.rectangle(frames[t], (c, r), (c + 5, r + 5), (int(rng.integers(256)), 40, 200), -1)
        frames[t, 0, 0] = (i % 256, t % 256, 7)  # make every frame unique
    flags = np.zeros(T + 1, bool)
    flags[-1] = solved
    poses = rng.normal(size=(T + 1, 3, 3)).astype(np.float32)
    instruction = f"push task {i}" + (f" s{seed}" if seed else "")
    start = tuple(float(v) for v in poses[0, 1, :2])  # block2block: the target's start
    task = Task(FAMILIES[i % 2], NAMES[0], instruction, start if i % 2 == 0 else (0.4, 0.1),
                *((NAMES[1], None, start) if i % 2 == 0 else ()))
    return store.Episode(
        index=i, seed=1000 + i, family=FAMILIES[i % 2], instruction=instruction, success=solved,
        frames=frames, action=rng.integers(-10, 11, (T, 2)).astype(np.int8), effector=eff,
        effector_target=eff + np.float32(0.001), success_flags=flags, names=NAMES,
        poses=poses, initial_state={"version": 1, "step": 0, "i": i}, task=task.to_dict(),
    )


def make_dataset(root: Path, episodes: int = 60, shard_size: int = 10, seed: int = 0, edit=None) -> dict:
    """A complete synthetic dataset in the store's format (manifest + shards); edit(episode) ->
    episode changes each one before it is written."""
    args = {"episodes": episodes, "tasks": list(FAMILIES), "blocks": "block8", "seed": seed,
            "keep_failed": True, "noise": 0.0, "obs_size": list(HW), "max_steps": 200,
            "relabel_with": None, "shard_size": shard_size}
    manifest = store.new_manifest(args, {"kwargs": {}}, {"langtable": "test", "git_commit": None})
    store.write_manifest(root, manifest)
    entries = {}
    for k in range(store.num_shards(args)):
        a, b = store.shard_range(args, k)
        eps = [(edit or (lambda e: e))(synthetic_episode(i, seed)) for i in range(a, b)]
        entries[k] = store.write_shard(root, k, (a, b), eps, manifest["fingerprint"])
    return store.add_shards(root, entries)


def test_shard_round_trip_is_lossless(tmp_path):
    eps = [synthetic_episode(i) for i in range(5)]
    entry = store.write_shard(tmp_path, 0, (0, 5), eps, "fp")
    shard = store.read_shard(tmp_path, 0, entry)
    assert entry["stored"] == 5 and entry["frames"] == sum(e.length + 1 for e in eps)
    for e, ep in enumerate(eps):
        back = shard.episode(e)
        np.testing.assert_array_equal(back.frames, ep.frames)
        np.testing.assert_array_equal(back.action, ep.action)
        np.testing.assert_array_equal(back.effector, ep.effector)
        np.testing.assert_array_equal(back.success_flags, ep.success_flags)
        np.testing.assert_array_equal(back.poses, ep.poses)
        assert (back.instruction, back.family, back.names, back.initial_state) == (
            ep.instruction, ep.family, ep.names, ep.initial_state)
        assert back.action.dtype == np.int8 and back.effector.dtype == np.float32


def test_no_pickle_anywhere(tmp_path):
    make_dataset(tmp_path, episodes=12, shard_size=6)
    json.loads((tmp_path / store.MANIFEST).read_text())
    for p in sorted((tmp_path / store.SHARD_DIR).glob("*.npz")):
        with np.load(p, allow_pickle=False) as z:
            for name in z.files:
                assert z[name].dtype != object, (p, name)


def test_truncated_shard_names_shard_and_command(tmp_path):
    make_dataset(tmp_path, episodes=40, shard_size=10)
    p = store.shard_path(tmp_path, 2)
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(store.CorruptShardError, match=r"shard-00002\.npz.*truncated.*langtable generate.*--shards 2:3"):
        CotrainLoader(tmp_path, {"action": 1.0}, 4, seed=0)
    with pytest.warns(UserWarning, match="skipping.*shard-00002"):
        loader = CotrainLoader(tmp_path, {"action": 1.0}, 4, seed=0, skip_corrupt=True)
    assert (0, 2) not in loader.shards
    next(loader)
    loader.close()


def test_checksum_failure_raises_or_skips(tmp_path):
    make_dataset(tmp_path, episodes=20, shard_size=10)
    p = store.shard_path(tmp_path, 1)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    p.write_bytes(bytes(data))
    with pytest.raises(store.CorruptShardError, match=r"shard-00001\.npz fails its sha256.*--shards 1:2"):
        store.read_shard(tmp_path, 1, json.loads((tmp_path / store.MANIFEST).read_text())["shards"]["1"],
                         store.load_manifest(tmp_path))
    kw = {"weights": {"position": 1.0}, "batch_size": 8, "seed": 0, "pool_shards": 1, "prefetch": False}
    loader = CotrainLoader(tmp_path, **kw)
    with pytest.raises(store.CorruptShardError, match="shard-00001"):
        for _ in range(60):  # the stream reaches shard 1 within its first epoch
            next(loader)
    loader = CotrainLoader(tmp_path, **kw, skip_corrupt=True)
    with pytest.warns(UserWarning, match="skipping.*shard-00001"):
        for _ in range(60):
            next(loader)


def test_unreadable_shard_without_manifest_entry(tmp_path):
    store.atomic_write(store.shard_path(tmp_path, 0), b"not a zip file")
    with pytest.raises(store.CorruptShardError, match="shard-00000.npz cannot be read"):
        store.read_shard(tmp_path, 0)
    assert zipfile.is_zipfile(store.shard_path(tmp_path, 0)) is False


def test_other_schema_version_is_refused(tmp_path):
    make_dataset(tmp_path, episodes=10, shard_size=10)
    m = json.loads((tmp_path / store.MANIFEST).read_text())
    m["schema"] = store.SCHEMA_VERSION + 1
    (tmp_path / store.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(store.ManifestError, match=rf"schema version {store.SCHEMA_VERSION + 1}.*schema version {store.SCHEMA_VERSION}"):
        CotrainLoader(tmp_path, {"action": 1.0}, 4, seed=0)


def test_missing_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="langtable generate"):
        store.load_manifest(tmp_path)
    from model.policy import DEFAULT_CHECKPOINT  # a policy export named as --data: said so

    with pytest.raises(store.ManifestError, match="is a policy export .* not a dataset"):
        store.load_manifest(DEFAULT_CHECKPOINT)


def test_atomic_write_leaves_no_temp_files(tmp_path):
    make_dataset(tmp_path, episodes=20, shard_size=10)
    leftovers = [p.name for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    c = store.load_manifest(tmp_path)["counts"]
    assert c["shards_done"] == c["shards_total"] == 2 and c["episodes_stored"] == 20


def test_same_episodes_give_the_same_shard_bytes():
    eps = [synthetic_episode(i) for i in range(3)]
    a = store.pack_shard(0, (0, 3), eps, "fp")
    b = store.pack_shard(0, (0, 3), [synthetic_episode(i) for i in range(3)], "fp")
    assert a == b  # fixed zip timestamps: identical sha256 across processes and machines


def test_incomplete_dataset_warns_with_the_command(tmp_path):
    make_dataset(tmp_path, episodes=30, shard_size=10)
    m = json.loads((tmp_path / store.MANIFEST).read_text())
    del m["shards"]["2"]
    m["counts"] = store.summarize(m)  # as an interrupted generation leaves it
    (tmp_path / store.MANIFEST).write_text(json.dumps(m))
    with pytest.warns(UserWarning, match=r"only 2 of 3 shards.*langtable generate --out"):
        loader = CotrainLoader(tmp_path, {"action": 1.0}, 4, seed=0, prefetch=False)
    assert loader.shards == [(0, 0), (0, 1)]


def test_written_files_follow_the_umask_not_mkstemps_0600(tmp_path):
    """A dataset on a shared machine is readable by whoever the umask lets read it."""
    import stat

    path = tmp_path / "f.json"
    for mask in (0o022, 0o077):
        old = os.umask(mask)
        try:
            store.atomic_write(path, b"{}")  # the umask at the write, not one read at import
        finally:
            os.umask(old)
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]  # no temp left


def test_a_zombie_writers_temp_is_stale(tmp_path):
    """A killed writer that nobody reaped still has a pid (os.kill(pid, 0) succeeds): its temp
    file is stale all the same."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    while not store._zombie(child.pid):  # exited, not yet waited for
        time.sleep(0.01)
    (tmp_path / store.SHARD_DIR).mkdir()
    dead = tmp_path / store.SHARD_DIR / f".shard-00001.npz.{child.pid}.abc.tmp"
    live = tmp_path / store.SHARD_DIR / f".shard-00002.npz.{os.getpid()}.abc.tmp"
    dead.write_text("x")
    live.write_text("x")
    assert store.remove_stale_temps(tmp_path) == [dead]
    assert live.exists()
    child.wait()
