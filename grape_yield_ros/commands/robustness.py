"""``grape-yield robustness``: the depth stage over every simulator sensor variant x profile."""

NAME = "robustness"
HELP = ("score the depth stage on simulated bags of every ToF sensor variant x profile, on seeds never "
        "tuned on: precision, recall, count R^2, false berries per vine frame, recall by range and visibility")


def add_arguments(p):
    import os

    p.add_argument("--json", metavar="OUT.json", help="also write the matrix as JSON")
    p.add_argument("--variants", nargs="+", metavar="NAME",
                   help="sensor variants (default: all, held-out ones included; `random` draws each frame's sensor)")
    p.add_argument("--profiles", nargs="+", choices=("note10", "azure_kinect", "azure_kinect_wfov"),
                   default=["note10", "azure_kinect", "azure_kinect_wfov"],
                   help="sensors (default: all): azure_kinect is its NFOV unbinned mode, azure_kinect_wfov its "
                        "WFOV 2x2 binned mode")
    p.add_argument("--seeds", type=int, nargs="+", metavar="S", help="field seeds (default: the report seeds)")
    p.add_argument("--vine-seeds", type=int, nargs="+", metavar="S", help="vine seeds (default: the report seeds)")
    p.add_argument("--frames", type=int, default=10, help="field frames per seed (default 10: 30 per cell)")
    p.add_argument("--vine-frames", type=int, default=10, help="vine frames per seed (0: none)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default: 2, or 1 on a 1-core machine)")
    p.add_argument("--cache", metavar="DIR",
                   help="keep the simulated bags here and reuse them on a rerun (default: a temporary directory)")
    p.add_argument("--params-file", metavar="YAML", help="ROS --params-file with stage parameters")


def run(args) -> int:
    import logging
    import sys
    import tempfile

    from ..errors import ParameterError
    from ..robustness import REPORT_FIELD_SEEDS, REPORT_VINE_SEEDS, format_table, run_matrix, write_json
    from ..sim.sensor import VARIANTS
    from .progress import Progress

    variants = args.variants or list(VARIANTS) + ["random"]
    for v in variants:
        if v not in VARIANTS and v != "random":
            raise ParameterError("variants", v, ", ".join(list(VARIANTS) + ["random"]))
    if args.frames < 1 or args.vine_frames < 0 or args.workers < 1:
        raise ParameterError("frames/vine-frames/workers", (args.frames, args.vine_frames, args.workers),
                             "frames >= 1, vine-frames >= 0, workers >= 1")
    log = logging.getLogger("grape-yield.robustness")
    tmp = None
    cache = args.cache
    if cache is None:
        tmp = tempfile.TemporaryDirectory(prefix="grape_yield_robustness_")
        cache = tmp.name
    n_jobs = len(variants) * len(args.profiles) * (len(args.seeds or REPORT_FIELD_SEEDS)
                                                     + (len(args.vine_seeds or REPORT_VINE_SEEDS)
                                                        if args.vine_frames else 0))
    bar = Progress(n_jobs, "bags", stream=sys.stderr)
    log.info("%d variants x %d profiles: %d bags (cache %s)", len(variants), len(args.profiles), n_jobs, cache)
    try:
        report = run_matrix(variants, args.profiles, field_seeds=tuple(args.seeds or REPORT_FIELD_SEEDS),
                            vine_seeds=tuple(args.vine_seeds or REPORT_VINE_SEEDS), frames=args.frames,
                            vine_frames=args.vine_frames, cache_dir=cache, workers=args.workers,
                            params_file=args.params_file,
                            progress=lambda i, n, job: bar.step(f"{job.variant}/{job.profile}/{job.scene}"))
    finally:
        bar.close()
        if tmp is not None:
            tmp.cleanup()
    print(format_table(report))
    if args.json:
        write_json(report, args.json)
        log.info("wrote %s", args.json)
    return 0
