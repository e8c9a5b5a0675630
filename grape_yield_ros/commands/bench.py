"""``grape-yield bench``: the benchmark suite (contract section 5)."""

NAME = "bench"
HELP = "run the benchmarks: each figure beside its anchor measured in the same process (a ratio)"


def add_arguments(p):
    p.add_argument("--quick", action="store_true", help="fewer repeats: the whole suite in under a minute")
    p.add_argument("--json", metavar="OUT.json", help="also write the figures as a JSON list")
    p.add_argument("--plot", metavar="OUT.png",
                   help="also draw the scaling curves (the scaling_* figures: ms against the berries in a frame, "
                        "and against the image's megapixels; log-log, one line per stage, min..max bars, the "
                        "machine in the title) into this PNG, written atomically; only where given (--json "
                        "writes no plot). Exit status 1 where --only leaves no scaling curve to draw")
    p.add_argument("--only", nargs="+", metavar="NAME", default=None,
                   help="only these figures (exact names or shell patterns such as 'registration*')")
    p.add_argument("--soak", nargs="?", type=float, const=3600.0, default=None, metavar="S",
                   help="also the soak: the full graph fed the sample in a loop for S seconds (default an hour), "
                        "resident memory and latency percentiles")
    p.add_argument("--threads", type=int, default=None,
                   help="cap thread pools at this many (default and maximum: the usable cores)")


def run(args) -> int:
    import json
    import os
    import sys

    from .. import benchmarks

    n = benchmarks.limit_threads(args.threads)
    print(f"# {benchmarks.machine()}; thread pools capped at {n}", file=sys.stderr)
    figs = benchmarks.run(quick=args.quick, only=args.only, log=lambda m: print(m, file=sys.stderr))
    if args.soak:
        from ..benchmarks.graph import soak_figures
        print(f"soak: {args.soak:.0f} s ...", file=sys.stderr)
        figs += soak_figures(args.soak)
    print(benchmarks.format_table(figs))
    if args.json:
        tmp = f"{args.json}.tmp"
        with open(tmp, "w") as fh:
            json.dump(figs, fh, indent=1)
            fh.write("\n")
        os.replace(tmp, args.json)
    if args.only and not figs:
        print(f"no figure matched --only {' '.join(args.only)}", file=sys.stderr)
        return 1
    if args.plot:
        from ..benchmarks.plot import write_scaling_plot

        if not write_scaling_plot(args.plot, figs):
            print(f"--plot {args.plot}: no scaling curve point among the figures (run the scaling module: "
                  f"--only 'scaling*')", file=sys.stderr)
            return 1
        print(f"plot: {args.plot}", file=sys.stderr)
    return 0
