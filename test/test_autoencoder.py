"""Peak autoencoder: sub-map normalisation, ONNX runtime (no torch), training + export (torch)."""

import importlib.util

import cv2
import numpy as np
import pytest

from grape_yield_ros.core.autoencoder import (DEFAULT_MODEL, PeakAutoencoder, extract_submaps, metadata_dict,
                                              resize_matrix)
from grape_yield_ros.errors import ModelError

HAVE_TORCH = importlib.util.find_spec("torch") is not None and importlib.util.find_spec("onnx") is not None
needs_torch = pytest.mark.skipif(not HAVE_TORCH, reason="training extra (torch, onnx) not installed")


def test_resize_matrix_is_cv2_inter_linear():
    x = np.random.default_rng(0).random((20, 20)).astype(np.float32)
    A = resize_matrix(20, 32)
    np.testing.assert_allclose(A @ x @ A.T, cv2.resize(x, (32, 32), interpolation=cv2.INTER_LINEAR), atol=1e-5)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, atol=1e-6)


def test_submap_normalisation_window_and_borders():
    d = np.full((40, 50), 0.30, np.float32)
    d[10, 12] = 0.29                # the peak
    d[10, 13] = 0.295               # 5 mm behind it
    d[5, 12] = np.nan               # invalid
    x = extract_submaps(d, [12], [10], submap_px=20, depth_range_mm=20.0, input_px=20)
    assert x.shape == (1, 1, 20, 20) and x.dtype == np.float32
    s = x[0, 0]
    assert s[10, 10] == pytest.approx(0.0)
    assert s[10, 11] == pytest.approx(0.25, abs=1e-5)
    assert s[5, 10] == 1.0          # invalid -> 1
    assert s[0, 0] == pytest.approx(0.5, abs=1e-5)   # window row 0 = image row 0, 10 mm behind the peak
    x2 = extract_submaps(d, [2], [1], submap_px=20, depth_range_mm=20.0, input_px=20)[0, 0]
    assert (x2[:9] == 1.0).all() and (x2[:, :8] == 1.0).all()   # outside the image -> 1
    assert x2[10, 10] == 0.0 and x2[10, 11] == 0.0     # the peak itself, and an equal-depth neighbour


def test_empty_and_missing_model():
    assert extract_submaps(np.zeros((5, 5), np.float32), [], []).shape == (0, 1, 32, 32)
    with pytest.raises(ModelError):
        PeakAutoencoder("/nonexistent/model.onnx")


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="shipped model not built yet")
def test_shipped_model_runs_without_torch_and_has_metadata():
    ae = PeakAutoencoder()
    info = ae.info
    assert info.submap_px == 20 and info.input_px == 32
    assert info.mse_mad > 0 and info.threshold() > info.mse_median
    assert "train-autoencoder" in info.metadata["training_command"]
    rng = np.random.default_rng(0)
    x = rng.random((7, 1, 32, 32)).astype(np.float32)
    r = ae.reconstruct(x)
    assert r.shape == x.shape and np.all((r >= 0) & (r <= 1))
    assert ae.mse(x[:0]).shape == (0,)


def _caps(rng, n, ridge=False):
    """Synthetic sub-maps: berry caps (paraboloids) or rachis-like ridges."""
    yy, xx = np.mgrid[0:20, 0:20].astype(np.float64)
    out = []
    for _ in range(n):
        if ridge:
            ang = rng.uniform(0, np.pi)
            dist = np.abs((xx - 10) * np.sin(ang) - (yy - 10) * np.cos(ang))
            d = 0.3 + 0.004 * dist ** 2 / rng.uniform(2, 4) ** 2
        else:
            r = rng.uniform(6, 9)
            d = 0.3 + 0.007 * ((xx - 10 + rng.normal(0, .5)) ** 2 + (yy - 10 + rng.normal(0, .5)) ** 2) / r ** 2
        d = np.minimum(d + rng.normal(0, 3e-4, d.shape), 0.33)
        out.append(extract_submaps(d.astype(np.float32), [10], [10]))
    return np.concatenate(out)


@needs_torch
def test_training_export_matches_torch_and_flags_ridges(tmp_path):
    import torch

    from grape_yield_ros.train.autoencoder import mad_threshold, to_onnx, train

    rng = np.random.default_rng(1)
    x = _caps(rng, 1200)
    model, mse = train(x, epochs=22, seed=0, log_every=0, threads=1)
    assert np.median(mse) < 0.3 * np.mean((x - x.mean(axis=0)) ** 2)   # learnt more than the mean image
    med, mad, thr = mad_threshold(mse)
    assert mad > 0 and thr == pytest.approx(med + 2 * mad)
    path = tmp_path / "ae.onnx"
    to_onnx(model, path, metadata_dict(submap_px=20, depth_range_mm=20.0, mse_median=med, mse_mad=mad,
                                       mad_factor=2.0, training_command="grape-yield train-autoencoder test",
                                       n_train=len(x)))
    ae = PeakAutoencoder(path)
    with torch.no_grad():
        ref = model(torch.from_numpy(x[:64])).numpy()
    np.testing.assert_allclose(ae.reconstruct(x[:64]), ref, atol=1e-5)
    assert ae.info.threshold() == pytest.approx(thr)
    berries = ae.mse(_caps(rng, 200))
    ridges = ae.mse(_caps(rng, 200, ridge=True))
    assert np.mean(berries > thr) < 0.25
    assert np.mean(ridges > thr) > 0.75


@needs_torch
def test_architecture_is_the_papers():
    from grape_yield_ros.train.autoencoder import build_model
    import torch

    m = build_model()
    convs = [l for l in m if isinstance(l, torch.nn.Conv2d)]
    deconvs = [l for l in m if isinstance(l, torch.nn.ConvTranspose2d)]
    assert [c.out_channels for c in convs] == [8, 4, 2] and [c.out_channels for c in deconvs] == [4, 8, 1]
    assert all(c.kernel_size == (4, 4) and c.stride == (2, 2) for c in convs + deconvs)
    x = torch.zeros(3, 1, 32, 32)
    assert m[:7](x).shape == (3, 32)            # latent: 4 x 4 x 2
    assert m(x).shape == (3, 1, 32, 32) and isinstance(m[-1], torch.nn.Sigmoid)
