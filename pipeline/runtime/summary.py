"""Processed `FrameResult`s and the input's report → a run's summary: counts, pairing, times, lines to print."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

from pipeline.calib.autocalib import APPROXIMATE_NOTE
from pipeline.core.config import AlertConfig
from pipeline.core.kernels import KERNELS
from pipeline.core.types import FrameResult, Observation, StereoRig
from pipeline.io.protocol import CameraStats, InputReport
from pipeline.io.sync import PairingStats

KERNEL_SAMPLE_EVERY = 20  # pairs between the kernel meter's samples (each reads /proc)


@dataclass(slots=True)
class Summary:
    """What a run did: counts per side, pairing, people, tracks, alerts, times per stage."""

    frames_left: int = 0
    frames_right: int = 0
    skipped_left: int = 0
    skipped_right: int = 0
    processed: int = 0
    people: int = 0
    ranged: int = 0
    tracks: int = 0
    # boxes the height check dropped, and the (min, max) implied height and distance among them
    implausible: int = 0
    implausible_height_m: tuple[float, float] | None = None
    implausible_distance_m: tuple[float, float] | None = None
    rig: StereoRig | None = None  # the rectified rig, once known: implied heights of dropped boxes
    alerts: int = 0  # alerts raised ("enter" events)
    alert_distance_m: float | None = None  # None: distance alerts off
    alert_ttc_s: float | None = None  # None: time-to-collision alerts off
    interrupted: bool = False
    approximate: bool = False  # the rig came from calib auto
    wall_s: float = 0.0
    pairing: PairingStats = field(default_factory=PairingStats)
    stage_ms: dict[str, float] = field(default_factory=dict)
    done_s: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))  # when each result came out
    ages_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))  # live: each result's age
    cameras: list[CameraStats] = field(default_factory=list)  # live: per stream
    track_ids: set[int] = field(default_factory=set, repr=False)
    # with the kernel meter on (bench): (pairs done, process CPU s, kernel CPU ms so far) now and then
    kernel_samples: list[tuple[int, float, dict[str, float]]] = field(default_factory=list)

    def add(self, result: FrameResult) -> None:
        """Count one processed pair; sink times arrive from the writing thread at the end."""
        self.processed += 1
        self.done_s.append(time.monotonic())
        if KERNELS.enabled and self.processed % KERNEL_SAMPLE_EVERY == 0:
            self.kernel_samples.append((self.processed, time.process_time(), KERNELS.snapshot()))
        self.people += len(result.people)
        self.ranged += sum(1 for p in result.people if p.observation.position_m is not None)
        for o in result.implausible:
            self._count_implausible(o)
        self.alerts += sum(1 for e in result.events if e.kind == "enter")
        if result.age_ms is not None:
            self.ages_ms.append(result.age_ms)
        self.track_ids.update(t.track_id for t in result.tracks)
        self.tracks = len(self.track_ids)
        self.add_stage_ms(result.timings_ms)

    def _count_implausible(self, o: Observation) -> None:
        self.implausible += 1
        if o.position_m is None or o.disparity_px is None or self.rig is None:
            return
        z = self.rig.depth_m(o.disparity_px)
        h = o.detection.height_px * z / self.rig.focal_px
        d = float(o.distance_m or 0.0)
        lo, hi = self.implausible_height_m or (h, h)
        self.implausible_height_m = (min(lo, h), max(hi, h))
        lo, hi = self.implausible_distance_m or (d, d)
        self.implausible_distance_m = (min(lo, d), max(hi, d))

    def _implausible_line(self) -> str:
        where = ""
        if self.implausible_height_m and self.implausible_distance_m:
            (h0, h1), (d0, d1) = self.implausible_height_m, self.implausible_distance_m
            where = f", {h0:.2f}-{h1:.2f} m tall at {d0:.1f}-{d1:.1f} m"
        return (
            f"height check: {self.implausible} boxes dropped{where}: not upright people "
            "(poles, floor texture, or people seen from above)"
        )

    def add_stage_ms(self, stage_ms: dict[str, float]) -> None:
        for name, ms in stage_ms.items():
            self.stage_ms[name] = self.stage_ms.get(name, 0.0) + ms

    @classmethod
    def for_alerts(cls, alerts: AlertConfig) -> Summary:
        """An empty summary that reports the alert rules in force."""
        return cls(
            alert_distance_m=alerts.distance_m if alerts.distance_m > 0 else None,
            alert_ttc_s=alerts.ttc_s if alerts.ttc_s > 0 else None,
        )

    def add_input(self, report: InputReport, pairing: PairingStats) -> None:
        """Frames read and skipped per side, the cameras' statistics and the pairing, once the input is done."""
        self.pairing = pairing
        self.frames_left, self.frames_right = report.frames_read
        self.skipped_left, self.skipped_right = report.skipped
        self.cameras = list(report.cameras)

    def lines(self) -> list[str]:
        p = self.pairing
        n = max(1, self.processed)
        how = {
            "auto": f"estimated from the content, confidence {p.confidence or 0:.2f}",
            "offset": "given",
            "none": "none: paired by index",
            "hardware": "none: one side-by-side sensor",
            "live": "live: the newest pair, nearest in time",
        }[p.mode]
        out = [
            f"frames read: left {self.frames_left}, right {self.frames_right}; "
            f"corrupt skipped: left {self.skipped_left}, right {self.skipped_right}",
            f"sync: offset {p.offset_ns / 1e6:+.1f} ms ({how}), tolerance {p.tolerance_ns / 1e6:.1f} ms",
            f"pairs processed: {self.processed} (unpaired: left {p.dropped_left}, right {p.dropped_right})",
            f"people: {self.people} detections, {self.ranged} ranged, {self.tracks} tracks",
            *([self._implausible_line()] if self.implausible else []),
            *([f"alerts: {self.alerts} ({self._alert_rules()})"] if self._alert_rules() else []),
            "ms per frame: " + ", ".join(f"{k} {v / n:.1f}" for k, v in self.stage_ms.items()),
            f"wall time: {self.wall_s:.1f} s ({self.processed / max(self.wall_s, 1e-9):.2f} fps)",
        ]
        out[-1:-1] = self._live_lines()
        if self.approximate:
            out.insert(0, APPROXIMATE_NOTE)
        if self.interrupted:
            out.insert(0, f"interrupted: outputs closed with the {self.processed} frames processed so far")
        return out

    def _alert_rules(self) -> str:
        rules = []
        if self.alert_distance_m is not None:
            rules.append(f"people closer than {self.alert_distance_m:.2f} m")
        if self.alert_ttc_s is not None:
            rules.append(f"people within {self.alert_ttc_s:.1f} s of reaching the camera")
        return "; ".join(rules)

    def _live_lines(self) -> list[str]:
        out = []
        if self.ages_ms:
            q = sorted(self.ages_ms)
            p50, p90, p99 = (q[min(len(q) - 1, int(f * len(q)))] for f in (0.5, 0.9, 0.99))
            out.append(
                f"latency (age of a pair when its result came out): p50 {p50:.0f}, p90 {p90:.0f}, "
                f"p99 {p99:.0f}, max {q[-1]:.0f} ms"
            )
        for c in self.cameras:
            line = f"camera {c.name}: captured {c.captured}, processed {c.processed}, dropped {c.dropped}"
            if c.before_start:
                line += f" (and {c.before_start} before the pipeline was ready)"
            if c.gaps_s:
                line += f"; reconnected {len(c.gaps_s)}x, gaps " + ", ".join(f"{g:.1f} s" for g in c.gaps_s)
            if c.lost_at_end:
                line += "; lost at the end"
            out.append(line)
        return out
