"""Berry-scale depth evidence for spatially correlated noise (core/depth_evidence.py).

The probe: white depth noise on a flat leaf gives no berries; the same noise correlated over
1 px must give none either. Noise fields are drawn on analytic planes and
bunches of spheres and millimetre-quantised as a 16UC1 bag stores them.
"""

import numpy as np
import pytest

from grape_yield_ros.core.depth_berries import DepthBerryDetector
from grape_yield_ros.core.convexity import correlation_ratio
from grape_yield_ros.core.depth_evidence import immerkaer_gain, noise_model, sphere_evidence, sphere_fits
from grape_yield_ros.core.params import PipelineParams
from grape_yield_ros.core.types import Calibration, CameraModel
from grape_yield_ros.sim.sensor import correlated_normal

from test_depth_convexity import CX, CY, F, H, R, W, plane, spheres


def _mm(d):
    return (np.round(d * 1000.0) / 1000.0).astype(np.float32)


def _noisy(d, sigma_mm, corr_px, seed=0):
    rng = np.random.default_rng(seed)
    return _mm(d + correlated_normal(rng, d.shape, corr_px) * sigma_mm * 1e-3)


def _bunch(z0=0.3, n=7):
    cs = []
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            x = (i + 0.5 * (j % 2)) * 2 * R * 0.97
            y = j * 2 * R * 0.97 * np.sqrt(3) / 2
            if x * x + y * y < (n * 2 * R) ** 2 * 0.5:
                cs.append((x, y, z0 + 0.002 * np.sin(i + j)))
    cs = np.array(cs)
    return spheres(plane(z0 + 0.05), cs, [R] * len(cs)), cs


def _detector(**peaks):
    cam = CameraModel(W, H, np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]]))
    params = PipelineParams.defaults().replace(**{f"peaks.{k}": v for k, v in peaks.items()})
    return DepthBerryDetector(params, Calibration(cam, cam, np.eye(3), np.zeros(3)), model_path=False)


def _kept(det, depth):
    p = det.detect_depth(depth)
    return p.take(p.kept)


def _found(det, d, cs):
    k = _kept(det, d)
    centres = k.points_d + R * k.points_d / np.linalg.norm(k.points_d, axis=1, keepdims=True)
    dist = np.linalg.norm(centres[:, None, :] - cs[None], axis=2).min(axis=1)
    return int(np.count_nonzero(dist < R)), int(np.count_nonzero(dist >= R))


def test_a_sphere_reads_relief_and_no_quadrupole_a_plane_neither():
    z = spheres(np.full((H, W), np.inf), [(0.0, 0.0, 0.3)], [R])
    d = np.where(np.isfinite(z), z, plane(0.33)).astype(np.float32)
    r = R * F / 0.3
    one = lambda dd: sphere_fits(dd, np.array([CX]), np.array([CY]), np.array([0.3]), np.array([r]), R,  # noqa
                                 0.5 * R, 1.0 * R, np.array([1]))[0]
    s = one(d)
    assert s[0] > 100 * max(abs(s[1]), abs(s[2]))        # umbilic: no quadrupolar relief
    assert s[3] > 0.9                                    # own share of the disk
    flat = one(plane(0.293, 0.2, -0.1).astype(np.float32))
    assert abs(flat[0]) < 1e-3 * s[0]


def test_correlation_ratio_tells_correlated_noise_from_white_and_from_berries():
    leaf = plane(0.4, 0.2, -0.1)
    white = correlation_ratio(_noisy(leaf, 2.0, 0.0))
    corr = correlation_ratio(_noisy(leaf, 2.0, 1.0))
    bunch, _ = _bunch(0.3)
    berries = correlation_ratio(_noisy(bunch, 1.0, 0.0))
    assert white < 1.15 and berries < 1.3, (white, berries)
    assert corr > 3.0, corr


@pytest.mark.parametrize("corr", [0.0, 1.0, 2.0])
def test_the_evidence_on_pure_noise_is_a_unit_z_score_whatever_the_correlation(corr):
    d = _noisy(plane(0.4, 0.2, -0.1), 2.0, corr, seed=3)
    model = noise_model(d, R)
    rng = np.random.default_rng(1)
    us, vs = rng.uniform(40, W - 40, 300), rng.uniform(40, H - 40, 300)
    zc = d[vs.astype(int), us.astype(int)] + R
    z = sphere_evidence(d, us, vs, zc, R, F, model, 0.5 * R, 1.0 * R)
    z = z[np.isfinite(z)]
    assert z.size > 250
    assert abs(np.mean(z)) < 0.3
    assert 0.75 < np.std(z) < 1.3, np.std(z)


