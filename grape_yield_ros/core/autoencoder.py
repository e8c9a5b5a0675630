"""Autoencoder outlier rejection of depth peaks (paper s.4.1.2), run time: onnxruntime only.

Sub-maps
--------
For a peak at depth pixel (u, v) the sub-map is the ``S x S`` depth window (``S = 20``,
the paper's size) with rows ``v - S/2 .. v + S/2 - 1`` and columns ``u - S/2 .. u + S/2 - 1``
(the peak at index ``S/2``). Normalisation (the paper does not give one; ours is
physical, so that the same shape at another depth gives the same input)::

    x = clip((depth - depth_peak) / depth_range_mm, 0, 1)     # 0 at the peak, 1 far behind

with invalid pixels and pixels beyond the image set to 1 ("nothing there"). The sub-map
is then resized to ``32 x 32`` by bilinear interpolation with OpenCV's pixel-centre
convention (``cv2.INTER_LINEAR``), done as ``A @ x @ A.T`` with a fixed (32, S) matrix so
that a whole batch is one matrix product. It is an input feature, not a depth, so
interpolating across an edge invents no geometry.

Scale-normalised sub-maps (models whose metadata has ``submap_radii``)
----------------------------------------------------------------------
The paper's 20 px window and 20 mm depth range fit its geometry (Note 10+, berries at
~0.2-0.3 m: 20 px is 1.4 berry radii at 0.25 m). At another distance or focal length a
fixed pixel window sees a different part of the berry (an Azure Kinect berry at 0.6 m is
~6 px in radius), so these models take the window in *berry radii*: side
``submap_radii * r_px`` with ``r_px = R f / z`` (R the prior radius, z the peak's depth),
sampled at 32 x 32 points (nearest pixel: no depth is interpolated), and depth in radii::

    x = clip((depth - depth_peak) / (depth_range_radii * R), 0, 1)

so the same berry at any distance gives the same input (``extract_submaps_scaled``).

Model file
----------
ONNX, input ``submap`` float32 (N, 1, 32, 32), output ``reconstruction`` of the same
shape. Metadata (``custom_metadata_map``, all strings): ``submap_px``, ``input_px``,
``depth_range_mm``, ``mse_median``, ``mse_mad``, ``mad_factor``, ``threshold``,
``normalisation``, ``training_command``, ``n_train``. A peak is an outlier when its MSE is
above ``mse_median + mad_factor * mse_mad`` (one-sided: the paper's 2 x MAD rule, a peak
reconstructed unusually *well* is no anomaly).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ModelError

INPUT_PX = 32
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "autoencoder.onnx"
NORMALISATION = ("x = clip((depth - depth_peak) / depth_range_mm, 0, 1); invalid or outside the image = 1; "
                 "window rows v-S/2..v+S/2-1, cols u-S/2..u+S/2-1; bilinear (cv2.INTER_LINEAR convention) S -> 32")

NORMALISATION_SCALED = ("window side submap_radii * r_px, r_px = prior_radius * f / z_peak, 32x32 nearest samples at "
                        "centre + side * ((i + 0.5) / 32 - 0.5); x = clip((depth - z_peak) / (depth_range_radii * "
                        "prior_radius), 0, 1); invalid or outside the image = 1")


def resize_matrix(n_in: int, n_out: int = INPUT_PX) -> np.ndarray:
    """(n_out, n_in) float32 matrix of 1-D linear interpolation, OpenCV INTER_LINEAR convention."""
    A = np.zeros((n_out, n_in), np.float64)
    scale = n_in / n_out
    for i in range(n_out):
        x = (i + 0.5) * scale - 0.5
        x0 = int(np.floor(x))
        t = x - x0
        lo, hi = min(max(x0, 0), n_in - 1), min(max(x0 + 1, 0), n_in - 1)
        if x0 < 0:
            t = 0.0
        A[i, lo] += 1.0 - t
        A[i, hi] += t
    return A.astype(np.float32)


def extract_submaps(depth_m: np.ndarray, u: np.ndarray, v: np.ndarray, submap_px: int = 20,
                    depth_range_mm: float = 20.0, input_px: int = INPUT_PX) -> np.ndarray:
    """Normalised, resized sub-maps around peaks: (N, 1, input_px, input_px) float32 in [0, 1].

    ``depth_m`` (H, W) metres NaN-invalid; ``u``, ``v`` (N,) integer depth pixels of the
    peaks (which must be valid). See the module docstring for the normalisation.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    u = np.asarray(u, dtype=np.int64).ravel()
    v = np.asarray(v, dtype=np.int64).ravel()
    n = u.size
    if n == 0:
        return np.zeros((0, 1, input_px, input_px), np.float32)
    H, W = d.shape
    h = submap_px // 2
    pad = np.full((H + 2 * h + 1, W + 2 * h + 1), np.nan, np.float32)
    pad[h:h + H, h:h + W] = d
    off = np.arange(submap_px) - h
    rows = (v[:, None] + off[None, :] + h)[:, :, None]
    cols = (u[:, None] + off[None, :] + h)[:, None, :]
    win = pad[rows, cols]                                    # (N, S, S)
    centre = d[v, u].astype(np.float32)[:, None, None]
    x = (win - centre) * np.float32(1000.0 / depth_range_mm)
    x = np.where(np.isfinite(x), np.clip(x, 0.0, 1.0), np.float32(1.0)).astype(np.float32)
    A = resize_matrix(submap_px, input_px)
    out = A[None] @ x @ A.T[None]                            # (N, 32, 32)
    return out[:, None].astype(np.float32)


