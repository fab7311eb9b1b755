"""Calibration file → `Calibration` (raw two-camera model) or an already-rectified `StereoRig`.

Readers: OpenCV FileStorage YAML/XML (`K1 D1 K2 D2 R T`, or OpenCV's sample names `M1 M2`, in one
file or split into `intrinsics.yml` + `extrinsics.yml`), KITTI object/tracking `calib/*.txt`
(`P2`, `P3`) and KITTI raw `calib_cam_to_cam.txt` (`P_rect_02`, `P_rect_03`, `S_rect_02`). The KITTI
files describe rectified images, so they give a `StereoRig` directly.

Convention: X_right = R · X_left + T, T in metres; the baseline is |T|.

KITTI's images and its calibration disagree by about half a pixel of disparity: matching KITTI
2015 frame 000046 against its dense LiDAR ground truth gives image disparity 0.56 px below
f·B/Z (median over all 11.8 % ground-truth pixels; the same shift appears between the object
benchmark's labels and its images). The KITTI reader adds `KITTI_DISPARITY_OFFSET_PX` back, as
Middlebury's `doffs` would; `tests/test_kitti.py` re-measures it on the KITTI 2015 pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import CalibrationError
from pipeline.types import StereoRig

KITTI_DISPARITY_OFFSET_PX = 0.55


@dataclass(frozen=True, slots=True, eq=False)
class Calibration:
    """Two pinhole cameras with distortion and their relative pose. `size` may be unknown (None)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    size: tuple[int, int] | None
    source: str

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True, slots=True)
class RectifiedCalibration:
    """A calibration of images that are already rectified; `size` may be unknown (None)."""

    focal_px: float
    cx_px: float
    cy_px: float
    baseline_m: float
    size: tuple[int, int] | None
    source: str
    disparity_offset_px: float = 0.0

    def rig(self, size: tuple[int, int]) -> StereoRig:
        return StereoRig(
            self.focal_px, self.cx_px, self.cy_px, self.baseline_m, size[0], size[1], self.disparity_offset_px
        )


AnyCalibration = Calibration | RectifiedCalibration


def load_calibration(spec: str | Path) -> AnyCalibration:
    """Read a calibration; `spec` is a file, or `intrinsics.yml,extrinsics.yml`."""
    parts = [Path(p) for p in str(spec).split(",")] if "," in str(spec) else [Path(spec)]
    for p in parts:
        if not p.is_file():
            raise CalibrationError(f"{p}: no such calibration file")
    if len(parts) == 2:
        return _read_opencv_checked(parts[0], parts[1])
    path = parts[0]
    if path.suffix.lower() == ".txt":
        return _read_kitti(path)
    extrinsics = path.with_name("extrinsics" + path.suffix)
    if path.stem == "intrinsics" and extrinsics.is_file():
        return _read_opencv_checked(path, extrinsics)
    return _read_opencv_checked(path, None)


def _read_opencv_checked(path: Path, extrinsics: Path | None) -> Calibration:
    try:
        return _read_opencv(path, extrinsics)
    except (cv2.error, SystemError):  # parsed, but not a map of matrices
        raise CalibrationError(f"{path}: not an OpenCV stereo calibration (expected K1 D1 K2 D2 R T)") from None


def check_size(calibration: AnyCalibration, size: tuple[int, int], video: str) -> None:
    """A calibration made for another image size does not fit: say both sizes."""
    if calibration.size is not None and tuple(calibration.size) != tuple(size):
        cw, ch = calibration.size
        raise CalibrationError(
            f"{calibration.source}: calibration is for {cw}x{ch} images, but {video} frames are {size[0]}x{size[1]}"
        )


def _open_storage(path: Path) -> cv2.FileStorage:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # the binding reports parse errors as either
        raise CalibrationError(f"{path}: not an OpenCV YAML/XML calibration file") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not an OpenCV YAML/XML calibration file")
    return fs


def _matrix(fs: cv2.FileStorage, names: tuple[str, ...], shape: tuple[int, ...], path: Path) -> np.ndarray | None:
    for name in names:
        node = fs.getNode(name)
        if node.empty():
            continue
        m = node.mat()
        if m is None:
            raise CalibrationError(f"{path}: {name} is not a matrix")
        m = np.asarray(m, np.float64)
        if shape == (-1,):
            return m.reshape(-1)
        if m.size != int(np.prod(shape)):
            raise CalibrationError(f"{path}: {name} expected {'x'.join(map(str, shape))} values, got {m.size}")
        return m.reshape(shape)
    return None


