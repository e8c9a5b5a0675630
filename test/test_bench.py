"""The benchmark framework and ``grape-yield bench``: well-formed figures (properties, not timings)."""

import json
import math
import subprocess
import sys
import time

import numpy as np

from grape_yield_ros import benchmarks
from grape_yield_ros.benchmarks import figure, selected, time_calls

KEYS = {"name", "value", "unit", "anchor", "anchor_value", "ratio"}


def check_figure(f):
    assert KEYS <= set(f), f
    assert isinstance(f["name"], str) and f["name"]
    assert isinstance(f["value"], float) and math.isfinite(f["value"]) and f["value"] > 0
    assert isinstance(f["unit"], str) and f["unit"]
    assert isinstance(f["anchor"], str) and f["anchor"]
    if isinstance(f["ratio"], str):
        assert f["ratio"].startswith("anchor not installed: ") and f["anchor_value"] is None
    elif f["anchor_value"] is not None:
        assert f["anchor_value"] > 0
        expect = f["anchor_value"] / f["value"] if f["unit"] in ("ms", "s") else f["value"] / f["anchor_value"]
        assert math.isclose(f["ratio"], expect, rel_tol=2e-3), f
    else:
        assert f["ratio"] is None


def test_bench_quick_only_registration_writes_well_formed_figures(tmp_path):
    out = tmp_path / "x.json"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "grape_yield_ros.cli", "bench", "--quick", "--only",
                           "registration_ms", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert time.perf_counter() - t0 < 120
    figs = json.loads(out.read_text())
    assert isinstance(figs, list) and [f["name"] for f in figs] == ["registration_ms"]
    for f in figs:
        check_figure(f)
        assert f["unit"] == "ms"
        assert "open3d" in f["anchor"]
        assert "cores" in f["machine"]
    # the table on stdout carries the same figure
    header = proc.stdout.splitlines()[0].split()
    assert header == ["name", "value", "unit", "anchor", "anchor_value", "ratio"]
    assert any(line.startswith("registration_ms ") for line in proc.stdout.splitlines())


