"""``grape-yield calibrate INPUT -o calib.yaml``: checkerboard stereo calibration (paper s.2.2)."""

from __future__ import annotations

NAME = "calibrate"
HELP = "stereo-calibrate the colour and depth cameras from checkerboard captures (a bag or a phone folder)"

EPILOG = """\
INPUT: a bag of either profile (colour + depth, and the confidence or IR image), or a Note 10+
capture folder as `import-note10` reads it (<stem>.jpg + <stem>.depth16). Hold a printed
checkerboard (on a flat, rigid sheet) at the distances you will measure grapes from, turned and
tilted a little differently in each capture, and let it fill a good part of the image. Its black
ink must absorb the ToF's infrared (most printer inks do): the board is found in the depth
camera's IR amplitude (Azure Kinect), its confidence (Note 10+) or its voids.

Writes the contract section 6 YAML (both camera matrices, distortion, R, T with X_c = R X_d + T,
image sizes, rms_px) plus `calibration_report`: poses used, captures refused and why, each
camera's and the stereo reprojection error, and the ToF check (the board's distance the ToF reads
over the board's distance from its corners and --square-mm: about 1 when the square size is right).
"""


def add_arguments(p):
    import argparse

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("input", metavar="INPUT", help="checkerboard bag (rosbag2 directory or .mcap) or capture folder")
    p.add_argument("-o", "--output", required=True, metavar="YAML", help="calibration YAML to write")
    p.add_argument("--board", default="9x7", metavar="COLSxROWS",
                   help="squares across and down the board (default 9x7: 8x6 inner corners)")
    p.add_argument("--square-mm", type=float, default=20.0, help="side of one square in mm (default 20)")
    p.add_argument("--color-model", choices=("plumb_bob", "rational_polynomial"), default="plumb_bob",
                   help="colour lens model (default plumb_bob: a board that covers only the middle of a wide image "
                        "leaves rational_polynomial's eight coefficients free to wander)")
    p.add_argument("--depth-model", choices=("plumb_bob", "rational_polynomial"), default=None,
                   help="depth lens model (default: rational_polynomial for azure_kinect, whose ToF lens is strongly "
                        "distorted, plumb_bob for note10)")
    p.add_argument("--min-poses", type=int, default=6, help="fewest captures with the board in both cameras "
                                                          "(default 6; 15 or more give a good calibration)")
    p.add_argument("--no-tof", action="store_true",
                   help="calibrate the depth camera from the board's corners alone (the paper's way), without the "
                        "ToF's own distances to the board")
    p.add_argument("--intrinsics", choices=("fit", "bag"), default=None,
                   help="fit: both cameras' intrinsics from the board; bag: keep the bag's CameraInfo (a device's "
                        "factory calibration) and take only R and T from the board. Default: bag for an Azure "
                        "Kinect bag (a board that covers the middle of its wide view cannot calibrate the edges "
                        "of its lens), fit otherwise")
    p.add_argument("--max-frames", type=int, default=0, metavar="N", help="use at most N captures (0: all)")
    p.add_argument("--depth-size", default="640x480", metavar="WxH",
                   help="capture folder only: the DEPTH16 image size (default 640x480)")


def _size(text: str, what: str) -> tuple[int, int]:
    from ..errors import ParameterError

    try:
        a, b = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ParameterError(what, text, "COLSxROWS, e.g. 9x7") from None
    return a, b


