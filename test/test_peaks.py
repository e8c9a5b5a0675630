"""Persistence peaks: the numba implementation against a plain-Python reference.

The reference below is the textbook form of Huber's union-find algorithm with the
total order and elder rule documented in :mod:`grape_yield_ros.core.peaks`; it uses
Python's own sort and dictionaries, nothing from the module under test.
"""

import math
import time

import numpy as np
import pytest

from grape_yield_ros.core.peaks import persistence_peaks, significant_peaks


def reference_persistence(depth, valid=None):
    """Plain-Python 0-dim persistence of -depth: {flat index: persistence mm}."""
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    vals = d.ravel().tolist()
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= valid
    okl = ok.ravel().tolist()
    pixels = sorted((i for i in range(H * W) if okl[i]), key=lambda i: (vals[i], i))
    parent = {}
    rank = {}

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    result = {}
    lowest = {}
    for r, p in enumerate(pixels):
        y, x = divmod(p, W)
        roots = set()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if (dy or dx) and 0 <= y + dy < H and 0 <= x + dx < W:
                    q = (y + dy) * W + x + dx
                    if q in parent:
                        roots.add(find(q))
        rank[p] = r
        if not roots:
            parent[p] = p
            lowest[p] = p
            continue
        elder = min(roots, key=lambda q: rank[q])
        parent[p] = elder
        lowest[elder] = p
        for q in roots:
            if q != elder:
                result[q] = (float(vals[p]) - float(vals[q])) * 1000.0
                parent[q] = elder
    for p in parent:
        if parent[p] == p:
            result[p] = (float(vals[lowest[p]]) - float(vals[p])) * 1000.0
    return result


def assert_same(pk, ref):
    got = pk.as_dict()
    assert set(got) == set(ref)
    for k, v in ref.items():
        assert got[k] == pytest.approx(v, abs=1e-9), k


@pytest.mark.parametrize("seed", range(12))
def test_matches_reference_on_random_maps_with_ties_and_holes(seed):
    rng = np.random.default_rng(seed)
    H, W = rng.integers(1, 40, size=2)
    if seed % 3 == 0:
        d = rng.integers(300, 306, size=(H, W)).astype(np.float32) / 1000.0  # many ties (integer mm)
    elif seed % 3 == 1:
        d = (0.3 + 0.01 * rng.random((H, W))).astype(np.float32)            # no ties
    else:
        d = (0.3 + 0.001 * np.round(rng.normal(0, 2, (H, W)))).astype(np.float32)
    d[rng.random((H, W)) < 0.2] = np.nan
    if seed % 4 == 0:
        d[rng.random((H, W)) < 0.05] = 0.0
    pk = persistence_peaks(d)
    assert_same(pk, reference_persistence(d))
    # strongest first, indices consistent
    assert np.all(np.diff(pk.persistence_mm) <= 0)
    np.testing.assert_array_equal(pk.index, pk.v.astype(np.int64) * W + pk.u)
    np.testing.assert_array_equal(pk.depth_m, d.ravel()[pk.index])


def _berry_map(rng, H=120, W=160, n=25, noise_mm=0.5):
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = np.full((H, W), 0.40)
    centres = []
    for _ in range(n):
        cx, cy = rng.uniform(10, W - 10), rng.uniform(10, H - 10)
        r = rng.uniform(5, 9)
        z = rng.uniform(0.28, 0.32)
        rr = (xx - cx) ** 2 + (yy - cy) ** 2
        cap = z + 0.001 * (rr / r ** 2) * 6.0
        inside = rr < r ** 2
        depth = np.where(inside & (cap < depth), cap, depth)
        centres.append((cx, cy))
    depth += rng.normal(0, noise_mm * 1e-3, depth.shape)
    return depth.astype(np.float32), np.array(centres)


def test_matches_reference_on_synthetic_berries_and_finds_them():
    rng = np.random.default_rng(7)
    d, centres = _berry_map(rng, n=12)
    pk = persistence_peaks(d)
    assert_same(pk, reference_persistence(d))
    strong = significant_peaks(d, 3.0)
    # every strong peak lies on a berry cap and most berries give one
    dist = np.hypot(strong.u[:, None] - centres[None, :, 0], strong.v[:, None] - centres[None, :, 1])
    assert (dist.min(axis=1) < 10).all()
    assert (dist.min(axis=0) < 4).sum() >= 8


