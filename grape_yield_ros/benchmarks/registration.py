"""``registration_ms`` and friends: depth -> colour registration + coloured cloud (paper s.2.2.1).

Input: a 640x480 depth map of a synthetic vine-like scene (tilted background, 150 berries,
missing-depth patches) with a Note-10-like calibration (1-2 cm baseline, small rotation).

* ``registration_ms``: :meth:`Registration.colored_cloud` with a 640x480 colour image (the
  paper's working resolution), pinhole, against the Open3D tensor API doing the same job:
  ``PointCloud.create_from_depth_image`` (into the colour frame) -> ``project_to_depth_image``
  (z-buffer, nearest kept) -> ``create_from_rgbd_image`` (coloured cloud back in the depth frame).
* ``registration_vs_numpy_ms``: the same against plain numpy: eq. 1-4 vectorised with rays
  precomputed once (as the project does), z-buffer by ``np.minimum.at``.
* ``registration_distorted_ms``: rational_polynomial colour + plumb_bob depth camera, against
  the numpy version with the distortion formula added (Open3D has no distortion model).
* ``registration_fullres_ms``: colour image 4032x3024 with its z-buffer at that size, against
  the numpy version on the same input.
* ``registration_fullres_grid_ms``: colour sampled from the 4032x3024 image, z-buffer on a
  640x480 grid (``zbuffer_size``): occlusions resolved at the depth image's density (no anchor).
* ``color_to_depth_ms``: reverse mapping of 150 colour pixels (paper s.4.4), against a scipy
  ``cKDTree`` built over the projected depth pixels and queried for the nearest.

The project's kernels are single-threaded; Open3D uses its own thread pool (capped at the
usable cores by the bench command).
"""

from __future__ import annotations

import numpy as np

from . import figure, selected, time_calls

NAMES = ("registration_ms", "registration_vs_numpy_ms", "registration_distorted_ms", "registration_fullres_ms",
         "registration_fullres_grid_ms", "color_to_depth_ms")

DEPTH_SIZE = (640, 480)
FULL_SIZE = (4032, 3024)


# --------------------------------------------------------------------------- input


def make_calibration(distorted: bool = False, color_size=FULL_SIZE):
    """Note-10-like calibration: colour at ``color_size`` (intrinsics of the full image)."""
    from scipy.spatial.transform import Rotation

    from ..core.types import Calibration, CameraModel

    w, h = color_size
    fc = 0.78 * w  # ~65 degree horizontal field of view
    color = CameraModel(w, h, [[fc, 0, (w - 1) / 2 + 3.2], [0, fc, (h - 1) / 2 - 2.1], [0, 0, 1]],
                        [0.62, -2.7, 0.0011, -0.0006, 1.52, 0.45, -2.55, 1.45] if distorted else np.zeros(5),
                        "rational_polynomial" if distorted else "plumb_bob")
    depth = CameraModel(640, 480, [[505.0, 0, 318.7], [0, 504.2, 241.1], [0, 0, 1]],
                        [0.09, -0.21, 0.0009, 0.0004, 0.08] if distorted else np.zeros(5), "plumb_bob")
    R = Rotation.from_euler("xyz", [0.4, -0.9, 0.25], degrees=True).as_matrix()
    return Calibration(color, depth, R, np.array([0.0145, 0.0021, -0.0008]))


def paint_spheres(depth: np.ndarray, rays: np.ndarray, cam, spheres) -> None:
    """Ray-cast spheres ``[(centre (3,), radius)]`` into ``depth`` (H, W) in place, nearest surface
    wins; ``rays`` (H, W, 3) with unit z, so the ray parameter is the depth."""
    for c, r in spheres:
        u0, v0 = cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy
        rp = int(np.ceil(cam.fx * r / (c[2] - r))) + 2
        ulo, uhi = max(int(u0) - rp, 0), min(int(u0) + rp + 1, cam.width)
        vlo, vhi = max(int(v0) - rp, 0), min(int(v0) + rp + 1, cam.height)
        if ulo >= uhi or vlo >= vhi:
            continue
        d = rays[vlo:vhi, ulo:uhi]
        dd = (d * d).sum(-1)
        b = d @ c
        disc = b * b - dd * (c @ c - r * r)
        t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0.0))) / dd, np.inf)
        depth[vlo:vhi, ulo:uhi] = np.minimum(depth[vlo:vhi, ulo:uhi], t)


