"""Units and invalid values, defined once (after image_pipeline's ``depth_traits.hpp``).

* ``uint16`` depth is millimetres, ``0`` means no return.
* ``float32`` depth is metres, any non-finite value (NaN) means invalid.
* Confidence is ``float32`` in ``[0, 1]``; ``mono8`` confidence maps 0..255 to 0..1.
* Android ``DEPTH16`` packs depth in mm in the 13 low bits and a confidence code
  ``c`` in the 3 high bits: confidence is 1.0 for ``c == 0`` else ``(c - 1) / 7``.

Every conversion between these lives here; nothing else in the package multiplies
by 1000 or compares against 0 for validity.
"""

from __future__ import annotations

import numpy as np

MM_PER_M = 1000.0
#: uint16 depth value meaning "no return".
U16_INVALID = 0


def depth_mm_u16_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 = invalid) -> float32 metres (NaN = invalid). Shape kept."""
    d = np.asarray(depth_mm)
    out = d.astype(np.float32)
    out *= np.float32(1.0 / MM_PER_M)  # in place: a 0-d array stays an array (``a * s`` is a scalar)
    out[d == U16_INVALID] = np.nan
    return out


def depth_m_to_mm_u16(depth_m: np.ndarray) -> np.ndarray:
    """float32 metres (non-finite = invalid) -> uint16 millimetres (0 = invalid).

    Values are rounded to the nearest millimetre and clipped to 1..65535, so that a
    valid depth never turns into the invalid marker.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    mm = np.zeros(d.shape, dtype=np.uint16)
    mm[valid] = np.clip(np.rint(d[valid] * MM_PER_M), 1, 65535).astype(np.uint16)
    return mm


def depth_f32_m(depth_m: np.ndarray) -> np.ndarray:
    """float32 metres with every non-finite or non-positive value set to NaN."""
    d = np.array(depth_m, dtype=np.float32, copy=True)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d


def confidence_from_mono8(conf_u8: np.ndarray) -> np.ndarray:
    """mono8 0..255 -> float32 0..1."""
    return np.asarray(conf_u8, dtype=np.float32) * np.float32(1.0 / 255.0)


def confidence_to_mono8(conf: np.ndarray) -> np.ndarray:
    """float32 0..1 -> mono8 0..255 (rounded, clipped)."""
    return np.clip(np.rint(np.asarray(conf, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def decode_depth16(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Android DEPTH16 samples -> (depth float32 metres NaN-invalid, confidence float32 0..1).

    ``raw`` is any-shape ``uint16``. Depth 0 is invalid.
    """
    r = np.asarray(raw, dtype=np.uint16)
    mm = r & np.uint16(0x1FFF)
    code = (r >> np.uint16(13)).astype(np.float32)
    conf = np.where(code == 0, np.float32(1.0), (code - 1.0) / 7.0).astype(np.float32)
    return depth_mm_u16_to_m(mm), conf


def quantise_confidence_depth16(conf: np.ndarray) -> np.ndarray:
    """The confidence a DEPTH16 round trip would give (3-bit codes), float32."""
    c = np.rint(np.clip(np.asarray(conf, dtype=np.float64), 0, 1) * 7.0)
    return (c / 7.0).astype(np.float32)
