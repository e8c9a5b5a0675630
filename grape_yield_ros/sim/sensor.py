"""Sensor variants of the simulated ToF camera: what a real sensor does that our default does not.

The default ToF model (:mod:`.render`) has white, amplitude-dependent noise, a Gaussian
scattering bias that is zero at a berry's apex, a clean Lambert IR image and a fixed
confidence curve. Real sensors differ in each of these, so a detector tuned on
the default alone is tuned to our simulator. A :class:`SensorModel` names the departures;
:data:`VARIANTS` holds the named ones (the README's table), :func:`random_sensor` draws one
per frame from the documented ranges. The scene, and so the ground truth, never depends on
the sensor: the same seed gives the same berries under every variant.

The effects, in the order :func:`~.render.render_depth` applies them:

* scattering bias inside berries (:func:`berry_bias`): the pixel's range reads long by
  ``h * [a + (1 - a) * shape(rho)] * (1 + a)`` with ``rho`` the angular distance from the
  berry's apex ray in units of its angular radius, ``a`` the berry age (0 fresh: the apex
  reads true; as a berry ages its peak flattens and the bias grows, Sensors 2024, 24(16),
  5109) and ``shape`` one of ``gauss`` (``1 - exp(-rho^2 / 2 w^2)``, the default),
  ``rim`` (``rho^4``: the bias gathers at the silhouette) and ``cone`` (``rho``: a sharp apex);
* multipath between touching berries (:func:`multipath_bias`): light bounced off a
  neighbour lengthens the path in the crevices, by up to ``multipath_mm``;
* depth noise: ``amplitude`` law (shot noise, ``std ~ sqrt(A + B) / A``) or ``range`` law
  (``std = noise_ref_mm * (range / 0.3 m)^2``, whatever the amplitude), optionally
  spatially correlated (white noise through a Gaussian of ``noise_corr_px``, rescaled so
  that the per-pixel std is unchanged: depth-engine filtering, lens blur);
* vendor smoothing (``smoothing = "vendor"``, :func:`vendor_smooth`): an edge-preserving
  (bilateral) filter over ``smooth_px`` whose range kernel follows the local noise, then
  flying-pixel removal (a pixel with a neighbour nearer and one farther, both by more than
  ``flying_mm``, reads invalid), as phone depth pipelines deliver;
* NIR lateral scattering inside berries in the IR/amplitude image (:func:`ir_scatter`): a
  fraction ``ir_scatter`` of each berry's returned light leaves it spread over a Gaussian
  of ``ir_scatter_radii`` projected radii, inside the berry;
* IR saturation: amplitudes above what a berry-bright surface (albedo 0.6) facing the
  camera at ``saturation_m`` returns are clipped; with ``saturation_invalid`` those pixels
  read no depth (the Azure Kinect reports saturated pixels as invalid);
* confidence mapping: ``clip(conf_gain * c + conf_offset, 0, 1)``, quantised to
  ``conf_levels`` levels (0: the profile's own, DEPTH16's 8 for note10); the IR image's
  counts per unit amplitude are scaled by ``ir_gain`` (a sensor's gain and exposure).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from .config import range_scale

BIAS_SHAPES = ("gauss", "rim", "cone")
NOISE_LAWS = ("amplitude", "range")
SMOOTHING = ("none", "vendor")

#: IR albedo of a berry-bright surface, for the saturation level
_SAT_ALBEDO = 0.6


@dataclass(frozen=True)
class SensorModel:
    """One simulated ToF sensor (module docstring). The defaults are the default sensor."""

    name: str = "default"
    noise_ref_mm: float | None = None   #: noise std at 0.3 m on a berry-bright return (None: SimParams.noise_ref_mm)
    noise_law: str = "amplitude"        #: amplitude | range
    noise_corr_px: float = 0.0          #: Gaussian sigma of the noise's spatial correlation, px (0: white)
    smoothing: str = "none"             #: none | vendor
    smooth_px: float = 1.5              #: vendor smoothing: spatial sigma, px
    smooth_noise_sigmas: float = 3.0    #: vendor smoothing: range sigma in local noise stds
    flying_mm: float = 15.0             #: vendor smoothing: flying-pixel step, mm at 0.3 m (grows with range)
    bias_shape: str = "gauss"           #: gauss | rim | cone
    bias_radii: float | None = None     #: silhouette bias / berry radius (None: per berry from the bunch, 1.5-4.5 mm)
    age: float = 0.0                    #: 0 fresh .. 1: flattened peak, larger bias
    multipath_mm: float = 0.0           #: extra range at the bottom of a crevice between berries, mm
    ir_scatter: float = 0.0             #: fraction of a berry's IR spread laterally inside it
    ir_scatter_radii: float = 0.5       #: Gaussian sigma of that spread, projected berry radii
    saturation_m: float = 0.0           #: IR saturates for a berry-bright surface nearer than this (0: never)
    saturation_invalid: bool = True     #: saturated pixels read no depth
    conf_gain: float = 1.0              #: confidence mapping: gain
    conf_offset: float = 0.0            #: confidence mapping: offset
    conf_levels: int = 0                #: confidence quantisation levels (0: the profile's own)
    ir_gain: float = 1.0                #: IR counts per unit amplitude, x the default's 3000

    def __post_init__(self):
        if self.noise_law not in NOISE_LAWS:
            raise ValueError(f"noise_law {self.noise_law!r}: one of {NOISE_LAWS}")
        if self.bias_shape not in BIAS_SHAPES:
            raise ValueError(f"bias_shape {self.bias_shape!r}: one of {BIAS_SHAPES}")
        if self.smoothing not in SMOOTHING:
            raise ValueError(f"smoothing {self.smoothing!r}: one of {SMOOTHING}")
        for k in ("noise_corr_px", "multipath_mm", "ir_scatter", "saturation_m", "age"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if not (0 <= self.age <= 1 and 0 <= self.ir_scatter <= 1):
            raise ValueError("age and ir_scatter must lie in 0..1")

    @property
    def is_default(self) -> bool:
        return dataclasses.replace(self, name="default") == SensorModel()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Named variants (the README's table). ``HELD_OUT`` ones are used only for the report.
VARIANTS: dict[str, dict] = {
    "default": {},
    "noise_low": dict(noise_ref_mm=0.5),
    "noise_high": dict(noise_ref_mm=3.0),
    "noise_range_law": dict(noise_law="range", noise_ref_mm=1.5),
    "correlated_1px": dict(noise_ref_mm=1.5, noise_corr_px=1.0),
    "correlated_2px": dict(noise_ref_mm=1.5, noise_corr_px=2.0),
    "vendor_smoothing": dict(noise_ref_mm=2.0, noise_corr_px=0.5, smoothing="vendor"),
    "bias_rim": dict(bias_shape="rim", bias_radii=0.4),
    "bias_cone_strong": dict(bias_shape="cone", bias_radii=0.6),
    "bias_weak": dict(bias_radii=0.2),
    "aged": dict(bias_radii=0.4, age=0.6),
    "ir_scatter": dict(ir_scatter=0.5, ir_scatter_radii=0.5),
    "multipath": dict(multipath_mm=3.0),
    "ir_saturation": {},                           # per profile below
    "confidence_remap": dict(conf_gain=0.8, conf_offset=-0.05, conf_levels=4, ir_gain=0.4),
    # held out: named before any tuning, used only for the robustness report
    "held_out_phone": dict(noise_ref_mm=2.5, noise_law="range", noise_corr_px=1.5, smoothing="vendor",
                           bias_shape="cone", bias_radii=0.5, conf_gain=1.2, conf_levels=16),
    "held_out_aged_translucent": dict(noise_ref_mm=1.2, noise_corr_px=0.75, bias_shape="rim", bias_radii=0.3,
                                      age=0.5, ir_scatter=0.6, ir_scatter_radii=1.0, multipath_mm=2.0,
                                      ir_gain=2.5),
}

#: per-profile values of a variant (the working ranges differ: note10 0.15-0.4 m, Azure NFOV 0.5-0.75 m)
PROFILE_VALUES: dict[tuple[str, str], dict] = {
    ("ir_saturation", "note10"): dict(saturation_m=0.16),
    ("ir_saturation", "azure_kinect"): dict(saturation_m=0.50),
    ("held_out_aged_translucent", "note10"): dict(saturation_m=0.18),
    ("held_out_aged_translucent", "azure_kinect"): dict(saturation_m=0.53),
}

HELD_OUT = ("held_out_phone", "held_out_aged_translucent")

def sensor_variant(name: str, profile: str, depth_mode: str = "NFOV_UNBINNED") -> SensorModel:
    """The named variant for ``profile`` (``ValueError`` naming the known ones otherwise)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown sensor variant {name!r}; known: {', '.join(VARIANTS)}")
    kw = {**VARIANTS[name], **PROFILE_VALUES.get((name, profile), {})}
    if "saturation_m" in kw:   # set for NFOV's working range: the mode's own scales with it
        kw["saturation_m"] *= range_scale(profile, depth_mode)
    return SensorModel(name=name, **kw)


