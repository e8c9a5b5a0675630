"""Bag writing and reading: bit-exact round trips, independent MCAP decoding, pairing,
calibration from the bag, truncated/corrupt bags, atomic writes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from grape_yield_ros.messages import profiles as P
from grape_yield_ros.messages.assembler import extrinsics_from_tf
from grape_yield_ros.bag.reader import FrameReader, detect_profile
from grape_yield_ros.bag.writer import InputBagWriter, OutputBagWriter
from grape_yield_ros.core import units
from grape_yield_ros.core.image import encode_jpeg
from grape_yield_ros.core.params import IngestParams
from grape_yield_ros.core.types import Calibration, CameraModel
from grape_yield_ros.errors import BagError, CalibrationError
from grape_yield_ros.messages import conversions as cv

T0 = 1_633_012_345_000_000_000


def _rotation(rng):
    q = rng.normal(size=4)
    return cv.quaternion_to_matrix(*q)


def _calibration(rng, color=(320, 240), depth=(160, 120), rational=True):
    cw, ch = color
    dw, dh = depth
    Dc = rng.normal(scale=0.05, size=8 if rational else 5)
    return Calibration(
        CameraModel(cw, ch, [[cw * 0.9 + rng.random(), 0, cw / 2 + rng.random()], [0, cw * 0.9 + rng.random(),
                                                                                   ch / 2 - rng.random()],
                             [0, 0, 1]], Dc, "rational_polynomial" if rational else "plumb_bob"),
        CameraModel(dw, dh, [[dw * 0.8 + rng.random(), 0, dw / 2], [0, dw * 0.8, dh / 2 + rng.random()], [0, 0, 1]],
                    rng.normal(scale=0.01, size=5), "plumb_bob"),
        _rotation(rng), rng.normal(scale=0.05, size=3))


def _smooth_colour(rng, w, h):
    import cv2

    return cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (5, 5), 1.5)


def _assert_calibration_equal(a: Calibration, b: Calibration, exact_extrinsics=False):
    for ca, cb in ((a.color, b.color), (a.depth, b.depth)):
        assert (ca.width, ca.height, ca.model) == (cb.width, cb.height, cb.model)
        np.testing.assert_array_equal(ca.K, cb.K)
        np.testing.assert_array_equal(ca.D, cb.D)
    if exact_extrinsics:
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.T, b.T)
    else:  # through a quaternion in /tf_static
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.T, b.T, atol=1e-12)


def _note10_bag(path, rng, n=4, cal=None, period_ns=100_000_000, **kw):
    cal = cal or _calibration(rng)
    frames = []
    with InputBagWriter(path, "note10", cal, **kw) as w:
        for i in range(n):
            s = T0 + i * period_ns
            jpeg = encode_jpeg(_smooth_colour(rng, cal.color.width, cal.color.height), 85)
            mm = rng.integers(0, 8000, (cal.depth.height, cal.depth.width), dtype=np.uint16)
            mm[rng.random(mm.shape) < 0.1] = 0
            conf = rng.integers(0, 256, mm.shape, dtype=np.uint8)
            w.write_color(s, jpeg=jpeg)
            w.write_depth(s, mm, confidence=conf)
            w.write_fix(s, -36.7 - i * 1e-5, 174.7, 30.0 + i)
            w.write_imu(s, (0.1, 9.7, 0.3 * i))
            frames.append((s, jpeg, mm, conf))
    return cal, frames


@pytest.mark.parametrize("container", ["bag.mcap", "bagdir"])
def test_note10_round_trip_bit_exact(tmp_path, container):
    rng = np.random.default_rng(11)
    path = tmp_path / container
    cal, written = _note10_bag(path, rng, n=5)
    assert path.is_file() == container.endswith(".mcap")
    assert detect_profile(path) == "note10"
    r = FrameReader(path)
    assert r.profile == "note10" and r.expected_frames == 5
    frames = list(r)
    assert len(frames) == 5 and r.stats["frames"] == 5
    assert r.stats["unpaired_color"] == 0 and r.stats["unpaired_depth"] == 0
    _assert_calibration_equal(r.calibration, cal)
    np.testing.assert_array_equal(r.calibration.T, cal.T)  # float64 in the TF message: exact
    np.testing.assert_allclose(r.calibration.R, cal.R, rtol=0, atol=4e-15)  # via a quaternion
    for i, (f, (s, jpeg, mm, conf)) in enumerate(zip(frames, written)):
        assert f.index == i and f.stamp_ns == s and f.color_stamp_ns == s
        assert f.color_compressed == jpeg and f.color_format == "jpeg"  # byte for byte
        assert f.depth_m.dtype == np.float32
        np.testing.assert_array_equal(units.depth_m_to_mm_u16(f.depth_m), mm)
        assert np.isnan(f.depth_m[mm == 0]).all()
        np.testing.assert_array_equal(units.confidence_to_mono8(f.confidence), conf)
        assert f.ir is None
        assert f.depth_frame_id == P.NOTE10.depth_frame and f.color_frame_id == P.NOTE10.color_frame
        assert f.extras["fix"]["altitude"] == 30.0 + i and f.extras["imu"]["linear_acceleration"][2] == 0.3 * i
        assert f.color_image(4).shape == (60, 80, 3)
        assert f.calibration is r.calibration


@pytest.mark.parametrize("depth_encoding", ["32FC1", "16UC1"])
@pytest.mark.parametrize("color_encoding", ["bgra8", "bgr8", "rgb8", "jpeg"])
def test_azure_round_trip_bit_exact(tmp_path, depth_encoding, color_encoding):
    rng = np.random.default_rng(12)
    cal = _calibration(rng, color=(128, 72), depth=(64, 58), rational=True)
    path = tmp_path / "azure.mcap"
    written = []
    with InputBagWriter(path, "azure_kinect", cal, depth_encoding=depth_encoding,
                        color_encoding=color_encoding) as w:
        for i in range(3):
            s = T0 + i * 33_333_333
            img = _smooth_colour(rng, 128, 72)
            jpeg = encode_jpeg(img) if color_encoding == "jpeg" else None
            if depth_encoding == "32FC1":
                d = rng.uniform(0.25, 5.0, (58, 64)).astype(np.float32)
                d[rng.random(d.shape) < 0.1] = np.nan
            else:
                d = rng.integers(0, 6000, (58, 64), dtype=np.uint16)
            ir = rng.integers(0, 65535, (58, 64), dtype=np.uint16)
            w.write_color(s + 1_000, image_bgr=img if jpeg is None else None, jpeg=jpeg)  # 1 us apart
            w.write_depth(s, d, ir=ir)
            w.write_imu(s, (0, 0, 9.81), (0.01, 0.02, 0.03))
            written.append((s, img, jpeg, d, ir))
    r = FrameReader(path)
    assert r.profile == "azure_kinect"
    frames = list(r)
    assert len(frames) == 3
    _assert_calibration_equal(r.calibration, cal)
    for f, (s, img, jpeg, d, ir) in zip(frames, written):
        assert f.stamp_ns == s and f.color_stamp_ns == s + 1_000
        assert f.confidence is None
        np.testing.assert_array_equal(f.ir, ir)
        if depth_encoding == "32FC1":
            np.testing.assert_array_equal(f.depth_m, d)  # NaN positions equal too
        else:
            np.testing.assert_array_equal(units.depth_m_to_mm_u16(f.depth_m), d)
        if jpeg is None:
            np.testing.assert_array_equal(f.color, img)
        else:
            assert f.color_compressed == jpeg
        assert f.extras["imu"]["angular_velocity"] == (0.01, 0.02, 0.03)


def _decode_all_independently(path):
    """Every message through the independent mcap + mcap-ros2-support reader."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        n_total = summary.statistics.message_count
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append(decoded)
    assert sum(len(v) for v in out.values()) == n_total
    return out


