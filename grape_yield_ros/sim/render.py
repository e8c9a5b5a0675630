"""Rendering a :class:`~.scene.Scene` into a ToF depth camera and a colour camera.

Each camera gets its own ray cast and z-buffer, so occlusion and parallax are physical.
Cameras with lens distortion are rendered into a pinhole *canvas* covering their field of
view and resampled (nearest for depth / ids, bilinear for colour) through the distortion.

ToF model (:func:`render_depth`), per depth pixel from ``ss x ss`` sub-samples:

* range to the front-most surface; on a berry, light scattering inside it adds a bias
  ``h * (1 - exp(-rho^2 / (2 w^2)))`` where ``rho`` is the angle between the pixel's ray and
  the ray through the berry centre divided by the berry's angular radius: zero at the
  apex (the nearest point reads the true surface), ``~h`` at the silhouette, so each
  berry shows a peak towards the camera (``h``, ``w`` per berry from :class:`SimParams`);
* amplitude ``A = ir_albedo * cos(incidence) / (range / 0.3 m)^2``, zero for no surface
  or beyond ``max_range_m``;
* the sub-samples are mixed as phasors at the modulation frequency (mixed pixels and
  flying pixels at depth edges come out of this);
* noise ``std = k * sqrt(A + B) / A`` with ``B`` the sunlight (ambient IR), scaled so that
  ``std = noise_ref_mm`` at ``A = amp_ref``, ``B = 0``; no return where ``A < amp_min``;
* confidence ``(1 - exp(-A / (s (1 + B / 0.3)))) * exp(-spread / conf_edge_m)`` with
  ``spread`` the amplitude-weighted in-pixel range spread; for note10 quantised to
  DEPTH16's 3-bit codes.

The output depth is z (along the optical axis), metres, NaN = no return.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.types import CameraModel
from ..core.units import quantise_confidence_depth16
from . import raycast
from .config import SimParams
from .scene import MAT_KINDS, Scene
from .sensor import (SensorModel, berry_bias, correlated_normal, ir_scatter, map_confidence, multipath_bias,
                     saturation_amplitude, vendor_smooth)
from .shade import finish, shade

C_LIGHT = 299792458.0


@dataclass
class Canvas:
    """Pinhole canvas for a camera at ``ss`` sub-samples per pixel and axis.

    ``fx, fy, cx, cy, W, H``: canvas intrinsics and size. ``map_uv``: (H_img*ss, W_img*ss, 2)
    float32 canvas pixel of each image sub-sample (None: canvas == image grid).
    ``mask``: (H, W) bool canvas pixels that some image sub-sample uses.
    ``rays``: (H_img*ss, W_img*ss, 3) float64 unit ray direction of each image sub-sample.
    ``in_view``: (H_img*ss, W_img*ss) bool sub-samples inside the lens's field of view (None:
    all of them); the others see nothing.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    W: int
    H: int
    map_uv: np.ndarray | None
    mask: np.ndarray
    rays: np.ndarray
    in_view: np.ndarray | None = None


