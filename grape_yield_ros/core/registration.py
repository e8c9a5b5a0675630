"""Depth <-> colour registration (paper section 2.2.1, eq. 1-4; reverse mapping section 4.4).

Forward mapping, per depth pixel ``p_d = (u, v)`` with depth ``Z`` (metres):

1. eq. 1, undistorted: ``X_d = Z * r(u, v)`` where ``r = (x, y, 1)`` is the unit-z ray of the
   pixel (``(x, y)`` the *undistorted* normalised coordinates; with no distortion
   ``x = (u - c_x) / f_x``). Rays are precomputed once per calibration, so per frame
   this is a multiply.
2. eq. 2: ``X_c = R X_d + T`` (depth optical frame -> colour optical frame).
3. eq. 3: ``x_c = (X_c / Z_c, Y_c / Z_c)``, then the lens distortion of the colour
   camera (OpenCV's model, which is what ROS CameraInfo's ``plumb_bob`` /
   ``rational_polynomial`` / ``equidistant`` mean; the paper ignored distortion).
4. eq. 4: ``p = K x_c`` (skew included).

Where several depth pixels land on one colour pixel only the nearest (smallest
``Z_c``) is kept (a z-buffer at the resolution of the colour image given).

Reverse mapping (:meth:`Registration.color_to_depth`, paper s.4.4): for each query
colour pixel, the registered depth pixel whose colour projection is nearest to it,
restricted to depth pixels that are visible from the colour camera. Choice: a
z-buffer on a grid whose cell is about one depth pixel's footprint in the colour
image gives, per cell, the nearest surface's depth pixel; the first guess is the cell
winner nearest to the query within ``reverse_search_px`` cells, then the depth
pixels within ``reverse_search_px`` of the first guess (in the depth image) that are
visible (``Z_c`` within ``occlusion_tolerance_m`` of their cell's z-buffer) are
searched for the one whose projection is nearest the query. This is O(queries),
needs no tree build per frame (a cKDTree over 300k points costs ~50 ms), and
prefers the nearer surface because occluded depth pixels fail the visibility test.

Conventions are those of :mod:`.types`: pixel centres at integer coordinates, ``u``
column, ``v`` row; optical frames x right, y down, z forward; depth float32 metres,
NaN = invalid. Nothing here resizes depth; a colour image of another size than the
calibration is handled by scaling the colour intrinsics (:meth:`CameraModel.scaled`).
"""

from __future__ import annotations

import functools

import threading

import numpy as np
from numba import njit

from ..errors import CalibrationError
from .params import RegistrationParams
from .types import Calibration, CameraModel

__all__ = ["backproject", "project", "distort_normalized", "undistort_normalized", "Registration"]

# Distortion model codes used by the numba kernels.
_MODEL_NONE, _MODEL_RADTAN, _MODEL_FISHEYE = 0, 1, 2
_N_RADTAN = 12  # k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 (OpenCV order)
#: Reverse mapping: colour-frame depth margin within which a depth pixel still counts as visible.
DEFAULT_OCCLUSION_TOLERANCE_M = 0.005


# --------------------------------------------------------------------------- distortion models


def _model_code(cam: CameraModel, apply_distortion: bool) -> tuple[int, np.ndarray]:
    """(model code, coefficient vector) for the kernels; pinhole when nothing to apply."""
    if not apply_distortion or not cam.has_distortion:
        return _MODEL_NONE, np.zeros(_N_RADTAN)
    D = np.asarray(cam.D, dtype=np.float64).ravel()
    if cam.model == "equidistant":
        if D.size > 4 and np.any(D[4:] != 0):
            raise CalibrationError(f"equidistant distortion takes 4 coefficients k1..k4, got {D.tolist()}")
        out = np.zeros(_N_RADTAN)
        out[: min(4, D.size)] = D[:4]
        return _MODEL_FISHEYE, out
    if D.size > _N_RADTAN and np.any(D[_N_RADTAN:] != 0):
        raise CalibrationError(f"{cam.model}: tilted-sensor coefficients (tau_x, tau_y) are not supported, "
                               f"got D={D.tolist()}")
    if D.size not in (4, 5, 8, 12, 14):
        raise CalibrationError(f"{cam.model}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {D.size}")
    out = np.zeros(_N_RADTAN)
    out[: min(_N_RADTAN, D.size)] = D[:_N_RADTAN]
    return _MODEL_RADTAN, out