def test_integer_mm_map_matches_reference():
    rng = np.random.default_rng(3)
    d, _ = _berry_map(rng, H=60, W=80, n=6, noise_mm=1.0)
    d = (np.round(d * 1000) / 1000).astype(np.float32)
    assert_same(persistence_peaks(d), reference_persistence(d))


def test_valid_mask_argument_is_anded():
    rng = np.random.default_rng(11)
    d = (0.3 + 0.01 * rng.random((20, 25))).astype(np.float32)
    m = rng.random((20, 25)) > 0.3
    assert_same(persistence_peaks(d, m), reference_persistence(d, m))


def test_known_values_two_bumps():
    # two peaks (0.30 at col 1, 0.31 at col 5) joined by a saddle of 0.35 in a 1-row map
    d = np.array([[0.40, 0.30, 0.33, 0.35, 0.32, 0.31, 0.45]], np.float32)
    pk = persistence_peaks(d)
    got = pk.as_dict()
    assert got[1] == pytest.approx((np.float32(0.45) - np.float32(0.30)) * 1000.0, rel=1e-6)
    assert got[5] == pytest.approx((np.float32(0.35) - np.float32(0.31)) * 1000.0, rel=1e-6)
    assert len(got) == 2
    assert pk.saddle_index.tolist() == [-1, 3]


def test_tie_rule_elder_is_first_in_flat_order():
    # equal peaks: the one with the smaller flat index is the elder and survives
    d = np.array([[0.30, 0.35, 0.30]], np.float32)
    got = persistence_peaks(d).as_dict()
    assert got[0] == pytest.approx(50.0, abs=1e-3)
    assert got[2] == pytest.approx(50.0, abs=1e-3)
    assert persistence_peaks(d).saddle_index.tolist() == [-1, 1]


def test_islands_each_keep_their_maximum():
    d = np.array([[0.30, 0.32, np.nan, 0.50, 0.52]], np.float32)
    got = persistence_peaks(d).as_dict()
    assert set(got) == {0, 3}
    assert got[0] == pytest.approx(20.0, abs=1e-3) and got[3] == pytest.approx(20.0, abs=1e-3)


@pytest.mark.parametrize("case", ["all_nan", "constant", "one_by_one", "empty", "zeros", "inf", "one_nan"])
def test_bad_inputs(case):
    d = {"all_nan": np.full((480, 640), np.nan, np.float32),
         "constant": np.full((480, 640), 0.3, np.float32),
         "one_by_one": np.array([[0.3]], np.float32),
         "empty": np.zeros((0, 5), np.float32),
         "zeros": np.zeros((10, 10), np.float32),
         "inf": np.full((10, 10), np.inf, np.float32),
         "one_nan": np.array([[np.nan]], np.float32)}[case]
    pk = persistence_peaks(d)
    sig = significant_peaks(d, 1.0)
    assert len(sig) == 0
    if case in ("constant", "one_by_one"):
        assert len(pk) == 1 and pk.persistence_mm[0] == 0.0 and pk.index[0] == 0
    else:
        assert len(pk) == 0
    assert pk.u.dtype == np.int32 and pk.persistence_mm.dtype == np.float64


def test_pure_noise_many_peaks_fast_and_consistent():
    rng = np.random.default_rng(0)
    # a permutation: every depth distinct (float32 spacing at 0.3 m is 3e-8 m)
    d = (0.3 + 1e-7 * rng.permutation(480 * 640).reshape(480, 640)).astype(np.float32)
    assert np.unique(d).size == d.size
    persistence_peaks(d[:4, :4])  # compiled
    t = time.perf_counter()
    pk = persistence_peaks(d)
    dt = time.perf_counter() - t
    assert len(pk) > 10000
    assert dt < 2.0
    # every local 8-neighbourhood strict minimum of depth is a peak and vice versa (no ties here)
    from scipy.ndimage import minimum_filter
    is_min = d == minimum_filter(d, size=3, mode="constant", cval=np.inf)
    assert set(np.flatnonzero(is_min)) == set(pk.index.tolist())
    # one global maximum with the range of the map
    assert np.sum(pk.saddle_index < 0) == 1
    assert pk.persistence_mm[0] == pytest.approx((float(np.max(d)) - float(np.min(d))) * 1000, rel=1e-6)


