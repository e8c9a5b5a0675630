"""train-yolo (the training extra): one short epoch on a tiny generated dataset, offline, exported to
an ONNX model that the runtime detector loads and runs. Skipped where the extra is not installed
(`make test-train` installs it and runs these)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

# found, not imported: ultralytics fixes its settings directory at import (train_yolo gives it its own)
if importlib.util.find_spec("ultralytics") is None or importlib.util.find_spec("onnx") is None:
    pytest.skip("the training extra (ultralytics, onnx) is not installed", allow_module_level=True)

from grape_yield_ros.cli import main  # noqa: E402
from grape_yield_ros.train.yolo import NetworkGuard, NetworkRefused, YoloTrainOptions, train_yolo  # noqa: E402

BAGS = Path(__file__).resolve().parent.parent / "bags"


def test_network_guard_refuses_non_loopback_and_lets_loopback_through():
    with NetworkGuard() as g:
        with pytest.raises(NetworkRefused):
            socket.getaddrinfo("github.com", 443)
        s = socket.socket()
        try:
            with pytest.raises(NetworkRefused):
                s.connect(("192.0.2.1", 9))      # TEST-NET-1: never routed
        finally:
            s.close()
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        c = socket.create_connection(srv.getsockname(), timeout=2)
        c.close()
        srv.close()
    assert [a[1] for a in g.attempts] == ["github.com", "192.0.2.1"]
    socket.getaddrinfo("localhost", 80)          # outside the guard: untouched


def test_train_one_epoch_offline_and_the_runtime_loads_it(tmp_path, monkeypatch):
    from grape_yield_ros.core.params import YoloParams
    from grape_yield_ros.core.yolo import YoloDetector
    from grape_yield_ros.train.dataset import DatasetOptions, make_dataset

    monkeypatch.setenv("HOME", str(tmp_path / "home"))          # nothing may be written under $HOME
    lab_a, lab_b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (lab_a, lab_b):
        shutil.copyfile(BAGS / "note10_lab.mcap", p)
    bg = tmp_path / "bg.png"
    cv2.imwrite(str(bg), np.full((240, 320, 3), (40, 120, 50), np.uint8))
    ds = tmp_path / "ds"
    make_dataset([lab_a, lab_b], [bg], ds, options=DatasetOptions(split=(0.5, 0.5, 0.0), augment_copies=0,
                                                                  min_coverage=0.0))
    out = tmp_path / "m.onnx"
    with NetworkGuard() as guard:                 # over and above the guard train_yolo sets itself
        meta = train_yolo(ds, out, YoloTrainOptions(epochs=1, batch=2, imgsz=128, workers=0, hsv_h=0.5, bgr=0.25),
                          checkpoint=tmp_path / "m.pt")
    assert guard.attempts == []
    assert out.is_file() and out.stat().st_size < 15e6
    assert not (tmp_path / "home").exists()
    assert json.loads(meta["grape_yield.names"]) == ["berry", "bunch"]
    px = json.loads(meta["grape_yield.berry_px"])
    assert 4 < px["median"] < 20                  # ~30 px berries on 640 px images, at 128 px input
    det = YoloDetector(YoloParams(model_path=str(out), conf_threshold=0.0001))
    assert det.names == ("berry", "bunch") and det.imgsz == 128 and det.dynamic
    assert det.metadata["grape_yield.dataset_hash"] == json.loads((ds / "report.json").read_text())["hash"]
    # neither file names this run's temporary directory
    assert not any("grape-yolo-" in v for v in det.metadata.values())
    import torch
    ck = torch.load(str(tmp_path / "m.pt"), map_location="cpu", weights_only=False)
    assert ck["train_args"]["data"] == str(ds / "data.yaml") and "grape-yolo-" not in str(ck["model"].args)
    assert ck["train_args"]["hsv_h"] == 0.5 and ck["train_args"]["bgr"] == 0.25    # the options reach the trainer
    img = cv2.imread(str(next((ds / "images" / "train").glob("*.jpg"))))
    d = det.run(img)
    assert len(d) > 0 and np.all((d.xyxy >= 0) & (d.xyxy <= [640, 480, 640, 480]))



def test_quantize_yolo_keeps_the_stem_and_the_decode_float_and_the_runtime_runs_it(tmp_path):
    """The int8 copy (quantize-yolo) of the shipped model, calibrated on three images: the stem
    and the decode stay float, the metadata is carried over, the runtime loads it and finds about
    the berries the float model finds."""
    import onnx

    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.core.params import YoloParams
    from grape_yield_ros.core.yolo import SHIPPED_MODEL, YoloDetector
    from grape_yield_ros.train.quantize import QuantizeError, quantize_yolo

    img = next(iter(FrameReader(BAGS / "note10_lab.mcap"))).color_image(4)
    calib = tmp_path / "calib"
    calib.mkdir()
    for i, s in enumerate((1.0, 0.8, 0.6)):
        cv2.imwrite(str(calib / f"c{i}.jpg"), cv2.resize(img, None, fx=s, fy=s))
    q = tmp_path / "q.onnx"
    assert main(["quantize-yolo", str(SHIPPED_MODEL), str(calib), "-o", str(q)]) == 0
    m = onnx.load(str(q))
    made_by = {o: n for n in m.graph.node for o in n.output}
    convs = {n.name: n for n in m.graph.node if n.op_type == "Conv"}
    # a quantised convolution reads dequantised int8 weights; a float one its float initialiser
    is_int8 = lambda n: made_by.get(n.input[1]) is not None and made_by[n.input[1]].op_type == "DequantizeLinear"  # noqa: E731
    assert not is_int8(convs["/model.0/conv/Conv"]) and not is_int8(convs["/model.1/conv/Conv"])
    assert not is_int8(convs["/model.23/dfl/conv/Conv"])
    assert is_int8(convs["/model.2/cv1/conv/Conv"]) and is_int8(convs["/model.23/cv3.0/cv3.0.2/Conv"])
    meta = {p.key: p.value for p in m.metadata_props}
    assert json.loads(meta["grape_yield.quantization"])["calibration_images"] == 3
    assert meta["grape_yield.names"] == json.dumps(["berry", "bunch"])
    a = YoloDetector(YoloParams(model_path=str(q))).run(img).of_class("berry")
    b = YoloDetector(YoloParams(model_path=str(SHIPPED_MODEL))).run(img).of_class("berry")
    assert len(b) > 5 and abs(len(a) - len(b)) <= max(2, 0.2 * len(b))
    with pytest.raises(QuantizeError, match="already quantised"):
        quantize_yolo(q, [calib], tmp_path / "qq.onnx")
    (tmp_path / "empty").mkdir()
    with pytest.raises(QuantizeError, match="no calibration image"):
        quantize_yolo(SHIPPED_MODEL, [tmp_path / "empty"], tmp_path / "qq.onnx")
    assert not (tmp_path / "qq.onnx").exists()
