"""Finding the package's data files (``config/``) wherever the package runs from.

Three layouts are supported, tried in this order:

1. the source tree (editable ``pip install -e .``, or running from a checkout): ``<repo>/config/<name>``,
   recognised by ``<repo>/package.xml`` beside it;
2. a colcon install space, not sourced: this module lives in
   ``<prefix>/lib/python3.X/site-packages/grape_yield_ros/`` and the data in
   ``<prefix>/share/grape_yield_ros/config/<name>``;
3. the ament index (``AMENT_PREFIX_PATH``, set by sourcing a workspace), then
   ``sys.prefix/share/grape_yield_ros/config/<name>`` (a plain ``pip install .`` into a venv:
   ``setup.py``'s ``data_files``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from .errors import GrapeYieldError

PACKAGE = "grape_yield_ros"


def _candidates(name: str) -> list[Path]:
    here = Path(__file__).resolve().parent
    out: list[Path] = []
    repo = here.parent
    if (repo / "package.xml").is_file():
        out.append(repo / "config" / name)
    # <prefix>/lib/python3.X/site-packages/grape_yield_ros -> <prefix>
    if len(here.parents) >= 4:
        out.append(here.parents[3] / "share" / PACKAGE / "config" / name)
    try:
        from ament_index_python.packages import get_package_share_directory

        out.append(Path(get_package_share_directory(PACKAGE)) / "config" / name)
    except Exception:  # no ament_index_python, AMENT_PREFIX_PATH unset, or package not indexed
        pass
    out.append(Path(sys.prefix) / "share" / PACKAGE / "config" / name)
    return out


def config_file(name: str) -> Path:
    """Absolute path of ``config/<name>`` (e.g. ``"fastdds_localhost.xml"``, ``"note10.yaml"``).

    Raises :class:`~grape_yield_ros.errors.GrapeYieldError` naming every place looked in when the
    file is in none of them.
    """
    tried = []
    for p in _candidates(name):
        if p.is_file():
            return p
        if p not in tried:
            tried.append(p)
    raise GrapeYieldError(f"config file {name!r} not found; looked in: " + ", ".join(str(p) for p in tried))
