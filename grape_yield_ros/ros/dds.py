"""DDS environment of the project: keep ROS 2 traffic on this machine.

Call :func:`apply_loopback_env` before ``rclpy.init`` (every command, node and test does), or pass
:func:`loopback_env` as the environment of a subprocess. Both must happen before the first DDS
participant of a process exists: Fast DDS reads its XML profile once per process, and rcl reads the
discovery range at ``rclpy.init``.

The settings:

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
    rmw drops multicast discovery locators and uses 127.0.0.1 as the initial peer.
``FASTDDS_DEFAULT_PROFILES_FILE=<config/fastdds_localhost.xml>``
    UDPv4 only on 127.0.0.1 (interface whitelist), shared memory with a 32 MiB segment (without it,
    640x480 frames fall back to fragmented UDP with 100+ ms latency), builtin transports off; the
    default participant profile.
``RMW_IMPLEMENTATION=rmw_fastrtps_cpp``
    the XML above is Fast DDS's; the PyPI wheels carry only this rmw.
``ROS_DOMAIN_ID``
    only when a domain is given (tests use a per-run id to avoid cross-talk).

Explicit user settings win in :func:`apply_loopback_env` (unless ``override=True``): a user who
exported their own ``FASTDDS_DEFAULT_PROFILES_FILE`` (or Fast DDS 2's ``FASTRTPS_DEFAULT_PROFILES_FILE``),
``ROS_AUTOMATIC_DISCOVERY_RANGE`` or ``RMW_IMPLEMENTATION`` has chosen their own DDS set-up (for
example to reach a camera driver on another host) and keeps it. Tests pass ``override=True`` or use
:func:`loopback_env`, which always gives the loopback values.
"""

from __future__ import annotations

import os

from ..errors import ParameterError
from ..resources import config_file

PROFILE_NAME = "fastdds_localhost.xml"
# Variables that, when set by the user, mean "I chose my own Fast DDS profile".
_PROFILE_VARS = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")


def profile_path() -> str:
    """Absolute path of the project's loopback Fast DDS profile (``config/fastdds_localhost.xml``)."""
    return str(config_file(PROFILE_NAME))


def loopback_env(domain_id: int | None = None) -> dict[str, str]:
    """The environment variables that keep DDS on loopback, as a dict (merge it into a subprocess env).

    ``domain_id``: 0..101 (Fast DDS' port formula allows up to 232 but ROS recommends <= 101);
    None leaves ``ROS_DOMAIN_ID`` out.
    """
    env = {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "FASTDDS_DEFAULT_PROFILES_FILE": profile_path(),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    }
    if domain_id is not None:
        d = int(domain_id)
        if not 0 <= d <= 232:
            raise ParameterError("ROS_DOMAIN_ID", domain_id, "an integer 0..232")
        env["ROS_DOMAIN_ID"] = str(d)
    return env


def apply_loopback_env(domain_id: int | None = None, *, override: bool = False) -> dict[str, str]:
    """Put :func:`loopback_env` into ``os.environ``; return the values now in force for those keys.

    Without ``override``, a profile file, discovery range or rmw that the user set explicitly is kept
    (see the module docstring); ``domain_id``, when given, is always applied.
    """
    env = loopback_env(domain_id)
    for key, value in env.items():
        user_set = {
            "FASTDDS_DEFAULT_PROFILES_FILE": any(os.environ.get(v) for v in _PROFILE_VARS),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": bool(os.environ.get(key)),
            "RMW_IMPLEMENTATION": bool(os.environ.get(key)),
            "ROS_DOMAIN_ID": False,
        }[key]
        if override or not user_set:
            os.environ[key] = value
    return {k: os.environ.get(k, "") for k in env}
