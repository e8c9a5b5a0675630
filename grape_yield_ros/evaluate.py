"""Scoring ``process`` outputs against simulator ground truth (contract sections 3 and 6).

Counted berries (the paper's manual count, s.3 and s.4.3): truth berries of the bunch of
interest that are at least ``min_visible`` visible in the colour image. A detection
matches a truth berry when its colour-image centre lies within that berry's projected
radius (``match_factor`` x radius_mm x f / z) of the berry's projected centre and, where
the detection's 3D centre is known (``berries.csv`` ``x_m, y_m, z_m``), that centre lies
within ``depth_gate_radii`` radii of the berry's (a berry hidden right behind a visible one
projects to the same pixel: the detection belongs to the one it is on); matching is
one-to-one, nearest first. Then, per frame:

* TP: detections matched to a counted berry;
* FP: detections matched to no truth berry at all (a leaf, the rachis, netting; a
  second detection on one berry also counts here);
* ignored: detections on a truth berry that is not counted (other bunches, berries
  hidden below ``min_visible``), as the paper ignored background bunches.

Precision is TP / (TP + FP), recall TP / counted. Count R^2 is given two ways: of the
linear fit of TP against the counted berries (the paper's Fig. 9a / 17a), and against
the 1:1 line of detected (TP + FP) vs counted (stricter: a biased count loses).

Sizes (:func:`size_records`), over the TPs: radius error against the truth's
volume-equivalent radius (MAE, bias in % of the mean true radius), 3D centre error, and
per frame the error of the TPs' summed sphere volume against their true volume (the sizing's
own share of the volume error; missed berries are the recall's). Each beside a constant
``prior_mm`` radius on the same berries, the baseline a sizing method has to beat.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import GrapeYieldError


@dataclass(frozen=True)
class FrameScore:
    frame: int
    counted: int
    detected: int
    tp: int
    fp: int
    ignored: int


def _match(det_uv: np.ndarray, true_uv: np.ndarray, true_r_px: np.ndarray, gate: np.ndarray | None = None,
           key: np.ndarray | None = None) -> dict[int, int]:
    """Greedy nearest-first one-to-one matching of detections to truth within each truth radius
    (and where ``gate`` (n_det, n_true) bool is given, only the pairs it allows). Nearest by
    image distance, or by ``key`` (n_det, n_true) where given."""
    if len(det_uv) == 0 or len(true_uv) == 0:
        return {}
    d = np.linalg.norm(det_uv[:, None, :] - true_uv[None, :, :], axis=2)
    ok = d <= true_r_px[None, :]
    if gate is not None:
        ok &= gate
    cand = np.argwhere(ok)
    order = np.argsort((d if key is None else key)[ok], kind="stable")
    out: dict[int, int] = {}
    used: set[int] = set()
    for i, j in cand[order]:
        if i not in out and j not in used:
            out[int(i)] = int(j)
            used.add(int(j))
    return out


def score_frame(det_uv: np.ndarray, truth_frame: dict, *, min_visible: float = 0.3,
                match_factor: float = 1.0, det_xyz: np.ndarray | None = None,
                depth_gate_radii: float = 2.0) -> FrameScore:
    """Score one frame's detections (colour-image centres, (N, 2) px; optional 3D centres in
    the depth optical frame ``det_xyz`` (N, 3) m, NaN rows unknown) against its truth."""
    m, counted, n_det = match_frame(det_uv, truth_frame, min_visible=min_visible, match_factor=match_factor,
                                    det_xyz=det_xyz, depth_gate_radii=depth_gate_radii)
    return _score(truth_frame, m, counted, n_det)


def _score(truth_frame: dict, m: dict[int, int], counted: np.ndarray, n_det: int) -> FrameScore:
    tp = sum(1 for j in m.values() if counted[j])
    return FrameScore(int(truth_frame["frame"]), int(counted.sum()), n_det, tp, n_det - len(m), len(m) - tp)


def match_frame(det_uv: np.ndarray, truth_frame: dict, *, min_visible: float = 0.3, match_factor: float = 1.0,
                det_xyz: np.ndarray | None = None, depth_gate_radii: float = 2.0
                ) -> tuple[dict[int, int], np.ndarray, int]:
    """The matching behind :func:`score_frame`: ``({detection (finite rows, in order): truth berry},
    counted (n_true,) bool, number of finite detections)``."""
    berries = truth_frame["berries"]
    K = np.asarray(truth_frame["calibration"]["color"]["K"], dtype=np.float64).reshape(3, 3)
    f = 0.5 * (K[0, 0] + K[1, 1])
    R = np.asarray(truth_frame["calibration"]["R"], dtype=np.float64).reshape(3, 3)
    T = np.asarray(truth_frame["calibration"]["T"], dtype=np.float64)
    if berries:
        uv = np.array([b["uv_color"] for b in berries], dtype=np.float64)
        c = np.array([b["centre_m"] for b in berries], dtype=np.float64) @ R.T + T
        r_px = match_factor * np.array([b["radius_mm"] for b in berries]) * 1e-3 * f / np.maximum(c[:, 2], 1e-6)
        counted = np.array([bool(b["of_interest"]) and b["visible_color"] >= min_visible for b in berries])
    else:
        uv, r_px, counted = np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool)
    det = np.asarray(det_uv, dtype=np.float64).reshape(-1, 2)
    fin = np.all(np.isfinite(det), axis=1)
    det = det[fin]
    gate = None
    if det_xyz is not None and berries:
        xyz = np.asarray(det_xyz, dtype=np.float64).reshape(-1, 3)[fin]
        tc = np.array([b["centre_m"] for b in berries], dtype=np.float64)
        tr = np.array([b["radius_mm"] for b in berries]) * 1e-3
        dist = np.linalg.norm(xyz[:, None, :] - tc[None, :, :], axis=2)
        gate = ~(dist > depth_gate_radii * tr[None, :])           # unknown (NaN) centres: no gate
        # nearest in 3D (in truth radii) first, so that a detection at a visible berry is not taken
        # by a hidden one behind it whose centre happens to project nearer; unknown centres: in the
        # image (in truth radii there too)
        img = np.linalg.norm(det[:, None, :] - uv[None, :, :], axis=2) / np.maximum(r_px[None, :], 1e-9)
        key = np.where(np.isfinite(dist), dist / tr[None, :], img)
    else:
        key = None
    return _match(det, uv, r_px, gate, key), counted, len(det)


def r_squared_fit(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of the least-squares line y ~ a x + b (NaN with < 3 points or no spread)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0:
        return float("nan")
    a, b = np.polyfit(x, y, 1)
    ss_res = float(np.sum((y - (a * x + b)) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")


def r_squared_identity(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of y against the 1:1 line y = x (can be negative)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - x) ** 2)) / ss_tot if len(x) >= 3 and ss_tot > 0 else float("nan")


def summarise(scores: list[FrameScore]) -> dict:
    tp = np.array([s.tp for s in scores])
    fp = np.array([s.fp for s in scores])
    counted = np.array([s.counted for s in scores])
    det = tp + fp
    with np.errstate(invalid="ignore", divide="ignore"):
        prec_frames = np.where(det > 0, tp / np.maximum(det, 1), np.nan)
    return {
        "frames": len(scores),
        "counted": int(counted.sum()), "tp": int(tp.sum()), "fp": int(fp.sum()),
        "ignored": int(sum(s.ignored for s in scores)),
        "precision": float(tp.sum() / det.sum()) if det.sum() else float("nan"),
        "mean_frame_precision": float(np.nanmean(prec_frames)) if np.any(det > 0) else float("nan"),
        "recall": float(tp.sum() / counted.sum()) if counted.sum() else float("nan"),
        "r2_fit_tp_vs_counted": r_squared_fit(counted, tp),
        "r2_identity_detected_vs_counted": r_squared_identity(counted, det),
        "max_fp_per_frame": int(fp.max()) if len(fp) else 0,
    }


def size_records(det: np.ndarray, truth_frame: dict, match: dict[int, int], counted: np.ndarray) -> dict:
    """Per TP of one frame: estimated and true radius (mm), centre error (mm); ``det`` (N, 6) as
    :func:`read_detections` gives it (finite ``u, v`` rows, in the order matched)."""
    tb = truth_frame["berries"]
    pairs = [(i, j) for i, j in match.items() if counted[j] and np.isfinite(det[i, 5])]
    est = np.array([det[i, 5] for i, _ in pairs])
    true = np.array([tb[j]["radius_mm"] for _, j in pairs])
    cerr = np.array([np.linalg.norm(det[i, 2:5] - np.asarray(tb[j]["centre_m"])) * 1e3 for i, j in pairs])
    return {"frame": int(truth_frame["frame"]), "est_mm": est.tolist(), "true_mm": true.tolist(),
            "centre_err_mm": cerr.tolist()}


def summarise_sizes(records: list[dict], prior_mm: float = 7.0) -> dict:
    """Radius MAE and bias, centre error and per-frame volume error over size records, with the
    constant-``prior_mm`` baseline on the same berries."""
    est = np.concatenate([np.asarray(r["est_mm"], float) for r in records]) if records else np.zeros(0)
    true = np.concatenate([np.asarray(r["true_mm"], float) for r in records]) if records else np.zeros(0)
    cerr = np.concatenate([np.asarray(r["centre_err_mm"], float) for r in records]) if records else np.zeros(0)
    if len(true) == 0:
        return {"berries": 0}

    def vol_err(r, key):
        t = np.sum(np.asarray(r["true_mm"]) ** 3)
        e = np.sum(np.asarray(r[key]) ** 3) if key else prior_mm ** 3 * len(r["true_mm"])
        return abs(e / t - 1.0)

    frames = [r for r in records if len(r["true_mm"])]
    ve = np.array([vol_err(r, "est_mm") for r in frames])
    vp = np.array([vol_err(r, None) for r in frames])
    small = true < np.percentile(true, 10)
    return {"berries": int(len(true)), "frames": len(frames),
            "radius_mae_mm": float(np.mean(np.abs(est - true))),
            "radius_bias_pct": float(100.0 * (np.mean(est) / np.mean(true) - 1.0)),
            "radius_corr": float(np.corrcoef(est, true)[0, 1]) if np.ptp(est) > 0 and np.ptp(true) > 0 else float("nan"),
            "smallest_tenth_mae_mm": float(np.mean(np.abs(est - true)[small])) if small.any() else float("nan"),
            "volume_err_pct_median": float(100.0 * np.median(ve)), "volume_err_pct_max": float(100.0 * np.max(ve)),
            "centre_err_mm_median": float(np.median(cerr)), "centre_err_mm_mean": float(np.mean(cerr)),
            "prior_mm": prior_mm, "prior_radius_mae_mm": float(np.mean(np.abs(prior_mm - true))),
            "prior_radius_bias_pct": float(100.0 * (prior_mm / np.mean(true) - 1.0)),
            "prior_smallest_tenth_mae_mm": float(np.mean(np.abs(prior_mm - true)[small])) if small.any() else float("nan"),
            "prior_volume_err_pct_median": float(100.0 * np.median(vp))}


def truth_distinct(truth: dict, min_visible: float = 0.3) -> list[dict]:
    """The truth's scenes (runs of frames with the same berries: a turntable's views, a rover's
    frames of one bunch) and the distinct counted berries of each, over all its frames."""
    scenes: list[dict] = []
    last = None
    for tf in truth["frames"]:
        key = tuple(round(float(b["radius_mm"]), 3) for b in tf["berries"])
        seen = {i for i, b in enumerate(tf["berries"]) if b["of_interest"] and b["visible_color"] >= min_visible}
        if scenes and key == last:
            scenes[-1]["frames"].append(int(tf["frame"]))
            scenes[-1]["_seen"] |= seen
        else:
            scenes.append({"frames": [int(tf["frame"])], "_seen": set(seen)})
        last = key
    return [{"frames": s["frames"], "berry_count": len(s["_seen"])} for s in scenes]


def read_detections(out_dir) -> dict[int, np.ndarray]:
    """``{frame: (N, 6) colour u, v, centre x, y, z (m, depth optical frame), radius (mm)}`` from
    ``OUT/berries.csv``."""
    path = Path(out_dir) / "berries.csv"
    if not path.is_file():
        raise GrapeYieldError(f"{path}: no berries.csv (is this a `grape-yield process` output directory?)")
    per: dict[int, list] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            vals = tuple(float(row[c]) if row.get(c) else np.nan
                         for c in ("u", "v", "x_m", "y_m", "z_m", "radius_mm"))
            per.setdefault(int(row["frame"]), []).append(vals)
    return {k: np.array(v, dtype=np.float64).reshape(-1, 6) for k, v in per.items()}


def evaluate(out_dir, truth_path, *, frame_offset: int = 0, min_visible: float = 0.3, prior_mm: float = 7.0) -> dict:
    """Score one ``process`` output directory against one truth file.

    ``frame_offset``: the output's frame number of the truth's frame 0 (``process`` numbers
    frames across all its bags).
    """
    truth = json.loads(Path(truth_path).read_text())
    dets = read_detections(out_dir)
    summary = json.loads((Path(out_dir) / "summary.json").read_text())
    processed = {f["frame"] for f in summary["frames"]}
    scores, sizes = [], []
    for tf in truth["frames"]:
        k = int(tf["frame"]) + frame_offset
        if k not in processed:
            continue
        det = dets.get(k, np.zeros((0, 6)))
        m, counted, n_det = match_frame(det[:, :2], tf, min_visible=min_visible, det_xyz=det[:, 2:5])
        scores.append(_score(tf, m, counted, n_det))
        sizes.append(size_records(det[np.all(np.isfinite(det[:, :2]), axis=1)], tf, m, counted))
    # the bag's distinct berries (each counted once over the frames that show it) against the truth's
    frames = {int(tf["frame"]) + frame_offset for tf in truth["frames"]}
    groups = [g for g in summary.get("totals", {}).get("views", []) if set(g["frames"]) <= frames]
    scenes = truth_distinct(truth, min_visible)
    distinct = {"truth_scenes": len(scenes), "truth_berries": int(sum(s["berry_count"] for s in scenes)),
                "bunches": len(groups) if groups else None,
                "berries": int(sum(g["berry_count"] for g in groups)) if groups else None,
                "frames_sum": int(sum(f["berry_count"] for f in summary["frames"] if f["frame"] in frames))}
    return {"truth": str(truth_path), "scene": truth.get("scene"), "profile": truth.get("profile"),
            "per_frame": [s.__dict__ for s in scores], **summarise(scores),
            "size_records": sizes, "sizes": summarise_sizes(sizes, prior_mm), "distinct": distinct}
