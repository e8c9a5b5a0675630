"""An int8 copy of a YOLO ONNX model for the CPU: ``grape-yield quantize-yolo MODEL IMAGES... -o OUT``.

Static quantisation in onnxruntime's QDQ format: weights int8 per output channel, activations
uint8 with ranges calibrated (min-max) on images the model is meant for, letterboxed exactly as the
runtime does. Two parts stay float:

- the detector head's decode (distribution focal loss, anchors, the concatenation of box
  coordinates in pixels with class scores in [0, 1]): one uint8 range over both would leave the
  scores a few levels;
- the stem, the first ``float_stem`` modules (``/model.0/``, ``/model.1/``), which see the raw
  pixels: quantised, they lose most of the small berries of a far frame (enlarged to the size the
  model learnt), whose edges are a few grey levels.

The head's two convolution branches (``cv2``: boxes, ``cv3``: classes) and the rest of the
network are quantised.

The training extra only (onnxruntime's quantiser needs ``onnx``); the runtime loads the result as
any other model. The output keeps the input's metadata and adds ``grape_yield.quantization``.
"""

from __future__ import annotations

import json
import logging
import re
import tempfile
from pathlib import Path

from ..errors import GrapeYieldError

log = logging.getLogger("grape_yield_ros.train.quantize")

class QuantizeError(GrapeYieldError):
    """The model or the calibration images cannot be used for quantisation."""


def calibration_images(paths, limit: int) -> list[Path]:
    """The image files among ``paths`` (:func:`..core.image.image_files`), at most ``limit`` of them
    spread evenly over the list."""
    from ..core.image import image_files

    try:
        found = image_files(paths)
    except GrapeYieldError as exc:
        raise QuantizeError(f"no calibration image: {exc}") from exc
    if len(found) > limit:
        step = len(found) / limit
        found = [found[int(i * step)] for i in range(limit)]
    return found


def stem_nodes(graph, modules: int) -> list[str]:
    """The names of the nodes of the first ``modules`` ultralytics modules (``/model.0/`` ...)."""
    prefixes = tuple(f"/model.{i}/" for i in range(modules))
    return [n.name for n in graph.node if modules and n.name.startswith(prefixes)]


def head_decode_nodes(graph) -> tuple[str, list[str]]:
    """The name prefix of the ultralytics Detect module (``/model.N/``, the module that writes the
    output) and the names of its nodes outside its box and class branches: the decode."""
    out = graph.output[0].name
    producer = next((n for n in graph.node if out in n.output), None)
    m = re.match(r"(/model\.\d+/)", producer.name if producer is not None else "")
    if m is None:
        raise QuantizeError("not an ultralytics YOLO export: the output's node is not under /model.N/")
    prefix = m.group(1)
    decode = [n.name for n in graph.node
              if n.name.startswith(prefix) and not n.name.startswith((prefix + "cv2", prefix + "cv3"))]
    return prefix, decode


def quantize_yolo(model, images, output, max_images: int = 48, float_stem: int = 2) -> dict:
    """Write ``output``: the int8 copy of ``model`` calibrated on ``images`` (paths or folders).
    Returns the ``grape_yield.quantization`` metadata written into it."""
    import cv2
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from ..core.yolo import letterbox
    from .yolo import write_onnx

    model, output = Path(model), Path(output)
    try:
        m = onnx.load(str(model))
    except Exception as exc:  # onnx raises its own types for a bad file
        raise QuantizeError(f"{model}: cannot be read as ONNX: {exc}") from exc
    meta = {p.key: p.value for p in m.metadata_props}
    if "grape_yield.quantization" in meta:
        raise QuantizeError(f"{model} is already quantised")
    imgsz = int(meta.get("grape_yield.imgsz", 640))
    stride = int(meta.get("stride", 32))
    dims = m.graph.input[0].type.tensor_type.shape.dim
    dynamic = not all(d.HasField("dim_value") for d in dims[2:])
    prefix, decode = head_decode_nodes(m.graph)
    stem = stem_nodes(m.graph, float_stem)
    files = calibration_images(images, max_images)
    input_name = m.graph.input[0].name

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(files)
            self.used = 0

        def get_next(self):
            for f in self.it:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    log.warning("%s cannot be decoded; skipped", f)
                    continue
                self.used += 1
                lb, _, _ = letterbox(img, imgsz, stride if dynamic else 0)
                return {input_name: cv2.dnn.blobFromImage(lb, 1.0 / 255.0, swapRB=True)}
            return None

    info = {"format": "QDQ", "weights": "int8, per channel", "activations": "uint8, min-max calibrated",
            "calibration_images": len(files),
            "float_nodes": f"{prefix} decode ({len(decode)} nodes), the first {float_stem} modules ({len(stem)} nodes)",
            "source_model": model.name}
    with tempfile.TemporaryDirectory(prefix="grape-quant-") as tmp:
        q = Path(tmp) / "q.onnx"
        reader = Reader()
        try:
            quantize_static(str(model), str(q), reader, quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                            nodes_to_exclude=decode + stem)
        except Exception as exc:  # onnxruntime's own types; with no image decoded, say that instead
            if reader.used == 0:
                raise QuantizeError(f"no calibration image: none of the {len(files)} given decodes") from exc
            raise
        write_onnx(onnx.load(str(q)), output, {**meta, "grape_yield.quantization": json.dumps(info)})
    log.info("wrote %s (%.1f MB): int8, calibrated on %d images; float: %s", output,
             output.stat().st_size / 1e6, len(files), info["float_nodes"])
    return info
