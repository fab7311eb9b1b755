"""Raw stereo pair → rectified pair, with maps computed once and one `remap` per image; or, for the
pipeline, the rectified left image and a right one rectified only where the matcher reads it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core.calibration import AnyCalibration, Calibration, at_size, rectification, rig_from_projections
from pipeline.core.kernels import KERNELS
from pipeline.core.types import StereoFrame


class Rectifier:
    """`stereoRectify` + `initUndistortRectifyMap` once (fixed-point maps); `__call__` per frame.

    For a calibration of already-rectified images it passes frames through untouched; a camera's
    factory calibration is taken at `size` (`FactoryCalibration.at`).
    `alpha = 0` keeps only valid pixels (no black borders for the matcher to trip on).
    """

    def __init__(self, calibration: AnyCalibration, size: tuple[int, int], alpha: float = 0.0) -> None:
        self._maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
        c = at_size(calibration, size)
        if not isinstance(c, Calibration):
            self.rig = c.rig(size)
            return
        R1, R2, P1, P2, _Q = rectification(c, size, alpha)
        self.R1, self.R2, self.P1, self.P2 = R1, R2, P1, P2
        self._maps = (
            cv2.initUndistortRectifyMap(c.K1, c.D1, R1, P1, size, cv2.CV_16SC2),
            cv2.initUndistortRectifyMap(c.K2, c.D2, R2, P2, size, cv2.CV_16SC2),
        )
        self.rig = rig_from_projections(P1, P2, size, c.source)

    @property
    def passthrough(self) -> bool:
        return self._maps is None

    def __call__(self, frame: StereoFrame) -> StereoFrame:
        if self._maps is None or frame.rectified:
            return frame
        return remap_pair(frame, self._maps)

    def prepare(self, frame: StereoFrame) -> Rectified:
        """`frame` for the pipeline (`prepare_pair`)."""
        return prepare_pair(frame, self._maps)


class RemappedGrey:
    """One BGR image's rectified grey version (HxW uint8), computed only where it is read.

    `grey[rows, cols]` (two slices of step 1) remaps that region through its part of the maps and
    converts it to grey, or slices a region already computed that contains it; `np.asarray(grey)`
    computes it whole. Every pixel is what `cvtColor(remap(image))` gives there: remap and the grey
    conversion work pixel by pixel. `maps` None: the image is rectified already, only converted.
    Not shared between threads.
    """

    def __init__(self, image: np.ndarray, maps: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self._image, self._maps = image, maps
        self.shape: tuple[int, int] = (image.shape[0], image.shape[1])
        self._whole: np.ndarray | None = None
        self._regions: list[tuple[int, int, int, int, np.ndarray]] = []  # r0, r1, c0, c1, pixels

    def __getitem__(self, key: tuple[slice, slice]) -> np.ndarray:
        rows, cols = key
        h, w = self.shape
        r0, r1, rstep = rows.indices(h)
        c0, c1, cstep = cols.indices(w)
        if rstep != 1 or cstep != 1:
            raise ValueError(f"expected two slices of step 1, got {key}")
        r1, c1 = max(r0, r1), max(c0, c1)
        if self._whole is not None:
            return self._whole[r0:r1, c0:c1]
        for a0, a1, b0, b1, pixels in self._regions:
            if a0 <= r0 and r1 <= a1 and b0 <= c0 and c1 <= b1:
                return pixels[r0 - a0 : r1 - a0, c0 - b0 : c1 - b0]
        pixels = self._compute(r0, r1, c0, c1)
        self._regions.append((r0, r1, c0, c1, pixels))
        return pixels

    def __array__(self, dtype: None = None, /, *, copy: bool | None = None) -> np.ndarray:
        if self._whole is None:
            self._whole = self._compute(0, self.shape[0], 0, self.shape[1])
            self._regions.clear()
        return self._whole if dtype is None else self._whole.astype(dtype)

    def _compute(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        if r1 <= r0 or c1 <= c0:
            return np.zeros((r1 - r0, c1 - c0), np.uint8)
        if self._maps is None:
            region = self._image[r0:r1, c0:c1]
        else:
            mx, my = self._maps
            region = KERNELS.timed(
                "remap", cv2.remap, self._image, mx[r0:r1, c0:c1], my[r0:r1, c0:c1], cv2.INTER_LINEAR
            )
        return KERNELS.timed("grey", cv2.cvtColor, region, cv2.COLOR_BGR2GRAY)


@dataclass(frozen=True, slots=True, eq=False)
class Rectified:
    """A pair as the pipeline uses it: `frame` as read (its index, times, raw images), `left` the
    rectified left image (BGR HxWx3), `right_grey` the rectified right one in grey, computed where read."""

    frame: StereoFrame
    left: np.ndarray
    right_grey: RemappedGrey


Maps = tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def prepare_pair(frame: StereoFrame, maps: Maps | None) -> Rectified:
    """`frame` for the pipeline: its left image rectified whole (the detector, the flow and the
    outputs see all of it), its right one as grey rectified only where the matcher and the
    ranging read it (`RemappedGrey`). `maps` None, or a frame rectified already: nothing remapped."""
    if maps is None or frame.rectified:
        return Rectified(frame, frame.left, RemappedGrey(frame.right))
    (lx, ly), right_maps = maps
    left = KERNELS.timed("remap", cv2.remap, frame.left, lx, ly, cv2.INTER_LINEAR)
    return Rectified(frame, left, RemappedGrey(frame.right, right_maps))


def remap_pair(frame: StereoFrame, maps: Maps) -> StereoFrame:
    """Both images of `frame` through their (left, right) fixed-point maps: the rectified pair."""
    (lx, ly), (rx, ry) = maps
    return StereoFrame(
        index=frame.index,
        timestamp_ns=frame.timestamp_ns,
        left=KERNELS.timed("remap", cv2.remap, frame.left, lx, ly, cv2.INTER_LINEAR),
        right=KERNELS.timed("remap", cv2.remap, frame.right, rx, ry, cv2.INTER_LINEAR),
        sync_residual_ns=frame.sync_residual_ns,
        rectified=True,
        arrived_s=frame.arrived_s,
    )
