"""Tracker on scripted observation sequences with explicit integer-nanosecond timestamps.

Ground truth is the script itself: each walker's true position at each time is known, the
measured depth is the truth plus Gaussian noise of the σ stereo ranging would report
(σZ = Z²·σd/(f·B)), so id continuity, smoothing and velocity can be checked against it. The
walkers are scripted in tests/helpers/walkers.py.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from pipeline.core.config import TrackingConfig
from pipeline.core.types import Detection, Observation
from pipeline.stages.tracking import Tracker, _Step, rts_first
from tests.helpers.walkers import PERIOD_NS, RIG, box_of, observe, walker


def unranged(box: tuple[float, float, float, float]) -> Observation:
    return Observation(detection=Detection(box, 0.8))


def rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values))


def test_constant_velocity_walker_keeps_id_smooths_and_estimates_velocity() -> None:
    rng = np.random.default_rng(1)
    # a point moving on a straight line: no body sway to keep in the reported position
    tracker = Tracker(RIG, TrackingConfig(sway_m=0.0))
    start, vel = (0.4, 0.3, 12.0), (0.0, 0.0, -1.2)  # towards the camera from 12 m
    frames = 240  # 8 s at 30 fps: 12 m → 2.4 m
    ids, raw_err, smooth_err, vel_err_late, vel_late = set(), [], [], [], []
    for i in range(frames):
        t_ns = i * PERIOD_NS
        truth = walker(t_ns / 1e9, start, vel)
        obs = observe(*truth, rng)
        people, live = tracker.update([obs], t_ns)
        assert len(people) == 1
        track = people[0].track
        if i < TrackingConfig().min_hits - 1:
            assert track is None
            continue
        assert track is not None and [t.track_id for t in live] == [track.track_id]
        ids.add(track.track_id)
        true_distance = math.hypot(*truth)
        if i >= 30:  # past the first second, when the velocity prior has been overcome
            raw_err.append(obs.distance_m - true_distance)
            smooth_err.append(track.distance_m - true_distance)
        if i >= frames - 60:  # the last two seconds
            vel_err_late.append(math.dist(track.velocity_mps, vel))
            vel_late.append(track.velocity_mps)
    assert ids == {1}
    assert rms(smooth_err) < 0.6 * rms(raw_err)
    # per-frame estimates still jitter with the measurement noise; their RMS and mean must be close
    assert rms(vel_err_late) < 0.1
    assert math.dist(np.mean(vel_late, axis=0), vel) < 0.05


def test_birth_needs_min_hits() -> None:
    cfg = TrackingConfig(min_hits=4)
    tracker = Tracker(RIG, cfg)
    for i in range(cfg.min_hits):
        people, live = tracker.update([observe(0.0, 0.0, 6.0 - 0.04 * i)], i * PERIOD_NS)
        if i < cfg.min_hits - 1:
            assert people[0].track is None
            assert live == []
        else:
            track = people[0].track
            assert track is not None and track.confirmed and track.hits == cfg.min_hits
            assert track.track_id == 1 and live == [track]
            assert track.state == "tracked"


def test_tentative_track_dies_on_first_miss() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=3))
    tracker.update([observe(0.0, 0.0, 6.0)], 0)
    tracker.update([observe(0.0, 0.0, 6.0)], PERIOD_NS)
    tracker.update([], 2 * PERIOD_NS)  # miss before confirmation
    people, live = tracker.update([observe(0.0, 0.0, 6.0)], 3 * PERIOD_NS)
    assert people[0].track is None and live == []
    for i in (4, 5):
        people, live = tracker.update([observe(0.0, 0.0, 6.0)], i * PERIOD_NS)
    assert people[0].track is not None and people[0].track.track_id == 2  # a new track, not 1


def _run_with_gap(gap_s: float, *, call_during_gap: bool) -> tuple[int, int, list[int]]:
    """A walker seen for 1 s, unseen for `gap_s`, seen for 1 s: (id before, id after, live ids in the gap)."""
    cfg = TrackingConfig()
    tracker = Tracker(RIG, cfg)
    start, vel = (0.0, 0.2, 8.0), (0.3, 0.0, -1.0)
    gap_frames = round(gap_s * 30)
    id_before = id_after = -1
    live_in_gap: list[int] = []
    for i in range(30 + gap_frames + 30):
        t_ns = i * PERIOD_NS
        in_gap = 30 <= i < 30 + gap_frames
        if in_gap:
            if call_during_gap:
                _, live = tracker.update([], t_ns)
                live_in_gap.extend(t.track_id for t in live)
            continue
        people, _ = tracker.update([observe(*walker(t_ns / 1e9, start, vel))], t_ns)
        track = people[0].track
        if i == 29:
            id_before = track.track_id
        if i == 30 + gap_frames + cfg.min_hits - 1:  # a new track would be confirmed by now
            id_after = track.track_id
    return id_before, id_after, live_in_gap


@pytest.mark.parametrize("call_during_gap", [True, False], ids=["empty-updates", "no-updates"])
def test_short_gap_keeps_id(call_during_gap: bool) -> None:
    before, after, live_in_gap = _run_with_gap(0.6, call_during_gap=call_during_gap)
    assert before == after == 1
    if call_during_gap:
        assert set(live_in_gap) == {1}  # coasting tracks stay in the live list


@pytest.mark.parametrize("call_during_gap", [True, False], ids=["empty-updates", "no-updates"])
def test_long_gap_gives_new_id(call_during_gap: bool) -> None:
    # the walker reappears where the model predicts it, so only the age limit can separate the ids
    before, after, _ = _run_with_gap(1.5, call_during_gap=call_during_gap)
    assert before == 1
    assert after == 2


def test_coasting_track_state() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=1))
    tracker.update([observe(0.0, 0.0, 5.0)], 0)
    _, live = tracker.update([], PERIOD_NS)
    assert len(live) == 1 and live[0].misses == 1 and live[0].state == "coasting"


def test_crossing_walkers_keep_ids() -> None:
    rng = np.random.default_rng(2)
    tracker = Tracker(RIG, TrackingConfig())
    # A walks right at 5 m, B walks left at 6.5 m; their boxes overlap in the image mid-run
    a_start, a_vel = (-2.0, 0.2, 5.0), (1.0, 0.0, 0.0)
    b_start, b_vel = (2.5, 0.2, 6.5), (-1.2, 0.0, 0.0)
    overlapped = False
    id_of: dict[str, set[int]] = {"a": set(), "b": set()}
    for i in range(120):  # 4 s
        t_ns = i * PERIOD_NS
        t_s = t_ns / 1e9
        a = observe(*walker(t_s, a_start, a_vel), rng)
        b = observe(*walker(t_s, b_start, b_vel), rng)
        order = [("a", a), ("b", b)] if i % 2 else [("b", b), ("a", a)]  # order must not matter
        people, live = tracker.update([o for _, o in order], t_ns)
        ax1, _, ax2, _ = a.detection.xyxy_px
        bx1, _, bx2, _ = b.detection.xyxy_px
        overlapped |= min(ax2, bx2) > max(ax1, bx1)
        if i >= TrackingConfig().min_hits - 1:
            assert len(live) == 2
            for (name, _), person in zip(order, people):
                id_of[name].add(person.track.track_id)
    assert overlapped  # the script really makes the boxes cross
    assert len(id_of["a"]) == 1 and len(id_of["b"]) == 1
    assert id_of["a"] != id_of["b"]


@pytest.mark.parametrize("seed", [7, 11])
def test_variable_dt_velocity(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tracker = Tracker(RIG, TrackingConfig())
    start, vel = (-1.0, 0.2, 7.0), (0.5, 0.0, -0.4)  # 7 m → 3 m over 10 s
    t_ns, last = 0, None
    late_errors, late_velocities = [], []
    while t_ns < 10_000_000_000:
        obs = observe(*walker(t_ns / 1e9, start, vel), rng)
        people, _ = tracker.update([obs], t_ns)
        last = people[0].track
        if t_ns >= 5_000_000_000:
            late_errors.append(math.dist(last.velocity_mps, vel))
            late_velocities.append(last.velocity_mps)
        t_ns += int(rng.integers(50_000_000, 200_000_001))  # 50–200 ms, irregular
    assert last is not None and last.track_id == 1
    assert len(late_errors) > 20
    assert rms(late_errors) < 0.2
    # a dt taken from frame counts instead of timestamps would bias the mean, not just add noise
    assert math.dist(np.mean(late_velocities, axis=0), vel) < 0.05


def test_variable_dt_matches_regular_dt_for_same_motion() -> None:
    """With noise-free input, irregular spacing must not bias the velocity (dt comes from timestamps)."""
    tracker = Tracker(RIG, TrackingConfig())
    start, vel = (0.0, 0.0, 9.0), (0.0, 0.0, -1.5)
    times = np.cumsum(np.tile([50_000_000, 200_000_000, 90_000_000, 130_000_000], 12))
    for t_ns in [0, *times.tolist()]:
        people, _ = tracker.update([observe(*walker(t_ns / 1e9, start, vel))], int(t_ns))
    assert people[0].track.velocity_mps[2] == pytest.approx(-1.5, abs=0.02)
    assert people[0].track.position_m[2] == pytest.approx(walker(int(times[-1]) / 1e9, start, vel)[2], abs=0.02)


def test_unranged_observations_do_not_create_tracks() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=1))
    box = box_of(0.0, 0.0, 5.0)
    for i in range(5):
        people, live = tracker.update([unranged(box)], i * PERIOD_NS)
        assert people[0].track is None and live == []
    people, _ = tracker.update([observe(0.0, 0.0, 5.0)], 5 * PERIOD_NS)
    assert people[0].track.track_id == 1  # no id was spent on the unranged ones


def test_unranged_observation_borrows_overlapping_track_id() -> None:
    tracker = Tracker(RIG, TrackingConfig())
    for i in range(5):
        tracker.update([observe(0.0, 0.0, 5.0), observe(2.0, 0.0, 5.0)], i * PERIOD_NS)
    near = box_of(0.05, 0.0, 5.0)  # overlaps the first track's box, not the second's
    far = box_of(-2.0, 0.0, 5.0)  # overlaps nothing
    people, live = tracker.update([unranged(far), observe(2.0, 0.0, 5.0), unranged(near)], 5 * PERIOD_NS)
    assert people[0].track is None
    assert people[1].track.track_id == 2
    assert people[2].track is not None and people[2].track.track_id == 1
    assert people[2].track.misses == 1  # the id is borrowed; the filter was not updated
    assert {t.track_id for t in live} == {1, 2}


def test_ids_are_per_tracker_instance() -> None:
    first, second = Tracker(RIG, TrackingConfig(min_hits=1)), Tracker(RIG, TrackingConfig(min_hits=1))
    p1, _ = first.update([observe(0.0, 0.0, 5.0), observe(2.0, 0.0, 8.0)], 0)
    p2, _ = second.update([observe(0.0, 0.0, 5.0)], 0)
    assert [p.track.track_id for p in p1] == [1, 2]
    assert p2[0].track.track_id == 1


def test_tracker_does_not_mutate_input() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=1))
    rng = np.random.default_rng(5)
    for i in range(10):
        observations = [observe(0.1 * i, 0.0, 6.0, rng), unranged(box_of(-2.0, 0.0, 5.0)), observe(1.0, 0.0, 8.0, rng)]
        snapshot = copy.deepcopy(observations)
        ids = [id(o) for o in observations]
        people, _ = tracker.update(observations, i * PERIOD_NS)
        assert observations == snapshot
        assert [id(o) for o in observations] == ids
        assert [p.observation for p in people] == snapshot


# --- frames the detector skips: the tracks carry the boxes -------------------------------------


def _walker_obs(t: float, box_w: float = 30.0) -> Observation:
    """A person 10 m away walking right at 1 m/s: 3D position and a box that agree."""
    x, z = -1.0 + 1.0 * t, 10.0
    u, v = RIG.project((x, 0.0, z))
    h = RIG.focal_px * 1.7 / z
    det = Detection((u - box_w / 2, v - h / 2, u + box_w / 2, v + h / 2), 2.0)
    return Observation(det, disparity_px=RIG.disparity_px(z), position_m=(x, 0.0, z), sigma_m=0.05)


def test_carried_boxes_follow_the_track_and_do_not_keep_it_alive() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=3, max_age_s=0.5))
    dt_ns = 100_000_000
    for k in range(8):  # detected every frame: confirmed, velocity learnt
        tracker.update([_walker_obs(k * 0.1)], k * dt_ns)
    (carried,) = tracker.carry(8 * dt_ns)
    truth = _walker_obs(0.8).detection.xyxy_px
    assert all(abs(a - b) < 3.0 for a, b in zip(carried.xyxy_px, truth))
    # the person leaves: carried boxes alone must not keep the track alive past max_age_s
    t = 8
    alive = []
    for _ in range(10):
        boxes = tracker.carry(t * dt_ns)
        obs = [Observation(b, position_m=(0.0, 0.0, 10.0), sigma_m=0.05, disparity_px=21.0) for b in boxes]
        _, live = tracker.update(obs, t * dt_ns, detected=False)
        alive.append(bool(live))
        t += 1
        _, live = tracker.update([], t * dt_ns)  # a detector frame that sees nobody
        t += 1
    assert alive[0] and not any(alive[4:])


def test_carried_frames_neither_confirm_nor_refute_tentative_tracks() -> None:
    tracker = Tracker(RIG, TrackingConfig(min_hits=3))
    tracker.update([_walker_obs(0.0)], 0)
    for k in range(1, 6):  # carried frames only: still one tentative track, never confirmed
        boxes = tracker.carry(k * 100_000_000)
        assert len(boxes) == 1
        persons, live = tracker.update([_walker_obs(k * 0.1)], k * 100_000_000, detected=False)
        assert live == [] and persons[0].track is None
    persons, live = tracker.update([_walker_obs(0.6)], 600_000_000)
    assert live == [] and tracker.carry(700_000_000)  # second detector hit: alive, not yet confirmed


def _random_windows(rng: np.random.Generator, lengths: list[int]) -> list[list[_Step]]:
    windows = []
    for n in lengths:
        steps = []
        for k in range(n):
            dt = 0.0 if k == 1 else float(rng.uniform(0.03, 0.2))  # a step with dt 0: F = I, Q = 0
            F = np.eye(6)
            F[:3, 3:] = np.eye(3) * dt
            Q = np.zeros((6, 6))
            Q[:3, :3], Q[:3, 3:], Q[3:, :3], Q[3:, 3:] = (
                np.eye(3) * v for v in (dt**4 / 4, dt**3 / 2, dt**3 / 2, dt**2)
            )
            a = rng.normal(size=(6, 6))
            steps.append(_Step(k, rng.normal(size=6), a @ a.T + np.eye(6) * 0.1, F, Q, None, None))
        windows.append(steps)
    return windows


def test_the_batched_smoother_is_filterpys_rts_smoother() -> None:
    """`rts_first` (all tracks at once) gives what filterpy's rts_smoother gives for each window."""
    from filterpy.kalman import KalmanFilter

    windows = _random_windows(np.random.default_rng(3), [6, 1, 6, 3, 6, 2])
    got = rts_first(windows)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    for window, (x, P) in zip(windows, got, strict=True):
        if len(window) == 1:
            want_x, want_P = window[0].x, window[0].P
        else:
            xs, Ps, _, _ = kf.rts_smoother(
                np.stack([s.x for s in window]),
                np.stack([s.P for s in window]),
                Fs=np.stack([s.F for s in window]),
                Qs=np.stack([s.Q for s in window]),
            )
            want_x, want_P = xs[0], Ps[0]
        np.testing.assert_allclose(x, want_x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(P, want_P, rtol=1e-9, atol=1e-9)


def test_the_batched_gate_is_each_pairs_mahalanobis_distance() -> None:
    """`_gated_cost` (every observation against every track in one solve) gives, pair by pair,
    (z − Hx)ᵀ(HPHᵀ + R)⁻¹(z − Hx) from the filter's own H, and 1e6 beyond the gate."""
    rng = np.random.default_rng(5)
    tracker = Tracker(RIG, TrackingConfig())
    for frame in range(3):  # four people at different depths, so their P differ
        tracker.update([observe(-3.0 + 2 * k, 0.5, 6.0 + 3 * k, rng) for k in range(4)], frame * PERIOD_NS)
    assert len(tracker._tracks) == 4
    observations = [observe(-3.0 + 2 * k + rng.normal(0, 0.3), 0.5, 6.0 + 3 * k, rng) for k in (0, 2, 3)]
    observations.append(observe(8.0, 0.5, 20.0))  # far from every track: gated out
    noise = [tracker._measurement_noise(o) for o in observations]
    cost = tracker._gated_cost(observations, noise)
    assert cost.shape == (4, len(tracker._tracks))
    for row, (obs, r) in enumerate(zip(observations, noise)):
        for col, tr in enumerate(tracker._tracks):
            innovation = np.asarray(obs.position_m).reshape(3, 1) - tr.kf.H @ tr.kf.x
            d2 = float((innovation.T @ np.linalg.solve(tr.kf.H @ tr.kf.P @ tr.kf.H.T + r, innovation)).item())
            assert cost[row, col] == pytest.approx(d2 if d2 <= TrackingConfig().gate else 1e6, rel=1e-12)
    assert (cost[:3] < 1e6).any(axis=1).all() and (cost[3] == 1e6).all()
