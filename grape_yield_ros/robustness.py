"""The depth stage over every simulator sensor variant x profile (``grape-yield robustness``).

For each sensor variant (:data:`.sim.sensor.VARIANTS`) and profile (:data:`SENSORS`: the
Azure Kinect once per depth mode), bags are simulated on
the report seeds (never tuned on: :data:`REPORT_FIELD_SEEDS`, :data:`REPORT_VINE_SEEDS`),
each frame goes through the same depth stage as ``process --detector peaks``, and the
berries are scored against the truth as ``evaluate`` scores them (:func:`.evaluate.match_frame`).
Per variant x profile: precision, recall, count R^2 (of the fit of TP on the counted
berries, and of detected against counted on the 1:1 line), false berries per vine frame,
and recall by range, by visible fraction in colour and by berry radius in depth pixels.

Bags are simulated with a flat colour image (the depth stage does not look at colour; the
truth's visibility in colour still comes from the colour camera's ray cast) and kept in a
cache directory, so a rerun after a detector change only detects.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

log = logging.getLogger("grape_yield_ros.robustness")

#: seeds the depth stage was tuned on (never reported); the report uses the others
TUNING_FIELD_SEEDS = (41, 43)
TUNING_VINE_SEEDS = (42,)
REPORT_FIELD_SEEDS = (401, 402, 403)
REPORT_VINE_SEEDS = (411,)

RANGE_BINS_M = (0.0, 0.20, 0.25, 0.30, 0.35, 0.45, 0.55, 0.65, 0.80)
VISIBLE_BINS = (0.3, 0.5, 0.7, 0.9, 1.01)
RADIUS_PX_BINS = (0.0, 6.0, 8.0, 10.0, 14.0, 20.0, 100.0)
#: the matrix's sensor columns: a profile, or the Azure Kinect in one of its depth modes
SENSORS = {"note10": ("note10", "NFOV_UNBINNED"), "azure_kinect": ("azure_kinect", "NFOV_UNBINNED"),
           "azure_kinect_wfov": ("azure_kinect", "WFOV_2X2BINNED")}
BARS = {"precision": 0.95, "recall": 0.85, "r2_fit_tp_vs_counted": 0.90, "max_vine_fp_per_frame": 1}


@dataclasses.dataclass(frozen=True)
class Job:
    variant: str
    profile: str
    scene: str
    seed: int
    frames: int

    @property
    def stem(self) -> str:
        return f"{self.profile}_{self.scene}_{self.variant}_s{self.seed}_f{self.frames}"


def bag_for(job: Job, cache_dir: Path) -> tuple[Path, Path]:
    """The job's bag and truth in ``cache_dir``, simulated unless both are already there (the
    truth is written last, so a bag with its truth is complete)."""
    from .sim.generate import simulate

    bag = cache_dir / f"{job.stem}.mcap"
    truth = cache_dir / f"{job.stem}.truth.json"
    if not (bag.is_file() and truth.is_file()):
        random = job.variant == "random"
        profile, depth_mode = SENSORS[job.profile]
        simulate(profile, job.scene, job.frames, job.seed, bag, sensor_variant="default" if random else job.variant,
                 randomize_sensor=random, shade_color=False, truth_path=str(truth), depth_mode=depth_mode)
    return bag, truth


def run_job(job: Job, cache_dir: str, params_file: str | None = None) -> dict:
    """Simulate (or reuse) one bag and score the depth stage on it: per-frame counts and, per
    counted truth berry, (range m, visible fraction in colour, radius in depth px, detected)."""
    from .bag.reader import FrameReader
    from .core.params import PipelineParams, load_params_file
    from .core.pipeline import Pipeline
    from .evaluate import match_frame

    logging.getLogger("grape_yield_ros.sim").setLevel(logging.WARNING)
    bag, truth_path = bag_for(job, Path(cache_dir))
    truth = json.loads(truth_path.read_text())
    params = load_params_file(params_file) if params_file else PipelineParams.defaults()
    pipe = Pipeline(params, detector="peaks", cloud=False)
    frames, berries = [], []
    for k, frame in enumerate(FrameReader(bag, params=params.ingest)):
        tf = truth["frames"][k]
        res = pipe.process(frame)
        b = res.berries
        m, counted, n_det = match_frame(b.uv_color, tf, det_xyz=b.centres_m)
        hit = np.zeros(len(counted), bool)
        hit[list(m.values())] = True
        tp = int(np.count_nonzero(hit & counted))
        frames.append({"frame": k, "counted": int(counted.sum()), "detected": n_det, "tp": tp,
                       "fp": n_det - len(m), "ignored": len(m) - tp,
                       "depth_stage_ms": round(res.timings_ms.get("depth_stage", float("nan")), 2)})
        fx = float(np.asarray(tf["calibration"]["depth"]["K"])[0])
        for j in np.flatnonzero(counted):
            t = tf["berries"][j]
            z = float(t["centre_m"][2])
            berries.append((round(float(np.linalg.norm(t["centre_m"])), 4), round(float(t["visible_color"]), 3),
                            round(float(t["radius_mm"]) * 1e-3 * fx / max(z, 1e-6), 2), bool(hit[j])))
    return {"job": dataclasses.asdict(job), "frames": frames, "berries": berries}


def _binned(values: np.ndarray, hits: np.ndarray, edges) -> list[dict]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (values >= lo) & (values < hi)
        n = int(sel.sum())
        if n:
            out.append({"from": lo, "to": hi, "n": n, "recall": round(float(hits[sel].mean()), 3)})
    return out


def summarise_cell(results: list[dict]) -> dict:
    """One variant x profile from its jobs' :func:`run_job` results."""
    from .evaluate import r_squared_fit, r_squared_identity

    field = [r for r in results if r["job"]["scene"] == "field"]
    vine = [r for r in results if r["job"]["scene"] == "vine"]
    fr = [f for r in field for f in r["frames"]]
    out: dict = {"field_frames": len(fr), "vine_frames": sum(len(r["frames"]) for r in vine)}
    if fr:
        tp = np.array([f["tp"] for f in fr])
        fp = np.array([f["fp"] for f in fr])
        counted = np.array([f["counted"] for f in fr])
        det = tp + fp
        out.update(counted=int(counted.sum()), tp=int(tp.sum()), fp=int(fp.sum()),
                   precision=float(tp.sum() / det.sum()) if det.sum() else float("nan"),
                   recall=float(tp.sum() / counted.sum()) if counted.sum() else float("nan"),
                   r2_fit_tp_vs_counted=r_squared_fit(counted, tp),
                   r2_identity_detected_vs_counted=r_squared_identity(counted, det),
                   fp_per_field_frame=float(fp.mean()),
                   depth_stage_ms_median=float(np.nanmedian([f["depth_stage_ms"] for f in fr])))
        b = np.array([x for r in field for x in r["berries"]], dtype=np.float64).reshape(-1, 4)
        if len(b):
            hits = b[:, 3] > 0
            out["recall_by_range_m"] = _binned(b[:, 0], hits, RANGE_BINS_M)
            out["recall_by_visible"] = _binned(b[:, 1], hits, VISIBLE_BINS)
            out["recall_by_radius_px"] = _binned(b[:, 2], hits, RADIUS_PX_BINS)
    vf = [f["fp"] for r in vine for f in r["frames"]]
    if vf:
        out["vine_fp_per_frame"] = float(np.mean(vf))
        out["max_vine_fp_per_frame"] = int(np.max(vf))
    out["meets"] = {k: bool(out[k] >= v) if k != "max_vine_fp_per_frame" else bool(out[k] <= v)
                    for k, v in BARS.items() if k in out and np.isfinite(out[k])}
    return out


