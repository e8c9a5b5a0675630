"""Graph test: points_node over real DDS gives the same cloud as the offline path."""

import subprocess
import sys
import time

import numpy as np
import pytest

from synthbag import write_note10_bag


def _bag_messages(path):
    from rosbags.highlevel import AnyReader

    from grape_yield_ros.messages.typestore import get_typestore

    ts = get_typestore()
    with AnyReader([path], default_typestore=ts) as r:
        return [(c.topic, c.msgtype, ts.deserialize_cdr(raw, c.msgtype)) for c, _, raw in r.messages()]


def test_points_node_matches_offline_cloud(tmp_path, dds_environ, dds_env):
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data

    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.core.depth_filter import filter_frame
    from grape_yield_ros.core.params import PipelineParams
    from grape_yield_ros.core.pipeline import frame_cloud
    from grape_yield_ros.core.registration import Registration
    from grape_yield_ros.messages.conversions import cloud_to_array, convert_message, rclpy_types
    from grape_yield_ros.ros.frame_node import RESULT_QOS, TF_STATIC_QOS

    bag = tmp_path / "grid.mcap"
    write_note10_bag(bag, frames=2)
    # offline reference
    p = PipelineParams.defaults()
    frames = list(FrameReader(bag))
    ref = []
    for f in frames:
        d = filter_frame(f, p.depth_filter)
        ref.append(frame_cloud(f, d, Registration(f.calibration, p.registration)))

    node_proc = subprocess.Popen([sys.executable, "-m", "grape_yield_ros.ros.points_node"], env=dds_env,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = Node("points_node_test")
    try:
        types = rclpy_types()
        got = {}
        node.create_subscription(types.cls("sensor_msgs/msg/PointCloud2"), "/grape/points",
                                 lambda m: got.setdefault(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m),
                                 RESULT_QOS)
        pubs = {}
        msgs = _bag_messages(bag)
        for topic, msgtype, _ in msgs:
            if topic not in pubs:
                qos = TF_STATIC_QOS if topic == "/tf_static" else qos_profile_sensor_data
                pubs[topic] = node.create_publisher(types.cls(msgtype), topic, qos)
        # wait until the node has subscribed to the depth topic
        t0 = time.monotonic()
        while node.count_subscribers("/note10/depth/image_raw") == 0 or node.count_publishers("/grape/points") == 0:
            rclpy.spin_once(node, timeout_sec=0.1)
            assert time.monotonic() - t0 < 30, "points_node did not come up"
        time.sleep(0.5)
        for topic, msgtype, msg in msgs:
            pubs[topic].publish(convert_message(msg, msgtype, types))
            rclpy.spin_once(node, timeout_sec=0.02)
        t0 = time.monotonic()
        while len(got) < len(frames) and time.monotonic() - t0 < 20:
            rclpy.spin_once(node, timeout_sec=0.1)
        assert sorted(got) == [f.stamp_ns for f in frames]
        for f, (pts, cols) in zip(frames, ref):
            arr = cloud_to_array(got[f.stamp_ns])
            live = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
            assert got[f.stamp_ns].header.frame_id == f.depth_frame_id
            np.testing.assert_array_equal(live, pts)  # the same numbers as offline
            assert len(live) > 10000
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        node_proc.terminate()
        try:
            out, _ = node_proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            node_proc.kill()
            out, _ = node_proc.communicate()
    assert "Traceback" not in out, out


@pytest.mark.parametrize("arg,needle", [("depth_filter.confidence_threshold:=1.5", "float in [0.0, 1.0]"),
                                        ("depth_filter.confidence_threshold:=high", "'high'"),
                                        ("profile:=kinect", "unknown sensor profile 'kinect'")])
def test_node_refuses_bad_parameter_at_start_naming_it(dds_env, arg, needle):
    r = subprocess.run([sys.executable, "-m", "grape_yield_ros.ros.points_node", "--ros-args", "-p", arg],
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
