"""Two hosts: "rover" runs the camera (replay) and ingest, "base" runs every other node, each in a
network namespace of its own joined by a veth pair. DDS is allowed only on that veth and on each
namespace's own loopback (UDP only: no shared memory, which the namespaces would share through
/dev/shm); discovery is unicast, each side naming the other as its static peer. The berries that reach
the rover's recorder are those of ``process`` on the same bag.

Needs root and ``ip netns``; skips cleanly where namespaces cannot be made. The namespaces have no
interface but ``lo`` and their end of the veth, so no datagram can go anywhere else.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_graph import BAG, PARAMS, _recorded, _stamp

REPO = Path(__file__).resolve().parents[1]
BASE_NODES = ["depth_peaks", "registration", "detector", "snapping", "berry_model", "yield"]

PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>veth_only</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address><address>{address}</address></interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="two_hosts" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>veth_only</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


@pytest.fixture
def two_hosts(tmp_path, ros_domain_id):
    """(rover, base): each {"ns", "env", "dev", "address"}; the namespaces are removed afterwards."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 100000}"
    hosts = {name: {"ns": f"gy-{name}-{tag}", "dev": f"gy{name[0]}{tag}",
                    "address": f"10.231.{os.getpid() % 200 + 10}.{i + 1}"}
             for i, name in enumerate(("rover", "base"))}
    made = []
    try:
        for h in hosts.values():
            r = _ip("netns", "add", h["ns"], check=False)
            if r.returncode != 0:
                pytest.skip(f"cannot make a network namespace here: {r.stderr.strip()}")
            made.append(h["ns"])
        rover, base = hosts["rover"], hosts["base"]
        _ip("link", "add", rover["dev"], "type", "veth", "peer", "name", base["dev"])
        for h in hosts.values():
            _ip("link", "set", h["dev"], "netns", h["ns"])
            _ip("-n", h["ns"], "addr", "add", f"{h['address']}/30", "dev", h["dev"])
            _ip("-n", h["ns"], "link", "set", "lo", "up")
            _ip("-n", h["ns"], "link", "set", h["dev"], "up")
            xml = tmp_path / f"fastdds_{h['ns']}.xml"
            xml.write_text(PROFILE.format(address=h["address"]))
            env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "FASTDDS_", "FASTRTPS_"))}
            other = base if h is rover else rover
            env.update(ROS_DOMAIN_ID=str(ros_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                       ROS_STATIC_PEERS=other["address"], FASTDDS_DEFAULT_PROFILES_FILE=str(xml),
                       RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
            h["env"] = env
        yield rover, base
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)       # removes its end of the veth, and so the pair


def _in(host, cmd):
    return ["ip", "netns", "exec", host["ns"], *cmd]


def _bytes(host, direction):
    out = _ip("-n", host["ns"], "-j", "-s", "link", "show", host["dev"]).stdout
    return json.loads(out)[0]["stats64"][direction]["bytes"]


def _addresses(host):
    out = _ip("-n", host["ns"], "-j", "addr", "show").stdout
    return sorted((i["ifname"], a["local"]) for i in json.loads(out) for a in i.get("addr_info", [])
                  if a.get("family") == "inet")


def test_rover_and_base_give_the_berries_of_one_host(tmp_path, two_hosts):
    from grape_yield_ros.messages.results import berries_from_msg
    from grape_yield_ros.ros import graph as G

    rover, base = two_hosts
    assert _addresses(rover) == sorted([("lo", "127.0.0.1"), (rover["dev"], rover["address"])])
    assert _addresses(base) == sorted([("lo", "127.0.0.1"), (base["dev"], base["address"])])
    # reliable camera subscriptions: no shared memory here, and best effort loses whole 12 MP images over UDP
    graph = [sys.executable, "-m", "grape_yield_ros.cli", "graph", "--params-file", str(PARAMS),
             "-p", "ingest.live_reliable:=true", "--nodes"]
    procs = {
        "ingest": subprocess.Popen(_in(rover, graph + ["ingest"]), env=rover["env"], stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True),
        "base": subprocess.Popen(_in(base, graph + BASE_NODES), env=base["env"], stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True),
    }
    sent0 = _bytes(rover, "tx")
    try:
        rec = tmp_path / "two_hosts.mcap"
        r = subprocess.run(_in(rover, [sys.executable, "-m", "grape_yield_ros.cli", "replay", str(BAG), "--rate",
                                       "1", "--record", str(rec), "--wait", "90", "--discovery", "8"]),
                           env=rover["env"], capture_output=True, text=True, timeout=240)
    finally:
        codes = G.stop(procs)
        logs = {n: p.stdout.read() for n, p in procs.items()}
    assert r.returncode == 0, (r.stderr, logs)
    assert "5 of 5 frames answered" in r.stderr, (r.stderr, logs)
    assert all(c == 0 for c in codes.values()), {n: (c, logs[n][-2000:]) for n, c in codes.items()}
    assert not any("Traceback" in log for log in logs.values()), logs
    # the frames crossed the veth: 5 Frames of a 12 MP JPEG each, several MB, over UDP
    assert _bytes(rover, "tx") - sent0 > 5 * BAG.stat().st_size // 10 // 5

    out = tmp_path / "offline"
    p = subprocess.run([sys.executable, "-m", "grape_yield_ros.cli", "process", str(BAG), "-o", str(out),
                        "--params-file", str(PARAMS), "--no-mcap"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    import csv

    rows = list(csv.DictReader(open(out / "berries.csv")))
    live = {_stamp(m)[0]: berries_from_msg(m) for _, m in _recorded(rec)["/grape/berries"]}
    assert len(live) == 5
    assert sum(len(b) for b in live.values()) == len(rows) > 100
    for stamp, b in live.items():
        mine = [r for r in rows if int(r["stamp_ns"]) == stamp]
        xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in mine]).reshape(-1, 3)
        np.testing.assert_allclose(b.centres_m, xyz, atol=6e-6)
        np.testing.assert_allclose(b.radius_m * 1e3, [float(r["radius_mm"]) for r in mine], atol=6e-4)
