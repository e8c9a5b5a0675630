"""``yolo_ms``: the YOLO detector on one 640x480 colour image, pre- and post-processing included
(letterbox, onnxruntime, decode, NMS), as the runtime runs it by default on the CPU (the shipped
model's int8 copy), beside ultralytics' torch ``predict`` of the same weights (the shipped model's
checkpoint, ``models/yolo_berries.pt``, from which the int8 copy is quantised) on the same image,
same thresholds. ``yolo_float_ms``: the same with the float model (``yolo.precision`` float).

The image is the first colour frame of ``bags/note10_field.mcap`` reduced to 640x480 (what a
Note 10+ frame is at the paper's working resolution).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from . import cores, figure, machine, time_calls

NAMES = ("yolo_ms", "yolo_float_ms")
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"


def _image():
    import cv2

    from ..bag.reader import FrameReader

    for f in FrameReader(SAMPLE):
        if f.color is not None or f.color_compressed is not None:
            return cv2.resize(f.color_image(4), (640, 480), interpolation=cv2.INTER_AREA)
    raise RuntimeError(f"{SAMPLE} has no colour frame")


def figures(quick: bool) -> list[dict]:
    import importlib.util

    from ..core.params import YoloParams
    from ..core.yolo import SHIPPED_MODEL, YoloDetector

    if not SAMPLE.is_file() or not SHIPPED_MODEL.is_file():
        return []
    img = _image()
    det = YoloDetector(YoloParams(threads=cores()))
    flt = YoloDetector(YoloParams(threads=cores(), precision="float"))
    project = lambda: det.run(img)  # noqa: E731
    project_float = lambda: flt.run(img)  # noqa: E731
    reps = 10 if quick else 40
    note = (f"640x480 frame of {SAMPLE.name}, model input {det.imgsz} px wide "
            f"({'rectangular' if det.dynamic else 'square'}), onnxruntime CPU, {cores()} threads")
    notes = (note + f", {det.path.name}", note + f", {flt.path.name}")
    anchor_name = "ultralytics torch predict, same weights"
    pt = SHIPPED_MODEL.with_suffix(".pt")
    missing = ("ultralytics" if importlib.util.find_spec("ultralytics") is None
               or importlib.util.find_spec("torch") is None else None) or (None if pt.is_file() else pt.name)
    if missing:
        times = time_calls([project, project_float], repeats=reps)
        return [figure(name, ms, "ms", anchor_name, missing=missing, machine=machine(), note=n)
                for name, ms, n in zip(NAMES, times, notes)]
    from ..train.yolo import offline_ultralytics

    with tempfile.TemporaryDirectory() as tmp, offline_ultralytics(Path(tmp)):
        import torch
        from ultralytics import YOLO

        torch.set_num_threads(cores())
        model = YOLO(str(pt))
        p = det.params
        anchor = lambda: model.predict(img, imgsz=det.imgsz, conf=p.conf_threshold, iou=p.iou_threshold,  # noqa: E731
                                       max_det=p.max_detections, device="cpu", verbose=False)
        ms, fms, ams = time_calls([project, project_float, anchor], repeats=reps)
        n_theirs = int((anchor()[0].boxes.cls == 0).sum())
        found = [len(f().of_class("berry")) for f in (project, project_float)]
    return [figure(name, t, "ms", anchor_name, ams, machine=machine(),
                   note=n + f"; berries found: ours {k}, ultralytics {n_theirs}")
            for name, t, n, k in zip(NAMES, (ms, fms), notes, found)]
