"""A frame's pipeline results as the contract's ``/grape/*`` messages (contract section 2).

Shared by the offline path (``output.mcap``, rosbags classes) and the live nodes (rclpy
classes): pass the matching :class:`~.conversions.MessageTypes`. Every message carries
the *input's* header stamp and frame (never ``now()``).
"""

from __future__ import annotations

import numpy as np

from ..core.berries import SOURCE_CODE, Berries, YieldFigures
from . import conversions as cv

T_IMAGE = "sensor_msgs/msg/Image"
T_CLOUD = "sensor_msgs/msg/PointCloud2"
T_MARKERS = "visualization_msgs/msg/MarkerArray"
T_BERRIES = "grape_yield_msgs/msg/BerryArray"
T_YIELD = "grape_yield_msgs/msg/YieldEstimate"
T_DETECTIONS = "grape_yield_msgs/msg/BerryDetectionArray"

#: class_id of BerryDetection (CLASS_BERRY, CLASS_BUNCH)
DETECTION_CLASSES = ("berry", "bunch")

#: the graph's namespace: the nodes publish relative names (``points``), the offline outputs the full ones
NAMESPACE = "/grape"
TOPIC_FILTERED = "/grape/depth/filtered"
TOPIC_POINTS = "/grape/points"
TOPIC_PEAKS = "/grape/peaks"
TOPIC_DETECTIONS = "/grape/detections"
TOPIC_BERRIES = "/grape/berries"
TOPIC_MARKERS = "/grape/berries/markers"
TOPIC_YIELD = "/grape/yield"
#: internal topics of the graph: the ingest node's frames (and their metadata without the images), the
#: depth berries, the berries before sizing
TOPIC_FRAME = "/grape/frame"
TOPIC_FRAME_META = "/grape/frame/meta"
TOPIC_DEPTH_BERRIES = "/grape/berries/depth"
TOPIC_SNAPPED = "/grape/berries/snapped"


def relative(topic: str) -> str:
    """``/grape/points`` -> ``points``: the name a node in the ``/grape`` namespace publishes."""
    return topic[len(NAMESPACE) + 1:] if topic.startswith(NAMESPACE + "/") else topic


def filtered_depth_msg(types, depth_m: np.ndarray, stamp_ns: int, frame_id: str):
    """``/grape/depth/filtered``: 32FC1 metres, NaN = removed."""
    return cv.numpy_to_image(types, np.ascontiguousarray(depth_m, dtype=np.float32), "32FC1",
                             stamp_ns=stamp_ns, frame_id=frame_id)


