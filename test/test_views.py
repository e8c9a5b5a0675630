"""Berries seen in several frames counted once: registration of berry clouds, distinct totals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from grape_yield_ros.core.params import ViewsParams
from grape_yield_ros.core.views import distinct_berries, register

R = 0.007
LAB = Path(__file__).resolve().parents[1] / "bags" / "note10_lab.mcap"


def _bunch(rng, n=60, centre=(0.0, 0.0, 0.25)):
    """Berry centres packed on a bunch's near face (a hemisphere shell, ~2R apart)."""
    pts = []
    while len(pts) < n:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if d[2] > 0:
            continue                                  # the face towards the camera
        p = np.asarray(centre) + 0.05 * d
        if all(np.linalg.norm(p - q) > 1.8 * R for q in pts):
            pts.append(p)
    return np.array(pts)


def _turn(C, deg, axis_point):
    """The bunch turned about a vertical (y) axis through ``axis_point`` (a turntable step)."""
    a = np.radians(deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return (C - axis_point) @ Ry.T + axis_point


def test_register_recovers_a_turntable_step_and_refuses_another_bunch():
    rng = np.random.default_rng(1)
    C = _bunch(rng)
    C2 = _turn(C, 10, np.array([0.0, 0.0, 0.25])) + rng.normal(0, 0.0005, C.shape)
    reg = register(C2, C, 0.6 * R)
    assert reg.overlap > 0.9 and reg.rms < 1.5e-3
    other = _bunch(np.random.default_rng(7))
    assert register(other, C, 0.6 * R).overlap < ViewsParams().min_overlap


def test_distinct_berries_counts_a_berry_seen_twice_once():
    rng = np.random.default_rng(2)
    axis = np.array([0.0, 0.0, 0.25])
    full = _bunch(rng, 70)
    # three turntable views, 10 degrees apart, each seeing 50 of the 70 (a different 50)
    frames, seen = [], set()
    for k in range(3):
        idx = np.sort(rng.choice(70, 50, replace=False))
        seen |= set(idx.tolist())
        C = _turn(full[idx], 10 * k, axis) + rng.normal(0, 0.0004, (50, 3))
        frames.append((k, C, np.full(50, R)))
    # then another bunch somewhere else (a new scene), seen once
    other = _bunch(np.random.default_rng(9), 40, centre=(0.05, 0.02, 0.30))
    frames.append((3, other, np.full(40, 0.006)))
    res = distinct_berries(frames, R, ViewsParams())
    assert [g["frames"] for g in res["groups"]] == [[0, 1, 2], [3]]
    assert abs(res["groups"][0]["berry_count"] - len(seen)) <= 2
    assert res["groups"][1]["berry_count"] == 40
    assert res["berry_count"] == res["groups"][0]["berry_count"] + 40
    vol_other = 40 * 4 / 3 * np.pi * 0.6 ** 3
    assert res["groups"][1]["volume_ml"] == pytest.approx(vol_other, rel=1e-3)


def test_too_few_berries_in_one_place_are_unresolved_not_summed():
    rng = np.random.default_rng(3)
    C = _bunch(rng, 5)
    frames = [(0, C, np.full(5, R)), (1, C + 0.001, np.full(5, R)), (2, C[:4], np.full(4, R))]
    res = distinct_berries(frames, R, ViewsParams())
    assert len(res["groups"]) == 1 and res["groups"][0]["unresolved"] and res["berry_count"] == 5


@pytest.mark.skipif(not LAB.is_file(), reason="bundled lab sample missing")
def test_process_counts_the_turntable_bunch_once(tmp_path):
    from grape_yield_ros.cli import main
    from grape_yield_ros.evaluate import evaluate

    out = tmp_path / "lab"
    assert main(["process", str(LAB), "-o", str(out), "--detector", "peaks", "--no-mcap"]) == 0
    tot = json.loads((out / "summary.json").read_text())["totals"]
    assert tot["bunches"] == 1 and tot["frames_sum"]["berry_count"] > 3 * tot["berry_count"]
    r = evaluate(out, LAB.with_suffix(".truth.json"))
    d = r["distinct"]
    assert d["truth_scenes"] == 1 and abs(d["berries"] - d["truth_berries"]) <= 0.2 * d["truth_berries"]
