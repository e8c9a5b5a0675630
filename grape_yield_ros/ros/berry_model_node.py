"""``berry_model``: sizes and the sphere model (paper s.5): Frame + ``depth/filtered`` +
``berries/snapped`` -> ``berries`` (each with its radius and where it came from, ``sizing.method``)
and ``berries/markers`` (one SPHERE per berry and a count), the depth image's header."""

from __future__ import annotations

import sys

from ..core.pipeline import Pipeline
from ..messages import conversions as cv
from ..messages.results import (T_BERRIES, T_IMAGE, T_MARKERS, TOPIC_BERRIES, TOPIC_FILTERED, TOPIC_MARKERS,
                                TOPIC_SNAPPED, berries_from_msg, berries_msg)
from .frame_node import spin_node
from .stage_node import StageNode, depth_stamp


class BerryModelNode(StageNode):
    def __init__(self, **kw):
        super().__init__("berry_model", {"depth": (TOPIC_FILTERED, T_IMAGE, depth_stamp),
                                         "berries": (TOPIC_SNAPPED, T_BERRIES, depth_stamp)}, **kw)
        self.on_params(self.cfg.params)
        self.pub_berries = self.pub(T_BERRIES, TOPIC_BERRIES)
        self.pub_markers = self.pub(T_MARKERS, TOPIC_MARKERS)

    def on_params(self, params) -> None:
        self.pipeline = Pipeline(params, detector="peaks", cloud=False)

    def on_frame(self, frame, pieces) -> None:
        berries, _, warnings = self.pipeline.size(berries_from_msg(pieces["berries"]), frame,
                                                  cv.image_to_numpy(pieces["depth"]))
        for w in warnings:
            self.get_logger().warning(f"frame {frame.index}: {w}")
        s, fid = frame.stamp_ns, frame.depth_frame_id
        self.pub_berries.publish(berries_msg(self.types, berries, s, fid))
        self.pub_markers.publish(cv.berries_to_markers(self.types, berries.centres_m, berries.radius_m, stamp_ns=s,
                                                       frame_id=fid))


def main(args=None) -> int:
    return spin_node(BerryModelNode, args)


if __name__ == "__main__":
    sys.exit(main())
