"""``grape-yield replay BAG``: publish a bag into the live graph; ``--record`` its outputs."""

from __future__ import annotations

NAME = "replay"
HELP = "publish a bag into the live ROS 2 graph (real time or --rate), optionally --record the /grape topics"


def add_arguments(p):
    p.add_argument("bag", metavar="BAG", help="rosbag2 directory or bare .mcap")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1: real time; 0: as fast as it goes)")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="start this many seconds into the bag")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="publish the captures S seconds apart (stamps moved with them) instead of the bag's spacing")
    p.add_argument("--loop", action="store_true", help="replay again and again (stamps keep moving forward)")
    p.add_argument("--record", metavar="OUT.mcap",
                   help="record every /grape topic until the replay ends and the graph has answered its last frame")
    p.add_argument("--wait", type=float, default=30.0, metavar="S",
                   help="wait this long for the graph to subscribe before publishing (default 30)")
    p.add_argument("--settle", type=float, default=15.0, metavar="S",
                   help="with --record: stop waiting for answers after this long without any (default 15)")
    p.add_argument("--discovery", type=float, default=2.0, metavar="S",
                   help="with --record: once the graph is up, wait this long more for discovery between its own "
                        "nodes before the first frame (default 2; more where the graph spans hosts)")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    p.add_argument("--params-file", metavar="YAML",
                   help="the graph's params file, for the colour/depth pairing tolerance of --record's frame count")


def run(args) -> int:
    import logging
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ..core.params import PipelineParams, load_params_file
    from ..errors import GrapeYieldError
    from ..ros.dds import apply_loopback_env
    from ..ros.replay import Recorder, Replayer, wait_for_graph

    log = logging.getLogger("grape-yield.replay")
    if args.rate < 0:
        raise GrapeYieldError(f"--rate must be >= 0, got {args.rate}")
    if args.loop and args.record:
        raise GrapeYieldError("--record needs a replay that ends: leave out --loop")
    apply_loopback_env()
    rclpy.init()
    rec = None
    try:
        ex = SingleThreadedExecutor()      # before the replayer (see ros.frame_node.spin_node)
        rep = Replayer(args.bag, rate=args.rate, start=args.start, loop=args.loop, clock=not args.no_clock,
                       period_s=args.period)
        ex.add_node(rep)
        if args.record:
            rec = Recorder(args.record)
            ex.add_node(rec)
        log.info("%s: profile %s, %d messages", args.bag, rep.profile.name, len(rep.msgs))
        if not wait_for_graph(ex, rep, rec, args.wait, settle=args.discovery if rec is not None else 0.3):
            log.warning("the graph did not come up within %.0f s (no ingest node on %s%s): publishing anyway",
                        args.wait, rep.profile.depth, "" if rec is None else ", or no berry_model and yield")
        expected = rep.frame_stamps(load_params_file(args.params_file).ingest.pair_tolerance_ms if args.params_file
                                    else PipelineParams.defaults().ingest.pair_tolerance_ms) if rec is not None else []
        t0 = time.monotonic()
        n = rep.run(spin=lambda t: ex.spin_once(timeout_sec=t))
        log.info("published %d messages in %.1f s (%d pass(es))", n, time.monotonic() - t0, rep.passes)
        if rec is not None:
            rec.last_msg = time.monotonic()
            last = max(expected) if expected else None
            while last is not None and last not in rec.answered and time.monotonic() - rec.last_msg < args.settle:
                ex.spin_once(timeout_sec=0.05)
            t_more = time.monotonic() + 0.5   # the other topics of the last frame
            while time.monotonic() < t_more:
                ex.spin_once(timeout_sec=0.05)
            missing = [s for s in expected if s not in rec.answered]
            rec.close()
            log.info("recorded %s -> %s; %d of %d frames answered on /grape/yield", 
                     ", ".join(f"{t.rsplit('/grape/', 1)[-1]} {c}" for t, c in rec.counts.items()), args.record,
                     len(expected) - len(missing), len(expected))
            rec = None
    except KeyboardInterrupt:
        pass
    finally:
        if rec is not None:
            rec.close()
        rclpy.try_shutdown()
    return 0
