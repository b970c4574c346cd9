"""The episode store: fixed-range shards of zlib-compressed frames and per-step arrays, plus a JSON manifest.

Layout of a dataset directory DIR:

    DIR/manifest.json           schema version, generation args, env config, code version,
                                counts, and {shard name: entry with sha256}; see `new_manifest`
    DIR/shards/shard-00000.npz  episodes [0, S), S = shard_size episode indices per shard
    DIR/shards/shard-00001.npz  episodes [S, 2S), ...

Shard k always holds the episode indices [k*S, (k+1)*S) (fewer stored when failed episodes are
dropped), so slices generated on different machines (`--shards a:b`) union to one dataset.

A shard is one .npz archive (no pickle; strings are UTF-8 JSON in a uint8 array):

    meta          uint8 (n,)  UTF-8 JSON (not a numpy str array: those are UTF-32, 4x larger) {"schema", "shard", "episodes": [start, stop], "fingerprint", "frame_shape",
                              "episodes_meta": [{"index", "seed", "family", "instruction",
                              "success", "length", "names", "initial_state", "task"}, ...]}
    frames_z      uint8 (B,)  all frames, each zlib.compress(rgb.tobytes(), 1) of an RGB uint8
                              (H, W, 3) frame (lossless), concatenated
    frame_offsets int64 (F+1,) frame f is frames_z[frame_offsets[f]:frame_offsets[f+1]]
    ep_offsets    int64 (E+1,) episode e owns frames [ep_offsets[e], ep_offsets[e+1]): T_e + 1
                              frames; its steps are [ep_offsets[e] - e, ep_offsets[e+1] - e - 1)
    action        int8 (N, 2)  label bins per step (oracle action; the DAgger label when relabelled)
    executed      float64 (N, 2) metres the env stepped; only in relabelled or noisy datasets
                              (otherwise the executed action is exactly codec.from_bins(action))
    effector      float32 (F, 2) effector position, metres, at each frame
    effector_target float32 (F, 2) effector target, metres
    success       bool (F,)   tasks.is_success at each frame
    poses         float32 (F, K, 3) (x, y, angle) of each object in `names` order (metres,
                              radians), NaN once it fell off; K = most objects of any episode

F = total frames, N = F - E steps. Frames are lossless because replay must be bit for bit.
Measured on env frames at 96 x 128 (37 KB raw), one core: zlib level 1 of the raw pixels gives
1.95 KB/frame, 73 us to encode, 45 us to decode; OpenCV PNG (level 1-3, default or RLE strategy)
2.3-2.7 KB, 220-430 us to encode, 90-150 us to decode (PNG's per-row filters buy nothing on
flat-shaded renders). Encoding is generation's largest single cost, decoding the loader's, so
raw zlib it is; JPEG was never needed (the size goal holds losslessly).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import secrets
import shlex
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from langtable import checks
from langtable.tasks import FAMILIES

SCHEMA_VERSION = 2  # 2: meta as UTF-8 bytes (1 stored it as a UTF-32 numpy str)
FORMAT = "langtable-episodes"
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
ZLIB_LEVEL = 1  # level 3: 2% smaller, same speed; level 6: 12% smaller, 2x slower to encode


class CorruptShardError(RuntimeError):
    """A shard is missing, truncated or fails its checksum; the message says how to regenerate it."""


class ManifestError(RuntimeError):
    """A manifest of another schema version or of different generation args."""


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.npz"


def shard_path(root: str | Path, k: int) -> Path:
    return Path(root) / SHARD_DIR / shard_name(k)


@dataclass
class Episode:
    """One stored episode of T steps. Arrays in metres/radians; frames RGB uint8."""

    index: int  # episode index in the dataset (its seed derives from (dataset seed, index))
    seed: int  # env reset seed
    family: str
    instruction: str
    success: bool  # the episode ended in success
    frames: np.ndarray  # uint8 (T+1, H, W, 3)
    action: np.ndarray  # int8 (T, 2) label bins
    effector: np.ndarray  # float32 (T+1, 2)
    effector_target: np.ndarray  # float32 (T+1, 2)
    success_flags: np.ndarray  # bool (T+1,)
    names: list[str]  # object names, creation order
    poses: np.ndarray  # float32 (T+1, len(names), 3), NaN when fallen
    initial_state: dict  # env.get_state() at reset, for replay
    task: dict = field(default_factory=dict)  # Task.to_dict()
    executed: np.ndarray | None = None  # float64 (T, 2) metres, relabelled or noisy datasets only

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


# ----------------------------------------------------------------------------- frames


def object_positions(xy: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    """One frame's stored poses (K, >=2) -> {name: centre (2,) float64 metres} of the on-table
    objects (fallen ones are NaN in the store and left out), as env.positions gives them live."""
    xy = np.asarray(xy)[:len(names), :2].astype(np.float64)
    return {n: xy[i] for i, n in enumerate(names) if not np.isnan(xy[i, 0])}


def encode_frame(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> compressed bytes as uint8 (n,)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    return np.frombuffer(zlib.compress(rgb.tobytes(), ZLIB_LEVEL), np.uint8)


def decode_frame(buf: np.ndarray, shape: tuple[int, int, int], out: np.ndarray | None = None) -> np.ndarray:
    """Compressed bytes uint8 (n,) -> RGB uint8 `shape` (H, W, 3), written into `out` when given.
    zlib releases the GIL, so a background thread decodes alongside the main one."""
    raw = zlib.decompress(buf)
    if len(raw) != shape[0] * shape[1] * shape[2]:
        raise ValueError(f"frame decodes to {len(raw)} bytes, expected {shape}")
    img = np.frombuffer(raw, np.uint8).reshape(shape)
    if out is None:
        return img.copy()
    out[...] = img
    return out


# ----------------------------------------------------------------------------- shards


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write bytes to a temporary name in the same directory, fsync, rename, fsync the directory.
    The file's mode is 0666 less the umask, as open() gives (mkstemp's 0600 would hide a
    dataset from the group)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:  # the writer's pid in the name tells remove_stale_temps whether it is alive
        tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def write_json(path: str | Path, obj) -> None:
    """`obj` as indented JSON, written with atomic_write (the project's JSON files: manifests,
    configs, eval results)."""
    atomic_write(Path(path), (json.dumps(obj, indent=1) + "\n").encode())


def _zombie(pid: int) -> bool:
    """Whether pid is a zombie (Linux /proc): dead, but not yet reaped. A worker killed with its
    parent is reparented, and a container's init may never reap it."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def writer_gone(pid: int) -> bool:
    """Whether the process that wrote a temporary file (its pid, from the file's name) is gone:
    no such process, or a zombie. False for a live one, ours or another user's."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # a live process of another user
        return False
    return _zombie(pid)


def remove_stale_temps(root: str | Path) -> list[Path]:
    """Delete temporary files left by killed writers (their pid, in the name, is gone)."""
    removed = []
    for p in [*Path(root).glob(".*.tmp"), *(Path(root) / SHARD_DIR).glob(".*.tmp")]:
        try:
            gone = writer_gone(int(p.name.split(".")[-3]))
        except (ValueError, IndexError):
            continue  # not ours
        if gone:
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def json_array(obj) -> np.ndarray:
    """JSON-able object -> UTF-8 bytes as uint8 (n,)."""
    return np.frombuffer(json.dumps(obj, separators=(",", ":")).encode(), np.uint8)


def array_json(a: np.ndarray):
    """The inverse of json_array."""
    return json.loads(a.tobytes().decode())


def pack_shard(k: int, episode_range: tuple[int, int], episodes: list[Episode], fingerprint: str) -> bytes:
    """Episodes -> the bytes of one shard archive (see the module docstring)."""
    blobs, meta = [], []
    ep_offsets = [0]
    for ep in episodes:
        if ep.frames.shape[0] != ep.length + 1:
            raise ValueError(f"episode {ep.index}: {ep.frames.shape[0]} frames for {ep.length} steps")
        blobs += [encode_frame(f) for f in ep.frames]
        ep_offsets.append(ep_offsets[-1] + ep.length + 1)
        meta.append({
            "index": ep.index, "seed": ep.seed, "family": ep.family, "instruction": ep.instruction,
            "success": bool(ep.success), "length": ep.length, "names": list(ep.names),
            "initial_state": ep.initial_state, "task": ep.task,
        })
    sizes = np.array([0] + [p.size for p in blobs], dtype=np.int64)
    shapes = {tuple(ep.frames.shape[1:]) for ep in episodes}
    if len(shapes) > 1:
        raise ValueError(f"episodes of one shard must share a frame shape, got {sorted(shapes)}")
    n_obj = max([len(ep.names) for ep in episodes], default=0)

    def cat(key: str, shape: tuple, dtype) -> np.ndarray:
        parts = [np.asarray(getattr(ep, key), dtype=dtype).reshape(-1, *shape) for ep in episodes]
        return np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)

    poses = np.full((int(ep_offsets[-1]), n_obj, 3), np.nan, np.float32)
    for ep, start in zip(episodes, ep_offsets, strict=False):
        poses[start:start + ep.length + 1, :len(ep.names)] = ep.poses
    arrays = {
        "meta": json_array({
            "schema": SCHEMA_VERSION, "shard": k, "episodes": list(episode_range),
            "fingerprint": fingerprint, "frame_shape": list(shapes.pop()) if shapes else None,
            "episodes_meta": meta,
        }),
        "frames_z": np.concatenate(blobs) if blobs else np.zeros(0, np.uint8),
        "frame_offsets": np.cumsum(sizes),
        "ep_offsets": np.array(ep_offsets, dtype=np.int64),
        "action": cat("action", (2,), np.int8),
        "effector": cat("effector", (2,), np.float32),
        "effector_target": cat("effector_target", (2,), np.float32),
        "success": cat("success_flags", (), bool).reshape(-1),
        "poses": poses,
    }
    if any(ep.executed is not None for ep in episodes):
        arrays["executed"] = cat("executed", (2,), np.float64)
    return npz_bytes(arrays)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An .npz archive (np.load reads it) with fixed zip timestamps, so the same arrays give the
    same bytes (and sha256) in any process on any machine. Stored, not deflated: the frame payload
    is already compressed."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def write_shard(root: str | Path, k: int, episode_range: tuple[int, int], episodes: list[Episode],
                fingerprint: str) -> dict:
    """Write shard k atomically; returns its manifest entry (sha256, sizes, counts)."""
    data = pack_shard(k, episode_range, episodes, fingerprint)
    atomic_write(shard_path(root, k), data)
    return shard_entry(k, episode_range, data, [_ep_summary(ep) for ep in episodes])


def _ep_summary(ep: Episode) -> dict:
    return {"family": ep.family, "success": bool(ep.success), "length": ep.length}


def shard_entry(k: int, episode_range: tuple[int, int], data: bytes, summaries: list[dict]) -> dict:
    families: dict[str, int] = {}
    for s in summaries:
        families[s["family"]] = families.get(s["family"], 0) + 1
    return {
        "file": f"{SHARD_DIR}/{shard_name(k)}", "episodes": list(episode_range),
        "stored": len(summaries), "successes": sum(s["success"] for s in summaries),
        "steps": sum(s["length"] for s in summaries),
        "frames": sum(s["length"] + 1 for s in summaries),
        "families": families, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
    }


@dataclass
class Shard:
    """A loaded shard: its arrays (see module docstring) and the parsed meta JSON."""

    path: Path
    meta: dict
    arrays: dict[str, np.ndarray]

    @property
    def episodes_meta(self) -> list[dict]:
        return self.meta["episodes_meta"]

    def frame_range(self, e: int) -> tuple[int, int]:
        off = self.arrays["ep_offsets"]
        return int(off[e]), int(off[e + 1])

    def step_range(self, e: int) -> tuple[int, int]:
        a, b = self.frame_range(e)
        return a - e, b - e - 1

    def decode(self, frames: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Decode shard-local frame indices (n,) -> uint8 (n, H, W, 3) (into `out` if given)."""
        blob, off = self.arrays["frames_z"], self.arrays["frame_offsets"]
        shape = tuple(self.meta["frame_shape"] or (0, 0, 3))
        frames = np.asarray(frames, dtype=np.int64)
        if out is None:
            out = np.empty((len(frames), *shape), np.uint8)
        for i, f in enumerate(frames.tolist()):
            try:
                decode_frame(blob[off[f]:off[f + 1]], shape, out[i])
            except (zlib.error, ValueError) as e:
                raise CorruptShardError(f"shard {self.path}: frame {f} does not decode ({e})") from e
        return out

    def episode(self, e: int) -> Episode:
        """Shard-local episode e, frames decoded."""
        m = self.episodes_meta[e]
        fa, fb = self.frame_range(e)
        sa, sb = self.step_range(e)
        a = self.arrays
        executed = a["executed"][sa:sb] if "executed" in a else None
        return Episode(
            index=m["index"], seed=m["seed"], family=m["family"], instruction=m["instruction"],
            success=m["success"], frames=self.decode(np.arange(fa, fb)), action=a["action"][sa:sb],
            effector=a["effector"][fa:fb], effector_target=a["effector_target"][fa:fb],
            success_flags=a["success"][fa:fb], names=m["names"],
            poses=a["poses"][fa:fb, :len(m["names"])], initial_state=m["initial_state"],
            task=m["task"], executed=executed,
        )


