"""Scaling curves: the cost of the per-berry stages against the berries in a frame, and of a frame's
colour side against the image size (``scaling_*`` figures; drawn by ``grape-yield bench --plot``).

**Berries** (``scaling_berries_<stage>_ms@N``, N = 50, 100, 200, 350, 500; ``--quick`` 50, 500).
One synthetic frame per N: a bunch of exactly N touching berries (radii 6.5-7.5 mm, centres
14.5 mm apart on a hexagonal lattice wrapped round a vertical cylinder of radius 0.2 m whose
front is 0.32 m from the camera: one layer, every berry visible and touching its neighbours,
the N-berry bunch the middle of the larger ones), rendered into a 640x480 depth map (ray-sphere
intersection, leaves as a plane 0.5 m away) and a 4032x3024 colour image (shaded discs, the far
ones drawn first), with the calibration of the sample bag (``bags/note10_field.mcap``). Stages:

* ``sizing``: colour sizing, the default ``sizing.method`` (:func:`..core.sizing.size_berries`),
  the image decoded beforehand, as ``sizing_ms``;
* ``sizing_depth``: ``sizing.method depth``: each berry's sphere cap fitted to its depth pixels;
* ``sizing_grown``: ``sizing.method grown``: the paper's sphere growing (s.5.2), neighbour list and all;
* ``snapping``: one YOLO box per berry (centre a few pixels off) to a berry on the depth
  (:func:`..core.fusion.snapped_yolo_berries`: reverse mapping, depth fill, gradient descent, 3D);
* ``fusion``: the snapped berries merged and fused with N depth berries (``merge_converged`` + ``fuse``).

**Pixels** (``scaling_pixels_<stage>_ms@WxH``, 640x480, 1280x960, 2016x1512, 3024x2268, 4032x3024;
``--quick`` 640x480, 4032x3024). The first frame of the sample bag, its JPEG resized to
WxH and re-encoded (quality 90), the colour intrinsics scaled to it, 150 berries as ``sizing_ms``
(the frame's depth berries repeated: the 4032x3024 ``sizing`` point does ``sizing_ms``'s work on
the re-encoded image), and the colour side run as ``Pipeline.process`` runs it with detector ``peaks`` (no YOLO:
its input size is the pyramid's, not the image's):

* ``decode``: the JPEG decodes that side makes (libjpeg DCT scaling, at the reductions sizing and
  the coloured cloud ask for: both keep their own pixel budget, so they grow slower than the image);
* ``registration``: the coloured cloud (``frame_cloud``: depth -> colour, z-buffer at the depth
  image's width), image decoded;
* ``sizing``: colour sizing of the 150 berries, image decoded;
* ``frame``: all of it on a fresh frame (decodes included): sizing, then the cloud.

**Depth** (``scaling_depth_stage_ms@WxH``, 320x240, 480x360, 640x480, 960x720, 1280x960; not with
``--quick``): the depth stage (filter, peaks,
SDF, convexity, autoencoder, 3D) on the sample's depth and confidence resized (nearest), the
depth intrinsics scaled. Its parameters are in pixels of a 640x480 map, so the berries it keeps
change with the size (said in the note).

Each point is the median of repeated calls (9 after 2 warm-up calls; ``--quick`` 3 and none, the
kernels compiled and caches filled beforehand), the points of a curve taking turns (one call
each) so that they see the same machine load; extra keys ``curve``, ``series``, ``x`` (berries, or
megapixels), ``x_unit``, ``repeats``, ``spread_ms`` (interquartile range), ``min_ms``, ``max_ms``
(and ``size`` for images). Per series two fits over its points:
``scaling_<curve>_<stage>_ms_per_berry`` / ``_ms_per_mp`` (least-squares line; ``intercept_ms``)
and ``scaling_<curve>_<stage>_exponent`` (log-log slope: 1 linear, 0 flat, 2 quadratic). A fit's
value may be zero or negative where a cost does not grow (sizing against pixels).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from . import _num, figure, selected, spread, time_calls_raw

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"

BERRY_COUNTS = (50, 100, 200, 350, 500)
QUICK_BERRY_COUNTS = (50, 500)
IMAGE_SIZES = ((640, 480), (1280, 960), (2016, 1512), (3024, 2268), (4032, 3024))
QUICK_IMAGE_SIZES = ((640, 480), (4032, 3024))
DEPTH_SIZES = ((320, 240), (480, 360), (640, 480), (960, 720), (1280, 960))
QUICK_DEPTH_SIZES: tuple = ()   # --quick leaves the depth-stage curve out
N_IMAGE_BERRIES = 150
JPEG_QUALITY = 90

#: curve -> (stages, x unit, unit of the linear fit's name, x values full / quick)
CURVES = {
    "berries": (("sizing", "sizing_depth", "sizing_grown", "snapping", "fusion"), "berries", "berry",
                BERRY_COUNTS, QUICK_BERRY_COUNTS),
    "pixels": (("decode", "registration", "sizing", "frame"), "MP", "mp", IMAGE_SIZES, QUICK_IMAGE_SIZES),
    "depth": (("stage",), "MP", "mp", DEPTH_SIZES, QUICK_DEPTH_SIZES),
}

#: what each series is, for notes and the plot's legend
LABELS = {
    ("berries", "sizing"): "colour sizing",
    ("berries", "sizing_depth"): "depth sizing (sphere cap fit)",
    ("berries", "sizing_grown"): "sphere growing",
    ("berries", "snapping"): "YOLO snapping",
    ("berries", "fusion"): "merge + fusion",
    ("pixels", "decode"): "JPEG decodes",
    ("pixels", "registration"): "coloured cloud",
    ("pixels", "sizing"): "sizing 150 berries",
    ("pixels", "frame"): "colour side, whole",
    ("depth", "stage"): "depth stage (depth MP)",
}

# the synthetic bunch
SPACING_M = 14.5e-3
RADII_M = (6.5e-3, 7.5e-3)
FRONT_M = 0.32
CYLINDER_M = 0.2
LEAVES_M = 0.5


def label(x) -> str:
    """A curve point's x as it appears in its name: ``200`` or ``4032x3024``."""
    return f"{x[0]}x{x[1]}" if isinstance(x, tuple) else str(int(x))


