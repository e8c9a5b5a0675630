"""Snapping YOLO berries to depth peaks (paper s.4.4) and fusing them with the depth berries."""

from __future__ import annotations

import numpy as np

from grape_yield_ros.core.berries import Berries
from grape_yield_ros.core.fusion import fuse, isolated, merge_converged, snap
from grape_yield_ros.core.params import FusionParams, SnapParams


def _berry_depth(h=120, w=160, centres=((50.0, 40.0),), r_px=12.0, z=0.30, r_m=0.007):
    """A flat wall at z + 2 cm with spherical caps of radius r_m (r_px in the image) in front."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.full((h, w), z + 0.02)
    for cx, cy in centres:
        rho = np.hypot(xx - cx, yy - cy) / r_px
        cap = z + r_m * (1 - np.sqrt(np.clip(1 - rho ** 2, 0, 1)))
        d = np.where(rho < 1, np.minimum(d, cap), d)
    return d.astype(np.float32)


def test_snap_climbs_to_the_apex_and_refuses_long_walks():
    d = _berry_depth()
    start = np.array([[55.0, 44.0], [44.0, 36.0], [130.0, 100.0], [np.nan, np.nan]])
    out, moved = snap(start, d, SnapParams())
    # the paper's fixed step (0.5 px per mm/px) is slow near a geometric apex (the ToF scattering
    # peak is sharper): 50 iterations leave under a third of the start's offset
    err0 = np.linalg.norm(start[:2] - [50, 40], axis=1)
    err = np.linalg.norm(out[:2] - [50, 40], axis=1)
    assert np.all(err < 0.35 * err0)
    out200, _ = snap(start[:2], d, SnapParams(iterations=200))
    np.testing.assert_allclose(out200, [[50, 40], [50, 40]], atol=0.3)
    assert moved.tolist() == [True, True, False, False]            # the wall is flat; NaN stays NaN
    np.testing.assert_array_equal(out[2], start[2])
    # a short travel limit: the point keeps its start
    out, moved = snap(start[:1], d, SnapParams(max_travel_px=2.0))
    np.testing.assert_array_equal(out[0], start[0])
    assert not moved[0]


def test_snap_stops_at_holes():
    d = _berry_depth()
    d[:, 58:] = np.nan                                              # the berry's right side unseen
    out, _ = snap(np.array([[54.0, 40.0]]), d, SnapParams())
    assert np.all(np.isfinite(out)) and abs(out[0, 0] - 50) < 4


def _b(centres, source, score=1.0):
    c = np.asarray(centres, float).reshape(-1, 3)
    return Berries(c, 0.007, np.zeros((len(c), 2)), score, source)


def test_merge_and_fuse():
    R = 0.007
    # two YOLO boxes that converged on one berry, one more berry, a depth berry under each of the two
    yolo = _b([[0, 0, 0.3], [0.002, 0, 0.3], [0.014, 0, 0.3]], "yolo", score=np.array([0.9, 0.5, 0.8]))
    yolo = merge_converged(yolo, R, FusionParams())
    assert len(yolo) == 2 and yolo.score.tolist() == [0.9, 0.8]
    depth = _b([[0.001, 0.001, 0.301], [0.015, 0, 0.3], [0, 0.014, 0.3], [0.5, 0.5, 0.3]], "peak")
    out = fuse(yolo, depth, R, FusionParams())
    assert sorted(out.source.tolist()) == ["fused", "fused", "peak"]   # the far depth berry is isolated
    f = out.source == "fused"
    np.testing.assert_allclose(np.sort(out.centres_m[f][:, 0]), [0.001, 0.015])   # at the depth centres
    assert len(fuse(Berries(), depth, R, FusionParams(knn_k=0))) == 4
    # boxes no depth berry confirms: kept only in a bunch (near a depth berry, or among boxes that
    # spread over a surface); with the support test off, all kept
    assert len(fuse(yolo, Berries(), R, FusionParams(knn_k=0))) == 0
    assert len(fuse(yolo, Berries(), R, FusionParams(knn_k=0, support_radii=0))) == 2


def test_a_box_on_a_half_hidden_berry_claims_the_depth_berry_behind_it_on_its_line_of_sight():
    """The box's snapped apex is the berry in front, so its centre lands 1-3 radii nearer than the
    depth berry of the berry it shows: one berry, not two. A depth berry beside the ray, or one
    further behind than ``ray_claim_front_radii``, is another berry."""
    R = 0.007
    hidden = np.array([0.010, 0.0, 0.30])
    ray = hidden / np.linalg.norm(hidden)
    front = hidden - 2.0 * R * ray + [0.0, 0.001, 0.0]             # the box's centre: on the occluder
    depth = _b([hidden, [0.0, 0.02, 0.3], [0.02, 0.02, 0.3], [-0.01, 0.01, 0.3]], "peak")
    out = fuse(_b([front], "yolo"), depth, R, FusionParams(knn_k=0))
    assert sorted(out.source.tolist()) == ["fused", "peak", "peak", "peak"]
    np.testing.assert_allclose(out.centres_m[out.source == "fused"][0], hidden)
    # off: two berries for one
    out = fuse(_b([front], "yolo"), depth, R, FusionParams(knn_k=0, ray_claim_radii=0.0))
    assert sorted(out.source.tolist()) == ["peak", "peak", "peak", "peak", "yolo"]
    # beside the ray (a neighbour), or too far behind: no claim
    for other in (front + [0.6 * R, 0.0, 0.0], hidden - 3.5 * R * ray):
        out = fuse(_b([other], "yolo"), depth, R, FusionParams(knn_k=0))
        assert "fused" not in out.source.tolist()



def test_a_box_whose_snapped_centre_went_astray_claims_the_depth_berry_at_its_image_centre():
    """Correlated depth noise gives the surface false slopes: the snapped centre of a box can end
    a radius or two off (here 0.9 R across and 1.2 R in front), too far for the 3D claims, while
    the box's centre in the image is where the depth berry projects. One berry, not two. A depth
    berry of the neighbouring berry (2 image radii away) is not claimed."""
    R, f = 0.007, 1000.0

    def proj(c):
        return f * c[:2] / c[2] + 500.0
    berry = np.array([0.01, 0.0, 0.30])
    other = berry + [2.0 * R, 0.0, 0.0]
    astray = berry + [0.9 * R, 0.0, -1.2 * R]
    depth = Berries(np.array([berry, other]), R, np.array([proj(berry), proj(other)]), 1.0, "peak")
    box = Berries(astray[None], R, proj(berry)[None] + [0.1 * R * f / 0.3, 0.0], 0.9, "yolo")
    out = fuse(box, depth, R, FusionParams(knn_k=0), colour_focal_px=f)
    assert sorted(out.source.tolist()) == ["fused", "peak"]
    np.testing.assert_allclose(out.centres_m[out.source == "fused"][0], berry)
    # without the colour camera's focal length, or switched off: two berries for one
    for kw, params in (({}, FusionParams(knn_k=0)),
                       ({"colour_focal_px": f}, FusionParams(knn_k=0, image_claim_radii=0.0))):
        assert sorted(fuse(box, depth, R, params, **kw).source.tolist()) == ["peak", "peak", "yolo"]
    # a box on the neighbour's side, nearer the neighbour than half its image radius: not this berry's
    side = Berries(astray[None], R, proj(berry)[None] + [0.6 * R * f / 0.3, 0.0], 0.9, "yolo")
    assert "fused" not in fuse(side, depth, R, FusionParams(knn_k=0), colour_focal_px=f).source.tolist()

def test_boxes_in_a_row_along_a_cane_are_no_bunch():
    from grape_yield_ros.core.fusion import in_a_patch

    R = 0.007
    row = np.array([[0.01 * i, 0.0005 * (i % 2), 0.6] for i in range(12)])           # one axis
    patch = np.array([[0.012 * i, 0.012 * j, 0.6 + 0.002 * i] for i in range(4) for j in range(4)])
    assert not in_a_patch(row, np.arange(12), 3 * R, 3, 0.15).any()
    # the same row with its snapped depths a few mm apart (spatially correlated depth noise moves
    # them along the line of sight): still one axis across it
    jitter = row + np.column_stack([np.zeros((12, 2)), np.random.default_rng(1).normal(0, 0.004, 12)])
    assert not in_a_patch(jitter, np.arange(12), 3 * R, 3, 0.15).any()
    inner = in_a_patch(patch, np.arange(16), 3 * R, 3, 0.15)
    assert inner.sum() >= 12
    yolo = _b(np.vstack([row + [1, 0, 0], patch]), "yolo")
    out = fuse(yolo, Berries(), R, FusionParams(knn_k=0))
    assert len(out) >= 12 and np.all(out.centres_m[:, 0] < 0.5)                     # the patch only


def test_isolated():
    c = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, 0], [1, 1, 1]], float)
    assert isolated(c, 2, 0.05).tolist() == [False] * 4 + [True]
    assert not isolated(c[:2], 3, 0.05).any()


def test_background_bunches_are_those_behind_the_largest():
    from grape_yield_ros.core.fusion import background_bunches

    R = 0.007
    grid = np.array([[0.013 * i, 0.013 * j, 0.0] for i in range(5) for j in range(6)])     # touching berries
    a = grid + [0.0, 0.0, 0.60]                    # the largest bunch
    a_part = grid[:6] + [0.12, 0.0, 0.62]          # a part of it past a gap, at its depth
    behind = grid[:20] + [-0.2, 0.1, 0.85]         # further back (another bunch, out of focus)
    front = grid[:8] + [0.2, -0.1, 0.45]           # a smaller bunch in front: not background
    c = np.vstack([a, a_part, behind, front])
    back = background_bunches(c, 2.5 * R, 0.10)
    assert back.tolist() == [False] * (30 + 6) + [True] * 20 + [False] * 8
    assert not background_bunches(c, 2.5 * R, 0.0).any()
    assert not background_bunches(c[:1], 2.5 * R, 0.1).any()


def test_the_greedy_merge_and_pairing_match_their_brute_force_definitions():
    # the fast versions (a k-d tree for the merge, only the candidate pairs sorted) must pick
    # exactly what the plain greedy loops over every point and every pair pick
    from grape_yield_ros.core.fusion import _merge_close, _pair_greedily

    rng = np.random.default_rng(5)
    for _ in range(200):
        n, m = int(rng.integers(0, 40)), int(rng.integers(0, 40))
        c = rng.random((n, 3)) * 0.05
        score = rng.integers(0, 4, n).astype(float)           # ties too
        kept = []
        for i in np.argsort(-score, kind="stable"):
            if not kept or np.min(np.linalg.norm(c[kept] - c[i], axis=1)) > 0.007:
                kept.append(int(i))
        assert _merge_close(c, score, 0.007).tolist() == sorted(kept)
        cost = np.round(rng.random((n, m)) * 10) / 10              # ties too
        cost[cost > 0.6] = np.inf
        want_p, want_c = np.full(n, -1), np.full(m, -1)
        for flat in np.argsort(cost, axis=None, kind="stable"):
            a, b = divmod(int(flat), m)
            if not np.isfinite(cost[a, b]):
                break
            if want_p[a] < 0 and want_c[b] < 0:
                want_p[a], want_c[b] = b, a
        pair_of, claimed_by = np.full(n, -1), np.full(m, -1)
        _pair_greedily(cost, np.arange(n), np.arange(m), pair_of, claimed_by)
        assert pair_of.tolist() == want_p.tolist() and claimed_by.tolist() == want_c.tolist()
