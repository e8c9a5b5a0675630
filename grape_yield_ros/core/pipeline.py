"""The pipeline core: one call per frame, no ROS. Driven offline by ``grape-yield process``
and live by the node graph, so both give the same numbers on the same input.

Stages so far (design.md): depth filter -> persistence peaks -> SDF edge filter ->
autoencoder -> 3D -> berries (prior radius, paper eq. 9-10) -> yield figures, plus
the registered, coloured point cloud.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .berries import Berries, YieldFigures, yield_figures
from .depth_berries import DepthBerryDetector, DepthPeaks, berries_from_peaks
from .params import PipelineParams
from .registration import Registration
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


def cloud_reduction(frame: Frame, configured: int) -> int:
    """The JPEG decode reduction for colouring the cloud: ``configured``, or with 0 the largest of
    1, 2, 4, 8 that keeps the colour image at least as wide as the depth image."""
    if configured:
        return configured
    w_color, w_depth = frame.calibration.color.width, frame.depth_m.shape[1]
    return max([r for r in (1, 2, 4, 8) if w_color / r >= w_depth] or [1])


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


class Pipeline:
    """Runs the enabled stages on frames.

    ``detector``: ``"peaks"`` (depth only) is what exists today; ``"yolo"`` and
    ``"fused"`` need the YOLO stage and are refused until it exists.
    The autoencoder follows ``params.autoencoder`` (``enabled``, ``model_path``).
    ``cloud``: also build the coloured cloud.
    """

    def __init__(self, params: PipelineParams | None = None, detector: str = "peaks",
                 cloud: bool = True):
        from ..errors import GrapeYieldError

        if detector not in DETECTORS:
            raise GrapeYieldError(f"detector {detector!r} is not one of {DETECTORS}")
        if detector != "peaks":
            raise GrapeYieldError(f"detector {detector!r} needs the YOLO stage, which this version does not "
                                  f"have yet; use --detector peaks")
        self.params = params or PipelineParams.defaults()
        self.detector = detector
        self.depth = DepthBerryDetector(self.params)
        self.cloud = cloud
        self._registrations = RegistrationCache()

    def registration(self, calib: Calibration) -> Registration:
        """The (cached) Registration for a calibration."""
        return self._registrations.get(calib, self.params.registration)

    def process(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        peaks = self.depth.detect(frame)
        berries = berries_from_peaks(peaks, self.params.berry.prior_radius_mm / 1000.0)
        figures = yield_figures(berries, self.params.sections["yield"].berry_density_g_per_ml)
        t1 = time.perf_counter()
        cloud = None
        if self.cloud and (frame.color is not None or frame.color_compressed is not None):
            cloud = frame_cloud(frame, peaks.filtered_depth, self.registration(frame.calibration),
                                self.params.registration.cloud_color_reduction)
        t2 = time.perf_counter()
        timings = {**peaks.timings_ms, "depth_stage": 1e3 * (t1 - t0), "cloud": 1e3 * (t2 - t1)}
        return FrameResult(frame, peaks, berries, figures, cloud, timings)
