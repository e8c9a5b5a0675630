"""Offline outputs of ``grape-yield process`` (contract section 3).

``OUT/berries.csv``, ``OUT/summary.json`` and ``OUT/output.mcap``. Everything is
written under temporary names and renamed into place by :meth:`ResultWriter.close`,
which also runs when processing stops on an error: the frames done before the error
are kept, and ``summary.json`` says what went wrong. Nothing half-written is left
under a final name.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from .. import __version__
from ..core.berries import Berries, YieldFigures

CSV_COLUMNS = ("frame", "stamp_ns", "berry_id", "x_m", "y_m", "z_m", "radius_mm", "radius_rgb_mm",
               "u", "v", "score", "source")


def _fmt(x: float, nd: int) -> str:
    return "" if not np.isfinite(x) else f"{x:.{nd}f}"


class ResultWriter:
    """Streams per-frame results to ``out_dir``; call :meth:`close` (or use ``with``)."""

    def __init__(self, out_dir, *, config: dict, versions: dict | None = None, mcap: bool = True):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self._csv_tmp = self.out / ".berries.csv.partial"
        self._csv_fh = open(self._csv_tmp, "w", newline="")
        self._csv = csv.writer(self._csv_fh)
        self._csv.writerow(CSV_COLUMNS)
        self.frames: list[dict] = []
        self.config = config
        self.versions = {"grape_yield_ros": __version__, **(versions or {})}
        self.error: str | None = None
        self.bag = None
        if mcap:
            from .writer import OutputBagWriter

            self.bag = OutputBagWriter(self.out / "output.mcap", overwrite=True)
        self._closed = False

    def add_frame(self, frame_index: int, stamp_ns: int, berries: Berries, figures: YieldFigures,
                  messages: list[tuple[str, str, object]] = (), extra: dict | None = None) -> None:
        """Record one frame: its berries (csv rows), figures (summary, plus ``extra`` keys such
        as the GPS fix) and output messages."""
        rgb_mm = berries.radius_rgb_m * 1000.0
        for i in range(len(berries)):
            x, y, z = berries.centres_m[i]
            self._csv.writerow([frame_index, stamp_ns, i, f"{x:.5f}", f"{y:.5f}", f"{z:.5f}",
                                _fmt(berries.radius_m[i] * 1000.0, 3), _fmt(rgb_mm[i], 3),
                                _fmt(berries.uv_color[i, 0], 2), _fmt(berries.uv_color[i, 1], 2),
                                _fmt(berries.score[i], 4), berries.source[i]])
        self._csv_fh.flush()
        self.frames.append({"frame": frame_index, "stamp_ns": int(stamp_ns), **figures.to_dict(), **(extra or {})})
        if self.bag is not None:
            for topic, msgtype, msg in messages:
                self.bag.write(topic, msgtype, msg, stamp_ns)

    def totals(self) -> dict:
        n = [f["berry_count"] for f in self.frames]
        radii = [f["mean_radius_mm"] for f in self.frames if f["mean_radius_mm"] is not None]
        return {"frames": len(self.frames), "berry_count": int(sum(n)),
                "mean_berries_per_frame": round(float(np.mean(n)), 3) if n else 0.0,
                "mean_radius_mm": round(float(np.mean(radii)), 4) if radii else None,
                "volume_ml": round(float(sum(f["volume_ml"] for f in self.frames)), 4),
                "mass_g": round(float(sum(f["mass_g"] for f in self.frames)), 4)}

    def close(self, error: str | None = None, extra: dict | None = None) -> None:
        """Finish every file and move it into place (also after an error)."""
        if self._closed:
            return
        self._closed = True
        self.error = error
        self._csv_fh.close()
        os.replace(self._csv_tmp, self.out / "berries.csv")
        if self.bag is not None:
            self.bag.close()
        summary = {"frames": self.frames, "totals": self.totals(), "config": self.config,
                   "versions": self.versions, **(extra or {})}
        if error:
            summary["error"] = error
        tmp = self.out / ".summary.json.partial"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, self.out / "summary.json")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(error=None if exc is None else f"{type(exc).__name__}: {exc}")
        return False
