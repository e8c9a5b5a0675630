"""Scoring against simulator truth (grape_yield_ros.evaluate)."""

import numpy as np

from grape_yield_ros.evaluate import r_squared_fit, r_squared_identity, score_frame, summarise


def _truth_frame():
    K = [1000.0, 0, 500, 0, 1000.0, 400, 0, 0, 1]
    berries = []
    for i, (u, vis, interest) in enumerate([(100, 0.9, True), (200, 0.5, True), (300, 0.1, True), (400, 0.9, False)]):
        berries.append({"centre_m": [0, 0, 0.25], "radius_mm": 7.0, "uv_color": [u, 100],
                        "visible_color": vis, "of_interest": interest})
    return {"frame": 0, "berries": berries,
            "calibration": {"color": {"K": K}, "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "T": [0, 0, 0]}}


def test_score_counts_tp_fp_and_ignores_background_and_hidden_berries():
    # projected radius = 7 mm * 1000 px / 0.25 m = 28 px
    det = np.array([[105, 100], [110, 100],   # two on berry 0: one TP, the second an FP (one-to-one)
                    [220, 110],               # TP on berry 1 (22 px away, inside 28 px)
                    [300, 100],               # berry 2 is 10 % visible: ignored
                    [400, 100],               # berry 3 is another bunch: ignored
                    [700, 700]])              # nothing there: FP
    s = score_frame(det, _truth_frame())
    assert (s.counted, s.detected, s.tp, s.fp, s.ignored) == (2, 6, 2, 2, 2)
    assert score_frame(np.zeros((0, 2)), _truth_frame()).tp == 0


def test_r2_definitions():
    x = np.array([10, 20, 30, 40.0])
    assert abs(r_squared_fit(x, 0.5 * x + 3) - 1.0) < 1e-12       # a biased but linear count fits perfectly
    assert r_squared_identity(x, 0.5 * x + 3) < 0.5               # but is far from the 1:1 line
    assert abs(r_squared_identity(x, x) - 1.0) < 1e-12


def test_summary_precision_recall():
    s = score_frame(np.array([[100, 100], [700, 700]]), _truth_frame())
    tot = summarise([s])
    assert tot["precision"] == 0.5 and tot["recall"] == 0.5


def test_a_detection_belongs_to_the_visible_berry_not_the_hidden_one_behind_it():
    # berry 0 (visible, counted) at 0.25 m; a berry hidden right behind it (30 mm further) projects
    # 3 px from the detection, berry 0's centre 6 px: by the image alone the hidden one wins
    K = [1000.0, 0, 500, 0, 1000.0, 400, 0, 0, 1]
    front = {"centre_m": [0, 0, 0.25], "radius_mm": 7.0, "uv_color": [500, 400], "visible_color": 0.95,
             "of_interest": True}
    hidden = {"centre_m": [0, 0, 0.28], "radius_mm": 7.0, "uv_color": [503, 400], "visible_color": 0.02,
              "of_interest": True}
    tf = {"frame": 0, "berries": [front, hidden],
          "calibration": {"color": {"K": K}, "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "T": [0, 0, 0]}}
    det = np.array([[506.0, 400.0]])
    s = score_frame(det, tf)
    assert (s.tp, s.ignored) == (0, 1)
    s = score_frame(det, tf, det_xyz=np.array([[0.0, 0.0, 0.252]]))
    assert (s.tp, s.fp, s.ignored) == (1, 0, 0)
    # a 3D centre far from every berry: nothing to match
    s = score_frame(det, tf, det_xyz=np.array([[0.0, 0.0, 0.40]]))
    assert (s.tp, s.fp) == (0, 1)
    # unknown 3D centre (NaN): the image alone decides
    s = score_frame(det, tf, det_xyz=np.full((1, 3), np.nan))
    assert (s.tp, s.ignored) == (0, 1)
    # touching berries one behind the other: the hidden one (12 mm further) is within the 3D gate
    # too, and nearer in the image; the detection is 1 mm from the front one's centre, so it is
    # the front one's
    tf["berries"][1] = dict(hidden, centre_m=[0, 0, 0.262])
    s = score_frame(det, tf, det_xyz=np.array([[0.0, 0.0, 0.251]]))
    assert (s.tp, s.fp, s.ignored) == (1, 0, 0)
    s = score_frame(det, tf, det_xyz=np.array([[0.0, 0.0, 0.261]]))
    assert (s.tp, s.fp, s.ignored) == (0, 0, 1)
