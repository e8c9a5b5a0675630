"""``detector``: Frame + ``depth/filtered`` -> ``detections``, the YOLO berry and bunch boxes
(paper s.4; ONNX via onnxruntime) in full-resolution colour pixels, over the scales the depth
calls for; the colour image's header. A frame whose colour is missing or does not decode gives an
empty array with ``image_width`` 0 (no colour seen), so that the stages after it go on with the
depth berries, as ``process`` does."""

from __future__ import annotations

import sys

from ..core.pipeline import Pipeline
from ..messages.conversions import image_to_numpy
from ..messages.results import T_DETECTIONS, T_IMAGE, TOPIC_DETECTIONS, TOPIC_FILTERED, detections_msg
from .frame_node import spin_node
from .stage_node import StageNode, depth_stamp


class DetectorNode(StageNode):
    def __init__(self, **kw):
        super().__init__("detector", {"depth": (TOPIC_FILTERED, T_IMAGE, depth_stamp)}, **kw)
        self.on_params(self.cfg.params)
        self.pub_det = self.pub(T_DETECTIONS, TOPIC_DETECTIONS)
        self.get_logger().info(f"YOLO model: {self.pipeline.yolo.path}")

    def on_params(self, params) -> None:
        self.pipeline = Pipeline(params, detector="yolo", cloud=False)

    def on_frame(self, frame, pieces) -> None:
        det, warnings = self.pipeline.colour_detections(frame, image_to_numpy(pieces["depth"]))
        for w in warnings:
            self.get_logger().warning(f"frame {frame.index}: {w}")
        cam = frame.calibration.color
        stamp = frame.color_stamp_ns if frame.color_stamp_ns is not None else frame.stamp_ns
        self.pub_det.publish(detections_msg(self.types, det, cam.width, cam.height, stamp,
                                            frame.color_frame_id or frame.depth_frame_id))


def main(args=None) -> int:
    return spin_node(DetectorNode, args)


if __name__ == "__main__":
    sys.exit(main())