def regenerate_hint(root: str | Path, k: int, manifest: dict | None) -> str:
    """The shell command that regenerates shard k of this dataset."""
    path = shard_path(root, k)
    if manifest is None or "args" not in manifest:
        return f"delete {path} and rerun the `langtable generate` command that made {root}"
    cmd = generate_command(manifest["args"], root, shards=(k, k + 1))
    return f"regenerate it with: rm -f {shlex.quote(str(path))} && {cmd}"


def generate_command(args: dict, root: str | Path, shards: tuple[int, int] | None = None) -> str:
    """The `langtable generate` command line of a manifest's args (`--workers` left out)."""
    parts = ["langtable", "generate", "--out", str(root), "--episodes", str(args["episodes"]),
             "--tasks", "all" if tuple(args["tasks"]) == FAMILIES else ",".join(args["tasks"]), "--blocks", args["blocks"], "--seed", str(args["seed"]),
             "--obs-size", "x".join(map(str, args["obs_size"])), "--noise", repr(args["noise"]),
             "--max-steps", str(args["max_steps"]), "--shard-size", str(args["shard_size"])]
    if args.get("keep_failed"):
        parts.append("--keep-failed")
    if args.get("relabel_with"):
        parts += ["--relabel-with", args["relabel_with"]]
        if args["relabel_with"] not in ("oracle", "random"):  # explicit: an export's default may change
            parts += ["--relabel-escape", repr(float(args.get("relabel_escape", 0.0)))]
    if args.get("relabel_beta"):
        parts += ["--relabel-beta", repr(args["relabel_beta"])]
    if args.get("label_with"):
        parts += ["--label-with", args["label_with"]]
    if shards is not None:
        parts += ["--shards", f"{shards[0]}:{shards[1]}"]
    return shlex.join(parts)


