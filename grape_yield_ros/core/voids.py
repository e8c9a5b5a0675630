"""Berries whose centre reads no depth: saturated returns.

A berry near the camera sends back more light at its centre, where its surface faces the camera,
than the sensor can measure; a ToF camera reports those pixels as invalid (the Azure Kinect
invalidates saturated pixels; a phone's depth engine drops them). Such a berry is a ring of valid
depth around a void: its shoulders and rim, with its apex missing, so the convexity test sees at
most a thin crescent. The saturated disk is where the Lambert return ``albedo cos(theta) / z^2``
is highest, so the void is a compact disk about the point facing the camera, smaller than the
berry's own disk, and the returns around it are among the strongest of the frame.

Each void of the filtered depth (a 4-connected component of invalid pixels, not touching the
image border) is a candidate when:

1. its outer boundary (sampled at each row's and column's ends) is mostly valid depth
   (``min_boundary_valid``): something surrounds it;
2. the boundary's confidence (median) is at least the frame's ``confidence_quantile`` of its valid
   pixels, and above its ``1 - confidence_quantile`` quantile: a void for want of signal (a dark
   or far surface, a grazing angle) is ringed by weak returns, a saturated one by the strongest,
   and a frame whose returns are all alike (a far leaf, on a sensor with a few confidence levels)
   shows no saturation (skipped where the frame has no confidence map);
3. it is compact (at least 0.3 of its bounding box: a netting's or a leaf gap's long thin voids
   are not), and its equivalent radius lies between ``min_hole_radii`` and ``max_hole_radii``
   of the berry radius at the boundary's depth (``R f / z``);
4. the valid pixels within ``ring_radii`` berry radii of its centroid (and within ``-0.7 R`` /
   ``+0.5 R`` of the boundary's depth: the berry's own surface, not the background or a nearer
   leaf) fill at least ``min_fill`` of that disk outside the void, and surround it: at least
   ``min_coverage`` of twelve directions hold one; at least ``min_points`` of them (sampled
   every ``floor(r / 12)``-th pixel each way, r in pixels);
5. a sphere of the prior radius fitted to those pixels (Gauss-Newton, Huber weights) explains
   them clearly better than a plane (``max_ratio``: its robust residual sum over the plane's;
   a flat surface with a hole in it, a leaf, fits a plane as well), its centre lies behind the
   ring, and on the void's ray within ``max_offset_radii`` radii.

The sphere's centre is the berry. The tests are ratios of what the frame itself shows (the
depth's own scale, its own confidence distribution, a sphere against a plane on the same
pixels), with no noise level or count threshold of the sensor's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

#: what :func:`_void_metrics` returns per candidate, in this order
METRICS = ("z_ring", "r_px", "hole_radii", "boundary_valid", "boundary_conf", "n", "fill", "coverage", "ratio",
           "offset_radii", "cx", "cy", "cz")
_NM = len(METRICS)
_BINS = 12


@dataclass
class SaturatedBerries:
    """Berries found about voids: ``centres_m`` (n, 3) sphere centres in the depth camera's frame,
    ``uv`` (n, 2) the void centroids (depth pixels), ``metrics`` (n, len(METRICS))."""

    centres_m: np.ndarray
    uv: np.ndarray
    metrics: np.ndarray

    def __len__(self) -> int:
        return len(self.centres_m)

    @classmethod
    def empty(cls) -> "SaturatedBerries":
        return cls(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, _NM)))

    def merged(self, known_m: np.ndarray | None, merge_m: float) -> "SaturatedBerries":
        """In order, each berry not within ``merge_m`` of a centre in ``known_m`` (k, 3) or of one
        kept before it."""
        have = np.asarray(known_m if known_m is not None else np.zeros((0, 3)), np.float64).reshape(-1, 3)
        have = list(have[np.all(np.isfinite(have), axis=1)])
        keep = []
        for j, c in enumerate(self.centres_m):
            if have and np.min(np.linalg.norm(np.asarray(have) - c, axis=1)) < merge_m:
                continue
            keep.append(j)
            have.append(c)
        return SaturatedBerries(self.centres_m[keep], self.uv[keep], self.metrics[keep])


@njit(cache=True, nogil=True)
def _label_stats(lab, n):
    """(n, 5) int64 [x0, y0, w, h, area] and (n, 2) float64 centroids of labels 1..n-1 (as OpenCV's;
    label 0, the valid pixels, is left empty)."""
    H, W = lab.shape
    st = np.zeros((n, 5), np.int64)
    sx = np.zeros(n)
    sy = np.zeros(n)
    x1 = np.full(n, -1, np.int64)
    y1 = np.full(n, -1, np.int64)
    st[:, 0] = W
    st[:, 1] = H
    for y in range(H):
        for x in range(W):
            i = lab[y, x]
            if i == 0:           # the valid pixels
                continue
            st[i, 4] += 1
            sx[i] += x
            sy[i] += y
            if x < st[i, 0]:
                st[i, 0] = x
            if x > x1[i]:
                x1[i] = x
            if y < st[i, 1]:
                st[i, 1] = y
            if y > y1[i]:
                y1[i] = y
    cent = np.zeros((n, 2))
    for i in range(n):
        st[i, 2] = x1[i] - st[i, 0] + 1
        st[i, 3] = y1[i] - st[i, 1] + 1
        if st[i, 4] > 0:
            cent[i, 0] = sx[i] / st[i, 4]
            cent[i, 1] = sy[i] / st[i, 4]
    return st, cent


@njit(cache=True, nogil=True)
def _ray(u, v, rx, ry, pinhole, fx, fy, cx, cy):
    if pinhole:
        return (u - cx) / fx, (v - cy) / fy
    return rx[v, u], ry[v, u]


@njit(cache=True, nogil=True)
def _solve3(A, b):
    """x with A x = b (3 x 3, Cramer's rule); ok False where A is singular."""
    det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
           + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
    x = np.zeros(3)
    if not abs(det) > 1e-300:
        return x, False
    for k in range(3):
        M = A.copy()
        for i in range(3):
            M[i, k] = b[i]
        x[k] = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
                + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0])) / det
    return x, True


