"""Rectified grey pair → `Disparity` (float32 pixels, NaN where invalid) with SGBM or BM, for the
whole frame, a reduced-resolution frame, or only the regions around the people."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from pipeline.core.config import DisparityConfig
from pipeline.core.images import GreyImage
from pipeline.core.kernels import KERNELS
from pipeline.core.numeric import median
from pipeline.core.types import Disparity, StereoRig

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


Range = tuple[float, float]  # the disparities (px) a box's person is expected between


def union_area(rects: list[tuple[int, int, int, int]]) -> int:
    """Pixels in the union of rectangles (r0, r1, c0, c1), exactly: on the grid of their edges."""
    if not rects:
        return 0
    rows = sorted({r for r0, r1, _, _ in rects for r in (r0, r1)})
    cols = sorted({c for _, _, c0, c1 in rects for c in (c0, c1)})
    covered = np.zeros((len(rows) - 1, len(cols) - 1), bool)
    for r0, r1, c0, c1 in rects:
        covered[rows.index(r0) : rows.index(r1), cols.index(c0) : cols.index(c1)] = True
    cells = np.outer(np.diff(rows), np.diff(cols))
    return int(cells[covered].sum())


def _to_pixels(raw: np.ndarray, low: int = 0) -> np.ndarray:
    """OpenCV's ×16 disparities (minDisparity 0) in pixels, plus `low`, the shift the right image
    was matched at; NaN where invalid (OpenCV marks those −16)."""
    values = raw.astype(np.float32)
    values *= 1.0 / 16.0
    if low:
        values += low
    values[raw < 0] = np.nan
    return values


@dataclasses.dataclass(frozen=True, slots=True)
class Window:
    """One matcher call of `DisparityMatcher.regions` for box number `box`: rows r0:r1 of the left
    image's columns s0:e1, of which c0:c1 (the padded box) are kept, against the right image's
    columns s0 − low : e1 − low, so disparities low … low + span − 1 are searched as 0 … span − 1
    (the columns a search from `low` would need to the left of the box are never matched)."""

    box: int
    matcher: cv2.StereoMatcher
    low: int
    span: int
    r0: int
    r1: int
    s0: int
    e1: int
    c0: int
    c1: int

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return KERNELS.timed("disparity", self.matcher.compute, left, right)


def _settled(values: np.ndarray, low: int, span: int) -> bool:
    """Whether a narrowed search found the person inside its range: the central half of the box
    has valid pixels (a fifth at least) whose median is not pressed against either end."""
    h, w = values.shape
    centre = values[h // 4 : h - h // 4, w // 4 : w - w // 4]
    valid = centre[~np.isnan(centre)]
    if valid.size < 0.2 * max(1, centre.size):
        return False
    middle = median(valid)
    return low + 1 <= middle <= low + span - 2


class DisparityMatcher:
    """Owns one OpenCV matcher; `__call__(left_grey, right_grey)` → Disparity.

    Input: rectified uint8 HxW grey images. The ×16 fixed point of OpenCV is converted here and
    invalid pixels (below `minDisparity`, failed uniqueness / left-right checks) become NaN.
    """

    def __init__(self, rig: StereoRig, config: DisparityConfig) -> None:
        self.rig, self.config = rig, config
        self.num_disparities = disparity_range(rig, config)
        bs = config.block_size
        # around a box: the matching block, plus room for SGBM's paths to settle (on KITTI's
        # pedestrians, matched in their central half only, 8 px gave a median error of 0.40 %
        # where the whole box gave 0.29 %; 12 px gives 0.28 %)
        self.margin_px = bs + 12
        self._small: tuple[float, cv2.StereoMatcher] | None = None
        self._matcher = self._create(self.num_disparities)
        # narrower searches, by their number of disparities, for boxes whose disparity is expected
        self._narrow: dict[int, cv2.StereoMatcher] = {}

    def _create(self, num_disparities: int) -> cv2.StereoMatcher:
        config, bs = self.config, self.config.block_size
        if config.method == "bm":
            matcher = cv2.StereoBM.create(numDisparities=num_disparities, blockSize=max(5, bs | 1))
            matcher.setUniquenessRatio(config.uniqueness_ratio)
            matcher.setSpeckleWindowSize(config.speckle_window)
            matcher.setSpeckleRange(config.speckle_range * 16)
            matcher.setDisp12MaxDiff(config.disp12_max_diff)
            return matcher
        return cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=num_disparities,
            blockSize=bs,
            P1=8 * bs * bs,
            P2=32 * bs * bs,
            disp12MaxDiff=config.disp12_max_diff,
            uniquenessRatio=config.uniqueness_ratio,
            speckleWindowSize=config.speckle_window,
            speckleRange=config.speckle_range,
            mode=_SGBM_MODES[config.mode],
        )

    def __call__(self, left_grey: np.ndarray, right_grey: GreyImage) -> Disparity:
        right = np.asarray(right_grey)
        return Disparity(_to_pixels(KERNELS.timed("disparity", self._matcher.compute, left_grey, right)))

    def regions(
        self,
        left_grey: np.ndarray,
        right_grey: GreyImage,
        boxes: list[tuple[float, float, float, float]],
        into: Disparity | None = None,
        expected: list[Range | None] | None = None,
    ) -> Disparity:
        """Disparity inside `boxes` only (NaN elsewhere, or `into`'s values): each box, padded by
        `margin_px`, is matched together with the columns to its left that its search needs.

        `expected[i]`, the disparities box i's person is expected between (around its disparity a
        frame ago, or those its height in the image allows), narrows its search to them, rounded
        out to a multiple of 16: a fraction of the work of the full range, and no false matches far
        from the person. A narrowed search that does not settle inside its range is done again
        over the full range.
        """
        h, w = left_grey.shape
        patches: list[tuple[int, int, np.ndarray]] = []
        matched: list[tuple[int, int, int, int]] = []  # the windows' rows and columns, for the coverage
        for win in self.windows((h, w), boxes, expected):
            box_values = self._match(left_grey, right_grey, win)
            if win.span < self.num_disparities and not _settled(box_values, win.low, win.span):
                # the person is not where expected (a new scene, a jump): search the full range
                full = self.windows((h, w), [boxes[win.box]])
                if not full:
                    continue
                win = full[0]
                box_values = self._match(left_grey, right_grey, win)
            patches.append((win.r0, win.c0, box_values))
            matched.append((win.r0, win.r1, win.s0, win.e1))
        coverage = union_area(matched) / (h * w)
        if into is None:
            return Disparity.of_patches((h, w), patches, coverage)
        values = into.values_px
        for top, left, box_values in patches:
            values[top : top + box_values.shape[0], left : left + box_values.shape[1]] = box_values
        return Disparity(values, coverage=min(1.0, coverage + into.coverage), dense=into.dense)

    @staticmethod
    def _match(left_grey: np.ndarray, right_grey: GreyImage, win: Window) -> np.ndarray:
        """Disparity in pixels of the window's padded box, NaN where invalid."""
        rows = slice(win.r0, win.r1)
        left = np.ascontiguousarray(left_grey[rows, win.s0 : win.e1])
        right = np.ascontiguousarray(right_grey[rows, win.s0 - win.low : win.e1 - win.low])
        return _to_pixels(win.compute(left, right)[:, win.c0 - win.s0 : win.c1 - win.s0], win.low)

    def windows(
        self,
        shape: tuple[int, int],
        boxes: list[tuple[float, float, float, float]],
        expected: list[Range | None] | None = None,
    ) -> list[Window]:
        """The matcher calls `regions` makes: per box, its rows, the columns its search needs and
        the disparities searched (all of them, or those of `expected[i]` rounded out)."""
        h, w = shape
        pad, bs = self.margin_px, self.config.block_size
        out = []
        for k, (x1, y1, x2, y2) in enumerate(boxes):
            c0, c1 = max(0, int(x1) - pad), min(w, int(np.ceil(x2)) + pad)
            r0, r1 = max(0, int(y1) - pad), min(h, int(np.ceil(y2)) + pad)
            if c1 <= c0 or r1 <= r0:
                continue
            matcher, low, span = self._search(expected[k] if expected is not None else None)
            # SGBM matches a column from `span` columns into its image on; the right image's
            # columns start `low` further left, at 0 at the least
            s0 = max(low, c0 - span)
            # columns left of `low` have no match at `low` or more (they would need the right
            # image's columns below 0): a box reaching into them keeps only the columns after
            c0 = max(c0, s0)
            if c1 <= c0:
                continue
            e1 = min(w, max(c1, s0 + span + bs + 1))  # OpenCV's minimum width
            if e1 - s0 <= span + bs // 2:
                continue  # an image narrower than the search: nothing can be matched
            out.append(Window(k, matcher, low, span, r0, r1, s0, e1, c0, c1))
        return out

    def _search(self, expected: Range | None) -> tuple[cv2.StereoMatcher, int, int]:
        """(matcher, lowest disparity, number of disparities) of a search over `expected`: a span
        that is a multiple of 16 centred on it, within the full range; the full search for None."""
        full = self.num_disparities
        if expected is None:
            return self._matcher, 0, full
        lo, hi = expected
        span = 16 * max(1, math.ceil((hi - lo) / 16))
        if span >= full:
            return self._matcher, 0, full
        low = int(min(max(0, round((lo + hi) / 2 - span / 2)), full - span))
        if span not in self._narrow:
            self._narrow[span] = self._create(span)
        return self._narrow[span], low, span

    def dense(self, left_grey: np.ndarray, right_grey: GreyImage, scale: float) -> Disparity:
        """A full-frame map at `scale` of the resolution (for viewing), upsampled back to full size."""
        if scale >= 1.0:
            return self(left_grey, right_grey)
        small = [
            KERNELS.timed("disparity", cv2.resize, g, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            for g in (left_grey, np.asarray(right_grey))
        ]
        raw = KERNELS.timed("disparity", self._small_matcher(scale).compute, *small)
        values: np.ndarray = KERNELS.timed(
            "disparity",
            cv2.resize,
            _to_pixels(raw),
            (left_grey.shape[1], left_grey.shape[0]),
            interpolation=cv2.INTER_NEAREST,
        )
        values /= scale
        return Disparity(values, coverage=scale * scale)

    def _small_matcher(self, scale: float) -> cv2.StereoMatcher:
        if self._small is None or self._small[0] != scale:
            config = dataclasses.replace(
                self.config, num_disparities=max(16, int(self.num_disparities * scale) // 16 * 16)
            )
            self._small = (scale, DisparityMatcher(self.rig, config)._matcher)
        return self._small[1]
