"""Sensor profiles: topic names, message types and frame ids, in one place (contract section 1)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import BagError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
IMU = "sensor_msgs/msg/Imu"
TF = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"


@dataclass(frozen=True)
class Profile:
    """Topic names and frames of one sensor profile.

    ``color_compressed``/``color_raw``: either may carry colour (a bag has one of them).
    ``confidence``: mono8 confidence image topic (note10) or "" ; ``ir``: mono16 IR (azure) or "".
    ``tf_parent``: the frame /tf_static hangs the cameras from as written by
    :class:`~grape_yield_ros.bag.writer.InputBagWriter` (the colour frame for note10,
    ``camera_base`` for azure); readers follow any chain. ``depth_to_rgb`` / ``rgb_to_depth``
    (azure): the driver's own registration, published when it is asked to: the depth in the
    colour camera's geometry (``process`` checks the calibration against it) and the colour in
    the depth camera's (read past).
    """

    name: str
    color_compressed: str
    color_raw: str
    color_info: str
    depth: str
    depth_info: str
    confidence: str
    ir: str
    fix: str
    imu: str
    color_frame: str
    depth_frame: str
    imu_frame: str
    fix_frame: str
    tf_parent: str
    depth_to_rgb: str = ""
    rgb_to_depth: str = ""

    def topics(self) -> dict[str, str]:
        """{topic: msgtype} of every topic this profile may have."""
        d = {self.color_compressed: COMPRESSED, self.color_info: CAMERA_INFO, self.depth: IMAGE,
             self.depth_info: CAMERA_INFO, self.imu: IMU, TF_STATIC_TOPIC: TF}
        if self.color_raw:
            d[self.color_raw] = IMAGE
        for t in (self.confidence, self.ir, self.depth_to_rgb, self.rgb_to_depth):
            if t:
                d[t] = IMAGE
        if self.fix:
            d[self.fix] = NAVSATFIX
        return d


NOTE10 = Profile(
    name="note10",
    color_compressed="/note10/color/image_raw/compressed",
    color_raw="",
    color_info="/note10/color/camera_info",
    depth="/note10/depth/image_raw",
    depth_info="/note10/depth/camera_info",
    confidence="/note10/depth/confidence",
    ir="",
    fix="/note10/fix",
    imu="/note10/imu",
    color_frame="note10_color_optical_frame",
    depth_frame="note10_depth_optical_frame",
    imu_frame="note10_imu_link",
    fix_frame="note10_gps",
    tf_parent="note10_color_optical_frame",
)

AZURE_KINECT = Profile(
    name="azure_kinect",
    color_compressed="/rgb/image_raw/compressed",
    color_raw="/rgb/image_raw",
    color_info="/rgb/camera_info",
    depth="/depth/image_raw",
    depth_info="/depth/camera_info",
    confidence="",
    ir="/ir/image_raw",
    fix="",
    imu="/imu",
    color_frame="rgb_camera_link",
    depth_frame="depth_camera_link",
    imu_frame="imu_link",
    fix_frame="",
    tf_parent="camera_base",
    depth_to_rgb="/depth_to_rgb/image_raw",
    rgb_to_depth="/rgb_to_depth/image_raw",
)

PROFILES: dict[str, Profile] = {p.name: p for p in (NOTE10, AZURE_KINECT)}

#: Colour encodings accepted on the azure raw colour topic.
AZURE_COLOR_ENCODINGS = ("bgra8", "bgr8", "rgb8")
#: Depth encodings accepted (azure: both; note10: 16UC1).
DEPTH_ENCODINGS = ("16UC1", "32FC1")


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise BagError(f"unknown sensor profile {name!r}; known: {sorted(PROFILES)}") from None


def profile_from_topics(topics, path=None) -> Profile:
    """The profile whose depth topic is among ``topics`` (BagError if none or both)."""
    topics = set(topics)
    found = [p for p in PROFILES.values() if p.depth in topics]
    if len(found) != 1:
        raise BagError(f"cannot tell the sensor profile: expected exactly one of the depth topics "
                       f"{[p.depth for p in PROFILES.values()]}, bag has {sorted(topics)}", path=path)
    return found[0]
