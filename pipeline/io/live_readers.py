"""The live reader threads, one per source: a camera or stream reopened with back-off, or a
recording played at its own speed; each stamps frames on arrival into a ring of the newest few.

Live specs: `cam:N` (a V4L2/USB device index), any URL OpenCV's FFmpeg opens (`rtsp://`,
`http://…` MJPEG, …), and GStreamer pipelines (strings with ` ! `) where OpenCV has GStreamer.
"""

from __future__ import annotations

import logging
import re
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.core.errors import SourceError
from pipeline.io.sources import FrameSource, TimedFrame, open_source

log = logging.getLogger(__name__)

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 5.0
RING_FRAMES = 4  # per camera: enough to pair two unsynchronised cameras, too few to grow a backlog
_CAM = re.compile(r"cam:(\d+)$")
_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://")


def is_live(spec: str) -> bool:
    """`cam:N`, a URL (`scheme://…`) or a GStreamer pipeline (`… ! …`)."""
    return bool(_CAM.match(spec) or _SCHEME.match(spec) or " ! " in spec)


@dataclass(frozen=True, slots=True)
class LiveClock:
    """Wall-clock nanoseconds that never jump: the wall time at start plus monotonic time since.

    Shared by the readers of one run, so two cameras' stamps compare directly; `stamp()` gives
    (timestamp_ns, arrived_s) with `arrived_s` on `time.monotonic()`'s clock.
    """

    wall_ns: int
    mono_ns: int

    @classmethod
    def start(cls) -> LiveClock:
        return cls(time.time_ns(), time.monotonic_ns())

    def stamp(self) -> tuple[int, float]:
        mono = time.monotonic_ns()
        return self.wall_ns + (mono - self.mono_ns), mono / 1e9


class LiveReader:
    """Base of the reader threads: the ring of newest frames, counters, state, back-off.

    Subclasses implement `_run()` and call `_push()` per frame. Ring access and the counters are
    guarded by the `cond` shared with the pairer, which `_push()` notifies.
    """

    def __init__(self, name: str, cond: threading.Condition, ring: int = RING_FRAMES) -> None:
        self.name = name
        self.ring = ring
        self.size: tuple[int, int] | None = None
        self.captured = self.taken = self.evicted = self.skipped = 0
        self.before_start = 0  # frames delivered before the consumer was ready (`set_start`)
        self.gaps_s: list[float] = []
        self.state = "connecting"  # connecting | live | lost | ended
        self._cond = cond
        self._frames: deque[TimedFrame] = deque()
        self._intervals: deque[float] = deque(maxlen=16)
        self._last_arrival: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._guarded_run, name=f"live:{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout_s: float = 3.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)  # a stream blocked in read() ends at its read timeout

    @property
    def period_s(self) -> float | None:
        """Median time between the last few arrivals (None until there are two)."""
        return statistics.median(self._intervals) if self._intervals else None

    @property
    def pending(self) -> int:
        return len(self._frames)

    def take(self) -> list[TimedFrame]:
        """Every frame in the ring, oldest first, removed from it. Call with `cond` held."""
        frames = list(self._frames)
        self._frames.clear()
        self.taken += len(frames)
        return frames

    def set_start(self) -> None:
        """Count from now: what came so far is `before_start`, and its ring is let go (stale by
        the time the consumer is ready). Call with `cond` held."""
        self.before_start += self.captured
        self._frames.clear()
        self.captured = self.taken = self.evicted = 0

    def _push(self, index: int, timestamp_ns: int, arrived_s: float, image: np.ndarray) -> None:
        size = (image.shape[1], image.shape[0])
        with self._cond:
            if self.size is None:
                self.size = size
            elif size != self.size:
                if not self.skipped:
                    log.warning("%s: frame of size %dx%d in a %dx%d stream; skipped", self.name, *size, *self.size)
                self.skipped += 1
                return
            self.captured += 1
            self._frames.append(TimedFrame(index, timestamp_ns, image, arrived_s))
            if len(self._frames) > self.ring:
                self._frames.popleft()
                self.evicted += 1
            if self._last_arrival is not None:
                self._intervals.append(arrived_s - self._last_arrival)
            self._last_arrival = arrived_s
            self.state = "live"
            self._cond.notify_all()

    def _set_state(self, state: str) -> None:
        with self._cond:
            self.state = state
            self._cond.notify_all()

    def _guarded_run(self) -> None:
        try:
            self._run()
        except Exception:  # noqa: BLE001 - a reader must not die silently; the pairer sees "ended"
            log.exception("%s: reader failed", self.name)
        finally:
            if self.state != "lost":
                self._set_state("ended")

    def _run(self) -> None:
        raise NotImplementedError


def _capture_args(spec: str, timeout_ms: int) -> tuple[int | str, int, list[int]]:
    """(what to open, backend, open params) for a live spec."""
    m = _CAM.match(spec)
    if m:
        return int(m.group(1)), cv2.CAP_ANY, []
    if " ! " in spec:
        return spec, cv2.CAP_GSTREAMER, []
    return (
        spec,
        cv2.CAP_FFMPEG,
        [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms],
    )


