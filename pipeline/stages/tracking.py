"""Observations over time → Kalman-smoothed person tracks with stable ids (and, for recordings,
the same tracks revised with a few later frames by a fixed-lag smoother).

One filterpy KalmanFilter per person: constant velocity in 3D, state [x y z vx vy vz], `dt` from
timestamps, process noise from a white-noise acceleration. Measurement noise comes from each
observation: its depth σ along the viewing ray, box-centre jitter across it, plus the body's own
sway about its walking line (`TrackingConfig.sway_m`). Association is the Hungarian method on
Mahalanobis distance, gated by a chi-square bound; people without a 3D position are matched to
tracks by box overlap (for their id only). A track is confirmed after `min_hits` hits and removed
after `max_age_s` without one.

`RecordingSmoother` holds results back `smooth_lag_frames` frames and revises their tracks by a
Rauch–Tung–Striebel pass over each track's last steps (`rts_first`, all tracks at once), so
results still leave in order, only later.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from pipeline.core.config import TrackingConfig
from pipeline.core.types import Detection, FrameResult, Observation, Person, StereoRig, Track, iou

_NEW_TRACK_SPEED_SIGMA_MPS = 1.5  # walking pace: the prior on a new track's velocity
_MIN_IOU = 0.3
_H = np.hstack([np.eye(3), np.zeros((3, 3))])


@dataclass(frozen=True, slots=True, eq=False)
class _Step:
    """One filter step of a track, what the smoother needs: the posterior (6, 6x6), the transition
    and process noise that led into it, and the measurement (3,) with its noise, if there was one."""

    t_ns: int
    x: np.ndarray
    P: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    z: np.ndarray | None
    R: np.ndarray | None


@functools.lru_cache(maxsize=64)
def _transition(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity F and its white-noise-acceleration Q over `dt` s, per axis
    [dt^4/4, dt^3/2; dt^3/2, dt^2]·σa² (read-only: every track of a frame, and the frames of a
    steady stream, share them)."""
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * dt
    q = accel_sigma**2
    Q = np.zeros((6, 6))
    Q[:3, :3] = np.eye(3) * dt**4 / 4 * q
    Q[:3, 3:] = Q[3:, :3] = np.eye(3) * dt**3 / 2 * q
    Q[3:, 3:] = np.eye(3) * dt**2 * q
    F.flags.writeable = Q.flags.writeable = False
    return F, Q


class _Tracked:
    def __init__(self, track_id: int, obs: Observation, t_ns: int, r: np.ndarray, keep_steps: int) -> None:
        self.track_id = track_id
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.H = _H.copy()
        self.kf.x = np.r_[np.asarray(obs.position_m), np.zeros(3)].reshape(6, 1)
        self.kf.P = np.diag(np.r_[np.diag(r), [_NEW_TRACK_SPEED_SIGMA_MPS**2] * 3])
        self.born_ns = self.last_ns = self.last_hit_ns = t_ns
        self.hits, self.misses = 1, 0
        self.confirmed = False
        self.box = obs.detection.xyxy_px
        self.score = obs.detection.score
        self._F, self._Q = np.eye(6), np.zeros((6, 6))
        self._z: np.ndarray | None = np.asarray(obs.position_m, dtype=np.float64)
        self._R: np.ndarray | None = r
        self.steps: deque[_Step] = deque(maxlen=keep_steps)
        self.boxes: dict[int, tuple[float, float, float, float]] = {}  # t_ns → box, for the smoother's snapshots

    def predict(self, t_ns: int, accel_sigma: float) -> None:
        dt = (t_ns - self.last_ns) / 1e9
        self._z, self._R = None, None
        if dt <= 0:
            self._F, self._Q = np.eye(6), np.zeros((6, 6))
            return
        self.kf.F, self.kf.Q = F, Q = _transition(dt, accel_sigma)
        self.kf.predict()
        self.last_ns = t_ns
        self._F, self._Q, self._z, self._R = F, Q, None, None

    def update(self, z: np.ndarray, r: np.ndarray) -> None:
        self.kf.update(z.reshape(3, 1), R=r)
        self._z, self._R = z, r

    def record(self) -> None:
        """Keep this frame's step for the smoother (once per update call, after predict/update)."""
        self.steps.append(
            _Step(self.last_ns, self.kf.x.ravel().copy(), self.kf.P.copy(), self._F, self._Q, self._z, self._R)
        )
        self.boxes[self.last_ns] = self.box
        while len(self.boxes) > (self.steps.maxlen or 1):
            del self.boxes[next(iter(self.boxes))]

    def snapshot(self, sway_m: float) -> Track:
        return _track(self, self.kf.x.ravel(), self.kf.P, self._z, self._R, sway_m, self.box)

    def window(self, t_ns: int) -> list[_Step] | None:
        """The kept steps from time `t_ns` on (None when it is not one of them): what the smoother
        revises that step with."""
        steps = list(self.steps)
        k = next((i for i, s in enumerate(steps) if s.t_ns == t_ns), None)
        return None if k is None else steps[k:]

    def smoothed_track(self, step: _Step, x: np.ndarray, P: np.ndarray, sway_m: float) -> Track:
        """The track at kept step `step`, with its smoothed state (x, P)."""
        return _track(self, x, P, step.z, step.R, sway_m, self.boxes.get(step.t_ns, self.box))


