"""Graph probe for tests: ``python graph_probe.py TIMEOUT_S [NAME_SUBSTRING]``.

Joins the ROS graph (DDS settings from the environment), waits until a node other than itself
appears (whose name contains NAME_SUBSTRING, when given) or TIMEOUT_S passes, and prints one JSON line
``{"nodes": ["/ns/name", ...], "waited_s": s}``. Exit status 0 when such a node was seen, else 1.
"""

from __future__ import annotations

import json
import sys
import time


def main() -> int:
    timeout = float(sys.argv[1])
    want = sys.argv[2] if len(sys.argv) > 2 else ""
    import rclpy
    from rclpy.node import Node

    rclpy.init()
    node = Node("grape_yield_graph_probe")
    t0 = time.monotonic()
    seen: list[str] = []
    try:
        while time.monotonic() - t0 < timeout:
            rclpy.spin_once(node, timeout_sec=0.05)
            seen = sorted(f"{ns.rstrip('/')}/{name}" for name, ns in node.get_node_names_and_namespaces()
                          if name != node.get_name())
            if any(want in n for n in seen):
                break
        ok = any(want in n for n in seen)
        print(json.dumps({"nodes": seen, "waited_s": round(time.monotonic() - t0, 3)}), flush=True)
        return 0 if ok else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
