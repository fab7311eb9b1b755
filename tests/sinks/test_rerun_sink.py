"""RerunSink: .rrd files that `rerun rrd verify` accepts, read back with rerun's own RrdReader."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from pipeline.core.errors import ConfigError, OutputError
from pipeline.core.types import Detection, FrameResult, Observation, Person, StereoRig, Track
from pipeline.sinks.encoding import ImageEncoder
from pipeline.sinks.names import (
    ENTITY_BOXES,
    ENTITY_CAMERA,
    ENTITY_DEPTH_CAMERA,
    ENTITY_DEPTH_IMAGE,
    ENTITY_IMAGE,
    ENTITY_PEOPLE_3D,
    ENTITY_SYNC,
    ENTITY_TIMING,
    ENTITY_WORLD,
)
from pipeline.sinks.rerun import RerunSink, depth_mm, scalars, series_entity
from pipeline.sinks.rerun import compact as compact_module
from pipeline.sinks.rerun.depth import DEPTH_MAX_WIDTH_PX, DEPTH_RELATIVE_STEP, depth_step
from pipeline.sinks.rerun.sink import COASTING_ALPHA
from pipeline.sinks.style import person_label
from tests.helpers import make_result
from tests.helpers.outputs import Recording, decode_video, is_video_key_frame, psnr_db, rrd_video, scalar_chunks, verify
from tests.helpers.videos import video_results

FRAMES = 6


@pytest.fixture
def recorded(rig: StereoRig, tmp_path: Path) -> tuple[Path, list[FrameResult]]:
    path = tmp_path / "out.rrd"
    results = [make_result(rig, i) for i in range(FRAMES)]
    with RerunSink(rig, path=path, recording_name="test") as sink:
        for result in results:
            sink.write(result)
    return path, results


def test_recording_verifies_and_has_every_entity(recorded: tuple[Path, list[FrameResult]]) -> None:
    path, _ = recorded
    verify(path)
    rec = Recording(path)
    expected = {
        ENTITY_WORLD, ENTITY_CAMERA, ENTITY_IMAGE, ENTITY_BOXES, ENTITY_DEPTH_CAMERA,
        ENTITY_DEPTH_IMAGE, ENTITY_PEOPLE_3D, ENTITY_SYNC, ENTITY_TIMING,
        series_entity(0, "distance"), series_entity(1, "distance"),
    }  # fmt: skip
    assert expected <= rec.entities, f"missing: {expected - rec.entities}"
    assert len(RrdReader(path).blueprints()) == 1


def test_per_track_series_hold_raw_and_smoothed_distances(recorded: tuple[Path, list[FrameResult]]) -> None:
    path, results = recorded
    rec = Recording(path)
    for track_id in (1, 2):
        raw = {
            r.index: p.observation.distance_m
            for r in results
            for p in r.people
            if p.track is not None and p.track.track_id == track_id
        }
        smoothed = {r.index: t.distance_m for r in results for t in r.tracks if t.track_id == track_id}
        # track 1 on slot 0, track 2 on slot 1; the style is the slot's from the track's first frame on
        style, *rows = rec.temporal[series_entity(track_id - 1, "distance")]
        assert style["frame"] == 0 and style["SeriesLines:names"] == [f"id {track_id}", f"id {track_id} raw"]
        # instance 0 the smoothed distance, instance 1 the raw observation (NaN where there was none)
        assert {row["frame"]: row["Scalars:scalars"][0] for row in rows} == pytest.approx(smoothed, rel=1e-12)
        observed = {
            row["frame"]: row["Scalars:scalars"][1] for row in rows if not math.isnan(row["Scalars:scalars"][1])
        }
        assert observed == pytest.approx(raw, rel=1e-12)
        assert all(len(row["Scalars:scalars"]) == 2 for row in rows)
    assert rec.series(ENTITY_SYNC) == {i: 1.5 for i in range(FRAMES)}
    # the stage times: one entity, a series per stage in order of first appearance, named in its style
    names = rec.static[ENTITY_TIMING]["SeriesLines:names"]
    detect = names.index("detect (ms)")
    assert {row["frame"]: row["Scalars:scalars"][detect] for row in rec.temporal[ENTITY_TIMING]} == {
        i: 30.0 for i in range(FRAMES)
    }
    assert "disparity (ms)" in names


def test_timelines_are_frame_index_and_integer_nanoseconds(recorded: tuple[Path, list[FrameResult]]) -> None:
    path, results = recorded
    rec = Recording(path)
    rows = [row for row in rec.temporal[series_entity(0, "distance")] if "Scalars:scalars" in row]
    assert [row["frame"] for row in rows] == [r.index for r in results]
    assert [row["video_time"] for row in rows] == [r.timestamp_ns for r in results]  # exact, no floats
    assert rec.index_types["video_time"] == pa.duration("ns")


def test_boxes_labels_and_colours(recorded: tuple[Path, list[FrameResult]]) -> None:
    path, results = recorded
    rec = Recording(path)
    last = rec.temporal[ENTITY_BOXES][-1]
    assert last["Boxes2D:labels"] == [person_label(p) for p in results[-1].people]
    assert last["Boxes2D:labels"][-1] == "person · ?"  # the untracked person without a position
    assert last["Boxes2D:show_labels"] == [False]
    # the labels are shown by 2D points on the same entity (a box's own label wraps to its width)
    assert last["Points2D:labels"] == last["Boxes2D:labels"] and last["Points2D:show_labels"] == [True]
    assert len(set(last["Boxes2D:colors"])) == 3  # two tracks and the grey of "no track"


def test_depth_is_lossless_millimetres_under_a_smaller_pinhole(tmp_path: Path) -> None:
    wide = StereoRig(focal_px=500.0, cx_px=400.0, cy_px=120.0, baseline_m=0.3, width_px=800, height_px=240)
    path = tmp_path / "depth.rrd"
    with RerunSink(wide, path=path) as sink:
        sink.write(make_result(wide, 0))
    rec = Recording(path)
    (row,) = rec.temporal[ENTITY_DEPTH_IMAGE]
    assert row["EncodedDepthImage:media_type"] == ["image/png"]
    assert row["EncodedDepthImage:meter"] == [pytest.approx(0.001)]  # metres per stored unit: millimetres
    depth = cv2.imdecode(np.frombuffer(bytes(row["EncodedDepthImage:blob"][0]), np.uint8), cv2.IMREAD_UNCHANGED)
    step = depth_step(wide)
    assert step == 7 and depth.dtype == np.uint16 and depth.shape == (35, 115)  # ⌈240/7⌉, ⌈800/7⌉
    assert depth.shape[1] <= DEPTH_MAX_WIDTH_PX
    assert (depth[:2] == 0).all()  # the NaN rows of make_result (rows 0..9 at full size: 0 and 7)
    # f·B/d = 500·0.3/20 = 7.5 m, rounded to the nearest 1 % step in log depth: within half a step
    assert len(np.unique(depth[2:])) == 1
    assert abs(int(depth[2, 0]) / round(wide.depth_m(20.0) * 1000) - 1) <= DEPTH_RELATIVE_STEP / 2
    pinhole = rec.static[ENTITY_DEPTH_CAMERA]
    assert pinhole["Pinhole:resolution"] == [[115, 35]]
    k = np.asarray(pinhole["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # rerun stores column-major
    np.testing.assert_allclose(k, np.diag([1 / 7, 1 / 7, 1.0]) @ wide.intrinsics)
    full = np.asarray(rec.static[ENTITY_CAMERA]["Pinhole:image_from_camera"][0]).reshape(3, 3).T
    np.testing.assert_allclose(full, wide.intrinsics)


def test_depth_comes_on_dense_frames_at_most_once_per_interval(rig: StereoRig, tmp_path: Path) -> None:
    path = tmp_path / "often.rrd"
    with RerunSink(rig, path=path, depth_every=5, depth_interval_s=1.0) as sink:
        for i in range(30):  # 10 fps: dense frames 0, 5, 10, ...; one a second is 0, 10, 20
            sink.write(make_result(rig, i))
    assert [row["frame"] for row in Recording(path).temporal[ENTITY_DEPTH_IMAGE]] == [0, 10, 20]


def test_empty_frames_clear_boxes_and_coasting_tracks_stay_translucent(rig: StereoRig, tmp_path: Path) -> None:
    path = tmp_path / "empty.rrd"
    first = make_result(rig, 0, people=1)
    coasting = dataclasses.replace(first.tracks[0], misses=1)
    with RerunSink(rig, path=path) as sink:
        sink.write(first)
        sink.write(dataclasses.replace(make_result(rig, 1), people=(), tracks=(coasting,)))
        sink.write(dataclasses.replace(make_result(rig, 2), people=(), tracks=()))
    rec = Recording(path)
    boxes = rec.temporal[ENTITY_BOXES]
    assert boxes[1]["Boxes2D:labels"] == ["id 1 · " + f"{coasting.distance_m:.1f} m"]
    assert boxes[1]["Boxes2D:colors"][0] & 0xFF == COASTING_ALPHA  # rerun packs RGBA as 0xRRGGBBAA
    assert boxes[2]["Boxes2D:labels"] in ([], None)
    assert rec.temporal[ENTITY_PEOPLE_3D][2]["Points3D:positions"] == []
    assert rec.series(series_entity(0, "distance")).keys() == {0, 1, 2}  # NaN on 2: gone


def test_image_is_a_jpeg_with_colours_in_the_right_order(rig: StereoRig, tmp_path: Path) -> None:
    result = make_result(rig, 0)
    result.image[:] = (255, 0, 0)  # BGR blue
    path = tmp_path / "blue.rrd"
    with RerunSink(rig, path=path) as sink:
        sink.write(result)
    row = Recording(path).temporal[ENTITY_IMAGE][0]
    assert row["EncodedImage:media_type"] == ["image/jpeg"]
    jpeg = np.frombuffer(bytes(row["EncodedImage:blob"][0]), np.uint8)
    rgb = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(rgb[rig.height_px // 2, rig.width_px // 2].astype(int) - (0, 0, 255)).max() < 8


def test_an_exception_in_the_with_block_still_leaves_a_complete_file(rig: StereoRig, tmp_path: Path) -> None:
    path = tmp_path / "crash.rrd"
    with pytest.raises(KeyError):
        with RerunSink(rig, path=path) as sink:
            sink.write(make_result(rig, 0))
            sink.write(make_result(rig, 1))
            raise KeyError("boom")
    verify(path)
    assert Recording(path).series(series_entity(0, "distance")).keys() == {0, 1}


def test_unwritable_path_raises_output_error_naming_it(rig: StereoRig, tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such" / "dir" / "out.rrd"
    with pytest.raises(OutputError, match=re.escape(str(missing))):
        RerunSink(rig, path=missing)
    with pytest.raises(OutputError, match=re.escape(str(tmp_path))):
        RerunSink(rig, path=tmp_path)  # a directory


def test_exit_twice_and_write_after_close(rig: StereoRig, tmp_path: Path) -> None:
    path = tmp_path / "twice.rrd"
    sink = RerunSink(rig, path=path)
    with sink:
        sink.write(make_result(rig, 0))
    sink.__exit__(None, None, None)
    sink.close()
    verify(path)
    with pytest.raises(RuntimeError, match="closed"):
        sink.write(make_result(rig, 1))


def test_write_outside_the_with_block_is_refused(rig: StereoRig, tmp_path: Path) -> None:
    sink = RerunSink(rig, path=tmp_path / "x.rrd")
    try:
        with pytest.raises(RuntimeError, match="with"):
            sink.write(make_result(rig, 0))
    finally:
        sink.close()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({}, "nowhere to write"),
        ({"path": "x.rrd", "image_every": 0}, "image_every"),
        ({"path": "x.rrd", "depth_every": 1.5}, "depth_every"),
        ({"path": "x.rrd", "jpeg_quality": 101}, "jpeg_quality"),
        ({"path": "x.rrd", "disparity_max_px": -1.0}, "disparity_max_px"),
        ({"path": "x.rrd", "image_codec": "png"}, "image codec"),
        ({"path": "x.rrd", "depth_interval_s": -1.0}, "depth_interval_s"),
        ({"connect_url": "http://localhost:9876"}, "connect_url"),
    ],
)
def test_bad_options_raise_config_error(
    rig: StereoRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, options: dict, message: str
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=message):
        RerunSink(rig, **options)


def test_file_and_spawned_viewer_are_sinks_side_by_side(
    rig: StereoRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No viewer here: check the wiring (one set_sinks call with a file and one gRPC sink per viewer)."""
    from pipeline.core.config import VIEWER_MEMORY_LIMIT
    from pipeline.sinks.rerun import transport

    spawned, attached = [], []
    monkeypatch.setattr(transport, "spawn_viewer", lambda *args: spawned.append(args))
    monkeypatch.setattr(rr.RecordingStream, "set_sinks", lambda self, *sinks: attached.append(sinks))
    url = "rerun+http://127.0.0.1:9876/proxy"
    sink = RerunSink(rig, path=tmp_path / "x.rrd", spawn=True, connect_url=url)
    sink.close()
    assert spawned == [(transport.SPAWN_PORT, VIEWER_MEMORY_LIMIT)]
    (sinks,) = attached
    kinds = [type(s).__name__ for s in sinks]
    assert kinds == ["FileSink", "GrpcSink"]  # connect_url is the spawned viewer's: not twice


