"""`stereo-distance bench`: the real pipeline's speed at 1280x720 and 640x360, with the CPU time of
the OpenCV kernels (and the detector) it calls measured in the same run, so our own overhead is a
visible ratio.

Inputs are the bundled sample (or a given recording) scaled to each size — isotropically, then
cropped, with the calibration scaled to match — and played forwards and backwards a few times so
the run lasts long enough to see the machine's steady state (two cores come in bursts only).
Each size runs in its own process, so its peak resident memory is its own.

The machine's speed moves by 1.5-2x from day to day, so each size's process also times the
reference kernel of `REFERENCE` (full-frame 1280x720 SGBM 3-way, 128 disparities, one thread),
a few calls before the run and a few after, and the figures are given as multiples of it too:
CPU per frame in reference kernels, and frames per second as they would be on a machine where the
reference takes 200 ms.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.calib.formats import Calibration, load_calibration, write_calibration
from pipeline.core.config import Config
from pipeline.core.errors import ConfigError
from pipeline.core.kernels import SINK_LIBRARIES

SIZES = ((1280, 720), (640, 360))
REFERENCE = "full-frame 1280x720 SGBM 3-way, 128 disparities, block 5, cv2.setNumThreads(1)"
REFERENCE_NORMAL_MS = 200.0  # the reference's time on the day the project's anchors were measured
REFERENCE_CALLS = 5  # each side of the run; the median of all of them is the run's reference


def reference_pair() -> tuple[np.ndarray, np.ndarray]:
    """The reference kernel's input: a fixed 1280x720 grey texture and a copy shifted by 40 px, the
    same on every machine and for every recording benchmarked."""
    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.integers(0, 256, (720, 1320), np.uint8), (3, 3), 0)
    return np.ascontiguousarray(left[:, 40:]), np.ascontiguousarray(left[:, :1280])


def time_reference(calls: int = REFERENCE_CALLS) -> list[tuple[float, float]]:
    """(CPU ms, wall ms) of each of `calls` reference calls, OpenCV on one thread (restored after).

    On one thread the call's CPU time is the calling thread's, which other processes competing for
    the cores do not inflate the way they inflate its wall time."""
    left, right = reference_pair()
    sgbm = cv2.StereoSGBM.create(
        minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 25, P2=32 * 25, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY
    )
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        sgbm.compute(left, right)  # warm: allocations and the first touch of the buffers
        out = []
        for _ in range(calls):
            c0, t0 = time.thread_time(), time.perf_counter()
            sgbm.compute(left, right)
            out.append(((time.thread_time() - c0) * 1e3, (time.perf_counter() - t0) * 1e3))
        return out
    finally:
        cv2.setNumThreads(threads)


def normalised(figures: dict[str, Any], reference: list[tuple[float, float]]) -> None:
    """Add the reference's figures, and the run's in its terms, to `figures` (in place).

    `reference_kernels_per_frame`: the run's CPU per frame over the reference's CPU time.
    `fps_steady_normalised`: the steady frame rate times reference wall ms / 200 (both measured
    under whatever else the machine was doing). `fps_cpu_normalised`: the frame rate one core
    would give at this CPU per frame, on a machine whose reference takes 200 ms."""
    cpu = float(np.median([c for c, _ in reference]))
    wall = float(np.median([w for _, w in reference]))
    figures["reference_ms"] = cpu
    figures["reference_wall_ms"] = wall
    figures["reference_ms_calls"] = [round(c, 2) for c, _ in reference]
    figures["reference_kernels_per_frame"] = figures["cpu_ms_per_frame"] / cpu
    figures["fps_steady_normalised"] = figures["fps_steady"] * wall / REFERENCE_NORMAL_MS
    figures["fps_cpu_normalised"] = 1e3 / figures["cpu_ms_per_frame"] * cpu / REFERENCE_NORMAL_MS


def _scale_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    s = w / image.shape[1]
    scaled = cv2.resize(
        image, (w, int(round(image.shape[0] * s))), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    )
    top = (scaled.shape[0] - h) // 2
    if top < 0:
        raise ConfigError(f"bench: cannot crop {image.shape[1]}x{image.shape[0]} frames to {w}x{h}")
    return scaled[top : top + h]


def _scale_calibration(calib: Calibration, src: tuple[int, int], size: tuple[int, int]) -> Calibration:
    s = size[0] / src[0]
    top = (int(round(src[1] * s)) - size[1]) // 2

    def k(m: np.ndarray) -> np.ndarray:
        m = m.copy()
        m[:2] *= s
        m[1, 2] -= top
        return m

    return dataclasses.replace(calib, K1=k(calib.K1), K2=k(calib.K2), size=size, source=f"{calib.source} scaled")


def prepare(
    left: str, right: str, calib_path: str, size: tuple[int, int], loops: int, out: Path
) -> tuple[str, str, str]:
    """Write the scaled, looped pair and its calibration into `out`."""
    calib = load_calibration(calib_path)
    if not isinstance(calib, Calibration):
        raise ConfigError(f"{calib_path}: bench needs a raw two-camera calibration (OpenCV YAML/XML)")
    paths = []
    for name, src in (("left", left), ("right", right)):
        cap = cv2.VideoCapture(src)
        fps = cap.get(cv2.CAP_PROP_FPS) or 10.0
        frames = []
        while True:
            ok, image = cap.read()
            if not ok:
                break
            frames.append(_scale_frame(image, size))
        cap.release()
        if not frames:
            raise ConfigError(f"{src}: no frames to benchmark")
        src_size = calib.size or (image.shape[1], image.shape[0])
        path = out / f"{name}_{size[0]}x{size[1]}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
        for loop in range(loops):
            for image in frames if loop % 2 == 0 else frames[::-1]:
                writer.write(image)
        writer.release()
        paths.append(str(path))
    calib_out = out / f"calib_{size[0]}x{size[1]}.yaml"
    write_calibration(_scale_calibration(calib, src_size, size), calib_out)
    return paths[0], paths[1], str(calib_out)


def bench_one(left: str, right: str, calib: str, config: Config, work: str) -> dict[str, Any]:
    """Run the pipeline with every output and the kernel meter on; in a fresh process, set up as the
    CLI sets up its own (`before_threads`, before the run's threads; OpenBLAS, loaded with this
    module, took its thread count from the environment the parent set)."""
    from pipeline.core.kernels import KERNELS
    from pipeline.runtime.native import before_threads
    from pipeline.runtime.run import RunSpec, run
    from pipeline.runtime.summary import KERNEL_SAMPLE_EVERY

    before_threads()

    outdir = Path(work)
    spec = RunSpec(
        left=left,
        right=right,
        calib=calib,
        config=config,
        rrd=outdir / "bench.rrd",
        mcap=outdir / "bench.mcap",
        jsonl=outdir / "bench.jsonl",
    )
    reference_ms = time_reference()
    KERNELS.enabled = True
    summary = run(spec)
    KERNELS.enabled = False
    reference_ms += time_reference()
    done = list(summary.done_s)
    half = len(done) // 2
    # the second half only: no imports, model loading or offset estimation, the steady state
    steady_fps = (len(done) - 1 - half) / (done[-1] - done[half]) if len(done) > 4 else float("nan")
    gaps = np.diff(done[half:]) * 1e3
    figures: dict[str, Any] = {
        "frames": summary.processed,
        "fps": summary.processed / summary.wall_s,
        "fps_steady": steady_fps,
        "frame_ms_steady_median": float(np.median(gaps)) if len(gaps) else float("nan"),
        "stage_ms": {k: v / max(1, summary.processed) for k, v in summary.stage_ms.items()},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "sync_mode": summary.pairing.mode,
        "image_codec": config.output.image_codec,
        # what each output costs on disk: KB per processed pair
        "output_kb_per_frame": {
            path.suffix[1:]: path.stat().st_size / 1024 / max(1, summary.processed)
            for path in (spec.rrd, spec.mcap, spec.jsonl)
            if path is not None and path.exists()
        },
    }
    samples = summary.kernel_samples
    if len(samples) < 2:
        raise ConfigError(
            f"bench: {summary.processed} pairs are too few to measure (at least {2 * KERNEL_SAMPLE_EVERY})"
        )
    # CPU time, not wall time: threads overlap stages, and the machine lends its second core only in
    # bursts, so only CPU time compares the pipeline's work with its kernels'. Both come from the
    # same stretch of the same run.
    first, last = min(samples[:-1], key=lambda s: abs(s[0] - summary.processed // 2)), samples[-1]
    frames = last[0] - first[0]
    spent = {k: (v - first[2].get(k, 0.0)) / frames for k, v in last[2].items()}
    figures["kernel_ms"] = {k: v for k, v in spent.items() if k not in SINK_LIBRARIES}
    figures["library_ms"] = {k: v for k, v in spent.items() if k in SINK_LIBRARIES}
    figures["kernel_ms_total"] = sum(figures["kernel_ms"].values())
    figures["library_ms_total"] = sum(figures["library_ms"].values())
    cpu = figures["cpu_ms_per_frame"] = (last[1] - first[1]) * 1e3 / frames
    # our own code: what is left of the CPU time when the kernels and the sinks' libraries are taken out
    figures["overhead_fraction"] = 1.0 - (figures["kernel_ms_total"] + figures["library_ms_total"]) / cpu
    figures["beyond_kernels_fraction"] = 1.0 - figures["kernel_ms_total"] / cpu
    normalised(figures, reference_ms)
    return figures


def bench(left: str, right: str, calib: str, config: Config, loops: int = 12, sizes: tuple = SIZES) -> dict[str, Any]:
    results: dict[str, Any] = {
        "config": dataclasses.asdict(config),
        "reference": REFERENCE,
        "reference_normal_ms": REFERENCE_NORMAL_MS,
        "sizes": {},
    }
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="stereo-distance-bench-") as tmp:
        for size in sizes:
            inputs = prepare(left, right, calib, size, loops, Path(tmp))
            work = Path(tmp) / f"out_{size[0]}x{size[1]}"
            work.mkdir()
            with ctx.Pool(1) as pool:  # a fresh process: its peak memory is this size's alone
                results["sizes"][f"{size[0]}x{size[1]}"] = pool.apply(bench_one, (*inputs, config, str(work)))
    return results


def report(results: dict[str, Any]) -> list[str]:
    lines = []
    for name, r in results["sizes"].items():
        calls = r["reference_ms_calls"]
        lines.append(
            f"{name}: {r['reference_kernels_per_frame']:.3f} reference kernels of CPU per frame, "
            f"{r['fps_steady_normalised']:.1f} fps steady normalised, {r['fps_cpu_normalised']:.1f} on one core "
            f"(reference {r['reference_ms']:.0f} ms CPU, {min(calls):.0f}-{max(calls):.0f} over {len(calls)} calls "
            f"before and after the run; {r['reference_wall_ms']:.0f} ms wall)"
        )
        lines.append(
            f"  {r['fps_steady']:.1f} fps steady ({r['fps']:.1f} over the whole run of {r['frames']} pairs), "
            f"peak memory {r['peak_rss_mb']:.0f} MB"
        )
        sizes = ", ".join(f"{ext} {kb:.1f}" for ext, kb in r["output_kb_per_frame"].items())
        lines.append(f"  outputs, KB/frame ({r['image_codec']} images): {sizes}")
        lines.append("  pipeline ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_ms"].items()))
        lines.append(
            "  kernels in the run, CPU ms/frame: "
            + ", ".join(f"{k} {v:.1f}" for k, v in r["kernel_ms"].items())
            + f" (total {r['kernel_ms_total']:.1f})"
        )
        lines.append(
            "  sinks' libraries, CPU ms/frame: "
            + ", ".join(f"{k} {v:.1f}" for k, v in r["library_ms"].items())
            + f" (total {r['library_ms_total']:.1f})"
        )
        lines.append(
            f"  CPU per frame {r['cpu_ms_per_frame']:.1f} ms: our own code {100 * r['overhead_fraction']:.1f} %, "
            f"with the sinks' libraries {100 * r['beyond_kernels_fraction']:.1f} % beyond the kernels"
        )
    return lines
