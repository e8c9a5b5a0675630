"""Core data model: camera models, calibration, and the ``Frame`` every stage consumes.

Conventions (used everywhere in the package):

* Colour images are ``uint8`` ``(H, W, 3)`` in **BGR** order (OpenCV's).
* Depth is ``float32`` ``(H, W)`` in **metres**, NaN = invalid (see :mod:`.units`).
* Confidence is ``float32`` ``(H, W)`` in ``[0, 1]``.
* Optical frames: x right, y down, z forward. Pixel ``(u, v)``: ``u`` column, ``v`` row,
  pixel centres at integer coordinates.
* Extrinsics map a point in the depth optical frame into the colour optical frame:
  ``X_c = R @ X_d + T`` (paper eq. 2), ``T`` in metres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import CalibrationError

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics with optional lens distortion (ROS CameraInfo semantics).

    ``K`` is 3x3, ``D`` the distortion coefficients in OpenCV order
    (plumb_bob: k1 k2 p1 p2 k3; rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6).
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    model: str = "plumb_bob"

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        D = np.asarray(self.D, dtype=np.float64).ravel()
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"camera size must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"camera matrix K must have positive focal lengths, got {K.ravel().tolist()}")
        if self.model not in DISTORTION_MODELS:
            raise CalibrationError(f"distortion model {self.model!r} not one of {DISTORTION_MODELS}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.D != 0))

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same camera for an image resized to ``width`` x ``height``.

        Uses the pixel-centre convention: ``u' = (u + 0.5) * s - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(width, height, K, self.D.copy(), self.model)

    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "K": [float(x) for x in self.K.ravel()],
            "D": [float(x) for x in self.D],
            "model": self.model,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "camera") -> "CameraModel":
        try:
            return cls(int(d["width"]), int(d["height"]), np.asarray(d["K"], dtype=np.float64),
                       np.asarray(d.get("D", []) or np.zeros(5), dtype=np.float64), d.get("model", "plumb_bob"))
        except (KeyError, TypeError, ValueError, OverflowError) as exc:  # Overflow: .inf size, huge int
            raise CalibrationError(f"{where}: malformed camera entry ({exc!r}): {d!r}") from exc


@dataclass(frozen=True)
class Calibration:
    """Both cameras plus the depth -> colour extrinsics (``X_c = R X_d + T``)."""

    color: CameraModel
    depth: CameraModel
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    T: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rms_px: float | None = None

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        T = np.asarray(self.T, dtype=np.float64)
        if R.size != 9 or T.size != 3:
            raise CalibrationError(f"R must be 3x3 and T 3 values, got R of shape {R.shape} and T of shape {T.shape}")
        R, T = R.reshape(3, 3), T.reshape(3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CalibrationError(f"R is not a rotation matrix: {R.ravel().tolist()}")
        if not np.all(np.isfinite(T)):
            raise CalibrationError(f"T must be finite, got {T.tolist()}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)

    def to_dict(self) -> dict[str, Any]:
        d = {
            "color": self.color.to_dict(),
            "depth": self.depth.to_dict(),
            "R": [float(x) for x in self.R.ravel()],
            "T": [float(x) for x in self.T],
        }
        if self.rms_px is not None:
            d["rms_px"] = float(self.rms_px)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "calibration") -> "Calibration":
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: expected a mapping, got {type(d).__name__}")
        for key in ("color", "depth", "R", "T"):
            if key not in d:
                raise CalibrationError(f"{where}: missing key {key!r}")

        def numbers(key, convert):
            try:
                return convert(d[key])
            except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: 1e400 written as an int
                raise CalibrationError(f"{where}: {key} is not numeric ({exc}): {d[key]!r}") from exc

        R = numbers("R", lambda v: np.asarray(v, dtype=np.float64))
        T = numbers("T", lambda v: np.asarray(v, dtype=np.float64))
        rms = numbers("rms_px", float) if d.get("rms_px") is not None else None
        color, depth = CameraModel.from_dict(d["color"], f"{where}.color"), CameraModel.from_dict(d["depth"],
                                                                                                f"{where}.depth")
        try:
            return cls(color, depth, R, T, rms)
        except CalibrationError as exc:     # R, T of the wrong shape or not a rotation: name the file
            raise CalibrationError(f"{where}: {exc}") from None

    def to_yaml(self, path) -> None:
        """Write the calibration YAML (contract section 6) atomically."""
        import os
        import yaml

        tmp = f"{path}.tmp"
        with open(tmp, "w") as fh:
            yaml.safe_dump(self.to_dict(), fh, sort_keys=False)
        os.replace(tmp, path)

    @classmethod
    def from_yaml(cls, path) -> "Calibration":
        import yaml

        try:
            with open(path, "rb") as fh:  # bytes: PyYAML detects UTF-8/16 and reports bad text as a YAMLError
                d = yaml.safe_load(fh)
        except OSError as exc:
            raise CalibrationError(f"cannot read calibration file {path}: {exc}") from exc
        except yaml.YAMLError as exc:
            raise CalibrationError(f"calibration file {path} is not valid YAML: {exc}") from exc
        except (ValueError, RecursionError) as exc:  # PyYAML's constructors (a date 2021-13-45), nesting too deep
            raise CalibrationError(f"calibration file {path} is not valid YAML ({type(exc).__name__}: "
                                   f"{str(exc)[:200]})") from exc
        return cls.from_dict(d, where=str(path))


@dataclass
class Frame:
    """One paired colour + depth capture, the unit every pipeline stage consumes.

    ``depth_m`` float32 (H, W) metres NaN-invalid; ``confidence`` float32 (H, W) in
    [0, 1] or None where the sensor gives none yet (Azure Kinect: derived from ``ir``
    by the depth filter). Colour is held either decoded (``color``, BGR uint8) or
    compressed (``color_compressed`` bytes, ``color_format`` "jpeg"/"png"); use
    :meth:`color_image` to get pixels, optionally at reduced size.
    """

    index: int
    stamp_ns: int
    depth_m: np.ndarray
    calibration: Calibration
    confidence: np.ndarray | None = None
    color: np.ndarray | None = None
    color_compressed: bytes | None = None
    color_format: str = ""
    color_stamp_ns: int | None = None
    ir: np.ndarray | None = None
    profile: str = ""
    depth_frame_id: str = ""
    color_frame_id: str = ""
    source: str = ""
    extras: dict[str, Any] = field(default_factory=dict)
    _decoded: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @property
    def depth_shape(self) -> tuple[int, int]:
        return tuple(self.depth_m.shape[:2])  # type: ignore[return-value]

    def color_image(self, reduction: int = 1) -> np.ndarray:
        """Colour pixels, BGR uint8; ``reduction`` in {1, 2, 4, 8} decodes at 1/r size.

        For JPEG a reduced decode is done by libjpeg's DCT scaling (fast); otherwise the
        full image is resized with INTER_AREA. Results are cached per reduction.
        """
        if reduction not in (1, 2, 4, 8):
            raise ValueError(f"reduction must be 1, 2, 4 or 8, got {reduction}")
        if reduction in self._decoded:
            return self._decoded[reduction]
        from .image import decode_compressed, reduce_image

        if self.color is not None:
            img = self.color if reduction == 1 else reduce_image(self.color, reduction)
        elif self.color_compressed is not None:
            img = decode_compressed(self.color_compressed, reduction=reduction)
        else:
            raise ValueError(f"frame {self.index} has no colour image")
        self._decoded[reduction] = img
        return img

    @property
    def decoded_reductions(self) -> tuple[int, ...]:
        """The reductions the colour image is already decoded at (cached by :meth:`color_image`)."""
        return tuple(self._decoded)

    def replace(self, **changes) -> "Frame":
        """A shallow copy with some fields changed (decode cache dropped)."""
        changes.setdefault("_decoded", {})
        return dataclasses.replace(self, **changes)
