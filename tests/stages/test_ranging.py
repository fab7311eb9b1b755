"""Disparity and ranging on synthetic stereo with exact geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.core.config import DisparityConfig, RangingConfig
from pipeline.core.numeric import mean, median
from pipeline.core.types import Detection, Disparity, StereoRig
from pipeline.stages.disparity import DisparityMatcher, disparity_range, union_area
from pipeline.stages.ranging import locate, locate_with_rejects
from tests.helpers.synthetic import render_scene

RIG = StereoRig(focal_px=700.0, cx_px=320.0, cy_px=240.0, baseline_m=0.3, width_px=640, height_px=480)


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


@pytest.mark.parametrize("method", ["sgbm", "bm"])
def test_matcher_recovers_a_known_plane_disparity(method: str) -> None:
    left, right = render_scene(RIG, background_m=12.0, cards=[])
    disp = DisparityMatcher(RIG, DisparityConfig(method=method))(grey(left), grey(right))
    assert disp.values_px.dtype == np.float32
    truth = RIG.disparity_px(12.0)
    inner = disp.values_px[20:-20, 160:-20]
    valid = inner[~np.isnan(inner)]
    assert valid.size > (0.9 if method == "sgbm" else 0.5) * inner.size  # BM is sparser by design
    assert abs(float(np.median(valid)) - truth) < 0.1
    assert np.mean(np.abs(valid - truth) < 0.5) > 0.9


def test_invalid_pixels_are_nan_not_negative() -> None:
    left, right = render_scene(RIG, background_m=12.0, cards=[])
    disp = DisparityMatcher(RIG, DisparityConfig())(grey(left), grey(right))
    assert np.isnan(disp.values_px[:, :10]).all()  # no match possible left of the search range
    assert np.nanmin(disp.values_px) >= 0


def test_disparity_range_follows_min_distance() -> None:
    assert disparity_range(RIG, DisparityConfig(min_distance_m=2.0)) == 112  # f·B/2 = 105 → 112
    assert disparity_range(RIG, DisparityConfig(min_distance_m=10.0)) == 32
    assert disparity_range(RIG, DisparityConfig(num_disparities=64)) == 64


@pytest.mark.parametrize("statistic", ["refined", "median", "mean"])
@pytest.mark.parametrize("depth_m", [4.0, 9.5, 17.0])
def test_person_card_is_ranged_to_its_body_centre(statistic: str, depth_m: float) -> None:
    h = int(RIG.focal_px * 1.7 / depth_m)  # a 1.7 m tall person
    box = (300 - h // 5, 240 - h // 2, 300 + h // 5, 240 + h // 2)
    left, right = render_scene(RIG, background_m=30.0, cards=[(box, depth_m)], seed=3)
    g_left, g_right = grey(left), grey(right)
    disp = DisparityMatcher(RIG, DisparityConfig())(g_left, g_right)
    cfg = RangingConfig(statistic=statistic)
    (obs,) = locate([Detection(tuple(map(float, box)), 1.0)], disp, RIG, cfg, g_left, g_right)
    u, v = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    surface = np.array(RIG.backproject(u, v, depth_m))
    truth = float(np.linalg.norm(surface)) + cfg.body_offset_m
    # plain statistics inherit SGBM's sub-pixel locking (up to ~0.25 px); refinement removes it
    assert obs.distance_m == pytest.approx(truth, rel=0.004 if statistic == "refined" else 0.025)
    assert obs.disparity_px == pytest.approx(RIG.disparity_px(depth_m), abs=0.05 if statistic == "refined" else 0.3)
    z = RIG.depth_m(obs.disparity_px)  # σ follows the measured depth
    assert obs.sigma_m == pytest.approx(z**2 * cfg.sigma_disparity_px / (RIG.focal_px * RIG.baseline_m), rel=1e-6)


def test_refinement_removes_sub_pixel_bias() -> None:
    box = (250, 150, 310, 330)
    depth = RIG.focal_px * RIG.baseline_m / 21.3  # a disparity between SGBM's sub-pixel levels
    left, right = render_scene(RIG, background_m=30.0, cards=[(box, depth)], seed=5)
    g_left, g_right = grey(left), grey(right)
    disp = DisparityMatcher(RIG, DisparityConfig())(g_left, g_right)
    det = [Detection(tuple(map(float, box)), 1.0)]
    cfg = RangingConfig(statistic="refined", max_height_m=100.0)  # geometry only: no person-height gate
    refined = locate(det, disp, RIG, cfg, g_left, g_right)[0].disparity_px
    assert abs(refined - 21.3) < 0.05


def test_refinement_of_a_box_that_fills_a_large_frame() -> None:
    """A close person's box at 1280x800 holds more pixels than cv2.remap's maps take in one row
    (32767): the refinement aligns an even sample of them and keeps its accuracy."""
    rig = StereoRig(focal_px=800.0, cx_px=640.0, cy_px=400.0, baseline_m=0.075, width_px=1280, height_px=800)
    box = (300, 40, 1000, 780)
    depth = rig.focal_px * rig.baseline_m / 40.3
    left, right = render_scene(rig, background_m=20.0, cards=[(box, depth)], seed=7)
    g_left, g_right = grey(left), grey(right)
    disp = DisparityMatcher(rig, DisparityConfig(min_distance_m=0.5))(g_left, g_right)
    cfg = RangingConfig(statistic="refined", max_height_m=100.0)
    central = disp.values_px[225:595, 475:825]
    assert np.count_nonzero(~np.isnan(central)) > 32767  # more than one remap row takes
    refined = locate([Detection(tuple(map(float, box)), 1.0)], disp, rig, cfg, g_left, g_right)[0].disparity_px
    assert abs(refined - 40.3) < 0.05


def test_too_few_valid_pixels_gives_no_position() -> None:
    values = np.full((480, 640), np.nan, np.float32)
    values[200:203, 300:303] = 20.0  # 9 valid pixels: below min_valid_pixels
    (obs,) = locate([Detection((250.0, 150.0, 350.0, 330.0), 1.0)], Disparity(values), RIG, RangingConfig())
    assert obs.position_m is None and obs.distance_m is None and obs.sigma_m is None


def test_distance_gates_drop_out_of_range_people() -> None:
    values = np.full((480, 640), RIG.disparity_px(100.0), np.float32)
    (obs,) = locate(
        [Detection((250.0, 150.0, 350.0, 330.0), 1.0)], Disparity(values), RIG, RangingConfig(max_distance_m=80)
    )
    assert obs.position_m is None and obs.disparity_px == pytest.approx(RIG.disparity_px(100.0))


def test_statistics_choose_as_documented() -> None:
    values = np.full((480, 640), np.nan, np.float32)
    box = (200.0, 100.0, 300.0, 300.0)
    rows, cols = slice(150, 251), slice(225, 276)  # the central half
    patch = np.linspace(10, 30, (rows.stop - rows.start) * (cols.stop - cols.start)).reshape(rows.stop - rows.start, -1)
    values[rows, cols] = patch
    disp = Disparity(values)
    det = [Detection(box, 1.0)]

    def d(**kw: object) -> float:
        cfg = RangingConfig(max_height_m=100.0, **kw)  # type: ignore[arg-type]
        return locate(det, disp, RIG, cfg)[0].disparity_px

    assert d(statistic="median") == pytest.approx(20.0, abs=0.05)
    assert d(statistic="min") == pytest.approx(10.0, abs=0.05)
    assert d(statistic="max") == pytest.approx(30.0, abs=0.05)
    assert d(statistic="percentile", percentile=90) == pytest.approx(28.0, abs=0.1)
    assert d(statistic="mean") == pytest.approx(20.0, abs=0.05)


def test_position_is_centre_pixel_ray_pushed_by_body_offset() -> None:
    z = 8.0
    values = np.full((480, 640), RIG.disparity_px(z), np.float32)
    box = (400.0, 100.0, 460.0, 300.0)
    for offset in (0.0, 0.3):
        (obs,) = locate([Detection(box, 1.0)], Disparity(values), RIG, RangingConfig(body_offset_m=offset))
        surface = np.array(RIG.backproject(430.0, 200.0, z))
        assert obs.distance_m == pytest.approx(np.linalg.norm(surface) + offset, rel=1e-6)
        direction = np.array(obs.position_m) / obs.distance_m
        assert np.allclose(direction, surface / np.linalg.norm(surface))
        assert math.isclose(RIG.project(obs.position_m)[0], 430.0, abs_tol=1e-6)


def test_boxes_of_implausible_body_height_are_dropped() -> None:
    z = 40.0
    values = np.full((480, 640), RIG.disparity_px(z), np.float32)
    person = Detection((300.0, 200.0, 312.0, 231.0), 1.0)  # 31 px at 40 m: 1.77 m
    pole = Detection((400.0, 100.0, 430.0, 190.0), 1.0)  # 90 px at 40 m: 5.1 m
    child = Detection((100.0, 200.0, 110.0, 214.0), 1.0)  # 14 px at 40 m: 0.8 m
    obs = locate([person, pole, child], Disparity(values), RIG, RangingConfig())
    assert [o.detection for o in obs] == [person, child]
    kept, rejected = locate_with_rejects([person, pole, child], Disparity(values), RIG, RangingConfig())
    assert kept == obs and [o.detection for o in rejected] == [pole]
    assert rejected[0].position_m is not None and rejected[0].position_m[2] == pytest.approx(z + 0.15, rel=0.01)


def test_a_person_seen_from_above_is_rejected_with_its_footprint() -> None:
    """A camera 2.7 m above the floor: a head-and-shoulders box 0.5 m across at 1.2 m "stands"
    0.5 m tall, like the floor texture at 2.7 m that a detector fires on; both are rejected and
    counted in the run's summary as such."""
    from pipeline.core.types import FrameResult
    from pipeline.runtime.run import Summary

    values = np.full((480, 640), RIG.disparity_px(2.7), np.float32)
    values[100:400, 200:500] = RIG.disparity_px(1.2)
    shoulders = Detection((200.0, 100.0, 500.0, 392.0), 1.0)  # 292 px at 1.2 m: 0.50 m
    tiles = Detection((520.0, 300.0, 560.0, 440.0), 1.0)  # 140 px at 2.7 m: 0.54 m
    kept, rejected = locate_with_rejects([shoulders, tiles], Disparity(values), RIG, RangingConfig())
    assert kept == [] and [o.detection for o in rejected] == [shoulders, tiles]
    summary = Summary(rig=RIG)
    image = np.zeros((480, 640, 3), np.uint8)
    summary.add(FrameResult(0, 0, 0, image, Disparity(values), (), (), implausible=tuple(rejected)))
    line = next(line for line in summary.lines() if line.startswith("height check"))
    assert line.startswith("height check: 2 boxes dropped, 0.50-0.54 m tall at 1.4-3.0 m"), line


