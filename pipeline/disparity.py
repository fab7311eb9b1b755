"""Rectified grey pair → `Disparity` (float32 pixels, NaN where invalid) with SGBM or BM, for the
whole frame, a reduced-resolution frame, or only the regions around the people."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from pipeline.config import DisparityConfig
from pipeline.types import Disparity, StereoRig

_SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}
_MAX_DISPARITIES = 256


def disparity_range(rig: StereoRig, config: DisparityConfig) -> int:
    """Disparities to search: enough for `min_distance_m`, a multiple of 16, at most 256 or W/2."""
    if config.num_disparities:
        return config.num_disparities
    needed = rig.disparity_px(config.min_distance_m) + 1
    limit = min(_MAX_DISPARITIES, (rig.width_px // 2) // 16 * 16)
    return int(max(16, min(limit, 16 * math.ceil(needed / 16))))


def _to_pixels(raw: np.ndarray) -> np.ndarray:
    values = raw.astype(np.float32)
    values *= 1.0 / 16.0
    values[raw < 0] = np.nan  # minDisparity is 0, so every invalid code is negative
    return values


class DisparityMatcher:
    """Owns one OpenCV matcher; `__call__(left_grey, right_grey)` → Disparity.

    Input: rectified uint8 HxW grey images. The ×16 fixed point of OpenCV is converted here and
    invalid pixels (below `minDisparity`, failed uniqueness / left-right checks) become NaN.
    """

    def __init__(self, rig: StereoRig, config: DisparityConfig) -> None:
        self.rig, self.config = rig, config
        self.num_disparities = disparity_range(rig, config)
        bs = config.block_size
        # around a box: the matching block, plus room for SGBM's paths to settle
        self.margin_px = bs + 8
        self._small: tuple[float, cv2.StereoMatcher] | None = None
        if config.method == "bm":
            self._matcher = cv2.StereoBM_create(numDisparities=self.num_disparities, blockSize=max(5, bs | 1))
            self._matcher.setUniquenessRatio(config.uniqueness_ratio)
            self._matcher.setSpeckleWindowSize(config.speckle_window)
            self._matcher.setSpeckleRange(config.speckle_range * 16)
            self._matcher.setDisp12MaxDiff(config.disp12_max_diff)
        else:
            self._matcher = cv2.StereoSGBM_create(
                minDisparity=0,
                numDisparities=self.num_disparities,
                blockSize=bs,
                P1=8 * bs * bs,
                P2=32 * bs * bs,
                disp12MaxDiff=config.disp12_max_diff,
                uniquenessRatio=config.uniqueness_ratio,
                speckleWindowSize=config.speckle_window,
                speckleRange=config.speckle_range,
                mode=_SGBM_MODES[config.mode],
            )

    def __call__(self, left_grey: np.ndarray, right_grey: np.ndarray) -> Disparity:
        return Disparity(_to_pixels(self._matcher.compute(left_grey, right_grey)))

    def regions(
        self,
        left_grey: np.ndarray,
        right_grey: np.ndarray,
        boxes: list[tuple[float, float, float, float]],
        into: Disparity | None = None,
    ) -> Disparity:
        """Disparity inside `boxes` only (NaN elsewhere, or `into`'s values): each box, padded by
        `margin_px`, is matched together with the `num_disparities` columns to its left that its
        search needs."""
        h, w = left_grey.shape
        values = into.values_px if into is not None else np.full((h, w), np.nan, np.float32)
        done = np.zeros((h, w), bool)
        pad = self.margin_px
        for x1, y1, x2, y2 in boxes:
            c0, c1 = max(0, int(x1) - pad), min(w, int(np.ceil(x2)) + pad)
            r0, r1 = max(0, int(y1) - pad), min(h, int(np.ceil(y2)) + pad)
            if c1 <= c0 or r1 <= r0:
                continue
            s0 = max(0, c0 - self.num_disparities)  # the search reaches this far left
            e1 = min(w, max(c1, s0 + self.num_disparities + self.config.block_size + 1))  # OpenCV's minimum width
            if e1 - s0 <= self.num_disparities + self.config.block_size // 2:
                continue  # an image narrower than the search: nothing can be matched
            raw = self._matcher.compute(
                np.ascontiguousarray(left_grey[r0:r1, s0:e1]), np.ascontiguousarray(right_grey[r0:r1, s0:e1])
            )
            values[r0:r1, c0:c1] = _to_pixels(raw[:, c0 - s0 : c1 - s0])
            done[r0:r1, s0:e1] = True
        coverage = float(np.count_nonzero(done)) / done.size + (into.coverage if into is not None else 0.0)
        return Disparity(values, coverage=min(1.0, coverage))

    def dense(self, left_grey: np.ndarray, right_grey: np.ndarray, scale: float) -> Disparity:
        """A full-frame map at `scale` of the resolution (for viewing), upsampled back to full size."""
        if scale >= 1.0:
            return self(left_grey, right_grey)
        small = [cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for g in (left_grey, right_grey)]
        raw = self._small_matcher(scale).compute(*small)
        values = cv2.resize(_to_pixels(raw), (left_grey.shape[1], left_grey.shape[0]), interpolation=cv2.INTER_NEAREST)
        values /= scale
        return Disparity(values, coverage=scale * scale)

    def _small_matcher(self, scale: float) -> cv2.StereoMatcher:
        if self._small is None or self._small[0] != scale:
            config = dataclasses.replace(self.config, num_disparities=max(16, int(self.num_disparities * scale) // 16 * 16))
            self._small = (scale, DisparityMatcher(self.rig, config)._matcher)
        return self._small[1]
