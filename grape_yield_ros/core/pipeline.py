"""The pipeline core: one call per frame, no ROS. Driven offline by ``grape-yield process``
and live by the node graph, so both give the same numbers on the same input.

Stages so far (design.md): depth filter -> persistence peaks -> SDF edge filter ->
autoencoder -> 3D -> berries (prior radius, paper eq. 9-10) -> [YOLO, snapping, fusion] ->
sizes (:mod:`.sizing`) -> yield figures, plus
the registered, coloured point cloud.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .berries import Berries, YieldFigures, yield_figures
from .fusion import background_bunches, fuse, merge_converged, snapped_yolo_berries
from .depth_berries import DepthBerryDetector, DepthPeaks, berries_from_peaks
from .depth_filter import smooth_depth
from .params import PipelineParams
from .registration import Registration
from .sizing import size_berries
from .types import Calibration, Frame

DETECTORS = ("fused", "yolo", "peaks")


@dataclass
class FrameResult:
    """Everything one frame produced. ``cloud``: (points (N,3) float32 depth frame, colours (N,3) BGR)."""

    frame: Frame
    peaks: DepthPeaks
    berries: Berries
    figures: YieldFigures
    cloud: tuple[np.ndarray, np.ndarray] | None = None
    timings_ms: dict = field(default_factory=dict)
    #: the YOLO boxes (full-resolution colour pixels) where the detector ran, else None
    detections: object = None
    #: what went wrong with this frame without stopping it (a colour image that does not decode)
    warnings: list = field(default_factory=list)
    #: what sizing did (:class:`.sizing.SizingInfo`), None where the berries kept the prior untouched
    sizing: object = None


def cloud_reduction(frame: Frame, configured: int) -> int:
    """The JPEG decode reduction for colouring the cloud: ``configured``, or with 0 the largest of
    1, 2, 4, 8 that keeps the colour image at least as wide as the depth image."""
    if configured:
        return configured
    from .image import largest_reduction

    return largest_reduction(frame.calibration.color.width, frame.depth_m.shape[1])


def frame_cloud(frame: Frame, depth_m: np.ndarray, reg: Registration, reduction: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """The frame's coloured cloud from (filtered) depth: (points (N, 3) float32 m, colours (N, 3) BGR).

    Colour is sampled from the image decoded at :func:`cloud_reduction`; the z-buffer is
    at the depth image's width (the paper's 640x480 colour grid), one point per cell.
    """
    img = frame.color_image(cloud_reduction(frame, reduction))
    dw = depth_m.shape[1]
    zsize = (dw, max(1, round(dw * img.shape[0] / img.shape[1])))
    pts, cols, _ = reg.colored_cloud(depth_m, img, zbuffer_size=zsize)
    return pts, cols


class RegistrationCache:
    """One :class:`Registration` per (calibration, registration params) object pair, kept
    while they stay the same objects (frames of one input share their Calibration)."""

    def __init__(self, size: int = 8):
        self.size = size
        self._hits: dict[tuple[int, int], tuple[Calibration, object, Registration]] = {}

    def get(self, calib: Calibration, params) -> Registration:
        key = (id(calib), id(params))
        hit = self._hits.get(key)
        if hit is None or hit[0] is not calib or hit[1] is not params:
            if len(self._hits) >= self.size:
                self._hits.clear()
            hit = (calib, params, Registration(calib, params))
            self._hits[key] = hit
        return hit[2]


def expected_min_berry_px(depth_m: np.ndarray, calib: Calibration, params: PipelineParams) -> float | None:
    """The smallest berry of the bunch of interest to expect in the full-resolution colour image, px:
    a berry of the prior radius at ``yolo.depth_range_factor`` times the near surface (the
    ``yolo.near_depth_percentile`` of the valid depth). None where the frame has no valid depth."""
    d = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if d.size == 0:
        return None
    z = float(np.percentile(d, params.yolo.near_depth_percentile)) * params.yolo.depth_range_factor
    f = 0.5 * (calib.color.fx + calib.color.fy)
    return 2.0 * params.berry.prior_radius_mm * 1e-3 * f / z


class Pipeline:
    """Runs the enabled stages on frames.

    ``detector``: ``"peaks"`` (depth only), ``"yolo"`` (YOLO berries in the colour image, each
    snapped to the depth peak it sits on) or ``"fused"`` (those and the depth berries as one
    set, :mod:`.fusion`).
    The autoencoder follows ``params.autoencoder`` (``enabled``, ``model_path``), the YOLO
    model ``params.yolo`` (not loaded with ``load_yolo=False``: a stage that only combines boxes
    found elsewhere). ``cloud``: also build the coloured cloud.
    """

    def __init__(self, params: PipelineParams | None = None, detector: str = "peaks",
                 cloud: bool = True, load_yolo: bool = True):
        from ..errors import GrapeYieldError

        if detector not in DETECTORS:
            raise GrapeYieldError(f"detector {detector!r} is not one of {DETECTORS}")
        self.params = params or PipelineParams.defaults()
        self.detector = detector
        self.depth = DepthBerryDetector(self.params)
        self.yolo = None
        if detector in ("yolo", "fused") and load_yolo:
            from .yolo import YoloDetector
            self.yolo = YoloDetector(self.params.yolo)
        self.cloud = cloud
        self._registrations = RegistrationCache()

    def registration(self, calib: Calibration) -> Registration:
        """The (cached) Registration for a calibration."""
        return self._registrations.get(calib, self.params.registration)

    def driver_check(self, frame: Frame) -> dict | None:
        """The frame's calibration against the driver's own ``depth_to_rgb`` of the same capture
        (:meth:`Registration.agreement` on the unfiltered depth), with ``agrees``: at most
        ``registration.driver_check_max_in_front`` of the pixels land in front of the driver's
        surface. None when the frame has no such image (the driver was not asked for it)."""
        registered = frame.extras.get("depth_to_rgb")
        if registered is None:
            return None
        rp = self.params.registration
        r = self.registration(frame.calibration).agreement(frame.depth_m, registered, rp.driver_check_tolerance_m,
                                                            rp.driver_check_tolerance_rel)
        r["agrees"] = None if r["in_front_share"] is None else r["in_front_share"] <= rp.driver_check_max_in_front
        return r

    def detect_colour(self, frame: Frame, depth_m: np.ndarray):
        """YOLO on the frame's colour image over the scales its depth calls for; boxes in
        full-resolution colour pixels."""
        calib = frame.calibration
        W, H = calib.color.width, calib.color.height
        scales = self.yolo.pyramid_scales(W, H, expected_min_berry_px(depth_m, calib, self.params))
        # decode once, at the finest scale's reduction where libjpeg can (1/2, 1/4, 1/8)
        red = max([r for r in (1, 2, 4, 8) if 1.0 / r >= scales[0] - 1e-9] or [1])
        img = frame.color_image(red)
        det = self.yolo.detect_pyramid(img, scales=[s * red for s in scales])
        det.xyxy = det.xyxy * np.array([W / img.shape[1], H / img.shape[0]] * 2)
        return det

    # -- the stages, one call each (the nodes of the graph call these; process() chains them) -------
    @property
    def prior_radius_m(self) -> float:
        return self.params.berry.prior_radius_mm / 1000.0

    def depth_stage(self, frame: Frame) -> DepthPeaks:
        """Confidence filter, peaks, edge filter, autoencoder, 3D (:class:`.DepthBerryDetector`)."""
        return self.depth.detect(frame)

    def depth_berries(self, peaks: DepthPeaks) -> Berries:
        """The depth berries: a sphere of the prior radius behind each kept peak (eq. 9-10)."""
        return berries_from_peaks(peaks, self.prior_radius_m)

    def colour_detections(self, frame: Frame, depth_m: np.ndarray) -> tuple[object, list[str]]:
        """(YOLO boxes or None, warnings): None where this detector runs no YOLO, where the frame has
        no colour, or where its colour does not decode (said in the warnings)."""
        from ..errors import ConversionError

        if self.yolo is None or (frame.color is None and frame.color_compressed is None):
            return None, []
        try:
            return self.detect_colour(frame, depth_m), []
        except ConversionError as exc:
            return None, [f"colour image not decoded ({exc}): no YOLO berries in this frame"]

    def combine(self, frame: Frame, det, depth_m: np.ndarray, depth_berries: Berries,
                smoothed_m: np.ndarray | None = None) -> Berries:
        """The frame's berries before sizing, by ``detector``: YOLO boxes snapped to the depth and
        merged where they converged (``yolo``), those and the depth berries as one set (``fused``),
        or the depth berries (``peaks``; also ``fused`` where ``det`` is None: no colour to see);
        then, whatever the detector, the berries of bunches further back are dropped
        (:func:`.fusion.background_bunches`).
        ``depth_m``: the filtered depth; ``smoothed_m``: its ``peaks.smooth_px`` mean (made here
        when not given)."""
        R = self.prior_radius_m
        if det is None:
            berries = Berries() if self.detector == "yolo" else depth_berries
        else:
            if smoothed_m is None:
                smoothed_m = smooth_depth(depth_m, self.params.peaks.smooth_px)
            reg = self.registration(frame.calibration)
            berries, _ = snapped_yolo_berries(det, depth_m, smoothed_m, reg, R, self.params.snapping)
            berries = merge_converged(berries, R, self.params.fusion)
            if self.detector == "fused":
                cam_c = reg.calib.color
                berries = fuse(berries, depth_berries, R, self.params.fusion, 0.5 * (cam_c.fx + cam_c.fy))
        fp = self.params.fusion
        back = background_bunches(berries.centres_m, fp.bunch_link_radii * R, fp.background_behind_m)
        return berries.take(~back) if back.any() else berries

    def size(self, berries: Berries, frame: Frame, depth_m: np.ndarray) -> tuple[Berries, object, list[str]]:
        """(sized berries, :class:`.sizing.SizingInfo` or None, warnings), by ``sizing.method``. A
        method that reads the colour leaves the prior where the frame's colour is missing or does
        not decode (said in the warnings)."""
        from ..errors import ConversionError

        has_colour = frame.color is not None or frame.color_compressed is not None
        if not len(berries) or not (has_colour or self.params.sizing.method in ("depth", "grown", "prior")):
            return berries, None, []
        try:
            sized, info = size_berries(berries, frame, self.params, depth_m,
                                       self.registration(frame.calibration).depth_camera(depth_m.shape))
            return sized, info, []
        except ConversionError as exc:
            return berries, None, [f"colour image not decoded ({exc}): berries keep the prior radius"]

    def figures(self, berries: Berries) -> YieldFigures:
        return yield_figures(berries, self.params.sections["yield"].berry_density_g_per_ml)

    def cloud_of(self, frame: Frame, depth_m: np.ndarray) -> tuple[tuple | None, list[str]]:
        """(the coloured cloud or None, warnings): None without colour, or where it does not decode."""
        from ..errors import ConversionError

        if frame.color is None and frame.color_compressed is None:
            return None, []
        try:
            return frame_cloud(frame, depth_m, self.registration(frame.calibration),
                               self.params.registration.cloud_color_reduction), []
        except ConversionError as exc:
            return None, [f"colour image not decoded ({exc}): no coloured cloud"]

    def process(self, frame: Frame) -> FrameResult:
        """One frame through the stages. A colour image that cannot be decoded does not stop the
        frame: it is reported in ``warnings``, and the frame goes on with its depth (``fused``:
        the depth berries; ``yolo``: none; no coloured cloud)."""
        t0 = time.perf_counter()
        peaks = self.depth_stage(frame)
        depth = peaks.filtered_depth
        t_depth = time.perf_counter()
        det, warnings = self.colour_detections(frame, depth)
        t_yolo = time.perf_counter()
        extra = {"yolo": 1e3 * (t_yolo - t_depth)} if self.yolo is not None else {}
        if warnings:   # the colour does not decode: nothing later reads it
            frame = frame.replace(color=None, color_compressed=None)
        berries = self.combine(frame, det, depth, self.depth_berries(peaks), peaks.smoothed_depth)
        t_size = time.perf_counter()
        berries, sizing, w = self.size(berries, frame, depth)
        if w:
            warnings += w
            frame = frame.replace(color=None, color_compressed=None)
        t_sized = time.perf_counter()
        figures = self.figures(berries)
        t1 = time.perf_counter()
        cloud = None
        if self.cloud:
            cloud, w = self.cloud_of(frame, depth)
            warnings += w
        t2 = time.perf_counter()
        timings = {**peaks.timings_ms, **extra, "depth_stage": 1e3 * (t_depth - t0), "berries": 1e3 * (t1 - t0),
                   "sizing": 1e3 * (t_sized - t_size),
                   "cloud": 1e3 * (t2 - t1)}
        return FrameResult(frame, peaks, berries, figures, cloud, timings, det, warnings, sizing)
