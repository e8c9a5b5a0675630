"""YOLO berry and bunch detection in the colour image, onnxruntime only (paper s.4).

The model is an ultralytics detection export (``grape-yield train-yolo``): one input
``(1, 3, S, S)`` RGB 0..1, one output ``(1, 4 + nc, A)`` of box centre, size (input pixels)
and per-class scores for A anchors. This module letterboxes, decodes, and runs a
class-aware NMS; no torch or ultralytics import.

Berries in a colour image span a wide range of pixel sizes (20-200 px in a 12 MP photo, a
few px in a far Kinect frame) while the model has learnt the sizes its training labels had
(metadata ``grape_yield.berry_px``: the median berry box at the model's input, and the
range it was trained over). :func:`detect_pyramid` therefore looks at the image at several
scales, a factor of 2 apart, tiled at the model's input size with overlap, and keeps each
berry from the one scale at which its size is nearest what the model learnt; ``bunch``
boxes come from the coarsest scale (the whole image in one tile). The scales can be
limited to those the berries' expected pixel sizes need (the depth camera tells).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ModelError
from .params import YoloParams

log = logging.getLogger("grape_yield_ros.yolo")

#: The model shipped with the package (trained by train-yolo on simulator lab bags).
SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "yolo_berries.onnx"
#: its int8 copy for the CPU (``grape-yield quantize-yolo``), the default there (``yolo.precision``)
SHIPPED_INT8_MODEL = SHIPPED_MODEL.with_name("yolo_berries_int8.onnx")


@dataclass
class Detections:
    """N boxes in pixels of the image given: ``xyxy`` (N, 4) float64, ``score`` (N,) float64,
    ``cls`` (N,) int64 index into ``names``."""

    xyxy: np.ndarray
    score: np.ndarray
    cls: np.ndarray
    names: tuple[str, ...]

    @classmethod
    def empty(cls, names) -> "Detections":
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), tuple(names))

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def take(self, sel) -> "Detections":
        return Detections(self.xyxy[sel], self.score[sel], self.cls[sel], self.names)

    def of_class(self, name: str) -> "Detections":
        if name not in self.names:
            return self.take(np.zeros(len(self), bool))
        return self.take(self.cls == self.names.index(name))

    @property
    def centres(self) -> np.ndarray:
        """(N, 2) box centres (u, v)."""
        return 0.5 * (self.xyxy[:, :2] + self.xyxy[:, 2:])

    @property
    def sizes(self) -> np.ndarray:
        """(N, 2) box width and height."""
        return self.xyxy[:, 2:] - self.xyxy[:, :2]

    @staticmethod
    def concat(parts: list["Detections"], names) -> "Detections":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Detections.empty(names)
        return Detections(np.concatenate([p.xyxy for p in parts]), np.concatenate([p.score for p in parts]),
                          np.concatenate([p.cls for p in parts]), tuple(names))


def nms(xyxy: np.ndarray, score: np.ndarray, cls: np.ndarray, iou: float, max_det: int) -> np.ndarray:
    """Class-aware non-maximum suppression: indices kept, best score first. Boxes of different
    classes never suppress each other (each class is shifted to its own region)."""
    if len(xyxy) == 0:
        return np.zeros(0, np.int64)
    off = (cls.astype(np.float64) * (float(np.max(xyxy)) + 1.0))[:, None]
    b = xyxy + off
    keep = cv2.dnn.NMSBoxes(np.column_stack([b[:, :2], b[:, 2:] - b[:, :2]]).tolist(), score.tolist(),
                            0.0, float(iou), top_k=int(max_det))
    return np.asarray(keep, np.int64).reshape(-1)[:max_det]


def letterbox(img: np.ndarray, size: int, stride: int = 0) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Resize ``img`` (H, W, 3) so that its long side is ``size`` (aspect kept) and pad it with grey
    114, centred, as ultralytics does: to ``size`` x ``size``, or with ``stride`` > 0 (a model with
    a dynamic input) only up to the next multiple of ``stride`` (a 640x480 image stays 640x480).
    Returns (padded image, gain, (pad_x, pad_y))."""
    h, w = img.shape[:2]
    g = min(size / h, size / w)
    nw, nh = int(round(w * g)), int(round(h * g))
    if (nw, nh) != (w, h):
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR if g > 1 else cv2.INTER_AREA)
    if stride:
        tw, th = -(-nw // stride) * stride, -(-nh // stride) * stride
    else:
        tw = th = size
    left, top = (tw - nw) // 2, (th - nh) // 2
    if (tw, th) == (nw, nh):
        return img, g, (0, 0)
    out = cv2.copyMakeBorder(img, top, th - nh - top, left, tw - nw - left, cv2.BORDER_CONSTANT,
                             value=(114, 114, 114))
    return out, g, (left, top)


class YoloDetector:
    """One ONNX model in an onnxruntime session; thread-safe (onnxruntime sessions are).

    ``params``: :class:`~grape_yield_ros.core.params.YoloParams` (model path, thresholds,
    execution provider, threads).
    """

    def __init__(self, params: YoloParams | None = None):
        import onnxruntime as ort

        self.params = params or YoloParams()
        opts = ort.SessionOptions()
        if self.params.threads:
            opts.intra_op_num_threads = int(self.params.threads)
        opts.log_severity_level = 3
        available = ort.get_available_providers()
        want = {"cpu": ["CPUExecutionProvider"], "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
                "auto": [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]}
        providers = want[self.params.provider]
        if self.params.provider == "cuda" and "CUDAExecutionProvider" not in available:
            raise ModelError(f"yolo.provider is 'cuda' but this onnxruntime offers only {available}")
        path = Path(self.params.model_path) if self.params.model_path else self._shipped(providers[0])
        if not path.is_file():
            raise ModelError(f"YOLO model {path} does not exist" +
                             ("" if self.params.model_path else " (the package ships none; train one with "
                                                                "`grape-yield train-yolo` and set yolo.model_path)"))
        self.path = path
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own types for a bad file
            raise ModelError(f"YOLO model {path} cannot be loaded: {exc}") from exc
        inp = self.session.get_inputs()[0]
        out = self.session.get_outputs()[0]
        self.input_name = inp.name
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        shape = inp.shape
        if len(shape) != 4 or shape[1] != 3:
            raise ModelError(f"YOLO model {path}: input {inp.name} has shape {shape}, expected (1, 3, S, S)")
        #: a model exported with a dynamic input takes any multiple of its stride (rectangular images)
        self.dynamic = not (isinstance(shape[2], int) and isinstance(shape[3], int))
        self.imgsz = int(meta.get("grape_yield.imgsz", 640)) if self.dynamic else int(shape[2])
        self.stride = int(meta.get("stride", 32)) if self.dynamic else 0
        self.names = self._names(meta)
        if len(out.shape) == 3 and isinstance(out.shape[1], int) and out.shape[1] != 4 + len(self.names):
            raise ModelError(f"YOLO model {path}: output has {out.shape[1]} rows, expected 4 + {len(self.names)} "
                             f"classes ({', '.join(self.names)})")
        px = json.loads(meta.get("grape_yield.berry_px", "{}") or "{}")
        #: the berry box side the model learnt, in its input pixels (median of its training labels)
        self.berry_px = float(px.get("median", 32.0))

    def _shipped(self, provider: str) -> Path:
        """The shipped model's copy that ``yolo.precision`` asks for on ``provider``: int8 on a CPU;
        onnxruntime's CUDA provider has no int8 kernels for a QDQ model, so a GPU runs the float one."""
        precision = self.params.precision
        if precision == "auto":
            precision = "float" if provider == "CUDAExecutionProvider" else "int8"
        return SHIPPED_INT8_MODEL if precision == "int8" else SHIPPED_MODEL

    @staticmethod
    def _names(meta: dict) -> tuple[str, ...]:
        if "grape_yield.names" in meta:
            return tuple(json.loads(meta["grape_yield.names"]))
        if "names" in meta:   # ultralytics' own: a Python dict literal {0: 'berry', 1: 'bunch'}
            import ast
            d = ast.literal_eval(meta["names"])
            return tuple(d[k] for k in sorted(d))
        raise ModelError("YOLO model carries no class names (metadata grape_yield.names or names)")

    def run(self, img_bgr: np.ndarray) -> Detections:
        """Detect in one image (any size; letterboxed to the model's input). Boxes in its pixels."""
        img = np.asarray(img_bgr)
        if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
            raise ValueError(f"colour image must be uint8 (H, W, 3) BGR, got {img.dtype} {img.shape}")
        if img.shape[2] == 4:
            img = img[:, :, :3]
        h, w = img.shape[:2]
        lb, g, (px, py) = letterbox(img, self.imgsz, self.stride)
        blob = cv2.dnn.blobFromImage(lb, 1.0 / 255.0, swapRB=True)
        out = self.session.run(None, {self.input_name: blob})[0][0]       # (4 + nc, A)
        return self._decode(out, g, px, py, w, h)

    def _decode(self, out: np.ndarray, g: float, px: float, py: float, w: int, h: int) -> Detections:
        p = self.params
        scores = out[4:]
        cls = np.argmax(scores, axis=0)
        conf = scores[cls, np.arange(scores.shape[1])]
        sel = conf >= p.conf_threshold
        if not np.any(sel):
            return Detections.empty(self.names)
        b = out[:4, sel].T.astype(np.float64)
        conf, cls = conf[sel].astype(np.float64), cls[sel].astype(np.int64)
        xyxy = np.column_stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2, b[:, 0] + b[:, 2] / 2,
                                b[:, 1] + b[:, 3] / 2])
        xyxy -= np.array([px, py, px, py])
        xyxy /= g
        xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, w)
        xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, h)
        keep = nms(xyxy, conf, cls, p.iou_threshold, p.max_detections)
        return Detections(xyxy[keep], conf[keep], cls[keep], self.names)

    # ---- several scales, tiled

    def pyramid_scales(self, width: int, height: int, min_berry_px: float | None = None) -> list[float]:
        """Image scales 2^k, finest first: from the coarsest at which a berry of ``min_berry_px`` (the
        smallest expected, in this image's pixels; default: native resolution, k = 0) reaches
        ``yolo.min_size_fraction`` of the learnt size, but never above ``yolo.max_upscale``, down
        to the one that fits the whole image in one tile."""
        k_c = min(0, int(np.floor(np.log2(self.imgsz / max(width, height)) + 1e-9)))
        if min_berry_px is None:
            k_f = 0
        else:
            need = self.params.min_size_fraction * self.berry_px / max(min_berry_px, 1e-3)
            k_f = int(np.ceil(np.log2(need) - 1e-9))
        k_f = max(min(k_f, int(np.floor(np.log2(self.params.max_upscale) + 1e-9))), k_c)
        return [2.0 ** k for k in range(k_f, k_c - 1, -1)]

    def detect_pyramid(self, img_bgr: np.ndarray, min_berry_px: float | None = None,
                       scales: list[float] | None = None) -> Detections:
        """Detections over :meth:`pyramid_scales` (or the ``scales`` given), each scale tiled at the
        model's input size with ``yolo.tile_overlap``; each berry kept from the scale at which its
        box is nearest the learnt size (within a factor sqrt(2); the finest and coarsest scales
        keep what is smaller or larger), bunches from the coarsest; merged by NMS."""
        img = np.asarray(img_bgr)
        if img.ndim == 3 and img.shape[2] == 4:
            img = img[:, :, :3]
        h, w = img.shape[:2]
        scales = scales or self.pyramid_scales(w, h, min_berry_px)
        berry = self.names.index("berry") if "berry" in self.names else -1
        parts = []
        for i, s in enumerate(scales):
            im = img if s == 1.0 else cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                                                   interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            det = self._tiled(im)
            size = np.sqrt(np.prod(np.maximum(det.sizes, 1e-6), axis=1))
            lo = 0.0 if i == 0 else self.berry_px / np.sqrt(2.0)
            hi = np.inf if i == len(scales) - 1 else self.berry_px * np.sqrt(2.0)
            is_berry = det.cls == berry
            keep = np.where(is_berry, (size >= lo) & (size < hi), i == len(scales) - 1)
            det = det.take(keep)
            det.xyxy = det.xyxy / s
            parts.append(det)
        allp = Detections.concat(parts, self.names)
        keep = nms(allp.xyxy, allp.score, allp.cls, self.params.iou_threshold, self.params.max_detections)
        return allp.take(keep)

    def _tiled(self, img: np.ndarray) -> Detections:
        """Detections over tiles of the model's input size with overlap (one tile if it fits)."""
        h, w = img.shape[:2]
        S = self.imgsz
        if w <= S and h <= S:
            return self.run(img)
        step = max(1, int(S * (1.0 - self.params.tile_overlap)))
        xs = list(range(0, max(w - S, 0) + 1, step))
        ys = list(range(0, max(h - S, 0) + 1, step))
        if xs[-1] + S < w:
            xs.append(w - S)
        if ys[-1] + S < h:
            ys.append(h - S)
        parts = []
        margin = 2.0
        for y0 in ys:
            for x0 in xs:
                tile = img[y0:y0 + S, x0:x0 + S]
                d = self.run(tile)
                th, tw = tile.shape[:2]
                # a box cut by an inner tile edge is partial: the neighbouring tile sees it whole
                cut = (((d.xyxy[:, 0] <= margin) & (x0 > 0)) | ((d.xyxy[:, 1] <= margin) & (y0 > 0))
                       | ((d.xyxy[:, 2] >= tw - margin) & (x0 + tw < w))
                       | ((d.xyxy[:, 3] >= th - margin) & (y0 + th < h)))
                d = d.take(~cut)
                d.xyxy = d.xyxy + np.array([x0, y0, x0, y0], np.float64)
                parts.append(d)
        allp = Detections.concat(parts, self.names)
        keep = nms(allp.xyxy, allp.score, allp.cls, self.params.iou_threshold, self.params.max_detections)
        return allp.take(keep)
