"""The project's own exception types.

Every error names the bad value and where it came from, so that a user reading a
log knows which message, field, file or parameter to look at.
"""

from __future__ import annotations


class GrapeYieldError(Exception):
    """Base class of every error this package raises on purpose."""


class ConversionError(GrapeYieldError, ValueError):
    """A message could not be converted to or from arrays.

    ``field`` names the message field at fault (``"encoding"``, ``"step"`` ...),
    ``value`` what was seen there.
    """

    def __init__(self, message: str, *, field: str | None = None, value=None):
        super().__init__(message)
        self.field = field
        self.value = value


class BagError(GrapeYieldError):
    """A bag could not be read or written (missing, truncated, corrupt, wrong profile)."""

    def __init__(self, message: str, *, path=None):
        super().__init__(f"{path}: {message}" if path is not None else message)
        self.path = path


class CalibrationError(GrapeYieldError, ValueError):
    """Calibration is missing or malformed (no camera_info, no extrinsics, bad YAML)."""


class ParameterError(GrapeYieldError, ValueError):
    """A parameter value was refused; the message names the parameter, value and range."""

    def __init__(self, name: str, value, allowed: str):
        super().__init__(f"parameter {name!r}: value {value!r} refused; allowed: {allowed}")
        self.name = name
        self.value = value
        self.allowed = allowed

    def __reduce__(self):      # picklable across processes (the robustness and batch workers)
        return (type(self), (self.name, self.value, self.allowed))


class ModelError(GrapeYieldError):
    """A model file (ONNX) is missing, unreadable or has the wrong shape or metadata."""
