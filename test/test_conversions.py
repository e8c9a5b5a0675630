"""numpy <-> message conversions, on rosbags objects and on rclpy messages."""

from __future__ import annotations

import array

import numpy as np
import pytest

from grape_yield_ros.core.types import CameraModel
from grape_yield_ros.errors import CalibrationError, ConversionError
from grape_yield_ros.messages import conversions as cv

BACKENDS = ["rosbags", "rclpy"]


def _types(name):
    if name == "rclpy":
        pytest.importorskip("sensor_msgs.msg")
        return cv.rclpy_types()
    return cv.rosbags_types()


def _random_image(rng, enc, h=5, w=7):
    dt, ch = cv.IMAGE_ENCODINGS[enc]
    shape = (h, w) if ch == 1 else (h, w, ch)
    if dt.kind == "f":
        return rng.normal(size=shape).astype(dt)
    info = np.iinfo(dt)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dt)


def _raw_image_msg(types, arr, enc, step, big):
    """An Image built by hand (not by numpy_to_image): rows padded with 0xAB, explicit byte order."""
    dt = arr.dtype
    h, w = arr.shape[:2]
    row = np.ascontiguousarray(arr, dtype=dt.newbyteorder(">" if big else "<")).reshape(h, -1).view(np.uint8)
    raw = np.full((h, step), 0xAB, np.uint8)
    raw[:, : row.shape[1]] = row
    return types.new("sensor_msgs/msg/Image", header=cv.make_header(types, 5, "cam"), height=h, width=w,
                     encoding=enc, is_bigendian=int(big), step=step, data=raw.reshape(-1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_encoding_padded_step_and_byte_order(backend):
    types = _types(backend)
    rng = np.random.default_rng(1)
    for enc, (dt, ch) in cv.IMAGE_ENCODINGS.items():
        arr = _random_image(rng, enc)
        px = dt.itemsize * ch
        for pad in (0, 3, 8):  # 3: a step that is not a multiple of the element size
            for big in (False, True):
                msg = _raw_image_msg(types, arr, enc, 7 * px + pad, big)
                out = cv.image_to_numpy(msg)
                assert out.dtype == dt and out.dtype.isnative, (enc, pad, big)
                assert out.shape == arr.shape
                np.testing.assert_array_equal(out, arr, err_msg=f"{enc} pad={pad} big={big}")
                # and our builder writes the same bytes as the hand-built message
                built = cv.numpy_to_image(types, arr, enc, stamp_ns=5, frame_id="cam", step=7 * px + pad,
                                          is_bigendian=big)
                a = cv.u8_view(built.data).reshape(5, -1)[:, : 7 * px]
                b = cv.u8_view(msg.data).reshape(5, -1)[:, : 7 * px]
                np.testing.assert_array_equal(a, b)
                assert int(built.step) == 7 * px + pad and bool(built.is_bigendian) == big


def test_image_reading_is_zero_copy_when_unpadded():
    img = np.zeros((3024, 4032, 3), np.uint8)
    img[::97, ::89] = (7, 200, 31)
    msg = cv.numpy_to_image(None, img, "bgr8")
    assert np.shares_memory(cv.u8_view(msg.data), img)  # building did not copy the 36 MB either
    out = cv.image_to_numpy(msg)
    assert np.shares_memory(out, img)
    assert out.shape == img.shape and np.array_equal(out, img)
    copied = cv.image_to_numpy(msg, copy=True)
    assert not np.shares_memory(copied, img)


def test_rclpy_image_data_is_array_of_bytes():
    types = _types("rclpy")
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    msg = cv.numpy_to_image(types, depth, "16UC1", stamp_ns=1_500_000_000, frame_id="d")
    assert type(msg).__module__.startswith("sensor_msgs.msg")
    assert isinstance(msg.data, array.array) and msg.data.typecode == "B"
    assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 500_000_000
    np.testing.assert_array_equal(cv.image_to_numpy(msg), depth)


def test_bad_image_input_names_field_and_values():
    ok = cv.numpy_to_image(None, np.zeros((4, 6), np.uint16), "16UC1")
    bad_enc = cv.rosbags_types().new("sensor_msgs/msg/Image", height=4, width=6, encoding="16UC7", step=12,
                                     data=np.zeros(48, np.uint8))
    with pytest.raises(ConversionError) as e:
        cv.image_to_numpy(bad_enc)
    assert e.value.field == "encoding" and e.value.value == "16UC7" and "16UC7" in str(e.value)

    short = cv.rosbags_types().new("sensor_msgs/msg/Image", height=4, width=6, encoding="16UC1", step=12,
                                   data=np.zeros(47, np.uint8))
    with pytest.raises(ConversionError) as e:
        cv.image_to_numpy(short)
    assert e.value.field == "data" and e.value.value == 47 and "47" in str(e.value) and "12" in str(e.value)

    narrow = cv.rosbags_types().new("sensor_msgs/msg/Image", height=4, width=6, encoding="16UC1", step=11,
                                    data=np.zeros(44, np.uint8))
    with pytest.raises(ConversionError) as e:
        cv.image_to_numpy(narrow)
    assert e.value.field == "step" and e.value.value == 11 and "11" in str(e.value)

    with pytest.raises(ConversionError) as e:
        cv.numpy_to_image(None, np.zeros((4, 6), np.float32), "16UC1")
    assert e.value.field == "encoding"
    with pytest.raises(ConversionError) as e:
        cv.numpy_to_image(None, np.zeros((4, 6), np.uint16), "16UC1", step=10)
    assert e.value.field == "step"
    assert cv.image_to_numpy(ok).shape == (4, 6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_colour_encodings_to_bgr(backend):
    types = _types(backend)
    bgr = np.random.default_rng(3).integers(0, 255, (6, 9, 3), dtype=np.uint8)
    for enc in ("bgr8", "bgra8", "rgb8", "rgba8"):
        msg = cv.bgr_to_image(types, bgr, enc)
        assert msg.encoding == enc
        np.testing.assert_array_equal(cv.image_to_bgr(msg), bgr)
    bgra = cv.image_to_numpy(cv.bgr_to_image(types, bgr, "bgra8"))
    assert (bgra[..., 3] == 255).all()
    with pytest.raises(ConversionError) as e:
        cv.image_to_bgr(cv.numpy_to_image(types, np.zeros((2, 2), np.float32), "32FC1"))
    assert e.value.field == "encoding"


@pytest.mark.parametrize("backend", BACKENDS)
def test_compressed_image(backend):
    from grape_yield_ros.core.image import encode_jpeg

    types = _types(backend)
    rng = np.random.default_rng(4)
    img = cv2_blur(rng.integers(0, 255, (96, 130, 3), dtype=np.uint8))
    jpeg = encode_jpeg(img, 92)
    msg = cv.bytes_to_compressed(types, jpeg, "jpeg", stamp_ns=42, frame_id="c")
    assert cv.compressed_bytes(msg) == jpeg
    assert cv.compressed_format(msg) == "jpeg"
    full = cv.compressed_to_numpy(msg)
    assert full.shape == img.shape and np.abs(full.astype(int) - img).mean() < 6
    half = cv.compressed_to_numpy(msg, reduction=2)
    assert half.shape == (48, 65, 3)
    eighth = cv.compressed_to_numpy(msg, reduction=8)
    assert eighth.shape == (12, 17, 3)
    png = cv.numpy_to_compressed(types, img, "png")
    assert cv.compressed_format(png) == "png"
    np.testing.assert_array_equal(cv.compressed_to_numpy(png), img)  # PNG is lossless
    # image_transport style format strings and a missing format are understood too
    odd = cv.bytes_to_compressed(types, jpeg, "jpeg", stamp_ns=1)
    odd.format = "bgr8; jpeg compressed bgr8"
    assert cv.compressed_format(odd) == "jpeg"
    odd.format = ""
    assert cv.compressed_format(odd) == "jpeg"
    with pytest.raises(ConversionError) as e:
        cv.compressed_to_numpy(cv.bytes_to_compressed(types, b"\x00\x01garbage", "jpeg"))
    assert e.value.field == "data"


def cv2_blur(img):
    import cv2

    return cv2.GaussianBlur(img, (7, 7), 2)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("model,D", [("plumb_bob", [0.1, -0.2, 0.001, -0.002, 0.05]),
                                     ("rational_polynomial", [0.11, -0.21, 0.0011, -0.0021, 0.051, 0.3, -0.01, 0.002])])
def test_camera_info_round_trip(backend, model, D):
    types = _types(backend)
    K = np.array([[3001.25, 0.5, 2015.75], [0, 2999.5, 1511.25], [0, 0, 1]])
    cam = CameraModel(4032, 3024, K, np.array(D), model)
    msg = cv.model_to_camera_info(types, cam, stamp_ns=7, frame_id="note10_color_optical_frame")
    assert msg.distortion_model == model and len(msg.d) == len(D)
    np.testing.assert_array_equal(np.asarray(msg.p, float).reshape(3, 4)[:, :3], K)
    back = cv.camera_info_to_model(msg)
    assert (back.width, back.height, back.model) == (4032, 3024, model)
    np.testing.assert_array_equal(back.K, K)
    np.testing.assert_array_equal(back.D, np.array(D))


def test_camera_info_defaults_and_errors():
    t = cv.rosbags_types()
    K = np.array([500.0, 0, 320, 0, 500, 240, 0, 0, 1])
    no_d = t.new("sensor_msgs/msg/CameraInfo", width=640, height=480, k=K)
    cam = cv.camera_info_to_model(no_d)
    assert cam.model == "plumb_bob" and cam.D.shape == (5,) and not cam.has_distortion
    with pytest.raises(CalibrationError, match="all zero"):
        cv.camera_info_to_model(t.new("sensor_msgs/msg/CameraInfo", width=640, height=480))
    with pytest.raises(CalibrationError, match="fisheye62"):
        cv.camera_info_to_model(t.new("sensor_msgs/msg/CameraInfo", width=640, height=480, k=K,
                                      distortion_model="fisheye62"))


def test_header_and_time():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_633_012_345_678_901_234):
        h = cv.make_header(None, ns, "f")
        assert 0 <= h.stamp.nanosec < 1_000_000_000
        assert cv.stamp_to_ns(h.stamp) == ns and h.frame_id == "f"


def test_quaternions():
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.normal(size=4)
        R = cv.quaternion_to_matrix(*q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(cv.quaternion_to_matrix(*cv.matrix_to_quaternion(R)), R, atol=1e-12)
    for R in (np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(cv.quaternion_to_matrix(*cv.matrix_to_quaternion(R)), R, atol=1e-12)
    with pytest.raises(ConversionError):
        cv.quaternion_to_matrix(0, 0, 0, 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pointcloud_from_dict_with_pcl_rgb(backend):
    types = _types(backend)
    rng = np.random.default_rng(6)
    n = 1000
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    bgr = rng.integers(0, 255, (n, 3), dtype=np.uint8)
    msg = cv.points_to_cloud(types, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": bgr},
                             stamp_ns=9, frame_id="depth")
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb"]
    assert [int(f.offset) for f in msg.fields] == [0, 4, 8, 12]
    assert all(int(f.datatype) == 7 for f in msg.fields)  # FLOAT32
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, n, 16, 16 * n)
    assert msg.is_dense
    arr = cv.cloud_to_array(msg)
    for i, k in enumerate("xyz"):
        np.testing.assert_array_equal(arr[k], xyz[:, i])
    packed = arr["rgb"].view(np.uint32)
    expect = (bgr[:, 2].astype(np.uint32) << 16) | (bgr[:, 1].astype(np.uint32) << 8) | bgr[:, 0]
    np.testing.assert_array_equal(packed, expect)  # 0x00RRGGBB as PCL packs it
    np.testing.assert_array_equal(cv.unpack_rgb(arr["rgb"]), bgr[:, ::-1])
    # non-finite points make it not dense
    xyz[3, 1] = np.nan
    assert not cv.points_to_cloud(types, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}).is_dense


def test_pointcloud_structured_padded_big_endian_and_organised():
    t = cv.rosbags_types()
    rng = np.random.default_rng(7)
    # PCL PointXYZRGB-like layout: x y z pad, rgb at 16, point_step 32, plus a 3-count float64 field
    dt = np.dtype({"names": ["x", "y", "z", "rgb", "normal", "label"],
                   "formats": [np.float32, np.float32, np.float32, np.float32, (np.float64, (3,)), np.uint16],
                   "offsets": [0, 4, 8, 16, 20, 44], "itemsize": 48})
    pts = np.zeros(37, dtype=dt)
    for k in ("x", "y", "z"):
        pts[k] = rng.normal(size=37)
    pts["rgb"] = cv.pack_rgb(rng.integers(0, 255, 37), rng.integers(0, 255, 37), rng.integers(0, 255, 37))
    pts["normal"] = rng.normal(size=(37, 3))
    pts["label"] = rng.integers(0, 60000, 37)
    msg = cv.points_to_cloud(t, pts)
    assert msg.point_step == 48
    assert {f.name: (int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields}["normal"] == (20, 8, 3)
    back = cv.cloud_to_array(msg)
    for k in dt.names:
        np.testing.assert_array_equal(back[k], pts[k])

    # big-endian, organised 3x5 with row padding, built by hand
    h, w = 3, 5
    bdt = np.dtype({"names": ["x", "y", "z", "i"], "formats": [">f4", ">f4", ">f4", ">u2"],
                    "offsets": [0, 4, 8, 12], "itemsize": 16})
    grid = np.zeros(h * w, dtype=bdt)
    for k in "xyz":
        grid[k] = rng.normal(size=h * w)
    grid["i"] = np.arange(h * w) * 1000
    row_step = w * 16 + 6
    raw = np.zeros((h, row_step), np.uint8)
    raw[:, : w * 16] = grid.view(np.uint8).reshape(h, w * 16)
    fields = [t.new("sensor_msgs/msg/PointField", name=k, offset=o, datatype=d, count=1)
              for k, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("i", 12, 4))]
    cloud = t.new("sensor_msgs/msg/PointCloud2", height=h, width=w, fields=fields, is_bigendian=True,
                  point_step=16, row_step=row_step, data=raw.reshape(-1), is_dense=True)
    got = cv.cloud_to_array(cloud)
    assert got.shape == (h * w,) and got["x"].dtype.isnative
    for k in ("x", "y", "z", "i"):
        np.testing.assert_array_equal(got[k], grid[k].astype(grid[k].dtype.newbyteorder("=")))

    with pytest.raises(ConversionError) as e:
        cloud.data = raw.reshape(-1)[:-1]
        cv.cloud_to_array(cloud)
    assert e.value.field == "data"
    with pytest.raises(ConversionError) as e:
        cv.points_to_cloud(t, {"x": np.zeros(3, np.float32), "y": np.zeros(4, np.float32)})
    assert e.value.field == "y"
    empty = cv.points_to_cloud(t, {"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32),
                                   "z": np.zeros(0, np.float32)})
    assert empty.width == 0 and cv.cloud_to_array(empty).shape == (0,)


@pytest.mark.parametrize("backend", BACKENDS)
def test_marker_array(backend):
    types = _types(backend)
    rng = np.random.default_rng(8)
    c = rng.normal(size=(12, 3))
    r = rng.uniform(0.004, 0.012, 12)
    ids = np.arange(100, 112)
    msg = cv.berries_to_markers(types, c, r, stamp_ns=3_000_000_001, frame_id="depth", ids=ids)
    m = msg.markers
    assert len(m) == 14
    assert int(m[0].action) == 3  # DELETEALL first
    spheres = m[1:13]
    assert all(x.ns == "berries" and int(x.type) == 2 for x in spheres)
    assert [int(x.id) for x in spheres] == list(ids)
    assert spheres[4].scale.x == pytest.approx(2 * r[4]) and spheres[4].pose.position.z == pytest.approx(c[4, 2])
    assert int(m[-1].type) == 9 and m[-1].text == "12 berries"
    assert all(cv.stamp_to_ns(x.header.stamp) == 3_000_000_001 and x.header.frame_id == "depth" for x in m)
    cc, rr, ii = cv.markers_to_berries(msg)
    np.testing.assert_allclose(cc, c)
    np.testing.assert_allclose(rr, r)
    np.testing.assert_array_equal(ii, ids)
    empty = cv.berries_to_markers(types, np.zeros((0, 3)), np.zeros(0))
    assert len(empty.markers) == 2 and empty.markers[-1].text == "0 berries"
    with pytest.raises(ConversionError):
        cv.berries_to_markers(types, c, r[:3])


def test_types_provider_fills_defaults_and_refuses_unknown_fields():
    t = cv.rosbags_types()
    m = t.new("visualization_msgs/msg/Marker")  # every nested field defaulted
    assert m.header.stamp.sec == 0 and m.pose.orientation.w == 0.0 and m.points == []
    info = t.new("sensor_msgs/msg/CameraInfo", d=[1, 2, 3])
    assert info.d.dtype == np.float64 and info.k.shape == (9,)
    with pytest.raises(ConversionError) as e:
        t.new("sensor_msgs/msg/Image", colour="x")
    assert e.value.field == "colour"
    with pytest.raises(ConversionError) as e:
        t.new("sensor_msgs/msg/CameraInfo", k=[1, 2, 3])
    assert e.value.field == "k"
    # a rosbags message built here serialises (all fields present, right dtypes)
    from grape_yield_ros.messages.typestore import get_typestore

    ts = get_typestore()
    for typ in ("visualization_msgs/msg/MarkerArray", "grape_yield_msgs/msg/YieldEstimate",
                "sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/Imu"):
        raw = ts.serialize_cdr(t.new(typ), typ)
        assert ts.deserialize_cdr(raw, typ) is not None


def test_compressed_size_from_header():
    from grape_yield_ros.core.image import encode_jpeg, encode_png

    img = np.zeros((31, 57, 3), np.uint8)
    assert cv.compressed_size(encode_jpeg(img)) == (57, 31)
    assert cv.compressed_size(encode_png(img)) == (57, 31)
    assert cv.compressed_size(np.frombuffer(encode_jpeg(img), np.uint8)) == (57, 31)
    assert cv.compressed_size(b"not an image") is None


def test_convert_message_between_backends():
    pytest.importorskip("rclpy.serialization")
    rb, rc = cv.rosbags_types(), cv.rclpy_types()
    depth = np.arange(48, dtype=np.float32).reshape(6, 8)
    msg = cv.numpy_to_image(rb, depth, "32FC1", stamp_ns=12_000_000_123, frame_id="d")
    r = cv.convert_message(msg, "sensor_msgs/msg/Image", rc)
    assert type(r).__module__.startswith("sensor_msgs.msg") and cv.types_of(r) is rc
    np.testing.assert_array_equal(cv.image_to_numpy(r), depth)
    assert cv.stamp_to_ns(r.header.stamp) == 12_000_000_123
    back = cv.convert_message(r, "sensor_msgs/msg/Image", rb)
    assert cv.types_of(back) is rb
    np.testing.assert_array_equal(cv.image_to_numpy(back), depth)
    assert cv.convert_message(msg, "sensor_msgs/msg/Image", rb) is msg