def run(args) -> int:
    import logging
    import os
    from pathlib import Path

    import yaml

    from ..core.calibrate import TOF_GUARD, Board, calibrate
    from ..errors import ParameterError

    log = logging.getLogger("grape-yield.calibrate")
    cols, rows = _size(args.board, "board")
    if args.min_poses < 3:
        raise ParameterError("min_poses", args.min_poses, "an integer >= 3")
    board = Board(cols, rows, args.square_mm / 1000.0)
    src = Path(args.input)
    folder = src.is_dir() and not (src / "metadata.yaml").exists() and not list(src.glob("*.mcap"))
    if folder and args.intrinsics == "bag":
        raise ParameterError("intrinsics", "bag", "fit for a phone capture folder (it carries no CameraInfo)")
    if folder:
        profile, color_size, depth_size, views = _folder_views(src, board, _size(args.depth_size, "depth_size"),
                                                               args.max_frames, log)
    else:
        profile, color_size, depth_size, views = _bag_views(src, board, args.max_frames, log)
    cm = args.color_model
    dm = args.depth_model or ("rational_polynomial" if profile == "azure_kinect" else "plumb_bob")
    mode = args.intrinsics or ("bag" if profile == "azure_kinect" and not folder else "fit")
    known = None
    if mode == "bag":
        from ..bag.reader import FrameReader

        bag_cal = FrameReader(src).calibration    # CalibrationError naming what is missing
        known = (bag_cal.color, bag_cal.depth)
        cm, dm = bag_cal.color.model, bag_cal.depth.model
    log.info("%s: %d captures, board %dx%d squares of %.1f mm; colour %dx%d (%s), depth %dx%d (%s); intrinsics %s",
             src, len(views), cols, rows, args.square_mm, *color_size, cm, *depth_size, dm,
             "from the bag's CameraInfo (only R and T from the board)" if known else "fitted to the board")
    res = calibrate(views, board, color_size, depth_size, color_model=cm, depth_model=dm,
                    min_poses=args.min_poses, use_tof=not args.no_tof, log=log.info, intrinsics=known)
    r = res.report
    log.info("%d poses: reprojection rms %.3f px colour, %.3f px depth, %.3f px stereo", r["poses"],
             r["color_rms_px"], r["depth_rms_px"], r["stereo_rms_px"])
    ratio = r["tof_over_board_distance"]
    if ratio is None:
        log.warning("no ToF check: too few readable white squares")
    elif abs(ratio - 1) > TOF_GUARD:
        log.warning("the ToF reads the board %.1f %% %s than its corners and --square-mm %.1f say: is the square "
                    "size right? (or the ToF has a range bias)", 100 * abs(ratio - 1),
                    "farther" if ratio > 1 else "nearer", args.square_mm)
    else:
        log.info("ToF check: the board's ToF distance / its distance from the corners = %.4f", ratio)
    doc = {**res.calibration.to_dict(), "calibration_report": {"input": str(src), "profile": profile, **r}}
    out = Path(args.output)
    tmp = out.with_name(f".{out.name}.partial")
    try:
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
        os.replace(tmp, out)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    cal = res.calibration
    log.info("wrote %s: fx colour %.1f, depth %.1f px; T = [%.2f, %.2f, %.2f] mm", out, cal.color.fx, cal.depth.fx,
             *(1000 * cal.T))
    return 0


def _view(index, stamp_ns, color_full, reduced, scale, depth_m, confidence, ir, board, log):
    from ..core.calibrate import make_view

    v = make_view(index, stamp_ns, color_full, reduced, scale, depth_m, confidence, ir, board)
    for reason in v.reasons:
        log.info("capture %d (stamp %d): %s: refused", index, stamp_ns, reason)
    return v


def _bag_views(path, board, max_frames, log):
    from ..bag.reader import FrameReader, image_sizes
    from ..core.image import largest_reduction
    from ..core.types import Calibration, CameraModel

    profile, color_size, depth_size = image_sizes(path)

    def nominal(w, h):   # only so the reader can assemble frames: calibrate needs none
        return CameraModel(w, h, [[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]])
    reader = FrameReader(path, calibration=Calibration(nominal(*color_size), nominal(*depth_size)))
    red = largest_reduction(color_size[0], depth_size[0])   # the paper's search at the depth resolution
    views = []
    for f in reader:
        if max_frames and len(views) >= max_frames:
            break
        views.append(_view(f.index, f.stamp_ns, f.color_image(1), f.color_image(red), red, f.depth_m, f.confidence,
                           f.ir, board, log))
    return profile, color_size, depth_size, views


def _folder_views(folder, board, depth_size, max_frames, log):
    import numpy as np

    from ..core.image import decode_compressed, largest_reduction
    from ..core.units import decode_depth16
    from ..errors import ConversionError
    from .import_note10 import read_depth16, scan_folder

    caps, skipped = scan_folder(folder)
    for stem in skipped:
        log.warning("%s: %s has only one of .jpg / .depth16: skipped", folder, stem)
    views, color_size = [], None
    for i, c in enumerate(caps):
        if max_frames and len(views) >= max_frames:
            break
        try:
            data = c.jpg.read_bytes()
            full = decode_compressed(data, where=str(c.jpg))
            depth_m, conf = decode_depth16(read_depth16(c.depth16, *depth_size))
        except (ConversionError, OSError) as exc:
            log.warning("%s: %s: skipped", c.stem, exc)
            continue
        size = (full.shape[1], full.shape[0])
        if color_size is None:
            color_size = size
        elif size != color_size:
            log.warning("%s: colour image is %dx%d, the others %dx%d: skipped", c.jpg, *size, *color_size)
            continue
        red = largest_reduction(size[0], depth_size[0])
        reduced = decode_compressed(data, reduction=red, where=str(c.jpg)) if red > 1 else full
        views.append(_view(i, c.stamp_ns, full, reduced, red, depth_m, np.asarray(conf), None, board, log))
    if color_size is None:
        from ..errors import BagError

        raise BagError("no readable capture (<stem>.jpg + <stem>.depth16) in the folder", path=folder)
    return "note10", color_size, depth_size, views
