"""YOLO berries onto the depth (paper s.4.4), and YOLO + depth berries as one set (its future work).

**Snapping.** A YOLO box centre (colour image) is mapped to the depth image by the reverse
registration; the berry's apex is the nearest point of its surface, a peak of the ToF depth
(the scattering inside the berry adds to that). From there, gradient descent on the
confidence-filtered depth after its 5x5 mean (``peaks.smooth_px``), in millimetres per pixel
by central differences, ``p <- p - alpha * grad D(p)`` (eq. 5-8: alpha 0.5, 50 iterations),
all boxes at once; a point whose travel exceeds ``max_travel_px`` (15 px), or half its box
(a berry's apex lies inside its own box), keeps its start (it has walked off its berry, onto
the one in front). The snapped pixel's depth, back-projected and pushed back one
berry radius along its ray (eq. 9-10), is the berry's centre. A box whose size at that depth is
no berry's (``snapping.min_box_radius_mm`` .. ``max_box_radius_mm``), or whose inner part
has registered depth at less than ``snapping.min_depth_fill`` of its points
(:func:`depth_fill`: a berry is an opaque solid; netting against the sky is not), is dropped.

**Fusion** (``--detector fused``):

1. snapped YOLO berries whose centres lie within ``fusion.merge_radii`` berry radii of one
   another converged on one berry: merged (the best score stays);
2. each YOLO berry claims the nearest depth berry within ``fusion.claim_radii`` radii (3D):
   such pairs are one berry, ``source`` ``fused``, at the depth stage's sphere centre; then an
   unpaired YOLO berry claims an unclaimed depth berry behind it on its line of sight
   (``fusion.ray_claim_radii``, ``fusion.ray_claim_front_radii``: a box on a half-hidden berry
   snaps onto the berry in front of it); then one still unpaired claims an unclaimed depth berry
   whose centre projects near the box's centre in the colour image (``fusion.image_claim_radii``
   of the berry's image radius: the box is measured, its snapped centre derived);
3. depth berries no YOLO berry claims are added (``source`` ``peak``); YOLO berries that claim
   none stay (``source`` ``yolo``) where a depth berry lies within ``fusion.support_radii``
   radii, or where other boxes around it spread over a surface (:func:`in_a_patch`): a berry
   grows in a bunch, and a row of boxes along a cane has neither;
4. a berry whose ``fusion.knn_k`` nearest neighbours lie further than ``fusion.knn_max_radii``
   radii (their median) is isolated (a berry does not grow alone): dropped.

**Background bunches** (every detector, :func:`background_bunches`): berries within
``fusion.bunch_link_radii`` radii of one another are one bunch (connected in 3D); a bunch whose
median depth lies more than ``fusion.background_behind_m`` behind the largest bunch's is a
bunch further back (the paper's out-of-focus background bunches), and its berries are dropped.
Only bunches behind the largest are dropped, so a bunch of interest split by a gap, or nearer
than the largest, stays.
"""

from __future__ import annotations

import numpy as np

from .berries import Berries, centres_from_surface_points
from .params import FusionParams, SnapParams
from .registration import Registration, backproject


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W) at float pixel positions; NaN outside or where any of
    the four neighbours is NaN."""
    h, w = img.shape
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    out = np.full(x.shape, np.nan)
    if not np.any(inside):
        return out
    xi, yi = x0[inside], y0[inside]
    fx, fy = x[inside] - xi, y[inside] - yi
    a, b = img[yi, xi], img[yi, xi + 1]
    c, d = img[yi + 1, xi], img[yi + 1, xi + 1]
    out[inside] = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    return out


def snap(uv_depth: np.ndarray, smoothed_depth_m: np.ndarray, params: SnapParams,
         max_travel_px: np.ndarray | float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gradient descent of depth pixels (N, 2) float onto the nearest depth peak.

    ``smoothed_depth_m`` (H, W) metres, NaN invalid. ``max_travel_px``: per point (N,) or one
    limit, default ``params.max_travel_px``. Returns (snapped (N, 2) float64, moved (N,) bool:
    False where the point kept its start: travel beyond the limit, or no valid depth around it)."""
    p0 = np.asarray(uv_depth, dtype=np.float64).reshape(-1, 2)
    limit = params.max_travel_px if max_travel_px is None else np.asarray(max_travel_px, dtype=np.float64)
    p = p0.copy()
    d_mm = np.asarray(smoothed_depth_m, dtype=np.float64) * 1000.0
    active = np.all(np.isfinite(p), axis=1)
    for _ in range(int(params.iterations)):
        if not np.any(active):
            break
        x, y = p[active, 0], p[active, 1]
        gx = 0.5 * (_bilinear(d_mm, x + 1, y) - _bilinear(d_mm, x - 1, y))
        gy = 0.5 * (_bilinear(d_mm, x, y + 1) - _bilinear(d_mm, x, y - 1))
        ok = np.isfinite(gx) & np.isfinite(gy)
        idx = np.flatnonzero(active)
        step = np.column_stack([gx, gy]) * params.alpha
        p[idx[ok]] -= step[ok]
        active[idx[~ok]] = False            # at a hole or edge: stop where it is
    travel = np.linalg.norm(p - p0, axis=1)
    within = np.isfinite(travel) & (travel <= limit)
    moved = within & (travel > 0)
    out = np.where(within[:, None], p, p0)
    return out, moved