@pytest.mark.parametrize("container", ["bag.mcap", "bagdir"])
def test_input_bag_decodes_with_mcap_ros2(tmp_path, container):
    rng = np.random.default_rng(13)
    path = tmp_path / container
    cal, written = _note10_bag(path, rng, n=2)
    f = path if path.is_file() else next(path.glob("*.mcap"))
    dec = _decode_all_independently(f)
    assert set(dec) == {"/tf_static", "/note10/color/image_raw/compressed", "/note10/color/camera_info",
                        "/note10/depth/image_raw", "/note10/depth/confidence", "/note10/depth/camera_info",
                        "/note10/fix", "/note10/imu"}
    img = dec["/note10/depth/image_raw"][1]
    assert img.encoding == "16UC1" and img.step == 2 * img.width
    np.testing.assert_array_equal(np.frombuffer(bytes(img.data), "<u2").reshape(img.height, img.width),
                                  written[1][2])
    assert bytes(dec["/note10/color/image_raw/compressed"][0].data) == written[0][1]
    info = dec["/note10/color/camera_info"][0]
    assert info.distortion_model == "rational_polynomial"
    np.testing.assert_array_equal(np.asarray(info.d), cal.color.D)
    tf = dec["/tf_static"][0].transforms[0]
    assert tf.header.frame_id == P.NOTE10.color_frame and tf.child_frame_id == P.NOTE10.depth_frame
    np.testing.assert_allclose([tf.transform.translation.x, tf.transform.translation.y,
                                tf.transform.translation.z], cal.T, atol=1e-15)


