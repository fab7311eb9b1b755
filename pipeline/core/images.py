"""Image helpers every layer uses: BGR or grey uint8 in, grey uint8 out; a fast shrink; what a grey
image read by regions offers."""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np


def grey(image: np.ndarray) -> np.ndarray:
    """A BGR image as one grey channel; a grey image as it is (no copy)."""
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def shrink(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """`image` made smaller to `size` (w, h): halved by 2x2 averaging while it is still at least
    twice the size, then linear for the last step of less than 2x.

    OpenCV's area averaging is fast only for whole ratios: 1280x720 to 416x256 took 4.3 ms against
    0.5 ms this way, which differs from it by 0.4 grey levels on average (docs/speed.md)."""
    w, h = size
    while image.shape[1] >= 2 * w and image.shape[0] >= 2 * h:
        image = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if (image.shape[1], image.shape[0]) == (w, h):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)


class GreyImage(Protocol):
    """What the matcher and the ranging read of a grey image: its shape and regions of it
    (`image[r0:r1, c0:c1]`, uint8), and the whole through `np.asarray`. A uint8 HxW array is one;
    so is `pipeline.stages.rectify.RemappedGrey`, which computes only the regions read."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    def __getitem__(self, key: tuple[slice, slice]) -> np.ndarray: ...

    def __array__(self, dtype: None = None, /, *, copy: bool | None = None) -> np.ndarray: ...
