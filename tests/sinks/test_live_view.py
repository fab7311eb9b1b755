"""Live viewing and long runs: `--serve-web` serves rerun's web viewer during a run, and rolling
recordings (`--split-minutes`) are many closed, self-contained files that add up to the run."""

from __future__ import annotations

import io
import json
import logging
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from pipeline.core.errors import ConfigError, OutputError
from pipeline.core.types import StereoRig
from pipeline.sinks.jsonl import JsonlSink
from pipeline.sinks.names import ENTITY_CAMERA, ENTITY_IMAGE, ENTITY_SYNC, TOPIC_CALIBRATION, TOPIC_IMAGE, TOPIC_TRACKS
from pipeline.sinks.record import is_frame_record
from pipeline.sinks.rerun import RerunSink, series_entity
from pipeline.sinks.rolling import RollingSink, part_path
from tests.helpers import REPO, assert_one_line_error, cli, make_result
from tests.helpers.outputs import (
    Recording,
    by_topic,
    decode_video,
    is_video_key_frame,
    read_mcap,
    rrd_verify,
    rrd_video,
    scalar_chunks,
)

SAMPLE = REPO / "recordings" / "sample"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> set[str]:
    """The addresses with a socket listening on TCP `port`, from the kernel's own tables."""
    found = set()
    for table, width in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 16)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            fields = line.split()
            address, hex_port = fields[1].split(":")
            if int(hex_port, 16) != port or fields[3] != "0A":  # 0A: LISTEN
                continue
            raw = bytes.fromhex(address)
            if width == 4:
                found.add(socket.inet_ntop(socket.AF_INET, raw[::-1]))
            else:  # four 32-bit words, each little-endian
                words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                found.add(socket.inet_ntop(socket.AF_INET6, words))
    return found


def fetch(url: str, timeout: float = 30) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return response.status, response.headers.get("Content-Type", ""), response.read()


