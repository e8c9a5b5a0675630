"""Berries as shaded domes in the active-IR image (core/ir_domes.py): properties that could fail.

Scenes are ray-cast analytically into an Azure-Kinect-like pinhole camera; the IR image is the
diffuse return of a light at the camera, ``albedo * cos(incidence) / range^2``.
"""

import numpy as np
import pytest

from grape_yield_ros.core.depth_berries import DepthBerryDetector
from grape_yield_ros.core.ir_domes import ir_domes, new_berries
from grape_yield_ros.core.params import PipelineParams
from grape_yield_ros.core.types import Calibration, CameraModel
from raycast import cast

H, W, F = 288, 320, 505.0
CX, CY = W / 2, H / 2
R = 0.007
CAM = CameraModel(W, H, np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]]), np.zeros(5), "plumb_bob")


def render(spheres, leaf_z=0.9, leaf_albedo=0.5, speckle=0.0, depth_noise=0.002, ir_noise=20.0, seed=0):
    """(depth m float32, IR uint16) of spheres [(centre, radius, albedo)] before a leaf plane;
    Gaussian depth noise (m) and IR noise (counts; a berry's dome peaks at about 500)."""
    rng = np.random.default_rng(seed)
    t, cos, alb, d = cast(spheres, H, W, F, CX, CY, leaf_z, leaf_albedo * (1 + speckle * rng.standard_normal((H, W))))
    z = t * d[..., 2] + rng.normal(0, depth_noise, (H, W))
    ir = np.clip(alb * np.clip(cos, 0, 1) / (t / 0.3) ** 2 * 3000 + rng.normal(0, ir_noise, (H, W)), 0, 65535)
    return z.astype(np.float32), ir.astype(np.uint16)


def calib():
    return Calibration(color=CAM, depth=CAM, R=np.eye(3), T=np.zeros(3))


# a bunch face at 0.55 m (r = 6.4 px): a row of three berries in front, and behind them, half
# hidden, a fourth one
FRONT = [(-0.014, 0.0, 0.55), (0.0, 0.0, 0.55), (0.014, 0.0, 0.55)]
HIDDEN = (0.007, 0.011, 0.562)


def bunch(**kw):
    return render([(c, R, 0.55) for c in FRONT] + [(HIDDEN, R, 0.55)], **kw)


def test_finds_the_berries_and_the_half_hidden_one_behind_them():
    z, ir = bunch()
    dm = ir_domes(z, ir, CAM, R)
    want = np.array(FRONT + [HIDDEN])
    dist = np.linalg.norm(dm.centres_m[:, None] - want[None], axis=2)
    assert np.all(dist.min(axis=0) < 0.5 * R)                # every berry, its centre within R / 2
    assert np.all(dist.min(axis=1) < R)                       # nothing else


def test_the_detector_adds_the_hidden_berry_that_the_depth_alone_misses():
    z, ir = bunch()
    p = PipelineParams.defaults()
    det = DepthBerryDetector(p, calib(), model_path=False)
    from grape_yield_ros.core.berries import centres_from_surface_points

    def found(res):
        k = res.take(res.kept)
        c = centres_from_surface_points(k.points_d, R)
        return np.linalg.norm(c - np.array(HIDDEN), axis=1).min() < 0.5 * R if len(c) else False, k

    hid_depth, k_depth = found(det.detect_depth(z))
    hid_both, k_both = found(det.detect_depth(z, ir=ir))
    assert not hid_depth and hid_both
    assert set(k_both.source) <= {"convexity", "ir_dome"} and "ir_dome" in set(k_both.source)
    assert len(k_both) == 4                                   # no duplicate of a berry already found
    off = DepthBerryDetector(p.replace(**{"peaks.ir_domes": False}), calib(), model_path=False)
    assert len(off.detect_depth(z, ir=ir).take(off.detect_depth(z, ir=ir).kept)) == len(k_depth)


def test_small_berries_are_found_by_the_smaller_domes():
    # three 4.5 mm berries (a small-berried bunch, or seedless ones among normal ones): at the prior
    # 7 mm radius no dome fits them; the second, smaller radius finds each
    small = [((x, 0.0, 0.55), 0.0045, 0.55) for x in (-0.012, 0.0, 0.012)]
    want = np.array([c for c, _, _ in small])
    for seed in range(3):
        z, ir = render(small, seed=seed)
        assert len(ir_domes(z, ir, CAM, R, radius_ratios=(1.0,))) == 0
        dm = ir_domes(z, ir, CAM, R)
        assert len(dm) == 3 and np.all(dm.radius_m < R)
        assert np.all(np.linalg.norm(dm.centres_m[:, None] - want[None], axis=2).min(axis=0) < 0.0045 / 2)