def point_name(curve: str, stage: str, x) -> str:
    return f"scaling_{curve}_{stage}_ms@{label(x)}"


def slope_name(curve: str, stage: str) -> str:
    return f"scaling_{curve}_{stage}_ms_per_{CURVES[curve][2]}"


def exponent_name(curve: str, stage: str) -> str:
    return f"scaling_{curve}_{stage}_exponent"


def series_names(curve: str, stage: str) -> tuple[str, ...]:
    _, _, _, full, quick = CURVES[curve]
    xs = list(full) + [x for x in quick if x not in full]
    return tuple(point_name(curve, stage, x) for x in xs) + (slope_name(curve, stage), exponent_name(curve, stage))


NAMES = tuple(n for curve, (stages, *_) in CURVES.items() for s in stages for n in series_names(curve, s))


# --------------------------------------------------------------------------- synthetic bunch


def bunch(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Exactly ``n`` touching berries: ``(centres (n, 3) m in the depth optical frame, radii (n,) m)``.

    Hexagonal lattice (``SPACING_M``) in (arc length, height), its points taken nearest first in a
    3:2 ellipse (a bunch wider than tall, filling the 4:3 view at 500), wrapped round a vertical
    cylinder facing the camera. Radii drawn per lattice point, so a smaller bunch is the middle
    of a larger one."""
    k = 2 * int(np.ceil(np.sqrt(max(n, max(BERRY_COUNTS))))) + 4   # one lattice (and radii) up to 500
    j, i = np.mgrid[-k:k + 1, -k:k + 1]
    a = SPACING_M * (i + 0.5 * (j % 2))
    y = SPACING_M * np.sqrt(3.0) / 2.0 * j
    r_all = np.random.default_rng(seed).uniform(*RADII_M, a.shape)
    order = np.argsort(((a / 1.5) ** 2 + y ** 2).ravel(), kind="stable")[:n]
    a, y, r = a.ravel()[order], y.ravel()[order], r_all.ravel()[order]
    th = a / CYLINDER_M
    centres = np.column_stack([CYLINDER_M * np.sin(th), y,
                               FRONT_M + RADII_M[1] + CYLINDER_M * (1.0 - np.cos(th))])
    return centres, r


def render_depth(centres: np.ndarray, radii: np.ndarray, cam) -> np.ndarray:
    """(H, W) float32 depth (m) of the spheres in front of a plane of leaves (ray-sphere intersection)."""
    from ..core.registration import backproject
    from .registration import paint_spheres

    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    rays = backproject(uu.ravel(), vv.ravel(), 1.0, cam).reshape(cam.height, cam.width, 3)
    depth = LEAVES_M / (rays @ np.array([0.15, -0.05, 1.0]))  # plane n . X = 0.5 (unit-z rays)
    paint_spheres(depth, rays, cam, zip(centres, radii))
    return depth.astype(np.float32)


def colour_view(centres: np.ndarray, radii: np.ndarray, calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre pixels (n, 2), radius px (n,), colour-frame depth (n,)) of the spheres in the colour camera."""
    from ..core.registration import project

    Xc = centres @ calib.R.T + calib.T
    uv, _ = project(Xc, calib.color)
    D = np.linalg.norm(Xc, axis=1)
    r_px = 0.5 * (calib.color.fx + calib.color.fy) * radii / np.sqrt(np.maximum(D ** 2 - radii ** 2, 1e-12))
    return uv, r_px, Xc[:, 2]


def leaves(width: int, height: int, seed: int = 3) -> np.ndarray:
    """A dark, smoothly varying green BGR background (leaves in the shade)."""
    import cv2

    rng = np.random.default_rng(seed)
    small = np.array([30.0, 70.0, 45.0]) * rng.uniform(0.5, 1.5, (max(2, height // 96), max(2, width // 96), 3))
    return cv2.resize(small.astype(np.uint8), (width, height), interpolation=cv2.INTER_CUBIC)


def render_colour(background: np.ndarray, uv: np.ndarray, r_px: np.ndarray, zc: np.ndarray) -> np.ndarray:
    """The berries drawn over ``background``: discs shaded like a sphere lit from the upper left,
    the far ones first, a shadow ring round each, the whole slightly blurred (a lens)."""
    import cv2

    img = background.copy()
    shadow, base, light = np.array([12.0, 8, 12]), np.array([70.0, 34, 60]), np.array([185.0, 150, 180])
    steps = 12
    for i in np.argsort(-zc, kind="stable"):
        if not np.all(np.isfinite(uv[i])):
            continue
        (u, v), R = uv[i], r_px[i]
        cv2.circle(img, (int(u * 16), int(v * 16)), int(1.06 * R * 16), shadow.tolist(), -1, cv2.LINE_AA, 4)
        for k in range(steps):
            t = k / steps
            col = base + (light - base) * t ** 1.5
            rr = R * (1.0 - 0.85 * t)
            cu, cv_ = u - 0.3 * R * t, v - 0.3 * R * t
            cv2.circle(img, (int(cu * 16), int(cv_ * 16)), max(1, int(rr * 16)), col.tolist(), -1, cv2.LINE_AA, 4)
    return cv2.GaussianBlur(img, (0, 0), max(1.0, float(np.median(r_px)) / 40.0))


def berry_scene(n: int, calib, background: np.ndarray, params, seed: int = 0) -> SimpleNamespace:
    """Everything the per-berry stages need for one frame of an ``n``-berry bunch."""
    from ..core.berries import Berries, centres_from_surface_points
    from ..core.depth_filter import smooth_depth
    from ..core.sizing import size_berries
    from ..core.types import Frame
    from ..core.yolo import Detections

    rng = np.random.default_rng(seed + n)
    prior = params.berry.prior_radius_mm * 1e-3
    C, r = bunch(n, seed)
    depth = render_depth(C, r, calib.depth)
    uv_c, r_px, zc = colour_view(C, r, calib)
    img = render_colour(background, uv_c, r_px, zc)
    frame = Frame(index=0, stamp_ns=0, depth_m=depth, calibration=calib, color=img, source="scaling bench")
    # berries as the depth stage hands them over: the apex (nearest point) and a prior-sized sphere behind it
    apex = C - r[:, None] * C / np.linalg.norm(C, axis=1, keepdims=True)
    uv_apex, _, _ = colour_view(apex, np.zeros(n), calib)
    berries = Berries(centres_from_surface_points(apex, prior), prior, uv_apex, 1.0, "peak")
    # depth berries, a millimetre off, for fusion
    peaks = Berries(centres_from_surface_points(apex + rng.normal(0.0, 1e-3, (n, 3)), prior), prior, uv_apex,
                    1.0, "peak")
    # one YOLO box per berry, centre a few pixels off, size within 5 %
    half = r_px * rng.uniform(0.95, 1.05, n)
    cen = uv_c + rng.normal(0.0, 3.0, (n, 2))
    det = Detections(np.column_stack([cen - half[:, None], cen + half[:, None]]), rng.uniform(0.6, 0.95, n),
                     np.zeros(n, np.int64), ("berry",))
    # the colour image decoded beforehand (as sizing_ms): a sizing of a few of the berries fills the
    # frame's cache at the reduction their size asks for (the same for all: one distance)
    size_berries(Berries(berries.centres_m[:8], prior, uv_apex[:8], 1.0, "peak"), frame, params)
    return SimpleNamespace(n=n, frame=frame, depth=depth, smoothed=smooth_depth(depth, params.peaks.smooth_px),
                           berries=berries, peaks=peaks, det=det)


# --------------------------------------------------------------------------- timing and fits


def _timed_points(fns: list, quick: bool) -> list[dict]:
    """:func:`spread` of each callable's timed calls, the callables taking turns one call each.

    The kernels have been compiled and the decode caches filled before, so ``--quick`` makes no
    warm-up call: 3 timed calls each, at most 2 s a curve. Otherwise 2 warm-up
    calls and 9 timed, at most 20 s."""
    repeats, warmup, budget = (3, 0, 2.0) if quick else (9, 2, 20.0)
    return [spread(ts) for ts in time_calls_raw(fns, repeats, warmup, budget, block=1)]


def _keep_last(fn, box: list):
    """``fn`` that also keeps its latest result in ``box[0]``."""
    def call():
        box[:] = [fn()]
        return box[0]
    return call


def fit(xs, ys) -> tuple[float, float, float]:
    """``(ms per unit of x, intercept ms, log-log exponent)``: least squares over the points."""
    x, y = np.asarray(xs, float), np.asarray(ys, float)
    slope, intercept = np.polyfit(x, y, 1)
    ok = (x > 0) & (y > 0)
    exponent = np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0] if ok.sum() >= 2 else float("nan")
    return float(slope), float(intercept), float(exponent)


def curve_figures(curve: str, stage: str, xs: list, pts: list[dict], note: str) -> list[dict]:
    """The point figures of one series and its two fits."""
    _, x_unit, per, _, _ = CURVES[curve]
    xv = [float(x) if not isinstance(x, tuple) else x[0] * x[1] / 1e6 for x in xs]
    figs = []
    for x, v, p in zip(xs, xv, pts):
        extra = {"size": label(x)} if isinstance(x, tuple) else {}
        figs.append(figure(point_name(curve, stage, x), p["median"], "ms", "—", curve=curve, series=stage,
                           x=v if isinstance(x, tuple) else int(x), x_unit=x_unit, **extra, repeats=p["n"],
                           spread_ms=round(p["iqr"], 4), min_ms=_num(p["min"]), max_ms=_num(p["max"]),  # as the value
                           note=note))
    slope, intercept, exponent = fit(xv, [p["median"] for p in pts])
    span = f"{label(xs[0])}..{label(xs[-1])}"
    figs.append(figure(slope_name(curve, stage), slope, f"ms/{'berry' if per == 'berry' else 'MP'}", "—",
                       curve=curve, series=stage, intercept_ms=round(intercept, 4), points=len(xs),
                       note=f"{LABELS[(curve, stage)]}: least-squares line over {span}"))
    figs.append(figure(exponent_name(curve, stage), exponent, "exponent", "—", curve=curve, series=stage,
                       points=len(xs),
                       note=f"{LABELS[(curve, stage)]}: log-log slope over {span} (1 linear, 0 flat)"))
    return figs


# --------------------------------------------------------------------------- the curves


def _sample():
    from ..bag.reader import FrameReader
    from ..core.params import PipelineParams
    from ..core.pipeline import Pipeline

    params = PipelineParams.defaults()
    pipe = Pipeline(params, detector="peaks", cloud=False)
    frame = next(iter(FrameReader(SAMPLE)))
    return params, pipe, frame


def berry_curves(stages, quick: bool, params, calib) -> list[dict]:
    from ..core.fusion import fuse, merge_converged, snapped_yolo_berries
    from ..core.registration import Registration
    from ..core.sizing import size_berries

    xs = list(QUICK_BERRY_COUNTS if quick else BERRY_COUNTS)
    w, h = calib.color.width, calib.color.height
    bg = leaves(w, h)
    scenes = {n: berry_scene(n, calib, bg, params) for n in xs}
    del bg
    reg = Registration(calib, params.registration)
    prior = params.berry.prior_radius_mm * 1e-3
    f_c = 0.5 * (calib.color.fx + calib.color.fy)         # the pipeline's image claim (fusion)
    by_method = {m: params.replace(**{"sizing.method": m}) for m in ("depth", "grown")}

    def stage_fn(stage, s):
        if stage == "sizing":
            return lambda: size_berries(s.berries, s.frame, params)
        if stage in ("sizing_depth", "sizing_grown"):
            p = by_method[stage.split("_")[1]]
            return lambda: size_berries(s.berries, s.frame, p, s.depth, calib.depth)
        if stage == "snapping":
            return lambda: snapped_yolo_berries(s.det, s.depth, s.smoothed, reg, prior, params.snapping)
        s.snapped = snapped_yolo_berries(s.det, s.depth, s.smoothed, reg, prior, params.snapping)[0]
        return lambda: fuse(merge_converged(s.snapped, prior, params.fusion), s.peaks, prior, params.fusion, f_c)

    figs = []
    for stage in stages:
        box: list = []
        fns = [stage_fn(stage, scenes[n]) for n in xs[:-1]] + [_keep_last(stage_fn(stage, scenes[xs[-1]]), box)]
        fns[0]()                     # compile kernels; each frame's decode cache is filled already
        pts = _timed_points(fns, quick)
        big, out = scenes[xs[-1]], box[0]
        if stage.startswith("sizing"):
            got = f"sizes from {dict(out[1].sources)} at {xs[-1]}"
        elif stage == "snapping":
            got = f"{len(out[0])} of {xs[-1]} boxes snapped to a berry"
        else:
            got = f"{len(out)} berries out of {len(big.snapped)} YOLO + {xs[-1]} depth at {xs[-1]}"
        note = (f"{LABELS[('berries', stage)]}: synthetic bunch of N touching berries at {FRONT_M:.2f} m, "
                f"{calib.depth.width}x{calib.depth.height} depth + {w}x{h} colour; {got}")
        figs += curve_figures("berries", stage, xs, pts, note)
    return figs


def pixel_curves(stages, quick: bool, params, pipe, sample) -> list[dict]:
    import cv2

    from ..core.berries import Berries
    from ..core.depth_berries import berries_from_peaks
    from ..core.image import encode_jpeg
    from ..core.pipeline import frame_cloud
    from ..core.registration import Registration
    from ..core.sizing import size_berries
    from ..core.types import Calibration

    peaks = pipe.depth.detect(sample)
    depth = peaks.filtered_depth
    b = berries_from_peaks(peaks, params.berry.prior_radius_mm * 1e-3)
    if len(b) == 0:
        return []
    # sizing_ms's 150 berries: the frame's depth berries repeated, a few pixels apart
    n = N_IMAGE_BERRIES
    idx = np.tile(np.arange(len(b)), int(np.ceil(n / len(b))))[:n]
    off = np.random.default_rng(0).uniform(-3, 3, (n, 2)) * (np.arange(n) >= len(b))[:, None]
    full = sample.color_image(1)
    c = sample.calibration
    W, H = c.color.width, c.color.height
    red_cfg = params.registration.cloud_color_reduction
    xs = list(QUICK_IMAGE_SIZES if quick else IMAGE_SIZES)
    runs = []
    for w, h in xs:
        img = full if (w, h) == (W, H) else cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
        cal = Calibration(c.color.scaled(w, h), c.depth, c.R, c.T)
        s = np.array([w / W, h / H])
        berries = Berries(b.centres_m[idx], b.radius_m[idx], ((b.uv_color[idx] + off) + 0.5) * s - 0.5,
                          b.score[idx], b.source[idx])
        fr = sample.replace(calibration=cal, color=None, color_compressed=encode_jpeg(img, JPEG_QUALITY),
                            color_format="jpeg")
        reg = Registration(cal, params.registration)

        def whole(fr=fr, berries=berries, reg=reg):
            f = fr.replace()                                   # a fresh frame: decode cache dropped
            size_berries(berries, f, params)
            frame_cloud(f, depth, reg, red_cfg)
            return f

        pre = whole()                                          # decoded at the reductions the side needs
        reds = pre.decoded_reductions

        def decode(fr=fr, reds=reds):
            f = fr.replace()
            for r in reds:
                f.color_image(r)

        runs.append({"frame": whole, "decode": decode,
                     "registration": lambda pre=pre, reg=reg: frame_cloud(pre, depth, reg, red_cfg),
                     "sizing": lambda pre=pre, berries=berries: size_berries(berries, pre, params),
                     "reds": reds, "bytes": len(fr.color_compressed)})
    del full
    figs = []
    for stage in stages:
        pts = _timed_points([r[stage] for r in runs], quick)   # whole() above compiled and filled caches
        decodes = ", ".join(f"{label(x)}: 1/{'+1/'.join(map(str, r['reds']))} of {r['bytes'] // 1000} kB"
                            for x, r in zip(xs, runs))
        note = (f"{LABELS[('pixels', stage)]}: {SAMPLE.name} frame 0 resized, JPEG q{JPEG_QUALITY}, "
                f"{n} berries, {depth.shape[1]}x{depth.shape[0]} depth, detector peaks; decodes {decodes}"
                + ("; --quick: 2 sizes, and no depth-stage curve" if quick else ""))
        figs += curve_figures("pixels", stage, xs, pts, note)
    return figs


def depth_curves(quick: bool, pipe, sample) -> list[dict]:
    import cv2

    from ..core.types import Calibration

    c = sample.calibration
    xs = list(QUICK_DEPTH_SIZES if quick else DEPTH_SIZES)
    fns, kept = [], []
    for w, h in xs:
        rs = lambda a: None if a is None else cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)  # noqa: E731
        f = sample.replace(depth_m=rs(sample.depth_m), confidence=rs(sample.confidence), ir=rs(sample.ir),
                           calibration=Calibration(c.color, c.depth.scaled(w, h), c.R, c.T))
        fns.append(lambda f=f: pipe.depth.detect(f))
        kept.append(int(np.sum(fns[-1]().kept)))
    pts = _timed_points(fns, quick)
    note = (f"{LABELS[('depth', 'stage')]}: {SAMPLE.name} frame 0's depth resized (nearest); peaks kept "
            + ", ".join(f"{label(x)}: {k}" for x, k in zip(xs, kept)) + " (parameters in 640x480 pixels)")
    return curve_figures("depth", "stage", xs, pts, note)


def figures(quick: bool, only=None) -> list[dict]:
    if not SAMPLE.is_file():
        return []

    def wanted(curve):
        if not CURVES[curve][4 if quick else 3]:
            return []                                      # no points in this mode
        return [s for s in CURVES[curve][0] if any(selected(n, only) for n in series_names(curve, s))]

    todo = {curve: wanted(curve) for curve in CURVES}
    if not any(todo.values()):
        return []
    params, pipe, sample = _sample()
    figs = []
    if todo["berries"]:
        figs += berry_curves(todo["berries"], quick, params, sample.calibration)
    if todo["pixels"]:
        figs += pixel_curves(todo["pixels"], quick, params, pipe, sample)
    if todo["depth"]:
        figs += depth_curves(quick, pipe, sample)
    return figs
