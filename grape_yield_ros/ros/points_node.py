"""``points_node``: registered, coloured point cloud from the live camera streams.

Subscribes to a profile's colour, depth, confidence/IR, camera_info and ``/tf_static``;
publishes ``/grape/depth/filtered`` (32FC1 m, confidence-filtered) and ``/grape/points``
(``x y z rgb``, depth optical frame), each with the depth image's header. The work is
the core's (:func:`~grape_yield_ros.core.depth_filter.filter_frame`,
:func:`~grape_yield_ros.core.pipeline.frame_cloud`), the same calls ``process`` makes.
"""

from __future__ import annotations

import sys

from ..core.depth_filter import filter_frame
from ..core.params import DepthFilterParams, RegistrationParams
from ..core.pipeline import RegistrationCache, frame_cloud
from .frame_node import RESULT_QOS, FrameNode, spin_node
from ..messages.results import TOPIC_FILTERED, TOPIC_POINTS, cloud_msg, filtered_depth_msg


class PointsNode(FrameNode):
    def __init__(self, **kw):
        super().__init__("points_node", (RegistrationParams, DepthFilterParams), **kw)
        self._registrations = RegistrationCache()
        self.pub_depth = self.create_publisher(self.types.cls("sensor_msgs/msg/Image"), TOPIC_FILTERED, RESULT_QOS)
        self.pub_points = self.create_publisher(self.types.cls("sensor_msgs/msg/PointCloud2"), TOPIC_POINTS,
                                                RESULT_QOS)

    def on_frame(self, frame) -> None:
        p = self.cfg.params
        depth = filter_frame(frame, p.depth_filter)
        reg = self._registrations.get(frame.calibration, p.registration)
        fid = frame.depth_frame_id
        self.pub_depth.publish(filtered_depth_msg(self.types, depth, frame.stamp_ns, fid))
        pts, cols = frame_cloud(frame, depth, reg, p.registration.cloud_color_reduction)
        self.pub_points.publish(cloud_msg(self.types, pts, cols, frame.stamp_ns, fid))


def main(args=None) -> int:
    return spin_node(PointsNode, args)


if __name__ == "__main__":
    sys.exit(main())