def test_a_known_berry_explains_its_pixels_for_the_dome_behind_it():
    # a berry at 0.56 m; over a quarter of its disk, something as bright and at its depth (no depth
    # cue to tell them apart), inside the disk of a known berry in front: with that berry known, its
    # pixels are the dome's occluder and the dome fits; without, they spoil the fit
    hidden, known = np.array([0.0, 0.0, 0.56]), np.array([-0.009, 0.0, 0.552])
    vv, uu = np.mgrid[0:H, 0:W]
    ku, kv, kr = F * known[0] / known[2] + CX, F * known[1] / known[2] + CY, F * R / known[2]
    patch = (uu - ku) ** 2 + (vv - kv) ** 2 <= kr ** 2
    for seed in range(4):
        z, ir = render([(hidden, R, 0.55)], seed=seed)
        rng = np.random.default_rng(seed)
        z = np.where(patch, 0.554 + rng.normal(0, 0.002, z.shape), z).astype(np.float32)
        ir = np.where(patch, np.median(ir[(uu - CX) ** 2 + (vv - CY) ** 2 < 9]), ir).astype(np.uint16)
        kw = dict(min_response=0.0, min_ncc=0.8)
        assert len(ir_domes(z, ir, CAM, R, **kw)) == 0
        dm = ir_domes(z, ir, CAM, R, known_m=known[None], **kw)
        assert len(dm) == 1 and np.linalg.norm(dm.centres_m[0] - hidden) < 0.5 * R and dm.ncc[0] > 0.9
        # and the known berry itself is never returned again
        assert np.linalg.norm(dm.centres_m - known, axis=1).min() > R


def test_a_speckled_leaf_netting_and_a_cane_are_no_domes():
    # a leaf at berry range, its albedo speckled 20 %; a netting of 1.5 mm strings; a 6 mm cane
    z, ir = render([], leaf_z=0.55, speckle=0.2, seed=3)
    vv, uu = np.mgrid[0:H, 0:W]
    z2, ir2 = render([], leaf_z=0.9, seed=4)
    net = ((uu % 25) < 1) | ((vv % 25) < 1)
    z2 = np.where(net, z2 - 0.3, np.nan).astype(np.float32)    # strings 0.6 m away, nothing valid behind
    cane = [((x, -0.02, 0.55), 0.003, 0.5) for x in np.arange(-0.05, 0.05, 0.0015)]
    z3, ir3 = render(cane, leaf_z=0.9, seed=5)
    for zz, ii in ((z, ir), (z2, ir2), (z3, ir3)):
        assert len(ir_domes(zz, ii, CAM, R)) == 0


def test_a_cane_lit_more_steeply_is_a_ridge_not_a_row_of_domes(monkeypatch):
    # a 5 mm cane whose IR falls off as cos^2 (a narrower highlight than Lambert's): along it the
    # dome correlates well, but a ridge through the same pixels correlates better
    from grape_yield_ros.core import ir_domes as M

    cane = [((x, -0.02, 0.55), 0.005, 0.5) for x in np.arange(-0.08, 0.08, 0.001)]
    found = []
    for seed in range(3):
        z, ir = render(cane, leaf_z=0.9, seed=seed)
        sq = (ir.astype(np.float64) ** 2 / ir.max() * 4).astype(np.uint16)
        assert len(ir_domes(z, sq, CAM, R)) == 0
        with monkeypatch.context() as m:
            m.setattr(M, "MIN_OVER_RIDGE", -np.inf)
            found.append(len(ir_domes(z, sq, CAM, R)))
    assert sum(found) >= 2                                   # without the ridge test: domes on it


def test_blobs_of_a_leafs_texture_are_not_berries(monkeypatch):
    # a leaf at berry range whose IR is a texture of 2 px blobs (+-30 %): dome-like blobs by the
    # hundred, but none with a dark silhouette, a sphere's relief or a step at its edge
    import cv2

    from grape_yield_ros.core import ir_domes as M

    z, _ = render([], leaf_z=0.55, seed=0)
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.normal(0, 1, z.shape).astype(np.float32), (0, 0), 2.0)
    ir = (2000 + 600 * tex / tex.std()).clip(0, 65535).astype(np.uint16)
    assert len(ir_domes(z, ir, CAM, R)) <= 10
    with monkeypatch.context() as m:
        m.setattr(M, "SPHERE_RIM", np.inf)
        assert len(ir_domes(z, ir, CAM, R)) > 100
    # the bunch's berries show it: all still found
    zb, irb = bunch()
    assert len(ir_domes(zb, irb, CAM, R)) == 4


