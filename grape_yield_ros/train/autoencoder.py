"""Training of the peak autoencoder (paper s.4.1.2, Fig. 11) with torch, exported to ONNX.

Architecture (the paper's): input 32x32x1; encoder conv 8, 4, 2 filters, 4x4, stride 2,
ReLU (32 -> 16 -> 8 -> 4, latent 4x4x2 = 32 values); decoder dense 32 (linear, as a
Keras ``Dense`` without activation), reshape 4x4x2, transposed conv 4, 8, 1 filters,
4x4, stride 2 (ReLU, ReLU, sigmoid out). "Same" padding is padding 1 in torch terms.
Loss: MSE. The threshold stored in the model: ``median + 2 * MAD`` of the MSE of
every training sub-map (the paper's rule).

The ONNX graph is written node by node with ``onnx.helper`` from the trained weights
(Conv, Relu, Reshape, Gemm, ConvTranspose, Sigmoid; opset 17), so no torch exporter
(and none of its optional dependencies) is needed; a test checks onnxruntime against
torch on the same input. Only this module imports torch.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from ..core.autoencoder import INPUT_PX, metadata_dict

log = logging.getLogger(__name__)


def build_model():
    """The paper's autoencoder as a torch ``nn.Sequential`` (input (N, 1, 32, 32))."""
    import torch.nn as nn

    model = nn.Sequential(
        nn.Conv2d(1, 8, 4, 2, 1), nn.ReLU(),
        nn.Conv2d(8, 4, 4, 2, 1), nn.ReLU(),
        nn.Conv2d(4, 2, 4, 2, 1), nn.ReLU(),
        nn.Flatten(),
        nn.Linear(32, 32),
        nn.Unflatten(1, (2, 4, 4)),
        nn.ConvTranspose2d(2, 4, 4, 2, 1), nn.ReLU(),
        nn.ConvTranspose2d(4, 8, 4, 2, 1), nn.ReLU(),
        nn.ConvTranspose2d(8, 1, 4, 2, 1), nn.Sigmoid(),
    )
    # Keras defaults (the paper used TensorFlow): Glorot-uniform weights, zero biases.
    # torch's default init leaves this narrow ReLU funnel dead (constant output) too often.
    for layer in model:
        if isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return model


def train(submaps: np.ndarray, *, epochs: int = 30, batch_size: int = 32, lr: float = 1e-3, seed: int = 0,
          threads: int = 2, log_every: int = 10):
    """Train on (N, 1, 32, 32) float32 sub-maps in [0, 1]. Returns (model, per-sample MSE (N,))."""
    import torch

    x = np.ascontiguousarray(submaps, dtype=np.float32)
    if x.ndim != 4 or x.shape[1:] != (1, INPUT_PX, INPUT_PX):
        raise ValueError(f"submaps must be (N, 1, {INPUT_PX}, {INPUT_PX}), got {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"need at least 2 training sub-maps, got {x.shape[0]}")
    torch.manual_seed(seed)
    torch.set_num_threads(max(1, int(threads)))
    gen = torch.Generator().manual_seed(seed)
    model = build_model()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    data = torch.from_numpy(x)
    n = data.shape[0]
    t0 = time.perf_counter()
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, batch_size):
            xb = data[perm[i:i + batch_size]]
            opt.zero_grad()
            loss = torch.mean((model(xb) - xb) ** 2)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * xb.shape[0]
        sched.step()
        if log_every and (ep % log_every == 0 or ep == epochs - 1):
            log.info("epoch %d/%d  mse %.5f  (%.1f s)", ep + 1, epochs, total / n, time.perf_counter() - t0)
    return model, mse_of(model, x)