def depth_fill(centres: np.ndarray, sizes: np.ndarray, depth_m: np.ndarray, reg: Registration,
               extent: float = 0.3, n: int = 7) -> np.ndarray:
    """(N,) fraction of an ``n`` x ``n`` grid over each box's inner part (+-``extent`` of its size
    about the centre; colour pixels) that lands on a cell holding registered valid depth, on a
    grid of cells one depth pixel's footprint in the colour image. A berry is an opaque solid:
    its box is filled; netting against the sky, or a gap between leaves, is mostly empty."""
    if len(centres) == 0:
        return np.zeros(0)
    cam_c, cam_d = reg.calib.color, reg.depth_camera(depth_m.shape)
    s = min(1.0, float(np.sqrt(cam_d.fx * cam_d.fy / (cam_c.fx * cam_c.fy))))
    gw, gh = max(1, int(round(cam_c.width * s))), max(1, int(round(cam_c.height * s)))
    uv = reg.depth_to_color(depth_m).reshape(-1, 2)
    ok = np.all(np.isfinite(uv), axis=1)
    u, v = np.floor(uv[ok, 0] * s).astype(np.int64), np.floor(uv[ok, 1] * s).astype(np.int64)
    ins = (u >= 0) & (u < gw) & (v >= 0) & (v < gh)
    cells = np.zeros((gh, gw), bool)
    cells[v[ins], u[ins]] = True
    g = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(g, g)
    q = (centres[:, None, :] + np.column_stack([gx.ravel(), gy.ravel()])[None] * sizes[:, None, :]) * s
    qi = np.floor(q).astype(np.int64)
    inside = (qi[..., 0] >= 0) & (qi[..., 0] < gw) & (qi[..., 1] >= 0) & (qi[..., 1] < gh)
    qi = np.clip(qi, 0, [gw - 1, gh - 1])
    return (cells[qi[..., 1], qi[..., 0]] & inside).mean(axis=1)