def _radial_limit(code: int, d: np.ndarray) -> float:
    """Largest undistorted normalised radius^2 where the model is still one-to-one (a scan of
    40,000 radii: cached per model and coefficients)."""
    return _radial_limit_of(int(code), tuple(float(x) for x in np.asarray(d, dtype=np.float64).ravel()))


@functools.lru_cache(maxsize=64)
def _radial_limit_of(code: int, coeffs: tuple) -> float:
    """Largest undistorted normalised radius^2 where the model is still one-to-one.

    Polynomial distortion models fold back beyond some radius (a point far outside the
    field of view would otherwise land inside the image). The limit is the first
    radius where the distorted radius stops increasing (or the rational denominator
    reaches zero), scanned up to r = 20 (87 degrees off axis); ``inf`` if none.
    For the fisheye model the angle is limited to below 90 degrees by ``z > 0``.
    """
    if code == _MODEL_NONE:
        return np.inf
    d = np.asarray(coeffs)
    r = np.linspace(0.0, 20.0, 40001)
    r2 = r * r
    if code == _MODEL_RADTAN:
        num = 1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
        den = 1 + r2 * (d[5] + r2 * (d[6] + r2 * d[7]))
        g = r * num / np.where(den > 0, den, np.nan)
        bad = ~(den > 0)
    else:
        th = np.arctan(r)
        t2 = th * th
        g = th * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
        bad = np.zeros(r.shape, bool)
    dg = np.diff(g)
    stop = np.flatnonzero(~(dg > 0) | bad[1:])
    if stop.size == 0:
        return np.inf
    return float(r2[stop[0]])


def distort_normalized(xy: np.ndarray, cam: CameraModel, apply_distortion: bool = True) -> np.ndarray:
    """Apply ``cam``'s lens distortion to undistorted normalised coordinates.

    ``xy`` (N, 2) float -> (N, 2) float64 distorted normalised coordinates (same as
    what ``cv2.projectPoints`` computes before the camera matrix).
    """
    code, d = _model_code(cam, apply_distortion)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    if code == _MODEL_NONE:
        return xy.copy()
    if code == _MODEL_RADTAN:
        r2 = x * x + y * y
        radial = (1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))) / (1 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])))
        xy2 = 2 * x * y
        xd = x * radial + d[2] * xy2 + d[3] * (r2 + 2 * x * x) + r2 * (d[8] + r2 * d[9])
        yd = y * radial + d[2] * (r2 + 2 * y * y) + d[3] * xy2 + r2 * (d[10] + r2 * d[11])
        return np.stack([xd, yd], axis=1)
    r = np.hypot(x, y)
    th = np.arctan(r)
    t2 = th * th
    thd = th * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(r > 1e-12, thd / r, 1.0)
    return xy * s[:, None]


