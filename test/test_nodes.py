"""Node parameters: declared from the one schema, refused with the reason at start and on change."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "note10_field.mcap"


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


def test_ingest_takes_a_calibration_file_over_the_topics(tmp_path, dds_environ):
    import rclpy
    from rclpy.parameter import Parameter

    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.core.types import Calibration
    from grape_yield_ros.ros.ingest_node import IngestNode

    cal = next(iter(FrameReader(SAMPLE))).calibration
    T = cal.T + np.array([0.001, 0.0, 0.0])
    Calibration(cal.color, cal.depth, cal.R, T).to_yaml(tmp_path / "calib.yaml")
    rclpy.init()
    try:
        node = IngestNode(parameter_overrides=[Parameter("calibration_file", value=str(tmp_path / "calib.yaml"))])
        np.testing.assert_array_equal(node.assembler.calibration.T, T)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_ingest_refuses_a_calibration_file_it_cannot_read(dds_env, tmp_path):
    r = subprocess.run([sys.executable, "-m", "grape_yield_ros.ros.ingest_node", "--ros-args", "-p",
                        f"calibration_file:={tmp_path / 'none.yaml'}"], env=dds_env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "none.yaml" in r.stderr + r.stdout and "Traceback" not in r.stderr