def snapped_yolo_berries(det, depth: np.ndarray, sm: np.ndarray, reg: Registration, prior_radius_m: float,
                         params: SnapParams) -> tuple[Berries, int]:
    """YOLO ``berry`` boxes -> berry spheres on the depth: box centre -> depth pixel (reverse
    mapping; where none, the nearest valid depth pixel in the box's inner half) -> snapped to its
    peak -> 3D surface point -> centre one prior radius behind (eq. 9-10). Source ``yolo``,
    score the box's. ``depth``: the confidence-filtered depth (H, W) float32 m, NaN removed;
    ``sm``: its ``peaks.smooth_px`` mean (:func:`.depth_berries.smooth_depth`). Returns
    (berries, boxes left out: no depth, or no berry's size there)."""
    b = det.of_class("berry")
    n = len(b)
    if n == 0:
        return Berries(), 0
    c = b.centres
    duv = reg.color_to_depth(c, depth)
    filled = depth_fill(c, b.sizes, depth, reg) >= params.min_depth_fill
    miss = ~np.all(np.isfinite(duv), axis=1) & filled
    if np.any(miss):
        # no registered depth right at the centre: the valid point of a 5x5 grid over the box's
        # inner half nearest the centre
        g = np.linspace(-0.25, 0.25, 5)
        gx, gy = np.meshgrid(g, g)
        order = np.argsort((gx ** 2 + gy ** 2).ravel(), kind="stable")
        offs = np.column_stack([gx.ravel(), gy.ravel()])[order]
        idx = np.flatnonzero(miss)
        q = (c[idx, None, :] + offs[None, :, :] * b.sizes[idx, None, :]).reshape(-1, 2)
        got = reg.color_to_depth(q, depth).reshape(len(idx), len(offs), 2)
        ok = np.all(np.isfinite(got), axis=2)
        first = np.argmax(ok, axis=1)
        has = ok[np.arange(len(idx)), first]
        duv[idx[has]] = got[np.arange(len(idx))[has], first[has]]
    duv[~filled] = np.nan
    fin = np.all(np.isfinite(duv), axis=1)
    if params.enabled:
        # the apex of a berry lies inside its own box: never travel further than the box's half
        # size (in depth pixels), nor the paper's 15 px
        cam_d, cam_c = reg.depth_camera(depth.shape), reg.calib.color
        half = 0.5 * np.min(b.sizes[fin], axis=1) * np.sqrt(cam_d.fx * cam_d.fy / (cam_c.fx * cam_c.fy))
        duv[fin], _ = snap(duv[fin], sm, params, np.minimum(params.max_travel_px, half))
    z = _bilinear(sm.astype(np.float64), duv[fin, 0], duv[fin, 1])
    # where the bilinear sample straddles a hole: the nearest pixel's own depth
    ui = np.clip(np.round(duv[fin, 0]).astype(np.int64), 0, depth.shape[1] - 1)
    vi = np.clip(np.round(duv[fin, 1]).astype(np.int64), 0, depth.shape[0] - 1)
    z = np.where(np.isfinite(z), z, depth[vi, ui])
    good = np.isfinite(z) & (z > 0)
    keep = np.flatnonzero(fin)[good]
    cam = reg.depth_camera(depth.shape)
    pts = backproject(duv[keep, 0], duv[keep, 1], z[good], cam, reg.params.apply_distortion)
    # the box's size at that depth must be a berry's: r = half the box side * z / f (colour camera)
    zc = (pts @ reg.calib.R.T + reg.calib.T)[:, 2]
    f_c = 0.5 * (reg.calib.color.fx + reg.calib.color.fy)
    r_mm = 0.5 * np.sqrt(np.prod(b.sizes[keep], axis=1)) * zc / f_c * 1000.0
    size_ok = (r_mm >= params.min_box_radius_mm) & (r_mm <= params.max_box_radius_mm)
    keep, pts = keep[size_ok], pts[size_ok]
    centres = centres_from_surface_points(pts, prior_radius_m)
    return Berries(centres, np.full(len(keep), prior_radius_m), c[keep], b.score[keep], "yolo"), int(n - len(keep))