def read_shard(root: str | Path, k: int, entry: dict | None = None, manifest: dict | None = None) -> Shard:
    """Load shard k, checking its sha256 against `entry`; CorruptShardError names the fix."""
    path = shard_path(root, k)
    hint = regenerate_hint(root, k, manifest)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CorruptShardError(f"shard {path} is missing; {hint}") from None
    if entry is not None:
        if len(data) != entry["bytes"]:
            raise CorruptShardError(
                f"shard {path} is truncated or altered: {len(data)} bytes, manifest says {entry['bytes']}; {hint}")
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise CorruptShardError(f"shard {path} fails its sha256 checksum ({digest[:12]}... != "
                                    f"{entry['sha256'][:12]}...); {hint}")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        meta = array_json(arrays.pop("meta"))
    except Exception as e:  # zipfile/npy/JSON errors of a damaged file
        raise CorruptShardError(f"shard {path} cannot be read ({type(e).__name__}: {e}); {hint}") from e
    if meta.get("schema") != SCHEMA_VERSION:
        raise ManifestError(f"shard {path} has schema version {meta.get('schema')}, this code reads "
                            f"version {SCHEMA_VERSION}; regenerate the dataset with this code")
    if entry is not None and entry.get("stored") != len(meta.get("episodes_meta", ())):
        raise CorruptShardError(f"shard {path} holds {len(meta.get('episodes_meta', ()))} episodes, its manifest "
                                f"entry says {entry.get('stored')} (an edited manifest); {hint}")
    if manifest is not None:  # a shard of another dataset (or another slot) copied in
        want = {"fingerprint": manifest["fingerprint"], "shard": k,
                "episodes": list(shard_range(manifest["args"], k)),
                "frame_shape": [*manifest["args"]["obs_size"], 3]}
        got = {key: meta.get(key) for key in want}
        if got["frame_shape"] is None:  # a shard whose episodes were all dropped holds no frames
            got["frame_shape"] = want["frame_shape"]
        if got != want:
            bad = {key: (got[key], want[key]) for key in want if got[key] != want[key]}
            raise CorruptShardError(f"shard {path} is not this dataset's shard {k} (its meta vs the "
                                    f"manifest's: {bad}); {hint}")
    return Shard(path=path, meta=meta, arrays=arrays)


