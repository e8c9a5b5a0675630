"""Graph tests: the whole node graph in separate processes over real DDS (loopback, a domain of this
run's own), fed by `grape-yield replay`, against `grape-yield process` on the same bag."""

import csv
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "note10_field.mcap"
PARAMS = REPO / "config" / "note10.yaml"


def _recorded(path):
    """{topic: [(msgtype, message)]} of a recording, read with rosbags."""
    from rosbags.highlevel import AnyReader

    from grape_yield_ros.messages.typestore import get_typestore

    ts = get_typestore()
    out = {}
    with AnyReader([Path(path)], default_typestore=ts) as r:
        for c, _, raw in r.messages():
            out.setdefault(c.topic, []).append((c.msgtype, ts.deserialize_cdr(raw, c.msgtype)))
    return out


def _stamp(msg):
    h = msg.header if hasattr(msg, "header") else msg.markers[0].header
    return h.stamp.sec * 10**9 + h.stamp.nanosec, h.frame_id


def _input_frames():
    from grape_yield_ros.bag.reader import FrameReader

    return list(FrameReader(BAG))


def _graph(dds_env, names=None, detector="fused"):
    from grape_yield_ros.ros import graph as G

    args = G.ros_args("note10", str(PARAMS), detector)
    return G.spawn(names or G.node_names(detector), args, env=dds_env, stdout=subprocess.PIPE,
                   stderr=subprocess.STDOUT, text=True)


def _stop(procs):
    from grape_yield_ros.ros import graph as G

    codes = G.stop(procs)
    logs = {n: p.stdout.read() for n, p in procs.items()}
    return codes, logs


def test_graph_in_processes_gives_the_berries_of_process(tmp_path, dds_env):
    from grape_yield_ros.messages.results import berries_from_msg
    from grape_yield_ros.ros.replay import RECORDED

    procs = _graph(dds_env)
    try:
        rec = tmp_path / "graph.mcap"
        # --discovery 5: seven node processes starting at once on 2 cores may still be matching their own
        # topics 2 s after the graph looks up
        r = subprocess.run([sys.executable, "-m", "grape_yield_ros.cli", "replay", str(BAG), "--rate", "2",
                            "--record", str(rec), "--wait", "60", "--discovery", "5"], env=dds_env,
                           capture_output=True, text=True, timeout=180)
    finally:
        codes, logs = _stop(procs)
    # on a failure, the nodes' own logs say which stage lost what
    assert r.returncode == 0 and "5 of 5 frames answered" in r.stderr, (r.stderr, logs)
    for n, log in logs.items():
        assert "Traceback" not in log, (n, log)
    # a node that had to be killed wrote its threads' stacks after its start-up lines: all of it
    assert all(c == 0 for c in codes.values()), {n: (c, logs[n][-12000:]) for n, c in codes.items() if c != 0}
    # every stage saw every frame: the summary each node logs at its end says "0 dropped"
    import re
    for n, log in logs.items():
        if n != "ingest":
            assert re.search(r"\b5 frames, .*; 0 dropped", log), (n, log)

    out = tmp_path / "offline"
    p = subprocess.run([sys.executable, "-m", "grape_yield_ros.cli", "process", str(BAG), "-o", str(out),
                        "--params-file", str(PARAMS), "--no-mcap"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr

    frames = _input_frames()
    got = _recorded(rec)
    # every contract topic, with its type, the input's frame ids and stamps (one message per frame)
    assert set(got) == set(RECORDED)
    for topic, msgtype in RECORDED.items():
        assert {t for t, _ in got[topic]} == {msgtype}, topic
        stamps = [_stamp(m) for _, m in got[topic]]
        if topic == "/grape/detections":
            want = [(f.color_stamp_ns, f.color_frame_id) for f in frames]
        else:
            want = [(f.stamp_ns, f.depth_frame_id) for f in frames]
        assert sorted(stamps) == sorted(want), topic
    # the recording decodes with the independent mcap + mcap-ros2-support reader too (what Foxglove reads)
    from test_bag import _decode_all_independently
    assert {t: len(v) for t, v in _decode_all_independently(rec).items()} == {t: len(v) for t, v in got.items()}
    # the registration node's cloud is the offline one, point for point
    from grape_yield_ros.core.params import load_params_file
    from grape_yield_ros.core.pipeline import Pipeline
    from grape_yield_ros.messages.conversions import cloud_to_array

    pipe = Pipeline(load_params_file(PARAMS), detector="peaks")
    clouds = {_stamp(m)[0]: cloud_to_array(m) for _, m in got["/grape/points"]}
    for f in frames[:2]:
        pts, cols = pipe.cloud_of(f, pipe.depth_stage(f).filtered_depth)[0]
        arr = clouds[f.stamp_ns]
        np.testing.assert_array_equal(np.stack([arr["x"], arr["y"], arr["z"]], axis=1), pts)
        assert len(pts) > 10000
    # the same berries as process: positions and radii as its CSV writes them
    rows = list(csv.DictReader(open(out / "berries.csv")))
    live = {_stamp(m)[0]: berries_from_msg(m) for _, m in got["/grape/berries"]}
    assert sum(len(b) for b in live.values()) == len(rows) > 100
    for f in frames:
        mine = [r for r in rows if int(r["stamp_ns"]) == f.stamp_ns]
        b = live[f.stamp_ns]
        assert len(b) == len(mine)
        xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in mine]).reshape(-1, 3)
        np.testing.assert_allclose(b.centres_m, xyz, atol=6e-6)     # the CSV's 5 decimals
        np.testing.assert_allclose(b.radius_m * 1e3, [float(r["radius_mm"]) for r in mine], atol=6e-4)
        assert list(b.source) == [r["source"] for r in mine]
    # the running totals of the yield node equal process's totals (each berry once)
    import json

    totals = json.loads((out / "summary.json").read_text())["totals"]
    last = max((m for _, m in got["/grape/yield"]), key=lambda m: m.frame)
    assert last.frames_total == len(frames) and last.berry_count_total == totals["berry_count"]
    assert last.mass_total * 1e3 == pytest.approx(totals["mass_g"], rel=1e-6)


