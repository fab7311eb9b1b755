"""Video files, image folders/globs and side-by-side videos → timestamped frames, one stream each.

Each source is a context manager and an iterator of `TimedFrame`s; it releases its capture in
`close()` (also on `__exit__`). Corrupt frames are skipped and counted in `skipped`, not fatal.
What a path names (a folder, a glob, one image or a video) is `input_kind`'s rule, for every
reader of files in the project.
"""

from __future__ import annotations

import glob
import logging
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from pipeline.core.errors import SourceError
from pipeline.core.kernels import KERNELS
from pipeline.core.textfiles import MiB, read_text

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
GLOB_CHARACTERS = "*?["
MAX_TIMESTAMPS_BYTES = 256 * MiB  # about 12 million frames: days of video at 30 fps
MAX_TIME_NS = 2**63 - 1  # what an int64 nanosecond clock holds (the year 2262)
_MAX_CONSECUTIVE_BAD_READS = 25  # a video that fails this often in a row has ended, not hiccuped

InputKind = Literal["folder", "glob", "image", "video"]


def input_kind(spec: str | Path) -> InputKind:
    """What a file-system input names: `folder` (an existing directory), `glob` (a pattern with
    `*`, `?` or `[`), `image` (one file with an image suffix, `IMAGE_SUFFIXES`) or `video`
    (anything else, existing or not: the reader says what is wrong with it)."""
    text = str(spec)
    if Path(text).is_dir():
        return "folder"
    if any(ch in text for ch in GLOB_CHARACTERS):
        return "glob"
    if Path(text).suffix.lower() in IMAGE_SUFFIXES:
        return "image"
    return "video"


