"""Score a run's JSONL against the bundled sample's ground truth (boxes mapped into the rectified frame)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.calibration import load_calibration
from pipeline.rectify import Rectifier

SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "sample"


def iou(a: list[float], b: list[float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def truth_in_rectified_frame(sample: Path = SAMPLE) -> dict[int, list[dict]]:
    """frame → truth people, with `bbox_xyxy` mapped from the ideal into the rectified left frame."""
    lines = [json.loads(line) for line in (sample / "ground_truth.jsonl").read_text().splitlines()]
    header, frames = lines[0], lines[1:]
    calib = load_calibration(sample / "calib.yaml")
    rect = Rectifier(calib, calib.size)
    H = rect.P1[:, :3] @ rect.R1 @ np.linalg.inv(np.array(header["K_ideal"]))
    out = {}
    for f in frames:
        people = []
        for p in f["people"]:
            x1, y1, x2, y2 = p["bbox_xyxy"]
            corners = cv2.perspectiveTransform(np.array([[[x1, y1], [x2, y1], [x1, y2], [x2, y2]]], np.float64), H)[0]
            box = [*corners.min(axis=0), *corners.max(axis=0)]
            people.append({**p, "bbox_xyxy": [float(v) for v in box]})
        out[f["frame"]] = people
    return out


@dataclass
class Score:
    frames: int
    truth_people: int  # not ignored, at least min_height_px tall
    found: int
    false_people: int
    distance_errors: list[float]  # |d − d_true| / d_true of matched, ranged detections

    @property
    def recall(self) -> float:
        return self.found / max(1, self.truth_people)

    @property
    def false_per_frame(self) -> float:
        return self.false_people / max(1, self.frames)

    @property
    def median_error(self) -> float:
        return float(np.median(self.distance_errors)) if self.distance_errors else float("nan")


def score(jsonl: Path, min_height_px: float = 50.0, iou_threshold: float = 0.5, sample: Path = SAMPLE) -> Score:
    truth = truth_in_rectified_frame(sample)
    records = [json.loads(line) for line in Path(jsonl).read_text().splitlines()]
    total = found = false = 0
    errors = []
    for rec in records:
        people = truth.get(rec["frame"], [])
        dets = sorted(rec["people"], key=lambda p: -p["score"])
        used: set[int] = set()
        for det in dets:
            best, best_iou = None, iou_threshold
            for k, t in enumerate(people):
                overlap = iou(det["bbox_xyxy"], t["bbox_xyxy"])
                if k not in used and overlap >= best_iou:
                    best, best_iou = k, overlap
            if best is None:
                # a detection on an ignored blob (or a too-small person) is not a false person
                if not any(iou(det["bbox_xyxy"], t["bbox_xyxy"]) >= iou_threshold for t in people):
                    false += 1
                continue
            used.add(best)
            t = people[best]
            if det["distance_m"] is not None and not t["ignore"]:
                errors.append(abs(det["distance_m"] - t["distance_m"]) / t["distance_m"])
        for k, t in enumerate(people):
            if not t["ignore"] and t["height_px"] >= min_height_px:
                total += 1
                found += k in used
    return Score(len(records), total, found, false, errors)