class CameraReader(LiveReader):
    """A camera or stream through `cv2.VideoCapture`, reopened with back-off when it stops."""

    def __init__(
        self,
        spec: str,
        clock: LiveClock,
        cond: threading.Condition,
        *,
        ring: int = RING_FRAMES,
        io_timeout_s: float = 5.0,
    ) -> None:
        if " ! " in spec and not cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
            raise SourceError(f"{spec}: this OpenCV build has no GStreamer backend; give a cam:N or a URL instead")
        super().__init__(spec, cond, ring)
        self.spec, self._clock = spec, clock
        self._target, self._backend, self._params = _capture_args(spec, int(io_timeout_s * 1000))

    def _open(self) -> cv2.VideoCapture | None:
        target = self._target  # a device index or a URL/pipeline: VideoCapture has an overload for each
        cap = (
            cv2.VideoCapture(target, self._backend, self._params)
            if isinstance(target, int)
            else cv2.VideoCapture(target, self._backend, self._params)
        )
        if cap.isOpened():
            return cap
        cap.release()
        return None

    def _run(self) -> None:
        backoff = BACKOFF_START_S
        last_frame_s: float | None = None  # before the current outage
        index = 0
        while not self._stop.is_set():
            cap = self._open()
            delivered = False
            if cap is not None:
                try:
                    while not self._stop.is_set():
                        ok, image = cap.read()
                        if not ok or image is None:
                            break  # device gone, stream closed or timed out
                        timestamp_ns, arrived_s = self._clock.stamp()
                        if not delivered:
                            delivered, backoff = True, BACKOFF_START_S
                            if self.state == "lost" and last_frame_s is not None:
                                gap = arrived_s - last_frame_s
                                self.gaps_s.append(gap)
                                log.warning("%s: reconnected after %.1f s", self.name, gap)
                        self._push(index, timestamp_ns, arrived_s, image)
                        index += 1
                        last_frame_s = arrived_s
                finally:
                    cap.release()
            if self._stop.is_set():
                return
            if delivered:
                log.warning("%s: lost (no frames); retrying", self.name)
                self._set_state("lost")
                backoff = BACKOFF_START_S
            if self._stop.wait(backoff):
                return
            backoff = min(2 * backoff, BACKOFF_MAX_S)


@dataclass(slots=True)
class Playback:
    """The shared start of file playback: timestamp `t0_ns` is due at monotonic `start_s`."""

    t0_ns: int
    start_s: float = field(default_factory=time.monotonic)

    def due_s(self, timestamp_ns: int) -> float:
        return self.start_s + (timestamp_ns - self.t0_ns) / 1e9


class FilePlayer(LiveReader):
    """A recording played at its own speed (its timestamps) into a ring, like a camera.

    `loop` replays it forever; each pass continues the timestamps and indices where the last
    ended (one frame period later), so the tracker and the sinks see one long recording.
    """

    def __init__(
        self,
        spec: str,
        cond: threading.Condition,
        *,
        fps: float | None = None,
        loop: bool = False,
        ring: int = RING_FRAMES,
    ) -> None:
        super().__init__(spec, cond, ring)
        self.spec, self.fps, self.loop = spec, fps, loop
        self._source: FrameSource = open_source(spec, fps)
        self._frames_iter = iter(self._source)
        self._first = next(self._frames_iter, None)
        if self._first is None:
            self._source.close()
            raise SourceError(f"{spec}: no readable frames to play")
        self.first_ns = self._first.timestamp_ns
        self.size = (self._first.image.shape[1], self._first.image.shape[0])
        self.nominal_fps = self._source.fps
        self.playback: Playback | None = None

    def close(self, timeout_s: float = 3.0) -> None:
        super().close(timeout_s)
        if not self._thread.is_alive():
            self._source.close()

    def _run(self) -> None:
        if self.playback is None:
            raise RuntimeError("FilePlayer started before LiveStereo set the shared playback start")
        shift_ns, base_index = 0, 0
        period_ns = int(round(1e9 / (self.nominal_fps or 30.0)))
        first = self._first
        frames = self._frames_iter
        while True:
            last: TimedFrame | None = None
            item: TimedFrame | None = first
            while item is not None:
                t = item.timestamp_ns + shift_ns
                wait = self.playback.due_s(t) - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return
                if self._stop.is_set():
                    return
                self._push(base_index + item.index, t, time.monotonic(), item.image)
                last = item
                item = next(frames, None)
            if not self.loop or last is None or self._stop.is_set():
                return
            shift_ns += last.timestamp_ns - self.first_ns + period_ns
            base_index += last.index + 1
            self._source.close()
            self._source = open_source(self.spec, self.fps)
            frames = iter(self._source)
            first = next(frames, None)
