"""`process --overlays --report`: pictures a grower can look at, offline."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from grape_yield_ros.cli import main

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "note10_field.mcap"


@pytest.mark.skipif(not SAMPLE.is_file(), reason="bundled sample bag missing")
def test_overlays_and_report(tmp_path):
    out = tmp_path / "out"
    assert main(["process", str(SAMPLE), "-o", str(out), "--detector", "peaks", "--no-mcap", "--overlays",
                 "--report", "--max-frames", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    pngs = sorted((out / "overlays").glob("*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000001.png"]
    img = cv2.imread(str(pngs[0]))
    assert img is not None and 900 <= img.shape[1] <= 1300
    assert not list(out.glob(".*.partial")) and not list((out / "overlays").glob(".*"))
    page = (out / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and page.count("<svg") >= 3
    # self-contained: nothing fetched from anywhere (no src/href to a URL; images are data URIs)
    assert not re.search(r"""(src|href)\s*=\s*["'](https?:)?//""", page)
    assert page.count('src="data:image/jpeg;base64,') == 2
    data = json.loads(re.search(r'<script type="application/json" id="spheres-data">(.*?)</script>', page).group(1))
    n0 = summary["frames"][0]["berry_count"]
    assert len(data["0"]) == n0 and all(len(s) == 5 for s in data["0"])
    assert f"<td>{summary['totals']['berry_count']}</td>" in page
    assert "GPS fix" in page                          # the sample's captures are GPS-tagged: a map


def test_overlay_draws_each_berry_at_its_projection():
    from grape_yield_ros.core.berries import Berries
    from grape_yield_ros.core.types import Calibration, CameraModel
    from grape_yield_ros.report import overlay

    cam = CameraModel(400, 300, [[300, 0, 200], [0, 300, 150], [0, 0, 1]])
    calib = Calibration(cam, cam, np.eye(3), np.zeros(3))
    b = Berries(np.array([[0.0, 0.0, 0.3]]), 0.01, np.zeros((1, 2)), 1.0, "peak")
    img = overlay(np.zeros((300, 400, 3), np.uint8), b, calib)
    ys, xs = np.nonzero(img.any(axis=2))
    # a circle of radius f r / z = 10 px around the image centre
    r = np.hypot(xs - 200, ys - 150)
    assert len(xs) > 30 and np.all(np.abs(r - 10) < 2.5)
