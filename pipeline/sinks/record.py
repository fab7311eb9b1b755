"""FrameResult → the plain JSON record shared by the JSONL file and the MCAP tracks channel.

The field names are a public format (other tools read them): keep them stable.
"""

from __future__ import annotations

from typing import Any

from pipeline.types import FrameResult, Person


def _rounded(values: tuple[float, ...] | None, digits: int) -> list[float] | None:
    return None if values is None else [round(float(v), digits) for v in values]


def _maybe(value: float | None, digits: int) -> float | None:
    return None if value is None else round(float(value), digits)


def person_record(person: Person) -> dict[str, Any]:
    obs, track = person.observation, person.track
    return {
        "track_id": None if track is None else track.track_id,
        "bbox_xyxy": _rounded(obs.detection.xyxy_px, 2),
        "score": round(float(obs.detection.score), 4),
        "disparity_px": _maybe(obs.disparity_px, 4),
        "xyz_m": _rounded(obs.position_m, 4),
        "distance_m": _maybe(obs.distance_m, 4),
        "distance_smoothed_m": None if track is None else round(track.distance_m, 4),
        "sigma_m": _maybe(obs.sigma_m, 4),
        "velocity_mps": None if track is None else _rounded(track.velocity_mps, 4),
    }


def frame_record(result: FrameResult) -> dict[str, Any]:
    """One processed pair: `{"frame", "t_ns", "sync_ms", "people": [...]}`."""
    return {
        "frame": result.index,
        "t_ns": result.timestamp_ns,
        "sync_ms": round(result.sync_ms, 3),
        "people": [person_record(p) for p in result.people],
    }
