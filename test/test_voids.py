"""Berries whose centre reads no depth, saturated (core/voids.py): properties that could fail.

Scenes are ray-cast analytically into a pinhole camera; the return is the diffuse one of a light
at the camera, ``albedo * cos(incidence) / range^2``. Pixels whose return exceeds the sensor's
saturation level read no depth, as a ToF camera reports them.
"""

import numpy as np
import pytest

from grape_yield_ros.core.berries import centres_from_surface_points
from grape_yield_ros.core.depth_berries import DepthBerryDetector
from grape_yield_ros.core.params import PipelineParams
from grape_yield_ros.core.types import Calibration, CameraModel
from grape_yield_ros.core.voids import SaturatedBerries, saturated_berries, void_candidates
from raycast import cast

H, W, F = 288, 320, 505.0
CX, CY = W / 2, H / 2
R = 0.007
CAM = CameraModel(W, H, np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]]), np.zeros(5), "plumb_bob")
# three touching berries at 0.2 m (r = 17.7 px) before a leaf at 0.45 m
BERRIES = [(-0.014, 0.0, 0.2), (0.0, 0.0, 0.2), (0.014, 0.0, 0.2)]


def render(spheres, plane_z=0.45, plane_albedo=0.5, hole=None, noise_m=0.0005, seed=0):
    """(depth m float32, return float32) of spheres [(centre, radius, albedo)] before a plane;
    ``hole``: (u, v, radius px) of a disk of the plane that returns nothing (a hole in a leaf)."""
    rng = np.random.default_rng(seed)
    alb = np.full((H, W), plane_albedo)
    if hole is not None:
        vv, uu = np.mgrid[0:H, 0:W]
        alb[(uu - hole[0]) ** 2 + (vv - hole[1]) ** 2 <= hole[2] ** 2] = 0.0
    t, cos, alb, d = cast(spheres, H, W, F, CX, CY, plane_z, alb)
    z = t * d[..., 2] + rng.normal(0, noise_m, (H, W))
    amp = alb * np.clip(cos, 0, 1) / (t / 0.3) ** 2
    z[amp <= 0] = np.nan
    return z.astype(np.float32), amp.astype(np.float32)


def saturate(z, amp, level):
    """The depth with every pixel whose return exceeds ``level`` invalid, and the confidence (the
    return, clipped at the level)."""
    z = z.copy()
    z[amp > level] = np.nan
    return z, np.minimum(amp, level)


def scene(**kw):
    z, amp = render([(c, R, 0.6) for c in BERRIES], **kw)
    # saturated where cos(incidence) > 0.7 on a berry: a disk of about 0.7 radii about each centre
    return saturate(z, amp, 0.6 * 0.7 / (0.2 / 0.3) ** 2)


def found(centres, want=BERRIES):
    """Distances (found, wanted) between centres."""
    return np.linalg.norm(np.asarray(centres).reshape(-1, 1, 3) - np.asarray(want)[None], axis=2)


def test_the_scene_saturates_each_berry_at_its_centre():
    z, conf = scene()
    for c in BERRIES:
        u, v = F * c[0] / c[2] + CX, F * c[1] / c[2] + CY
        assert np.isnan(z[int(v), int(u)])
        assert np.isfinite(z[int(v), int(u + 0.9 * R * F / c[2])])   # its rim reads depth


def test_each_saturated_berry_is_found_about_its_void():
    z, conf = scene()
    sb = saturated_berries(z, F, F, CX, CY, R, confidence=conf)
    dist = found(sb.centres_m)
    assert len(sb) == 3
    assert np.all(dist.min(axis=0) < 0.3 * R)            # each berry, its centre within 0.3 R
    assert np.all(dist.min(axis=1) < 0.3 * R)            # nothing else


def test_the_detector_adds_them_once_as_saturated_and_not_without_the_option():
    z, conf = scene()
    calib = Calibration(color=CAM, depth=CAM, R=np.eye(3), T=np.zeros(3))
    p = PipelineParams.defaults()
    res = DepthBerryDetector(p, calib, model_path=False).detect_depth(z, confidence=conf)
    k = res.take(res.kept)
    c = centres_from_surface_points(k.points_d, R)
    dist = found(c)
    assert np.all(dist.min(axis=0) < 0.5 * R) and len(k) == 3     # each berry, once
    assert "saturated" in set(k.source)
    off = DepthBerryDetector(p.replace(**{"peaks.saturation_voids": False}), calib, model_path=False)
    r_off = off.detect_depth(z, confidence=conf)
    assert "saturated" not in set(r_off.source) and r_off.kept.sum() < 3


def test_a_hole_in_a_flat_leaf_is_no_berry():
    # a leaf facing the camera at 0.2 m with a berry-sized void, ringed by returns as bright as a berry's
    z, amp = render([], plane_z=0.2, plane_albedo=0.6, hole=(CX, CY, 12.0))
    z, conf = saturate(z, amp, amp[np.isfinite(z)].max())
    assert np.isnan(z[int(CY), int(CX)])
    assert len(saturated_berries(z, F, F, CX, CY, R, confidence=conf)) == 0