@njit(cache=True, nogil=True)
def _mad(r, n):
    return 1.4826 * np.median(np.abs(r[:n])) + 1e-7


@njit(cache=True, nogil=True)
def _huber_sum(r, n, s):
    t = 0.0
    for i in range(n):
        e = abs(r[i])
        t += e * e if e <= 2.0 * s else 4.0 * s * e - 4.0 * s * s
    return t


@njit(cache=True, nogil=True)
def _fit_sphere(P, n, R, c, r):
    """Sphere of radius R through P[:n] from centre ``c`` (updated); residuals into ``r``."""
    s = 0.0
    for it in range(15):
        for i in range(n):
            r[i] = np.sqrt((P[i, 0] - c[0]) ** 2 + (P[i, 1] - c[1]) ** 2 + (P[i, 2] - c[2]) ** 2) - R
        if it % 4 == 0:          # the robust scale, now and then
            s = _mad(r, n)
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for i in range(n):
            dx, dy, dz = P[i, 0] - c[0], P[i, 1] - c[1], P[i, 2] - c[2]
            nn = max(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            J0, J1, J2 = -dx / nn, -dy / nn, -dz / nn
            w = min(1.0, 2.0 * s / max(abs(r[i]), 1e-12))
            A[0, 0] += w * J0 * J0; A[0, 1] += w * J0 * J1; A[0, 2] += w * J0 * J2
            A[1, 1] += w * J1 * J1; A[1, 2] += w * J1 * J2; A[2, 2] += w * J2 * J2
            b[0] -= w * J0 * r[i]; b[1] -= w * J1 * r[i]; b[2] -= w * J2 * r[i]
        A[1, 0] = A[0, 1]; A[2, 0] = A[0, 2]; A[2, 1] = A[1, 2]
        step, ok = _solve3(A, b)
        if not ok:
            return False
        c += step
        if np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) < 1e-7:
            break
    for i in range(n):
        r[i] = np.sqrt((P[i, 0] - c[0]) ** 2 + (P[i, 1] - c[1]) ** 2 + (P[i, 2] - c[2]) ** 2) - R
    return True


