"""Signed distance field of the valid mask and the edge threshold (paper s.3: 7 px)."""

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from grape_yield_ros.core.params import EdgeParams
from grape_yield_ros.core.sdf import edge_mask, edge_threshold_px, inside_distance, signed_distance_field


def test_sdf_matches_exact_edt_inside_and_outside():
    rng = np.random.default_rng(0)
    d = np.full((60, 80), 0.4, np.float32)
    d[rng.random(d.shape) < 0.02] = np.nan
    d[20:40, 30:50] = np.nan
    sdf = signed_distance_field(d, EdgeParams(image_border_is_edge=True))
    inside = np.isfinite(d)
    pad = np.pad(inside, 1)
    ref_in = distance_transform_edt(pad)[1:-1, 1:-1]
    ref_out = distance_transform_edt(~inside)
    # 5x5 chamfer distance: within 2% of the exact Euclidean distance, exact for 4-neighbours
    np.testing.assert_allclose(sdf[inside], ref_in[inside], rtol=0.02, atol=1e-3)
    np.testing.assert_allclose(-sdf[~inside], ref_out[~inside], rtol=0.02, atol=1e-3)
    assert np.all(sdf[inside][ref_in[inside] == 1] == 1.0)


def test_border_option():
    inside = np.ones((21, 21), bool)
    inside[10, 10] = False
    with_border = inside_distance(inside, True)
    without = inside_distance(inside, False)
    assert with_border[0, 10] == pytest.approx(1.0)
    assert without[0, 10] == pytest.approx(10.0)
    assert (inside_distance(np.ones((5, 5), bool), False) > 5).all()
    assert inside_distance(np.ones((5, 5), bool), True)[2, 2] == pytest.approx(3.0)


def test_depth_jump_makes_an_edge():
    d = np.full((30, 30), 0.5, np.float32)
    d[:, :15] = 0.3
    assert edge_mask(d).all()
    m = edge_mask(d, depth_jump_mm=50.0)
    assert not m[:, 14].any() and not m[:, 15].any() and m[:, :14].all() and m[:, 16:].all()
    assert edge_mask(d, depth_jump_mm=250.0).all()


def test_threshold_in_mm_scales_with_depth():
    z = np.array([0.2, 0.4, np.nan])
    px = edge_threshold_px(z, 500.0, EdgeParams(min_edge_distance_mm=3.0))
    assert px[0] == pytest.approx(7.5) and px[1] == pytest.approx(3.75) and np.isinf(px[2])
    assert edge_threshold_px(z, 500.0).tolist() == [7.0, 7.0, 7.0]


@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (480, 640)])
def test_bad_inputs(shape):
    sdf = signed_distance_field(np.full(shape, np.nan, np.float32))
    assert sdf.shape == shape and (sdf <= 0).all()
    one = signed_distance_field(np.full(shape, 0.3, np.float32))
    assert one.shape == shape and (one >= 0).all()