def test_a_node_killed_mid_replay_restarts_and_the_rest_keeps_running(tmp_path, dds_environ, dds_env):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from grape_yield_ros.ros.replay import Recorder, Replayer, wait_for_graph

    procs = _graph(dds_env, detector="peaks")
    restarted = {}
    rclpy.init()
    try:
        rep = Replayer(BAG, rate=1.0)
        rec = Recorder(tmp_path / "kill.mcap")
        ex = SingleThreadedExecutor()
        ex.add_node(rep)
        ex.add_node(rec)
        assert wait_for_graph(ex, rep, rec, timeout=90), "the graph did not come up"
        stamps = rep.frame_stamps()
        assert stamps == [f.stamp_ns for f in _input_frames()]
        killed = {}

        def spin(timeout):
            ex.spin_once(timeout_sec=timeout)
            if not killed and len(rec.answered) >= 2:
                procs["berry_model"].kill()      # SIGKILL: no clean-up of its own
                killed["at"] = len(rec.answered)
                procs["berry_model"].wait()
                restarted.update(_graph(dds_env, ["berry_model"], detector="peaks"))

        rep.run(spin=spin)
        t_end = time.monotonic() + 30
        while stamps[-1] not in rec.answered and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        rec.close()
    finally:
        rclpy.try_shutdown()
        alive = {n: p.poll() is None for n, p in procs.items() if n != "berry_model"}
        codes, logs = _stop({**{n: p for n, p in procs.items() if n != "berry_model"}, **restarted})
    assert killed, "the graph answered fewer than 2 frames before the kill"
    assert all(alive.values()), alive                 # the others kept running
    got = _recorded(tmp_path / "kill.mcap")
    # the depth stage saw every frame; the restarted berry_model answered the frames after it came back
    assert len(got["/grape/depth/filtered"]) == 5
    # (the very first frame can race the graph's own start-up: discovery between its nodes)
    assert len(set(stamps[:3]) & rec.answered) >= 2, "frames before the kill"
    answered = {_stamp(m)[0] for _, m in got["/grape/berries"]}
    assert stamps[-1] in answered and stamps[-1] in rec.answered, "the restarted node did not resume"
    assert "Traceback" not in logs["berry_model"], logs["berry_model"]


def test_launch_file_and_executables_name_every_node_of_the_graph():
    """`ros2 launch` (launch is not on PyPI: read, not run) and `ros2 run` know the same nodes as `graph`."""
    import ast

    from grape_yield_ros.ros import graph as G

    tree = ast.parse((REPO / "launch" / "grape_yield.launch.py").read_text())
    launch_nodes = next(ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                        and getattr(n.targets[0], "id", "") == "NODES")
    assert tuple(launch_nodes) == tuple(G.NODES)
    setup = ast.parse((REPO / "setup.py").read_text())
    exes = next(ast.literal_eval(n.value) for n in setup.body if isinstance(n, ast.Assign)
                and getattr(n.targets[0], "id", "") == "NODES")
    for name, (mod, cls) in G.NODES.items():
        assert exes[name] == f"grape_yield_ros.ros.{mod}:main"
        assert hasattr(G.node_class(name), "on_frame"), cls


