"""Property-based fuzzing (hypothesis) of what the package reads from outside.

Message conversions, DEPTH16 samples and files, the calibration YAML and damaged bags
get random and mutated input; each property asserts that the function either returns a
well-formed result or raises the package's own error (:mod:`grape_yield_ros.errors`),
never another exception and never a hang.

Reproducible: every property is derandomized (the same examples on every run) and keeps
no example database. ``GRAPE_YIELD_FUZZ_SCALE=20`` multiplies the number of examples for
a longer local hunt (then the examples differ from CI's). Hypothesis' caches go to
``$TMPDIR/grape_yield_ros_hypothesis``, not into the repository.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import logging
import os
import signal
import string
import struct
import tempfile
import zlib
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, Phase, currently_in_test_context, event, given, settings
from hypothesis.configuration import set_hypothesis_home_dir
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from grape_yield_ros.bag.reader import FrameReader
from grape_yield_ros.commands.import_note10 import import_folder, parse_txt, read_depth16, stamp_from_stem
from grape_yield_ros.core import units
from grape_yield_ros.core.types import Calibration, CameraModel
from grape_yield_ros.errors import CalibrationError, ConversionError, GrapeYieldError
from grape_yield_ros.messages import conversions as cv

SCALE = float(os.environ.get("GRAPE_YIELD_FUZZ_SCALE", "1"))
# Hypothesis keeps caches (unicode tables, constants) under ./.hypothesis unless told otherwise: not in the repo
set_hypothesis_home_dir(Path(tempfile.gettempdir()) / "grape_yield_ros_hypothesis")
T = cv.rosbags_types()


def fuzz(n: int, **kw):
    """Settings of one property: ``n`` examples (times SCALE), reproducible, no database."""
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=SCALE == 1, database=None,
                    print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.large_base_example],
                    **kw)


def note(what: str) -> None:
    """A hypothesis event (``pytest --hypothesis-show-statistics``), outside a property a no-op."""
    if currently_in_test_context():
        event(what)


def attempt(errors, fn, *args, **kw):
    """``fn``'s result, or None when it raised one of ``errors``; any other exception fails the property.
    (``pytest --hypothesis-show-statistics`` shows how often each function succeeded.)"""
    name = getattr(fn, "__name__", "call")
    try:
        out = fn(*args, **kw)
    except errors as exc:
        note(f"{name}: {type(exc).__name__}")
        return None
    note(f"{name}: ok")
    return out


class Fixture(SimpleNamespace):
    """A module fixture's data, with a short repr (hypothesis prints the arguments of a failing example)."""

    def __repr__(self):
        return f"<{type(self).__name__} {getattr(self, 'dir', '')}>"


