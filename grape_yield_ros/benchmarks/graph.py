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

from . import _num, figure, machine

NAMES = ("graph_latency_p95_ms", "graph_full_latency_p95_ms", "graph_full_dropped_frames")
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"
PERIOD_S = 0.2   # 5 Hz


def _percentile(x, q):
    import numpy as np

    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def run_graph(detector: str, cloud: bool, extra_params: list[str], passes: int, executor: str | None = None,
              log_to=None, warmup: int = 1, soak_s: float | None = None, domain: int | None = None) -> dict:
    """Start the graph (one process per node, or with ``executor`` all in one process on that
    executor), replay the re-timed sample ``warmup + passes`` times, return the latencies (ms) and
    the frames that got no answer, of the last ``passes``. ``soak_s``: replay for that long
    instead (``passes`` ignored), and sample the graph's resident memory (all its processes) once
    a second: ``rss`` [(seconds since the start, bytes)]. ``domain``: the ROS_DOMAIN_ID (default one
    of 150..229 from this process's id; the tests pass the one they hold)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message

    from ..resources import config_file
    from ..ros import graph as G
    from ..ros.dds import loopback_env
    from ..ros.frame_node import freeze_startup_objects
    from ..ros.replay import Recorder, Replayer, wait_for_graph

    domain = 150 + os.getpid() % 80 if domain is None else int(domain)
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
        if not wait_for_graph(ex, rep, rec, timeout=90, settle=1.0):
            from ..errors import GrapeYieldError
            raise GrapeYieldError(f"the graph did not come up in 90 s (node exit codes: "
                                  f"{ {n: p.poll() for n, p in procs.items()} })")
        # the harness' own garbage collections would delay the stamps it takes (as the graph's nodes do)
        freeze_startup_objects()
        n_frames = len(rep.frame_stamps())
        rss = []
        t_start = time.monotonic()

        def spin(t):
            ex.spin_once(timeout_sec=t)
            now = time.monotonic() - t_start
            if soak_s is not None and (not rss or now - rss[-1][0] >= 1.0):
                rss.append((now, _rss(procs)))
        if soak_s is None:
            total = warmup + passes
            rep.run(spin=spin, stop=lambda: rep.passes >= total)
        else:
            rep.run(spin=spin, stop=lambda: time.monotonic() - t_start >= soak_s)
            total = rep.passes + 1
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and len(recv) < n_frames * total:
            ex.spin_once(timeout_sec=0.05)
        # the warm-up passes (JIT compilation, ONNX sessions, first allocations) are not counted; nor
        # are the depth images without a colour partner (no frame, no answer)
        frames = sorted(s + k * rep.length_ns for s in rep.frame_stamps() for k in range(total))
        measured = frames[n_frames * warmup:]
        lat = [1e3 * (recv[s] - sent[s]) for s in measured if s in recv and s in sent]
        gap = None
        if soak_s is not None:   # the last pass may have stopped part way
            measured = [s for s in measured if s in sent]
            lat = [1e3 * (recv[s] - sent[s]) for s in measured if s in recv]
            # the longest wait for an answer while the measured frames went out: a stalled graph
            # shows here however slow or fast the machine is
            if measured:
                marks = sorted([sent[measured[0]], sent[measured[-1]], *(recv[s] for s in measured if s in recv)])
                gap = max(b - a for a, b in zip(marks, marks[1:]))
        return {"latency_ms": lat, "frames": len(measured), "answered": len(lat), "dropped": len(measured) - len(lat),
                "warmup_ms": [1e3 * (recv[s] - sent[s]) for s in frames[:n_frames * warmup] if s in recv],
                "rss": rss, "longest_gap_s": gap}
    finally:
        rclpy.try_shutdown(context=ctx)
        G.stop(procs)
        out.close()


def _rss(procs) -> int:
    """Resident memory of the graph's processes and their children, bytes."""
    import psutil

    total = 0
    for p in procs.values():
        try:
            pp = psutil.Process(p.pid)
            total += pp.memory_info().rss + sum(c.memory_info().rss for c in pp.children(recursive=True))
        except psutil.Error:
            pass
    return total


