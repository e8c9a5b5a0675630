"""``registration``: Frame + ``depth/filtered`` -> ``points``, the registered, coloured cloud
(``x y z rgb``, depth optical frame; paper eq. 1-4 with the z-buffer), the depth image's header."""

from __future__ import annotations

import sys

from ..core.pipeline import Pipeline
from ..messages.conversions import image_to_numpy
from ..messages.results import T_CLOUD, T_IMAGE, TOPIC_FILTERED, TOPIC_POINTS, cloud_msg
from .frame_node import spin_node
from .stage_node import StageNode, depth_stamp


class RegistrationNode(StageNode):
    def __init__(self, **kw):
        super().__init__("registration", {"depth": (TOPIC_FILTERED, T_IMAGE, depth_stamp)}, **kw)
        self.on_params(self.cfg.params)
        self.pub_points = self.pub(T_CLOUD, TOPIC_POINTS)

    def on_params(self, params) -> None:
        self.pipeline = Pipeline(params, detector="peaks", cloud=True)

    def on_frame(self, frame, pieces) -> None:
        cloud, warnings = self.pipeline.cloud_of(frame, image_to_numpy(pieces["depth"]))
        for w in warnings:
            self.get_logger().warning(f"frame {frame.index}: {w}")
        if cloud is not None:
            self.pub_points.publish(cloud_msg(self.types, cloud[0], cloud[1], frame.stamp_ns, frame.depth_frame_id))


def main(args=None) -> int:
    return spin_node(RegistrationNode, args)


if __name__ == "__main__":
    sys.exit(main())