def _read_opencv(path: Path, extrinsics: Path | None) -> Calibration:
    fs = _open_storage(path)
    fs2 = _open_storage(extrinsics) if extrinsics else fs
    found: dict[str, np.ndarray] = {}
    wanted = {
        "K1": (("K1", "M1", "cameraMatrix1"), (3, 3)),
        "D1": (("D1", "distCoeffs1"), (-1,)),
        "K2": (("K2", "M2", "cameraMatrix2"), (3, 3)),
        "D2": (("D2", "distCoeffs2"), (-1,)),
        "R": (("R",), (3, 3)),
        "T": (("T",), (3,)),
    }
    for key, (names, shape) in wanted.items():
        m = _matrix(fs, names, shape, path)
        if m is None and fs2 is not fs:
            m = _matrix(fs2, names, shape, extrinsics)  # type: ignore[arg-type]
        if m is None:
            where = f"{path} or {extrinsics}" if extrinsics else str(path)
            raise CalibrationError(f"{where}: missing {' / '.join(names)}")
        found[key] = m
    size = _size(fs, path)
    source = f"{path},{extrinsics}" if extrinsics else str(path)
    calibration = Calibration(size=size, source=source, **found)
    for name in ("K1", "K2"):
        k = found[name]
        if not (k[0, 0] > 0 and k[1, 1] > 0 and abs(k[2, 2] - 1) < 1e-9):
            raise CalibrationError(f"{path}: {name} is not a camera matrix (need fx, fy > 0 and K[2,2] = 1)")
    if not calibration.baseline_m > 0:
        raise CalibrationError(f"{path}: T is zero; expected the right camera's offset in metres")
    if abs(np.linalg.det(found["R"]) - 1) > 1e-3:
        raise CalibrationError(f"{path}: R is not a rotation matrix (det = {np.linalg.det(found['R']):.4f})")
    return calibration


def _size(fs: cv2.FileStorage, path: Path) -> tuple[int, int] | None:
    w, h = fs.getNode("image_width"), fs.getNode("image_height")
    if not w.empty() and not h.empty():
        return (int(w.real()), int(h.real()))
    node = fs.getNode("image_size")
    if not node.empty():
        m = node.mat()
        values = m.reshape(-1) if m is not None else [node.at(i).real() for i in range(node.size())]
        if len(values) == 2:
            return (int(values[0]), int(values[1]))
        raise CalibrationError(f"{path}: image_size expected [width, height], got {list(values)}")
    return None


def _read_kitti(path: Path) -> RectifiedCalibration:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: cannot read ({e})") from None
    values: dict[str, np.ndarray] = {}
    for line in lines:
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            continue  # KITTI raw files carry a calib_time line with a date
    for left, right, size_key in (("P2", "P3", None), ("P_rect_02", "P_rect_03", "S_rect_02")):
        if left in values and right in values:
            break
    else:
        raise CalibrationError(f"{path}: not a KITTI calibration (expected P2/P3 or P_rect_02/P_rect_03)")
    p_left, p_right = values[left], values[right]
    if p_left.size != 12 or p_right.size != 12:
        raise CalibrationError(f"{path}: {left}/{right} expected 12 values each, got {p_left.size}, {p_right.size}")
    p_left, p_right = p_left.reshape(3, 4), p_right.reshape(3, 4)
    f = p_left[0, 0]
    if not f > 0:
        raise CalibrationError(f"{path}: {left} has a non-positive focal length {f}")
    baseline = (p_left[0, 3] - p_right[0, 3]) / f
    size = None
    if size_key and size_key in values and values[size_key].size == 2:
        size = (int(values[size_key][0]), int(values[size_key][1]))
    return RectifiedCalibration(
        focal_px=float(f),
        cx_px=float(p_left[0, 2]),
        cy_px=float(p_left[1, 2]),
        baseline_m=float(baseline),
        size=size,
        source=str(path),
        disparity_offset_px=float(p_right[0, 2] - p_left[0, 2]) + KITTI_DISPARITY_OFFSET_PX,
    )


def write_calibration(calibration: Calibration, path: Path) -> None:
    """Write `calibration` as OpenCV FileStorage YAML that `load_calibration` reads back."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot write calibration")
    try:
        if calibration.size is not None:
            fs.write("image_width", int(calibration.size[0]))
            fs.write("image_height", int(calibration.size[1]))
        for name in ("K1", "D1", "K2", "D2", "R"):
            fs.write(name, getattr(calibration, name))
        fs.write("T", calibration.T.reshape(3, 1))
    finally:
        fs.release()
