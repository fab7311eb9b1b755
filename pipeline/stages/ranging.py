"""Person boxes + disparity (+ the rectified grey pair) → `Observation`s with a 3D body centre.

What `position_m` means: the centre of the person's body, in the rectified left camera frame. Stereo
sees the visible surface, so the box centre pixel is back-projected at the surface depth and then
moved `body_offset_m` further along its viewing ray (about half a torso's depth). KITTI's labels,
for instance, place people at the centre of their 3D box, not on their skin.

The disparity of a box is a robust statistic of the valid pixels in its central part (`shrink`
of the width and height, which keeps out most of the background beside arms and between legs).
`refined` starts from that median and then aligns the person's own pixels (those whose disparity
agrees with it) between left and right by a few Gauss–Newton steps of a 1-D shift, which removes
most of SGBM's sub-pixel bias.

A ranged box whose implied body height (box height × Z / f) is outside
`min_height_m..max_height_m` is not a person — a pole or a sign far away that fooled the detector —
and is dropped (`locate_with_rejects` returns those apart). The check assumes people stand upright
in a camera looking roughly level: from above (an overhead camera) a box spans a person's
footprint, 0.2–0.7 m at their range, and is dropped like the floor texture detectors fire on there.
A box that reaches the top or bottom edge of the frame holds only part of its person (someone close
to the camera, cut at the waist by the bottom edge): only its upper bound applies.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.core.config import RangingConfig
from pipeline.core.images import GreyImage
from pipeline.core.numeric import mean, median
from pipeline.core.types import Detection, Disparity, Observation, StereoRig

_REFINE_STEPS = 6
# pixels aligned at most: cv2.remap takes maps under 32767 wide, and a box filling a close-up
# frame has more; an even sample of them aligns as well
_REFINE_MAX_PIXELS = 16384
_REFINE_MAX_SHIFT_PX = 0.5  # beyond SGBM's sub-pixel error: the alignment locked onto something else
_EDGE_PX = 2.0  # a box this close to the top or bottom edge is cut by it


def _central(box: tuple[float, float, float, float], shrink: float, shape: tuple[int, int]) -> tuple[slice, slice]:
    x1, y1, x2, y2 = box
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    hw, hh = (x2 - x1) * shrink / 2, (y2 - y1) * shrink / 2
    h, w = shape
    c0, c1 = max(0, int(round(cx - hw))), min(w, int(round(cx + hw)) + 1)
    r0, r1 = max(0, int(round(cy - hh))), min(h, int(round(cy + hh)) + 1)
    return slice(r0, r1), slice(c0, c1)


def measured_part(box: tuple[float, float, float, float], config: RangingConfig) -> tuple[float, float, float, float]:
    """The part of `box` whose disparity `locate` reads (its central `shrink`), as a box of whole
    pixels (x1, y1, x2, y2): all a matcher needs to compute for it."""
    x1, y1, x2, y2 = box
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    hw, hh = (x2 - x1) * config.shrink / 2, (y2 - y1) * config.shrink / 2
    return (float(round(cx - hw)), float(round(cy - hh)), float(round(cx + hw) + 1), float(round(cy + hh) + 1))


def box_disparity(box: tuple[float, float, float, float], disparity: Disparity, config: RangingConfig) -> float | None:
    """The box's disparity by `config.statistic` (before refinement), None if too few valid pixels."""
    rows, cols = _central(box, config.shrink, disparity.shape)
    patch = disparity.region(rows, cols)
    values = patch[~np.isnan(patch)]
    if values.size < config.min_valid_pixels or values.size < config.min_valid_fraction * max(1, patch.size):
        return None
    statistic = config.statistic
    if statistic in ("median", "refined"):
        return median(values)
    if statistic == "mean":
        return float(values.mean())
    if statistic == "percentile":
        return float(np.percentile(values, config.percentile))
    return float(values.min() if statistic == "min" else values.max())


