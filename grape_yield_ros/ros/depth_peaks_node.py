"""``depth_peaks``: Frame -> the depth stage (paper s.3): ``depth/filtered`` (32FC1 m, NaN removed),
``peaks`` (PointCloud2 ``x y z u v persistence ae_error``) and ``berries/depth`` (a sphere of the
prior radius behind each kept peak, BerryArray), each with the depth image's header."""

from __future__ import annotations

import sys

from ..core.pipeline import Pipeline
from ..messages.results import (T_BERRIES, T_CLOUD, T_IMAGE, TOPIC_DEPTH_BERRIES, TOPIC_FILTERED, TOPIC_PEAKS,
                                berries_msg, filtered_depth_msg, peaks_msg)
from .frame_node import spin_node
from .stage_node import StageNode


class DepthPeaksNode(StageNode):
    def __init__(self, **kw):
        super().__init__("depth_peaks", **kw)
        self.on_params(self.cfg.params)
        self.pub_depth = self.pub(T_IMAGE, TOPIC_FILTERED)
        self.pub_peaks = self.pub(T_CLOUD, TOPIC_PEAKS)
        self.pub_berries = self.pub(T_BERRIES, TOPIC_DEPTH_BERRIES)

    def on_params(self, params) -> None:
        self.pipeline = Pipeline(params, detector="peaks", cloud=False)

    def on_frame(self, frame, pieces) -> None:
        peaks = self.pipeline.depth_stage(frame)
        s, fid = frame.stamp_ns, frame.depth_frame_id
        self.pub_depth.publish(filtered_depth_msg(self.types, peaks.filtered_depth, s, fid))
        self.pub_peaks.publish(peaks_msg(self.types, peaks, s, fid))
        self.pub_berries.publish(berries_msg(self.types, self.pipeline.depth_berries(peaks), s, fid))


def main(args=None) -> int:
    return spin_node(DepthPeaksNode, args)


if __name__ == "__main__":
    sys.exit(main())