def test_output_bag_every_message_decodes(tmp_path):
    """output.mcap: grape_yield_msgs, MarkerArray, PointCloud2, Image, tf - all via mcap-ros2-support."""
    from grape_yield_ros.messages.typestore import get_typestore

    t = cv.rosbags_types()
    rng = np.random.default_rng(14)
    path = tmp_path / "output.mcap"
    n_berries = 7
    with OutputBagWriter(path) as w:
        w.write_tf_static([cv.make_transform_stamped(t, "a", "b", np.eye(3), (1, 2, 3), T0)], T0)
        for k in range(3):
            s = T0 + k * 10**9
            hdr = cv.make_header(t, s, "note10_depth_optical_frame")
            depth = rng.uniform(0.3, 1.0, (48, 64)).astype(np.float32)
            w.write("/grape/depth/filtered", P.IMAGE, cv.numpy_to_image(t, depth, "32FC1", header=hdr), s)
            xyz = rng.normal(size=(500, 3)).astype(np.float32)
            w.write("/grape/points", "sensor_msgs/msg/PointCloud2",
                    cv.points_to_cloud(t, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                           "rgb": rng.integers(0, 255, (500, 3), dtype=np.uint8)}, header=hdr), s)
            c = rng.normal(size=(n_berries, 3))
            w.write("/grape/berries/markers", "visualization_msgs/msg/MarkerArray",
                    cv.berries_to_markers(t, c, np.full(n_berries, 0.007), header=hdr), s)
            berries = [t.new("grape_yield_msgs/msg/Berry", id=i, centre=t.new("geometry_msgs/msg/Point", x=c[i, 0],
                                                                               y=c[i, 1], z=c[i, 2]),
                             radius=0.007, radius_rgb=float("nan"), u=10.0 * i, v=5.0, score=0.9, source=2)
                       for i in range(n_berries)]
            w.write("/grape/berries", "grape_yield_msgs/msg/BerryArray",
                    t.new("grape_yield_msgs/msg/BerryArray", header=hdr, berries=berries), s)
            dets = [t.new("grape_yield_msgs/msg/BerryDetection", u=1.0, v=2.0, width=3.0, height=4.0, score=0.5,
                          class_id=1)]
            w.write("/grape/detections", "grape_yield_msgs/msg/BerryDetectionArray",
                    t.new("grape_yield_msgs/msg/BerryDetectionArray", header=hdr, image_width=4032,
                          image_height=3024, detections=dets), s)
            w.write("/grape/yield", "grape_yield_msgs/msg/YieldEstimate",
                    t.new("grape_yield_msgs/msg/YieldEstimate", header=hdr, frame=k, berry_count=n_berries,
                          mean_radius=0.007, volume=1e-6, mass=1.08e-3, radius_histogram_edges=[0.0, 0.005, 0.01],
                          radius_histogram_counts=[0, n_berries]), s)
            peaks = {k2: rng.normal(size=20).astype(np.float32) for k2 in
                     ("x", "y", "z", "u", "v", "persistence", "ae_error")}
            w.write("/grape/peaks", "sensor_msgs/msg/PointCloud2", cv.points_to_cloud(t, peaks, header=hdr), s)
    assert w.counts["/grape/berries"] == 3
    dec = _decode_all_independently(path)
    assert len(dec) == 8 and all(len(v) == 3 for k, v in dec.items() if k != "/tf_static")
    b = dec["/grape/berries"][2]
    assert len(b.berries) == n_berries and b.berries[3].u == pytest.approx(30.0) and b.berries[0].source == 2
    assert np.isnan(b.berries[0].radius_rgb)
    y = dec["/grape/yield"][1]
    assert y.frame == 1 and list(y.radius_histogram_counts) == [0, n_berries]
    assert dec["/grape/detections"][0].detections[0].class_id == 1
    m = dec["/grape/berries/markers"][0].markers
    assert len(m) == n_berries + 2 and m[0].action == 3 and m[-1].text == f"{n_berries} berries"
    pc = dec["/grape/points"][0]
    assert [f.name for f in pc.fields] == ["x", "y", "z", "rgb"] and len(bytes(pc.data)) == 500 * 16
    assert [f.name for f in dec["/grape/peaks"][0].fields] == ["x", "y", "z", "u", "v", "persistence", "ae_error"]
    # and the project reads back its own output exactly
    from rosbags.rosbag2 import Reader

    ts = get_typestore()
    with Reader(path) as r:
        for conn, stamp, raw in r.messages():
            if conn.topic == "/grape/depth/filtered":
                img = ts.deserialize_cdr(raw, conn.msgtype)
                assert cv.image_to_numpy(img).dtype == np.float32


