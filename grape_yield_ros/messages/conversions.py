"""numpy <-> ROS 2 messages, written against field names so that one module serves
``rclpy`` message classes and ``rosbags`` message objects alike.

Reading
-------
Every ``*_to_*`` reader only uses attribute access by field name (``msg.height``,
``msg.header.stamp.sec`` ...) and ``np.frombuffer`` on ``uint8[]`` data, which works on
rclpy's ``array.array('B')``, on rosbags' ``np.ndarray`` and on ``bytes``. Readers
return native-byte-order, C-contiguous arrays; they are zero-copy views of the
message buffer where the layout allows (no row padding, native byte order) and so
may be read-only, otherwise exactly one copy is made.

Building: the types provider
----------------------------
Builders take a :class:`MessageTypes` (``types``) that hands out message classes
by their ROS name (``"sensor_msgs/msg/Image"``):

* :func:`rosbags_types` (the default when ``types`` is None): classes from
  :func:`grape_yield_ros.messages.typestore.get_typestore`, for bags.
* :func:`rclpy_types`: the rclpy classes (``sensor_msgs.msg.Image``), for nodes.

The two differ: rosbags classes are dataclasses that need *every* field as a
keyword (nested ``Header``/``Time`` too), numeric arrays as ``np.ndarray`` of the
exact dtype; rclpy classes accept partial keywords but want ``array.array`` for
numeric sequences (a numpy array fails their type check, a list is checked
element by element, slowly). One way serves both: ``types.new(name, **fields)``
looks the field list up in the rosbags type store (the same ``.msg`` definitions
as rclpy's), coerces each given value to what the backend wants (numeric
sequences -> ``np.ndarray`` or ``array.array`` with a single memcpy; fixed arrays
-> ``np.ndarray``) and, for rosbags only, fills every missing field with its
zero default, recursively. Nested messages are built with ``types.new`` too.

Conventions: colour is BGR ``uint8`` (H, W, 3); depth ``16UC1`` is millimetres,
``32FC1`` metres (see :mod:`grape_yield_ros.core.units`, this module does not
convert units); stamps are ``int`` nanoseconds.

Bad input raises :class:`~grape_yield_ros.errors.ConversionError` whose
``field`` names the message field and whose message gives the values seen.
"""

from __future__ import annotations

import array
import functools
import importlib
from typing import Any, Sequence

import numpy as np

from ..errors import ConversionError

# --------------------------------------------------------------------------------------
# types provider
# --------------------------------------------------------------------------------------

#: rosbags/ROS base type name -> numpy dtype (little-endian native layout).
_BASE_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "octet": np.uint8, "char": np.uint8,
    "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
    "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
    "float32": np.float32, "float64": np.float64,
}
#: numpy dtype char -> array.array typecode, for rclpy numeric sequences.
_ARRAY_TYPECODES = {
    np.dtype(np.int8): "b", np.dtype(np.uint8): "B", np.dtype(np.int16): "h", np.dtype(np.uint16): "H",
    np.dtype(np.int32): "i", np.dtype(np.uint32): "I", np.dtype(np.int64): "q", np.dtype(np.uint64): "Q",
    np.dtype(np.float32): "f", np.dtype(np.float64): "d",
}
_NAME, _ARRAY, _SEQUENCE = 2, 3, 4  # rosbags Nodetype values (BASE is 1)


