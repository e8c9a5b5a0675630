"""Simulator parameters and the synthetic sensors' calibration.

These are the simulator's own knobs (not the pipeline's parameter schema in
:mod:`grape_yield_ros.core.params`). Lengths are millimetres unless a name says ``_m``.

Sensor geometry (jittered per seed so that nothing downstream can hard-code it):

* ``note10``: ToF 640x480, fx ~ 500 px (about 65 deg horizontal field of view, like the
  Note 10+ DepthVision camera); colour 4032x3024, fx ~ 3000 px (the 26 mm-equivalent main
  camera, about 68 deg); the ToF sits 1-2 cm beside the main camera, rotation < 1 deg;
  no lens distortion model (the paper makes no correction, section 2.2.1).
* ``azure_kinect``: colour 1280x720, fx ~ 608 px; depth in one of the driver's modes
  (:data:`DEPTH_MODES`): ``NFOV_UNBINNED`` 640x576, fx ~ 504 px, 75x65 deg, ranges 0.5-3.86 m;
  ``WFOV_2X2BINNED`` 512x512, fx ~ 252 px, a 120 deg circle (the corners see nothing), ranges
  0.25-2.88 m. Both are windows of one 1024x1024 sensor behind one lens, so WFOV binned is
  the NFOV camera moved by the crop offset and halved, with the same distortion coefficients.
  Both cameras carry ``rational_polynomial`` distortion as the Azure driver publishes; depth
  -> colour about 32 mm along x with a ~6 deg tilt about x (the colour camera looks slightly
  down relative to the depth camera).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.types import Calibration, CameraModel

PROFILES = ("note10", "azure_kinect")
#: the Azure Kinect's depth modes simulated (the driver's ``depth_mode`` names)
DEPTH_MODES = ("NFOV_UNBINNED", "WFOV_2X2BINNED")
#: where the NFOV unbinned window (640x576) sits on the 1024x1024 sensor, px
NFOV_OFFSET_PX = (192.0, 188.0)
#: WFOV: half the field of view, degrees (pixels beyond it see nothing)
WFOV_HALF_ANGLE_DEG = 60.0
#: where each sensor works, (profile, depth mode) -> (field/vine scene depth range m, turntable
#: distance m, checkerboard range m): the Azure Kinect's NFOV mode sees nothing nearer than 0.5 m,
#: its WFOV binned mode reaches 0.25 m at half the pixels per degree, so the rover drives about
#: twice as near
WORKING_RANGES = {
    ("note10", "NFOV_UNBINNED"): ((0.15, 0.40), 0.200, (0.25, 0.45)),
    ("azure_kinect", "NFOV_UNBINNED"): ((0.50, 0.75), 0.550, (0.55, 0.90)),
    ("azure_kinect", "WFOV_2X2BINNED"): ((0.27, 0.42), 0.320, (0.30, 0.50)),
}


def range_scale(profile: str, depth_mode: str = "NFOV_UNBINNED") -> float:
    """How near a depth mode works against the profile's NFOV one: the ratio of their nearest
    scene depths (1 for note10 and NFOV)."""
    return WORKING_RANGES[(profile, depth_mode)][0][0] / WORKING_RANGES[(profile, "NFOV_UNBINNED")][0][0]


SCENES = ("field", "lab", "vine", "checkerboard")
CULTIVARS = ("chardonnay", "red")


@dataclass(frozen=True)
class SimParams:
    """Every tunable of the simulator. Frozen; ``dataclasses.replace`` to change."""

    # --- bunches -------------------------------------------------------------------------
    berries_min: int = 40                 #: fewest berries in a bunch
    berries_max: int = 250                #: most berries in a bunch
    radius_large_mm: tuple = (6.5, 7.5)   #: "hen" berries: volume-equivalent radius range
    radius_small_mm: tuple = (4.0, 5.0)   #: "chicken" berries (millerandage)
    small_share: tuple = (0.05, 0.25)     #: share of small berries per bunch (range)
    elongation: tuple = (1.03, 1.15)      #: long semi-axis / short semi-axes
    squash: tuple = (0.04, 0.10)          #: allowed centre-distance deficit between touching berries (x sum of radii)
    withered_share: tuple = (0.0, 0.06)   #: share of withered berries per bunch
    cultivar: str = "chardonnay"          #: chardonnay | red | random

    # --- ToF depth model -----------------------------------------------------------------
    peak_height_mm: tuple = (1.5, 4.5)    #: scattering bias at a berry's silhouette (fresh berries)
    peak_width: tuple = (0.30, 0.60)      #: Gaussian width of the bias profile, x projected berry radius
    ageing_flatten: tuple = (0.7, 1.0)    #: per-bunch factor on peak heights (older bunch -> flatter peaks)
    withered_peak_factor: float = 0.3     #: peak height factor of withered berries
    noise: bool = True                    #: add range/amplitude-dependent depth noise
    noise_ref_mm: float = 0.8             #: depth noise std at reference amplitude (berry at 300 mm), no sun
    amp_ref: float = 0.5                  #: reference amplitude for noise_ref_mm
    amp_min: float = 0.008                #: no return below this amplitude (IR absorbers, far range)
    amp_noise: float = 0.004              #: amplitude noise std at A + B = 0.3
    conf_amp_half: float = 0.06           #: amplitude scale of the confidence curve (1 - exp(-A / (s * (1 + B / 0.3))))
    conf_edge_m: float = 0.012            #: in-pixel depth spread that divides confidence by e (mixed/flying pixels)
    mod_freq_mhz: float = 60.0            #: modulation frequency (phasor mixing of sub-samples)
    max_range_m: float = 4.0              #: no return beyond this range
    min_range_m: float = 0.10             #: note10: no return nearer than this
    azure_min_range_m: float = 0.40       #: azure NFOV: nearer returns saturate and are invalidated
    azure_wfov_min_range_m: float = 0.20  #: azure WFOV binned: the same, its specified 0.25 m scaled as NFOV's 0.5 m is
    azure_wfov_max_range_m: float = 2.88  #: azure WFOV binned: no return beyond this range (its specified limit)
    supersample: int = 2                  #: sub-samples per depth pixel along each axis

    # --- colour --------------------------------------------------------------------------
    jpeg_quality: int = 90                #: note10 JPEG quality
    color_noise: float = 1.5              #: colour sensor noise std, 8-bit levels
    aperture_mm: float = 1.8              #: note10 lens aperture diameter (depth of field)
    azure_aperture_mm: float = 1.0        #: azure colour lens aperture diameter

    # --- capture timing ------------------------------------------------------------------
    capture_gap_s: tuple = (2.0, 6.0)     #: note10: time between captures
    color_offset_ms: tuple = (-8.0, 8.0)  #: colour stamp offset relative to depth
    azure_rate_hz: float = 5.0            #: azure depth frame rate of the simulated recording
    azure_frames_per_scene: int = 3       #: azure field/vine: frames per stretch of vine (the rover moves on)
    orphans: int = -1                     #: unpaired messages to add; -1: one per 5 frames

    def replace(self, **kw) -> "SimParams":
        return dataclasses.replace(self, **kw)


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_calibration(profile: str, rng: np.random.Generator, depth_mode: str = "NFOV_UNBINNED") -> Calibration:
    """The synthetic device's calibration for one bag, jittered by ``rng``.

    Returns a :class:`Calibration` (``X_c = R X_d + T``, metres). ``depth_mode``: the Azure
    Kinect's (:data:`DEPTH_MODES`); the same draws of ``rng`` whatever the mode.
    """
    if depth_mode not in DEPTH_MODES:
        raise ValueError(f"unknown depth mode {depth_mode!r}")
    j = lambda s: 1.0 + rng.uniform(-s, s)  # noqa: E731
    if profile == "note10":
        fxd = 500.0 * j(0.04)
        depth = CameraModel(640, 480, [[fxd, 0, 319.5 + rng.uniform(-4, 4)],
                                       [0, fxd * j(0.003), 239.5 + rng.uniform(-4, 4)], [0, 0, 1]])
        fxc = 3000.0 * j(0.04)
        color = CameraModel(4032, 3024, [[fxc, 0, 2015.5 + rng.uniform(-25, 25)],
                                         [0, fxc * j(0.003), 1511.5 + rng.uniform(-25, 25)], [0, 0, 1]])
        R = _rot("z", rng.uniform(-0.6, 0.6)) @ _rot("y", rng.uniform(-0.6, 0.6)) @ _rot("x", rng.uniform(-0.6, 0.6))
        T = np.array([rng.uniform(-0.018, -0.010), rng.uniform(-0.004, 0.004), rng.uniform(-0.002, 0.002)])
        return Calibration(color, depth, R, T)
    if profile == "azure_kinect":
        fxd = 504.0 * j(0.01)
        Dd = np.array([0.45, -0.05, 0.0, 0.0, -0.01, 0.78, 0.05, -0.03]) * j(0.1)
        Dd[2:4] = rng.uniform(-5e-5, 5e-5, 2)
        depth = CameraModel(640, 576, [[fxd, 0, 320.0 + rng.uniform(-6, 6)],
                                       [0, fxd * j(0.002), 330.0 + rng.uniform(-6, 6)], [0, 0, 1]],
                            Dd, "rational_polynomial")
        fxc = 608.0 * j(0.01)
        Dc = np.array([0.50, -2.60, 0.0, 0.0, 1.50, 0.38, -2.42, 1.43])
        Dc = Dc * j(0.05)
        Dc[2:4] = rng.uniform(-5e-4, 5e-4, 2)
        color = CameraModel(1280, 720, [[fxc, 0, 638.0 + rng.uniform(-6, 6)],
                                        [0, fxc * j(0.002), 366.0 + rng.uniform(-6, 6)], [0, 0, 1]],
                            Dc, "rational_polynomial")
        R = _rot("x", rng.uniform(5.5, 6.5)) @ _rot("y", rng.uniform(-0.3, 0.3)) @ _rot("z", rng.uniform(-0.3, 0.3))
        T = np.array([-0.032 + rng.uniform(-0.0008, 0.0008), -0.0020 + rng.uniform(-0.0005, 0.0005),
                      0.0040 + rng.uniform(-0.0005, 0.0005)])
        if depth_mode == "WFOV_2X2BINNED":
            depth = wfov_binned(depth)
        return Calibration(color, depth, R, T)
    raise ValueError(f"unknown profile {profile!r}")


def wfov_binned(nfov: CameraModel) -> CameraModel:
    """The WFOV 2x2-binned depth camera (512x512) of the lens whose NFOV unbinned window is
    ``nfov``: the window moved back onto the full sensor, every pixel 2x2 binned."""
    K = np.array(nfov.K, float)
    ox, oy = NFOV_OFFSET_PX
    # pixel centres: full-sensor u_f = u + ox; binned u_b = (u_f + 0.5) / 2 - 0.5
    Kb = [[K[0, 0] / 2, 0, (K[0, 2] + ox + 0.5) / 2 - 0.5], [0, K[1, 1] / 2, (K[1, 2] + oy + 0.5) / 2 - 0.5], [0, 0, 1]]
    return CameraModel(512, 512, Kb, np.array(nfov.D, float), nfov.model)
