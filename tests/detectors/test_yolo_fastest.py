"""Yolo-Fastest body: the shipped ONNX model against a numpy forward pass of the darknet cfg and
weights layer by layer, the converter reproducing it, the decoder, the input size chosen from the
smallest person, and people found on the bundled sample."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import detectors
from detectors import yolo_fastest
from detectors.yolo_fastest import Head, YoloFastestDetector, decode
from pipeline.core.errors import DetectorError
from pipeline.tools.evaluate import iou, sample_frames
from tests.helpers import SHARED_DATA
from tests.helpers.sample_eval import SAMPLE

DARKNET = SHARED_DATA.parent / "models" / "yolo_fastest_body"
OAKD = SHARED_DATA / "stereodemo_oakd" / "stereodemo" / "datasets" / "oak-d"
PACKAGE = Path(yolo_fastest.__file__).resolve().parent
# the converted graph against the float64 reference, per layer: max |onnx − ref| within this
# fraction of the layer's largest |ref| (float32 accumulation; measured: at most 5e-6)
LAYER_TOLERANCE = 1e-4

needs_darknet = pytest.mark.skipif(not DARKNET.is_dir(), reason="../shared/models/yolo_fastest_body not present")


def test_model_ships_inside_the_package_with_its_licence_and_source() -> None:
    import onnxruntime as ort

    session = ort.InferenceSession(str(yolo_fastest.MODEL_PATH), providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map[yolo_fastest.METADATA_KEY])
    assert meta["source"]["cfg_sha256"].startswith("045b8e27") and meta["source"]["weights_sha256"].startswith(
        "5bbb6d87"
    )
    assert [(h["output"], h["stride"], len(h["anchors_px"])) for h in meta["heads"]] == [
        ("yolo_s32", 32, 3),
        ("yolo_s16", 16, 3),
    ]
    assert meta["heads"][1]["anchors_px"][0] == [7.0, 17.0] and meta["cfg_input_wh"] == [320, 320]
    (inp,) = session.get_inputs()
    assert inp.name == "images" and inp.shape[2:] == ["H", "W"]  # any multiple of 32
    notice = (PACKAGE / "NOTICE").read_text()
    assert "yolo_fastest_body.onnx" in notice and "Darknet is public domain" in notice


def _with_every_layer(model_path: Path) -> tuple[object, list[str]]:
    """A session whose outputs are every darknet layer's tensor (`layer_<i>`)."""
    onnx = pytest.importorskip("onnx")
    import onnxruntime as ort

    model = onnx.load(str(model_path))
    names = sorted({o for n in model.graph.node for o in n.output if o.startswith("layer_") and "_" not in o[6:]})
    names.sort(key=lambda n: int(n.split("_")[1]))
    for name in names:
        model.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]), names


