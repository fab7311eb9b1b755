"""Reading the outputs back with the real readers: .rrd recordings with rerun's RrdReader (and
`rerun rrd verify`), MCAP messages decoded by their own schemas (the `foxglove.*` ones checked
against Foxglove's official definitions), video samples decoded by FFmpeg (PyAV) as a viewer would."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pytest
from google.protobuf import unknown_fields
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import Message
from mcap.reader import make_reader
from mcap_protobuf.schema import build_file_descriptor_set
from rerun.chunk import RrdReader

from pipeline.sinks.mcap_schemas import foxglove_channels


def rerun_cli() -> str | None:
    """The `rerun` CLI of this interpreter's environment, else the one on PATH."""
    here = Path(sys.executable).parent
    return shutil.which("rerun", path=str(here)) or shutil.which("rerun")


def verify(path: Path) -> None:
    cli = rerun_cli()
    if cli is None:
        pytest.skip("rerun CLI not found next to the interpreter or on PATH")
    done = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"rerun rrd verify {path} failed:\n{done.stdout}\n{done.stderr}"


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))
    assert exe, "the rerun CLI comes with rerun-sdk"
    return subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)


ROW_ID = "rerun.controls.RowId"


class Recording:
    """The rows of one .rrd recording store, per entity path (without the leading '/').

    Time columns come back as integer nanoseconds; `index_types` keeps their arrow types. A row
    whose components lie in several chunks (a compacted file splits sparse ones off) is one row.
    """

    def __init__(self, path: Path) -> None:
        self.temporal: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.static: dict[str, dict[str, Any]] = defaultdict(dict)
        self.index_types: dict[str, pa.DataType] = {}
        by_row_id: dict[tuple[str, Any], dict[str, Any]] = {}
        for chunk in RrdReader(path).stream().to_chunks():
            entity = chunk.entity_path.lstrip("/")
            batch = chunk.to_record_batch()
            columns = {}
            for name, column in zip(batch.schema.names, batch.columns):
                if pa.types.is_timestamp(column.type) or pa.types.is_duration(column.type):
                    self.index_types[name] = column.type
                    column = column.cast(pa.int64())
                columns[name] = column.to_pylist()
            rows = [dict(zip(columns, values)) for values in zip(*columns.values())]
            if chunk.is_static:
                for row in rows:
                    self.static[entity].update({k: v for k, v in row.items() if v is not None})
            else:
                for row in rows:
                    row = {k: v for k, v in row.items() if v is not None}  # None: not logged in this row
                    row_id = row.pop(ROW_ID, None)
                    merged = by_row_id.get((entity, row_id)) if row_id is not None else None
                    if merged is None:
                        self.temporal[entity].append(row)
                        if row_id is not None:
                            by_row_id[entity, row_id] = row
                    else:
                        merged.update({k: v for k, v in row.items() if v is not None})
        for rows in self.temporal.values():
            rows.sort(key=lambda row: row["frame"])

    @property
    def entities(self) -> set[str]:
        return set(self.temporal) | set(self.static)

    def series(self, entity: str) -> dict[int, float]:
        """frame → the scalar logged at `entity` (its rows of style aside)."""
        return {row["frame"]: row["Scalars:scalars"][0] for row in self.temporal[entity] if "Scalars:scalars" in row}


def scalar_chunks(path: Path, entity: str) -> list[list[int]]:
    """The frames of each chunk of scalar values an .rrd holds for `entity` (as written: the plots'
    sends), in file order."""
    chunks = []
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        if chunk.entity_path.lstrip("/") == entity and "Scalars:scalars" in batch.schema.names:
            chunks.append(batch.column("frame").to_pylist())
    return chunks


def rrd_video(rec: Recording, entity: str) -> tuple[str, list[bytes], list[int]]:
    """(codec name as Foxglove spells it, samples in frame order, frame numbers) of a VideoStream."""
    codes = {0x61763031: "av1", 0x61766331: "h264", 0x68657631: "h265"}  # rerun's fourcc values
    codec = codes[rec.static[entity]["VideoStream:codec"][0]]
    rows = [row for row in rec.temporal[entity] if row.get("VideoStream:sample")]
    return codec, [bytes(row["VideoStream:sample"][0]) for row in rows], [row["frame"] for row in rows]


# Foxglove's CompressedVideo formats and the decoder FFmpeg has for each
VIDEO_DECODERS = {"av1": "libdav1d", "h264": "h264", "h265": "hevc"}
OFFICIAL = {cls.DESCRIPTOR.full_name: cls for video in (False, True) for cls in foxglove_channels(video).values()}


@dataclass(frozen=True)
class McapMessage:
    topic: str
    schema: str
    log_time: int
    publish_time: int
    data: bytes
    decoded: Any  # the official protobuf message, or the JSON record (dict)