def cloud_msg(types, points: np.ndarray, colors_bgr: np.ndarray, stamp_ns: int, frame_id: str):
    """``/grape/points``: x y z (float32, m, depth optical frame) + rgb packed as in PCL."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return cv.points_to_cloud(types, {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
                                      "rgb": np.asarray(colors_bgr, dtype=np.uint8).reshape(-1, 3)},
                              stamp_ns=stamp_ns, frame_id=frame_id)


def peaks_msg(types, peaks, stamp_ns: int, frame_id: str):
    """``/grape/peaks``: the kept depth peaks; ``u v`` are depth-image pixels, ``persistence`` mm,
    ``ae_error`` the autoencoder MSE (NaN without a model)."""
    k = peaks.take(peaks.kept)
    p = np.asarray(k.points_d, dtype=np.float32).reshape(-1, 3)
    return cv.points_to_cloud(types, {
        "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
        "u": k.u.astype(np.float32), "v": k.v.astype(np.float32),
        "persistence": k.persistence_mm.astype(np.float32), "ae_error": k.ae_error.astype(np.float32)},
        stamp_ns=stamp_ns, frame_id=frame_id)


def berries_msg(types, berries: Berries, stamp_ns: int, frame_id: str):
    """``/grape/berries``: grape_yield_msgs/BerryArray (SI units)."""
    t = types
    items = []
    for i in range(len(berries)):
        x, y, z = (float(c) for c in berries.centres_m[i])
        items.append(t.new("grape_yield_msgs/msg/Berry", id=i,
                           centre=t.new("geometry_msgs/msg/Point", x=x, y=y, z=z),
                           radius=float(berries.radius_m[i]), radius_rgb=float(berries.radius_rgb_m[i]),
                           u=float(berries.uv_color[i, 0]), v=float(berries.uv_color[i, 1]),
                           score=float(berries.score[i]), source=SOURCE_CODE[str(berries.source[i])],
                           size_source=str(berries.size_source[i])))
    return t.new(T_BERRIES, header=cv.make_header(t, stamp_ns, frame_id), berries=items)


def berries_from_msg(msg) -> Berries:
    """grape_yield_msgs/BerryArray -> :class:`~grape_yield_ros.core.berries.Berries` (exact: every
    field is float64 in the message)."""
    bs = list(msg.berries)
    names = {v: k for k, v in SOURCE_CODE.items()}
    return Berries(np.array([[b.centre.x, b.centre.y, b.centre.z] for b in bs], dtype=np.float64).reshape(-1, 3),
                   np.array([b.radius for b in bs], dtype=np.float64),
                   np.array([[b.u, b.v] for b in bs], dtype=np.float64).reshape(-1, 2),
                   np.array([b.score for b in bs], dtype=np.float64),
                   np.array([names[int(b.source)] for b in bs], dtype="<U5"),
                   np.array([b.radius_rgb for b in bs], dtype=np.float64),
                   np.array([str(b.size_source) or "prior" for b in bs], dtype="<U6"))


def detections_msg(types, det, width: int, height: int, stamp_ns: int, frame_id: str):
    """``/grape/detections``: grape_yield_msgs/BerryDetectionArray, boxes in full-resolution colour
    pixels (centre and size), class BERRY or BUNCH; the colour image's stamp and frame. ``det``
    None (no colour image was seen): an empty array with ``image_width`` 0."""
    t = types
    if det is None:
        return t.new(T_DETECTIONS, header=cv.make_header(t, stamp_ns, frame_id), image_width=0, image_height=0,
                     detections=[])
    code = {name: i for i, name in enumerate(DETECTION_CLASSES)}
    items = []
    for (x0, y0, x1, y1), c, s in zip(det.xyxy, det.cls, det.score):
        name = det.names[int(c)]
        if name not in code:
            continue
        items.append(t.new("grape_yield_msgs/msg/BerryDetection", u=float((x0 + x1) / 2), v=float((y0 + y1) / 2),
                           width=float(x1 - x0), height=float(y1 - y0), score=float(s), class_id=code[name]))
    return t.new(T_DETECTIONS, header=cv.make_header(t, stamp_ns, frame_id), image_width=int(width),
                 image_height=int(height), detections=items)


def detections_from_msg(msg):
    """grape_yield_msgs/BerryDetectionArray -> :class:`~grape_yield_ros.core.yolo.Detections` (boxes
    in full-resolution colour pixels, classes ``berry`` and ``bunch``); None for an array whose
    ``image_width`` is 0: the detector saw no colour image (none in the frame, or one that did not
    decode), which is not the same as an image with no berries in it."""
    from ..core.yolo import Detections

    if int(msg.image_width) == 0:
        return None
    ds = list(msg.detections)
    c = np.array([[d.u, d.v] for d in ds], dtype=np.float64).reshape(-1, 2)
    wh = np.array([[d.width, d.height] for d in ds], dtype=np.float64).reshape(-1, 2)
    return Detections(np.hstack([c - 0.5 * wh, c + 0.5 * wh]), np.array([d.score for d in ds], dtype=np.float64),
                      np.array([int(d.class_id) for d in ds], dtype=np.int64), DETECTION_CLASSES)


def yield_msg(types, frame_index: int, figures: YieldFigures, stamp_ns: int, frame_id: str):
    """``/grape/yield``: grape_yield_msgs/YieldEstimate (SI: m, m^3, kg)."""
    return types.new(
        T_YIELD, header=cv.make_header(types, stamp_ns, frame_id), frame=int(frame_index),
        berry_count=int(figures.berry_count), mean_radius=float(figures.mean_radius_mm) / 1000.0,
        volume=float(figures.volume_ml) * 1e-6, mass=float(figures.mass_g) / 1000.0,
        radius_histogram_edges=np.asarray(figures.histogram_edges_mm, dtype=np.float32) / 1000.0,
        radius_histogram_counts=np.asarray(figures.histogram_counts, dtype=np.uint32))


def result_messages(types, result) -> list[tuple[str, str, object]]:
    """All output messages of one :class:`~grape_yield_ros.core.pipeline.FrameResult`:
    a list of ``(topic, msgtype, msg)``."""
    f = result.frame
    stamp, fid = f.stamp_ns, f.depth_frame_id
    out = [(TOPIC_FILTERED, T_IMAGE, filtered_depth_msg(types, result.peaks.filtered_depth, stamp, fid))]
    if result.cloud is not None:
        out.append((TOPIC_POINTS, T_CLOUD, cloud_msg(types, result.cloud[0], result.cloud[1], stamp, fid)))
    out.append((TOPIC_PEAKS, T_CLOUD, peaks_msg(types, result.peaks, stamp, fid)))
    if getattr(result, "detections", None) is not None:
        cam = f.calibration.color
        out.append((TOPIC_DETECTIONS, T_DETECTIONS, detections_msg(
            types, result.detections, cam.width, cam.height,
            f.color_stamp_ns if f.color_stamp_ns is not None else stamp, f.color_frame_id or fid)))
    out.append((TOPIC_BERRIES, T_BERRIES, berries_msg(types, result.berries, stamp, fid)))
    out.append((TOPIC_MARKERS, T_MARKERS, cv.berries_to_markers(types, result.berries.centres_m,
                                                                result.berries.radius_m, stamp_ns=stamp,
                                                                frame_id=fid)))
    out.append((TOPIC_YIELD, T_YIELD, yield_msg(types, f.index, result.figures, stamp, fid)))
    return out
