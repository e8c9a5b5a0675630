"""``grape-yield graph``: run the node graph, in this process or one process per node."""

from __future__ import annotations

NAME = "graph"
HELP = "run the ROS 2 node graph (ingest -> depth_peaks, registration, detector -> snapping -> berry_model -> yield)"


def add_arguments(p):
    p.add_argument("--profile", choices=("note10", "azure_kinect"), default="note10",
                   help="the sensor profile whose topics the ingest node listens to (default note10)")
    p.add_argument("--params-file", metavar="YAML",
                   help="ROS --params-file for every node (default: config/<profile>.yaml)")
    p.add_argument("--calibration", metavar="YAML",
                   help="calibration from `calibrate` for the ingest node; wins over camera_info and /tf_static")
    p.add_argument("--detector", choices=("fused", "yolo", "peaks"), default="fused",
                   help="as for process: fused (default), yolo, or peaks (no detector node)")
    p.add_argument("--processes", action="store_true", help="one process per node instead of one for all")
    p.add_argument("--executor", choices=("single", "multi"), default="single",
                   help="executor of the one-process graph (default single; the README compares them)")
    p.add_argument("--no-cloud", action="store_true", help="leave the registration node (the coloured cloud) out")
    p.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="also serve the /grape topics to Foxglove over its WebSocket protocol (default port 8765)")
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address the Foxglove server binds to (default 127.0.0.1: this machine only)")
    p.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="set one parameter on every node, after the params file (repeatable)")
    p.add_argument("--nodes", nargs="+", metavar="NODE", help="run only these nodes (default: all the detector needs)")


def run(args) -> int:
    import logging
    import time

    from ..errors import GrapeYieldError
    from ..resources import config_file
    from ..ros import graph as G

    log = logging.getLogger("grape-yield.graph")
    params_file = args.params_file or str(config_file(f"{args.profile}.yaml"))
    names = args.nodes or G.node_names(args.detector, cloud=not args.no_cloud)
    bad = [n for n in names if n not in G.NODES]
    if bad:
        raise GrapeYieldError(f"unknown node(s) {bad}; the graph's nodes are {list(G.NODES)}")
    bad = [x for x in args.param if ":=" not in x]
    if bad:
        raise GrapeYieldError(f"--param wants NAME:=VALUE, got {bad}")
    params = [a for x in args.param for a in ("-p", x)]
    if args.calibration:
        params += ["-p", f"calibration_file:={args.calibration}"]
    ros_args = G.ros_args(args.profile, params_file, args.detector, params)
    log.info("nodes %s, params %s, %s", " ".join(names), params_file,
             "one process per node" if args.processes else f"one process, {args.executor} executor")
    extra = []
    if args.foxglove is not None:
        from ..ros.foxglove_bridge import FoxgloveBridge
        extra.append(lambda: FoxgloveBridge(args.foxglove, args.foxglove_host))
    if not args.processes:
        return G.run_in_process(names, ros_args, args.executor, extra=extra,
                                ready=lambda nodes: log.info("graph up: %d nodes in namespace /grape", len(nodes)))
    procs = G.spawn(names, ros_args)
    if args.foxglove is not None:
        import os
        import subprocess
        import sys

        from ..ros.dds import loopback_env
        procs["foxglove_bridge"] = subprocess.Popen(
            [sys.executable, "-m", "grape_yield_ros.ros.foxglove_bridge", str(args.foxglove), args.foxglove_host],
            env={**loopback_env(), **os.environ})
    try:
        while True:
            for n, p in procs.items():
                if p.poll() is not None:
                    log.error("node %s exited with status %d: stopping the graph", n, p.returncode)
                    return 2 if p.returncode == 2 else 1
            time.sleep(0.5)
    except KeyboardInterrupt:
        return 0
    finally:
        G.stop(procs)
