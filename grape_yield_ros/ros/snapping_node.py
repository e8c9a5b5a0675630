"""``snapping``: YOLO boxes onto the depth, and the depth berries beside them (paper s.4.4 and its
future work): ``frame/meta`` + ``depth/filtered`` + ``berries/depth`` (+ ``detections``) -> ``berries/snapped``,
the frame's berries at the prior radius, before sizing; the depth image's header.

Parameter ``detector`` (read-only; contract: ``process --detector``): ``fused`` (the default) snaps
the boxes, merges those that converged, and adds the depth berries no box claims; ``yolo`` keeps the
snapped boxes only; ``peaks`` passes the depth berries on and needs no detector node.
"""

from __future__ import annotations

import sys

from rcl_interfaces.msg import ParameterDescriptor

from ..core.pipeline import DETECTORS, Pipeline
from ..errors import ParameterError
from ..messages.conversions import image_to_numpy
from ..messages.results import (T_BERRIES, T_DETECTIONS, T_IMAGE, TOPIC_DEPTH_BERRIES, TOPIC_DETECTIONS,
                                TOPIC_FILTERED, TOPIC_FRAME_META, TOPIC_SNAPPED, berries_from_msg, berries_msg,
                                detections_from_msg)
from .frame_node import spin_node
from .stage_node import StageNode, color_stamp, depth_stamp


def _detector_param(node) -> str:
    value = node.declare_parameter(
        "detector", "fused", ParameterDescriptor(description="fused (YOLO + depth peaks), yolo (YOLO snapped to "
                                                 "the depth) or peaks (depth only)", read_only=True,
                                                 additional_constraints=f"one of {DETECTORS}")).value
    if value not in DETECTORS:
        exc = ParameterError("detector", value, f"one of {DETECTORS}")
        node.get_logger().fatal(str(exc))
        raise exc
    return value


class SnappingNode(StageNode):
    def __init__(self, **kw):
        from rclpy.node import Node

        # the inputs depend on the detector: read it before the base class subscribes
        probe = Node("snapping", **kw)
        try:
            detector = _detector_param(probe)
        finally:
            probe.destroy_node()
        inputs = {"depth": (TOPIC_FILTERED, T_IMAGE, depth_stamp),
                  "depth_berries": (TOPIC_DEPTH_BERRIES, T_BERRIES, depth_stamp)}
        if detector != "peaks":
            inputs["detections"] = (TOPIC_DETECTIONS, T_DETECTIONS, color_stamp)
        super().__init__("snapping", inputs, frame_topic=TOPIC_FRAME_META, **kw)   # calibration, no pixels
        self.detector = _detector_param(self)
        self.on_params(self.cfg.params)
        self.pub_berries = self.pub(T_BERRIES, TOPIC_SNAPPED)
        self.get_logger().info(f"detector {self.detector}")

    def on_params(self, params) -> None:
        self.pipeline = Pipeline(params, detector=getattr(self, "detector", "fused"), cloud=False, load_yolo=False)

    def on_frame(self, frame, pieces) -> None:
        det = detections_from_msg(pieces["detections"]) if "detections" in pieces else None
        depth = image_to_numpy(pieces["depth"])
        berries = self.pipeline.combine(frame, det, depth, berries_from_msg(pieces["depth_berries"]))
        self.pub_berries.publish(berries_msg(self.types, berries, frame.stamp_ns, frame.depth_frame_id))


def main(args=None) -> int:
    return spin_node(SnappingNode, args)


if __name__ == "__main__":
    sys.exit(main())
