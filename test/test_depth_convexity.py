"""Berry-scale convexity (core/convexity.py) and its use in the depth detector: properties that could fail.

Scenes are ray-cast analytically (spheres, planes, cylinders) into a pinhole depth camera.
"""

import numpy as np
import pytest

from grape_yield_ros.core.autoencoder import extract_submaps_scaled
from grape_yield_ros.core.convexity import block_noise, convex_berries, curvature_maps, local_noise
from grape_yield_ros.core.depth_berries import DepthBerryDetector
from grape_yield_ros.core.params import PipelineParams
from grape_yield_ros.core.peaks import significant_peaks
from grape_yield_ros.core.types import Calibration, CameraModel

H, W, F = 480, 640, 512.0
CX, CY = W / 2, H / 2
R = 0.007


def rays():
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    return (uu - CX) / F, (vv - CY) / F


def spheres(depth, centres, radii):
    """min(depth, first hit of each sphere) along the pixel rays."""
    xn, yn = rays()
    a = xn ** 2 + yn ** 2 + 1.0
    for c, r in zip(centres, radii):
        c = np.asarray(c, float)
        b = xn * c[0] + yn * c[1] + c[2]
        disc = b ** 2 - a * (c @ c - r ** 2)
        hit = disc > 0
        t = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        depth = np.minimum(depth, t)
    return depth


def cylinder_x(depth, y0, z0, r, x_range=(-1, 1)):
    """A horizontal cylinder (axis along x at height y0, depth z0, radius r)."""
    xn, yn = rays()
    # ray t*(xn, yn, 1); distance to axis in the y-z plane
    a = yn ** 2 + 1.0
    b = yn * y0 + z0
    disc = b ** 2 - a * (y0 ** 2 + z0 ** 2 - r ** 2)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
    x = np.where(hit, t, 0.0) * xn
    t = np.where(hit & (x >= x_range[0]) & (x <= x_range[1]), t, np.inf)
    return np.minimum(depth, t)


def plane(z0, tilt_x=0.0, tilt_y=0.0):
    """Depth of the plane z = z0 + tilt_x * X + tilt_y * Y along each ray."""
    xn, yn = rays()
    return z0 / (1.0 - tilt_x * xn - tilt_y * yn)


def detect(depth, **kw):
    return convex_berries(np.asarray(depth, np.float32), F, F, CX, CY, R, **kw)


def calib():
    cam = CameraModel(W, H, np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]]))
    return Calibration(cam, cam, np.eye(3), np.zeros(3))


def test_sphere_curvature_is_one_over_radius():
    z = spheres(np.full((H, W), np.inf), [(0.0, 0.0, 0.3)], [R])
    d = np.where(np.isfinite(z), z, np.nan).astype(np.float32)
    kmin, kmean, p, q, cut, kn = curvature_maps(d, F, R)
    r_px = R * F / (0.3 - R)
    vv, uu = np.mgrid[0:H, 0:W]
    inner = np.hypot(uu - CX, vv - CY) < 0.5 * r_px
    k = kmin[inner & np.isfinite(kmin)] * R
    assert k.size > 50
    assert 0.8 < np.median(k) < 1.25
    assert 0.8 < np.median(kmean[inner & np.isfinite(kmean)] * R) < 1.25