#: the documented ranges :func:`random_sensor` draws from
RANDOM_RANGES = {
    "noise_ref_mm": (0.5, 3.0), "noise_law": NOISE_LAWS, "noise_corr_px": (0.0, 2.0), "smoothing": SMOOTHING,
    "bias_shape": BIAS_SHAPES, "bias_radii": (0.2, 0.6), "age": (0.0, 0.6), "multipath_mm": (0.0, 3.0),
    "ir_scatter": (0.0, 0.6), "ir_scatter_radii": (0.3, 1.0), "saturation (share of frames)": 0.3,
    "conf_gain": (0.7, 1.3), "conf_offset": (-0.1, 0.1), "conf_levels": (0, 4, 16, 256), "ir_gain": (0.3, 3.0),
}


def random_sensor(rng: np.random.Generator, profile: str, depth_mode: str = "NFOV_UNBINNED") -> SensorModel:
    """A sensor drawn from :data:`RANDOM_RANGES` (uniform; choices equally likely)."""
    R = RANDOM_RANGES
    u = lambda k: float(rng.uniform(*R[k]))  # noqa: E731
    c = lambda k: R[k][int(rng.integers(len(R[k])))]  # noqa: E731
    near = np.multiply({"note10": (0.17, 0.25), "azure_kinect": (0.52, 0.6)}[profile], range_scale(profile, depth_mode))
    return SensorModel(
        name="random", noise_ref_mm=u("noise_ref_mm"), noise_law=c("noise_law"),
        noise_corr_px=u("noise_corr_px") if rng.random() < 0.7 else 0.0, smoothing=c("smoothing"),
        bias_shape=c("bias_shape"), bias_radii=u("bias_radii"), age=u("age"), multipath_mm=u("multipath_mm"),
        ir_scatter=u("ir_scatter"), ir_scatter_radii=u("ir_scatter_radii"),
        saturation_m=float(rng.uniform(*near)) if rng.random() < R["saturation (share of frames)"] else 0.0,
        conf_gain=u("conf_gain"), conf_offset=u("conf_offset"), conf_levels=int(c("conf_levels")),
        ir_gain=u("ir_gain"))