def test_rejects_non_2d():
    with pytest.raises(ValueError):
        persistence_peaks(np.zeros((2, 2, 2), np.float32))
    with pytest.raises(ValueError):
        persistence_peaks(np.zeros((2, 2), np.float32), np.zeros((3, 3), bool))


# --------------------------------------------------------------------------- the depth stage


def _frame(depth, conf=None, K=None):
    from grape_yield_ros.core.types import Calibration, CameraModel, Frame

    H, W = depth.shape
    K = K if K is not None else np.array([[500.0, 0, (W - 1) / 2], [0, 500.0, (H - 1) / 2], [0, 0, 1]])
    dcam = CameraModel(W, H, K)
    ccam = CameraModel(2 * W, 2 * H, np.array([[1000.0, 0, W - 0.5], [0, 1000.0, H - 0.5], [0, 0, 1]]))
    calib = Calibration(ccam, dcam, np.eye(3), np.array([0.02, 0.0, 0.0]))
    return Frame(0, 0, depth.astype(np.float32), calib, confidence=conf)


def _sphere_scene(rng, H=240, W=320, n=12, f=500.0):
    """Depth of n spheres (r 7 mm) in front of a far wall; returns depth and sphere centres (m)."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    xn, yn = (uu - (W - 1) / 2) / f, (vv - (H - 1) / 2) / f
    depth = np.full((H, W), 0.6)
    centres = []
    while len(centres) < n:
        c = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.055, 0.055), rng.uniform(0.28, 0.32)])
        if any(np.linalg.norm(c[:2] - q[:2]) < 0.02 for q in centres):
            continue
        centres.append(c)
        r = 0.007
        a = xn ** 2 + yn ** 2 + 1
        b = xn * c[0] + yn * c[1] + c[2]
        disc = b ** 2 - a * (c @ c - r * r)
        t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        depth = np.minimum(depth, t)
    depth += rng.normal(0, 0.0005, depth.shape)
    return depth, np.array(centres)


def test_detector_finds_isolated_spheres_with_3d_and_colour_points():
    from grape_yield_ros.core.depth_berries import DepthBerryDetector, berries_from_peaks
    from grape_yield_ros.core.registration import project

    rng = np.random.default_rng(5)
    depth, centres = _sphere_scene(rng)
    depth[depth > 0.5] = np.nan             # background out of range: spheres are islands
    fr = _frame(depth)
    from grape_yield_ros.core.params import PipelineParams

    # the paper's method (persistence peaks + SDF); the default, convexity, is in test_depth_convexity.py
    det = DepthBerryDetector(PipelineParams.defaults().replace(**{"peaks.method": "persistence"}), model_path=False)
    res = det.detect(fr)
    k = res.take(res.kept)
    assert len(k) == len(centres)
    # each kept peak's 3D point is on its sphere's front, about one radius from the centre
    dist = np.linalg.norm(k.points_d[:, None] - centres[None], axis=2)
    assert np.all(np.abs(dist.min(axis=1) - 0.007) < 0.002)
    assert len(set(dist.argmin(axis=1))) == len(centres)
    # colour pixels: the 3D point through the extrinsics and the colour camera
    pc = k.points_d + fr.calibration.T
    uv, _ = project(pc, fr.calibration.color)
    np.testing.assert_allclose(k.uv_color, uv, atol=1e-6)
    b = berries_from_peaks(res, 0.007)
    assert len(b) == len(centres)
    # eq. 9-10 push along the ray; the nearest-z point of an off-axis sphere is off that ray by r sin(angle)
    assert np.all(np.linalg.norm(b.centres_m[:, None] - centres[None], axis=2).min(axis=1) < 0.003)
    assert set(res.reason.tolist()) <= {"kept", "edge"}


def test_edge_filter_drops_peaks_near_the_mask_edge():
    from grape_yield_ros.core.depth_berries import DepthBerryDetector
    from grape_yield_ros.core.params import PipelineParams

    yy, xx = np.mgrid[0:100, 0:100]
    d = 0.30 + 0.000005 * ((xx - 50) ** 2 + (yy - 50) ** 2)     # one dome in the middle
    d = d - 0.006 * np.exp(-((xx - 85) ** 2 + (yy - 50) ** 2) / 16.0)   # a bump near the right
    d[:, 90:] = np.nan                                           # the mask edge 5 px from the bump
    pers = PipelineParams.defaults().replace(**{"peaks.method": "persistence"})
    det = DepthBerryDetector(pers, model_path=False)
    res = det.detect(_frame(d))
    near = (np.abs(res.u - 85) <= 2) & (np.abs(res.v - 50) <= 2)
    assert near.any() and (res.reason[near] == "edge").all()
    assert res.edge_distance_px[near].max() < 7
    centre = (np.abs(res.u - 50) <= 1) & (np.abs(res.v - 50) <= 1)
    assert res.kept[centre].all()
    # the mm option: 2 mm at 0.3 m with f = 500 px is 3.3 px, so the bump survives
    p2 = pers.replace(**{"edges.min_edge_distance_mm": 2.0})
    res2 = DepthBerryDetector(p2, model_path=False).detect(_frame(d))
    near2 = (np.abs(res2.u - 85) <= 2) & (np.abs(res2.v - 50) <= 2)
    assert res2.kept[near2].any()


@pytest.mark.parametrize("method", ["persistence", "convexity", "both"])
@pytest.mark.parametrize("case", ["all_nan", "zero_conf", "constant", "one_by_one", "noise"])
def test_detector_bad_inputs(case, method):
    from grape_yield_ros.core.depth_berries import DepthBerryDetector, berries_from_peaks
    from grape_yield_ros.core.params import PipelineParams

    rng = np.random.default_rng(0)
    conf = None
    if case == "all_nan":
        d = np.full((480, 640), np.nan)
    elif case == "zero_conf":
        d = np.full((480, 640), 0.3)
        conf = np.zeros((480, 640), np.float32)
    elif case == "constant":
        d = np.full((480, 640), 0.3)
    elif case == "one_by_one":
        d = np.array([[0.3]])
    else:   # pure noise: > 10,000 raw peaks
        d = 0.3 + 0.01 * rng.random((480, 640))
        assert len(persistence_peaks(d)) > 10000
    det = DepthBerryDetector(PipelineParams.defaults().replace(**{"peaks.method": method}), model_path=False)
    from grape_yield_ros.core import convexity

    convexity.warmup()          # numba compile time is not what this test bounds
    t = time.perf_counter()
    res = det.detect(_frame(d, conf))
    assert time.perf_counter() - t < 5.0
    assert res.points_d.shape == (len(res), 3) and res.uv_color.shape == (len(res), 2)
    if case != "noise":
        assert len(res) == 0
    else:
        assert res.n_kept <= det.params.peaks.max_peaks
    b = berries_from_peaks(res, 0.007)
    assert b.centres_m.shape == (res.n_kept, 3)


def test_bench_depth_stage_field_figure_times_every_frame_of_the_sample_bag():
    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.benchmarks.peaks import FIELD_BAG, field_figure

    if not FIELD_BAG.is_file():
        pytest.skip("bags/note10_field.mcap not in this checkout")
    fig = field_figure(quick=True)
    n = sum(1 for _ in FrameReader(FIELD_BAG))
    assert fig["name"] == "depth_stage_field_ms" and fig["unit"] == "ms"
    assert len(fig["per_frame_ms"]) == len(fig["kept_per_frame"]) == n >= 5
    assert 0 < fig["value"] < 5000 and min(fig["per_frame_ms"]) <= fig["value"] <= max(fig["per_frame_ms"])
    assert sum(fig["kept_per_frame"]) > 0          # berries are found on the field frames
    assert fig["shape"] == [480, 640] and "convexity" in fig["median_frame_stages_ms"]
    missing = field_figure(quick=True, bag=FIELD_BAG.with_name("no_such.mcap"))
    assert missing["ratio"] is not None and "no_such" in str(missing["ratio"])