def test_partly_occluded_sphere_is_found_without_a_persistence_peak():
    # A neighbour 10 mm nearer and 10 mm to the side hides 17% of the berry; the paper's
    # persistence gives no peak near the berry's apex (its component merges into the
    # neighbour's), the convex region of the visible part still gives the berry and its centre.
    rng = np.random.default_rng(1)
    back = plane(0.5)
    hidden = (0.0, 0.0, 0.30)
    front = (0.010, 0.0, 0.29)
    z = spheres(back, [hidden, front], [R, R])
    z = (z + rng.normal(0, 0.0003, z.shape)).astype(np.float32)
    cb = detect(z)
    dist = np.linalg.norm(cb.centres_m - np.array(hidden), axis=1)
    assert len(cb) >= 2
    assert dist.min() < 0.6 * R                                # the occluded berry's centre, from its visible part
    assert np.linalg.norm(cb.centres_m - np.array(front), axis=1).min() < 0.5 * R
    # the paper's persistence peaks have no peak on the hidden berry (its apex is covered)
    pk = significant_peaks(z, 1.0)
    apex_px = np.array([F * hidden[0] / (hidden[2] - R) + CX, F * hidden[1] / (hidden[2] - R) + CY])
    r_px = R * F / hidden[2]
    near = np.hypot(pk.u - apex_px[0], pk.v - apex_px[1]) < 0.5 * r_px
    assert not near.any()


def test_flat_plane_thin_string_and_cane_give_nothing():
    rng = np.random.default_rng(2)
    z = plane(0.45, 0.2, -0.1)
    z = cylinder_x(z, -0.03, 0.35, 0.001)                 # netting string 10 cm in front of the leaf
    z = cylinder_x(z, 0.04, 0.40, 0.006)                  # a cane: convex across, straight along
    z = (z + rng.normal(0, 0.001, z.shape)).astype(np.float32)
    assert len(detect(z)) == 0
    det = DepthBerryDetector(PipelineParams.defaults(), calib(), model_path=False)
    res = det.detect_depth(z)
    assert res.n_kept == 0


def test_scale_invariance_same_scene_at_two_distances():
    rng = np.random.default_rng(3)
    offs = [(-0.016, -0.01, 0.0), (0.0, -0.01, 0.002), (0.016, -0.01, 0.001), (-0.008, 0.006, 0.0),
            (0.008, 0.006, 0.003), (0.0, 0.022, 0.001)]
    found = []
    for z0 in (0.25, 0.5):
        cen = [(x, y, z0 + dz) for x, y, dz in offs]
        z = spheres(plane(z0 + 0.2), cen, [R] * len(cen))
        z = (z + rng.normal(0, 0.0003, z.shape)).astype(np.float32)
        cb = detect(z)
        rel = cb.centres_m - np.array([0.0, 0.0, z0])
        found.append(rel)
        # every berry found once, at its centre
        d = np.linalg.norm(rel[:, None, :] - np.array(offs)[None], axis=2)
        assert len(cb) == len(offs)
        assert np.all(d.min(axis=0) < 0.5 * R)
    a, b = found
    d = np.linalg.norm(a[:, None, :] - b[None], axis=2)
    assert np.all(d.min(axis=1) < 0.5 * R)                  # the same berries at both distances


def test_local_noise_estimates_white_noise():
    rng = np.random.default_rng(4)
    z = (plane(0.4, 0.3, 0.1) + rng.normal(0, 0.002, (H, W))).astype(np.float32)
    sn = local_noise(z)
    assert 0.0017 < np.nanmedian(sn) < 0.0023


def test_block_noise_ignores_berry_shape_and_steps():
    # a grid of touching berries before a 30 mm step: the robust estimate stays near the noise,
    # the plain local RMS does not. At 0.5 m (7 px berries) most bunch pixels lie within a pixel
    # of a silhouette, and the estimate reads high there (up to ~2x: it only makes the cut more lenient).
    xn, _ = rays()
    for z0, hi in ((0.25, 1.6), (0.5, 2.0)):
        rng = np.random.default_rng(6)
        back = np.where(xn > 0, plane(z0 + 0.03), plane(z0 + 0.06))
        cen = [(x, y, z0) for x in (-0.014, 0.0, 0.014) for y in (-0.014, 0.0, 0.014)]
        z = (spheres(back, cen, [R] * len(cen)) + rng.normal(0, 0.002, (H, W))).astype(np.float32)
        bn = block_noise(z)
        assert bn.shape == z.shape and bn.dtype == np.float32
        bunch = bn[int(CY) - 15:int(CY) + 15, int(CX) - 15:int(CX) + 15]
        assert 0.0018 < np.median(bunch) < hi * 0.002
        edge = np.s_[20:80, int(CX) - 3:int(CX) + 3]                # along the step, off the berries
        assert 0.0018 < np.median(bn[edge]) < 0.0023
        assert np.median(local_noise(z)[edge]) > 0.004
    flat = (0.5 + np.random.default_rng(7).normal(0, 0.0005, (H, W))).astype(np.float32)
    assert 0.00048 < np.median(block_noise(flat)) < 0.00055
    assert np.all(block_noise(np.full((5, 7), np.nan, np.float32)) == 0)
    assert block_noise(np.zeros((0, 0), np.float32)).shape == (0, 0)


