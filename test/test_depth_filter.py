"""Confidence / range filter of the depth (paper s.3) and the Azure IR confidence mapping."""

import numpy as np
import pytest

from grape_yield_ros.core.depth_filter import confidence_from_ir, filter_depth, filter_frame
from grape_yield_ros.core.params import DepthFilterParams
from grape_yield_ros.core.types import Calibration, CameraModel, Frame
from grape_yield_ros.errors import ParameterError


def test_confidence_threshold_half_is_inclusive_and_invalid_stays_invalid():
    d = np.array([[0.3, 0.4, np.nan, 0.0], [0.5, -1.0, np.inf, 0.6]], np.float32)
    c = np.array([[0.5, 0.49, 1.0, 1.0], [1.0, 1.0, 1.0, np.nan]], np.float32)
    out = filter_depth(d, c)
    expect = np.array([[0.3, np.nan, np.nan, np.nan], [0.5, np.nan, np.nan, np.nan]], np.float32)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(expect))
    assert out[0, 0] == np.float32(0.3) and out.dtype == np.float32
    assert d[0, 1] == np.float32(0.4)  # input untouched


def test_range_limits_and_no_confidence():
    d = np.array([[0.1, 0.25, 0.35]], np.float32)
    out = filter_depth(d, None, DepthFilterParams(max_depth_m=0.3, min_depth_m=0.2))
    assert np.isnan(out[0, 0]) and out[0, 1] == np.float32(0.25) and np.isnan(out[0, 2])
    np.testing.assert_array_equal(filter_depth(d, None), d)


def test_ir_mapping_relative_to_the_frames_own_level():
    rng = np.random.default_rng(0)
    ir = rng.uniform(0, 400, (48, 64)).astype(np.uint16)
    d = np.full(ir.shape, 0.6, np.float32)
    d[:, :8] = np.nan                              # no return: not part of the reference
    c1 = confidence_from_ir(ir, DepthFilterParams(), d)
    c2 = confidence_from_ir((ir.astype(np.float64) * 7).astype(np.uint16), DepthFilterParams(), d)
    np.testing.assert_allclose(c1, c2, atol=0.01)    # a gain does not matter
    ref = np.percentile(ir[:, 8:], 95)
    keep = filter_depth(d, c1)
    assert np.all(np.isfinite(keep[:, 8:][ir[:, 8:] >= 0.31 * ref]))
    assert np.all(np.isnan(keep[:, 8:][ir[:, 8:] <= 0.28 * ref]))
    assert not confidence_from_ir(np.zeros((4, 4), np.uint16), DepthFilterParams(), None).any()


def test_ir_mapping_linear_ramp_and_threshold_at_100_counts():
    ir = np.array([[0, 20, 100, 99, 180, 60000]], np.uint16)
    c = confidence_from_ir(ir, DepthFilterParams(ir_reference_percentile=0.0))
    np.testing.assert_allclose(c[0], [0.0, 0.0, 0.5, 79 / 160, 1.0, 1.0], atol=1e-6)
    d = np.full(ir.shape, 0.5, np.float32)
    out = filter_depth(d, c)
    assert np.isnan(out).tolist() == [[True, True, False, True, False, False]]
    with pytest.raises(ParameterError):
        confidence_from_ir(ir, DepthFilterParams(ir_reference_percentile=0.0, ir_zero_confidence=200.0,
                                                 ir_full_confidence=100.0))
    with pytest.raises(ParameterError):
        confidence_from_ir(ir, DepthFilterParams(ir_zero_fraction=0.5, ir_full_fraction=0.4))


def _calib():
    cam = CameraModel(4, 3, np.array([[3.0, 0, 2], [0, 3.0, 1.5], [0, 0, 1]]))
    return Calibration(cam, cam)


def test_frame_uses_confidence_then_ir():
    d = np.full((3, 4), 0.4, np.float32)
    conf = np.zeros((3, 4), np.float32)
    conf[0, 0] = 1.0
    f = Frame(0, 0, d, _calib(), confidence=conf)
    assert np.count_nonzero(np.isfinite(filter_frame(f))) == 1
    ir = np.full((3, 4), 150, np.uint16)
    ir[1, 1] = 10
    g = Frame(0, 0, d, _calib(), ir=ir)
    out = filter_frame(g)
    assert np.isnan(out[1, 1]) and np.count_nonzero(np.isfinite(out)) == 11
    h = Frame(0, 0, d, _calib())
    assert np.isfinite(filter_frame(h)).all()


@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (480, 640)])
def test_bad_inputs(shape):
    d = np.full(shape, np.nan, np.float32)
    assert np.isnan(filter_depth(d, np.zeros(shape, np.float32))).all()
    z = np.full(shape, 0.3, np.float32)
    assert np.isnan(filter_depth(z, np.zeros(shape, np.float32))).all()  # zero confidence drops all
    with pytest.raises(ValueError):
        filter_depth(np.zeros((2, 2), np.float32), np.zeros((3, 3), np.float32))
