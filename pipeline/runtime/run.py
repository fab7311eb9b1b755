"""A recording spec → a stereo source, stages and sinks wired around `process`, and a run summary.

Outputs are opened before the first frame is read, so an unwritable path fails at once. Reading
and rectifying run one thread ahead of the stages, writing one thread behind (`pipeline.runtime.overlap`).
Live input (`pipeline.io.live`) is not read ahead: each pair is the newest when the stages ask for it.
Every sink is closed through one ExitStack whatever happens: end of input, an error, Ctrl-C,
SIGTERM — a stop request is taken between frames (`pipeline.runtime.stop`), so every sink holds
the same frames.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import logging
import math
import time
import uuid
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import detectors
from pipeline.calib.autocalib import AutoRectifier, is_auto, rectifier_for
from pipeline.calib.formats import AnyCalibration, load_calibration
from pipeline.core.config import (
    CONNECT_TIMEOUT_S,
    VIEWER_GRPC_PORT,
    VIEWER_HOST,
    VIEWER_MEMORY_LIMIT,
    VIEWER_WEB_PORT,
    Config,
    OutputConfig,
)
from pipeline.core.errors import ConfigError, OutputError
from pipeline.core.types import FrameResult, StereoFrame, StereoRig
from pipeline.io.live_readers import is_live
from pipeline.io.protocol import StereoSource
from pipeline.io.stereo import open_stereo
from pipeline.runtime.notify import AlertNotifier, parse_command
from pipeline.runtime.overlap import SinkWriter, opencv_threads, prefetch
from pipeline.runtime.process import Stages, process
from pipeline.runtime.space import SpaceGuard
from pipeline.runtime.stop import StopSignals
from pipeline.runtime.summary import Summary
from pipeline.sinks.base import Sink
from pipeline.sinks.encoding import ImageEncoder
from pipeline.sinks.rolling import RollingSink
from pipeline.stages.alerts import Alerter
from pipeline.stages.disparity import DisparityMatcher
from pipeline.stages.rectify import Rectified, Rectifier
from pipeline.stages.tracking import RecordingSmoother, Tracker

log = logging.getLogger(__name__)

Progress = Callable[[int, int | None], None]  # (pairs done, pairs expected or None)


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
    serve_web: bool = False  # rerun's web viewer on web_port, the stream on grpc_port
    web_host: str = VIEWER_HOST  # where they listen: this machine only, unless exposed deliberately
    web_port: int = VIEWER_WEB_PORT
    grpc_port: int = VIEWER_GRPC_PORT
    viewer_memory: str = VIEWER_MEMORY_LIMIT  # spawned viewer's limit and the served stream's buffer
    split_minutes: float | None = None  # rolling .rrd/.mcap/.jsonl: a new part every N minutes of stream time
    on_alert: str | None = None  # command run per alert event, the event's JSON on its stdin
    alert_lines: bool = True  # an ALERT/CLEAR line on stderr per event
    realtime: bool = False  # play recordings at their own speed through the live path
    loop: bool = False  # with realtime: replay the recording forever
    duration_s: float | None = None  # stop after this many seconds
    connect_timeout_s: float = CONNECT_TIMEOUT_S  # live: how long a source may take to deliver its first frame
    # OpenCV's worker pool during the run (None: as set): 1 runs each kernel on the thread calling it,
    # the run's own threads (reading, detecting, writing) overlapping them (`opencv_threads`)
    opencv_threads: int | None = 1

    def __post_init__(self) -> None:
        split = self.split_minutes
        if split is not None and not (math.isfinite(split) and split * 60e9 >= 1):
            raise ConfigError(f"split_minutes: expected a positive number of minutes, got {split}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"duration_s: expected a positive number of seconds, got {self.duration_s:g}")
        if self.on_alert is not None and not self.config.alerts.enabled:
            raise ConfigError("on_alert runs a command per alert: it needs alerts.distance_m or alerts.ttc_s")

    @property
    def viewers(self) -> bool:
        return self.spawn or self.connect is not None or self.serve_web

    @property
    def live(self) -> bool:
        """Cameras, streams, or recordings played in real time: the newest pair, never a queue."""
        return self.realtime or is_live(self.left) or (self.right is not None and is_live(self.right))


def run(
    spec: RunSpec, *, on_progress: Progress | None = None, on_viewer: Callable[[str], None] | None = None
) -> Summary:
    """Process one recording end to end; returns the summary (also when interrupted).

    `on_progress(done, expected)` is called after each pair; `on_viewer(url)` once, when a web
    viewer is served (`serve_web`), with its address.
    """
    t_start = time.monotonic()
    cfg = spec.config
    alert_command = None if spec.on_alert is None else parse_command(spec.on_alert)
    calibration = _calibration(spec)
    summary = Summary.for_alerts(cfg.alerts)
    deadline = math.inf if spec.duration_s is None else t_start + spec.duration_s
    with contextlib.ExitStack() as stack, StopSignals() as stop:
        stack.enter_context(opencv_threads(spec.opencv_threads))
        notifier = _notifier(spec, alert_command, stack)
        _import_sinks(spec)  # before the input: cameras deliver from the moment they are opened
        source = stack.enter_context(_open_input(spec))
        rectifier = rectifier_for(spec.calib, calibration, source.size, spec.left, spec.right)
        summary.approximate, summary.rig = getattr(rectifier, "approximate", False), rectifier.rig
        encoder = _encoder(cfg.output, stack)
        sinks = _open_sinks(spec, rectifier.rig, stack, encoder, on_viewer)
        ahead_ms: dict[str, float] = {}
        pairs = source.pairs(lambda: stop.requested or time.monotonic() >= deadline)
        ahead = _rectified_ahead(pairs, rectifier, ahead_ms, read_ahead=not source.live)
        # recordings: results leave `lag` frames late, their tracks revised with those frames
        lag = 0 if source.live else cfg.tracking.smooth_lag_frames
        stages = _stages(spec, rectifier, source.live, lag)
        results = process(ahead, stages)
        writer = _writer(spec, sinks, encoder, rectifier.rig)
        expected = min([n for n in (source.expected_pairs, spec.max_frames) if n], default=None)
        emit = _Outputs(Alerter(cfg.alerts), notifier, writer, summary, on_progress, expected)
        smoother = RecordingSmoother(stages.tracker, lag)
        limit = math.inf if spec.max_frames is None else spec.max_frames
        try:
            with stop.between_frames():
                for done, result in enumerate(results, 1):
                    for ready in smoother.push(result):
                        emit(ready)
                    if stop.requested or done >= limit or time.monotonic() >= deadline:
                        break
                for ready in smoother.flush():  # the last `lag` results, smoothed with what there is
                    emit(ready)
            summary.interrupted = stop.requested
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            results.close()
            ahead.close()  # stop the reading thread before the sources are released
            try:
                writer.close()  # writes every result still queued
            finally:
                summary.add_stage_ms(ahead_ms | writer.stage_ms)
                summary.add_input(source.report(summary.processed), source.stats)
                summary.wall_s = time.monotonic() - t_start
    return summary


def _calibration(spec: RunSpec) -> AnyCalibration | None:
    """The calibration file's contents; None for `calib` auto, which is estimated from the recording."""
    if not is_auto(spec.calib):
        return load_calibration(spec.calib)
    if spec.live and not spec.realtime:
        raise ConfigError(
            "calib auto estimates the rig from a recording: record one first (stereo-distance record) "
            "and calibrate, or estimate it on a recording played with realtime"
        )
    return None