def test_pairing_tolerance_and_counts(tmp_path):
    rng = np.random.default_rng(15)
    cal = _calibration(rng, color=(32, 24), depth=(16, 12))
    path = tmp_path / "jitter.mcap"
    depth_stamps, color_stamps = [], []
    with InputBagWriter(path, "azure_kinect", cal, color_encoding="bgr8") as w:
        for i in range(20):
            s = T0 + i * 100_000_000
            jitter = int(rng.integers(-15_000_000, 15_000_000))
            if i != 7:  # colour 7 dropped
                color_stamps.append(s + jitter)
            if i not in (3, 4):  # depth 3 and 4 dropped
                depth_stamps.append(s)
            if i == 12:
                color_stamps[-1] = s + 45_000_000  # colour 12 too far from its depth
        for s in sorted(set(depth_stamps) | set(color_stamps)):
            if s in color_stamps:
                w.write_color(s, _smooth_colour(rng, 32, 24))
            if s in depth_stamps:
                w.write_depth(s, rng.uniform(0.3, 2, (12, 16)).astype(np.float32))
    r = FrameReader(path)
    frames = list(r)
    # pairs: 20 - depth {3,4} - colour 7 - colour 12
    assert len(frames) == 16
    assert r.stats["unpaired_depth"] == 2  # depth 7 and 12
    assert r.stats["unpaired_color"] == 3  # colours 3, 4 and the late 12
    assert [f.index for f in frames] == list(range(16))
    assert all(abs(f.stamp_ns - f.color_stamp_ns) <= 20_000_000 for f in frames)
    assert [f.stamp_ns for f in frames] == sorted(f.stamp_ns for f in frames)
    wide = list(FrameReader(path, params=IngestParams(pair_tolerance_ms=50.0)))
    assert len(wide) == 17  # the late colour 12 now pairs
    tight = FrameReader(path, params=IngestParams(pair_tolerance_ms=1.0))
    n_tight = len(list(tight))
    assert n_tight < 16 and tight.stats["unpaired_depth"] == 18 - n_tight


def test_calibration_yaml_wins_and_missing_info_is_an_error(tmp_path):
    rng = np.random.default_rng(16)
    path = tmp_path / "n.mcap"
    cal, _ = _note10_bag(path, rng, n=2)
    other = _calibration(rng)
    yml = tmp_path / "calib.yaml"
    other.to_yaml(yml)
    for given in (other, yml, str(yml)):
        r = FrameReader(path, calibration=given)
        frames = list(r)
        assert len(frames) == 2
        _assert_calibration_equal(frames[0].calibration, other, exact_extrinsics=True)

    # a bag without camera_info and without a YAML: a clear CalibrationError, no default
    t = cv.rosbags_types()
    bare = tmp_path / "noinfo.mcap"
    with OutputBagWriter(bare) as w:
        for i in range(3):
            s = T0 + i * 10**8
            w.write(P.NOTE10.depth, P.IMAGE, cv.numpy_to_image(t, np.ones((12, 16), np.uint16), "16UC1",
                                                               stamp_ns=s), s)
            w.write(P.NOTE10.color_compressed, P.COMPRESSED,
                    cv.numpy_to_compressed(t, np.zeros((24, 32, 3), np.uint8), stamp_ns=s), s)
    with pytest.raises(CalibrationError, match="camera_info"):
        list(FrameReader(bare))
    with pytest.raises(CalibrationError, match="camera_info"):
        FrameReader(bare).calibration
    good = Calibration(CameraModel(32, 24, np.diag([30.0, 30, 1])), CameraModel(16, 12, np.diag([15.0, 15, 1])))
    assert len(list(FrameReader(bare, calibration=good))) == 3
    wrong = Calibration(CameraModel(32, 24, np.diag([30.0, 30, 1])), CameraModel(64, 48, np.diag([15.0, 15, 1])))
    with pytest.raises(CalibrationError, match="16x12"):
        list(FrameReader(bare, calibration=wrong))


