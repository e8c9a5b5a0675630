"""Berry sizes (paper s.5): silhouette edges, Hough circles, sphere growing, and the weighing."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from grape_yield_ros.core.berries import Berries
from grape_yield_ros.core.params import PipelineParams, SizingParams
from grape_yield_ros.core.sizing import (edge_radii, grow_spheres, hough_radii, projected_radius_px,
                                         radius_from_pixels, resized, surface_and_rays, weigh_to_frame)
from grape_yield_ros.core.types import Calibration, CameraModel

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "note10_field.mcap"


def _shaded_berries(h, w, discs, background=40.0):
    """Lit spheres (Lambert: brightness = cos of the surface normal to the camera), nearest on top:
    ``discs`` [(cx, cy, r_px, depth)]."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.full((h, w), background)
    zbuf = np.full((h, w), np.inf)
    for cx, cy, r, z in discs:
        rho2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / r ** 2
        inside = (rho2 < 1) & (z < zbuf)
        img[inside] = 60 + 160 * np.sqrt(1 - rho2[inside])
        zbuf[inside] = z
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.8)


def test_edge_radii_find_the_silhouette_of_packed_berries():
    # a berry of radius 30 px between touching neighbours, one of them in front (hiding a part of it)
    discs = [(100, 100, 30, 1.0), (158, 100, 29, 1.1), (100, 157, 28, 1.1), (50, 70, 26, 0.9), (150, 150, 24, 1.0)]
    img = _shaded_berries(220, 220, discs)
    uv = np.array([[101.5, 99.0], [158, 100], [100, 157]])   # the first detection off its centre
    prior = np.array([33.0, 33.0, 33.0])                       # the prior radius: 10-20 % too large
    r, se, used = edge_radii(img, uv, prior, SizingParams())
    np.testing.assert_allclose(r, [30, 29, 28], rtol=0.03)
    assert np.all(se < 1.0) and np.all(used >= SizingParams().min_rays)
    # nothing there (a flat patch): no size
    r, _, _ = edge_radii(np.full((100, 100), 90.0, np.float32), np.array([[50.0, 50.0]]), np.array([20.0]),
                         SizingParams())
    assert np.isnan(r[0])


def test_the_edge_is_the_outermost_strong_fall_not_a_highlight_inside():
    import dataclasses

    # a berry of radius 8 px with a bright core of 5 px (a highlight): the core's fall (130 levels) is
    # steeper than the silhouette's (80), which is still more than half as steep
    yy, xx = np.mgrid[0:80, 0:80]
    d = np.hypot(xx - 40.2, yy - 39.7)
    img = cv2.GaussianBlur(np.where(d < 5.0, 250.0, np.where(d < 8.0, 120.0, 40.0)).astype(np.float32), (0, 0), 0.7)
    at = np.array([[40.2, 39.7]])
    r, _, _ = edge_radii(img, at, np.array([8.0]), SizingParams())
    assert r[0] == pytest.approx(8.0, abs=0.3)
    steepest = dataclasses.replace(SizingParams(), edge_outer_fraction=1.0)
    assert edge_radii(img, at, np.array([8.0]), steepest)[0][0] == pytest.approx(5.0, abs=0.3)


def test_hough_radii_find_a_circle_near_the_berry():
    img = _shaded_berries(200, 200, [(100, 100, 30, 1.0), (160, 100, 30, 1.1)]).clip(0, 255).astype(np.uint8)
    r = hough_radii(img, np.array([[100.0, 100.0], [10.0, 190.0]]), np.array([32.0, 32.0]), SizingParams())
    assert abs(r[0] - 30) < 3 and np.isnan(r[1])


def _calib():
    cam_c = CameraModel(4032, 3024, [[2900, 0, 2016], [0, 2900, 1512], [0, 0, 1]])
    cam_d = CameraModel(640, 480, [[480, 0, 320], [0, 480, 240], [0, 0, 1]])
    return Calibration(cam_c, cam_d, np.eye(3), np.array([-0.015, 0.0, 0.0]))