def rts_first(windows: list[list[_Step]]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The first state (x, P) of each window of filter steps, smoothed by a Rauch–Tung–Striebel
    pass over the window, the windows of one length at once: numpy's batched matrix products
    instead of one filterpy call per track (0.26 ms each, most of the smoother's time)."""
    out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(windows)
    by_length: dict[int, list[int]] = {}
    for i, window in enumerate(windows):
        by_length.setdefault(len(window), []).append(i)
    for n, members in by_length.items():
        group = [windows[i] for i in members]
        X = np.array([[s.x for s in w] for w in group])  # (T, n, 6)
        P = np.array([[s.P for s in w] for w in group])  # (T, n, 6, 6)
        F = np.array([[s.F for s in w] for w in group])
        Q = np.array([[s.Q for s in w] for w in group])
        xs, Ps = X[:, -1], P[:, -1]
        for k in range(n - 2, -1, -1):
            f, pk, xk = F[:, k + 1], P[:, k], X[:, k]
            predicted = f @ pk @ f.transpose(0, 2, 1) + Q[:, k + 1]
            # the gain P·Fᵀ·Pp⁻¹, from a solve (P and Pp are symmetric)
            gain = np.linalg.solve(predicted, f @ pk).transpose(0, 2, 1)
            xs = xk + (gain @ (xs - (f @ xk[..., None])[..., 0])[..., None])[..., 0]
            Ps = pk + gain @ (Ps - predicted) @ gain.transpose(0, 2, 1)
        for j, i in enumerate(members):
            out[i] = (xs[j], Ps[j])
    return [o for o in out if o is not None]


def _track(
    tr: _Tracked,
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray | None,
    r: np.ndarray | None,
    sway_m: float,
    box: tuple[float, float, float, float],
) -> Track:
    """A Track from a (filtered or smoothed) state. The position is the walking line's plus, on a
    frame with a measurement, the sway's share of the residual, Σsway·R⁻¹·(z − Hx): the expected
    sway given the measurement, since sway and sensor noise are independent parts of R."""
    x = np.asarray(x).ravel()
    position = x[:3]
    if z is not None and r is not None and sway_m > 0:
        position = position + sway_m**2 * np.linalg.solve(r, z - position)
    v_sigma = np.sqrt(np.maximum(np.diag(P)[3:], 0.0))
    return Track(
        track_id=tr.track_id,
        position_m=(float(position[0]), float(position[1]), float(position[2])),
        velocity_mps=(float(x[3]), float(x[4]), float(x[5])),
        sigma_m=float(math.sqrt(max(0.0, P[2, 2]))),
        hits=tr.hits,
        misses=tr.misses,
        age_ns=tr.last_ns - tr.born_ns,
        confirmed=tr.confirmed,
        xyxy_px=box,
        velocity_sigma_mps=(float(v_sigma[0]), float(v_sigma[1]), float(v_sigma[2])),
    )


class Tracker:
    """`update(observations, t_ns)` → (persons with their tracks, confirmed live tracks).

    Ids are per Tracker instance, starting at 1; a track that misses a few frames keeps its id.
    `revise(result)` gives a result of `keep_steps - 1` or fewer updates ago with its tracks
    smoothed by the updates since (see `RecordingSmoother`).
    """

    def __init__(self, rig: StereoRig, config: TrackingConfig, keep_steps: int = 1) -> None:
        self.rig, self.config = rig, config
        self._tracks: list[_Tracked] = []
        self._ended: deque[tuple[int, _Tracked]] = deque()  # (update it ended on, track): still smoothable
        self._next_id = 1
        self._keep = max(1, keep_steps)
        self._updates = 0

    def _measurement_noise(self, obs: Observation) -> np.ndarray:
        """R (3x3, m²) of a ranged observation: depth σ along its viewing ray (the point moves along
        the ray when the disparity is off), box-centre jitter of `lateral_sigma_px` across it, and
        the body's sway `sway_m` on every axis."""
        p = np.asarray(obs.position_m, dtype=np.float64)
        z = p[2]
        sz = obs.sigma_m or 0.1
        ray = p / z
        lateral = z * self.config.lateral_sigma_px / self.rig.focal_px
        return sz**2 * np.outer(ray, ray) + np.diag([lateral**2, lateral**2, 0.0]) + np.eye(3) * self.config.sway_m**2

    def _gated_cost(self, observations: list[Observation], noise: list[np.ndarray]) -> np.ndarray:
        """[observations, tracks] squared Mahalanobis distance of each position from each track's
        prediction, 1e6 beyond the gate; every pair in one batched solve (H = [I 0], so H·P·Hᵀ is
        P's position block and H·x the predicted position)."""
        z = np.array([o.position_m for o in observations], dtype=np.float64)  # (n, 3)
        x = np.array([tr.kf.x[:3, 0] for tr in self._tracks])  # (m, 3)
        block = np.array([tr.kf.P[:3, :3] for tr in self._tracks])  # (m, 3, 3)
        s = block[None] + np.asarray(noise)[:, None]  # (n, m, 3, 3)
        innovation = (z[:, None] - x[None])[..., None]  # (n, m, 3, 1)
        d2 = (innovation.transpose(0, 1, 3, 2) @ np.linalg.solve(s, innovation))[..., 0, 0]
        return np.where(d2 <= self.config.gate, d2, 1e6)

    def carry(self, t_ns: int) -> list[Detection]:
        """Boxes of the tracks the detector saw last time, moved to time `t_ns` (for frames it
        skips): the last box shifted by the projected motion of the predicted position and scaled
        by depth."""
        out = []
        for tr in self._tracks:
            if tr.misses:  # only people the detector saw the last time it ran
                continue
            dt = (t_ns - tr.last_ns) / 1e9
            x = tr.kf.x.ravel()
            now, then = x[:3] + x[3:] * dt, x[:3]
            if now[2] <= 0 or then[2] <= 0:
                continue
            (u0, v0), (u1, v1) = self.rig.project(tuple(then)), self.rig.project(tuple(now))
            scale = then[2] / now[2]
            x1, y1, x2, y2 = tr.box
            cx, cy = (x1 + x2) / 2 + u1 - u0, (y1 + y2) / 2 + v1 - v0
            hw, hh = (x2 - x1) * scale / 2, (y2 - y1) * scale / 2
            out.append(Detection((cx - hw, cy - hh, cx + hw, cy + hh), tr.score))
        return out

    def update(
        self, observations: list[Observation], t_ns: int, detected: bool = True
    ) -> tuple[list[Person], list[Track]]:
        """`detected=False` for frames whose boxes were carried (`carry`), not detected: they
        refine the tracks they came from, but count as neither hits nor misses, and give no
        births — only the detector can confirm a person or let one go."""
        cfg = self.config
        max_age_ns = int(cfg.max_age_s * 1e9)
        self._updates += 1
        # expire before associating: after a gap with no update calls (frames the pairer dropped),
        # a track older than max_age_s must not be revived by the first observation after it
        self._end([tr for tr in self._tracks if t_ns - tr.last_hit_ns > max_age_ns])
        self._tracks = [tr for tr in self._tracks if t_ns - tr.last_hit_ns <= max_age_ns]
        for tr in self._tracks:
            tr.predict(t_ns, cfg.accel_sigma_mps2)
        ranged = [i for i, o in enumerate(observations) if o.position_m is not None]
        noise = {i: self._measurement_noise(observations[i]) for i in ranged}
        assigned: dict[int, _Tracked] = {}
        if ranged and self._tracks:
            cost = self._gated_cost([observations[i] for i in ranged], [noise[i] for i in ranged])
            for row, col in zip(*linear_sum_assignment(cost)):
                if cost[row, col] < 1e6:
                    assigned[ranged[row]] = self._tracks[col]
        for i, tr in assigned.items():
            obs = observations[i]
            tr.update(np.asarray(obs.position_m, dtype=np.float64), noise[i])
            tr.box = obs.detection.xyxy_px
            if detected:  # a carried box measures depth again but is no evidence the person is there
                tr.hits += 1
                tr.misses = 0
                tr.last_hit_ns = t_ns
                tr.score = obs.detection.score
        # unranged people borrow the id of an unmatched track they overlap, without updating it
        free = [tr for tr in self._tracks if tr not in assigned.values()]
        for i, obs in enumerate(observations):
            if obs.position_m is None and free:
                best = max(free, key=lambda tr: iou(tr.box, obs.detection.xyxy_px))
                if iou(best.box, obs.detection.xyxy_px) >= _MIN_IOU:
                    assigned[i] = best
                    free.remove(best)
        for tr in self._tracks:
            if detected and tr.last_hit_ns != t_ns:
                tr.misses += 1
        for i in ranged if detected else ():
            if i not in assigned:
                tr = _Tracked(self._next_id, observations[i], t_ns, noise[i], self._keep)
                self._next_id += 1
                self._tracks.append(tr)
                assigned[i] = tr
        keep = [tr for tr in self._tracks if t_ns - tr.last_hit_ns <= max_age_ns and (tr.confirmed or tr.misses == 0)]
        self._end([tr for tr in self._tracks if tr not in keep])
        self._tracks = keep
        for tr in self._tracks:
            tr.confirmed = tr.confirmed or tr.hits >= cfg.min_hits
            tr.record()
        snapshots = {tr.track_id: tr.snapshot(cfg.sway_m) for tr in self._tracks}
        persons = []
        for i, obs in enumerate(observations):
            owner = assigned.get(i)
            snap = snapshots.get(owner.track_id) if owner is not None else None
            persons.append(Person(obs, snap if snap is not None and snap.confirmed else None))
        live = [s for s in snapshots.values() if s.confirmed]
        return persons, live

    def _end(self, tracks: list[_Tracked]) -> None:
        if self._keep > 1:
            self._ended.extend((self._updates, tr) for tr in tracks)
        while self._ended and self._updates - self._ended[0][0] > self._keep:
            self._ended.popleft()

    def revise(self, result: FrameResult) -> FrameResult:
        """`result` (from an earlier `update`, within the kept steps) with every track it carries
        replaced by its smoothed state at that time; tracks the smoother no longer holds stay."""
        by_id = {tr.track_id: tr for tr in (*(t for _, t in self._ended), *self._tracks)}
        sway, t_ns = self.config.sway_m, result.timestamp_ns
        revised: dict[int, Track] = {}
        pending: list[tuple[Track, _Tracked, list[_Step]]] = []
        for track in (*result.tracks, *(p.track for p in result.people if p.track is not None)):
            if track.track_id in revised:
                continue
            owner = by_id.get(track.track_id)
            window = owner.window(t_ns) if owner is not None else None
            revised[track.track_id] = track  # unless smoothed below
            if owner is not None and window is not None:
                pending.append((track, owner, window))
        for (track, owner, window), (x, P) in zip(pending, rts_first([w for _, _, w in pending])):
            smoothed = owner.smoothed_track(window[0], x, P, sway)
            revised[track.track_id] = dataclasses.replace(
                smoothed, hits=track.hits, misses=track.misses, confirmed=track.confirmed
            )
        return dataclasses.replace(
            result,
            tracks=tuple(revised[t.track_id] for t in result.tracks),
            people=tuple(
                p if p.track is None else dataclasses.replace(p, track=revised[p.track.track_id]) for p in result.people
            ),
        )


class RecordingSmoother:
    """FrameResults in order → the same results `lag` frames later, their tracks revised by the
    tracker's fixed-lag smoother (`Tracker.revise`), still in order. `push` returns what leaves
    (at most one result), `flush` the rest at the end of the input. The tracker must keep at least
    `lag + 1` steps. With `lag = 0` results pass straight through, unrevised."""

    def __init__(self, tracker: Tracker, lag: int) -> None:
        self.tracker, self.lag = tracker, lag
        self._waiting: deque[FrameResult] = deque()

    def push(self, result: FrameResult) -> list[FrameResult]:
        if self.lag == 0:
            return [result]
        self._waiting.append(result)
        if len(self._waiting) <= self.lag:
            return []
        return [self.tracker.revise(self._waiting.popleft())]

    def flush(self) -> list[FrameResult]:
        out = [self.tracker.revise(r) for r in self._waiting]
        self._waiting.clear()
        return out