def test_an_ir_image_of_pure_noise_gives_no_domes_on_real_frames(monkeypatch):
    # the Azure sample bag's depth with its IR replaced by white noise: chance domes among the
    # thousands of candidates are refused by their contrast against the IR noise
    from pathlib import Path

    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.core import ir_domes as M
    from grape_yield_ros.core.depth_filter import filter_frame
    from grape_yield_ros.core.params import profile_defaults

    bag = Path(__file__).resolve().parents[1] / "bags" / "azure_kinect_field.mcap"
    p = profile_defaults("azure_kinect")
    rng = np.random.default_rng(0)
    n, n_off = 0, 0
    for f in FrameReader(bag):
        d, cam = filter_frame(f, p.depth_filter), f.calibration.depth
        noise = rng.integers(500, 4000, f.ir.shape).astype(np.uint16)
        n += len(ir_domes(d, noise, cam, R))
        with monkeypatch.context() as m:
            m.setattr(M, "MIN_CONTRAST", 0.0)
            n_off += len(ir_domes(d, noise, cam, R))
    assert n == 0 and n_off >= 1


def test_no_absolute_amplitude_matters():
    z, ir = bunch(seed=7)
    a = ir_domes(z, ir, CAM, R)
    b = ir_domes(z, (ir.astype(np.float64) * 7).astype(np.float32), CAM, R)
    assert len(a) == len(b) == 4
    np.testing.assert_allclose(a.centres_m, b.centres_m, atol=1e-6)


def test_new_berries_takes_only_centres_not_yet_explained():
    have = np.array([[0.0, 0.0, 0.5], [np.nan, np.nan, np.nan]])
    c = np.array([[0.0, 0.0, 0.503], [0.02, 0.0, 0.5], [0.021, 0.0, 0.5], [np.nan, np.nan, np.nan]])
    assert new_berries(c, have, R).tolist() == [1]
    assert new_berries(c[:2], np.zeros((0, 3)), R).tolist() == [0, 1]


@pytest.mark.parametrize("case", ["nan", "zero_ir", "tiny", "constant", "noise"])
def test_bad_input_gives_an_empty_or_sane_result(case):
    z, ir = bunch()
    if case == "nan":
        z = np.full_like(z, np.nan)
    elif case == "zero_ir":
        ir = np.zeros_like(ir)
    elif case == "tiny":
        z, ir = z[:1, :1], ir[:1, :1]
    elif case == "constant":
        z, ir = np.full_like(z, 0.6), np.full_like(ir, 1000)
    elif case == "noise":
        rng = np.random.default_rng(0)
        z = rng.uniform(0.5, 0.7, z.shape).astype(np.float32)
        ir = rng.integers(0, 65535, ir.shape).astype(np.uint16)
    dm = ir_domes(z, ir, CAM, R)
    assert len(dm) == 0
    with pytest.raises(ValueError, match="same size"):
        ir_domes(z, ir[:, :-1] if ir.shape[1] > 1 else np.zeros((2, 2)), CAM, R)


@pytest.mark.parametrize("share", [0.0, 0.3, 0.5])
def test_ir_scattered_inside_the_berries_still_gives_every_fully_visible_dome(share):
    """Grapes are translucent in the NIR: part of each berry's light leaves it elsewhere on its
    surface (sim/sensor.py ir_scatter: a share of it spread over half a radius, inside the berry).
    The dome is flatter and its rim brighter; the twelve fully visible berries are still found."""
    from grape_yield_ros.sim.sensor import SensorModel, ir_scatter

    cs = [(x, y, 0.55) for x in (-0.021, -0.007, 0.007, 0.021) for y in (-0.014, 0.0, 0.014)]
    z, ir = render([(c, R, 0.55) for c in cs])
    vv, uu = np.mgrid[0:H, 0:W]
    ids = np.full((H, W), -1)
    r_px = R * F / 0.55
    for i, c in enumerate(cs):
        ids[np.hypot(uu - (F * c[0] / c[2] + CX), vv - (F * c[1] / c[2] + CY)) < r_px] = i
    a = ir_scatter(ir.astype(np.float64), ids, len(cs), np.full(len(cs), r_px),
                   SensorModel(ir_scatter=share, ir_scatter_radii=0.5))
    if share:
        m = ids >= 0
        assert np.std(a[m]) < np.std(ir[m].astype(np.float64))      # the domes are flatter
    dm = ir_domes(z, np.clip(a, 0, 65535).astype(np.uint16), CAM, R)
    assert len(dm) == 12
    uv = np.array([(F * c[0] / c[2] + CX, F * c[1] / c[2] + CY) for c in cs])
    assert np.all(np.linalg.norm(dm.uv[:, None] - uv[None], axis=2).min(axis=1) < 0.5 * r_px)


def test_frame_noise_values_are_immerkaers_where_all_taps_are_valid():
    from grape_yield_ros.core.convexity import immerkaer
    from grape_yield_ros.core.ir_domes import _immerkaer_full

    rng = np.random.default_rng(1)
    for shape in ((48, 64), (3, 3), (2, 5), (10, 1)):
        a = rng.normal(size=shape).astype(np.float32)
        a[rng.random(shape) < 0.2] = np.nan
        r, full = immerkaer(a)
        assert np.array_equal(_immerkaer_full(a), r[full])
