"""Base of the nodes that consume sensor frames (colour + depth + calibration).

It subscribes to one profile's topics (contract section 1), feeds every message to the
same :class:`~grape_yield_ros.messages.assembler.FrameAssembler` the bag reader uses, and
hands each completed :class:`~grape_yield_ros.core.types.Frame` to ``on_frame``. Image
streams use sensor-data QoS, ``/tf_static`` transient-local; a bad message is logged
and dropped, never fatal.
"""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data)

from ..messages import profiles as P
from ..messages.assembler import FrameAssembler
from ..core.params import IngestParams
from ..errors import GrapeYieldError
from ..messages.conversions import rclpy_types
from .params import NodeParams

TF_STATIC_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
# ingest.live_reliable: every image of a reliable camera publisher, also over UDP (other hosts, no SHM)
CAMERA_RELIABLE_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
RESULT_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


class FrameNode(Node):
    """A node fed with Frames. Subclasses implement ``on_frame(frame)``.

    Parameter ``profile`` (``note10`` or ``azure_kinect``) picks the input topics;
    ``calibration_file`` (read-only; a calibration YAML from ``calibrate``, contract s.6) wins over
    the camera_info and ``/tf_static`` topics, as ``process --calibration`` does; ``sections`` are
    the stage parameter sections (schema) the node declares, always with ``ingest``;
    ``self.cfg.params`` holds their validated values.
    """

    def __init__(self, name: str, sections: tuple = (), **kw):
        super().__init__(name, **kw)
        self.cfg = NodeParams(self, (IngestParams,) + tuple(s for s in sections if s is not IngestParams),
                              on_change=self._params_changed)
        profile = self.declare_parameter("profile", "note10").value
        try:
            self.profile = P.get_profile(profile)
        except GrapeYieldError as exc:
            self.get_logger().fatal(str(exc))
            raise
        calib_file = self.declare_parameter(
            "calibration_file", "", ParameterDescriptor(
                description="calibration YAML (contract s.6) that wins over camera_info and /tf_static; "
                            "empty: from the topics", read_only=True)).value
        calibration = None
        if calib_file:
            from ..core.types import Calibration
            try:
                calibration = Calibration.from_yaml(calib_file)
            except (GrapeYieldError, OSError) as exc:
                self.get_logger().fatal(f"calibration_file {calib_file!r}: {exc}")
                raise GrapeYieldError(f"calibration_file {calib_file!r}: {exc}") from None
            self.get_logger().info(f"calibration from {calib_file}")
        self.types = rclpy_types()
        self.assembler = FrameAssembler(self.profile, self.cfg.params.ingest, where=f"node {name}",
                                        source=f"ros:{self.get_fully_qualified_name()}", calibration=calibration)
        topics = self.profile.topics()
        self._subs = []
        camera_qos = CAMERA_RELIABLE_QOS if self.cfg.params.ingest.live_reliable else qos_profile_sensor_data
        for topic in self.assembler.topics:
            msgtype = topics.get(topic)
            if msgtype is None:
                continue
            cls = self.types.cls(msgtype)
            qos = TF_STATIC_QOS if topic == P.TF_STATIC_TOPIC else camera_qos
            self._subs.append(self.create_subscription(cls, topic, self._callback(topic), qos))
        self._last_msg_ns = 0
        # runs only while a pair waits (an idle 10 ms timer costs the executor a wake-up each time)
        self._settle_timer = self.create_timer(0.01, self._settle)
        self._settle_timer.cancel()
        self.get_logger().info(f"profile {self.profile.name}: listening on {len(self._subs)} topics")

    def _settle(self) -> None:
        wait_ms = self.cfg.params.ingest.live_settle_ms
        if not wait_ms or not self.assembler.pending:
            self._settle_timer.cancel()
            return
        if (self.get_clock().now().nanoseconds - self._last_msg_ns) * 1e-6 < wait_ms:
            return
        try:
            frames = self.assembler.settle()
        except GrapeYieldError as exc:
            self.get_logger().error(str(exc), throttle_duration_sec=5.0)
            return
        self._handle(frames)

    def _callback(self, topic: str):
        def cb(msg):
            now = self.get_clock().now().nanoseconds
            self._last_msg_ns = now
            try:
                frames = self.assembler.push(topic, msg, now)
                if self.cfg.params.ingest.live_commit_ahead and self.assembler.pending:
                    frames += self.assembler.commit_ahead()
                if self.assembler.pending and self._settle_timer.is_canceled():
                    self._settle_timer.reset()
            except GrapeYieldError as exc:
                self.get_logger().error(f"{topic}: {exc}", throttle_duration_sec=5.0)
                return
            self._handle(frames)
        return cb

    def _handle(self, frames) -> None:
        for frame in frames:
            try:
                self.on_frame(frame)
            except GrapeYieldError as exc:
                self.get_logger().error(f"frame at {frame.stamp_ns} dropped: {exc}")

    def _params_changed(self, params) -> None:
        if hasattr(self, "assembler"):
            self.assembler.params = params.ingest

    def on_frame(self, frame) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