def read_mcap(source: io.BytesIO | Path | bytes) -> list[McapMessage]:
    """Every message in log order, decoded: protobuf by the official class named by its schema,
    JSON by `json.loads`."""
    raw = (
        source.read_bytes()
        if isinstance(source, Path)
        else source.getvalue()
        if isinstance(source, io.BytesIO)
        else source
    )
    out = []
    for schema, channel, message in make_reader(io.BytesIO(raw)).iter_messages(log_time_order=True):
        if channel.message_encoding == "protobuf":
            assert schema.encoding == "protobuf"
            decoded: Any = OFFICIAL[schema.name].FromString(message.data)
        else:
            assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
            json.loads(schema.data)  # the schema itself is valid JSON
            decoded = json.loads(message.data)
        out.append(
            McapMessage(channel.topic, schema.name, message.log_time, message.publish_time, message.data, decoded)
        )
    return out


def by_topic(messages: list[McapMessage], topic: str) -> list[Any]:
    return [m.decoded for m in messages if m.topic == topic]


def check_foxglove_messages(source: io.BytesIO | Path | bytes) -> int:
    """Assert that every `foxglove.*` message of an MCAP file conforms to Foxglove's official
    definitions: its schema is the official message's FileDescriptorSet, its bytes parse as that
    message with no unknown fields and re-serialise to themselves, and the fields Foxglove reads
    are set (stamps, frame ids, a known video/image format, non-empty data). Returns how many."""
    raw = (
        source.read_bytes()
        if isinstance(source, Path)
        else source.getvalue()
        if isinstance(source, io.BytesIO)
        else source
    )
    reader = make_reader(io.BytesIO(raw))
    checked = 0
    for schema, channel, message in reader.iter_messages():
        if not schema.name.startswith("foxglove."):
            continue
        official = OFFICIAL[schema.name]
        assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf", channel.topic
        assert FileDescriptorSet.FromString(schema.data) == build_file_descriptor_set(official), schema.name
        decoded = official.FromString(message.data)
        assert len(unknown_fields.UnknownFieldSet(decoded)) == 0, schema.name
        assert decoded.SerializeToString(deterministic=True) == message.data, schema.name
        _check_fields(decoded, message.log_time)
        checked += 1
    return checked


def _stamp_ns(message: Message) -> int:
    ts = message.timestamp  # type: ignore[attr-defined]  # every message checked here has one
    return ts.seconds * 1_000_000_000 + ts.nanos


def _check_fields(message: Message, log_time: int) -> None:
    name = message.DESCRIPTOR.full_name
    if name in ("foxglove.CompressedVideo", "foxglove.CompressedImage", "foxglove.CameraCalibration"):
        assert message.HasField("timestamp") and _stamp_ns(message) == log_time, name
        assert message.frame_id, name  # type: ignore[attr-defined]
    if name == "foxglove.CompressedVideo":
        assert message.format in VIDEO_DECODERS and message.data, name  # type: ignore[attr-defined]
    if name == "foxglove.CompressedImage":
        assert message.format in ("jpeg", "png", "webp", "avif") and message.data, name  # type: ignore[attr-defined]
    if name == "foxglove.CameraCalibration":
        calib: Any = message
        assert calib.width > 0 and calib.height > 0 and len(calib.K) == 9 and len(calib.P) == 12
    if name == "foxglove.SceneUpdate":
        for entity in message.entities:  # type: ignore[attr-defined]
            assert entity.id and entity.frame_id and entity.HasField("timestamp")
    if name == "foxglove.Log":
        assert message.HasField("timestamp") and message.message  # type: ignore[attr-defined]


def is_video_key_frame(data: bytes, codec: str) -> bool:
    """Whether a sample opens with the stream headers a decoder needs to start there: an AV1
    sequence header OBU, or an H.264 SPS (Annex B)."""
    if codec == "av1":
        i = 0
        while i < len(data):
            obu_type, has_size = (data[i] >> 3) & 0xF, data[i] & 0x2
            if obu_type == 1:  # OBU_SEQUENCE_HEADER
                return True
            if obu_type != 2 or not has_size:  # only temporal delimiters may come first
                return False
            i += 2 + data[i + 1]  # header byte + one-byte size (a temporal delimiter's size is 0)
        return False
    assert codec == "h264", codec
    start = data.find(b"\x00\x00\x01")
    return start >= 0 and data[start + 3] & 0x1F == 7  # NAL type 7: SPS


def decode_video(samples: list[bytes], codec: str) -> list[np.ndarray]:
    """Decode samples in order with a fresh FFmpeg decoder: HxWx3 BGR uint8 per decoded frame."""
    decoder: Any = av.CodecContext.create(VIDEO_DECODERS[codec], "r")
    frames = []
    for sample in samples:
        for frame in decoder.decode(av.Packet(sample)):
            frames.append(frame.to_ndarray(format="bgr24"))
    for frame in decoder.decode(None):
        frames.append(frame.to_ndarray(format="bgr24"))
    return frames


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)