def test_missing_tf_chain_is_an_error(tmp_path):
    t = cv.rosbags_types()
    rng = np.random.default_rng(17)
    cal = _calibration(rng, color=(32, 24), depth=(16, 12))
    path = tmp_path / "notf.mcap"
    with OutputBagWriter(path) as w:
        for i in range(2):
            s = T0 + i * 10**8
            w.write(P.NOTE10.color_info, P.CAMERA_INFO,
                    cv.model_to_camera_info(t, cal.color, stamp_ns=s, frame_id=P.NOTE10.color_frame), s)
            w.write(P.NOTE10.depth_info, P.CAMERA_INFO,
                    cv.model_to_camera_info(t, cal.depth, stamp_ns=s, frame_id=P.NOTE10.depth_frame), s)
            w.write(P.NOTE10.depth, P.IMAGE, cv.numpy_to_image(t, np.ones((12, 16), np.uint16), "16UC1",
                                                               stamp_ns=s, frame_id=P.NOTE10.depth_frame), s)
            w.write(P.NOTE10.color_compressed, P.COMPRESSED,
                    cv.numpy_to_compressed(t, np.zeros((24, 32, 3), np.uint8), stamp_ns=s), s)
    with pytest.raises(CalibrationError, match="no /tf_static chain"):
        list(FrameReader(path))


def test_extrinsics_from_tf_chains():
    t = cv.rosbags_types()
    rng = np.random.default_rng(18)
    Rd, td = _rotation(rng), rng.normal(size=3)
    Rc, tc = _rotation(rng), rng.normal(size=3)
    base_d = np.eye(4)
    base_d[:3, :3], base_d[:3, 3] = Rd, td
    base_c = np.eye(4)
    base_c[:3, :3], base_c[:3, 3] = Rc, tc
    expect = np.linalg.inv(base_c) @ base_d
    common = [cv.make_transform_stamped(t, "camera_base", "depth_camera_link", Rd, td),
              cv.make_transform_stamped(t, "camera_base", "rgb_camera_link", Rc, tc),
              cv.make_transform_stamped(t, "camera_base", "imu_link", np.eye(3), (0, 0, 1))]
    np.testing.assert_allclose(extrinsics_from_tf(common, "depth_camera_link", "rgb_camera_link"), expect,
                               atol=1e-12)
    # a longer chain: world -> camera_base -> ...; and the inverse direction (depth is the parent)
    chain = common + [cv.make_transform_stamped(t, "world", "camera_base", _rotation(rng), (1, 2, 3))]
    np.testing.assert_allclose(extrinsics_from_tf(chain, "depth_camera_link", "rgb_camera_link"), expect,
                               atol=1e-12)
    direct = [cv.make_transform_stamped(t, "depth", "color", expect[:3, :3].T, -expect[:3, :3].T @ expect[:3, 3])]
    np.testing.assert_allclose(extrinsics_from_tf(direct, "depth", "color"), expect, atol=1e-12)


def _cut_copy(src: Path, dst_dir: Path, nbytes: int) -> Path:
    """A copy of a bag whose .mcap keeps only its first ``nbytes``."""
    if src.is_file():
        dst = dst_dir / src.name
        dst.write_bytes(src.read_bytes()[:nbytes])
        return dst
    dst = dst_dir / src.name
    shutil.copytree(src, dst)
    m = next(dst.glob("*.mcap"))
    m.write_bytes(m.read_bytes()[:nbytes])
    return dst


