"""Berry sizes (paper s.5): each berry's radius, and its sphere moved to fit it (eq. 9-10, 13).

Every berry arrives with the prior radius, its centre one prior radius behind its surface
point ``X`` along the viewing ray ``d``. A size ``r`` puts the centre at ``X + r d``.

Methods (``sizing.method``):

* ``colour`` (default): the berry's silhouette in the colour image. Rays are cast from the
  berry's centre (one ``cv2.remap`` for all berries of the frame); on each ray the edge is
  where the intensity falls fastest (the limb of a lit, convex berry against the shadow
  between berries), refined to a fraction of a pixel. A circle, centre free, is fitted to the
  strongest ``keep_rays`` edges with outliers dropped; its spread gives the measurement's
  own standard error. On a berry only a few pixels wide (``fit_centre_min_px``) the centre is
  the detection's and the radius the median of the strongest edges. A second pass repeats it
  with the search range at the frame's own berry size. For the less certain half of the
  berries, the paper's Hough circle (below, on a small crop) is a second reading: where the two
  agree (``hough_agree``) their mean is taken. The pixel radius turns into millimetres through
  the surface point's depth in the colour camera (a sphere of radius r whose centre lies at
  depth z looks r f / z pixels wide). Each measured size is then weighed against the frame's
  own berry size (the median of its measured sizes, spread = their MAD less the measurement
  noise: an empirical Bayes estimate, so the noise and the bunch's size both come from the
  frame itself): a precise measurement keeps its value, a poor one (a half-hidden berry, a blurred image)
  moves towards the bunch's size. Size source ``colour``; a berry with no usable edge takes
  the frame's size (``bunch``), or the prior where the frame has too few (``prior``).
* ``hough``: the paper's s.5.1, for comparison: a crop around each berry (the paper's
  480x480 at 4032x3024, scaled with distance), grey, Sobel magnitude, ``cv2.HoughCircles``,
  the circle nearest the berry's centre. Source ``hough``; none found: ``prior``.
* ``depth``: the berry's own depth pixels (:func:`depth_sphere_radii`): its cap near the apex
  fitted with the scattering bias in the model, weighed against the frame like ``colour``.
  Source ``depth``.
* ``grown``: the paper's s.5.2 sphere growing (eq. 11-13), vectorised over a neighbour list:
  every sphere grows by ``grow_step_mm`` while its largest overlap with a neighbour is at
  most ``grow_overlap`` of its radius and it is below ``r_max_mm``, and otherwise shrinks by
  ``grow_shrink`` of that overlap; its centre moves along its ray as it does (eq. 13).
  Source ``grown``; a sphere that ends at ``r_max`` (a floating berry: nothing stopped it)
  takes the prior (``prior``).
* ``prior``: every berry keeps ``berry.prior_radius_mm``.

``radius_rgb_m`` carries the raw colour measurement (``colour``, ``hough``) before weighing.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from .berries import Berries
from .image import largest_reduction
from .params import SizingParams
from .types import Calibration

#: where a berry's size came from (``Berries.size_source``)
SIZE_SOURCES = ("colour", "hough", "depth", "grown", "bunch", "prior")


@dataclass
class SizingInfo:
    """What sizing did on one frame: method, decode reduction, the frame's own berry size (mm, NaN
    where it fell back on the prior) and its spread, and the count per size source."""

    method: str
    reduction: int
    frame_radius_mm: float
    frame_spread_mm: float
    sources: dict

    def to_dict(self) -> dict:
        r = lambda x: None if not np.isfinite(x) else round(float(x), 3)  # noqa: E731
        return {"method": self.method, "reduction": self.reduction, "frame_radius_mm": r(self.frame_radius_mm),
                "frame_spread_mm": r(self.frame_spread_mm), "sources": self.sources}


def surface_and_rays(centres: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each berry's surface point X and unit viewing ray d, from ``centres = X + radius d``."""
    n = np.linalg.norm(centres, axis=1, keepdims=True)
    d = centres / np.maximum(n, 1e-12)
    return centres - d * radius[:, None], d


def resized(berries: Berries, radius_m: np.ndarray, size_source, radius_rgb_m=None) -> Berries:
    """The berries with new radii, each centre moved along its ray to stay behind its surface point."""
    X, d = surface_and_rays(berries.centres_m, berries.radius_m)
    r = np.asarray(radius_m, dtype=np.float64)
    rgb = berries.radius_rgb_m if radius_rgb_m is None else radius_rgb_m
    return Berries(X + d * r[:, None], r, berries.uv_color, berries.score, berries.source, rgb, size_source)


