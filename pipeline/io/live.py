"""Live cameras, streams and files played in real time → the newest time-paired StereoFrames.

Each source is read on its own thread, which stamps every frame on arrival and keeps only the
newest few in a small ring: a pipeline slower than the cameras gets fresh pairs, and the frames it
had no time for are counted as dropped instead of queueing up (a queued pair is an old pair).
`LiveStereo.pairs()` takes, when asked, the newest left frame that has a right frame within the
tolerance, and never uses a frame twice. A camera that stops delivering is reopened with
exponential back-off while the pairer waits; the loss and the gap are logged once each and kept.

The reader threads and the live specs they open are in `pipeline.io.live_readers`; recorded files
join the same path through its `FilePlayer` (`--realtime`), paced by their timestamps.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator

from pipeline.core.config import CONNECT_TIMEOUT_S
from pipeline.core.errors import SourceError
from pipeline.core.types import StereoFrame
from pipeline.io.live_readers import (
    RING_FRAMES,
    CameraReader,
    FilePlayer,
    LiveClock,
    LiveReader,
    Playback,
    is_live,
)
from pipeline.io.protocol import CameraStats, InputReport, never
from pipeline.io.sources import TimedFrame, eye_size
from pipeline.io.sync import PairingStats

_WAIT_S = 0.1  # longest a blocked pairer goes without looking at stop requests


def newest_pair(
    lefts: deque[TimedFrame], rights: deque[TimedFrame], offset_ns: int, tolerance_ns: int
) -> tuple[int, int] | None:
    """Positions (i, j) of the newest left frame that has a right frame within the tolerance, and
    of its nearest right frame (right times shifted by `offset_ns`); None when no frame pairs."""
    for i in range(len(lefts) - 1, -1, -1):
        t = lefts[i].timestamp_ns
        best_j, best_d = -1, tolerance_ns + 1
        for j, r in enumerate(rights):
            d = abs(r.timestamp_ns + offset_ns - t)
            if d < best_d:
                best_j, best_d = j, d
        if best_j >= 0:
            return i, best_j
    return None


class LiveStereo:
    """Two live sources (or one side-by-side, `right` None) → the newest pairs, on demand.

    `realtime` plays recordings through the same path (`loop` forever). `connect()` (or entering)
    starts the readers and waits up to `connect_timeout_s` for a first frame from each: a source
    that never delivers is a SourceError naming it. `stats` (mode "live") fills as pairs form; its
    `tolerance_ns` of 0 means half the shorter measured frame period. A `StereoSource`
    (`pipeline.io.protocol`); `pipeline.io.stereo.open_stereo` opens one for live specs.
    """

    live = True
    expected_pairs = None

    def __init__(
        self,
        left: str,
        right: str | None,
        *,
        realtime: bool = False,
        loop: bool = False,
        fps: float | None = None,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
        stats: PairingStats | None = None,
        ring: int = RING_FRAMES,
    ) -> None:
        specs = [left] if right is None else [left, right]
        live = [is_live(s) for s in specs]
        if any(live) and not all(live):
            raise SourceError(f"{' and '.join(specs)}: cannot pair a live camera with a recording")
        if not all(live) and not realtime:
            raise SourceError(f"{left}: a recording, not a live source; play it with realtime")
        if loop and all(live):
            raise SourceError("loop replays recordings (played with realtime); live cameras do not end")
        if not connect_timeout_s > 0:
            raise SourceError(f"connect_timeout_s: expected a positive number of seconds, got {connect_timeout_s:g}")
        self.left, self.right = left, right
        self.sbs = right is None
        self.connect_timeout_s = connect_timeout_s
        self.stats = stats or PairingStats(mode="live")
        self.stats.mode = "live"
        self._fixed_tolerance_ns = self.stats.tolerance_ns
        self._cond = threading.Condition()
        self._clock = LiveClock.start()
        self.sides = ["sbs"] if self.sbs else ["left", "right"]
        self.readers: list[LiveReader] = []
        try:
            for spec in specs:
                if all(live):
                    self.readers.append(CameraReader(spec, self._clock, self._cond, ring=ring))
                else:
                    self.readers.append(FilePlayer(spec, self._cond, fps=fps, loop=loop, ring=ring))
        except BaseException:
            self.close()
            raise
        self._players = [r for r in self.readers if isinstance(r, FilePlayer)]
        self.size: tuple[int, int] = (0, 0)
        self.fps: float | None = None
        self.connected = False
        self._begun = False
        self.pairs_formed = 0
        self._buffers: list[deque[TimedFrame]] = [deque() for _ in self.readers]
        self._unpaired = [0 for _ in self.readers]
        self._latest_ns: list[int | None] = [None for _ in self.readers]

    # --- lifetime ------------------------------------------------------------------------------

    def __enter__(self) -> LiveStereo:
        if not self.connected:
            try:
                self.connect()
            except BaseException:
                self.close()
                raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Start the cameras and wait for a frame from each (their size). Recordings know theirs
        already: they start playing with the first pair asked for (`begin`)."""
        if self._players:
            self.fps = max([r.nominal_fps for r in self._players if r.nominal_fps], default=None)
        else:
            self._start_cameras()
        self.size = eye_size([r.name for r in self.readers], [r.size for r in self.readers if r.size is not None])
        self.connected = True

    def _start_cameras(self) -> None:
        for r in self.readers:
            r.start()
        deadline = time.monotonic() + self.connect_timeout_s
        with self._cond:
            while any(r.size is None for r in self.readers):
                left_s = deadline - time.monotonic()
                if left_s <= 0:
                    break
                self._cond.wait(min(left_s, _WAIT_S))
            silent = [r.name for r in self.readers if r.size is None]
        if silent:
            raise SourceError(
                f"{silent[0]}: cannot open or no frames within {self.connect_timeout_s:g} s (connect_timeout_s)"
            )

    def begin(self, *, keep_waiting: bool = False) -> None:
        """The consumer is ready (called by the first `pairs()` or `take_all()`): recordings start
        playing now, and the frames cameras delivered while the pipeline was being built are set
        apart as `before_start` (not processed, not dropped) unless `keep_waiting` keeps them."""
        if self._begun:
            return
        self._begun = True
        if self._players:  # one start for both files, so their recorded offset plays back as it was
            playback = Playback(min(p.first_ns for p in self._players))
            for p in self._players:
                p.playback = playback
                p.start()
        elif not keep_waiting:
            with self._cond:
                for r in self.readers:
                    r.set_start()

    def close(self) -> None:
        for r in self.readers:
            r.close()

    def take_all(self, timeout_s: float) -> list[list[TimedFrame]]:
        """Every frame each reader holds (per reader, oldest first), after waiting up to
        `timeout_s` for one: for consumers that keep every frame (`record`), not the newest pair."""
        self.begin(keep_waiting=True)
        with self._cond:
            if not any(r.pending for r in self.readers):
                self._cond.wait(timeout_s)
            return [r.take() for r in self.readers]

    # --- pairing -------------------------------------------------------------------------------

    def tolerance_ns(self) -> int:
        if self._fixed_tolerance_ns:
            return self._fixed_tolerance_ns
        periods = [p for p in (r.period_s for r in self.readers) if p]
        if not periods and self.fps:
            periods = [1.0 / self.fps]
        return int(round(0.5e9 * (min(periods) if periods else 1 / 30)))

    def pairs(self, should_stop: Callable[[], bool] = never) -> Iterator[StereoFrame]:
        """The newest pair each time one is asked for; ends when `should_stop()` says so or a
        played recording has run out. While a camera is down it waits (checking `should_stop`)."""
        self.begin()
        while True:
            with self._cond:
                while True:
                    if should_stop():
                        return
                    frame = self._next_sbs() if self.sbs else self._next_pair()
                    if frame is not None or self._exhausted():
                        break
                    self._cond.wait(_WAIT_S)
            if frame is None:
                return
            self.pairs_formed += 1
            self.stats.pairs += 1
            yield frame

    def _exhausted(self) -> bool:
        return any(r.state == "ended" and not r.pending and not b for r, b in zip(self.readers, self._buffers))

    def _next_sbs(self) -> StereoFrame | None:
        frames = self.readers[0].take()
        if not frames:
            return None
        self._unpaired[0] += len(frames) - 1  # only the newest is worth processing
        f = frames[-1]
        half = self.size[0]
        # views, not copies: the rectifier's remap reads them directly
        return StereoFrame(f.index, f.timestamp_ns, f.image[:, :half], f.image[:, half:], arrived_s=f.arrived_s)

    def _next_pair(self) -> StereoFrame | None:
        lb, rb = self._buffers
        offset, tol = self.stats.offset_ns, self.tolerance_ns()
        self.stats.tolerance_ns = tol
        for k, (reader, buffer) in enumerate(zip(self.readers, self._buffers)):
            buffer.extend(reader.take())
            if buffer:
                self._latest_ns[k] = buffer[-1].timestamp_ns + (offset if k else 0)
        hit = newest_pair(lb, rb, offset, tol)
        if hit is None:
            self._prune(tol)
            return None
        i, j = hit
        # older frames of either side can only make older pairs: dropped
        self._drop(0, i)
        self._drop(1, j)
        lf, rf = lb.popleft(), rb.popleft()
        residual = rf.timestamp_ns + offset - lf.timestamp_ns
        arrived = max(lf.arrived_s or 0.0, rf.arrived_s or 0.0)
        return StereoFrame(lf.index, lf.timestamp_ns, lf.image, rf.image, sync_residual_ns=residual, arrived_s=arrived)

    def _drop(self, k: int, n: int) -> None:
        for _ in range(n):
            self._buffers[k].popleft()
        self._unpaired[k] += n

    def _prune(self, tol: int) -> None:
        """Drop frames no later frame of the other side can come near, and keep each buffer to a ring."""
        offset = self.stats.offset_ns
        for k, buffer in enumerate(self._buffers):
            other = self._latest_ns[1 - k]
            shift = offset if k else 0
            n = 0
            while n < len(buffer) and other is not None and buffer[n].timestamp_ns + shift + tol < other:
                n += 1
            n = max(n, len(buffer) - self.readers[k].ring)
            self._drop(k, n)

    # --- report --------------------------------------------------------------------------------

    def camera_stats(self, processed: int) -> list[CameraStats]:
        """Per stream, from the first pair asked for: captured = processed + dropped, where dropped
        counts frames pushed out of the ring, passed over for newer ones or left unpaired, still
        waiting at the end, and pairs formed but never processed. Frames that came before (while
        the pipeline was being built) are `before_start`."""
        in_flight = self.pairs_formed - processed
        with self._cond:
            return [
                CameraStats(
                    name=f"{side} {r.name}" if not self.sbs else r.name,
                    captured=r.captured,
                    processed=processed,
                    before_start=r.before_start,
                    dropped=r.evicted + self._unpaired[k] + len(self._buffers[k]) + r.pending + in_flight,
                    skipped=r.skipped,
                    gaps_s=tuple(r.gaps_s),
                    lost_at_end=r.state == "lost",
                )
                for k, (side, r) in enumerate(zip(self.sides, self.readers))
            ]

    def report(self, processed: int) -> InputReport:
        """Captured and skipped frames per side, and each camera's statistics (`camera_stats`); the
        pairing's unpaired counts become the cameras' dropped frames, known only now."""
        cameras = self.camera_stats(processed)
        first, last = cameras[0], cameras[-1]
        self.stats.dropped_left, self.stats.dropped_right = first.dropped, last.dropped
        return InputReport((first.captured, last.captured), (first.skipped, last.skipped), tuple(cameras))