# ------------------------------------------------------------------------------ the effects
def berry_bias(rho: np.ndarray, h: np.ndarray, w: np.ndarray, radius: np.ndarray, s: SensorModel) -> np.ndarray:
    """Range bias (m) of berry pixels: ``rho`` angular distance from the apex ray / angular
    radius, ``h`` the berry's own silhouette bias (m), ``w`` its Gaussian width, ``radius`` (m)."""
    if s.bias_radii is not None:
        # the berry's own spread around the default's mean bias (3 mm) carried over to the variant
        h = s.bias_radii * radius * (h / 3e-3)
    if s.bias_shape == "gauss":
        shape = 1.0 - np.exp(-rho ** 2 / (2.0 * w ** 2))
    elif s.bias_shape == "rim":
        shape = np.clip(rho, 0, 1) ** 4
    else:
        shape = np.clip(rho, 0, 1)
    if s.age == 0:
        return h * shape
    return h * (1.0 + s.age) * (s.age + (1.0 - s.age) * shape)


def multipath_bias(z: np.ndarray, berry: np.ndarray, r_px: float, radius_m: float, gain_m: float) -> np.ndarray:
    """(H, W) extra range (m) in the crevices between berries: where a berry pixel lies behind
    the mean berry surface around it (window ~ 2 berry radii), ``gain_m`` at one radius deep."""
    if gain_m <= 0 or not berry.any():
        return np.zeros(z.shape)
    zf = np.where(berry, z, 0.0).astype(np.float32)
    wt = berry.astype(np.float32)
    k = int(max(3, round(2 * r_px))) | 1
    mean = cv2.blur(zf, (k, k)) / np.maximum(cv2.blur(wt, (k, k)), 1e-6)
    depth_in = np.clip((z - mean) / radius_m, 0.0, 1.0)
    return np.where(berry, gain_m * depth_in, 0.0)


