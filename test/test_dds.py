"""The loopback DDS settings (grape_yield_ros.ros.dds) and config lookup (grape_yield_ros.resources)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from grape_yield_ros.errors import GrapeYieldError, ParameterError
from grape_yield_ros.resources import config_file
from grape_yield_ros.ros import dds

NS = {"f": "http://www.eprosima.com"}


def test_profile_whitelists_loopback_and_32mb_shm():
    root = ET.parse(config_file("fastdds_localhost.xml")).getroot()
    descs = {d.findtext("f:transport_id", namespaces=NS): d for d in root.iterfind(".//f:transport_descriptor", NS)}
    udp = [d for d in descs.values() if d.findtext("f:type", namespaces=NS) == "UDPv4"]
    shm = [d for d in descs.values() if d.findtext("f:type", namespaces=NS) == "SHM"]
    assert len(udp) == 1 and len(shm) == 1 and len(descs) == 2
    assert [a.text for a in udp[0].iterfind("f:interfaceWhiteList/f:address", NS)] == ["127.0.0.1"]
    assert int(shm[0].findtext("f:segment_size", namespaces=NS)) == 32 * 1024 * 1024
    part = root.find(".//f:participant", NS)
    assert part.get("is_default_profile") == "true"
    assert part.findtext("f:rtps/f:useBuiltinTransports", namespaces=NS) == "false"
    used = [t.text for t in part.iterfind("f:rtps/f:userTransports/f:transport_id", NS)]
    assert sorted(used) == sorted(descs)


def test_loopback_env_values():
    env = dds.loopback_env(42)
    assert env == {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "FASTDDS_DEFAULT_PROFILES_FILE": str(config_file("fastdds_localhost.xml")),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "ROS_DOMAIN_ID": "42",
    }
    assert "ROS_DOMAIN_ID" not in dds.loopback_env()
    with pytest.raises(ParameterError):
        dds.loopback_env(233)


def test_apply_keeps_explicit_user_choice_unless_override(monkeypatch, tmp_path):
    mine = tmp_path / "my_profile.xml"
    monkeypatch.setenv("FASTDDS_DEFAULT_PROFILES_FILE", str(mine))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    monkeypatch.delenv("RMW_IMPLEMENTATION", raising=False)
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    got = dds.apply_loopback_env(7)
    assert got["FASTDDS_DEFAULT_PROFILES_FILE"] == str(mine)
    assert got["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert got["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp" and got["ROS_DOMAIN_ID"] == "7"
    got = dds.apply_loopback_env(override=True)
    assert got["FASTDDS_DEFAULT_PROFILES_FILE"] == dds.profile_path()
    assert got["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_config_file_missing_names_places():
    with pytest.raises(GrapeYieldError, match="no_such_file.yaml"):
        config_file("no_such_file.yaml")


def test_dds_env_fixture(dds_env, ros_domain_id):
    assert 1 <= ros_domain_id <= 101
    assert dds_env["ROS_DOMAIN_ID"] == str(ros_domain_id)
    assert dds_env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
