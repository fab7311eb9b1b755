"""Live input: real recorded frames served as MJPEG streams on loopback, read as cameras.

Bounded latency with slow processing (no queue; drops counted), a stream cut off and restored in
the middle of a run, recorded files played in real time, `record` and a run on what it wrote,
and the start-up error of a camera that never answers.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

import detectors
from pipeline.core.config import Config, DetectorConfig
from pipeline.core.errors import SourceError
from pipeline.core.types import Disparity
from pipeline.io.live import LiveStereo, newest_pair
from pipeline.io.live_readers import is_live
from pipeline.io.sources import TimedFrame, VideoSource, read_timestamps, timestamps_sidecar
from pipeline.runtime.run import RunSpec, run
from pipeline.sinks.names import TOPIC_TRACKS
from pipeline.stages.disparity import DisparityMatcher
from tests.helpers import REPO, assert_one_line_error, cli
from tests.helpers.mjpeg_server import MjpegServer, jpeg_frames
from tests.helpers.outputs import rrd_verify
from tests.helpers.videos import cut_video

SAMPLE = REPO / "recordings" / "sample"
CALIB = SAMPLE / "calib.yaml"
SLOW_S = 0.1  # the test's matching time per frame: processing at < 10 fps against 30 fps cameras


@pytest.fixture(scope="module")
def sample_jpegs() -> tuple[list[bytes], list[bytes]]:
    return jpeg_frames(SAMPLE / "left.mp4", 60), jpeg_frames(SAMPLE / "right.mp4", 60)


@pytest.fixture
def cameras(sample_jpegs: tuple[list[bytes], list[bytes]]):
    """Two 30 fps 'cameras' showing the same moments of the sample (one shared clock)."""
    epoch = time.monotonic()
    left, right = (MjpegServer(frames, fps=30.0, epoch_s=epoch).start() for frames in sample_jpegs)
    try:
        yield left, right
    finally:
        left.stop()
        right.stop()


def frame_lines(path: Path) -> list[dict]:
    """The JSONL's frame records (alert event lines skipped)."""
    return [r for r in map(json.loads, path.read_text().splitlines()) if "event" not in r]


def camera_counts(text: str) -> dict[str, tuple[int, int, int]]:
    """{'left'|'right': (captured, processed, dropped)} from the summary's camera lines."""
    found = re.findall(r"camera (left|right) \S+: captured (\d+), processed (\d+), dropped (\d+)", text)
    return {side: (int(c), int(p), int(d)) for side, c, p, d in found}


# --- pairing rules -------------------------------------------------------------------------------


def _frames(times_ms: list[float]) -> list[TimedFrame]:
    image = np.zeros((1, 1, 3), np.uint8)
    return [TimedFrame(i, int(t * 1e6), image, arrived_s=t / 1e3) for i, t in enumerate(times_ms)]


def test_newest_pair_takes_the_newest_left_frame_that_has_a_partner() -> None:
    left, right = _frames([0, 33, 67, 100]), _frames([10, 45, 80])
    # 100 has no right frame within 16 ms (80 is 20 ms away); 67 pairs with 80 (13 ms), not 45
    assert newest_pair(left, right, 0, 16_000_000) == (2, 2)
    assert newest_pair(left, right, 0, 5_000_000) is None
    # the offset shifts the right stream's times: right 45 + 55 = 100 pairs with left 100
    assert newest_pair(left, right, 55_000_000, 5_000_000) == (3, 1)
    assert newest_pair(left, [], 0, 16_000_000) is None


def test_live_specs_are_told_from_files() -> None:
    assert all(
        is_live(s)
        for s in (
            "cam:0",
            "cam:12",
            "rtsp://10.0.0.2/stream",
            "http://h:8080/video.mjpg",
            "v4l2src device=/dev/video0 ! videoconvert ! appsink",
        )
    )
    assert not any(is_live(s) for s in ("left.mp4", "recordings/sample/left.mp4", "cam:x", "frames/*.png", "cam0"))


def test_a_side_by_side_stream_gives_hardware_pairs_of_its_halves(
    sample_jpegs: tuple[list[bytes], list[bytes]],
) -> None:
    halves = [[cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in side[:10]] for side in sample_jpegs]
    sbs = [cv2.imencode(".jpg", np.hstack(pair))[1].tobytes() for pair in zip(*halves)]
    with MjpegServer(sbs, fps=30.0) as server, LiveStereo(server.url, None) as live:
        assert live.size == (768, 576)
        pairs = [p for _, p in zip(range(3), live.pairs())]
        stats = live.camera_stats(processed=3)
    for p in pairs:
        assert p.left.shape == p.right.shape == (576, 768, 3) and p.sync_residual_ns == 0 and p.arrived_s is not None
        # the right half is the right camera: it differs from the left by the stereo disparity
        assert np.abs(p.left.astype(int) - p.right.astype(int)).mean() > 5
    assert [p.index for p in pairs] == sorted({p.index for p in pairs})
    (cam,) = stats
    assert cam.captured == cam.processed + cam.dropped and cam.processed == 3