def test_serve_web_serves_the_viewer_while_the_run_goes_on(tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    outs = {ext: tmp_path / f"out.{ext}" for ext in ("rrd", "jsonl")}
    err = tmp_path / "stderr.txt"
    with open(err, "w") as stderr:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pipeline",
                "run",
                SAMPLE / "left.mp4",
                SAMPLE / "right.mp4",
                "--calib",
                SAMPLE / "calib.yaml",
                "--detector",
                "hog",
                "--detect-every",
                "1",  # ~7 fps: 15 s for the sample
                "--serve-web",
                "--web-port",
                str(web),
                "--grpc-port",
                str(grpc),
                "--viewer-memory",
                "200MB",
                "--rrd",
                outs["rrd"],
                "--jsonl",
                outs["jsonl"],
            ],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            cwd=REPO,
        )
    try:
        deadline = time.monotonic() + 60
        while "rerun web viewer:" not in err.read_text() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        text = err.read_text()
        assert "rerun web viewer:" in text, text
        url = next(word for word in text.split() if word.startswith(f"http://127.0.0.1:{web}/"))
        assert url.endswith(f"?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy")
        assert listening(web) == listening(grpc) == {"127.0.0.1"}  # private unless --web-host says otherwise
        assert "WARNING" not in text
        while time.monotonic() < deadline and len(outs["jsonl"].read_text().splitlines()) < 2:
            time.sleep(0.1)  # frames are flowing (the offset estimate is done)
        status, kind, page = fetch(url)
        assert status == 200 and kind.startswith("text/html")
        html = page.decode("utf-8")
        assert "<title>Rerun Viewer</title>" in html and "re_viewer_bg.wasm" in html
        status, kind, wasm = fetch(f"http://127.0.0.1:{web}/re_viewer_bg.wasm")
        assert status == 200 and kind == "application/wasm" and wasm[:4] == b"\0asm"
        with socket.create_connection(("127.0.0.1", grpc), timeout=5):
            pass  # the stream's gRPC server is listening
        assert proc.poll() is None, "the run should still be going (it takes ~15 s)"
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.read_text()
    assert "Traceback" not in err.read_text()
    processed = sum(1 for line in outs["jsonl"].read_text().splitlines())
    assert f"pairs processed: {processed}" in stdout
    assert rrd_verify(outs["rrd"]).returncode == 0


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from /proc")
def test_the_served_viewer_is_private_unless_exposed_deliberately(
    rig: StereoRig, caplog: pytest.LogCaptureFixture
) -> None:
    web, grpc = free_port(), free_port()
    with caplog.at_level(logging.WARNING), RerunSink(rig, serve_web=True, web_port=web, grpc_port=grpc) as sink:
        assert listening(web) == listening(grpc) == {"127.0.0.1"}
        assert sink.web_url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
        status, _, _ = fetch(sink.web_url)
        assert status == 200
    assert not caplog.records
    assert not listening(web) and not listening(grpc)  # the web viewer stops with the sink
    web, grpc = free_port(), free_port()
    with (
        caplog.at_level(logging.WARNING),
        RerunSink(rig, serve_web=True, web_port=web, grpc_port=grpc, web_host="0.0.0.0") as sink,
    ):
        assert listening(web) == listening(grpc) == {"0.0.0.0"}
        assert sink.web_url is not None and sink.web_url.startswith(f"http://{socket.gethostname()}:{web}/")
    (warning,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "every interface" in warning and "without authentication" in warning and "\n" not in warning
    with pytest.raises(ConfigError, match="web-host"):
        RerunSink(rig, serve_web=True, web_host="everywhere")


def test_cli_web_host_that_is_no_address_is_one_line() -> None:
    done = cli(
        "run", SAMPLE / "left.mp4", SAMPLE / "right.mp4", "--calib", SAMPLE / "calib.yaml", "--sync", "none",
        "--serve-web", "--web-host", "my-laptop", "--max-frames", "1",
    )  # fmt: skip
    assert_one_line_error(done, "--web-host", "my-laptop")


def test_a_port_in_use_is_an_output_error(rig: StereoRig) -> None:
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(OutputError, match=f"port {port}"):
            RerunSink(rig, serve_web=True, web_port=free_port(), grpc_port=port)
        with pytest.raises(OutputError, match=f"port {port}"):
            RerunSink(rig, serve_web=True, web_port=port, grpc_port=free_port())


@pytest.mark.parametrize(
    "options, message",
    [
        ({"memory_limit": "lots"}, "memory_limit"),
        ({"web_port": 0}, "web_port"),
        ({"web_port": 9999, "grpc_port": 9999}, "differ"),
    ],
)
def test_bad_viewer_options(rig: StereoRig, options: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        RerunSink(rig, serve_web=True, **options)


# --- rolling recordings ----------------------------------------------------------------------------


def test_part_names() -> None:
    assert part_path(Path("/x/out.rrd"), 1) == Path("/x/out-0001.rrd")
    assert part_path("day.mcap", 12345) == Path("day-12345.mcap")


def test_rolling_sink_splits_on_stream_time_and_skips_empty_periods(rig: StereoRig, tmp_path: Path) -> None:
    results = [make_result(rig, i, fps=10.0) for i in range(25)]
    late = make_result(rig, 200, fps=10.0)  # 17.5 s later: the periods in between write no file
    with RollingSink(tmp_path / "out.jsonl", 1_000_000_000, JsonlSink) as sink:
        assert sink.parts == [tmp_path / "out-0001.jsonl"]  # opened before the first frame
        for result in [*results, late]:
            sink.write(result)
    assert sink.parts == [tmp_path / f"out-{k:04d}.jsonl" for k in (1, 2, 3, 4)]
    frames = [[json.loads(line)["frame"] for line in p.read_text().splitlines()] for p in sink.parts]
    assert frames == [list(range(10)), list(range(10, 20)), list(range(20, 25)), [200]]
    with pytest.raises(ConfigError):
        RollingSink(tmp_path / "x.jsonl", 0, JsonlSink)


def test_split_minutes_gives_closed_self_contained_parts_that_add_up(tmp_path: Path, truth_boxes: Path) -> None:
    """The 10 s sample at 10 fps, split every 3 s: 4 parts of each output, 30+30+30+10 frames."""
    base = {ext: tmp_path / f"out.{ext}" for ext in ("rrd", "mcap", "jsonl")}
    proc = cli(
        "run",
        SAMPLE / "left.mp4",
        SAMPLE / "right.mp4",
        "--calib",
        SAMPLE / "calib.yaml",
        "--no-progress",
        "--boxes",
        truth_boxes,
        "--split-minutes",
        0.05,
        "--alert-distance",
        11,
        *[arg for ext, path in base.items() for arg in (f"--{ext}", path)],
    )
    assert proc.returncode == 0, proc.stderr
    assert "pairs processed: 100" in proc.stdout
    expected = [list(range(0, 30)), list(range(30, 60)), list(range(60, 90)), list(range(90, 100))]
    for ext, path in base.items():
        parts = sorted(tmp_path.glob(f"out-*.{ext}"))
        assert parts == [part_path(path, k) for k in (1, 2, 3, 4)], ext
        assert not path.exists()
    recording_ids = set()
    for part, frames in zip(sorted(tmp_path.glob("out-*.jsonl")), expected):
        assert [r["frame"] for r in map(json.loads, part.read_text().splitlines()) if is_frame_record(r)] == frames
    for part, frames in zip(sorted(tmp_path.glob("out-*.mcap")), expected):
        reader = make_reader(io.BytesIO(part.read_bytes()))
        messages = read_mcap(part)
        assert [m["frame"] for m in by_topic(messages, TOPIC_TRACKS)] == frames
        assert by_topic(messages, TOPIC_CALIBRATION)  # each part has its calibration
        videos = by_topic(messages, TOPIC_IMAGE)  # and its video opens on a key frame, decodable alone
        assert videos and is_video_key_frame(videos[0].data, videos[0].format)
        assert len(decode_video([v.data for v in videos], videos[0].format)) == len(videos)
        summary = reader.get_summary()
        assert summary is not None and len(summary.schemas) >= 5  # and its schemas
    assert not list(tmp_path.glob(".*"))  # every part's compaction finished before the run ended
    for part, frames in zip(sorted(tmp_path.glob("out-*.rrd")), expected):
        assert rrd_verify(part).returncode == 0, part
        rec = Recording(part)
        assert sorted(row["frame"] for row in rec.temporal[ENTITY_SYNC]) == frames
        assert "Pinhole:image_from_camera" in rec.static[ENTITY_CAMERA]  # static data re-logged
        codec, samples, sample_frames = rrd_video(rec, ENTITY_IMAGE)  # the part's video decodes alone
        assert sample_frames == frames and is_video_key_frame(samples[0], codec)
        assert len(decode_video(samples, codec)) == len(frames)
        reader = RrdReader(part)
        assert len(reader.blueprints()) == 1
        recording_ids.update(str(store.recording_id) for store in reader.recordings())
    assert len(recording_ids) == 1  # the parts open as one recording in the viewer


def test_a_viewer_gets_the_plots_while_they_grow(rig: StereoRig, tmp_path: Path) -> None:
    """With a viewer attached the plots are sent every SCALARS_MAX_AGE_S, so they trail the image."""
    path = tmp_path / "live.rrd"
    with RerunSink(rig, path=path, serve_web=True, web_port=free_port(), grpc_port=free_port(), compact=False) as sink:
        for i in range(12):
            sink.write(make_result(rig, i, people=1))
            time.sleep(0.05)
    chunks = scalar_chunks(path, series_entity(0, "distance"))
    assert len(chunks) >= 2 and sorted(f for c in chunks for f in c) == list(range(12))