def refine_disparity(
    box: tuple[float, float, float, float],
    d0: float,
    disparity: Disparity,
    left_grey: np.ndarray,
    right_grey: GreyImage,
    config: RangingConfig,
) -> float:
    """Sub-pixel disparity of the person's pixels: minimise Σ(L(x) − R(x − d))² near `d0`.

    The pixels used are those of the central region whose SGBM disparity is within max(1, 8 %) of
    `d0` (the person, not what is behind them) and that have image gradient to align on.
    """
    rows, cols = _central(box, config.shrink, disparity.shape)
    d_patch = disparity.region(rows, cols)
    with np.errstate(invalid="ignore"):
        mask = np.abs(d_patch - d0) <= max(1.0, 0.08 * d0)
    if np.count_nonzero(mask) < config.min_valid_pixels:
        return d0
    w = left_grey.shape[1]
    ys, xs = np.nonzero(mask)
    left = left_grey[rows, cols][mask]  # the same pixels in the same (row-major) order as ys, xs
    if ys.size > _REFINE_MAX_PIXELS:
        keep = np.linspace(0, ys.size - 1, _REFINE_MAX_PIXELS).astype(np.intp)
        ys, xs, left = ys[keep], xs[keep], left[keep]
    left = left.astype(np.float32)
    # only the strip of the right image the shifts can reach (plus Sobel's border) is needed
    c0 = int(np.floor(cols.start - d0 - _REFINE_MAX_SHIFT_PX)) - 2
    c1 = int(np.ceil(cols.stop - d0 + _REFINE_MAX_SHIFT_PX)) + 2
    if c0 < 0 or c1 > w:
        return d0
    r0, r1 = max(0, rows.start - 1), min(right_grey.shape[0], rows.stop + 1)
    right_f = right_grey[r0:r1, c0:c1].astype(np.float32)
    grad = cv2.Sobel(right_f, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    ys = (ys + rows.start - r0).astype(np.float32)
    xs = (xs + cols.start - c0).astype(np.float32)
    left_zm = left - mean(left)
    sy = ys.reshape(1, -1)
    x_lo, x_hi = xs.min(), xs.max()
    d = d0
    for _ in range(_REFINE_STEPS):
        if x_lo - np.float32(d) < 0 or x_hi - np.float32(d) > right_f.shape[1] - 1:
            return d0
        sx = (xs - d).reshape(1, -1)
        # two one-channel remaps: a merged two-channel one samples differently (0.126 % median
        # error on the sample instead of 0.120 %)
        r = cv2.remap(right_f, sx, sy, cv2.INTER_LINEAR).ravel()
        g = cv2.remap(grad, sx, sy, cv2.INTER_LINEAR).ravel()
        e = left_zm - (r - mean(r))
        gg = float(np.dot(g, g))
        if gg < 1e-6 * g.size:
            return d0
        # e(d + δ) ≈ e(d) + δ·R'(x − d), so the least-squares step is δ = −Σe·R' / ΣR'²
        step = -float(np.dot(e, g)) / gg
        d += step
        if abs(d - d0) > _REFINE_MAX_SHIFT_PX:
            return d0
        if abs(step) < 1e-3:
            break
    return d


def locate(
    detections: list[Detection],
    disparity: Disparity,
    rig: StereoRig,
    config: RangingConfig,
    left_grey: np.ndarray | None = None,
    right_grey: GreyImage | None = None,
) -> list[Observation]:
    """An Observation per detection, in order; `position_m` None when the box cannot be ranged.
    Ranged boxes of implausible metric height are left out (too short only when not cut by the
    frame's top or bottom edge).

    `left_grey`/`right_grey` (rectified uint8) are needed for the `refined` statistic only.
    """
    return locate_with_rejects(detections, disparity, rig, config, left_grey, right_grey)[0]


def locate_with_rejects(
    detections: list[Detection],
    disparity: Disparity,
    rig: StereoRig,
    config: RangingConfig,
    left_grey: np.ndarray | None = None,
    right_grey: GreyImage | None = None,
) -> tuple[list[Observation], list[Observation]]:
    """(`locate`'s observations, the ranged boxes it left out for their implied height), each in
    detection order; a rejected one has its disparity and position as if it were a person."""
    observations: list[Observation] = []
    rejected: list[Observation] = []
    for det in detections:
        d = box_disparity(det.xyxy_px, disparity, config)
        if d is not None and config.statistic == "refined" and left_grey is not None and right_grey is not None:
            d = refine_disparity(det.xyxy_px, d, disparity, left_grey, right_grey, config)
        z = rig.depth_m(d) if d is not None else math.inf
        if d is None or not (config.min_distance_m <= z <= config.max_distance_m):
            observations.append(Observation(det, disparity_px=d))
            continue
        height_m = det.height_px * z / rig.focal_px
        _, y1, _, y2 = det.xyxy_px
        cut = y1 <= _EDGE_PX or y2 >= rig.height_px - _EDGE_PX
        plausible = height_m <= config.max_height_m and (height_m >= config.min_height_m or cut)
        u, v = det.centre_px
        surface = np.array(rig.backproject(u, v, z))
        ray_length = float(np.linalg.norm(surface))
        centre = surface * (1.0 + config.body_offset_m / ray_length)
        # σZ = Z²·σd/(f·B) is the depth error; the body offset is a model, not a measurement
        sigma = z * z * config.sigma_disparity_px / (rig.focal_px * rig.baseline_m)
        (observations if plausible else rejected).append(
            Observation(
                det,
                disparity_px=d,
                position_m=(float(centre[0]), float(centre[1]), float(centre[2])),
                sigma_m=float(sigma),
            )
        )
    return observations, rejected
