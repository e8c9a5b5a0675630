"""Confidence filter of the ToF depth (paper section 3: drop pixels under 50% confidence).

* Samsung Note 10+: the confidence comes with the depth (DEPTH16 high bits, decoded to
  float 0..1 by :mod:`.units`).
* Azure Kinect: the driver gives no confidence, but its active-IR image is the ToF
  signal amplitude, and a ToF camera's depth noise grows as the amplitude falls
  (dark, far, grazing surfaces). We map it linearly, relative to the frame's own IR
  level ``ref`` (the ``ir_reference_percentile`` of the IR over the pixels with depth: the
  bright, near returns), so that a sensor's gain or exposure does not matter::

      confidence = clip((IR / ref - ir_zero_fraction) / (ir_full_fraction - ir_zero_fraction), 0, 1)

  With the defaults (0.06 and 0.53) the paper's 0.5 threshold keeps pixels whose IR is at
  least 0.3 of the reference. ``ir_reference_percentile = 0`` maps absolute counts instead
  (``ir_zero_confidence`` / ``ir_full_confidence``).
* A frame with neither gives every valid pixel confidence 1 (nothing is dropped by
  confidence) - the depth's own invalid pixels (0 / NaN) are always dropped.

Depth is float32 metres with NaN = invalid (see :mod:`.units`); the output keeps that.
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .params import DepthFilterParams


def ir_reference(ir: np.ndarray, depth_m: np.ndarray | None, percentile: float, stride: int = 3) -> float:
    """The frame's IR reference level: ``percentile`` of the IR over the pixels with valid depth
    (all pixels without a depth map), on every ``stride``-th row and column; NaN when there is
    no such pixel or the level is 0."""
    a = np.asarray(ir)[::stride, ::stride].astype(np.float32)
    if depth_m is not None:
        d = np.asarray(depth_m)
        if d.shape == np.shape(ir):
            d = d[::stride, ::stride]
            with np.errstate(invalid="ignore"):
                a = a[np.isfinite(d) & (d > 0)]
    a = a[np.isfinite(a)] if a.size else a
    if a.size == 0:
        return float("nan")
    ref = float(np.percentile(a, percentile))
    return ref if ref > 0 else float("nan")


def confidence_from_ir(ir: np.ndarray, params: DepthFilterParams = DepthFilterParams(),
                       depth_m: np.ndarray | None = None) -> np.ndarray:
    """Azure Kinect active-IR amplitude (H, W) (mono16 counts, any numeric dtype) -> float32 0..1.

    With ``ir_reference_percentile`` > 0 the ramp is relative to the frame's own IR level
    (:func:`ir_reference`, over the pixels ``depth_m`` has a return for): an IR image ten times
    brighter or dimmer (gain, exposure) gives the same confidence. With 0, absolute counts."""
    if params.ir_reference_percentile > 0:
        lo_f, hi_f = float(params.ir_zero_fraction), float(params.ir_full_fraction)
        if not hi_f > lo_f:
            raise ParameterError("depth_filter.ir_full_fraction", hi_f,
                                 f"a value above depth_filter.ir_zero_fraction ({lo_f})")
        ref = ir_reference(ir, depth_m, params.ir_reference_percentile)
        if not np.isfinite(ref):
            return np.zeros(np.shape(ir), np.float32)
        lo, hi = lo_f * ref, hi_f * ref
    else:
        lo, hi = float(params.ir_zero_confidence), float(params.ir_full_confidence)
    if not hi > lo:
        raise ParameterError("depth_filter.ir_full_confidence", hi,
                             f"a value above depth_filter.ir_zero_confidence ({lo})")
    c = (np.asarray(ir, dtype=np.float32) - np.float32(lo)) * np.float32(1.0 / (hi - lo))
    c = np.clip(c, 0.0, 1.0, out=c)
    c[~np.isfinite(c)] = 0.0
    return c


def frame_confidence(frame, params: DepthFilterParams = DepthFilterParams()) -> np.ndarray | None:
    """The confidence map of a :class:`~.types.Frame`: its own, else derived from its IR, else None."""
    if frame.confidence is not None:
        return frame.confidence
    if frame.ir is not None:
        return confidence_from_ir(frame.ir, params, frame.depth_m)
    return None


def filter_depth(depth_m: np.ndarray, confidence: np.ndarray | None = None,
                 params: DepthFilterParams = DepthFilterParams()) -> np.ndarray:
    """Confidence- and range-filtered depth: (H, W) float32 metres, NaN = removed.

    ``depth_m`` (H, W) metres (non-finite or <= 0 = invalid); ``confidence`` (H, W) 0..1
    or None (no confidence filtering). Keeps a pixel when its depth is valid, its
    confidence >= ``confidence_threshold`` (a NaN confidence counts as 0), and its depth
    is within ``[min_depth_m, max_depth_m]`` (each bound off when 0). Always a new array.
    """
    d = np.array(depth_m, dtype=np.float32, copy=True)
    if d.ndim != 2:
        raise ValueError(f"depth map must be 2-D (H, W), got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        drop = ~(d > 0) | ~np.isfinite(d)
        if confidence is not None:
            c = np.asarray(confidence)
            if c.shape != d.shape:
                raise ValueError(f"confidence shape {c.shape} differs from depth shape {d.shape}")
            drop |= ~(c >= np.float32(params.confidence_threshold))
        if params.max_depth_m > 0:
            drop |= d > np.float32(params.max_depth_m)
        if params.min_depth_m > 0:
            drop |= d < np.float32(params.min_depth_m)
    d[drop] = np.nan
    return d


def filter_frame(frame, params: DepthFilterParams = DepthFilterParams()) -> np.ndarray:
    """:func:`filter_depth` of a :class:`~.types.Frame` with its confidence (or IR-derived one)."""
    return filter_depth(frame.depth_m, frame_confidence(frame, params), params)


def smooth_depth(depth_m: np.ndarray, ksize: int) -> np.ndarray:
    """NaN-aware ``ksize`` x ``ksize`` box mean of a depth map (H, W) float32 metres.

    Each valid pixel becomes the mean of the valid pixels in its window (normalised
    convolution); invalid pixels stay NaN, so no depth is invented in holes. ``ksize``
    <= 1 returns a copy. This is the 5x5 sliding average the paper uses before its
    gradient descent (s.4.4); before the persistence peaks it plays the part of the
    denoising ``findpeaks`` applies by default, and lowers the persistence of ToF noise
    peaks (about 1 mm, integer millimetres on the phone) by the window's averaging.
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)
    if ksize <= 1 or d.size == 0:
        return d.copy()
    valid = np.isfinite(d)
    num = cv2.boxFilter(np.where(valid, d, np.float32(0.0)), cv2.CV_32F, (ksize, ksize), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid.astype(np.float32), cv2.CV_32F, (ksize, ksize), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~valid] = np.nan
    return out
