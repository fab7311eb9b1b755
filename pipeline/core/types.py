"""The data that crosses stage boundaries: rig, frames, disparity, detections, observations, tracks.

Conventions: pixels are in the *rectified left* image unless a name says otherwise; metres and
seconds are in the names (`_m`, `_mps`, `_px`); time is integer nanoseconds (`_ns`); 3D points are
in the rectified left camera frame (x right, y down, z forward, origin at the optical centre).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.errors import CalibrationError

Vec3 = tuple[float, float, float]

# Bounds no real camera reaches: values beyond them are a corrupt or mistyped file, not a lens.
MAX_IMAGE_SIDE_PX = 32768
MAX_FOCAL_PX = 1e6
MAX_PRINCIPAL_PX = 1e6  # |cx|, |cy|, |disparity offset|


def check_rectified_geometry(
    focal_px: float,
    cx_px: float,
    cy_px: float,
    baseline_m: float,
    disparity_offset_px: float,
    size: tuple[int, int] | None,
    where: str = "",
) -> None:
    """Raise CalibrationError (prefixed `where: `) unless the numbers are a rectified rig's: a
    finite positive focal length and baseline, a finite principal point and disparity offset, and
    (when known) a positive integer image size, all within the bounds above."""
    prefix = f"{where}: " if where else ""

    def bad(message: str) -> CalibrationError:
        return CalibrationError(prefix + message)

    values = (focal_px, cx_px, cy_px, baseline_m, disparity_offset_px)
    if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in values):
        raise bad(f"expected numbers for focal length, principal point, baseline and offset, got {values}")
    if not (math.isfinite(focal_px) and 0 < focal_px <= MAX_FOCAL_PX):
        raise bad(f"rectified focal length must be positive pixels (at most {MAX_FOCAL_PX:.0e}), got {focal_px}")
    if not (math.isfinite(baseline_m) and baseline_m > 0):
        raise bad(f"baseline must be positive metres, got {baseline_m}")
    for name, value in (("cx", cx_px), ("cy", cy_px), ("disparity offset", disparity_offset_px)):
        if not (math.isfinite(value) and abs(value) <= MAX_PRINCIPAL_PX):
            raise bad(f"{name} must be a finite number of pixels (|{name}| <= {MAX_PRINCIPAL_PX:.0e}), got {value}")
    if size is not None:
        check_image_size(size, where)


def check_image_size(size: tuple[int, int], where: str = "") -> None:
    """Raise CalibrationError unless `size` is (width, height), positive integers up to MAX_IMAGE_SIDE_PX."""
    prefix = f"{where}: " if where else ""
    ok = (
        len(size) == 2
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in size)
        and all(0 < v <= MAX_IMAGE_SIDE_PX for v in size)
    )
    if not ok:
        shown = "x".join(map(str, size)) if len(size) == 2 else repr(size)
        raise CalibrationError(f"{prefix}image size must be positive, at most {MAX_IMAGE_SIDE_PX} a side, got {shown}")


@dataclass(frozen=True, slots=True)
class StereoRig:
    """The rectified stereo geometry every stage after rectification works in.

    `disparity_offset_px` is cx_right − cx_left (0 after OpenCV's zero-disparity rectification;
    Middlebury's `doffs`), so that Z = f·B / (d + offset).
    """

    focal_px: float
    cx_px: float
    cy_px: float
    baseline_m: float
    width_px: int
    height_px: int
    disparity_offset_px: float = 0.0

    def __post_init__(self) -> None:
        check_rectified_geometry(
            self.focal_px, self.cx_px, self.cy_px, self.baseline_m, self.disparity_offset_px, self.size
        )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, OpenCV's order."""
        return (self.width_px, self.height_px)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 camera matrix of the rectified left camera."""
        return np.array([[self.focal_px, 0.0, self.cx_px], [0.0, self.focal_px, self.cy_px], [0.0, 0.0, 1.0]])

    def depth_m(self, disparity_px: float) -> float:
        """Z = f·B / (d + offset); inf for non-positive effective disparity."""
        d = disparity_px + self.disparity_offset_px
        return self.focal_px * self.baseline_m / d if d > 0 else math.inf

    def disparity_px(self, depth_m: float) -> float:
        """Inverse of `depth_m`."""
        return self.focal_px * self.baseline_m / depth_m - self.disparity_offset_px

    def backproject(self, u_px: float, v_px: float, depth_m: float) -> Vec3:
        """The 3D point at pixel (u, v) and depth Z, in the rectified left camera frame."""
        return (
            (u_px - self.cx_px) * depth_m / self.focal_px,
            (v_px - self.cy_px) * depth_m / self.focal_px,
            depth_m,
        )

    def project(self, point_m: Vec3) -> tuple[float, float]:
        """Pixel (u, v) of a 3D point in the rectified left camera frame."""
        x, y, z = point_m
        return (self.focal_px * x / z + self.cx_px, self.focal_px * y / z + self.cy_px)


@dataclass(frozen=True, slots=True, eq=False)
class StereoFrame:
    """One time-paired left/right image pair (BGR uint8, HxWx3).

    `index` is the left frame's position in the left stream; `timestamp_ns` is the left frame's
    time; `sync_residual_ns` is right − left after the offset.
    `rectified` says whether left/right are already in the rectified geometry.
    `arrived_s` is when the later of the two images arrived (time.monotonic()), for live input only:
    the age of a result is measured from it.
    """

    index: int
    timestamp_ns: int
    left: np.ndarray
    right: np.ndarray
    sync_residual_ns: int = 0
    rectified: bool = False
    arrived_s: float | None = None

    @property
    def sync_ms(self) -> float:
        return self.sync_residual_ns / 1e6


class Disparity:
    """Left-referenced disparity in float32 pixels, NaN where invalid (never SGBM's ×16 int16).

    `coverage` is the fraction of the image the matcher was run on (1 for a full frame; less when
    only the people's boxes were matched), so a silent fall-back to full frames can be caught.
    `dense`: every pixel was matched (a full frame, or a map at reduced resolution with the boxes
    on top): what a depth image may show.

    A map matched only in boxes keeps just their patches (`of_patches`): `region` reads it where
    the ranging does without the rest, NaN, ever being made (at 720p a 3.7 MB image a frame, held
    by every result in flight); `values_px` makes the whole image, once, for a caller that needs it.
    """

    __slots__ = ("_values", "_patches", "shape", "coverage", "dense")

    def __init__(self, values_px: np.ndarray, coverage: float = 1.0, dense: bool = True) -> None:
        self._values: np.ndarray | None = values_px
        self._patches: tuple[tuple[int, int, np.ndarray], ...] = ()
        self.shape: tuple[int, int] = (values_px.shape[0], values_px.shape[1])
        self.coverage, self.dense = coverage, dense

    @classmethod
    def of_patches(
        cls, shape: tuple[int, int], patches: list[tuple[int, int, np.ndarray]], coverage: float
    ) -> Disparity:
        """An image of `shape`, NaN but for `patches` (top row, left column, values), later ones
        over earlier ones where they overlap; not dense."""
        disparity = cls.__new__(cls)
        disparity._values, disparity._patches = None, tuple(patches)
        disparity.shape, disparity.coverage, disparity.dense = (int(shape[0]), int(shape[1])), coverage, False
        return disparity

    @property
    def values_px(self) -> np.ndarray:
        if self._values is None:
            self._values = self.region(slice(0, self.shape[0]), slice(0, self.shape[1]))
            self._patches = ()
        return self._values

    def region(self, rows: slice, cols: slice) -> np.ndarray:
        """`values_px[rows, cols]` (two slices of step 1). Of a patch map: a view of the patch on top
        there when it holds the whole region (a box's own, as the ranging reads it), else made from
        the patches it meets."""
        if self._values is not None:
            return self._values[rows, cols]
        r0, r1, _ = rows.indices(self.shape[0])
        c0, c1, _ = cols.indices(self.shape[1])
        met = [
            (top, left, values)
            for top, left, values in self._patches
            if top < r1 and r0 < top + values.shape[0] and left < c1 and c0 < left + values.shape[1]
        ]
        if met:
            top, left, values = met[-1]
            if top <= r0 and r1 <= top + values.shape[0] and left <= c0 and c1 <= left + values.shape[1]:
                return values[r0 - top : r1 - top, c0 - left : c1 - left]
        out = np.full((max(0, r1 - r0), max(0, c1 - c0)), np.nan, np.float32)
        for top, left, values in met:
            a0, a1 = max(r0, top), min(r1, top + values.shape[0])
            b0, b1 = max(c0, left), min(c1, left + values.shape[1])
            out[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0] = values[a0 - top : a1 - top, b0 - left : b1 - left]
        return out


def iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True, slots=True)
class Detection:
    """One person box in rectified-left pixels, (x1, y1, x2, y2) with x2 > x1, y2 > y1."""

    xyxy_px: tuple[float, float, float, float]
    score: float
    label: str = "person"

    @property
    def width_px(self) -> float:
        return self.xyxy_px[2] - self.xyxy_px[0]

    @property
    def height_px(self) -> float:
        return self.xyxy_px[3] - self.xyxy_px[1]

    @property
    def centre_px(self) -> tuple[float, float]:
        x1, y1, x2, y2 = self.xyxy_px
        return ((x1 + x2) / 2.0, (y1 + y2) / 2.0)


@dataclass(frozen=True, slots=True)
class Observation:
    """A detection ranged by stereo.

    `position_m` is the person's body centre (see `pipeline.stages.ranging`), None when the box had too
    few valid disparities; `sigma_m` is the 1-σ depth uncertainty σZ = Z²·σd/(f·B).
    """

    detection: Detection
    disparity_px: float | None = None
    position_m: Vec3 | None = None
    sigma_m: float | None = None

    @property
    def distance_m(self) -> float | None:
        return None if self.position_m is None else math.hypot(*self.position_m)


@dataclass(frozen=True, slots=True)
class Track:
    """A Kalman-smoothed person: state after this frame's update (or prediction, when missed), or,
    for a recording, revised by the fixed-lag smoother with the frames after it.

    `sigma_m` is the 1-σ of the position's depth, `velocity_sigma_mps` the 1-σ of each velocity
    component (None when unknown).
    """

    track_id: int
    position_m: Vec3
    velocity_mps: Vec3
    sigma_m: float
    hits: int
    misses: int
    age_ns: int
    confirmed: bool
    xyxy_px: tuple[float, float, float, float]
    velocity_sigma_mps: Vec3 | None = None

    @property
    def distance_m(self) -> float:
        return math.hypot(*self.position_m)

    @property
    def closing_speed_mps(self) -> float:
        """Speed along the line of sight towards the camera (m/s): −v·p/|p|, positive when approaching."""
        d = self.distance_m
        if not (d > 0 and math.isfinite(d)):
            return 0.0
        return -sum(v * p for v, p in zip(self.velocity_mps, self.position_m)) / d

    @property
    def ttc_s(self) -> float | None:
        """Time to collision (s): distance / closing speed while approaching, None otherwise."""
        closing = self.closing_speed_mps
        return self.distance_m / closing if closing > 0 else None

    @property
    def closing_speed_sigma_mps(self) -> float | None:
        """1-σ of the closing speed from the velocity's (per-axis) uncertainty, None when unknown."""
        d = self.distance_m
        if self.velocity_sigma_mps is None or not (d > 0 and math.isfinite(d)):
            return None
        return math.sqrt(sum((s * p / d) ** 2 for s, p in zip(self.velocity_sigma_mps, self.position_m)))

    @property
    def state(self) -> str:
        if not self.confirmed:
            return "tentative"
        return "tracked" if self.misses == 0 else "coasting"


@dataclass(frozen=True, slots=True)
class Person:
    """One person seen in this frame: the observation and, once associated, its track."""

    observation: Observation
    track: Track | None = None


@dataclass(frozen=True, slots=True)
class AlertEvent:
    """A tracked person came closer than the alert distance (`kind` "enter") or left again ("exit")."""

    kind: str
    track_id: int
    distance_m: float
    threshold_m: float
    timestamp_ns: int
    frame_index: int
    position_m: tuple[float, float, float]
    reason: str = ""  # enter: "closer"; exit: "farther" (beyond threshold + hysteresis) or "lost" (track ended)
    # "distance" (closer than threshold_m) or "ttc" (would reach the camera within threshold_s):
    # for ttc enter "sooner", exit "later" (beyond threshold_s + hysteresis, or no longer approaching)
    rule: str = "distance"
    ttc_s: float | None = None
    threshold_s: float | None = None


@dataclass(frozen=True, slots=True, eq=False)
class FrameResult:
    """Everything the pipeline knows about one pair, as the sinks receive it.

    `image` is the rectified left BGR image (the sinks encode it, once, in `pipeline.sinks.encoding`);
    `tracks` holds every confirmed live track (including ones coasting through a
    miss); `timings_ms` is per-stage wall time for this frame.
    """

    index: int
    timestamp_ns: int
    sync_residual_ns: int
    image: np.ndarray
    disparity: Disparity
    people: tuple[Person, ...]
    tracks: tuple[Track, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)
    arrived_s: float | None = None  # live input: when the pair arrived (time.monotonic())
    events: tuple[AlertEvent, ...] = ()  # proximity alerts raised or cleared on this frame
    age_ms: float | None = None  # live input: how old the pair was when `process` yielded this result
    # ranged boxes the height check left out: implied body height outside the configured range
    # (a pole or floor texture, or a person seen from above, whose box is their footprint)
    implausible: tuple[Observation, ...] = ()

    @property
    def sync_ms(self) -> float:
        return self.sync_residual_ns / 1e6
