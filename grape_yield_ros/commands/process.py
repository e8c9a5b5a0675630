"""``grape-yield process BAG... -o OUT``: the whole pipeline offline (contract section 3)."""

from __future__ import annotations

NAME = "process"
HELP = "run the pipeline over recorded bags: OUT/berries.csv, OUT/summary.json, OUT/output.mcap"


def add_arguments(p):
    p.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 directory or bare .mcap (note10 or azure_kinect)")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="output directory")
    p.add_argument("--detector", choices=("fused", "yolo", "peaks"), default="fused",
                   help="fused (default): YOLO + depth peaks; yolo: YOLO snapped to depth; peaks: depth only")
    p.add_argument("--calibration", metavar="YAML", help="calibration from `calibrate`; wins over the bag's")
    p.add_argument("--params-file", metavar="YAML", help="ROS --params-file with stage parameters")
    p.add_argument("--autoencoder", nargs="?", const="", metavar="ONNX",
                   help="switch the peak autoencoder on (autoencoder.enabled), with this model or the shipped one")
    p.add_argument("--no-autoencoder", action="store_true", help="switch the peak autoencoder off")
    p.add_argument("--yolo-model", metavar="ONNX", help="YOLO model for --detector yolo (yolo.model_path; default: the "
                                                        "shipped one)")
    p.add_argument("--sizing", choices=("colour", "hough", "depth", "grown", "prior"),
                   help="berry sizes (sizing.method; default colour): colour silhouettes, the paper's Hough circles, "
                        "a sphere cap fitted to the depth, sphere growing, or the prior radius for all")
    p.add_argument("--overlays", action="store_true",
                   help="OUT/overlays/frame_NNNNNN.png: each frame's berries drawn on its colour image")
    p.add_argument("--report", action="store_true",
                   help="OUT/report.html: one self-contained page (totals, sizes, counts, map, 3D spheres, overlays)")
    p.add_argument("--geojson", action="store_true",
                   help="OUT/captures.geojson: a GeoJSON Point per capture with a GPS fix (longitude, latitude), "
                        "with its stamp, berry count and mass")
    p.add_argument("--no-mcap", action="store_true", help="do not write OUT/output.mcap")
    p.add_argument("--max-frames", type=int, default=0, metavar="N", help="stop after N frames (0: all)")


