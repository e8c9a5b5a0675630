"""Berries as shaded domes in the ToF camera's active-IR image (profiles that record one).

A ToF camera lights the scene from beside its lens, so a diffuse surface returns an
amplitude ``A = albedo * cos(incidence) / range^2``. Multiplied by ``range^2`` the
amplitude is ``albedo * cos(incidence)``, and a sphere seen from a distance much larger
than its radius shows ``cos(incidence) = sqrt(1 - rho^2)`` (``rho``: distance from the
sphere's centre pixel over its radius in pixels): a dome, bright at the centre and dark
at the silhouette, whose radius the depth predicts (``r_px = R f / z``). Each berry is
its own dome even where a nearer berry hides part of it, so the shading shows berries
that the depth alone cannot (at the Azure Kinect's 2 mm noise a half-hidden berry's
visible cap is a curvature signal of SNR 1-2, :mod:`.convexity`).

The detector:

1. ``a = IR * range^2`` on the valid depth pixels;
2. candidates: in bands of the expected radius ``r`` (from each pixel's depth), the
   centre-surround contrast ``(G(CENTRE_SIGMA r) - G(SURROUND_SIGMA r)) / G(SURROUND_SIGMA r)``
   of ``a`` (NaN-aware Gaussian means), local maxima over ``NMS_RADII r`` at least
   ``min_response``. Only where ``r >= min_radius_px``;
3. a masked dome fit per candidate, over centre offsets up to ``search_radii r``: the disk's
   pixels nearer than the candidate's surface by more than ``OCCLUDER_RADII R``, or inside
   the disk of a known berry in front of it, are its occluder (at 2 mm of depth noise two
   touching berries are not told apart by depth, but a berry already found explains its
   pixels), those more than ``BEHIND_RADII R`` farther are background; the rest (its own
   pixels, at least ``MIN_OWN`` of the disk) are fitted by ``k sqrt(1 - rho^2)``. Kept when
   the correlation with the dome is at least ``min_ncc``, the fit's RMS residual is at most
   ``max_residual`` of ``k``, at least ``min_valid`` of the disk has depth (a berry is solid;
   netting and cane edges are not) and at most ``max_behind`` of it is background. Three
   guards for IR that is not a clean Lambert image: the dome's contrast (its std over its own
   pixels) must be at least ``MIN_CONTRAST`` x the frame's IR noise (chance domes among
   thousands of candidates in a noisy image); it must correlate better than the best ridge
   through the same pixels (``MIN_OVER_RIDGE``: a cane or a stem, a cylinder, lit more steeply
   than Lambert); and it must show a berry in at least one way (``SPHERE_*``: a dark silhouette,
   a sphere's depth relief inside it, or a depth step at its edge; a bright blob of a leaf's
   texture has the leaf around it, bright and at its depth). Every test is relative: no
   absolute amplitude, so IR gain and albedo do not matter;
4. the centre: on the ray of the fitted centre pixel, at the median over its own pixels
   of ``z + R sqrt(1 - rho^2)``; a dome within ``merge_radii R`` of a known berry or of a
   stronger dome is that berry;
5. once more for the candidates refused, with the domes found as known berries too (a berry
   half hidden behind two found ones);
6. all of it again for domes of a smaller radius (``radius_ratios``): small berries, and the
   visible crescent of a berry mostly hidden, which a dome of the full radius does not fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from .convexity import IMMERKAER_Q1, worker_pool
from .registration import backproject, project
from .types import CameraModel

CENTRE_SIGMA = 0.15     #: centre Gaussian, fraction of r (at least 0.8 px)
SURROUND_SIGMA = 0.55   #: surround Gaussian, fraction of r
NMS_RADII = 0.3         #: candidates are local maxima over a (2 * NMS_RADII r + 1) square
BAND_RATIO = 2 ** 0.75  #: radius bands: r_l = 3 px * BAND_RATIO^l, each pixel in the band nearest its r
OCCLUDER_RADII = 0.5    #: disk pixels nearer than the candidate's surface by this x R: an occluder
BEHIND_RADII = 1.5      #: ... farther by this x R: background seen past the berry
MIN_OWN = 0.3           #: the dome's own pixels must be at least this fraction of its disk
MIN_CONTRAST = 2.0      #: the fitted dome's standard deviation over its own pixels / the IR noise
MIN_OVER_RIDGE = 0.0    #: the dome's correlation must beat the best ridge's (a cane, a stem) by this
#: a dome must show a berry in at least one way: a dark silhouette (the line a = c + k t fitted to
#: its own pixels has c / (c + k) <= SPHERE_RIM; berries are translucent, so not 0), a sphere's
#: depth relief inside it (>= SPHERE_RELIEF of it, :func:`_sphere_depth`), or a depth step at its
#: edge (>= SPHERE_STEP prior radii, :func:`_ring_step`). A bright blob of a leaf's texture shows
#: none: the leaf is around it, bright and at its depth
SPHERE_RIM, SPHERE_RELIEF, SPHERE_STEP = 0.3, 0.4, 0.6
CLAIM_SHRINK = 0.9      #: a known berry explains the pixels within this x its radius of its centre ...
CLAIM_RADII = 0.5       #: ... for a candidate whose surface is farther than its centre - this x R


@dataclass
class IrDomes:
    """The accepted domes of one frame, in the order found (N of them), and how each was judged.

    ``centres_m`` (N, 3) sphere centres in the depth optical frame; ``uv`` (N, 2) their depth
    pixel; ``radius_m`` (N,) the dome radius it was found at; ``response`` (N,) the
    centre-surround contrast; ``ncc`` (N,) the dome correlation; ``ridge`` (N,) the best
    ridge's; ``snr`` (N,) the dome's contrast over the IR noise; ``rim``, ``relief``, ``step``
    (N,) its evidence of a berry (``SPHERE_*``); ``candidates``: how many were tested.
    """

    centres_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    radius_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    response: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ncc: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ridge: np.ndarray = field(default_factory=lambda: np.zeros(0))
    snr: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rim: np.ndarray = field(default_factory=lambda: np.zeros(0))
    relief: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    candidates: int = 0

    def __len__(self) -> int:
        return int(self.centres_m.shape[0])


def _nan_blur(vw: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of the stacked (value * weight, weight) planes; wide kernels on the image
    halved (2x2 means), then bilinear back up."""
    if sigma < 2.5:
        return cv2.GaussianBlur(vw, (0, 0), sigma)
    H, W = vw.shape[:2]
    h = cv2.resize(vw, ((W + 1) // 2, (H + 1) // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(h, (0, 0), np.sqrt(sigma ** 2 - 0.25) / 2), (W, H),
                      interpolation=cv2.INTER_LINEAR)


@njit(cache=True, nogil=True)
def _prepare(depth, ir, rx, ry, pinhole, fx, fy, cx, cy, radius_m, vw, d, r_px, irv, gain):
    """One pass: vw = (IR * range^2, 1) on valid pixels (0 elsewhere), d = depth (NaN where not
    valid), r_px = expected radius in px of a berry of radius_m (0 where not valid), irv = IR
    (NaN where not valid), gain = vw / IR (range^2: IR's units to vw's; 0 where not valid);
    returns the largest r_px (0: no valid pixel)."""
    H, W = depth.shape
    f = 0.5 * (fx + fy)
    rmax = 0.0
    for y in range(H):
        for x in range(W):
            z = depth[y, x]
            amp = np.float32(ir[y, x])
            if not (z > 0) or not (amp > 0):
                vw[y, x, 0] = 0.0
                vw[y, x, 1] = 0.0
                d[y, x] = np.nan
                r_px[y, x] = 0.0
                irv[y, x] = np.nan
                gain[y, x] = 0.0
                continue
            if pinhole:
                nx, ny = (x - cx) / fx, (y - cy) / fy
            else:
                nx, ny = rx[y, x], ry[y, x]
            vw[y, x, 0] = amp * z * z * (1.0 + nx * nx + ny * ny)
            vw[y, x, 1] = 1.0
            irv[y, x] = amp
            gain[y, x] = vw[y, x, 0] / amp
            d[y, x] = z
            r = radius_m * f / z
            r_px[y, x] = r
            rmax = max(rmax, r)
    return rmax


@njit(cache=True, nogil=True)
def _band_boxes(r_px, lo, hi, min_r, boxes):
    """boxes[l] = bounding box (y0, y1, x0, x1) of the pixels whose radius is in band l and at
    least min_r; returns each band's pixel count."""
    H, W = r_px.shape
    n = np.zeros(lo.size, np.int64)
    for y in range(H):
        for x in range(W):
            r = r_px[y, x]
            if r < min_r:
                continue
            for k in range(lo.size):
                if r > lo[k] and r <= hi[k]:
                    n[k] += 1
                    boxes[k, 0] = min(boxes[k, 0], y)
                    boxes[k, 1] = max(boxes[k, 1], y)
                    boxes[k, 2] = min(boxes[k, 2], x)
                    boxes[k, 3] = max(boxes[k, 3], x)
                    break
    return n


@njit(cache=True, nogil=True)
def _band_response(c, s, r_px, lo, hi, min_r, y0, x0, resp, half, nms):
    """resp = (centre - surround) / surround where r_px is in (lo, hi] and >= min_r."""
    for y in range(c.shape[0]):
        for x in range(c.shape[1]):
            r = r_px[y0 + y, x0 + x]
            if r > lo and r <= hi and r >= min_r:
                cm = c[y, x, 0] / max(c[y, x, 1], 1e-4)
                sm = s[y, x, 0] / max(s[y, x, 1], 1e-4)
                resp[y0 + y, x0 + x] = (cm - sm) / max(sm, 1e-12)
                half[y0 + y, x0 + x] = nms


@njit(cache=True, nogil=True)
def _maxima(resp, half, min_response):
    """Pixels whose response is at least min_response and the largest in their (2 half + 1) square."""
    H, W = resp.shape
    xs, ys = [], []
    for y in range(H):
        for x in range(W):
            v = resp[y, x]
            if not v >= min_response:
                continue
            h = half[y, x]
            best = True
            for yy in range(max(y - h, 0), min(y + h + 1, H)):
                for xx in range(max(x - h, 0), min(x + h + 1, W)):
                    if resp[yy, xx] > v:
                        best = False
                        break
                if not best:
                    break
            if best:
                xs.append(x)
                ys.append(y)
    return np.array(xs, dtype=np.int64), np.array(ys, dtype=np.int64)


def _bands(min_radius_px: float, max_radius_px: float) -> np.ndarray:
    """The radius bands (lo, hi] that reach min_radius_px .. max_radius_px, and their centres."""
    hb = np.sqrt(BAND_RATIO)
    rl = 3.0 * BAND_RATIO ** np.arange(16)
    keep = (rl * hb >= min_radius_px) & (rl / hb <= max_radius_px)
    return np.c_[rl / hb, rl * hb, rl][keep]


def _blurs(vw: np.ndarray, rl: float, box) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(y0, x0, centre, surround) blurs of ``vw`` at radius rl over ``box`` (y0, y1, x0, x1) and
    the blurs' reach around it."""
    H, W = vw.shape[:2]
    m = int(np.ceil(3 * SURROUND_SIGMA * rl))
    y0, y1, x0, x1 = max(box[0] - m, 0), min(box[1] + m + 1, H), max(box[2] - m, 0), min(box[3] + m + 1, W)
    crop = np.ascontiguousarray(vw[y0:y1, x0:x1])
    return y0, x0, _nan_blur(crop, max(0.8, CENTRE_SIGMA * rl)), _nan_blur(crop, SURROUND_SIGMA * rl)


def dome_candidates(vw: np.ndarray, r_px: np.ndarray, bands: np.ndarray, boxes: np.ndarray, counts: np.ndarray,
                    min_response: float, min_radius_px: float, blurred: dict | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre-surround maxima of ``vw[..., 0]`` (weights ``vw[..., 1]``) at the radius band of each
    pixel -> (x, y, response). ``blurred``: radius -> :func:`_blurs` already made (covering the
    band's box), else they are made here, over the band's bounding box only."""
    H, W = r_px.shape
    resp = np.full((H, W), -1.0, np.float32)
    half = np.zeros((H, W), np.int32)
    for (lo, hi, rl), box, n in zip(bands, boxes, counts):
        if n < 10:
            continue
        y0, x0, c, s = (blurred or {}).get(float(rl)) or _blurs(vw, rl, box)
        _band_response(c, s, r_px, lo, hi, min_radius_px, y0, x0, resp, half, int(round(NMS_RADII * rl)))
    xs, ys = _maxima(resp, half, np.float32(min_response))
    return xs, ys, resp[ys, xs]


@njit(cache=True, nogil=True)
def _claim(claim, us, vs, zs, rs, shrink):
    """Each known berry claims the pixels of its disk (shrunk by CLAIM_SHRINK) at its centre depth."""
    H, W = claim.shape
    for i in range(us.size):
        u, v, z, r = us[i], vs[i], zs[i], rs[i] * shrink
        if not (r > 0) or not (z > 0):
            continue
        for yy in range(max(int(np.floor(v - r)), 0), min(int(np.ceil(v + r)) + 1, H)):
            for xx in range(max(int(np.floor(u - r)), 0), min(int(np.ceil(u + r)) + 1, W)):
                if (xx - u) ** 2 + (yy - v) ** 2 <= r * r and z < claim[yy, xx]:
                    claim[yy, xx] = z


@njit(cache=True, nogil=True)
def _corr(n, sa, st, saa, stt, sat):
    """Correlation of a with a template t from their sums over n pixels (-2: undefined)."""
    va = saa - sa * sa / n
    vt = stt - st * st / n
    if n < 2 or va <= 0 or vt <= 0:
        return -2.0
    return (sat - sa * st / n) / np.sqrt(va * vt)


@njit(cache=True, nogil=True)
def _dome_at(a, d, claim, uc, vc, r, z, R, occ_tol, behind, min_own, claim_tol, res):
    """The dome of radius r px centred on pixel (uc, vc) against the candidate's surface depth z:
    res[:5] = ncc (-2: too few own pixels), residual / peak, valid fraction, behind fraction, the
    fitted dome's standard deviation over the own pixels (its contrast, in units of a)."""
    H, W = a.shape
    rw = int(np.ceil(r))
    n_disk = 0
    n_valid = 0
    n_far = 0
    n = 0
    sa = 0.0
    st = 0.0
    saa = 0.0
    stt = 0.0
    sat = 0.0
    for yy in range(vc - rw, vc + rw + 1):
        for xx in range(uc - rw, uc + rw + 1):
            rho2 = ((xx - uc) ** 2 + (yy - vc) ** 2) / (r * r)
            if rho2 > 1.0:
                continue
            n_disk += 1
            if yy < 0 or yy >= H or xx < 0 or xx >= W:
                continue
            dz = d[yy, xx]
            av = a[yy, xx]
            if not (dz == dz) or av <= 0:
                continue
            n_valid += 1
            if dz < z - occ_tol * R or claim[yy, xx] < z + claim_tol * R:
                continue
            if dz > z + behind * R:
                n_far += 1
                continue
            t = np.sqrt(1.0 - rho2)
            n += 1
            sa += av
            st += t
            saa += av * av
            stt += t * t
            sat += av * t
    res[0] = -2.0
    if n < 6 or n < min_own * n_disk:
        return
    res[0] = _corr(n, sa, st, saa, stt, sat)
    if res[0] <= -2.0:
        return
    k = sat / stt
    vt = stt - st * st / n
    res[1] = np.sqrt(max(saa - 2 * k * sat + k * k * stt, 0.0) / n) / max(k, 1e-12)
    res[2] = n_valid / n_disk
    res[3] = n_far / n_disk
    res[4] = k * np.sqrt(vt / n)
    # the line a = c + k1 t: a dome lit from the camera is dark at its silhouette (c ~ 0); a bright
    # blob on a leaf sits on the leaf's own brightness (c ~ the leaf)
    k1 = (sat - sa * st / n) / vt
    c = (sa - k1 * st) / n
    res[5] = c / (c + k1) if c + k1 > 0 else 1.0


@njit(cache=True, nogil=True)
def _ridge_ncc(a, d, claim, uc, vc, r, z, R, occ_tol, behind, claim_tol):
    """The best correlation, over 8 orientations, of the own pixels of the dome at (uc, vc) with a
    ridge through it, sqrt(1 - (distance from the ridge's axis / r)^2): what a cane or a stem,
    a cylinder lit from the camera, shows."""
    H, W = a.shape
    rw = int(np.ceil(r))
    best = -2.0
    for o in range(8):
        th = np.pi * o / 8.0
        cx, cy = np.cos(th), np.sin(th)
        n = 0
        sa = 0.0
        st = 0.0
        saa = 0.0
        stt = 0.0
        sat = 0.0
        for yy in range(max(vc - rw, 0), min(vc + rw + 1, H)):
            for xx in range(max(uc - rw, 0), min(uc + rw + 1, W)):
                dx, dy = xx - uc, yy - vc
                if dx * dx + dy * dy > r * r:
                    continue
                dz = d[yy, xx]
                av = a[yy, xx]
                if not (dz == dz) or av <= 0:
                    continue
                if dz < z - occ_tol * R or claim[yy, xx] < z + claim_tol * R or dz > z + behind * R:
                    continue
                p = (dx * cy - dy * cx) / r
                t = np.sqrt(max(1.0 - p * p, 0.0))
                n += 1
                sa += av
                st += t
                saa += av * av
                stt += t * t
                sat += av * t
        if n >= 6:
            best = max(best, _corr(n, sa, st, saa, stt, sat))
    return best


@njit(cache=True, nogil=True)
def _sphere_depth(a, d, claim, uc, vc, r, z, R, occ_tol, behind, claim_tol):
    """How much of a sphere's depth relief the own pixels of the dome at (uc, vc) show: the
    coefficient of h = R (1 - sqrt(1 - rho^2)) in the least-squares fit depth ~ c + p x + q y + beta h
    (1 on a sphere of radius R, 0 on any plane, a leaf whatever its texture); NaN: too few pixels."""
    H, W = a.shape
    rw = int(np.ceil(r))
    M = np.zeros((4, 4))
    b = np.zeros(4)
    v = np.zeros(4)
    n = 0
    for yy in range(max(vc - rw, 0), min(vc + rw + 1, H)):
        for xx in range(max(uc - rw, 0), min(uc + rw + 1, W)):
            dx, dy = (xx - uc) / r, (yy - vc) / r
            rho2 = dx * dx + dy * dy
            if rho2 > 1.0:
                continue
            dz = d[yy, xx]
            if not (dz == dz) or a[yy, xx] <= 0:
                continue
            if dz < z - occ_tol * R or claim[yy, xx] < z + claim_tol * R or dz > z + behind * R:
                continue
            v[0] = 1.0
            v[1] = dx
            v[2] = dy
            v[3] = R * (1.0 - np.sqrt(1.0 - rho2))
            for i in range(4):
                b[i] += v[i] * dz
                for j in range(4):
                    M[i, j] += v[i] * v[j]
            n += 1
    if n < 8:
        return np.nan
    for i in range(4):
        M[i, i] += 1e-12
    return np.linalg.solve(M, b)[3]


@njit(cache=True, nogil=True)
def _ring_step(d, uc, vc, r, zc, R):
    """The depth just outside the dome's disk (1 < rho <= 1.3), over the prior radius, from its
    apex zc - R: the median over the ring's valid pixels not in front of the apex. A berry's
    silhouette is a step of about R (to its neighbours' rims, or to what lies behind it); a bright
    blob on a leaf has the leaf around it, at its own depth (about 0). NaN: no such pixel."""
    H, W = d.shape
    rw = int(np.ceil(1.3 * r))
    buf = np.empty((2 * rw + 1) ** 2)
    apex = zc - R
    m = 0
    for yy in range(max(vc - rw, 0), min(vc + rw + 1, H)):
        for xx in range(max(uc - rw, 0), min(uc + rw + 1, W)):
            rho2 = ((xx - uc) ** 2 + (yy - vc) ** 2) / (r * r)
            if rho2 <= 1.0 or rho2 > 1.69:
                continue
            dz = d[yy, xx]
            if not (dz == dz) or dz < apex - 0.5 * R:
                continue
            buf[m] = (dz - apex) / R
            m += 1
    if m < 4:
        return np.nan
    return np.median(buf[:m])


@njit(cache=True, nogil=True)
def _fit_domes(a, d, claim, xs, ys, rs, R, search, occ_tol, behind, min_own, min_valid, claim_tol, out):
    """Per candidate, the best dome over centre offsets up to search * r (a 2 px grid, then the
    8 neighbours of its best): out[i] = ncc, residual, valid, behind, uc, vc, zc, contrast
    (ncc = -2: no fit)."""
    H, W = a.shape
    cur = np.empty(6)
    zb = np.empty(9)
    for i in range(xs.size):
        out[i, 0] = -2.0
        x, y, r = xs[i], ys[i], rs[i]
        # the candidate's surface depth: the median of its valid 3x3 (one pixel's noise is 2 mm)
        nz = 0
        for yy in range(max(y - 1, 0), min(y + 2, H)):
            for xx in range(max(x - 1, 0), min(x + 2, W)):
                if d[yy, xx] == d[yy, xx]:
                    zb[nz] = d[yy, xx]
                    nz += 1
        z = np.median(zb[:nz])
        s = int(np.ceil(search * r))
        rw = int(np.ceil(r))
        # every disk searched lies inside the disk of radius r + s: too few valid pixels there, no fit
        big = r + s
        n_big = 0
        for yy in range(max(y - rw - s, 0), min(y + rw + s + 1, H)):
            for xx in range(max(x - rw - s, 0), min(x + rw + s + 1, W)):
                if (xx - x) ** 2 + (yy - y) ** 2 <= big * big and d[yy, xx] == d[yy, xx] and a[yy, xx] > 0:
                    n_big += 1
        if n_big < min_valid * np.pi * (r - 1.0) ** 2:
            continue
        bu, bv = x, y
        for step in (2, 1):
            cu, cv = bu, bv
            lim = s if step == 2 else 1
            for dv in range(-lim, lim + 1, step):
                for du in range(-lim, lim + 1, step):
                    uc, vc = cu + du, cv + dv
                    if (uc - x) ** 2 + (vc - y) ** 2 > s * s:
                        continue
                    _dome_at(a, d, claim, uc, vc, r, z, R, occ_tol, behind, min_own, claim_tol, cur)
                    if cur[0] > out[i, 0]:
                        out[i, :4] = cur[:4]
                        out[i, 7] = cur[4]
                        out[i, 10] = cur[5]
                        out[i, 4] = uc
                        out[i, 5] = vc
                        bu, bv = uc, vc
        if out[i, 0] <= -2.0:
            continue
        uc, vc = int(out[i, 4]), int(out[i, 5])
        out[i, 8] = _ridge_ncc(a, d, claim, uc, vc, r, z, R, occ_tol, behind, claim_tol)
        out[i, 9] = _sphere_depth(a, d, claim, uc, vc, r, z, R, occ_tol, behind, claim_tol)
        buf = np.empty((2 * rw + 1) ** 2)
        m = 0
        for yy in range(max(vc - rw, 0), min(vc + rw + 1, H)):
            for xx in range(max(uc - rw, 0), min(uc + rw + 1, W)):
                rho2 = ((xx - uc) ** 2 + (yy - vc) ** 2) / (r * r)
                dz = d[yy, xx]
                if rho2 > 1.0 or not (dz == dz) or a[yy, xx] <= 0:
                    continue
                if dz < z - occ_tol * R or dz > z + behind * R or claim[yy, xx] < z + claim_tol * R:
                    continue
                buf[m] = dz + R * np.sqrt(1.0 - rho2)
                m += 1
        out[i, 6] = np.median(buf[:m])
        out[i, 11] = _ring_step(d, uc, vc, r, out[i, 6], R)


@dataclass
class DomeCandidates:
    """The candidates of one frame, before any fit (:func:`find_candidates`): the prepared maps
    (``a`` = IR * range^2 and ``d`` the depth, NaN where not valid; ``noise`` the IR noise in
    a's units per pixel) and ``scales``: per dome radius, (``R_s`` m, the candidates' pixels
    ``xs, ys``, their contrast ``resp``, strongest first, their radius in px ``rs``)."""

    a: np.ndarray
    d: np.ndarray
    noise: np.ndarray
    scales: list
    radius_m: float

    @property
    def count(self) -> int:
        return int(sum(len(xs) for _, xs, _, _, _ in self.scales))


@njit(cache=True, nogil=True)
def _immerkaer_full(d):
    """The values of :func:`.convexity.immerkaer` (taps 1 px apart) where all nine taps are valid,
    in row-major order, as ``r[full]`` of its map and mask, without the map."""
    H, W = d.shape
    t = np.full((H, W), np.nan, np.float32)
    for y in range(H):
        for x in range(1, W - 1):
            t[y, x] = d[y, x - 1] - np.float32(2.0) * d[y, x] + d[y, x + 1]
    out = np.empty(max(H - 2, 0) * max(W - 2, 0), np.float32)
    n = 0
    for y in range(1, H - 1):
        for x in range(1, W - 1):
            r = abs(t[y - 1, x] - np.float32(2.0) * t[y, x] + t[y + 1, x])
            if r == r:
                out[n] = r
                n += 1
    return out[:n]


def _frame_noise(img: np.ndarray) -> float:
    """Robust white-noise std of an image (NaN = invalid): the lower quartile of |Immerkaer's
    operator| over the pixels whose 3x3 is all valid, as :func:`.convexity.block_noise` takes it
    per block. 0 where fewer than 9 such pixels."""
    v = _immerkaer_full(np.ascontiguousarray(img, np.float32))
    if v.size < 9:
        return 0.0
    # np.percentile(v, 25) (linear interpolation) from one partition instead of its two
    pos = 0.25 * (v.size - 1)
    lo = int(pos)
    part = np.partition(v, lo)
    a = float(part[lo])
    q = a + (float(part[lo + 1:].min()) - a) * (pos - lo) if pos > lo else a
    return q / IMMERKAER_Q1


def _some_sphere_evidence(fit: np.ndarray) -> np.ndarray:
    """Rows of :func:`_fit_domes`' output that show a berry in at least one way (``SPHERE_*``)."""
    with np.errstate(invalid="ignore"):
        return (fit[:, 10] <= SPHERE_RIM) | (fit[:, 9] >= SPHERE_RELIEF) | (fit[:, 11] >= SPHERE_STEP)


def find_candidates(depth_m: np.ndarray, ir: np.ndarray, cam: CameraModel, radius_m: float, *,
                    radius_ratios: tuple = (1.0, 0.7), min_response: float = 0.18, min_radius_px: float = 4.0,
                    rays: np.ndarray | None = None) -> DomeCandidates:
    """Steps 1-2 of the module docstring (they need no other berry: callers may run them beside
    the depth detector). Arguments as for :func:`ir_domes`."""
    depth_m = np.asarray(depth_m, dtype=np.float32)
    ir = np.asarray(ir)
    if ir.shape != depth_m.shape:
        raise ValueError(f"IR image {ir.shape} and depth map {depth_m.shape} must have the same size")
    H, W = depth_m.shape
    vw = np.empty((H, W, 2), np.float32)
    d = np.empty((H, W), np.float32)
    r_px = np.empty((H, W), np.float32)
    irv = np.empty((H, W), np.float32)
    gain = np.empty((H, W), np.float32)
    pinhole = rays is None
    rx = np.zeros((1, 1), np.float32) if pinhole else np.ascontiguousarray(rays[0], dtype=np.float32)
    ry = np.zeros((1, 1), np.float32) if pinhole else np.ascontiguousarray(rays[1], dtype=np.float32)
    rmax = _prepare(depth_m, np.ascontiguousarray(ir), rx, ry, pinhole, float(cam.fx), float(cam.fy),
                    float(cam.cx), float(cam.cy), float(radius_m), vw, d, r_px, irv, gain) if H * W else 0.0
    out = DomeCandidates(vw[..., 0], d, np.zeros((H, W), np.float32), [], float(radius_m))
    if not rmax > 0:
        return out
    # the IR noise, for the domes' contrast test: one figure for the frame (a bunch's shading, which
    # the local estimates take for noise, covers little of it), turned into a's units per pixel
    gain *= np.float32(_frame_noise(irv))
    out.noise = gain
    # the radius bands of each dome radius, and each band's blurs once over all the radii that use it
    per_ratio = []
    union: dict = {}
    for ratio in radius_ratios:
        r_s = r_px * np.float32(ratio)
        bands = _bands(min_radius_px, rmax * ratio)
        boxes = np.tile(np.array([[H, -1, W, -1]], np.int64), (len(bands), 1))
        counts = _band_boxes(r_s, np.ascontiguousarray(bands[:, 0]), np.ascontiguousarray(bands[:, 1]),
                             float(min_radius_px), boxes)
        per_ratio.append((float(radius_m * ratio), r_s, bands, boxes, counts))
        for (_, _, rl), b, n in zip(bands, boxes, counts):
            if n >= 10:
                u = union.setdefault(float(rl), [H, -1, W, -1])
                u[:] = [min(u[0], b[0]), max(u[1], b[1]), min(u[2], b[2]), max(u[3], b[3])]
    blurred = {rl: _blurs(vw, rl, box) for rl, box in union.items()}
    for R_s, r_s, bands, boxes, counts in per_ratio:
        xs, ys, resp = dome_candidates(vw, r_s, bands, boxes, counts, min_response, min_radius_px, blurred)
        order = np.argsort(-resp, kind="stable")
        xs, ys, resp = xs[order].astype(np.int64), ys[order].astype(np.int64), resp[order]
        out.scales.append((R_s, xs, ys, resp, r_s[ys, xs].astype(np.float64)))
    return out


def _fit_domes_split(a, d, claim, xs, ys, rs, R, search, min_valid) -> np.ndarray:
    """:func:`_fit_domes` of the candidates ``xs, ys, rs`` -> (n, 12): the candidates are
    independent (``claim`` is only read), so the worker thread fits a first run of them meanwhile,
    split where the two halves' costs (~ r^4: the disk's pixels times the search grid's) are equal."""
    fit = np.zeros((xs.size, 12))
    args = (R, search, OCCLUDER_RADII, BEHIND_RADII, MIN_OWN, min_valid, CLAIM_RADII)
    cost = np.cumsum(np.asarray(rs, np.float64) ** 4)
    k = int(np.searchsorted(cost, 0.5 * cost[-1])) if xs.size > 1 else 0
    job = worker_pool().submit(_fit_domes, a, d, claim, xs[:k], ys[:k], rs[:k], *args, fit[:k]) if k else None
    _fit_domes(a, d, claim, xs[k:], ys[k:], rs[k:], *args, fit[k:])
    if job is not None:
        job.result()
    return fit


def fit_candidates(cand: DomeCandidates, cam: CameraModel, *, min_ncc: float = 0.6, max_residual: float = 0.22,
                   min_valid: float = 0.85, max_behind: float = 0.3, search_radii: float = 0.6,
                   apply_distortion: bool = True, known_m: np.ndarray | None = None,
                   merge_radii: float = 1.0) -> IrDomes:
    """Steps 3-6 of the module docstring on :func:`find_candidates`' output. Arguments as for
    :func:`ir_domes`."""
    radius_m = cand.radius_m
    a, d = cand.a, cand.d
    H, W = d.shape
    focal = 0.5 * (cam.fx + cam.fy)
    known = np.asarray(known_m if known_m is not None else np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    known = known[np.all(np.isfinite(known), axis=1) & (known[:, 2] > 0)]
    claim = np.full((H, W), np.inf, np.float32)

    def explain(c: np.ndarray, r_m: float) -> None:
        if len(c):
            uv, _ = project(c, cam, apply_distortion)
            _claim(claim, uv[:, 0], uv[:, 1], c[:, 2], r_m * focal / c[:, 2], CLAIM_SHRINK)

    explain(known, radius_m)
    have = [known]
    cols = ("centres_m", "uv", "radius_m", "response", "ncc", "ridge", "snr", "rim", "relief", "step")
    got: dict = {k: [] for k in cols}
    for R_s, xs, ys, resp, rs in cand.scales:
        todo = np.arange(xs.size)
        for _ in range(2):
            # the berries known so far explain their pixels; a second pass refits the candidates the
            # first refused, with the domes it found explaining theirs too (a berry half hidden behind
            # two found ones)
            if not todo.size:
                break
            fit = _fit_domes_split(a, d, claim, xs[todo], ys[todo], rs[todo], R_s, float(search_radii),
                                   float(min_valid))
            with np.errstate(invalid="ignore", divide="ignore"):
                snr = fit[:, 7] / cand.noise[np.clip(fit[:, 5], 0, H - 1).astype(np.int64),
                                             np.clip(fit[:, 4], 0, W - 1).astype(np.int64)]
            ok = ((fit[:, 0] >= min_ncc) & (fit[:, 1] <= max_residual) & (fit[:, 2] >= min_valid)
                  & (fit[:, 3] <= max_behind) & ~(snr < MIN_CONTRAST)
                  & (fit[:, 0] - fit[:, 8] >= MIN_OVER_RIDGE) & _some_sphere_evidence(fit))
            if not ok.any():
                break
            c = backproject(fit[ok, 4], fit[ok, 5], fit[ok, 6], cam, apply_distortion)
            take = new_berries(c, np.vstack(have), merge_radii * radius_m)
            c = c[take]
            have.append(c)
            explain(c, R_s)
            sel = np.flatnonzero(ok)[take]
            for k, v in (("centres_m", c), ("uv", fit[sel, 4:6]), ("radius_m", np.full(len(c), R_s)),
                         ("response", resp[todo[sel]].astype(np.float64)), ("ncc", fit[sel, 0]),
                         ("ridge", fit[sel, 8]), ("snr", snr[sel]), ("rim", fit[sel, 10]), ("relief", fit[sel, 9]),
                         ("step", fit[sel, 11])):
                got[k].append(v)
            todo = todo[~ok]
    if not got["centres_m"]:
        return IrDomes(candidates=cand.count)
    return IrDomes(**{k: (np.vstack if k in ("centres_m", "uv") else np.concatenate)(v) for k, v in got.items()},
                   candidates=cand.count)


def ir_domes(depth_m: np.ndarray, ir: np.ndarray, cam: CameraModel, radius_m: float, *,
             radius_ratios: tuple = (1.0, 0.7), min_response: float = 0.18, min_ncc: float = 0.6,
             max_residual: float = 0.22, min_valid: float = 0.85, max_behind: float = 0.3,
             search_radii: float = 0.6, min_radius_px: float = 4.0, rays: np.ndarray | None = None,
             apply_distortion: bool = True, known_m: np.ndarray | None = None,
             merge_radii: float = 1.0) -> IrDomes:
    """The berry domes of one frame that no known berry explains: ``depth_m`` (H, W) float32
    metres, NaN = invalid (already filtered); ``ir`` (H, W) the active-IR image of the same
    pixels (any scale); ``radius_m``: the prior berry radius; domes of ``radius_ratios`` x that
    are looked for, in that order; ``rays``: (2, H, W) undistorted normalised rays, or None
    (pinhole); ``known_m`` (K, 3): centres of the berries found otherwise (depth optical frame,
    of the prior radius): a dome within ``merge_radii`` prior radii of one (or of a dome found
    before it) is the same berry, and their disks' pixels are occluders to the domes behind
    them. See the module docstring. :func:`find_candidates` then :func:`fit_candidates`."""
    cand = find_candidates(depth_m, ir, cam, radius_m, radius_ratios=radius_ratios, min_response=min_response,
                           min_radius_px=min_radius_px, rays=rays)
    return fit_candidates(cand, cam, min_ncc=min_ncc, max_residual=max_residual, min_valid=min_valid,
                          max_behind=max_behind, search_radii=search_radii, apply_distortion=apply_distortion,
                          known_m=known_m, merge_radii=merge_radii)


def new_berries(centres_m: np.ndarray, have_m: np.ndarray, min_distance_m: float) -> np.ndarray:
    """Indices of the finite ``centres_m`` (in order) farther than ``min_distance_m`` from every
    finite centre in ``have_m`` and from every earlier one taken."""
    c = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    have = np.asarray(have_m, dtype=np.float64).reshape(-1, 3)
    have = have[np.all(np.isfinite(have), axis=1)]
    ok = np.all(np.isfinite(c), axis=1)
    if len(have) and ok.any():
        ok[ok] = np.linalg.norm(c[ok][:, None, :] - have[None], axis=2).min(axis=1) >= min_distance_m
    idx = np.flatnonzero(ok)
    near = np.linalg.norm(c[idx][:, None, :] - c[idx][None], axis=2) < min_distance_m
    taken: list[int] = []
    blocked = np.zeros(idx.size, bool)      # near an earlier one taken
    for k in range(idx.size):
        if not blocked[k]:
            taken.append(int(idx[k]))
            blocked |= near[k]
    return np.asarray(taken, dtype=np.int64)