def test_median_is_numpys_for_odd_and_even_counts() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 17, 256, 1001):
        values = rng.normal(size=n).astype(np.float32)
        assert median(values) == float(np.median(values))
    assert median(np.array([4.0, 1.0, 3.0, 2.0], np.float32)) == 2.5


def test_mean_is_numpys_to_the_bit() -> None:
    rng = np.random.default_rng(4)
    for n in (1, 7, 256, 1001, 16384, 40000):
        for dtype in (np.float32, np.float64):
            values = (rng.random(n) * 255).astype(dtype)
            got, want = mean(values), values.mean()
            assert got == want and got.dtype == want.dtype


def test_a_box_cut_by_the_top_or_bottom_edge_is_not_too_short_to_be_a_person() -> None:
    """A person 1.5 m from the camera, seen from the chest up: a 0.45 m tall box at the bottom edge."""
    z = 1.5
    values = np.full((480, 640), RIG.disparity_px(z), np.float32)
    chest_up = Detection((250.0, 270.0, 420.0, 480.0), 1.0)  # 210 px at 1.5 m: 0.45 m, cut by the bottom
    head_down = Detection((20.0, 0.0, 160.0, 200.0), 1.0)  # 0.43 m, cut by the top
    floating = Detection((450.0, 100.0, 620.0, 310.0), 1.0)  # 0.45 m in the middle of the frame: not a person
    cfg = RangingConfig(min_distance_m=0.5)
    obs = locate([chest_up, head_down, floating], Disparity(values), RIG, cfg)
    assert [o.detection for o in obs] == [chest_up, head_down]
    assert all(o.position_m is not None and o.position_m[2] == pytest.approx(z, abs=0.2) for o in obs)
    # still too tall when cut: a 5 m box is no person
    tall = Detection((300.0, 0.0, 330.0, 480.0), 1.0)
    assert locate([tall], Disparity(np.full((480, 640), RIG.disparity_px(6.0), np.float32)), RIG, cfg) == []