def make_canvas(cam: CameraModel, ss: int = 1, need_rays: bool = True,
                max_half_angle_deg: float | None = None) -> Canvas:
    """The canvas of ``cam`` at ``ss`` sub-samples per pixel. ``max_half_angle_deg``: the lens
    sees nothing beyond this angle off its axis (a fisheye's circle: the Azure Kinect's WFOV);
    those sub-samples, and any whose undistortion does not project back onto it, are out of view."""
    Wi, Hi = cam.width * ss, cam.height * ss
    us = (np.arange(Wi) + 0.5) / ss - 0.5
    vs = (np.arange(Hi) + 0.5) / ss - 0.5
    if not cam.has_distortion:
        sc = cam.scaled(Wi, Hi)
        rays = None
        if need_rays:
            x = (np.arange(Wi) - sc.cx) / sc.fx
            y = (np.arange(Hi) - sc.cy) / sc.fy
            rays = np.empty((Hi, Wi, 3))
            rays[..., 0] = x[None, :]
            rays[..., 1] = y[:, None]
            rays[..., 2] = 1.0
            rays /= np.linalg.norm(rays, axis=2, keepdims=True)
        return Canvas(sc.fx, sc.fy, sc.cx, sc.cy, Wi, Hi, None, np.ones((Hi, Wi), bool), rays)
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)[:, None, :]
    und = cv2.undistortPoints(pts, cam.K, cam.D, R=None, P=None,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)).reshape(Hi, Wi, 2)
    in_view = None
    if max_half_angle_deg is not None:
        back, _ = cv2.projectPoints(np.concatenate([und.reshape(-1, 2), np.ones((Hi * Wi, 1))], 1),
                                    np.zeros(3), np.zeros(3), cam.K, cam.D)
        err = np.linalg.norm(back.reshape(Hi, Wi, 2) - pts.reshape(Hi, Wi, 2), axis=2)
        in_view = (err < 0.01) & (np.hypot(und[..., 0], und[..., 1]) <= np.tan(np.deg2rad(max_half_angle_deg)))
        und = np.where(in_view[..., None], und, 0.0)
    fx, fy = cam.fx * ss, cam.fy * ss
    xmin, xmax = und[..., 0].min(), und[..., 0].max()
    ymin, ymax = und[..., 1].min(), und[..., 1].max()
    cx = -xmin * fx + 2.0
    cy = -ymin * fy + 2.0
    W = int(np.ceil((xmax - xmin) * fx + 5))
    H = int(np.ceil((ymax - ymin) * fy + 5))
    map_uv = np.empty((Hi, Wi, 2), np.float32)
    map_uv[..., 0] = und[..., 0] * fx + cx
    map_uv[..., 1] = und[..., 1] * fy + cy
    mask = np.zeros((H, W), bool)
    iu = np.clip(np.rint(map_uv[..., 0]).astype(int), 0, W - 1)
    iv = np.clip(np.rint(map_uv[..., 1]).astype(int), 0, H - 1)
    mask[iv, iu] = True
    rays = None
    if need_rays:
        rays = np.concatenate([und, np.ones((Hi, Wi, 1))], axis=2)
        rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    return Canvas(fx, fy, cx, cy, W, H, map_uv, mask, rays, in_view)


@dataclass
class Cast:
    z: np.ndarray      #: (H, W) float32 canvas z-depth, inf = nothing
    ids: np.ndarray    #: (H, W) int32 object ids, -1 = nothing
    n: np.ndarray      #: (H, W, 3) float32 normals
    sil: np.ndarray    #: (n_berries,) int64 silhouette pixel counts (canvas footprint + outside)
    front: np.ndarray  #: (n_berries,) int64 pixels where the berry is front-most (footprint)


def cast(scene: Scene, cv: Canvas, R=None, T=None) -> Cast:
    """Ray-cast ``scene`` (transformed by ``X' = R X + T`` into the camera frame) into ``cv``."""
    a = scene.arrays(R, T)
    H, W = cv.H, cv.W
    z = np.full((H, W), np.inf, np.float32)
    ids = np.full((H, W), -1, np.int32)
    n = np.zeros((H, W, 3), np.float32)
    ne = len(a["e_C"])
    sil = np.zeros(ne, np.int64)
    args = (cv.fx, cv.fy, cv.cx, cv.cy)
    if ne:
        boxes = raycast.sphere_boxes(a["e_C"], a["e_R"], *args, W, H, clip=False)
        raycast.draw_ellipsoids(a["e_C"], a["e_M"], boxes, 0, *args, z, ids, n, cv.mask, sil)
    nc = len(a["c_r"])
    if nc:
        boxes = _capsule_boxes(a, args, W, H)
        raycast.draw_capsules(a["c_A"], a["c_B"], a["c_r"], boxes, ne, *args, z, ids, n)
    npl = len(a["p_kind"])
    if npl:
        rad = np.where(a["p_kind"] == 0, a["p_P"][:, 0], np.hypot(a["p_P"][:, 0], a["p_P"][:, 1]))
        boxes = raycast.sphere_boxes(a["p_C"], rad, *args, W, H)
        raycast.draw_planars(a["p_C"], a["p_E1"], a["p_E2"], a["p_N"], a["p_kind"], a["p_P"], boxes, ne + nc,
                             *args, z, ids, n)
    m = ids[cv.mask]
    front = np.bincount(m[(m >= 0) & (m < ne)], minlength=ne)[:ne].astype(np.int64)
    return Cast(z, ids, n, sil, front)