def test_noise_aware_cut_keeps_noisy_berries_whole():
    # 2 mm noise on berries at 0.5 m: without the noise term the step cut shreds them
    offs = [(-0.016, -0.01, 0.0), (0.0, -0.01, 0.002), (0.016, -0.01, 0.001), (-0.008, 0.006, 0.0),
            (0.008, 0.006, 0.003), (0.0, 0.022, 0.001)]
    found = {4.0: 0, 0.0: 0}
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        cen = [(x, y, 0.5 + dz) for x, y, dz in offs]
        z = (spheres(plane(0.7), cen, [R] * len(cen)) + rng.normal(0, 0.002, (H, W))).astype(np.float32)
        for js in found:
            cb = detect(z, jump_sigmas=js)
            if len(cb):
                d = np.linalg.norm((cb.centres_m - np.array([0.0, 0.0, 0.5]))[:, None] - np.array(offs)[None], axis=2)
                found[js] += int((d.min(axis=0) < 0.5 * R).sum())
    assert found[4.0] >= 14                      # of 18
    assert found[4.0] >= found[0.0] + 5


def test_half_hidden_berry_kept_by_its_occluder_and_a_bump_on_a_leaf_refused():
    # a leaf edge 15 mm in front hides a third of a berry: the visible sliver's convex region
    # is under convex_min_area, and the occluder keeps it
    xn, _ = rays()
    hidden = np.array([0.0, 0.0, 0.30])
    for seed in (1, 2):
        rng = np.random.default_rng(seed)
        z = spheres(plane(0.5), [hidden], [R])
        z = np.minimum(z, np.where(xn * 0.285 > 0.002, 0.285, np.inf))
        z = (z + rng.normal(0, 0.0003, z.shape)).astype(np.float32)
        cb = detect(z)
        assert len(cb) == 1 and np.linalg.norm(cb.centres_m[0] - hidden) < 0.7 * R
        assert cb.area_ratio[0] < 0.08
        assert len(detect(z, min_area_occluded=10.0)) == 0      # without the rule: missed
    # a 1 mm convex bump on an open leaf makes a region of that size too, with nothing in front
    rng = np.random.default_rng(1)
    z = spheres(plane(0.30), [(0.0, 0.0, 0.30 + R - 0.001)], [R])
    z = (z + rng.normal(0, 0.0003, z.shape)).astype(np.float32)
    assert len(detect(z)) == 0
    cb = detect(z, occluded_fraction=0.0)
    assert len(cb) == 1 and 0.02 <= cb.area_ratio[0] < 0.08


