"""Frames from sensor messages, one message at a time, for either sensor profile.

:class:`FrameAssembler` is the one place where colour, depth, confidence/IR,
CameraInfo, ``/tf_static``, GPS and IMU messages become a
:class:`~grape_yield_ros.core.types.Frame`. The bag reader feeds it messages read
from a bag; the live nodes feed it the messages their subscriptions receive. Both
therefore pair, decode and calibrate identically. Messages are read by field name
only, so rosbags and rclpy message objects both work.

* Colour and depth pair by nearest header stamp within ``IngestParams.pair_tolerance_ms``
  (:class:`~grape_yield_ros.core.pairing.StampPairer`); unpaired ones are counted.
* The confidence (note10 mono8) or IR (azure mono16) image belongs to the depth image
  with the same stamp (1 ms slack).
* A zero header stamp (a driver that never set it) falls back to the given receive/log time.
* Calibration: the given one, else the first CameraInfo of each camera plus the chain
  of ``/tf_static`` transforms joining their frames. Frames decided before the
  calibration is complete wait (a few); then a CalibrationError says what is missing.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
from typing import Any

import numpy as np

from ..core.pairing import StampPairer
from ..core.params import IngestParams
from ..errors import CalibrationError, ConversionError
from . import profiles as P

log = logging.getLogger(__name__)

_AUX_TOL_NS = 1_000_000  # confidence/IR belong to the depth image of the same stamp (1 ms slack)
_MAX_WAITING_FOR_CALIBRATION = 8  # decided pairs held while camera_info / tf is missing
_SIDE_STREAM_TOL_NS = 1_000_000_000  # GPS / IMU attached to a frame when within 1 s


def stamp_ns(msg, fallback_ns: int | None = None) -> int:
    """The header stamp in ns; a zero stamp falls back to ``fallback_ns`` (log/receive time)."""
    from .conversions import stamp_to_ns

    s = stamp_to_ns(msg.header.stamp)
    return int(fallback_ns) if s == 0 and fallback_ns is not None else s


def extrinsics_from_tf(transforms, depth_frame: str, color_frame: str, where: str = "bag") -> np.ndarray:
    """4x4 ``color_T_depth`` (``X_c = R X_d + T``) from TransformStamped messages.

    Follows child -> parent links to each frame's root and composes
    ``inv(root_T_color) @ root_T_depth``; works for a direct pair, a common parent
    or any longer chain. CalibrationError if the frames are not joined.
    """
    from .conversions import transform_to_matrix

    if depth_frame == color_frame:
        return np.eye(4)
    parent: dict[str, tuple[str, np.ndarray]] = {}
    for tf in transforms:
        parent[str(tf.child_frame_id).lstrip("/")] = (str(tf.header.frame_id).lstrip("/"), transform_to_matrix(tf))

    def to_root(frame):
        M, chain, f = np.eye(4), [frame], frame
        while f in parent:
            p, T = parent[f]
            M = T @ M
            f = p
            if f in chain:
                raise CalibrationError(f"{where}: /tf_static has a loop through {chain}")
            chain.append(f)
        return f, M, chain

    rd, Md, chain_d = to_root(depth_frame.lstrip("/"))
    rc, Mc, chain_c = to_root(color_frame.lstrip("/"))
    if rd != rc:
        known = sorted(set(parent) | {p for p, _ in parent.values()})
        raise CalibrationError(f"{where}: no /tf_static chain joins depth frame {depth_frame!r} and colour frame "
                               f"{color_frame!r} (their roots: {rd!r} via {chain_d}, {rc!r} via {chain_c}; "
                               f"frames in /tf_static: {known})")
    return np.linalg.inv(Mc) @ Md


class CalibrationCollector:
    """Collects the first colour/depth CameraInfo and every /tf_static transform."""

    def __init__(self, prof: P.Profile, where: str):
        self.prof, self.where = prof, where
        self.color = None
        self.depth = None
        self.color_frame = ""
        self.depth_frame = ""
        self.transforms: list = []
        self._built = None

    def feed(self, topic: str, msg) -> None:
        if topic == P.TF_STATIC_TOPIC:
            self.transforms.extend(msg.transforms)
            self._built = None
        elif topic == self.prof.color_info and self.color is None:
            self.color = msg
            self.color_frame = str(msg.header.frame_id) or self.prof.color_frame
        elif topic == self.prof.depth_info and self.depth is None:
            self.depth = msg
            self.depth_frame = str(msg.header.frame_id) or self.prof.depth_frame

    def complete(self) -> bool:
        if self.color is None or self.depth is None:
            return False
        try:
            self.build()
        except CalibrationError:
            return False
        return True

    def missing(self) -> str:
        miss = [t for t, m in ((self.prof.color_info, self.color), (self.prof.depth_info, self.depth)) if m is None]
        if not miss:
            try:
                self.build()
            except CalibrationError as exc:
                return str(exc)
        return "no " + " and no ".join(miss) + " message" if miss else "complete"

    def missing_error(self) -> CalibrationError:
        return CalibrationError(f"{self.where}: cannot calibrate from the input: {self.missing()}; give a "
                                f"calibration YAML (--calibration) instead")

    def build(self):
        if self._built is not None:
            return self._built
        from ..core.types import Calibration
        from .conversions import camera_info_to_model

        if self.color is None or self.depth is None:
            raise self.missing_error()
        M = extrinsics_from_tf(self.transforms, self.depth_frame, self.color_frame, where=self.where)
        self._built = Calibration(camera_info_to_model(self.color, f"{self.where} {self.prof.color_info}"),
                                  camera_info_to_model(self.depth, f"{self.where} {self.prof.depth_info}"),
                                  M[:3, :3], M[:3, 3])
        return self._built


def decode_depth(msg) -> np.ndarray:
    """Depth Image (16UC1 mm or 32FC1 m) -> float32 metres, NaN invalid."""
    from ..core import units
    from .conversions import image_to_numpy

    enc = msg.encoding
    if enc in ("16UC1", "mono16"):
        return units.depth_mm_u16_to_m(image_to_numpy(msg))
    if enc == "32FC1":
        return units.depth_f32_m(image_to_numpy(msg))
    raise ConversionError(f"depth Image encoding {enc!r} not 16UC1 (mm) or 32FC1 (m)", field="encoding", value=enc)


def decode_confidence(msg) -> np.ndarray:
    """mono8 confidence Image -> float32 0..1."""
    from ..core import units
    from .conversions import image_to_numpy

    a = image_to_numpy(msg)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ConversionError(f"confidence Image encoding {msg.encoding!r} is not mono8", field="encoding",
                              value=msg.encoding)
    return units.confidence_from_mono8(a)


def decode_ir(msg) -> np.ndarray:
    """mono16 active-IR Image -> uint16 (H, W) (a copy)."""
    from .conversions import image_to_numpy

    a = image_to_numpy(msg)
    if a.dtype != np.uint16 or a.ndim != 2:
        raise ConversionError(f"IR Image encoding {msg.encoding!r} is not mono16", field="encoding",
                              value=msg.encoding)
    return np.array(a, copy=True)


#: how each aux image kind is decoded
_AUX_DECODERS = {"confidence": decode_confidence, "ir": decode_ir, "depth_to_rgb": decode_depth}


class FrameAssembler:
    """Turns one profile's messages into Frames: ``push(topic, msg, recv_ns)`` -> new Frames.

    ``calibration``: a Calibration that wins over CameraInfo + /tf_static. ``color_topic``:
    which colour topic to use when the input may have both (default: the compressed one
    for note10, whichever arrives first for azure). ``where``: names the input in errors.
    ``stats`` counts messages per kind, ``frames``, ``unpaired_color``,
    ``unpaired_depth``, ``missing_confidence``, ``missing_ir``, ``dropped_bad``.
    ``strict_aux`` (set by the bag reader at damage): drop frames whose confidence/IR
    image was lost, counted in ``incomplete_at_damage``. ``driver_registered``: also take the
    driver's ``depth_to_rgb`` depth (the profile's), matched to the depth stamp like the IR, into
    ``Frame.extras["depth_to_rgb"]`` (float32 metres in the colour geometry); a frame does not
    wait for it unless ``expect_aux["depth_to_rgb"]`` says the input carries it.
    """

    def __init__(self, profile: P.Profile | str, params: IngestParams = IngestParams(), calibration=None,
                 where: str = "input", color_topic: str | None = None, source: str = "",
                 driver_registered: bool = False):
        self.prof = P.get_profile(profile) if isinstance(profile, str) else profile
        self.params = params
        self.where = where
        self.source = source
        self.calibration = calibration
        self.collector = None if calibration is not None else CalibrationCollector(self.prof, where)
        self.color_topic = color_topic
        self.pairer = StampPairer(int(round(params.pair_tolerance_ms * 1e6)))
        self.stats: collections.Counter = collections.Counter()
        self.aux: dict[str, list] = {"confidence": [], "ir": [], "depth_to_rgb": []}
        self.fixes: collections.deque = collections.deque(maxlen=256)
        self.imus: collections.deque = collections.deque(maxlen=4096)
        self.waiting: list = []
        self.strict_aux = False
        #: per aux kind: False when the input is known not to carry that stream (bags)
        self.expect_aux: dict[str, bool] = {"depth_to_rgb": False}
        self.aux_watermark: dict[str, int] = {}
        self.depth_watermark: int | None = None
        #: per side stream ("fix", "imu"): True makes frames wait for it (bags that carry it);
        #: live nodes leave it off so that GPS never delays a frame
        self.expect_side: dict[str, bool] = {}
        self.side_watermark: dict[str, int] = {}
        kinds = {self.prof.depth: "depth", self.prof.color_info: "info", self.prof.depth_info: "info",
                 P.TF_STATIC_TOPIC: "tf", self.prof.color_compressed: "color"}
        if self.prof.color_raw:
            kinds[self.prof.color_raw] = "color"
        #: the topic of each aux kind ("": none)
        self.aux_topics = {"confidence": self.prof.confidence, "ir": self.prof.ir,
                           "depth_to_rgb": self.prof.depth_to_rgb if driver_registered else ""}
        for k, t in (*self.aux_topics.items(), ("fix", self.prof.fix), ("imu", self.prof.imu)):
            if t:
                kinds[t] = k
        self.kinds = kinds

    @property
    def topics(self) -> list[str]:
        """Every topic this assembler consumes."""
        return list(self.kinds)

    def _calibration_ready(self) -> bool:
        if self.calibration is not None:
            return True
        if self.collector.complete():
            self.calibration = self.collector.build()
            return True
        return False

    def _emit(self, pairs, final: bool = False) -> list:
        self.waiting.extend(pairs)
        if not self.waiting:
            return []
        if not self._calibration_ready():
            if len(self.waiting) > _MAX_WAITING_FOR_CALIBRATION:
                raise self.collector.missing_error()
            return []
        out = []
        while self.waiting and (final or self._aux_ready(self.waiting[0][0])):
            f = self._make_frame(self.waiting.pop(0))
            if f is not None:
                out.append(f)
        return out

    def _aux_ready(self, ds: int) -> bool:
        """Has the confidence/IR image of the depth image stamped ``ds`` arrived, or can it no longer?

        It can no longer come once that stream has moved past ``ds`` or, for a stream never
        seen at all, once a later depth image has arrived.
        """
        for kind, topic in self.aux_topics.items():
            if not topic or not self.expect_aux.get(kind, True):
                continue
            if any(abs(s - ds) <= _AUX_TOL_NS for s, _, _ in self.aux[kind]):
                continue
            wm = self.aux_watermark.get(kind)
            if wm is not None and wm > ds + _AUX_TOL_NS:
                continue
            if wm is None and self.depth_watermark is not None and self.depth_watermark > ds:
                continue
            return False
        for kind in ("fix", "imu"):  # side streams: wait for the first message at or after ds
            if self.expect_side.get(kind):
                wm = self.side_watermark.get(kind)
                if wm is None or wm < ds:
                    return False
        return True

    def push(self, topic: str, msg, recv_ns: int | None = None) -> list:
        """Consume one message; return the Frames it completed (often none)."""
        kind = self.kinds.get(topic)
        if kind is None:
            return []
        self.stats[f"{kind}_messages"] += 1
        if kind in ("tf", "info"):
            if self.collector is not None:
                self.collector.feed(topic, msg)
            return self._emit([]) if self.waiting else []
        try:
            stamp = stamp_ns(msg, recv_ns)
            if kind == "depth":
                item = {"depth": decode_depth(msg), "frame_id": str(msg.header.frame_id), "encoding": msg.encoding}
                self.depth_watermark = max(stamp, self.depth_watermark or stamp)
                return self._emit(self.pairer.push("a", stamp, item))
            if kind == "color":
                if self.color_topic is None:
                    self.color_topic = topic
                elif topic != self.color_topic:
                    self.stats["ignored_second_color_topic"] += 1
                    return []
                return self._emit(self.pairer.push("b", stamp, msg))
            if kind in self.aux:
                self.aux_watermark[kind] = max(stamp, self.aux_watermark.get(kind, stamp))
                arr = _AUX_DECODERS[kind](msg)
                bisect.insort(self.aux[kind], (stamp, id(arr), arr))
                if len(self.aux[kind]) > 64:  # never grows beyond a small window
                    del self.aux[kind][0]
                return self._emit([]) if self.waiting else []
            elif kind in ("fix", "imu"):
                self.side_watermark[kind] = max(stamp, self.side_watermark.get(kind, stamp))
            if kind == "fix":
                lat, lon = float(msg.latitude), float(msg.longitude)
                if msg.status.status < 0 or not (math.isfinite(lat) and math.isfinite(lon)
                                                 and abs(lat) <= 90 and abs(lon) <= 180):
                    self.stats["fix_without_position"] += 1    # NavSatFix STATUS_NO_FIX or no number: no position
                    self.fixes.append((stamp, None))               # (nearest to a frame: the frame has none)
                else:
                    self.fixes.append((stamp, {"stamp_ns": stamp, "latitude": lat, "longitude": lon,
                                               "altitude": float(msg.altitude)}))
            elif kind == "imu":
                a, g = msg.linear_acceleration, msg.angular_velocity
                self.imus.append((stamp, {"stamp_ns": stamp, "linear_acceleration": (a.x, a.y, a.z),
                                          "angular_velocity": (g.x, g.y, g.z)}))
            if kind in ("fix", "imu") and self.waiting:
                return self._emit([])
        except ConversionError as exc:
            self.stats["dropped_bad"] += 1
            log.warning("%s: dropped a bad %s message: %s", self.where, topic, exc)
        return []

    def finish(self) -> list:
        """End of input: decide and return the remaining frames; count what stayed unpaired."""
        out = self._emit(self.pairer.flush(), final=True)
        if self.waiting and not self._calibration_ready():
            raise self.collector.missing_error()
        self.stats["unpaired_depth"] = self.pairer.stats.unpaired_a
        self.stats["unpaired_color"] = self.pairer.stats.unpaired_b
        return out

    def commit_ahead(self) -> list:
        """Live input: the frames whose pairs each stream's frame period already decides
        (:meth:`StampPairer.commit_ahead`)."""
        return self._emit(self.pairer.commit_ahead())

    def settle(self) -> list:
        """Live input after a quiet spell: commit the pairs buffered now (see StampPairer.settle)."""
        return self._emit(self.pairer.settle())

    @property
    def pending(self) -> bool:
        return bool(self.waiting or self.pairer.items["a"] or self.pairer.items["b"])

    def _aux_take(self, kind: str, stamp: int, topic: str):
        """Pop the confidence/IR image nearest ``stamp`` within 1 ms (older ones are dropped)."""
        if not topic or not self.expect_aux.get(kind, True):
            return None
        buf = self.aux[kind]
        best, best_i = None, -1
        for i, (s, _, arr) in enumerate(buf):
            if abs(s - stamp) <= _AUX_TOL_NS and (best is None or abs(s - stamp) < abs(best[0] - stamp)):
                best, best_i = (s, arr), i
        if best is None:
            self.stats[f"missing_{kind}"] += 1
            del buf[: bisect.bisect_left(buf, (stamp - _AUX_TOL_NS, -1, None))]
            return None
        del buf[: best_i + 1]
        return best[1]

    def _make_frame(self, pair):
        """The Frame of a decided pair; None (counted) when ``strict_aux`` and its aux image was lost."""
        from ..core.types import Frame
        from .conversions import compressed_bytes, compressed_format, image_to_bgr

        ds, d, cs, cmsg = pair
        st, cal = self.stats, self.calibration
        if d["depth"].shape != (cal.depth.height, cal.depth.width):
            raise CalibrationError(f"{self.where}: depth image is {d['depth'].shape[1]}x{d['depth'].shape[0]} but "
                                   f"the calibration's depth camera is {cal.depth.width}x{cal.depth.height}")
        conf = self._aux_take("confidence", ds, self.prof.confidence)
        ir = self._aux_take("ir", ds, self.prof.ir)
        registered = self._aux_take("depth_to_rgb", ds, self.aux_topics["depth_to_rgb"])
        if self.strict_aux and ((conf is None and st["confidence_messages"]) or (ir is None and st["ir_messages"])):
            st["incomplete_at_damage"] += 1
            return None
        kw: dict[str, Any] = {}
        extras: dict[str, Any] = {"depth_encoding": d["encoding"]}
        if registered is not None:
            extras["depth_to_rgb"] = registered
        if hasattr(cmsg, "format"):
            kw["color_compressed"] = compressed_bytes(cmsg)
            kw["color_format"] = compressed_format(cmsg)
            extras["color_encoding"] = kw["color_format"]
        else:
            kw["color"] = image_to_bgr(cmsg)
            extras["color_encoding"] = str(cmsg.encoding)
            if kw["color"].shape[:2] != (cal.color.height, cal.color.width):
                raise CalibrationError(f"{self.where}: colour image is {kw['color'].shape[1]}x"
                                       f"{kw['color'].shape[0]} but the calibration's colour camera is "
                                       f"{cal.color.width}x{cal.color.height}")
        for name, buf in (("fix", self.fixes), ("imu", self.imus)):
            best = min(buf, key=lambda e: abs(e[0] - ds), default=None)
            if best is not None and best[1] is not None and abs(best[0] - ds) <= _SIDE_STREAM_TOL_NS:
                extras[name] = best[1]
        index = st["frames"]
        st["frames"] += 1
        return Frame(index=index, stamp_ns=ds, depth_m=d["depth"], calibration=cal, confidence=conf, ir=ir,
                     color_stamp_ns=cs, profile=self.prof.name, depth_frame_id=d["frame_id"] or self.prof.depth_frame,
                     color_frame_id=str(cmsg.header.frame_id) or self.prof.color_frame, source=self.source,
                     extras=extras, **kw)