def test_wall_clock_timestamps_make_a_timestamp_timeline(rig: StereoRig, tmp_path: Path) -> None:
    path = tmp_path / "wall.rrd"
    t0 = 1_760_000_000_123_456_789  # 2025, in ns since the epoch
    with RerunSink(rig, path=path) as sink:
        for i in range(2):
            sink.write(dataclasses.replace(make_result(rig, i), timestamp_ns=t0 + i * 100_000_001))
    rec = Recording(path)
    assert [row["video_time"] for row in rec.temporal[ENTITY_SYNC]] == [t0, t0 + 100_000_001]
    assert pa.types.is_timestamp(rec.index_types["video_time"])


def test_person_label() -> None:
    det = Detection((0.0, 0.0, 10.0, 20.0), 0.9)
    raw = Observation(det, 10.0, (0.0, 0.0, 7.44), 0.1)
    track = Track(3, (0.0, 0.0, 7.0), (0.0, 0.0, 0.0), 0.1, 5, 0, 0, True, det.xyxy_px)
    assert person_label(Person(raw, track)) == "id 3 · 7.0 m"  # the smoothed distance
    assert person_label(Person(raw)) == "person · 7.4 m"  # untracked: the raw one
    assert person_label(Person(Observation(det))) == "person · ?"


def test_depth_mm_handles_invalid_offset_and_range(rig: StereoRig) -> None:
    offset_rig = StereoRig(focal_px=500.0, cx_px=160.0, cy_px=120.0, baseline_m=0.3, width_px=4, height_px=1,
                           disparity_offset_px=5.0)  # fmt: skip
    d = np.array([[np.nan, -10.0, 15.0, 0.5]], np.float32)
    # NaN and d+offset<=0 → 0; 500·0.3/(15+5) = 7.5 m; 500·0.3/5.5 = 27.27 m
    np.testing.assert_array_equal(depth_mm(d, offset_rig), [[0, 0, 7500, 27273]])
    far = np.array([[0.001, np.inf]], np.float32)  # 150 km and infinite disparity
    np.testing.assert_array_equal(depth_mm(far, rig), [[0, 0]])
    assert depth_mm(d, offset_rig).dtype == np.uint16


