"""Berry-scale evidence in the depth, for frames whose noise is spatially correlated.

The convex regions of :mod:`.convexity` are found at a fine scale (a fifth of a berry
radius), so that touching and half-hidden berries come apart, and tested against a noise
estimate that assumes independent pixels. Every real ToF's noise is spatially correlated
(depth-engine filtering, a phone vendor's smoothing, lens blur): then that estimate reads a
fraction of the noise, and blobs of noise on a flat leaf pass as berries. Where
:func:`.convexity.correlation_ratio` says a frame's noise is correlated, each candidate must
also show the evidence below; on white noise the fine-scale tests are right and nothing changes.

The evidence is a matched filter over the whole berry: over the disk of the candidate's
sphere (its projected centre, ``r_px = R f / z``) the pixels that are its own (not an
occluder nearer than its apex by ``occ_tol``, not background farther than its centre by
``behind_tol``) are fitted by ``c + p x + q y + beta h + g1 h cos 2t + g2 h sin 2t``, with
``h = R (1 - sqrt(1 - rho^2))`` the relief of a sphere of radius R (``beta = 1`` on the
sphere, 0 on any plane: a leaf, whatever its tilt) and ``t`` the polar angle.

The noise of ``beta`` is measured, not modelled. A sphere is umbilic: its relief has no
quadrupolar part (``g1 = g2 = 0``), while noise gives ``g1, g2`` as much as ``beta``, white or
correlated, whatever its spectrum. So the same fit at a lattice of points over the frame, per
depth band (the noise grows with range), gives the scale from the lower quartile of
``|(g1, g2)|`` (creases and canes, which do have a quadrupolar relief, fall in the upper
quartiles), and the evidence is ``beta`` over that scale: a z-score whose null distribution
does not depend on the sensor.
"""

from __future__ import annotations

import numba
import numpy as np

#: quartile used for the noise scale, and that quantile of a Rayleigh distribution of scale 1
_Q = 0.25
_RAYLEIGH_Q = float(np.sqrt(-2.0 * np.log(1.0 - _Q)))


@numba.njit(cache=True, nogil=True)
def sphere_fits(depth, us, vs, zc, r_px, radius_m, occ_tol, behind_tol, steps):
    """Least-squares fit of ``depth ~ c + p x + q y + beta h + g1 h cos 2t + g2 h sin 2t`` over each
    candidate's own pixels: ``h = R (1 - sqrt(1 - rho^2))`` the relief of a sphere of radius R
    (``beta = 1``; 0 on any plane), ``t`` the polar angle, so that ``g1, g2`` are the relief's
    deviatoric (quadrupolar) part, 0 on a sphere, which noise alone gives. The disk of ``r_px[i]`` px
    around (us[i], vs[i]) (the projected centre); pixels nearer than the sphere's apex depth
    ``zc[i] - R`` by more than ``occ_tol`` (an occluder) or farther than its centre by more than
    ``behind_tol`` (background) left out; a lattice of ``steps[i]`` px.

    Returns (n, 4): beta, g1, g2 in units of their own white-noise std (so that with white noise
    of std s each is N(0, s^2) apart from the signal: metres) and the own share of the disk; NaN
    rows with fewer than 12 own pixels or a singular fit."""
    H, W = depth.shape
    n = us.shape[0]
    out = np.full((n, 4), np.nan)
    M = np.zeros((6, 6))
    L = np.zeros((6, 6))
    b = np.zeros(6)
    v = np.zeros(6)
    coef = np.zeros(6)
    e = np.zeros(6)
    col = np.zeros(6)
    minv = np.zeros(6)
    for i in range(n):
        r = r_px[i]
        st = max(1, int(steps[i]))
        kr = int(r / st + 1.0)
        u0 = us[i]
        v0 = vs[i]
        if not (u0 == u0 and v0 == v0 and r > 0):
            continue
        iu = int(np.floor(u0 + 0.5))
        iv = int(np.floor(v0 + 0.5))
        apex = zc[i] - radius_m
        M[:, :] = 0.0
        b[:] = 0.0
        n_own = 0
        n_disk = 0
        for jy in range(-kr, kr + 1):
            y = iv + jy * st
            for jx in range(-kr, kr + 1):
                x = iu + jx * st
                dx = (x - u0) / r
                dy = (y - v0) / r
                rho2 = dx * dx + dy * dy
                if rho2 >= 1.0:
                    continue
                n_disk += 1
                if y < 0 or y >= H or x < 0 or x >= W:
                    continue
                z = depth[y, x]
                if not (z == z) or z < apex - occ_tol or z > zc[i] + behind_tol:
                    continue
                h = radius_m * (1.0 - np.sqrt(1.0 - rho2))
                hr = h / rho2 if rho2 > 0 else 0.5 * radius_m
                v[0] = 1.0
                v[1] = dx
                v[2] = dy
                v[3] = h
                v[4] = hr * (dx * dx - dy * dy)
                v[5] = hr * 2.0 * dx * dy
                for a in range(6):
                    b[a] += v[a] * (z - zc[i])
                    for c in range(a, 6):
                        M[a, c] += v[a] * v[c]
                n_own += 1
        if n_own < 12:
            continue
        # M = L L^T (Cholesky); a pivot that is not positive: a singular fit
        if not _cholesky6(M, L):
            continue
        _chol_solve6(L, b, coef)
        for a in (3, 4, 5):
            e[:] = 0.0
            e[a] = 1.0
            _chol_solve6(L, e, col)
            minv[a] = col[a]                 # the diagonal of M^-1
        if not (minv[3] > 0 and minv[4] > 0 and minv[5] > 0):
            continue
        out[i, 0] = coef[3] / np.sqrt(minv[3])
        out[i, 1] = coef[4] / np.sqrt(minv[4])
        out[i, 2] = coef[5] / np.sqrt(minv[5])
        out[i, 3] = n_own / max(n_disk, 1)
    return out


