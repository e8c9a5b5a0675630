"""Berries as spheres, and the per-frame yield figures computed from them.

A :class:`Berries` set holds N berries of one frame: centres in the depth optical
frame (metres), model radii (metres), an optional colour-image radius (the raw colour
measurement), the centre in full-resolution colour pixels, a score, the detection source
and where each radius came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SOURCES = ("yolo", "peak", "fused")
#: source name -> grape_yield_msgs/Berry SOURCE_* constant
SOURCE_CODE = {"yolo": 0, "peak": 1, "fused": 2}


def centres_from_surface_points(points: np.ndarray, radius_m: np.ndarray | float) -> np.ndarray:
    """Sphere centres from the berry's nearest surface points (paper eq. 9-10).

    The peak is taken as the point of the sphere nearest the camera, so the centre lies
    one radius further along the viewing ray: ``C = X + r X / |X|``.
    ``points`` (N, 3) metres, ``radius_m`` scalar or (N,) metres -> (N, 3) metres.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (pts.shape[0],))
    norm = np.linalg.norm(pts, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(norm > 0, pts / norm, 0.0)
    return pts + d * r[:, None]


@dataclass
class Berries:
    """N berries of one frame. Arrays are length N; empty sets have N = 0."""

    centres_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    uv_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    score: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<U5"))
    radius_rgb_m: np.ndarray | None = None
    #: where each radius came from (:data:`.sizing.SIZE_SOURCES`); ``prior`` until sized
    size_source: np.ndarray | None = None

    def __post_init__(self):
        self.centres_m = np.asarray(self.centres_m, dtype=np.float64).reshape(-1, 3)
        n = self.centres_m.shape[0]
        self.radius_m = np.broadcast_to(np.asarray(self.radius_m, dtype=np.float64), (n,)).copy()
        self.uv_color = np.asarray(self.uv_color, dtype=np.float64).reshape(n, 2)
        self.score = np.broadcast_to(np.asarray(self.score, dtype=np.float64), (n,)).copy()
        self.source = np.broadcast_to(np.asarray(self.source, dtype="<U5"), (n,)).copy()
        if self.radius_rgb_m is None:
            self.radius_rgb_m = np.full(n, np.nan)
        else:
            self.radius_rgb_m = np.asarray(self.radius_rgb_m, dtype=np.float64).reshape(n)
        self.size_source = np.broadcast_to(np.asarray("prior" if self.size_source is None else self.size_source,
                                                      dtype="<U6"), (n,)).copy()
        bad = set(np.unique(self.source)) - set(SOURCES)
        if bad:
            raise ValueError(f"unknown berry source(s) {sorted(bad)}; expected {SOURCES}")

    def __len__(self) -> int:
        return int(self.centres_m.shape[0])

    def take(self, idx) -> "Berries":
        """The berries at ``idx`` (indices or a boolean mask), every field with them."""
        return Berries(self.centres_m[idx], self.radius_m[idx], self.uv_color[idx], self.score[idx], self.source[idx],
                       self.radius_rgb_m[idx], self.size_source[idx])


@dataclass(frozen=True)
class YieldFigures:
    """Per-frame yield: count, mean radius (mm, NaN if none), volume (ml), mass (g), radius histogram."""

    berry_count: int
    mean_radius_mm: float
    volume_ml: float
    mass_g: float
    histogram_edges_mm: tuple[float, ...]
    histogram_counts: tuple[int, ...]

    def to_dict(self) -> dict:
        return {"berry_count": self.berry_count,
                "mean_radius_mm": None if np.isnan(self.mean_radius_mm) else round(self.mean_radius_mm, 4),
                "volume_ml": round(self.volume_ml, 4), "mass_g": round(self.mass_g, 4)}


#: Radius histogram bin edges, millimetres (1 mm bins over the range of real berries).
HISTOGRAM_EDGES_MM = tuple(float(x) for x in np.arange(2.0, 15.0, 1.0))


def yield_figures(berries: Berries, density_g_per_ml: float) -> YieldFigures:
    """Count, mean radius, summed sphere volume and mass of one frame's berries."""
    r_mm = berries.radius_m * 1000.0
    n = len(berries)
    vol_ml = float(np.sum(4.0 / 3.0 * np.pi * (r_mm / 10.0) ** 3))  # cm^3 == ml
    counts, _ = np.histogram(r_mm, bins=np.asarray(HISTOGRAM_EDGES_MM))
    return YieldFigures(n, float(np.mean(r_mm)) if n else float("nan"), vol_ml, vol_ml * density_g_per_ml,
                        HISTOGRAM_EDGES_MM, tuple(int(c) for c in counts))
