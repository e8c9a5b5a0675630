"""Peer process of test_interfaces.py: publishes (``pub``) or receives (``sub``) one message of each
project interface type over DDS and reports, as one JSON line on stdout, the field values and the
RIHS01 type hash rclpy reports for each topic's publisher.

Run with the DDS environment already set (the test passes ``dds_env``). ``pub`` keeps serving
(transient-local, reliable) until its stdin closes; ``sub`` exits once it has every message and has
discovered every remote publisher, or after its timeout.
"""

from __future__ import annotations

import array
import json
import math
import sys
import time

TOPIC_PREFIX = "/grape_yield_interfaces_test/"


def samples() -> dict:
    """``{"pkg/msg/Name": message}``: one message of each type, every field set to a non-default value."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Quaternion, Transform, TransformStamped, Vector3
    from grape_yield_msgs.msg import Berry, BerryArray, BerryDetection, BerryDetectionArray, YieldEstimate
    from std_msgs.msg import Header
    from tf2_msgs.msg import TFMessage

    depth_hdr = Header(stamp=Time(sec=1_700_000_123, nanosec=456_789_012), frame_id="note10_depth_optical_frame")
    color_hdr = Header(stamp=Time(sec=1_700_000_123, nanosec=456_000_000), frame_id="note10_color_optical_frame")
    b1 = Berry(id=7, centre=Point(x=0.0123, y=-0.0456, z=0.6543), radius=0.0085, radius_rgb=math.nan,
               u=2016.5, v=1511.25, score=0.875, source=Berry.SOURCE_FUSED)
    b2 = Berry(id=4_000_000_001, centre=Point(x=-0.1, y=0.2, z=1.25), radius=0.0061, radius_rgb=0.0059,
               u=12.0, v=3023.75, score=0.5, source=Berry.SOURCE_PEAK)
    d1 = BerryDetection(u=100.5, v=200.25, width=40.0, height=38.5, score=0.93, class_id=BerryDetection.CLASS_BERRY)
    d2 = BerryDetection(u=2000.0, v=1500.0, width=900.0, height=1400.0, score=0.61,
                        class_id=BerryDetection.CLASS_BUNCH)
    yld = YieldEstimate(header=depth_hdr, frame=12, berry_count=2, mean_radius=0.0073,
                        volume=4.1234567890123e-6, mass=4.3296296284629e-3,
                        radius_histogram_edges=array.array("f", [0.004, 0.006, 0.008, 0.010]),
                        radius_histogram_counts=array.array("I", [0, 1, 1]))
    tf = TransformStamped(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="note10_color_optical_frame"),
                          child_frame_id="note10_depth_optical_frame",
                          transform=Transform(translation=Vector3(x=0.0112, y=-0.0021, z=0.0003),
                                              rotation=Quaternion(x=0.001, y=-0.002, z=0.7071, w=0.70710678)))
    return {
        "grape_yield_msgs/msg/Berry": b1,
        "grape_yield_msgs/msg/BerryArray": BerryArray(header=depth_hdr, berries=[b1, b2]),
        "grape_yield_msgs/msg/BerryDetection": d1,
        "grape_yield_msgs/msg/BerryDetectionArray": BerryDetectionArray(
            header=color_hdr, image_width=4032, image_height=3024, detections=[d1, d2]),
        "grape_yield_msgs/msg/YieldEstimate": yld,
        "tf2_msgs/msg/TFMessage": TFMessage(transforms=[tf]),
    }


def to_plain(msg):
    """A message as nested dicts/lists of Python scalars (NaN kept)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: to_plain(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, (list, tuple, array.array)):
        return [to_plain(x) for x in msg]
    if hasattr(msg, "tolist"):  # numpy arrays (fixed-size fields)
        return msg.tolist()
    return msg


def topic(name: str) -> str:
    return TOPIC_PREFIX + name.replace("/msg/", "_")


def type_hashes(node, names, *, remote_only: bool) -> dict:
    """``{type: "RIHS01_..."}`` from the publishers rclpy sees on each topic (own node excluded if remote_only)."""
    out = {}
    for name in names:
        for info in node.get_publishers_info_by_topic(topic(name)):
            if remote_only and info.node_name == node.get_name():
                continue
            out[name] = {"type": info.topic_type, "hash": str(info.topic_type_hash)}
    return out


def main() -> int:
    mode = sys.argv[1]
    timeout = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    msgs = samples()
    rclpy.init()
    node = Node(f"interfaces_{mode}")
    try:
        if mode == "pub":
            pubs = {name: node.create_publisher(type(m), topic(name), qos) for name, m in msgs.items()}
            for name, m in msgs.items():
                pubs[name].publish(m)
            print(json.dumps({"sent": {n: to_plain(m) for n, m in msgs.items()},
                              "hashes": type_hashes(node, msgs, remote_only=False)}), flush=True)
            sys.stdin.read()  # serve (transient local) until the test closes our stdin
            return 0
        got = {}
        for name, m in msgs.items():
            node.create_subscription(type(m), topic(name), lambda x, n=name: got.setdefault(n, to_plain(x)), qos)
        deadline = time.monotonic() + timeout
        hashes = {}
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            hashes = type_hashes(node, msgs, remote_only=True)
            if len(got) == len(msgs) and len(hashes) == len(msgs):
                break
        print(json.dumps({"received": got, "hashes": hashes}), flush=True)
        return 0 if len(got) == len(msgs) else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
