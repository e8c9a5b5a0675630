"""Registration (paper s.2.2.1 eq. 1-4, reverse mapping s.4.4) against independent references.

References used: the equations written out by hand in float64 (pinhole), OpenCV's
``projectPoints`` / ``fisheye.projectPoints`` / ``undistortPointsIter`` (distortion), and
an analytic ray caster of a tilted plane plus a box (visibility from the colour camera).
"""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grape_yield_ros.core.params import RegistrationParams
from grape_yield_ros.core.registration import Registration, backproject, project
from grape_yield_ros.core.types import Calibration, CameraModel
from grape_yield_ros.errors import CalibrationError

RATIONAL_D = [0.55, -2.6, 0.0012, -0.0007, 1.45, 0.42, -2.45, 1.38]  # Azure-Kinect-like rational_polynomial
PLUMB_D = [0.08, -0.16, 0.0015, -0.001, 0.05]


def depth_cam(D=None, model="plumb_bob"):
    return CameraModel(640, 480, [[505.0, 0, 321.3], [0, 503.5, 238.7], [0, 0, 1]],
                       np.zeros(5) if D is None else D, model)


def color_cam(D=None, model="plumb_bob", w=2560, h=1920):
    s = w / 2560
    return CameraModel(w, h, [[1950.0 * s, 0, 1281.4 * s], [0, 1948.0 * s, 958.2 * s], [0, 0, 1]],
                       np.zeros(5) if D is None else D, model)


def calibration(color=None, depth=None, euler_deg=(0.8, -1.5, 0.4), T=(0.025, -0.004, 0.002)):
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    return Calibration(color or color_cam(), depth or depth_cam(), R, np.asarray(T, float))


# ---------------------------------------------------------------------------- analytic scene


PLANE_N = np.array([-0.35, 0.1, 1.0])  # tilted plane n . X = PLANE_D (depth frame)
PLANE_D = 0.9
BOX_LO = np.array([-0.08, -0.06, 0.55])
BOX_HI = np.array([0.07, 0.05, 0.70])


def cast(origin, dirs):
    """First hit distance (in units of ``dirs``) of rays origin + t * dirs with the plane or box."""
    dirs = np.asarray(dirs, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = (PLANE_D - origin @ PLANE_N) / (dirs @ PLANE_N)
        t_plane = np.where(t_plane > 0, t_plane, np.inf)
        t1 = (BOX_LO - origin) / dirs
        t2 = (BOX_HI - origin) / dirs
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    t_box = np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)
    return np.minimum(t_plane, t_box)


def render_depth(cam):
    """Depth image (metres, float32) of the scene from a pinhole depth camera at the origin."""
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    rays = np.stack([(uu.ravel() - cam.cx) / cam.fx, (vv.ravel() - cam.cy) / cam.fy, np.ones(uu.size)], 1)
    t = cast(np.zeros(3), rays)  # rays have unit z, so t is the depth
    return np.where(np.isfinite(t), t, np.nan).reshape(cam.height, cam.width).astype(np.float32)


def hand_projection(calib, u, v, z):
    """Eq. 1-4 written out (no distortion), float64."""
    Kd, Kc = calib.depth.K, calib.color.K
    Xd = np.stack([z * (u - Kd[0, 2]) / Kd[0, 0], z * (v - Kd[1, 2]) / Kd[1, 1], z], 1)  # eq. 1
    Xc = Xd @ calib.R.T + calib.T  # eq. 2
    xc = Xc[:, :2] / Xc[:, 2:3]  # eq. 3
    return np.stack([Kc[0, 0] * xc[:, 0] + Kc[0, 2], Kc[1, 1] * xc[:, 1] + Kc[1, 2]], 1), Xc  # eq. 4


