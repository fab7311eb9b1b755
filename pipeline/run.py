"""A recording spec → sources, stages and sinks wired around `process`, and a run summary.

Outputs are opened before the first frame is read, so an unwritable path fails at once. Reading
and rectifying run one thread ahead of the stages, writing one thread behind (`pipeline.overlap`).
Every sink is closed through one ExitStack whatever happens: end of input, an error, Ctrl-C,
SIGTERM — a stop request is taken between frames, so every sink holds the same frames.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import detectors
from pipeline.autocalib import APPROXIMATE_NOTE, is_auto, rectifier_for
from pipeline.calibration import load_calibration
from pipeline.config import Config
from pipeline.disparity import DisparityMatcher
from pipeline.errors import OutputError, SourceError
from pipeline.offset import measure_offset
from pipeline.overlap import SinkWriter, prefetch
from pipeline.process import Stages, process
from pipeline.rectify import Rectifier
from pipeline.sinks.base import Sink
from pipeline.sources import SideBySideSource, VideoSource, open_source
from pipeline.sync import PairingStats, TimestampPairer, default_tolerance_ns, pair_by_index, pair_hardware
from pipeline.tracking import Tracker
from pipeline.types import FrameResult, StereoFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One recording and where its outputs go. `right` is None for a side-by-side `left`."""

    left: str
    right: str | None
    calib: str
    config: Config = field(default_factory=Config)
    fps: float | None = None
    rrd: Path | None = None
    spawn: bool = False
    connect: str | None = None
    mcap: Path | None = None
    jsonl: Path | None = None
    max_frames: int | None = None
    progress: bool = False


@dataclass(slots=True)
class Summary:
    frames_left: int = 0
    frames_right: int = 0
    skipped_left: int = 0
    skipped_right: int = 0
    processed: int = 0
    people: int = 0
    ranged: int = 0
    tracks: int = 0
    interrupted: bool = False
    approximate: bool = False  # the rig came from --calib auto
    wall_s: float = 0.0
    pairing: PairingStats = field(default_factory=PairingStats)
    stage_ms: dict[str, float] = field(default_factory=dict)
    done_s: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))  # when each result came out

    def add(self, result: FrameResult) -> None:
        """Count one processed pair; sink times arrive from the writing thread at the end."""
        self.processed += 1
        self.done_s.append(time.monotonic())
        self.people += len(result.people)
        self.ranged += sum(1 for p in result.people if p.observation.position_m is not None)
        for name, ms in result.timings_ms.items():
            self.stage_ms[name] = self.stage_ms.get(name, 0.0) + ms

    def lines(self) -> list[str]:
        p = self.pairing
        n = max(1, self.processed)
        how = {
            "auto": f"estimated from the content, confidence {p.confidence or 0:.2f}",
            "offset": "given",
            "none": "none: paired by index",
            "hardware": "none: one side-by-side sensor",
        }[p.mode]
        out = [
            f"frames read: left {self.frames_left}, right {self.frames_right}; "
            f"corrupt skipped: left {self.skipped_left}, right {self.skipped_right}",
            f"sync: offset {p.offset_ns / 1e6:+.1f} ms ({how}), tolerance {p.tolerance_ns / 1e6:.1f} ms",
            f"pairs processed: {self.processed} (unpaired: left {p.dropped_left}, right {p.dropped_right})",
            f"people: {self.people} detections, {self.ranged} ranged, {self.tracks} tracks",
            "ms per frame: " + ", ".join(f"{k} {v / n:.1f}" for k, v in self.stage_ms.items()),
            f"wall time: {self.wall_s:.1f} s ({self.processed / max(self.wall_s, 1e-9):.2f} fps)",
        ]
        if self.approximate:
            out.insert(0, APPROXIMATE_NOTE)
        if self.interrupted:
            out.insert(0, f"interrupted: outputs closed with the {self.processed} frames processed so far")
        return out


class _Counting:
    """Counts the frames a stream yields (for the summary), passing them through."""

    def __init__(self, frames: object) -> None:
        self._frames, self.count = frames, 0

    def __iter__(self) -> Iterator:
        for f in self._frames:  # type: ignore[attr-defined]
            self.count += 1
            yield f