def colour_depth(X: np.ndarray, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """The surface points' depth in the colour camera, and the z share of their rays there."""
    Xc = X @ calib.R.T + calib.T
    return Xc[:, 2], Xc[:, 2] / np.maximum(np.linalg.norm(Xc, axis=1), 1e-12)


def radius_from_pixels(r_px: np.ndarray, X: np.ndarray, calib: Calibration) -> np.ndarray:
    """Berry radius (m) whose silhouette is ``r_px`` full-resolution colour pixels, from its surface
    point X (depth frame): the centre lies at colour depth z_X + r dz, and r = r_px (z_X + r dz) / f."""
    z, dz = colour_depth(X, calib)
    k = np.asarray(r_px, dtype=np.float64) / (0.5 * (calib.color.fx + calib.color.fy))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(k * dz < 1.0, z * k / (1.0 - k * dz), np.nan)


def projected_radius_px(radius_m: np.ndarray, X: np.ndarray, calib: Calibration) -> np.ndarray:
    """A berry of radius ``radius_m`` behind surface point X, in full-resolution colour pixels."""
    z, dz = colour_depth(X, calib)
    return 0.5 * (calib.color.fx + calib.color.fy) * radius_m / np.maximum(z + radius_m * dz, 1e-6)


def sizing_reduction(expected_px: np.ndarray, min_radius_px: float) -> int:
    """The largest JPEG decode reduction (1, 2, 4, 8) at which the median berry stays ``min_radius_px``."""
    if len(expected_px) == 0:
        return 1
    med = float(np.median(expected_px))
    return largest_reduction(med, min_radius_px)


def _rays(grey: np.ndarray, uv: np.ndarray, r_px: np.ndarray, lo: float, hi: float, n_ang: int, n_rad: int):
    """Intensity along rays: (N, n_ang, n_rad) samples, the radial positions (N, n_rad) px, angles."""
    ang = np.linspace(0.0, 2.0 * np.pi, n_ang, endpoint=False)
    rad = r_px[:, None] * np.linspace(lo, hi, n_rad)[None, :]
    x = uv[:, 0, None, None] + np.cos(ang)[None, :, None] * rad[:, None, :]
    y = uv[:, 1, None, None] + np.sin(ang)[None, :, None] * rad[:, None, :]
    n = len(uv)
    samples = cv2.remap(grey, x.reshape(n, -1).astype(np.float32), y.reshape(n, -1).astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return samples.reshape(n, n_ang, n_rad), rad, ang


def edge_radii(grey: np.ndarray, uv: np.ndarray, r_px: np.ndarray, p: SizingParams
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Silhouette radius of each berry in ``grey`` (float32, blurred) pixels: ``(radius, standard
    error, rays used)``; NaN radius where fewer than ``min_rays`` rays agree on a circle.

    ``uv`` the berries' centres and ``r_px`` their prior projected radii, in ``grey``'s pixels."""
    n = len(uv)
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    # radial sampling at about half a pixel, at least 16 steps over the search range
    n_rad = int(np.clip(np.ceil(2.0 * (p.search_hi - p.search_lo) * np.median(r_px)), 16, 96))
    I, rad, ang = _rays(grey, uv, r_px, p.search_lo, p.search_hi, p.rays, n_rad)
    dI = np.gradient(I, axis=2)
    # the silhouette: the outermost fall along the ray (not at its ends) at least edge_outer_fraction as
    # steep as its steepest; a highlight's fall and the limb's shading, steep near the rim, lie inside it
    inner = dI[..., 1:-1]
    steepest = inner.min(axis=2, keepdims=True)
    falls = (inner <= dI[..., :-2]) & (inner <= dI[..., 2:]) & (inner <= p.edge_outer_fraction * steepest) \
        & (steepest < 0)
    outer = falls.shape[2] - 1 - np.argmax(falls[..., ::-1], axis=2)
    k = np.where(falls.any(axis=2), outer, np.argmin(inner, axis=2)) + 1
    take = lambda a, j: np.take_along_axis(a, j[..., None], 2)[..., 0]  # noqa: E731
    a, b, c = take(dI, k - 1), take(dI, k), take(dI, k + 1)
    den = a - 2.0 * b + c
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.clip(np.where(np.abs(den) > 1e-9, 0.5 * (a - c) / den, 0.0), -0.5, 0.5)
    step = rad[:, 1] - rad[:, 0]
    r = take(np.broadcast_to(rad[:, None, :], I.shape), k) + off * step[:, None]
    strength = -b
    strong = (strength >= np.quantile(strength, 1.0 - p.keep_rays, axis=1, keepdims=True)) & (strength > 0)
    x, y = np.cos(ang)[None] * r, np.sin(ang)[None] * r
    # the centre: an algebraic circle through the strongest edges, outliers dropped (the detection
    # need not sit at the berry's centre); on a berry a few pixels wide that fit is ill-posed, and
    # the detection's centre is kept
    cx, cy = np.zeros(n), np.zeros(n)
    w = strong.astype(np.float64)
    fit = r_px >= p.fit_centre_min_px
    if fit.any():
        xf, yf, wf = x[fit], y[fit], w[fit]
        for _ in range(4):
            A = np.stack([xf, yf, np.ones_like(xf)], -1) * wf[..., None]
            AtA = np.einsum("nki,nkj->nij", A, A) + 1e-9 * np.eye(3)
            Atb = np.einsum("nki,nk->ni", A, (xf ** 2 + yf ** 2) * wf)
            sol = np.linalg.solve(AtA, Atb[..., None])[..., 0]
            fx, fy = 0.5 * sol[:, 0], 0.5 * sol[:, 1]
            fr = np.sqrt(np.maximum(sol[:, 2] + fx ** 2 + fy ** 2, 0.0))
            res = np.abs(np.hypot(xf - fx[:, None], yf - fy[:, None]) - fr[:, None])
            sig = 1.4826 * np.sqrt(np.sum(wf * res ** 2, 1) / np.maximum(wf.sum(1), 1.0))
            wf = (strong[fit] & (res < 2.5 * sig[:, None] + 0.3)).astype(np.float64)
        cx[fit], cy[fit], w[fit] = fx, fy, wf
    # the radius: the fitted circle's, or (no fit) the median distance of the strongest edges
    dist = np.hypot(x - cx[:, None], y - cy[:, None])
    sel = strong & (w > 0)
    dsel = np.where(sel, dist, np.nan)
    used = sel.sum(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rc = np.nanmedian(dsel, axis=1)
        spread = 1.4826 * np.nanmedian(np.abs(dsel - rc[:, None]), axis=1)
    se = 1.2533 * spread / np.sqrt(np.maximum(used - 1, 1))      # a median's standard error
    if fit.any():
        rc[fit] = fr
        se[fit] = sig / np.sqrt(np.maximum(used[fit] - 3, 1))
        if p.shape == "ellipse":
            rc[fit] = _ellipse_radii(x[fit], y[fit], sel[fit], fr)
    # a circle whose centre left the berry, or whose radius left the search range, found another edge
    bad = (used < p.min_rays) | (np.hypot(cx, cy) > 0.5 * r_px) | (rc < p.search_lo * r_px) | (rc > p.search_hi * r_px)
    return np.where(bad, np.nan, rc), np.where(bad, np.nan, se), used


def _ellipse_radii(x: np.ndarray, y: np.ndarray, sel: np.ndarray, circle: np.ndarray) -> np.ndarray:
    """Volume-equivalent radii (a b^2)^(1/3) of ellipses (semi-axes a >= b) through each berry's
    edge points ``x, y`` (N, rays) where ``sel``; the ``circle`` radius where fewer than six
    points or the ellipse is not a berry's (axes more than 2 : 1, or off the circle by half)."""
    out = np.asarray(circle, np.float64).copy()
    for i in range(len(out)):
        pts = np.column_stack([x[i, sel[i]], y[i, sel[i]]]).astype(np.float32)
        if len(pts) < 6:
            continue
        (_, _), (d1, d2), _ = cv2.fitEllipse(pts)
        a, b = 0.5 * max(d1, d2), 0.5 * min(d1, d2)
        r = (a * b * b) ** (1.0 / 3.0) if b > 0 else np.nan
        if np.isfinite(r) and a <= 2.0 * b and abs(r - out[i]) <= 0.5 * out[i]:
            out[i] = r
    return out


def hough_radii(grey_u8: np.ndarray, uv: np.ndarray, r_px: np.ndarray, p: SizingParams) -> np.ndarray:
    """The paper's s.5.1 per berry: a crop of half side ``hough_crop_radii`` prior radii (scaled so
    that the prior radius is at most ``hough_max_radius_px``: the accumulator's cost grows with the
    crop; the scaling costs some precision, README), Sobel magnitude, Hough circles between the search range's radii,
    the circle nearest the centre. Radius in ``grey_u8``'s pixels, NaN where none was found."""
    out = np.full(len(uv), np.nan)
    H, W = grey_u8.shape
    for i, ((u, v), rp) in enumerate(zip(uv, r_px)):
        h = int(np.ceil(p.hough_crop_radii * rp))
        u0, v0 = int(round(u)) - h, int(round(v)) - h
        x0, y0, x1, y1 = max(u0, 0), max(v0, 0), min(u0 + 2 * h + 1, W), min(v0 + 2 * h + 1, H)
        if x1 - x0 < 8 or y1 - y0 < 8:
            continue
        crop = grey_u8[y0:y1, x0:x1]
        k = min(1.0, p.hough_max_radius_px / rp)
        if k < 1.0:
            crop = cv2.resize(crop, (max(8, round(crop.shape[1] * k)), max(8, round(crop.shape[0] * k))),
                              interpolation=cv2.INTER_AREA)
            k = crop.shape[1] / (x1 - x0)
        rk = rp * k
        gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)
        mag = cv2.normalize(cv2.magnitude(gx, gy), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        circles = cv2.HoughCircles(mag, cv2.HOUGH_GRADIENT, dp=1, minDist=max(1.0, 0.5 * rk), param1=100,
                                   param2=max(5.0, 0.6 * rk), minRadius=max(1, int(p.search_lo * rk)),
                                   maxRadius=int(np.ceil(p.search_hi * rk)))
        if circles is None:
            continue
        c = circles[0] / k
        j = int(np.argmin(np.hypot(c[:, 0] + x0 - u, c[:, 1] + y0 - v)))
        if np.hypot(c[j, 0] + x0 - u, c[j, 1] + y0 - v) <= 0.5 * rp:
            out[i] = float(c[j, 2])
    return out


def depth_sphere_radii(X: np.ndarray, depth_m: np.ndarray, cam, p: SizingParams, prior: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Each berry's radius from its own depth pixels (paper eq. 9-10 with the radius measured):
    ``(radius m, standard error m)``, NaN where too few pixels or no sphere fits.

    Around the berry's surface point, within ``depth_fit_radii`` of its prior radius, the depth is
    fitted (Gauss-Newton) by ``z = z0 + r - sqrt(r^2 - rho^2) + b rho`` (``rho`` the lateral
    distance from the apex, m): the sphere's cap, plus a ToF scattering bias that is zero at the
    apex and grows towards the rim (it reads the rim long; left out, it reads as extra curvature
    and makes every berry small). The cap must span the window: radii below 1.05 times it (5.1 mm
    for a 7 mm prior and the default 0.7) are read as that limit."""
    from .registration import project

    n = len(X)
    out, se = np.full(n, np.nan), np.full(n, np.nan)
    if n == 0:
        return out, se
    uv, ok = project(X, cam)
    z = X[:, 2]
    f = 0.5 * (cam.fx + cam.fy)
    r_px = f * prior / np.maximum(z, 1e-6) * p.depth_fit_radii
    g = np.linspace(-1.0, 1.0, 17)
    gx, gy = np.meshgrid(g, g)
    keep = gx ** 2 + gy ** 2 <= 1.0
    gx, gy = gx[keep], gy[keep]
    px = (uv[:, 0, None] + gx[None] * r_px[:, None]).astype(np.float32)
    py = (uv[:, 1, None] + gy[None] * r_px[:, None]).astype(np.float32)
    zz = cv2.remap(np.nan_to_num(depth_m, nan=0.0).astype(np.float32), px, py, cv2.INTER_LINEAR,
                   borderValue=0.0).astype(np.float64)
    rho = np.hypot(gx, gy)[None] * r_px[:, None] * z[:, None] / f            # m
    valid = (zz > 0) & ok[:, None] & (np.abs(zz - z[:, None]) < 2.0 * prior)
    for i in np.flatnonzero(valid.sum(1) >= p.depth_min_pixels):
        v = valid[i]
        q, zi = rho[i, v], zz[i, v]
        # Gauss-Newton on the exact cap z0 + r - sqrt(r^2 - rho^2) + b rho, from the prior
        th = np.array([zi.min(), prior, 0.0])
        for _ in range(12):
            r_ = max(th[1], 1.05 * q.max())
            root = np.sqrt(r_ ** 2 - q ** 2)
            model = th[0] + r_ - root + th[2] * q
            J = np.column_stack([np.ones_like(q), 1.0 - r_ / root, q])
            step, *_ = np.linalg.lstsq(J, zi - model, rcond=None)
            th = th + step
            th[1] = max(th[1], 1.05 * q.max())
            if abs(step[1]) < 1e-6:
                break
        r_ = th[1]
        root = np.sqrt(r_ ** 2 - q ** 2)
        J = np.column_stack([np.ones_like(q), 1.0 - r_ / root, q])
        resid = zi - (th[0] + r_ - root + th[2] * q)
        s2 = float(np.sum(resid ** 2)) / max(v.sum() - 3, 1)
        cov = s2 * np.linalg.pinv(J.T @ J)
        out[i], se[i] = r_, float(np.sqrt(max(cov[1, 1], 0.0)))
    bad = ~((out > 0.25 * prior) & (out < 3.0 * prior))
    out[bad], se[bad] = np.nan, np.nan
    return out, se


def weigh_to_frame(r: np.ndarray, se: np.ndarray, prior: float, p: SizingParams) -> tuple[np.ndarray, float, float]:
    """Each measured radius weighed against the frame's own size: ``(radii, frame size, spread)``.

    The frame's size is the median of its measured radii and their spread their MAD less the
    median measurement variance (never below 2 % of the size); a radius with variance s^2 keeps
    the weight spread^2 / (spread^2 + s^2). Unmeasured radii (NaN) take the frame's size. With
    fewer than ``min_berries`` measured, the frame's size is ``prior`` and the spread the
    measurements' own (they are kept as measured, within the search range)."""
    ok = np.isfinite(r) & np.isfinite(se)
    var = se ** 2 + (p.relative_floor * r) ** 2
    if ok.sum() < p.min_berries:
        return np.where(ok, r, prior), float("nan"), float("nan")
    mu = float(np.median(r[ok]))
    mad = 1.4826 * float(np.median(np.abs(r[ok] - mu)))
    spread2 = max(mad ** 2 - float(np.median(var[ok])), (0.02 * mu) ** 2)
    w = spread2 / (spread2 + var)
    return np.where(ok, w * r + (1.0 - w) * mu, mu), mu, float(np.sqrt(spread2))


def grow_spheres(X: np.ndarray, d: np.ndarray, p: SizingParams) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. 11-13: radii (m) grown from ``grow_start_mm`` for ``grow_iterations``, centres at
    X + r d. Returns (radii, ended at r_max: no neighbour ever stopped it)."""
    from scipy.spatial import cKDTree

    n = len(X)
    r_max, step = p.r_max_mm * 1e-3, p.grow_step_mm * 1e-3
    r = np.full(n, p.grow_start_mm * 1e-3)
    if n == 0:
        return r, np.zeros(0, dtype=bool)
    pairs = cKDTree(X).query_pairs(2.0 * r_max, output_type="ndarray")
    i, k = pairs[:, 0], pairs[:, 1]
    gamma = np.full(n, -np.inf)
    for _ in range(p.grow_iterations):
        C = X + d * r[:, None]                              # eq. 13: the centre follows the radius
        overlap = r[i] + r[k] - np.linalg.norm(C[i] - C[k], axis=1)     # eq. 11
        gamma = np.full(n, -np.inf)
        np.maximum.at(gamma, i, overlap)
        np.maximum.at(gamma, k, overlap)
        grow = (gamma <= p.grow_overlap * r) & (r <= r_max)             # eq. 12
        r = r + np.where(grow, step, -p.grow_shrink * np.maximum(gamma, 0.0))
    return r, r >= r_max - step


def size_berries(berries: Berries, frame, params, depth_m: np.ndarray | None = None, depth_cam=None
                 ) -> tuple[Berries, SizingInfo]:
    """The berries with their sizes (``params.sizing``); ``frame`` gives the colour image, and
    ``depth_m`` / ``depth_cam`` (the filtered depth and its camera) the depth for ``depth``."""
    p: SizingParams = params.sizing
    prior = params.berry.prior_radius_mm * 1e-3
    n = len(berries)
    if n == 0 or p.method == "prior":
        return resized(berries, np.full(n, prior), "prior"), SizingInfo(p.method, 0, float("nan"), float("nan"),
                                                                         {"prior": n} if n else {})
    X, d = surface_and_rays(berries.centres_m, berries.radius_m)
    if p.method == "grown":
        r, at_max = grow_spheres(X, d, p)
        src = np.where(at_max, "prior", "grown")
        r = np.where(at_max, prior, r)
        return resized(berries, r, src), SizingInfo(p.method, 0, float("nan"), float("nan"), _count(src))
    if p.method == "depth":
        if depth_m is None or depth_cam is None:
            raise ValueError("sizing.method depth needs the frame's depth")
        meas, se = depth_sphere_radii(X, depth_m, depth_cam, p, prior)
        r, mu, spread = weigh_to_frame(meas, se, prior, p)
        src = np.where(np.isfinite(meas), "depth", "prior" if not np.isfinite(mu) else "bunch")
        return resized(berries, r, src), SizingInfo(p.method, 0, mu * 1e3, spread * 1e3, _count(src))
    calib = frame.calibration
    expected = projected_radius_px(np.full(n, prior), X, calib)
    red = sizing_reduction(expected, p.min_radius_px)
    # an image already decoded at this or a finer reduction (for YOLO) costs nothing more
    red = max([r for r in frame.decoded_reductions if r <= red] or [red])
    img = frame.color_image(red)
    scale = np.array([img.shape[1] / calib.color.width, img.shape[0] / calib.color.height])
    uv = (berries.uv_color + 0.5) * scale - 0.5
    r_px = expected * scale.mean()
    fin = np.all(np.isfinite(uv), axis=1) & np.isfinite(r_px)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    meas_px, se_px = np.full(n, np.nan), np.full(n, np.nan)
    if p.method == "hough":
        meas_px[fin] = hough_radii(grey, uv[fin], r_px[fin], p)
    else:
        # blur of about a thirtieth of a berry: enough against JPEG noise, not enough to move the edge
        sigma = float(np.clip(np.median(r_px[fin]) / 30.0, 0.5, 2.0)) if fin.any() else 1.0
        g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigma)
        meas_px[fin], se_px[fin], _ = edge_radii(g, uv[fin], r_px[fin], p)
        # second pass at the frame's own scale: the search range follows the bunch's berries, not the prior.
        # On berries a few pixels wide an edge reads part of a pixel inside the silhouette (the limb's
        # shading, the blur), so there a first pass that finds them smaller than the prior does not move the
        # range (that would compound the bias); one that finds them larger does
        ok = np.isfinite(meas_px)
        ratio = float(np.median(meas_px[ok] / r_px[ok])) if ok.sum() >= p.min_berries else 1.0
        if ok.sum() >= p.min_berries and (ratio > 1.0 or np.median(r_px[fin]) >= p.rescale_min_px):
            meas_px[fin], se_px[fin], _ = edge_radii(g, uv[fin], r_px[fin] * ratio, p)
        else:
            ratio = 1.0
        if p.with_hough:
            # the paper's Hough circle as a second, independent reading of the same silhouette, for the
            # berries whose edge reading is the less certain half: where the two agree, their mean; where
            # they disagree, the edge's (its rays saw the berry's own rim)
            e = meas_px[fin]
            rel = se_px[fin] / e
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                doubt = ~(rel <= np.nanmedian(rel)) if np.isfinite(rel).any() else np.ones(len(e), bool)
            hp = np.full(len(e), np.nan)
            hp[doubt] = hough_radii(grey, uv[fin][doubt], r_px[fin][doubt] * ratio, p)
            agree = np.isfinite(hp) & np.isfinite(e) & (np.abs(hp - e) <= p.hough_agree * e)
            meas_px[fin] = np.where(agree, 0.5 * (hp + e), e)
            se_px[fin] = np.where(agree, se_px[fin] / np.sqrt(2.0), se_px[fin])
    meas = radius_from_pixels(meas_px / scale.mean(), X, calib)
    if p.method == "hough":
        r = np.where(np.isfinite(meas), meas, prior)
        src = np.where(np.isfinite(meas), "hough", "prior")
        return resized(berries, r, src, meas), SizingInfo(p.method, red, float("nan"), float("nan"), _count(src))
    # the fit's own error, and the edge's position itself known to no better than edge_floor_px
    se = meas * np.hypot(se_px, p.edge_floor_px * scale.mean()) / np.maximum(meas_px, 1e-9)
    r, mu, spread = weigh_to_frame(meas, se, prior, p)
    src = np.where(np.isfinite(meas), "colour", "prior" if not np.isfinite(mu) else "bunch")
    info = SizingInfo(p.method, red, mu * 1e3, spread * 1e3, _count(src))
    return resized(berries, r, src, meas), info


def _count(src: np.ndarray) -> dict:
    u, c = np.unique(src, return_counts=True)
    return {str(k): int(v) for k, v in zip(u, c)}