@njit(cache=True, nogil=True)
def _fit_plane(P, n, r):
    """Plane z = a x + b y + c through P[:n] (IRLS, Huber weights); residuals into ``r``."""
    w = np.ones(n)
    for it in range(5):
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for i in range(n):
            x0, x1 = P[i, 0], P[i, 1]
            wi = w[i]
            A[0, 0] += wi * x0 * x0; A[0, 1] += wi * x0 * x1; A[0, 2] += wi * x0
            A[1, 1] += wi * x1 * x1; A[1, 2] += wi * x1; A[2, 2] += wi
            b[0] += wi * x0 * P[i, 2]; b[1] += wi * x1 * P[i, 2]; b[2] += wi * P[i, 2]
        A[1, 0] = A[0, 1]; A[2, 0] = A[0, 2]; A[2, 1] = A[1, 2]
        coef, ok = _solve3(A, b)
        if not ok:
            return False
        for i in range(n):
            r[i] = P[i, 2] - (coef[0] * P[i, 0] + coef[1] * P[i, 1] + coef[2])
        s = _mad(r, n)
        for i in range(n):
            w[i] = min(1.0, 2.0 * s / max(abs(r[i]), 1e-12))
    return True


@njit(cache=True, nogil=True)
def _void_metrics(depth, conf, use_conf, lab, ids, stats, cent, rx, ry, pinhole, fx, fy, cx, cy, R, ring_radii,
                  near_radii, far_radii, min_points, hole_lo, hole_hi, min_valid, conf_lo, conf_hi, out):
    """Fill ``out[k]`` (:data:`METRICS`; NaN where a step has nothing to go on) for void ``ids[k]``.
    The boundary's tests (``hole_lo``/``hole_hi`` radii, ``min_valid``, the confidence above
    ``conf_lo`` and at least ``conf_hi``) come first: a void that fails one gets no ring or fit."""
    H, W = depth.shape
    f = 0.5 * (fx + fy)
    for k in range(ids.size):
        out[k, :] = np.nan
        i = ids[k]
        x0, y0, w, h, area = stats[i, 0], stats[i, 1], stats[i, 2], stats[i, 3], stats[i, 4]
        # the boundary, sampled: the pixels just outside the void's first and last pixel of each of
        # its rows and columns
        bz = np.empty(2 * (w + h))
        bc = np.empty(bz.size)
        nb = 0
        nv = 0
        for pass_ in range(2):
            for t in range(h if pass_ == 0 else w):
                first = -1
                last = -1
                for q in range(w if pass_ == 0 else h):
                    y, x = (y0 + t, x0 + q) if pass_ == 0 else (y0 + q, x0 + t)
                    if lab[y, x] == i:
                        if first < 0:
                            first = q
                        last = q
                if first < 0:
                    continue
                for q in (first - 1, last + 1):
                    y, x = (y0 + t, x0 + q) if pass_ == 0 else (y0 + q, x0 + t)
                    if not (0 <= y < H and 0 <= x < W):
                        continue
                    nb += 1
                    z = depth[y, x]
                    if np.isfinite(z):
                        bz[nv] = z
                        bc[nv] = conf[y, x] if use_conf else np.nan
                        nv += 1
        if nb == 0 or nv == 0:
            continue
        zr = np.median(bz[:nv])
        rpx = R * f / zr
        out[k, 0] = zr
        out[k, 1] = rpx
        out[k, 2] = np.sqrt(area / np.pi) / rpx
        out[k, 3] = nv / nb
        if use_conf:
            out[k, 4] = np.median(bc[:nv])
        if not (hole_lo <= out[k, 2] <= hole_hi and out[k, 3] >= min_valid) or (
                use_conf and not (out[k, 4] > conf_lo and out[k, 4] >= conf_hi)):
            continue
        # the berry's own surface within ring_radii of the void's centroid
        uc, vc = cent[i, 0], cent[i, 1]
        rr = ring_radii * rpx
        ya, yb = max(0, int(np.floor(vc - rr))), min(H - 1, int(np.ceil(vc + rr)))
        xa, xb = max(0, int(np.floor(uc - rr))), min(W - 1, int(np.ceil(uc + rr)))
        # every st-th pixel each way: some hundreds of samples fix a sphere's three unknowns
        st = max(1, int(rr / 12.0))
        m = ((yb - ya) // st + 1) * ((xb - xa) // st + 1)
        P = np.empty((max(m, 1), 3))
        n = 0
        disk = 0
        hist = np.zeros(_BINS, np.int64)
        lo, hi = zr - near_radii * R, zr + far_radii * R
        for y in range(ya, yb + 1, st):
            for x in range(xa, xb + 1, st):
                if (x - uc) ** 2 + (y - vc) ** 2 > rr * rr or lab[y, x] == i:
                    continue
                disk += 1
                z = depth[y, x]
                if not (z >= lo and z <= hi):
                    continue
                a, b = _ray(x, y, rx, ry, pinhole, fx, fy, cx, cy)
                P[n, 0] = a * z
                P[n, 1] = b * z
                P[n, 2] = z
                n += 1
                ang = np.arctan2(y - vc, x - uc)
                hist[min(_BINS - 1, int((ang + np.pi) / (2 * np.pi) * _BINS))] += 1
        out[k, 5] = n
        out[k, 6] = n / max(disk, 1)
        out[k, 7] = np.sum(hist > 0) / _BINS
        if n * st * st < min_points:
            continue
        # a sphere of the prior radius, from a point R/2 behind the ring on the void's ray
        a, b = _ray(min(W - 1, max(0, int(round(uc)))), min(H - 1, max(0, int(round(vc)))), rx, ry, pinhole,
                    fx, fy, cx, cy)
        nr = np.sqrt(a * a + b * b + 1.0)
        c = np.array([a, b, 1.0]) * (zr + 0.5 * R)
        rs = np.empty(n)
        rp = np.empty(n)
        if not (_fit_sphere(P, n, R, c, rs) and _fit_plane(P, n, rp)):
            continue
        s0 = min(_mad(rs, n), _mad(rp, n))
        out[k, 8] = _huber_sum(rs, n, s0) / max(_huber_sum(rp, n, s0), 1e-300)
        # the centre's distance from the void's ray, in radii
        ux, uy, uz = a / nr, b / nr, 1.0 / nr
        t = c[0] * ux + c[1] * uy + c[2] * uz
        out[k, 9] = np.sqrt((c[0] - t * ux) ** 2 + (c[1] - t * uy) ** 2 + (c[2] - t * uz) ** 2) / R
        out[k, 10] = c[0]
        out[k, 11] = c[1]
        out[k, 12] = c[2]


def void_candidates(depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float, radius_m: float, *,
                    confidence: np.ndarray | None = None, rays: np.ndarray | None = None,
                    min_boundary_valid: float = 0.7, confidence_quantile: float = 0.9, min_hole_radii: float = 0.25,
                    max_hole_radii: float = 1.0, ring_radii: float = 1.0, min_fill: float = 0.35,
                    min_coverage: float = 0.75, max_ratio: float = 0.8, max_offset_radii: float = 0.4,
                    min_points: int = 30) -> SaturatedBerries:
    """Berries about the voids of a filtered depth map (module docstring), strongest first (the
    sphere's lead over the plane), not yet merged (they need no other berry: callers may run this
    beside the other detectors, then :meth:`SaturatedBerries.merged`).

    ``depth_m`` (H, W) float32 metres, NaN invalid; ``fx .. cy`` the depth camera's pinhole
    intrinsics; ``radius_m`` the prior berry radius; ``confidence`` (H, W) the frame's confidence
    (any monotonic scale), or None; ``rays`` optional (2, H, W) undistorted normalised rays."""
    d = np.ascontiguousarray(depth_m, np.float32)
    H, W = d.shape
    valid = np.isfinite(d)
    if d.size == 0 or not valid.any() or valid.all():
        return SaturatedBerries.empty()
    n, lab = cv2.connectedComponents((~valid).view(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    stats, cent = _label_stats(lab, n)
    f = 0.5 * (fx + fy)
    zmin = float(np.nanmin(d))
    amax = np.pi * (max_hole_radii * radius_m * f / zmin) ** 2
    x0, y0, w, h, a = (stats[:, j] for j in range(5))
    # a saturated disk is compact (a disk fills pi / 4 of its box; a partly hidden one, a crescent, less):
    # the long thin voids of netting, or of a gap between leaves, are not
    cand = ((np.arange(n) > 0) & (a >= 3) & (a <= amax) & (a >= 0.3 * w * h) & (x0 > 0) & (y0 > 0)
            & (x0 + w < W) & (y0 + h < H))
    ids = np.flatnonzero(cand).astype(np.int64)
    if ids.size == 0:
        return SaturatedBerries.empty()
    use_conf = confidence is not None
    conf = np.ascontiguousarray(confidence, np.float32) if use_conf else np.zeros((1, 1), np.float32)
    if use_conf and conf.shape != d.shape:
        raise ValueError(f"confidence {conf.shape} and depth {d.shape} must have the same size")
    pinhole = rays is None
    rx = np.zeros((1, 1), np.float32) if pinhole else np.ascontiguousarray(rays[0], np.float32)
    ry = np.zeros((1, 1), np.float32) if pinhole else np.ascontiguousarray(rays[1], np.float32)
    # the frame's confidence distribution, from every fourth row and column (enough for two quantiles)
    lo, hi = (np.quantile(conf[::4, ::4][valid[::4, ::4]], [1.0 - confidence_quantile, confidence_quantile])
              if use_conf else (0.0, 0.0))
    out = np.empty((ids.size, _NM))
    _void_metrics(d, conf, use_conf, lab, ids, stats, cent, rx, ry, pinhole,
                  float(fx), float(fy), float(cx), float(cy), float(radius_m), float(ring_radii), 0.7, 0.5,
                  int(min_points), float(min_hole_radii), float(max_hole_radii), float(min_boundary_valid),
                  float(lo), float(hi), out)
    M = {k: out[:, j] for j, k in enumerate(METRICS)}
    with np.errstate(invalid="ignore"):
        ok = ((M["fill"] >= min_fill) & (M["coverage"] >= min_coverage) & (M["ratio"] <= max_ratio)
              & (M["offset_radii"] <= max_offset_radii) & (M["cz"] > M["z_ring"] - 0.2 * radius_m))
    sel = np.flatnonzero(ok)
    # strongest first: the sphere's lead over the plane
    sel = sel[np.argsort(M["ratio"][sel], kind="stable")]
    return SaturatedBerries(out[sel, 10:13].copy(), cent[ids[sel]], out[sel])


def saturated_berries(depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float, radius_m: float, *,
                      known_m: np.ndarray | None = None, merge_radii: float = 1.0, **kw) -> SaturatedBerries:
    """:func:`void_candidates` less those within ``merge_radii`` radii of a centre in ``known_m``
    (k, 3) or of a stronger candidate (:meth:`SaturatedBerries.merged`)."""
    return void_candidates(depth_m, fx, fy, cx, cy, radius_m, **kw).merged(known_m, merge_radii * radius_m)
