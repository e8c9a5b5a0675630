"""Whole synthetic captures: scenes -> renders -> ground truth -> input bag.

:func:`simulate` writes ``OUT.mcap`` (contract section 1, via
:class:`~grape_yield_ros.bag.writer.InputBagWriter`) and ``OUT.truth.json`` beside it
(contract section 6). Same arguments, same bytes: every random draw comes from
``numpy.random.default_rng([seed, stream, frame])`` and the kernels are deterministic.

Timing: ``note10`` captures are a few seconds apart (one bunch per capture, as in the
paper's field trial) with the colour stamp a few ms off the depth stamp; ``azure_kinect``
is a 5 Hz recording from a rover: a new stretch of vine every ``azure_frames_per_scene``
frames, the camera drifting a little between frames. "Orphan" captures (a depth
frame whose colour frame was lost) are added so that pairing is exercised; they are not
frames of the truth (``frame`` counts colour/depth pairs in bag order).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from ..core.types import Calibration
from ..errors import ParameterError
from .config import DEPTH_MODES, PROFILES, SCENES, WFOV_HALF_ANGLE_DEG, WORKING_RANGES, SimParams, make_calibration
from .render import flat_color, make_canvas, render_color, render_depth
from .sensor import VARIANTS, random_sensor, sensor_variant as sensor_variant_model
from .scene import Scene, moved
from . import scenes as S

log = logging.getLogger("grape_yield_ros.sim")

#: Capture start (late February 2024, two weeks before harvest, Auckland), ns.
T0_NS = 1_708_905_600 * 1_000_000_000
#: Field site (Villa Maria Estate, Mangere, Auckland): latitude, longitude, altitude.
SITE = (-36.9868, 174.8084, 22.0)

BOARD = {"cols": 9, "rows": 7, "square_m": 0.020, "margin_m": 0.015}


def _rngs(seed: int, frame: int):
    return (np.random.default_rng([seed, 2, frame]), np.random.default_rng([seed, 3, frame]))


def berry_truth(scene: Scene, cal: Calibration, depth_render, color_render) -> list[dict]:
    """Per-berry ground truth (contract section 6 plus extra keys)."""
    nb_ = len(scene.berries)
    if nb_ == 0:
        return []
    C = np.array([b.centre for b in scene.berries])
    Cc = C @ cal.R.T + cal.T
    uv_c, _ = cv2.projectPoints(Cc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.color.K, cal.color.D)
    uv_c = uv_c.reshape(-1, 2)
    uv_d, _ = cv2.projectPoints(C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.depth.K, cal.depth.D)
    uv_d = uv_d.reshape(-1, 2)
    ds, dc = depth_render.cast, color_render.cast if color_render is not None else None
    vis_d = np.where(ds.sil > 0, ds.front / np.maximum(ds.sil, 1), 0.0)
    vis_c = np.where(dc.sil > 0, dc.front / np.maximum(dc.sil, 1), 0.0) if dc is not None else np.zeros(nb_)
    out = []
    for i, b in enumerate(scene.berries):
        out.append({
            "centre_m": [round(float(x), 7) for x in b.centre],
            "semi_axes_mm": [round(float(x) * 1e3, 4) for x in b.semi],
            "axes": [[round(float(x), 6) for x in b.Q[:, k]] for k in range(3)],
            "radius_mm": round(b.radius * 1e3, 4),
            "visible_color": round(float(min(vis_c[i], 1.0)), 4),
            "visible_depth": round(float(min(vis_d[i], 1.0)), 4),
            "uv_color": [round(float(x), 3) for x in uv_c[i]],
            "uv_depth": [round(float(x), 3) for x in uv_d[i]],
            "bunch": int(b.bunch),
            "of_interest": bool(b.of_interest),
            "withered": bool(b.withered),
            "peak_height_mm": round(b.peak_h_m * 1e3, 4),
            "peak_width": round(float(b.peak_w), 4),
        })
    return out


def _board_truth(scene: Scene, cal: Calibration) -> dict:
    b = scene.extras["board"]
    corners = np.asarray(b["corners"])
    Cc = corners @ cal.R.T + cal.T
    uv_c, _ = cv2.projectPoints(Cc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.color.K, cal.color.D)
    uv_d, _ = cv2.projectPoints(corners.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.depth.K, cal.depth.D)
    Rb = np.stack([b["E1"], b["E2"], b["N"]], 1)
    return {
        "squares": [BOARD["cols"], BOARD["rows"]],
        "inner_corners": [BOARD["cols"] - 1, BOARD["rows"] - 1],
        "square_m": BOARD["square_m"],
        "margin_m": BOARD["margin_m"],
        "black_square": "(i + j) even, i along E1 from -cols/2, j along E2 from -rows/2",
        "R_board_to_depth": [round(float(x), 8) for x in Rb.ravel()],
        "centre_m": [round(float(x), 7) for x in b["centre"]],
        "corners_m": [[round(float(x), 7) for x in c] for c in corners],
        "corners_uv_color": [[round(float(x), 3) for x in c] for c in uv_c.reshape(-1, 2)],
        "corners_uv_depth": [[round(float(x), 3) for x in c] for c in uv_d.reshape(-1, 2)],
    }


class _SceneSource:
    """Yields one :class:`Scene` per capture index for a profile and scene kind."""

    def __init__(self, profile: str, kind: str, seed: int, cal: Calibration, p: SimParams,
                 depth_mode: str = "NFOV_UNBINNED"):
        self.profile, self.kind, self.seed, self.cal, self.p = profile, kind, seed, cal, p
        self.depth_range, self.lab_d, self.board_range = WORKING_RANGES[(profile, depth_mode)]
        self._lab = None
        self._angles: list = []
        self._base = None
        self._base_k = -1

    def _lab_next(self):
        while not self._angles:
            k = 0 if self._lab is None else self._lab[2] + 1
            rng = np.random.default_rng([self.seed, 5, k])
            g = S.lab_bunch(rng, self.p)
            sess = S.lab_session(rng, g)
            self._angles = [a for a in range(36) if not S.lab_post_hides(g, sess, np.deg2rad(10 * a), self.lab_d)]
            self._lab = (g, sess, k)
        a = self._angles.pop(0)
        g, sess, k = self._lab
        return (S.build_lab(None, self.p, g, np.deg2rad(10 * a), sess, self.lab_d),
                {"bunch_session": k, "angle_deg": 10 * a})

    def scene(self, idx: int, rng) -> tuple[Scene, dict]:
        fy, h = self.cal.color.fy, self.cal.color.height
        if self.kind == "lab":
            return self._lab_next()
        if self.kind == "checkerboard":
            return S.build_checkerboard(rng, self.p, BOARD, self.board_range), {}
        if self.profile == "azure_kinect":
            # a rover-mounted camera: a new stretch of vine every azure_frames_per_scene frames,
            # the camera drifting a little from frame to frame within it
            k = idx // max(1, int(self.p.azure_frames_per_scene))
            if self._base is None or self._base_k != k:
                brng = np.random.default_rng([self.seed, 6] if k == 0 else [self.seed, 6, k])
                self._base_k = k
                if self.kind == "field":
                    self._base = S.build_field(brng, self.p, fy, h, depth_range=self.depth_range)
                else:
                    self._base = S.build_vine(brng, self.p, fy, h, depth_range=self.depth_range)
                self._drift = (np.zeros(3), np.zeros(3))
            ang, tr = self._drift
            ang = ang + rng.normal(0, 0.004, 3)
            tr = tr + rng.normal(0, 0.002, 3)
            self._drift = (ang, tr)
            Rm = S.rot([1, 0, 0], ang[0]) @ S.rot([0, 1, 0], ang[1]) @ S.rot([0, 0, 1], ang[2])
            return moved(self._base, Rm, tr), {}
        if self.kind == "field":
            return S.build_field(rng, self.p, fy, h, depth_range=self.depth_range), {}
        return S.build_vine(rng, self.p, fy, h, depth_range=self.depth_range), {}


def simulate(profile: str, scene: str, frames: int, seed: int, out: str | os.PathLike, *,
             params: SimParams = SimParams(), color_encoding: str | None = None, depth_encoding: str | None = None,
             compression: str | None = None, overwrite: bool = True, truth_path: str | None = None,
             sensor_variant: str = "default", randomize_sensor: bool = False, shade_color: bool = True,
             depth_mode: str = "NFOV_UNBINNED", driver_registered: bool = False) -> dict:
    """Write a synthetic bag at ``out`` and its ground truth at ``OUT.truth.json``.

    Returns the truth dictionary. ``out`` ending in ``.mcap`` is a bare MCAP file,
    otherwise a rosbag2 directory. ``sensor_variant``: a named ToF sensor of
    :data:`.sensor.VARIANTS`; ``randomize_sensor``: each frame's sensor drawn from
    :data:`.sensor.RANDOM_RANGES` instead (the scene and truth are the same either way).
    ``shade_color=False`` writes a flat grey colour image (the colour camera's ray cast,
    and so the truth's visibility in colour, is still made): for depth-only studies.
    ``depth_mode``: the Azure Kinect's (:data:`.config.DEPTH_MODES`); note10 has one.
    ``driver_registered`` (azure): also write the driver's ``depth_to_rgb`` and ``rgb_to_depth``
    (:func:`driver_registration`, with the true calibration) beside each depth image.
    """
    from ..bag.writer import InputBagWriter

    if profile not in PROFILES:
        raise ParameterError("profile", profile, ", ".join(PROFILES))
    if sensor_variant not in VARIANTS:
        raise ParameterError("sensor_variant", sensor_variant, ", ".join(VARIANTS))
    if scene not in SCENES:
        raise ParameterError("scene", scene, ", ".join(SCENES))
    if int(frames) < 0:
        raise ParameterError("frames", frames, "an integer >= 0")
    if depth_mode not in DEPTH_MODES or (profile == "note10" and depth_mode != "NFOV_UNBINNED"):
        raise ParameterError("depth_mode", depth_mode, ", ".join(DEPTH_MODES) + " (azure_kinect; note10 has one)")
    wfov = depth_mode == "WFOV_2X2BINNED"
    if driver_registered and profile != "azure_kinect":
        raise ParameterError("driver_registered", driver_registered, "False for note10 (the phone has no such topics)")
    p = params
    out = Path(out)
    truth_path = Path(truth_path) if truth_path else _truth_path(out)
    cal = make_calibration(profile, np.random.default_rng([seed, 1]), depth_mode)
    src = _SceneSource(profile, scene, seed, cal, p, depth_mode)
    n_orph = p.orphans if p.orphans >= 0 else int(frames) // 5
    orphan_at = set(np.random.default_rng([seed, 4]).choice(max(int(frames), 1), size=min(n_orph, int(frames)),
                                                            replace=False).tolist()) if frames else set()
    dcv = make_canvas(cal.depth, p.supersample, max_half_angle_deg=WFOV_HALF_ANGLE_DEG if wfov else None)
    ccv = make_canvas(cal.color, 1, need_rays=False)
    aperture = (p.aperture_mm if profile == "note10" else p.azure_aperture_mm) * 1e-3
    min_range = p.min_range_m if profile == "note10" else p.azure_wfov_min_range_m if wfov else p.azure_min_range_m
    pd = p.replace(max_range_m=p.azure_wfov_max_range_m) if wfov else p   # the depth camera's own range
    trng = np.random.default_rng([seed, 7])
    color_offset = trng.uniform(*p.color_offset_ms) * 1e6
    t = T0_NS + int(trng.integers(0, 8 * 3600)) * 1_000_000_000
    lat, lon, alt = SITE[0] + trng.normal(0, 3e-4), SITE[1] + trng.normal(0, 3e-4), SITE[2]
    heading = trng.uniform(0, 2 * np.pi)
    truth = {"profile": profile, "scene": scene, "seed": int(seed), "frames": [],
             "generator": {"name": "grape_yield_ros.sim", "params": _params_dict(p)},
             "calibration": cal.to_dict(),
             "sensor_variant": "random" if randomize_sensor else sensor_variant,
             **({"depth_mode": depth_mode} if profile == "azure_kinect" else {})}
    fixed_sensor = sensor_variant_model(sensor_variant, profile, depth_mode)
    kw = {}
    if profile == "azure_kinect":
        kw["depth_encoding"] = depth_encoding or "16UC1"
        kw["color_encoding"] = color_encoding or "bgra8"
    elif color_encoding not in (None, "jpeg") or depth_encoding not in (None, "16UC1"):
        raise ParameterError("color_encoding/depth_encoding", (color_encoding, depth_encoding),
                             "jpeg / 16UC1 for note10")
    t_start = time.perf_counter()
    with InputBagWriter(out, profile, cal, jpeg_quality=p.jpeg_quality, overwrite=overwrite,
                        compression=compression, **kw) as w:
        k_pair = 0
        for idx in range(int(frames)):
            t_frame = time.perf_counter()
            srng, nrng = _rngs(seed, idx)
            if profile == "note10":
                t += int(trng.uniform(*p.capture_gap_s) * 1e9)
            else:
                t += int(1e9 / p.azure_rate_hz)
            if idx in orphan_at:
                # a capture whose colour frame was lost: depth only, well away from any colour stamp
                osc, _ = src.scene(idx, np.random.default_rng([seed, 8, idx])) if scene != "lab" else (None, None)
                if osc is not None:
                    od = render_depth(osc, cal.depth, pd, np.random.default_rng([seed, 9, idx]),
                                      quantise_depth16=profile == "note10", cv=dcv, min_range_m=min_range,
                                      sensor=fixed_sensor)
                    _write_depth(w, profile, t, od)
                    t += int(1e9 / p.azure_rate_hz) if profile == "azure_kinect" else int(1.5e9)
            sc, info = src.scene(idx, srng)
            sensor = random_sensor(np.random.default_rng([seed, 10, idx]), profile, depth_mode) if randomize_sensor \
                else fixed_sensor
            dr = render_depth(sc, cal.depth, pd, nrng, quantise_depth16=profile == "note10", cv=dcv,
                              min_range_m=min_range, sensor=sensor)
            if shade_color:
                cr = render_color(sc, cal.color, cal.R, cal.T, p, seed * 1000 + idx, aperture, cv=ccv)
            else:
                cr = flat_color(sc, cal.color, cal.R, cal.T, cv=ccv)
            jitter = trng.uniform(-1.0, 1.0) * 1e6
            tc = int(t + color_offset + jitter)
            # bag order: whichever stamp comes first
            if tc < t:
                w.write_color(tc, cr.image)
                _write_depth(w, profile, t, dr)
            else:
                _write_depth(w, profile, t, dr)
                w.write_color(tc, cr.image)
            if driver_registered:   # the driver registers a capture that has both images
                w.write_registered(t, *driver_registration(dr.depth_m, cr.image, cal))
            if profile == "note10":
                lat += np.cos(heading) * trng.uniform(1, 3) / 111_000.0
                lon += np.sin(heading) * trng.uniform(1, 3) / (111_000.0 * np.cos(np.deg2rad(lat)))
                w.write_fix(t, lat + trng.normal(0, 2e-5), lon + trng.normal(0, 2e-5), alt + trng.normal(0, 2.0))
            tilt = trng.normal(0, 0.08, 2)
            g = 9.80665 * np.array([np.sin(tilt[0]), -np.cos(tilt[0]) * np.cos(tilt[1]), np.sin(tilt[1])])
            w.write_imu(t, g + trng.normal(0, 0.02, 3))
            ft = {"frame": k_pair, "stamp_ns": int(t), "color_stamp_ns": int(tc), "calibration": cal.to_dict(),
                  "berries": berry_truth(sc, cal, dr, cr), "info": _info(sc, info)}
            if not sensor.is_default:
                ft["sensor"] = sensor.to_dict()
            if scene == "checkerboard":
                ft["board"] = _board_truth(sc, cal)
            truth["frames"].append(ft)
            k_pair += 1
            log.info("simulate %s/%s frame %d/%d: %d berries (%d of interest), %.1f s", profile, scene, idx + 1,
                     frames, len(sc.berries), sum(b.of_interest for b in sc.berries),
                     time.perf_counter() - t_frame)
    _write_json_atomic(truth_path, truth)
    log.info("wrote %s and %s in %.1f s", out, truth_path, time.perf_counter() - t_start)
    return truth


def driver_registration(depth_m: np.ndarray, color_bgr: np.ndarray, cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """What the Azure Kinect driver publishes as ``depth_to_rgb`` and ``rgb_to_depth``: the measured
    depth splatted into the colour camera (z in the colour frame, the nearest surface winning,
    each depth pixel covering its footprint there; NaN where none lands) and the colour sampled at
    each depth pixel (black where none). OpenCV's camera models, not the pipeline's registration."""
    import cv2

    dc, cc = cal.depth, cal.color
    v, u = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
    z = depth_m[v, u].astype(np.float64)
    xy = cv2.undistortPoints(np.stack([u, v], 1).astype(np.float64)[:, None], dc.K, dc.D).reshape(-1, 2)
    Xc = (np.column_stack([xy * z[:, None], z]) @ cal.R.T) + cal.T
    front = Xc[:, 2] > 1e-3
    uv = np.full((len(z), 2), np.nan)
    if front.any():
        uv[front] = cv2.projectPoints(Xc[front], np.zeros(3), np.zeros(3), cc.K, cc.D)[0].reshape(-1, 2)
    # a depth pixel's footprint in the colour image: the ratio of the focal lengths at these depths
    r = int(np.ceil(0.5 * cc.fx / dc.fx * float(np.nanmedian(z / np.maximum(Xc[:, 2], 1e-3))) if len(z) else 0))
    ok = np.isfinite(uv).all(1)
    cells, zs = [], []
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            iu, iv = np.rint(uv[ok, 0]).astype(int) + du, np.rint(uv[ok, 1]).astype(int) + dv
            m = (iu >= 0) & (iu < cc.width) & (iv >= 0) & (iv < cc.height)
            cells.append(iv[m] * cc.width + iu[m])
            zs.append(Xc[ok, 2][m])
    cells, zs = (np.concatenate(a) if a else np.empty(0) for a in (cells, zs))
    cells = cells.astype(np.int64)
    # the nearest surface wins; the samples of that surface (within 2 cm of the nearest) are
    # averaged, as the driver's mesh interpolates between its vertices
    zmin = np.full(cc.height * cc.width, np.inf)
    np.minimum.at(zmin, cells, zs)
    near = zs <= zmin[cells] + 0.02
    acc = np.bincount(cells[near], zs[near], minlength=zmin.size)
    n = np.bincount(cells[near], minlength=zmin.size)
    d2r = np.where(n > 0, acc / np.maximum(n, 1), np.nan).reshape(cc.height, cc.width).astype(np.float32)
    mapx = np.full((dc.height, dc.width), -1.0, np.float32)
    mapy = np.full((dc.height, dc.width), -1.0, np.float32)
    mapx[v[ok], u[ok]], mapy[v[ok], u[ok]] = uv[ok, 0], uv[ok, 1]
    r2d = cv2.remap(color_bgr, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return d2r, r2d


def _write_depth(w, profile, stamp, dr) -> None:
    if profile == "note10":
        w.write_depth(stamp, dr.depth_m, confidence=dr.confidence)
    else:
        w.write_depth(stamp, dr.depth_m, ir=dr.ir)


def _info(sc: Scene, info: dict) -> dict:
    d = dict(info)
    for k, v in sc.extras.items():
        if k == "board":
            continue
        d[k] = v.item() if isinstance(v, np.generic) else v
    d["focus_m"] = round(float(sc.focus_m), 5)
    d["ir_ambient"] = round(float(sc.ir_ambient), 5)
    return d


def _params_dict(p: SimParams) -> dict:
    return {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}


def _truth_path(out: Path) -> Path:
    name = out.name[:-5] if out.name.endswith(".mcap") else out.name
    return out.with_name(name + ".truth.json")


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, separators=(",", ":"), default=_json_default)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
