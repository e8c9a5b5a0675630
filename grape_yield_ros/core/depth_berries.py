"""Berries from the ToF depth alone (paper s.3 and s.4.1.2): the depth stage of the pipeline.

filter (confidence / IR amplitude, range) -> berry candidates by ``peaks.method``:

* ``persistence`` (the paper): 5x5 NaN-aware mean -> persistence peaks (threshold
  ``peaks.min_persistence_mm``, grown as (z / ``peaks.noise_ref_depth_m``)^2 beyond that
  depth, as ToF noise grows) -> SDF edge filter on the unsmoothed valid mask (7 px, or
  ``edges.min_edge_distance_mm`` turned into px by depth);
* ``convexity`` (default; :mod:`.convexity`): berry-convex regions of the depth at the
  scale of a berry at each pixel's depth (r_px = prior radius * f / z), tested against
  the local depth noise, for area and for isotropy; one sphere centre per region. Finds
  the berries whose apex is hidden, and refuses leaves, canes, netting;
* ``both``: the persistence peaks that lie in a berry-convex region, plus the regions no
  kept peak explains;

plus, where the frame carries an active-IR image (Azure Kinect) and ``peaks.ir_domes`` is on
(``convexity`` and ``both``), the shaded berry domes of IR * range^2 (:mod:`.ir_domes`) whose
centre no berry found so far explains: the half-hidden berries whose depth cap is too small
for the noise;

-> at most ``peaks.max_peaks`` -> autoencoder outlier test (scale-normalised sub-maps for
models that carry ``submap_radii``) -> 3D points in the depth optical frame (eq. 1) ->
colour pixels (eq. 2-4) -> berry centres (eq. 9-10, prior radius).

Every candidate found is returned with the reason it was kept or not, so that callers
(``process``, ``make-dataset``, the ROS node, the benchmarks) can show and count each stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from .autoencoder import PeakAutoencoder
from .berries import Berries, centres_from_surface_points
from .convexity import convex_berries, worker_pool
from .depth_filter import filter_frame, smooth_depth
from .ir_domes import find_candidates, fit_candidates
from .params import PipelineParams
from .peaks import PersistencePeaks, significant_peaks
from .registration import backproject, project
from .sdf import edge_mask, edge_threshold_px, inside_distance
from .types import Calibration, CameraModel, Frame
from .voids import void_candidates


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
    * ``reason`` (N,) <U8: ``"kept"``, ``"edge"``, ``"flat"`` (a persistence peak whose pixel is
      not berry-convex, ``peaks.method = both``), ``"dup"`` (a convex region whose centre a kept
      peak already explains), ``"ae"`` or ``"cap"`` (beyond max_peaks).
    * ``source`` (N,) <U11: ``"persistence"`` (a persistence peak: ``u, v`` its pixel,
      ``points_d`` the peak's surface point) or ``"convexity"`` (a berry-convex region,
      :mod:`.convexity`: ``u, v`` its sphere centre's pixel, ``points_d`` the point of the
      fitted sphere nearest the camera on the centre's ray, ``persistence_mm`` the region's
      depth range, ``edge_distance_px`` NaN) or ``"ir_dome"`` (a shaded dome of the IR image,
      :mod:`.ir_domes`: ``u, v`` its centre's pixel, ``points_d`` as for convexity,
      ``persistence_mm`` and ``edge_distance_px`` NaN) or ``"saturated"`` (a berry whose centre
      reads no depth, :mod:`.voids`: ``u, v`` the void's centroid, the rest as for an IR dome).
    * ``points_d`` (N, 3) float64: the peak's 3D point in the depth optical frame (m).
    * ``uv_color`` (N, 2) float64: that point (convexity entries: the fitted sphere's centre) in
      full-resolution colour pixels (NaN if behind).
    * ``filtered_depth`` (H, W) float32: the confidence/range-filtered depth (NaN removed).
    * ``smoothed_depth`` (H, W) float32: its NaN-aware ``smooth_px`` box mean, on which the
      peaks, their depth and the autoencoder sub-maps are taken (a property: computed on first
      access when the detector did not need it, e.g. convexity without the autoencoder).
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
    _smoothed: np.ndarray | None = None
    timings_ms: dict = field(default_factory=dict)
    source: np.ndarray | None = None
    smooth_px: int = 5

    def __post_init__(self):
        if self.source is None:
            self.source = np.full(self.u.shape[0], "persistence", dtype="<U11")

    def __len__(self) -> int:
        return int(self.u.shape[0])

    @property
    def smoothed_depth(self) -> np.ndarray | None:
        if self._smoothed is None and self.filtered_depth is not None:
            self._smoothed = smooth_depth(self.filtered_depth, self.smooth_px)
        return self._smoothed

    def take(self, sel) -> "DepthPeaks":
        """Subset (boolean mask or indices), e.g. ``peaks.take(peaks.kept)``."""
        return DepthPeaks(self.u[sel], self.v[sel], self.depth_m[sel], self.persistence_mm[sel],
                          self.edge_distance_px[sel], self.edge_threshold_px[sel], self.ae_error[sel],
                          self.ae_threshold, self.kept[sel], self.reason[sel], self.points_d[sel],
                          self.uv_color[sel], self.filtered_depth, self._smoothed, dict(self.timings_ms),
                          self.source[sel], self.smooth_px)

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
        self._ray_cache: dict = {}
        self.autoencoder: PeakAutoencoder | None = None
        if ae.enabled and model_path is not False:
            self.autoencoder = PeakAutoencoder(model_path or ae.model_path or None)

    def _rays(self, cam: CameraModel) -> np.ndarray | None:
        """(2, H, W) float32 undistorted normalised rays of every depth pixel (cached per camera)."""
        if not (self.params.registration.apply_distortion and cam.has_distortion):
            return None
        key = (cam.width, cam.height, tuple(np.asarray(cam.K).ravel()), tuple(np.asarray(cam.D).ravel()))
        hit = self._ray_cache.get(key)
        if hit is None:
            vv, uu = np.mgrid[0:cam.height, 0:cam.width]
            pts = backproject(uu.ravel(), vv.ravel(), 1.0, cam, True)
            hit = pts[:, :2].T.reshape(2, cam.height, cam.width).astype(np.float32)
            self._ray_cache = {key: hit}
        return hit

    def _sphere_rows(self, centres: np.ndarray, u, v, pers, reason, source: str, calib: Calibration, R: float):
        """Candidate rows (u, v, depth, persistence, edge distance, edge threshold, reason,
        points_d, uv_color, source) for berries found as sphere centres (convexity, IR domes):
        ``u, v`` their depth pixels, ``points_d`` the sphere's point nearest the camera on the
        centre's ray and the depth its z, ``uv_color`` the centre in colour, no edge distance."""
        m = len(centres)
        with np.errstate(invalid="ignore", divide="ignore"):
            apex = centres - R * (centres / np.linalg.norm(centres, axis=1, keepdims=True))
        cuv, _ = project(centres @ calib.R.T + calib.T, calib.color, self.params.registration.apply_distortion)
        return (np.asarray(u).astype(np.int32), np.asarray(v).astype(np.int32), apex[:, 2].astype(np.float32),
                np.asarray(pers, np.float64), np.full(m, np.nan, np.float32), np.zeros(m), reason, apex, cuv,
                np.full(m, source, dtype="<U11"))

    def detect_depth(self, depth_m: np.ndarray, calibration: Calibration | None = None,
                     ir: np.ndarray | None = None, confidence: np.ndarray | None = None) -> DepthPeaks:
        """Berry candidates of an already filtered depth map (H, W) float32 metres, NaN = invalid.

        ``peaks.method``: the paper's persistence peaks (on the ``peaks.smooth_px`` mean, edge
        filter on the unsmoothed valid mask), berry-convex regions (:mod:`.convexity`), or
        both (the peaks that are berry-convex at their pixel, plus the convex regions whose
        centre no kept peak explains). Convexity needs the calibration (the focal length
        turns the berry radius into pixels); without one only persistence peaks are found.
        ``ir``: the frame's active-IR image (same pixels), if any: with ``peaks.ir_domes`` the
        shaded domes of :mod:`.ir_domes` whose centre no berry found so far explains are added.
        ``confidence``: the frame's confidence (or IR) map, if any: with ``peaks.saturation_voids``
        the berries of :mod:`.voids` (saturated centres) that no berry so far explains are added.
        """
        calib = calibration or self.calibration
        depth_m = np.asarray(depth_m, dtype=np.float32)
        pp = self.params.peaks
        R = self.params.berry.prior_radius_mm / 1000.0
        use_pers = pp.method in ("persistence", "both") or calib is None
        use_cvx = pp.method in ("convexity", "both") and calib is not None
        t0 = time.perf_counter()
        # the smoothed map serves the persistence peaks and the autoencoder; else it is made on demand
        smooth = None
        if use_pers:
            smooth = smooth_depth(depth_m, pp.smooth_px)
        elif self.autoencoder is not None:      # only the autoencoder needs it: made on the worker meanwhile
            smooth = worker_pool().submit(smooth_depth, depth_m, pp.smooth_px)
        if use_pers:
            pk = significant_peaks(smooth, pp.min_persistence_mm)
            if pp.noise_ref_depth_m > 0 and len(pk):
                scale = np.maximum(1.0, (pk.depth_m.astype(np.float64) / pp.noise_ref_depth_m) ** 2)
                pk = pk.take(pk.persistence_mm >= pp.min_persistence_mm * scale)
        else:
            pk = PersistencePeaks.empty()
        t1 = time.perf_counter()
        n = len(pk)
        ep = self.params.edges
        if n:
            inside = edge_mask(depth_m, ep.depth_jump_mm)
            dist = inside_distance(inside, ep.image_border_is_edge)[pk.v, pk.u]
        else:
            dist = np.zeros(0, np.float32)
        focal = np.nan
        cam = None
        if calib is not None:
            cam = _depth_camera_for(calib, depth_m.shape)
            focal = 0.5 * (cam.fx + cam.fy)
        thr = edge_threshold_px(pk.depth_m, focal, ep)
        reason = np.full(n, "kept", dtype="<U8")
        reason[~(dist >= thr)] = "edge"
        t2 = time.perf_counter()
        if calib is not None:
            pts, uv = peak_points(pk.u, pk.v, pk.depth_m, calib, self.params.registration.apply_distortion,
                                  depth_m.shape)
        else:
            pts, uv = np.full((n, 3), np.nan), np.full((n, 2), np.nan)
        u, v, dep, pers = pk.u, pk.v, pk.depth_m, pk.persistence_mm
        source = np.full(n, "persistence", dtype="<U11")
        edge_d = dist.astype(np.float32)
        domes = None
        if use_cvx and ir is not None and pp.ir_domes:
            # the IR domes' candidates need no other berry: found on their own thread meanwhile
            domes = worker_pool("ir_domes").submit(
                find_candidates, depth_m, ir, cam, R, min_response=pp.ir_min_response,
                min_radius_px=pp.ir_min_radius_px, rays=self._rays(cam),
                radius_ratios=(1.0, pp.ir_small_radius) if pp.ir_small_radius > 0 else (1.0,))
        voids = None
        if use_cvx and pp.saturation_voids:
            # the saturated voids need no other berry either: found meanwhile, merged below
            voids = worker_pool("voids").submit(
                void_candidates, depth_m, cam.fx, cam.fy, cam.cx, cam.cy, R, confidence=confidence,
                rays=self._rays(cam), max_ratio=pp.void_max_ratio, min_fill=pp.void_min_fill,
                confidence_quantile=pp.void_confidence_quantile)
        if use_cvx:
            cb = convex_berries(depth_m, cam.fx, cam.fy, cam.cx, cam.cy, R, sigma_radii=pp.convex_sigma_radii,
                                jump_radii=pp.convex_jump_radii, jump_slope=pp.convex_jump_slope,
                                min_curvature_ratio=pp.convex_min_curvature,
                                max_curvature_ratio=pp.convex_max_curvature, min_area_ratio=pp.convex_min_area,
                                max_area_ratio=pp.convex_max_area, merge_radii=pp.merge_radii,
                                threshold_levels=pp.convex_levels, noise_sigmas=pp.convex_noise_sigmas,
                                min_significance=pp.convex_min_significance,
                                min_sigma_px=pp.convex_min_sigma_px, min_isotropy=pp.convex_min_isotropy,
                                step_sigmas=pp.convex_step_sigmas, jump_sigmas=pp.convex_jump_sigmas,
                                min_area_occluded=pp.convex_min_area_occluded,
                                occluded_fraction=pp.convex_occluded_fraction,
                                occluder_radii=pp.convex_occluder_radii,
                                min_radius_px=pp.convex_min_radius_px, min_evidence=pp.convex_min_evidence,
                                min_evidence_occluded=pp.convex_min_evidence_occluded,
                                evidence_behind_radii=pp.convex_evidence_behind_radii,
                                evidence_min_ratio=pp.convex_evidence_min_ratio,
                                fragment_area=pp.convex_fragment_area,
                                fragment_neighbour_radii=pp.convex_fragment_neighbour_radii, want_mask=n > 0,
                                rays=self._rays(cam))
            m = len(cb)
            ccen = cb.centres_m
            creason = np.full(m, "kept", dtype="<U8")
            if n:
                # a persistence peak must lie in a berry-sized convex region (leaves, netting knots,
                # canes do not): within one pixel of the regions that passed the convexity tests
                near = cv2.dilate(cb.berry_mask.view(np.uint8), np.ones((3, 3), np.uint8))
                flat = near[pk.v, pk.u] == 0
                reason[(reason == "kept") & flat] = "flat"
                ok_p = reason == "kept"
                if m and ok_p.any():
                    pc = centres_from_surface_points(pts[ok_p], R)
                    dd = np.linalg.norm(ccen[:, None, :] - pc[None], axis=2)
                    creason[np.nanmin(dd, axis=1) < pp.merge_radii * R] = "dup"
            duv, _ = project(ccen, cam, self.params.registration.apply_distortion)
            H, W = depth_m.shape
            cu = np.clip(np.nan_to_num(np.rint(duv[:, 0]), nan=0), 0, W - 1)
            cvv = np.clip(np.nan_to_num(np.rint(duv[:, 1]), nan=0), 0, H - 1)
            cols = [u, v, dep, pers, edge_d, thr, reason, pts, uv, source]
            cols = [np.concatenate(c) for c in zip(cols, self._sphere_rows(ccen, cu, cvv, cb.cap_mm, creason,
                                                                           "convexity", calib, R))]
            t_ir = time.perf_counter()
            if domes is not None:
                have = centres_from_surface_points(cols[7][cols[6] == "kept"], R)
                dm = fit_candidates(domes.result(), cam, min_ncc=pp.ir_min_ncc, max_residual=pp.ir_max_residual,
                                    min_valid=pp.ir_min_valid, max_behind=pp.ir_max_behind,
                                    search_radii=pp.ir_search_radii,
                                    apply_distortion=self.params.registration.apply_distortion, known_m=have,
                                    merge_radii=pp.merge_radii)
                k = len(dm)
                cols = [np.concatenate(c) for c in zip(cols, self._sphere_rows(
                    dm.centres_m, dm.uv[:, 0], dm.uv[:, 1], np.full(k, np.nan), np.full(k, "kept", dtype="<U8"),
                    "ir_dome", calib, R))]
            t_ir = time.perf_counter() - t_ir
            t_v = time.perf_counter()
            if voids is not None:
                have = centres_from_surface_points(cols[7][cols[6] == "kept"], R)
                sv = voids.result().merged(have, pp.merge_radii * R)
                k = len(sv)
                cols = [np.concatenate(c) for c in zip(cols, self._sphere_rows(
                    sv.centres_m, np.rint(sv.uv[:, 0]), np.rint(sv.uv[:, 1]), np.full(k, np.nan),
                    np.full(k, "kept", dtype="<U8"), "saturated", calib, R))]
            t_v = time.perf_counter() - t_v
            u, v, dep, pers, edge_d, thr, reason, pts, uv, source = cols
        else:
            t_ir = t_v = 0.0
        ok = np.flatnonzero(reason == "kept")
        if ok.size > pp.max_peaks:       # strongest first already
            reason[ok[pp.max_peaks:]] = "cap"
            ok = ok[:pp.max_peaks]
        t3 = time.perf_counter()
        N = reason.size
        ae_err = np.full(N, np.nan)
        if smooth is not None and not isinstance(smooth, np.ndarray):
            smooth = smooth.result()
        ae_thr = float("nan")
        if self.autoencoder is not None:
            ae_thr = self.autoencoder.info.threshold(self.params.autoencoder.mad_factor)
            if ok.size:
                ae_err[ok] = self.autoencoder.score_peaks(smooth, u[ok], v[ok], depth_ref_m=dep[ok], focal_px=focal,
                                                          radius_m=R)
                reason[ok[~(ae_err[ok] <= ae_thr)]] = "ae"
        t4 = time.perf_counter()
        return DepthPeaks(u, v, dep, pers, edge_d, thr, ae_err, ae_thr, reason == "kept", reason, pts, uv,
                          depth_m, smooth,
                          {"peaks": 1e3 * (t1 - t0), "sdf": 1e3 * (t2 - t1),
                           "convexity": 1e3 * (t3 - t2 - t_ir - t_v), "ir_domes": 1e3 * t_ir, "voids": 1e3 * t_v,
                           "autoencoder": 1e3 * (t4 - t3)}, source, pp.smooth_px)

    def detect(self, frame: Frame) -> DepthPeaks:
        """Filter the frame's depth by confidence (or IR) and range, then :meth:`detect_depth`."""
        t0 = time.perf_counter()
        depth = filter_frame(frame, self.params.depth_filter)
        t1 = time.perf_counter()
        conf = frame.confidence if frame.confidence is not None else frame.ir
        out = self.detect_depth(depth, frame.calibration or self.calibration, ir=frame.ir, confidence=conf)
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