def extract_submaps_scaled(depth_m: np.ndarray, u: np.ndarray, v: np.ndarray, z_ref_m: np.ndarray,
                           focal_px: float, radius_m: float, submap_radii: float = 1.4,
                           depth_range_radii: float = 2.86, input_px: int = INPUT_PX) -> np.ndarray:
    """Scale-normalised sub-maps (N, 1, input_px, input_px) float32 in [0, 1] (module docstring).

    ``depth_m`` (H, W) metres NaN-invalid; ``u``, ``v`` (N,) depth pixels (float ok) of the
    window centres; ``z_ref_m`` (N,) the reference depth (the peak's); ``focal_px`` the depth
    camera's focal length; ``radius_m`` the berry radius the window is scaled to.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    z = np.asarray(z_ref_m, dtype=np.float64).ravel()
    n = u.size
    if n == 0:
        return np.zeros((0, 1, input_px, input_px), np.float32)
    H, W = d.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        side = submap_radii * radius_m * float(focal_px) / z                 # (N,) px
    g = (np.arange(input_px) + 0.5) / input_px - 0.5                        # (32,) in (-0.5, 0.5)
    cols = np.rint(u[:, None] + side[:, None] * g[None, :])
    rows = np.rint(v[:, None] + side[:, None] * g[None, :])
    cok = np.isfinite(cols) & (cols >= 0) & (cols < W)
    rok = np.isfinite(rows) & (rows >= 0) & (rows < H)
    ci = np.where(cok, cols, 0).astype(np.intp)
    ri = np.where(rok, rows, 0).astype(np.intp)
    win = d[ri[:, :, None], ci[:, None, :]]                                  # (N, 32, 32)
    win = np.where(rok[:, :, None] & cok[:, None, :], win, np.nan)
    x = (win - z[:, None, None].astype(np.float32)) / np.float32(depth_range_radii * radius_m)
    x = np.where(np.isfinite(x), np.clip(x, 0.0, 1.0), np.float32(1.0)).astype(np.float32)
    return x[:, None]


@dataclass(frozen=True)
class ModelInfo:
    submap_px: int
    input_px: int
    depth_range_mm: float
    mse_median: float
    mse_mad: float
    mad_factor: float
    metadata: dict

    def threshold(self, mad_factor: float | None = None) -> float:
        k = self.mad_factor if mad_factor is None else float(mad_factor)
        return self.mse_median + k * self.mse_mad


class PeakAutoencoder:
    """ONNX autoencoder scoring depth peaks by reconstruction MSE.

    ``model_path``: the ONNX file (None or "" = the shipped
    ``grape_yield_ros/models/autoencoder.onnx``). Raises :class:`ModelError` when the file
    is missing, unreadable, or lacks the expected input shape or metadata.
    """

    def __init__(self, model_path: str | os.PathLike | None = None, *, threads: int = 1):
        import onnxruntime as ort

        path = Path(model_path) if model_path else DEFAULT_MODEL
        if not path.is_file():
            raise ModelError(f"autoencoder model {path} not found (train one with `grape-yield train-autoencoder`)")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types
            raise ModelError(f"cannot load autoencoder model {path}: {exc}") from exc
        self.path = path
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        try:
            self.info = ModelInfo(int(meta["submap_px"]), int(meta["input_px"]), float(meta["depth_range_mm"]),
                                  float(meta["mse_median"]), float(meta["mse_mad"]), float(meta["mad_factor"]), meta)
        except (KeyError, ValueError) as exc:
            raise ModelError(f"autoencoder model {path}: missing or bad metadata ({exc!r}); got keys {sorted(meta)}") from exc
        inp = self.session.get_inputs()[0]
        shape = list(inp.shape)
        if len(shape) != 4 or shape[1:] != [1, self.info.input_px, self.info.input_px]:
            raise ModelError(f"autoencoder model {path}: input shape {shape}, expected [N, 1, "
                             f"{self.info.input_px}, {self.info.input_px}]")
        self.input_name = inp.name

    def reconstruct(self, x: np.ndarray) -> np.ndarray:
        """(N, 1, 32, 32) float32 -> reconstruction of the same shape."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.shape[0] == 0:
            return x.copy()
        return self.session.run(None, {self.input_name: x})[0]

    def mse(self, x: np.ndarray) -> np.ndarray:
        """(N, 1, 32, 32) normalised sub-maps -> (N,) float64 reconstruction MSE."""
        if x.shape[0] == 0:
            return np.zeros(0, np.float64)
        r = self.reconstruct(x)
        return np.mean((r.astype(np.float64) - x) ** 2, axis=(1, 2, 3))

    @property
    def scale_normalised(self) -> bool:
        """True for models trained on :func:`extract_submaps_scaled` inputs (metadata ``submap_radii``)."""
        return "submap_radii" in self.info.metadata

    def submaps(self, depth_m: np.ndarray, u: np.ndarray, v: np.ndarray, *, depth_ref_m=None,
                focal_px: float = float("nan"), radius_m: float = 0.007) -> np.ndarray:
        """The model's input for windows at (u, v) of ``depth_m``: scale-normalised (needs
        ``focal_px`` and ``depth_ref_m``, default the map's depth at (u, v)) or fixed-pixel."""
        if self.scale_normalised:
            md = self.info.metadata
            if depth_ref_m is None:
                depth_ref_m = np.asarray(depth_m)[np.asarray(v, np.intp), np.asarray(u, np.intp)]
            return extract_submaps_scaled(depth_m, u, v, depth_ref_m, focal_px, radius_m,
                                          float(md["submap_radii"]), float(md["depth_range_radii"]),
                                          self.info.input_px)
        return extract_submaps(depth_m, u, v, self.info.submap_px, self.info.depth_range_mm, self.info.input_px)

    def score_peaks(self, depth_m: np.ndarray, u: np.ndarray, v: np.ndarray, *, depth_m_ref=None,
                    focal_px: float = float("nan"), radius_m: float = 0.007, **kw) -> np.ndarray:
        """(N,) MSE of the sub-maps around peaks (u, v) of ``depth_m`` (metres, NaN-invalid);
        scale-normalised models also need ``focal_px`` (depth camera) and use ``depth_m_ref``
        (N,) as each window's reference depth (default: the map at (u, v))."""
        ref = kw.pop("depth_ref_m", depth_m_ref)
        x = self.submaps(depth_m, u, v, depth_ref_m=ref, focal_px=focal_px, radius_m=radius_m)
        return self.mse(x)


def metadata_dict(*, submap_px: int, depth_range_mm: float, mse_median: float, mse_mad: float, mad_factor: float,
                  training_command: str, n_train: int, extra: dict | None = None, submap_radii: float = 0.0,
                  depth_range_radii: float = 0.0) -> dict[str, str]:
    """The metadata strings stored in the ONNX file (see module docstring)."""
    md = {"submap_px": str(int(submap_px)), "input_px": str(INPUT_PX), "depth_range_mm": repr(float(depth_range_mm)),
          "mse_median": repr(float(mse_median)), "mse_mad": repr(float(mse_mad)), "mad_factor": repr(float(mad_factor)),
          "threshold": repr(float(mse_median + mad_factor * mse_mad)), "normalisation": NORMALISATION,
          "training_command": training_command, "n_train": str(int(n_train))}
    if submap_radii > 0:
        md["submap_radii"] = repr(float(submap_radii))
        md["depth_range_radii"] = repr(float(depth_range_radii))
        md["normalisation"] = NORMALISATION_SCALED
    if extra:
        md["extra"] = json.dumps(extra, sort_keys=True)
    return md