def run_matrix(variants, profiles, *, field_seeds=REPORT_FIELD_SEEDS, vine_seeds=REPORT_VINE_SEEDS,
               frames: int = 10, vine_frames: int = 10, cache_dir, workers: int = 2,
               params_file: str | None = None, progress=None) -> dict:
    """Every variant x profile (see the module docstring); ``progress(done, total, job)`` after each bag."""
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    jobs = [Job(v, p, "field", s, frames) for v in variants for p in profiles for s in field_seeds]
    jobs += [Job(v, p, "vine", s, vine_frames) for v in variants for p in profiles for s in vine_seeds
             if vine_frames > 0]
    results: dict[tuple[str, str], list] = {}
    done = 0
    if workers <= 1:
        it = (run_job(j, str(cache), params_file) for j in jobs)
        pool = None
    else:
        import multiprocessing as mp
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        it = pool.map(run_job, jobs, [str(cache)] * len(jobs), [params_file] * len(jobs))
    try:
        for job, res in zip(jobs, it):
            results.setdefault((job.variant, job.profile), []).append(res)
            done += 1
            if progress:
                progress(done, len(jobs), job)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    cells = []
    for v in variants:
        for p in profiles:
            cells.append({"variant": v, "profile": p, **summarise_cell(results.get((v, p), []))})
    from .sim.sensor import HELD_OUT
    return {"field_seeds": list(field_seeds), "vine_seeds": list(vine_seeds), "frames_per_seed": frames,
            "vine_frames_per_seed": vine_frames, "held_out": list(HELD_OUT), "bars": BARS,
            "params_file": params_file, "cells": cells}


def format_table(report: dict) -> str:
    """The matrix as a Markdown table, then recall by range and by visible fraction per cell."""
    f = lambda x, d=3: "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{d}f}"  # noqa
    held = set(report.get("held_out", ()))
    lines = ["| variant | profile | frames | precision | recall | count R^2 (fit) | R^2 (1:1) | FP/field frame "
             "| vine FP/frame (max) | meets |", "|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["cells"]:
        name = c["variant"] + (" (held out)" if c["variant"] in held else "")
        meets = "yes" if c.get("meets") and all(c["meets"].values()) else \
            "no: " + ", ".join(k for k, ok in c.get("meets", {}).items() if not ok)
        lines.append(f"| {name} | {c['profile']} | {c.get('field_frames', 0)} | {f(c.get('precision'))} "
                     f"| {f(c.get('recall'))} | {f(c.get('r2_fit_tp_vs_counted'))} "
                     f"| {f(c.get('r2_identity_detected_vs_counted'))} | {f(c.get('fp_per_field_frame'), 2)} "
                     f"| {f(c.get('vine_fp_per_frame'), 2)} ({c.get('max_vine_fp_per_frame', '-')}) | {meets} |")
    lines.append("")
    lines.append("Recall by range (m) / by visible fraction in colour / by radius in depth px:")
    for c in report["cells"]:
        parts = []
        for key in ("recall_by_range_m", "recall_by_visible", "recall_by_radius_px"):
            parts.append(" ".join(f"{b['from']:g}-{b['to']:g}:{b['recall']:.2f}" for b in c.get(key, [])))
        lines.append(f"- {c['variant']} / {c['profile']}: " + " | ".join(parts))
    return "\n".join(lines)


def write_json(report: dict, path) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=1, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))
    os.replace(tmp, path)
