"""Base of the stage nodes: Frame messages in (plus earlier stages' outputs of the same frame),
one core stage, results out with the input's header.

Every stage node declares the whole parameter schema (so that a ``--params-file`` of
``config/<profile>.yaml`` means the same to every node as to ``process``), refuses a bad value
with the reason, and calls the same :class:`~grape_yield_ros.core.pipeline.Pipeline` stage
method that ``process`` calls. Topic names are relative (``frame``, ``depth/filtered``...): run
the nodes in the ``/grape`` namespace (``graph`` does), or remap them.

Back-pressure: the inputs are keep-last (``input_depth`` deep), so a stage slower than its input
skips to the newest frame instead of queueing without bound; the frame index that the ingest
node gave each frame tells how many were skipped, and the node says so (``dropped``).
"""

from __future__ import annotations

import collections
import time

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.params import SECTIONS
from ..errors import GrapeYieldError
from ..messages.conversions import rclpy_types, stamp_to_ns
from ..messages.frame import T_FRAME, FrameDecoder
from ..messages.join import FrameJoin
from ..messages.results import TOPIC_FRAME, relative
from .frame_node import RESULT_QOS, final_log
from .params import NodeParams

#: how many frames a stage input holds while the node is busy (keep last)
INPUT_DEPTH = 2
STAGE_QOS = QoSProfile(depth=INPUT_DEPTH, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def depth_stamp(frame_msg) -> int:
    return stamp_to_ns(frame_msg.header.stamp)


def color_stamp(frame_msg) -> int:
    c = frame_msg.color_compressed if str(frame_msg.color_compressed.format) else frame_msg.color
    return stamp_to_ns(c.header.stamp)


class StageNode(Node):
    """A node fed with joined frames. ``inputs``: name -> (topic, msgtype, stamp of the
    frame that piece carries: :func:`depth_stamp` or :func:`color_stamp`). Subclasses implement
    ``on_frame(frame, pieces)``, where ``frame`` is the decoded
    :class:`~grape_yield_ros.core.types.Frame` and ``pieces`` the input messages by name.
    ``frame_topic``: ``frame``, or ``frame/meta`` for a stage that reads no pixels of the frame
    (its Frame then has a 0x0 depth and no colour)."""

    def __init__(self, name: str, inputs: dict | None = None, frame_topic: str = TOPIC_FRAME, **kw):
        super().__init__(name, **kw)
        self.cfg = NodeParams(self, SECTIONS, on_change=self._params_changed)
        self.types = rclpy_types()
        self.inputs = dict(inputs or {})
        self.join = FrameJoin({n: v[2] for n, v in self.inputs.items()}, depth_stamp)
        self.decode = FrameDecoder()
        self.frames_done = 0
        self.dropped = 0
        self.stage_ms: collections.deque = collections.deque(maxlen=10000)   # the recent ones: bounded
        self._last_index = None
        self._subs = [self.create_subscription(self.types.cls(T_FRAME), relative(frame_topic), self._on_frame_msg,
                                               STAGE_QOS)]
        for n, (topic, msgtype, _) in self.inputs.items():
            self._subs.append(self.create_subscription(self.types.cls(msgtype), relative(topic), self._piece_cb(n),
                                                        STAGE_QOS))

    def pub(self, msgtype: str, topic: str):
        """A result publisher on ``topic``'s relative name (``/grape/points`` -> ``points``)."""
        return self.create_publisher(self.types.cls(msgtype), relative(topic), RESULT_QOS)

    def _on_frame_msg(self, msg) -> None:
        self._run(self.join.frame(msg))

    def _piece_cb(self, name: str):
        def cb(msg):
            self._run(self.join.piece(name, stamp_to_ns(msg.header.stamp), msg))
        return cb

    def _run(self, ready) -> None:
        for fmsg, pieces in ready:
            index = int(fmsg.index)
            if self._last_index is not None and index > self._last_index + 1:
                gap = index - self._last_index - 1
                self.dropped += gap
                self.get_logger().warning(f"{gap} frame(s) before frame {index} dropped (keep last: this stage "
                                          f"or an earlier one was slower than its input); {self.dropped} so far",
                                          throttle_duration_sec=5.0)
            self._last_index = index if self._last_index is None else max(self._last_index, index)
            t0 = time.perf_counter()
            try:
                self.on_frame(self.decode(fmsg), pieces)
            except GrapeYieldError as exc:
                self.get_logger().error(f"frame {index} dropped: {exc}")
                continue
            self.frames_done += 1
            ms = 1e3 * (time.perf_counter() - t0)
            self.stage_ms.append(ms)
            self.get_logger().debug(f"frame {index}: {ms:.1f} ms")

    def summary(self) -> str:
        """One line: frames done, the stage's median and worst time (of the last 10,000), and the frames
        dropped (the gaps in the frame numbers: lost here, in the join, or before this stage)."""
        import statistics

        t = self.stage_ms
        return (f"{self.frames_done} frames, stage {statistics.median(t):.1f} ms median, {max(t):.1f} ms max; "
                f"{self.dropped} dropped" if t else f"no frames; {self.dropped} dropped")

    def destroy_node(self):
        if not getattr(self, "_summarised", False) and hasattr(self, "join"):
            # once: rclpy's shutdown destroys it first, then our teardown; not when it never started
            self._summarised = True
            final_log(self, self.summary())
        return super().destroy_node()

    def _params_changed(self, params) -> None:
        self.on_params(params)

    def on_params(self, params) -> None:
        """A validated parameter change: rebuild what depends on the parameters."""

    def on_frame(self, frame, pieces: dict) -> None:  # pragma: no cover - abstract
        raise NotImplementedError
