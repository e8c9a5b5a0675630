"""Shared pytest fixtures.

DDS (see :mod:`grape_yield_ros.ros.dds`): every test that starts rclpy, in the test process or in a
subprocess, keeps DDS on loopback and on a ROS domain of its own:

``ros_domain_id`` (session)
    A ROS_DOMAIN_ID in 1..101 unique to this test run among concurrent runs on this machine: the run
    holds an exclusive ``flock`` on ``$TMPDIR/grape_yield_ros_dds_domains/<id>.lock`` until it ends.
``dds_env`` (function)
    ``dict`` for ``subprocess.run(..., env=dds_env)``: ``os.environ`` plus the loopback settings
    (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``FASTDDS_DEFAULT_PROFILES_FILE``, ``RMW_IMPLEMENTATION``)
    and ``ROS_DOMAIN_ID=ros_domain_id``, overriding whatever the user exported.
``dds_environ`` (function)
    The same values put into ``os.environ`` for this test (restored afterwards), for tests that call
    ``rclpy.init`` in the test process itself; returns the domain id. Fast DDS reads its profile once per
    process, so run in-process rclpy tests only after this fixture.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

import pytest

_DOMAINS = range(1, 102)  # 0 is what a live user's graph runs on; ROS advises <= 101 on Linux


@pytest.fixture(scope="session")
def ros_domain_id():
    lock_dir = Path(tempfile.gettempdir()) / "grape_yield_ros_dds_domains"
    lock_dir.mkdir(exist_ok=True)
    n = len(_DOMAINS)
    start = os.getpid() % n
    for k in range(n):
        domain = _DOMAINS[(start + k) % n]
        fd = os.open(lock_dir / f"{domain}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        try:
            yield domain
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        return
    pytest.fail(f"no free ROS domain in {_DOMAINS.start}..{_DOMAINS.stop - 1} (all locked in {lock_dir})")


@pytest.fixture
def dds_env(ros_domain_id) -> dict[str, str]:
    from grape_yield_ros.ros.dds import loopback_env

    env = dict(os.environ)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    env.update(loopback_env(ros_domain_id))
    return env


@pytest.fixture
def dds_environ(ros_domain_id, monkeypatch) -> int:
    from grape_yield_ros.ros.dds import loopback_env

    for key, value in loopback_env(ros_domain_id).items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    return ros_domain_id