def make_scene(calib, seed: int = 0) -> np.ndarray:
    """(480, 640) float32 depth in metres, NaN invalid: tilted background + 150 spheres + holes."""
    from ..core.registration import backproject

    rng = np.random.default_rng(seed)
    cam = calib.depth
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    rays = backproject(uu.ravel(), vv.ravel(), 1.0, cam).reshape(cam.height, cam.width, 3)
    n = np.array([0.25, -0.1, 1.0])
    depth = 0.62 / (rays @ n)  # plane n . X = 0.62 (unit-z rays: t is the depth)
    spheres = [(np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.09, 0.09), rng.uniform(0.36, 0.5)]),
                rng.uniform(0.006, 0.010)) for _ in range(150)]
    paint_spheres(depth, rays, cam, spheres)
    # missing returns: dark patches and a sparse speckle
    holes = rng.random((cam.height // 16, cam.width // 16)) < 0.06
    depth[np.kron(holes, np.ones((16, 16), bool))] = np.nan
    depth[rng.random(depth.shape) < 0.02] = np.nan
    return depth.astype(np.float32)


def make_color(width: int, height: int, seed: int = 1) -> np.ndarray:
    """A deterministic textured BGR uint8 image (content does not matter for timing)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(1, height // 8), max(1, width // 8), 3), dtype=np.uint8)
    import cv2

    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


# --------------------------------------------------------------------------- anchors


class NumpyRegistration:
    """The plain-numpy anchor: eq. 1-4 vectorised, z-buffer by ``np.minimum.at``.

    Rays are precomputed once per calibration (as the project does): the depth camera's
    undistorted once by ``cv2.undistortPoints``; the colour camera's distortion, when it has
    one, in numpy (``cv2.projectPoints`` would also compute its 2N x 15 Jacobian, ~4x slower). Same output as
    :meth:`Registration.colored_cloud` (nearest pixel, nearest point, first index on ties).
    """

    def __init__(self, calib):
        import cv2

        self.calib = calib
        cam = calib.depth
        vv, uu = np.mgrid[0:cam.height, 0:cam.width]
        pix = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
        if cam.has_distortion:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), cam.K, cam.D, None, None, None, crit).reshape(-1, 2)
        else:
            xy = np.stack([(pix[:, 0] - cam.cx) / cam.fx, (pix[:, 1] - cam.cy) / cam.fy], 1)
        self.rays = np.c_[xy, np.ones(len(xy))]
        # R @ ray once per calibration (as the project does), one 1-D array per component
        # (numpy's 1-D fancy indexing is several times faster than row indexing of (n, 3))
        self.rx, self.ry, self.rz = (self.rays @ calib.R.T).T.copy()

    def colored_cloud(self, depth_m, color):
        calib = self.calib
        ch, cw = color.shape[:2]
        ccam = calib.color.scaled(cw, ch) if (cw, ch) != (calib.color.width, calib.color.height) else calib.color
        z = depth_m.ravel()
        idx = np.flatnonzero(np.isfinite(z) & (z > 0))
        zz = z[idx].astype(np.float64)
        T = calib.T
        Zc = self.rz[idx] * zz + T[2]  # eq. 1-2
        iz = 1.0 / Zc
        x = (self.rx[idx] * zz + T[0]) * iz  # eq. 3
        y = (self.ry[idx] * zz + T[1]) * iz
        if ccam.has_distortion:  # OpenCV's rational model (cv2.projectPoints' formula, without its Jacobian)
            k1, k2, p1, p2, k3, k4, k5, k6 = np.r_[ccam.D, np.zeros(8)][:8]
            r2 = x * x + y * y
            rad = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            x, y = (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        ui = np.floor(ccam.fx * x + (ccam.cx + 0.5)).astype(np.int64)  # eq. 4, nearest pixel
        vi = np.floor(ccam.fy * y + (ccam.cy + 0.5)).astype(np.int64)
        ok = (Zc > 0) & (ui >= 0) & (ui < cw) & (vi >= 0) & (vi < ch)
        idx, zz, zc, cell = idx[ok], zz[ok], Zc[ok].astype(np.float32), (vi * cw + ui)[ok]
        zbuf = np.full(cw * ch, np.inf, np.float32)
        np.minimum.at(zbuf, cell, zc)
        near = zc == zbuf[cell]
        first = np.full(cw * ch, np.iinfo(np.int64).max, np.int64)  # ties: the first depth pixel
        np.minimum.at(first, cell[near], idx[near])
        keep = near & (first[cell] == idx)
        k = idx[keep]
        points = (self.rays[k] * zz[keep, None]).astype(np.float32)
        return points, color.reshape(-1, color.shape[2])[cell[keep]], k


class Open3DRegistration:
    """The Open3D tensor-API anchor (CPU): depth -> points in the colour frame -> z-buffered depth
    image in the colour camera -> RGBD -> coloured cloud in the depth frame. Pinhole only."""

    def __init__(self, calib):
        import open3d as o3d
        import open3d.core as o3c

        self.o3d, self.o3c = o3d, o3c
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = calib.R, calib.T  # depth -> colour
        self.calib = calib
        self.Kd = o3c.Tensor(calib.depth.K)
        self.to_color = o3c.Tensor(np.linalg.inv(M))  # extrinsic: world (= colour frame) -> depth camera
        self.to_depth = o3c.Tensor(M)  # extrinsic: world (= depth frame) -> colour camera
        self.eye = o3c.Tensor(np.eye(4))

    def colored_cloud(self, depth_m, color):
        o3d, o3c = self.o3d, self.o3c
        ch, cw = color.shape[:2]
        Kc = o3c.Tensor(self.calib.color.scaled(cw, ch).K)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.nan_to_num(depth_m, nan=0.0)))
        pcd = o3d.t.geometry.PointCloud.create_from_depth_image(dimg, self.Kd, self.to_color,
                                                                 depth_scale=1.0, depth_max=100.0)
        dc = pcd.project_to_depth_image(cw, ch, Kc, self.eye, depth_scale=1.0, depth_max=100.0)
        rgbd = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color))), dc)
        out = o3d.t.geometry.PointCloud.create_from_rgbd_image(rgbd, Kc, self.to_depth,
                                                                depth_scale=1.0, depth_max=100.0)
        return out.point.positions.numpy(), out.point.colors.numpy()


def _open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError):  # OSError: a system library missing (libusb-1.0)
        return False
    return True


def _agreement(a: np.ndarray, b: np.ndarray) -> float:
    """|A & B| / |A | B| of two sets of depth indices."""
    inter = np.intersect1d(a, b, assume_unique=True).size
    union = a.size + b.size - inter
    return round(inter / union, 5) if union else 1.0


# --------------------------------------------------------------------------- figures


def figures(quick: bool, only=None) -> list[dict]:
    from ..core.registration import Registration

    def want(*names):
        return any(selected(n, only) for n in names)

    reps = 15 if quick else 60
    budget = 2.0 if quick else 15.0  # seconds per timing at most
    figs = []

    calib = make_calibration(distorted=False)
    reg = Registration(calib)
    depth = make_scene(calib)
    color = make_color(*DEPTH_SIZE)
    npreg = NumpyRegistration(calib)
    project = lambda: reg.colored_cloud(depth, color)  # noqa: E731
    numpy_anchor = lambda: npreg.colored_cloud(depth, color)  # noqa: E731
    n_pts = len(project()[2])
    note = (f"640x480 depth ({int(np.isfinite(depth).sum())} valid) + 640x480 colour, pinhole, "
            f"{n_pts} points; project single-threaded numba")
    agree = _agreement(project()[2], numpy_anchor()[2])
    if _open3d_available():
        import open3d

        o3reg = Open3DRegistration(calib)
        ours, nump, o3 = time_calls([project, numpy_anchor, lambda: o3reg.colored_cloud(depth, color)],
                                    reps, 3, budget)
        figs.append(figure("registration_ms", ours, "ms", f"open3d {open3d.__version__} tensor API (CPU)", o3,
                           note=note))
    else:
        ours, nump = time_calls([project, numpy_anchor], reps, 3, budget)
        figs.append(figure("registration_ms", ours, "ms", "open3d tensor API (CPU)", missing="open3d", note=note))
    figs.append(figure("registration_vs_numpy_ms", ours, "ms", "numpy np.minimum.at", nump, note=note,
                       agreement=agree))

    if not want("registration_distorted_ms", "registration_fullres_ms", "registration_fullres_grid_ms",
                "color_to_depth_ms"):
        return figs

    # with lens distortion (rational_polynomial colour, plumb_bob depth)
    calib_d = make_calibration(distorted=True)
    reg_d = Registration(calib_d)
    np_d = NumpyRegistration(calib_d)
    ours_d, nump_d = time_calls([lambda: reg_d.colored_cloud(depth, color), lambda: np_d.colored_cloud(depth, color)],
                                reps, 3, budget)
    figs.append(figure("registration_distorted_ms", ours_d, "ms", "numpy np.minimum.at", nump_d,
                       note="as registration_ms with rational_polynomial colour and plumb_bob depth distortion",
                       agreement=_agreement(reg_d.colored_cloud(depth, color)[2], np_d.colored_cloud(depth, color)[2])))

    # full-resolution colour image
    big = make_color(*FULL_SIZE)
    r_full = max(5, reps // 3)
    ours_f, nump_f, ours_g = time_calls([lambda: reg.colored_cloud(depth, big), lambda: npreg.colored_cloud(depth, big),
                                         lambda: reg.colored_cloud(depth, big, zbuffer_size=DEPTH_SIZE)],
                                        r_full, 1, budget)
    figs.append(figure("registration_fullres_ms", ours_f, "ms", "numpy np.minimum.at", nump_f,
                       note="640x480 depth + 4032x3024 colour, z-buffer at 4032x3024",
                       agreement=_agreement(reg.colored_cloud(depth, big)[2], npreg.colored_cloud(depth, big)[2])))
    figs.append(figure("registration_fullres_grid_ms", ours_g, "ms", "—",
                       note="640x480 depth + 4032x3024 colour sampled, z-buffer on a 640x480 grid"))

    # reverse mapping, 150 queries (a frame's berries)
    rng = np.random.default_rng(5)
    q = np.c_[rng.uniform(0.2, 0.8, 150) * FULL_SIZE[0], rng.uniform(0.2, 0.8, 150) * FULL_SIZE[1]]

    def kdtree():
        from scipy.spatial import cKDTree

        uv = reg.depth_to_color(depth).reshape(-1, 2)
        ok = np.flatnonzero(np.isfinite(uv[:, 0]))
        _, j = cKDTree(uv[ok]).query(q)
        return np.c_[ok[j] % depth.shape[1], ok[j] // depth.shape[1]]

    ours_r, kd = time_calls([lambda: reg.color_to_depth(q, depth), kdtree], max(5, reps // 2), 1, budget)
    figs.append(figure("color_to_depth_ms", ours_r, "ms", "scipy cKDTree over projected depth pixels", kd,
                       note="150 colour pixels -> nearest visible depth pixel (the tree ignores occlusion)"))
    return figs
