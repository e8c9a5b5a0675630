"""``graph --foxglove [PORT]``: the ``/grape`` topics, live, over the Foxglove WebSocket protocol.

A node subscribes to each contract topic as serialised data and logs the CDR bytes unchanged on a
foxglove-sdk channel whose schema is the message's ``ros2msg`` definition (the text that
``output.mcap`` carries), so Foxglove decodes and draws the cloud, the spheres and the counts as
for a ROS bag. The server binds to 127.0.0.1 unless a host is given (``--foxglove-host``): a
vineyard rover's network is not the place for an open port by default.
"""

from __future__ import annotations

from rclpy.node import Node

from ..errors import GrapeYieldError
from ..messages.conversions import rclpy_types
from ..messages.typestore import get_typestore
from .replay import RECORD_QOS, RECORDED


class FoxgloveBridge(Node):
    """Serves ``topics`` (default: the recorded contract topics) on ``host:port`` (0: any free port;
    the bound one is ``self.port``)."""

    def __init__(self, port: int = 8765, host: str = "127.0.0.1", topics: dict | None = None, **kw):
        try:
            import foxglove
        except ImportError:
            raise GrapeYieldError("--foxglove needs the foxglove-sdk package (pip install foxglove-sdk)") from None
        super().__init__("foxglove_bridge", **kw)
        try:
            self.server = foxglove.start_server(name="grape_yield_ros", host=host, port=int(port))
        except Exception as exc:   # the port is taken, the host is not this machine's
            raise GrapeYieldError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.port = self.server.port
        ts, types = get_typestore(), rclpy_types()
        self.channels = {}
        self.counts = {}
        for topic, msgtype in (topics or RECORDED).items():
            text, _ = ts.generate_msgdef(msgtype, ros_version=2)
            ch = foxglove.Channel(topic, message_encoding="cdr",
                                  schema=foxglove.Schema(name=msgtype, encoding="ros2msg", data=text.encode()))
            self.channels[topic] = ch
            self.counts[topic] = 0
            self.create_subscription(types.cls(msgtype), topic, self._cb(topic, ch), RECORD_QOS, raw=True)
        self.get_logger().info(f"Foxglove WebSocket on ws://{host}:{self.port} ({len(self.channels)} topics)")

    def _cb(self, topic: str, ch):
        def cb(data: bytes):
            ch.log(bytes(data), log_time=self.get_clock().now().nanoseconds)
            self.counts[topic] += 1
        return cb

    def destroy_node(self):
        self.server.stop()
        return super().destroy_node()


def main(argv=None) -> int:
    """``python -m grape_yield_ros.ros.foxglove_bridge [PORT [HOST]]`` (``graph --processes --foxglove``)."""
    import sys

    from .frame_node import spin_node

    argv = list(sys.argv[1:] if argv is None else argv)
    ros = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    pos = argv[:ros]
    port = int(pos[0]) if pos else 8765
    host = pos[1] if len(pos) > 1 else "127.0.0.1"
    return spin_node(lambda: FoxgloveBridge(port, host), ["foxglove_bridge"] + argv[ros:])


if __name__ == "__main__":
    import sys
    sys.exit(main())
