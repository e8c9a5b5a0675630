"""``grape-yield replay``: a recorded bag into the live graph, and the graph's outputs into an MCAP.

rosbag2_py and ``ros2 bag`` are not on PyPI: the bag is read with rosbags (its CDR bytes go out
unchanged, ``publish`` of serialised data), and the recording is written with the project's
rosbag2-compatible MCAP writer (:class:`~grape_yield_ros.bag.writer.OutputBagWriter`, the one
``process`` writes ``output.mcap`` with).

Timing: messages leave at their bag log times, scaled by ``rate`` (0: as fast as the graph takes
them), from ``start`` seconds into the bag; ``/clock`` carries the bag time (nodes started with
``use_sim_time`` follow it). With ``loop``, every pass after the first is shifted by the bag's
length, so that stamps (and the ingest node's pairing) keep moving forward.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

from ..errors import BagError
from ..messages import profiles as P
from ..messages.conversions import rclpy_types, stamp_to_ns
from ..messages.results import (T_BERRIES, T_CLOUD, T_DETECTIONS, T_IMAGE, T_MARKERS, T_YIELD, TOPIC_BERRIES,
                                TOPIC_DETECTIONS, TOPIC_FILTERED, TOPIC_MARKERS, TOPIC_PEAKS, TOPIC_POINTS,
                                TOPIC_YIELD)
from .frame_node import TF_STATIC_QOS

#: what ``--record`` records: the contract's /grape topics (section 2)
RECORDED = {TOPIC_FILTERED: T_IMAGE, TOPIC_POINTS: T_CLOUD, TOPIC_PEAKS: T_CLOUD, TOPIC_DETECTIONS: T_DETECTIONS,
            TOPIC_BERRIES: T_BERRIES, TOPIC_MARKERS: T_MARKERS, TOPIC_YIELD: T_YIELD}
SENSOR_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
RECORD_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)


def read_bag(path):
    """(profile, [(log time ns, topic, msgtype, CDR bytes)] in log-time order, {topic: msgtype})."""
    from rosbags.highlevel import AnyReader

    from ..messages.typestore import get_typestore

    p = Path(path)
    if not p.exists():
        raise BagError("no such bag", path=p)
    try:
        with AnyReader([p], default_typestore=get_typestore()) as r:
            topics = {c.topic: c.msgtype for c in r.connections}
            profile = P.profile_from_topics(topics, p)
            msgs = [(t, c.topic, c.msgtype, bytes(raw)) for c, t, raw in r.messages()]
    except BagError:
        raise
    except Exception as exc:   # rosbags' own errors: a truncated or damaged bag
        raise BagError(f"cannot read: {type(exc).__name__}: {exc}", path=p) from None
    msgs.sort(key=lambda m: m[0])
    return profile, msgs, topics


def retime(msgs, depth_topic: str, period_ns: int):
    """New log times with each capture ``period_ns`` after the one before (the bag's own first log
    time kept): a message belongs to the depth image nearest it in log time and keeps its offset to
    it, clipped to a third of the period. Returns [(new log time, old log time, topic, msgtype,
    CDR bytes)] in the new order (:meth:`Replayer` moves the header stamps with the log times)."""
    td = np.array([t for t, topic, _, _ in msgs if topic == depth_topic], dtype=np.int64)
    if td.size == 0:
        return [(t, t, topic, mt, raw) for t, topic, mt, raw in msgs]
    out = []
    for t, topic, mt, raw in msgs:
        k = int(np.argmin(np.abs(td - t)))
        off = int(np.clip(t - td[k], -period_ns // 3, period_ns // 3))
        out.append((int(td[0]) + k * period_ns + off, t, topic, mt, raw))
    out.sort(key=lambda m: m[0])
    return out


class Replayer(Node):
    """Publishes a bag's messages (see the module docstring); ``period_s``: each capture that long
    after the one before instead of the bag's own spacing (:func:`retime`), ``on_publish(topic,
    msgtype, data)`` called after each message."""

    def __init__(self, bag, rate: float = 1.0, start: float = 0.0, loop: bool = False, clock: bool = True,
                 period_s: float | None = None, on_publish=None, **kw):
        super().__init__("replay", **kw)
        self.on_publish = on_publish   # called with (topic, msgtype, CDR bytes) after each message
        self.types = rclpy_types()
        self.profile, self.msgs, topics = read_bag(bag)
        if period_s:   # each capture period_s after the last, its header stamps moved with it
            self.msgs = [(t, topic, mt, raw if topic == P.TF_STATIC_TOPIC or t == t_old else
                          self._shifted(mt, raw, t - t_old))
                         for t, t_old, topic, mt, raw in retime(self.msgs, self.profile.depth, int(period_s * 1e9))]
        self.rate, self.loop = float(rate), bool(loop)
        t0 = self.msgs[0][0] if self.msgs else 0
        self.start_ns = t0 + int(start * 1e9)
        self.length_ns = (self.msgs[-1][0] - t0 + int((period_s or 0) * 1e9) + 1) if self.msgs else 0
        self.pubs = {}
        for topic, msgtype in topics.items():
            qos = TF_STATIC_QOS if topic == P.TF_STATIC_TOPIC else SENSOR_QOS
            self.pubs[topic] = self.create_publisher(self.types.cls(msgtype), topic, qos)
        self.clock = self.create_publisher(self.types.cls("rosgraph_msgs/msg/Clock"), "/clock", 10) if clock else None
        self.published = 0
        self.passes = 0

    def ingest_matched(self) -> bool:
        """Whether a subscriber (the ingest node) has matched this replay's depth and colour publishers."""
        prof = self.profile
        return all(self.pubs[t].get_subscription_count() > 0
                   for t in (prof.depth, prof.color_compressed, prof.color_raw) if t in self.pubs)

    def _shifted(self, msgtype: str, raw: bytes, shift_ns: int):
        """The message with its header stamp moved by ``shift_ns`` (loop passes after the first)."""
        from rclpy.serialization import deserialize_message, serialize_message

        cls = self.types.cls(msgtype)
        msg = deserialize_message(raw, cls)
        if hasattr(msg, "header"):
            s = stamp_to_ns(msg.header.stamp) + shift_ns
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(s, 10**9)
        return serialize_message(msg)

    def frame_stamps(self, tolerance_ms: float = 20.0) -> list[int]:
        """The header stamps of the bag's depth images (from ``start``) that the ingest pairs with a
        colour image (``tolerance_ms``: ``ingest.pair_tolerance_ms``): the frames the graph will answer."""
        from rclpy.serialization import deserialize_message

        prof = self.profile
        colour_topics = {t for t in (prof.color_compressed, prof.color_raw) if t}
        stamps: dict[str, list[int]] = {"d": [], "c": []}
        for t, topic, msgtype, raw in self.msgs:
            if t < self.start_ns or not (topic == prof.depth or topic in colour_topics):
                continue
            msg = deserialize_message(raw, self.types.cls(msgtype))
            stamps["d" if topic == prof.depth else "c"].append(stamp_to_ns(msg.header.stamp))
        # the ingest's own pairing (greedy nearest stamps within the tolerance), offline
        from ..core.pairing import StampPairer

        pairer = StampPairer(int(round(tolerance_ms * 1e6)))
        pairs = []
        for st, stream in sorted([(x, "a") for x in stamps["d"]] + [(x, "b") for x in stamps["c"]]):
            pairs += pairer.push(stream, st, None)
        pairs += pairer.flush()
        return sorted(p[0] for p in pairs)

    def run(self, spin=None, stop=None) -> int:
        """Publish the bag (every pass with ``loop``, until ``stop()`` is true); ``spin(timeout)`` is
        called between messages so that the caller's subscriptions keep being served. Returns the
        number of messages published."""
        import rclpy

        spin = spin or (lambda t: rclpy.spin_once(self, timeout_sec=t))
        wall0 = time.monotonic()
        shift = 0
        while True:
            for t, topic, msgtype, raw in self.msgs:
                if t < self.start_ns and not (topic == P.TF_STATIC_TOPIC and shift == 0):
                    continue
                if stop is not None and stop():
                    return self.published
                if self.rate > 0:
                    due = wall0 + (t + shift - self.start_ns) / 1e9 / self.rate
                    while (wait := due - time.monotonic()) > 0:
                        spin(min(wait, 0.05))
                else:
                    spin(0.0)
                if shift and topic == P.TF_STATIC_TOPIC:
                    continue   # latched once
                data = raw if shift == 0 else self._shifted(msgtype, raw, shift)
                if self.clock is not None:
                    c = self.types.new("rosgraph_msgs/msg/Clock")
                    c.clock.sec, c.clock.nanosec = divmod(t + shift, 10**9)
                    self.clock.publish(c)
                self.pubs[topic].publish(data)
                self.published += 1
                if self.on_publish is not None:
                    self.on_publish(topic, msgtype, data)
            self.passes += 1
            if not self.loop or (stop is not None and stop()):
                return self.published
            shift += self.length_ns


