"""FrameResults → JSON Lines, one line per processed pair, flushed as it goes."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.errors import OutputError
from pipeline.sinks.record import frame_record
from pipeline.types import FrameResult


class JsonlSink:
    """Opens the file at construction, so an unwritable path fails before processing starts."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file = open(self.path, "w", encoding="utf-8")
        except OSError as e:
            raise OutputError(f"cannot write JSONL file {self.path}: {e.strerror}") from None

    def __enter__(self) -> "JsonlSink":
        return self

    def write(self, result: FrameResult) -> None:
        self._file.write(json.dumps(frame_record(result), separators=(",", ":")) + "\n")
        self._file.flush()

    def __exit__(self, *exc: object) -> None:
        if not self._file.closed:
            self._file.close()
