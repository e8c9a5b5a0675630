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