def undistort_normalized(xy_d: np.ndarray, cam: CameraModel, apply_distortion: bool = True,
                         tol: float = 1e-12, max_iter: int = 30) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton iterations (vectorised).

    ``xy_d`` (N, 2) distorted normalised coordinates -> (N, 2) float64 undistorted,
    NaN where the model has no inverse within its one-to-one region (see
    :func:`_radial_limit`) or Newton did not converge to ``1e-9`` (about 1e-6 px).
    """
    code, d = _model_code(cam, apply_distortion)
    xy_d = np.asarray(xy_d, dtype=np.float64).reshape(-1, 2)
    if code == _MODEL_NONE or xy_d.shape[0] == 0:
        return xy_d.copy()
    r2max = _radial_limit(code, d)
    if code == _MODEL_FISHEYE:
        rd = np.hypot(xy_d[:, 0], xy_d[:, 1])
        th = np.clip(rd, 0.0, np.pi / 2 - 1e-6)  # start: theta_d ~ theta
        for _ in range(max_iter):
            t2 = th * th
            f = th * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3])))) - rd
            df = 1 + t2 * (3 * d[0] + t2 * (5 * d[1] + t2 * (7 * d[2] + t2 * 9 * d[3])))
            step = f / np.where(np.abs(df) > 1e-12, df, 1e-12)
            th = np.clip(th - step, 0.0, np.pi / 2 - 1e-9)
            if not np.any(np.abs(step) > tol):
                break
        r = np.tan(th)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rd > 1e-12, r / rd, 1.0)
        out = xy_d * s[:, None]
    else:
        xd, yd = xy_d[:, 0], xy_d[:, 1]
        x, y = xd.copy(), yd.copy()
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
        for _ in range(max_iter):
            r2 = x * x + y * y
            num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
            rad = num / den
            drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) * den - num * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / (den * den)
            tx = 2 * r2 * s2 + s1  # d(s1 r2 + s2 r2^2)/dr2
            ty = 2 * r2 * s4 + s3
            fx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + r2 * s2) - xd
            fy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + r2 * s4) - yd
            a = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x + 2 * x * tx
            b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y + 2 * y * tx
            c = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y + 2 * x * ty
            e = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x + 2 * y * ty
            det = a * e - b * c
            with np.errstate(invalid="ignore", divide="ignore"):
                dx = (e * fx - b * fy) / det
                dy = (a * fy - c * fx) / det
            x = x - dx
            y = y - dy
            if not np.any(np.abs(dx) + np.abs(dy) > tol):
                break
        out = np.stack([x, y], axis=1)
    with np.errstate(invalid="ignore"):
        resid = np.abs(distort_normalized(out, cam, apply_distortion) - xy_d).max(axis=1)
        bad = ~(resid < 1e-9) | ~((out ** 2).sum(axis=1) <= r2max)
    out[bad] = np.nan
    return out


# --------------------------------------------------------------------------- point-wise API


def backproject(u, v, z, cam: CameraModel, apply_distortion: bool = True) -> np.ndarray:
    """Pixels + depth -> 3D points in that camera's optical frame (paper eq. 1).

    ``u``, ``v``: pixel coordinates (arrays of one shape, or scalars), pixel centres at
    integers; ``z``: depth along the optical axis in metres (broadcast to ``u``).
    Returns (N, 3) float64 (N = ``u.size``), NaN rows where ``z`` is not finite and
    positive or the pixel has no undistorted ray. With distortion the pixel is
    undistorted first (Newton iterations, exact to ~1e-6 px).
    """
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    z = np.asarray(z, dtype=np.float64)
    z = np.full(u.shape, float(z)) if z.ndim == 0 else z.ravel()
    if not (u.shape == v.shape == z.shape):
        raise ValueError(f"backproject: u, v, z must have the same size, got {u.size}, {v.size}, {z.size}")
    K = cam.K
    yn = (v - K[1, 2]) / K[1, 1]
    xn = (u - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    xy = undistort_normalized(np.stack([xn, yn], axis=1), cam, apply_distortion)
    with np.errstate(invalid="ignore"):
        zz = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    return np.stack([xy[:, 0] * zz, xy[:, 1] * zz, zz], axis=1)


def project(points: np.ndarray, cam: CameraModel, apply_distortion: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """3D points in a camera's optical frame -> pixels (paper eq. 3-4, plus distortion).

    ``points`` (N, 3) metres. Returns ``uv`` (N, 2) float64 pixel coordinates (not
    clipped to the image) and ``valid`` (N,) bool: finite, ``z > 0`` and inside the
    distortion model's one-to-one region. ``uv`` is NaN where not valid. Equivalent
    to ``cv2.projectPoints`` with zero rvec/tvec.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    code, d = _model_code(cam, apply_distortion)
    with np.errstate(invalid="ignore", divide="ignore"):
        valid = np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)
        xy = P[:, :2] / np.where(valid, P[:, 2], 1.0)[:, None]
        if code != _MODEL_NONE:
            valid &= (xy ** 2).sum(axis=1) <= _radial_limit(code, d)
    xyd = distort_normalized(xy, cam, apply_distortion)
    K = cam.K
    uv = np.empty((P.shape[0], 2))
    uv[:, 0] = K[0, 0] * xyd[:, 0] + K[0, 1] * xyd[:, 1] + K[0, 2]
    uv[:, 1] = K[1, 1] * xyd[:, 1] + K[1, 2]
    uv[~valid] = np.nan
    return uv, valid


# --------------------------------------------------------------------------- per-frame kernels
#
# error_model="numpy" (no zero-division branch) and fastmath without nnan/ninf let LLVM
# vectorise the forward pass; NaN/inf tests stay exact. All single-threaded (no prange):
# thread-safe, and the 2-core budget is left to the rest of the pipeline.