def test_slow_stage_drops_old_frames_and_a_stalled_subscriber_never_blocks_ingest(tmp_path, dds_environ, dds_env):
    """Captures at 50 Hz, faster than the depth stage: it skips to the newest frame (keep last) and
    counts what it skipped; a subscriber that never takes its messages does not slow the ingest."""
    import re

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from grape_yield_ros.messages.frame import T_FRAME
    from grape_yield_ros.ros.replay import Replayer
    from grape_yield_ros.ros.stage_node import STAGE_QOS

    procs = _graph(dds_env, ["ingest", "depth_peaks"], detector="peaks")
    rclpy.init()
    passes = 6
    try:
        rep = Replayer(BAG, rate=1.0, loop=True, period_s=0.02)
        stalled = rclpy.create_node("stalled")   # never spun: its reader is full and never acks
        stalled.create_subscription(rep.types.cls(T_FRAME), "/grape/frame", lambda m: time.sleep(60), STAGE_QOS)
        ex = SingleThreadedExecutor()
        ex.add_node(rep)
        t_end = time.monotonic() + 90
        while not (rep.ingest_matched() and rep.count_publishers("/grape/peaks")) \
                and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        time.sleep(1.0)
        n_frames = len(rep.frame_stamps())
        t0 = time.monotonic()
        rep.run(spin=lambda t: ex.spin_once(timeout_sec=t), stop=lambda: rep.passes >= passes)
        took = time.monotonic() - t0
        time.sleep(3.0)
    finally:
        rclpy.try_shutdown()
        codes, logs = _stop(procs)
    frames = n_frames * passes
    assert took < 0.02 * frames + 3.0                 # the replay kept its pace
    # ingest was never held up: a subscriber that blocked it would stop it after a frame or two. Its camera
    # inputs are best effort (a live driver's QoS), so at 50 Hz on a loaded machine one message may be lost
    out = re.search(r"\[grape\.ingest\]: (\d+) frames out", logs["ingest"])
    assert out and int(out.group(1)) >= frames - 2, logs["ingest"]
    m = re.search(r"\[grape\.depth_peaks\]: (\d+) frames, .*; (\d+) dropped", logs["depth_peaks"])
    assert m, logs["depth_peaks"]
    done, dropped = int(m.group(1)), int(m.group(2))
    # every frame is either done or counted as dropped, but for the last one or two: a frame lost after
    # the last one the stage took leaves no gap in the numbers to count
    assert dropped > 0 and frames - 2 <= done + dropped <= frames, (done, dropped)
    assert "dropped (keep last" in logs["depth_peaks"]