class MessageTypes:
    """Hands out message classes by ROS name and builds messages for one backend.

    ``backend`` is ``"rosbags"`` or ``"rclpy"``. Field definitions always come from
    the rosbags type store (Kilted + the project's messages).
    """

    def __init__(self, backend: str, typestore=None):
        if backend not in ("rosbags", "rclpy"):
            raise ConversionError(f"unknown message backend {backend!r}", field="backend", value=backend)
        if typestore is None:
            from .typestore import get_typestore

            typestore = get_typestore()
        self.backend = backend
        self.typestore = typestore
        self._classes: dict[str, type] = {}

    def __repr__(self) -> str:
        return f"MessageTypes({self.backend!r})"

    def cls(self, msgtype: str) -> type:
        """The message class for ``"pkg/msg/Name"``."""
        c = self._classes.get(msgtype)
        if c is None:
            if self.backend == "rosbags":
                try:
                    c = self.typestore.types[msgtype]
                except KeyError:
                    raise ConversionError(f"message type {msgtype!r} not in the type store",
                                          field="msgtype", value=msgtype) from None
            else:
                pkg, _, name = msgtype.split("/")
                c = getattr(importlib.import_module(f"{pkg}.msg"), name)
            self._classes[msgtype] = c
        return c

    def fielddefs(self, msgtype: str):
        try:
            return self.typestore.fielddefs[msgtype][1]
        except KeyError:
            raise ConversionError(f"message type {msgtype!r} not in the type store",
                                  field="msgtype", value=msgtype) from None

    def new(self, msgtype: str, **fields) -> Any:
        """Build a ``msgtype`` message from keyword fields (missing ones default to zero)."""
        defs = self.fielddefs(msgtype)
        known = {n for n, _ in defs}
        unknown = set(fields) - known
        if unknown:
            raise ConversionError(f"{msgtype} has no field(s) {sorted(unknown)}; fields are {sorted(known)}",
                                  field=sorted(unknown)[0], value=fields[sorted(unknown)[0]])
        kw = {}
        late = {}
        for name, (ntype, desc) in defs:
            if name in fields:
                v = self._coerce(ntype, desc, fields[name], msgtype, name)
                if isinstance(v, array.array):
                    late[name] = v  # rclpy: assigned below, without the constructor's copy
                else:
                    kw[name] = v
            elif self.backend == "rosbags":
                kw[name] = self._default(ntype, desc)
        msg = self.cls(msgtype)(**kw)
        if late:
            # rclpy's setter keeps an array.array as it is only when field checking is on
            # (otherwise it copies it); the check for an array.array is just its typecode.
            saved = getattr(msg, "_check_fields", None)
            if saved is not None:
                msg._check_fields = True
            try:
                for name, v in late.items():
                    setattr(msg, name, v)
            finally:
                if saved is not None:
                    msg._check_fields = saved
        return msg

    # -- helpers -------------------------------------------------------------------
    def _coerce(self, ntype, desc, value, msgtype, name):
        if ntype in (_ARRAY, _SEQUENCE):
            (etype, edesc), size = desc
            if etype == 1 and edesc[0] in _BASE_DTYPES:
                dt = np.dtype(_BASE_DTYPES[edesc[0]])
                arr = _as_dtype_array(value, dt)
                if ntype == _ARRAY and arr.size != size:
                    raise ConversionError(f"{msgtype}.{name} needs {size} values, got {arr.size}",
                                          field=name, value=arr.size)
                if self.backend == "rosbags":
                    return arr
                if dt == np.bool_:
                    return [bool(x) for x in arr]  # rclpy keeps bool arrays as lists
                if ntype == _ARRAY:
                    return arr  # rclpy keeps fixed-size numeric arrays as numpy arrays
                out = array.array(_ARRAY_TYPECODES[dt])  # rclpy numeric sequences: array.array
                out.frombytes(memoryview(arr).cast("B"))
                return out
            return list(value)
        return value

    def _default(self, ntype, desc):
        if ntype == 1:
            base = desc[0]
            if base == "string":
                return ""
            if base == "bool":
                return False
            if base in ("float32", "float64"):
                return 0.0
            return 0
        if ntype == _NAME:
            return self.new(desc)
        (etype, edesc), size = desc
        if etype == 1 and edesc[0] in _BASE_DTYPES:
            return np.zeros(size if ntype == _ARRAY else 0, dtype=_BASE_DTYPES[edesc[0]])
        if ntype == _ARRAY:
            return [self._default(etype, edesc) for _ in range(size)]
        return []

    def const(self, msgtype: str, name: str):
        """A constant of a message type (``const("visualization_msgs/msg/Marker", "SPHERE")``)."""
        for cname, _, value in self.typestore.fielddefs[msgtype][0]:
            if cname == name:
                return value
        raise ConversionError(f"{msgtype} has no constant {name!r}", field=name, value=None)


def _as_dtype_array(value, dt: np.dtype) -> np.ndarray:
    """1-D C-contiguous array of ``dt`` from an array, buffer or sequence (no copy when possible)."""
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (bytes, bytearray, memoryview)) and dt == np.uint8:
        arr = np.frombuffer(value, dtype=np.uint8)
    elif isinstance(value, array.array):
        arr = np.frombuffer(value, dtype=np.dtype(value.typecode))
    else:
        arr = np.asarray(value)
    if arr.dtype != dt:
        arr = arr.astype(dt)
    return np.ascontiguousarray(arr).reshape(-1)


@functools.lru_cache(maxsize=None)
def rosbags_types() -> MessageTypes:
    """The rosbags backend (project type store), cached."""
    return MessageTypes("rosbags")


@functools.lru_cache(maxsize=None)
def rclpy_types() -> MessageTypes:
    """The rclpy backend (generated ``pkg.msg`` classes), cached."""
    return MessageTypes("rclpy")


def _types(types: MessageTypes | None) -> MessageTypes:
    return rosbags_types() if types is None else types


def types_of(msg) -> MessageTypes:
    """The backend a message object belongs to (rosbags classes have ``__msgtype__``)."""
    return rosbags_types() if hasattr(type(msg), "__msgtype__") else rclpy_types()


def convert_message(msg, msgtype: str, types: MessageTypes):
    """The same message for another backend (rosbags <-> rclpy), through its CDR bytes.

    ``msgtype`` is the ROS name (``"sensor_msgs/msg/Image"``). A message already of
    ``types``' backend is returned as it is.
    """
    is_rosbags = hasattr(type(msg), "__msgtype__")
    if (types.backend == "rosbags") == is_rosbags:
        return msg
    from rclpy.serialization import deserialize_message, serialize_message

    if is_rosbags:
        return deserialize_message(bytes(types.typestore.serialize_cdr(msg, msgtype)), types.cls(msgtype))
    return types.typestore.deserialize_cdr(serialize_message(msg), msgtype)


def u8_view(data) -> np.ndarray:
    """``uint8[]`` field data (array.array, ndarray, bytes, list) as a 1-D uint8 array, no copy if possible."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    if isinstance(data, (list, tuple)):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


# --------------------------------------------------------------------------------------
# header / time
# --------------------------------------------------------------------------------------

def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (``sec``, ``nanosec``) -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_time(types: MessageTypes | None, stamp_ns: int):
    """int nanoseconds -> builtin_interfaces/Time (``nanosec`` always in [0, 1e9))."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _types(types).new("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def make_header(types: MessageTypes | None, stamp_ns: int, frame_id: str = ""):
    """std_msgs/Header with the given stamp (ns) and frame."""
    t = _types(types)
    return t.new("std_msgs/msg/Header", stamp=ns_to_time(t, stamp_ns), frame_id=str(frame_id))