@pytest.mark.parametrize("corr, lo, hi", [(0.5, 0.8, 1.4), (1.0, 0.85, 1.15), (2.0, 0.85, 1.15)])
def test_the_noise_model_reads_the_correlation_and_the_level_and_a_bunch_does_not_fool_it(corr, lo, hi):
    """On a plane and on a bunch of berries alike (the operator is blind to quadrics), the model
    recovers the noise's per-pixel std and its correlation scale (at 0.5 px less well: the
    quantisation's white part, 0.29 mm for 1 mm steps, is then hard to tell from it)."""
    bunch, _ = _bunch(0.3)
    for surface in (plane(0.3, 0.2, -0.1), bunch):
        m = noise_model(_noisy(surface, 2.0, corr, seed=7), R)
        b = m.band(0.3 + R)
        assert corr * lo < m.sigma_px[b] < corr * hi
        std = np.sqrt(m.white[b] + m.corr[b])
        want = np.sqrt(2e-3 ** 2 + 1e-6 / 12)
        assert want * 0.9 < std < want * 1.25    # the berries' rims may add a little: never less
    white = noise_model(_noisy(plane(0.3, 0.2, -0.1), 2.0, 0.0, seed=7), R)
    assert white.corr[white.band(0.3 + R)] < 0.1 * white.white[white.band(0.3 + R)]


def test_the_noise_model_holds_on_a_map_full_of_holes():
    """Where few pixels have every spacing's taps valid (a fifth of the pixels invalid: almost no
    9x9 window is whole), each spacing is read where its own taps are; the model is not lost (a
    frame without one would skip the evidence and keep the fine-scale tests' false berries)."""
    d = _noisy(plane(0.3, 0.2, -0.1), 2.0, 1.0, seed=8)
    d[np.random.default_rng(9).random(d.shape) < 0.2] = np.nan
    m = noise_model(d, R)
    assert m is not None
    b = m.band(0.3 + R)
    assert 0.85 < m.sigma_px[b] < 1.15
    assert 1.8e-3 < np.sqrt(m.white[b] + m.corr[b]) < 2.5e-3


def test_immerkaer_gain_matches_the_operator_on_correlated_noise():
    rng = np.random.default_rng(2)
    n = correlated_normal(rng, (400, 400), 1.5)
    for s in (1, 3):
        t = n[:, :-2 * s] - 2 * n[:, s:-s] + n[:, 2 * s:]
        op = t[:-2 * s] - 2 * t[s:-s] + t[2 * s:]
        assert np.var(op) / 36.0 == pytest.approx(immerkaer_gain(s, 1.5), rel=0.1)


def test_the_fits_variance_under_correlated_noise_matches_monte_carlo():
    """Column 4 of sphere_fits: the variance of beta (in white-noise units) under unit noise
    correlated over sigma px, against the spread of beta over many noise draws."""
    rng = np.random.default_rng(4)
    r, st = 9.0, 1
    us, vs = np.array([CX]), np.array([CY])
    q = sphere_fits(plane(0.3).astype(np.float32), us, vs, np.array([0.3 + R]), np.array([r]), R, 0.5 * R, R,
                    np.array([st]), np.array([1.0]))[0, 4]
    betas = [sphere_fits((plane(0.3) + 1e-3 * correlated_normal(rng, (H, W), 1.0)).astype(np.float32), us, vs,
                         np.array([0.3 + R]), np.array([r]), R, 0.5 * R, R, np.array([st]))[0, 0]
             for _ in range(300)]
    assert np.var(betas) / 1e-6 == pytest.approx(q, rel=0.2)
    assert q > 3.0                 # correlated noise: far more than white noise's 1
    assert sphere_fits(plane(0.3).astype(np.float32), us, vs, np.array([0.3 + R]), np.array([r]), R, 0.5 * R, R,
                       np.array([st]))[0, 4] == 1.0


def test_the_fit_leaves_out_an_occluder_in_front_of_the_berry_but_not_the_noise():
    """A stalk across the berry, nearer than its rim but not than its apex (the apex test keeps
    it): the fit with the noise std drops those pixels and reads the clean sphere's relief; on the
    sphere alone it drops almost nothing."""
    r = R * F / 0.3
    clean = spheres(plane(0.33), [(0.0, 0.0, 0.3)], [R]).astype(np.float32)
    yy = np.broadcast_to((np.arange(H)[:, None] - CY) / r, clean.shape)
    stalk = np.where((yy > 0.55) & (yy < 0.75), np.float32(0.3 - R + 0.001), clean).astype(np.float32)
    noise = np.random.default_rng(0).normal(0, 2e-4, clean.shape)
    one = lambda d, std: sphere_fits((d + noise).astype(np.float32), np.array([CX]), np.array([CY]),  # noqa
                                     np.array([0.3]), np.array([r]), R, 0.5 * R, R, np.array([1]), None,
                                     None if std is None else np.array([std]))[0]
    ref, kept, plain = one(clean, 2e-4), one(stalk, 2e-4), one(stalk, None)
    assert ref[3] > 0.995                                      # noise alone: (almost) nothing dropped
    assert 0.85 < kept[3] < 0.97 and plain[3] == 1.0           # the stalk's pixels dropped
    assert abs(kept[0] / ref[0] - 1) < 0.5 * abs(plain[0] / ref[0] - 1)


@pytest.mark.parametrize("z0, sigma_mm", [(0.55, 1.0), (0.55, 2.0), (0.3, 1.0), (0.3, 2.0)])
def test_correlated_noise_on_a_flat_leaf_gives_no_berries(z0, sigma_mm):
    d = _noisy(plane(z0, 0.2, -0.1), sigma_mm, 1.0, seed=5)
    assert len(_kept(_detector(), d)) <= 1
    # the probe: without the berry-scale evidence the fine-scale tests see berries
    if z0 > 0.5:
        assert len(_kept(_detector(convex_min_evidence=0.0), d)) > 50


