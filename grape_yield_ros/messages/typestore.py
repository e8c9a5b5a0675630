"""The rosbags type store: ROS 2 Kilted's standard types plus the project's own messages."""

from __future__ import annotations

import functools
from pathlib import Path

from ..errors import GrapeYieldError

INTERFACE_PACKAGE = "grape_yield_msgs"
_REPO_MSG_DIR = Path(__file__).resolve().parents[2] / "msg_defs" / INTERFACE_PACKAGE / "msg"


def msg_dir() -> Path:
    """Directory of the project's ``.msg`` files: the installed share dir, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        d = Path(get_package_share_directory(INTERFACE_PACKAGE)) / "msg"
        if d.is_dir():
            return d
    except Exception:  # not installed as an ament package: fall back to the source tree
        pass
    if _REPO_MSG_DIR.is_dir():
        return _REPO_MSG_DIR
    raise GrapeYieldError(f"cannot find the {INTERFACE_PACKAGE} .msg files (not installed, and no {_REPO_MSG_DIR})")


def custom_msg_texts() -> dict[str, str]:
    """``{"grape_yield_msgs/msg/Name": msg text}`` for every project message."""
    return {f"{INTERFACE_PACKAGE}/msg/{p.stem}": p.read_text() for p in sorted(msg_dir().glob("*.msg"))}


@functools.lru_cache(maxsize=1)
def get_typestore():
    """A Kilted type store with the project's messages registered (cached)."""
    from rosbags.typesys import Stores, get_types_from_msg
    from rosbags.typesys import get_typestore as _get

    ts = _get(Stores.ROS2_KILTED)
    add = {}
    for name, text in custom_msg_texts().items():
        add.update(get_types_from_msg(text, name))
    ts.register(add)
    return ts