@pytest.mark.parametrize("container", ["bag.mcap", "bagdir"])
def test_truncated_bag_yields_frames_before_damage_then_bagerror(tmp_path, container):
    rng = np.random.default_rng(19)
    cal = _calibration(rng, color=(320, 240), depth=(640, 480))  # ~1 MB per frame: one chunk or so each
    path = tmp_path / container
    _, written = _note10_bag(path, rng, n=8, cal=cal)
    mcap_file = path if path.is_file() else next(path.glob("*.mcap"))
    size = mcap_file.stat().st_size
    counts = []
    for k, frac in enumerate((0.02, 0.3, 0.55, 0.8, 0.97)):
        d = tmp_path / f"cut{k}"
        d.mkdir()
        cut = _cut_copy(path, d, int(size * frac))
        got = []
        with pytest.raises(BagError) as e:
            for f in FrameReader(cut):
                got.append(f)
        cut_file = cut if cut.is_file() else next(cut.glob("*.mcap"))
        assert str(cut_file) in str(e.value) or str(cut) in str(e.value)
        assert "truncated" in str(e.value)
        for f in got:  # whatever came out is exact
            s, jpeg, mm, conf = written[f.index]
            assert f.stamp_ns == s and f.color_compressed == jpeg
            np.testing.assert_array_equal(units.depth_m_to_mm_u16(f.depth_m), mm)
            np.testing.assert_array_equal(units.confidence_to_mono8(f.confidence), conf)
        counts.append(len(got))
    assert counts[0] == 0
    assert counts == sorted(counts)  # more file, more frames
    assert 0 < counts[1] < 8 and counts[-1] >= 6
    # the reader object records the error too
    d = tmp_path / "again"
    d.mkdir()
    r = FrameReader(_cut_copy(path, d, int(size * 0.55)))
    with pytest.raises(BagError):
        list(r)
    assert isinstance(r.error, BagError) and r.stats["frames"] == counts[2]


def test_corrupt_chunk_in_intact_file(tmp_path):
    rng = np.random.default_rng(20)
    cal = _calibration(rng, color=(320, 240), depth=(640, 480))
    path = tmp_path / "bag.mcap"
    _note10_bag(path, rng, n=6, cal=cal)
    raw = bytearray(path.read_bytes())
    mid = int(len(raw) * 0.6)
    raw[mid:mid + 64] = bytes(64)  # zero a stretch inside a chunk, footer intact
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    got = []
    with pytest.raises(BagError) as e:
        for f in FrameReader(bad):
            got.append(f.index)
    assert str(bad) in str(e.value)
    assert 0 < len(got) < 6 and got == list(range(len(got)))


