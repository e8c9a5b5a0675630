"""``grape-yield make-dataset LAB_BAGS... --backgrounds VINE_BAGS... -o DIR``: the unsupervised YOLO
dataset (paper s.4.1): labels from depth berries, background augmentation, splits by bunch."""

NAME = "make-dataset"
HELP = "unsupervised YOLO dataset from lab bags: berry and bunch boxes from depth berries, background copies"


def add_arguments(p):
    p.add_argument("bags", nargs="+", metavar="LAB_BAG", help="lab (turntable) bags, one bunch each")
    p.add_argument("--backgrounds", nargs="+", required=True, metavar="BG",
                   help="background sources: bags (their colour frames), images, or folders of images; an "
                        "image with a YOLO label file (.../images/X.jpg, .../labels/X.txt) has its labelled "
                        "objects painted out first (never give a split you evaluate on)")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="new YOLO dataset directory")
    p.add_argument("--params-file", metavar="YAML", help="ROS --params-file with stage parameters")
    p.add_argument("--max-depth-m", type=float, default=0.3, help="depth cut (paper s.4.1.1: 0.3 m)")
    p.add_argument("--image-width", type=int, default=640, help="written image width in px (default 640)")
    p.add_argument("--augment", type=int, default=2, metavar="N",
                   help="background-augmented copies per image (paper: 2)")
    p.add_argument("--bunch-margin", type=float, default=40.0, metavar="PX",
                   help="bunch box margin around its berries, px at --image-width (default 40)")
    p.add_argument("--realism", type=float, default=0.8, metavar="P",
                   help="probability that an image gets camera realism (white balance, exposure, blur, "
                        "noise, JPEG); 0 = off")
    p.add_argument("--min-coverage", type=float, default=0.6, metavar="F",
                   help="drop frames whose berry labels cover less of the bunch than F x the median frame "
                        "(the depth stage found few of its berries; 0 = keep all)")
    p.add_argument("--negatives", type=float, default=0.0, metavar="P",
                   help="probability per frame of one more image: a random background alone, with no labels "
                        "(default 0)")
    p.add_argument("--add-real-train", nargs="+", default=[], metavar="SPLIT_DIR",
                   help="also put these hand-labelled YOLO split directories (images/ + labels/, e.g. "
                        "../shared/data/iagi_table_grape_berries/train) into the training split; never one you "
                        "evaluate on")
    p.add_argument("--labels", choices=("depth", "fused"), default="depth",
                   help="berry labels from the depth stage (paper s.4.1), or from the fused detector (a YOLO "
                        "model made before, yolo.model_path or the shipped one, joined to the depth)")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    import json
    import logging
    import sys

    from ..core.params import PipelineParams, load_params_file
    from ..train.dataset import DatasetOptions, make_dataset
    from .progress import Progress

    log = logging.getLogger("grape-yield.make-dataset")
    params = load_params_file(args.params_file) if args.params_file else PipelineParams.defaults()
    opts = DatasetOptions(max_depth_m=args.max_depth_m, image_width=args.image_width, augment_copies=args.augment,
                          bunch_margin_px=args.bunch_margin, realism=args.realism, min_coverage=args.min_coverage,
                          negatives=args.negatives, labels=args.labels, seed=args.seed)
    progress = Progress(None, "frames", stream=sys.stderr)
    try:
        report = make_dataset(args.bags, args.backgrounds, args.out, params, opts, progress=progress,
                              real_train=args.add_real_train)
    finally:
        progress.close()
    pl = report["pseudo_labels_vs_truth"]
    log.info("%s: %s images (train/val/test), %d berry boxes", args.out,
             "/".join(str(report["images"][s]) for s in ("train", "val", "test")), report["berry_boxes"])
    if pl:
        log.info("pseudo-labels vs simulator truth: precision %.3f, recall %.3f (%d tp, %d fp, %d counted)",
                 pl["precision"], pl["recall"], pl["tp"], pl["fp"], pl["counted"])
    print(json.dumps({k: report[k] for k in ("images", "berry_boxes", "pseudo_labels_vs_truth")}))
    return 0
