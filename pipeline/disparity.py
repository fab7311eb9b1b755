"""Rectified grey pair → `Disparity` (float32 pixels, NaN where invalid) with SGBM or BM."""

from __future__ import annotations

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


class DisparityMatcher:
    """Owns one OpenCV matcher; `__call__(left_grey, right_grey)` → Disparity.

    Input: rectified uint8 HxW grey images. The ×16 fixed point of OpenCV is converted here and
    invalid pixels (below `minDisparity`, failed uniqueness / left-right checks) become NaN.
    """

    def __init__(self, rig: StereoRig, config: DisparityConfig) -> None:
        self.num_disparities = disparity_range(rig, config)
        bs = config.block_size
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
        raw = self._matcher.compute(left_grey, right_grey)
        values = raw.astype(np.float32)
        values *= 1.0 / 16.0
        values[raw < 0] = np.nan  # minDisparity is 0, so every invalid code is negative
        return Disparity(values)
