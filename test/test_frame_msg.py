"""grape_yield_msgs/Frame: a Frame survives the message (both backends, through CDR) unchanged."""

from pathlib import Path

import numpy as np
import pytest

BAGS = Path(__file__).resolve().parents[1] / "bags"


@pytest.mark.parametrize("bag", ["note10_field.mcap", "azure_kinect_field.mcap"])
@pytest.mark.parametrize("backend", ["rclpy", "rosbags"])
def test_frame_round_trip_is_exact(bag, backend):
    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.messages.conversions import rclpy_types, rosbags_types
    from grape_yield_ros.messages.frame import T_FRAME, FrameDecoder, frame_to_msg

    types = rclpy_types() if backend == "rclpy" else rosbags_types()
    decode = FrameDecoder()
    frames = list(FrameReader(BAGS / bag))[:2]
    got = []
    for f in frames:
        msg = frame_to_msg(types, f)
        if backend == "rclpy":
            from rclpy.serialization import deserialize_message, serialize_message
            msg = deserialize_message(serialize_message(msg), types.cls(T_FRAME))
        else:
            ts = types.typestore
            msg = ts.deserialize_cdr(ts.serialize_cdr(msg, T_FRAME), T_FRAME)
        g = decode(msg)
        got.append(g)
        assert np.array_equal(g.depth_m, f.depth_m, equal_nan=True) and g.depth_m.dtype == np.float32
        for name in ("confidence", "ir", "color"):
            a, b = getattr(g, name), getattr(f, name)
            assert (a is None) == (b is None), name
            if b is not None:
                assert a.dtype == b.dtype and np.array_equal(a, b), name
        assert g.color_compressed == f.color_compressed and g.color_format == f.color_format
        assert g.calibration.to_dict() == f.calibration.to_dict()
        assert g.extras == f.extras
        for name in ("index", "stamp_ns", "color_stamp_ns", "profile", "depth_frame_id", "color_frame_id", "source"):
            assert getattr(g, name) == getattr(f, name), name
    # one Calibration object while it stays the same (stages cache their tables per calibration)
    assert got[0].calibration is got[1].calibration


def test_frame_decoder_refuses_depth_that_is_not_metres():
    from grape_yield_ros.errors import ConversionError
    from grape_yield_ros.messages.conversions import numpy_to_image, rosbags_types
    from grape_yield_ros.messages.frame import FrameDecoder

    t = rosbags_types()
    msg = t.new("grape_yield_msgs/msg/Frame", depth=numpy_to_image(t, np.ones((4, 4), np.uint16), "16UC1"))
    with pytest.raises(ConversionError, match="32FC1"):
        FrameDecoder()(msg)


def test_frame_meta_carries_the_frame_without_its_images():
    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.messages.conversions import rosbags_types
    from grape_yield_ros.messages.frame import T_FRAME, FrameDecoder, frame_to_msg

    t = rosbags_types()
    f = next(iter(FrameReader(BAGS / "note10_field.mcap")))
    full = t.typestore.serialize_cdr(frame_to_msg(t, f), T_FRAME)
    raw = t.typestore.serialize_cdr(frame_to_msg(t, f, images=False), T_FRAME)
    assert len(raw) < 10_000 < 1_000_000 < len(full)
    g = FrameDecoder()(t.typestore.deserialize_cdr(raw, T_FRAME))
    assert g.depth_m.shape == (0, 0) and g.confidence is None and g.color_compressed is None and g.color is None
    assert g.calibration.to_dict() == f.calibration.to_dict()
    assert (g.index, g.stamp_ns, g.color_stamp_ns, g.color_frame_id) == (f.index, f.stamp_ns, f.color_stamp_ns,
                                                                         f.color_frame_id)
