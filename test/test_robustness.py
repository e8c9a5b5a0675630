"""``grape-yield robustness``: the matrix runs end to end and its figures are the scorer's."""

import json

import numpy as np

from grape_yield_ros.cli import main
from grape_yield_ros.evaluate import score_frame
from grape_yield_ros.robustness import Job, summarise_cell


def test_the_matrix_runs_and_writes_its_json(tmp_path, capsys):
    out = tmp_path / "m.json"
    rc = main(["robustness", "--variants", "correlated_1px", "--profiles", "note10", "--seeds", "7",
               "--vine-seeds", "8", "--frames", "2", "--vine-frames", "1", "--workers", "1",
               "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    (cell,) = rep["cells"]
    assert cell["variant"] == "correlated_1px" and cell["field_frames"] == 2 and cell["vine_frames"] == 1
    assert 0.0 <= cell["precision"] <= 1.0 and 0.0 <= cell["recall"] <= 1.0
    assert {"recall_by_range_m", "recall_by_visible", "recall_by_radius_px", "meets"} <= set(cell)
    assert "| correlated_1px | note10 | 2 |" in capsys.readouterr().out
    # the cached bags are reused: a second run simulates nothing and gives the same figures
    bags = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert main(["robustness", "--variants", "correlated_1px", "--profiles", "note10", "--seeds", "7",
                 "--vine-seeds", "8", "--frames", "2", "--vine-frames", "1", "--workers", "1",
                 "--cache", str(tmp_path / "cache"), "--json", str(out)]) == 0
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == bags
    assert json.loads(out.read_text())["cells"][0]["tp"] == cell["tp"]


def test_a_cell_counts_as_the_scorer_does():
    truth = {"frame": 0, "calibration": {"color": {"K": [500, 0, 50, 0, 500, 50, 0, 0, 1]},
                                         "depth": {"K": [500, 0, 50, 0, 500, 50, 0, 0, 1]},
                                         "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "T": [0, 0, 0]},
             "berries": [{"uv_color": [50, 50], "centre_m": [0, 0, 0.3], "radius_mm": 7, "visible_color": 1.0,
                          "of_interest": True}]}
    s = score_frame(np.array([[50.0, 50.0], [10.0, 10.0]]), truth)
    frames = [{"frame": 0, "counted": s.counted, "detected": s.detected, "tp": s.tp, "fp": s.fp,
               "ignored": s.ignored, "depth_stage_ms": 1.0}]
    cell = summarise_cell([{"job": Job("default", "note10", "field", 1, 1).__dict__, "frames": frames,
                            "berries": [(0.3, 1.0, 11.7, True)]},
                           {"job": Job("default", "note10", "vine", 2, 1).__dict__,
                            "frames": [dict(frames[0], fp=3, tp=0, counted=0)], "berries": []}])
    assert cell["precision"] == 0.5 and cell["recall"] == 1.0
    assert cell["max_vine_fp_per_frame"] == 3 and cell["meets"]["max_vine_fp_per_frame"] is False
    assert cell["recall_by_range_m"] == [{"from": 0.3, "to": 0.35, "n": 1, "recall": 1.0}]