def mse_of(model, submaps: np.ndarray) -> np.ndarray:
    """Per-sample reconstruction MSE (N,) float64 of a torch model."""
    import torch

    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, submaps.shape[0], 1024):
            xb = torch.from_numpy(np.ascontiguousarray(submaps[i:i + 1024], dtype=np.float32))
            out.append(torch.mean((model(xb) - xb) ** 2, dim=(1, 2, 3)).double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def mad_threshold(mse: np.ndarray, factor: float = 2.0) -> tuple[float, float, float]:
    """(median, MAD, median + factor * MAD) of the MSE scores (paper: factor 2)."""
    m = np.asarray(mse, dtype=np.float64)
    med = float(np.median(m))
    mad = float(np.median(np.abs(m - med)))
    return med, mad, med + factor * mad


def to_onnx(model, path, metadata: dict[str, str]) -> None:
    """Write the trained model as ONNX (opset 17) with ``metadata`` as custom metadata, atomically."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    mods = list(model)
    convs = [m for m in mods if m.__class__.__name__ == "Conv2d"]
    lin = [m for m in mods if m.__class__.__name__ == "Linear"][0]
    deconvs = [m for m in mods if m.__class__.__name__ == "ConvTranspose2d"]
    inits, nodes = [], []

    def w(name, t):
        inits.append(numpy_helper.from_array(t.detach().cpu().numpy().astype(np.float32), name))
        return name

    cur = "submap"
    for i, c in enumerate(convs):
        nodes.append(helper.make_node("Conv", [cur, w(f"enc{i}.w", c.weight), w(f"enc{i}.b", c.bias)], [f"enc{i}"],
                                      kernel_shape=[4, 4], strides=[2, 2], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"enc{i}"], [f"enc{i}.relu"]))
        cur = f"enc{i}.relu"
    inits.append(numpy_helper.from_array(np.array([-1, 32], np.int64), "shape.flat"))
    nodes.append(helper.make_node("Reshape", [cur, "shape.flat"], ["latent"]))
    nodes.append(helper.make_node("Gemm", ["latent", w("dense.w", lin.weight), w("dense.b", lin.bias)], ["dense"],
                                  transB=1))
    inits.append(numpy_helper.from_array(np.array([-1, 2, 4, 4], np.int64), "shape.grid"))
    nodes.append(helper.make_node("Reshape", ["dense", "shape.grid"], ["grid"]))
    cur = "grid"
    for i, c in enumerate(deconvs):
        nodes.append(helper.make_node("ConvTranspose", [cur, w(f"dec{i}.w", c.weight), w(f"dec{i}.b", c.bias)],
                                      [f"dec{i}"], kernel_shape=[4, 4], strides=[2, 2], pads=[1, 1, 1, 1]))
        act = "Sigmoid" if i == len(deconvs) - 1 else "Relu"
        out = "reconstruction" if i == len(deconvs) - 1 else f"dec{i}.act"
        nodes.append(helper.make_node(act, [f"dec{i}"], [out]))
        cur = out
    graph = helper.make_graph(
        nodes, "peak_autoencoder",
        [helper.make_tensor_value_info("submap", TensorProto.FLOAT, ["N", 1, INPUT_PX, INPUT_PX])],
        [helper.make_tensor_value_info("reconstruction", TensorProto.FLOAT, ["N", 1, INPUT_PX, INPUT_PX])],
        inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="grape_yield_ros")
    m.ir_version = 8
    helper.set_model_props(m, {str(k): str(v) for k, v in metadata.items()})
    onnx.checker.check_model(m)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(m, str(tmp))
    tmp.replace(path)


def submaps_from_bags(bags, params, *, max_frames: int | None = None, calibration=None) -> tuple[np.ndarray, dict]:
    """Sub-maps of the berry candidates that pass every stage but the autoencoder.

    ``bags``: paths readable by :class:`~grape_yield_ros.bag.reader.FrameReader`;
    ``params``: :class:`~grape_yield_ros.core.params.PipelineParams`. With
    ``autoencoder.submap_radii > 0`` the sub-maps are scale-normalised
    (:func:`~grape_yield_ros.core.autoencoder.extract_submaps_scaled`: window and depth range in
    berry radii, so bags of different cameras and distances can be pooled), else the
    paper's fixed ``submap_px`` window. Returns ((N, 1, 32, 32) float32, stats dict).
    """
    from ..bag.reader import FrameReader
    from ..core.autoencoder import extract_submaps, extract_submaps_scaled
    from ..core.depth_berries import DepthBerryDetector, _depth_camera_for

    det = DepthBerryDetector(params, calibration, model_path=False)
    ae = params.autoencoder
    R = params.berry.prior_radius_mm / 1000.0
    chunks, frames, peaks = [], 0, 0
    for bag in bags:
        reader = FrameReader(bag, params=params.ingest, calibration=calibration)
        for frame in reader:
            if max_frames is not None and frames >= max_frames:
                break
            res = det.detect(frame)
            k = res.take(res.kept)
            if ae.submap_radii > 0:
                cam = _depth_camera_for(calibration or frame.calibration, res.smoothed_depth.shape)
                chunks.append(extract_submaps_scaled(res.smoothed_depth, k.u, k.v, k.depth_m, 0.5 * (cam.fx + cam.fy),
                                                     R, ae.submap_radii, ae.depth_range_radii))
            else:
                chunks.append(extract_submaps(res.smoothed_depth, k.u, k.v, ae.submap_px, ae.depth_range_mm))
            frames += 1
            peaks += len(k)
    x = np.concatenate(chunks) if chunks else np.zeros((0, 1, INPUT_PX, INPUT_PX), np.float32)
    return x, {"frames": frames, "peaks": peaks}


def train_and_export(submaps: np.ndarray, out_path, *, params, training_command: str, epochs: int = 30,
                     seed: int = 0, extra: dict | None = None) -> dict:
    """Train, compute the MAD threshold, export ONNX with metadata. Returns the metadata."""
    ae = params.autoencoder
    baseline = float(np.mean((submaps - submaps.mean(axis=0)) ** 2))   # MSE of predicting the mean sub-map
    for attempt in range(3):
        model, mse = train(submaps, epochs=epochs, seed=seed + attempt)
        if np.median(mse) < 0.5 * baseline:
            break
        log.warning("training attempt %d learnt little (median MSE %.4g vs %.4g for the mean sub-map); retrying "
                    "with seed %d", attempt + 1, float(np.median(mse)), baseline, seed + attempt + 1)
    med, mad, thr = mad_threshold(mse, ae.mad_factor)
    md = metadata_dict(submap_px=ae.submap_px, depth_range_mm=ae.depth_range_mm, mse_median=med, mse_mad=mad,
                       mad_factor=ae.mad_factor, training_command=training_command, n_train=submaps.shape[0],
                       submap_radii=ae.submap_radii, depth_range_radii=ae.depth_range_radii,
                       extra=dict(extra or {}, epochs=epochs, seed=seed,
                                  outlier_fraction=float(np.mean(mse > thr))))
    to_onnx(model, out_path, md)
    log.info("wrote %s: %d sub-maps, MSE median %.5f MAD %.5f threshold %.5f (%.1f%% of training peaks above)",
             out_path, submaps.shape[0], med, mad, thr, 100.0 * float(np.mean(mse > thr)))
    return md
