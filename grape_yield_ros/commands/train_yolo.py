"""``grape-yield train-yolo DIR -o model.onnx``: YOLO training on a make-dataset directory and ONNX
export (paper s.4.2), offline, in the training extra."""

NAME = "train-yolo"
HELP = "train a berry/bunch YOLO on a make-dataset directory (ultralytics, offline) and export it to ONNX"


def add_arguments(p):
    p.add_argument("data", metavar="DIR", help="YOLO dataset directory with data.yaml (from make-dataset)")
    p.add_argument("-o", "--output", required=True, help="output .onnx")
    p.add_argument("--model", default="yolo11n.yaml",
                   help="architecture yaml to train from scratch (default yolo11n.yaml) or a .pt checkpoint "
                        "this project made (--checkpoint); never downloaded weights")
    p.add_argument("--epochs", type=int, default=20, help="paper: 20")
    p.add_argument("--batch", type=int, default=8, help="paper: 8")
    p.add_argument("--imgsz", type=int, default=640)
    p.add_argument("--hours", type=float, default=0.0, help="stop training after this many hours (0: no limit)")
    p.add_argument("--workers", type=int, default=2, help="data loader workers")
    p.add_argument("--device", default="cpu", help="cpu, or a CUDA device index such as 0")
    p.add_argument("--fraction", type=float, default=1.0, help="fraction of the training images to use")
    p.add_argument("--close-mosaic", type=int, default=10, metavar="N", help="last N epochs without mosaic")
    p.add_argument("--cache", action="store_true", help="keep the decoded training images in memory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hsv-h", type=float, default=0.015,
                   help="hue shift, a fraction of the hue circle (0.5: any hue; ultralytics' default 0.015)")
    p.add_argument("--hsv-s", type=float, default=0.7, help="saturation gain (ultralytics' default)")
    p.add_argument("--hsv-v", type=float, default=0.4, help="value gain (ultralytics' default)")
    p.add_argument("--bgr", type=float, default=0.0, help="chance of swapping the colour channels")
    p.add_argument("--checkpoint", metavar="PT", help="also keep the best torch checkpoint here")


def run(args) -> int:
    import logging
    import shlex
    import sys

    log = logging.getLogger("grape-yield.train-yolo")
    import importlib.util

    # found, not imported: ultralytics reads its settings directory once, at import, and
    # train_yolo gives it one of its own first
    missing = [m for m in ("torch", "ultralytics", "onnx") if importlib.util.find_spec(m) is None]
    if missing:
        log.error("train-yolo needs the training extra (pip install -e '.[train]'); missing: %s", ", ".join(missing))
        return 2
    from ..train.yolo import YoloTrainOptions, train_yolo

    opts = YoloTrainOptions(model=args.model, epochs=args.epochs, batch=args.batch, imgsz=args.imgsz,
                            hours=args.hours, workers=args.workers, device=args.device, seed=args.seed,
                            fraction=args.fraction, close_mosaic=args.close_mosaic,
                            cache=args.cache, hsv_h=args.hsv_h, hsv_s=args.hsv_s, hsv_v=args.hsv_v,
                            bgr=args.bgr)
    command = " ".join(shlex.quote(a) for a in ["grape-yield", *sys.argv[1:]]) if len(sys.argv) > 1 else ""
    train_yolo(args.data, args.output, opts, command=command, checkpoint=args.checkpoint)
    return 0