_FM = {"contract", "arcp", "reassoc", "nsz"}
#: u, v written by the forward kernels where the forward map is invalid (far outside any image).
_INVALID = np.float32(-1.0e30)
_ZERO = np.float32(0.0)
_INF = np.float32(np.inf)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _radtan(x, y, d):
    """OpenCV radial-tangential (+ rational, + thin prism) distortion of normalised (x, y)."""
    r2 = x * x + y * y
    radial = (1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))) / (1.0 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])))
    xy2 = 2.0 * x * y
    xd = x * radial + d[2] * xy2 + d[3] * (r2 + 2.0 * x * x) + r2 * (d[8] + r2 * d[9])
    yd = y * radial + d[2] * (r2 + 2.0 * y * y) + d[3] * xy2 + r2 * (d[10] + r2 * d[11])
    return xd, yd


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _fisheye(x, y, d):
    """OpenCV fisheye (equidistant) distortion of normalised (x, y)."""
    r = np.sqrt(x * x + y * y)
    th = np.arctan(r)
    t2 = th * th
    thd = th * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
    s = thd / max(r, 1e-30)  # r == 0 only at x == y == 0, where the product is 0 anyway
    return x * s, y * s


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _forward_radtan(depth, rx, ry, rz, T, d, k, r2max, uo, vo, zo):
    """Eq. 1-4 for every depth pixel: u, v (pixels of camera ``k``) and Z_c.

    depth (n,) float32 m; rx, ry, rz (n,) float32 = R @ ray; T (3,), d (12,), k = (fx,
    skew, cx, fy, cy) float32; r2max the distortion model's one-to-one limit on the
    undistorted radius^2. Outputs (n,) float32; where the depth is not finite and
    positive, Z_c <= 0 or beyond r2max: u = ``_INVALID`` (v and Z_c then meaningless).
    """
    t0, t1, t2 = T[0], T[1], T[2]
    fx, s, cx, fy, cy = k[0], k[1], k[2], k[3], k[4]
    for i in range(depth.shape[0]):
        z = depth[i]
        X = z * rx[i] + t0
        Y = z * ry[i] + t1
        Z = z * rz[i] + t2
        iz = np.float32(1.0) / Z
        x = X * iz
        y = Y * iz
        xd, yd = _radtan(x, y, d)
        uo[i] = fx * xd + s * yd + cx
        vo[i] = fy * yd + cy
        zo[i] = Z
        if not ((z > _ZERO) & (z < _INF) & (Z > _ZERO) & (x * x + y * y <= r2max)):
            uo[i] = _INVALID  # (a masked store of u only keeps this loop vectorised)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _forward_fisheye(depth, rx, ry, rz, T, d, k, r2max, uo, vo, zo):
    """As :func:`_forward_radtan` with the equidistant model."""
    t0, t1, t2 = T[0], T[1], T[2]
    fx, s, cx, fy, cy = k[0], k[1], k[2], k[3], k[4]
    for i in range(depth.shape[0]):
        z = depth[i]
        X = z * rx[i] + t0
        Y = z * ry[i] + t1
        Z = z * rz[i] + t2
        iz = np.float32(1.0) / Z
        x = X * iz
        y = Y * iz
        xd, yd = _fisheye(x, y, d)
        uo[i] = fx * xd + s * yd + cx
        vo[i] = fy * yd + cy
        zo[i] = Z
        if not ((z > _ZERO) & (z < _INF) & (Z > _ZERO) & (x * x + y * y <= r2max)):
            uo[i] = _INVALID  # (a masked store of u only keeps this loop vectorised)


@njit(cache=True, nogil=True)
def _uv_out(uo, vo, out):
    """(n, 2) float32 colour pixels, NaN where the forward map is invalid."""
    for i in range(uo.shape[0]):
        if uo[i] > _INVALID:
            out[i, 0] = uo[i]
            out[i, 1] = vo[i]
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan


@njit(cache=True, nogil=True)
def _zbuffer(uo, vo, zo, zw, zh, zbuf, zidx, cell):
    """Scatter with nearest-wins into a zw x zh grid (nearest pixel: floor(u + 0.5)).

    zbuf float32 (zw*zh) must be inf and zidx (zw*zh) -1 where untouched. Writes
    cell[i] (the grid cell of depth pixel i or -1) and returns the number of cells won.
    """
    m = 0
    umax = zw - 0.5
    vmax = zh - 0.5
    for i in range(uo.shape[0]):
        c = -1
        u = uo[i]
        v = vo[i]
        Z = zo[i]
        if u >= -0.5 and v >= -0.5 and u < umax and v < vmax:
            c = int(v + 0.5) * zw + int(u + 0.5)
            if Z < zbuf[c]:
                if zidx[c] < 0:
                    m += 1
                zbuf[c] = Z
                zidx[c] = i
        cell[i] = c
    return m