def _import_sinks(spec: RunSpec) -> None:
    """Load the modules of the sinks asked for (rerun's takes ~0.7 s): what the pipeline does
    between opening the cameras and taking their first pair, they deliver frames it never uses."""
    if spec.rrd or spec.viewers:
        importlib.import_module("pipeline.sinks.rerun")
    if spec.mcap:
        importlib.import_module("pipeline.sinks.mcap")
    if (spec.rrd or spec.viewers or spec.mcap) and spec.config.output.image_codec != "jpeg":
        importlib.import_module("av")


def _open_input(spec: RunSpec) -> StereoSource:
    if spec.live and spec.rrd and spec.split_minutes is None and spec.duration_s is None:
        log.warning(
            "a live run writes one .rrd until it stops and the rerun writer's memory grows with it "
            "(about 13 MB per 1000 frames); rolling parts (split_minutes, e.g. 10) keep it flat"
        )
    return open_stereo(
        spec.left,
        spec.right,
        fps=spec.fps,
        pairing=spec.config.pairing,
        realtime=spec.realtime,
        loop=spec.loop,
        connect_timeout_s=spec.connect_timeout_s,
    )


def _notifier(spec: RunSpec, command: list[str] | None, stack: contextlib.ExitStack) -> AlertNotifier | None:
    """The alert notifier, entered before the sinks so it closes after them (LIFO): the last
    events' lines and commands finish before the run returns."""
    if not spec.config.alerts.enabled:
        return None
    return stack.enter_context(AlertNotifier(command, lines=spec.alert_lines))