def test_frames_a_camera_sent_while_the_pipeline_was_built_are_counted_apart(
    cameras: tuple[MjpegServer, MjpegServer],
) -> None:
    """Building the pipeline takes a moment after the cameras are open: what they send meanwhile is
    `before_start`, not a pair the pipeline dropped; the first pair is one that came after."""
    left, right = cameras
    with LiveStereo(left.url, right.url) as live:
        time.sleep(0.5)  # the pipeline being built
        ready_s = time.monotonic()
        pairs = [p for _, p in zip(range(5), live.pairs())]
        stats = live.camera_stats(processed=5)
    assert pairs[0].arrived_s is not None and pairs[0].arrived_s >= ready_s
    for cam in stats:
        assert cam.before_start >= 5  # ~15 frames at 30 fps in 0.5 s
        assert cam.captured == cam.processed + cam.dropped and cam.processed == 5
        assert cam.captured < 15  # five pairs at 30 fps, not the frames of the wait


def test_a_video_takes_its_frame_times_from_the_timestamps_file_beside_it(tmp_path: Path) -> None:
    video = cut_video(SAMPLE / "left.mp4", tmp_path / "left.avi", 4)
    times = ["1797276582.783616221", "1797276582.814284899", "1797276582.847413424", "1797276582.880000000"]
    timestamps_sidecar(video).write_text("\n".join(times) + "\n")
    with VideoSource(video) as source:
        got = [f.timestamp_ns for f in source]
        assert source.timestamps_file == tmp_path / "left.timestamps.txt"
    assert got == [1797276582783616221, 1797276582814284899, 1797276582847413424, 1797276582880000000]  # exact
    timestamps_sidecar(video).write_text("\n".join(times[:3]) + "\n")
    with pytest.raises(SourceError, match="left.timestamps.txt: 3 timestamps for 4 frames"):
        VideoSource(video)


# --- latency under slow processing ---------------------------------------------------------------


def test_slow_processing_keeps_results_fresh_and_counts_every_dropped_frame(
    tmp_path: Path, cameras: tuple[MjpegServer, MjpegServer], monkeypatch: pytest.MonkeyPatch
) -> None:
    regions = DisparityMatcher.regions

    def slow(self: DisparityMatcher, *args: Any, **kwargs: Any) -> Disparity:
        time.sleep(SLOW_S)  # matching much slower than the cameras, on every pair's critical path
        return regions(self, *args, **kwargs)

    monkeypatch.setattr(DisparityMatcher, "regions", slow)
    # a detector that costs nothing: the test is about queueing, not about sharing the CPU with one
    monkeypatch.setitem(detectors._FACTORIES, "test-none", lambda **_: lambda image, *, frame_index=-1: [])
    left, right = cameras
    jsonl = tmp_path / "out.jsonl"
    spec = RunSpec(
        left.url,
        right.url,
        str(CALIB),
        config=Config(detector=DetectorConfig(name="test-none", every=1)),
        jsonl=jsonl,
        duration_s=4.0,
    )
    summary = run(spec)

    records = frame_lines(jsonl)
    assert len(records) == summary.processed >= 10
    # when each result came out, on the cameras' clock: the later image's arrival plus the age
    emitted_ns = np.array([r["t_ns"] + max(0.0, r["sync_ms"]) * 1e6 + r["age_ms"] * 1e6 for r in records])
    ages_ms = np.array([r["age_ms"] for r in records])
    periods_ms = np.diff(emitted_ns) / 1e6
    assert periods_ms.min() >= SLOW_S * 1e3 * 0.95  # processing really is slower than the cameras
    # every result younger than two processing periods; how old its pair was when processing
    # started (age minus the period) stays within a few camera frames all run long: no queue
    assert np.all(ages_ms[1:] < 2 * periods_ms), list(zip(ages_ms[1:], periods_ms))
    assert np.all(ages_ms[1:] - periods_ms < 100), list(ages_ms[1:] - periods_ms)
    assert summary.pairing.mode == "live" and len(summary.ages_ms) == len(records)

    assert [c.name.split()[0] for c in summary.cameras] == ["left", "right"]
    for cam, server in zip(summary.cameras, cameras):
        assert cam.processed == len(records)
        assert cam.captured == cam.processed + cam.dropped
        assert cam.dropped > 0 and cam.captured <= server.sent
        assert cam.gaps_s == () and not cam.lost_at_end
    text = "\n".join(summary.lines())
    assert "latency (age of a pair when its result came out): p50" in text
    assert "live: the newest pair" in text


# --- a stream that goes away and comes back ------------------------------------------------------