def test_size_per_frame_is_small(rig: StereoRig, tmp_path: Path) -> None:
    """Guards the size budget (100 frames of 768x576 ≤ ~25 MB) on a noise image, JPEG's worst case."""
    path = tmp_path / "size.rrd"
    with RerunSink(rig, path=path) as sink:
        for i in range(10):
            sink.write(make_result(rig, i))
    per_frame = os.path.getsize(path) / 10
    # 320x240 random noise: ~60 kB as JPEG q80; 768x576 real images come out at 50-100 kB
    assert per_frame < 150_000, per_frame


THREADS_SETTLE_S = 5.0


def _os_threads() -> int:
    return len(os.listdir("/proc/self/task"))  # rerun's threads are native: threading cannot see them


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads through /proc")
def test_closed_sinks_release_rerun_threads(rig: StereoRig, tmp_path: Path) -> None:
    """A rolling recording opens a sink per part for as long as the run lasts: a closed sink must
    give back its stream's threads (and the blueprint helper's), or memory grows with every part."""
    results = [make_result(rig, i) for i in range(3)]

    def one_part(k: int) -> Path:
        path = tmp_path / f"part-{k}.rrd"
        with RerunSink(rig, path=path, recording_name="parts", recording_id="same-recording") as sink:
            for result in results:
                sink.write(result)
        return path

    one_part(0)
    before = _os_threads()
    paths = [one_part(k) for k in range(1, 6)]
    # the SDK's native threads end shortly after their stream is dropped, not at once
    deadline = time.monotonic() + THREADS_SETTLE_S
    while _os_threads() > before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _os_threads() <= before, "threads left behind by closed rerun sinks"
    for path in paths:  # and every part still has its layout
        verify(path)
        assert len(RrdReader(path).blueprints()) == 1