def test_a_leaf_too_small_to_tell_the_noise_apart_still_needs_the_evidence():
    """A 45 px patch of leaf with correlated noise (the rest of the frame without depth): too few
    pixels for the correlation ratio (NaN), so nothing says the noise is white; the evidence is
    asked for, and the noise blobs the fine-scale tests see are no berries."""
    kept = seen = 0
    for seed in range(4):
        d = _noisy(plane(0.55, 0.2, -0.1), 2.0, 1.0, seed=seed)
        patch = np.full(d.shape, np.nan, np.float32)
        patch[100:145, 100:145] = d[100:145, 100:145]
        assert np.isnan(correlation_ratio(patch))
        kept += len(_kept(_detector(), patch))
        seen += len(_kept(_detector(convex_min_evidence=0.0), patch))
    assert kept <= 1 and seen >= 10, (kept, seen)


@pytest.mark.parametrize("z0, corr_px", [(0.3, 1.0), (0.3, 2.0), (0.2, 1.0)])
def test_berries_in_correlated_noise_are_found_and_nothing_else(z0, corr_px):
    """A bunch that fills its depth band: the noise must be read from the noise, not from the
    creases between its berries (which once made most of them fail the evidence)."""
    d, cs = _bunch(z0)
    found, false = _found(_detector(), _noisy(d, 1.0, corr_px, seed=2), cs)
    assert found >= (0.8 if (z0, corr_px) == (0.3, 1.0) else 0.7) * len(cs)
    assert false <= 2


def test_fragments_of_berries_broken_up_by_correlated_noise_are_kept_beside_whole_ones():
    """Correlated noise breaks some berries' convex regions into pieces below the area bar; where
    the evidence is asked for, such a fragment is kept when the evidence confirms it and a berry
    found whole lies beside it. Without a whole neighbour (radius 0) none is kept, and the whole
    ones stay exactly as without fragments (a fragment never wins a merge over a whole region)."""
    d, cs = _bunch(0.2)
    dn = _noisy(d, 1.0, 1.0, seed=2)
    with_f, off, alone = (_found(_detector(**kw), dn, cs) for kw in (
        {}, {"convex_fragment_area": 0.0}, {"convex_fragment_neighbour_radii": 0.0}))
    assert with_f[0] >= off[0] + 5, (with_f, off)
    assert with_f[1] <= 1
    assert alone == off


def test_white_noise_frames_are_left_as_the_fine_scale_tests_find_them():
    d, _ = _bunch(0.3)
    dn = _noisy(d, 1.0, 0.0, seed=4)
    a, b = _kept(_detector(), dn), _kept(_detector(convex_min_evidence=0.0), dn)
    assert len(a) >= 85
    assert np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v)


def test_sphere_fit_matches_least_squares():
    rng = np.random.default_rng(3)
    z = spheres(np.full((H, W), np.inf), [(0.0, 0.0, 0.3)], [R])
    d = np.where(np.isfinite(z), z, plane(0.33)) + rng.normal(0, 0.0005, (H, W))
    d = d.astype(np.float32)
    u0, v0, zc, r = CX + 0.3, CY - 0.2, 0.3, R * F / 0.3 * 1.1
    got = sphere_fits(d, np.array([u0]), np.array([v0]), np.array([zc]), np.array([r]), R, 0.5 * R, 1.0 * R,
                      np.array([2]))[0]
    rows, ys = [], []
    n_disk = 0
    for jy in range(-int(r / 2 + 1), int(r / 2 + 1) + 1):
        for jx in range(-int(r / 2 + 1), int(r / 2 + 1) + 1):
            x, y = int(np.floor(u0 + 0.5)) + 2 * jx, int(np.floor(v0 + 0.5)) + 2 * jy
            dx, dy = (x - u0) / r, (y - v0) / r
            rho2 = dx * dx + dy * dy
            if rho2 >= 1:
                continue
            n_disk += 1
            zz = float(d[y, x])
            if zz < zc - R - 0.5 * R or zz > zc + R:
                continue
            h = R * (1 - np.sqrt(1 - rho2))
            hr = h / rho2 if rho2 > 0 else 0.5 * R
            rows.append([1, dx, dy, h, hr * (dx * dx - dy * dy), hr * 2 * dx * dy])
            ys.append(zz - zc)
    A, y = np.array(rows), np.array(ys)
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    sd = np.sqrt(np.diag(np.linalg.inv(A.T @ A)))
    np.testing.assert_allclose(got[:3], coef[3:] / sd[3:], rtol=1e-6)
    assert got[3] == pytest.approx(len(ys) / n_disk)
    assert np.all(np.isnan(sphere_fits(d, np.array([5.0]), np.array([5.0]), np.array([zc]), np.array([r]), R,
                                       0.5 * R, 1.0 * R, np.array([2]))[0]))     # outside: too few pixels