def _open_sinks(spec: RunSpec, rig: object, stack: contextlib.ExitStack) -> dict[str, Sink]:
    """Construct every requested sink (each fails here, before any frame, if it cannot write)."""
    out = spec.config.output
    for path in (spec.rrd, spec.mcap, spec.jsonl):
        if path is not None and not Path(path).parent.is_dir():
            raise OutputError(f"cannot write {path}: folder {Path(path).parent} does not exist")
    sinks: dict[str, Sink] = {}
    if spec.jsonl:
        from pipeline.sinks.jsonl import JsonlSink

        sinks["jsonl"] = stack.enter_context(JsonlSink(spec.jsonl))
    if spec.mcap:
        from pipeline.sinks.mcap import McapSink

        sinks["mcap"] = stack.enter_context(
            McapSink(spec.mcap, rig, image_every=out.image_every, jpeg_quality=out.jpeg_quality)
        )
    if spec.rrd or spec.spawn or spec.connect:
        from pipeline.sinks.rerun import RerunSink

        sinks["rerun"] = stack.enter_context(
            RerunSink(
                rig,
                path=spec.rrd,
                spawn=spec.spawn,
                connect_url=spec.connect,
                recording_name=Path(spec.left).stem,
                image_every=out.image_every,
                depth_every=out.depth_every,
                jpeg_quality=out.jpeg_quality,
            )
        )
    return sinks


class _Stop:
    """Ctrl-C and SIGTERM as a request to stop between frames.

    Inside `frames()` a signal only sets `requested`, so the frame being written reaches every
    sink and the outputs stay consistent with each other; a second signal, or one outside the frame
    loop (e.g. while the offset is estimated), raises KeyboardInterrupt at once.
    """

    def __init__(self) -> None:
        self.requested = False
        self._deferring = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: object) -> None:
        if self._deferring and not self.requested:
            self.requested = True
            return
        raise KeyboardInterrupt

    def __enter__(self) -> "_Stop":
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[signum] = signal.signal(signum, self._handle)
            except ValueError:  # not the main thread: leave signals alone
                break
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)  # type: ignore[arg-type]

    @contextlib.contextmanager
    def frames(self) -> Iterator[None]:
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False