@pytest.mark.parametrize("codec", ["av1", "h264"])
def test_video_stream_decodes_back_to_the_frames_logged(rig: StereoRig, tmp_path: Path, codec: str) -> None:
    results = video_results(rig, 12)
    path = tmp_path / f"{codec}.rrd"
    with RerunSink(rig, path=path, image_codec=codec) as sink:
        for result in results:
            sink.write(result)
    verify(path)
    rec = Recording(path)
    got_codec, samples, frames = rrd_video(rec, ENTITY_IMAGE)
    assert got_codec == codec and frames == [r.index for r in results]  # one sample per frame, on its frame
    assert is_video_key_frame(samples[0], codec)
    # the key-frame marker is sparse, as rerun reads it: `true` on the key frames, absent elsewhere
    marks = [row.get("VideoStream:is_keyframe") for row in rec.temporal[ENTITY_IMAGE]]
    assert marks == [[True] if is_video_key_frame(sample, codec) else None for sample in samples]
    decoded = decode_video(samples, codec)
    assert len(decoded) == len(results)
    for frame, result in zip(decoded, results):
        assert frame.shape == result.image.shape and psnr_db(frame, result.image) > 30, result.index


def test_a_second_sink_on_a_running_encoder_starts_its_video_at_a_key_frame(rig: StereoRig, tmp_path: Path) -> None:
    """A rolled part, or a viewer sink beside the files: its first sample is a key frame."""
    results = video_results(rig, 8)
    encoder = ImageEncoder(codec="av1", key_interval_s=60.0)
    paths = [tmp_path / "a.rrd", tmp_path / "b.rrd"]
    for path, part in zip(paths, (results[:5], results[5:])):
        with RerunSink(rig, path=path, encoder=encoder) as sink:
            for result in part:
                sink.write(result)
    encoder.close()
    for path, part in zip(paths, (results[:5], results[5:])):
        verify(path)
        codec, samples, frames = rrd_video(Recording(path), ENTITY_IMAGE)
        assert frames == [r.index for r in part] and is_video_key_frame(samples[0], codec)
        assert not any(is_video_key_frame(s, codec) for s in samples[1:])  # no key frame it did not need
        assert len(decode_video(samples, codec)) == len(part)  # each file decodes on its own