def rss_growth(rss, warmup_fraction: float = 0.25) -> float:
    """Growth of resident memory after warm-up, percent: the mean of the last tenth of the samples
    against the mean of the tenth that follows the warm-up."""
    import numpy as np

    v = np.array([b for _, b in rss], float)
    if v.size < 20:
        return float("nan")
    k = max(2, v.size // 10)
    w = int(v.size * warmup_fraction)
    base = v[w:w + k].mean()
    return float(100.0 * (v[-k:].mean() - base) / base)


def soak(seconds: float, log_to=None, domain: int | None = None) -> dict:
    """The full graph (a process per node) fed the re-timed sample in a loop for ``seconds``:
    latency percentiles and resident memory growth after warm-up."""
    r = run_graph("fused", True, [], 0, soak_s=seconds, log_to=log_to, warmup=2, domain=domain)
    lat = r["latency_ms"]
    pct = {f"p{q}_ms": _num(_percentile(lat, q)) for q in (50, 95, 99)} if lat else {}
    return {"seconds": seconds, "frames": r["frames"], "dropped": r["dropped"], **pct,
            "rss_start_mb": _num(r["rss"][0][1] / 2**20) if r["rss"] else None,
            "rss_end_mb": _num(r["rss"][-1][1] / 2**20) if r["rss"] else None,
            "rss_growth_pct": _num(rss_growth(r["rss"])), "rss": r["rss"],
            "longest_gap_s": _num(r["longest_gap_s"]) if r["longest_gap_s"] is not None else None}


def rss_curve(rss, points: int = 60) -> list[list[float]]:
    """The memory curve of a soak, [seconds, MB], thinned to at most ``points`` samples (first and
    last kept)."""
    import numpy as np

    if not rss:
        return []
    idx = sorted(set(np.linspace(0, len(rss) - 1, min(points, len(rss))).round().astype(int)))
    return [[round(rss[i][0], 1), round(rss[i][1] / 2**20, 1)] for i in idx]


def soak_figures(seconds: float) -> list[dict]:
    """``bench --soak``: ``graph_soak_rss_growth_pct`` and ``graph_soak_p95_ms``."""
    r = soak(seconds)
    m = machine()
    note = (f"full graph, a process per node, the note10 sample at {1 / PERIOD_S:.0f} Hz in a loop for "
            f"{seconds:.0f} s: {r['frames']} frames, {r['dropped']} without an answer")
    return [figure("graph_soak_rss_growth_pct", r["rss_growth_pct"], "%", "—", machine=m,
                   rss_start_mb=r["rss_start_mb"], rss_end_mb=r["rss_end_mb"], rss_curve_mb=rss_curve(r["rss"]),
                   note=note + "; resident memory of all the graph's processes, the last tenth of the samples "
                   "against the tenth after warm-up; rss_curve_mb: [seconds, MB] at most 60 points"),
            figure("graph_soak_p95_ms", r.get("p95_ms", float("nan")), "ms", "—", machine=m, p50_ms=r.get("p50_ms"),
                   p99_ms=r.get("p99_ms"), dropped_frames=r["dropped"], frames=r["frames"],
                   longest_gap_s=r["longest_gap_s"], note=note)]


def figures(quick: bool) -> list[dict]:
    if not SAMPLE.is_file():
        return []
    passes = 1 if quick else 6
    depth = run_graph("peaks", False, ["-p", "sizing.method:=prior"], passes, executor="single")
    m = machine()
    note = f"note10 sample re-timed to {1 / PERIOD_S:.0f} Hz, depth image published -> /grape/berries received"

    def med(x):
        return _num(statistics.median(x)) if x else None
    figs = [figure("graph_latency_p95_ms", _percentile(depth["latency_ms"], 95), "ms", "—", machine=m,
                   median_ms=med(depth["latency_ms"]), dropped_frames=depth["dropped"], frames=depth["frames"],
                   note="depth path (ingest, depth_peaks, snapping with detector peaks, berry_model with the prior "
                        "radius, yield), one process, single-threaded executor; " + note)]
    if quick:    # the full path (seven processes to start) is left out of --quick
        return figs
    full = run_graph("fused", True, [], passes, warmup=2)
    return figs + [
        figure("graph_full_latency_p95_ms", _percentile(full["latency_ms"], 95), "ms", "—", machine=m,
               median_ms=med(full["latency_ms"]), dropped_frames=full["dropped"], frames=full["frames"],
               note="full path (every node, detector fused, colour sizing, cloud), one process per node; " + note),
        figure("graph_full_dropped_frames", full["dropped"], "frames", "—", machine=m, frames=full["frames"],
               note=f"full path: input frames without /grape/berries, of {full['frames']}; " + note),
    ]

