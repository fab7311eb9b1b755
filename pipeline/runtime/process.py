"""Stereo pairs → FrameResults: rectify, detect, disparity, range, track. The whole pipeline.

`process` is a generator so tests and tools consume results directly; it neither reads files nor
writes outputs. Each result carries the wall time of every stage in `timings_ms`.

Where the detector runs: inline on every `detect_every`-th pair; for recordings, on a thread of its
own a few pairs ahead (`detect_ahead`, the same results sooner); for live input, on a thread of its
own on the newest pair it is free for (`detect_live`), its boxes joining the tracks on the pair
being processed when they arrive, so no pair's result waits for a detector call.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Generator, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from detectors.base import Detector
from pipeline.core.config import DisparityConfig, RangingConfig
from pipeline.core.kernels import KERNELS
from pipeline.core.schedule import DepthSchedule
from pipeline.core.types import Detection, FrameResult, Observation, StereoFrame, iou
from pipeline.stages.boxflow import BoxFlow
from pipeline.stages.disparity import DisparityMatcher, Range
from pipeline.stages.ranging import locate_with_rejects, measured_part
from pipeline.stages.rectify import Rectified, Rectifier
from pipeline.stages.tracking import Tracker

Box = tuple[float, float, float, float]
_HINT_PX = 8  # a person's disparity is searched for ±8 px around its last


@dataclass(slots=True)
class Stages:
    """The stage objects for one run (they hold state: maps, matcher, tracks)."""

    rectifier: Rectifier
    matcher: DisparityMatcher
    detector: Detector
    ranging: RangingConfig
    tracker: Tracker
    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    detect_every: int = 1
    # fast path: a dense map on frames whose index is a multiple (0: never), at most once per
    # `dense_interval_s` of stream time: the frames the rerun sink logs depth on (`DepthSchedule`)
    dense_every: int = 0
    dense_interval_s: float = 1.0
    box_flow: BoxFlow | None = field(default_factory=BoxFlow)  # None: carry boxes by the 3D prediction
    # recordings: run the detector on its own thread this many pairs ahead of the rest (0: inline)
    detect_ahead: int = 0
    # live input: run the detector on its own thread, never waiting for it (`LiveDetector`)
    detect_live: bool = False


def process(frames: Iterable[StereoFrame | Rectified], stages: Stages) -> Generator[FrameResult, None, None]:
    """Per pair (raw, or prepared ahead by `Rectifier.prepare`): rectify, detect (or, on the frames
    the detector skips, move the last frame's people by optical flow), disparity (the boxes only,
    each searched near its last disparity, plus a coarse dense map now and then; or the full
    frame), range, track."""
    rig = stages.rectifier.rig
    clock = time.perf_counter
    dcfg = stages.disparity
    pool = ThreadPoolExecutor(1, thread_name_prefix="detect") if stages.detect_ahead > 0 else None
    source: Iterator[tuple[StereoFrame | Rectified, Future | None]] = (
        _detecting_ahead(frames, stages, pool) if pool is not None else ((frame, None) for frame in frames)
    )
    live = LiveDetector(stages.detector, stages.detect_every) if stages.detect_live else None
    depth = DepthSchedule(stages.dense_every, stages.dense_interval_s) if stages.dense_every else None
    previous_grey: np.ndarray | None = None
    previous: list[Observation] = []
    try:
        for k in itertools.count():
            t0 = clock()
            item = next(source, None)
            if item is None:
                return
            given, pending = item
            t1 = clock()
            rect = given if isinstance(given, Rectified) else stages.rectifier.prepare(given)
            frame = rect.frame
            left_grey = KERNELS.timed("grey", cv2.cvtColor, rect.left, cv2.COLOR_BGR2GRAY)
            right_grey = rect.right_grey  # rectified where the matcher and the ranging read it
            t2 = clock()
            detected = k % stages.detect_every == 0 if live is None else False
            detector_ms = None
            arrived = live.poll(left_grey) if live is not None else None
            if arrived is not None:
                # boxes of an earlier pair, followed through every pair since to this one
                detections, detector_ms = _follow(arrived, stages.box_flow), arrived.ms
                detected = True
            elif pending is not None:
                detections = pending.result()  # "detect" then times only the wait for what was not done yet
            elif detected:
                detections = KERNELS.timed("detect", stages.detector, rect.left, frame_index=frame.index)
            elif stages.box_flow is not None and previous_grey is not None:
                moved = stages.box_flow(previous_grey, left_grey, [o.detection.xyxy_px for o in previous])
                detections = [Detection(box, o.detection.score) for box, o in zip(moved, previous) if box is not None]
            else:
                detections = stages.tracker.carry(frame.timestamp_ns)
            previous_grey = left_grey
            if live is not None:
                live.offer(rect.left, left_grey, frame.index)
            t3 = clock()
            if dcfg.region == "full":
                disparity = stages.matcher(left_grey, right_grey)
            else:
                dense = None
                if depth is not None and depth.due(frame.index, frame.timestamp_ns):
                    dense = stages.matcher.dense(left_grey, right_grey, dcfg.dense_scale)
                boxes = [d.xyxy_px for d in detections]
                hints = disparity_hints(boxes, [(o.detection.xyxy_px, o.disparity_px) for o in previous])
                # a person seen a frame ago is searched near their last disparity; a new box over
                # the whole range: narrowed to the disparities where it would be a body, a box that
                # is none (floor texture from above) found a match there and passed as a person
                expected: list[Range | None] = [
                    None if hint is None else (hint - _HINT_PX, hint + _HINT_PX) for hint in hints
                ]
                # only the part of each box the ranging reads is matched
                parts = [measured_part(box, stages.ranging) for box in boxes]
                disparity = stages.matcher.regions(left_grey, right_grey, parts, into=dense, expected=expected)
            t4 = clock()
            observations, implausible = locate_with_rejects(
                detections, disparity, rig, stages.ranging, left_grey, right_grey
            )
            previous = observations  # plausible people: carried to the next frame, their disparity its hint
            t5 = clock()
            people, tracks = stages.tracker.update(observations, frame.timestamp_ns, detected)
            t6 = clock()
            yield FrameResult(
                index=frame.index,
                timestamp_ns=frame.timestamp_ns,
                sync_residual_ns=frame.sync_residual_ns,
                image=rect.left,
                disparity=disparity,
                people=tuple(people),
                tracks=tuple(tracks),
                arrived_s=frame.arrived_s,
                implausible=tuple(implausible),
                timings_ms={
                    "wait": (t1 - t0) * 1e3,  # for the next pair (read, paired, rectified ahead when prefetched)
                    "rectify": (t2 - t1) * 1e3,  # with the grey conversion; ~0 for the remap when done ahead
                    **_detect_timings((t3 - t2) * 1e3, detected, detector_ms),
                    "disparity": (t4 - t3) * 1e3,
                    "range": (t5 - t4) * 1e3,
                    "track": (t6 - t5) * 1e3,
                },
            )
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if live is not None:
            live.close()


def _detect_timings(ms: float, detected: bool, detector_ms: float | None) -> dict[str, float]:
    """The pair's "detect" or "flow" time; live, the flow that followed the detector's boxes here
    and, as "detect", the call itself on its own thread (off this pair's critical path)."""
    if detector_ms is not None:
        return {"flow": ms, "detect": detector_ms}
    return {"detect" if detected else "flow": ms}


@dataclass(frozen=True, slots=True, eq=False)
class Arrival:
    """A detector call's boxes, computed on the first of `greys` (the grey left images of that pair
    and of every pair since, the current one last), and the call's wall time."""

    detections: list[Detection]
    greys: list[np.ndarray]
    ms: float


class LiveDetector:
    """The detector on its own thread for live input: `offer` a pair after each `poll`.

    `offer` starts a call on the pair when the detector is free and at least `every` pairs have
    passed since the last call started (never more often than the configured cadence; less often
    when a call takes longer than that). `poll` returns the call's boxes on the first pair after it
    finished, with the grey images from its pair to the current one for the flow to follow; at most
    `max_pairs` are kept: boxes older than that are dropped (`stale` counts them), not followed.
    """

    def __init__(self, detector: Detector, every: int, max_pairs: int = 64) -> None:
        self.detector, self.every, self.max_pairs = detector, every, max_pairs
        self.calls = self.stale = 0
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="detect")
        self._future: Future | None = None
        self._greys: list[np.ndarray] = []
        self._since = every  # pairs offered since the last call started: the first pair starts one

    def _call(self, image: np.ndarray, frame_index: int) -> tuple[list[Detection], float]:
        t0 = time.perf_counter()
        detections = KERNELS.timed("detect", self.detector, image, frame_index=frame_index)
        return detections, (time.perf_counter() - t0) * 1e3

    def poll(self, grey: np.ndarray) -> Arrival | None:
        """The boxes of the last call if it has finished (once), else None; `grey` is this pair's."""
        future = self._future
        if future is None or not future.done():
            return None
        self._future = None
        detections, ms = future.result()  # a detector error re-raises here, in the pipeline
        greys, self._greys = self._greys + [grey], []
        if len(greys) > self.max_pairs:
            self.stale += 1
            return None
        return Arrival(detections, greys, ms)

    def offer(self, image: np.ndarray, grey: np.ndarray, frame_index: int) -> None:
        """This pair (BGR left for the detector, its grey for the flow): a call starts on it when due."""
        self._since += 1
        if self._future is not None:
            if len(self._greys) <= self.max_pairs:
                self._greys.append(grey)
            return
        if self._since < self.every:
            return
        self._since = 0
        self.calls += 1
        self._greys = [grey]
        self._future = self._pool.submit(self._call, image, frame_index)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _follow(arrival: Arrival, flow: BoxFlow | None) -> list[Detection]:
    """The arrival's boxes moved pair by pair to the last of its grey images; a box the flow
    loses on the way is dropped (its track coasts until the next call)."""
    detections = arrival.detections
    if flow is None:
        return detections
    for before, after in itertools.pairwise(arrival.greys):
        if not detections:
            break
        moved = flow(before, after, [d.xyxy_px for d in detections])
        detections = [Detection(box, d.score, d.label) for box, d in zip(moved, detections) if box is not None]
    return detections