def test_pixels_and_radius_invert_each_other():
    calib = _calib()
    X = np.array([[0.0, 0.0, 0.2], [0.05, -0.03, 0.35]])
    r = np.array([0.005, 0.0085])
    px = projected_radius_px(r, X, calib)
    np.testing.assert_allclose(radius_from_pixels(px, X, calib), r, rtol=1e-9)
    assert px[0] == pytest.approx(2900 * 0.005 / (0.2 + 0.005), rel=1e-3)


def test_resized_berries_keep_their_surface_point():
    b = Berries(np.array([[0.0, 0.0, 0.207], [0.01, 0.0, 0.307]]), 0.007, np.zeros((2, 2)), 1.0, "peak")
    out = resized(b, np.array([0.005, 0.009]), np.array(["colour", "bunch"]))
    X0, _ = surface_and_rays(b.centres_m, b.radius_m)
    X1, _ = surface_and_rays(out.centres_m, out.radius_m)
    np.testing.assert_allclose(X1, X0, atol=1e-12)
    assert out.centres_m[0, 2] == pytest.approx(0.205) and out.size_source.tolist() == ["colour", "bunch"]
    assert Berries(np.zeros((1, 3)), 0.007, np.zeros((1, 2)), 1.0, "peak").size_source.tolist() == ["prior"]


def test_weighing_keeps_precise_sizes_and_pulls_poor_ones_to_the_frame():
    p = SizingParams(relative_floor=0.0, min_berries=5)
    rng = np.random.default_rng(0)
    r = 0.006 + 0.0005 * rng.standard_normal(40)
    se = np.full(40, 1e-5)
    se[:2] = 0.01                                # two that the image could hardly see
    r[:2] = [0.012, 0.003]
    out, mu, spread = weigh_to_frame(r, se, 0.007, p)
    assert mu == pytest.approx(np.median(r), abs=1e-9) and 0.0003 < spread < 0.0008
    np.testing.assert_allclose(out[2:], r[2:], atol=2e-6)
    assert np.all(np.abs(out[:2] - mu) < 1e-4)
    r[5] = np.nan                                # unmeasured: the frame's size
    assert weigh_to_frame(r, se, 0.007, p)[0][5] == pytest.approx(mu, abs=1e-4)
    # too few sizes for a frame size: the prior, measured ones kept
    out, mu, _ = weigh_to_frame(np.array([0.005, np.nan]), np.array([1e-4, np.nan]), 0.007, p)
    assert np.isnan(mu) and out.tolist() == [0.005, 0.007]


def test_sphere_growing_stops_at_the_overlap_and_at_r_max():
    p = SizingParams()
    # two berries side by side 12 mm apart at 0.3 m, and one alone
    X = np.array([[-0.006, 0.0, 0.3], [0.006, 0.0, 0.3], [0.2, 0.0, 0.3]])
    d = X / np.linalg.norm(X, axis=1, keepdims=True)
    r, at_max = grow_spheres(X, d, p)
    # eq. 12: they grow until they overlap by half their radius, 2 r - |C_i - C_k| = r / 2, and then
    # hover there (a step of both changes the overlap by 0.4 mm)
    C = X + d * r[:, None]
    gap = np.linalg.norm(C[0] - C[1])
    assert r[0] == pytest.approx(r[1]) and 2 * r[0] - gap == pytest.approx(0.5 * r[0], abs=0.7e-3)
    assert 7e-3 < r[0] < 9e-3
    assert at_max.tolist() == [False, False, True] and r[2] == pytest.approx(p.r_max_mm * 1e-3, abs=0.3e-3)


