"""Stereo pairs → FrameResults: rectify, disparity, detect, range, track. The whole pipeline.

`process` is a generator so tests and tools consume results directly; it neither reads files nor
writes outputs. Each result carries the wall time of every stage in `timings_ms`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2

from detectors.base import Detector
from pipeline.config import RangingConfig
from pipeline.disparity import DisparityMatcher
from pipeline.ranging import locate
from pipeline.rectify import Rectifier
from pipeline.tracking import Tracker
from pipeline.types import FrameResult, StereoFrame


@dataclass(slots=True)
class Stages:
    """The stage objects for one run (they hold state: maps, matcher, tracks)."""

    rectifier: Rectifier
    matcher: DisparityMatcher
    detector: Detector
    ranging: RangingConfig
    tracker: Tracker


def process(frames: Iterable[StereoFrame], stages: Stages) -> Iterator[FrameResult]:
    rig = stages.rectifier.rig
    clock = time.perf_counter
    source = iter(frames)
    while True:
        t0 = clock()
        frame = next(source, None)
        if frame is None:
            return
        t1 = clock()
        rect = stages.rectifier(frame)
        t2 = clock()
        left_grey = cv2.cvtColor(rect.left, cv2.COLOR_BGR2GRAY)
        right_grey = cv2.cvtColor(rect.right, cv2.COLOR_BGR2GRAY)
        disparity = stages.matcher(left_grey, right_grey)
        t3 = clock()
        detections = stages.detector(rect.left, frame_index=frame.index)
        t4 = clock()
        observations = locate(detections, disparity, rig, stages.ranging, left_grey, right_grey)
        t5 = clock()
        people, tracks = stages.tracker.update(observations, frame.timestamp_ns)
        t6 = clock()
        yield FrameResult(
            index=frame.index,
            timestamp_ns=frame.timestamp_ns,
            sync_residual_ns=frame.sync_residual_ns,
            image=rect.left,
            disparity=disparity,
            people=tuple(people),
            tracks=tuple(tracks),
            timings_ms={
                "read+pair": (t1 - t0) * 1e3,
                "rectify": (t2 - t1) * 1e3,
                "disparity": (t3 - t2) * 1e3,
                "detect": (t4 - t3) * 1e3,
                "range": (t5 - t4) * 1e3,
                "track": (t6 - t5) * 1e3,
            },
        )
