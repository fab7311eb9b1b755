"""Yolo-Fastest 1.1 "body", a 1.1 MB person-only CNN, through onnxruntime: BGR uint8 image → person boxes.

    create("yolo-fastest", min_height_px=61)(image) -> list[Detection]

The model (`detectors/models/yolo_fastest_body.onnx`, converted from the darknet release by
`detectors/convert_darknet.py`; licence in `detectors/NOTICE`) takes any input whose sides are
multiples of 32. The whole frame is resized (RGB, 0..1; halvings and a linear last step to shrink,
cubic to enlarge) into an input of the frame's own aspect (within the rounding to 32) at the scale the
smallest person of interest needs:

- the native scale, an input of the cfg's 320x320 area, when people of `min_height_px` are at
  least `min_person_input_px` tall at that scale (the bundled sample at 20 m: 384x288);
- a larger input otherwise, up to the frame's own size times `max_scale` (KITTI's 1242x375 at
  50 m, 25 px people: 1472x448). The network is convolutional, so this is the same computation as
  overlapping tiles at the native scale, without the seams.

Each [yolo] head (strides 16 and 32, three anchors each) is decoded as darknet does: centre =
(cell + σ(tx)) · stride, size = anchor · exp(tw), score = σ(objectness) · σ(person); boxes above
`score_threshold` are clipped to the frame and go through greedy NMS at `nms_iou`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from detectors import register
from detectors.cadence import SharedOptions, split_options, wrap
from pipeline.core.errors import DetectorError
from pipeline.core.images import shrink
from pipeline.core.types import Detection

MODEL_PATH = Path(__file__).resolve().parent / "models" / "yolo_fastest_body.onnx"
METADATA_KEY = "stereo-distance.darknet"
# tuned on the bundled sample (0.35-0.5 keep it within 0.2 false people a frame at 99 % recall) and
# checked on the KITTI frames, whose small people score lower (docs/accuracy.md)
DEFAULT_SCORE_THRESHOLD = 0.4
DEFAULT_NMS_IOU = 0.45
# the shortest person to find, in input pixels: the sample's 50-60 px people are found at the native
# scale (25-30 px); larger inputs found no more of them and raised the median distance error from
# 0.114 % to 0.125-0.139 %. KITTI's small people swing with the scale either way (docs/accuracy.md)
MIN_PERSON_INPUT_PX = 30.0
MAX_SCALE = 2.0
SCORE_FLOOR = 0.005


@dataclass(frozen=True, slots=True, eq=False)
class Head:
    """One [yolo] output: its name, anchors [k, 2] (w, h in input pixels), darknet's scale_x_y, classes."""

    output: str
    anchors_px: np.ndarray
    scale_x_y: float = 1.0
    classes: int = 1