def test_depth_mm_rounds_to_a_relative_step(rig: StereoRig) -> None:
    # depths from 0.5 to 60 m, rounded to 1 % steps in log depth: never off by more than half a step,
    # and far fewer distinct values than millimetres (what lets the PNG compress)
    d = np.geomspace(rig.disparity_px(0.5), rig.disparity_px(60.0), 5000, dtype=np.float32)[None, :]
    true_mm = rig.focal_px * rig.baseline_m * 1000.0 / d.astype(np.float64)
    rounded = depth_mm(d, rig, relative_step=0.01).astype(np.float64)
    assert np.all(np.abs(rounded / true_mm - 1) <= 0.005 + 0.5 / true_mm + 1e-5)  # + the millimetre's rounding
    assert len(np.unique(rounded)) < len(np.unique(depth_mm(d, rig))) / 5


def test_a_finished_persons_plot_is_one_chunk(rig: StereoRig, tmp_path: Path) -> None:
    """A file alone sends a person's series when the track is gone: one chunk for its whole life
    (a chunk costs ~1.5 KB and slows the viewer's load), while the live track's goes at close."""
    path = tmp_path / "plots.rrd"
    with RerunSink(rig, path=path, compact=False) as sink:  # the chunks as sent
        for i in range(40):  # track 2 lives for frames 0..19 only; frame 20 ends its line (NaN)
            sink.write(make_result(rig, i, people=2 if i < 20 else 1))
    assert scalar_chunks(path, series_entity(1, "distance")) == [list(range(21))]
    assert scalar_chunks(path, series_entity(0, "distance")) == [list(range(40))]
    verify(path)