class Hang(Exception):
    """Raised into a call that ran past its time limit (not a GrapeYieldError: the property fails)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    def alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(autouse=True)
def _quiet_logs():
    """Damaged input makes the readers warn once per example; keep the captured log small."""
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


_HUGE = [2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**63 - 1, 2**64]
_sizes = st.one_of(st.integers(0, 8), st.integers(-3, -1), st.sampled_from(_HUGE))


def _consistent(draw) -> bool:
    """Whether this example is a well-formed message (60 %), to reach the success paths, or anything."""
    return draw(st.integers(0, 9)) < 6


def _lengths(draw, want: int, limit: int = 1 << 13) -> int:
    """A data length: the one the header asks for (or one off) when small enough, else a random one."""
    near = [n for n in (want, want - 1, want + 1) if 0 <= n <= limit]
    if near and draw(st.integers(0, 3)):
        return draw(st.sampled_from(near))
    return draw(st.integers(0, 64))


def _mutate(draw, data: bytes, hot=()) -> bytes:
    """1-3 random truncations, bit flips, overwrites, insertions or deletions, at ``hot`` offsets or anywhere."""
    b = bytearray(data)
    for op in draw(st.lists(st.sampled_from(["truncate", "flip", "overwrite", "insert", "delete"]), min_size=1,
                            max_size=3)):
        if not b:
            break
        if hot and draw(st.booleans()):
            off = min(draw(st.sampled_from(hot)), len(b) - 1)
        else:
            off = draw(st.integers(0, len(b) - 1))
        if op == "truncate":
            del b[off:]
        elif op == "flip":
            b[off] ^= 1 << draw(st.integers(0, 7))
        elif op == "overwrite":
            chunk = draw(st.one_of(st.binary(min_size=1, max_size=8), st.sampled_from([b"\x00" * 4, b"\xff" * 4])))
            b[off:off + len(chunk)] = chunk
        elif op == "insert":
            b[off:off] = draw(st.binary(min_size=1, max_size=16))
        else:
            del b[off:off + draw(st.integers(1, 16))]
    return bytes(b)


@st.composite
def mutated(draw, good: bytes, hot=()):
    return _mutate(draw, good, hot)


# ======================================================================================
# 1. message conversions
# ======================================================================================

_ENCODINGS = sorted(cv.IMAGE_ENCODINGS)
_BAD_ENCODINGS = ["", "BGR8", "bgr", "8UC", "8UC0", "8UC5", "16FC1", "32UC1", "64FC", "jpeg", "bgr8\x00", " mono8"]
_encodings = st.one_of(st.sampled_from(_ENCODINGS), st.sampled_from(_BAD_ENCODINGS), st.text(max_size=8))


@st.composite
def image_messages(draw):
    ok = _consistent(draw)
    empty = not ok and draw(st.integers(0, 3)) == 0  # no pixels, but one side huge: the arrays numpy refuses
    enc = draw(st.sampled_from(_ENCODINGS) if ok or empty else _encodings)
    if ok:
        h, w = draw(st.integers(0, 6)), draw(st.integers(0, 6))
    elif empty:
        h, w = draw(st.sampled_from([(0, draw(st.sampled_from(_HUGE))), (draw(st.sampled_from(_HUGE)), 0)]))
    else:
        h, w = draw(_sizes), draw(_sizes)
    dt, ch = cv.IMAGE_ENCODINGS.get(enc, (np.dtype(np.uint8), draw(st.integers(1, 4))))
    px = dt.itemsize * ch
    if ok or empty:
        step = w * px + (draw(st.sampled_from([0, 0, 1, 3, 8])) if h < 1 << 10 else 0)
        n = step * h  # <= 6 x (6 x 32 + 8) bytes, or 0 when empty
    else:
        step = draw(st.one_of(st.just(w * px), st.integers(0, 9).map(lambda pad: w * px + pad), st.integers(-4, 64),
                              _sizes))
        n = _lengths(draw, step * h)
    data = draw(st.binary(min_size=n, max_size=n))
    big = draw(st.sampled_from([0, 1, 2, 255]))
    msg = T.new("sensor_msgs/msg/Image", header=cv.make_header(T, 7, "cam"), height=h, width=w, encoding=enc,
                is_bigendian=big, step=step, data=np.frombuffer(data, np.uint8))
    return SimpleNamespace(msg=msg, enc=enc, h=h, w=w, step=step, data=data, big=big)


@fuzz(250)
@given(im=image_messages(), copy_=st.booleans())
def test_image_to_numpy_and_bgr_never_leak(im, copy_):
    out = attempt(ConversionError, cv.image_to_numpy, im.msg, copy=copy_)
    if out is not None:
        dt, ch = cv.IMAGE_ENCODINGS[im.enc]
        assert out.shape == ((im.h, im.w) if ch == 1 else (im.h, im.w, ch))
        assert out.dtype == dt and out.dtype.isnative
        px = dt.itemsize * ch
        rows = np.frombuffer(im.data, np.uint8).reshape(im.h, im.step)[:, : im.w * px] if im.h * im.step else None
        src = dt.newbyteorder(">" if im.big else "<") if dt.itemsize > 1 else dt
        ref = np.frombuffer(b"" if rows is None else np.ascontiguousarray(rows).tobytes(), src).astype(dt)
        assert out.tobytes() == ref.tobytes()
        if copy_:
            assert not np.shares_memory(out, im.msg.data)
    bgr = attempt(ConversionError, cv.image_to_bgr, im.msg)
    if bgr is not None:
        assert bgr.dtype == np.uint8 and bgr.shape == (im.h, im.w, 3)
        if im.enc == "bgr8":
            assert bgr.tobytes() == out.tobytes()


@pytest.fixture(scope="module", params=["rosbags", "rclpy"])
def backend(request):
    if request.param == "rclpy":
        pytest.importorskip("sensor_msgs.msg")
        return cv.rclpy_types()
    return cv.rosbags_types()


@fuzz(80)
@given(data=st.data())
def test_numpy_to_image_round_trip_is_exact(backend, data):
    enc = data.draw(st.sampled_from(_ENCODINGS), label="encoding")
    dt, ch = cv.IMAGE_ENCODINGS[enc]
    h, w = data.draw(st.integers(0, 6), label="h"), data.draw(st.integers(0, 6), label="w")
    shape = (h, w) if ch == 1 else (h, w, ch)
    arr = data.draw(hnp.arrays(dt, shape), label="array")  # floats: NaN payloads, -0.0, inf, subnormals
    if w > 1 and data.draw(st.booleans(), label="non-contiguous"):
        arr = arr[:, ::-1]
    pad = data.draw(st.one_of(st.none(), st.integers(0, 9)), label="pad")
    big = data.draw(st.booleans(), label="big-endian")
    stamp = data.draw(st.integers(0, 2**31 * 10**9 - 1), label="stamp")
    px = dt.itemsize * ch
    msg = cv.numpy_to_image(backend, arr, enc, stamp_ns=stamp, frame_id="cam",
                            step=None if pad is None else w * px + pad, is_bigendian=big)
    assert int(msg.step) == w * px + (pad or 0) and bool(msg.is_bigendian) == big
    assert cv.stamp_to_ns(msg.header.stamp) == stamp
    out = cv.image_to_numpy(msg, copy=data.draw(st.booleans(), label="copy"))
    assert out.dtype == dt and out.dtype.isnative and out.shape == shape
    assert out.tobytes() == np.ascontiguousarray(arr).tobytes()  # bit-exact


@st.composite
def encoded_images(draw):
    """(format, width, height, bytes) of a small image made by cv2.imencode."""
    fmt = draw(st.sampled_from(["jpeg", "png"]))
    h, w = draw(st.integers(1, 20)), draw(st.integers(1, 20))
    kind = draw(st.sampled_from(["bgr", "gray"] + (["bgra", "gray16"] if fmt == "png" else [])))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    shape = {"bgr": (h, w, 3), "gray": (h, w), "bgra": (h, w, 4), "gray16": (h, w)}[kind]
    img = rng.integers(0, 65535 if kind == "gray16" else 255, shape, endpoint=True,
                       dtype=np.uint16 if kind == "gray16" else np.uint8)
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img)
    assert ok
    return fmt, w, h, buf.tobytes()


_MAGICS = [b"", b"\xff\xd8\xff", b"\xff\xd8\xff\xc0\x00\x11\x08", b"\x89PNG\r\n\x1a\n",
           b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR"]
_FORMATS = ["jpeg", "png", "", "JPEG", "jpg", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth png", "bmp"]


@st.composite
def compressed_inputs(draw):
    fmt, w, h, good = draw(encoded_images())
    mode = draw(st.sampled_from(["intact", "truncated", "mutated", "garbage"]))
    if mode == "intact":
        data = good
    elif mode == "truncated":
        data = good[: draw(st.integers(0, len(good) - 1))]
    elif mode == "mutated":
        data = draw(mutated(good, hot=list(range(min(len(good), 64)))))
    else:
        data = draw(st.sampled_from(_MAGICS)) + draw(st.binary(max_size=64))
    return SimpleNamespace(fmt=fmt, w=w, h=h, data=data, mode=mode)


def _as(data: bytes, kind: str):
    return {"bytes": data, "bytearray": bytearray(data), "memoryview": memoryview(data),
            "ndarray": np.frombuffer(data, np.uint8)}[kind]


@fuzz(200)
@given(c=compressed_inputs(), kind=st.sampled_from(["bytes", "bytearray", "memoryview", "ndarray"]),
       reduction=st.one_of(st.sampled_from([1, 2, 4, 8]), st.integers(-1, 16)),
       fmt_string=st.one_of(st.sampled_from(_FORMATS), st.text(max_size=12)))
def test_compressed_images_never_leak(c, kind, reduction, fmt_string):
    size = cv.compressed_size(_as(c.data, kind))
    assert size == cv.compressed_size(c.data)
    for s in (size, cv.jpeg_size(_as(c.data, kind)), cv.png_size(_as(c.data, kind))):
        assert s is None or (len(s) == 2 and all(isinstance(v, int) and v >= 0 for v in s))
    if c.mode == "intact":
        assert size == (c.w, c.h)
    elif c.mode == "truncated":
        assert size in (None, (c.w, c.h))  # a prefix never shows another size
    msg = T.new("sensor_msgs/msg/CompressedImage", format=fmt_string, data=np.frombuffer(c.data, np.uint8))
    fmt = attempt(ConversionError, cv.compressed_format, msg)
    assert fmt in (None, "jpeg", "png")
    assert cv.compressed_bytes(msg) == c.data
    if size is not None and size[0] * size[1] > 1 << 22:
        return  # a header claiming a huge image: decoding it is legitimate but costs gigabytes
    img = attempt(ConversionError, cv.compressed_to_numpy, msg, reduction)
    if img is not None:
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
        if c.mode == "intact" and reduction == 1:
            assert img.shape == (c.h, c.w, 3)
        if c.mode == "intact" and c.fmt == "jpeg" and reduction in (2, 4, 8):
            assert img.shape == (-(-c.h // reduction), -(-c.w // reduction), 3)


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_DISTORTION = ["plumb_bob", "rational_polynomial", "equidistant", "", "fisheye", "PLUMB_BOB"]


@st.composite
def camera_infos(draw):
    fx, fy = draw(st.floats(1.0, 5000.0)), draw(st.floats(1.0, 5000.0))
    good_k = np.array([fx, 0, 320, 0, fy, 240, 0, 0, 1], np.float64)
    k = draw(st.one_of(st.just(good_k), st.just(np.zeros(9)),
                       hnp.arrays(np.float64, 9, elements=_floats),
                       hnp.arrays(np.float64, st.integers(0, 13), elements=_floats),
                       st.just(good_k).map(lambda a: np.where(np.arange(9) == 4, np.nan, a))))
    d = draw(st.one_of(st.just(np.zeros(0)), hnp.arrays(np.float64, st.integers(0, 14), elements=_floats)))
    p = draw(hnp.arrays(np.float64, st.sampled_from([0, 9, 11, 12, 13]), elements=_floats))
    width = draw(st.one_of(st.integers(1, 4000), st.integers(-5, 0), st.sampled_from(_HUGE)))
    height = draw(st.one_of(st.integers(1, 4000), st.integers(-5, 0), st.sampled_from(_HUGE)))
    model = draw(st.one_of(st.sampled_from(_DISTORTION), st.text(max_size=6)))
    msg = T.new("sensor_msgs/msg/CameraInfo", header=cv.make_header(T, 3, "cam"), distortion_model=model)
    msg.k, msg.d, msg.p, msg.width, msg.height = k, d, p, width, height  # past new()'s length checks
    return SimpleNamespace(msg=msg, k=k, d=d, width=width, height=height, model=model)


@fuzz(150)
@given(ci=camera_infos())
def test_camera_info_to_model_never_leaks(ci):
    cam = attempt(CalibrationError, cv.camera_info_to_model, ci.msg, "fuzz")
    valid = (ci.k.size == 9 and np.all(np.isfinite(ci.k)) and ci.k[0] > 0 and ci.k[4] > 0 and ci.width > 0
             and ci.height > 0 and (ci.model or "plumb_bob") in ("plumb_bob", "rational_polynomial", "equidistant"))
    assert (cam is not None) == bool(valid), (ci.k, ci.width, ci.height, ci.model)
    if cam is not None:
        assert cam.K.shape == (3, 3) and np.all(np.isfinite(cam.K)) and cam.fx > 0 and cam.fy > 0
        assert cam.width == ci.width and cam.height == ci.height
        np.testing.assert_array_equal(cam.K.ravel(), ci.k)


_field_names = st.one_of(st.sampled_from(["x", "y", "z", "rgb", "intensity", ""]), st.text(max_size=4))


@st.composite
def clouds(draw):
    ok = _consistent(draw)
    if ok:  # a packed layout (the success path)
        specs, off = [], 0
        for name in draw(st.lists(st.sampled_from(["x", "y", "z", "rgb", "intensity", "ring", "t"]), unique=True,
                                  max_size=5)):
            datatype, count = draw(st.integers(1, 8)), draw(st.integers(1, 3))
            specs.append((name, off, datatype, count))
            off += cv.POINTFIELD_DTYPES[datatype].itemsize * count
        natural = off
    else:  # anything: bad datatypes, counts, offsets, overlaps, duplicate names
        specs = draw(st.lists(st.tuples(
            _field_names,
            st.one_of(st.integers(0, 32), st.integers(-8, -1), st.sampled_from(_HUGE)),
            st.one_of(st.integers(1, 8), st.integers(-1, 12), st.sampled_from([255, 2**32])),
            st.one_of(st.integers(1, 3), st.integers(-1, 0), st.sampled_from([2**31, 2**63]))), max_size=4))
        natural = 16
    if ok:
        ps = natural + draw(st.sampled_from([0, 0, 1, 4]))
        h, w = draw(st.integers(0, 4)), draw(st.integers(0, 4))
        rs = w * ps + draw(st.sampled_from([0, 0, 1, 8]))
        n = rs * h
    else:
        ps = draw(st.one_of(st.just(natural), st.integers(0, 8).map(lambda pad: natural + pad), st.integers(-4, 48),
                            st.sampled_from(_HUGE)))
        h, w = draw(st.one_of(st.integers(0, 4), _sizes)), draw(st.one_of(st.integers(0, 4), _sizes))
        rs = draw(st.one_of(st.just(w * ps), st.integers(0, 8).map(lambda pad: w * ps + pad), st.integers(-4, 128),
                            st.sampled_from(_HUGE)))
        n = _lengths(draw, rs * h)
    data = draw(st.binary(min_size=n, max_size=n))
    big = draw(st.booleans())
    fields = [T.new("sensor_msgs/msg/PointField", name=nm, offset=o, datatype=dt, count=c) for nm, o, dt, c in specs]
    msg = T.new("sensor_msgs/msg/PointCloud2", header=cv.make_header(T, 1, "lidar"), height=h, width=w,
                fields=fields, is_bigendian=big, point_step=ps, row_step=rs, data=np.frombuffer(data, np.uint8),
                is_dense=False)
    return SimpleNamespace(msg=msg, specs=specs, ps=ps, rs=rs, h=h, w=w, data=data, big=big)


@fuzz(200)
@given(c=clouds())
def test_cloud_to_array_never_leaks(c):
    dt = attempt(ConversionError, cv.cloud_dtype, c.msg)
    if dt is not None:
        assert dt.itemsize == c.ps and list(dt.names) == [str(s[0]) for s in c.specs]
    arr = attempt(ConversionError, cv.cloud_to_array, c.msg)
    if arr is not None:
        assert dt is not None and arr.shape == (c.h * c.w,) and arr.dtype.itemsize == c.ps
        assert all(arr.dtype.fields[n][0].base.isnative for n in arr.dtype.names)
        if not c.big:  # little-endian data on a little-endian machine: the bytes of the points, unpadded
            assert np.little_endian
            wp = c.w * c.ps
            assert arr.tobytes() == b"".join(c.data[r * c.rs: r * c.rs + wp] for r in range(c.h))


# ======================================================================================
# 2. DEPTH16
# ======================================================================================

@fuzz(100)
@given(raw=hnp.arrays(st.sampled_from([np.dtype("<u2"), np.dtype(">u2")]),
                      hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=7)))
def test_decode_depth16_any_samples(raw):
    depth, conf = units.decode_depth16(raw)
    assert depth.shape == conf.shape == raw.shape
    assert depth.dtype == np.float32 and conf.dtype == np.float32
    r = raw.astype(np.uint16)
    mm, code = r & 0x1FFF, r >> 13
    valid = mm != 0
    assert np.all(np.isnan(depth[~valid]))
    assert np.all(np.isfinite(depth[valid])) and np.all(depth[valid] > 0) and np.all(depth[valid] <= 8.192)
    np.testing.assert_allclose(depth[valid], mm[valid] / 1000.0, rtol=1e-6)
    assert np.all((conf >= 0) & (conf <= 1))
    assert np.all(conf[code == 0] == 1.0)
    np.testing.assert_allclose(conf[code > 0], (code[code > 0] - 1) / 7.0, rtol=1e-6)


@fuzz(120)
@given(data=st.data())
def test_read_depth16_file(fuzz_dir, data):
    w = data.draw(st.one_of(st.integers(1, 12), st.integers(-2, 0)), label="width")
    h = data.draw(st.one_of(st.integers(1, 12), st.integers(-2, 0)), label="height")
    n = data.draw(st.one_of(st.just(max(2 * w * h, 0)), st.integers(0, 2 * 12 * 12 + 3)), label="length")
    raw = data.draw(st.binary(min_size=n, max_size=n), label="bytes")
    path = fuzz_dir / "x.depth16"
    path.write_bytes(raw)
    samples = attempt(ConversionError, read_depth16, path, w, h)
    assert (samples is not None) == (w > 0 and h > 0 and len(raw) == 2 * w * h)
    if samples is not None:
        assert samples.shape == (h, w) and samples.dtype == np.uint16 and samples.dtype.isnative
        assert samples.astype("<u2").tobytes() == raw


_CW, _CH, _DW, _DH = 16, 12, 8, 6
_IMPORT_CAL = Calibration(CameraModel(_CW, _CH, [[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]]),
                          CameraModel(_DW, _DH, [[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]]), np.eye(3),
                          [0.01, 0.0, 0.0])
_GOOD_JPEG = cv2.imencode(".jpg", np.random.default_rng(5).integers(0, 255, (_CH, _CW, 3), dtype=np.uint8))[1].tobytes()
_stems = st.one_of(st.sampled_from(["IMG_20210930_152419432", "IMG_99999999_999999", "bunch_a", "20211301_250000"]),
                   st.text(alphabet=string.ascii_letters + string.digits + "_-", min_size=1, max_size=24))
_txt_lines = st.builds(
    lambda key, sep, nums, joiner: f"{key}{sep}{joiner.join(nums)}",
    st.sampled_from(["gps", "GPS", "fix", "lat", "lon", "alt", "accel", "Accelerometer", "acc x=", "gyro",
                     "battery", "", "#gps"]),
    st.sampled_from([": ", " = ", " ", ":", ""]),
    st.lists(st.one_of(st.floats().map(repr), st.integers().map(str),
                       st.sampled_from(["1e999", "-1e999", "nan", "-", ".", "1.2.3", "+.5e-3"])), max_size=4),
    st.sampled_from([", ", " ", ","]))
_counter = itertools.count()
_txts = st.one_of(st.text(max_size=200), st.lists(_txt_lines, max_size=6).map("\n".join))


@fuzz(25)
@given(data=st.data())
def test_import_folder_fuzzed_capture(fuzz_dir, data):
    folder = fuzz_dir / f"phone{next(_counter)}"
    folder.mkdir()
    stem = data.draw(_stems, label="stem")
    right = data.draw(st.integers(0, 2), label="well-formed depth16") > 0
    depth16 = data.draw(st.binary(min_size=2 * _DW * _DH, max_size=2 * _DW * _DH) if right
                        else st.binary(max_size=4 * _DW * _DH), label="depth16")
    jpeg = data.draw(st.sampled_from(["good", "good", "mutated", "garbage"]).flatmap(lambda k: {
        "good": st.just(_GOOD_JPEG), "mutated": mutated(_GOOD_JPEG, hot=list(range(40))),
        "garbage": st.binary(max_size=40)}[k]), label="jpg")
    txt = data.draw(st.one_of(st.none(), _txts), label="txt")
    (folder / f"{stem}.depth16").write_bytes(depth16)
    (folder / f"{stem}.jpg").write_bytes(jpeg)
    if txt is not None:
        (folder / f"{stem}.txt").write_text(txt)
    out = fuzz_dir / "phone.mcap"
    counts = attempt(GrapeYieldError, import_folder, folder, out, _IMPORT_CAL, depth_size=(_DW, _DH),
                     overwrite=True)
    if counts is not None:
        assert counts["captures"] == 1
        frames = list(FrameReader(out))  # what the import wrote reads back
        assert len(frames) == 1 and frames[0].color_compressed == jpeg
        raw = np.frombuffer(depth16, "<u2").reshape(_DH, _DW)
        np.testing.assert_array_equal(units.depth_m_to_mm_u16(frames[0].depth_m), raw & 0x1FFF)


@fuzz(200)
@given(text=_txts)
def test_parse_txt_never_leaks(text):
    out = parse_txt(text, where="fuzz.txt")
    assert set(out) <= {"gps", "accel", "gyro"}
    for key, v in out.items():
        assert len(v) == 3 and all(isinstance(x, float) for x in v), (key, v)
    if "gps" in out:
        assert -90 <= out["gps"][0] <= 90 and -180 <= out["gps"][1] <= 180


@fuzz(150)
@given(stem=st.one_of(st.text(max_size=30), st.builds(
    lambda p, y, mo, d, h, mi, s, ms, sep: f"{p}{y:04d}{mo:02d}{d:02d}{sep}{h:02d}{mi:02d}{s:02d}{ms}",
    st.sampled_from(["IMG_", "", "x"]), st.integers(0, 9999), st.integers(0, 99), st.integers(0, 99),
    st.integers(0, 99), st.integers(0, 99), st.integers(0, 99), st.sampled_from(["", "4", "43", "432"]),
    st.sampled_from(["_", "-", "T", " ", ""]))), offset=st.floats(-14, 14))
def test_stamp_from_stem_never_leaks(stem, offset):
    s = stamp_from_stem(stem, offset)
    assert s is None or isinstance(s, int)


# ======================================================================================
# 3. calibration YAML (contract section 6)
# ======================================================================================

_BASE_CAL = Calibration(
    CameraModel(1008, 756, [[554.0, 0, 503.5], [0, 555.0, 377.5], [0, 0, 1]], [0.1, -0.05, 0.001, 0.0005, 0.01],
                "plumb_bob"),
    CameraModel(640, 480, [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]),
    np.eye(3), [0.012, 0.001, 0.0], rms_px=0.4).to_dict()

_scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from([10**400, -(10**400), 2**64]),
                     _floats, st.text(max_size=6), st.binary(max_size=4), st.dates())
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=10), st.dictionaries(st.text(max_size=5), inner, max_size=4),
    st.builds(lambda r, c, x: [[x] * c] * r, st.integers(0, 4), st.integers(0, 4), inner)), max_leaves=12)
_SNIPPETS = ["", "---", "a: 2021-13-45\n", "color: 2021-02-30\n", "[" * 600 + "]" * 600, "{" * 600, "a: *nope\n",
             "? [a, b]\n: 1\n", "color: !!python/object:os.system {}\n", "--- 1\n--- 2\n", "%YAML 9.9\n---\n1\n",
             "R: !!binary '%%%'\n", "\ufeffcolor: 1\n", "\x00", "a: !!float abc\n", "a: !!int 0x\n", "- - - -\n"]


@st.composite
def calibration_yaml(draw):
    """Bytes of a calibration YAML: the valid one mutated, re-dumped, cut, or no YAML at all."""
    mode = draw(st.sampled_from(["mutated", "mutated", "mutated", "text-cut", "text-edit", "garbage", "snippet",
                                 "utf16"]))
    good_text = yaml.safe_dump(_BASE_CAL, sort_keys=False)
    if mode == "mutated":
        d = copy.deepcopy(_BASE_CAL)
        for _ in range(draw(st.integers(0, 3))):
            parent, key = None, None
            node = d
            while isinstance(node, (dict, list)) and node and (parent is None or draw(st.booleans())):
                keys = list(node) if isinstance(node, dict) else list(range(len(node)))
                parent, key = node, draw(st.sampled_from(keys))
                node = node[key]
            if parent is None:
                d = draw(_values)
                continue
            action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
            if action == "delete":
                del parent[key]
            elif action == "add" and isinstance(parent, dict):
                parent[draw(st.text(max_size=5))] = draw(_values)
            else:
                parent[key] = draw(_values)
        return yaml.safe_dump(d, sort_keys=False, allow_unicode=draw(st.booleans())).encode(), d == _BASE_CAL
    if mode == "text-cut":
        return good_text[: draw(st.integers(0, len(good_text) - 1))].encode(), False
    if mode == "text-edit":
        i = draw(st.integers(0, len(good_text) - 1))
        return (good_text[:i] + draw(st.text(max_size=3)) + good_text[i + 1:]).encode("utf-8", "surrogatepass"), False
    if mode == "garbage":
        return draw(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(
            lambda t: t.encode("utf-8", "surrogatepass")))), False
    if mode == "snippet":
        return draw(st.sampled_from(_SNIPPETS)).encode("utf-8"), False
    return good_text.encode("utf-16"), True


@fuzz(150)
@given(case=calibration_yaml())
def test_calibration_yaml_reader_never_leaks(fuzz_dir, case):
    text, intact = case
    path = fuzz_dir / "calibration.yaml"
    path.write_bytes(text)
    with time_limit(20):
        cal = attempt(CalibrationError, Calibration.from_yaml, path)
    if intact:
        assert cal is not None and cal.to_dict() == _BASE_CAL
    if cal is not None:
        assert cal.R.shape == (3, 3) and cal.T.shape == (3,) and np.all(np.isfinite(cal.T))
        for cam in (cal.color, cal.depth):
            assert cam.width > 0 and cam.height > 0 and cam.K.shape == (3, 3) and cam.fx > 0 and cam.fy > 0
        assert cal.rms_px is None or isinstance(cal.rms_px, float)


# ======================================================================================
# 4. damaged bags (FrameReader)
# ======================================================================================

def _mcap_layout(data: bytes) -> SimpleNamespace:
    """Where the records of an intact, unindexed-chunk MCAP lie: record starts, chunk CRC fields,
    message payloads per topic."""
    starts, chunks, payloads, channels, msgs = [], [], {}, {}, []

    def walk(pos, end, inside_chunk):
        while pos + 9 <= end:
            op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
            starts.append(pos)
            body = pos + 9
            if op == 0x06 and not inside_chunk:  # Chunk: start, end, size, crc, compression, records
                p = body + 28
                n = struct.unpack_from("<I", data, p)[0]
                assert n == 0, f"chunk compressed with {data[p + 4:p + 4 + n]!r}: these tests need plain chunks"
                p += 4 + n
                records = struct.unpack_from("<Q", data, p)[0]
                chunks.append((body + 24, p + 8, p + 8 + records))
                walk(p + 8, p + 8 + records, True)
            elif op == 0x04:  # Channel: id, schema id, topic
                channels[struct.unpack_from("<H", data, body)[0]] = data[body + 8: body + 8 + struct.unpack_from(
                    "<I", data, body + 4)[0]].decode()
            elif op == 0x05:  # Message: channel id, sequence, log time, publish time, data
                msgs.append((struct.unpack_from("<H", data, body)[0], body + 22, body + length))
            pos = body + length

    walk(8, len(data), False)
    for cid, s, e in msgs:
        payloads.setdefault(channels.get(cid, "?"), []).append((s, e))
    return SimpleNamespace(starts=starts, chunks=chunks, payloads=payloads)


@pytest.fixture(scope="module")
def note10_bag(tmp_path_factory):
    from synthbag import write_note10_bag

    d = tmp_path_factory.mktemp("fuzz_bag")
    write_note10_bag(d / "x.mcap", frames=2)
    data = (d / "x.mcap").read_bytes()
    assert len(list(FrameReader(d / "x.mcap"))) == 2
    lay = _mcap_layout(data)
    hot = set(range(64)) | set(range(len(data) - 64, len(data)))
    for s in lay.starts:
        hot.update(range(s, s + 48))
    heads = []  # the first bytes of every message: CDR header, stamps, frame ids, sizes, encodings
    for spans in lay.payloads.values():
        for s, e in spans:
            heads.extend(range(s, min(e, s + 160)))
    hot.update(heads)
    calib_heads = [o for t, spans in lay.payloads.items() if t.endswith("camera_info") or t == "/tf_static"
                   for s, e in spans for o in range(s, min(e, s + 400))]
    return Fixture(data=data, dir=d, hot=sorted(hot), heads=heads, calib_heads=calib_heads, chunks=lay.chunks)


def _iterate(path) -> list:
    """Every frame of a bag; None where FrameReader raised the package's own error."""
    frames = []
    try:
        for f in FrameReader(path):
            assert f.depth_m.dtype == np.float32
            assert f.depth_m.shape == (f.calibration.depth.height, f.calibration.depth.width)
            img = attempt(ConversionError, f.color_image, 8)
            assert img is None or (img.dtype == np.uint8 and img.ndim == 3)
            frames.append(f)
    except GrapeYieldError as exc:
        note(f"FrameReader: {type(exc).__name__} after {len(frames)} frame(s)")
        return None
    note(f"FrameReader: {len(frames)} frame(s)")
    return frames