@needs_darknet
@pytest.mark.parametrize("size", [(320, 256), (640, 192)])
def test_converted_graph_matches_a_numpy_darknet_forward_pass_layer_by_layer(size: tuple[int, int]) -> None:
    from tests.helpers.darknet_reference import forward

    capture = cv2.VideoCapture(str(SAMPLE / "left.mp4"))
    ok, image = capture.read()
    capture.release()
    assert ok
    x = cv2.resize(image, size, interpolation=cv2.INTER_AREA)[:, :, ::-1].transpose(2, 0, 1) / 255.0
    reference = forward(DARKNET / "yolo-fastest-1.1_body.cfg", DARKNET / "yolo-fastest-1.1_body.weights", x)
    session, names = _with_every_layer(yolo_fastest.MODEL_PATH)
    assert len(names) == len(reference) == 131
    outputs = session.run(names, {"images": x[None].astype(np.float32)})  # type: ignore[attr-defined]
    for name, mine, ref in zip(names, outputs, reference):
        assert mine[0].shape == ref.shape, name
        scale = float(np.abs(ref).max())
        assert float(np.abs(mine[0] - ref).max()) <= LAYER_TOLERANCE * max(scale, 1e-3), name
    # the heads are the graph's outputs: layers 120 (stride 32) and 129 (stride 16)
    heads = session.run(["yolo_s32", "yolo_s16"], {"images": x[None].astype(np.float32)})  # type: ignore[attr-defined]
    assert heads[0].shape == (1, 18, size[1] // 32, size[0] // 32)
    assert np.array_equal(heads[0][0], outputs[120][0]) and np.array_equal(heads[1][0], outputs[129][0])


@needs_darknet
def test_converter_reproduces_the_shipped_model(tmp_path: Path) -> None:
    pytest.importorskip("onnx")
    from detectors import convert_darknet

    path = convert_darknet.convert(DARKNET, tmp_path)
    assert path.read_bytes() == yolo_fastest.MODEL_PATH.read_bytes()


def test_converter_refuses_what_it_does_not_know(tmp_path: Path) -> None:
    from detectors import convert_darknet

    cfg = "[net]\nwidth=64\nheight=64\nchannels=3\n[convolutional]\nfilters=4\nsize=3\npad=1\nactivation=mish\n"
    sections = convert_darknet.parse_cfg(cfg)
    with pytest.raises(ValueError, match="activation 'mish'"):
        convert_darknet.layer_channels(sections, np.zeros(4 + 4 * 27, np.float32))
    sections = convert_darknet.parse_cfg(cfg.replace("mish", "leaky") + "[local]\nsize=3\n")
    with pytest.raises(ValueError, match=r"layer 1 .*\[local\] is not supported"):
        convert_darknet.layer_channels(sections, np.zeros(4 + 4 * 27, np.float32))
    with pytest.raises(ValueError, match="parameters the cfg does not use"):
        convert_darknet.layer_channels(convert_darknet.parse_cfg(cfg.replace("mish", "leaky")), np.zeros(200))
    with pytest.raises(ValueError, match="start with"):
        convert_darknet.parse_cfg("[convolutional]\nfilters=4\n")


def test_decoder_places_boxes_as_darknets_yolo_layer() -> None:
    """One cell of a 2x3 stride-32 grid (input 96x64 stretched over a 192x64 frame) set by hand."""
    head = Head("y", np.array([[10.0, 20.0], [30.0, 60.0]], np.float32))
    out = np.full((1, 2 * 6, 2, 3), -20.0, np.float32)  # every score σ(-20) ≈ 0
    # anchor 1, row 1, column 2: tx = ty = 0 (σ = 0.5), tw = ln 2, th = 0, objectness and class 0.9
    logit = math.log(0.9 / 0.1)
    out[0, 6:12, 1, 2] = [0.0, 0.0, math.log(2.0), 0.0, logit, logit]
    boxes, scores = decode([head], [out], (96, 64), (192, 64))
    assert boxes.shape == (12, 4) and scores.shape == (12,)
    best = int(np.argmax(scores))
    assert scores[best] == pytest.approx(0.81, abs=1e-6) and np.sort(scores)[-2] < 1e-8
    # centre (2.5, 1.5) cells x 32 = (80, 48) input px; 60 x 60 input px; x doubled into the frame
    assert boxes[best] == pytest.approx([(80 - 30) * 2, 48 - 30, (80 + 30) * 2, 48 + 30], abs=1e-4)


def test_decoding_only_the_cells_above_a_score_gives_the_same_boxes_in_the_same_order() -> None:
    rng = np.random.default_rng(2)
    heads = [
        Head("a", np.array([[10.0, 20.0], [30.0, 60.0], [5.0, 9.0]], np.float32), 1.05),
        Head("b", np.array([[40.0, 90.0]], np.float32)),
    ]
    outputs = [rng.normal(0, 3, (1, 3 * 6, 4, 5)).astype(np.float32), rng.normal(0, 3, (1, 6, 2, 3)).astype(np.float32)]
    boxes, scores = decode(heads, outputs, (160, 128), (320, 200))
    assert boxes.shape == (3 * 20 + 6, 4)
    keep = scores >= 0.3
    assert 0 < keep.sum() < len(scores)
    some_boxes, some_scores = decode(heads, outputs, (160, 128), (320, 200), min_score=0.3)
    assert np.array_equal(some_boxes, boxes[keep]) and np.array_equal(some_scores, scores[keep])


def test_input_is_native_unless_the_smallest_person_needs_more() -> None:
    native = YoloFastestDetector()
    assert native.input_size_for(768, 576) == (384, 288)  # the cfg's 320x320 area, the frame's aspect
    assert native.input_size_for(1280, 720) == (416, 256)
    # the sample at 20 m (61 px people) and 720p at 20 m (102 px): native is enough
    assert YoloFastestDetector(min_height_px=61.2).input_size_for(768, 576) == (384, 288)
    assert YoloFastestDetector(min_height_px=102).input_size_for(1280, 720) == (416, 256)
    # KITTI at 50 m: 25 px people need the frame at 1.19x
    assert YoloFastestDetector(min_height_px=25.3).input_size_for(1242, 375) == (1472, 448)
    assert YoloFastestDetector(min_height_px=1, max_scale=1.5).input_size_for(640, 480) == (960, 704)
    assert YoloFastestDetector(input_size="320x320").input_size_for(1280, 720) == (320, 320)


def test_options_are_checked() -> None:
    for bad, message in (
        ({"input_size": "300x300"}, "multiples of 32"),
        ({"nms_iou": 0}, "nms_iou"),
        ({"threads": 0}, "threads"),
        ({"min_person_input_px": -1}, "min_person_input_px"),
        ({"colour": "bgr"}, "unknown options colour"),
        ({"model": "/nowhere.onnx"}, "no such model file"),
    ):
        with pytest.raises(DetectorError, match=message):
            detectors.create("yolo-fastest", **bad)
    with pytest.raises(DetectorError, match="expected an HxWx3 uint8"):
        detectors.create("yolo-fastest")(np.zeros((10, 10), np.uint8))
    assert detectors.searches_by_height("yolo-fastest")


def test_finds_the_people_on_the_sample() -> None:
    detector = detectors.create("yolo-fastest", min_height_px=61.2)
    found = required = 0
    for frame in sample_frames(SAMPLE, max_frames=5):
        dets = detector(frame.image)
        assert all(0.4 <= d.score <= 1 and d.label == "person" for d in dets)
        for t in frame.truth:
            if not t.ignore:
                required += 1
                found += any(iou(d.xyxy_px, t.xyxy_px) >= 0.5 for d in dets)
    assert required >= 20 and found / required >= 0.95


@pytest.mark.skipif(not OAKD.is_dir(), reason="../shared/data/stereodemo_oakd not present")
def test_finds_the_person_filling_an_oakd_frame_cut_by_its_bottom_edge() -> None:
    image = cv2.imread(str(OAKD / "selfie_left.png"), cv2.IMREAD_COLOR)
    (det,) = detectors.create("yolo-fastest", min_height_px=39.5)(image)
    x1, y1, x2, y2 = det.xyxy_px
    assert det.score > 0.9 and y2 == 480 and y2 - y1 > 300 and 150 < x1 < x2 < 640
