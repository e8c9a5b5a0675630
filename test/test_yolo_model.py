"""The shipped YOLO model (grape_yield_ros/models/yolo_berries.onnx) through the runtime: its
metadata, berries found on sample frames it never saw in training, `process --detector yolo`,
`detect`, and a runtime that never imports torch or ultralytics."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from grape_yield_ros.bag.reader import FrameReader
from grape_yield_ros.cli import main
from grape_yield_ros.core.params import YoloParams
from grape_yield_ros.core.yolo import SHIPPED_INT8_MODEL, SHIPPED_MODEL, YoloDetector
from grape_yield_ros.evaluate import evaluate, match_frame
from grape_yield_ros.evaluate_boxes import iou_matrix

BAGS = Path(__file__).resolve().parent.parent / "bags"


@pytest.fixture(scope="module")
def detector():
    return YoloDetector(YoloParams())


def test_shipped_model_and_its_metadata(detector):
    assert SHIPPED_MODEL.stat().st_size <= 15e6
    assert detector.names == ("berry", "bunch")
    meta = detector.metadata
    assert len(meta["grape_yield.dataset_hash"]) == 64
    metrics = json.loads(meta["grape_yield.metrics"])
    assert metrics["metrics/mAP50(B)"] > 0.5            # validation on its own (pseudo-labelled) split
    training = json.loads(meta["grape_yield.training"])
    # from the architecture yaml, or fine-tuned from a checkpoint this project made: never downloaded weights
    assert training["options"]["model"].endswith(("yolo11n.yaml", "yolo_berries.pt")) and training["epochs_done"] >= 1
    assert 10 < detector.berry_px < 60


def test_the_int8_copy_runs_on_the_cpu_and_finds_the_float_models_berries(detector):
    flt = YoloDetector(YoloParams(precision="float"))
    assert detector.path == SHIPPED_INT8_MODEL and flt.path == SHIPPED_MODEL
    assert YoloDetector(YoloParams(provider="cpu", precision="auto")).path == SHIPPED_INT8_MODEL
    assert detector._shipped("CUDAExecutionProvider") == SHIPPED_MODEL        # a GPU keeps the float one
    own = YoloDetector(YoloParams(model_path=str(SHIPPED_MODEL), precision="int8"))
    assert own.path == SHIPPED_MODEL                                        # a model of one's own: as it is
    assert SHIPPED_INT8_MODEL.stat().st_size < SHIPPED_MODEL.stat().st_size / 2
    q = json.loads(detector.metadata["grape_yield.quantization"])
    assert q["calibration_images"] >= 16 and "first 2 modules" in q["float_nodes"]
    for k in ("grape_yield.names", "grape_yield.berry_px", "grape_yield.dataset_hash", "grape_yield.training"):
        assert detector.metadata[k] == flt.metadata[k]
    matched = total = 0
    for frame in FrameReader(BAGS / "note10_lab.mcap"):
        img = frame.color_image(4)
        a, b = (d.detect_pyramid(img).of_class("berry") for d in (detector, flt))
        assert abs(len(a) - len(b)) <= max(2, 0.1 * len(b))
        iou = iou_matrix(b.xyxy, a.xyxy)
        matched += int(np.sum(iou.max(axis=1) >= 0.7)) if len(a) else 0
        total += len(b)
    assert total > 50 and matched >= 0.9 * total


def test_berries_on_the_sample_lab_frames(detector):
    """bags/note10_lab.mcap (seed 3) is no training bag: every berry box must be on a berry."""
    truth = json.loads((BAGS / "note10_lab.truth.json").read_text())
    tp = fp = counted = 0
    for i, frame in enumerate(FrameReader(BAGS / "note10_lab.mcap")):
        img = frame.color_image(4)
        det = detector.detect_pyramid(img).of_class("berry")
        uv = det.centres * (frame.calibration.color.width / img.shape[1])
        m, c, n = match_frame(uv, truth["frames"][i])
        tp += sum(1 for j in m.values() if c[j])
        fp += n - len(m)
        counted += int(c.sum())
    assert tp / (tp + fp) >= 0.9 and tp / counted >= 0.6


def test_process_detector_yolo_on_the_field_sample(tmp_path):
    out = tmp_path / "out"
    assert main(["process", str(BAGS / "note10_field.mcap"), "-o", str(out), "--detector", "yolo"]) == 0
    rows = list(csv.DictReader(open(out / "berries.csv")))
    assert rows and {r["source"] for r in rows} == {"yolo"}
    assert all(0.1 < float(r["z_m"]) < 1.5 for r in rows)     # placed on the depth, not at 0 or NaN
    r = evaluate(out, BAGS / "note10_field.truth.json")
    assert r["precision"] >= 0.85 and r["recall"] >= 0.5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["yolo_model"].endswith("yolo_berries_int8.onnx")     # the CPU's default copy


def test_detect_command_tiles_a_12mp_photo_and_draws_overlays(tmp_path):
    frame = next(iter(FrameReader(BAGS / "note10_field.mcap")))
    photo = tmp_path / "photos" / "vine.jpg"
    photo.parent.mkdir()
    cv2.imwrite(str(photo), frame.color_image(1))
    (tmp_path / "photos" / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    out = tmp_path / "det"
    rc = main(["detect", str(tmp_path / "photos"), "-o", str(out), "--overlays"])
    assert rc == 1                                      # one unreadable image: reported, the rest written
    rows = list(csv.DictReader(open(out / "detections.csv")))
    assert {r["image"] for r in rows} == {str(photo)}
    berries = [r for r in rows if r["class"] == "berry"]
    assert len(berries) >= 20 and {r["class"] for r in rows} <= {"berry", "bunch"}
    w = np.array([float(r["w"]) for r in berries])
    assert np.median(w) > 60                            # native 4032 px: berries ~100-300 px wide
    assert (out / "overlays" / "vine.png").is_file()


def test_runtime_never_imports_torch_or_ultralytics():
    code = ("import sys, numpy as np\n"
            "from grape_yield_ros.core.yolo import YoloDetector\n"
            "from grape_yield_ros.core.pipeline import Pipeline\n"
            "p = Pipeline(detector='yolo')\n"
            "p.yolo.run(np.zeros((480, 640, 3), np.uint8))\n"
            "bad = [m for m in ('torch', 'ultralytics', 'torchvision') if m in sys.modules]\n"
            "print('BAD', bad) if bad else print('OK')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip().endswith("OK"), r.stdout + r.stderr


@pytest.mark.parametrize("detector", ["fused", "yolo"])
def test_a_colour_image_that_does_not_decode_does_not_stop_the_frame(detector):
    from grape_yield_ros.core.pipeline import Pipeline

    frame = next(iter(FrameReader(BAGS / "note10_field.mcap")))
    bad = frame.replace(color=None, color_compressed=b"\xff\xd8\xff\xe0" + b"\x00" * 64, color_format="jpeg")
    p = Pipeline(detector=detector)
    good = p.process(frame)
    res = p.process(bad)
    assert res.warnings and "not decoded" in res.warnings[0] and res.cloud is None
    assert not good.warnings and good.cloud is not None
    if detector == "fused":        # the depth berries, as --detector peaks gives them
        assert len(res.berries) > 10 and set(res.berries.source) == {"peak"}
    else:
        assert len(res.berries) == 0