def test_bench_only_unknown_name_fails(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "grape_yield_ros.cli", "bench", "--quick", "--only",
                           "no_such_figure"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "no figure matched" in proc.stderr


def test_figure_ratio_and_missing_anchor():
    f = figure("a_ms", 2.0, "ms", "other", 10.0)
    assert f["ratio"] == 5.0 and f["anchor_value"] == 10.0
    r = figure("b_fps", 30.0, "fps", "other", 10.0, rate=True)
    assert r["ratio"] == 3.0
    m = figure("c_ms", 2.0, "ms", "open3d", missing="open3d")
    assert m["ratio"] == "anchor not installed: open3d" and m["anchor_value"] is None
    n = figure("d_fps", 12.5, "fps", "—")
    assert n["ratio"] is None
    for x in (f, r, m, n):
        check_figure(x)


def test_selected_patterns():
    assert selected("registration_ms", None)
    assert selected("registration_ms", ["registration_ms"])
    assert not selected("registration_vs_numpy_ms", ["registration_ms"])
    assert selected("registration_vs_numpy_ms", ["registration*"])
    assert not selected("peaks_ms", ["registration*", "yolo_ms"])


def test_time_calls_medians_order_the_callables():
    slow = lambda: time.sleep(0.004)  # noqa: E731
    fast = lambda: None  # noqa: E731
    t_slow, t_fast = time_calls([slow, fast], repeats=6, warmup=1)
    assert t_slow >= 4.0 and t_fast < 1.0


def test_every_listed_module_declares_its_names():
    import importlib

    for name in benchmarks.MODULES:
        try:
            mod = importlib.import_module(f"grape_yield_ros.benchmarks.{name}")
        except ModuleNotFoundError:
            continue
        assert callable(mod.figures)
        assert isinstance(getattr(mod, "NAMES", ()), tuple)


def test_numpy_anchor_agrees_with_project():
    """The anchor does the same job: same winners (up to float32 rounding at pixel borders)."""
    from grape_yield_ros.benchmarks.registration import NumpyRegistration, make_calibration, make_color, make_scene
    from grape_yield_ros.core.registration import Registration

    for distorted in (False, True):
        calib = make_calibration(distorted=distorted)
        depth = make_scene(calib)
        color = make_color(640, 480)
        p1, c1, i1 = Registration(calib).colored_cloud(depth, color)
        p2, c2, i2 = NumpyRegistration(calib).colored_cloud(depth, color)
        common = np.intersect1d(i1, i2)
        assert common.size > 0.999 * max(i1.size, i2.size)
        a = np.searchsorted(i1, common)
        b = np.searchsorted(i2, common)
        np.testing.assert_allclose(p1[a], p2[b], atol=2e-5)
        assert np.mean(np.all(c1[a] == c2[b], axis=1)) > 0.999


def test_time_calls_raw_and_spread():
    slow = lambda: time.sleep(0.003)  # noqa: E731
    raw = benchmarks.time_calls_raw([slow, lambda: None], repeats=4, warmup=0, block=1)
    assert [len(ts) for ts in raw] == [4, 4]
    assert min(raw[0]) >= 3.0 and max(raw[1]) < 1.0
    s = benchmarks.spread([5.0, 1.0, 3.0])
    assert (s["median"], s["min"], s["max"], s["n"]) == (3.0, 1.0, 5.0, 3)
    assert s["min"] <= s["q1"] <= s["median"] <= s["q3"] <= s["max"] and s["iqr"] == s["q3"] - s["q1"]


def test_bench_scaling_quick_curves_fits_and_plot(tmp_path):
    """``bench --quick --only 'scaling*' --plot``: curve points over 50..500 berries and 640x480..4032x3024,
    a line fit and a log-log exponent per series, and a PNG with something drawn on it."""
    import cv2

    from grape_yield_ros.benchmarks import scaling
    from grape_yield_ros.cli import main

    out, png = tmp_path / "s.json", tmp_path / "s.png"
    assert main(["bench", "--quick", "--only", "scaling*", "--json", str(out), "--plot", str(png)]) == 0
    figs = json.loads(out.read_text())
    names = [f["name"] for f in figs]
    assert len(names) == len(set(names)) and set(names) <= set(scaling.NAMES)
    points = [f for f in figs if "@" in f["name"]]
    for f in figs:
        assert KEYS <= set(f) and f["anchor"] == "—" and f["ratio"] is None and "cores" in f["machine"]
        assert isinstance(f["value"], float) and math.isfinite(f["value"])
    for f in points:
        check_figure(f)                      # positive, finite, contract keys
        assert f["unit"] == "ms" and f["repeats"] >= 3
        assert 0 < f["min_ms"] <= f["value"] <= f["max_ms"] and f["spread_ms"] >= 0
    berries = {f["x"] for f in points if f["curve"] == "berries"}
    assert min(berries) == 50 and max(berries) == 500 and len(berries) >= 2   # --quick: the ends
    sizes = {f["size"] for f in points if f["curve"] == "pixels"}
    assert {"640x480", "4032x3024"} <= sizes
    assert {f["x_unit"] for f in points} == {"berries", "MP"}
    series = {(f["curve"], f["series"]) for f in points}
    assert {("berries", "sizing"), ("berries", "sizing_grown"), ("berries", "snapping"),
            ("pixels", "decode"), ("pixels", "registration"), ("pixels", "sizing"), ("pixels", "frame")} <= series
    for curve, stage in series:
        assert scaling.slope_name(curve, stage) in names and scaling.exponent_name(curve, stage) in names
    assert "scaling_berries_sizing_ms_per_berry" in names and "scaling_pixels_frame_ms_per_mp" in names
    # more berries cost more: the colour sizing of 500 berries takes longer than that of 50
    by = {f["name"]: f["value"] for f in figs}
    assert by["scaling_berries_sizing_ms@500"] > by["scaling_berries_sizing_ms@50"]
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] >= 400 and img.shape[1] >= 800
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 8              # curves in several colours, text
    assert 0.01 < np.mean(np.any(img < 200, axis=2)) < 0.5               # drawn on, not filled


def test_bench_plot_without_scaling_figures_fails(tmp_path):
    from grape_yield_ros.benchmarks.plot import scaling_plot, write_scaling_plot

    assert scaling_plot([figure("a_ms", 2.0, "ms", "—")]) is None
    assert not write_scaling_plot(tmp_path / "none.png", []) and not (tmp_path / "none.png").exists()


def test_scaling_bunch_is_n_touching_berries_in_view():
    from scipy.spatial import cKDTree

    from grape_yield_ros.benchmarks.scaling import SPACING_M, bunch
    from grape_yield_ros.benchmarks.registration import make_calibration
    from grape_yield_ros.core.registration import project

    cam = make_calibration().depth
    for n in (50, 500):
        C, r = bunch(n)
        assert C.shape == (n, 3) and r.shape == (n,)
        d, _ = cKDTree(C).query(C, k=2)
        assert abs(np.median(d[:, 1]) - SPACING_M) < 1e-3          # each touches its neighbours
        assert 0.3 < C[:, 2].min() and C[:, 2].max() < 0.5
        uv, ok = project(C, cam)
        assert ok.all() and (uv >= 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] < cam.height).all()
    small, big = bunch(50), bunch(500)
    np.testing.assert_array_equal(small[0], big[0][:50])             # the middle of the larger bunch
    np.testing.assert_array_equal(small[1], big[1][:50])
