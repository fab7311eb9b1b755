"""What every stereo source offers (`StereoSource`) and what it reports at the end (`InputReport`).

`pipeline.io.stereo.open_stereo` returns a `StereoSource` for any input: two recordings, one
side-by-side recording, or live cameras and streams. This module holds what they share, so the
live pairer and the recorded ones can use it without importing each other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol, Self

from pipeline.core.types import StereoFrame
from pipeline.io.sync import PairingStats


def never() -> bool:
    """The default `should_stop`: go on to the end of the input."""
    return False


@dataclass(frozen=True, slots=True)
class CameraStats:
    """One stream over a live run: every captured frame was either processed or dropped."""

    name: str
    captured: int
    processed: int
    dropped: int
    skipped: int  # frames of the wrong size (not counted as captured)
    gaps_s: tuple[float, ...]  # each outage, last frame before it to first frame after
    lost_at_end: bool
    before_start: int = 0  # delivered while the pipeline was being built: neither processed nor dropped


@dataclass(frozen=True, slots=True)
class InputReport:
    """Per side (left, right): frames read and corrupt or wrongly sized frames skipped; for live
    input also each camera's statistics (one for a side-by-side camera)."""

    frames_read: tuple[int, int]
    skipped: tuple[int, int]
    cameras: tuple[CameraStats, ...] = ()


class StereoSource(Protocol):
    """An opened stereo input: use it as a context manager (`close()` on exit releases every
    file, capture and reader thread).

    `size` (w, h) of one eye's frames; `fps` nominal (None when unknown); `expected_pairs` as the
    containers or folders say (None when unknown, and for live input); `live` for cameras,
    streams and recordings played in real time (the newest pair, never a queue); `stats` the
    pairing so far (its `mode` is known once the source is open).
    """

    @property
    def left(self) -> str: ...

    @property
    def right(self) -> str | None: ...

    @property
    def size(self) -> tuple[int, int]: ...

    @property
    def fps(self) -> float | None: ...

    @property
    def expected_pairs(self) -> int | None: ...

    @property
    def live(self) -> bool: ...

    @property
    def stats(self) -> PairingStats: ...

    def pairs(self, should_stop: Callable[[], bool] = never) -> Iterator[StereoFrame]:
        """The pairs, until the input ends or `should_stop()` says so (asked between pairs)."""
        ...

    def report(self, processed: int) -> InputReport:
        """Frames read and skipped per side once `processed` pairs have been processed."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...