def _capsule_boxes(a, args, W, H):
    A, B, r = a["c_A"], a["c_B"], a["c_r"]
    # clip segment ends to the near plane so that boxes stay finite
    near = 0.03
    A, B = A.copy(), B.copy()
    for P, Q in ((A, B), (B, A)):
        bad = P[:, 2] < near
        if bad.any():
            t = (near - P[bad, 2]) / np.where(np.abs(Q[bad, 2] - P[bad, 2]) < 1e-9, 1e-9, Q[bad, 2] - P[bad, 2])
            P[bad] = P[bad] + np.clip(t, 0, 1)[:, None] * (Q[bad] - P[bad])
    ba = raycast.sphere_boxes(A, r, *args, W, H)
    bb = raycast.sphere_boxes(B, r, *args, W, H)
    out = np.concatenate([np.minimum(ba[:, :2], bb[:, :2]), np.maximum(ba[:, 2:], bb[:, 2:])], 1)
    both_behind = (a["c_A"][:, 2] < near) & (a["c_B"][:, 2] < near)
    out[both_behind] = (1, 1, 0, 0)
    return out


def _sample(cv: Canvas, arr: np.ndarray) -> np.ndarray:
    """Nearest-sample a canvas array at the image sub-samples."""
    if cv.map_uv is None:
        return arr
    iu = np.clip(np.rint(cv.map_uv[..., 0]).astype(np.int64), 0, cv.W - 1)
    iv = np.clip(np.rint(cv.map_uv[..., 1]).astype(np.int64), 0, cv.H - 1)
    return arr[iv, iu]


# ------------------------------------------------------------------------------------- ToF
@dataclass
class DepthRender:
    depth_m: np.ndarray        #: (H, W) float32 z metres, NaN = no return (noisy unless noise off)
    depth_clean_m: np.ndarray  #: (H, W) float32 the same without noise
    confidence: np.ndarray     #: (H, W) float32 0..1 (quantised for note10)
    amplitude: np.ndarray      #: (H, W) float32 return amplitude
    ir: np.ndarray             #: (H, W) uint16 active-IR image
    sub_ids: np.ndarray        #: (H*ss, W*ss) int32 object id per sub-sample
    sub_z_true: np.ndarray     #: (H*ss, W*ss) float32 true z per sub-sample (inf = nothing)
    cast: Cast
    noise_std_m: np.ndarray    #: (H, W) float32 the noise std used


