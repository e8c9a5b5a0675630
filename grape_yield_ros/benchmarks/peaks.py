"""Benchmarks of the depth stage: ``peaks_ms`` and ``depth_stage_ms``.

``peaks_ms``: persistence peaks (all of them, no threshold) of one 640x480 depth map (as
the pipeline feeds it: after the 5x5 NaN-aware mean; the unsmoothed map's time is given
beside it), the project's numba implementation beside two anchors run on the same map
in the same process, with the identical peak set asserted:

* ``findpeaks`` (PyPI) topology method, ``findpeaks.stats.topology`` called directly on
  the height map ``-depth_mm`` (its denoise / scale / grey-conversion preprocessing is
  what ``findpeaks(method="topology")`` would add; switched off here);
* a pure-Python port of Huber's imagepers loop (the method the paper cites).

The map is a synthetic field-like scene (a bunch of berries in front of leaves, ToF
noise), every pixel valid (the anchors have no notion of invalid pixels) and every
depth distinct (the anchors break ties differently; with distinct values all three
must agree exactly). The global maximum's persistence is infinite in theory and each
implementation reports a different stand-in, so it is compared by position only.

``depth_stage_ms``: the whole default depth stage, :meth:`DepthBerryDetector.detect` on the
same map with holes and a confidence map: confidence filter + berry candidates
(``peaks.method``: default the berry-scale convexity, core/convexity.py) + 3D points +
autoencoder. ``depth_stage_both_ms`` / ``depth_stage_persistence_ms`` beside it: the same
with ``peaks.method`` both / persistence (the paper's peaks + SDF).

``depth_stage_field_ms``: the same default depth stage (the profile's defaults) on the real
frames of the bundled sample bag ``bags/note10_field.mcap`` (read with ``FrameReader``): the
median over its depth frames of each frame's median time. A synthetic map is easier than a
field scene (fewer depth layers, so fewer scale levels and smaller boxes), so the budget
(issue 4: 20 ms per 640x480 frame on 2 cores) is checked here.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import figure, time_call

NAMES = ("peaks_ms", "depth_stage_ms", "depth_stage_field_ms", "depth_stage_field_azure_ms")
#: the bundled sample bag whose frames ``depth_stage_field_ms`` times (repository root, bags/)
FIELD_BAG = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"
AZURE_FIELD_BAG = FIELD_BAG.with_name("azure_kinect_field.mcap")
H, W = 480, 640
FX = FY = 520.0


def make_distinct(d32: np.ndarray) -> np.ndarray:
    """The float32 map with duplicate values nudged up by one ulp until every value is distinct."""
    d32 = np.array(d32, dtype=np.float32, copy=True)
    for _ in range(100):
        flat = d32.ravel()
        order = np.argsort(flat, kind="stable")
        s = flat[order]
        dup = np.flatnonzero(s[1:] == s[:-1]) + 1
        if dup.size == 0:
            break
        flat[order[dup]] = np.nextafter(flat[order[dup]], np.float32(np.inf))
    return d32


def bench_depth(seed: int = 0, n_berries: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """(depth float32 (480, 640) metres, every value distinct and valid; confidence float32)."""
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    xn, yn = (uu - W / 2) / FX, (vv - H / 2) / FY
    # background: a tilted leafy surface 0.45-0.6 m with gentle undulation
    depth = 0.52 + 0.05 * xn + 0.03 * yn + 0.004 * np.sin(uu / 23.0) * np.cos(vv / 31.0)
    # bunch: berries (spheres r 6-9 mm) in a cone around (0, 0, 0.3)
    for _ in range(n_berries):
        r = rng.uniform(0.006, 0.009)
        c = np.array([rng.normal(0, 0.03), rng.normal(0.0, 0.05), 0.30 + abs(rng.normal(0, 0.02))])
        # ray (xn, yn, 1) meets sphere |t*ray - c| = r
        a = xn ** 2 + yn ** 2 + 1.0
        b = xn * c[0] + yn * c[1] + c[2]
        disc = b ** 2 - a * (c @ c - r ** 2)
        hit = disc > 0
        t = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        depth = np.minimum(depth, t)
    depth = depth + rng.normal(0.0, 0.0008, depth.shape)
    d32 = make_distinct(depth.astype(np.float32))
    conf = np.clip(1.5 - 2.0 * (depth - 0.3) / 0.3, 0.0, 1.0).astype(np.float32)   # < 0.5 beyond 0.45 m
    return d32, conf


# --------------------------------------------------------------------------- anchors


def huber_persistence(height: np.ndarray) -> dict[tuple[int, int], float]:
    """Pure-Python port of Huber's imagepers loop (8-neighbours, elder rule), super-level sets.

    ``height`` (H, W); returns ``{(row, col): persistence}`` with the global maximum's
    persistence reported as ``inf``. Ties are broken as in imagepers (Python's sort of
    (value, (row, col)) descending), which differs from the project's rule; use it on
    maps with distinct values.
    """
    h, w = height.shape
    vals = height.tolist()
    pix = [(i, j) for i in range(h) for j in range(w)]
    pix.sort(key=lambda p: (vals[p[0]][p[1]], p), reverse=True)
    parent: dict = {}
    weight: dict = {}

    def find(x):
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    def union(a, b):
        ra, rb = find(a), find(b)
        if ra == rb:
            return
        if weight[ra] >= weight[rb]:
            parent[rb] = ra
        else:
            parent[ra] = rb

    out: dict = {}
    for k, p in enumerate(pix):
        v = vals[p[0]][p[1]]
        i, j = p
        roots = set()
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                q = (i + di, j + dj)
                if (di or dj) and q in parent:
                    roots.add(find(q))
        comps = sorted(((vals[r[0]][r[1]], r) for r in roots), reverse=True)
        if k == 0:
            out[p] = float("inf")
        parent[p] = p
        weight[p] = -k
        if comps:
            elder = comps[0][1]
            union(elder, p)
            for birth, q in comps[1:]:
                if q not in out:
                    out[q] = birth - v
                union(elder, q)
    return out


def findpeaks_persistence(height: np.ndarray) -> dict[tuple[int, int], float]:
    """``findpeaks.stats.topology`` on ``height``: ``{(row, col): persistence}`` (global max as inf)."""
    import logging

    from findpeaks import stats

    logging.getLogger("findpeaks").setLevel(logging.ERROR)
    logging.getLogger("findpeaks.stats").setLevel(logging.ERROR)
    res = stats.topology(np.asarray(height, dtype=np.float64))
    out = {}
    for p, birth, pers, death in res["groups0"]:
        out[(int(p[0]), int(p[1]))] = float("inf") if death is None else float(pers)
    return out


def _project_dict(pk, width: int) -> dict[tuple[int, int], float]:
    out = {}
    for idx, p, s in zip(pk.index.tolist(), pk.persistence_mm.tolist(), pk.saddle_index.tolist()):
        out[divmod(int(idx), width)] = float("inf") if s < 0 else p
    return out


def assert_same_peaks(a: dict, b: dict, what: str) -> None:
    """Same peak positions and the same finite persistences (rel. 1e-9); raises AssertionError."""
    if set(a) != set(b):
        extra, missing = set(a) - set(b), set(b) - set(a)
        raise AssertionError(f"{what}: peak sets differ ({len(extra)} only in project, {len(missing)} only in anchor)")
    for k, v in a.items():
        w = b[k]
        if np.isinf(v) or np.isinf(w):
            if not (np.isinf(v) and np.isinf(w)):
                raise AssertionError(f"{what}: peak {k} never dies in one implementation only")
        elif abs(v - w) > 1e-9 * max(1.0, abs(v)) + 1e-9:
            raise AssertionError(f"{what}: peak {k} persistence {v} vs {w}")


def figures(quick: bool) -> list[dict]:
    from ..core import peaks as P

    from ..core.depth_filter import smooth_depth
    from ..core.params import PeakParams

    raw, conf = bench_depth()
    # the peaks stage's real input: the depth after the pipeline's 5x5 NaN-aware mean
    depth = make_distinct(smooth_depth(raw, PeakParams().smooth_px))
    P.warmup()
    pk = P.persistence_peaks(depth)
    reps = 15 if quick else 200
    t_proj = time_call(lambda: P.persistence_peaks(depth), repeats=reps, warmup=3)
    t_raw = time_call(lambda: P.persistence_peaks(raw), repeats=reps, warmup=3)
    n_raw = len(P.persistence_peaks(raw))
    project = _project_dict(pk, W)
    height_mm = -depth.astype(np.float64) * 1000.0
    figs = []

    extra = {"peaks_found": len(pk), "map": "640x480 synthetic bunch over leaves (0.8 mm noise), 5x5 mean as in "
                                            "the pipeline, all valid, distinct depths",
             "unsmoothed_map_ms": round(t_raw, 3), "unsmoothed_map_peaks": n_raw, "identical_to": [],
             "repeats": reps}
    if not quick:   # the slow pure-Python cross-check is left out of --quick
        t0 = time.perf_counter()
        hub = huber_persistence(height_mm)
        t_hub = 1000.0 * (time.perf_counter() - t0)
        assert_same_peaks(project, hub, "project vs pure-Python Huber")
        extra.update({"identical_to": ["pure-Python Huber loop"], "pure_python_huber_ms": round(t_hub, 1),
                      "ratio_vs_pure_python": round(t_hub / t_proj, 1)})
    try:
        import findpeaks  # noqa: F401
    except ImportError:
        figs.append(figure("peaks_ms", t_proj, "ms", "findpeaks topology, same map", missing="findpeaks", **extra))
    else:
        t0 = time.perf_counter()
        fp = findpeaks_persistence(height_mm)
        t_fp = 1000.0 * (time.perf_counter() - t0)
        assert_same_peaks(project, fp, "project vs findpeaks topology")
        extra["identical_to"].append("findpeaks.stats.topology")
        figs.append(figure("peaks_ms", t_proj, "ms", "findpeaks topology, same map", t_fp, **extra))

    # the whole depth stage on the same map with a confidence map (holes) and the shipped model
    from ..core.autoencoder import DEFAULT_MODEL
    from ..core.depth_berries import DepthBerryDetector
    from ..core.params import PipelineParams
    from ..core.types import Calibration, CameraModel, Frame

    K = np.array([[FX, 0, W / 2], [0, FY, H / 2], [0, 0, 1.0]])
    cam = CameraModel(W, H, K)
    calib = Calibration(CameraModel(4032, 3024, np.array([[3000.0, 0, 2016], [0, 3000.0, 1512], [0, 0, 1]])), cam,
                        np.eye(3), np.array([0.01, 0.0, 0.0]))
    frame = Frame(0, 0, raw, calib, confidence=conf)
    have_model = DEFAULT_MODEL.is_file()
    det = DepthBerryDetector(PipelineParams.defaults(), calib, model_path=None if have_model else False)
    det.detect(frame)
    res = det.detect(frame)
    t_stage = time_call(lambda: det.detect(frame), repeats=reps, warmup=2)
    method = det.params.peaks.method
    other = {}
    for m in ("both", "persistence"):
        d2 = DepthBerryDetector(PipelineParams.defaults().replace(**{"peaks.method": m}), calib,
                                model_path=None if have_model else False)
        d2.detect(frame)
        other[f"depth_stage_{m}_ms"] = round(time_call(lambda: d2.detect(frame), repeats=max(10, reps // 4),
                                                       warmup=1), 3)
    figs.append(figure("depth_stage_ms", t_stage, "ms", "—", note=(
        f"filter + candidates (peaks.method {method}) + 3D + autoencoder" if have_model else
        f"filter + candidates (peaks.method {method}) + 3D (no autoencoder model shipped)"),
        stages_ms={k: round(v, 3) for k, v in res.timings_ms.items()},
        candidates=len(res), scored_by_autoencoder=int(np.sum(np.isfinite(res.ae_error))),
        kept=res.n_kept, repeats=reps, **other))
    figs.append(field_figure(quick))
    figs.append(field_figure(quick, AZURE_FIELD_BAG, "depth_stage_field_azure_ms"))
    return figs


def field_figure(quick: bool, bag: Path = FIELD_BAG, name: str = "depth_stage_field_ms") -> dict:
    """``depth_stage_field_ms``: :meth:`DepthBerryDetector.detect` (profile defaults, shipped
    autoencoder when enabled) on each depth frame of ``bag``; median over frames of the per-frame
    median (``missing`` when the bag is not there, e.g. an installed package without the repo)."""
    from ..bag.reader import FrameReader
    from ..core.depth_berries import DepthBerryDetector
    from ..core.params import profile_defaults

    if not Path(bag).is_file():
        return figure(name, float("nan"), "ms", "—", missing=str(bag))
    reader = FrameReader(bag)
    frames = [f.replace(color=None, color_compressed=None) for f in reader]
    params = profile_defaults(reader.profile)
    det = DepthBerryDetector(params, None)
    reps = 5 if quick else 40
    per_frame, kept, stages = [], [], []
    for fr in frames:
        res = det.detect(fr)
        per_frame.append(time_call(lambda: det.detect(fr), repeats=reps, warmup=1))
        kept.append(res.n_kept)
        stages.append(res.timings_ms)
    i = int(np.argsort(per_frame)[len(per_frame) // 2])
    return figure(name, float(np.median(per_frame)), "ms", "—",
                  note=f"filter + candidates (peaks.method {params.peaks.method}) + 3D"
                       + (" + autoencoder" if det.autoencoder is not None else "")
                       + (" + IR domes" if reader.profile == "azure_kinect" and params.peaks.ir_domes else "")
                       + f" on the {len(frames)} depth frames of {Path(bag).name} (profile {reader.profile}); "
                       + ("budget 20 ms (issue 4)" if name == "depth_stage_field_ms" else
                          "no budget of its own: 640x576 at 5 Hz, with the IR domes"),
                  per_frame_ms=[round(t, 3) for t in per_frame], kept_per_frame=kept,
                  median_frame_stages_ms={k: round(v, 3) for k, v in stages[i].items()},
                  shape=list(frames[0].depth_m.shape) if frames else None, repeats=reps)
