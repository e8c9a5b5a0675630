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

The noise of ``beta`` comes from the frame (:func:`noise_model`). Immerkaer's operator (the
product of two 1-D second differences) is zero on any quadric, and with taps 1 to 4 px apart it
spans at most 9 px, so a berry's or a leaf's shape barely reaches it: it reads the noise alone,
and how its variance grows with the taps' spacing says how the noise is correlated. Per depth
band (the noise grows with range) those variances fit a white part (quantisation, shot noise)
plus a part correlated over a Gaussian. ``beta``'s variance under that noise is then computed for
each candidate's own pixels (``w^T C w`` with ``w`` the fit's weights), so the evidence is a
z-score whether the noise is white or correlated. The fit leaves out what it finds well in front
of it (an occluder over the berry's rim). Berry shapes never enter the noise estimate, so a
band that is all bunch reads its noise as a band of leaf does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def sphere_fits(depth, us, vs, zc, r_px, radius_m, occ_tol, behind_tol, steps, corr_px=None, noise_std=None,
                trim_sigmas=3.0, passes=3):
    """Least-squares fit of ``depth ~ c + p x + q y + beta h + g1 h cos 2t + g2 h sin 2t`` over each
    candidate's own pixels: ``h = R (1 - sqrt(1 - rho^2))`` the relief of a sphere of radius R
    (``beta = 1``; 0 on any plane), ``t`` the polar angle, so that ``g1, g2`` are the relief's
    deviatoric (quadrupolar) part, 0 on a sphere, which noise alone gives. The disk of ``r_px[i]`` px
    around (us[i], vs[i]) (the projected centre); pixels nearer than the sphere's apex depth
    ``zc[i] - R`` by more than ``occ_tol`` (an occluder) or farther than its centre by more than
    ``behind_tol`` (background) left out; a lattice of ``steps[i]`` px. With ``noise_std`` (n,) (m,
    the per-pixel depth noise), the fit is repeated up to ``passes`` times without the pixels that
    lie nearer than it by more than ``trim_sigmas`` of that: the part of an occluder in front that
    the apex test keeps (a neighbour overlapping the berry's rim is nearer than the rim, not than
    the apex); noise alone puts a pixel there about once in a thousand.

    Returns (n, 5): beta, g1, g2 in units of their own white-noise std (so that with white noise
    of std s each is N(0, s^2) apart from the signal: metres), the own share of the disk, and the
    variance of that beta under unit-variance noise correlated as ``exp(-d^2 / (4 corr_px[i]^2))``
    (``d`` in px; 1 on white noise, or where ``corr_px`` is None or <= 0); NaN rows with fewer than
    12 own pixels or a singular fit."""
    H, W = depth.shape
    n = us.shape[0]
    out = np.full((n, 5), np.nan)
    w3 = np.zeros(6)
    M = np.zeros((6, 6))
    L = np.zeros((6, 6))
    b = np.zeros(6)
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
        G = 2 * kr + 1
        basis = np.zeros((G * G, 6))          # each own point's v, its depth - zc and grid cell
        dz = np.zeros(G * G)
        cell = np.zeros(G * G, np.int64)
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
                basis[n_own, 0] = 1.0
                basis[n_own, 1] = dx
                basis[n_own, 2] = dy
                basis[n_own, 3] = h
                basis[n_own, 4] = hr * (dx * dx - dy * dy)
                basis[n_own, 5] = hr * 2.0 * dx * dy
                dz[n_own] = z - zc[i]
                cell[n_own] = (jy + kr) * G + jx + kr
                n_own += 1
        use = np.ones(n_own, np.bool_)
        lim = 0.0                                 # < 0: trim the points that far in front of the fit
        if noise_std is not None:
            if noise_std[i] > 0:
                lim = -trim_sigmas * noise_std[i]
        ok = _fit_kept(basis, dz, use, n_own, M, L, b, coef)
        for _ in range(passes if lim < 0 else 0):
            if not ok or not _drop_in_front(basis, dz, use, n_own, coef, lim):
                break
            ok = _fit_kept(basis, dz, use, n_own, M, L, b, coef)
        if not ok:
            continue
        for a in (3, 4, 5):
            e[:] = 0.0
            e[a] = 1.0
            _chol_solve6(L, e, col)
            minv[a] = col[a]                 # the diagonal of M^-1
            if a == 3:
                w3[:] = col                  # beta's row of M^-1
        if not (minv[3] > 0 and minv[4] > 0 and minv[5] > 0):
            continue
        n_use = 0
        for k in range(n_own):
            if use[k]:
                n_use += 1
        out[i, 0] = coef[3] / np.sqrt(minv[3])
        out[i, 1] = coef[4] / np.sqrt(minv[4])
        out[i, 2] = coef[5] / np.sqrt(minv[5])
        out[i, 3] = n_use / max(n_disk, 1)
        sc = 0.0 if corr_px is None else corr_px[i]
        out[i, 4] = 1.0
        if sc > 0:
            wg = np.zeros((G, G))
            for k in range(n_own):
                if use[k]:
                    s = 0.0
                    for a in range(6):
                        s += basis[k, a] * w3[a]
                    wg[cell[k] // G, cell[k] % G] = s
            out[i, 4] = _correlated_variance(wg, st, sc) / minv[3]
    return out


@numba.njit(cache=True, nogil=True)
def _fit_kept(basis, dz, use, n, M, L, b, coef):
    """Least squares of ``dz`` on ``basis`` (rows k < n where ``use``) into ``coef``, with ``M`` its
    normal matrix and ``L`` the Cholesky factor; False with fewer than 12 points or a pivot that is
    not positive (a singular fit)."""
    M[:, :] = 0.0
    b[:] = 0.0
    m = 0
    for k in range(n):
        if not use[k]:
            continue
        m += 1
        for a in range(6):
            b[a] += basis[k, a] * dz[k]
            for c in range(a, 6):
                M[a, c] += basis[k, a] * basis[k, c]
    if m < 12 or not _cholesky6(M, L):
        return False
    _chol_solve6(L, b, coef)
    return True


@numba.njit(cache=True, nogil=True)
def _drop_in_front(basis, dz, use, n, coef, lim):
    """``use[k]``: whether point k's residual from the fit ``coef`` is not below ``lim`` (< 0: that
    far in front of it); True where any point changed."""
    changed = False
    for k in range(n):
        fit = 0.0
        for a in range(6):
            fit += basis[k, a] * coef[a]
        keep = dz[k] - fit >= lim
        if keep != use[k]:
            use[k] = keep
            changed = True
    return changed


@numba.njit(cache=True, nogil=True)
def _correlated_variance(wg, st, sc):
    """``w^T P w`` for :func:`sphere_fits`' beta weights ``wg`` (G, G) on one candidate's lattice grid
    (0 where not its own point) and ``P`` the correlation ``exp(-d^2 / (4 sc^2))`` between points
    ``st`` px apart per grid step: a separable Gaussian, so two 1-D passes over the grid."""
    G = wg.shape[0]
    m = min(G - 1, int(6.0 * sc / st) + 1)
    g = np.empty(2 * m + 1)
    for k in range(-m, m + 1):
        g[k + m] = np.exp(-(st * k) ** 2 / (4.0 * sc * sc))
    t = np.zeros((G, G))
    for y in range(G):
        for x in range(G):
            s = 0.0
            for k in range(max(-m, -x), min(m, G - 1 - x) + 1):
                s += g[k + m] * wg[y, x + k]
            t[y, x] = s
    q = 0.0
    for y in range(G):
        for x in range(G):
            w = wg[y, x]
            if w == 0.0:
                continue
            s = 0.0
            for k in range(max(-m, -y), min(m, G - 1 - y) + 1):
                s += g[k + m] * t[y + k, x]
            q += w * s
    return q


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


def _fits(depth, us, vs, zc, radius_m, focal_px, occ_tol, behind_tol, points_per_radius, corr_px=None,
          noise_std=None):
    """:func:`sphere_fits` at the prior radius's projection, about ``points_per_radius`` lattice
    points across each radius."""
    r = radius_m * focal_px / zc
    f64 = lambda a: None if a is None else np.ascontiguousarray(a, np.float64)  # noqa: E731
    return sphere_fits(depth, us, vs, zc, r, float(radius_m), float(occ_tol), float(behind_tol),
                       np.maximum(1, np.floor(r / points_per_radius)).astype(np.int64), f64(corr_px), f64(noise_std))


#: depth bands of the noise model: ratio between band edges
BAND_RATIO = 1.25
#: the taps' spacings (px) of Immerkaer's operator that sample the noise's spatial correlation
DILATIONS = (1, 2, 3, 4)
#: correlation scales tried (px; 0: white); the largest is about what four-pixel taps still resolve
_SIGMAS = np.concatenate([[0.0], np.geomspace(0.2, 3.0, 40)])
#: the noise variance is the mean square of the smaller ``_TRIM`` of |operator| (rims and steps fall
#: above it; a quantised, smooth surface reads 0 at most pixels, which rules out a median or the
#: smaller half), over that mean for x ~ N(0, 1): ``1 - 2 q phi(q) / _TRIM``, q the quantile of |x|
_TRIM = 0.9
_TRIM_Q = 1.6448536269514722
_TRIM_VAR = float(1.0 - 2.0 * _TRIM_Q * np.exp(-0.5 * _TRIM_Q ** 2) / np.sqrt(2.0 * np.pi) / _TRIM)


def immerkaer_gain(dilation: float, sigma_px: float) -> float:
    """Variance of Immerkaer's operator (taps ``dilation`` px apart) on unit-variance noise correlated
    as ``exp(-d^2 / (4 sigma^2))`` (white noise through a Gaussian of ``sigma`` px), over its value
    on white noise (36): the operator is the product of two 1-D second differences, so its
    variance is the square of ``sum_k c_k rho(dilation k)`` with ``c = (1, -4, 6, -4, 1)``."""
    if sigma_px <= 0:
        return 1.0
    k = np.arange(-2, 3)
    a = float(np.sum(np.array([1.0, -4.0, 6.0, -4.0, 1.0]) * np.exp(-(dilation * k) ** 2 / (4.0 * sigma_px ** 2))))
    return a * a / 36.0


_GAINS = np.array([[immerkaer_gain(s, g) for s in DILATIONS] for g in _SIGMAS])


@dataclass
class NoiseModel:
    """The depth noise of one frame by depth band: a white part plus a part correlated over a
    Gaussian, ``C(d) = white delta(d) + corr exp(-d^2 / (4 sigma^2))`` (m^2, d in px).

    * ``edges`` (nb + 1,): band edges of the sphere-centre depth (m, increasing);
    * ``white``, ``corr`` (nb,): the two variances (m^2); ``sigma_px`` (nb,): the correlation scale."""

    edges: np.ndarray
    white: np.ndarray
    corr: np.ndarray
    sigma_px: np.ndarray

    def band(self, zc) -> np.ndarray:
        """Band index of sphere-centre depths ``zc`` (m; the nearest band outside them)."""
        return np.clip(np.searchsorted(self.edges, np.asarray(zc, np.float64), side="right") - 1, 0,
                       self.white.size - 1)


@numba.njit(cache=True, nogil=True, inline="always")
def immerkaer_at(d, y, x, s):
    """|Immerkaer's operator| at one pixel, taps ``s`` px apart (inside the image), rows first in
    float32; NaN where a tap is."""
    t0 = d[y - s, x - s] - np.float32(2.0) * d[y - s, x] + d[y - s, x + s]
    t1 = d[y, x - s] - np.float32(2.0) * d[y, x] + d[y, x + s]
    t2 = d[y + s, x - s] - np.float32(2.0) * d[y + s, x] + d[y + s, x + s]
    return abs(t0 - np.float32(2.0) * t1 + t2)


@numba.njit(cache=True, nogil=True)
def _immerkaer_samples(d, stride, dil):
    """At every ``stride``-th pixel where the first dilation's taps are valid: |Immerkaer's operator|
    at each of ``dil`` (m, len(dil); NaN where that dilation has an invalid tap or one outside the
    image) and the pixel's depth (m,)."""
    H, W = d.shape
    o = dil[0]
    n = len(range(o, H - o, stride)) * len(range(o, W - o, stride))
    out = np.full((n, dil.size), np.nan, np.float32)
    z = np.empty(n, np.float32)
    m = 0
    for y in range(o, H - o, stride):
        for x in range(o, W - o, stride):
            r = immerkaer_at(d, y, x, dil[0])
            if not (r == r):
                continue
            out[m, 0] = r
            for j in range(1, dil.size):
                s = dil[j]
                if y >= s and y < H - s and x >= s and x < W - s:
                    out[m, j] = immerkaer_at(d, y, x, s)
            z[m] = d[y, x]
            m += 1
    return out[:m], z[:m]


def _fit_bands(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(white, corr, sigma) per row of ``v`` (nb, len(DILATIONS)): the operator's variance at each
    dilation. For each trial sigma, the two variances by least squares in relative error
    (non-negative: else the better of either part alone), then the sigma that fits best."""
    a1 = np.broadcast_to((1.0 / v)[:, None, :], (v.shape[0],) + _GAINS.shape)   # model / v - 1: (white, corr)
    a2 = _GAINS[None] / v[:, None, :]
    m11, m12, m22 = (a1 * a1).sum(2), (a1 * a2).sum(2), (a2 * a2).sum(2)
    r1, r2 = a1.sum(2), a2.sum(2)
    det = m11 * m22 - m12 * m12
    with np.errstate(invalid="ignore", divide="ignore"):
        x1 = (m22 * r1 - m12 * r2) / det
        x2 = (m11 * r2 - m12 * r1) / det
    both = (det > 1e-9 * m11 * m22) & (x1 >= 0) & (x2 >= 0)
    c1, c2 = np.maximum(r1 / m11, 0.0), np.maximum(r2 / m22, 0.0)
    e1 = ((a1 * c1[..., None] - 1.0) ** 2).sum(2)
    e2 = ((a2 * c2[..., None] - 1.0) ** 2).sum(2)
    first = e1 <= e2
    x1 = np.where(both, x1, np.where(first, c1, 0.0))
    x2 = np.where(both, x2, np.where(first, 0.0, c2))
    err = ((a1 * x1[..., None] + a2 * x2[..., None] - 1.0) ** 2).sum(2)
    j = np.argmin(err, axis=1)
    rows = np.arange(v.shape[0])
    white, corr = x1[rows, j], x2[rows, j]
    return white, corr, np.where(corr > 0, _SIGMAS[j], 0.0)


@numba.njit(cache=True, nogil=True)
def _band_variances(a, band, nb, min_samples, trim, trim_var):
    """(nb, ndil) noise variance of the operator per band and spacing (NaN with fewer than
    ``min_samples``): the mean square of the smaller ``trim`` of each band's samples ``a`` (m, ndil;
    NaN invalid) over ``36 trim_var``. Where the band has ``min_samples`` samples valid at every
    spacing only those, else each spacing's own valid ones."""
    n, nd = a.shape
    v = np.full((nb, nd), np.nan)
    whole = np.ones(n, np.bool_)               # valid at every spacing
    joint = np.zeros(nb, np.int64)
    for k in range(n):
        for j in range(nd):
            if not (a[k, j] == a[k, j]):
                whole[k] = False
        if whole[k]:
            joint[band[k]] += 1
    start = np.zeros(nb + 1, np.int64)          # each band's samples together, in their order
    for k in range(n):
        start[band[k] + 1] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    order = np.empty(n, np.int64)
    fill = start[:-1].copy()
    for k in range(n):
        order[fill[band[k]]] = k
        fill[band[k]] += 1
    vals = np.empty(n, np.float64)
    for b in range(nb):
        only_whole = joint[b] >= min_samples
        for j in range(nd):
            m = 0
            for k in order[start[b]:start[b + 1]]:
                x = a[k, j]
                if x == x and (whole[k] or not only_whole):
                    vals[m] = x
                    m += 1
            if m < min_samples:
                continue
            c = int(trim * m)
            srt = np.partition(vals[:m], c) if c < m else vals[:m]
            acc = 0.0
            for q in range(c):
                acc += srt[q] * srt[q]
            v[b, j] = acc / max(c, 1) / (36.0 * trim_var)
    return v


def noise_model(depth: np.ndarray, radius_m: float, stride: int = 3, min_samples: int = 50) -> NoiseModel | None:
    """The frame's :class:`NoiseModel`, from |Immerkaer's operator| with taps 1 to 4 px apart at
    every ``stride``-th pixel (where the taps of every spacing are valid; in a band with too few
    such pixels, each spacing where its own are), per band of sphere-centre depth (pixel depth + ``radius_m``). The
    operator is zero on any quadric and its taps span at most 9 px, so a berry's or a leaf's shape
    barely reaches it: it sees the noise, and how its variance changes with the taps' spacing
    shows how the noise is correlated. Each band's trimmed mean square (``_TRIM``) gives the
    operator's variance per spacing, fitted by
    :func:`_fit_bands`. A band with fewer than ``min_samples`` samples of some spacing takes its
    nearest neighbour's variances; None where no band has enough of every spacing."""
    d = np.ascontiguousarray(depth, np.float32)
    if d.ndim != 2 or min(d.shape) <= 2 * max(DILATIONS):
        return None
    a, z = _immerkaer_samples(d, int(stride), np.array(DILATIONS, np.int64))
    if z.size < min_samples:
        return None
    zc = z.astype(np.float64) + radius_m
    nb = max(1, int(np.ceil(np.log(zc.max() / zc.min()) / np.log(BAND_RATIO))))
    edges = zc.min() * BAND_RATIO ** np.arange(nb + 1)
    edges[-1] = max(edges[-1], zc.max()) * (1 + 1e-9)
    band = np.clip(np.searchsorted(edges, zc, side="right") - 1, 0, nb - 1)
    v = _band_variances(a, band, nb, int(min_samples), _TRIM, _TRIM_VAR)
    have = np.flatnonzero(np.all(v > 0, axis=1))
    if have.size == 0:
        return None
    for i in np.flatnonzero(~np.all(v > 0, axis=1)):
        v[i] = v[have[np.argmin(np.abs(have - i))]]
    white, corr, sig = _fit_bands(v)
    return NoiseModel(edges, white, corr, sig)


def sphere_evidence(depth: np.ndarray, us, vs, zc, radius_m: float, focal_px: float, model: NoiseModel,
                    occ_tol: float, behind_tol: float, points_per_radius: float = 6.0) -> np.ndarray:
    """z-score (n,) of the sphere relief ``beta`` of candidates centred at pixels (us, vs) with
    centre depth ``zc`` (m): ``beta`` over its own standard deviation under the noise of the
    candidate's depth band (:func:`noise_model`), computed for its own pixels (an occluder's
    pixels that the fit finds in front of it by more than 3 noise stds are not its own); NaN
    where no fit."""
    us = np.asarray(us, np.float64)
    if us.size == 0 or model is None:
        return np.full(us.size, np.nan)
    zc = np.asarray(zc, np.float64)
    b = model.band(zc)
    fits = _fits(depth, us, np.asarray(vs, np.float64), zc, radius_m, focal_px, occ_tol, behind_tol,
                 points_per_radius, model.sigma_px[b], np.sqrt(model.white[b] + model.corr[b]))
    with np.errstate(invalid="ignore", divide="ignore"):
        return fits[:, 0] / np.sqrt(model.white[b] + model.corr[b] * fits[:, 4])
