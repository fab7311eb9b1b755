"""`stereo-distance bench`: the real pipeline's speed at 1280x720 and 640x360, with the bare
OpenCV kernels it calls timed on the same frames, so our own overhead is a visible ratio.

Inputs are the bundled sample (or a given recording) scaled to each size — isotropically, then
cropped, with the calibration scaled to match — and played forwards and backwards a few times so
the run lasts long enough to see the machine's steady state (two cores come in bursts only).
Each size runs in its own process, so its peak resident memory is its own.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.calibration import Calibration, load_calibration, write_calibration
from pipeline.config import Config
from pipeline.errors import ConfigError

SIZES = ((1280, 720), (640, 360))


def _scale_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    s = w / image.shape[1]
    scaled = cv2.resize(image, (w, int(round(image.shape[0] * s))), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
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


def prepare(left: str, right: str, calib_path: str, size: tuple[int, int], loops: int, out: Path) -> tuple[str, str, str]:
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
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        for loop in range(loops):
            for image in frames if loop % 2 == 0 else frames[::-1]:
                writer.write(image)
        writer.release()
        paths.append(str(path))
    calib_out = out / f"calib_{size[0]}x{size[1]}.yaml"
    write_calibration(_scale_calibration(calib, src_size, size), calib_out)
    return paths[0], paths[1], str(calib_out)


def _time(fn: Any, *args: Any) -> float:
    """CPU milliseconds of one call, all threads of the process (OpenCV's included)."""
    t0 = time.process_time()
    fn(*args)
    return (time.process_time() - t0) * 1e3


def kernel_ms(left: str, right: str, calib: str, config: Config, jsonl: Path, frames: int) -> dict[str, float]:
    """Per-frame CPU ms of the OpenCV calls the pipeline makes, made bare on the same frames."""
    import detectors
    from pipeline.disparity import DisparityMatcher
    from pipeline.boxflow import BoxFlow
    from pipeline.process import disparity_hints
    from pipeline.rectify import Rectifier

    calibration = load_calibration(calib)
    rect = Rectifier(calibration, calibration.size)  # type: ignore[arg-type]
    matcher = DisparityMatcher(rect.rig, config.disparity)
    detector = detectors.create(config.detector.name, **config.detector.options_for(rect.rig.focal_px))
    records = [r for r in map(json.loads, jsonl.read_text().splitlines()) if "event" not in r]
    people = {r["frame"]: [(tuple(p["bbox_xyxy"]), p["disparity_px"]) for p in r["people"]] for r in records}
    caps = [cv2.VideoCapture(left), cv2.VideoCapture(right)]
    maps = rect._maps
    out = {"decode": 0.0, "remap": 0.0, "grey": 0.0, "detect": 0.0, "flow": 0.0, "disparity": 0.0, "jpeg": 0.0}
    flow, previous = BoxFlow(), None
    dcfg, n = config.disparity, 0
    clock = time.process_time
    for k in range(frames):
        t0 = clock()
        images = [c.read()[1] for c in caps]
        out["decode"] += (clock() - t0) * 1e3
        if images[0] is None or images[1] is None:
            break
        n += 1
        t0 = clock()
        rl = cv2.remap(images[0], *maps[0], cv2.INTER_LINEAR) if maps else images[0]
        rr_ = cv2.remap(images[1], *maps[1], cv2.INTER_LINEAR) if maps else images[1]
        out["remap"] += (clock() - t0) * 1e3
        t0 = clock()
        gl, gr = cv2.cvtColor(rl, cv2.COLOR_BGR2GRAY), cv2.cvtColor(rr_, cv2.COLOR_BGR2GRAY)
        out["grey"] += (clock() - t0) * 1e3
        if k % config.detector.cadence == 0:
            out["detect"] += _time(detector, rl)
        elif people.get(k - 1):  # the boxes are carried by optical flow, both ways
            r0, r1, start = flow.points([box for box, _ in people[k - 1]], gl.shape[0])
            t0 = clock()
            moved = cv2.calcOpticalFlowPyrLK(previous[r0:r1], gl[r0:r1], start, None, **flow.lk)[0]
            cv2.calcOpticalFlowPyrLK(gl[r0:r1], previous[r0:r1], moved, None, **flow.lk)
            out["flow"] += (clock() - t0) * 1e3
        previous = gl
        if dcfg.region == "full":
            out["disparity"] += _time(matcher._matcher.compute, gl, gr)
        else:
            if k % config.output.depth_every == 0:  # the run logs depth to rerun on these frames
                small = [cv2.resize(g, None, fx=dcfg.dense_scale, fy=dcfg.dense_scale, interpolation=cv2.INTER_AREA) for g in (gl, gr)]
                out["disparity"] += _time(matcher._small_matcher(dcfg.dense_scale).compute, *small)
            frame_boxes = [box for box, _ in people.get(k, [])]
            for win in matcher.windows(gl.shape, frame_boxes, disparity_hints(frame_boxes, people.get(k - 1, []))):
                a = np.ascontiguousarray(gl[win.r0 : win.r1, win.s0 : win.e1])
                b = np.ascontiguousarray(gr[win.r0 : win.r1, win.s0 : win.e1])
                out["disparity"] += _time(win.compute, a, b)
        if k % config.output.image_every == 0:
            out["jpeg"] += _time(cv2.imencode, ".jpg", rl, [cv2.IMWRITE_JPEG_QUALITY, config.output.jpeg_quality])
    return {k: v / max(1, n) for k, v in out.items()}


def bench_one(left: str, right: str, calib: str, config: Config, work: str) -> dict[str, Any]:
    """Run the pipeline with every output, then the bare kernels; in a fresh process."""
    from pipeline.run import RunSpec, run

    outdir = Path(work)
    spec = RunSpec(left=left, right=right, calib=calib, config=config, rrd=outdir / "bench.rrd",
                   mcap=outdir / "bench.mcap", jsonl=outdir / "bench.jsonl")
    summary = run(spec)
    done, cpu = list(summary.done_s), list(summary.done_cpu_s)
    half = len(done) // 2
    steady_fps = (len(done) - 1 - half) / (done[-1] - done[half]) if len(done) > 4 else float("nan")
    # the second half only: no imports, model loading or offset estimation, the steady state
    cpu_ms = (cpu[-1] - cpu[half]) * 1e3 / max(1, len(cpu) - 1 - half) if len(cpu) > 4 else float("nan")
    gaps = np.diff(done[half:]) * 1e3
    figures = {
        "frames": summary.processed,
        "fps": summary.processed / summary.wall_s,
        "fps_steady": steady_fps,
        "frame_ms_steady_median": float(np.median(gaps)) if len(gaps) else float("nan"),
        "stage_ms": {k: v / max(1, summary.processed) for k, v in summary.stage_ms.items()},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "sync_mode": summary.pairing.mode,
    }
    kernels = kernel_ms(left, right, calib, config, outdir / "bench.jsonl", summary.processed)
    figures["kernel_ms"] = kernels
    kernel_total = sum(kernels.values())
    figures["kernel_ms_total"] = kernel_total
    # CPU time, not wall time: threads overlap stages, and the machine lends its second core
    # only in bursts, so only CPU time compares the pipeline's work with the bare kernels'
    figures["cpu_ms_per_frame"] = cpu_ms
    figures["overhead_fraction"] = (cpu_ms - kernel_total) / cpu_ms
    return figures


def bench(left: str, right: str, calib: str, config: Config, loops: int = 4, sizes: tuple = SIZES) -> dict[str, Any]:
    results: dict[str, Any] = {"config": dataclasses.asdict(config), "sizes": {}}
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
        lines.append(f"{name}: {r['fps_steady']:.1f} fps steady ({r['fps']:.1f} over the whole run of {r['frames']} pairs), "
                     f"peak memory {r['peak_rss_mb']:.0f} MB")
        lines.append("  pipeline ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_ms"].items()))
        lines.append("  bare kernels, CPU ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["kernel_ms"].items())
                     + f" (total {r['kernel_ms_total']:.1f})")
        lines.append(f"  CPU per frame {r['cpu_ms_per_frame']:.1f} ms, of which beyond the bare kernels (our own code): "
                     f"{100 * r['overhead_fraction']:.1f} %")
    return lines

