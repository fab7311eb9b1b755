"""Process-wide settings of the native libraries the pipeline's threads share, made at a process's
entry point before any thread starts (`before_threads`); what the environment sets wins."""

from __future__ import annotations

import ctypes
import os


def before_threads() -> None:
    """Every setting below, for a process that runs the pipeline; before numpy is imported."""
    few_malloc_arenas()
    one_blas_thread()


def few_malloc_arenas() -> None:
    """glibc gives threads that allocate at once arenas of their own; frames allocated by the
    reading threads and freed by the writing one then fragment them, and a long run's memory creeps
    up (a looped sample: +9 % over 7 minutes; flat with two arenas, one per core of a two-core laptop)."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: its own allocator, nothing to tune
        return
    libc.mallopt(-8, 2)  # M_ARENA_MAX


def one_blas_thread() -> None:
    """numpy's and scipy's OpenBLAS each start a thread per core that spin between calls, yet the
    pipeline's matrices are the tracker's 6x6, far below where threads pay, and the cores are its
    own threads': those spinning threads were 1.1 % of a 640x360 bench's CPU samples (docs/speed.md).
    Read when OpenBLAS loads, at numpy's import."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