def final_log(node, text: str) -> None:
    """Log ``text`` while the node is destroyed: through its logger (and /rosout) while the context is
    valid, else straight to stderr (after Ctrl-C, rclpy has already shut the context down)."""
    if node.context.ok():
        node.get_logger().info(text)
    else:
        import sys
        print(f"[INFO] [{node.get_fully_qualified_name().lstrip('/').replace('/', '.')}]: {text}", file=sys.stderr)


#: seconds the nodes' teardown may take before the process writes its stacks and exits (status 1)
TEARDOWN_LIMIT_S = 8.0


def quiet_teardown() -> None:
    """Ignore further Ctrl-C and SIGTERM while the nodes are destroyed: rclpy's handler shuts the
    context down (destroying its nodes) and then hands the signal on to Python, whose
    KeyboardInterrupt, or a second signal (the terminal's and the graph's stop), would otherwise
    land inside ``destroy_node``. A teardown stuck longer than ``TEARDOWN_LIMIT_S`` (in DDS, say)
    makes the process write every thread's stack to stderr and exit with status 1 (faulthandler's
    watchdog), instead of ignoring the signals for ever."""
    import faulthandler
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)


def dump_stacks_on_sigusr1() -> None:
    """SIGUSR1 makes this process write every thread's Python stack to stderr (faulthandler) and go
    on: what ``graph.stop`` asks of a node that has not stopped after Ctrl-C, so its log says where."""
    import faulthandler
    import signal

    if hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, all_threads=True)


def freeze_startup_objects() -> None:
    """Collect, then take every object alive now (the imported modules, the compiled kernels, the
    nodes just built) out of the cyclic garbage collector's reach (``gc.freeze``). A full
    collection otherwise walks them all, a long pause wherever it falls in a frame; after this it
    walks only what the frames made since."""
    import gc

    gc.collect()
    gc.freeze()


#: the longest an executor waits before it looks again whether the context was shut down (s)
SHUTDOWN_POLL_S = 0.5


def spin_until_shutdown(executor, *nodes) -> None:
    """Spin ``nodes`` (added here) and whatever ``executor`` holds until the context is shut down
    (Ctrl-C, SIGTERM). The caller makes the executor before its nodes (see :func:`spin_node`). Each
    wait ends after at most ``SHUTDOWN_POLL_S``, so a stop request that lands between two waits
    (rclpy's signal handler wakes only a wait in progress) still ends the spin."""
    import rclpy

    for node in nodes:
        executor.add_node(node)
    while rclpy.ok():
        executor.spin_once(timeout_sec=SHUTDOWN_POLL_S)


def spin_node(factory, args=None) -> int:
    """Init rclpy, build the node with ``factory()``, spin until Ctrl-C / shutdown.

    Exit status 0, or 2 when the node refused its configuration (a bad parameter value).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from ..allocator import keep_frame_buffers
    from ..errors import GrapeYieldError
    from .dds import apply_loopback_env

    apply_loopback_env()  # DDS on this machine unless the user chose their own set-up
    dump_stacks_on_sigusr1()
    keep_frame_buffers()
    rclpy.init(args=args)
    node = None
    try:
        # the executor first: made after a Ctrl-C during the node's (or the collector's) start-up has
        # shut the context down, it fails half-built, and its finaliser prints a traceback
        ex = SingleThreadedExecutor()
        node = factory()
        freeze_startup_objects()
        spin_until_shutdown(ex, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except GrapeYieldError:
        return 2  # already logged by the node, naming the bad value
    except Exception:
        # Ctrl-C while the node is still being built: rclpy's handler shuts the context down under the
        # constructor (RCLError "context is invalid"), a normal stop; anything else goes on up
        if rclpy.ok():
            raise
    finally:
        quiet_teardown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
