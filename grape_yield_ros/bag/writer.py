"""Writing bags: sensor-profile input bags (:class:`InputBagWriter`) and the pipeline's
``output.mcap`` (:class:`OutputBagWriter`).

Both write ROS 2 CDR messages serialised by the project type store
(:func:`~grape_yield_ros.messages.typestore.get_typestore`, Kilted + grape_yield_msgs) into
MCAP, each channel's schema being the ``ros2msg`` text with every dependent
definition concatenated (``====`` / ``MSG: pkg/Name`` blocks), so that independent
readers (``mcap`` + ``mcap-ros2-support``, Foxglove, ``ros2 bag``) decode every
message, the project's own types included.

* A path ending in ``.mcap`` is written as a bare MCAP file (``mcap`` library writer).
* Any other path is a rosbag2 directory (``metadata.yaml`` + ``<name>.mcap``, rosbags
  writer, format version 9).

Writing is atomic: everything goes to a temporary name beside the target, renamed
onto the final name on a successful :meth:`close`; on an exception inside ``with``
(or :meth:`abort`) the temporary is removed and nothing is left at the final name.
The log time of every message is its header stamp (deterministic bags).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import BagError, ConversionError, ParameterError
from ..messages import profiles as P

# ------------------------------------------------------------------------------------------
# QoS
# ------------------------------------------------------------------------------------------


def _qos(transient_local: bool = False, depth: int = 10):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, 1 if transient_local else depth, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def _qos_yaml(qos) -> str:
    import io

    from rosbags.rosbag2.metadata import dump_qos_v9
    from ruamel.yaml import YAML

    stream = io.StringIO()
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    yaml.dump(dump_qos_v9([qos]), stream)
    return stream.getvalue().strip()


# ------------------------------------------------------------------------------------------
# sinks: one interface over the two containers
# ------------------------------------------------------------------------------------------


class _Sink:
    """Serialised-message sink with atomic finalisation."""

    def __init__(self, final: Path, overwrite: bool):
        self.final = Path(final)
        if self.final.exists() and not overwrite:
            raise BagError("exists already (pass overwrite=True to replace it)", path=self.final)
        parent = self.final.parent
        if not parent.is_dir():
            raise BagError(f"output directory {parent} does not exist", path=self.final)
        self._closed = False

    def _install(self, tmp: Path) -> None:
        """Move ``tmp`` onto the final name (replacing an existing one)."""
        if self.final.exists() or self.final.is_symlink():
            if self.final.is_dir() and not self.final.is_symlink():
                old = self.final.with_name(f".{self.final.name}.old-{os.getpid()}")
                os.replace(self.final, old)
                os.replace(tmp, self.final)
                shutil.rmtree(old, ignore_errors=True)
                return
            if tmp.is_dir():
                self.final.unlink()
        os.replace(tmp, self.final)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class _McapFileSink(_Sink):
    """A bare ``.mcap`` file via the ``mcap`` library."""

    def __init__(self, final: Path, overwrite: bool, compression: str | None, typestore):
        super().__init__(final, overwrite)
        from mcap.writer import CompressionType, Writer

        fd, tmp = tempfile.mkstemp(prefix=f".{self.final.name}.", suffix=".tmp", dir=self.final.parent)
        self.tmp = Path(tmp)
        os.chmod(self.tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; give it a normal file's mode
        self._fh = os.fdopen(fd, "wb")
        comp = {None: CompressionType.NONE, "none": CompressionType.NONE, "zstd": CompressionType.ZSTD,
                "lz4": CompressionType.LZ4}[compression]
        from importlib.metadata import version

        self._w = Writer(self._fh, compression=comp)
        self._w.start(profile="ros2", library=f"grape_yield_ros (mcap {version('mcap')})")
        self._ts = typestore
        self._schemas: dict[str, int] = {}

    def add(self, topic: str, msgtype: str, qos) -> int:
        sid = self._schemas.get(msgtype)
        if sid is None:
            text, _ = self._ts.generate_msgdef(msgtype, ros_version=2)
            sid = self._w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
            self._schemas[msgtype] = sid
        return self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid,
                                        metadata={"offered_qos_profiles": _qos_yaml(qos)})

    def write(self, handle: int, stamp_ns: int, data) -> None:
        self._w.add_message(channel_id=handle, log_time=int(stamp_ns), publish_time=int(stamp_ns),
                            data=bytes(data) if not isinstance(data, (bytes, bytearray)) else data)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._install(self.tmp)
        except BaseException:
            self._remove()
            raise

    def abort(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._remove()

    def _remove(self) -> None:
        try:
            self._fh.close()
        except Exception:
            pass
        try:
            self.tmp.unlink()
        except FileNotFoundError:
            pass


class _Rosbag2DirSink(_Sink):
    """A rosbag2 directory (MCAP storage) via the rosbags writer."""

    def __init__(self, final: Path, overwrite: bool, compression: str | None, typestore):
        super().__init__(final, overwrite)
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", suffix=".tmp", dir=self.final.parent))
        self.tmp = self.tmpdir / self.final.name  # same name, so the .mcap inside is <name>.mcap
        self._w = Writer(self.tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression not in (None, "none"):
            if compression != "zstd":
                raise BagError(f"rosbag2 directories support compression 'zstd' or none, got {compression!r}",
                               path=self.final)
            from rosbags.rosbag2 import CompressionFormat, CompressionMode

            self._w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._w.open()
        self._ts = typestore

    def add(self, topic: str, msgtype: str, qos):
        return self._w.add_connection(topic, msgtype, typestore=self._ts, offered_qos_profiles=[qos])

    def write(self, handle, stamp_ns: int, data) -> None:
        self._w.write(handle, int(stamp_ns), data)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.close()
            self._install(self.tmp)
        finally:
            shutil.rmtree(self.tmpdir, ignore_errors=True)

    def abort(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.close()
        except Exception:
            pass
        shutil.rmtree(self.tmpdir, ignore_errors=True)


def _open_sink(path, overwrite: bool, compression: str | None, typestore) -> _Sink:
    p = Path(path)
    cls = _McapFileSink if p.suffix == ".mcap" else _Rosbag2DirSink
    try:
        return cls(p, overwrite, compression, typestore)
    except BagError:
        raise
    except (OSError, KeyError) as exc:
        raise BagError(f"cannot create bag: {exc}", path=p) from exc


class _BagWriterBase:
    """Topic registry + serialisation over a sink. Use as a context manager."""

    def __init__(self, path, *, overwrite: bool, compression: str | None):
        from ..messages.typestore import get_typestore

        self.path = Path(path)
        self.typestore = get_typestore()
        self._sink = _open_sink(self.path, overwrite, compression, self.typestore)
        self._conns: dict[str, tuple[str, Any]] = {}
        #: messages written per topic.
        self.counts: dict[str, int] = {}

    def _conn(self, topic: str, msgtype: str, transient_local: bool = False):
        c = self._conns.get(topic)
        if c is None:
            c = (msgtype, self._sink.add(topic, msgtype, _qos(transient_local)))
            self._conns[topic] = c
            self.counts[topic] = 0
        elif c[0] != msgtype:
            raise BagError(f"topic {topic} already carries {c[0]}, cannot also write {msgtype}", path=self.path)
        return c[1]

    def write_serialized(self, topic: str, msgtype: str, data, stamp_ns: int, *, transient_local: bool = False):
        """Write already CDR-serialised bytes (e.g. from ``rclpy.serialization.serialize_message``)."""
        if self._sink._closed:
            raise BagError("writer is closed", path=self.path)
        self._sink.write(self._conn(topic, msgtype, transient_local), stamp_ns, data)
        self.counts[topic] += 1

    def write(self, topic: str, msgtype: str, msg, stamp_ns: int, *, transient_local: bool = False):
        """Serialise a message of ``msgtype`` and write it with log time ``stamp_ns``.

        ``msg`` is a rosbags message object (from the project type store); an rclpy
        message is accepted too (serialised with ``rclpy.serialization``).
        """
        try:
            if not hasattr(type(msg), "__msgtype__") and hasattr(type(msg), "_TYPE_SUPPORT"):
                from rclpy.serialization import serialize_message

                data = serialize_message(msg)
            else:
                data = self.typestore.serialize_cdr(msg, msgtype)
        except Exception as exc:  # rosbags raises assorted errors on a malformed object
            raise ConversionError(f"cannot serialise {msgtype} for {topic}: {exc!r}", field="msg",
                                  value=type(msg).__name__) from exc
        self.write_serialized(topic, msgtype, data, stamp_ns, transient_local=transient_local)

    def close(self) -> None:
        """Finish the bag and move it onto its final name."""
        self._sink.close()

    def abort(self) -> None:
        """Drop everything written; nothing is left at the final name."""
        self._sink.abort()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def __del__(self):  # an unclosed writer leaves nothing behind
        try:
            if not self._sink._closed:
                self._sink.abort()
        except Exception:
            pass


class OutputBagWriter(_BagWriterBase):
    """``OUT/output.mcap``: the ``/grape/*`` topics (contract section 2) for Foxglove / RViz.

    ``path``: a ``.mcap`` file (or a rosbag2 directory). An existing output is
    replaced atomically on close (``overwrite=True`` by default, since ``process``
    reruns into the same folder). ``compression``: 'zstd' (default) or None.
    ``.write(topic, msgtype, msg, stamp_ns)`` with a rosbags message object from
    :func:`~grape_yield_ros.messages.typestore.get_typestore` (build them with
    :mod:`grape_yield_ros.messages.conversions`, ``types=None``).
    """

    def __init__(self, path, *, overwrite: bool = True, compression: str | None = "zstd"):
        super().__init__(path, overwrite=overwrite, compression=compression)

    def write_tf_static(self, transforms: list, stamp_ns: int) -> None:
        """``/tf_static`` (transient local) from TransformStamped messages."""
        from ..messages.conversions import make_tf_message

        self.write(P.TF_STATIC_TOPIC, P.TF, make_tf_message(None, transforms), stamp_ns, transient_local=True)


class InputBagWriter(_BagWriterBase):
    """A sensor bag in one profile's layout (contract section 1), as the simulator and
    ``import-note10`` write it.

    ``profile``: ``"note10"`` or ``"azure_kinect"``. ``calibration``: intrinsics of
    both streams (full-resolution colour, depth) and the depth -> colour extrinsics
    (``X_c = R X_d + T``), written as CameraInfo beside every image (same stamp)
    and once as ``/tf_static`` before the first message. note10's /tf_static is the
    direct pair (parent colour optical frame, child depth optical frame); azure's is
    the driver's tree: ``camera_base`` parent of ``depth_camera_link``,
    ``rgb_camera_link`` and ``imu_link``.

    ``depth_encoding``: ``"16UC1"`` (mm) or ``"32FC1"`` (m), azure only (note10 is
    always 16UC1). ``color_encoding``: note10 always ``"jpeg"``; azure ``"bgra8"``
    (default, like the driver), ``"bgr8"``, ``"rgb8"`` on ``/rgb/image_raw`` or
    ``"jpeg"`` on ``/rgb/image_raw/compressed``. ``compression``: None or 'zstd'
    (MCAP chunk compression). Stamps are int nanoseconds; the log time is the stamp.
    """

    def __init__(self, path, profile: str, calibration, *, depth_encoding: str = "16UC1",
                 color_encoding: str | None = None, jpeg_quality: int = 90, overwrite: bool = False,
                 compression: str | None = None):
        self.profile = P.get_profile(profile)
        if depth_encoding not in P.DEPTH_ENCODINGS:
            raise ParameterError("depth_encoding", depth_encoding, " or ".join(P.DEPTH_ENCODINGS))
        if self.profile is P.NOTE10:
            if depth_encoding != "16UC1":
                raise ParameterError("depth_encoding", depth_encoding, "16UC1 (note10 depth is always 16UC1 mm)")
            color_encoding = color_encoding or "jpeg"
            if color_encoding != "jpeg":
                raise ParameterError("color_encoding", color_encoding, "jpeg (note10 colour is always JPEG)")
        else:
            color_encoding = color_encoding or "bgra8"
            if color_encoding not in ("jpeg",) + P.AZURE_COLOR_ENCODINGS:
                raise ParameterError("color_encoding", color_encoding, "jpeg, bgra8, bgr8 or rgb8")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ParameterError("jpeg_quality", jpeg_quality, "1..100")
        self.calibration = calibration
        self.depth_encoding = depth_encoding
        self.color_encoding = color_encoding
        self.jpeg_quality = int(jpeg_quality)
        super().__init__(path, overwrite=overwrite, compression=compression)
        self._tf_written = False

    # -- internals ---------------------------------------------------------------------
    def _start(self, stamp_ns: int) -> None:
        if self._tf_written:
            return
        self._tf_written = True
        from ..messages.conversions import make_tf_message

        self.write(P.TF_STATIC_TOPIC, P.TF, make_tf_message(None, self.tf_transforms(stamp_ns)), stamp_ns,
                   transient_local=True)

    def tf_transforms(self, stamp_ns: int = 0) -> list:
        """The /tf_static TransformStamped list this writer puts in the bag (rosbags objects)."""
        from ..messages.conversions import make_transform_stamped

        cal, prof = self.calibration, self.profile
        if prof is P.NOTE10:
            return [make_transform_stamped(None, prof.color_frame, prof.depth_frame, cal.R, cal.T, stamp_ns)]
        base_depth = _azure_base_depth()
        color_depth = np.eye(4)
        color_depth[:3, :3], color_depth[:3, 3] = cal.R, cal.T
        base_color = base_depth @ np.linalg.inv(color_depth)
        base_imu = np.eye(4)
        base_imu[:3, 3] = (-0.0510, 0.0033, 0.0202)  # roughly where the driver puts imu_link
        return [make_transform_stamped(None, prof.tf_parent, prof.depth_frame, base_depth[:3, :3], base_depth[:3, 3],
                                       stamp_ns),
                make_transform_stamped(None, prof.tf_parent, prof.color_frame, base_color[:3, :3], base_color[:3, 3],
                                       stamp_ns),
                make_transform_stamped(None, prof.tf_parent, prof.imu_frame, base_imu[:3, :3], base_imu[:3, 3],
                                       stamp_ns)]

    def _info(self, topic: str, model, frame: str, stamp_ns: int) -> None:
        from ..messages.conversions import model_to_camera_info

        self.write(topic, P.CAMERA_INFO, model_to_camera_info(None, model, stamp_ns=stamp_ns, frame_id=frame),
                   stamp_ns)

    def _check_shape(self, what: str, arr: np.ndarray, model) -> None:
        if tuple(arr.shape[:2]) != (model.height, model.width):
            raise ConversionError(f"{what} is {arr.shape[1]}x{arr.shape[0]} but the calibration says "
                                  f"{model.width}x{model.height}", field=what, value=tuple(arr.shape))

    # -- public writes -----------------------------------------------------------------
    def write_color(self, stamp_ns: int, image_bgr: np.ndarray | None = None, *, jpeg: bytes | None = None) -> None:
        """Full-resolution colour at ``stamp_ns``: BGR uint8 (H, W, 3) or ready JPEG bytes
        (written unchanged), plus the colour CameraInfo with the same stamp."""
        from ..core.image import decode_compressed, sniff_format
        from ..messages.conversions import bgr_to_image, bytes_to_compressed, compressed_size, numpy_to_compressed

        if (image_bgr is None) == (jpeg is None):
            raise ConversionError("write_color needs exactly one of image_bgr or jpeg", field="image_bgr",
                                  value=None)
        prof, cal = self.profile, self.calibration
        self._start(stamp_ns)
        self._info(prof.color_info, cal.color, prof.color_frame, stamp_ns)
        if self.color_encoding == "jpeg":
            if jpeg is not None:
                if sniff_format(bytes(jpeg[:4])) != "jpeg":
                    raise ConversionError(f"jpeg bytes do not start with a JPEG marker ({bytes(jpeg[:4]).hex()})",
                                          field="jpeg", value=bytes(jpeg[:4]).hex())
                size = compressed_size(jpeg)
                if size != (cal.color.width, cal.color.height):
                    raise ConversionError(f"jpeg is {size} (width, height) but the calibration's colour camera is "
                                          f"{cal.color.width}x{cal.color.height}", field="jpeg", value=size)
                msg = bytes_to_compressed(None, jpeg, "jpeg", stamp_ns=stamp_ns, frame_id=prof.color_frame)
            else:
                self._check_shape("image_bgr", image_bgr, cal.color)
                msg = numpy_to_compressed(None, image_bgr, "jpeg", quality=self.jpeg_quality, stamp_ns=stamp_ns,
                                          frame_id=prof.color_frame)
            self.write(prof.color_compressed, P.COMPRESSED, msg, stamp_ns)
        else:
            img = image_bgr if image_bgr is not None else decode_compressed(jpeg, where="jpeg")
            self._check_shape("image_bgr", img, cal.color)
            msg = bgr_to_image(None, img, self.color_encoding, stamp_ns=stamp_ns, frame_id=prof.color_frame)
            self.write(prof.color_raw, P.IMAGE, msg, stamp_ns)

    def write_depth(self, stamp_ns: int, depth_m: np.ndarray, *, confidence: np.ndarray | None = None,
                    ir: np.ndarray | None = None) -> None:
        """Depth at ``stamp_ns`` plus the depth CameraInfo (same stamp).

        ``depth_m``: float metres (non-finite/<= 0 invalid), or uint16 millimetres
        (0 invalid) written as they are. ``confidence`` (note10 only): float 0..1 or
        uint8 0..255 -> ``/note10/depth/confidence`` mono8. ``ir`` (azure only):
        uint16 -> ``/ir/image_raw`` mono16.
        """
        from ..core import units
        from ..messages.conversions import numpy_to_image

        prof, cal = self.profile, self.calibration
        d = np.asarray(depth_m)
        if d.ndim != 2:
            raise ConversionError(f"depth must be (H, W), got {d.shape}", field="depth_m", value=d.shape)
        self._check_shape("depth_m", d, cal.depth)
        if confidence is not None and not prof.confidence:
            raise ParameterError("confidence", "array", f"none: profile {prof.name} has no confidence topic "
                                                        f"(azure's confidence comes from ir)")
        if ir is not None and not prof.ir:
            raise ParameterError("ir", "array", f"none: profile {prof.name} has no IR topic")
        self._start(stamp_ns)
        self._info(prof.depth_info, cal.depth, prof.depth_frame, stamp_ns)
        if self.depth_encoding == "16UC1":
            mm = d if d.dtype == np.uint16 else units.depth_m_to_mm_u16(d)
            img = numpy_to_image(None, mm, "16UC1", stamp_ns=stamp_ns, frame_id=prof.depth_frame)
        else:
            m = units.depth_mm_u16_to_m(d) if d.dtype == np.uint16 else np.asarray(d, dtype=np.float32)
            img = numpy_to_image(None, m, "32FC1", stamp_ns=stamp_ns, frame_id=prof.depth_frame)
        self.write(prof.depth, P.IMAGE, img, stamp_ns)
        if confidence is not None:
            c = np.asarray(confidence)
            self._check_shape("confidence", c, cal.depth)
            c8 = c if c.dtype == np.uint8 else units.confidence_to_mono8(c)
            self.write(prof.confidence, P.IMAGE,
                       numpy_to_image(None, c8, "mono8", stamp_ns=stamp_ns, frame_id=prof.depth_frame), stamp_ns)
        if ir is not None:
            a = np.asarray(ir)
            self._check_shape("ir", a, cal.depth)
            if a.dtype != np.uint16:
                raise ConversionError(f"ir must be uint16 (mono16), got {a.dtype}", field="ir", value=str(a.dtype))
            self.write(prof.ir, P.IMAGE, numpy_to_image(None, a, "mono16", stamp_ns=stamp_ns,
                                                        frame_id=prof.depth_frame), stamp_ns)

    def write_registered(self, stamp_ns: int, depth_in_color_m: np.ndarray,
                         color_in_depth_bgr: np.ndarray | None = None) -> None:
        """The driver's own registration (azure): the depth seen from the colour camera on
        ``/depth_to_rgb/image_raw`` (the colour camera's size, the depth encoding, frame
        ``rgb_camera_link``) and, given one, the colour seen from the depth camera on
        ``/rgb_to_depth/image_raw`` (bgra8, the depth camera's size); each with its CameraInfo
        (``.../camera_info``: the camera whose geometry it has), at ``stamp_ns``."""
        from ..core import units
        from ..messages.conversions import bgr_to_image, numpy_to_image

        prof, cal = self.profile, self.calibration
        if not prof.depth_to_rgb:
            raise ParameterError("depth_in_color_m", "array", f"none: profile {prof.name} has no driver registration")
        d = np.asarray(depth_in_color_m)
        self._check_shape("depth_in_color_m", d, cal.color)
        self._start(stamp_ns)
        base = prof.depth_to_rgb.rsplit("/", 1)[0]
        self._info(base + "/camera_info", cal.color, prof.color_frame, stamp_ns)
        if self.depth_encoding == "16UC1":
            img = numpy_to_image(None, units.depth_m_to_mm_u16(d), "16UC1", stamp_ns=stamp_ns, frame_id=prof.color_frame)
        else:
            img = numpy_to_image(None, np.asarray(d, np.float32), "32FC1", stamp_ns=stamp_ns, frame_id=prof.color_frame)
        self.write(prof.depth_to_rgb, P.IMAGE, img, stamp_ns)
        if color_in_depth_bgr is not None:
            self._check_shape("color_in_depth_bgr", color_in_depth_bgr, cal.depth)
            self._info(prof.rgb_to_depth.rsplit("/", 1)[0] + "/camera_info", cal.depth, prof.depth_frame, stamp_ns)
            self.write(prof.rgb_to_depth, P.IMAGE, bgr_to_image(None, color_in_depth_bgr, "bgra8", stamp_ns=stamp_ns,
                                                                frame_id=prof.depth_frame), stamp_ns)

    def write_fix(self, stamp_ns: int, latitude: float, longitude: float, altitude: float) -> None:
        """GPS fix (note10 ``/note10/fix``), degrees and metres."""
        from ..messages.conversions import make_navsatfix

        if not self.profile.fix:
            raise ParameterError("fix", "write_fix", f"none: profile {self.profile.name} has no NavSatFix topic")
        self._start(stamp_ns)
        self.write(self.profile.fix, P.NAVSATFIX,
                   make_navsatfix(None, stamp_ns, self.profile.fix_frame, latitude, longitude, altitude), stamp_ns)

    def write_imu(self, stamp_ns: int, linear_acceleration, angular_velocity=(0.0, 0.0, 0.0)) -> None:
        """IMU sample (m/s^2, rad/s) on the profile's imu topic; no orientation."""
        from ..messages.conversions import make_imu

        self._start(stamp_ns)
        self.write(self.profile.imu, P.IMU,
                   make_imu(None, stamp_ns, self.profile.imu_frame, linear_acceleration, angular_velocity), stamp_ns)


def _azure_base_depth() -> np.ndarray:
    """camera_base -> depth_camera_link (4x4): optical axes in the body frame, 6 deg downward tilt."""
    # Body (x forward, y left, z up) from optical (x right, y down, z forward).
    body_from_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.deg2rad(6.0)
    tilt = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])  # pitch down
    M = np.eye(4)
    M[:3, :3] = tilt @ body_from_opt
    M[:3, 3] = (0.0, 0.0, 0.0018)
    return M