def test_a_box_left_of_its_expected_disparity_keeps_the_columns_that_can_match() -> None:
    """A person near the left edge expected at a high disparity: the columns left of the search's
    lowest disparity cannot be matched there and stay NaN; the rest of the box is matched."""
    left, right = render_scene(RIG, background_m=4.0, cards=[])  # 52.5 px everywhere
    matcher = DisparityMatcher(RIG, DisparityConfig())
    box, expected = (10.0, 100.0, 120.0, 300.0), (44.5, 60.5)  # a 16-disparity search from 44
    (win,) = matcher.windows((RIG.height_px, RIG.width_px), [box], [expected])
    assert win.span == 16 and win.s0 == win.low == win.c0 > int(box[0]) and win.c1 > win.c0
    disp = matcher.regions(grey(left), grey(right), [box], expected=[expected])
    inside = disp.values_px[120:280, win.c0 + win.span + 8 : 110]
    assert np.nanmedian(inside) == pytest.approx(RIG.disparity_px(4.0), abs=0.2)
    assert np.isnan(disp.values_px[:, : win.c0]).all()


def test_a_box_only_map_reads_as_the_whole_image_it_stands_for() -> None:
    """Overlapping boxes matched into patches: every region read, and the whole image made from
    them, are what pasting them in order over NaN gives, and the matcher's coverage is the union
    of its windows."""
    left, right = render_scene(RIG, background_m=6.0, cards=[])
    matcher = DisparityMatcher(RIG, DisparityConfig())
    boxes = [(100.0, 80.0, 220.0, 400.0), (180.0, 60.0, 300.0, 300.0), (400.0, 200.0, 470.0, 330.0)]
    disp = matcher.regions(grey(left), grey(right), boxes)
    assert not disp.dense and disp.shape == (RIG.height_px, RIG.width_px)
    whole = np.full(disp.shape, np.nan, np.float32)
    windows = matcher.windows(disp.shape, boxes)
    for win in windows:  # the second box's window is pasted over the first's where they overlap
        whole[win.r0 : win.r1, win.c0 : win.c1] = matcher._match(grey(left), grey(right), win)
    rng = np.random.default_rng(3)
    for _ in range(200):
        r0, c0 = int(rng.integers(0, 470)), int(rng.integers(0, 630))
        rows, cols = slice(r0, r0 + int(rng.integers(1, 200))), slice(c0, c0 + int(rng.integers(1, 300)))
        np.testing.assert_array_equal(disp.region(rows, cols), whole[rows, cols])
    np.testing.assert_array_equal(disp.values_px, whole)
    mask = np.zeros(disp.shape, bool)
    for win in windows:
        mask[win.r0 : win.r1, win.s0 : win.e1] = True
    assert disp.coverage == np.count_nonzero(mask) / mask.size > 0


def test_union_area_counts_each_pixel_once() -> None:
    rng = np.random.default_rng(7)
    for n in (0, 1, 2, 5, 12):
        rects = []
        for _ in range(n):
            r0, c0 = int(rng.integers(0, 50)), int(rng.integers(0, 60))
            rects.append((r0, r0 + int(rng.integers(1, 30)), c0, c0 + int(rng.integers(1, 40))))
        mask = np.zeros((80, 100), bool)
        for r0, r1, c0, c1 in rects:
            mask[r0:r1, c0:c1] = True
        assert union_area(rects) == np.count_nonzero(mask)
