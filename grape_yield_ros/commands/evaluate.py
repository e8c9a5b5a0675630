"""``grape-yield evaluate OUT TRUTH.json``: score a ``process`` output against simulator truth."""

NAME = "evaluate"
HELP = "precision, recall and count R^2 of a process output against a simulator truth file"


def add_arguments(p):
    p.add_argument("out", metavar="OUT", help="output directory of `grape-yield process`, or of `grape-yield detect` "
                                              "with --boxes")
    p.add_argument("truth", nargs="*", metavar="TRUTH", help="OUT.truth.json of each bag, in the order processed")
    p.add_argument("--boxes", action="store_true",
                   help="score OUT/detections.csv of `detect` against each image's YOLO label file "
                        "(.../images/X.jpg -> .../labels/X.txt): precision, recall at --conf, AP50")
    p.add_argument("--conf", type=float, default=0.25, help="--boxes: score threshold for precision and recall")
    p.add_argument("--iou", type=float, default=0.5, help="--boxes: IoU a true positive needs")
    p.add_argument("--min-visible", type=float, default=0.3, help="count berries at least this visible in colour")
    p.add_argument("--prior-mm", type=float, default=7.0,
                   help="the constant radius the sizes are compared with (berry.prior_radius_mm)")
    p.add_argument("--json", metavar="FILE", help="write the scores here")


def run(args) -> int:
    import json
    from pathlib import Path

    from ..errors import GrapeYieldError
    from ..evaluate import FrameScore, evaluate, summarise, summarise_sizes

    if args.boxes:
        from ..evaluate_boxes import evaluate_detections

        r = evaluate_detections(Path(args.out) / "detections.csv", conf=args.conf, iou=args.iou)
        print(f"{r['images']} images, {r['labels']} labelled berries: precision {r['precision']:.3f}, "
              f"recall {r['recall']:.3f} at score >= {r['conf']}, AP50 {r['ap50']:.3f}")
        if args.json:
            Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
        return 0
    if not args.truth:
        raise GrapeYieldError("evaluate needs the TRUTH files of the bags (or --boxes for a detect output)")

    offset = 0
    results = []
    for t in args.truth:
        r = evaluate(args.out, t, frame_offset=offset, min_visible=args.min_visible, prior_mm=args.prior_mm)
        offset += len(json.loads(open(t).read())["frames"])
        results.append(r)
    scores = [FrameScore(**s) for r in results for s in r["per_frame"]]
    total = summarise(scores)
    total["sizes"] = summarise_sizes([s for r in results for s in r["size_records"]], args.prior_mm)
    for r in results:
        d = r["distinct"]
        print(f"{r['truth']}: {r['frames']} frames, precision {r['precision']:.3f}, recall {r['recall']:.3f}, "
              f"R2(fit) {r['r2_fit_tp_vs_counted']:.3f}, max FP/frame {r['max_fp_per_frame']}; distinct berries "
              f"{d['berries']} in {d['bunches']} bunch(es) (truth: {d['truth_berries']} counted in {d['truth_scenes']} "
              f"scene(s); frames' sum {d['frames_sum']})")
    print(f"all: {total['frames']} frames, {total['counted']} counted berries, TP {total['tp']}, FP {total['fp']}, "
          f"precision {total['precision']:.3f}, recall {total['recall']:.3f}, "
          f"R2(fit) {total['r2_fit_tp_vs_counted']:.3f}, R2(1:1) {total['r2_identity_detected_vs_counted']:.3f}")
    z = total["sizes"]
    if z["berries"]:
        print(f"sizes of {z['berries']} TPs: radius MAE {z['radius_mae_mm']:.3f} mm, bias {z['radius_bias_pct']:+.1f} %, "
              f"smallest tenth MAE {z['smallest_tenth_mae_mm']:.2f} mm, frame volume error median "
              f"{z['volume_err_pct_median']:.1f} % (max {z['volume_err_pct_max']:.1f} %), centre error median "
              f"{z['centre_err_mm_median']:.2f} mm; constant {z['prior_mm']:g} mm: MAE {z['prior_radius_mae_mm']:.3f} mm, "
              f"bias {z['prior_radius_bias_pct']:+.1f} %, smallest tenth {z['prior_smallest_tenth_mae_mm']:.2f} mm, "
              f"volume error median {z['prior_volume_err_pct_median']:.1f} %")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"bags": results, "total": total}, fh, indent=2)
    return 0