def _header(types, header, stamp_ns, frame_id):
    """A header: a copy of ``header`` re-built for ``types``, or one from stamp and frame."""
    if header is not None:
        return make_header(types, stamp_to_ns(header.stamp), header.frame_id)
    return make_header(types, stamp_ns, frame_id)


# --------------------------------------------------------------------------------------
# sensor_msgs/Image
# --------------------------------------------------------------------------------------

def _encoding_table() -> dict[str, tuple[np.dtype, int]]:
    t: dict[str, tuple[np.dtype, int]] = {
        "rgb8": (np.uint8, 3), "rgba8": (np.uint8, 4), "rgb16": (np.uint16, 3), "rgba16": (np.uint16, 4),
        "bgr8": (np.uint8, 3), "bgra8": (np.uint8, 4), "bgr16": (np.uint16, 3), "bgra16": (np.uint16, 4),
        "mono8": (np.uint8, 1), "mono16": (np.uint16, 1),
        "yuv422": (np.uint8, 2), "uyvy": (np.uint8, 2), "yuv422_yuy2": (np.uint8, 2), "yuyv": (np.uint8, 2),
        "nv21": (np.uint8, 1), "nv24": (np.uint8, 1),
    }
    for bayer in ("rggb", "bggr", "gbrg", "grbg"):
        t[f"bayer_{bayer}8"] = (np.uint8, 1)
        t[f"bayer_{bayer}16"] = (np.uint16, 1)
    for bits, kind, dt in ((8, "U", np.uint8), (8, "S", np.int8), (16, "U", np.uint16), (16, "S", np.int16),
                           (32, "S", np.int32), (32, "F", np.float32), (64, "F", np.float64)):
        for ch in (1, 2, 3, 4):
            t[f"{bits}{kind}C{ch}"] = (dt, ch)
        t[f"{bits}{kind}C"] = (dt, 1)
    return {k: (np.dtype(v[0]), v[1]) for k, v in t.items()}


#: Every ``sensor_msgs/image_encodings`` name this module handles -> (element dtype, channels).
IMAGE_ENCODINGS: dict[str, tuple[np.dtype, int]] = _encoding_table()


def _check_uint32(what: str, **fields: int) -> None:
    """ConversionError naming the first of ``fields`` (sizes and steps: uint32 message fields) out of range."""
    for name, v in fields.items():
        if not 0 <= v <= 2**32 - 1:
            raise ConversionError(f"{what} {name} {v} is not a uint32", field=name, value=v)


def encoding_info(encoding: str) -> tuple[np.dtype, int]:
    """(element dtype, channels) of an Image encoding; ConversionError(field='encoding') if unknown."""
    try:
        return IMAGE_ENCODINGS[encoding]
    except (KeyError, TypeError):
        raise ConversionError(f"Image encoding {encoding!r} is not supported (known: "
                              f"{', '.join(sorted(IMAGE_ENCODINGS))})", field="encoding", value=encoding) from None


def image_to_numpy(msg, *, copy: bool = False) -> np.ndarray:
    """sensor_msgs/Image -> ndarray (H, W) for 1 channel, else (H, W, C).

    dtype from the encoding in native byte order; ``step`` row padding is dropped
    and ``is_bigendian`` data is byte-swapped. Zero-copy (possibly read-only) when
    rows are unpadded and the byte order is native, unless ``copy``.
    Raises ConversionError for an unknown ``encoding``, a size outside uint32,
    ``step < width x pixel size`` or ``len(data) != step x height``.
    """
    dt, ch = encoding_info(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    _check_uint32("Image", height=h, width=w, step=step)
    px = dt.itemsize * ch
    if step < w * px:
        raise ConversionError(f"Image step {step} < width {w} x pixel size {px} bytes ({msg.encoding})",
                              field="step", value=step)
    buf = u8_view(msg.data)
    if buf.size != step * h:
        raise ConversionError(f"Image data length {buf.size} != step {step} x height {h} = {step * h}",
                              field="data", value=buf.size)
    big = bool(msg.is_bigendian)
    src_dt = dt.newbyteorder(">" if big else "<") if dt.itemsize > 1 else dt
    shape = (h, w) if ch == 1 else (h, w, ch)
    if step == w * px:
        arr = buf.view(src_dt).reshape(shape) if buf.size else np.zeros(shape, src_dt)
    else:
        rows = buf.reshape(h, step)[:, : w * px]
        arr = np.array(rows, order="C").view(src_dt).reshape(shape)  # (ascontiguousarray keeps 1 row as a view)
        copy = False  # already a fresh array
    if src_dt != dt:
        return arr.astype(dt)  # byte swap: one copy to native order
    return arr.copy() if copy else arr


def numpy_to_image(types: MessageTypes | None, arr: np.ndarray, encoding: str, *, stamp_ns: int = 0,
                   frame_id: str = "", header=None, step: int | None = None, is_bigendian: bool = False):
    """ndarray -> sensor_msgs/Image.

    ``arr`` is (H, W) or (H, W, C) matching ``encoding`` (dtype and channel count,
    else ConversionError(field='encoding')). ``step`` > W x pixel size pads each row
    with zeros; ``is_bigendian`` writes big-endian samples. The header comes from
    ``header`` if given, else from ``stamp_ns``/``frame_id``.
    """
    t = _types(types)
    dt, ch = encoding_info(encoding)
    a = np.asarray(arr)
    got_ch = 1 if a.ndim == 2 else (a.shape[2] if a.ndim == 3 else -1)
    if a.dtype != dt or got_ch != ch:
        raise ConversionError(f"array {a.dtype} {a.shape} does not match Image encoding {encoding!r} "
                              f"({dt}, {ch} channel(s))", field="encoding", value=encoding)
    h, w = a.shape[:2]
    px = dt.itemsize * ch
    step = w * px if step is None else int(step)
    if step < w * px:
        raise ConversionError(f"Image step {step} < width {w} x pixel size {px} bytes ({encoding})",
                              field="step", value=step)
    out_dt = dt.newbyteorder(">" if is_bigendian else "<") if dt.itemsize > 1 else dt
    if out_dt != a.dtype or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a, dtype=out_dt)
    raw = a.reshape(-1).view(np.uint8)
    if step != w * px:
        padded = np.zeros((h, step), np.uint8)
        padded[:, : w * px] = raw.reshape(h, w * px)
        raw = padded.reshape(-1)
    return t.new("sensor_msgs/msg/Image", header=_header(t, header, stamp_ns, frame_id), height=h, width=w,
                 encoding=encoding, is_bigendian=int(bool(is_bigendian)), step=step, data=raw)