def calibration_of(path):
    """A fresh reader's calibration (the prescan of the bag's CameraInfo and /tf_static)."""
    return FrameReader(path).calibration


def _with_crcs(b: bytearray, chunks) -> bytes:
    """The chunk CRCs recomputed, as a writer that checksums what it (wrongly) wrote would."""
    for crc_at, s, e in chunks:
        struct.pack_into("<I", b, crc_at, zlib.crc32(bytes(b[s:e])))
    return bytes(b)


@fuzz(80)
@given(data=st.data())
def test_frame_reader_on_damaged_mcap(note10_bag, data):
    """Truncated, bit-flipped, overwritten, grown or shrunk files (FrameReader.calibration on its own:
    test_frame_reader_calibration_on_damaged_mcap)."""
    path = note10_bag.dir / "damaged.mcap"
    path.write_bytes(_mutate(data.draw, note10_bag.data, note10_bag.hot))
    with time_limit(60):
        _iterate(path)


@st.composite
def _payload_damage(draw, bag, offsets):
    b = bytearray(bag.data)
    for _ in range(draw(st.integers(1, 3))):
        off = draw(st.sampled_from(offsets))
        op = draw(st.sampled_from(["flip", "overwrite", "zero", "ones"]))
        if op == "flip":
            b[off] ^= 1 << draw(st.integers(0, 7))
        else:
            n = draw(st.integers(1, 8))
            b[off:off + n] = {"overwrite": lambda: draw(st.binary(min_size=n, max_size=n)), "zero": lambda: bytes(n),
                              "ones": lambda: b"\xff" * n}[op]()
    b = _with_crcs(b, bag.chunks)
    if draw(st.booleans()):  # and also no index: the linear (salvage) reader
        b = b[: draw(st.integers(bag.chunks[-1][2], len(b) - 1))]
    return b


