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
        meta = train_yolo(ds, out, YoloTrainOptions(epochs=1, batch=2, imgsz=128, workers=0),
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
    img = cv2.imread(str(next((ds / "images" / "train").glob("*.jpg"))))
    d = det.run(img)
    assert len(d) > 0 and np.all((d.xyxy >= 0) & (d.xyxy <= [640, 480, 640, 480]))