# ----------------------------------------------------------------------------- manifest


def manifest_path(root: str | Path) -> Path:
    return Path(root) / MANIFEST


NOT_A_DATASET = ("config.json", "params.msgpack", "state_bc.json", "ckpt", "results.json", "episodes.jsonl")


def check_dataset_folder(root: str | Path) -> None:
    """ValueError when `root` holds a run, a policy or an evaluation (NOT_A_DATASET), which a
    dataset written into it would mix with: a --out named by mistake."""
    found = [n for n in NOT_A_DATASET if (Path(root) / n).exists()]
    if found:
        raise ValueError(f"{root} holds {', '.join(found)}: it is a run, policy or evaluation folder, not a "
                         "dataset; give a new --out")


def load_manifest(root: str | Path) -> dict:
    """Read and schema-check DIR/manifest.json."""
    path = manifest_path(root)
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {root}: {path} does not exist (make one with `langtable generate`)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ManifestError(f"manifest {path} is not valid JSON: {e}") from e
    check_schema(manifest, path)
    return manifest


def check_schema(manifest: dict, path: str | Path) -> None:
    if not isinstance(manifest, dict):
        raise ManifestError(f"manifest {path} is not a JSON object (got {type(manifest).__name__})")
    if "format" not in manifest and "dtype" in manifest and "sha256" in manifest:
        raise ManifestError(f"{Path(path).parent} is a policy export (its manifest.json pins weights), not a "
                            "dataset: give a folder made by `langtable generate`")
    if manifest.get("format") != FORMAT or manifest.get("schema") != SCHEMA_VERSION:
        raise ManifestError(
            f"manifest {path} has format {manifest.get('format')!r} schema version "
            f"{manifest.get('schema')!r}; this code reads {FORMAT!r} schema version {SCHEMA_VERSION}. "
            "Regenerate the dataset with this code (or use the code version named in the manifest).")
    # the fields readers index, with their types: an edited manifest is refused here, by name,
    # rather than met as a KeyError in one tool or trusted as counts in another
    args = manifest.get("args")
    if not isinstance(args, dict):
        raise ManifestError(f"manifest {path}: 'args' is missing or not an object")
    for key, low in (("episodes", 1), ("shard_size", 1), ("seed", 0), ("max_steps", 1)):
        try:
            checks.integer(f"manifest {path}: args.{key}", args.get(key), low)
        except ValueError as e:
            raise ManifestError(str(e)) from None
    size = args.get("obs_size")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ManifestError(f"manifest {path}: args.obs_size must be [height, width] pixels, got {size!r}")
    if manifest.get("fingerprint") != fingerprint(args):
        raise ManifestError(f"manifest {path}: its fingerprint does not match its args (an edited manifest)")
    shards = manifest.get("shards")
    if not isinstance(shards, dict):
        raise ManifestError(f"manifest {path}: 'shards' is missing or not an object")
    n = num_shards(args)
    for k, e in shards.items():
        if not (k.isdigit() and int(k) < n and str(int(k)) == k):
            raise ManifestError(f"manifest {path}: shard key {k!r} is not one of this dataset's 0..{n - 1}")
        if not (isinstance(e, dict) and isinstance(e.get("sha256"), str)
                and all(isinstance(e.get(f), int) and not isinstance(e.get(f), bool) and e[f] >= 0
                        for f in ("bytes", "stored", "successes", "steps", "frames"))):
            raise ManifestError(f"manifest {path}: shard {k}'s entry lacks or mistypes sha256, bytes, "
                                "stored, successes, steps or frames")
        fams = e.get("families")
        if not (isinstance(fams, dict) and all(f in FAMILIES and isinstance(c, int) and not isinstance(c, bool)
                                               and c >= 0 for f, c in fams.items())):
            raise ManifestError(f"manifest {path}: shard {k}'s families must map family names to counts, got {fams!r}")
        want = {"episodes": list(shard_range(args, int(k))), "file": f"{SHARD_DIR}/{shard_name(int(k))}"}
        if (got := {f: e.get(f) for f in want}) != want:
            raise ManifestError(f"manifest {path}: shard {k}'s entry says {got}, but shard {k} of these args "
                                f"is {want} (an edited manifest)")
    if manifest.get("num_shards") != n:
        raise ManifestError(f"manifest {path}: num_shards is {manifest.get('num_shards')!r}, but its args "
                            f"make {n} shards (an edited manifest)")
    # counts are derived (recomputed from the entries at every write), and read from here on:
    # ones that differ were edited, or the entries were (a hand-made subset), so they are redone
    counts = summarize(manifest)
    if manifest.get("counts") != counts:
        warnings.warn(f"manifest {path}: its counts do not match its shard entries (an edited manifest?); "
                      "using the counts of the entries, against which every shard is checked", stacklevel=3)
        manifest["counts"] = counts