def _encoder(out: OutputConfig, stack: contextlib.ExitStack) -> ImageEncoder:
    """The camera image's one encoder, shared by the rerun and MCAP sinks; it is closed after them
    (LIFO), so the video stream ends last."""
    encoder = ImageEncoder(
        codec=out.image_codec,
        image_every=out.image_every,
        jpeg_quality=out.jpeg_quality,
        key_interval_s=out.key_interval_s,
    )
    stack.callback(encoder.close)
    return encoder


def _writer(spec: RunSpec, sinks: dict[str, Sink], encoder: ImageEncoder, rig: StereoRig) -> SinkWriter:
    """The writing thread; the image encoder only for the sinks with images, started now (so a live
    run's first frames do not wait for FFmpeg to load there), and a free-space check before each
    write, so a disk that fills up stops the run cleanly before it tears a file."""
    files = [Path(p) for p in (spec.rrd, spec.mcap, spec.jsonl) if p is not None]
    guard = SpaceGuard(files).check if files else None
    images = bool({"rerun", "mcap"} & sinks.keys())
    if images:
        encoder.prepare(rig.width_px, rig.height_px)
    return SinkWriter(sinks, encoder if images else None, before_write=guard)


@dataclass(slots=True)
class _Outputs:
    """Where a finished result goes: its age (live input) and alert events added, the events to the
    notifier, the result to the sinks, the summary and the progress callback."""

    alerter: Alerter
    notifier: AlertNotifier | None
    writer: SinkWriter
    summary: Summary
    on_progress: Progress | None
    expected: int | None

    def __call__(self, result: FrameResult) -> None:
        if result.arrived_s is not None:  # live: the pair's age now that its result is out
            result = dataclasses.replace(result, age_ms=(time.monotonic() - result.arrived_s) * 1e3)
        result = self.alerter(result)
        if self.notifier is not None and result.events:
            self.notifier.notify(result.events)
        self.writer.write(result)
        self.summary.add(result)
        if self.on_progress is not None:
            self.on_progress(self.summary.processed, self.expected)


def _stages(spec: RunSpec, rectifier: Rectifier | AutoRectifier, live: bool, lag: int) -> Stages:
    cfg = spec.config
    rig = rectifier.rig
    return Stages(
        rectifier=rectifier,  # type: ignore[arg-type]  # an AutoRectifier is Rectifier-compatible
        matcher=DisparityMatcher(rig, cfg.disparity),
        detector=detectors.from_config(cfg.detector, rig.focal_px),
        ranging=cfg.ranging,
        tracker=Tracker(rig, cfg.tracking, keep_steps=lag + 1),
        disparity=cfg.disparity,
        detect_every=detectors.every_for(cfg.detector),
        # the viewer shows depth on these frames; nothing else needs a dense map
        dense_every=cfg.output.depth_every if (spec.rrd or spec.viewers) else 0,
        dense_interval_s=cfg.output.depth_interval_s,
        # a recording's next detector pair is already read: detect it on the side meanwhile (live
        # input has no next pair yet, and waiting for one would only add latency)
        detect_ahead=0 if live else detectors.every_for(cfg.detector),
        detect_live=live,  # live: the detector on its own thread, no pair waiting for it
    )


