"""Node parameters: declared from the one schema, refused with the reason at start and on change."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("node,arg,needle", [
    ("depth_peaks", "depth_filter.confidence_threshold:=1.5", "float in [0.0, 1.0]"),
    ("depth_peaks", "depth_filter.confidence_threshold:=high", "'high'"),
    ("ingest", "profile:=kinect", "unknown sensor profile 'kinect'"),
    ("snapping", "detector:=both", "'both'"),
])
def test_node_refuses_bad_parameter_at_start_naming_it(dds_env, node, arg, needle):
    r = subprocess.run([sys.executable, "-m", f"grape_yield_ros.ros.{node}_node", "--ros-args", "-p", arg],
                       env=dds_env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert needle in r.stderr + r.stdout and "Traceback" not in r.stderr


def test_parameter_change_validated_by_schema(dds_environ):
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from grape_yield_ros.core.params import DepthFilterParams
    from grape_yield_ros.ros.params import NodeParams

    rclpy.init()
    try:
        node = Node("params_test")
        seen = []
        cfg = NodeParams(node, (DepthFilterParams,), on_change=seen.append)
        d = node.describe_parameter("depth_filter.confidence_threshold")
        assert "50%" in d.description and d.floating_point_range[0].to_value == 1.0
        bad = node.set_parameters([Parameter("depth_filter.max_depth_m", value=-1.0)])[0]
        assert not bad.successful and "depth_filter.max_depth_m" in bad.reason
        ok = node.set_parameters([Parameter("depth_filter.confidence_threshold", value=0.7)])[0]
        assert ok.successful and cfg.params.depth_filter.confidence_threshold == 0.7 and len(seen) == 1
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