def fingerprint(args: dict) -> str:
    """A short hash of the content-determining generation args."""
    return hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:16]


def num_shards(args: dict) -> int:
    return -(-args["episodes"] // args["shard_size"])


def shard_range(args: dict, k: int) -> tuple[int, int]:
    """Episode indices [start, stop) of shard k."""
    s = args["shard_size"]
    return k * s, min((k + 1) * s, args["episodes"])


def new_manifest(args: dict, env_config: dict, code_version: dict) -> dict:
    return {
        "format": FORMAT, "schema": SCHEMA_VERSION, "args": args, "fingerprint": fingerprint(args),
        "env_config": env_config, "code_version": code_version,
        "seeds": {"seed": args["seed"], "episode_seed": "np.random.SeedSequence(seed, spawn_key=(episode, j)); "
                  "j=0 env reset seed, j=1 oracle noise seed, j=2 task family, j=3 relabel policy"},
        "num_shards": num_shards(args), "counts": {}, "shards": {},
    }


def summarize(manifest: dict) -> dict:
    """Totals over the manifest's shards (recomputed, never trusted from an old write)."""
    shards = manifest["shards"].values()
    families: dict[str, int] = {}
    for e in shards:
        for f, n in e["families"].items():
            families[f] = families.get(f, 0) + n
    done = [shard_range(manifest["args"], int(k)) for k in manifest["shards"]]
    return {
        "shards_done": len(manifest["shards"]), "shards_total": manifest["num_shards"],
        "episodes_attempted": sum(b - a for a, b in done), "episodes_total": manifest["args"]["episodes"],
        "episodes_stored": sum(e["stored"] for e in shards), "successes": sum(e["successes"] for e in shards),
        "steps": sum(e["steps"] for e in shards), "frames": sum(e["frames"] for e in shards),
        "bytes": sum(e["bytes"] for e in shards), "families": dict(sorted(families.items())),
    }


@contextlib.contextmanager
def manifest_lock(root: str | Path):
    """Exclusive lock for read-modify-write of the manifest (several generators, one directory)."""
    Path(root).mkdir(parents=True, exist_ok=True)
    with open(Path(root) / ".manifest.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def write_manifest(root: str | Path, manifest: dict) -> dict:
    """Refresh `counts`, sort the shard entries and write atomically; returns the manifest."""
    manifest["shards"] = dict(sorted(manifest["shards"].items(), key=lambda kv: int(kv[0])))
    manifest["counts"] = summarize(manifest)
    write_json(manifest_path(root), manifest)
    return manifest


def add_shards(root: str | Path, entries: dict[int, dict]) -> dict:
    """Merge shard entries into the on-disk manifest under the lock; returns the new manifest."""
    with manifest_lock(root):
        manifest = load_manifest(root)
        for k, e in entries.items():
            manifest["shards"][str(k)] = e
        write_manifest(root, manifest)
    return manifest