def _detecting_ahead(
    frames: Iterable[StereoFrame | Rectified], stages: Stages, pool: ThreadPoolExecutor
) -> Iterator[tuple[Rectified, Future | None]]:
    """The pairs rectified, each with its detections on the way (a Future) when the detector is due
    on it: the detector starts on such a pair as soon as it is read, up to `detect_ahead` pairs
    before the rest of the pipeline gets there, so on two cores it overlaps the flow, matching and
    ranging of the pairs in between. The detections are the same as inline, only computed sooner."""
    waiting: deque[tuple[Rectified, Future | None]] = deque()
    source = iter(frames)
    for k in itertools.count():
        while len(waiting) <= stages.detect_ahead:
            frame = next(source, None)
            if frame is None:
                break
            rect = frame if isinstance(frame, Rectified) else stages.rectifier.prepare(frame)
            due = (k + len(waiting)) % stages.detect_every == 0
            waiting.append(
                (
                    rect,
                    pool.submit(KERNELS.timed, "detect", stages.detector, rect.left, frame_index=rect.frame.index)
                    if due
                    else None,
                )
            )
        if not waiting:
            return
        yield waiting.popleft()


def disparity_hints(boxes: list[Box], previous: list[tuple[Box, float | None]]) -> list[float | None]:
    """Per box, the disparity of the last frame's (box, disparity) it overlaps most (IoU ≥ 0.3)."""
    hints: list[float | None] = []
    for box in boxes:
        best, best_iou = None, 0.3
        for prev_box, prev_disparity in previous:
            overlap = iou(box, prev_box)
            if prev_disparity is not None and overlap >= best_iou:
                best, best_iou = prev_disparity, overlap
        hints.append(best)
    return hints