@fuzz(60)
@given(data=st.data())
def test_frame_reader_on_undecodable_messages(note10_bag, data):
    """Message bytes damaged behind valid chunk CRCs (or in a file written without CRCs): every
    message reaches the CDR decoder and the frame assembler."""
    path = note10_bag.dir / "bad_messages.mcap"
    path.write_bytes(data.draw(_payload_damage(note10_bag, note10_bag.heads)))
    with time_limit(60):
        _iterate(path)


@fuzz(40, phases=[Phase.explicit, Phase.generate], report_multiple_bugs=False)
@given(data=st.data())
def test_frame_reader_calibration_on_damaged_mcap(note10_bag, data):
    """FrameReader.calibration of the damaged files of the two properties above."""
    path = note10_bag.dir / "bad_calibration.mcap"
    if data.draw(st.booleans(), label="behind valid CRCs"):
        path.write_bytes(data.draw(_payload_damage(note10_bag, note10_bag.calib_heads)))
    else:
        path.write_bytes(_mutate(data.draw, note10_bag.data, note10_bag.hot))
    with time_limit(60):
        attempt(GrapeYieldError, calibration_of, path)


def _undecodable_calibration(bag, case: str) -> bytes:
    """The bag with its depth CameraInfo or /tf_static undecodable, the chunk CRCs still passing."""
    b = bytearray(bag.data)
    if case == "summary schema name":
        # one bit of the summary section's Schema record ("sensor_msgs/msg/CameraInfo" -> "rensor_...");
        # the summary carries no CRC that is checked (offset 1885702 of the 1889870-byte bag)
        b[bag.data.rfind(b"sensor_msgs/msg/CameraInfo")] ^= 1
        return bytes(b)
    for crc_at, _, _ in bag.chunks:  # CRC 0: "not computed" (MCAP spec), nothing is checked
        struct.pack_into("<I", b, crc_at, 0)
    topic, at, bit = {"depth camera_info string length": ("/note10/depth/camera_info", 65, 6),
                      "tf_static frame id utf-8": ("/tf_static", 41, 7)}[case]
    b[_mcap_layout(bag.data).payloads[topic][0][0] + at] ^= 1 << bit
    return bytes(b)