def test_a_slot_goes_to_the_next_person_with_a_break_and_their_name(rig: StereoRig, tmp_path: Path) -> None:
    """People after one another share a plot slot: the line breaks (NaN) where one left, and the
    next one's name and colour are logged where they start."""
    first = make_result(rig, 0, people=2)
    track_a, track_b = first.tracks
    newcomer = dataclasses.replace(track_a, track_id=7)
    frames = [
        first,
        dataclasses.replace(make_result(rig, 1), people=(), tracks=(track_b,)),  # 1 gone: slot 0 free
        dataclasses.replace(make_result(rig, 2), people=(), tracks=(track_b, newcomer)),
    ]
    path = tmp_path / "slots.rrd"
    with RerunSink(rig, path=path) as sink:
        for result in frames:
            sink.write(result)
    rows = Recording(path).temporal[series_entity(0, "distance")]
    names = {row["frame"]: row["SeriesLines:names"] for row in rows if "SeriesLines:names" in row}
    assert names == {0: ["id 1", "id 1 raw"], 2: ["id 7", "id 7 raw"]}
    values = {row["frame"]: row["Scalars:scalars"] for row in rows if "Scalars:scalars" in row}
    assert all(math.isnan(v) for v in values[1]) and values[2][0] == pytest.approx(newcomer.distance_m)
    assert series_entity(2, "distance") not in Recording(path).entities  # two people at once, two slots


def test_plot_slots_take_the_lowest_free_one_but_not_on_the_frame_it_was_given_back() -> None:
    slots = scalars.PlotSlots()
    assert slots.update([5, 6]) == ({5: 0, 6: 1}, {})
    assert slots.update([6, 8]) == ({6: 1, 8: 2}, {5: 0})  # 5 left on this frame: 8 waits for a new slot
    assert slots.update([6, 8, 9]) == ({6: 1, 8: 2, 9: 0}, {})