def render_depth(scene: Scene, cam: CameraModel, p: SimParams, rng: np.random.Generator,
                 quantise_depth16: bool = True, cv: Canvas | None = None,
                 min_range_m: float | None = None, sensor: SensorModel | None = None) -> DepthRender:
    """Simulate one ToF frame of ``scene`` seen by the depth camera ``cam`` (world frame).

    ``min_range_m`` (default ``p.min_range_m``): pixels whose measured range is nearer
    read no return (sensor saturation / minimum operating range). ``sensor``: the sensor
    variant (:mod:`.sensor`; default: the default sensor, exactly as without it)."""
    s = sensor or SensorModel()
    ss = p.supersample
    cv = cv or make_canvas(cam, ss)
    cs = cast(scene, cv)
    z = _sample(cv, cs.z).astype(np.float64)
    ids = _sample(cv, cs.ids)
    if cv.in_view is not None:
        ids = np.where(cv.in_view, ids, -1)
    nrm = _sample(cv, cs.n).astype(np.float64)
    rays = cv.rays
    hit = ids >= 0
    rng_true = np.where(hit, z / rays[..., 2], np.inf)
    tables = scene.material_tables()
    ir = np.zeros(ids.shape)
    ir[hit] = tables["ir"][ids[hit]]
    # checkerboard: black ink absorbs the IR
    kinds = np.full(ids.shape, -1)
    kinds[hit] = tables["kind"][ids[hit]]
    bmask = kinds == MAT_KINDS["board"]
    if bmask.any():
        P = rays[bmask] * rng_true[bmask][:, None]
        g = tables["geo"][ids[bmask]]
        q = P - g[:, 0:3]
        s_ = np.einsum("ij,ij->i", q, g[:, 3:6])
        t_ = np.einsum("ij,ij->i", q, g[:, 6:9])
        sq, ncol, nrow = g[:, 9], g[:, 10], g[:, 11]
        i = np.floor(s_ / sq + ncol / 2)
        j = np.floor(t_ / sq + nrow / 2)
        black = (i >= 0) & (i < ncol) & (j >= 0) & (j < nrow) & ((i + j) % 2 == 0)
        irb = ir[bmask]
        irb[black] = 0.003
        ir[bmask] = irb
    # scattering bias inside berries
    nb_ = len(scene.berries)
    bias = np.zeros(ids.shape)
    bm = hit & (ids < nb_)
    if bm.any():
        bi = ids[bm]
        Cb = np.array([b.centre for b in scene.berries])
        rad = np.array([b.radius for b in scene.berries])
        h = np.array([b.peak_h_m for b in scene.berries])
        w = np.array([b.peak_w for b in scene.berries])
        dist = np.linalg.norm(Cb, axis=1)
        cdir = Cb / dist[:, None]
        ang_r = np.arcsin(np.clip(rad / dist, 0, 1))
        cosang = np.clip(np.einsum("ij,ij->i", rays[bm], cdir[bi]), -1, 1)
        rho = np.arccos(cosang) / ang_r[bi]
        bias[bm] = berry_bias(rho, h[bi], w[bi], rad[bi], s)
    rng_meas = rng_true + bias
    cosi = np.abs(np.einsum("ijk,ijk->ij", nrm, rays))
    amp = np.where(hit & (rng_true < p.max_range_m), ir * cosi / (rng_true / 0.3) ** 2, 0.0)
    # phasor mixing of the sub-samples
    k = 4.0 * np.pi * p.mod_freq_mhz * 1e6 / C_LIGHT
    ph = np.where(amp > 0, rng_meas, 0.0) * k
    H, W = cam.height, cam.width
    blk = lambda a: a.reshape(H, ss, W, ss).sum(axis=(1, 3))  # noqa: E731
    re = blk(amp * np.cos(ph))
    im = blk(amp * np.sin(ph))
    asum = blk(amp)
    A = np.hypot(re, im) / (ss * ss)
    phase = np.mod(np.arctan2(im, re), 2 * np.pi)
    r_mix = phase / k
    mean_r = blk(amp * np.where(amp > 0, rng_meas, 0.0)) / np.maximum(asum, 1e-12)
    var = blk(amp * (np.where(amp > 0, rng_meas, 0.0) - np.repeat(np.repeat(mean_r, ss, 0), ss, 1)) ** 2)
    spread = np.sqrt(var / np.maximum(asum, 1e-12))
    # the pixel-centre ray's z component converts range to z
    # the pixel-centre ray's z component (mean over the sub-samples) converts range to z
    dz = blk(rays[..., 2]) / (ss * ss)
    B = scene.ir_ambient
    noise_ref = p.noise_ref_mm if s.noise_ref_mm is None else s.noise_ref_mm
    kn = noise_ref * 1e-3 * p.amp_ref / np.sqrt(p.amp_ref)
    Asafe = np.maximum(A, 1e-9)
    if s.noise_law == "amplitude":
        std = kn * np.sqrt(Asafe + B) / Asafe
    else:
        std = np.full(A.shape, noise_ref * 1e-3) * (np.where(np.isfinite(r_mix), r_mix, 0.3) / 0.3) ** 2
    valid = A >= p.amp_min
    if (s.multipath_mm > 0 or s.ir_scatter > 0) and nb_:
        # the sensor's light paths inside and between berries (the scene is untouched)
        pix_ids = ids[ss // 2::ss, ss // 2::ss]
        berry_px = (pix_ids >= 0) & (pix_ids < nb_)
        if s.multipath_mm > 0:
            rmed = float(np.median([b.radius for b in scene.berries]))
            zmed = float(np.median(r_mix[berry_px])) if berry_px.any() else 0.3
            r_mix = r_mix + multipath_bias(r_mix, berry_px, rmed * cam.fx / zmed, rmed, s.multipath_mm * 1e-3)
        if s.ir_scatter > 0:
            Cb = np.array([b.centre for b in scene.berries])
            r_px = np.array([b.radius for b in scene.berries]) * cam.fx / np.maximum(Cb[:, 2], 1e-3)
            A = ir_scatter(A, pix_ids, nb_, r_px, s)
    z_clean = r_mix * dz
    if p.noise:
        if s.noise_corr_px > 0:
            z_noisy = z_clean + correlated_normal(rng, A.shape, s.noise_corr_px) * std * dz
        else:
            z_noisy = z_clean + rng.standard_normal(A.shape) * std * dz
        # additive amplitude noise (shot noise of signal + sunlight): speckled far returns
        A_obs = A + rng.standard_normal(A.shape) * p.amp_noise * np.sqrt((A + B) / 0.3)
        valid = (A_obs >= p.amp_min) & (A > 0)
    else:
        z_noisy = z_clean.copy()
        A_obs = A
    valid &= r_mix >= (p.min_range_m if min_range_m is None else min_range_m)
    sat = saturation_amplitude(s)
    if np.isfinite(sat):
        saturated = A_obs > sat
        A_obs = np.minimum(A_obs, sat)
        if s.saturation_invalid:
            valid &= ~saturated
    if s.smoothing == "vendor":
        z_noisy, valid = vendor_smooth(z_noisy, valid, std * dz, s)
    conf = (1.0 - np.exp(-np.maximum(A_obs, 0) / (p.conf_amp_half * (1.0 + B / 0.3)))) * np.exp(-spread / p.conf_edge_m)
    conf = np.where(valid, conf, 0.0)
    conf = np.where(valid, map_confidence(conf, s, quantise_confidence_depth16 if quantise_depth16 else None), 0.0)
    depth = np.where(valid, z_noisy, np.nan).astype(np.float32)
    depth_clean = np.where(valid, z_clean, np.nan).astype(np.float32)
    irimg = np.clip(A_obs * 3000.0 * s.ir_gain + (rng.standard_normal(A.shape) * 3.0 if p.noise else 0.0), 0, 65535)
    zt = np.where(hit, z, np.inf).astype(np.float32)
    return DepthRender(depth, depth_clean, conf.astype(np.float32), A.astype(np.float32),
                       irimg.astype(np.uint16), ids, zt, cs, (std * dz).astype(np.float32))


# ---------------------------------------------------------------------------------- colour
@dataclass
class ColorRender:
    image: np.ndarray     #: (H, W, 3) uint8 BGR at the colour camera's full resolution
    ids: np.ndarray       #: (H, W) int32 object id per image pixel (nearest canvas sample)
    cast: Cast


def _ssao(z: np.ndarray, ids: np.ndarray, n_berries: int, f: int, radius_m: float, fx: float) -> np.ndarray:
    """Screen-space ambient occlusion at 1/f resolution, on berries only: darkening where
    a berry surface lies behind the local mean berry surface (crevices inside a bunch)."""
    zs = z[::f, ::f].astype(np.float32)
    isb = (ids[::f, ::f] >= 0) & (ids[::f, ::f] < n_berries)
    if not isb.any():
        return np.ones(zs.shape, np.float32)
    zf = np.where(isb, zs, 0).astype(np.float32)
    wts = isb.astype(np.float32)
    med = float(np.median(zs[isb]))
    k = int(max(3, round(radius_m * fx / f / med))) | 1
    mean = cv2.blur(zf, (k, k)) / np.maximum(cv2.blur(wts, (k, k)), 1e-6)
    d = zs - mean
    d = np.where((d > 0) & (d < 0.03) & isb, d, 0.0)
    return np.clip(np.exp(-d / 0.006), 0.3, 1.0).astype(np.float32)


def render_color(scene: Scene, cam: CameraModel, R: np.ndarray, T: np.ndarray, p: SimParams,
                 seed: int, aperture_m: float, cv: Canvas | None = None) -> ColorRender:
    """Render the colour image of ``scene`` from a camera at ``X_c = R X_world + T``."""
    cv = cv or make_canvas(cam, 1, need_rays=False)
    cs = cast(scene, cv, R, T)
    t = scene.material_tables()
    Rwc = R.T
    Twc = -R.T @ T
    L = R @ (scene.sun_dir / np.linalg.norm(scene.sun_dir))
    f_ao = 4
    ao = _ssao(cs.z, cs.ids, len(scene.berries), f_ao, 0.008, cv.fx)
    lin = np.empty((cv.H, cv.W, 3), np.float32)
    env_rgb = np.array([0.2, 0.2, 0.2]) * scene.amb_rgb
    shade(cs.z, cs.ids, cs.n, ao, f_ao, cv.fx, cv.fy, cv.cx, cv.cy, Rwc, Twc,
          t["kind"], t["color"], t["spec"], t["shin"], t["trans"], t["tex_amp"], t["tex_scale"], t["bloom"],
          t["wrinkle"], t["geo"], L, np.asarray(scene.sun_rgb, float), np.asarray(scene.amb_rgb, float),
          scene.env == "plain", env_rgb, int(seed) & 0xFFFF, lin)
    # exposure: the central region's mean luminance to ~0.2 (phone auto-exposure)
    hh, ww = cv.H, cv.W
    centre = lin[hh // 4: 3 * hh // 4: 8, ww // 4: 3 * ww // 4: 8]
    lum = float(np.mean(centre @ np.array([0.2126, 0.7152, 0.0722], np.float32)))
    gain = 0.2 / max(lum, 1e-4)
    # depth of field: circle of confusion diameter (px) = fx * aperture * |1/zf - 1/z|
    fs = 8
    zs = cs.z[::fs, ::fs]
    invz = np.where(np.isfinite(zs), 1.0 / np.maximum(zs, 1e-3), 0.0)
    coc = cv.fx * aperture_m * np.abs(1.0 / scene.focus_m - invz)
    sigma = cv2.GaussianBlur((coc / 2.4).astype(np.float32), (0, 0), 1.5)
    levels = []
    src = lin
    for f, sg in ((2, 2.0), (4, 5.0), (8, 12.0), (16, 30.0)):
        small = cv2.resize(lin, (max(1, cv.W // f), max(1, cv.H // f)), interpolation=cv2.INTER_AREA)
        levels.append(cv2.GaussianBlur(small, (0, 0), max(sg / f, 0.5)))
    del src
    glow_f = 8
    small = levels[2]
    lum_s = small @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    bright = np.clip(lum_s * gain - 0.9, 0, None)[..., None] * small / np.maximum(lum_s[..., None], 1e-6)
    glow = cv2.GaussianBlur(bright.astype(np.float32), (0, 0), 3.0) * 0.25 / gain
    out = np.empty((cv.H, cv.W, 3), np.uint8)
    finish(lin, sigma.astype(np.float32), levels[0], levels[1], levels[2], levels[3], glow.astype(np.float32),
           glow_f, gain, 0.22, p.color_noise, int(seed) & 0xFFFF, cv.cx, cv.cy, out)
    if cv.map_uv is not None:
        img = cv2.remap(out, cv.map_uv[..., 0], cv.map_uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ids = _sample(cv, cs.ids)
    else:
        img, ids = out, cs.ids
    return ColorRender(img, ids, cs)


def flat_color(scene: Scene, cam: CameraModel, R: np.ndarray, T: np.ndarray, cv: Canvas | None = None,
               level: int = 128) -> ColorRender:
    """The colour camera's ray cast (ids, visibility) with a flat grey image instead of shading."""
    cv = cv or make_canvas(cam, 1, need_rays=False)
    cs = cast(scene, cv, R, T)
    ids = _sample(cv, cs.ids) if cv.map_uv is not None else cs.ids
    return ColorRender(np.full((cam.height, cam.width, 3), level, np.uint8), ids, cs)