@pytest.mark.parametrize("case", ["summary schema name", "depth camera_info string length",
                                  "tf_static frame id utf-8"])
def test_undecodable_calibration_is_a_project_error(note10_bag, case):
    """Found by the property above (once rosbags' SerdeError / KeyError escaped the calibration
    prescan): iterating and the prescan both report the damage as the project's own error."""
    path = note10_bag.dir / "undecodable_calibration.mcap"
    path.write_bytes(_undecodable_calibration(note10_bag, case))
    assert _iterate(path) is None
    with time_limit(60):
        attempt(GrapeYieldError, calibration_of, path)


@pytest.fixture(scope="module")
def rosbag2_dir(tmp_path_factory):
    from synthbag import write_note10_bag

    d = tmp_path_factory.mktemp("fuzz_rosbag2") / "bag"
    write_note10_bag(d, frames=2)
    assert (d / "metadata.yaml").is_file()
    return Fixture(dir=d, meta=yaml.safe_load((d / "metadata.yaml").read_text()))


def _leaves(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))
    else:
        yield path


@st.composite
def _metadata(draw, meta):
    mode = draw(st.sampled_from(["edit", "edit", "edit", "cut", "garbage"]))
    text = yaml.safe_dump(meta, sort_keys=False)
    if mode == "cut":
        return text[: draw(st.integers(0, len(text) - 1))]
    if mode == "garbage":
        return draw(st.text(max_size=100))
    m = copy.deepcopy(meta)
    for _ in range(draw(st.integers(1, 3))):
        p = draw(st.sampled_from(list(_leaves(m))))
        parent = m
        for k in p[:-1]:
            parent = parent[k]
        if draw(st.booleans()):
            parent[p[-1]] = draw(_values)
        else:
            parent[p[-1]] = draw(st.one_of(st.integers(-1, 3), st.sampled_from(["", "mcap", "sqlite3", "zstd",
                                                                                 "x.mcap", "bag.mcap"])))
    return yaml.safe_dump(m, sort_keys=False)


@fuzz(25)
@given(data=st.data())
def test_frame_reader_on_damaged_rosbag2_metadata(rosbag2_dir, data):
    (rosbag2_dir.dir / "metadata.yaml").write_text(data.draw(_metadata(rosbag2_dir.meta)), errors="surrogatepass")
    with time_limit(60):
        _iterate(rosbag2_dir.dir)
        attempt(GrapeYieldError, calibration_of, rosbag2_dir.dir)


@pytest.mark.parametrize("key, value", [("message_count", "abc"), ("message_count", None), ("name", [])])
def test_rosbag2_metadata_topics_of_the_wrong_type(rosbag2_dir, key, value):
    """Found by the property above (a ValueError / TypeError from the connections loop once escaped)."""
    m = copy.deepcopy(rosbag2_dir.meta)
    topic = m["rosbag2_bagfile_information"]["topics_with_message_count"][0]
    (topic if key == "message_count" else topic["topic_metadata"])[key] = value
    (rosbag2_dir.dir / "metadata.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    with time_limit(60):
        attempt(GrapeYieldError, FrameReader, rosbag2_dir.dir)
