"""Scene builders: ``field``, ``lab``, ``vine``, ``checkerboard``.

Each builder returns a :class:`~.scene.Scene` in the world frame = the depth camera's
optical frame for that frame (x right, y down, z forward, metres). Up is ``-y``.
"""

from __future__ import annotations

import numpy as np

from .bunch import make_bunch, place_bunch
from .config import SimParams
from .scene import Material, Scene, srgb_to_linear


def rot(axis: np.ndarray, ang: float) -> np.ndarray:
    """Rotation matrix about unit ``axis`` by ``ang`` radians (Rodrigues)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _plane_axes(normal, spin):
    n = _unit(normal)
    ref = np.array([0.0, -1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = _unit(np.cross(ref, n))
    e2 = np.cross(n, e1)
    c, s = np.cos(spin), np.sin(spin)
    return c * e1 + s * e2, -s * e1 + c * e2, n


def _lighting(scene: Scene, rng, sunny: bool | None = None, backlit_ok=True):
    sunny = bool(rng.random() < 0.6) if sunny is None else sunny
    el = np.deg2rad(rng.uniform(20, 70))
    az = rng.uniform(-np.pi, np.pi) if backlit_ok else rng.uniform(-2.4, 2.4)
    # az = 0: sun behind the camera; pi: sun behind the scene (backlight)
    d = np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
    scene.sun_dir = d
    if sunny:
        scene.sun_rgb = np.array([3.2, 3.0, 2.7]) * rng.uniform(0.8, 1.2)
        scene.amb_rgb = np.array([0.45, 0.52, 0.65]) * rng.uniform(0.8, 1.2)
        scene.ir_ambient = float(rng.uniform(0.15, 0.4))
    else:
        scene.sun_rgb = np.array([0.35, 0.35, 0.36]) * rng.uniform(0.6, 1.4)
        scene.amb_rgb = np.array([1.0, 1.03, 1.08]) * rng.uniform(0.8, 1.2)
        scene.ir_ambient = float(rng.uniform(0.03, 0.10))
    scene.extras["sunny"] = sunny


def _leaf_material(rng):
    g = np.array([rng.uniform(55, 95), rng.uniform(105, 150), rng.uniform(28, 55)])
    return Material("leaf", tuple(srgb_to_linear(g)), ir=float(rng.uniform(0.45, 0.6)), spec=0.06,
                    shininess=25, translucency=0.35, tex_amp=0.12, tex_scale=120.0)


def _add_leaves(scene: Scene, rng, n: int, zrange, xy_scale, avoid=None, r_scale=1.0):
    """Vine leaves: palmate five-lobed discs, mostly facing the camera.

    ``avoid``: (centre (3,), radius) of a region leaves in front of it must not cover.
    """
    for _ in range(n):
        for _try in range(20):
            z = rng.uniform(*zrange)
            x = rng.uniform(-1, 1) * xy_scale * z
            y = rng.uniform(-0.8, 0.7) * xy_scale * z
            R = rng.uniform(0.05, 0.11) * r_scale
            C = np.array([x, y, z])
            if avoid is not None:
                ac, ar = avoid
                if z < ac[2] + ar:
                    lat = np.hypot(x / z - ac[0] / ac[2], y / z - ac[1] / ac[2]) * ac[2]
                    if lat < ar + 0.5 * R:
                        continue
            break
        else:
            continue  # no place found that keeps the bunch of interest clear
        normal = _unit(np.array([rng.normal(0, 0.5), rng.normal(-0.3, 0.4), -1.0]))
        E1, E2, N = _plane_axes(normal, rng.uniform(-0.8, 0.8))
        scene.add_planar(C, E1, E2, N, "leaf",
                         (R, rng.uniform(0.12, 0.3), rng.uniform(0, 6.28), rng.uniform(0.3, 0.6)),
                         _leaf_material(rng))


def _wood(rng, green=False):
    c = (rng.uniform(95, 130), rng.uniform(80, 100), rng.uniform(45, 65)) if not green else (
        rng.uniform(110, 140), rng.uniform(110, 130), rng.uniform(55, 75))
    return Material("wood", tuple(srgb_to_linear(c)), ir=float(rng.uniform(0.3, 0.45)), spec=0.03,
                    shininess=10, tex_amp=0.3, tex_scale=200.0)


def _netting(scene: Scene, rng, z: float):
    normal = _unit(np.array([rng.normal(0, 0.25), rng.normal(0, 0.2), -1.0]))
    E1, E2, N = _plane_axes(normal, rng.uniform(-0.3, 0.3))
    white = rng.random() < 0.7
    col = srgb_to_linear((205, 205, 200) if white else (30, 30, 32))
    mat = Material("net", tuple(col), ir=0.6 if white else 0.2, spec=0.05, shininess=10, tex_amp=0.05)
    scene.add_planar(np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), z]), E1, E2, N, "net",
                     (2.0, 2.0, rng.uniform(0.016, 0.026), rng.uniform(0.0005, 0.0008),
                      np.deg2rad(rng.uniform(35, 55)), rng.uniform(0.0, 0.0008)), mat)


def _bunch_pose(rng, centre, tilt_deg=12.0):
    R = rot([0, 1, 0], rng.uniform(0, 2 * np.pi))
    R = rot([0, 0, 1], np.deg2rad(rng.normal(0, tilt_deg))) @ rot([1, 0, 0], np.deg2rad(rng.normal(0, tilt_deg))) @ R
    return R


def build_field(rng: np.random.Generator, p: SimParams, color_fy: float, color_h: int,
                depth_range=(0.15, 0.40), with_bunches=True) -> Scene:
    """A bunch in front of a vine: leaves, canes, trunk, bird netting, other bunches further back."""
    sc = Scene()
    _lighting(sc, rng)
    sc.env = "outdoor"
    if with_bunches:
        g = make_bunch(rng, p)
        # distance so that the bunch roughly fills the frame (70-95 % of the image height)
        fill = rng.uniform(0.7, 0.95)
        D = np.clip(color_fy * g.length / (fill * color_h), *depth_range)
        D = float(np.clip(D * rng.uniform(0.9, 1.15), *depth_range))
        cx = rng.uniform(-0.08, 0.08) * D
        cy = rng.uniform(-0.06, 0.06) * D
        R = _bunch_pose(rng, None)
        top = np.array([cx, cy, D]) - R @ np.array([0.0, g.length * 0.5, 0.0])
        place_bunch(sc, g, R, top, 0, True, rng)
        sc.focus_m = D - 0.02
        front = D
        # cane the bunch hangs from
        cane_y = top[1] - 0.03 - rng.uniform(0.0, 0.03)
        ang = rng.normal(0, 0.15)
        a = np.array([-1.0, cane_y - np.tan(ang), D + rng.uniform(0.0, 0.04)])
        b = np.array([1.0, cane_y + np.tan(ang), D + rng.uniform(0.0, 0.04)])
        sc.add_capsule(a, b, rng.uniform(0.004, 0.007), _wood(rng))
        sc.add_capsule(top, np.array([top[0], cane_y, top[2]]), 0.0025, _wood(rng, green=True))
        # other bunches further back, out of focus
        for k in range(int(rng.integers(1, 4))):
            gk = make_bunch(rng, p, n=int(rng.integers(40, 180)))
            zk = D + rng.uniform(0.12, 0.5)
            side = rng.choice([-1.0, 1.0])
            xk = side * rng.uniform(0.25, 0.6) * zk
            yk = rng.uniform(-0.3, 0.3) * zk
            Rk = _bunch_pose(rng, None)
            place_bunch(sc, gk, Rk, np.array([xk, yk - gk.length * 0.5, zk]), k + 1, False, rng)
        avoid = (np.array([cx, cy, D]), g.length * 0.55)
        sc.extras["bunch_length_m"] = g.length
        sc.extras["cultivar"] = g.cultivar
    else:
        D = float(rng.uniform(depth_range[0] + 0.1, depth_range[1] + 0.2))
        sc.focus_m = D
        front = D
        avoid = None
    # the next row of vines, far behind: weak, noisy ToF returns (removed by the confidence filter)
    if rng.random() < 0.8:
        zc = rng.uniform(1.4, 2.8)
        normal = _unit(np.array([rng.normal(0, 0.3), rng.normal(0, 0.1), -1.0]))
        E1, E2, N = _plane_axes(normal, 0.0)
        g = np.array([rng.uniform(45, 75), rng.uniform(75, 105), rng.uniform(30, 45)])
        mat = Material("canopy", tuple(srgb_to_linear(g)), ir=float(rng.uniform(0.4, 0.55)), spec=0.02,
                       shininess=10, tex_amp=0.45, tex_scale=9.0)
        # from the ground up to ~1.8 m (the camera is ~1 m above the ground), open sky above
        top = -0.8 + rng.normal(0, 0.1)
        sc.add_planar(np.array([0.0, (top + 1.0) / 2, zc]), E1, E2, N, "rect", (4.0, (1.0 - top) / 2), mat)
    # netting behind the bunch (paper Fig. 8: many peaks on the netting in the background)
    if rng.random() < 0.6:
        _netting(sc, rng, front + rng.uniform(0.06, 0.25))
    # trunk
    if rng.random() < 0.5:
        zt = front + rng.uniform(0.15, 0.5)
        xt = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.35) * zt
        sc.add_capsule(np.array([xt, -2.0, zt]), np.array([xt + rng.normal(0, 0.05), 2.0, zt]),
                       rng.uniform(0.025, 0.045), _wood(rng))
    # canes
    for _ in range(int(rng.integers(2, 6))):
        zc = front + rng.uniform(0.03, 0.6)
        a = np.array([rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), zc]) * np.array([zc, zc, 1])
        d = _unit(rng.normal(size=3) * np.array([1, 1, 0.15])) * 0.8
        A, B = a - d, a + d
        A[2], B[2] = max(A[2], front + 0.02), max(B[2], front + 0.02)
        sc.add_capsule(A, B, rng.uniform(0.003, 0.007), _wood(rng, green=rng.random() < 0.4))
    # leaves: many behind, a few in front at the sides
    dens = max(1.0, front / 0.3) ** 2     # a wider view at a longer range sees more leaves
    _add_leaves(sc, rng, int(rng.integers(10, 26) * dens), (front + 0.03, front + 0.7), 0.8, avoid)
    # now and then a leaf between the camera and the bunch's plane, off to the side
    _add_leaves(sc, rng, int(rng.random() < 0.5), (max(0.1, front - 0.06), front), 0.7, avoid, r_scale=0.6)
    return sc


def build_vine(rng, p: SimParams, color_fy, color_h, depth_range=(0.15, 0.40)) -> Scene:
    """Vines without grapes (background images for augmentation)."""
    return build_field(rng, p, color_fy, color_h, depth_range=depth_range, with_bunches=False)


def lab_bunch(rng, p: SimParams):
    """The bunch and mount of one lab session (kept across the turntable angles)."""
    return make_bunch(rng, p)


def build_lab(rng, p: SimParams, g, angle_rad: float, session: dict, D: float = 0.200) -> Scene:
    """Bunch hanging ``D`` (200 mm, paper section 2.1) from the camera on a turntable at
    ``angle_rad``; plain background.

    ``session`` holds what stays fixed over the angles: tilt, mount arm radius and phase,
    backdrop distance, lighting seed.
    """
    sc = Scene()
    sc.env = "plain"
    srng = np.random.default_rng(session["seed"])
    _lighting(sc, srng, sunny=False)
    sc.sun_rgb = np.array([1.6, 1.55, 1.45])
    sc.sun_dir = _unit(np.array([0.4, -0.8, -0.6]))
    sc.amb_rgb = np.array([0.55, 0.55, 0.57])
    sc.ir_ambient = 0.005
    axis_x = 0.0
    R = rot([0, 1, 0], angle_rad) @ session["R0"]
    # hanging point on the rotation axis, bunch centre at 200 mm
    top = np.array([axis_x, -g.length * 0.5, D]) - R @ np.array([0.0, 0.0, 0.0])
    place_bunch(sc, g, R, top, 0, True, np.random.default_rng(session["seed"] + 1))
    sc.focus_m = D - 0.015
    plain = Material("plain", tuple(srgb_to_linear(session["mount_rgb"])), ir=0.4, spec=0.1, shininess=30,
                     tex_amp=0.02)
    # hook from the turntable down to the peduncle, and the turntable's rotating post
    sc.add_capsule(np.array([axis_x, -0.6, D]), top + np.array([0, -0.03, 0]), 0.002, plain)
    arm = session["arm_m"]
    ph = angle_rad + session["arm_phase"]
    post = np.array([axis_x + arm * np.sin(ph), 0.0, D - arm * np.cos(ph)])
    sc.add_capsule(post + np.array([0, -0.6, 0]), post + np.array([0, g.length * 0.6, 0]), session["post_r"], plain)
    sc.extras["post_xz"] = (float(post[0]), float(post[2]))
    back = Material("plain", tuple(srgb_to_linear(session["back_rgb"])), ir=0.5, spec=0.0, tex_amp=0.03)
    zb = session["back_z"] + (D - 0.2)
    sc.add_planar(np.array([0, 0, zb]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0]),
                  "rect", (3.0, 3.0), back)
    sc.extras["bunch_length_m"] = g.length
    sc.extras["cultivar"] = g.cultivar
    return sc


def lab_session(rng, g) -> dict:
    return {
        "seed": int(rng.integers(1 << 30)),
        "R0": rot([1, 0, 0], np.deg2rad(rng.normal(0, 6))) @ rot([0, 0, 1], np.deg2rad(rng.normal(0, 6))),
        "arm_m": float(rng.uniform(0.06, 0.09)),
        "arm_phase": float(rng.uniform(0, 2 * np.pi)),
        "post_r": float(rng.uniform(0.008, 0.012)),
        "mount_rgb": (60, 60, 62),
        "back_rgb": tuple(float(v) for v in (rng.uniform(20, 60),) * 3) if rng.random() < 0.5 else (215, 215, 210),
        "back_z": float(rng.uniform(0.8, 1.2)),
    }


def lab_post_hides(g, session, angle_rad: float, D: float = 0.2) -> bool:
    """True when the turntable post stands between the camera and the bunch."""
    arm = session["arm_m"]
    ph = angle_rad + session["arm_phase"]
    px, pz = arm * np.sin(ph), D - arm * np.cos(ph)
    if pz >= D:
        return False
    half = 0.5 * (np.ptp(g.centres[:, 0]) + np.ptp(g.centres[:, 2])) * 0.5 + 0.007
    # lateral offset of the post's line of sight at the bunch's depth
    lat = abs(px / pz * D)
    return lat < 0.6 * half + session["post_r"]


def build_checkerboard(rng, p: SimParams, board: dict, drange=(0.25, 0.45)) -> Scene:
    """A printed checkerboard on acrylic at a random pose; black ink absorbs the ToF's IR."""
    sc = Scene()
    sc.env = "plain"
    _lighting(sc, rng, sunny=False)
    sc.amb_rgb = np.array([0.7, 0.7, 0.72])
    sc.ir_ambient = 0.01
    D = rng.uniform(*drange)
    normal = _unit(np.array([rng.normal(0, 0.35), rng.normal(0, 0.3), -1.0]))
    E1, E2, N = _plane_axes(normal, np.deg2rad(rng.normal(0, 8)) + np.pi / 2)
    # make E1 roughly +x, E2 roughly +y
    if E1[0] < 0:
        E1, E2 = -E1, -E2
    if abs(E1[0]) < abs(E2[0]):
        E1, E2 = E2, -E1
    if E2[1] < 0:
        E2, N = -E2, -N
    C = np.array([rng.uniform(-0.1, 0.1) * D, rng.uniform(-0.08, 0.08) * D, D])
    sq = board["square_m"]
    cols, rows = board["cols"], board["rows"]     # squares
    margin = board["margin_m"]
    mat = Material("board", tuple(srgb_to_linear((235, 235, 232))), ir=0.85, spec=0.04, shininess=40,
                   tex_amp=0.0, extra=(sq, cols, rows))
    sc.add_planar(C, E1, E2, N, "rect", (cols * sq / 2 + margin, rows * sq / 2 + margin), mat)
    back = Material("plain", tuple(srgb_to_linear((110, 105, 95))), ir=0.4, tex_amp=0.05)
    sc.add_planar(np.array([0, 0, D + 0.9]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0]),
                  "rect", (4.0, 4.0), back)
    sc.focus_m = D
    # inner corners in the world frame, row-major (OpenCV order: cols-1 per row)
    ii, jj = np.meshgrid(np.arange(1, cols), np.arange(1, rows))
    s = (ii.ravel() - cols / 2) * sq
    q = (jj.ravel() - rows / 2) * sq
    corners = C + s[:, None] * E1 + q[:, None] * E2
    sc.extras["board"] = {"centre": C, "E1": E1, "E2": E2, "N": N, "corners": corners}
    return sc
