"""``grape-yield simulate``: a synthetic RGB-D bag with its ground truth beside it."""

NAME = "simulate"
HELP = "write a synthetic sensor bag (note10 / azure_kinect) and OUT.truth.json (ground truth)"


def add_arguments(p):
    p.add_argument("--profile", choices=("note10", "azure_kinect"), default="note10", help="sensor profile")
    p.add_argument("--scene", choices=("field", "lab", "vine", "checkerboard"), default="field",
                   help="field: a bunch on the vine; lab: turntable, 200 mm, one frame per 10 deg; "
                        "vine: vines without grapes; checkerboard: calibration board poses")
    p.add_argument("--frames", type=int, default=10, help="number of colour/depth pairs")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("-o", "--output", required=True, help="OUT.mcap (bare MCAP) or a directory name (rosbag2)")
    p.add_argument("--cultivar", choices=("chardonnay", "red", "random"), default="chardonnay")
    p.add_argument("--color-encoding", choices=("jpeg", "bgra8", "bgr8", "rgb8"), default=None,
                   help="azure only: raw colour encoding or jpeg on /rgb/image_raw/compressed (default bgra8)")
    p.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default=None,
                   help="azure only: 16UC1 mm (default) or 32FC1 m")
    p.add_argument("--depth-mode", choices=("NFOV_UNBINNED", "WFOV_2X2BINNED"), default="NFOV_UNBINNED",
                   help="azure only: the driver's depth mode; NFOV unbinned 640x576 from 0.5 m (default), WFOV "
                        "2x2 binned 512x512 in a 120 deg circle from 0.25 m (the scenes then twice as near)")
    p.add_argument("--driver-registered", action="store_true",
                   help="azure only: also write the driver's /depth_to_rgb/image_raw and /rgb_to_depth/image_raw "
                        "(its registration with the true calibration), as the driver does when asked")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of the colour images")
    p.add_argument("--no-noise", action="store_true", help="no depth noise (geometry and ToF bias only)")
    p.add_argument("--orphans", type=int, default=-1,
                   help="depth frames without a colour partner to add (default: one per 5 frames)")
    p.add_argument("--compression", choices=("none", "zstd"), default="none", help="MCAP chunk compression")
    p.add_argument("--berries", type=int, nargs=2, metavar=("MIN", "MAX"), default=None,
                   help="berries per bunch (default 40 250)")
    p.add_argument("--berry-radius", type=float, nargs=2, metavar=("MIN", "MAX"), default=None,
                   help="volume-equivalent radius range of the bunches' berries, mm (default 6.5 7.5: a wine "
                        "grape; table grapes are larger); the small berries (millerandage) scale with it")
    p.add_argument("--sensor-variant", default="default", metavar="NAME",
                   help="ToF sensor variant (README table; `--sensor-variant list` lists them): noise law, "
                        "correlated noise, vendor smoothing, scattering bias, IR scattering, saturation, confidence")
    p.add_argument("--randomize-sensor", action="store_true",
                   help="draw every frame's ToF sensor from the documented ranges (overrides --sensor-variant)")
    p.add_argument("--flat-color", action="store_true",
                   help="write a flat grey colour image (no shading; the truth's visibility in colour is "
                        "still computed): fast, for depth-only studies")


def run(args) -> int:
    from ..errors import ParameterError
    from ..sim.config import SimParams
    from ..sim.generate import simulate

    from ..sim.sensor import HELD_OUT, VARIANTS, sensor_variant

    if args.sensor_variant == "list":
        for name in VARIANTS:
            s = sensor_variant(name, args.profile)
            diff = {k: v for k, v in s.to_dict().items() if k != "name" and v != getattr(type(s)(), k)}
            print(f"{name:28s}{' (held out)' if name in HELD_OUT else '':12s} {diff}")
        return 0
    if args.sensor_variant not in VARIANTS:
        raise ParameterError("sensor_variant", args.sensor_variant, ", ".join(VARIANTS))
    if args.frames < 0:
        raise ParameterError("frames", args.frames, "an integer >= 0")
    if not 1 <= args.jpeg_quality <= 100:
        raise ParameterError("jpeg_quality", args.jpeg_quality, "1..100")
    kw = dict(cultivar=args.cultivar, jpeg_quality=args.jpeg_quality, noise=not args.no_noise, orphans=args.orphans)
    if args.berries:
        lo, hi = args.berries
        if not 1 <= lo <= hi:
            raise ParameterError("berries", args.berries, "1 <= MIN <= MAX")
        kw.update(berries_min=lo, berries_max=hi)
    if args.berry_radius:
        lo, hi = args.berry_radius
        if not 1.0 <= lo <= hi <= 30.0:
            raise ParameterError("berry_radius", args.berry_radius, "1 <= MIN <= MAX <= 30 (mm)")
        d = SimParams()
        k = 0.5 * (lo + hi) / (0.5 * sum(d.radius_large_mm))
        kw.update(radius_large_mm=(lo, hi), radius_small_mm=tuple(k * r for r in d.radius_small_mm))
    simulate(args.profile, args.scene, args.frames, args.seed, args.output, params=SimParams(**kw),
             color_encoding=args.color_encoding, depth_encoding=args.depth_encoding,
             compression=None if args.compression == "none" else args.compression,
             sensor_variant=args.sensor_variant, randomize_sensor=args.randomize_sensor,
             shade_color=not args.flat_color, depth_mode=args.depth_mode, driver_registered=args.driver_registered)
    return 0