def test_every_node_killed_in_turn_restarts_and_resumes(dds_environ, dds_env):
    """Issue 14's kill and restart: each node of the full graph in turn gets SIGKILL mid-replay and
    is started again; the others keep running, and the restarted node's output comes back."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from grape_yield_ros.ros import graph as G
    from grape_yield_ros.ros.replay import Recorder, Replayer, wait_for_graph

    out_of = {"ingest": "/grape/depth/filtered", "depth_peaks": "/grape/depth/filtered", "registration": "/grape/points",
              "detector": "/grape/detections", "snapping": "/grape/berries", "berry_model": "/grape/berries",
              "yield": "/grape/yield"}
    procs = _graph(dds_env)
    extra = []
    rclpy.init()
    try:
        rep = Replayer(BAG, rate=1.0, loop=True, period_s=0.5)
        rec = Recorder(None)
        ex = SingleThreadedExecutor()
        ex.add_node(rep)
        ex.add_node(rec)
        assert wait_for_graph(ex, rep, rec, timeout=90), "the graph did not come up"
        plan = list(G.NODES)
        state = {"i": 0, "phase": "warm", "t": time.monotonic(), "count": 0}
        resumed = {}

        def spin(timeout):
            ex.spin_once(timeout_sec=timeout)
            if state["i"] >= len(plan):
                return
            name = plan[state["i"]]
            n_out = len(rec.arrivals[out_of[name]])
            if state["phase"] == "warm" and n_out >= 2:
                procs[name].kill()
                procs[name].wait()
                extra.append(procs[name])
                procs.update(_graph(dds_env, [name]))
                state.update(phase="restarted", t=time.monotonic(), count=n_out)
            elif state["phase"] == "restarted" and n_out >= state["count"] + 2:
                resumed[name] = round(time.monotonic() - state["t"], 1)
                dead = {n: p.poll() for n, p in procs.items() if p.poll() is not None}
                assert not dead, (name, dead, {n: procs[n].stdout.read()[-3000:] for n in dead})
                state.update(i=state["i"] + 1, phase="next")
                for topic in rec.arrivals:          # the next node counts from here
                    rec.arrivals[topic].clear()
                state["phase"] = "warm"
            elif time.monotonic() - state["t"] > 60 and state["phase"] == "restarted":
                procs[name].kill()      # its own log says why
                raise AssertionError(f"{name} did not resume within 60 s; its log:\n"
                                     f"{procs[name].stdout.read()[-3000:]}")

        rep.run(spin=spin, stop=lambda: state["i"] >= len(plan) or rep.passes > 60)
    finally:
        rclpy.try_shutdown()
        codes, logs = _stop(procs)
    print("resumed after (s):", resumed)
    assert set(resumed) == set(G.NODES), resumed
    for n, log in logs.items():
        assert "Traceback" not in log, (n, log)


def test_soak_memory_stays_flat(dds_environ):
    """Issue 14's soak, in minutes: the full graph fed the sample in a loop at 5 Hz; resident memory
    of all its processes grows < 5 % after warm-up (`bench --soak` runs it for an hour)."""
    from grape_yield_ros.benchmarks.graph import soak

    r = soak(50, domain=dds_environ)
    print({k: v for k, v in r.items() if k != "rss"})
    assert len(r["rss"]) >= 40 and r["frames"] >= 150
    assert r["rss_growth_pct"] < 5.0, r["rss"]
    # how many frames a loaded machine answers at 5 Hz is a speed figure (the bench reports it); what
    # the soak asserts is that the graph never stalls: answers keep coming while frames go out
    assert r["frames"] - r["dropped"] >= 0.25 * r["frames"], r
    assert r["longest_gap_s"] is not None and r["longest_gap_s"] < 10.0, r
    from grape_yield_ros.benchmarks.graph import rss_curve

    curve = rss_curve(r["rss"], points=10)
    assert len(curve) == 10 and curve[0][0] < curve[-1][0] and all(mb > 100 for _, mb in curve)


def test_stop_has_a_node_that_ignores_ctrl_c_write_its_stacks_then_kills_it():
    from grape_yield_ros.ros import graph as G

    code = ("import signal, time\n"
            "from grape_yield_ros.ros.frame_node import dump_stacks_on_sigusr1\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "dump_stacks_on_sigusr1()\n"
            "def stuck_in_teardown():\n"
            "    time.sleep(60)\n"
            "print('up', flush=True)\n"
            "stuck_in_teardown()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert p.stdout.readline().strip() == "up"
    t0 = time.monotonic()
    codes = G.stop({"stuck": p}, timeout=1.0)
    assert codes == {"stuck": -9}
    assert time.monotonic() - t0 < 10
    log = p.stdout.read()
    assert "stuck_in_teardown" in log and "Current thread" in log, log


def test_a_teardown_that_hangs_writes_its_stacks_and_exits():
    code = ("import time\n"
            "from grape_yield_ros.ros import frame_node\n"
            "frame_node.TEARDOWN_LIMIT_S = 1.0\n"
            "def destroy_stuck_in_dds():\n"
            "    time.sleep(60)\n"
            "frame_node.quiet_teardown()\n"
            "destroy_stuck_in_dds()\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and time.monotonic() - t0 < 20
    assert "destroy_stuck_in_dds" in r.stderr, r.stderr


def test_ctrl_c_while_a_node_is_being_built_is_a_normal_stop(dds_env):
    # the context shut down under the constructor, as rclpy's SIGINT handler does: exit 0, no traceback
    code = ("import sys, rclpy\n"
            "from rclpy.node import Node\n"
            "from std_msgs.msg import String\n"
            "from grape_yield_ros.ros.frame_node import spin_node\n"
            "class Slow(Node):\n"
            "    def __init__(self):\n"
            "        super().__init__('slow_to_build')\n"
            "        rclpy.shutdown()\n"
            "        self.create_publisher(String, 'x', 1)\n"
            "sys.exit(spin_node(Slow))\n")
    r = subprocess.run([sys.executable, "-c", code], env=dds_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
