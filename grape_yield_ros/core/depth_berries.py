"""Berries from the ToF depth alone (paper s.3 and s.4.1.2): the depth stage of the pipeline.

filter (confidence, range) -> 5x5 NaN-aware mean -> persistence peaks (threshold
``peaks.min_persistence_mm``, grown as (z / ``peaks.noise_ref_depth_m``)^2 beyond that
depth, as ToF noise grows) -> SDF edge filter on the unsmoothed valid mask -> at most
``peaks.max_peaks`` -> autoencoder outlier test -> 3D points in the depth optical frame
(eq. 1) -> colour pixels (eq. 2-4) -> berry centres (eq. 9-10, prior radius).

Every peak found (above the persistence threshold) is returned with the reason it was
kept or not, so that callers (``process``, ``make-dataset``, the ROS node, the
benchmarks) can show and count each stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .autoencoder import PeakAutoencoder
from .berries import Berries, centres_from_surface_points
from .depth_filter import filter_frame, smooth_depth
from .params import PipelineParams
from .peaks import PersistencePeaks, significant_peaks
from .registration import backproject, project
from .sdf import edge_mask, edge_threshold_px, inside_distance
from .types import Calibration, CameraModel, Frame


@dataclass
class DepthPeaks:
    """The peaks of one depth frame (N = peaks above the persistence threshold, strongest first).

    * ``u``, ``v`` (N,) int32: depth-image pixel (column, row).
    * ``depth_m`` (N,) float32: the peak's depth on the smoothed map, metres.
    * ``persistence_mm`` (N,) float64.
    * ``edge_distance_px`` (N,) float32: distance to the nearest edge of the valid mask.
    * ``edge_threshold_px`` (N,) float64: the distance it needed (7 px, or mm turned into px).
    * ``ae_error`` (N,) float64: autoencoder MSE, NaN where not scored (no model, or
      dropped by the edge filter first).
    * ``ae_threshold``: float, the MSE above which a peak is an outlier (NaN: no model).
    * ``kept`` (N,) bool: passed every enabled filter.
    * ``reason`` (N,) <U8: ``"kept"``, ``"edge"``, ``"ae"`` or ``"cap"`` (beyond max_peaks).
    * ``points_d`` (N, 3) float64: the peak's 3D point in the depth optical frame (m).
    * ``uv_color`` (N, 2) float64: that point in full-resolution colour pixels (NaN if behind).
    * ``filtered_depth`` (H, W) float32: the confidence/range-filtered depth (NaN removed).
    * ``smoothed_depth`` (H, W) float32: its NaN-aware box mean, on which the peaks, their
      depth and the autoencoder sub-maps are taken.
    * ``timings_ms``: per-stage wall time.
    """

    u: np.ndarray
    v: np.ndarray
    depth_m: np.ndarray
    persistence_mm: np.ndarray
    edge_distance_px: np.ndarray
    edge_threshold_px: np.ndarray
    ae_error: np.ndarray
    ae_threshold: float
    kept: np.ndarray
    reason: np.ndarray
    points_d: np.ndarray
    uv_color: np.ndarray
    filtered_depth: np.ndarray | None = None
    smoothed_depth: np.ndarray | None = None
    timings_ms: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.u.shape[0])

    def take(self, sel) -> "DepthPeaks":
        """Subset (boolean mask or indices), e.g. ``peaks.take(peaks.kept)``."""
        return DepthPeaks(self.u[sel], self.v[sel], self.depth_m[sel], self.persistence_mm[sel],
                          self.edge_distance_px[sel], self.edge_threshold_px[sel], self.ae_error[sel],
                          self.ae_threshold, self.kept[sel], self.reason[sel], self.points_d[sel],
                          self.uv_color[sel], self.filtered_depth, self.smoothed_depth, dict(self.timings_ms))

    @property
    def n_kept(self) -> int:
        return int(np.count_nonzero(self.kept))


def _depth_camera_for(calib: Calibration, shape: tuple[int, int]) -> CameraModel:
    cam = calib.depth
    h, w = shape
    return cam if (h, w) == (cam.height, cam.width) else cam.scaled(w, h)


def peak_points(u: np.ndarray, v: np.ndarray, depth_m: np.ndarray, calib: Calibration,
                apply_distortion: bool = True, depth_shape: tuple[int, int] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Depth pixels + depth -> (points (N, 3) in the depth optical frame, colour pixels (N, 2)).

    Colour pixels are in the full-resolution colour image of ``calib`` (paper eq. 1-4
    with lens distortion when ``apply_distortion``); NaN where the point projects
    behind the colour camera.
    """
    cam = _depth_camera_for(calib, depth_shape) if depth_shape else calib.depth
    pts = backproject(np.asarray(u, np.float64), np.asarray(v, np.float64), np.asarray(depth_m, np.float64),
                      cam, apply_distortion)
    pc = pts @ calib.R.T + calib.T
    uv, _ = project(pc, calib.color, apply_distortion)
    return pts, uv


