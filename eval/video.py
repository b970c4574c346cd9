"""Headless rollout videos that play in a browser, grid videos and a small GIF.

MP4 is H.264 (yuv420p, moov atom first) through the ffmpeg binary that imageio-ffmpeg ships;
the pip OpenCV wheel can only write `mp4v` MP4, which browsers refuse, so OpenCV is used for
VP8 WebM only. Frames are uint8 RGB (H, W, 3). Every file is written under a temporary name and
renamed when complete, so a half-written video never carries the final name.
"""

from __future__ import annotations

import os
import secrets
import subprocess
from pathlib import Path

import cv2
import numpy as np

from data.store import writer_gone
from eval.rollout import EpisodeRecorder, EpisodeResult
from langtable.render import webm_writer, wrap_text

FPS = 10  # the env's control rate: one frame per step plays in real time
MAX_WIDTH = 480  # pixels; larger render frames are scaled down
BANNER_LINES = 2  # instruction lines under the frame (every frame of a video has the same size)
GREEN, RED, WHITE, GREY = (60, 200, 90), (230, 70, 70), (255, 255, 255), (190, 190, 190)


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad (H, W, 3) to even H and W: yuv420p subsamples chroma by 2 on both axes."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") if h % 2 or w % 2 else frame


def _tmp(path: Path) -> Path:
    """A temporary name beside path, unique to this writer (two writers of one path never share
    one), keeping the suffix that the encoders read. Temporaries of this path left by killed
    writers (their pid, in the name, gone) are removed first."""
    for old in path.parent.glob(f".{path.stem}.*.tmp{path.suffix}"):
        # ".STEM.PID.TOKEN.tmp.SUFFIX", read from the end: another path's stem may hold dots
        parts = old.name[:-len(".tmp" + path.suffix)].rsplit(".", 2)
        if len(parts) == 3 and parts[0] == f".{path.stem}" and parts[1].isdigit() and writer_gone(int(parts[1])):
            old.unlink(missing_ok=True)
    return path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")