def test_detector_both_keeps_berry_peaks_and_refuses_leaf_peaks():
    rng = np.random.default_rng(5)
    # a wavy leaf (persistence finds its undulations: peaks of ~8 mm) plus three berries
    xn, yn = rays()
    leaf = plane(0.45) + 0.004 * np.sin(xn * 0.45 / 0.012) * np.cos(yn * 0.45 / 0.015)
    cen = [(-0.015, 0.0, 0.30), (0.0, 0.0, 0.30), (0.015, 0.0, 0.30)]
    z = spheres(leaf, cen, [R] * 3)
    z = (z + rng.normal(0, 0.0004, z.shape)).astype(np.float32)
    p = PipelineParams.defaults().replace(**{"peaks.method": "both"})
    det = DepthBerryDetector(p, calib(), model_path=False)
    both = det.detect_depth(z)
    pers = DepthBerryDetector(p.replace(**{"peaks.method": "persistence"}), calib(), model_path=False).detect_depth(z)
    assert pers.n_kept > 3                                       # leaf undulations pass the paper's filters
    k = both.take(both.kept)
    assert len(k) == 3
    from grape_yield_ros.core.berries import centres_from_surface_points
    c = centres_from_surface_points(k.points_d, R)
    d = np.linalg.norm(c[:, None, :] - np.array(cen)[None], axis=2)
    assert np.all(d.min(axis=0) < 0.5 * R)
    assert set(both.reason[~both.kept]) <= {"flat", "edge", "dup", "cap"}


def test_scaled_submaps_same_berry_two_distances():
    out = []
    for z0 in (0.25, 0.5):
        z = spheres(plane(z0 + 0.1), [(0.0, 0.0, z0)], [R]).astype(np.float32)
        u, v = np.array([CX]), np.array([CY])
        x = extract_submaps_scaled(z, u, v, np.array([z[int(CY), int(CX)]]), F, R, 2.0, 2.86)
        assert x.shape == (1, 1, 32, 32) and x.dtype == np.float32
        out.append(x[0, 0])
    flat = extract_submaps_scaled(plane(0.3).astype(np.float32), [CX], [CY], [0.3], F, R, 2.0, 2.86)[0, 0]
    same = np.mean(np.abs(out[0] - out[1]))       # nearest sampling of a 14 px window at 0.5 m
    assert same < 0.06
    assert same < 0.2 * np.mean(np.abs(out[0] - flat))
    empty = extract_submaps_scaled(np.zeros((H, W), np.float32), [], [], [], F, R)
    assert empty.shape == (0, 1, 32, 32)


def test_empty_and_invalid_maps():
    cb = detect(np.full((H, W), np.nan, np.float32))
    assert len(cb) == 0 and cb.centres_m.shape == (0, 3)
    cb = detect(np.zeros((0, 0), np.float32))
    assert len(cb) == 0
    det = DepthBerryDetector(PipelineParams.defaults(), calib(), model_path=False)
    res = det.detect_depth(np.full((H, W), np.nan, np.float32))
    assert len(res) == 0 and res.points_d.shape == (0, 3)


@pytest.mark.parametrize("method", ["persistence", "convexity", "both"])
def test_methods_find_visible_berries(method):
    cen = [(-0.01, 0.0, 0.3), (0.01, 0.0, 0.3)]
    z = spheres(plane(0.5), cen, [R, R]).astype(np.float32)
    p = PipelineParams.defaults().replace(**{"peaks.method": method})
    res = DepthBerryDetector(p, calib(), model_path=False).detect_depth(z)
    assert res.n_kept == 2


# --------------------------------------------------------------------------- the fast paths against plain references


def _holey_map(seed=0, shape=(60, 80)):
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    d = 0.4 + 0.0004 * uu + 0.01 * np.sin(vv / 7.0) + rng.normal(0, 0.001, shape)
    d[rng.random(shape) < 0.15] = np.nan
    d[10:25, 30:45] = np.nan                       # a hole with edges
    return d.astype(np.float32)


def test_local_noise_matches_brute_force_nan_window_means():
    d = _holey_map()
    Hs, Ws = d.shape

    def nanbox(a, w):
        r = w // 2
        out = np.full(a.shape, np.nan)
        for y in range(Hs):
            for x in range(Ws):
                if np.isfinite(a[y, x]):
                    out[y, x] = np.nanmean(a[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1])
        return out

    ref = np.sqrt(9.0 / 8.0 * nanbox((d - nanbox(d, 3)) ** 2, 7))
    got = local_noise(d)
    assert np.array_equal(np.isfinite(got), np.isfinite(d))
    np.testing.assert_allclose(got[np.isfinite(d)], ref[np.isfinite(d)], rtol=1e-4, atol=1e-7)