class _Progress:
    def __init__(self, total: int | None, enabled: bool) -> None:
        self.total, self.enabled, self.t0 = total, enabled, time.monotonic()

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        rate = done / max(1e-9, time.monotonic() - self.t0)
        if self.total:
            width = 30
            filled = int(width * min(done, self.total) / self.total)
            bar = "#" * filled + "-" * (width - filled)
            text = f"\r[{bar}] {done}/{self.total} pairs, {rate:.1f} fps"
        else:
            text = f"\r{done} pairs, {rate:.1f} fps"
        sys.stderr.write(text)
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run(spec: RunSpec) -> Summary:
    """Process one recording end to end; returns the summary (also when interrupted)."""
    t_start = time.monotonic()
    cfg = spec.config
    calibration = None if is_auto(spec.calib) else load_calibration(spec.calib)
    summary = Summary()
    with contextlib.ExitStack() as stack, _Stop() as stop:
        if spec.right is None:
            sbs = stack.enter_context(SideBySideSource(spec.left, spec.fps))
            size, fps_left, fps_right = sbs.size, sbs.fps, sbs.fps
            sources = [sbs]
        else:
            left = stack.enter_context(open_source(spec.left, spec.fps))
            right = stack.enter_context(open_source(spec.right, spec.fps))
            if left.size != right.size:
                raise SourceError(
                    f"{spec.right}: frames are {right.size[0]}x{right.size[1]}, "
                    f"but {spec.left} frames are {left.size[0]}x{left.size[1]}"
                )
            size, fps_left, fps_right = left.size, left.fps, right.fps
            sources = [left, right]
        rectifier = rectifier_for(spec.calib, calibration, size, spec.left, spec.right)
        summary.approximate = getattr(rectifier, "approximate", False)
        rig = rectifier.rig
        detector_options = dict(cfg.detector.options)
        stages = Stages(
            rectifier=rectifier,
            matcher=DisparityMatcher(rig, cfg.disparity),
            detector=detectors.create(cfg.detector.name, **detector_options),
            ranging=cfg.ranging,
            tracker=Tracker(rig, cfg.tracking),
            disparity=cfg.disparity,
            detect_every=cfg.detector.every,
            # the viewer shows depth on these frames; nothing else needs a dense map
            dense_every=cfg.output.depth_every if (spec.rrd or spec.spawn or spec.connect) else 0,
        )
        sinks = _open_sinks(spec, rig, stack)
        if spec.right is None:
            summary.pairing = PairingStats(mode="hardware")
            counted = [_Counting(sbs)]
            pairs = pair_hardware(counted[0], summary.pairing)  # type: ignore[arg-type]
        else:
            counted = [_Counting(left), _Counting(right)]
            pairs = _pair(spec, summary.pairing, sources, counted[0], counted[1], fps_left, fps_right)
        total = _expected_pairs(sources, spec.max_frames)
        progress = _Progress(total, spec.progress)
        track_ids: set[int] = set()
        # reading, pairing and rectifying run one thread ahead; writing runs one thread behind
        ahead_ms: dict[str, float] = {}
        ahead = prefetch(_timed_rectified(pairs, rectifier, ahead_ms), depth=2)
        results = process(ahead, stages)
        image_sinks = any(name in sinks for name in ("rerun", "mcap"))
        writer = SinkWriter(
            sinks, cfg.output.jpeg_quality, lambda i: image_sinks and i % cfg.output.image_every == 0
        )
        try:
            with stop.frames():
                for result in results:
                    writer.write(result)
                    summary.add(result)
                    track_ids.update(t.track_id for t in result.tracks)
                    progress.update(summary.processed)
                    if stop.requested or (spec.max_frames is not None and summary.processed >= spec.max_frames):
                        break
            summary.interrupted = stop.requested
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            results.close()
            ahead.close()  # stop the reading thread before the sources are released
            try:
                writer.close()  # writes every result still queued
            finally:
                for name, ms in (ahead_ms | writer.stage_ms).items():
                    summary.stage_ms[name] = summary.stage_ms.get(name, 0.0) + ms
                progress.close()
                summary.tracks = len(track_ids)
                summary.frames_left = counted[0].count
                summary.frames_right = counted[-1].count
                summary.skipped_left = sources[0].skipped
                summary.skipped_right = sources[-1].skipped
                summary.wall_s = time.monotonic() - t_start
    return summary


def _timed_rectified(pairs: Iterator[StereoFrame], rectifier: Rectifier, ms: dict[str, float]) -> Iterator[StereoFrame]:
    """Rectified pairs, with the time spent reading+pairing and remapping added to `ms`."""
    ms.update({"read+pair": 0.0, "remap": 0.0})
    while True:
        t0 = time.perf_counter()
        frame = next(pairs, None)
        t1 = time.perf_counter()
        if frame is None:
            return
        rect = rectifier(frame)
        ms["read+pair"] += (t1 - t0) * 1e3
        ms["remap"] += (time.perf_counter() - t1) * 1e3
        yield rect


def _pair(spec: RunSpec, stats: PairingStats, sources: list, left: Iterable, right: Iterable,
          fps_left: float | None, fps_right: float | None) -> Iterator[StereoFrame]:
    """Pairs by the configured mode; `auto` estimates the offset first (it reads both files once more)."""
    cfg = spec.config.pairing
    mode = cfg.mode
    if mode == "default":
        both_videos = all(isinstance(s, VideoSource) for s in sources)
        mode = "auto" if both_videos else "offset"
    stats.mode = mode
    if mode == "none":
        return pair_by_index(left, right, stats)
    offset_ns = int(round(cfg.offset_ms * 1e6))
    if mode == "auto":
        estimate, _, _ = measure_offset(spec.left, spec.right, cfg, spec.fps)  # type: ignore[arg-type]
        offset_ns, stats.confidence = estimate.offset_ns, estimate.confidence
        log.info("estimated offset %+.1f ms (confidence %.2f)", estimate.offset_ms, estimate.confidence)
    tolerance = int(round(cfg.tolerance_ms * 1e6)) or default_tolerance_ns(fps_left, fps_right)
    return TimestampPairer(offset_ns, tolerance, stats)(left, right)


def _expected_pairs(sources: list, max_frames: int | None) -> int | None:
    known = [s.frame_count for s in sources if s.frame_count]
    total = min(known) if known else None
    if max_frames is not None:
        total = min(total, max_frames) if total else max_frames
    return total