@njit(cache=True, nogil=True)
def _gather(m, depth, rays_d, cell, zbuf, zidx, color, uo, vo, same, sx, sy, cw, ch):
    """Winners of the z-buffer -> points (depth frame), colours, depth indices; resets the buffers."""
    pts = np.empty((m, 3), np.float32)
    cols = np.empty((m, 3), np.uint8)
    index = np.empty(m, np.int64)
    j = 0
    for i in range(depth.shape[0]):
        c = cell[i]
        if c < 0 or zidx[c] != i:
            continue
        z = depth[i]
        pts[j, 0] = z * rays_d[i, 0]
        pts[j, 1] = z * rays_d[i, 1]
        pts[j, 2] = z * rays_d[i, 2]
        if same:
            p = c
        else:
            ui = min(max(int((uo[i] + 0.5) * sx), 0), cw - 1)
            vi = min(max(int((vo[i] + 0.5) * sy), 0), ch - 1)
            p = vi * cw + ui
        cols[j, 0] = color[p, 0]
        cols[j, 1] = color[p, 1]
        cols[j, 2] = color[p, 2]
        index[j] = i
        j += 1
        zbuf[c] = np.inf  # each won cell has exactly one winner: this restores every touched cell
        zidx[c] = -1
    return pts, cols, index


@njit(cache=True, nogil=True)
def _grid_zbuffer(uo, vo, zo, gx, gy, gw, gh, zbuf, zidx, gcell):
    """Z-buffer of the projected depth pixels on a grid: grid px = (u + 0.5) * g - 0.5."""
    for i in range(uo.shape[0]):
        gcell[i] = -1
        gu = (uo[i] + 0.5) * gx
        gv = (vo[i] + 0.5) * gy
        if not (gu >= 0.0 and gv >= 0.0 and gu < gw and gv < gh):
            continue
        c = int(gv) * gw + int(gu)
        gcell[i] = c
        if zo[i] < zbuf[c]:
            zbuf[c] = zo[i]
            zidx[c] = i


@njit(cache=True, nogil=True)
def _reverse(q, uo, vo, zo, gx, gy, gw, gh, zbuf, zidx, gcell, wd, hd, r, tol):
    """Per query colour pixel: (u, v) of the nearest visible registered depth pixel, or NaN."""
    nq = q.shape[0]
    out = np.full((nq, 2), np.nan)
    for k in range(nq):
        qu = q[k, 0]
        qv = q[k, 1]
        if not (np.isfinite(qu) and np.isfinite(qv)):
            continue
        gu = (qu + 0.5) * gx
        gv = (qv + 0.5) * gy
        if not (gu >= 0.0 and gv >= 0.0 and gu < gw and gv < gh):
            continue
        cu0 = int(gu)
        cv0 = int(gv)
        best = -1
        bd = np.inf
        # first guess: the nearest z-buffer winner within r cells
        for cv in range(max(cv0 - r, 0), min(cv0 + r + 1, gh)):
            for cu in range(max(cu0 - r, 0), min(cu0 + r + 1, gw)):
                j = zidx[cv * gw + cu]
                if j < 0:
                    continue
                du = uo[j] - qu
                dv = vo[j] - qv
                dd = du * du + dv * dv
                if dd < bd:
                    bd = dd
                    best = j
        if best < 0:
            continue
        # then every visible depth pixel within r depth pixels of the first guess
        bu = best % wd
        bv = best // wd
        for v in range(max(bv - r, 0), min(bv + r + 1, hd)):
            for u in range(max(bu - r, 0), min(bu + r + 1, wd)):
                i = v * wd + u
                c = gcell[i]
                if c < 0 or zo[i] > zbuf[c] + tol:
                    continue
                du = uo[i] - qu
                dv = vo[i] - qv
                dd = du * du + dv * dv
                if dd < bd:
                    bd = dd
                    best = i
        out[k, 0] = best % wd
        out[k, 1] = best // wd
    return out


def _kvec(cam: CameraModel) -> np.ndarray:
    """(fx, skew, cx, fy, cy) float32 for the kernels."""
    K = cam.K
    return np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]], dtype=np.float32)


# --------------------------------------------------------------------------- the per-frame object


class _Scratch:
    """Per-depth-size work arrays (float32 u, v, Z_c and int64 cells), reused under the lock."""

    def __init__(self, n: int):
        self.uo = np.empty(n, np.float32)
        self.vo = np.empty(n, np.float32)
        self.zo = np.empty(n, np.float32)
        self.cell = np.empty(n, np.int64)