def test_nan_smooth_need_mask_gives_the_full_maps_values_there_and_nan_elsewhere():
    from grape_yield_ros.core.convexity import nan_smooth

    d = _holey_map(1)
    full = nan_smooth(d, 2.0)
    need = (np.random.default_rng(2).random(d.shape) < 0.3).astype(np.uint8)
    part = nan_smooth(d, 2.0, need=need)
    sel = need.astype(bool)
    assert np.array_equal(part[sel], full[sel], equal_nan=True)
    assert np.all(np.isnan(part[~sel]))
    assert np.isfinite(full[sel]).sum() > 0.5 * sel.sum()


def test_detector_smoothed_depth_is_made_on_demand_and_equals_the_box_mean():
    from grape_yield_ros.core.depth_filter import smooth_depth

    cam = CameraModel(W, H, np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]]))
    calib = Calibration(cam, cam, np.eye(3), np.zeros(3))
    d = spheres(np.full((H, W), 0.5), [(0.0, 0.0, 0.3)], [R]).astype(np.float32)
    det = DepthBerryDetector(PipelineParams.defaults(), calib, model_path=False)
    res = det.detect_depth(d)
    assert res.n_kept >= 1
    ref = smooth_depth(res.filtered_depth, det.params.peaks.smooth_px)
    assert np.array_equal(res.smoothed_depth, ref, equal_nan=True)
    assert np.array_equal(res.take(res.kept).smoothed_depth, ref, equal_nan=True)


def test_convexity_works_in_a_forked_child():
    """The worker thread does not survive a fork: a child must make its own (else it hangs)."""
    import multiprocessing as mp

    d = spheres(np.full((H, W), 0.5), [(0.0, 0.0, 0.3)], [R]).astype(np.float32)[180:300, 240:400]
    convex_berries(d, F, F, 80, 60, R)                      # the parent's worker thread exists now
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=lambda: q.put(len(convex_berries(d, F, F, 80, 60, R))))
    p.start()
    p.join(60)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive and p.exitcode == 0
    assert q.get(timeout=5) == len(convex_berries(d, F, F, 80, 60, R)) >= 1


def test_no_berries_looked_for_below_the_resolvable_radius():
    # even noise-free, an isolated 7 mm sphere under ~5.5 px radius is not resolved by the
    # curvature at the smallest smoothing; at 6 px it is found. Farther out a noisy leaf only
    # gives noise blobs: convex_min_radius_px (4.5) keeps them out.
    for rpx in (6.0, 7.0):
        zc = R * F / rpx
        z = spheres(plane(zc + 0.1), [(0.0, 0.0, zc)], [R]).astype(np.float32)
        assert len(detect(z, min_radius_px=4.5)) == 1
    blobs = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        z = (plane(0.9, 0.2, -0.1) + rng.normal(0, 0.004, (H, W))).astype(np.float32)     # r_px = 4.0
        blobs += len(detect(z, min_radius_px=0.0))
        assert len(detect(z, min_radius_px=4.5)) == 0
    assert blobs >= 3
    p = PipelineParams.defaults()
    assert p.peaks.convex_min_radius_px == 4.5