def test_not_a_bag(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(BagError) as e:
        FrameReader(p)
    assert str(p) in str(e.value)
    with pytest.raises(BagError, match="does not exist"):
        FrameReader(tmp_path / "missing.mcap")


@pytest.mark.parametrize("container", ["bag.mcap", "bagdir"])
def test_writer_is_atomic(tmp_path, container):
    rng = np.random.default_rng(21)
    cal = _calibration(rng, color=(32, 24), depth=(16, 12))
    path = tmp_path / container
    with pytest.raises(RuntimeError):
        with InputBagWriter(path, "note10", cal) as w:
            w.write_depth(T0, np.ones((12, 16), np.float32))
            assert not path.exists()
            raise RuntimeError("simulated crash")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary left either
    _note10_bag(path, rng, n=1, cal=cal)
    with pytest.raises(BagError, match="exists"):
        InputBagWriter(path, "note10", cal)
    _note10_bag(path, rng, n=2, cal=cal, overwrite=True)
    assert len(list(FrameReader(path))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [container]


def test_writer_refuses_wrong_shapes_and_options(tmp_path):
    from grape_yield_ros.errors import ConversionError, ParameterError

    rng = np.random.default_rng(22)
    cal = _calibration(rng, color=(32, 24), depth=(16, 12))
    with pytest.raises(ParameterError):
        InputBagWriter(tmp_path / "a.mcap", "note10", cal, depth_encoding="32FC1")
    with pytest.raises(ParameterError):
        InputBagWriter(tmp_path / "a.mcap", "note10", cal, color_encoding="bgr8")
    with pytest.raises(BagError, match="profile"):
        InputBagWriter(tmp_path / "a.mcap", "kinect_v1", cal)
    with InputBagWriter(tmp_path / "a.mcap", "note10", cal) as w:
        with pytest.raises(ConversionError) as e:
            w.write_depth(T0, np.ones((480, 640), np.float32))
        assert e.value.field == "depth_m"
        with pytest.raises(ParameterError):
            w.write_depth(T0, np.ones((12, 16), np.float32), ir=np.zeros((12, 16), np.uint16))
        with pytest.raises(ConversionError):
            w.write_color(T0, jpeg=b"GIF89a...")


def test_output_writer_takes_rclpy_messages_too(tmp_path):
    pytest.importorskip("rclpy.serialization")
    t = cv.rclpy_types()
    depth = np.random.default_rng(23).uniform(0.3, 1.0, (48, 64)).astype(np.float32)
    path = tmp_path / "o.mcap"
    with OutputBagWriter(path) as w:
        w.write("/grape/depth/filtered", P.IMAGE, cv.numpy_to_image(t, depth, "32FC1", stamp_ns=T0, frame_id="d"), T0)
        w.write("/grape/berries/markers", "visualization_msgs/msg/MarkerArray",
                cv.berries_to_markers(t, np.zeros((2, 3)), np.full(2, 0.01), stamp_ns=T0, frame_id="d"), T0)
    dec = _decode_all_independently(path)
    img = dec["/grape/depth/filtered"][0]
    np.testing.assert_array_equal(np.frombuffer(bytes(img.data), "<f4").reshape(48, 64), depth)
    assert len(dec["/grape/berries/markers"][0].markers) == 4


def test_zero_header_stamps_fall_back_to_log_time_and_optional_ir(tmp_path):
    t = cv.rosbags_types()
    cal = Calibration(CameraModel(32, 24, np.diag([30.0, 30, 1])), CameraModel(16, 12, np.diag([15.0, 15, 1])))
    path = tmp_path / "zero.mcap"
    with OutputBagWriter(path) as w:
        for i in range(4):
            log_t = T0 + i * 10**8
            depth = np.full((12, 16), 1000 + i, np.uint16)
            w.write(P.AZURE_KINECT.depth, P.IMAGE, cv.numpy_to_image(t, depth, "16UC1", stamp_ns=0), log_t)
            w.write(P.AZURE_KINECT.color_raw, P.IMAGE,
                    cv.bgr_to_image(t, np.full((24, 32, 3), i, np.uint8), "bgra8", stamp_ns=0), log_t + 2_000_000)
    r = FrameReader(path, calibration=cal)
    frames = list(r)
    assert [f.stamp_ns for f in frames] == [T0 + i * 10**8 for i in range(4)]
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 1, 2, 3]
    assert [float(f.depth_m[0, 0]) for f in frames] == [np.float32(1000 + i) * np.float32(0.001) for i in range(4)]
    assert all(f.ir is None and f.confidence is None for f in frames)
    assert r.stats["missing_ir"] == 0 and r.stats["frames"] == 4


def test_reading_streams_memory_does_not_grow_with_bag(tmp_path):
    import tracemalloc

    rng = np.random.default_rng(24)
    cal = _calibration(rng, color=(1200, 900), depth=(320, 240))
    jpeg = encode_jpeg(rng.integers(0, 255, (900, 1200, 3), dtype=np.uint8), 95)  # noise: ~1.5 MB
    depth = rng.integers(1, 5000, (240, 320), dtype=np.uint16)
    peaks = {}
    for n in (4, 16):
        path = tmp_path / f"n{n}.mcap"
        with InputBagWriter(path, "note10", cal) as w:
            for i in range(n):
                w.write_color(T0 + i * 10**9, jpeg=jpeg)
                w.write_depth(T0 + i * 10**9, depth, confidence=np.zeros(depth.shape, np.uint8))
        tracemalloc.start()
        count = 0
        for f in FrameReader(path):
            count += 1
            del f
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert count == n
    size16 = (tmp_path / "n16.mcap").stat().st_size
    assert peaks[16] < 1.3 * peaks[4] + 1e6  # a window of a few chunks, not the bag
    assert peaks[16] < 0.6 * size16
