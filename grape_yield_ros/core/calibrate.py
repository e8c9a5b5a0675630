"""Checkerboard stereo calibration of the colour and the ToF depth camera (paper s.2.2).

The paper photographs a printed checkerboard on acrylic from a range of angles: the black ink
absorbs the ToF's infrared, so the board's black squares are voids in the depth and dark in the
confidence or IR amplitude image, and that image can be calibrated like a photograph. Colour and
depth are calibrated separately (OpenCV), then together for ``R``, ``T`` with ``X_c = R X_d + T``
(contract section 6).

Past the paper:

* Colour corners are found on the image decoded at about the depth resolution, as the paper did
  (fast and robust), then refined to sub-pixel precision on the full-resolution image.
* A board with an odd number of squares both ways looks the same turned 180 degrees, so the two
  cameras may number its corners from opposite ends. Each view's numbering is made canonical, and
  a depth view whose board pose disagrees with the colour one by more than 90 degrees is turned.
* Views whose reprojection error stands far out of the others (a blurred or half-seen board) are
  dropped once and the rest calibrated again; each drop is reported.
* The ToF sets the depth camera's focal length (:func:`_tof_scaled_depth`): a small board far away
  hardly tells a focal length from its distance, the ToF measures the distance. Where the ToF and
  the corners disagree by more than :data:`TOF_GUARD` (a wrong square size, a biased ToF) the
  corners alone are kept, and it is reported.
* The colour camera is fitted to the corners of the boards the depth camera placed
  (:func:`_anchored_colour`): its intrinsics, distortion, R and T together.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import CalibrationError
from .types import Calibration, CameraModel

MODELS = ("plumb_bob", "rational_polynomial")


@dataclass(frozen=True)
class Board:
    """A checkerboard of ``cols`` x ``rows`` squares of ``square_m`` metres."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self):
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(f"a checkerboard needs at least 3x3 squares, got {self.cols}x{self.rows}")
        if not 0 < self.square_m < 1:
            raise CalibrationError(f"square size {self.square_m} m is not a board's (0..1 m)")

    @property
    def pattern(self) -> tuple[int, int]:
        """Inner corners per row and per column (OpenCV's pattern size)."""
        return self.cols - 1, self.rows - 1

    def object_points(self) -> np.ndarray:
        """The inner corners on the board plane (z = 0), metres, in OpenCV's row-major order."""
        nx, ny = self.pattern
        xx, yy = np.meshgrid(np.arange(nx), np.arange(ny))
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(nx * ny)], 1).astype(np.float32) * self.square_m


@dataclass
class View:
    """One capture's board: corners in each camera (None where not found, with the reason)."""

    index: int
    stamp_ns: int
    color_uv: np.ndarray | None = None
    depth_uv: np.ndarray | None = None
    reasons: list[str] = field(default_factory=list)
    depth_m: np.ndarray | None = None   # the ToF depth (for the physical check), metres

    @property
    def both(self) -> bool:
        return self.color_uv is not None and self.depth_uv is not None