def test_immerkaer_block_noise_and_correlation_ratio_match_brute_force():
    from grape_yield_ros.core.convexity import IMMERKAER_Q1, correlation_ratio, immerkaer

    d = _holey_map(2, (45, 67))                 # not whole 8 px blocks
    Hs, Ws = d.shape
    k = np.array([1.0, -2.0, 1.0])

    def op(s):
        out = np.full(d.shape, np.nan)
        for y in range(s, Hs - s):
            for x in range(s, Ws - s):
                out[y, x] = abs(k @ d[y - s:y + s + 1:s, x - s:x + s + 1:s].astype(np.float64) @ k)
        return out

    for s in (1, 3):
        r, full = immerkaer(d, s)
        ref = op(s)
        assert np.array_equal(full, np.isfinite(ref))
        np.testing.assert_allclose(r[full], ref[full], rtol=1e-4, atol=1e-8)
    ref = op(1)
    q = np.full((6, 9), np.nan)
    for by in range(6):
        for bx in range(9):
            v = np.sort(ref[8 * by:8 * by + 8, 8 * bx:8 * bx + 8].ravel())
            v = v[np.isfinite(v)]
            if v.size >= 8:
                q[by, bx] = v[v.size // 4] / IMMERKAER_Q1
    got = block_noise(d)
    for by in range(6):
        for bx in range(9):
            nb = q[max(0, by - 1):by + 2, max(0, bx - 1):bx + 2]
            want = np.median(nb[np.isfinite(nb)]) if np.isfinite(nb).any() else 0.0
            np.testing.assert_allclose(got[8 * by:8 * by + 8, 8 * bx:8 * bx + 8], want, rtol=1e-4, atol=1e-9)
    r3 = op(3)
    a1, a3 = ref[3::3, 3::3].ravel(), r3[3::3, 3::3].ravel()
    sel = np.isfinite(a1) & np.isfinite(a3)
    h = int(sel.sum()) // 2
    want = np.mean(np.sort(a3[sel])[:h]) / np.mean(np.sort(a1[sel])[:h])
    assert correlation_ratio(d, min_samples=1) == pytest.approx(want, rel=1e-4)
    assert np.isnan(correlation_ratio(d, min_samples=int(sel.sum()) + 1))


def test_occluded_fraction_matches_a_ray_cast_count():
    from grape_yield_ros.core.convexity import _occluded_fraction

    # a sphere behind a leaf that covers its left half, and one in the open, off the axis
    c1, c2 = (0.0, 0.0, 0.30), (0.05, 0.03, 0.32)
    d = spheres(plane(0.40), [c1, c2], [R, R])
    leaf = np.zeros((H, W), bool)
    leaf[:, :int(CX)] = True
    leaf &= np.hypot(*np.mgrid[0:H, 0:W][::-1] - np.array([CX, CY])[:, None, None]) < 40
    d = np.where(leaf, np.float32(0.28), d).astype(np.float32)
    got = _occluded_fraction(d, np.array([c1, c2]), R, F, F, CX, CY, 0.5 * R, np.zeros((2, 1, 1), np.float32), False)
    xn, yn = rays()
    for c, g in zip((c1, c2), got):
        u0, v0 = F * c[0] / c[2] + CX, F * c[1] / c[2] + CY
        disk = np.hypot(*(np.mgrid[0:H, 0:W][::-1] - np.array([u0, v0])[:, None, None])) <= 0.9 * R * F / c[2]
        front = spheres(np.full((H, W), np.inf), [c], [R])
        near = np.isfinite(front) & (d < front - 0.5 * R)
        near[1:-1, 1:-1] &= near[:-2, 1:-1] & near[2:, 1:-1] & near[1:-1, :-2] & near[1:-1, 2:]
        hit = disk & np.isfinite(front)
        assert g == pytest.approx((near & hit).sum() / hit.sum(), abs=0.01)
    assert 0.35 < got[0] < 0.5 and got[1] == 0.0              # the left half, less its edge column


def test_work_handed_to_the_worker_from_the_worker_itself_runs_inline():
    # the depth stage's helpers hand halves of their work to the shared worker thread; called on
    # that thread (a stage run from it), waiting on its own queue would hang for ever
    import threading

    from grape_yield_ros.core.convexity import worker_pool

    def where():
        return threading.current_thread().name

    def nested():
        return where(), worker_pool().submit(where).result(timeout=10)

    outer, inner = worker_pool().submit(nested).result(timeout=20)
    assert outer == inner != threading.current_thread().name
    d = _holey_map(4, (96, 128))
    assert np.array_equal(worker_pool().submit(block_noise, d).result(timeout=60), block_noise(d))
