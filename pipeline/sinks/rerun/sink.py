"""FrameResult → rerun log calls: what is logged where and when (the outputs are `transport`'s,
the layout `blueprint`'s).

The sink owns one explicit `rr.RecordingStream` (never rerun's global stream), so nothing else in
the process is affected and several sinks can coexist.

What is logged (entity paths in `pipeline.sinks.names`):

* static, once in `__enter__`: `world` view coordinates RDF (it *is* the rectified left camera
  frame: x right, y down, z forward), the rectified left pinhole at `world/camera`, the video
  stream's codec (for video), the reduced-resolution pinhole the depth image is back-projected
  through, series styling for the sync plot, and a blueprint (layout) that opens ready to read;
* per frame on timelines `frame` (sequence = index) and `video_time` (integer nanoseconds): the
  rectified left image (one `VideoStream` sample, or a JPEG), one box per person with an
  `id 3 · 7.4 m` label, 3D points of the confirmed tracks, each person's series (smoothed distance
  with the raw observation beside it, closing speed, time to collision) on a plot slot reused by
  the people after them (`PlotSlots`), the sync residual and the stage times (one entity, a
  series per stage: every entity costs a chunk per send);
* on frames with a dense disparity that `DepthSchedule` picks (index a multiple of `depth_every`,
  at most one every `depth_interval_s` of stream time; the pipeline follows the same rule): metric
  depth (uint16 millimetres, lossless PNG, at most `DEPTH_MAX_WIDTH_PX` wide) under its own
  pinhole, back-projected by the 3D view and shown colour-mapped in the depth view;
* with `alert_distance_m`: the threshold as a line in the distance plot, the boxes and 3D points of
  the people in alert highlighted, and a `TextLog` entry at `alerts` per alert raised (WARN) or
  cleared (INFO).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from pipeline.core.config import VIEWER_GRPC_PORT, VIEWER_HOST, VIEWER_MEMORY_LIMIT, VIEWER_WEB_PORT
from pipeline.core.errors import ConfigError, OutputError
from pipeline.core.kernels import KERNELS, RERUN
from pipeline.core.schedule import DepthSchedule
from pipeline.core.types import FrameResult, StereoRig, Track
from pipeline.sinks.base import close_on_exit
from pipeline.sinks.encoding import AV1, H264, ImageEncoder
from pipeline.sinks.flush import FlushClock
from pipeline.sinks.names import (
    ENTITY_ALERT_BOXES,
    ENTITY_ALERT_POINTS,
    ENTITY_ALERT_THRESHOLD,
    ENTITY_ALERTS,
    ENTITY_BOXES,
    ENTITY_CAMERA,
    ENTITY_DEPTH_CAMERA,
    ENTITY_DEPTH_IMAGE,
    ENTITY_IMAGE,
    ENTITY_LATENCY,
    ENTITY_PEOPLE_3D,
    ENTITY_SYNC,
    ENTITY_TIMING,
    ENTITY_WORLD,
    TIMELINE_FRAME,
    TIMELINE_VIDEO,
)
from pipeline.sinks.record import event_text
from pipeline.sinks.rerun.blueprint import blueprint, send_blueprint
from pipeline.sinks.rerun.compact import compact
from pipeline.sinks.rerun.depth import DEPTH_INTERVAL_S, colour_scale_px, depth_image, depth_pinhole, subsample
from pipeline.sinks.rerun.scalars import (
    FILE_SCALARS_MAX_AGE_S,
    SCALARS_MAX_AGE_S,
    TTC_PLOT_MAX_S,
    PlotSlots,
    ScalarColumns,
    series_entity,
    series_style,
)
from pipeline.sinks.rerun.transport import Outputs, check_outputs, open_stream
from pipeline.sinks.style import label_anchor, label_color, person_boxes, track_color, track_label

log = logging.getLogger(__name__)
FLUSH_WAIT_S = 5.0  # a periodic flush of a file alone waits this long for the writer
CLOSE_WAIT_S = 30.0  # the last flush, for a viewer that never answers or a writer that hangs

ALERT_RGB = (230, 25, 25)
ALERT_BOX_RADIUS_PX = 4.0
ALERT_RADIUS_M = 0.35
VIDEO_CODECS = {AV1: rr.VideoCodec.AV1, H264: rr.VideoCodec.H264}
PERSON_RADIUS_M = 0.2
COASTING_ALPHA = 110  # boxes/points of tracks coasting through a miss are drawn translucent
BOX_RADIUS_PX = 1.5
# timestamps at or after this are wall-clock (Unix epoch, after 2001-09-09); earlier ones are
# durations since the start of the video
_EPOCH_THRESHOLD_NS = 1_000_000_000_000_000_000


def _rgba(track_id: int | None, alpha: int = 255) -> tuple[int, int, int, int]:
    return (*track_color(track_id), alpha)


class RerunSink:
    """Writes FrameResults to a rerun recording; a context manager (see `pipeline.sinks.base.Sink`).

    Outputs (any combination, at least one): `path` saves an .rrd file, `spawn` starts a local
    viewer on port 9876, `connect_url` streams to a running viewer over gRPC
    (`rerun+http://HOST:9876/proxy`), `serve_web` serves the stream over gRPC on `grpc_port` and
    rerun's web viewer on `web_port` (`web_url`), both on `web_host`: loopback by default, so only
    a browser on this machine sees the cameras; `0.0.0.0` serves every interface. The file and
    the viewer connections are opened on construction, so an unwritable `path` or a port in use
    raises `OutputError` at once.

    Memory on long runs: `memory_limit` ("25%" of RAM, or e.g. "2GiB") caps the spawned viewer
    (it drops the oldest data beyond it) and the served stream's buffer for late-joining browsers.
    A browser's viewer has its own fixed limit (rerun's web viewer drops data at about 2.3 GB).
    `recording_id` lets several files (a rolling recording's parts) open as one recording.
    `compact`: on close the file is compacted for the viewers (`pipeline.sinks.rerun.compact`),
    waited for, or in the background with `compact_background` (a rolled part beside a live run).

    `image_every` / `depth_every`: log the image every N frames / depth on frames whose index is a
    multiple of N and whose disparity is dense, at most one every `depth_interval_s` (boxes, points
    and scalars are logged every frame); `encoder`, the run's encoder shared with
    the other sinks, then decides which frames carry an image and how it is encoded (`image_codec`
    and `jpeg_quality` make this sink's own otherwise). `disparity_max_px` fixes the colour scale
    of the depth view (nearest depth f·B/disparity_max_px); None takes it from the first disparity
    logged (its maximum rounded up to a multiple of 16) so colours stay stable over the recording.

    Size with the defaults, 768x576: about 0.12 MB a frame (a textured scene: JPEG image ~85 kB
    every frame; half-size 16-bit depth ~115 kB and disparity JPEG ~45 kB every 5th frame), i.e.
    ~12 MB per 100 frames. Full-size depth would be ~19 MB, too close to a 25 MB budget.
    """

    def __init__(
        self,
        rig: StereoRig,
        *,
        path: str | Path | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
        application_id: str = "stereo-distance",
        recording_name: str | None = None,
        image_every: int = 1,
        depth_every: int = 5,
        jpeg_quality: int = 80,
        image_codec: str = "jpeg",
        depth_interval_s: float = DEPTH_INTERVAL_S,
        disparity_max_px: float | None = None,
        serve_web: bool = False,
        web_port: int = VIEWER_WEB_PORT,
        grpc_port: int = VIEWER_GRPC_PORT,
        memory_limit: str = VIEWER_MEMORY_LIMIT,
        alert_distance_m: float | None = None,
        alert_ttc_s: float | None = None,
        recording_id: str | None = None,
        encoder: ImageEncoder | None = None,
        web_host: str = VIEWER_HOST,
        compact: bool = True,
        compact_background: bool = False,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._compact, self._compact_background = compact, compact_background
        outputs: dict[str, Any] = dict(
            path=self.path,
            spawn=spawn,
            connect_url=connect_url,
            serve_web=serve_web,
            web_port=web_port,
            grpc_port=grpc_port,
            memory_limit=memory_limit,
            web_host=web_host,
        )
        check_outputs(**outputs)  # before anything is opened
        if not (isinstance(depth_every, int) and depth_every >= 1):
            raise ConfigError(f"rerun depth_every must be a positive integer, got {depth_every!r}")
        if disparity_max_px is not None and not (math.isfinite(disparity_max_px) and disparity_max_px > 0):
            raise ConfigError(f"rerun disparity_max_px must be positive, got {disparity_max_px}")
        # the run's encoder, shared with the other sinks; else one of our own
        self._own_encoder = encoder is None  # closed with this sink
        self.encoder = encoder or ImageEncoder(codec=image_codec, image_every=image_every, jpeg_quality=jpeg_quality)
        if not (isinstance(depth_interval_s, int | float) and depth_interval_s >= 0):
            raise ConfigError(f"rerun depth_interval_s must be >= 0, got {depth_interval_s!r}")
        self._depth = DepthSchedule(depth_every, depth_interval_s)  # the pipeline's dense maps follow it too
        self._need_key = True  # a video stream must start on a key frame

        self.rig = rig
        self.jpeg_quality = self.encoder.jpeg_quality
        self.disparity_max_px = disparity_max_px
        self.recording_name = recording_name
        self.application_id = application_id
        self.alert_distance_m = alert_distance_m
        self.alert_ttc_s = alert_ttc_s
        self._alerting: set[tuple[int, str]] = set()  # (track id, rule) in alert
        self._slots = PlotSlots()
        self._plotted: dict[int, set[str]] = {}  # track id → the kinds of series it has drawn
        self._latency_styled = False
        self._stages: list[str] = []  # the stage times' series, in order of first appearance
        self._video_is_timestamp: bool | None = None
        self._viewers = spawn or connect_url is not None or serve_web
        self._scalars = (
            ScalarColumns(SCALARS_MAX_AGE_S)
            if self._viewers
            else ScalarColumns(FILE_SCALARS_MAX_AGE_S, send_paused=True)
        )
        self._flush_clock = FlushClock()
        self._failed = False
        self._entered = False
        self._outputs: Outputs | None = open_stream(application_id, recording_id, **outputs)
        self._stream: rr.RecordingStream | None = self._outputs.stream
        self.web_url = self._outputs.web_url

    # --- context manager ---------------------------------------------------------------------

    def __enter__(self) -> RerunSink:
        stream = self._require_open()
        if self._entered:
            return self
        self._entered = True
        if self.recording_name is not None:
            stream.send_recording_name(self.recording_name)
        send_blueprint(stream, blueprint(self.rig), self.application_id)
        self._log_static(stream)
        return self

    def __exit__(self, exc_type: object = None, *exc: object) -> None:
        close_on_exit(self.close, exc_type, "rerun sink", said=self._failed)

    def close(self) -> None:
        """Flush and close every output (the .rrd gets its footer); safe to call twice.

        Raises OutputError when the flush failed (e.g. a viewer that never answered); the file
        and connections are closed all the same.
        """
        stream, self._stream = self._stream, None
        outputs, self._outputs = self._outputs, None
        if stream is None or outputs is None:
            return
        try:
            self._scalars.send(stream, bool(self._video_is_timestamp))
            stream.flush(timeout_sec=CLOSE_WAIT_S)
        except RuntimeError as e:
            raise OutputError(f"rerun sink could not flush its outputs (file {self.path}): {e}") from e
        finally:
            del stream
            outputs.close()
            if self._own_encoder:
                self.encoder.close()
        if self.path is not None and self._compact and not self._failed:
            compact(self.path, wait=not self._compact_background)

    # --- data ----------------------------------------------------------------------------------

    def _log_static(self, stream: rr.RecordingStream) -> None:
        rig = self.rig
        stream.log(ENTITY_WORLD, rr.ViewCoordinates.RDF, static=True)
        stream.log(
            ENTITY_CAMERA,
            rr.Pinhole(
                image_from_camera=rig.intrinsics,
                resolution=[rig.width_px, rig.height_px],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=1.0,
            ),
            static=True,
        )
        if self.encoder.is_video:
            stream.log(ENTITY_IMAGE, rr.VideoStream(codec=VIDEO_CODECS[self.encoder.codec]), static=True)
        # The depth is logged at reduced resolution; it needs a pinhole of its own resolution to be
        # back-projected right, at the same pose as the full-size one.
        stream.log(ENTITY_DEPTH_CAMERA, depth_pinhole(rig), static=True)
        stream.log(ENTITY_SYNC, rr.SeriesLines(names=["sync residual (ms)"], colors=[(120, 120, 120)]), static=True)
        if self.alert_distance_m is not None:
            stream.log(
                ENTITY_ALERT_THRESHOLD,
                rr.SeriesLines(names=["alert distance"], colors=[ALERT_RGB], widths=[1.0]),
                static=True,
            )

    def write(self, result: FrameResult) -> None:
        """Log one frame; see the module docstring for what goes where."""
        stream = self._require_open()
        if not self._entered:
            raise RuntimeError("RerunSink.write called outside its `with` block")
        self._set_time(stream, result)
        self._log_image(stream, result)
        self._log_boxes(stream, result)
        self._log_people_3d(stream, result.tracks)
        self._log_distances(stream, result)
        if result.disparity.dense and self._depth.due(result.index, int(result.timestamp_ns)):
            self._log_depth(stream, result.disparity.values_px)
        self._scalar(ENTITY_SYNC, result, result.sync_ms)
        if result.age_ms is not None:  # live input: how old the pair was when its result came out
            if not self._latency_styled:
                self._latency_styled = True
                stream.log(
                    ENTITY_LATENCY, rr.SeriesLines(names=["age of the pair (ms)"], colors=[(230, 60, 60)]), static=True
                )
            self._scalar(ENTITY_LATENCY, result, result.age_ms)
        self._log_alerts(stream, result)
        self._log_stage_times(stream, result)
        # the plots' values keep their own, slower clock (`ScalarColumns`): a send is a chunk per series
        self._scalars.send_due(stream, result.index, bool(self._video_is_timestamp))
        if self._flush_clock.due(int(result.timestamp_ns)):
            # a crash loses what the batcher holds: hand it to the file (and viewers) now; a file
            # alone is waited for, so a writer that failed (a full disk) is known at once
            try:
                KERNELS.timed(RERUN, stream.flush, timeout_sec=0.0 if self._viewers else FLUSH_WAIT_S)
            except RuntimeError as e:
                self._failed = True  # said once, here: closing will not say it again
                raise OutputError(
                    f"cannot write rerun recording {self.path}: its writer stopped ({e}; a full disk?)"
                ) from e

    def _scalar(self, entity: str, result: FrameResult, value: float | list[float]) -> None:
        self._scalars.add(entity, result.index, int(result.timestamp_ns), value)

    def _set_time(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        t_ns = int(result.timestamp_ns)
        if self._video_is_timestamp is None:  # a timeline cannot change type: decide once
            self._video_is_timestamp = t_ns >= _EPOCH_THRESHOLD_NS
        video = (
            {"timestamp": np.datetime64(t_ns, "ns")}
            if self._video_is_timestamp
            else {"duration": np.timedelta64(t_ns, "ns")}
        )
        KERNELS.timed(RERUN, stream.set_time, TIMELINE_FRAME, sequence=result.index)
        KERNELS.timed(RERUN, stream.set_time, TIMELINE_VIDEO, **video)

    def needs_key_frame(self, result: FrameResult) -> bool:
        """True while this sink's video has not started: its first image must be a key frame."""
        return self._need_key and self.encoder.is_video and self.encoder.wants(result.index)

    def _log_image(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        frame = self.encoder.frame(result, key=self._need_key)
        if frame is None:
            return
        if not frame.is_video:
            _log(stream, ENTITY_IMAGE, rr.EncodedImage, contents=frame.data, media_type="image/jpeg")
            return
        if self._need_key and not frame.key:
            return  # a stream cannot start between key frames; the encoder's next one comes soon
        self._need_key = False
        # rerun reads is_keyframe as a sparse marker: only key frames carry it (a `false` on every
        # other sample makes `rerun rrd optimize` refuse to regroup the video by key frame)
        key = {"is_keyframe": True} if frame.key else {}
        _log(stream, ENTITY_IMAGE, rr.VideoStream.from_fields, sample=frame.data, **key)

    def _log_boxes(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        drawn = person_boxes(result.people, result.tracks)
        xyxy = np.asarray([box.xyxy_px for box in drawn], np.float32).reshape(-1, 4)
        labels = [box.label for box in drawn]
        colors = [_rgba(box.track_id, 255 if box.seen else COASTING_ALPHA) for box in drawn]
        # rerun wraps a box's label to the box width (so "id 3 · 7.4 m" breaks on a distant person);
        # a point's label does not wrap. It is drawn below its point: under the box, or inside its
        # top where the box reaches the bottom of the image, and never past the image's sides. Boxes
        # and label points share the entity (their components are tagged by archetype): one chunk
        # per flush, not two. An empty batch clears last frame's (rerun shows the latest otherwise);
        # centres and half sizes are rerun's own form (its XYXY conversion is Python, per call).
        size = (self.rig.width_px, self.rig.height_px)
        anchors = np.asarray([label_anchor(box.xyxy_px, size) for box in drawn], np.float32).reshape(-1, 2)

        def archetypes() -> tuple[rr.Boxes2D, rr.Points2D]:
            boxes = rr.Boxes2D(
                centers=(xyxy[:, :2] + xyxy[:, 2:]) / 2,
                half_sizes=(xyxy[:, 2:] - xyxy[:, :2]) / 2,
                labels=labels,
                colors=colors,
                radii=BOX_RADIUS_PX,
                show_labels=False,  # shown by the points; kept here for hover and selection
            )
            points = rr.Points2D(
                anchors,
                labels=labels,
                colors=[label_color(box.track_id) for box in drawn],
                radii=0.0,
                show_labels=True,
            )
            return boxes, points

        KERNELS.timed(RERUN, lambda: stream.log(ENTITY_BOXES, *archetypes()))

    def _log_people_3d(self, stream: rr.RecordingStream, tracks: tuple[Track, ...]) -> None:
        confirmed = [t for t in tracks if t.confirmed]
        _log(
            stream,
            ENTITY_PEOPLE_3D,
            rr.Points3D,
            np.asarray([t.position_m for t in confirmed], np.float32).reshape(-1, 3),
            labels=[track_label(t) for t in confirmed],
            colors=[_rgba(t.track_id, 255 if t.misses == 0 else COASTING_ALPHA) for t in confirmed],
            radii=PERSON_RADIUS_M,
            show_labels=True,
        )

    def _log_distances(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        raw = {
            person.track.track_id: person.observation.distance_m
            for person in result.people
            if person.track is not None and person.observation.distance_m is not None
        }
        slots, gone = self._slots.update([track.track_id for track in result.tracks])
        for track_id, slot in gone.items():  # a gap before the slot's next owner: no line between them
            for kind in self._plotted.pop(track_id, ()):
                self._scalar(
                    series_entity(slot, kind), result, [math.nan, math.nan] if kind == "distance" else math.nan
                )
        for track in result.tracks:
            slot = slots[track.track_id]
            observed = raw.get(track.track_id)
            # always two instances: a row of one would change the series' shape (rerun warns)
            distances = [track.distance_m, math.nan if observed is None else observed]
            self._series(stream, slot, track.track_id, "distance", result, distances)
            self._series(stream, slot, track.track_id, "closing", result, track.closing_speed_mps)
            ttc = track.ttc_s
            if ttc is not None and ttc <= TTC_PLOT_MAX_S:
                self._series(stream, slot, track.track_id, "ttc", result, ttc)

    def _series(
        self,
        stream: rr.RecordingStream,
        slot: int,
        track_id: int,
        kind: str,
        result: FrameResult,
        value: float | list[float],
    ) -> None:
        """One value of a track's series on its slot, styled with the track's name and colour from
        its first value of this kind on (a track that never approaches draws no time to collision)."""
        entity = series_entity(slot, kind)
        plotted = self._plotted.setdefault(track_id, set())
        if kind not in plotted:
            plotted.add(kind)
            stream.log(entity, series_style(track_id, kind, _rgba(track_id)))  # at this frame, on
        self._scalar(entity, result, value)

    def _log_stage_times(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        """The stage times as one entity of several series (one chunk per send, not one per stage); a
        stage that did not run on a frame took 0 ms there."""
        if any(stage not in self._stages for stage in result.timings_ms):
            self._stages += [stage for stage in result.timings_ms if stage not in self._stages]
            # rerun's automatic colours are often alike; borrow the palette, by first appearance
            names = [f"{stage} (ms)" for stage in self._stages]
            colors = [track_color(k + 1) for k in range(len(self._stages))]
            stream.log(ENTITY_TIMING, rr.SeriesLines(names=names, colors=colors), static=True)
        if self._stages:
            self._scalar(ENTITY_TIMING, result, [float(result.timings_ms.get(stage, 0.0)) for stage in self._stages])

    def _log_alerts(self, stream: rr.RecordingStream, result: FrameResult) -> None:
        for event in result.events:
            level = rr.TextLogLevel.WARN if event.kind == "enter" else rr.TextLogLevel.INFO
            _log(stream, ENTITY_ALERTS, rr.TextLog, event_text(event), level=level)
            if event.kind == "enter":
                self._alerting.add((event.track_id, event.rule))
            else:
                self._alerting.discard((event.track_id, event.rule))
        if self.alert_distance_m is None and self.alert_ttc_s is None:
            return
        if self.alert_distance_m is not None:
            self._scalar(ENTITY_ALERT_THRESHOLD, result, self.alert_distance_m)
        # drawn over the people's own boxes and points; empty batches clear them when the alert ends
        in_alert = {track_id for track_id, _ in self._alerting}
        alerting = [t for t in result.tracks if t.track_id in in_alert]
        labels = [f"ALERT {track_label(t)}" for t in alerting]
        _log(
            stream,
            ENTITY_ALERT_BOXES,
            rr.Boxes2D,
            array=np.asarray([t.xyxy_px for t in alerting], np.float32).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYXY,
            labels=labels,
            colors=[ALERT_RGB] * len(alerting),
            radii=ALERT_BOX_RADIUS_PX,
            show_labels=False,
        )
        _log(
            stream,
            ENTITY_ALERT_POINTS,
            rr.Points3D,
            np.asarray([t.position_m for t in alerting], np.float32).reshape(-1, 3),
            labels=labels,
            colors=[ALERT_RGB] * len(alerting),
            radii=ALERT_RADIUS_M,
            show_labels=True,
        )

    def _log_depth(self, stream: rr.RecordingStream, disparity_px: np.ndarray) -> None:
        small = subsample(disparity_px, self.rig)
        if self.disparity_max_px is None:
            self.disparity_max_px = colour_scale_px(small)
        png, fields = depth_image(small, self.rig, self.disparity_max_px)
        _log(stream, ENTITY_DEPTH_IMAGE, rr.EncodedDepthImage, png, **fields)

    def _require_open(self) -> rr.RecordingStream:
        if self._stream is None:
            raise RuntimeError("RerunSink is closed")
        return self._stream


def _log(stream: rr.RecordingStream, entity: str, archetype: Any, *args: Any, **fields: Any) -> None:
    """`stream.log(entity, archetype(*args, **fields))`, metered as the SDK's work: building an
    archetype is its conversion to Arrow, in Python, as much the SDK's as the logging itself."""
    KERNELS.timed(RERUN, lambda: stream.log(entity, archetype(*args, **fields)))
