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


def capture_features(frames: list[dict], **props) -> list[dict]:
    """GeoJSON (RFC 7946) Point features, one per frame of ``summary.json`` that has a GPS position
    (``gps``: longitude first, then latitude and the altitude), with its frame, stamp, berry count
    and mass and ``props``. A frame without a position gives no feature: none is invented."""
    out = []
    for f in frames:
        gps = f.get("gps")
        if not gps:
            continue
        xyz = [gps["longitude"], gps["latitude"]] + ([gps["altitude"]] if gps.get("altitude") is not None else [])
        out.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": xyz},
                    "properties": {**props, "frame": f["frame"], "stamp_ns": f["stamp_ns"],
                                   "berry_count": f["berry_count"], "mass_g": f["mass_g"]}})
    return out


def feature_collection(features: list[dict], **members) -> str:
    """A GeoJSON FeatureCollection document (``members``: foreign members such as a count of the
    captures without a fix)."""
    return json.dumps({"type": "FeatureCollection", **members, "features": features}) + "\n"


class ResultWriter:
    """Streams per-frame results to ``out_dir``; call :meth:`close` (or use ``with``)."""

    def __init__(self, out_dir, *, config: dict, versions: dict | None = None, mcap: bool = True,
                 views=None, prior_radius_m: float = 7e-3, density_g_per_ml: float = 1.08, geojson: bool = False):
        """``views``: :class:`..core.params.ViewsParams` (None: the totals are the frames' sum);
        ``density_g_per_ml`` turns the distinct berries' volume into mass; ``geojson``: also
        ``captures.geojson``, a Point per capture with a GPS position."""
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
        self.views, self.prior, self.density = views, prior_radius_m, density_g_per_ml
        self._spheres: dict[str, list] = {}      # bag -> [(frame, centres, radii)] for the distinct count
        if mcap:
            from .writer import OutputBagWriter

            self.bag = OutputBagWriter(self.out / "output.mcap", overwrite=True)
        self.geojson = geojson
        self._closed = False
        self._totals: dict | None = None       # fixed by close()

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
        self._spheres.setdefault(str((extra or {}).get("bag", "")), []).append(
            (frame_index, berries.centres_m.copy(), berries.radius_m.copy()))
        if self.bag is not None:
            for topic, msgtype, msg in messages:
                self.bag.write(topic, msgtype, msg, stamp_ns)

    def totals(self) -> dict:
        """The bag's totals. ``berry_count``, ``volume_ml`` and ``mass_g`` count each berry once: frames
        that show one bunch (registered onto each other, :mod:`..core.views`) give its distinct berries,
        not the sum of its views; ``views`` says which frames were taken as one bunch, and
        ``frames_sum`` what summing the frames would give."""
        if self._totals is not None:
            return self._totals
        n = [f["berry_count"] for f in self.frames]
        radii = [f["mean_radius_mm"] for f in self.frames if f["mean_radius_mm"] is not None]
        frames_sum = {"berry_count": int(sum(n)), "volume_ml": round(float(sum(f["volume_ml"] for f in self.frames)), 4),
                      "mass_g": round(float(sum(f["mass_g"] for f in self.frames)), 4)}
        out = {"frames": len(self.frames), **frames_sum,
               "mean_berries_per_frame": round(float(np.mean(n)), 3) if n else 0.0,
               "mean_radius_mm": round(float(np.mean(radii)), 4) if radii else None}
        if self.views is None or not self.views.enabled:
            out["counting"] = "sum of frames (views.enabled is off: a berry seen in two frames counts twice)"
            return out
        from ..core.views import distinct_berries

        groups = []
        for bag, frames in self._spheres.items():
            res = distinct_berries(frames, self.prior, self.views)
            groups += [{"bag": bag, **g} for g in res["groups"]]
        vol = float(sum(g["volume_ml"] for g in groups))
        unresolved = [g["frames"] for g in groups if g["unresolved"]]
        out.update({"berry_count": int(sum(g["berry_count"] for g in groups)), "volume_ml": round(vol, 4),
                    "mass_g": round(vol * self.density, 4), "frames_sum": frames_sum,
                    "counting": "distinct berries: frames that show one bunch count its berries once",
                    "bunches": len(groups), "views": groups})
        if unresolved:
            out["overlap_unresolved"] = (f"{len(unresolved)} group(s) of frames show one bunch with too few berries "
                                         "to tell them apart: each counts its largest frame, not the sum")
        return out

    def close(self, error: str | None = None, extra: dict | None = None) -> None:
        """Finish every file and move it into place (also after an error). Where finishing fails
        (a full disk), no temporary file is left behind and the error goes on to the caller."""
        if self._closed:
            return
        self._closed = True
        self.error = error
        summary_tmp, geo_tmp = self.out / ".summary.json.partial", self.out / ".captures.geojson.partial"
        try:
            self._csv_fh.close()
            if self.bag is not None:
                self.bag.close()
            self._totals = self.totals()
            located = sum(1 for f in self.frames if f.get("gps"))
            summary = {"frames": self.frames, "totals": self._totals, "config": self.config,
                       "versions": self.versions, **(extra or {}),
                       "gps": {"captures_with_fix": located, "captures_without_fix": len(self.frames) - located,
                               "note": "a capture without a GPS fix has gps null and no position: none is invented"}}
            if error:
                summary["error"] = error
            summary_tmp.write_text(json.dumps(summary, indent=2) + "\n")
            if self.geojson:
                geo_tmp.write_text(feature_collection(capture_features(self.frames),
                                                      captures_without_fix=len(self.frames) - located))
                os.replace(geo_tmp, self.out / "captures.geojson")
            os.replace(self._csv_tmp, self.out / "berries.csv")
            os.replace(summary_tmp, self.out / "summary.json")
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Remove every temporary file (the final names keep what they held)."""
        self._closed = True
        if not self._csv_fh.closed:
            try:
                self._csv_fh.close()
            except OSError:
                pass
        if self.bag is not None:
            self.bag.abort()
        for tmp in (self._csv_tmp, self.out / ".summary.json.partial", self.out / ".captures.geojson.partial"):
            tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(error=None if exc is None else f"{type(exc).__name__}: {exc}")
        return False
