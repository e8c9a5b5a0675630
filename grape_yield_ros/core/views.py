"""Berries seen from more than one view, counted once (per-bag totals, contract section 3).

A turntable (lab) bag shows one bunch from many angles; a rover sees a bunch in several
successive frames. Summing the frames would count each berry once per view. Here each
frame's berry centres (3D, camera frame) are registered onto the frame before it by a
rigid transform (trimmed point-to-point ICP on the centres, :func:`register`): a frame whose
berries, once aligned, mostly land on berries already seen (``views.min_overlap`` of the
smaller set within ``views.match_radii`` berry radii), turned by no more than
``views.max_rotation_deg``, shows the same bunch. Its berries that land on a known berry are
that berry again (its size is averaged over its views); the others are new. A frame that registers onto no earlier view
starts a new group (another bunch).

The bag's totals are the distinct berries of all groups. Where consecutive frames share the
bunch but the registration cannot tell their berries apart (too few berries to align), the
frames are said to overlap and are not summed: their group keeps the largest frame's count
and says so (``"unresolved"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Registration3D:
    R: np.ndarray
    t: np.ndarray
    overlap: float       #: share of the smaller set within match distance after alignment
    rms: float           #: of those matches, m

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip((np.trace(self.R) - 1.0) / 2.0, -1.0, 1.0))))


def _rigid(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares R, t with b ~ R a + t (Kabsch)."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def register(src: np.ndarray, dst: np.ndarray, match_dist: float, iterations: int = 40) -> Registration3D:
    """Align berry centres ``src`` (N, 3) onto ``dst`` (M, 3) by trimmed ICP, started from no motion
    (successive frames of a rover or a turntable move little) and from the clouds' centroids
    (when one frame sees berries the other does not, its centroid moves): the better one."""
    tree = cKDTree(dst)
    best = None
    for t0 in (np.zeros(3), dst.mean(0) - src.mean(0)):
        R, t = np.eye(3), t0
        gate = 4.0 * match_dist
        for _ in range(iterations):
            d, j = tree.query(src @ R.T + t)
            ok = d < gate
            if ok.sum() < 3:
                break
            R, t = _rigid(src[ok], dst[j[ok]])
            gate = max(match_dist, 0.7 * gate)
        d, _ = tree.query(src @ R.T + t)
        hit = d < match_dist
        reg = Registration3D(R, t, float(hit.sum() / max(min(len(src), len(dst)), 1)),
                             float(np.sqrt(np.mean(d[hit] ** 2))) if hit.any() else np.inf)
        if best is None or reg.overlap > best.overlap:
            best = reg
    return best


@dataclass
class ViewGroup:
    frames: list = field(default_factory=list)
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   #: distinct berries, first frame's coords
    radius_sum: np.ndarray = field(default_factory=lambda: np.zeros(0))
    views: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    unresolved: bool = False
    largest: int = 0
    largest_volume_ml: float = 0.0
    pose: tuple = None                                                      #: last frame -> group coords

    @property
    def radii(self) -> np.ndarray:
        return self.radius_sum / np.maximum(self.views, 1)


def _vol_ml(r_m: np.ndarray) -> float:
    return float(np.sum(4.0 / 3.0 * np.pi * (r_m * 100.0) ** 3))


def distinct_berries(frames: list[tuple[int, np.ndarray, np.ndarray]], prior_radius_m: float, params) -> dict:
    """``frames``: [(frame index, centres (N, 3) m, radii (N,) m)] in bag order. Returns the
    groups of views (one bunch each) with their distinct berry counts and volumes."""
    d = DistinctBerries(prior_radius_m, params)
    for idx, C, r in frames:
        d.add(idx, C, r)
    return d.result()


class DistinctBerries:
    """:func:`distinct_berries` one frame at a time (a live running total): :meth:`add` touches only
    the last group of views, so each frame costs the same however many came before."""

    def __init__(self, prior_radius_m: float, params):
        self.prior = prior_radius_m
        self.params = params
        self.groups: list[ViewGroup] = []

    def add(self, idx: int, C: np.ndarray, r: np.ndarray) -> None:
        p, prior_radius_m, groups = self.params, self.prior, self.groups
        C = np.asarray(C, float).reshape(-1, 3)
        r = np.asarray(r, float).reshape(-1)
        g = groups[-1] if groups else None
        # the match distance in the berries' own size (small berries lie closer together)
        size = float(np.median(np.concatenate([r, g.radii]))) if g is not None and len(r) and len(g.centres) \
            else prior_radius_m
        match = p.match_radii * (size if np.isfinite(size) and size > 0 else prior_radius_m)
        reg = None
        if g is not None and len(C) >= p.min_berries and len(g.centres) >= p.min_berries:
            # onto the previous frame's berries (small motion), then into the group's coordinates; a
            # turntable step or a rover's turn between frames is a small rotation, while two unrelated
            # bunches align, as well as they go, at any angle
            prev_C = g.pose[2]
            reg = register(C, prev_C, match)
            if reg.overlap < p.min_overlap or reg.rotation_deg > p.max_rotation_deg:
                reg = None
        if g is not None and reg is not None:
            R0, t0, _ = g.pose
            R, t = R0 @ reg.R, R0 @ reg.t + t0
            X = C @ R.T + t
            d, j = cKDTree(g.centres).query(X)
            again = d < match
            # one known berry is claimed once: the nearest
            order = np.argsort(d)
            taken = np.zeros(len(g.centres), bool)
            for i in order[again[order]]:
                if taken[j[i]]:
                    again[i] = False
                else:
                    taken[j[i]] = True
            np.add.at(g.radius_sum, j[again], r[again])
            np.add.at(g.views, j[again], 1)
            g.centres = np.concatenate([g.centres, X[~again]])
            g.radius_sum = np.concatenate([g.radius_sum, r[~again]])
            g.views = np.concatenate([g.views, np.ones((~again).sum(), int)])
            g.frames.append(idx)
            g.pose = (R, t, C)
        elif g is not None and len(C) and len(g.centres) and (len(C) < p.min_berries or len(g.centres) < p.min_berries) \
                and _same_place(C, g.pose[2], match):
            # too few berries to register, in the same place as the last view: overlapping, unresolved
            g.frames.append(idx)
            g.unresolved = True
            g.pose = (g.pose[0], g.pose[1], C)
        else:
            g = ViewGroup([idx], C.copy(), r.copy(), np.ones(len(C), int), pose=(np.eye(3), np.zeros(3), C))
            groups.append(g)
        if len(C) > g.largest:
            g.largest, g.largest_volume_ml = len(C), _vol_ml(r)

    def result(self) -> dict:
        """The groups so far, as :func:`distinct_berries` returns them."""
        out = []
        for g in self.groups:
            if g.unresolved:
                out.append({"frames": g.frames, "berry_count": g.largest, "volume_ml": round(g.largest_volume_ml, 4),
                            "unresolved": True})
            else:
                out.append({"frames": g.frames, "berry_count": int(len(g.centres)),
                            "volume_ml": round(_vol_ml(g.radii), 4), "unresolved": False,
                            "seen_more_than_once": int(np.sum(g.views > 1))})
        return {"groups": out, "berry_count": int(sum(o["berry_count"] for o in out)),
                "volume_ml": round(float(sum(o["volume_ml"] for o in out)), 4)}


def _same_place(a: np.ndarray, b: np.ndarray, match: float) -> bool:
    """Two small berry sets in the same place: their centroids within a few berry sizes."""
    return bool(np.linalg.norm(a.mean(0) - b.mean(0)) < 6.0 * match)
