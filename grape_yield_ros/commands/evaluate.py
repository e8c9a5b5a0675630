"""``grape-yield evaluate OUT TRUTH.json``: score a ``process`` output against simulator truth."""

NAME = "evaluate"
HELP = "precision, recall and count R^2 of a process output against a simulator truth file"


def add_arguments(p):
    p.add_argument("out", metavar="OUT", help="output directory of `grape-yield process`")
    p.add_argument("truth", nargs="+", metavar="TRUTH", help="OUT.truth.json of each bag, in the order processed")
    p.add_argument("--min-visible", type=float, default=0.3, help="count berries at least this visible in colour")
    p.add_argument("--json", metavar="FILE", help="write the scores here")


def run(args) -> int:
    import json

    from ..evaluate import evaluate, summarise, FrameScore

    offset = 0
    results = []
    for t in args.truth:
        r = evaluate(args.out, t, frame_offset=offset, min_visible=args.min_visible)
        offset += len(json.loads(open(t).read())["frames"])
        results.append(r)
    scores = [FrameScore(**s) for r in results for s in r["per_frame"]]
    total = summarise(scores)
    for r in results:
        print(f"{r['truth']}: {r['frames']} frames, precision {r['precision']:.3f}, recall {r['recall']:.3f}, "
              f"R2(fit) {r['r2_fit_tp_vs_counted']:.3f}, max FP/frame {r['max_fp_per_frame']}")
    print(f"all: {total['frames']} frames, {total['counted']} counted berries, TP {total['tp']}, FP {total['fp']}, "
          f"precision {total['precision']:.3f}, recall {total['recall']:.3f}, "
          f"R2(fit) {total['r2_fit_tp_vs_counted']:.3f}, R2(1:1) {total['r2_identity_detected_vs_counted']:.3f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"bags": results, "total": total}, fh, indent=2)
    return 0