class VideoWriter:
    """Streams frames to `path` (.mp4: H.264 via ffmpeg; .webm: VP8 via OpenCV).

    The frame size is fixed by the first frame. `close()` finishes the file and renames it into
    place; `abort()` removes it. Use as a context manager.
    """

    def __init__(self, path: str | Path, fps: float = FPS):
        self.path = Path(path)
        if self.path.suffix not in (".mp4", ".webm"):
            raise ValueError(f"video path must end in .mp4 or .webm, got {str(path)!r}")
        self.fps = float(fps)
        self.frames = 0
        self._size: tuple[int, int] | None = None  # (H, W)
        self._proc: subprocess.Popen | None = None
        self._cv: cv2.VideoWriter | None = None
        self._tmp = _tmp(self.path)

    def _open(self, h: int, w: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix == ".mp4":
            import imageio_ffmpeg

            cmd = [
                imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error",
                "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{self.fps:g}", "-i", "-",
                "-an", "-c:v", "libx264", "-preset", "veryfast", "-crf", "23", "-threads", "1",
                "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", str(self._tmp),
            ]
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        else:
            self._cv = webm_writer(self._tmp, self.fps, (w, h))
        self._size = (h, w)

    def write(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if frame.ndim != 3 or frame.shape[2] != 3:  # before the padding, which needs three axes
            raise ValueError(f"frames must be RGB (H, W, 3), got shape {frame.shape}")
        frame = _even(frame)
        if self._size is None:
            self._open(*frame.shape[:2])
        elif frame.shape[:2] != self._size:
            raise ValueError(f"frame size {frame.shape[:2]} differs from the video's {self._size}")
        if self._proc is not None:
            self._proc.stdin.write(frame.tobytes())
        else:
            self._cv.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> Path:
        if self._size is None:
            raise ValueError(f"no frames written to {str(self.path)!r}")
        if self._proc is not None:
            _, err = self._proc.communicate()
            if self._proc.returncode != 0:
                self._tmp.unlink(missing_ok=True)
                raise RuntimeError(f"ffmpeg failed writing {str(self.path)!r}: {err.decode(errors='replace')}")
            self._proc = None
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_video(path: str | Path, frames, fps: float = FPS) -> Path:
    """Write a sequence of RGB frames (H, W, 3) to `path` (.mp4 or .webm)."""
    with VideoWriter(path, fps) as w:
        for f in frames:
            w.write(f)
    return Path(path)


def read_video(path: str | Path) -> list[np.ndarray]:
    """Decode a video back to RGB frames (OpenCV), e.g. to check what was written."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"cannot open video {str(path)!r}")
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


def annotate(frame: np.ndarray, instruction: str, status: str, color=WHITE) -> np.ndarray:
    """The frame (scaled to at most MAX_WIDTH) above a dark banner with the instruction (if not
    "") and a status line (the step's action, or the outcome in `color`)."""
    frame = np.asarray(frame, dtype=np.uint8)
    h, w = frame.shape[:2]
    if w > MAX_WIDTH:
        frame = cv2.resize(frame, (MAX_WIDTH, round(h * MAX_WIDTH / w)), interpolation=cv2.INTER_AREA)
        h, w = frame.shape[:2]
    scale = max(0.35, min(0.6, w / 800))
    line_h = int(28 * scale) + 6
    lines = wrap_text(instruction, w - 12, scale)[:BANNER_LINES]
    rows = BANNER_LINES if instruction else 0  # the height depends on nothing but `instruction` given
    banner = np.full((line_h * (rows + 1) + 6, w, 3), 24, dtype=np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(banner, line, (6, line_h * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, GREY, 1, cv2.LINE_AA)
    cv2.putText(banner, status, (6, line_h * (rows + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)
    return np.concatenate([frame, banner], axis=0)


def outcome_text(result: EpisodeResult) -> tuple[str, tuple[int, int, int]]:
    if result.success:
        return f"SUCCESS in {result.steps} steps", GREEN
    why = f"; fell off: {', '.join(result.fallen)}" if result.fallen else ""
    return f"FAILED after {result.steps} steps{why}", RED


def thumbnail(frame: np.ndarray, width: int) -> np.ndarray:
    h, w = frame.shape[:2]
    return cv2.resize(frame, (width, max(2, round(h * width / w))), interpolation=cv2.INTER_AREA)


class EpisodeVideo(EpisodeRecorder):
    """Films one episode: annotated frames streamed to `path` as the episode runs.

    Each frame shows the step index and the "X Y" action taken from it; the last frame shows
    the outcome and is held for `hold_s` seconds. `instruction` is drawn too unless "" (the
    env's render() frames carry it already).
    """

    def __init__(self, path: str | Path, instruction: str = "", fps: float = FPS, hold_s: float = 1.0,
                 header: str = ""):
        self.path = Path(path)
        self.instruction = instruction
        self.header = header
        self.hold = max(1, round(hold_s * fps))
        self._writer = VideoWriter(self.path, fps)

    def step(self, frame: np.ndarray, action_text: str, t: int) -> None:
        self._writer.write(annotate(frame, self.instruction, f"{self.header}step {t}  action \"{action_text}\""))

    def finish(self, frame: np.ndarray, result: EpisodeResult) -> None:
        text, color = outcome_text(result)
        last = annotate(frame, self.instruction, self.header + text, color)
        for _ in range(self.hold):
            self._writer.write(last)
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


def grid_frames(clips: list[list[np.ndarray]], cols: int | None = None) -> list[np.ndarray]:
    """Tile clips (lists of (h, w, 3) frames) into one clip, row-major; shorter clips hold their
    last frame. Tiles of different sizes are padded to the largest."""
    clips = [c for c in clips if c]
    if not clips:
        raise ValueError("no clips to tile")
    cols = cols or int(np.ceil(np.sqrt(len(clips))))
    rows = int(np.ceil(len(clips) / cols))
    th = max(f.shape[0] for c in clips for f in c)
    tw = max(f.shape[1] for c in clips for f in c)
    length = max(len(c) for c in clips)
    out = []
    for t in range(length):
        canvas = np.zeros((rows * th, cols * tw, 3), dtype=np.uint8)
        for k, clip in enumerate(clips):
            f = clip[min(t, len(clip) - 1)]
            r, c = divmod(k, cols)
            canvas[r * th: r * th + f.shape[0], c * tw: c * tw + f.shape[1]] = f
        out.append(canvas)
    return out


def write_gif(path: str | Path, frames: list[np.ndarray], fps: float = 5.0, max_bytes: int = 2_000_000) -> Path:
    """A looping GIF (Pillow), shrunk until it is under `max_bytes`."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    frames = list(frames)
    scale = 1.0
    for _ in range(6):
        h, w = frames[0].shape[:2]
        size = (max(2, round(w * scale)), max(2, round(h * scale)))
        imgs = [Image.fromarray(f).resize(size, Image.Resampling.LANCZOS) if scale != 1.0 else Image.fromarray(f)
                for f in frames]
        # one palette for all frames keeps colours steady and the file small
        pal = imgs[len(imgs) // 2].quantize(colors=64, method=Image.Quantize.MEDIANCUT)
        q = [im.quantize(palette=pal, dither=Image.Dither.NONE) for im in imgs]
        q[0].save(tmp, save_all=True, append_images=q[1:], duration=round(1000 / fps), loop=0, optimize=True)
        if tmp.stat().st_size <= max_bytes:
            break
        scale *= 0.75
    os.replace(tmp, path)
    return path