def decode(
    heads: list[Head],
    outputs: list[np.ndarray],
    input_wh: tuple[int, int],
    frame_wh: tuple[int, int],
    min_score: float = -math.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Raw head outputs [1, k·(5+C), gh, gw] → ([n, 4] x1, y1, x2, y2 in frame pixels, [n] person
    scores), as darknet's yolo layer: centre (cell + σ(t)·s − (s−1)/2) · stride, size anchor · exp(t),
    score σ(objectness) · σ(class 0); the input stretched over the frame. Only the cells scoring
    `min_score` or more are decoded (in the same order): a few of the thousands a frame has."""
    w, h = input_wh
    sx, sy = frame_wh[0] / w, frame_wh[1] / h
    all_boxes, all_scores = [], []
    for head, out in zip(heads, outputs):
        _, _, gh, gw = out.shape
        sxy = head.scale_x_y
        t = out.reshape(len(head.anchors_px), 5 + head.classes, gh, gw)
        scores = _sigmoid(t[:, 4]) * _sigmoid(t[:, 5])  # objectness · person, [k, gh, gw]
        anchor, row, col = np.nonzero(scores >= min_score)
        cells = t[anchor, :, row, col]  # [n, 5 + C]
        cx = (col.astype(np.float32) + _sigmoid(cells[:, 0]) * sxy - (sxy - 1) / 2) * (w / gw)
        cy = (row.astype(np.float32) + _sigmoid(cells[:, 1]) * sxy - (sxy - 1) / 2) * (h / gh)
        bw = np.exp(np.minimum(cells[:, 2], 10.0)) * head.anchors_px[anchor, 0]
        bh = np.exp(np.minimum(cells[:, 3], 10.0)) * head.anchors_px[anchor, 1]
        boxes = np.stack([(cx - bw / 2) * sx, (cy - bh / 2) * sy, (cx + bw / 2) * sx, (cy + bh / 2) * sy], -1)
        all_boxes.append(boxes.reshape(-1, 4))
        all_scores.append(scores[anchor, row, col])
    return np.concatenate(all_boxes), np.concatenate(all_scores)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _positive(name: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise DetectorError(f"yolo-fastest: {name}: expected a number > 0, got {value!r}") from None
    if not number > 0 or not math.isfinite(number):
        raise DetectorError(f"yolo-fastest: {name}: expected a number > 0, got {value!r}")
    return number


def _size(value: Any, multiple: int) -> tuple[int, int] | None:
    """`input_size` as (w, h), "WxH" or a 2-sequence, both multiples of the network's stride."""
    if value is None:
        return None
    try:
        parts = [int(v) for v in value.lower().split("x")] if isinstance(value, str) else [int(v) for v in value]
    except (TypeError, ValueError, AttributeError):
        parts = []
    if len(parts) != 2 or min(parts) <= 0 or parts[0] % multiple or parts[1] % multiple:
        raise DetectorError(f"yolo-fastest: input_size: expected WxH, both multiples of {multiple}, got {value!r}")
    return parts[0], parts[1]


class YoloFastestDetector:
    """Person boxes from Yolo-Fastest body (see the module doc). One detector per thread.

    `min_height_px` (None: the native scale) sets the input scale; `input_size` "WxH" fixes the input
    instead. `threads` is onnxruntime's intra-op thread count (1: the pipeline already runs the
    detector beside its other work)."""

    def __init__(
        self,
        min_height_px: float | None = None,
        score_threshold: float = DEFAULT_SCORE_THRESHOLD,
        nms_iou: float = DEFAULT_NMS_IOU,
        input_size: Any = None,
        min_person_input_px: float = MIN_PERSON_INPUT_PX,
        max_scale: float = MAX_SCALE,
        threads: int = 1,
        model: str | Path | None = None,
    ) -> None:
        try:
            import onnxruntime as ort
        except ImportError:  # pragma: no cover - a declared dependency
            raise DetectorError("detector 'yolo-fastest' needs onnxruntime: pip install onnxruntime") from None
        path = Path(model) if model is not None else MODEL_PATH
        if not path.is_file():
            raise DetectorError(f"{path}: no such model file (yolo-fastest)")
        if isinstance(threads, bool) or not float(threads).is_integer() or int(threads) < 1:
            raise DetectorError(f"yolo-fastest: threads: expected a whole number >= 1, got {threads!r}")
        if not 0 < float(nms_iou) <= 1:
            raise DetectorError(f"yolo-fastest: nms_iou: expected 0 < nms_iou <= 1, got {nms_iou}")
        self.min_height_px = None if min_height_px is None else _positive("min_height_px", min_height_px)
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.min_person_input_px = _positive("min_person_input_px", min_person_input_px)
        self.max_scale = _positive("max_scale", max_scale)
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no CPU burnt waiting
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            meta = json.loads(self.session.get_modelmeta().custom_metadata_map[METADATA_KEY])
        except (KeyError, ValueError) as e:
            raise DetectorError(f"{path}: not a converted darknet model (no {METADATA_KEY} metadata: {e})") from None
        except Exception as e:  # onnxruntime's own exception types for unreadable files
            raise DetectorError(f"{path}: cannot load as an ONNX model ({str(e).splitlines()[0]})") from None
        self.path = path
        self.multiple = int(meta["input_multiple"])
        self.native_area = float(np.prod(meta["cfg_input_wh"]))
        self.heads = [
            Head(h["output"], np.asarray(h["anchors_px"], np.float32), float(h["scale_x_y"]), int(h["classes"]))
            for h in meta["heads"]
        ]
        self.input_name = self.session.get_inputs()[0].name
        self.fixed_input = _size(input_size, self.multiple)
        self._sizes: dict[tuple[int, int], tuple[int, int]] = {}

    def input_size_for(self, width: int, height: int) -> tuple[int, int]:
        """The network input (w, h) for a frame of this size (see the module doc)."""
        if self.fixed_input is not None:
            return self.fixed_input
        key = (width, height)
        if key not in self._sizes:
            scale = math.sqrt(self.native_area / (width * height))
            if self.min_height_px is not None:
                scale = max(scale, self.min_person_input_px / self.min_height_px)
            scale = min(scale, self.max_scale)
            m = self.multiple
            self._sizes[key] = (max(m, round(width * scale / m) * m), max(m, round(height * scale / m) * m))
        return self._sizes[key]

    def raw(self, image: np.ndarray, min_score: float = -math.inf) -> tuple[np.ndarray, np.ndarray]:
        """The decoded boxes scoring `min_score` or more, before the threshold and NMS: ([n, 4] x1,
        y1, x2, y2 frame pixels, [n] scores)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DetectorError(f"yolo-fastest: expected an HxWx3 uint8 BGR image, got {image.shape} {image.dtype}")
        h0, w0 = image.shape[:2]
        w, h = self.input_size_for(w0, h0)
        if (w, h) == (w0, h0):
            resized = image
        elif w * h < w0 * h0:  # averaged down (little aliasing)
            resized = shrink(image, (w, h))
        else:  # cubic to enlarge: sharper small people than linear
            resized = cv2.resize(image, (w, h), interpolation=cv2.INTER_CUBIC)
        tensor = cv2.dnn.blobFromImage(resized, 1.0 / 255.0, swapRB=True)
        names = [head.output for head in self.heads]
        outputs = self.session.run(names, {self.input_name: tensor})
        return decode(self.heads, outputs, (w, h), (w0, h0), min_score)

    def __call__(self, image: np.ndarray, *, frame_index: int = -1) -> list[Detection]:
        # a floor under the threshold: an evaluation asking for every box (-inf) gets those that
        # can matter, not the thousands of empty cells a large input has
        boxes, scores = self.raw(image, max(self.score_threshold, SCORE_FLOOR))
        return nms(boxes, scores, self.nms_iou, image.shape[1], image.shape[0])


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float, width: int, height: int) -> list[Detection]:
    """Boxes clipped to the frame, empty ones dropped, then greedy NMS (best first)."""
    if not len(boxes):
        return []
    boxes = boxes.astype(np.float32, copy=True)
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, height)
    wh = boxes[:, 2:] - boxes[:, :2]
    ok = (wh[:, 0] > 0) & (wh[:, 1] > 0)
    boxes, scores, wh = boxes[ok], scores[ok], wh[ok]
    if not len(boxes):
        return []
    rects = np.concatenate([boxes[:, :2], wh], axis=1).astype(np.float64).tolist()
    order = np.asarray(cv2.dnn.NMSBoxes(rects, scores.astype(np.float64).tolist(), 0.0, iou), np.int64)
    return [
        Detection((float(b[0]), float(b[1]), float(b[2]), float(b[3])), float(scores[i]))
        for i in order.reshape(-1)
        for b in (boxes[i],)
    ]


_OWN = ("nms_iou", "input_size", "min_person_input_px", "max_scale", "threads", "model")


@register("yolo-fastest", by_height=True, every=1)
def create_yolo_fastest(**options: Any) -> Any:
    shared, rest = split_options(options)
    unknown = set(rest) - set(_OWN)
    if unknown:
        raise DetectorError(
            f"yolo-fastest: unknown options {', '.join(sorted(unknown))}; expected "
            f"{', '.join(SharedOptions.names())}, {', '.join(_OWN)}"
        )
    score = DEFAULT_SCORE_THRESHOLD if shared.score_threshold is None else shared.score_threshold
    detector = YoloFastestDetector(shared.min_height_px, score, **rest)
    return wrap(detector, shared, native=("score_threshold", "min_height_px"))