def undistort_cv(uv, cam):
    """OpenCV's iterative undistortion run to convergence: (N, 2) pixels -> normalised coordinates."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-12)
    return cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), cam.K, cam.D, None, None, None,
                               crit).reshape(-1, 2)


# ---------------------------------------------------------------------------- point-wise API


def test_pinhole_project_and_backproject_match_hand_computation():
    cam = color_cam()
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-0.5, 0.5, (500, 2)), rng.uniform(0.3, 2.0, 500)]
    uv, valid = project(P, cam)
    expect = np.c_[1950.0 * P[:, 0] / P[:, 2] + 1281.4, 1948.0 * P[:, 1] / P[:, 2] + 958.2]
    assert valid.all()
    np.testing.assert_allclose(uv, expect, atol=1e-9)
    np.testing.assert_allclose(backproject(uv[:, 0], uv[:, 1], P[:, 2], cam), P, atol=1e-12)


def test_project_marks_points_behind_or_nonfinite_invalid():
    uv, valid = project(np.array([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0], [np.nan, 0, 1], [0.1, 0.2, 1.0]]), color_cam())
    assert valid.tolist() == [False, False, False, True]
    assert np.isnan(uv[:3]).all() and np.isfinite(uv[3]).all()


@pytest.mark.parametrize("model,D", [("plumb_bob", PLUMB_D), ("rational_polynomial", RATIONAL_D),
                                     ("rational_polynomial", RATIONAL_D + [0.001, -0.0005, 0.0008, 0.0002]),
                                     ("equidistant", [0.04, -0.012, 0.003, -0.0007])])
def test_distorted_projection_matches_opencv_and_inverts(model, D):
    cam = color_cam(D, model)
    rng = np.random.default_rng(1)
    P = np.c_[rng.uniform(-0.55, 0.55, (2000, 2)), rng.uniform(0.4, 1.6, 2000)]
    uv, valid = project(P, cam)
    assert valid.all()
    if model == "equidistant":
        ref = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)[0]
    else:
        ref = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.D)[0]
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    # backproject o project = identity (Newton inverse of the distortion)
    np.testing.assert_allclose(backproject(uv[:, 0], uv[:, 1], P[:, 2], cam), P, atol=1e-9)
    # apply_distortion=False is the plain pinhole
    uv0, _ = project(P, cam, apply_distortion=False)
    np.testing.assert_allclose(uv0, project(P, color_cam())[0], atol=1e-9)


def test_backproject_matches_opencv_undistort():
    cam = depth_cam(RATIONAL_D, "rational_polynomial")
    rng = np.random.default_rng(2)
    uv = np.c_[rng.uniform(0, 639, 1000), rng.uniform(0, 479, 1000)]
    ref = undistort_cv(uv, cam)
    X = backproject(uv[:, 0], uv[:, 1], 2.0, cam)
    np.testing.assert_allclose(X[:, :2] / 2.0, ref, atol=1e-7)
    np.testing.assert_allclose(X[:, 2], 2.0)


def test_folded_distortion_region_is_invalid():
    # k1 = -0.5: r (1 - 0.5 r^2) peaks at r = 0.816; a point at r = 1.5 would fold back into the image
    cam = color_cam([-0.5, 0, 0, 0, 0])
    uv, valid = project(np.array([[0.3, 0.0, 1.0], [1.5, 0.0, 1.0]]), cam)
    assert valid.tolist() == [True, False]
    # and no pixel is given a ray beyond the fold
    X = backproject([cam.cx + 0.5 * cam.fx], [cam.cy], 1.0, cam)
    assert np.isfinite(X).all() and np.hypot(X[0, 0], X[0, 1]) < 0.816


def test_backproject_invalid_depth_and_empty():
    X = backproject([10, 20, 30], [5, 5, 5], [np.nan, 0.0, 1.0], depth_cam())
    assert np.isnan(X[:2]).all() and np.isfinite(X[2]).all()
    assert backproject([], [], [], depth_cam()).shape == (0, 3)
    uv, valid = project(np.empty((0, 3)), color_cam())
    assert uv.shape == (0, 2) and valid.shape == (0,)


# ---------------------------------------------------------------------------- the per-frame object


def test_depth_to_color_within_0_1_px_of_hand_computed():
    calib = calibration()
    reg = Registration(calib)
    depth = render_depth(calib.depth)
    uv = reg.depth_to_color(depth)
    vv, uu = np.mgrid[0:480, 0:640]
    ok = np.isfinite(depth)
    expect, _ = hand_projection(calib, uu[ok].astype(float), vv[ok].astype(float), depth[ok].astype(float))
    err = np.abs(uv[ok] - expect).max()
    assert err < 0.1, err
    assert np.isnan(uv[~ok]).all()
    # the points are eq. 1
    pts = reg.depth_points(depth)
    np.testing.assert_allclose(pts[ok], backproject(uu[ok], vv[ok], depth[ok], calib.depth), rtol=1e-6, atol=1e-7)


def test_depth_to_color_with_distortion_matches_opencv():
    calib = calibration(color=color_cam(RATIONAL_D, "rational_polynomial"),
                        depth=depth_cam(PLUMB_D, "plumb_bob"))
    reg = Registration(calib)
    depth = render_depth(calib.depth)  # any depth will do here
    vv, uu = np.mgrid[0:480, 0:640]
    ok = np.isfinite(depth)
    uvd = np.c_[uu[ok], vv[ok]].astype(float)
    xy = undistort_cv(uvd, calib.depth)
    Xd = np.c_[xy, np.ones(len(xy))] * depth[ok, None]
    rvec = cv2.Rodrigues(calib.R)[0]
    ref = cv2.projectPoints(Xd, rvec, calib.T, calib.color.K, calib.color.D)[0].reshape(-1, 2)
    err = np.abs(reg.depth_to_color(depth)[ok] - ref).max()
    assert err < 0.1, err
    # RegistrationParams(apply_distortion=False) is the paper's pinhole mapping
    reg0 = Registration(calib, RegistrationParams(apply_distortion=False))
    expect, _ = hand_projection(calib, uvd[:, 0], uvd[:, 1], depth[ok].astype(float))
    assert np.abs(reg0.depth_to_color(depth)[ok] - expect).max() < 0.1


def visible_from_color(calib, Xd):
    """Analytic visibility of depth-frame points from the colour camera (ray cast from its centre)."""
    centre = -calib.R.T @ calib.T
    dirs = Xd - centre
    t = cast(centre, dirs)
    return np.abs(t - 1.0) < 1e-6


def test_depth_color_depth_round_trip_within_half_pixel():
    from scipy.ndimage import maximum_filter, minimum_filter

    calib = calibration(color=color_cam(PLUMB_D))
    reg = Registration(calib)
    depth = render_depth(calib.depth)
    uv = reg.depth_to_color(depth).reshape(-1, 2)
    inside = np.isfinite(uv).all(1) & (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < 2557) & (uv[:, 1] < 1917)
    idx = np.flatnonzero(inside)[::5]
    Xd = reg.depth_points(depth).reshape(-1, 3)[idx].astype(float)
    vis = visible_from_color(calib, Xd)
    assert vis.sum() > 20000 and (~vis).sum() > 100  # the box hides part of the plane
    back = reg.color_to_depth(uv[idx], depth)
    start = np.c_[idx % 640, idx // 640]
    err = np.hypot(*(back[vis] - start[vis]).T)
    assert np.isfinite(err).all()
    # away from depth discontinuities (3 depth px) every visible pixel comes back to itself
    filled = np.nan_to_num(depth, nan=0.0)
    edge = (maximum_filter(filled, 7) - minimum_filter(filled, 7) > 0.05).ravel()[idx][vis]
    assert (~edge).sum() > 20000
    assert err[~edge].max() <= 0.5, err[~edge].max()
    assert np.mean(err <= 0.5) > 0.995
    # next to an occluding edge the z-buffer cell is shared, and the nearer surface wins
    b = back[vis][err > 0.5].astype(int)
    assert np.all(depth[b[:, 1], b[:, 0]] <= depth.ravel()[idx][vis][err > 0.5] + 0.01)
    # occluded depth pixels map back to the occluder (the nearer surface)
    occ = idx[~vis]
    b = reg.color_to_depth(uv[occ], depth)
    assert np.isfinite(b).all()
    z_back = depth[b[:, 1].astype(int), b[:, 0].astype(int)]
    assert np.mean(z_back < depth.ravel()[occ] - 0.05) > 0.99


def test_color_to_depth_away_from_data_and_empty():
    calib = calibration()
    reg = Registration(calib)
    depth = np.full((480, 640), np.nan, np.float32)
    depth[200:260, 300:380] = 0.7
    q = np.array([[1281.0, 958.0], [100.0, 100.0], [-50.0, 10.0], [np.nan, 3.0]])
    out = reg.color_to_depth(q, depth)
    assert out.shape == (4, 2)
    assert np.isnan(out[1:]).all()
    assert reg.color_to_depth(np.empty((0, 2)), depth).shape == (0, 2)


def test_zbuffer_keeps_the_nearest_of_overlapping_surfaces():
    # a near plane (0.4 m) in front of a far one (1.2 m); 6 cm baseline: in the colour view the
    # near plane covers far-plane pixels next to its edge
    dcam = depth_cam()
    calib = Calibration(CameraModel(640, 480, dcam.K), dcam, np.eye(3), [0.06, 0.0, 0.0])
    depth = np.full((480, 640), 1.2, np.float32)
    depth[150:330, 220:420] = 0.4
    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    reg = Registration(calib)
    pts, cols, index = reg.colored_cloud(depth, color)
    # independent reference: round every projection to its pixel, keep the smallest Z_c per pixel
    uv, Xc = hand_projection(calib, (np.arange(depth.size) % 640).astype(float),
                             (np.arange(depth.size) // 640).astype(float), depth.ravel().astype(float))
    px = np.floor(uv + 0.5).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 480)
    cell = px[:, 1] * 640 + px[:, 0]
    cand = np.flatnonzero(inside)
    order = np.lexsort((Xc[cand, 2], cell[cand]))
    srt = cand[order]
    first = np.r_[True, cell[srt][1:] != cell[srt][:-1]]
    expect = np.sort(srt[first])
    n_shared = np.sum(~first)
    assert n_shared > 5000  # many far-plane pixels collide with near-plane ones
    np.testing.assert_array_equal(index, expect)
    # no far-plane point survives where a near-plane point took the colour pixel
    near_cells = set(cell[(depth.ravel() < 1) & inside].tolist())
    far_kept = index[depth.ravel()[index] > 1]
    assert not near_cells & set(cell[far_kept].tolist())
    # the colours are those of the winning pixel, the points those of eq. 1
    np.testing.assert_array_equal(cols, color.reshape(-1, 3)[cell[index]])
    np.testing.assert_allclose(pts, reg.depth_points(depth).reshape(-1, 3)[index])
    assert pts.dtype == np.float32 and cols.dtype == np.uint8 and index.dtype == np.int64


def test_colored_cloud_scales_intrinsics_to_the_colour_image_size():
    calib = calibration(color=color_cam(PLUMB_D))  # calibration at 2560x1920
    reg = Registration(calib)
    depth = render_depth(calib.depth)
    h, w = 480, 640  # colour image at a quarter of the calibration size
    vv, uu = np.mgrid[0:h, 0:w]
    # each pixel's colour encodes its own coordinates
    color = np.stack([uu % 256, vv % 256, (uu // 256) + 16 * (vv // 256)], axis=2).astype(np.uint8)
    pts, cols, index = reg.colored_cloud(depth, color)
    cu = cols[:, 0].astype(int) + 256 * (cols[:, 2].astype(int) % 16)
    cv_ = cols[:, 1].astype(int) + 256 * (cols[:, 2].astype(int) // 16)
    uv = reg.depth_to_color(depth).reshape(-1, 2)[index].astype(float)
    scaled = (uv + 0.5) * (w / 2560.0) - 0.5  # CameraModel.scaled's pixel-centre convention
    err = np.abs(np.c_[cu, cv_] - scaled)
    assert np.mean(err.max(axis=1) <= 0.5 + 1e-3) > 0.999
    assert len(index) > 0.5 * np.isfinite(depth).sum()
    # a z-buffer on a grid of another size still samples the full image correctly
    big = cv2.resize(color, (2560, 1920), interpolation=cv2.INTER_NEAREST)
    p2, c2, i2 = reg.colored_cloud(depth, big, zbuffer_size=(w, h))
    np.testing.assert_array_equal(i2, index)  # same grid as before -> same winners


def test_empty_and_all_nan_depth():
    reg = Registration(calibration())
    nan = np.full((480, 640), np.nan, np.float32)
    color = np.zeros((480, 640, 3), np.uint8)
    pts, cols, index = reg.colored_cloud(nan, color)
    assert pts.shape == (0, 3) and cols.shape == (0, 3) and index.shape == (0,)
    assert pts.dtype == np.float32 and cols.dtype == np.uint8
    assert reg.depth_to_color(nan).shape == (480, 640, 2) and np.isnan(reg.depth_to_color(nan)).all()
    assert reg.depth_points(nan).shape == (480, 640, 3) and np.isnan(reg.depth_points(nan)).all()
    assert np.isnan(reg.color_to_depth([[100.0, 100.0]], nan)).all()
    zeros = np.zeros((480, 640), np.float32)  # 0 is no return too
    assert reg.colored_cloud(zeros, color)[0].shape == (0, 3)


def test_depth_of_wrong_size_is_refused():
    reg = Registration(calibration())
    with pytest.raises(CalibrationError):
        reg.depth_to_color(np.ones((100, 100), np.float32))
    with pytest.raises(ValueError):
        reg.depth_points(np.ones((4, 4, 4), np.float32))
    # a binned depth image (same aspect) uses scaled intrinsics
    half = reg.depth_points(np.ones((240, 320), np.float32))
    assert half.shape == (240, 320, 3)
    np.testing.assert_allclose(half[0, 0, :2], backproject([0], [0], 1.0, depth_cam().scaled(320, 240))[0, :2],
                               rtol=1e-5)
