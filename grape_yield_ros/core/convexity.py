"""Berry-scale convexity of a depth map: berries whose apex is hidden (paper s.3's missed berries).

The persistence peaks (paper s.3) find a berry only where its apex - the point nearest
the camera - is visible: a berry half hidden behind a neighbour has no local depth
minimum, so it is missed (the paper: "the centres of those grapes were occluded").
The visible part of such a berry is still a piece of a near-spherical cap of radius
4-10 mm: curved *towards the camera in every direction* with both principal curvatures
about 1/R. The physical differences this module uses:

* leaves are nearly flat at berry scale (principal curvatures << 1/R);
* canes, rachis and pedicels are cylinders: convex in one direction only (the smaller
  principal curvature is ~0);
* netting strings are far narrower than a berry and stand in front of the background
  with a large depth step; the surface is cut at such steps (see below), so a string
  gives no berry-sized surface at all;
* between two touching berries the surface folds (a concave crease or a step), so the
  convex regions of neighbouring berries come apart, one region per berry.

Algorithm (all sizes follow the expected berry radius in pixels at each pixel's depth,
``r_px = R f / z``, so the same scene at another distance gives the same berries):

1. Cut the surface at depth steps: a pixel whose 4-neighbour differs by more than
   ``jump_radii * R``, ``jump_slope`` pixel pitches (``z / f``) and ``jump_sigmas`` standard
   deviations of the difference of two pixels' noise is dropped (occlusion boundaries,
   strings in front of leaves; the pitch term keeps steep berry rims at range, the noise
   term keeps a noisy surface whole: :func:`block_noise`, a median that steps do not inflate).
2. Scale levels ``r_px = 3 * 2^(3 l / 4)`` px; a pixel belongs to the level nearest its
   own ``r_px`` (none below ``min_radius_px``, 4.5 px by default: even a noise-free
   isolated sphere is resolved only from about 5.5 px at the smallest smoothing). For
   each level present: NaN-aware smoothing (normalised convolution, two box passes ~ a Gaussian of
   ``sigma = max(sigma_radii * r_px, min_sigma_px)``, corrected to first order where the
   window is one-sided), over the level's bounding box only.
3. At each pixel, from its level's smoothed map: slopes and second differences (step
   ``step_sigmas * sigma`` px, on a map smoothed by that much) in metric units (pixel
   pitch ``z / f``), then the principal curvatures of the surface
   ``z(X, Y)`` (first and second fundamental forms of the Monge patch) - exactly
   ``1/R`` on a sphere of radius R, whatever the slope.
4. Berry-convex pixels: smaller principal curvature >= ``min_curvature_ratio / R`` and at
   least ``noise_sigmas`` standard deviations of the curvature the local depth noise gives
   (:func:`local_noise`; range- and amplitude-aware without a noise model), and
   mean curvature <= ``max_curvature_ratio / R``.
5. Connected regions (8-connected) of berry-convex pixels; a region is a berry when its
   area is at least ``min_area_ratio * pi * r_px^2`` and at most
   ``max_area_ratio * pi * r_px^2``, its mean curvature is significant against the local
   depth noise (``min_significance``), and it is curved alike in both directions (mean
   smaller / mean larger principal curvature >= ``min_isotropy``: a sphere 1, a cane 0).
   A region below the area limit but at least ``min_area_occluded`` is still a berry when
   the berry is hidden: at least ``occluded_fraction`` of its sphere's projected disk is a
   surface nearer than the sphere by ``occluder_radii * R`` (the neighbour or leaf in front;
   a pixel counts only with its 4-neighbours, so netting strings do not). A half-hidden
   berry shows a small convex sliver; a small convex blob on an unoccluded leaf is noise.
   In a frame whose noise is spatially correlated (:func:`correlation_ratio`
   at least ``evidence_min_ratio``), which the per-pixel noise estimate (independent pixels)
   understates, a region must also show a sphere's relief over its whole berry by
   ``min_evidence`` noise stds measured at that scale (``min_evidence_occluded`` where its
   sphere is hidden as above): :mod:`.depth_evidence`. There a region down to ``fragment_area``
   (a berry's region that the correlated noise broke up) is a candidate too, kept only with
   that evidence and within ``fragment_neighbour_radii`` radii of a berry found whole (the
   neighbour that hides the rest of it).
6. Centre of each region: every pixel's surface point pushed one radius along the
   inward surface normal (the centre of the sphere that the pixel's surface patch lies
   on), averaged over the region (weights: the smaller curvature). Regions are taken at
   ``threshold_levels`` curvature thresholds; centres closer than ``merge_radii * R`` are
   merged (a region split by noise; the lowest threshold's region wins, then the larger).

Cost (issue 4: the whole depth stage <= 20 ms per 640x480 frame on 2 cores): levels whose
box widths are the same share one convolution (over their boxes' union), the first-order
correction is only computed where a level's curvature stencil reaches, and the noise map,
every other convolution group and half of the curvature rows run on one worker thread
(the kernels release the GIL). The results are those of the plain computation, bit for bit.

Depth: (H, W) float32 metres, NaN invalid. Pixels: depth image (u = column, v = row).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from .depth_evidence import immerkaer_at as _immerkaer_at, noise_model, sphere_evidence

#: smallest level's expected berry radius in px, and the ratio between levels
_R0_PX = 3.0
_LEVEL_STEP = 2.0 ** 0.75


@dataclass
class ConvexBerries:
    """Berry candidates from convex regions (N of them, largest region first).

    * ``centres_m`` (N, 3) float64: sphere centre in the depth optical frame, metres.
    * ``radius_m`` (N,) float64: the radius used (the prior).
    * ``u``, ``v`` (N,) float64: the centre projected into the depth image (pinhole), px.
    * ``apex_depth_m`` (N,) float64: depth of the sphere's point nearest the camera.
    * ``area_ratio`` (N,) float64: region area / (pi r_px^2).
    * ``cap_mm`` (N,) float64: depth range of the region's pixels (the visible cap height).
    * ``curvature`` (N,) float64: median smaller principal curvature x R (1 = a sphere of radius R).
    * ``labels`` (H, W) int32: region label per pixel at the lowest threshold (0 = none), for display.
    * ``kmin`` (H, W) float32: the smaller principal curvature map (1/m, NaN where undefined or
      below ``noise_sigmas`` noise standard deviations).
    * ``significance`` (N,): the region's mean curvature over its noise standard deviation.
    * ``berry_mask`` (H, W) bool: pixels of the regions that passed the area and significance tests.
    """

    centres_m: np.ndarray
    radius_m: np.ndarray
    u: np.ndarray
    v: np.ndarray
    apex_depth_m: np.ndarray
    area_ratio: np.ndarray
    cap_mm: np.ndarray
    curvature: np.ndarray
    labels: np.ndarray | None = None
    kmin: np.ndarray | None = None
    significance: np.ndarray | None = None
    berry_mask: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.centres_m.shape[0])

    @classmethod
    def empty(cls, shape=(0, 0)) -> "ConvexBerries":
        z = np.zeros(0)
        return cls(np.zeros((0, 3)), z, z, z, z, z, z, z, np.zeros(shape, np.int32),
                   np.full(shape, np.nan, np.float32), z, np.zeros(shape, bool))


def cut_at_steps(depth_m: np.ndarray, jump_m: np.ndarray | float) -> np.ndarray:
    """(H, W) float32 copy of ``depth_m`` with NaN at both pixels of any 4-neighbour step > ``jump_m``
    (scalar or (H, W) per pixel, metres; a pair uses the smaller of its two thresholds)."""
    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    j = np.ascontiguousarray(np.broadcast_to(np.asarray(jump_m, np.float32), d.shape))
    return _cut(d, j)


@numba.njit(cache=True, nogil=True)
def _cut(d, j):
    H, W = d.shape
    out = d.copy()
    for y in range(H):
        for x in range(W):
            a = d[y, x]
            if not (a == a):
                continue
            if x + 1 < W:
                b = d[y, x + 1]
                if abs(a - b) > min(j[y, x], j[y, x + 1]):
                    out[y, x] = np.nan
                    out[y, x + 1] = np.nan
            if y + 1 < H:
                b = d[y + 1, x]
                if abs(a - b) > min(j[y, x], j[y + 1, x]):
                    out[y, x] = np.nan
                    out[y + 1, x] = np.nan
    return out


def _box_width(sigma_px: float) -> int:
    """Odd box width w whose two passes (variance 2 (w^2 - 1) / 12) best give ``sigma_px``."""
    w = max(1, int(round(np.sqrt(6.0 * sigma_px ** 2 + 1.0))))
    return w + (w + 1) % 2


def _triangle(w: int) -> np.ndarray:
    """Two passes of a width-w box as one separable kernel (length 2w - 1), float32."""
    k = np.convolve(np.ones(w), np.ones(w))
    return (k / k.sum()).astype(np.float32)


def nan_smooth(depth_m: np.ndarray, sigma_px: float, min_support: float = 0.5, *, moments: np.ndarray | None = None,
               origin: tuple[int, int] = (0, 0), need: np.ndarray | None = None,
               out: np.ndarray | None = None) -> np.ndarray:
    """NaN-aware smoothing (normalised convolution with two box passes, ~ a Gaussian of
    ``sigma_px``), corrected to first order where the window is one-sided: (H, W) float32,
    NaN where the input is NaN or the window holds less than ``min_support`` of valid weight.

    Near an edge of the valid pixels (a silhouette, an occlusion) the plain normalised mean
    is the depth at the valid pixels' centroid, not at the pixel: on a sloped surface that
    bias makes a false fold along every edge, which would hide the convexity of a berry
    whose visible part is narrow. The centroid offset is known (the mask's first moments),
    so ``mean - grad(mean) . offset`` removes it. ``moments``: ``_split4`` of a larger map
    that ``depth_m`` is the crop at ``origin`` (row, col) of (saves redoing it per crop).
    ``need``: optional (H, W) uint8, the pixels whose value is wanted (others are NaN: saves
    the work there); ``out``: optional (H, W) float32 array written in place and returned.
    """
    d = np.ascontiguousarray(depth_m, np.float32)
    k = _triangle(_box_width(sigma_px))
    src = _split4(d) if moments is None else moments
    mom = cv2.sepFilter2D(src, -1, k, k, borderType=cv2.BORDER_CONSTANT)
    y0, x0 = (0, 0) if moments is None else origin
    if need is None:
        need = np.ones(d.shape, np.uint8)
    if out is None:
        out = np.empty(d.shape, np.float32)
    _first_order(mom, d, np.float32(min_support), np.float32(x0), np.float32(y0), need, out)
    return out


@numba.njit(cache=True, nogil=True)
def _split4(d):
    """NaN-invalid map -> (H, W, 4) float32: value (0 at invalid), weight (1/0), weight * x, weight * y,
    and x, y the pixel coordinates."""
    H, W = d.shape
    out = np.zeros((H, W, 4), np.float32)
    for y in range(H):
        for x in range(W):
            v = d[y, x]
            if v == v:
                out[y, x, 0] = v
                out[y, x, 1] = 1.0
                out[y, x, 2] = x
                out[y, x, 3] = y
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _mean_at(mom, d, y, x, min_support):
    wgt = mom[y, x, 1]
    if d[y, x] == d[y, x] and wgt >= min_support:
        return mom[y, x, 0] / wgt
    return np.nan


@numba.njit(cache=True, nogil=True, inline="always")
def _diff(a, c, b):
    """Derivative at c from its neighbours a (before) and b (after): central where both are
    defined, one-sided where one is, 0 where neither is."""
    if a == a and b == b:
        return 0.5 * (b - a)
    if b == b:
        return b - c
    if a == a:
        return c - a
    return 0.0


@numba.njit(cache=True, nogil=True)
def _first_order(mom, d, min_support, x0, y0, need, out):
    """Normalised mean minus grad(mean) . (centroid offset), written to ``out`` where ``need``
    (NaN elsewhere); the gradient is one-sided where a neighbour's mean is undefined."""
    H, W = d.shape
    for y in range(H):
        for x in range(W):
            if need[y, x] == 0:
                out[y, x] = np.nan
                continue
            wgt = mom[y, x, 1]
            if not (d[y, x] == d[y, x] and wgt >= min_support):
                out[y, x] = np.nan
                continue
            c = mom[y, x, 0] / wgt
            ox = mom[y, x, 2] / wgt - (x + x0)
            oy = mom[y, x, 3] / wgt - (y + y0)
            if (ox == 0.0 and oy == 0.0) or y == 0 or x == 0 or y == H - 1 or x == W - 1:
                out[y, x] = c
                continue
            gx = _diff(_mean_at(mom, d, y, x - 1, min_support), c, _mean_at(mom, d, y, x + 1, min_support))
            gy = _diff(_mean_at(mom, d, y - 1, x, min_support), c, _mean_at(mom, d, y + 1, x, min_support))
            out[y, x] = c - gx * ox - gy * oy
    return out


def _curvatures(stack, level, sig_level, sig_n, inv_f, steps):
    """:func:`_curvatures_rows` over the whole map, the upper half of the rows on the worker thread."""
    L, H, W = stack.shape
    out = tuple(np.empty((H, W), np.float32) for _ in range(5))     # every pixel is written (NaN or a value)
    mid = H // 2
    job = worker_pool().submit(_curvatures_rows, stack, level, sig_level, sig_n, inv_f, steps, 0, mid, *out)
    _curvatures_rows(stack, level, sig_level, sig_n, inv_f, steps, mid, H, *out)
    job.result()
    return out


@numba.njit(cache=True, nogil=True)
def _curvatures_rows(stack, level, sig_level, sig_n, inv_f, steps, y_lo, y_hi, kmin, kmean, P, Q, KN):
    """Rows y_lo..y_hi-1: per pixel, from its level's smoothed map, written to (kmin, kmean, p, q, knoise)
    float32 (H, W) (NaN where undefined: every pixel of the rows is written).

    Central differences with the level's step ``steps[l]`` px.

    ``stack`` (L, H, W) smoothed depth per level; ``level`` (H, W) int8 (-1 = none);
    ``sig_level`` (L,) smoothing sigma px; ``sig_n`` (H, W) depth noise (m); ``inv_f`` 1 / focal px.
    ``knoise``: curvature std from the depth noise through the second derivative of the
    smoothing (0.244 sigma_n / sigma^3 per px^2 for a Gaussian), over the pitch squared.
    """
    L, H, W = stack.shape
    nan = np.float32(np.nan)
    for y in range(max(0, y_lo), min(H, y_hi)):
        for x in range(W):
            kmin[y, x] = nan
            kmean[y, x] = nan
            P[y, x] = nan
            Q[y, x] = nan
            KN[y, x] = nan
            l = level[y, x]
            if l < 0 or y == 0 or x == 0 or y == H - 1 or x == W - 1:
                continue
            h = steps[l]
            if y - h < 0 or y + h >= H or x - h < 0 or x + h >= W:
                continue
            c = stack[l, y, x]
            a = stack[l, y, x - h]
            b = stack[l, y, x + h]
            t = stack[l, y - h, x]
            d = stack[l, y + h, x]
            tl = stack[l, y - h, x - h]
            tr = stack[l, y - h, x + h]
            bl = stack[l, y + h, x - h]
            br = stack[l, y + h, x + h]
            if not (c == c and a == a and b == b and t == t and d == d and tl == tl and tr == tr
                    and bl == bl and br == br):
                continue
            ip = 1.0 / (c * inv_f * h)             # stencil steps per metre at this depth
            ip2 = ip * ip
            p = 0.5 * (b - a) * ip
            q = 0.5 * (d - t) * ip
            r = (a - 2.0 * c + b) * ip2
            tt = (t - 2.0 * c + d) * ip2
            sxy = 0.25 * (br - bl - tr + tl) * ip2
            iden = 1.0 / (1.0 + p * p + q * q)     # 1 / (E G - F^2) = 1 / w^2
            iw = np.sqrt(iden)
            E = 1.0 + p * p
            F = p * q
            G = 1.0 + q * q
            Lf = r * iw
            Mf = sxy * iw
            Nf = tt * iw
            K = (Lf * Nf - Mf * Mf) * iden
            Hm = 0.5 * (E * Nf - 2.0 * F * Mf + G * Lf) * iden
            disc = Hm * Hm - K
            if disc < 0.0:
                disc = 0.0
            kmin[y, x] = Hm - np.sqrt(disc)
            kmean[y, x] = Hm
            P[y, x] = p
            Q[y, x] = q
            sg = sig_level[l]
            KN[y, x] = 0.244 * sig_n[y, x] * (ip2 * h * h) / (sg * sg * sg)
    return 0


@numba.njit(cache=True, nogil=True)
def _levels(cut, zbounds):
    """Scale level per pixel (int8, -1 none) and per-level pixel count and bounding box.

    Level l holds the depths in ``(zbounds[l + 1], zbounds[l]]`` (``zbounds`` decreasing).
    """
    H, W = cut.shape
    nlev = zbounds.shape[0] - 1
    lev = np.full((H, W), -1, np.int8)
    count = np.zeros(nlev, np.int64)
    box = np.empty((nlev, 4), np.int64)
    for i in range(nlev):
        box[i, 0] = H
        box[i, 1] = -1
        box[i, 2] = W
        box[i, 3] = -1
    for y in range(H):
        for x in range(W):
            z = cut[y, x]
            if not (z > 0) or z > zbounds[0]:
                continue
            l = 0
            while l < nlev - 1 and z <= zbounds[l + 1]:
                l += 1
            lev[y, x] = l
            count[l] += 1
            if y < box[l, 0]:
                box[l, 0] = y
            if y > box[l, 1]:
                box[l, 1] = y
            if x < box[l, 2]:
                box[l, 2] = x
            if x > box[l, 3]:
                box[l, 3] = x
    return lev, count, box


def _smooth_group(w, members, moments, cut, lev, steps, stack):
    """Smooth the levels ``members`` ((stack index, level, crop box), same box width ``w``) into
    ``stack``: one convolution of the moments over the boxes' union, then each level's pixels
    (and their stencils' reach) are corrected to first order."""
    r0 = min(c[0] for _, _, c in members)
    r1 = max(c[1] for _, _, c in members)
    c0 = min(c[2] for _, _, c in members)
    c1 = max(c[3] for _, _, c in members)
    k = _triangle(w)
    mom = cv2.sepFilter2D(moments[r0:r1, c0:c1], -1, k, k, borderType=cv2.BORDER_CONSTANT)
    for i, l, _ in members:
        # the curvature stencil of the level's pixels reaches h px: only those values are computed
        h = int(steps[i])
        need = cv2.dilate((lev[r0:r1, c0:c1] == l).view(np.uint8), np.ones((2 * h + 1, 2 * h + 1), np.uint8))
        _first_order(mom, cut[r0:r1, c0:c1], np.float32(0.5), np.float32(c0), np.float32(r0), need,
                     stack[i, r0:r1, c0:c1])


_POOL: dict = {}


class _Inline:
    """An executor that runs what it is given at once, in the calling thread."""

    @staticmethod
    def submit(fn, *args, **kw):
        import concurrent.futures

        f = concurrent.futures.Future()
        try:
            f.set_result(fn(*args, **kw))
        except BaseException as exc:  # handed to whoever asks for the result, as a pool would
            f.set_exception(exc)
        return f


def worker_pool(name: str = "convexity"):
    """One worker thread per process and name, shared, for the work that overlaps the calling
    thread's (the depth stage's budget is 2 cores); made anew in a forked child (threads do not
    survive a fork). Asked for from that worker thread itself, an executor that runs the work
    inline (the worker waiting on its own queue would never return)."""
    import os
    import threading

    if threading.current_thread().name.startswith(name + "_"):
        return _Inline
    key = (os.getpid(), name)
    if key not in _POOL:
        import concurrent.futures
        for k in [k for k in _POOL if k[0] != key[0]]:
            del _POOL[k]
        _POOL[key] = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
    return _POOL[key]


def curvature_maps(depth_m: np.ndarray, focal_px: float, radius_m: float, *, sigma_radii: float = 0.2,
                   jump_radii: float = 0.5, jump_slope: float = 7.0, min_level_pixels: int = 50,
                   min_sigma_px: float = 1.4, step_sigmas: float = 0.5, jump_sigmas: float = 4.0,
                   min_radius_px: float = 0.0):
    """Berry-scale principal curvatures of a depth map.

    ``depth_m`` (H, W) float32 metres NaN-invalid; ``focal_px`` the depth camera's focal
    length; ``radius_m`` the expected berry radius. Returns ``(kmin, kmean, p, q, cut, knoise)``:
    smaller and mean principal curvature (1/m, > 0 convex towards the camera), the slopes
    dz/dX, dz/dY, each (H, W) float32 NaN where undefined, the step-cut depth, and ``knoise``
    the standard deviation of the curvature that the local depth noise alone gives (1/m).
    A step between 4-neighbours cuts the surface when larger than both ``jump_radii * R``
    and what a surface at slope ``jump_slope`` (7: 82 degrees) gives over one pixel pitch
    ``z / f``. The scale is ``sigma = sigma_radii * r_px`` but at least ``min_sigma_px`` (a
    second difference needs a few pixels of support whatever the berry size); the
    derivatives are central differences with step ``h = round(step_sigmas * sigma)`` px on
    the map smoothed by ``step_sigmas * sigma`` (by ``sigma`` where ``h`` is 1). Pixels where
    a berry would be under ``min_radius_px`` in radius get no curvature (they keep their depth).
    """
    d = np.ascontiguousarray(depth_m, np.float32)
    H, W = d.shape
    with np.errstate(invalid="ignore"):
        jump = np.maximum(np.float32(jump_radii * radius_m), np.float32(jump_slope / focal_px) * d)
        if jump_sigmas > 0 and d.size:
            # a step the depth noise makes between two neighbours is no occlusion (sqrt 2: a difference)
            np.maximum(jump, np.float32(jump_sigmas * np.sqrt(2.0)) * block_noise(d), out=jump)
    cut = cut_at_steps(d, jump)
    if H < 3 or W < 3 or not np.isfinite(cut).any():
        nanmap = np.full((H, W), np.nan, np.float32)
        return nanmap, nanmap.copy(), nanmap.copy(), nanmap.copy(), cut, nanmap.copy()
    # the noise map (independent of the levels and the smoothing) is made on a second core meanwhile
    # (numba and OpenCV release the GIL)
    noise = worker_pool().submit(local_noise, cut)
    nlev = 16
    # level l: r_px = R f / z within a factor LEVEL_STEP^(1/2) of R0 * LEVEL_STEP^l
    zb = radius_m * focal_px / (_R0_PX * _LEVEL_STEP ** (np.arange(nlev + 1) - 0.5))
    zb[-1] = 0.0
    # no berry is looked for where it would be smaller than min_radius_px (its pixels keep their depth)
    zb[0] = min(zb[0], radius_m * focal_px / max(min_radius_px, 1e-6))
    lev, count, box = _levels(cut, zb.astype(np.float32))
    used = [int(l) for l in np.flatnonzero(count >= min_level_pixels)]
    # each pixel's index into the stack of used levels (-1: none): one table look-up (lut[-1] is -1)
    lut = np.full(nlev + 1, -1, np.int8)
    lut[used] = np.arange(len(used))
    level = lut[lev]
    moments = _split4(cut)
    # only each level's box (plus margin) is filled; its pixels and their neighbours lie inside it
    stack = np.empty((max(1, len(used)), H, W), np.float32)
    sig = np.ones(max(1, len(used)), np.float64)
    steps = np.ones(max(1, len(used)), np.int64)
    groups: dict[int, list] = {}
    for i, l in enumerate(used):
        sig[i] = max(sigma_radii * _R0_PX * _LEVEL_STEP ** l, min_sigma_px)
        steps[i] = max(1, int(round(step_sigmas * sig[i])))
        # with a stencil step h > 1 the map is smoothed less (step_sigmas * sigma): the curvature
        # is still taken over the scale sigma, and the band along a silhouette or an occlusion
        # where a one-sided window biases the smoothed surface is half as wide
        s_eff = max(1.0, step_sigmas * sig[i]) if steps[i] > 1 else sig[i]
        # smooth only the level's bounding box (plus the window's reach)
        m = int(np.ceil(3.0 * sig[i])) + 2
        crop = (max(0, box[l, 0] - m), min(H, box[l, 1] + m + 1), max(0, box[l, 2] - m), min(W, box[l, 3] + m + 1))
        groups.setdefault(_box_width(s_eff), []).append((i, l, crop))
    # levels whose smoothing windows are the same share one convolution (over their boxes' union);
    # the groups are independent: every other one goes to the worker thread (cv2 and numba release the GIL)
    # (greedy by cost ~ union box area x levels; the worker starts with the noise map's ~ H x W)
    jobs = []
    load = [0.0, float(H * W)]          # this thread, the worker
    todo = []
    for w, members in groups.items():
        area = ((max(c[1] for _, _, c in members) - min(c[0] for _, _, c in members))
                * (max(c[3] for _, _, c in members) - min(c[2] for _, _, c in members)))
        todo.append((area * (1.0 + 0.5 * len(members)), w, members))
    todo.sort(key=lambda t: -t[0])
    mine = []
    for cost, w, members in todo:
        j = int(load[1] < load[0])
        load[j] += cost
        args = (w, members, moments, cut, lev, steps, stack)
        if j:
            jobs.append(worker_pool().submit(_smooth_group, *args))
        else:
            mine.append(args)
    for args in mine:
        _smooth_group(*args)
    for job in jobs:
        job.result()
    sig_n = noise.result()
    kmin, kmean, p, q, knoise = _curvatures(stack, level, sig, sig_n, np.float32(1.0 / focal_px), steps)
    return kmin, kmean, p, q, cut, knoise


#: the lower quartile of |Immerkaer's operator| on white noise of std 1 (its output is normal, std 6)
IMMERKAER_Q1 = 0.31864 * 6.0


def immerkaer(img: np.ndarray, dilation: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """|Immerkaer's operator| (the product of the two 1-D second differences, 3x3; zero on any
    quadric) of a NaN-invalid float32 image, its taps ``dilation`` px apart (NaN where a tap is
    invalid or outside the image), and where all nine taps are valid."""
    r = _immerkaer(np.ascontiguousarray(img, np.float32), int(dilation))
    return r, r == r


@numba.njit(cache=True, nogil=True)
def _immerkaer(d, s):
    """:func:`immerkaer`'s map: the row second difference, then the column one, in float32 (a NaN
    tap makes the result NaN)."""
    H, W = d.shape
    t = np.full((H, W), np.nan, np.float32)
    for y in range(H):
        for x in range(s, W - s):
            t[y, x] = d[y, x - s] - np.float32(2.0) * d[y, x] + d[y, x + s]
    r = np.full((H, W), np.nan, np.float32)
    for y in range(s, H - s):
        for x in range(s, W - s):
            r[y, x] = abs(t[y - s, x] - np.float32(2.0) * t[y, x] + t[y + s, x])
    return r


def correlation_ratio(depth_m: np.ndarray, stride: int = 3, dilation: int = 3, min_samples: int = 200) -> float:
    """How spatially correlated a depth map's noise is: the robust scale (mean of the smaller
    half) of :func:`immerkaer` with taps ``dilation`` px apart over that of the undilated one, at
    every ``stride``-th pixel where both have all their taps valid.

    The operator is zero on any quadric, so slopes, berries and leaves barely count. On white
    noise both read the same (1); on noise correlated over a Gaussian of ``sc`` px the ratio is
    ``(6 - 8 rho(3) + 2 rho(6)) / (6 - 8 rho(1) + 2 rho(2))`` with ``rho(d) = exp(-d^2 / 4 sc^2)``
    (1.9 at 0.5 px, 10 at 1 px; less where millimetre quantisation adds white noise). NaN with
    too few samples."""
    d = np.ascontiguousarray(depth_m, np.float32)
    if d.ndim != 2 or min(d.shape) <= 2 * dilation:
        return float("nan")
    a1, ak = _immerkaer_pairs(d, int(stride), int(dilation))
    if a1.size < min_samples:
        return float("nan")
    h = a1.size // 2
    m1 = float(np.mean(np.partition(a1, h)[:h]))
    mk = float(np.mean(np.partition(ak, h)[:h]))
    return mk / m1 if m1 > 0 else float("inf")


@numba.njit(cache=True, nogil=True)
def _immerkaer_pairs(d, stride, dilation):
    """At every ``stride``-th pixel from ``dilation`` (row by row) where both have all their taps
    valid: |Immerkaer's operator| with taps 1 and ``dilation`` px apart (two 1-D arrays)."""
    H, W = d.shape
    o = dilation
    n = len(range(o, H - o, stride)) * len(range(o, W - o, stride))
    a1 = np.empty(n, np.float32)
    ak = np.empty(n, np.float32)
    n = 0
    for y in range(o, H - o, stride):
        for x in range(o, W - o, stride):
            r1 = _immerkaer_at(d, y, x, 1)
            rk = _immerkaer_at(d, y, x, o)
            if r1 == r1 and rk == rk:
                a1[n] = r1
                ak[n] = rk
                n += 1
    return a1[:n], ak[:n]


def block_noise(depth_m: np.ndarray, block_px: int = 8) -> np.ndarray:
    """(H, W) float32 robust depth noise estimate (m) that occlusion steps and surface shape do
    not inflate: Immerkaer's operator (the product of the two 1-D second differences, 3x3; it
    is zero on any quadric surface, so a berry's slope and curvature leave it alone, and its
    output on white noise of std s is normal with std 6 s) over the pixels whose 3x3 window is
    all valid; per ``block_px`` square the lower quartile of its magnitude (/ (0.3186 x 6): the
    std), then the median of a block and its 8 neighbours (blocks with fewer than 8 such pixels
    left out; 0 where none is left), constant per block. Creases between touching berries, rims
    and steps touch fewer than three quarters of a block's pixels even in a bunch of small
    berries, so the quartile ignores them, and the median a block that is all edge."""
    d = np.ascontiguousarray(depth_m, np.float32)
    if d.ndim != 2 or d.size == 0:
        return np.zeros(d.shape, np.float32)
    H, W = d.shape
    b = int(block_px)
    nby, nbx = -(-H // b), -(-W // b)
    # the blocks' quartiles in two bands of block rows, the upper on the worker thread meanwhile
    # (numba and numpy's sort release the GIL)
    sig = np.empty((nby, nbx), np.float32)
    k = nby // 2
    job = worker_pool().submit(_band_quartiles, d, b, 0, k, sig) if k else None
    _band_quartiles(d, b, k, nby, sig)
    if job is not None:
        job.result()
    return _spread_medians(sig, H, W, b)


def _band_quartiles(d, b, by0, by1, sig) -> None:
    """:func:`block_noise`'s per-block noise of the block rows ``by0..by1-1`` into ``sig`` (NaN
    where a block has fewer than 8 valid values)."""
    H, W = d.shape
    nbx = sig.shape[1]
    y0, y1 = by0 * b, min(H, by1 * b)
    lo, hi = max(0, y0 - 1), min(H, y1 + 1)      # the operator's taps reach one row out
    r = np.full(((by1 - by0) * b, nbx * b), np.nan, np.float32)       # padded to whole blocks
    r[:y1 - y0, :W] = _immerkaer(d[lo:hi], 1)[y0 - lo:y1 - lo]
    # each block's values sorted (numpy's vectorised sort puts the invalid, NaN, last)
    blocks = np.sort(r.reshape(by1 - by0, b, nbx, b).transpose(0, 2, 1, 3).reshape(by1 - by0, nbx, b * b), axis=2)
    sig[by0:by1] = _block_quartiles(blocks, np.float32(1.0 / IMMERKAER_Q1))


@numba.njit(cache=True, nogil=True)
def _block_quartiles(blocks, scale):
    """From each block's sorted values (``blocks`` (nby, nbx, b*b), NaN invalid, last): the lower
    quartile x ``scale`` where at least 8 are valid, else NaN: (nby, nbx) float32."""
    nby, nbx, nn = blocks.shape
    sig = np.full((nby, nbx), np.nan, np.float32)
    for i in range(nby):
        for j in range(nbx):
            n = 0
            while n < nn and blocks[i, j, n] == blocks[i, j, n]:
                n += 1
            if n >= 8:
                sig[i, j] = blocks[i, j, n // 4] * scale
    return sig


@numba.njit(cache=True, nogil=True)
def _spread_medians(sig, H, W, b):
    """The median of each block's value in ``sig`` (nby, nbx) and its 8 neighbours' that are not NaN
    (0 where none is), spread over the block's pixels: (H, W) float32."""
    nby, nbx = sig.shape
    out = np.empty((H, W), np.float32)
    nb = np.empty(9, np.float32)
    for by in range(nby):
        for bx in range(nbx):
            m = 0
            for i in range(max(0, by - 1), min(nby, by + 2)):
                for j in range(max(0, bx - 1), min(nbx, bx + 2)):
                    v = sig[i, j]
                    if v == v:
                        k = m                   # insertion into the sorted nb[:m]
                        while k > 0 and nb[k - 1] > v:
                            nb[k] = nb[k - 1]
                            k -= 1
                        nb[k] = v
                        m += 1
            med = np.float32(0.0)
            if m > 0:
                med = np.float32(0.5) * (nb[(m - 1) // 2] + nb[m // 2])
            for y in range(by * b, min(H, by * b + b)):
                for x in range(bx * b, min(W, bx * b + b)):
                    out[y, x] = med
    return out


def local_noise(depth_m: np.ndarray, window_px: int = 7) -> np.ndarray:
    """(H, W) float32 per-pixel depth noise estimate (m): RMS over ``window_px`` of the residual
    from the NaN-aware 3x3 mean, scaled by sqrt(9/8) (exact for white noise on a smooth surface)."""
    d = np.ascontiguousarray(depth_m, np.float32)
    if d.ndim != 2 or d.size == 0:
        return np.sqrt(np.float32(9.0 / 8.0) * d * np.float32(0.0))
    r2 = _nan_box_mean(d, 3, True)
    out = _nan_box_mean(r2, int(window_px), False)
    np.sqrt(out * np.float32(9.0 / 8.0), out=out)
    return out


def _nan_box_mean(a, w, residual):
    """NaN-aware w x w box mean of ``a`` (H, W) float32 (mean of the valid pixels in the window,
    the image outside counts as invalid; NaN where ``a`` is NaN); with ``residual`` the squared
    difference of ``a`` from that mean instead. The window sums of the values (0 at invalid) and
    of the validity are OpenCV box filters (float64 running sums inside)."""
    v, m = _value_and_weight(a)
    s = cv2.boxFilter(v, -1, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)
    c = cv2.boxFilter(m, -1, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return _window_mean(a, s, c, residual)


@numba.njit(cache=True, nogil=True)
def _value_and_weight(a):
    """(H, W) float32 NaN-invalid -> its values with 0 at invalid, and its validity (1 / 0), float32."""
    H, W = a.shape
    v = np.empty((H, W), np.float32)
    m = np.empty((H, W), np.float32)
    for y in range(H):
        for x in range(W):
            t = a[y, x]
            ok = t == t
            v[y, x] = t if ok else np.float32(0.0)
            m[y, x] = np.float32(1.0) if ok else np.float32(0.0)
    return v, m


@numba.njit(cache=True, nogil=True)
def _window_mean(a, s, c, residual):
    """Per pixel of ``a``: the window sum ``s`` over its valid count ``c`` (or with ``residual``
    the squared difference of ``a`` from it); NaN where ``a`` is NaN or the window has no valid pixel."""
    H, W = a.shape
    out = np.empty((H, W), np.float32)
    for y in range(H):
        for x in range(W):
            t = a[y, x]
            if t == t and c[y, x] > 0.5:
                mean = s[y, x] / c[y, x]
                # a mean of squares can round below 0
                out[y, x] = (t - mean) * (t - mean) if residual else max(mean, np.float32(0.0))
            else:
                out[y, x] = np.nan
    return out


@numba.njit(cache=True, nogil=True)
def _significant(kmin, kmean, knoise, noise_sigmas, lo, hi):
    """(kmin where >= noise_sigmas * knoise, else NaN; float32 (H, W)) and the berry-convex mask
    (bool (H, W): that value >= ``lo`` and kmean <= ``hi``)."""
    H, W = kmin.shape
    ks = np.full((H, W), np.nan, np.float32)
    base = np.zeros((H, W), np.bool_)
    for y in range(H):
        for x in range(W):
            k = kmin[y, x]
            if k >= noise_sigmas * knoise[y, x]:
                ks[y, x] = k
                if k >= lo and kmean[y, x] <= hi:
                    base[y, x] = True
    return ks, base


@numba.njit(cache=True, nogil=True)
def _region_sums(labels, n, cut, kmin, kmean, p, q, knoise, rays, use_rays, fx, fy, cx, cy, radius_m):
    """Per label 0..n-1 of ``labels`` (H, W) int32, sums over its pixels (float64 (n,) each):
    count, weight (the smaller curvature, >= 1e-6), weighted sphere centre x, y, z (each pixel's
    surface point pushed one radius along the inward normal (-p, -q, 1) / w), depth, smaller,
    mean principal curvature and noise curvature; and the depth min and max."""
    H, W = labels.shape
    cnt = np.zeros(n)
    sw = np.zeros(n)
    cen = np.zeros((n, 3))
    zs = np.zeros(n)
    kms = np.zeros(n)
    khs = np.zeros(n)
    kns = np.zeros(n)
    zmin = np.full(n, np.inf)
    zmax = np.full(n, -np.inf)
    for y in range(H):
        for x in range(W):
            lab = labels[y, x]
            if lab <= 0:
                continue
            z = np.float64(cut[y, x])
            if use_rays:
                X = np.float64(rays[0, y, x]) * z
                Y = np.float64(rays[1, y, x]) * z
            else:
                X = (x - cx) * z / fx
                Y = (y - cy) * z / fy
            pp = np.float64(p[y, x])
            qq = np.float64(q[y, x])
            wn = np.sqrt(1.0 + pp * pp + qq * qq)
            km = np.float64(kmin[y, x])
            wt = max(km, 1e-6)
            cnt[lab] += 1.0
            sw[lab] += wt
            cen[lab, 0] += wt * (X - radius_m * pp / wn)
            cen[lab, 1] += wt * (Y - radius_m * qq / wn)
            cen[lab, 2] += wt * (z + radius_m / wn)
            zs[lab] += z
            kms[lab] += km
            khs[lab] += np.float64(kmean[y, x])
            kns[lab] += np.float64(knoise[y, x])
            if z < zmin[lab]:
                zmin[lab] = z
            if z > zmax[lab]:
                zmax[lab] = z
    return cnt, sw, cen, zs, kms, khs, kns, zmin, zmax


@numba.njit(cache=True, nogil=True)
def _occluded_fraction(depth, centres, radius_m, fx, fy, cx, cy, tol_m, rays, use_rays):
    """Per sphere (centre (N, 3), radius ``radius_m``): the fraction of the pixels of its projected
    disk (within 0.9 of the silhouette radius, inside the image) whose depth is nearer than the
    sphere's front surface on that pixel's ray by more than ``tol_m`` (NaN depth: not occluding).
    The disk is placed by the pinhole projection of the centre (as ``ConvexBerries.u, v``); the
    pixels' rays are ``rays`` where given, so lens distortion only shifts the disk a little."""
    H, W = depth.shape
    n = centres.shape[0]
    out = np.zeros(n)
    for i in range(n):
        X, Y, Z = centres[i, 0], centres[i, 1], centres[i, 2]
        if not (Z > radius_m):
            continue
        u0 = fx * X / Z + cx
        v0 = fy * Y / Z + cy
        rp = 0.9 * radius_m * 0.5 * (fx + fy) / Z
        K = X * X + Y * Y + Z * Z - radius_m * radius_m
        cnt = 0.0
        occ = 0.0
        for y in range(max(0, int(v0 - rp)), min(H, int(v0 + rp) + 2)):
            for x in range(max(0, int(u0 - rp)), min(W, int(u0 + rp) + 2)):
                if (x - u0) ** 2 + (y - v0) ** 2 > rp * rp:
                    continue
                if use_rays:
                    a = np.float64(rays[0, y, x])
                    b = np.float64(rays[1, y, x])
                else:
                    a = (x - cx) / fx
                    b = (y - cy) / fy
                # along the ray (a, b, 1) t: depth t; the nearest point to the centre at depth m, the
                # sphere met at depth m - sqrt(m^2 - (|C|^2 - R^2) / |ray|^2) where that is real
                inv = 1.0 / (a * a + b * b + 1.0)
                m = (a * X + b * Y + Z) * inv
                disc = m * m - K * inv
                if disc < 0.0:
                    continue
                cnt += 1.0
                # the sphere's front is nearer than m: a depth beyond m - tol occludes nothing
                z = depth[y, x]
                if not (z == z and z < m - tol_m and 0 < x < W - 1 and 0 < y < H - 1):
                    continue
                zs = m - np.sqrt(disc)
                # a surface in front, not a string (netting, a tendril): the pixel and its 4-neighbours
                lim = zs - tol_m
                if (z < lim and depth[y, x - 1] < lim and depth[y, x + 1] < lim and depth[y - 1, x] < lim
                        and depth[y + 1, x] < lim):
                    occ += 1.0
        if cnt > 0:
            out[i] = occ / cnt
    return out


def _region_centres(sums, f, radius_m, sigma_radii=0.25, min_sigma_px=1.6):
    """From :func:`_region_sums`, per label: (centre (n, 3), area / (pi r_px^2), cap height mm,
    mean smaller curvature, significance: mean curvature over its noise std given the region's
    independent samples, isotropy: mean smaller / mean larger principal curvature: 1 on a
    sphere, 0 on a cylinder)."""
    cnt, sw, cen, zs, kms, khs, kns, zmin, zmax = sums
    with np.errstate(invalid="ignore", divide="ignore"):
        cen = cen / sw[:, None]
        zmean = zs / np.maximum(cnt, 1)
        r_px = radius_m * f / zmean
        area = cnt / (np.pi * r_px ** 2)
        kmean = kms / cnt
        kn = kns / cnt
        n_eff = np.maximum(1.0, cnt / (4.0 * np.pi * np.maximum(sigma_radii * r_px, min_sigma_px) ** 2))
        signif = kmean / (kn / np.sqrt(n_eff))
        kmax = 2.0 * khs / cnt - kmean
        iso = kmean / kmax
    return cen, area, 1000.0 * (zmax - zmin), kmean, signif, iso


def convex_berries(depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float, radius_m: float, *,
                   sigma_radii: float = 0.2, jump_radii: float = 0.5, jump_slope: float = 7.0,
                   min_curvature_ratio: float = 0.3, max_curvature_ratio: float = 12.0, min_area_ratio: float = 0.08,
                   max_area_ratio: float = 2.0, merge_radii: float = 1.0, threshold_levels: int = 2,
                   noise_sigmas: float = 0.5, min_significance: float = 0.8, min_sigma_px: float = 1.4,
                   min_isotropy: float = 0.3, step_sigmas: float = 0.5, jump_sigmas: float = 4.0,
                   min_area_occluded: float = 0.02, occluded_fraction: float = 0.35, occluder_radii: float = 0.5,
                   min_radius_px: float = 0.0, min_evidence: float = 0.0, min_evidence_occluded: float = 0.0,
                   evidence_behind_radii: float = 1.0, evidence_min_ratio: float = 0.0, fragment_area: float = 0.0,
                   fragment_neighbour_radii: float = 2.5, rays: np.ndarray | None = None,
                   want_mask: bool = True) -> ConvexBerries:
    """Berry candidates of one depth map from its berry-convex regions (module docstring).

    ``depth_m`` (H, W) float32 metres NaN-invalid (already confidence-filtered); ``fx, fy,
    cx, cy`` the depth camera's pinhole intrinsics (px); ``radius_m`` the expected berry
    radius (the prior); ``rays`` optional (2, H, W) float normalised image coordinates
    (x/z, y/z) of each pixel's undistorted ray (else the pinhole model). Returns
    :class:`ConvexBerries` (empty when nothing qualifies); ``u, v`` is the pinhole projection;
    ``berry_mask`` is only filled with ``want_mask``.
    """
    d = np.asarray(depth_m, np.float32)
    H, W = d.shape
    if d.size == 0:
        return ConvexBerries.empty((H, W))
    f = 0.5 * (fx + fy)
    kmin, kmean, p, q, cut, knoise = curvature_maps(d, f, radius_m, sigma_radii=sigma_radii,
                                                    jump_radii=jump_radii, jump_slope=jump_slope,
                                                    min_sigma_px=min_sigma_px, step_sigmas=step_sigmas,
                                                    jump_sigmas=jump_sigmas, min_radius_px=min_radius_px)
    noise = None
    if min_evidence > 0 and not correlation_ratio(cut) < evidence_min_ratio:
        # the noise is spatially correlated, or too few pixels tell (NaN: a sparse map, as after a
        # phone's flying-pixel removal): the noise of a berry-sized fit, measured (depth_evidence)
        noise = noise_model(cut, radius_m)
    kmin_sig, base = _significant(kmin, kmean, knoise, np.float32(noise_sigmas),
                                  np.float32(min_curvature_ratio / radius_m), np.float32(max_curvature_ratio / radius_m))
    use_rays = rays is not None
    rays_a = np.ascontiguousarray(rays, np.float32) if use_rays else np.zeros((2, 1, 1), np.float32)
    # candidate regions at thresholds min_curvature_ratio * 2^k, k < levels: touching berries whose
    # regions join at the lowest threshold come apart at a higher one (their shared rim is less curved)
    cand_c, cand_area, cand_cap, cand_k, cand_lab, cand_sig, cand_weak = [], [], [], [], [], [], []
    labels_out = np.zeros((H, W), np.int32)
    berry_mask = np.zeros((H, W), bool)
    for k in range(max(1, int(threshold_levels))):
        thr = min_curvature_ratio * 2.0 ** k
        if k == 0:
            mask = base
        else:
            with np.errstate(invalid="ignore"):
                mask = base & (kmin_sig >= np.float32(thr / radius_m))
        n, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        if n <= 1:
            break
        sums = _region_sums(labels, n, cut, kmin, kmean, p, q, knoise, rays_a, use_rays, float(fx), float(fy),
                            float(cx), float(cy), float(radius_m))
        c, a, cap, kk, sg, iso = _region_centres(sums, f, radius_m, sigma_radii, min_sigma_px)
        fit = ((np.arange(n) > 0) & (a <= max_area_ratio) & np.all(np.isfinite(c), axis=1)
               & (sg >= min_significance) & (iso >= min_isotropy))
        ok = fit & (a >= min_area_ratio)
        small = np.flatnonzero(fit & ~ok & (a >= min_area_occluded))
        if small.size:
            # a small convex region is the visible part of a berry only if the rest of the berry's disk
            # is hidden behind something nearer (a neighbour, a leaf): a sphere there must be occluded
            occ = _occluded_fraction(d, c[small], float(radius_m), float(fx), float(fy), float(cx), float(cy),
                                     float(occluder_radii * radius_m), rays_a, use_rays)
            ok[small[occ >= occluded_fraction]] = True
        # where the evidence is asked for, a smaller region may be a fragment of a berry that correlated
        # noise broke up: the evidence must confirm it, and a berry beside it (below) must be found
        weak = np.zeros(n, bool)
        if noise is not None and fragment_area > 0:
            weak = fit & ~ok & (a >= fragment_area)
            ok |= weak
        if noise is not None and ok.any():
            # the whole berry's depth must show a sphere's relief, significant for the noise the frame
            # shows at that scale (depth_evidence); one partly hidden behind something nearer, less so
            cand = np.flatnonzero(ok)
            cc = c[cand]
            with np.errstate(invalid="ignore", divide="ignore"):
                uu = fx * cc[:, 0] / cc[:, 2] + cx
                vv = fy * cc[:, 1] / cc[:, 2] + cy
            ev = sphere_evidence(cut, uu, vv, cc[:, 2], radius_m, f, noise, occluder_radii * radius_m,
                                 evidence_behind_radii * radius_m)
            need = np.full(cand.size, float(min_evidence))
            # only where the evidence lies between the two bars does the occlusion decide
            mid = np.flatnonzero((ev >= min_evidence_occluded) & (ev < min_evidence))
            if mid.size:
                occ = _occluded_fraction(d, cc[mid], float(radius_m), float(fx), float(fy), float(cx), float(cy),
                                         float(occluder_radii * radius_m), rays_a, use_rays)
                need[mid[occ >= occluded_fraction]] = min_evidence_occluded
            ok[cand[~(ev >= need)]] = False
        cand_c.append(c[ok]); cand_area.append(a[ok]); cand_cap.append(cap[ok]); cand_k.append(kk[ok])
        cand_sig.append(sg[ok])
        cand_lab.append(np.full(int(ok.sum()), k))
        cand_weak.append(weak[ok])
        if want_mask:
            berry_mask |= ok[labels]
        if k == 0:
            labels_out = labels
    if not cand_c:
        out = ConvexBerries.empty((H, W))
        out.kmin = kmin_sig
        out.berry_mask = berry_mask
        return out
    cen = np.concatenate(cand_c)
    area_ratio = np.concatenate(cand_area)
    cap_mm = np.concatenate(cand_cap)
    kk = np.concatenate(cand_k)
    sig_all = np.concatenate(cand_sig)
    level = np.concatenate(cand_lab)
    weak_all = np.concatenate(cand_weak)
    # merge centres closer than merge_radii * R: a whole region before a fragment, then the lowest
    # threshold's region, then the larger
    idx = np.lexsort((-area_ratio, level, weak_all))
    keep: list[int] = []
    if idx.size:
        C = cen[idx]
        dd = np.linalg.norm(C[:, None, :] - C[None, :, :], axis=2)
        taken = np.zeros(idx.size, bool)
        for i in range(idx.size):
            if taken[i]:
                continue
            keep.append(i)
            taken |= dd[i] < merge_radii * radius_m
    sel = idx[keep] if keep else np.zeros(0, np.int64)
    weak = weak_all[sel]
    if weak.any():
        # a fragment is a half-hidden berry's visible sliver: what hides it is a berry beside it (a
        # sliver alone on a leaf is not one); kept only within fragment_neighbour_radii of a whole one
        whole = cen[sel[~weak]]
        near = np.zeros(int(weak.sum()), bool)
        if len(whole):
            near = np.linalg.norm(cen[sel[weak]][:, None, :] - whole[None], axis=2).min(axis=1) \
                <= fragment_neighbour_radii * radius_m
        good = ~weak
        good[np.flatnonzero(weak)[near]] = True
        sel = sel[good]
    C = cen[sel]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = fx * C[:, 0] / C[:, 2] + cx
        v = fy * C[:, 1] / C[:, 2] + cy
        ray = C / np.linalg.norm(C, axis=1, keepdims=True)
    apex = C - radius_m * ray
    return ConvexBerries(C, np.full(sel.size, float(radius_m)), u, v, apex[:, 2], area_ratio[sel], cap_mm[sel],
                         kk[sel] * radius_m, labels_out, kmin_sig, sig_all[sel], berry_mask)


def warmup() -> None:
    """Compile the numba kernels (some seconds on first use without a cache)."""
    rng = np.random.default_rng(0)
    d = (0.3 + 0.001 * rng.random((24, 24))).astype(np.float32)
    convex_berries(d, 500.0, 500.0, 12.0, 12.0, 0.007)
