"""``grape-yield quantize-yolo MODEL IMAGES... -o OUT``: an int8 copy of a YOLO ONNX model for the
CPU, calibrated on images it is meant for (the training extra)."""

NAME = "quantize-yolo"
HELP = "an int8 copy of a YOLO ONNX model for the CPU, calibrated on images (onnxruntime, training extra)"


def add_arguments(p):
    p.add_argument("model", metavar="MODEL", help="float YOLO ONNX model (from train-yolo)")
    p.add_argument("images", metavar="IMAGES", nargs="+",
                   help="calibration images, or folders of them (a make-dataset directory's images/train)")
    p.add_argument("-o", "--output", required=True, help="output .onnx")
    p.add_argument("--max-images", type=int, default=48, help="calibrate on at most this many, spread evenly")
    p.add_argument("--float-stem", type=int, default=2, metavar="N",
                   help="keep the first N modules float (they see the raw pixels)")


def run(args) -> int:
    import importlib.util
    import logging

    log = logging.getLogger("grape-yield.quantize-yolo")
    if importlib.util.find_spec("onnx") is None:
        log.error("quantize-yolo needs the training extra (pip install -e '.[train]'); missing: onnx")
        return 2
    if args.max_images < 1:
        log.error("--max-images must be >= 1, got %d", args.max_images)
        return 2
    if args.float_stem < 0:
        log.error("--float-stem must be >= 0, got %d", args.float_stem)
        return 2
    from ..train.quantize import quantize_yolo

    quantize_yolo(args.model, args.images, args.output, max_images=args.max_images, float_stem=args.float_stem)
    return 0
