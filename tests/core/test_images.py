"""`shrink`: OpenCV's area averaging where the ratio is whole, close to it where it is not."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.core.images import shrink


def _texture(h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), np.uint8), (5, 5), 0)


def test_whole_halvings_are_area_averaging() -> None:
    image = _texture(576, 768)
    half = shrink(image, (384, 288))
    assert np.array_equal(half, cv2.resize(image, (384, 288), interpolation=cv2.INTER_AREA))  # the sample's
    quarter = shrink(image, (192, 144)).astype(np.int16)  # two halvings: each rounds once
    area = cv2.resize(image, (192, 144), interpolation=cv2.INTER_AREA).astype(np.int16)
    assert np.abs(quarter - area).max() <= 1


def test_a_fractional_ratio_stays_close_to_area_averaging() -> None:
    image = _texture(720, 1280)
    for size in ((416, 256), (1000, 600)):
        out = shrink(image, size).astype(np.float32)
        area = cv2.resize(image, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        assert out.shape == area.shape
        assert np.abs(out - area).mean() < 3.0
        # not merely sampled: a plain nearest-pixel pick is far further off on this texture
        nearest = cv2.resize(image, size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
        assert np.abs(nearest - area).mean() > 2 * np.abs(out - area).mean()


def test_the_size_asked_for_is_returned_as_is() -> None:
    image = _texture(64, 96)
    assert shrink(image, (96, 64)) is image
