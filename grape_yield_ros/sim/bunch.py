"""Grape bunch geometry: rachis, laterals, pedicels and tightly packed ellipsoidal berries.

A bunch is generated in its own frame (origin at the top of the rachis, y down along the
hanging axis, metres) and placed into a scene with a rotation and translation.

Berries: a "hen and chicken" mix of volume-equivalent radii (most 6.5-7.5 mm, a share of
small 4-5 mm ones), slightly elongated along their pedicel, packed inside a tapered
envelope by iterative relaxation that lets touching berries overlap by a few percent of
the sum of their radii (the squashing the paper's 50% overlap rule models); a few withered
berries (smaller, darker, wrinkled, flatter ToF peaks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .config import SimParams
from .scene import Berry, Material, Scene, srgb_to_linear


@dataclass
class BunchGeometry:
    """Bunch in its own frame. Arrays in metres."""

    centres: np.ndarray      #: (N, 3)
    Q: np.ndarray            #: (N, 3, 3) axes as columns (third = long axis, along the pedicel)
    semi: np.ndarray         #: (N, 3) semi-axes
    withered: np.ndarray     #: (N,) bool
    peak_h: np.ndarray       #: (N,) scattering bias at the silhouette, metres
    peak_w: np.ndarray       #: (N,) bias profile width (x projected radius)
    colors: np.ndarray       #: (N, 3) linear RGB
    capsules: list           #: (A, B, r, kind) kind in {"stem"}
    length: float            #: bunch length along y, metres
    cultivar: str


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _frame_from_axis(ax: np.ndarray, rng) -> np.ndarray:
    """Rotation matrices (N, 3, 3) whose third column is ``ax`` (N, 3)."""
    ax = _unit(ax)
    ref = _unit(rng.normal(size=ax.shape))
    e1 = _unit(np.cross(ax, ref))
    e2 = np.cross(ax, e1)
    return np.stack([e1, e2, ax], axis=2)


CULTIVAR_COLORS = {
    # sRGB base colours, jittered per berry
    "chardonnay": dict(base=[(196, 200, 112), (170, 190, 95), (210, 196, 110)], withered=(120, 92, 48),
                       trans=0.55, bloom=0.15, spec=0.55, shin=110.0),
    "red": dict(base=[(62, 30, 58), (48, 28, 56), (80, 34, 60)], withered=(52, 30, 32),
                trans=0.12, bloom=0.55, spec=0.35, shin=50.0),
}


def make_bunch(rng: np.random.Generator, p: SimParams, n: int | None = None,
               cultivar: str | None = None) -> BunchGeometry:
    """A random bunch of ``n`` berries (default uniform in ``[berries_min, berries_max]``)."""
    if n is None:
        n = int(rng.integers(p.berries_min, p.berries_max + 1))
    cultivar = cultivar or p.cultivar
    if cultivar == "random":
        cultivar = "chardonnay" if rng.random() < 0.6 else "red"
    small_share = rng.uniform(*p.small_share)
    withered_share = rng.uniform(*p.withered_share)
    is_small = rng.random(n) < small_share
    r = np.where(is_small, rng.uniform(*p.radius_small_mm, n), rng.uniform(*p.radius_large_mm, n))
    withered = rng.random(n) < withered_share
    r = np.where(withered, r * rng.uniform(0.6, 0.85, n), r) * 1e-3

    # envelope: R(s) = Rmax * min(1, s/0.12)^0.6 * (1 - s)^gamma, s in [0, 1] along length L
    gamma = rng.uniform(0.25, 0.9)
    aspect = rng.uniform(2.0, 3.6)        # L / Rmax
    s_grid = np.linspace(0, 1, 201)
    shape = np.minimum(1.0, s_grid / 0.12) ** 0.6 * (1.0 - s_grid) ** gamma + 0.05
    packing = rng.uniform(0.50, 0.60)
    vol = (4.0 / 3.0) * np.pi * np.sum(r ** 3) / packing
    integ = np.trapezoid(shape ** 2, s_grid)
    rmax = (vol / (np.pi * aspect * integ)) ** (1.0 / 3.0)
    L = aspect * rmax
    # shoulders / wing: an extra lobe on one side near the top for some bunches
    wing = rng.random() < 0.3
    wing_dir = rng.uniform(0, 2 * np.pi)

    # initial positions by rejection from the envelope volume
    pdf = shape ** 2 / np.sum(shape ** 2)
    s = rng.choice(s_grid, size=n, p=pdf) + rng.uniform(-0.0025, 0.0025, n)
    Rs = rmax * np.interp(s, s_grid, shape)
    rho = np.sqrt(rng.random(n)) * np.maximum(Rs - r, 0.0)
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.stack([rho * np.cos(phi), s * L, rho * np.sin(phi)], 1)
    if wing:
        w = (s < 0.4) & (rng.random(n) < 0.5)
        pos[w, 0] += np.cos(wing_dir) * rmax * 0.5
        pos[w, 2] += np.sin(wing_dir) * rmax * 0.5

    squash = rng.uniform(*p.squash, n)
    # relaxation: push overlapping berries apart, pull everything towards the axis
    rr = r.max() * 2.0
    for it in range(80):
        tree = cKDTree(pos)
        pairs = tree.query_pairs(rr, output_type="ndarray")
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            dvec = pos[j] - pos[i]
            dist = np.linalg.norm(dvec, axis=1)
            target = (r[i] + r[j]) * (1.0 - 0.5 * (squash[i] + squash[j]))
            over = target - dist
            m = over > 0
            if m.any():
                dirn = dvec[m] / np.maximum(dist[m], 1e-9)[:, None]
                push = 0.5 * over[m][:, None] * dirn
                disp = np.zeros_like(pos)
                np.add.at(disp, i[m], -push)
                np.add.at(disp, j[m], push)
                pos += disp
        if it < 70:
            # compaction towards the rachis axis and slight settling downwards
            pos[:, 0] *= 0.97
            pos[:, 2] *= 0.97
        pos[:, 1] = np.clip(pos[:, 1], 0.01, None)
    # berries' long axes along their pedicels: outwards from the axis and a little down
    radial = pos * np.array([1.0, 0.0, 1.0])
    rad_n = np.linalg.norm(radial, axis=1)
    ax = _unit(radial) + np.array([0.0, 0.35, 0.0]) + rng.normal(scale=0.25, size=(n, 3))
    ax[rad_n < 1e-3] = rng.normal(size=(int(np.sum(rad_n < 1e-3)), 3))
    Q = _frame_from_axis(ax, rng)
    elong = rng.uniform(*p.elongation, n)
    elong = np.where(withered, 1.0 + (elong - 1.0) * 0.5, elong)
    asym = rng.uniform(-0.03, 0.03, n)
    a = r / elong ** (1.0 / 3.0) * (1 + asym)
    b = r / elong ** (1.0 / 3.0) / (1 + asym)
    c = r * elong ** (2.0 / 3.0)
    semi = np.stack([a, b, c], 1)

    age = rng.uniform(*p.ageing_flatten)
    peak_h = rng.uniform(*p.peak_height_mm, n) * 1e-3 * age
    peak_h = np.where(withered, peak_h * p.withered_peak_factor, peak_h)
    peak_w = rng.uniform(*p.peak_width, n)
    peak_w = np.where(withered, np.minimum(peak_w * 1.5, 1.0), peak_w)

    cc = CULTIVAR_COLORS[cultivar]
    base = np.array(cc["base"], dtype=float)
    mix = rng.dirichlet(np.ones(len(base)), n)
    srgb = mix @ base * rng.uniform(0.93, 1.05, (n, 1))
    colors = srgb_to_linear(np.clip(srgb, 0, 255))
    colors[withered] = srgb_to_linear(np.array(cc["withered"]) * rng.uniform(0.8, 1.1, (int(withered.sum()), 1)))

    # rachis, laterals and pedicels
    capsules = []
    top = np.array([0.0, -0.03, 0.0])
    bend = rng.normal(scale=0.08 * L, size=3) * np.array([1, 0, 1])
    ys = np.linspace(0.0, 0.92 * L, 7)
    pts = [top] + [np.array([0, y, 0]) + bend * (y / L) ** 2 for y in ys]
    for k in range(len(pts) - 1):
        rad = 0.0026 - 0.0015 * k / (len(pts) - 1)
        capsules.append((pts[k], pts[k + 1], rad, "stem"))
    axis_x = lambda y: bend[0] * (y / L) ** 2  # noqa: E731
    axis_z = lambda y: bend[2] * (y / L) ** 2  # noqa: E731
    for k in range(n):
        d = ax[k] / np.linalg.norm(ax[k])
        base_pt = pos[k] - d * c[k] * 0.92
        y_att = max(pos[k, 1] - 0.4 * rad_n[k], 0.0)
        att = np.array([axis_x(y_att), y_att, axis_z(y_att)])
        if np.linalg.norm(base_pt - att) < 0.002:
            continue
        mid = att + 0.6 * (base_pt - att)
        capsules.append((att, mid, 0.0010, "stem"))
        capsules.append((mid, base_pt, 0.0006, "stem"))
    return BunchGeometry(pos, Q, semi, withered, peak_h, peak_w, colors, capsules, L, cultivar)


def place_bunch(scene: Scene, g: BunchGeometry, R: np.ndarray, t: np.ndarray, bunch_id: int,
                of_interest: bool, rng: np.random.Generator) -> None:
    """Add a bunch to ``scene`` with pose ``X_world = R X_bunch + t``."""
    cc = CULTIVAR_COLORS[g.cultivar]
    stem_col = srgb_to_linear((118, 128, 62) if g.cultivar == "chardonnay" else (110, 100, 60))
    stem = Material("stem", tuple(stem_col), ir=0.45, spec=0.05, shininess=15, translucency=0.1,
                    tex_amp=0.15, tex_scale=800.0)
    for k in range(len(g.centres)):
        w = bool(g.withered[k])
        mat = Material("berry", tuple(g.colors[k]), ir=float(rng.uniform(0.45, 0.65)) * (0.6 if w else 1.0),
                       spec=cc["spec"] * (0.3 if w else 1.0), shininess=cc["shin"] * (0.5 if w else 1.0),
                       translucency=cc["trans"] * (0.3 if w else 1.0), tex_amp=0.05, tex_scale=420.0,
                       bloom=cc["bloom"] * float(rng.uniform(0.6, 1.3)), wrinkle=0.8 if w else 0.0)
        scene.add_berry(Berry(R @ g.centres[k] + t, R @ g.Q[k], g.semi[k].copy(), bunch_id, of_interest,
                              float(g.peak_h[k]), float(g.peak_w[k]), w), mat)
    for A, B, r, _ in g.capsules:
        scene.add_capsule(R @ A + t, R @ B + t, r, stem)
