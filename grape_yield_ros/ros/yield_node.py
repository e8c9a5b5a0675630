"""``yield``: ``frame/meta`` + ``berries`` -> ``yield``: the frame's berry count, mean radius, volume, mass and
radius histogram, and the running totals since the node started, counting each berry once (frames
that show one bunch, registered onto each other, count its berries once: :mod:`..core.views`,
as ``process`` counts its totals)."""

from __future__ import annotations

import sys

from ..core.pipeline import Pipeline
from ..core.views import DistinctBerries
from ..messages.results import (T_BERRIES, T_YIELD, TOPIC_BERRIES, TOPIC_FRAME_META, TOPIC_YIELD, berries_from_msg,
                                yield_msg)
from .frame_node import spin_node
from .stage_node import StageNode, depth_stamp


class YieldNode(StageNode):
    def __init__(self, **kw):
        super().__init__("yield", {"berries": (TOPIC_BERRIES, T_BERRIES, depth_stamp)}, frame_topic=TOPIC_FRAME_META,
                         **kw)
        self.figures: list = []
        self.on_params(self.cfg.params)
        self.pub_yield = self.pub(T_YIELD, TOPIC_YIELD)

    def on_params(self, params) -> None:
        """(Re)start the running totals with these parameters."""
        self.pipeline = Pipeline(params, detector="peaks", cloud=False)
        self.distinct = DistinctBerries(params.berry.prior_radius_mm * 1e-3, params.views)
        self.figures = []

    def totals(self) -> dict:
        if not self.pipeline.params.views.enabled:   # the sum of the frames: a berry seen twice counts twice
            return {"berry_count": sum(f.berry_count for f in self.figures),
                    "volume_ml": sum(f.volume_ml for f in self.figures)}
        groups = self.distinct.result()["groups"]
        return {"berry_count": sum(g["berry_count"] for g in groups),
                "volume_ml": float(sum(g["volume_ml"] for g in groups))}

    def on_frame(self, frame, pieces) -> None:
        berries = berries_from_msg(pieces["berries"])
        figures = self.pipeline.figures(berries)
        self.distinct.add(frame.index, berries.centres_m, berries.radius_m)
        self.figures.append(figures)
        tot = self.totals()
        density = self.pipeline.params.sections["yield"].berry_density_g_per_ml
        msg = yield_msg(self.types, frame.index, figures, frame.stamp_ns, frame.depth_frame_id)
        msg.frames_total = len(self.figures)
        msg.berry_count_total = int(tot["berry_count"])
        msg.volume_total = tot["volume_ml"] * 1e-6
        msg.mass_total = tot["volume_ml"] * density * 1e-3
        self.pub_yield.publish(msg)


def main(args=None) -> int:
    return spin_node(YieldNode, args)


if __name__ == "__main__":
    sys.exit(main())