def run(args) -> int:
    import logging
    import sys
    import time
    from pathlib import Path

    from .. import __version__
    from ..bag.outputs import ResultWriter
    from ..bag.reader import FrameReader
    from ..core.params import PipelineParams, load_params_file
    from ..core.pipeline import Pipeline
    from ..errors import BagError, CalibrationError
    from ..messages.conversions import rosbags_types
    from ..messages.results import result_messages
    from .progress import Progress

    log = logging.getLogger("grape-yield.process")
    params = load_params_file(args.params_file) if args.params_file else PipelineParams.defaults()
    if args.autoencoder is not None:
        params = params.replace(**{"autoencoder.enabled": True, "autoencoder.model_path": args.autoencoder})
    if args.no_autoencoder:
        params = params.replace(**{"autoencoder.enabled": False})
    if args.yolo_model:
        params = params.replace(**{"yolo.model_path": args.yolo_model})
    if args.sizing:
        params = params.replace(**{"sizing.method": args.sizing})
    pipeline = Pipeline(params, detector=args.detector)
    if pipeline.yolo is not None:
        log.info("YOLO model: %s (input %d px, learnt berry size %.0f px)", pipeline.yolo.path, pipeline.yolo.imgsz,
                 pipeline.yolo.berry_px)
    if pipeline.depth.autoencoder is not None:
        log.info("peak autoencoder: %s", pipeline.depth.autoencoder.path)
    else:
        log.info("peak autoencoder: off")
    readers = [FrameReader(b, params=params.ingest, calibration=args.calibration) for b in args.bags]
    total = sum(r.expected_frames or 0 for r in readers) or None
    if args.max_frames:
        total = min(total or args.max_frames, args.max_frames)
    config = {"detector": args.detector, "bags": [str(b) for b in args.bags],
              "calibration": args.calibration, "params": params.to_flat(),
              "autoencoder": None if pipeline.depth.autoencoder is None else str(pipeline.depth.autoencoder.path),
              "yolo_model": None if pipeline.yolo is None else str(pipeline.yolo.path)}
    types = rosbags_types()
    out = Path(args.out)
    if args.overlays:
        (out / "overlays").mkdir(parents=True, exist_ok=True)
    writer = ResultWriter(args.out, config=config, versions={"grape_yield_ros": __version__},
                          mcap=not args.no_mcap, views=params.views, prior_radius_m=params.berry.prior_radius_mm * 1e-3,
                          density_g_per_ml=params.sections["yield"].berry_density_g_per_ml, geojson=args.geojson)
    progress = Progress(total, "frames", stream=sys.stderr)
    error = None
    index = 0
    t_start = time.perf_counter()
    bag_stats = []
    warned = 0
    checks = []     # the calibration against the driver's depth_to_rgb, per frame that has one
    try:
        for reader in readers:
            log.info("%s: profile %s, %s frames expected", reader.path, reader.profile,
                     reader.expected_frames if reader.expected_frames is not None else "unknown")
            try:
                for frame in reader:
                    if args.max_frames and index >= args.max_frames:
                        break
                    frame = frame.replace(index=index)
                    result = pipeline.process(frame)
                    for w in result.warnings:
                        log.warning("%s frame %d: %s", reader.path, index, w)
                        warned += 1
                    messages = [] if args.no_mcap else result_messages(types, result)
                    extra = {"bag": str(reader.path)}
                    if result.sizing is not None:
                        extra["sizing"] = result.sizing.to_dict()
                    check = pipeline.driver_check(frame)
                    if check is not None:
                        extra["driver_registration"] = check
                        checks.append(check)
                    fix = frame.extras.get("fix")     # GPS tag of the capture (note10 /note10/fix); null: none
                    extra["gps"] = {k: fix[k] for k in ("latitude", "longitude", "altitude")} if fix else None
                    writer.add_frame(index, frame.stamp_ns, result.berries, result.figures, messages, extra)
                    if args.overlays:
                        _write_overlay(out / "overlays", frame, result, log)
                    progress.step(f"{result.figures.berry_count} berries")
                    index += 1
            except (BagError, CalibrationError) as exc:
                error = str(exc)
                log.error("%s (the %d frames before it are kept)", exc, index)
            bag_stats.append({"bag": str(reader.path), "profile": reader.profile, **dict(reader.stats)})
            if error or (args.max_frames and index >= args.max_frames):
                break
    except BaseException as exc:   # an interrupt, a full disk: summary.json says so, then it goes on up
        error = error or f"stopped by {type(exc).__name__}: {exc}"
        raise
    finally:
        progress.close()
        extra = {"bags": bag_stats, "frame_warnings": warned}
        if checks:
            extra["driver_registration"] = _driver_summary(checks, log)
        writer.close(error=error, extra=extra)
    if args.report:
        from ..report import write_report

        log.info("report: %s", write_report(out, title=f"Grape yield: {', '.join(Path(b).name for b in args.bags)}"))
    dt = time.perf_counter() - t_start
    tot = writer.totals()
    print(f"{tot['frames']} frames, {tot['berry_count']} distinct berries in {tot.get('bunches', tot['frames'])} "
          f"view group(s) ({tot['mean_berries_per_frame']} per frame), mean radius {tot['mean_radius_mm']} mm, "
          f"volume {tot['volume_ml']} ml, mass {tot['mass_g']} g in {dt:.1f} s -> {args.out}")
    return 1 if error else 0


def _driver_summary(checks: list[dict], log) -> dict:
    """summary.json's ``driver_registration`` (:meth:`Registration.summarise_agreement`); a warning
    where the calibration in use disagrees with the driver's own registration."""
    from ..core.registration import Registration

    out = Registration.summarise_agreement(checks)
    if out["frames_disagreeing"]:
        log.warning("the calibration in use disagrees with the driver's depth_to_rgb in %d of %d frames (median "
                    "%.1f %% of the pixels land in front of the driver's surface; 0 where both agree): check "
                    "--calibration or the bag's camera_info and /tf_static", out["frames_disagreeing"], len(checks),
                    100 * out["in_front_share_median"])
    return out


def _write_overlay(folder, frame, result, log) -> None:
    """One frame's berries on its colour image (about 1000 px wide); a colour image that does not
    decode gives no overlay, and says so."""
    from ..core.image import largest_reduction
    from ..errors import ConversionError
    from ..report import overlay, write_image_atomic

    if frame.color is None and frame.color_compressed is None:
        return
    w = frame.calibration.color.width
    try:
        img = frame.color_image(largest_reduction(w, 1000))
    except ConversionError as exc:
        log.warning("frame %d: no overlay (%s)", frame.index, exc)
        return
    f = result.figures
    title = (f"frame {frame.index}: {f.berry_count} berries, mean radius "
             f"{f.mean_radius_mm:.2f} mm, {f.mass_g:.1f} g" if f.berry_count else f"frame {frame.index}: no berries")
    write_image_atomic(folder / f"frame_{frame.index:06d}.png", overlay(img, result.berries, frame.calibration, title))
