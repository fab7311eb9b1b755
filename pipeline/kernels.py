"""CPU time inside the library kernels the pipeline calls (OpenCV, the detector), measured in the run.

`bench` divides a frame's CPU time into these kernels and everything else (our own code, and the
sinks' libraries), so both must come from the same run on the same machine state: replaying the
kernels afterwards put the machine's minute-to-minute changes into the ratio. Off unless switched
on (`KERNELS.enabled = True`), when `timed` costs one attribute test; like a profiler, the meter is
one per process, because the calls it times sit in every stage, the sources and the sinks.

A kernel's CPU is the calling thread's (`time.thread_time`) plus the work OpenCV hands to its own
worker threads, which run nothing but kernels: those are the process's threads that Python did
not start and that carry the process's name, and FFmpeg's decoding threads (rerun's native threads
name themselves too, and count as the sinks').
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

R = TypeVar("R")
WORKERS = "worker threads"


class KernelMeter:
    """Per-kernel CPU milliseconds, summed over every thread that calls `timed`."""

    def __init__(self) -> None:
        self.enabled = False
        self._ms: dict[str, float] = {}
        self._lock = threading.Lock()

    def timed(self, name: str, fn: Callable[..., R], *args: Any, **kwargs: Any) -> R:
        """`fn(*args, **kwargs)`, its CPU time added to `name` when the meter is on."""
        if not self.enabled:
            return fn(*args, **kwargs)
        t0 = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            ms = (time.thread_time() - t0) * 1e3
            with self._lock:
                self._ms[name] = self._ms.get(name, 0.0) + ms

    def snapshot(self) -> dict[str, float]:
        """Cumulative CPU ms per kernel so far, OpenCV's worker threads under `WORKERS`."""
        with self._lock:
            out = dict(self._ms)
        out[WORKERS] = worker_cpu_ms()
        return out


def worker_cpu_ms() -> float:
    """CPU ms of OpenCV's worker threads (those Python did not start, or started for a detector's own
    pool, that carry the process's name) and FFmpeg's ("av:…"). 0 where /proc is missing."""
    python = {t.native_id for t in threading.enumerate() if not t.name.startswith("acf")}
    try:
        own = _read("/proc/self/comm")
        tids = os.listdir("/proc/self/task")
    except OSError:
        return 0.0
    ticks = 0
    for tid in tids:
        if int(tid) in python:
            continue
        try:
            name = _read(f"/proc/self/task/{tid}/comm")
            if name != own and not name.startswith("av:"):  # FFmpeg names its decoding threads
                continue
            fields = _read(f"/proc/self/task/{tid}/stat").rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        ticks += int(fields[11]) + int(fields[12])  # utime, stime
    return ticks * 1e3 / os.sysconf("SC_CLK_TCK")


def _read(path: str) -> str:
    with open(path) as f:
        return f.read()


KERNELS = KernelMeter()