class _Columns:
    """A stand-in stream that records which frames each send_columns carried."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, list[int]]] = []

    def send_columns(self, entity: str, indexes: list[rr.TimeColumn], columns: object) -> None:
        frames = indexes[0].as_arrow_array().to_pylist()
        self.sent.append((entity, frames))


def test_scalar_columns_send_a_paused_series_at_once_and_the_rest_by_age(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    monkeypatch.setattr(scalars.time, "monotonic", lambda: clock[0])
    stream = _Columns()
    columns = scalars.ScalarColumns(10.0, send_paused=True)
    for i in range(30):
        columns.add("a", i, i, 1.0)
        if i < 20:
            columns.add("b", i, i, [1.0, 2.0])
        columns.send_due(stream, i, video_is_timestamp=False)  # type: ignore[arg-type]
        clock[0] += 0.1
    assert stream.sent == [("b", list(range(20)))]  # at frame 20, the first without it
    clock[0] += 7.5  # "a" is over 10 s old
    columns.add("a", 30, 30, 1.0)
    columns.send_due(stream, 30, video_is_timestamp=False)  # type: ignore[arg-type]
    assert stream.sent[1:] == [("a", list(range(31)))]
    columns.add("a", 31, 31, 1.0)
    columns.send(stream, video_is_timestamp=False)  # type: ignore[arg-type]
    assert stream.sent[2:] == [("a", [31])]


def _chunks_per_entity(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + 1
    return counts


def test_a_closed_file_is_compacted_for_the_viewers_with_the_same_data(rig: StereoRig, tmp_path: Path) -> None:
    """The writer flushes every half second of recording (a chunk per entity each time); on close
    the file is compacted: far fewer chunks, the same rows."""
    results = video_results(rig, 40)  # 10 fps: eight flushes
    paths = {}
    for compact in (False, True):
        paths[compact] = tmp_path / f"compact-{compact}.rrd"
        with RerunSink(rig, path=paths[compact], image_codec="av1", compact=compact) as sink:
            for result in results:
                sink.write(result)
    assert not list(tmp_path.glob(".*"))  # no compacting copy left behind
    verify(paths[True])
    written, compacted = _chunks_per_entity(paths[False]), _chunks_per_entity(paths[True])
    image = f"/{ENTITY_IMAGE}"
    # compacted: the codec (static), the key-frame markers and the samples
    assert written[image] >= 8 and compacted[image] <= 3, (written[image], compacted[image])
    assert sum(compacted.values()) < sum(written.values())
    a, b = Recording(paths[False]), Recording(paths[True])
    assert a.temporal.keys() == b.temporal.keys()

    def logged(rows: list[dict]) -> list[dict]:  # the two runs' wall clocks differ, nothing else
        return [{k: v for k, v in row.items() if k != "log_time"} for row in rows]

    for entity, rows in a.temporal.items():
        assert logged(b.temporal[entity]) == logged(rows), entity
    assert rrd_video(b, ENTITY_IMAGE)[1] == rrd_video(a, ENTITY_IMAGE)[1]
    assert len(RrdReader(paths[True]).blueprints()) == 1


def test_a_file_that_cannot_be_compacted_is_left_as_written(
    rig: StereoRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(compact_module, "rerun_cli", lambda: "/bin/false")  # the CLI fails
    path = tmp_path / "as-written.rrd"
    with caplog.at_level("WARNING"), RerunSink(rig, path=path) as sink:
        for i in range(10):
            sink.write(make_result(rig, i))
    assert "as-written.rrd: left as written (uncompacted): rerun rrd optimize failed: exit code 1" in caplog.text
    verify(path)
    assert not list(tmp_path.glob(".*"))
    monkeypatch.setattr(compact_module, "COMPACT_MAX_BYTES", 0)  # too large to compact in memory
    before = path.read_bytes()
    assert compact_module.compact(path) is None and path.read_bytes() == before
