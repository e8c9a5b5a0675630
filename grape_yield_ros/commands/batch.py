"""``grape-yield batch BAGS_OR_DIRS... -o OUT``: many bags through ``process`` on Dask (issue: a season)."""

from __future__ import annotations

NAME = "batch"
HELP = ("process many bags on Dask (a LocalCluster here, or --scheduler): OUT/<bag>/ as process writes it, "
        "OUT/season.csv, OUT/season.json, OUT/season.geojson; resumable")


def add_arguments(p):
    p.add_argument("inputs", nargs="+", metavar="BAG_OR_DIR", help=".mcap files, rosbag2 directories, or folders of them")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="output directory")
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=int, default=2, metavar="N",
                        help="LocalCluster worker processes, one thread each (default 2)")
    engine.add_argument("--scheduler", metavar="ADDR", help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--dashboard", nargs="?", const="127.0.0.1:8787", default=None, metavar="ADDR",
                   help="serve the LocalCluster's dashboard (default off; with no address 127.0.0.1:8787)")
    p.add_argument("--force", action="store_true", help="redo bags whose outputs are complete")
    p.add_argument("--blocks", metavar="CSV", help="bag,block rows naming each bag's block")
    p.add_argument("--block-polygons", metavar="GEOJSON",
                   help="blocks as GeoJSON polygons (property name): a bag's block holds most of its captures")
    # what process takes, passed on unchanged
    p.add_argument("--detector", choices=("fused", "yolo", "peaks"), default=None, help="as for process")
    p.add_argument("--params-file", metavar="YAML", help="as for process")
    p.add_argument("--calibration", metavar="YAML", help="as for process")
    p.add_argument("--sizing", choices=("colour", "hough", "depth", "grown", "prior"), help="as for process")
    p.add_argument("--no-mcap", action="store_true", help="as for process: no OUT/<bag>/output.mcap")
    p.add_argument("--report", action="store_true", help="as for process: OUT/<bag>/report.html")


def run(args) -> int:
    import logging
    import sys
    from pathlib import Path

    from ..batch import find_bags, run_batch
    from ..errors import GrapeYieldError
    from .progress import Progress

    log = logging.getLogger("grape-yield.batch")
    if args.workers < 1:
        raise GrapeYieldError(f"--workers must be at least 1, got {args.workers}")
    passed = []
    for opt in ("detector", "calibration", "sizing"):
        v = getattr(args, opt)
        if v is not None:
            passed += [f"--{opt}", str(Path(v).resolve()) if opt == "calibration" else v]
    passed += [f for f, on in (("--no-mcap", args.no_mcap), ("--report", args.report)) if on]
    n = len(find_bags(args.inputs))
    progress = Progress(n, "bags", stream=sys.stderr)
    try:
        doc = run_batch(args.inputs, args.out, workers=args.workers, scheduler=args.scheduler, force=args.force,
                        params_file=args.params_file, process_args=passed, blocks_csv=args.blocks, block_polygons=args.block_polygons,
                        dashboard=args.dashboard, progress=progress)
    finally:
        progress.close()
    t = doc["totals"]
    print(f"{t['bags']} bags ({t['failed']} failed), {t['frames']} frames, {t['berry_count']} berries, "
          f"{t['mass_g']} g in {len(doc['blocks'])} block(s); {doc['engine']['bags_processed']} processed in "
          f"{doc['engine']['seconds']} s -> {args.out}/season.json")
    for b in doc["bags"]:
        if b["status"] == "failed":
            log.error("failed: %s: %s", b["bag"], b["error"])
    return 1 if t["failed"] else 0
