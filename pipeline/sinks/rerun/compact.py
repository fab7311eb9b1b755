"""Compacting a finished .rrd: rerun's `rrd optimize` merges its many small chunks into few large ones.

A file is written in small chunks, one per entity each time the writer is flushed (every half
second of recording, so that a crash loses little), and each chunk costs the file ~1.5 KB beside
its data and the viewer's load some time. Compacting a ten-minute 720p drive takes ~5 s and makes
it 11 % smaller. So a closed file is compacted by the CLI rerun-sdk ships, into a hidden file
beside it that replaces it only once it is complete: whatever happens meanwhile (a kill, a full
disk), the file stays readable as written.

The CLI runs as its own process, niced, so that compacting a rolled part beside a live run does not
take the run's cores; `wait_all` waits for the ones still running (the end of a run).
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
from pathlib import Path

from pipeline.core.errors import OutputError
from pipeline.sinks.rerun.transport import rerun_cli

log = logging.getLogger(__name__)

COMPACT_MAX_BYTES = 1 << 30  # the CLI holds about four times the file in memory
COMPACT_TIMEOUT_S = 900.0  # a ten-minute 720p drive takes ~6 s
_NICE = 10

_running: list[Compaction] = []
_lock = threading.Lock()


def compacting_path(path: Path) -> Path:
    """Where the compacted copy is written: hidden, so globs over the outputs skip it."""
    return path.with_name(f".{path.name}.compacting.rrd")


class Compaction:
    """One file's compaction, started at construction; `wait()` for its end (it never raises)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tmp = compacting_path(path)
        self.done = threading.Event()
        self.compacted = False
        self._proc = subprocess.Popen(
            [rerun_cli(), "rrd", "optimize", str(path), "-o", str(self.tmp)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:  # set from here, not in the child before exec (unsafe in a process with threads)
            os.setpriority(os.PRIO_PROCESS, self._proc.pid, _NICE)
        except OSError:
            pass  # it runs at the run's priority
        self._thread = threading.Thread(target=self._finish, name=f"compact:{path.name}", daemon=True)
        self._thread.start()

    def _finish(self) -> None:
        try:
            _, err = self._proc.communicate(timeout=COMPACT_TIMEOUT_S)
            if self._proc.returncode == 0 and self.tmp.is_file():
                os.replace(self.tmp, self.path)
                self.compacted = True
                return
            errors = [line for line in err.decode(errors="replace").splitlines() if "ERROR" in line or "rror:" in line]
            why = errors[-1].strip() if errors else f"exit code {self._proc.returncode}"
            log.warning("%s: left as written (uncompacted): rerun rrd optimize failed: %s", self.path, why)
        except subprocess.TimeoutExpired:
            log.warning("%s: left as written (uncompacted): compacting took over %.0f s", self.path, COMPACT_TIMEOUT_S)
        except OSError as e:
            log.warning("%s: left as written (uncompacted): %s", self.path, e)
        finally:
            self._stop()
            self.done.set()

    def _stop(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        self.tmp.unlink(missing_ok=True)

    def wait(self) -> None:
        """Wait for the end; interrupted (Ctrl-C), the CLI is stopped and the file kept as written."""
        try:
            self.done.wait()
        except BaseException:
            self._stop()
            raise


def compact(path: Path, *, wait: bool = True) -> Compaction | None:
    """Compact the closed .rrd at `path` in place (in the background unless `wait`); None when it
    is left as written: too large to compact in memory, or no rerun CLI."""
    size = path.stat().st_size
    if size > COMPACT_MAX_BYTES:
        log.info(
            "%s: %.1f GB, left as written: compacting needs about four times that in memory "
            "(rolling parts, --split-minutes, stay small; or run `rerun rrd optimize` on it)",
            path,
            size / 1e9,
        )
        return None
    try:
        job = Compaction(path)
    except (OutputError, OSError) as e:
        log.warning("%s: left as written (uncompacted): %s", path, e)
        return None
    if wait:
        if size > 20e6:  # a pause worth saying: about a second per 20 MB
            log.info("compacting %s for the viewers (%.0f MB)", path, size / 1e6)
        job.wait()
        return job
    with _lock:
        _running[:] = [j for j in _running if not j.done.is_set()]
        _running.append(job)
    return job


def wait_all() -> None:
    """Wait for every compaction started in the background."""
    with _lock:
        jobs, _running[:] = list(_running), []
    try:
        for job in jobs:
            job.wait()
    except BaseException:
        for job in jobs:
            job._stop()
        raise