class Registration:
    """Fast per-frame registration for one calibration (paper s.2.2.1 and s.4.4).

    Precomputes the depth camera's undistorted per-pixel rays (unit z) and their
    rotation into the colour frame once; each frame is then a few numba passes
    (single-threaded). Work arrays and the colour z-buffer are reused between calls
    under a lock, so one object may be shared between threads (calls then run one
    at a time; the kernels release the GIL).

    ``occlusion_tolerance_m``: in :meth:`color_to_depth`, a depth pixel counts as
    visible from the colour camera when its colour-frame depth is within this of the
    nearest surface in its z-buffer cell (default: ``params.occlusion_tolerance_m`` where
    the schema has it, else 5 mm: less than a berry radius, more than a steep surface's
    depth change across one depth pixel at 0.3-1 m).
    """

    def __init__(self, calib: Calibration, params: RegistrationParams = RegistrationParams(), *,
                 occlusion_tolerance_m: float | None = None):
        if not isinstance(calib, Calibration):
            raise CalibrationError(f"Registration needs a Calibration, got {type(calib).__name__}")
        if occlusion_tolerance_m is None:
            occlusion_tolerance_m = params.occlusion_tolerance_m
        if not (occlusion_tolerance_m >= 0):
            raise ValueError(f"occlusion_tolerance_m must be >= 0, got {occlusion_tolerance_m!r}")
        self.calib = calib
        self.params = params
        self.occlusion_tolerance_m = float(occlusion_tolerance_m)
        self._apply = bool(params.apply_distortion)
        code, d = _model_code(calib.color, self._apply)
        self._forward_kernel = _forward_fisheye if code == _MODEL_FISHEYE else _forward_radtan
        self._d = d.astype(np.float32)
        self._r2max = np.float32(min(_radial_limit(code, d), 3.0e38))
        self._T = calib.T.astype(np.float32)
        self._rays: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._scratch: dict[tuple[int, int], _Scratch] = {}
        self._zbuffers: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        self._rays_for((calib.depth.height, calib.depth.width))

    # ---- precomputation

    def depth_camera(self, shape: tuple[int, int]) -> CameraModel:
        """The depth camera for a depth image of ``shape`` (H, W): the calibration's, or a scaled copy."""
        h, w = shape
        cam = self.calib.depth
        if (h, w) == (cam.height, cam.width):
            return cam
        if h <= 0 or w <= 0 or abs(w / cam.width - h / cam.height) > 0.02 * (w / cam.width):
            raise CalibrationError(f"depth image {w}x{h} does not match the depth calibration "
                                   f"{cam.width}x{cam.height} (nor a scaled copy of it)")
        return cam.scaled(w, h)

    def _rays_for(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(rays_d (n, 3) float32 unit-z undistorted rays, rays_c (3, n) float32 = R @ rays_d)."""
        got = self._rays.get(shape)
        if got is not None:
            return got
        cam = self.depth_camera(shape)
        h, w = shape
        vv, uu = np.mgrid[0:h, 0:w]
        rays = backproject(uu.ravel(), vv.ravel(), 1.0, cam, self._apply)
        rays_d = np.ascontiguousarray(rays, dtype=np.float32)
        rays_c = np.ascontiguousarray((self.calib.R @ rays.T).astype(np.float32))
        self._rays[shape] = (rays_d, rays_c)
        self._scratch[shape] = _Scratch(h * w)
        return rays_d, rays_c

    def _zbuffer_for(self, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
        """Persistent z-buffer (inf) and winner index (-1); the kernels restore them after use."""
        got = self._zbuffers.get(n_cells)
        if got is None:
            if len(self._zbuffers) >= 4:  # a few colour sizes at most; drop the oldest
                self._zbuffers.pop(next(iter(self._zbuffers)))
            got = (np.full(n_cells, np.inf, np.float32), np.full(n_cells, -1, np.int32))
            self._zbuffers[n_cells] = got
        return got

    @staticmethod
    def _depth_array(depth_m) -> np.ndarray:
        d = np.asarray(depth_m)
        if d.ndim != 2:
            raise ValueError(f"depth must be (H, W) float metres, got shape {d.shape}")
        return np.ascontiguousarray(d, dtype=np.float32)

    def _forward(self, d: np.ndarray, cam: CameraModel) -> _Scratch:
        """Run eq. 1-4 for every pixel of ``d`` into the scratch arrays (hold the lock)."""
        _, rays_c = self._rays_for(d.shape)
        s = self._scratch[d.shape]
        self._forward_kernel(d.ravel(), rays_c[0], rays_c[1], rays_c[2], self._T, self._d, _kvec(cam),
                             self._r2max, s.uo, s.vo, s.zo)
        return s

    def color_camera(self, width: int | None = None, height: int | None = None) -> CameraModel:
        """The colour camera for an image of ``width`` x ``height`` (default: calibration size)."""
        cam = self.calib.color
        if width is None or (width, height) == (cam.width, cam.height):
            return cam
        return cam.scaled(int(width), int(height))

    # ---- per frame

    def depth_points(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth (H, W) float32 metres -> (H, W, 3) float32 points in the depth optical frame.

        NaN where the depth is not finite and positive (eq. 1 with undistorted rays).
        """
        d = self._depth_array(depth_m)
        rays_d, _ = self._rays_for(d.shape)
        with np.errstate(invalid="ignore"):
            z = np.where((d > 0) & (d < np.inf), d, np.float32(np.nan))
        return (z.reshape(-1, 1) * rays_d).reshape(d.shape + (3,))

    def depth_to_color(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth (H, W) -> (H, W, 2) float32 colour pixel (u, v) of each depth pixel (eq. 1-4).

        Coordinates are in the full-resolution colour image of the calibration and are
        not clipped to it; NaN where the depth is invalid, the point is not in front of
        the colour camera, or outside the distortion model's one-to-one region.
        """
        d = self._depth_array(depth_m)
        out = np.empty((d.size, 2), np.float32)
        with self._lock:
            s = self._forward(d, self.calib.color)
            _uv_out(s.uo, s.vo, out)
        return out.reshape(d.shape + (2,))

    def colored_cloud(self, depth_m: np.ndarray, color_bgr: np.ndarray,
                      zbuffer_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coloured point cloud of the depth pixels visible in the colour image (paper s.2.2.1).

        ``depth_m`` (H, W) float32 metres (NaN invalid); ``color_bgr`` (h, w, 3) uint8
        BGR of any size (the colour intrinsics are scaled to it; (h, w) grey and
        (h, w, 4) BGRA are accepted). Returns ``points`` (N, 3) float32 in the depth
        optical frame, ``colors`` (N, 3) uint8 BGR (nearest colour pixel, no
        interpolation) and ``depth_index`` (N,) int64 flat index ``v * W + u`` of the
        depth pixel, increasing. Where several depth pixels land on one z-buffer cell
        only the nearest (smallest colour-frame depth; the first on a tie) is kept;
        depth pixels projecting outside the colour image are dropped.

        ``zbuffer_size`` ``(width, height)``: the z-buffer grid; default the colour
        image's size (the paper's rule: one colour pixel, one point). Give a size near
        the depth image's to resolve occlusions while sampling colour from a large image.
        """
        d = self._depth_array(depth_m)
        img = np.asarray(color_bgr)
        if img.ndim == 2:
            img = img[:, :, None]
        if img.ndim != 3 or img.shape[2] not in (1, 3, 4) or img.dtype != np.uint8:
            raise ValueError(f"colour image must be uint8 (h, w, 3) BGR, got {img.dtype} {img.shape}")
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        ch, cw = img.shape[:2]
        flat = np.ascontiguousarray(img).reshape(ch * cw, img.shape[2])
        if zbuffer_size is None:
            zw, zh, same = cw, ch, True
        else:
            zw, zh, same = int(zbuffer_size[0]), int(zbuffer_size[1]), False
            if zw <= 0 or zh <= 0:
                raise ValueError(f"zbuffer_size must be positive, got {zbuffer_size!r}")
        zcam = self.color_camera(zw, zh)
        rays_d, _ = self._rays_for(d.shape)
        with self._lock:
            s = self._forward(d, zcam)
            zbuf, zidx = self._zbuffer_for(zw * zh)
            m = _zbuffer(s.uo, s.vo, s.zo, zw, zh, zbuf, zidx, s.cell)
            return _gather(m, d.ravel(), rays_d, s.cell, zbuf, zidx, flat, s.uo, s.vo, same,
                           cw / zw, ch / zh, cw, ch)

    def agreement(self, depth_m: np.ndarray, registered_m: np.ndarray, tolerance_m: float = 0.01,
                  tolerance_rel: float = 0.02) -> dict:
        """How well this calibration's registration agrees with a depth image already registered
        to the colour camera by someone else (the Azure Kinect driver's ``depth_to_rgb``, made with
        its factory calibration): each depth pixel mapped by eq. 1-4 is compared, in colour-frame
        z, with the registered depth where it lands (the same surface: within ``tolerance_m`` or
        ``tolerance_rel`` x z).

        Returns ``pixels`` (compared), ``in_front_share``: pixels that land in front of the
        surface registered there, which a z-buffer that keeps the nearest surface never shows
        where the two calibrations agree (noise aside), so it is the share that measures a wrong
        calibration; ``behind_share``: pixels behind it (also occlusion: a surface hidden from
        the colour camera); ``median_abs_mm``."""
        d = self._depth_array(depth_m)
        reg = np.asarray(registered_m, dtype=np.float32)
        if reg.ndim != 2:
            raise ValueError(f"registered depth must be (H, W) metres, got shape {reg.shape}")
        cam = self.color_camera(reg.shape[1], reg.shape[0])
        with self._lock:
            s = self._forward(d, cam)
            uo, vo, zo = s.uo.copy(), s.vo.copy(), s.zo.copy()
        ok = uo > _INVALID
        iu = np.rint(np.where(ok, uo, -1)).astype(np.int64)
        iv = np.rint(np.where(ok, vo, -1)).astype(np.int64)
        ok &= (iu >= 0) & (iu < reg.shape[1]) & (iv >= 0) & (iv < reg.shape[0])
        zr = np.full(zo.shape, np.nan, np.float32)
        zr[ok] = reg[iv[ok], iu[ok]]
        ok &= np.isfinite(zr) & (zr > 0)
        if not ok.any():
            return {"pixels": 0, "in_front_share": None, "behind_share": None, "median_abs_mm": None}
        diff = zo[ok] - zr[ok]
        tol = np.maximum(tolerance_m, tolerance_rel * zr[ok])
        return {"pixels": int(ok.sum()), "in_front_share": round(float(np.mean(diff < -tol)), 4),
                "behind_share": round(float(np.mean(diff > tol)), 4),
                "median_abs_mm": round(float(np.median(np.abs(diff))) * 1e3, 2)}

    @staticmethod
    def summarise_agreement(checks: list[dict]) -> dict:
        """A run's :meth:`agreement` results (each with ``agrees``, as
        :meth:`~grape_yield_ros.core.pipeline.Pipeline.driver_check` gives them) in one: frames,
        frames disagreeing, the median in-front share and the verdict."""
        shares = [c["in_front_share"] for c in checks if c["in_front_share"] is not None]
        bad = sum(1 for c in checks if c["agrees"] is False)
        return {"frames": len(checks), "frames_disagreeing": bad,
                "in_front_share_median": round(float(np.median(shares)), 4) if shares else None,
                "calibration": "no pixels compared" if not shares else "disagrees" if bad else "agrees"}

    def color_to_depth(self, uv_color: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Reverse mapping (paper s.4.4): colour pixels -> nearest registered depth pixel.

        ``uv_color`` (N, 2) pixel coordinates in the full-resolution colour image of
        the calibration. Returns (N, 2) float64 depth pixel (u, v) (integer values) of
        the depth pixel visible from the colour camera whose colour projection is
        nearest the query, searched within ``params.reverse_search_px`` depth pixels
        (see the module docstring); NaN where there is none (no valid depth near the
        query, or the query outside the colour image).
        """
        q = np.asarray(uv_color, dtype=np.float64).reshape(-1, 2)
        d = self._depth_array(depth_m)
        if q.shape[0] == 0:
            return np.empty((0, 2))
        cam_c = self.calib.color
        cam_d = self.depth_camera(d.shape)
        # Grid cell ~ one depth pixel's footprint in the colour image (focal length ratio).
        f = min(1.0, float(np.sqrt((cam_d.fx * cam_d.fy) / (cam_c.fx * cam_c.fy))))
        gw, gh = max(1, int(round(cam_c.width * f))), max(1, int(round(cam_c.height * f)))
        gx, gy = gw / cam_c.width, gh / cam_c.height
        zbuf = np.full(gw * gh, np.inf, np.float32)
        zidx = np.full(gw * gh, -1, np.int64)
        with self._lock:
            s = self._forward(d, cam_c)
            _grid_zbuffer(s.uo, s.vo, s.zo, gx, gy, gw, gh, zbuf, zidx, s.cell)
            return _reverse(q, s.uo, s.vo, s.zo, gx, gy, gw, gh, zbuf, zidx, s.cell, d.shape[1], d.shape[0],
                            int(self.params.reverse_search_px), np.float32(self.occlusion_tolerance_m))