def test_a_void_ringed_by_weak_returns_is_no_berry_unless_the_frame_has_no_confidence():
    z, conf = scene()
    # the same depth, but the berries' returns are now the frame's weakest (a dark berry, a dropout)
    weak = conf.copy()
    on_berry = z < 0.3
    weak[on_berry] = 0.1 * conf[~on_berry & np.isfinite(z)].min()
    assert len(saturated_berries(z, F, F, CX, CY, R, confidence=weak)) == 0
    assert len(saturated_berries(z, F, F, CX, CY, R, confidence=None)) == 3


def test_netting_cells_over_a_void_are_no_berries():
    # white netting strands at 0.3 m over a background that returns nothing: every cell is an
    # enclosed void about a berry's size, ringed by bright, flat returns
    vv, uu = np.mgrid[0:H, 0:W]
    z = np.full((H, W), np.nan, np.float32)
    strand = (uu % 14 < 2) | (vv % 14 < 2)
    z[strand] = 0.3
    conf = np.where(strand, 1.0, 0.0).astype(np.float32)
    assert len(void_candidates(z, F, F, CX, CY, R, confidence=conf)) == 0


def test_merged_drops_what_is_known_and_what_a_stronger_candidate_explains():
    c = np.array([[0.0, 0.0, 0.2], [0.003, 0.0, 0.2], [0.05, 0.0, 0.2]])
    sb = SaturatedBerries(c, np.zeros((3, 2)), np.zeros((3, 13)))
    assert len(sb.merged(None, R)) == 2                              # the second is within R of the first
    kept = sb.merged(np.array([[0.05, 0.001, 0.2], [np.nan, 0, 0]]), R)
    assert np.allclose(kept.centres_m, c[:1])


@pytest.mark.parametrize("case", ["all_nan", "no_void", "empty", "one_pixel", "border_void"])
def test_bad_input_gives_an_empty_result(case):
    z, conf = scene()
    if case == "all_nan":
        z = np.full((H, W), np.nan, np.float32)
    elif case == "no_void":
        z = np.full((H, W), 0.2, np.float32)
    elif case == "empty":
        z, conf = np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32)
    elif case == "one_pixel":
        z, conf = np.full((1, 1), np.nan, np.float32), np.ones((1, 1), np.float32)
    else:                                           # the berries cut by the image's edge
        z, conf = z[:, :int(CX)], conf[:, :int(CX)]
        z = np.ascontiguousarray(z[:, -40:])
        conf = np.ascontiguousarray(conf[:, -40:])
    sb = saturated_berries(z, F, F, CX, CY, R, confidence=conf)
    assert len(sb) == 0 and sb.centres_m.shape == (0, 3)


def test_a_confidence_of_another_size_is_refused():
    z, conf = scene()
    with pytest.raises(ValueError, match="same size"):
        saturated_berries(z, F, F, CX, CY, R, confidence=conf[:10])


def test_a_gap_between_touching_berries_that_shows_no_background_is_no_berry():
    # four berries in a square, touching, before nothing that returns light: the gap between them is
    # a compact void ringed by bright berry rims, but their surface comes nearer away from it
    s = R * 1.02
    quad = [((-s, -s, 0.2), R, 0.6), ((s, -s, 0.2), R, 0.6), ((-s, s, 0.2), R, 0.6), ((s, s, 0.2), R, 0.6)]
    z, amp = render(quad, plane_albedo=0.0)
    assert np.isnan(z[int(CY), int(CX)]) and np.isfinite(z[int(CY + s * F / 0.2), int(CX + s * F / 0.2)])
    sb = saturated_berries(z, F, F, CX, CY, R, confidence=amp)
    assert len(sb) == 0
    # the same berries, saturated at their centres, are found
    zs, conf = saturate(z, amp, 0.6 * 0.7 / (0.2 / 0.3) ** 2)
    got = saturated_berries(zs, F, F, CX, CY, R, confidence=conf)
    assert len(got) == 4 and np.all(found(got.centres_m, [q[0] for q in quad]).min(axis=0) < 0.3 * R)


def test_on_a_simulated_saturating_phone_the_voids_bring_back_the_near_berries(tmp_path):
    # the simulator's ir_saturation variant (near berries' centres read no depth), seed 7 (neither a
    # tuning nor a report seed of the robustness matrix), 2 field frames, the depth stage as process runs it
    from grape_yield_ros.robustness import Job, run_job

    off = tmp_path / "off.yaml"
    off.write_text("/**:\n  ros__parameters:\n    peaks:\n      saturation_voids: false\n")
    job = Job("ir_saturation", "note10", "field", 7, 2)
    got = {k: run_job(job, str(tmp_path), p) for k, p in (("on", None), ("off", str(off)))}
    tp = {k: sum(f["tp"] for f in g["frames"]) for k, g in got.items()}
    fp = {k: sum(f["fp"] for f in g["frames"]) for k, g in got.items()}
    counted = sum(f["counted"] for f in got["on"]["frames"])
    assert counted > 40
    assert tp["on"] >= tp["off"] + 0.1 * counted        # a tenth of the counted berries or more come back
    assert fp["on"] <= fp["off"] + 1
