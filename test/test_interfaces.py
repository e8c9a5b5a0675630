"""The project's interface types over real DDS (loopback only), and their RIHS01 type hashes.

One publisher process and one subscriber process (test/interfaces_peer.py) exchange one message of
each of grape_yield_msgs' types and tf2_msgs/msg/TFMessage; every field must survive, and the type
hash rclpy reports for each topic (the publisher's own, and the one the subscriber discovered over
DDS) must equal the hash rosbags computes from the same .msg text, so bags written with
:func:`grape_yield_ros.messages.typestore.get_typestore` and live topics agree.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PEER = Path(__file__).with_name("interfaces_peer.py")
TYPES = [
    "grape_yield_msgs/msg/Berry",
    "grape_yield_msgs/msg/BerryArray",
    "grape_yield_msgs/msg/BerryDetection",
    "grape_yield_msgs/msg/BerryDetectionArray",
    "grape_yield_msgs/msg/YieldEstimate",
    "tf2_msgs/msg/TFMessage",
]


def _load_build_tool():
    spec = importlib.util.spec_from_file_location("build_interfaces", REPO / "tools" / "build_interfaces.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_installed_interfaces_match_sources():
    """The stamp left by tools/build_interfaces.py matches the current msg_defs sources."""
    bi = _load_build_tool()
    src = REPO / "msg_defs" / "grape_yield_msgs"
    stamp = bi.stamp_path("grape_yield_msgs")
    assert stamp.is_file(), f"no {stamp}: run `{sys.executable} tools/build_interfaces.py`"
    assert stamp.read_text().strip() == bi.source_hash(src), (
        f"msg_defs changed since the last build: run `{sys.executable} tools/build_interfaces.py`")
    assert bi.installed_ok("grape_yield_msgs")
    if bi.tf2_msgs_status() == "ours":
        assert bi.stamp_path("tf2_msgs").read_text().strip() == bi.source_hash(REPO / "msg_defs" / "tf2_msgs")


def _same(a, b, path=""):
    """Recursive equality of plain message dicts; floats equal at float32 precision (NaN == NaN)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: fields {a.keys()} vs {b}"
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: {a} vs {b}"
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        if math.isnan(a):
            assert math.isnan(b), f"{path}: NaN sent, {b} received"
        else:
            assert np.float32(a) == np.float32(b), f"{path}: {a!r} sent, {b!r} received"
    else:
        assert a == b, f"{path}: {a!r} sent, {b!r} received"


@pytest.fixture(scope="module")
def exchange(ros_domain_id):
    """Run the publisher and subscriber peers once; return (publisher report, subscriber report)."""
    from grape_yield_ros.ros.dds import loopback_env

    env = dict(os.environ)
    env.update(loopback_env(ros_domain_id))
    pub = subprocess.Popen([sys.executable, str(PEER), "pub"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, env=env, text=True)
    try:
        sub = subprocess.run([sys.executable, str(PEER), "sub", "30"], capture_output=True, env=env, text=True,
                             timeout=60)
        pub_line = pub.stdout.readline()
    finally:
        try:
            pub.stdin.close()
            pub.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pub.kill()
            pub.wait()
    assert pub_line, f"publisher printed nothing; stderr:\n{pub.stderr.read()}"
    assert sub.returncode == 0, f"subscriber failed ({sub.returncode}):\n{sub.stdout}\n{sub.stderr}"
    assert pub.returncode == 0, f"publisher failed ({pub.returncode}): {pub.stderr.read()}"
    return json.loads(pub_line), json.loads(sub.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", TYPES)
def test_fields_survive_dds(exchange, name):
    sent, received = exchange[0]["sent"], exchange[1]["received"]
    assert name in received, f"{name} not received (got {sorted(received)})"
    _same(sent[name], received[name], name)


def test_samples_are_not_trivial(exchange):
    """The exchanged messages carry what the comparison is meant to catch (lists, NaN, float64, uint32)."""
    r = exchange[1]["received"]
    berries = r["grape_yield_msgs/msg/BerryArray"]["berries"]
    assert [b["id"] for b in berries] == [7, 4_000_000_001]
    assert math.isnan(berries[0]["radius_rgb"]) and berries[1]["radius_rgb"] > 0
    assert [b["source"] for b in berries] == [2, 1]
    assert r["grape_yield_msgs/msg/BerryArray"]["header"]["frame_id"] == "note10_depth_optical_frame"
    y = r["grape_yield_msgs/msg/YieldEstimate"]
    assert y["volume"] == 4.1234567890123e-6 and y["mass"] == 4.3296296284629e-3  # float64, exact
    assert y["radius_histogram_counts"] == [0, 1, 1] and len(y["radius_histogram_edges"]) == 4
    d = r["grape_yield_msgs/msg/BerryDetectionArray"]
    assert (d["image_width"], d["image_height"]) == (4032, 3024) and [x["class_id"] for x in d["detections"]] == [0, 1]
    t = r["tf2_msgs/msg/TFMessage"]["transforms"][0]
    assert t["child_frame_id"] == "note10_depth_optical_frame" and t["transform"]["rotation"]["w"] == 0.70710678


@pytest.mark.parametrize("name", TYPES)
def test_type_hash_matches_rosbags(exchange, name):
    from grape_yield_ros.messages.typestore import get_typestore

    expected = get_typestore().hash_rihs01(name)
    assert expected.startswith("RIHS01_")
    local, remote = exchange[0]["hashes"].get(name), exchange[1]["hashes"].get(name)
    assert local is not None and local["type"] == name
    assert local["hash"] == expected, f"{name}: rclpy (publisher) {local['hash']} != rosbags {expected}"
    assert remote is not None, f"{name}: the subscriber did not discover the publisher"
    assert remote["hash"] == expected, f"{name}: rclpy (discovered) {remote['hash']} != rosbags {expected}"