@numba.njit(cache=True, nogil=True)
def _cholesky6(M, L):
    """Lower Cholesky factor of the symmetric 6x6 ``M`` (its upper triangle is read) into ``L``;
    False where a pivot is not positive (a singular or indefinite matrix)."""
    n = 6
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 1e-300):
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            t = M[j, i]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return True


@numba.njit(cache=True, nogil=True)
def _chol_solve6(L, b, x):
    """Solve ``L L^T x = b`` (6x6) into ``x``."""
    n = 6
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


def _fits(depth, us, vs, zc, radius_m, focal_px, occ_tol, behind_tol, points_per_radius):
    """:func:`sphere_fits` at the prior radius's projection, about ``points_per_radius`` lattice
    points across each radius."""
    r = radius_m * focal_px / zc
    return sphere_fits(depth, us, vs, zc, r, float(radius_m), float(occ_tol), float(behind_tol),
                       np.maximum(1, np.floor(r / points_per_radius)).astype(np.int64))


def _lattice(valid: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """About ``n`` pixels of ``valid`` on a regular lattice (columns, rows as float64)."""
    H, W = valid.shape
    cnt = int(np.count_nonzero(valid))
    if cnt == 0:
        return np.zeros(0), np.zeros(0)
    step = max(1, int(np.sqrt(cnt / max(n, 1))))
    sub = valid[step // 2::step, step // 2::step]
    ys, xs = np.nonzero(sub)
    return (xs * step + step // 2).astype(np.float64), (ys * step + step // 2).astype(np.float64)


#: depth bands of the noise scale: ratio between band edges
BAND_RATIO = 1.25


def noise_scales(depth: np.ndarray, radius_m: float, focal_px: float, occ_tol: float, behind_tol: float,
                 min_radius_px: float = 0.0, samples: int = 400, points_per_radius: float = 6.0,
                 min_samples: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """The noise std of the sphere fit's coefficients (m, in the units :func:`sphere_fits` gives
    them) by depth band: ``(band edges (m, increasing), scale per band)``, from the Rayleigh
    scale of the deviatoric ``|(g1, g2)|`` (its lower quartile) over a lattice of points of the
    map (berries, leaves, canes alike: a berry is umbilic, so its own relief does not count;
    creases and canes, which are not, fall in the upper quartiles). A band with fewer than
    ``min_samples`` fits takes its nearest neighbour's scale; none at all: empty arrays."""
    valid = np.isfinite(depth)
    if min_radius_px > 0:
        with np.errstate(invalid="ignore", divide="ignore"):
            valid &= radius_m * focal_px / depth >= min_radius_px
    us, vs = _lattice(valid, samples)
    if us.size < min_samples:
        return np.zeros(0), np.zeros(0)
    zc = depth[vs.astype(np.int64), us.astype(np.int64)].astype(np.float64) + radius_m
    fits = _fits(depth, us, vs, zc, radius_m, focal_px, occ_tol, behind_tol, points_per_radius)
    g = np.hypot(fits[:, 1], fits[:, 2])
    ok = np.isfinite(g)
    if ok.sum() < min_samples:
        return np.zeros(0), np.zeros(0)
    zs, g = zc[ok], g[ok]
    nb = max(1, int(np.ceil(np.log(zs.max() / zs.min()) / np.log(BAND_RATIO))))
    edges = zs.min() * BAND_RATIO ** np.arange(nb + 1)
    edges[-1] = max(edges[-1], zs.max()) * (1 + 1e-9)
    band = np.clip(np.searchsorted(edges, zs, side="right") - 1, 0, nb - 1)
    scale = np.full(nb, np.nan)
    for i in range(nb):
        gi = g[band == i]
        if gi.size >= min_samples:
            scale[i] = float(np.quantile(gi, _Q)) / _RAYLEIGH_Q
    have = np.flatnonzero(np.isfinite(scale))
    if have.size == 0:
        scale[:] = float(np.quantile(g, _Q)) / _RAYLEIGH_Q
    else:
        for i in np.flatnonzero(~np.isfinite(scale)):
            scale[i] = scale[have[np.argmin(np.abs(have - i))]]
    return edges, scale


def sphere_evidence(depth: np.ndarray, us, vs, zc, radius_m: float, focal_px: float, edges: np.ndarray,
                    scales: np.ndarray, occ_tol: float, behind_tol: float,
                    points_per_radius: float = 6.0) -> np.ndarray:
    """z-score (n,) of the sphere relief ``beta`` of candidates centred at pixels (us, vs) with
    centre depth ``zc`` (m): ``beta`` over the noise scale of its depth band (:func:`noise_scales`;
    nearest band outside them); NaN where no fit."""
    us = np.asarray(us, np.float64)
    if us.size == 0 or scales.size == 0:
        return np.full(us.size, np.nan)
    zc = np.asarray(zc, np.float64)
    fits = _fits(depth, us, np.asarray(vs, np.float64), zc, radius_m, focal_px, occ_tol, behind_tol,
                 points_per_radius)
    band = np.clip(np.searchsorted(edges, zc, side="right") - 1, 0, scales.size - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return fits[:, 0] / scales[band]
