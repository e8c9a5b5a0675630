"""A :class:`~grape_yield_ros.core.types.Frame` as one message, ``grape_yield_msgs/msg/Frame``, and back.

The ingest node pairs the camera streams once (stamps, calibration, confidence, IR) and publishes
each pair as a Frame message; every stage node consumes that, so the pairing and the frame index
are the same for all of them, and a stage node that restarts keeps the input's numbering.

The round trip is exact: depth, confidence and IR travel as their float32/uint16 arrays, the
colour as the camera's own JPEG/PNG bytes (or raw bgr8), K, D, R and T as float64.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConversionError
from .conversions import (MessageTypes, _types, bytes_to_compressed, camera_info_to_model, compressed_bytes,
                          compressed_format, image_to_bgr, image_to_numpy, make_header, make_imu, make_navsatfix, model_to_camera_info,
                          numpy_to_image, stamp_to_ns)

T_FRAME = "grape_yield_msgs/msg/Frame"

_IMAGE_ENCODING = {np.dtype(np.float32): "32FC1", np.dtype(np.uint16): "mono16", np.dtype(np.uint8): "mono8"}


def _image(t, arr, stamp_ns: int, frame_id: str):
    if arr is None:
        return t.new("sensor_msgs/msg/Image", header=make_header(t, stamp_ns, frame_id))
    a = np.ascontiguousarray(arr)
    enc = _IMAGE_ENCODING.get(a.dtype)
    if enc is None:
        a, enc = a.astype(np.float32), "32FC1"
    return numpy_to_image(t, a, enc, stamp_ns=stamp_ns, frame_id=frame_id)


def frame_to_msg(types: MessageTypes | None, frame, images: bool = True):
    """Frame -> ``grape_yield_msgs/msg/Frame`` (header: the depth image's stamp and frame id).

    ``images=False``: the frame's metadata only (``frame/meta``: index, stamps, frame ids,
    calibration, fix, IMU), its images left empty (depth width 0; the colour's header and format
    kept, its data empty), for stages that read no pixels of the frame."""
    t = _types(types)
    cal = frame.calibration
    ds, fid = int(frame.stamp_ns), frame.depth_frame_id
    cs = int(frame.color_stamp_ns if frame.color_stamp_ns is not None else ds)
    kw = {}
    if frame.color_compressed is not None:
        kw["color_compressed"] = bytes_to_compressed(t, frame.color_compressed if images else b"",
                                                     frame.color_format or "jpeg", stamp_ns=cs,
                                                     frame_id=frame.color_frame_id)
        kw["color"] = t.new("sensor_msgs/msg/Image", header=make_header(t, cs, frame.color_frame_id))
    else:
        kw["color_compressed"] = t.new("sensor_msgs/msg/CompressedImage", header=make_header(t, cs, frame.color_frame_id),
                                       format="", data=np.zeros(0, np.uint8))
        kw["color"] = (numpy_to_image(t, np.ascontiguousarray(frame.color), "bgr8", stamp_ns=cs,
                                      frame_id=frame.color_frame_id) if frame.color is not None and images
                       else t.new("sensor_msgs/msg/Image", header=make_header(t, cs, frame.color_frame_id)))
    fix = frame.extras.get("fix")   # the assembler's {"stamp_ns", "latitude", "longitude", "altitude"}
    if fix is not None:
        fix = make_navsatfix(t, int(fix["stamp_ns"]), "", fix["latitude"], fix["longitude"], fix["altitude"])
    imu = frame.extras.get("imu")   # {"stamp_ns", "linear_acceleration", "angular_velocity"}
    if imu is not None:
        imu = make_imu(t, int(imu["stamp_ns"]), "", imu["linear_acceleration"], imu["angular_velocity"])
    return t.new(
        T_FRAME, header=make_header(t, ds, fid), index=int(frame.index), profile=str(frame.profile),
        depth=_image(t, np.asarray(frame.depth_m, dtype=np.float32) if images else np.zeros((0, 0), np.float32),
                     ds, fid),
        confidence=_image(t, None if frame.confidence is None or not images
                          else np.asarray(frame.confidence, np.float32), ds, fid),
        ir=_image(t, frame.ir if images else None, ds, fid),
        color_info=model_to_camera_info(t, cal.color, stamp_ns=cs, frame_id=frame.color_frame_id),
        depth_info=model_to_camera_info(t, cal.depth, stamp_ns=ds, frame_id=fid),
        r=np.asarray(cal.R, dtype=np.float64).reshape(9), t=np.asarray(cal.T, dtype=np.float64).reshape(3),
        rms_px=float("nan") if cal.rms_px is None else float(cal.rms_px), source=str(frame.source),
        depth_encoding=str(frame.extras.get("depth_encoding", "")),
        color_encoding=str(frame.extras.get("color_encoding", "")),
        fix=[] if fix is None else [fix], imu=[] if imu is None else [imu], **kw)


class FrameDecoder:
    """``grape_yield_msgs/msg/Frame`` -> Frame. Keeps the last Calibration and hands it back while
    the message's calibration stays the same, so that stages caching per calibration (the
    registration's tables) build them once per input, not once per frame."""

    def __init__(self):
        self._calibration = None
        self._key = None

    def calibration(self, msg):
        from ..core.types import Calibration

        rms = float(msg.rms_px)
        key = (tuple(np.asarray(msg.color_info.k, np.float64)), tuple(np.asarray(msg.color_info.d, np.float64)),
               str(msg.color_info.distortion_model), int(msg.color_info.width), int(msg.color_info.height),
               tuple(np.asarray(msg.depth_info.k, np.float64)), tuple(np.asarray(msg.depth_info.d, np.float64)),
               str(msg.depth_info.distortion_model), int(msg.depth_info.width), int(msg.depth_info.height),
               tuple(np.asarray(msg.r, np.float64)), tuple(np.asarray(msg.t, np.float64)),
               rms if np.isfinite(rms) else None)   # NaN != NaN
        if key != self._key:
            self._calibration = Calibration(camera_info_to_model(msg.color_info, "Frame.color_info"),
                                            camera_info_to_model(msg.depth_info, "Frame.depth_info"),
                                            np.asarray(msg.r, np.float64).reshape(3, 3),
                                            np.asarray(msg.t, np.float64).reshape(3),
                                            None if not np.isfinite(rms) else rms)
            self._key = key
        return self._calibration

    def __call__(self, msg):
        from ..core.types import Frame

        depth = image_to_numpy(msg.depth, copy=True)   # 0x0 in a frame/meta message
        if depth.dtype != np.float32 or depth.ndim != 2:
            raise ConversionError(f"Frame.depth must be 32FC1, got {msg.depth.encoding!r}", field="depth.encoding",
                                  value=str(msg.depth.encoding))
        conf = image_to_numpy(msg.confidence, copy=True) if int(msg.confidence.width) else None
        ir = image_to_numpy(msg.ir, copy=True) if int(msg.ir.width) else None
        kw = {}
        if str(msg.color_compressed.format):
            if len(msg.color_compressed.data):   # (empty in a frame/meta message)
                kw = {"color_compressed": compressed_bytes(msg.color_compressed),
                      "color_format": compressed_format(msg.color_compressed)}
            chead = msg.color_compressed.header
        elif int(msg.color.width):
            kw = {"color": image_to_bgr(msg.color)}
            chead = msg.color.header
        else:
            chead = msg.color.header
        extras = {"depth_encoding": str(msg.depth_encoding), "color_encoding": str(msg.color_encoding)}
        if len(msg.fix):
            fx = msg.fix[0]
            extras["fix"] = {"stamp_ns": stamp_to_ns(fx.header.stamp), "latitude": float(fx.latitude),
                             "longitude": float(fx.longitude), "altitude": float(fx.altitude)}
        if len(msg.imu):
            a, g = msg.imu[0].linear_acceleration, msg.imu[0].angular_velocity
            extras["imu"] = {"stamp_ns": stamp_to_ns(msg.imu[0].header.stamp), "linear_acceleration": (a.x, a.y, a.z),
                             "angular_velocity": (g.x, g.y, g.z)}
        return Frame(index=int(msg.index), stamp_ns=stamp_to_ns(msg.header.stamp), depth_m=depth,
                     calibration=self.calibration(msg), confidence=conf, ir=ir, color_stamp_ns=stamp_to_ns(chead.stamp),
                     profile=str(msg.profile), depth_frame_id=str(msg.header.frame_id),
                     color_frame_id=str(chead.frame_id), source=str(msg.source), extras=extras, **kw)