def to_grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def depth_board_image(depth_m: np.ndarray, confidence: np.ndarray | None = None,
                      ir: np.ndarray | None = None) -> np.ndarray:
    """The ToF camera's picture of the board, uint8: the IR amplitude (scaled to the frame's own 99th
    percentile, no absolute count), else the confidence, else the depth's validity; voids black."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if ir is not None:
        a = np.asarray(ir, np.float32)
        ref = float(np.percentile(a[valid], 99)) if valid.any() else float(a.max())
        g = np.clip(a / max(ref, 1e-6) * 255.0, 0, 255)
    elif confidence is not None:
        g = np.clip(np.nan_to_num(np.asarray(confidence, np.float32)) * 255.0, 0, 255)
    else:
        g = valid * 255.0
    return np.where(valid, g, 0).astype(np.uint8)


def find_corners(grey: np.ndarray, board: Board, *, full: np.ndarray | None = None, scale: float = 1.0
                 ) -> np.ndarray | None:
    """The board's inner corners in ``grey`` (N, 2) float64, canonical order; None if not found.

    ``full``: the same image at ``scale`` times the size of ``grey``: the corners found on ``grey``
    are refined there (``cornerSubPix``) and returned in its pixels."""
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, c = cv2.findChessboardCornersSB(grey, board.pattern, flags=flags)
    if not ok:
        ok, c = cv2.findChessboardCorners(grey, board.pattern,
                                          flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            return None
        c = cv2.cornerSubPix(grey, c, (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01))
    uv = c.reshape(-1, 2).astype(np.float64)
    if full is not None and scale != 1.0:
        uv = (uv + 0.5) * scale - 0.5
        spacing = float(np.median(np.linalg.norm(np.diff(uv.reshape(board.pattern[1], board.pattern[0], 2),
                                                          axis=1), axis=-1)))
        win = int(np.clip(0.3 * spacing, 3, 25))
        ref = cv2.cornerSubPix(full, uv.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.005))
        uv = ref.reshape(-1, 2).astype(np.float64)
    return canonical(uv)


def canonical(uv: np.ndarray) -> np.ndarray:
    """Corners numbered from the end nearer the image's top-left (a symmetric board's 180-degree
    ambiguity, decided the same way in both cameras for a board held about upright)."""
    return uv[::-1].copy() if uv[0].sum() > uv[-1].sum() else uv


def tof_samples(depth_m: np.ndarray, uv: np.ndarray, board: Board) -> np.ndarray:
    """The ToF depth at the centre of each square inside the corner grid where it reads (the white
    squares; the black are voids): rows (i, j, depth m), square (i, j) spanning corners i..i+1, j..j+1."""
    nx, ny = board.pattern
    grid = uv.reshape(ny, nx, 2)
    h, w = depth_m.shape
    out = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            c = grid[j:j + 2, i:i + 2].reshape(-1, 2).mean(0)
            u, v = int(round(c[0])), int(round(c[1]))
            if 1 <= u < w - 1 and 1 <= v < h - 1:
                d = depth_m[v - 1:v + 2, u - 1:u + 2]
                d = d[np.isfinite(d) & (d > 0)]
                if d.size >= 7:
                    out.append((i, j, float(np.median(d))))
    return np.array(out, float).reshape(-1, 3)


_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-10)


def _model_flags(model: str) -> int:
    """plumb_bob: k1, k2, p1, p2 (k3 fixed at 0: a board that covers the middle of the image cannot
    tell it from the focal length, and fitted it takes tens); rational_polynomial: all eight."""
    return cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else cv2.CALIB_FIX_K3


#: the coefficients each model has (OpenCV order), and those :func:`_model_flags` lets vary
N_COEFFS = {"plumb_bob": 5, "rational_polynomial": 8}
FREE_COEFFS = {"plumb_bob": (0, 1, 2, 3), "rational_polynomial": tuple(range(8))}


def make_view(index: int, stamp_ns: int, color_full: np.ndarray, color_reduced: np.ndarray, scale: float,
              depth_m: np.ndarray, confidence: np.ndarray | None, ir: np.ndarray | None, board: Board) -> View:
    """One capture's View: the board searched in the colour image at 1/``scale`` (``color_reduced``)
    and refined at full resolution, and in the ToF camera's picture; ``reasons`` say what was not
    found."""
    v = View(index, int(stamp_ns), depth_m=depth_m)
    v.color_uv = find_corners(to_grey(color_reduced), board, full=to_grey(color_full), scale=scale)
    if v.color_uv is None:
        v.reasons.append(f"board not found in the colour image (searched at {color_reduced.shape[1]}x"
                         f"{color_reduced.shape[0]})")
    v.depth_uv = find_corners(depth_board_image(depth_m, confidence, ir), board)
    if v.depth_uv is None:
        seen = "IR" if ir is not None else "confidence" if confidence is not None else "depth voids"
        v.reasons.append(f"board not found in the depth camera's {seen}")
    return v


def _view_rms(X, uv, rvec, tvec, K, D) -> float:
    """RMS reprojection error (px) of points ``X`` posed by ``rvec``, ``tvec`` against ``uv``."""
    p, _ = cv2.projectPoints(X, rvec, tvec, K, D)
    return float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - uv) ** 2, 1))))


def _calibrate_one(obj, uvs, size, model: str):
    rms, K, D, rv, tv = cv2.calibrateCamera([obj] * len(uvs), [u.astype(np.float32) for u in uvs], size,
                                            None, None, flags=_model_flags(model), criteria=_CRITERIA)
    errs = np.array([_view_rms(obj, u, r, t, K, D) for u, r, t in zip(uvs, rv, tv)])
    # OpenCV may hand back 14 coefficients (thin prism and tilt at zero): the model has its own count
    return float(rms), K, D.ravel()[:N_COEFFS[model]].copy(), rv, tv, errs


def _tof_scaled_depth(obj, uvs, size, model: str, K, D, rvecs, tvecs, pairs, board, iterations: int = 6):
    """The depth camera's focal length set by the ToF's own distances to the board.

    From the corners alone, a board of a few centimetres at arm's length hardly tells a focal length
    from its distance: a 1 % longer focal length with the board 1 % farther away, and the lens
    distortion bent to match, reprojects the corners as well (the README has the figures). The ToF
    measures that distance in metres. So the focal lengths are scaled by the ratio
    of the ToF's distance to the poses' (:func:`_tof_ratio`, a median over the white squares of every
    view, robust to flying pixels), the rest (principal point, distortion, poses) calibrated again
    with them fixed, until the ratio is 1. Returns (rms or None if nothing changed, K, D, rvecs, tvecs)."""
    flags = _model_flags(model) | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH
    ratio = _tof_ratio(pairs, rvecs, tvecs, board)
    rms = None
    for _ in range(iterations):
        if ratio is None or abs(ratio - 1) < 1e-5:
            break
        K = K.copy()
        K[0, 0] *= ratio
        K[1, 1] *= ratio
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera([obj] * len(uvs), [u.astype(np.float32) for u in uvs], size,
                                                      K, D, flags=flags, criteria=_CRITERIA)
        ratio = _tof_ratio(pairs, rvecs, tvecs, board)
    return rms, K, np.ravel(D)[:N_COEFFS[model]].copy(), rvecs, tvecs


def _anchored_colour(Xd: list[np.ndarray], uvs: list[np.ndarray], Kc, Dc, R, T, model: str = "plumb_bob"):
    """The colour camera's intrinsics, distortion and R, T refined together against the board's
    corners placed by the depth camera (its poses fixed: the ToF camera's metric view of the board).

    A small board far from the colour camera hardly tells its focal length from its distance; the
    depth camera's poses give the distance, so the board's size in the colour image gives the focal
    length. The distortion coefficients that the model's own calibration keeps fixed stay so
    (:data:`FREE_COEFFS`). Returns (K, D, R, T, rms px, per-view rms px)."""
    from scipy.optimize import least_squares

    X = np.concatenate(Xd).astype(np.float64)
    uv = np.concatenate(uvs).astype(np.float64)
    D0 = np.ravel(Dc).astype(np.float64)
    free = [i for i in FREE_COEFFS[model] if i < len(D0)]
    nd = len(free)
    x0 = np.concatenate([[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]], D0[free], cv2.Rodrigues(R)[0].ravel(),
                         np.ravel(T)])

    def unpack(x):
        D = D0.copy()
        D[free] = x[4:4 + nd]
        return (np.array([[x[0], 0, x[2]], [0, x[1], x[3]], [0, 0, 1]]), D, x[4 + nd:7 + nd], x[7 + nd:10 + nd])

    def residual(x):
        K, D, r, t = unpack(x)
        p, _ = cv2.projectPoints(X, r, t, K, D)
        return (p.reshape(-1, 2) - uv).ravel()
    sol = least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=4000)
    K, D, r, t = unpack(sol.x)
    e = sol.fun.reshape(-1, 2)
    n = np.cumsum([0] + [len(u) for u in uvs])
    per_view = np.array([float(np.sqrt(np.mean(np.sum(e[a:b] ** 2, 1)))) for a, b in zip(n[:-1], n[1:])])
    return K, D, cv2.Rodrigues(r)[0], t, float(np.sqrt(np.mean(np.sum(e ** 2, 1)))), per_view


#: the ToF and the corners may disagree on the board's distance by this much before the ToF is set
#: aside (a wrong square size, a biased ToF): within it, the ToF's metric distances fix the depth
#: camera's focal length, which the corners of a small board far away barely do
TOF_GUARD = 0.03


def _tof_ratio(pairs, rvecs, tvecs, board) -> float | None:
    """Median over views of (the ToF's depth at the white squares / the depth the pose gives there)."""
    ratios = []
    for k, v in enumerate(pairs):
        tof = tof_samples(v.depth_m, v.depth_uv, board) if v.depth_m is not None else np.zeros((0, 3))
        if len(tof) >= 4:
            centres = np.stack([(tof[:, 0] + 0.5) * board.square_m, (tof[:, 1] + 0.5) * board.square_m,
                                np.zeros(len(tof))], 1)
            z = (centres @ cv2.Rodrigues(np.ravel(rvecs[k]))[0].T + np.ravel(tvecs[k]))[:, 2]
            ratios.append(float(np.median(tof[:, 2] / z)))
    return float(np.median(ratios)) if ratios else None


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@dataclass
class Result:
    calibration: Calibration
    report: dict


def _posed(obj, uvs, cam: CameraModel):
    """Each view's board pose for a camera whose intrinsics are known: (rms, K, D, rvecs, tvecs,
    per-view rms), as :func:`_calibrate_one` returns them."""
    rv, tv, errs = [], [], []
    for u in uvs:
        _, r, t = cv2.solvePnP(obj, u.astype(np.float64), cam.K, cam.D, flags=cv2.SOLVEPNP_ITERATIVE)
        rv.append(r)
        tv.append(t)
        errs.append(_view_rms(obj, u, r, t, cam.K, cam.D))
    e = np.array(errs)
    return float(np.sqrt(np.mean(e ** 2))), cam.K.copy(), cam.D.copy(), rv, tv, e    # (OpenCV writes into them)


def calibrate(views: list[View], board: Board, color_size: tuple[int, int], depth_size: tuple[int, int], *,
              color_model: str = "plumb_bob", depth_model: str = "plumb_bob", min_poses: int = 6,
              outlier_factor: float = 3.0, use_tof: bool = True, log=None,
              intrinsics: tuple[CameraModel, CameraModel] | None = None) -> Result:
    """Intrinsics of each camera, then R and T, from the views' corners. ``*_size``: (width, height).
    ``intrinsics`` (colour, depth): cameras whose intrinsics are known (a device's factory
    calibration, as the Azure Kinect's driver publishes it): kept, and only R and T come from the
    board (the models' names then come from them).

    Raises CalibrationError when fewer than ``min_poses`` views show the board to both cameras."""
    if intrinsics is not None:
        color_model, depth_model = intrinsics[0].model, intrinsics[1].model
        if (intrinsics[0].width, intrinsics[0].height) != tuple(color_size) or \
                (intrinsics[1].width, intrinsics[1].height) != tuple(depth_size):
            raise CalibrationError(f"the known intrinsics are for {intrinsics[0].width}x{intrinsics[0].height} "
                                   f"colour and {intrinsics[1].width}x{intrinsics[1].height} depth images, the "
                                   f"captures are {color_size[0]}x{color_size[1]} and {depth_size[0]}x{depth_size[1]}")
    for m in (color_model, depth_model):
        if m not in MODELS:
            raise CalibrationError(f"distortion model {m!r}: one of {', '.join(MODELS)}")
    say = log or (lambda msg: None)
    obj = board.object_points()
    pairs = [v for v in views if v.both]
    if len(pairs) < min_poses:
        refused = {}
        for v in views:
            for r in v.reasons:
                refused[r] = refused.get(r, 0) + 1
        why = "; ".join(f"{n} x {r}" for r, n in refused.items()) or "no views"
        raise CalibrationError(f"the board was seen by both cameras in {len(pairs)} of {len(views)} captures, "
                               f"fewer than the {min_poses} poses a calibration needs ({why})")
    dropped: list[dict] = []
    for attempt in range(2):
        cu = [v.color_uv for v in pairs]
        du = [v.depth_uv for v in pairs]
        if intrinsics is None:
            rms_c, Kc, Dc, rvc, tvc, err_c = _calibrate_one(obj, cu, color_size, color_model)
            rms_d, Kd, Dd, rvd, tvd, err_d = _calibrate_one(obj, du, depth_size, depth_model)
        else:
            rms_c, Kc, Dc, rvc, tvc, err_c = _posed(obj, cu, intrinsics[0])
            rms_d, Kd, Dd, rvd, tvd, err_d = _posed(obj, du, intrinsics[1])
        # the 180-degree ambiguity: a depth view numbered from the other end poses the board turned
        turned = 0
        for k, v in enumerate(pairs):
            Rc, Rd = cv2.Rodrigues(rvc[k])[0], cv2.Rodrigues(rvd[k])[0]
            if _angle_deg(Rc, Rd) > 90:
                v.depth_uv = v.depth_uv[::-1].copy()
                turned += 1
        if turned:
            say(f"{turned} depth view(s) numbered the board from the other end: turned")
            du = [v.depth_uv for v in pairs]
            rms_d, Kd, Dd, rvd, tvd, err_d = (_calibrate_one(obj, du, depth_size, depth_model) if intrinsics is None
                                              else _posed(obj, du, intrinsics[1]))
        # physical check: the board's distance from its corners and size against the ToF's reading
        ratio_corners = _tof_ratio(pairs, rvd, tvd, board)
        tof_used = False
        if use_tof and ratio_corners is not None and abs(ratio_corners - 1) > TOF_GUARD:
            far = "farther" if ratio_corners > 1 else "nearer"
            say(f"the ToF reads the board {100 * abs(ratio_corners - 1):.1f} % {far} than its corners and square "
                f"size say (more than {100 * TOF_GUARD:.0f} %): "
                + ("the depth camera is calibrated from the corners alone; " if intrinsics is None else "")
                + "check the square size")
        elif use_tof and ratio_corners is not None and intrinsics is None:
            fx0 = Kd[0, 0]
            rms_t, Kd, Dd, rvd, tvd = _tof_scaled_depth(obj, du, depth_size, depth_model, Kd, Dd, rvd, tvd, pairs,
                                                         board)
            if rms_t is not None:
                tof_used = True
                rms_d = float(rms_t)
                say(f"depth camera's focal length set by the ToF's distances to the board: fx {fx0:.2f} -> "
                    f"{Kd[0, 0]:.2f} px, reprojection rms {rms_d:.4f} px")
        rational = cv2.CALIB_RATIONAL_MODEL if "rational_polynomial" in (color_model, depth_model) else 0
        rms_fixed, _, _, _, _, R, T, _, _ = cv2.stereoCalibrate(
            [obj] * len(pairs), [u.astype(np.float32) for u in du], [u.astype(np.float32) for u in cu],
            Kd, Dd, Kc, Dc, depth_size, flags=cv2.CALIB_FIX_INTRINSIC | rational, criteria=_CRITERIA)
        Xd = [obj @ cv2.Rodrigues(rvd[k])[0].T + tvd[k].reshape(3) for k in range(len(pairs))]
        if intrinsics is None:
            Kc, Dc, R, T, rms_s, err_s = _anchored_colour(Xd, cu, Kc, Dc, R, T.reshape(3), color_model)
        else:   # the stereo fit with both cameras' intrinsics fixed is the whole answer
            rms_s = rms_fixed
            err_s = np.array([_view_rms(x, u, cv2.Rodrigues(R)[0], T, Kc, Dc) for x, u in zip(Xd, cu)])
        if attempt == 1:
            break
        score = np.maximum(err_c / max(np.median(err_c), 1e-9), err_d / max(np.median(err_d), 1e-9))
        bad = np.flatnonzero(score > outlier_factor)
        if len(bad) == 0 or len(pairs) - len(bad) < min_poses:
            break
        for k in bad:
            dropped.append({"index": pairs[k].index, "stamp_ns": pairs[k].stamp_ns,
                            "color_rms_px": round(float(err_c[k]), 3), "depth_rms_px": round(float(err_d[k]), 3)})
            say(f"capture {pairs[k].index}: reprojection error {err_c[k]:.2f} px colour, {err_d[k]:.2f} px depth, "
                f"more than {outlier_factor:g}x the others': dropped")
        pairs = [v for k, v in enumerate(pairs) if k not in set(bad)]
    ratio_after = _tof_ratio(pairs, rvd, tvd, board)
    cal = Calibration(CameraModel(color_size[0], color_size[1], Kc, Dc, color_model),
                      CameraModel(depth_size[0], depth_size[1], Kd, Dd, depth_model),
                      R, T.reshape(3), float(rms_s))
    report = {"poses": len(pairs), "captures": len(views), "dropped": dropped,
              "refused": [{"index": v.index, "stamp_ns": v.stamp_ns, "reasons": v.reasons}
                          for v in views if not v.both],
              "color_rms_px": round(rms_c, 4), "depth_rms_px": round(rms_d, 4), "stereo_rms_px": round(float(rms_s), 4),
              "stereo_fixed_intrinsics_rms_px": round(float(rms_fixed), 4),
              "stereo_view_rms_px_max": round(float(err_s.max()), 4),
              "board": {"squares": [board.cols, board.rows], "square_m": board.square_m},
              "tof_over_board_distance": None if ratio_corners is None else round(ratio_corners, 4),
              "tof_over_board_distance_after": None if ratio_after is None else round(ratio_after, 4),
              "depth_refined_with_tof": tof_used, "intrinsics": "fitted" if intrinsics is None else "given"}
    return Result(cal, report)