def correlated_normal(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Standard normal field of ``shape`` correlated over a Gaussian of ``sigma_px`` (unit std per pixel)."""
    n = rng.standard_normal(shape)
    if sigma_px <= 0:
        return n
    r = int(np.ceil(4 * sigma_px))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_px) ** 2)
    k /= np.sqrt(np.sum(k ** 2))            # separable: the 2-D kernel has unit energy
    return cv2.sepFilter2D(n.astype(np.float32), -1, k.astype(np.float32), k.astype(np.float32),
                           borderType=cv2.BORDER_REFLECT).astype(np.float64)


def vendor_smooth(z: np.ndarray, valid: np.ndarray, std: np.ndarray, s: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Edge-preserving smoothing and flying-pixel removal of a z map (m): returns (z, valid)."""
    H, W = z.shape
    r = int(np.ceil(2 * s.smooth_px))
    zp = np.pad(np.where(valid, z, 0.0), r)
    vp = np.pad(valid, r)
    num = np.zeros((H, W))
    den = np.zeros((H, W))
    rs = np.maximum(s.smooth_noise_sigmas * std, 1e-4)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ws = np.exp(-0.5 * (dx * dx + dy * dy) / s.smooth_px ** 2)
            zn = zp[r + dy:r + dy + H, r + dx:r + dx + W]
            vn = vp[r + dy:r + dy + H, r + dx:r + dx + W]
            wgt = ws * vn * np.exp(-0.5 * ((zn - z) / rs) ** 2)
            num += wgt * zn
            den += wgt
    out = np.where(valid & (den > 0), num / np.maximum(den, 1e-12), z)
    # flying pixels: a neighbour nearer and one farther, both by more than the step
    step = s.flying_mm * 1e-3 * (np.where(valid, z, 0.3) / 0.3)
    zz = np.where(valid, out, np.nan)
    zp = np.pad(zz, 1, constant_values=np.nan)
    nb = np.stack([zp[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                   if dy or dx])
    with np.errstate(invalid="ignore"):
        nearer = np.any(nb < zz - step, axis=0)
        farther = np.any(nb > zz + step, axis=0)
    return out, valid & ~(nearer & farther)


def ir_scatter(A: np.ndarray, pix_ids: np.ndarray, n_berries: int, r_px: np.ndarray, s: SensorModel) -> np.ndarray:
    """Amplitude (H, W) with a fraction ``s.ir_scatter`` of each berry's light re-spread inside it
    over a Gaussian of ``s.ir_scatter_radii`` x its projected radius ``r_px`` (n_berries,), energy kept."""
    if s.ir_scatter <= 0:
        return A
    out = A.copy()
    H, W = A.shape
    ids = np.unique(pix_ids[(pix_ids >= 0) & (pix_ids < n_berries)])
    if ids.size == 0:
        return out
    ys, xs = np.nonzero((pix_ids >= 0) & (pix_ids < n_berries))
    lab = pix_ids[ys, xs]
    order = np.argsort(lab, kind="stable")
    lab, ys, xs = lab[order], ys[order], xs[order]
    starts = np.searchsorted(lab, ids)
    ends = np.searchsorted(lab, ids, side="right")
    for b, a0, a1 in zip(ids, starts, ends):
        sig = max(0.3, s.ir_scatter_radii * float(r_px[b]))
        m = int(np.ceil(3 * sig))
        y0, y1 = max(0, ys[a0:a1].min() - m), min(H, ys[a0:a1].max() + m + 1)
        x0, x1 = max(0, xs[a0:a1].min() - m), min(W, xs[a0:a1].max() + m + 1)
        mask = (pix_ids[y0:y1, x0:x1] == b)
        Ab = np.where(mask, A[y0:y1, x0:x1], 0.0).astype(np.float32)
        tot = float(Ab.sum())
        if tot <= 0:
            continue
        g = cv2.GaussianBlur(Ab, (0, 0), sig, borderType=cv2.BORDER_CONSTANT) * mask
        gs = float(g.sum())
        if gs <= 0:
            continue
        crop = out[y0:y1, x0:x1]
        crop[mask] = ((1.0 - s.ir_scatter) * Ab + s.ir_scatter * g * (tot / gs))[mask]
    return out


def saturation_amplitude(s: SensorModel) -> float:
    """Amplitude at which the IR saturates (inf: never), in :mod:`.render`'s units."""
    if s.saturation_m <= 0:
        return float("inf")
    return _SAT_ALBEDO / (s.saturation_m / 0.3) ** 2


def map_confidence(conf: np.ndarray, s: SensorModel, default_quantise) -> np.ndarray:
    """The sensor's confidence from the model's 0..1 confidence (module docstring)."""
    c = np.clip(s.conf_gain * conf + s.conf_offset, 0.0, 1.0) if (s.conf_gain != 1 or s.conf_offset) else conf
    if s.conf_levels > 1:
        n = s.conf_levels - 1
        return np.rint(c * n) / n
    return default_quantise(c) if default_quantise is not None else c
