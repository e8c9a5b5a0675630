"""``graph_latency_p95_ms`` and the full graph at 5 Hz: the node graph over DDS (loopback, a domain
of its own), fed by the replayer from this process.

The note10 sample's captures are re-timed to 5 Hz (``PERIOD_S`` apart, each capture's messages
keeping their offsets, stamps moved with them) and looped; the first pass(es) warm up and are not
counted. Latency: the wall time from publishing a capture's depth image (its colour went out
before it) to receiving its ``/grape/berries``. Two graphs:

* the **depth path** (``graph_latency_p95_ms``): ingest -> depth_peaks -> snapping (detector
  ``peaks``) -> berry_model (the paper's spheres of the prior radius, eq. 9-10) -> yield, in one
  process on the single-threaded executor (``graph``'s default);
* the **full path** (``graph_full_latency_p95_ms``, ``graph_full_dropped_frames``): every node,
  detector ``fused``, colour sizing, the coloured cloud, one process per node (``--processes``):
  two cores share the stages.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import time
from pathlib import Path

from . import figure, machine

NAMES = ("graph_latency_p95_ms", "graph_full_latency_p95_ms", "graph_full_dropped_frames")
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"
PERIOD_S = 0.2   # 5 Hz


def _percentile(x, q):
    import numpy as np

    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def run_graph(detector: str, cloud: bool, extra_params: list[str], passes: int, executor: str | None = None,
              log_to=None, warmup: int = 1) -> dict:
    """Start the graph (one process per node, or with ``executor`` all in one process on that
    executor), replay the re-timed sample ``warmup + passes`` times, return the latencies (ms) and
    the frames that got no answer, of the last ``passes``."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message

    from ..resources import config_file
    from ..ros import graph as G
    from ..ros.dds import loopback_env
    from ..ros.replay import Recorder, Replayer

    domain = 150 + os.getpid() % 80
    env = {**os.environ, **loopback_env(domain)}
    args = G.ros_args("note10", str(config_file("note10.yaml")), detector, extra_params)
    out = open(log_to or os.devnull, "w")
    if executor is None:
        procs = G.spawn(G.node_names(detector, cloud), args, env=env, stdout=out, stderr=subprocess.STDOUT)
    else:
        import sys
        cmd = [sys.executable, "-m", "grape_yield_ros.cli", "graph", "--executor", executor, "--detector", detector,
               "--params-file", str(config_file("note10.yaml"))] + ([] if cloud else ["--no-cloud"])
        cmd += ["--param" if a == "-p" else a for a in extra_params]
        procs = {"graph": subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)}
    os.environ.update(loopback_env(domain))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    sent = {}

    def on_publish(topic, msgtype, data):
        if topic == depth_topic:
            m = deserialize_message(data, depth_cls)
            sent[m.header.stamp.sec * 10**9 + m.header.stamp.nanosec] = time.perf_counter()
    try:
        rep = Replayer(SAMPLE, rate=1.0, loop=True, clock=False, period_s=PERIOD_S, on_publish=on_publish,
                       context=ctx)
        depth_topic, depth_cls = rep.profile.depth, rep.types.cls("sensor_msgs/msg/Image")
        rec = Recorder(None, context=ctx)
        recv = rec.arrivals["/grape/berries"]
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(rep)
        ex.add_node(rec)
        t_end = time.monotonic() + 90
        while not (rec.graph_up() and rep.count_subscribers(depth_topic)) and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        if not (rec.graph_up() and rep.count_subscribers(depth_topic)):
            from ..errors import GrapeYieldError
            raise GrapeYieldError(f"the graph did not come up in 90 s (node exit codes: "
                                  f"{ {n: p.poll() for n, p in procs.items()} })")
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        n_frames = len(rep.frame_stamps())
        total = warmup + passes
        rep.run(spin=lambda t: ex.spin_once(timeout_sec=t), stop=lambda: rep.passes >= total)
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and len(recv) < n_frames * total:
            ex.spin_once(timeout_sec=0.05)
        # the warm-up passes (JIT compilation, ONNX sessions, first allocations) are not counted; nor
        # are the depth images without a colour partner (no frame, no answer)
        frames = sorted(s + k * rep.length_ns for s in rep.frame_stamps() for k in range(total))
        measured = frames[n_frames * warmup:]
        lat = [1e3 * (recv[s] - sent[s]) for s in measured if s in recv and s in sent]
        return {"latency_ms": lat, "frames": len(measured), "answered": len(lat), "dropped": len(measured) - len(lat),
                "warmup_ms": [1e3 * (recv[s] - sent[s]) for s in frames[:n_frames * warmup] if s in recv]}
    finally:
        rclpy.try_shutdown(context=ctx)
        G.stop(procs)


def figures(quick: bool) -> list[dict]:
    if not SAMPLE.is_file():
        return []
    passes = 2 if quick else 6
    depth = run_graph("peaks", False, ["-p", "sizing.method:=prior"], passes, executor="single")
    full = run_graph("fused", True, [], passes, warmup=2)
    m = machine()
    note = f"note10 sample re-timed to {1 / PERIOD_S:.0f} Hz, depth image published -> /grape/berries received"

    def med(x):
        return _num(statistics.median(x)) if x else None
    return [
        figure("graph_latency_p95_ms", _percentile(depth["latency_ms"], 95), "ms", "—", machine=m,
               median_ms=med(depth["latency_ms"]), dropped_frames=depth["dropped"], frames=depth["frames"],
               note="depth path (ingest, depth_peaks, snapping with detector peaks, berry_model with the prior "
                    "radius, yield), one process, single-threaded executor; " + note),
        figure("graph_full_latency_p95_ms", _percentile(full["latency_ms"], 95), "ms", "—", machine=m,
               median_ms=med(full["latency_ms"]), dropped_frames=full["dropped"], frames=full["frames"],
               note="full path (every node, detector fused, colour sizing, cloud), one process per node; " + note),
        figure("graph_full_dropped_frames", full["dropped"], "frames", "—", machine=m, frames=full["frames"],
               note=f"full path: input frames without /grape/berries, of {full['frames']}; " + note),
    ]


def _num(x):
    return float(f"{float(x):.4g}")