class DepthBerryDetector:
    """The depth-only berry detector for one calibration.

    ``params``: :class:`~.params.PipelineParams` (sections ``depth_filter``, ``peaks``,
    ``edges``, ``autoencoder``, ``registration``, ``berry``); ``calibration``: the
    frame's :class:`~.types.Calibration` (a frame may bring its own, which then wins);
    ``model_path``: the autoencoder ONNX, ``None`` = ``params.autoencoder.model_path`` or
    the shipped model; the autoencoder is off when ``params.autoencoder.enabled`` is
    false or ``model_path=False``.
    """

    def __init__(self, params: PipelineParams | None = None, calibration: Calibration | None = None,
                 model_path=None):
        self.params = params or PipelineParams.defaults()
        self.calibration = calibration
        ae = self.params.autoencoder
        self.autoencoder: PeakAutoencoder | None = None
        if ae.enabled and model_path is not False:
            self.autoencoder = PeakAutoencoder(model_path or ae.model_path or None)

    def detect_depth(self, depth_m: np.ndarray, calibration: Calibration | None = None) -> DepthPeaks:
        """Peaks of an already filtered depth map (H, W) float32 metres, NaN = invalid.

        The map is smoothed (``peaks.smooth_px``) for the peaks and the autoencoder; the
        edge filter uses the unsmoothed valid mask (the paper's binary map).
        """
        calib = calibration or self.calibration
        depth_m = np.asarray(depth_m, dtype=np.float32)
        t0 = time.perf_counter()
        smooth = smooth_depth(depth_m, self.params.peaks.smooth_px)
        pp = self.params.peaks
        pk = significant_peaks(smooth, pp.min_persistence_mm)
        if pp.noise_ref_depth_m > 0 and len(pk):
            scale = np.maximum(1.0, (pk.depth_m.astype(np.float64) / pp.noise_ref_depth_m) ** 2)
            pk = pk.take(pk.persistence_mm >= pp.min_persistence_mm * scale)
        t1 = time.perf_counter()
        n = len(pk)
        ep = self.params.edges
        if n:
            inside = edge_mask(depth_m, ep.depth_jump_mm)
            dist = inside_distance(inside, ep.image_border_is_edge)[pk.v, pk.u]
        else:
            dist = np.zeros(0, np.float32)
        focal = np.nan
        if calib is not None:
            cam = _depth_camera_for(calib, depth_m.shape)
            focal = 0.5 * (cam.fx + cam.fy)
        thr = edge_threshold_px(pk.depth_m, focal, ep)
        reason = np.full(n, "kept", dtype="<U8")
        reason[~(dist >= thr)] = "edge"
        ok = np.flatnonzero(reason == "kept")
        if ok.size > self.params.peaks.max_peaks:       # strongest first already
            reason[ok[self.params.peaks.max_peaks:]] = "cap"
            ok = ok[:self.params.peaks.max_peaks]
        t2 = time.perf_counter()
        ae_err = np.full(n, np.nan)
        ae_thr = float("nan")
        if self.autoencoder is not None:
            ae_thr = self.autoencoder.info.threshold(self.params.autoencoder.mad_factor)
            if ok.size:
                ae_err[ok] = self.autoencoder.score_peaks(smooth, pk.u[ok], pk.v[ok])
                reason[ok[~(ae_err[ok] <= ae_thr)]] = "ae"
        t3 = time.perf_counter()
        if calib is not None:
            pts, uv = peak_points(pk.u, pk.v, pk.depth_m, calib, self.params.registration.apply_distortion,
                                  depth_m.shape)
        else:
            pts, uv = np.full((n, 3), np.nan), np.full((n, 2), np.nan)
        t4 = time.perf_counter()
        return DepthPeaks(pk.u, pk.v, pk.depth_m, pk.persistence_mm, dist.astype(np.float32), thr, ae_err, ae_thr,
                          reason == "kept", reason, pts, uv, depth_m, smooth,
                          {"peaks": 1e3 * (t1 - t0), "sdf": 1e3 * (t2 - t1), "autoencoder": 1e3 * (t3 - t2),
                           "points": 1e3 * (t4 - t3)})

    def detect(self, frame: Frame) -> DepthPeaks:
        """Filter the frame's depth by confidence (or IR) and range, then :meth:`detect_depth`."""
        t0 = time.perf_counter()
        depth = filter_frame(frame, self.params.depth_filter)
        t1 = time.perf_counter()
        out = self.detect_depth(depth, frame.calibration or self.calibration)
        out.timings_ms = {"filter": 1e3 * (t1 - t0), **out.timings_ms}
        return out


def berries_from_peaks(peaks: DepthPeaks, prior_radius_m: float, *, kept_only: bool = True) -> Berries:
    """Berry spheres at the kept peaks: centre one prior radius behind the peak along its ray
    (paper eq. 9-10), radius = the prior, score = 1 - AE error / threshold clipped to 0..1
    (1 without a model), source ``"peak"``."""
    p = peaks.take(peaks.kept) if kept_only else peaks
    finite = np.all(np.isfinite(p.points_d), axis=1)
    p = p.take(finite)
    centres = centres_from_surface_points(p.points_d, prior_radius_m)
    if np.isfinite(p.ae_threshold) and p.ae_threshold > 0:
        score = np.clip(1.0 - np.nan_to_num(p.ae_error, nan=0.0) / p.ae_threshold, 0.0, 1.0)
    else:
        score = np.ones(len(p))
    return Berries(centres, np.full(len(p), float(prior_radius_m)), p.uv_color, score, "peak")


def peaks_to_berries(peaks: DepthPeaks, params: PipelineParams | None = None) -> Berries:
    """:func:`berries_from_peaks` with ``params.berry.prior_radius_mm``."""
    params = params or PipelineParams.defaults()
    return berries_from_peaks(peaks, params.berry.prior_radius_mm / 1000.0)
