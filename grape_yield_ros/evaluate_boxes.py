"""Scoring ``detect`` outputs against YOLO-format box labels (a real, hand-labelled photo set such as
IAGI, ``../shared/data``): precision and recall at a score threshold, and AP50.

Each image's labels are found the YOLO way: ``.../images/NAME.jpg`` -> ``.../labels/NAME.txt``,
lines ``class cx cy w h`` normalised to the image. Only ``berry`` detections are scored, against
every labelled box (the real sets label berries only). A detection is a true positive when its
IoU with a not yet matched label box is at least ``iou`` (0.5), best score first (the
VOC / COCO rule); AP50 is the area under the all-point interpolated precision-recall curve.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .errors import GrapeYieldError


def label_path(image: Path) -> Path:
    parts = list(image.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts).with_suffix(".txt")
    return image.with_suffix(".txt")


def yolo_rows(label_file: Path) -> np.ndarray:
    """(N, 4) ``cx cy w h`` of a YOLO label file's boxes, normalised to the image (class left out)."""
    rows = [list(map(float, line.split()[1:5])) for line in Path(label_file).read_text().splitlines()
            if len(line.split()) >= 5]
    return np.asarray(rows, float).reshape(-1, 4)


def read_labels(image: Path) -> np.ndarray:
    """(N, 4) xyxy pixel boxes of an image's YOLO label file (empty if none)."""
    import cv2

    lp = label_path(image)
    img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise GrapeYieldError(f"{image}: cannot read the image to size its labels")
    h, w = img.shape[:2]
    if not lp.is_file():
        return np.zeros((0, 4))
    b = yolo_rows(lp)
    if not len(b):
        return np.zeros((0, 4))
    return np.column_stack([(b[:, 0] - b[:, 2] / 2) * w, (b[:, 1] - b[:, 3] / 2) * h,
                            (b[:, 0] + b[:, 2] / 2) * w, (b[:, 1] + b[:, 3] / 2) * h])


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-12)


def match_image(det: np.ndarray, score: np.ndarray, truth: np.ndarray, iou: float) -> np.ndarray:
    """(N,) bool: detection i (any order) is a true positive, greedy best score first."""
    tp = np.zeros(len(det), bool)
    if len(det) == 0 or len(truth) == 0:
        return tp
    m = iou_matrix(det, truth)
    used = np.zeros(len(truth), bool)
    for i in np.argsort(-score, kind="stable"):
        cand = np.where(~used & (m[i] >= iou), m[i], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= iou:
            used[j] = True
            tp[i] = True
    return tp


def average_precision(tp: np.ndarray, score: np.ndarray, n_truth: int) -> float:
    """All-point interpolated AP of detections (tp flags, scores) over ``n_truth`` boxes."""
    if n_truth == 0:
        return float("nan")
    o = np.argsort(-score, kind="stable")
    t = tp[o].astype(float)
    ctp, cfp = np.cumsum(t), np.cumsum(1 - t)
    rec = ctp / n_truth
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[1.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def evaluate_detections(csv_path, *, conf: float = 0.25, iou: float = 0.5) -> dict:
    """Score ``detections.csv`` (every image in it, berry class) against the images' YOLO labels."""
    per: dict[str, list] = {}
    with open(csv_path, newline="") as fh:
        for row in csv.DictReader(fh):
            per.setdefault(row["image"], [])
            if row["class"] != "berry":
                continue
            u, v, w, h, s = (float(row[k]) for k in ("u", "v", "w", "h", "score"))
            per[row["image"]].append((u - w / 2, v - h / 2, u + w / 2, v + h / 2, s))
    if not per:
        raise GrapeYieldError(f"{csv_path}: no image in it")
    all_tp, all_s, n_truth, frames = [], [], 0, []
    for image, rows in per.items():
        truth = read_labels(Path(image))
        d = np.asarray(rows, float).reshape(-1, 5)
        tp = match_image(d[:, :4], d[:, 4], truth, iou)
        all_tp.append(tp)
        all_s.append(d[:, 4])
        n_truth += len(truth)
        k = d[:, 4] >= conf
        frames.append({"image": image, "labels": len(truth), "detected": int(k.sum()), "tp": int(tp[k].sum())})
    tp, s = np.concatenate(all_tp), np.concatenate(all_s)
    k = s >= conf
    det, hit = int(k.sum()), int(tp[k].sum())
    return {"images": len(per), "labels": n_truth, "conf": conf, "iou": iou, "detected": det, "tp": hit,
            "precision": hit / det if det else float("nan"), "recall": hit / n_truth if n_truth else float("nan"),
            "ap50": average_precision(tp, s, n_truth), "per_image": frames}