def test_a_stream_cut_off_mid_run_reconnects_and_every_output_stays_readable(
    tmp_path: Path, cameras: tuple[MjpegServer, MjpegServer]
) -> None:
    left, right = cameras
    outs = {ext: tmp_path / f"out.{ext}" for ext in ("rrd", "mcap", "jsonl")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline",
            "run",
            left.url,
            right.url,
            "--calib",
            CALIB,
            "--rrd",
            outs["rrd"],
            "--mcap",
            outs["mcap"],
            "--jsonl",
            outs["jsonl"],
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:

        def frames_so_far() -> list[dict]:
            return frame_lines(outs["jsonl"]) if outs["jsonl"].exists() else []

        def wait_for(condition, what: str, timeout_s: float = 60.0) -> None:
            deadline = time.monotonic() + timeout_s
            while not condition():
                assert proc.poll() is None and time.monotonic() < deadline, f"{what}: {proc.stderr.read()}"
                time.sleep(0.1)

        wait_for(lambda: len(frames_so_far()) >= 3, "results before the cut")
        right.stop()
        time.sleep(3.0)
        before = len(frames_so_far())
        right.start()  # the same port
        wait_for(lambda: len(frames_so_far()) >= before + 5, "results after the reconnect")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert len(re.findall(r"stream.mjpg: lost", stderr)) == 1, stderr
    reported = re.findall(rf"{re.escape(right.url)}: reconnected after ([\d.]+) s", stderr)
    assert len(reported) == 1, stderr
    gap_s = float(reported[0])
    assert 2.9 <= gap_s < 3.0 + 5.0 + 1.0  # the outage, plus at most one back-off step
    assert f"camera right {right.url}:" in stdout and f"reconnected 1x, gaps {gap_s:.1f} s" in stdout

    records = frame_lines(outs["jsonl"])
    times_s = np.array([r["t_ns"] for r in records]) / 1e9
    jumps = np.flatnonzero(np.diff(times_s) > 2.9)
    assert len(jumps) == 1 and len(records) - jumps[0] - 1 >= 5  # one hole, and results after it
    assert all(r["age_ms"] is not None for r in records)
    counts = camera_counts(stdout)
    for side in ("left", "right"):
        captured, processed, dropped = counts[side]
        assert processed == len(records) and captured == processed + dropped
    assert rrd_verify(outs["rrd"]).returncode == 0
    with open(outs["mcap"], "rb") as f:
        tracks = [json.loads(m.data) for _s, c, m in make_reader(f).iter_messages() if c.topic == TOPIC_TRACKS]
    assert [m["frame"] for m in tracks] == [r["frame"] for r in records]


# --- recordings played in real time --------------------------------------------------------------


@pytest.fixture(scope="module")
def short_sample(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("short_live")
    return cut_video(SAMPLE / "left.mp4", root / "left.mp4", 10), cut_video(
        SAMPLE / "right.mp4", root / "right.mp4", 10
    )


def test_realtime_player_releases_every_frame_at_its_recorded_time(short_sample: tuple[Path, Path]) -> None:
    with LiveStereo(*map(str, short_sample), realtime=True, ring=64) as live:
        got: list[list[TimedFrame]] = [[], []]
        while not all(r.state == "ended" and not r.pending for r in live.readers):
            for side, frames in zip(got, live.take_all(0.1)):
                side.extend(frames)
        start_s = live.readers[0].playback.start_s  # type: ignore[attr-defined]
    for frames in got:
        assert [f.index for f in frames] == list(range(10))
        times = [f.timestamp_ns for f in frames]
        assert times == [i * 100_000_000 for i in range(10)]  # the file's own clock (10 fps)
        # never early: a frame is released no sooner than its time after the start (late is allowed)
        assert all(f.arrived_s >= start_s + f.timestamp_ns / 1e9 - 1e-3 for f in frames)


def test_a_recording_played_in_real_time_starts_with_the_first_pair_asked_for(
    short_sample: tuple[Path, Path],
) -> None:
    """However long the pipeline takes to be built, the recording plays from its first frame."""
    with LiveStereo(*map(str, short_sample), realtime=True) as live:
        assert live.size == (768, 576) and live.fps == pytest.approx(10.0)
        time.sleep(0.5)  # five frame periods of building the pipeline
        first = next(live.pairs())
        assert first.index == 0
        stats = live.camera_stats(processed=1)
    assert all(cam.before_start == 0 for cam in stats)


def test_realtime_loop_runs_the_live_path_with_continuing_times(
    tmp_path: Path, short_sample: tuple[Path, Path]
) -> None:
    jsonl = tmp_path / "rt.jsonl"
    proc = cli("run", *short_sample, "--calib", CALIB, "--realtime", "--loop", "--duration", "4", "--jsonl", jsonl)
    assert proc.returncode == 0, proc.stderr
    records = frame_lines(jsonl)
    frames = [r["frame"] for r in records]
    assert frames == sorted(set(frames)) and frames[-1] >= 10  # newest pairs, never one twice, looped
    # each pass continues the last one's clock, one frame period on: time = index x 100 ms throughout
    assert all(r["t_ns"] == r["frame"] * 100_000_000 for r in records)
    assert all(isinstance(r["age_ms"], float) for r in records)
    assert "live: the newest pair" in proc.stdout and "latency (age of a pair" in proc.stdout
    for captured, processed, dropped in camera_counts(proc.stdout).values():
        assert processed == len(records) and captured == processed + dropped and captured > 10


# --- record, then run on the recording -----------------------------------------------------------


def test_record_writes_videos_with_arrival_times_that_run_pairs_by(
    tmp_path: Path, cameras: tuple[MjpegServer, MjpegServer]
) -> None:
    left, right = cameras
    out = tmp_path / "rec"
    proc = cli("record", left.url, right.url, "--out", out, "--duration", "2.5", "--stills-every", "0.8")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    stamps = {}
    for side in ("left", "right"):
        video = out / f"{side}.avi"
        cap = cv2.VideoCapture(str(video))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, image = cap.read()
        cap.release()
        assert ok and image.shape == (576, 768, 3)
        stamps[side] = read_timestamps(timestamps_sidecar(video))
        assert len(stamps[side]) == count >= 30  # one time per frame written
        gaps_ms = np.diff(stamps[side]) / 1e6
        assert gaps_ms.min() > 0 and 15 < statistics.median(gaps_ms) < 100  # arrival times of a ~30 fps camera
        assert abs(stamps[side][0] / 1e9 - time.time()) < 600  # wall-clock (Unix) seconds
        assert f"{side}.avi {count} frames" in proc.stdout
    stills = sorted(p.name for p in (out / "stills").iterdir())
    n = len(stills) // 2
    assert n >= 2 and stills == [f"left_{i:04d}.png" for i in range(n)] + [f"right_{i:04d}.png" for i in range(n)]
    assert cv2.imread(str(out / "stills" / "right_0000.png")).shape == (576, 768, 3)

    # VideoSource reads the times back, and `run` pairs by them instead of estimating an offset
    with VideoSource(out / "left.avi") as source:
        assert [f.timestamp_ns for _, f in zip(range(5), source)] == stamps["left"][:5]
    jsonl = tmp_path / "run.jsonl"
    proc = cli("run", out / "left.avi", out / "right.avi", "--calib", CALIB, "--max-frames", "5", "--jsonl", jsonl)
    assert proc.returncode == 0, proc.stderr
    assert "offset +0.0 ms (given)" in proc.stdout
    records = frame_lines(jsonl)
    assert len(records) == 5 and all(r["t_ns"] in stamps["left"] for r in records)
    right_times = np.array(stamps["right"])
    # the right frame each pair used is one of the recorded right times (sync_ms is rounded to 1 us)
    assert all(np.abs(right_times - (r["t_ns"] + r["sync_ms"] * 1e6)).min() <= 1e3 for r in records)
    assert all(r["age_ms"] is None for r in records)  # not live


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_record_stops_on_a_signal_with_its_videos_closed(
    tmp_path: Path, cameras: tuple[MjpegServer, MjpegServer], signum: int
) -> None:
    left, right = cameras
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "record", left.url, right.url, "--out", out],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    stamps = out / "left.timestamps.txt"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (stamps.exists() and len(stamps.read_text().splitlines()) >= 20):
        time.sleep(0.1)
    proc.send_signal(signum)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr  # a clean stop, not an abort
    for side in ("left", "right"):
        video = out / f"{side}.avi"
        cap = cv2.VideoCapture(str(video))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        assert count >= 20 and len(read_timestamps(timestamps_sidecar(video))) == count
        assert f"{side}.avi {count} frames" in stdout


# --- start-up errors -----------------------------------------------------------------------------


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_camera_that_never_answers_is_one_line_naming_it(tmp_path: Path) -> None:
    port = _closed_port()
    url = f"http://127.0.0.1:{port}/stream.mjpg"
    proc = cli(
        "run",
        url,
        url.replace("stream", "other"),
        "--calib",
        CALIB,
        "--connect-timeout",
        "1",
        "--jsonl",
        tmp_path / "out.jsonl",
    )
    assert_one_line_error(proc, url, "no frames within 1 s")
    proc = cli("record", url, url, "--out", tmp_path / "rec", "--connect-timeout", "1")
    assert_one_line_error(proc, url, "no frames within 1 s")
    assert not (tmp_path / "rec" / "left.avi").exists()
    proc = cli("run", "cam:0", SAMPLE / "right.mp4", "--calib", CALIB)
    assert_one_line_error(proc, "cannot pair a live camera with a recording")
