"""``grape-yield train-autoencoder BAGS... -o model.onnx``: the peak autoencoder (paper s.4.1.2)."""

NAME = "train-autoencoder"
HELP = "train the depth-peak autoencoder on lab bags (torch) and export it to ONNX with its MAD threshold"


def add_arguments(p):
    p.add_argument("bags", nargs="+", help="input bags (lab scans, paper s.4.1)")
    p.add_argument("-o", "--output", required=True, help="output .onnx")
    p.add_argument("--params-file", help="ROS --params-file with stage parameters")
    p.add_argument("--max-depth-m", type=float, default=0.3,
                   help="drop depth beyond this while collecting training peaks (paper s.4.1.1: 0.3 m); "
                        "0 = use the params value")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames in all")
    p.add_argument("--calibration", help="calibration YAML (otherwise each bag's own)")


def run(args) -> int:
    import logging
    import shlex

    from ..core.params import PipelineParams, load_params_file
    from ..core.types import Calibration
    from ..errors import ParameterError
    from ..train.autoencoder import submaps_from_bags, train_and_export

    log = logging.getLogger("grape-yield.train-autoencoder")
    try:
        import torch  # noqa: F401
        import onnx  # noqa: F401
    except ImportError as exc:
        log.error("train-autoencoder needs the training extra (torch, onnx): %s", exc)
        return 2
    params = load_params_file(args.params_file) if args.params_file else PipelineParams.defaults()
    if args.max_depth_m:
        params = params.replace(**{"depth_filter.max_depth_m": float(args.max_depth_m)})
    if args.epochs < 1:
        raise ParameterError("--epochs", args.epochs, "an integer >= 1")
    calib = Calibration.from_yaml(args.calibration) if args.calibration else None
    x, stats = submaps_from_bags(args.bags, params, max_frames=args.max_frames, calibration=calib)
    log.info("collected %d sub-maps from %d frames", x.shape[0], stats["frames"])
    if x.shape[0] < 16:
        log.error("only %d training peaks found in %s; need at least 16", x.shape[0], " ".join(args.bags))
        return 2
    parts = ["grape-yield", "train-autoencoder", *args.bags, "-o", args.output, "--max-depth-m", str(args.max_depth_m),
             "--epochs", str(args.epochs), "--seed", str(args.seed)]
    for flag, val in (("--params-file", args.params_file), ("--max-frames", args.max_frames),
                      ("--calibration", args.calibration)):
        if val is not None:
            parts += [flag, str(val)]
    command = " ".join(shlex.quote(str(a)) for a in parts)
    train_and_export(x, args.output, params=params, training_command=command, epochs=args.epochs, seed=args.seed,
                     extra={"frames": stats["frames"], "bags": [str(b) for b in args.bags],
                            "max_depth_m": params.depth_filter.max_depth_m,
                            "min_persistence_mm": params.peaks.min_persistence_mm,
                            "min_edge_distance_px": params.edges.min_edge_distance_px,
                            "method": params.peaks.method, "prior_radius_mm": params.berry.prior_radius_mm})
    return 0