def _open_sinks(
    spec: RunSpec,
    rig: StereoRig,
    stack: contextlib.ExitStack,
    encoder: ImageEncoder,
    on_viewer: Callable[[str], None] | None,
) -> dict[str, Sink]:
    """Construct every requested sink (each fails here, before any frame, if it cannot write); the
    rerun and MCAP sinks share `encoder`, so each image is encoded once for both."""
    out = spec.config.output
    for path in (spec.rrd, spec.mcap, spec.jsonl):
        if path is not None and not Path(path).parent.is_dir():
            raise OutputError(f"cannot write {path}: folder {Path(path).parent} does not exist")
    sinks: dict[str, Sink] = {}
    split_ns = None if spec.split_minutes is None else int(round(spec.split_minutes * 60e9))

    def rolling(path: Path, open_part: Callable[[Path], Sink]) -> Sink:
        # a day of monitoring becomes many closed files, never one huge open one
        return open_part(path) if split_ns is None else RollingSink(path, split_ns, open_part)

    if spec.jsonl:
        from pipeline.sinks.jsonl import JsonlSink

        sinks["jsonl"] = stack.enter_context(rolling(spec.jsonl, JsonlSink))
    if spec.mcap:
        from pipeline.sinks.mcap import McapSink

        sinks["mcap"] = stack.enter_context(rolling(spec.mcap, lambda path: McapSink(path, rig, encoder=encoder)))
    if spec.rrd or spec.viewers:
        from pipeline.sinks.rerun import RerunSink

        alerts = spec.config.alerts
        options: dict[str, Any] = dict(
            recording_name=Path(spec.left).stem,
            depth_every=out.depth_every,
            depth_interval_s=out.depth_interval_s,
            encoder=encoder,
            alert_distance_m=alerts.distance_m if alerts.distance_m > 0 else None,
            alert_ttc_s=alerts.ttc_s if alerts.ttc_s > 0 else None,
            recording_id=str(uuid.uuid4()),  # the parts of a rolling recording open as one
        )
        viewers: dict[str, Any] = dict(
            spawn=spec.spawn,
            connect_url=spec.connect,
            serve_web=spec.serve_web,
            web_host=spec.web_host,
            web_port=spec.web_port,
            grpc_port=spec.grpc_port,
            memory_limit=spec.viewer_memory,
        )
        if split_ns is not None and spec.rrd:  # the viewers get one unbroken stream beside the rolling files
            from pipeline.sinks.rerun.compact import wait_all

            stack.callback(wait_all)  # after the last part's close (LIFO): its compaction too
            # a rolled part is compacted beside the run, which goes on meanwhile
            part = dict(options, compact_background=True)
            sinks["rerun"] = stack.enter_context(rolling(spec.rrd, lambda path: RerunSink(rig, path=path, **part)))
            live = stack.enter_context(RerunSink(rig, **viewers, **options)) if spec.viewers else None
            if live is not None:
                sinks["viewer"] = live
        else:
            live = sinks["rerun"] = stack.enter_context(RerunSink(rig, path=spec.rrd, **viewers, **options))
        if live is not None and live.web_url:
            log.info("rerun web viewer: %s", live.web_url)
            if on_viewer is not None:
                on_viewer(live.web_url)
    return sinks


def _rectified_ahead(
    pairs: Iterator[StereoFrame], rectifier: Rectifier | AutoRectifier, ms: dict[str, float], read_ahead: bool
) -> Generator[Rectified, None, None]:
    """Rectified pairs, read and rectified on a thread of their own with `read_ahead` (recordings;
    live input is not: a pair rectified ahead would wait a whole frame, older for it)."""
    rectified = _timed_rectified(pairs, rectifier, ms)
    return prefetch(rectified, depth=2) if read_ahead else rectified


def _timed_rectified(
    pairs: Iterator[StereoFrame], rectifier: Rectifier | AutoRectifier, ms: dict[str, float]
) -> Generator[Rectified, None, None]:
    """Pairs prepared for the pipeline (`Rectifier.prepare`: the left image rectified, the right one
    where it is read), with the time spent reading+pairing and remapping added to `ms`."""
    ms.update({"read+pair": 0.0, "remap": 0.0})
    while True:
        t0 = time.perf_counter()
        frame = next(pairs, None)
        t1 = time.perf_counter()
        if frame is None:
            return
        rect = rectifier.prepare(frame)
        ms["read+pair"] += (t1 - t0) * 1e3
        ms["remap"] += (time.perf_counter() - t1) * 1e3
        yield rect
