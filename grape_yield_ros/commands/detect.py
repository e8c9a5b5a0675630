"""``grape-yield detect IMAGE... -o OUT``: colour-only berry and bunch detection (contract section 4),
for people without a depth camera. Each image is looked at over several scales, tiled at native
resolution with overlap (:meth:`~grape_yield_ros.core.yolo.YoloDetector.detect_pyramid`)."""

NAME = "detect"
HELP = "colour-only YOLO berry/bunch detection on photos: OUT/detections.csv (image,u,v,w,h,score,class)"


def add_arguments(p):
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files, or folders of them (searched recursively)")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="output directory")
    p.add_argument("--model", metavar="ONNX", help="YOLO model (default: yolo.model_path, else the shipped one)")
    p.add_argument("--conf", type=float, metavar="T", help="score threshold (default: yolo.conf_threshold)")
    p.add_argument("--params-file", metavar="YAML", help="ROS --params-file with the yolo.* parameters")
    p.add_argument("--single-scale", action="store_true",
                   help="one pass over the whole image at the model's input size (no tiles, no scales)")
    p.add_argument("--overlays", action="store_true", help="also write OUT/overlays/<image>.png with the boxes drawn")


def draw_overlay(img, det):
    """A copy of ``img`` with berry boxes (white cross and box) and bunch boxes (magenta) drawn."""
    import cv2

    out = img.copy()
    t = max(1, round(max(img.shape[:2]) / 1000))
    for (x0, y0, x1, y1), c, s in zip(det.xyxy, det.cls, det.score):
        name = det.names[int(c)]
        col = (255, 0, 255) if name == "bunch" else (255, 255, 255)
        cv2.rectangle(out, (int(x0), int(y0)), (int(x1), int(y1)), col, t)
        if name != "bunch":
            cx, cy = int((x0 + x1) / 2), int((y0 + y1) / 2)
            cv2.drawMarker(out, (cx, cy), col, cv2.MARKER_CROSS, max(6, int((x1 - x0) / 3)), t)
    return out


def run(args) -> int:
    import csv
    import logging
    import os
    import sys
    import time
    from pathlib import Path

    import cv2

    from ..core.image import image_files
    from ..core.params import PipelineParams, load_params_file
    from ..core.yolo import YoloDetector
    from .progress import Progress

    log = logging.getLogger("grape-yield.detect")
    params = load_params_file(args.params_file) if args.params_file else PipelineParams.defaults()
    changes = {}
    if args.model:
        changes["yolo.model_path"] = args.model
    if args.conf is not None:
        changes["yolo.conf_threshold"] = args.conf
    if changes:
        params = params.replace(**changes)
    files = image_files(args.images)
    detector = YoloDetector(params.yolo)
    log.info("model %s (input %d, classes %s, learnt berry size %.0f px); %d images", detector.path,
             detector.imgsz, ", ".join(detector.names), detector.berry_px, len(files))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.overlays:
        (out / "overlays").mkdir(exist_ok=True)
    tmp = out / ".detections.csv.tmp"
    failed, n_boxes = 0, 0
    progress = Progress(len(files), "images", stream=sys.stderr)
    t0 = time.perf_counter()
    try:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", "u", "v", "w", "h", "score", "class"])
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    log.error("%s: not an image OpenCV can read; skipped", f)
                    failed += 1
                    progress.step("unreadable")
                    continue
                det = detector.run(img) if args.single_scale else detector.detect_pyramid(img)
                for (x0, y0, x1, y1), c, s in zip(det.xyxy, det.cls, det.score):
                    w.writerow([str(f), f"{(x0 + x1) / 2:.2f}", f"{(y0 + y1) / 2:.2f}", f"{x1 - x0:.2f}",
                                f"{y1 - y0:.2f}", f"{s:.4f}", det.names[int(c)]])
                n_boxes += len(det)
                if args.overlays:
                    cv2.imwrite(str(out / "overlays" / (f.stem + ".png")), draw_overlay(img, det))
                progress.step(f"{f.name}: {len(det.of_class('berry'))} berries")
        os.replace(tmp, out / "detections.csv")
    finally:
        progress.close()
        if tmp.exists():
            tmp.unlink()
    print(f"{len(files) - failed} images, {n_boxes} boxes in {time.perf_counter() - t0:.1f} s -> "
          f"{out / 'detections.csv'}" + (f" ({failed} unreadable)" if failed else ""))
    return 1 if failed else 0
