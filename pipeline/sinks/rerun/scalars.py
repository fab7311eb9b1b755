"""The rerun sink's plots: their entity paths, their series' styles and the scalar samples buffered
and sent as columns."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from pipeline.core.kernels import KERNELS, RERUN
from pipeline.sinks.names import (
    ENTITY_CLOSING,
    ENTITY_DISTANCE,
    ENTITY_TTC,
    TIMELINE_FRAME,
    TIMELINE_VIDEO,
)

SCALARS_MAX_AGE_S = 0.25  # with a viewer: its plots trail the image by no more than this
# A file alone: each send is a chunk per series, and a chunk costs ~1.5 KB of the file beside its
# few values (a ten-minute drive's plots sent every second were 42,000 of its 48,650 chunks). So a
# series is sent when it pauses (no one on its slot for a frame) and otherwise every 10 s of wall
# time, which is also what a crash can cost of the plots.
FILE_SCALARS_MAX_AGE_S = 10.0
TTC_PLOT_MAX_S = 60.0  # a slow approach's time to collision is not plotted: it would flatten the rest
RAW_ALPHA = 140  # the raw observations' line, fainter than the smoothed one
RAW_WIDTH_PX = 0.75


def series_entity(slot: int, kind: str) -> str:
    """The entity of plot slot `slot` for one kind of series ("distance", "closing" or "ttc"):
    `distance/slot_3`, `closing_speed/slot_3`, `ttc/slot_3`."""
    root = {"distance": ENTITY_DISTANCE, "closing": ENTITY_CLOSING, "ttc": ENTITY_TTC}[kind]
    return f"{root}/slot_{slot}"


class PlotSlots:
    """The plot line (slot) each track is drawn on: the lowest one free when the track first comes,
    given back the frame after it is gone (and not taken again on that frame, so the line breaks).

    A plot so holds as many entities as people were in view at once, not one per person ever seen:
    the ten-minute drive had 2,671 tracks, and rerun's web viewer had loaded half of its compacted
    file after 12 minutes with the ~6,800 entities they made, all of it in one minute without them.
    Each slot's style is logged where its owner changes, so each part of the line carries its
    owner's name and colour (rerun draws a line in the colour logged for each of its parts)."""

    def __init__(self) -> None:
        self._slots: dict[int, int] = {}  # track id → slot

    def update(self, track_ids: list[int]) -> tuple[dict[int, int], dict[int, int]]:
        """Slots for this frame's tracks: (every track's slot, the slots just given back by tracks
        that are gone, track id → slot)."""
        present = set(track_ids)
        gone = {t: slot for t, slot in self._slots.items() if t not in present}
        for t in gone:
            del self._slots[t]
        taken = set(self._slots.values()) | set(gone.values())
        for t in track_ids:
            if t not in self._slots:
                slot = next(k for k in range(len(taken) + 1) if k not in taken)
                self._slots[t] = slot
                taken.add(slot)
        return dict(self._slots), gone


def series_style(track_id: int, kind: str, color: tuple[int, int, int, int]) -> rr.SeriesLines:
    """A track's series style, named "id 3" in the legends: the smoothed distance a line with the raw
    observations a thin, fainter one beside it ("id 3 raw"); closing speed and time to collision."""
    if kind == "distance":
        return rr.SeriesLines(
            names=[f"id {track_id}", f"id {track_id} raw"],
            colors=[color, (*color[:3], RAW_ALPHA)],
            widths=[2.0, RAW_WIDTH_PX],
        )
    return rr.SeriesLines(names=[f"id {track_id}"], colors=[color])


class ScalarColumns:
    """Scalar samples buffered per entity and sent as columns: one `send_columns` per entity every
    few frames instead of one `log` call per value (a frame has twenty: stage times, distances,
    sync), which was a fifth of the sink's time. A sample is one value, or a list of them for an
    entity that holds several series (one per instance, like the stage times).

    An entity is sent once its oldest sample is `max_age_s` old (so a live viewer's plots trail its
    image by no more than that) and, with `send_paused`, as soon as a frame passes without a sample
    for it: a series that stops goes out whole, as one chunk."""

    def __init__(self, max_age_s: float = SCALARS_MAX_AGE_S, *, send_paused: bool = False) -> None:
        self.max_age_s = max_age_s
        self.send_paused = send_paused
        self._rows: dict[str, _Rows] = {}

    def add(self, entity: str, index: int, t_ns: int, value: float | list[float]) -> None:
        rows = self._rows.get(entity)
        if rows is None:
            rows = self._rows[entity] = _Rows(time.monotonic())
        rows.frames.append(index)
        rows.times.append(t_ns)
        rows.values.append(value)

    def send_due(self, stream: rr.RecordingStream, index: int, video_is_timestamp: bool) -> None:
        """Send what is due after frame `index` has added its samples."""
        now = time.monotonic()
        for entity in [
            entity
            for entity, rows in self._rows.items()
            if now - rows.since >= self.max_age_s or (self.send_paused and rows.frames[-1] < index)
        ]:
            self._send(stream, entity, self._rows.pop(entity), video_is_timestamp)

    def send(self, stream: rr.RecordingStream, video_is_timestamp: bool) -> None:
        """Send everything buffered (at close)."""
        rows, self._rows = self._rows, {}
        for entity, entity_rows in rows.items():
            self._send(stream, entity, entity_rows, video_is_timestamp)

    @staticmethod
    def _send(stream: rr.RecordingStream, entity: str, rows: _Rows, video_is_timestamp: bool) -> None:
        video = (
            rr.TimeColumn(TIMELINE_VIDEO, timestamp=np.array(rows.times, "datetime64[ns]"))
            if video_is_timestamp
            else rr.TimeColumn(TIMELINE_VIDEO, duration=np.array(rows.times, "timedelta64[ns]"))
        )
        indexes = [rr.TimeColumn(TIMELINE_FRAME, sequence=rows.frames), video]
        values = rows.values
        if isinstance(values[0], list):  # several series: one row of instances per sample
            columns = rr.Scalars.columns(scalars=np.concatenate(values)).partition([len(v) for v in values])
        else:
            columns = rr.Scalars.columns(scalars=values)
        KERNELS.timed(RERUN, stream.send_columns, entity, indexes=indexes, columns=columns)


@dataclass(slots=True)
class _Rows:
    """One entity's buffered samples, since the monotonic time its oldest came."""

    since: float
    frames: list[int] = field(default_factory=list)
    times: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