@pytest.mark.skipif(not SAMPLE.is_file(), reason="bundled sample bag missing")
def test_colour_sizes_on_the_sample_bag_beat_a_wrong_prior():
    """On the sample's simulated bunch: colour sizes from a prior 2 mm too large land near the
    truth, where the prior alone is 2 mm off."""
    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.core.pipeline import Pipeline
    from grape_yield_ros.evaluate import match_frame, size_records, summarise_sizes
    import json

    truth = json.loads(SAMPLE.with_suffix(".truth.json").read_text())
    params = PipelineParams.defaults().replace(**{"berry.prior_radius_mm": 9.0})
    pipe = Pipeline(params, detector="peaks", cloud=False)
    recs = []
    for i, frame in enumerate(FrameReader(SAMPLE)):
        res = pipe.process(frame)
        b = res.berries
        assert res.sizing.method == "colour" and set(b.size_source) <= {"colour", "bunch", "prior"}
        det = np.column_stack([b.uv_color, b.centres_m, b.radius_m * 1e3])
        m, counted, _ = match_frame(det[:, :2], truth["frames"][i], det_xyz=det[:, 2:5])
        recs.append(size_records(det, truth["frames"][i], m, counted))
        if i == 1:
            break
    z = summarise_sizes(recs, prior_mm=9.0)
    assert z["berries"] > 30
    assert z["prior_radius_mae_mm"] > 1.5
    assert z["radius_mae_mm"] < 0.6 and abs(z["radius_bias_pct"]) < 6


def test_depth_sphere_recovers_a_cap_and_sees_through_a_linear_rim_bias():
    from grape_yield_ros.core.sizing import depth_sphere_radii

    cam = CameraModel(640, 480, [[480, 0, 320], [0, 480, 240], [0, 0, 1]])
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float64)
    rng = np.random.default_rng(0)

    def scene(bias_mm):
        # a berry of radius 6 mm, apex at 0.25 m on the optical axis, in front of a wall
        R, z0 = 0.006, 0.25
        x = (xx - 320) / 480 * z0
        y = (yy - 240) / 480 * z0
        rho2 = x ** 2 + y ** 2
        cap = z0 + R - np.sqrt(np.clip(R ** 2 - rho2, 0, None))
        rho = np.sqrt(rho2) / R
        d = np.where(rho < 1, cap + bias_mm * 1e-3 * rho, z0 + 0.03)    # the rim reads long (linear)
        return (d + rng.normal(0, 0.0002, d.shape)).astype(np.float32)

    X = np.array([[0.0, 0.0, 0.25]])
    for bias in (0.0, 2.0):
        r, se = depth_sphere_radii(X, scene(bias), cam, SizingParams(), 0.007)
        assert r[0] == pytest.approx(0.006, rel=0.15) and se[0] < 0.002, (bias, r, se)
    # a flat wall is no sphere
    r, _ = depth_sphere_radii(X, np.full((480, 640), 0.25, np.float32), cam, SizingParams(), 0.007)
    assert np.isnan(r[0])


def test_ellipse_shape_sizes_an_elongated_berry_by_its_volume():
    import dataclasses

    # a lit spheroid seen side on: semi-axes 36 x 24 px in the image (the unseen one 24 px):
    # volume-equivalent radius (36 * 24^2)^(1/3) = 27.5 px, which the ellipse reads closer than the circle
    yy, xx = np.mgrid[0:160, 0:160].astype(np.float64)
    rho2 = ((xx - 80) / 36.0) ** 2 + ((yy - 80) / 24.0) ** 2
    img = cv2.GaussianBlur(np.where(rho2 < 1, 60 + 160 * np.sqrt(np.clip(1 - rho2, 0, 1)), 40.0).astype(np.float32),
                           (0, 0), 0.8)
    at, prior = np.array([[80.0, 80.0]]), np.array([30.0])
    circle = edge_radii(img, at, prior, SizingParams())[0][0]
    ellipse = edge_radii(img, at, prior, dataclasses.replace(SizingParams(), shape="ellipse"))[0][0]
    truth = (36 * 24 ** 2) ** (1 / 3)
    assert ellipse == pytest.approx(truth, rel=0.03)
    assert abs(ellipse - truth) < 0.5 * abs(circle - truth)
    # a round berry: both read its radius
    img = _shaded_berries(120, 120, [(60, 60, 25, 1.0)])
    for shape in ("circle", "ellipse"):
        r = edge_radii(img, np.array([[60.0, 60.0]]), np.array([27.0]), dataclasses.replace(SizingParams(), shape=shape))
        assert r[0][0] == pytest.approx(25.0, rel=0.03)