def image_files(spec: str | Path) -> list[Path]:
    """The images a folder, a glob or one image names, sorted by name (empty when there are none)."""
    text = str(spec)
    if input_kind(text) == "folder":
        candidates = list(Path(text).iterdir())
    else:
        candidates = [Path(p) for p in glob.glob(text)]
    return sorted(p for p in candidates if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def eye_size(names: list[str], sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """The size (w, h) of one eye's frames: two streams' common size, or half the width of one
    side-by-side stream. Streams of different sizes, or an odd side-by-side width, are a
    SourceError naming the stream."""
    if len(sizes) == 2 and sizes[0] != sizes[1]:
        (lw, lh), (rw, rh) = sizes
        raise SourceError(f"{names[1]}: frames are {rw}x{rh}, but {names[0]} frames are {lw}x{lh}")
    w, h = sizes[0]
    if len(sizes) == 1:
        if w % 2:
            raise SourceError(f"{names[0]}: side-by-side frames must have an even width, got {w}")
        w //= 2
    return w, h


@dataclass(frozen=True, slots=True, eq=False)
class TimedFrame:
    """One image of one stream: its position in the stream (corrupt frames included), its time
    (ns), BGR uint8 HxWx3; for live input, when it arrived (`time.monotonic()`)."""

    index: int
    timestamp_ns: int
    image: np.ndarray
    arrived_s: float | None = None


class FrameSource:
    """Base for sources: `name` for messages, `size` (w, h), `fps` (nominal, may be None),
    `frame_count` (as the container or folder says, None if unknown)."""

    name: str
    size: tuple[int, int]
    fps: float | None
    frame_count: int | None = None
    skipped: int = 0

    def __iter__(self) -> Iterator[TimedFrame]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_video(path: str) -> cv2.VideoCapture:
    """FFmpeg decoding on the reading thread alone; another backend if FFmpeg cannot open it.

    The reader already runs beside the pipeline's other threads, and FFmpeg's own decoding threads
    cost CPU to hand frames between them: a 1280x720 MPEG-4 frame took 1.1-1.5 ms of CPU on one
    thread against 1.7-2.1 ms with the default two."""
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
    if cap.isOpened():
        return cap
    cap.release()
    return cv2.VideoCapture(path)


class VideoSource(FrameSource):
    """A video file in any container OpenCV reads; times from a `<stem>.timestamps.txt` beside it
    (one per frame, as `record` writes) or else from the container's timestamps."""

    def __init__(self, path: str | Path, fps: float | None = None) -> None:
        self.name = str(path)
        if not Path(path).is_file():
            raise SourceError(f"{path}: no such video file")
        if not os.access(path, os.R_OK):
            raise SourceError(f"{path}: cannot read video file (permission denied)")
        self._cap = _open_video(str(path))
        if not self._cap.isOpened():
            raise SourceError(f"{path}: cannot open as a video (not a format OpenCV can decode)")
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise SourceError(f"{path}: video has no readable frames")
        self._first = first
        self.size = (first.shape[1], first.shape[0])
        container_fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps or (
            container_fps if container_fps and math.isfinite(container_fps) and container_fps > 0 else None
        )
        self._fixed_rate = fps is not None  # the user's --fps overrides the container's clock
        self._frame_count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = self._frame_count or None
        self.skipped = 0
        # `record` writes each frame's arrival time beside the video: those times, not the
        # container's nominal rate, are when the frames were taken
        sidecar = timestamps_sidecar(path)
        self.timestamps_file: Path | None = None
        self._times: list[int] | None = None
        if fps is None and sidecar.is_file():
            try:
                self._times = read_timestamps(sidecar, self._frame_count or None)
            except SourceError:
                self._cap.release()
                raise
            self.timestamps_file = sidecar
            if len(self._times) > 1 and self._times[-1] > self._times[0]:
                self.fps = (len(self._times) - 1) * 1e9 / (self._times[-1] - self._times[0])

    def _timestamp_ns(self, index: int, last_ns: int | None) -> int:
        if self._times:
            if index < len(self._times):
                return self._times[index]
            # more frames than the container counted: continue at the file's mean rate
            return self._times[-1] + int(round((index - len(self._times) + 1) * 1e9 / (self.fps or 30.0)))
        if not self._fixed_rate:
            msec = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            if math.isfinite(msec) and msec >= 0:
                t = int(round(msec * 1e6))
                if last_ns is None or t > last_ns:
                    return t
        # no usable container time: fall back to the nominal rate
        period = 1e9 / (self.fps or 30.0)
        return int(round(index * period))

    def __iter__(self) -> Iterator[TimedFrame]:
        index, last_ns, bad_run = 0, None, 0
        image: np.ndarray | None = self._first
        while True:
            if image is None:
                ok, image = KERNELS.timed("decode", self._cap.read)
                if not ok or image is None:
                    image = None
                    if (
                        self._frame_count
                        and index + self.skipped < self._frame_count
                        and bad_run < _MAX_CONSECUTIVE_BAD_READS
                    ):
                        bad_run += 1
                        self.skipped += 1
                        log.warning("%s: frame %d could not be decoded; skipped", self.name, index + self.skipped - 1)
                        continue
                    return
            bad_run = 0
            if (image.shape[1], image.shape[0]) != self.size:
                self.skipped += 1
                log.warning(
                    "%s: frame of size %dx%d in a %dx%d video; skipped",
                    self.name,
                    image.shape[1],
                    image.shape[0],
                    *self.size,
                )
                image = None
                continue
            position = index + self.skipped
            t = self._timestamp_ns(position, last_ns)
            last_ns = t
            yield TimedFrame(position, t, image)
            index += 1
            image = None

    def close(self) -> None:
        self._cap.release()


_DECIMAL_SECONDS = re.compile(r"(\d+)(?:\.(\d*))?$")


def _parse_time(text: str) -> int:
    """A timestamps.txt line: seconds as a number, or a KITTI-raw 'YYYY-MM-DD HH:MM:SS.fffffffff'."""
    text = text.strip()
    m = _DECIMAL_SECONDS.match(text)
    if m:  # exact: a float cannot hold epoch seconds to the nanosecond
        whole, frac = m.group(1), m.group(2) or ""
        return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    try:
        seconds = float(text)
    except ValueError:
        date, _, frac = text.partition(".")
        whole_date = datetime.strptime(date, "%Y-%m-%d %H:%M:%S")
        ns = int((frac + "000000000")[:9]) if frac else 0
        return int(whole_date.timestamp()) * 1_000_000_000 + ns
    return int(round(seconds * 1e9))


def read_timestamps(path: Path, count: int | None = None, what: str = "frames") -> list[int]:
    """A timestamps file, one time per frame and line (see `_parse_time`), as nanoseconds.

    With `count`, it must list at least that many frames (extra lines are ignored). Times must be
    in 0 .. 2**63 ns and never go backwards: the pairing trusts their order.
    """
    text = read_text(path, MAX_TIMESTAMPS_BYTES, SourceError, "timestamps file")
    lines = [(number, line) for number, line in enumerate(text.splitlines(), 1) if line.strip()]
    if count is not None and len(lines) < count:
        raise SourceError(f"{path}: {len(lines)} timestamps for {count} {what}")
    times: list[int] = []
    for number, line in lines if count is None else lines[:count]:
        try:
            t = _parse_time(line)
        except (ValueError, OverflowError) as e:
            raise SourceError(f"{path}:{number}: unreadable timestamp {line.strip()[:40]!r} ({e})") from None
        if not 0 <= t <= MAX_TIME_NS:
            raise SourceError(f"{path}:{number}: timestamp {line.strip()[:40]!r} out of range (0 .. year 2262)")
        if times and t < times[-1]:
            raise SourceError(f"{path}:{number}: timestamp {line.strip()[:40]!r} is earlier than the line before")
        times.append(t)
    return times


def timestamps_sidecar(video: str | Path) -> Path:
    """`DIR/left.avi` → `DIR/left.timestamps.txt`: the frame times `record` writes beside a video."""
    p = Path(video)
    return p.with_name(p.stem + ".timestamps.txt")


class ImageFolderSource(FrameSource):
    """A folder or glob of images, sorted by name; times from `timestamps.txt` beside them or `fps`."""

    def __init__(self, spec: str | Path, fps: float | None = None) -> None:
        self.name = str(spec)
        files = image_files(spec)
        if input_kind(spec) == "folder":
            folder = Path(spec)
        else:  # a glob: timestamps.txt is looked for beside the images it matches
            folder = files[0].parent if files else Path(spec).parent
        if not files:
            raise SourceError(f"{spec}: no images found (expected a folder or glob of {', '.join(IMAGE_SUFFIXES)})")
        self._files = files
        self.frame_count = len(files)
        self.skipped = 0
        self._times = self._timestamps(folder, len(files), fps)
        self.fps = fps
        if self.fps is None and len(self._times) > 1:
            self.fps = (len(self._times) - 1) * 1e9 / max(1, self._times[-1] - self._times[0])
        first = self._read(files[0])
        if first is None:
            raise SourceError(f"{files[0]}: cannot decode image")
        self.size = (first.shape[1], first.shape[0])

    def _timestamps(self, folder: Path, count: int, fps: float | None) -> list[int]:
        stamp_file = folder / "timestamps.txt"
        if fps is None and stamp_file.is_file():
            return read_timestamps(stamp_file, count, "images")
        if fps is None:
            raise SourceError(f"{folder}: image frames need a timestamps.txt beside them or a frame rate (fps)")
        return [int(round(i * 1e9 / fps)) for i in range(count)]

    @staticmethod
    def _read(path: Path) -> np.ndarray | None:
        image = KERNELS.timed("decode", cv2.imread, str(path), cv2.IMREAD_COLOR)
        return image

    def __iter__(self) -> Iterator[TimedFrame]:
        for position, (path, t) in enumerate(zip(self._files, self._times)):
            image = self._read(path)
            if image is None or (image.shape[1], image.shape[0]) != self.size:
                self.skipped += 1
                log.warning("%s: corrupt or wrongly sized image; skipped", path)
                continue
            yield TimedFrame(position, t, image)


def open_source(spec: str | Path, fps: float | None = None) -> FrameSource:
    """A video file, an image folder, or a glob of images (`input_kind`); one image is no stream."""
    kind = input_kind(spec)
    if kind in ("folder", "glob"):
        return ImageFolderSource(str(spec), fps)
    if kind == "image":
        raise SourceError(f"{spec}: a single image is not a stream; give its folder or a glob")
    return VideoSource(str(spec), fps)


class SideBySideSource:
    """One video with both eyes side by side (left half = left camera): hardware-paired frames."""

    def __init__(self, spec: str | Path, fps: float | None = None) -> None:
        self._inner = open_source(spec, fps)
        try:
            self.size = eye_size([str(spec)], [self._inner.size])
        except SourceError:
            self._inner.close()
            raise
        self.name = str(spec)
        self.fps = self._inner.fps
        self.frame_count = self._inner.frame_count

    @property
    def skipped(self) -> int:
        return self._inner.skipped

    def __iter__(self) -> Iterator[tuple[TimedFrame, TimedFrame]]:
        half = self.size[0]
        for f in self._inner:
            # views, not copies: the rectifier's remap reads them directly
            yield (
                TimedFrame(f.index, f.timestamp_ns, f.image[:, :half]),
                TimedFrame(f.index, f.timestamp_ns, f.image[:, half:]),
            )

    def close(self) -> None:
        self._inner.close()

    def __enter__(self) -> SideBySideSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
