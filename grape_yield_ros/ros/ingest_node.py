"""``ingest``: the camera streams of one profile -> one ``grape_yield_msgs/Frame`` per capture.

Subscribes to the profile's colour, depth, confidence/IR, camera_info, fix, IMU and
``/tf_static`` topics (contract section 1: a live driver, or ``grape-yield replay``), decodes
DEPTH16/16UC1/32FC1, pairs colour and depth by stamp (:class:`~..messages.assembler.FrameAssembler`,
the same as the bag reader's) and publishes each pair on ``frame`` (relative: ``/grape/frame`` in
the graph) with the depth image's header, and its metadata without the images on ``frame/meta`` (for stages
that read no pixels of the frame). Frames are numbered in arrival order; the stage nodes
count the gaps in that numbering as dropped frames.
"""

from __future__ import annotations

import sys

from ..messages.frame import T_FRAME, frame_to_msg
from ..messages.results import TOPIC_FRAME, TOPIC_FRAME_META, relative
from .frame_node import FrameNode, final_log, spin_node
from .stage_node import STAGE_QOS


class IngestNode(FrameNode):
    def __init__(self, **kw):
        super().__init__("ingest", (), **kw)
        self.pub_frame = self.create_publisher(self.types.cls(T_FRAME), relative(TOPIC_FRAME), STAGE_QOS)
        self.pub_meta = self.create_publisher(self.types.cls(T_FRAME), relative(TOPIC_FRAME_META), STAGE_QOS)
        self.frames_out = 0

    def on_frame(self, frame) -> None:
        self.pub_meta.publish(frame_to_msg(self.types, frame, images=False))
        self.pub_frame.publish(frame_to_msg(self.types, frame))
        self.frames_out += 1
        if self.frames_out == 1:
            self.get_logger().info(f"first frame out at stamp {frame.stamp_ns}")


    def destroy_node(self):
        if getattr(self, "_summarised", False) or not hasattr(self, "frames_out"):
            # rclpy's shutdown destroyed it already; or it never finished starting (a bad parameter)
            return super().destroy_node()
        self._summarised = True
        st = self.assembler.stats
        final_log(self, f"{self.frames_out} frames out; messages in: " + ", ".join(
            f"{k} {v}" for k, v in sorted(st.items()) if v))
        return super().destroy_node()


def main(args=None) -> int:
    return spin_node(IngestNode, args)


if __name__ == "__main__":
    sys.exit(main())
