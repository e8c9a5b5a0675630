"""graph --foxglove: a real WebSocket client subscribes to /grape/yield and decodes what it gets."""

import json
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "note10_field.mcap"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_foxglove_client_receives_and_decodes_yield(dds_env):
    pytest.importorskip("foxglove")
    from websockets.sync.client import connect

    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.messages.typestore import get_typestore
    from grape_yield_ros.ros import graph as G

    port = _free_port()
    graph = subprocess.Popen([sys.executable, "-m", "grape_yield_ros.cli", "graph", "--detector", "peaks",
                              "--no-cloud", "--foxglove", str(port)], env=dds_env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    replay = None
    try:
        t_end = time.monotonic() + 60
        ws = None
        while ws is None and time.monotonic() < t_end:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                             open_timeout=2, max_size=None)
            except OSError:
                time.sleep(0.5)
        assert ws is not None, "no Foxglove server came up"
        channels = {}
        while "/grape/yield" not in channels and time.monotonic() < t_end:
            msg = ws.recv(timeout=10)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
        ch = channels["/grape/yield"]
        assert ch["encoding"] == "cdr" and ch["schemaName"] == "grape_yield_msgs/msg/YieldEstimate"
        assert "uint32 berry_count" in ch["schema"]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
        replay = subprocess.Popen([sys.executable, "-m", "grape_yield_ros.cli", "replay", str(BAG), "--rate", "4"],
                                  env=dds_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        got = []
        while len(got) < 2 and time.monotonic() < t_end + 60:
            msg = ws.recv(timeout=30)
            if isinstance(msg, bytes) and msg[0] == 1:           # opcode 1: message data
                sub, _log_time = struct.unpack_from("<IQ", msg, 1)
                assert sub == 7
                got.append(get_typestore().deserialize_cdr(msg[13:], "grape_yield_msgs/msg/YieldEstimate"))
        ws.close()
    finally:
        # SIGTERM; one that has not stopped 30 s later writes its stacks (SIGUSR1) and is killed, so that it
        # neither hides where it hung nor runs on under the later tests
        codes = G.stop({n: p for n, p in (("replay", replay), ("graph", graph)) if p is not None}, timeout=30.0,
                       sig=signal.SIGTERM)
        out = graph.stdout.read()
        replay_out = replay.stdout.read() if replay is not None else ""
    # (a process without the SIGUSR1 stack dump dies of SIGUSR1 itself)
    killed = [n for n, c in codes.items() if c in (-signal.SIGKILL, -signal.SIGUSR1)]
    assert not killed, f"{killed} did not stop within 30 s of SIGTERM:\n{out[-8000:]}\n{replay_out[-3000:]}"
    assert len(got) == 2, out
    frames = {f.stamp_ns: f for f in FrameReader(BAG)}
    for y in got:
        stamp = y.header.stamp.sec * 10**9 + y.header.stamp.nanosec
        assert stamp in frames and y.header.frame_id == frames[stamp].depth_frame_id
        assert y.berry_count > 5 and y.mass > 0 and y.frames_total >= 1
    assert "Traceback" not in out, out