def image_to_bgr(msg) -> np.ndarray:
    """A colour Image (bgr8/bgra8/rgb8/rgba8/mono8, 16-bit variants scaled >> 8) -> BGR uint8 (H, W, 3)."""
    import cv2

    img = image_to_numpy(msg)
    enc = msg.encoding
    if img.dtype == np.uint16 and enc in ("rgb16", "rgba16", "bgr16", "bgra16", "mono16"):
        img = (img >> 8).astype(np.uint8)
        enc = enc.replace("16", "8")
    conv = {"bgr8": None, "bgra8": cv2.COLOR_BGRA2BGR, "rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR,
            "mono8": cv2.COLOR_GRAY2BGR, "8UC3": None, "8UC1": cv2.COLOR_GRAY2BGR}
    if enc not in conv:
        raise ConversionError(f"Image encoding {msg.encoding!r} is not a colour encoding "
                              f"(expected one of {sorted(conv)})", field="encoding", value=msg.encoding)
    code = conv[enc]
    if img.size == 0:  # cv2.cvtColor refuses an empty image
        return np.zeros((img.shape[0], img.shape[1], 3), np.uint8)
    return np.ascontiguousarray(img) if code is None else cv2.cvtColor(img, code)


def bgr_to_image(types: MessageTypes | None, img_bgr: np.ndarray, encoding: str = "bgr8", **kw):
    """BGR uint8 (H, W, 3) -> Image in ``encoding`` (bgr8, bgra8 with alpha 255, rgb8, rgba8)."""
    import cv2

    conv = {"bgr8": None, "bgra8": cv2.COLOR_BGR2BGRA, "rgb8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_BGR2RGBA}
    if encoding not in conv:
        raise ConversionError(f"colour encoding {encoding!r} not one of {sorted(conv)}", field="encoding",
                              value=encoding)
    img = np.asarray(img_bgr)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ConversionError(f"colour image must be uint8 (H, W, 3) BGR, got {img.dtype} {img.shape}",
                              field="data", value=img.shape)
    code = conv[encoding]
    return numpy_to_image(types, img if code is None else cv2.cvtColor(img, code), encoding, **kw)


# --------------------------------------------------------------------------------------
# sensor_msgs/CompressedImage
# --------------------------------------------------------------------------------------

def compressed_format(msg) -> str:
    """'jpeg' or 'png' from a CompressedImage (its ``format`` string, else the magic bytes)."""
    from ..core.image import sniff_format

    fmt = str(msg.format).lower()
    if "jpeg" in fmt or "jpg" in fmt:
        return "jpeg"
    if "png" in fmt:
        return "png"
    sniffed = sniff_format(bytes(u8_view(msg.data)[:8]))
    if not sniffed:
        raise ConversionError(f"CompressedImage format {msg.format!r} is neither JPEG nor PNG", field="format",
                              value=msg.format)
    return sniffed


def jpeg_size(data) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker without decoding, or None."""
    data = bytes(data[:1 << 20]) if not isinstance(data, bytes) else data
    i = 2
    n = len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        seglen = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            h = int.from_bytes(data[i + 5:i + 7], "big")
            w = int.from_bytes(data[i + 7:i + 9], "big")
            return w, h
        i += 2 + seglen
    return None


def png_size(data) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None."""
    head = bytes(data[:24])
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":  # (short: cut in IHDR)
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def compressed_size(data) -> tuple[int, int] | None:
    """(width, height) of JPEG or PNG bytes from their header (no decode), or None if neither."""
    return jpeg_size(data) if bytes(data[:3]) == b"\xff\xd8\xff" else png_size(data)


def compressed_bytes(msg) -> bytes:
    """The compressed payload of a CompressedImage as bytes (one copy)."""
    return u8_view(msg.data).tobytes()


def compressed_to_numpy(msg, reduction: int = 1) -> np.ndarray:
    """CompressedImage (JPEG/PNG) -> BGR uint8 (H, W, 3); ``reduction`` 1/2/4/8 decodes at 1/r size
    (libjpeg DCT scaling for JPEG, fast)."""
    from ..core.image import decode_compressed

    return decode_compressed(u8_view(msg.data), reduction=reduction, where="CompressedImage.data")


def bytes_to_compressed(types: MessageTypes | None, data: bytes, fmt: str = "jpeg", *, stamp_ns: int = 0,
                        frame_id: str = "", header=None):
    """Already-compressed bytes -> CompressedImage (``format`` 'jpeg' or 'png'), payload unchanged."""
    t = _types(types)
    if fmt not in ("jpeg", "png"):
        raise ConversionError(f"CompressedImage format {fmt!r} not 'jpeg' or 'png'", field="format", value=fmt)
    return t.new("sensor_msgs/msg/CompressedImage", header=_header(t, header, stamp_ns, frame_id), format=fmt,
                 data=np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data)


def numpy_to_compressed(types: MessageTypes | None, img_bgr: np.ndarray, fmt: str = "jpeg", *, quality: int = 90,
                        **kw):
    """BGR uint8 image -> CompressedImage, JPEG at ``quality`` or PNG."""
    from ..core.image import encode_jpeg, encode_png

    if fmt == "jpeg":
        data = encode_jpeg(img_bgr, quality)
    elif fmt == "png":
        data = encode_png(img_bgr)
    else:
        raise ConversionError(f"CompressedImage format {fmt!r} not 'jpeg' or 'png'", field="format", value=fmt)
    return bytes_to_compressed(types, data, fmt, **kw)


# --------------------------------------------------------------------------------------
# sensor_msgs/CameraInfo
# --------------------------------------------------------------------------------------

_N_COEFFS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def camera_info_to_model(msg, where: str = "CameraInfo"):
    """sensor_msgs/CameraInfo -> :class:`~grape_yield_ros.core.types.CameraModel` (K, D, model, size).

    An empty ``distortion_model`` with empty ``d`` means no distortion (plumb_bob
    zeros). Raises CalibrationError for a zero K, a ``k`` that is not 9 numbers,
    unknown model or a size of 0.
    """
    from ..core.types import CameraModel
    from ..errors import CalibrationError

    try:
        K = np.asarray(msg.k, dtype=np.float64).reshape(-1)
        D = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: k or d is not an array of numbers ({exc})") from exc
    if K.size != 9:
        raise CalibrationError(f"{where}: k needs 9 values (3x3 row-major), got {K.size}")
    K = K.reshape(3, 3)
    model = str(msg.distortion_model) or "plumb_bob"
    if model not in _N_COEFFS:
        raise CalibrationError(f"{where}: distortion_model {msg.distortion_model!r} not one of {sorted(_N_COEFFS)}")
    if D.size == 0:
        D = np.zeros(_N_COEFFS[model])
    if not np.any(K):
        raise CalibrationError(f"{where}: K is all zero (camera not calibrated)")
    return CameraModel(int(msg.width), int(msg.height), K, D, model)


def model_to_camera_info(types: MessageTypes | None, model, *, stamp_ns: int = 0, frame_id: str = "",
                         header=None):
    """CameraModel -> CameraInfo: k = K, d = D, r = identity, p = [K | 0], no binning/ROI."""
    t = _types(types)
    K = np.asarray(model.K, dtype=np.float64).reshape(3, 3)
    P = np.zeros((3, 4))
    P[:, :3] = K
    return t.new("sensor_msgs/msg/CameraInfo", header=_header(t, header, stamp_ns, frame_id),
                 height=int(model.height), width=int(model.width), distortion_model=str(model.model),
                 d=np.asarray(model.D, dtype=np.float64), k=K.reshape(-1), r=np.eye(3).reshape(-1),
                 p=P.reshape(-1))


# --------------------------------------------------------------------------------------
# geometry: quaternions, transforms, tf
# --------------------------------------------------------------------------------------

def quaternion_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Unit quaternion (normalised here) -> 3x3 rotation matrix, float64."""
    q = np.array([x, y, z, w], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ConversionError(f"quaternion {q.tolist()} has no direction", field="rotation", value=q.tolist())
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation matrix -> (x, y, z, w) with w >= 0 (Shepperd's method, numerically stable)."""
    m = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def make_transform_stamped(types: MessageTypes | None, parent: str, child: str, R: np.ndarray, t: Sequence[float],
                           stamp_ns: int = 0):
    """geometry_msgs/TransformStamped: pose of ``child`` in ``parent`` (``X_parent = R X_child + t``)."""
    tt = _types(types)
    x, y, z, w = matrix_to_quaternion(R)
    tv = np.asarray(t, dtype=np.float64).reshape(3)
    return tt.new("geometry_msgs/msg/TransformStamped", header=make_header(tt, stamp_ns, parent),
                  child_frame_id=child,
                  transform=tt.new("geometry_msgs/msg/Transform",
                                   translation=tt.new("geometry_msgs/msg/Vector3", x=float(tv[0]), y=float(tv[1]),
                                                      z=float(tv[2])),
                                   rotation=tt.new("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)))


def transform_to_matrix(tf) -> np.ndarray:
    """geometry_msgs/Transform (or TransformStamped) -> 4x4 float64 (child -> parent)."""
    tr = tf.transform if hasattr(tf, "transform") else tf
    r, p = tr.rotation, tr.translation
    M = np.eye(4)
    M[:3, :3] = quaternion_to_matrix(r.x, r.y, r.z, r.w)
    M[:3, 3] = (p.x, p.y, p.z)
    return M


def make_tf_message(types: MessageTypes | None, transforms: list):
    t = _types(types)
    return t.new("tf2_msgs/msg/TFMessage", transforms=list(transforms))


# --------------------------------------------------------------------------------------
# sensor_msgs/NavSatFix, Imu
# --------------------------------------------------------------------------------------

def make_navsatfix(types: MessageTypes | None, stamp_ns: int, frame_id: str, latitude: float, longitude: float,
                   altitude: float):
    """NavSatFix with status FIX, GPS service, unknown covariance."""
    t = _types(types)
    return t.new("sensor_msgs/msg/NavSatFix", header=make_header(t, stamp_ns, frame_id),
                 status=t.new("sensor_msgs/msg/NavSatStatus", status=0, service=1),
                 latitude=float(latitude), longitude=float(longitude), altitude=float(altitude),
                 position_covariance=np.zeros(9), position_covariance_type=0)


def make_imu(types: MessageTypes | None, stamp_ns: int, frame_id: str, linear_acceleration: Sequence[float],
             angular_velocity: Sequence[float] = (0.0, 0.0, 0.0)):
    """Imu with no orientation (orientation_covariance[0] = -1, REP 145), m/s^2 and rad/s."""
    t = _types(types)
    a = [float(v) for v in linear_acceleration]
    g = [float(v) for v in angular_velocity]
    oc = np.zeros(9)
    oc[0] = -1.0
    return t.new("sensor_msgs/msg/Imu", header=make_header(t, stamp_ns, frame_id),
                 orientation=t.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
                 orientation_covariance=oc,
                 angular_velocity=t.new("geometry_msgs/msg/Vector3", x=g[0], y=g[1], z=g[2]),
                 angular_velocity_covariance=np.zeros(9),
                 linear_acceleration=t.new("geometry_msgs/msg/Vector3", x=a[0], y=a[1], z=a[2]),
                 linear_acceleration_covariance=np.zeros(9))


# --------------------------------------------------------------------------------------
# sensor_msgs/PointCloud2
# --------------------------------------------------------------------------------------

#: PointField datatype -> numpy element dtype.
POINTFIELD_DTYPES = {1: np.dtype(np.int8), 2: np.dtype(np.uint8), 3: np.dtype(np.int16), 4: np.dtype(np.uint16),
                     5: np.dtype(np.int32), 6: np.dtype(np.uint32), 7: np.dtype(np.float32),
                     8: np.dtype(np.float64)}
_DTYPE_TO_POINTFIELD = {v: k for k, v in POINTFIELD_DTYPES.items()}


def pack_rgb(r: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """uint8 channels (N,) -> float32 (N,) holding uint32 ``0x00RRGGBB`` bit-for-bit (PCL's ``rgb``)."""
    u = (np.asarray(r, np.uint32) << 16) | (np.asarray(g, np.uint32) << 8) | np.asarray(b, np.uint32)
    return u.astype(np.uint32).view(np.float32)


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """PCL packed ``rgb`` (float32 or uint32, (N,)) -> uint8 (N, 3) in **RGB** order."""
    u = np.ascontiguousarray(rgb).view(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=-1).astype(np.uint8)


def points_to_cloud(types: MessageTypes | None, points, *, stamp_ns: int = 0, frame_id: str = "", header=None,
                    color_order: str = "bgr"):
    """Named per-point arrays -> unorganised PointCloud2 (height 1, width N, little-endian, packed).

    ``points`` is a dict ``{name: (N,) array}`` (field order kept) or a numpy structured
    array (its fields and offsets kept). Supported dtypes: int8/uint8/int16/uint16/
    int32/uint32/float32/float64; a (N, k) array becomes a field with ``count = k``.
    ``rgb``: float32 or uint32 ``0x00RRGGBB`` is stored as float32 bit-for-bit (PCL);
    a (N, 3) uint8 array is packed first, its channels in ``color_order`` ('bgr', the
    package convention, or 'rgb'). ``is_dense`` is True iff every x, y, z is finite.
    """
    t = _types(types)
    if isinstance(points, np.ndarray) and points.dtype.names:
        arr = np.ascontiguousarray(points.reshape(-1))
        names = list(arr.dtype.names)
        dtype = arr.dtype
    else:
        cols: dict[str, np.ndarray] = {}
        n = None
        for name, col in dict(points).items():
            a = np.asarray(col)
            if name == "rgb":
                if a.ndim == 2 and a.shape[1] == 3 and a.dtype == np.uint8:
                    if color_order not in ("bgr", "rgb"):
                        raise ConversionError(f"color_order {color_order!r} not 'bgr' or 'rgb'",
                                              field="color_order", value=color_order)
                    c = a if color_order == "rgb" else a[:, ::-1]
                    a = pack_rgb(c[:, 0], c[:, 1], c[:, 2])
                elif a.dtype in (np.uint32, np.int32):
                    a = np.ascontiguousarray(a).view(np.float32)
                elif a.dtype != np.float32:
                    raise ConversionError(f"PointCloud2 field 'rgb' must be float32/uint32 packed or (N, 3) uint8, "
                                          f"got {a.dtype} {a.shape}", field="rgb", value=str(a.dtype))
            if a.ndim == 0 or a.ndim > 2:
                raise ConversionError(f"PointCloud2 field {name!r} must be (N,) or (N, k), got {a.shape}",
                                      field=name, value=a.shape)
            if n is None:
                n = a.shape[0]
            elif a.shape[0] != n:
                raise ConversionError(f"PointCloud2 field {name!r} has {a.shape[0]} points, expected {n}",
                                      field=name, value=a.shape[0])
            if a.dtype not in _DTYPE_TO_POINTFIELD:
                raise ConversionError(f"PointCloud2 field {name!r}: dtype {a.dtype} has no PointField datatype",
                                      field=name, value=str(a.dtype))
            cols[name] = a
        names = list(cols)
        dtype = np.dtype([(k, v.dtype, v.shape[1:]) for k, v in cols.items()])
        arr = np.empty(n or 0, dtype=dtype)
        for k, v in cols.items():
            arr[k] = v
    fields = []
    for name in names:
        fdt, off = dtype.fields[name][:2]
        base, shape = (fdt.base, fdt.shape) if fdt.subdtype else (fdt, ())
        base_native = base.newbyteorder("=") if base.byteorder not in ("=", "|") else base
        if base_native not in _DTYPE_TO_POINTFIELD:
            raise ConversionError(f"PointCloud2 field {name!r}: dtype {base} has no PointField datatype",
                                  field=name, value=str(base))
        if base.byteorder == ">":
            raise ConversionError(f"PointCloud2 field {name!r} is big-endian; give native arrays", field=name,
                                  value=str(base))
        fields.append(t.new("sensor_msgs/msg/PointField", name=name, offset=int(off),
                            datatype=_DTYPE_TO_POINTFIELD[base_native], count=int(np.prod(shape)) if shape else 1))
    n = arr.shape[0]
    dense = True
    if all(k in names for k in ("x", "y", "z")) and n:
        dense = bool(np.isfinite(arr["x"]).all() and np.isfinite(arr["y"]).all() and np.isfinite(arr["z"]).all())
    return t.new("sensor_msgs/msg/PointCloud2", header=_header(t, header, stamp_ns, frame_id), height=1, width=n,
                 fields=fields, is_bigendian=False, point_step=dtype.itemsize, row_step=dtype.itemsize * n,
                 data=arr.view(np.uint8).reshape(-1) if n else np.zeros(0, np.uint8), is_dense=dense)


def cloud_dtype(msg) -> np.dtype:
    """The numpy structured dtype (itemsize ``point_step``) described by a PointCloud2's fields."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in POINTFIELD_DTYPES:
            raise ConversionError(f"PointField {f.name!r} has unknown datatype {f.datatype}", field="datatype",
                                  value=int(f.datatype))
        base = POINTFIELD_DTYPES[int(f.datatype)].newbyteorder(order)
        count = int(f.count)
        names.append(str(f.name))
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    except (ValueError, OverflowError) as exc:  # OverflowError: an offset or point_step beyond a C long
        raise ConversionError(f"PointCloud2 fields {names} at offsets {offsets} do not fit point_step "
                              f"{msg.point_step}: {exc}", field="point_step", value=int(msg.point_step)) from exc


def cloud_to_array(msg) -> np.ndarray:
    """PointCloud2 -> structured ndarray (height x width,) with one named field per PointField.

    Honours ``point_step``, ``row_step`` padding, field offsets/datatypes/counts and
    ``is_bigendian`` (returned in native byte order). Organised clouds are flattened
    row-major. ``rgb`` stays float32; see :func:`unpack_rgb`.
    """
    dt = cloud_dtype(msg)
    h, w = int(msg.height), int(msg.width)
    ps, rs = int(msg.point_step), int(msg.row_step)
    _check_uint32("PointCloud2", height=h, width=w, row_step=rs)
    if ps == 0 and h * w:
        raise ConversionError(f"PointCloud2 point_step 0 with {h * w} points", field="point_step", value=ps)
    if rs < w * ps:
        raise ConversionError(f"PointCloud2 row_step {rs} < width {w} x point_step {ps}", field="row_step", value=rs)
    buf = u8_view(msg.data)
    if buf.size != rs * h:
        raise ConversionError(f"PointCloud2 data length {buf.size} != row_step {rs} x height {h} = {rs * h}",
                              field="data", value=buf.size)
    if h * w == 0:
        arr = np.zeros(0, dtype=dt)
    elif rs == w * ps:
        arr = buf.view(dt)
    else:
        arr = np.ascontiguousarray(buf.reshape(h, rs)[:, : w * ps]).reshape(-1).view(dt)
    native = np.dtype({"names": dt.names,
                       "formats": [dt.fields[n][0].newbyteorder("=") for n in dt.names],
                       "offsets": [dt.fields[n][1] for n in dt.names], "itemsize": dt.itemsize})
    if native != dt:
        arr = arr.astype(native)
    return arr


# --------------------------------------------------------------------------------------
# visualization_msgs/MarkerArray
# --------------------------------------------------------------------------------------

BERRY_NAMESPACE = "berries"
COUNT_NAMESPACE = "berry_count"


def berries_to_markers(types: MessageTypes | None, centres_m: np.ndarray, radii_m: np.ndarray, *, stamp_ns: int = 0,
                       frame_id: str = "", header=None, ids: Sequence[int] | None = None,
                       colors: np.ndarray | None = None, text: str | None = None):
    """Berries -> MarkerArray: DELETEALL, then one SPHERE per berry, then a TEXT_VIEW_FACING count.

    ``centres_m`` (N, 3) metres in ``frame_id``; ``radii_m`` (N,) metres (scale =
    diameter); ``ids`` (N,) marker ids (default 0..N-1); ``colors`` (N, 4) RGBA
    float 0..1 (default grape purple, alpha 0.8). The count marker (namespace
    ``berry_count``, id 0) floats 5 cm above the highest berry (or at the origin).
    """
    t = _types(types)
    M = "visualization_msgs/msg/Marker"
    c = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    n = c.shape[0]
    if r.size != n:
        raise ConversionError(f"{n} centres but {r.size} radii", field="radii_m", value=r.size)
    ids_a = np.arange(n) if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids_a.size != n:
        raise ConversionError(f"{n} centres but {ids_a.size} ids", field="ids", value=ids_a.size)
    col = np.tile([0.45, 0.1, 0.55, 0.8], (n, 1)) if colors is None else np.asarray(colors, np.float64).reshape(-1, 4)
    if col.shape[0] != n:
        raise ConversionError(f"{n} centres but {col.shape[0]} colours", field="colors", value=col.shape[0])
    hdr = _header(t, header, stamp_ns, frame_id)

    def hcopy():
        return t.new("std_msgs/msg/Header", stamp=t.new("builtin_interfaces/msg/Time", sec=hdr.stamp.sec,
                                                        nanosec=hdr.stamp.nanosec), frame_id=hdr.frame_id)

    def pose(x, y, z):
        return t.new("geometry_msgs/msg/Pose", position=t.new("geometry_msgs/msg/Point", x=float(x), y=float(y),
                                                              z=float(z)),
                     orientation=t.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0))

    markers = [t.new(M, header=hcopy(), ns=BERRY_NAMESPACE, id=0, action=t.const(M, "DELETEALL"), pose=pose(0, 0, 0))]
    sphere, add = t.const(M, "SPHERE"), t.const(M, "ADD")
    for i in range(n):
        d = 2.0 * float(r[i])
        markers.append(t.new(
            M, header=hcopy(), ns=BERRY_NAMESPACE, id=int(ids_a[i]), type=sphere, action=add,
            pose=pose(*c[i]), scale=t.new("geometry_msgs/msg/Vector3", x=d, y=d, z=d),
            color=t.new("std_msgs/msg/ColorRGBA", r=float(col[i, 0]), g=float(col[i, 1]), b=float(col[i, 2]),
                        a=float(col[i, 3]))))
    pos = (0.0, 0.0, 0.0)
    if n:
        top = int(np.argmin(c[:, 1]))  # optical frame: y down, so the highest berry has the smallest y
        pos = (float(c[:, 0].mean()), float(c[top, 1] - r[top] - 0.05), float(c[:, 2].mean()))
    markers.append(t.new(
        M, header=hcopy(), ns=COUNT_NAMESPACE, id=0, type=t.const(M, "TEXT_VIEW_FACING"), action=add,
        pose=pose(*pos), scale=t.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.03),
        color=t.new("std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0),
        text=text if text is not None else f"{n} berries"))
    return t.new("visualization_msgs/msg/MarkerArray", markers=markers)


def markers_to_berries(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MarkerArray -> (centres (N, 3) m, radii (N,) m, ids (N,)) of its SPHERE markers in ``berries``."""
    cs, rs, ids = [], [], []
    for m in msg.markers:
        if m.ns == BERRY_NAMESPACE and int(m.type) == 2 and int(m.action) == 0:
            p = m.pose.position
            cs.append((p.x, p.y, p.z))
            rs.append(m.scale.x / 2.0)
            ids.append(int(m.id))
    return (np.asarray(cs, np.float64).reshape(-1, 3), np.asarray(rs, np.float64), np.asarray(ids, np.int64))


__all__ = [
    "MessageTypes", "rosbags_types", "rclpy_types", "types_of", "convert_message", "u8_view",
    "stamp_to_ns", "ns_to_time", "make_header",
    "IMAGE_ENCODINGS", "encoding_info", "image_to_numpy", "numpy_to_image", "image_to_bgr", "bgr_to_image",
    "compressed_format", "compressed_bytes", "compressed_size", "jpeg_size", "png_size", "compressed_to_numpy", "bytes_to_compressed", "numpy_to_compressed",
    "camera_info_to_model", "model_to_camera_info",
    "quaternion_to_matrix", "matrix_to_quaternion", "make_transform_stamped", "transform_to_matrix",
    "make_tf_message", "make_navsatfix", "make_imu",
    "POINTFIELD_DTYPES", "pack_rgb", "unpack_rgb", "points_to_cloud", "cloud_dtype", "cloud_to_array",
    "berries_to_markers", "markers_to_berries",
]