def wait_for_graph(executor, replayer: Replayer, recorder=None, timeout: float = 30.0, settle: float = 2.0) -> bool:
    """Spin ``executor`` until the ingest node has matched the replayer's publishers and, with a
    ``recorder``, the graph's last stages publish to it (:meth:`Recorder.graph_up`); then ``settle``
    seconds more, for the publishers' side of discovery (between the graph's own nodes too).
    False when ``timeout`` s passed first."""
    def up():
        return replayer.ingest_matched() and (recorder is None or recorder.graph_up())
    t_end = time.monotonic() + timeout
    while not up() and time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
    ok = up()
    t_end = time.monotonic() + settle
    while time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
    return ok


class Recorder(Node):
    """Records the ``/grape`` topics of :data:`RECORDED` into an MCAP (at each message's header
    stamp, the input's; ``out`` None: nothing written). ``answered`` holds the depth stamps that
    ``/grape/yield`` answered, ``arrivals[topic][stamp]`` the ``time.perf_counter()`` at which each
    frame's message first came."""

    def __init__(self, out, **kw):
        from ..bag.writer import OutputBagWriter

        super().__init__("record", **kw)
        self.types = rclpy_types()
        self.writer = OutputBagWriter(out, overwrite=True) if out is not None else None
        self.arrivals: dict[str, dict[int, float]] = {t: {} for t in RECORDED}
        self.counts = {t: 0 for t in RECORDED}
        self.answered: set[int] = set()
        self.last_msg = time.monotonic()
        self._subs = {topic: self.create_subscription(self.types.cls(mt), topic, self._cb(topic, mt), RECORD_QOS)
                      for topic, mt in RECORDED.items()}

    def graph_up(self) -> bool:
        """Whether the graph's first and last stages (depth_peaks, berry_model, yield) publish and
        this recorder's subscriptions have matched them (their own subscriptions exist by then: they
        are made first)."""
        return all(self._subs[t].get_publisher_count() > 0 for t in (TOPIC_FILTERED, TOPIC_BERRIES, TOPIC_YIELD))

    def _cb(self, topic: str, msgtype: str):
        def cb(msg):
            if hasattr(msg, "header"):
                stamp = stamp_to_ns(msg.header.stamp)
            elif getattr(msg, "markers", None):
                stamp = stamp_to_ns(msg.markers[0].header.stamp)
            else:
                stamp = self.get_clock().now().nanoseconds
            self.arrivals[topic].setdefault(stamp, time.perf_counter())
            if self.writer is not None:
                self.writer.write(topic, msgtype, msg, stamp)
            self.counts[topic] += 1
            self.last_msg = time.monotonic()
            if topic == TOPIC_YIELD:
                self.answered.add(stamp)
        return cb

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()