def _merge_close(centres: np.ndarray, score: np.ndarray, dist: float) -> np.ndarray:
    """Indices kept after merging points within ``dist`` of a better-scored kept one (greedy)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(np.all(np.isfinite(centres), axis=1))
    near = cKDTree(centres[idx]).query_ball_point(centres[idx], dist) if idx.size else []
    nb = {int(i): idx[n] for i, n in zip(idx, near)}      # each point's neighbours within dist (itself too)
    none = np.zeros(0, np.int64)
    kept = np.zeros(len(centres), bool)
    for i in np.argsort(-score, kind="stable"):
        if not kept[nb.get(int(i), none)].any():
            kept[i] = True
    return np.flatnonzero(kept)


def in_a_patch(centres: np.ndarray, which: np.ndarray, radius: float, min_neighbours: int,
               min_spread: float) -> np.ndarray:
    """(len(which),) bool: centre ``which[i]`` has at least ``min_neighbours`` others within
    ``radius`` and they spread over a surface (the second principal axis of their offsets is at
    least ``min_spread`` of the first, in std), as the berries of a bunch do; a row of boxes
    along a cane or a wire has one axis only."""
    from scipy.spatial import cKDTree

    tree = cKDTree(centres)
    out = np.zeros(len(which), bool)
    for k, i in enumerate(which):
        nb = [j for j in tree.query_ball_point(centres[i], radius) if j != i]
        if len(nb) < min_neighbours:
            continue
        off = centres[nb] - centres[nb].mean(axis=0)
        # across the line of sight only: a snapped centre's depth carries the depth noise (spatially
        # correlated noise moves neighbours along the ray by millimetres), its image position does not
        ray = centres[i] / max(float(np.linalg.norm(centres[i])), 1e-9)
        off = off - np.outer(off @ ray, ray)
        sv = np.linalg.svd(off, compute_uv=False)
        out[k] = sv[1] >= min_spread * sv[0]
    return out


def isolated(centres: np.ndarray, k: int, max_dist: float) -> np.ndarray:
    """(N,) bool: the median distance to the ``k`` nearest other centres exceeds ``max_dist``
    (the median, so that one far neighbour in a small set does not isolate the rest; all False
    with k = 0 or fewer than k + 1 centres)."""
    n = len(centres)
    if k <= 0 or n <= k:
        return np.zeros(n, bool)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(centres).query(centres, k=k + 1)
    return np.median(d[:, 1:], axis=1) > max_dist


def merge_converged(yolo: Berries, prior_radius_m: float, params: FusionParams) -> Berries:
    """Step 1: snapped YOLO berries within ``merge_radii`` radii of a better-scored one are merged."""
    if len(yolo) < 2:
        return yolo
    return yolo.take(_merge_close(yolo.centres_m, yolo.score, params.merge_radii * prior_radius_m))


def fuse(yolo: Berries, depth: Berries, prior_radius_m: float, params: FusionParams,
         colour_focal_px: float = 0.0) -> Berries:
    """One berry set from snapped, merged YOLO berries (:func:`merge_converged`) and depth berries
    (module docstring, steps 2-4). ``colour_focal_px``: the colour camera's focal length (px), for
    the claim in the image (0: none)."""
    R = prior_radius_m
    ny, nd = len(yolo), len(depth)
    claimed_by = np.full(nd, -1)
    pair_of = np.full(ny, -1)
    if ny and nd:
        dist = np.linalg.norm(yolo.centres_m[:, None, :] - depth.centres_m[None, :, :], axis=2)
        _pair_greedily(np.where(dist <= params.claim_radii * R, dist, np.inf), np.arange(ny), np.arange(nd),
                       pair_of, claimed_by)
        if params.ray_claim_radii > 0 and np.any(pair_of < 0) and np.any(claimed_by < 0):
            _claim_along_rays(yolo.centres_m, depth.centres_m, pair_of, claimed_by, R, params)
        if params.image_claim_radii > 0 and colour_focal_px > 0 and np.any(pair_of < 0) and np.any(claimed_by < 0):
            _claim_in_image(yolo.uv_color, depth.uv_color, depth.centres_m[:, 2], pair_of, claimed_by,
                            R * colour_focal_px, params.image_claim_radii)
    both = pair_of >= 0
    parts = []
    if np.any(both):
        j = pair_of[both]
        parts.append(Berries(depth.centres_m[j], depth.radius_m[j], depth.uv_color[j], yolo.score[both], "fused"))
    alone = np.flatnonzero(~both)
    if len(alone) and params.support_radii > 0:
        # a berry grows in a bunch: a box no depth berry confirms is kept only near one that is
        anchors = depth.centres_m if nd else np.zeros((0, 3))
        if len(anchors):
            from scipy.spatial import cKDTree

            dmin, _ = cKDTree(anchors).query(yolo.centres_m[alone], k=1)
            near = dmin <= params.support_radii * R
        else:
            near = np.zeros(len(alone), bool)
        # or a bunch of boxes around it: neighbours spread over a surface, not in a row (a cane)
        alone = alone[near | in_a_patch(yolo.centres_m, alone, params.patch_radii * R, params.patch_min_neighbours,
                                        params.patch_min_spread)]
    if len(alone):
        parts.append(yolo.take(alone))
    if np.any(claimed_by < 0):
        parts.append(depth.take(np.flatnonzero(claimed_by < 0)))
    out = concat(parts)
    if len(out) and params.knn_k > 0:
        out = out.take(np.flatnonzero(~isolated(out.centres_m, params.knn_k, params.knn_max_radii * R)))
    return out


def _claim_along_rays(yc: np.ndarray, dc: np.ndarray, pair_of: np.ndarray, claimed_by: np.ndarray, R: float,
                      params: FusionParams) -> None:
    """Step 2's second pass, in place: an unpaired YOLO berry claims the unclaimed depth berry on
    its line of sight, nearest the ray first: within ``ray_claim_radii`` radii of the ray through
    the depth berry's centre, and in front of that centre by at most ``ray_claim_front_radii``
    radii (behind it by at most ``claim_radii``). A box that shows a half-hidden berry snaps onto
    the berry in front (the apex it sees is the occluder's), so its centre lands nearer than the
    berry's; the depth berry behind, on the same ray, is the one the box shows."""
    yi = np.flatnonzero(pair_of < 0)
    dj = np.flatnonzero(claimed_by < 0)
    ray = dc[dj] / np.linalg.norm(dc[dj], axis=1, keepdims=True)
    rel = dc[dj][None, :, :] - yc[yi][:, None, :]                  # from the YOLO centre to the depth centre
    along = np.einsum("ijk,jk->ij", rel, ray)                       # > 0: the depth berry lies behind
    lateral = np.linalg.norm(rel - along[..., None] * ray[None], axis=2)
    ok = ((lateral <= params.ray_claim_radii * R) & (along <= params.ray_claim_front_radii * R)
          & (along >= -params.claim_radii * R))
    _pair_greedily(np.where(ok, lateral, np.inf), yi, dj, pair_of, claimed_by)


def _claim_in_image(uv_y: np.ndarray, uv_d: np.ndarray, z_d: np.ndarray, pair_of: np.ndarray,
                    claimed_by: np.ndarray, r_f: float, radii: float) -> None:
    """Step 2's third pass, in place: an unpaired YOLO box claims the unclaimed depth berry whose
    centre projects within ``radii`` of the berry's image radius (``r_f / z``: radius times the
    colour focal length, over the depth) of the box's centre, nearest first. The box is the
    berry's image, measured; its snapped 3D centre is derived, and where the depth's noise gives
    the surface false slopes, gradient descent can end a radius or two off. No other berry's
    centre projects so near the centre of a berry that is seen (it would be hidden behind it)."""
    yi = np.flatnonzero(pair_of < 0)
    dj = np.flatnonzero(claimed_by < 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.linalg.norm(uv_y[yi][:, None, :] - uv_d[dj][None, :, :], axis=2) / (r_f / z_d[dj])[None, :]
    ok = rel <= radii                     # NaN (no projection, no depth) is never near
    _pair_greedily(np.where(ok, rel, np.inf), yi, dj, pair_of, claimed_by)


def _pair_greedily(cost: np.ndarray, yi: np.ndarray, dj: np.ndarray, pair_of: np.ndarray,
                   claimed_by: np.ndarray) -> None:
    """In place: the YOLO berries ``yi`` and depth berries ``dj`` paired by ascending ``cost``
    (len(yi), len(dj)) (inf: never), each at most once (ties: in row-major order)."""
    flat = cost.ravel()
    cand = np.flatnonzero(np.isfinite(flat))          # only these are sorted: a few per berry
    for f in cand[np.argsort(flat[cand], kind="stable")]:
        a, b = divmod(int(f), dj.size)
        if pair_of[yi[a]] < 0 and claimed_by[dj[b]] < 0:
            pair_of[yi[a]], claimed_by[dj[b]] = dj[b], yi[a]


def concat(parts: list[Berries]) -> Berries:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Berries()
    return Berries(np.concatenate([p.centres_m for p in parts]), np.concatenate([p.radius_m for p in parts]),
                   np.concatenate([p.uv_color for p in parts]), np.concatenate([p.score for p in parts]),
                   np.concatenate([p.source for p in parts]), np.concatenate([p.radius_rgb_m for p in parts]))


def background_bunches(centres: np.ndarray, link_m: float, behind_m: float) -> np.ndarray:
    """(N,) bool: the berries of bunches (connected components of centres within ``link_m``) whose
    median depth is more than ``behind_m`` behind the largest bunch's; none with ``behind_m`` 0."""
    n = len(centres)
    if n < 2 or behind_m <= 0 or link_m <= 0:
        return np.zeros(n, bool)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(centres).query_pairs(link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])) if len(pairs) else ([], ([], [])),
                       shape=(n, n))
    k, label = connected_components(graph, directed=False)
    from scipy.ndimage import median

    z = np.asarray(median(centres[:, 2], label, np.arange(k)), float)     # each bunch's median depth
    largest = int(np.argmax(np.bincount(label, minlength=k)))
    return z[label] > z[largest] + behind_m
