"""The simulator renders what it claims (issue 3, "Must show").

One note10 field scene is rendered once (depth without and with noise, colour at the full
4032x3024) and checked against the scene's own geometry; one 3-frame bag is written with
the exact CLI command of the issue and opened with rosbags and with the independent mcap
reader; determinism is checked byte for byte on a small azure bag.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from grape_yield_ros.sim.config import SimParams, make_calibration
from grape_yield_ros.sim.generate import berry_truth
from grape_yield_ros.sim.render import make_canvas, render_color, render_depth
from grape_yield_ros.sim import scenes as S


def _ray_ellipsoid_z(berry, ray):
    """z of the near intersection of a ray (3,) from the origin with a berry, or nan."""
    M = np.diag(1.0 / berry.semi) @ berry.Q.T
    o = -M @ berry.centre
    d = M @ ray
    a, b, c = d @ d, 2 * o @ d, o @ o - 1
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.nan
    t = (-b - np.sqrt(disc)) / (2 * a)
    return t * ray[2]


@pytest.fixture(scope="module")
def field():
    p = SimParams(noise=False)
    cal = make_calibration("note10", np.random.default_rng([11, 1]))
    rng = np.random.default_rng(12)
    sc = S.build_field(rng, p, cal.color.fy, cal.color.height)
    clean = render_depth(sc, cal.depth, p, np.random.default_rng(1), quantise_depth16=False)
    noisy = render_depth(sc, cal.depth, SimParams(), np.random.default_rng(1), quantise_depth16=True)
    col = render_color(sc, cal.color, cal.R, cal.T, p, 5, p.aperture_mm * 1e-3)
    truth = berry_truth(sc, cal, clean, col)
    return dict(p=p, cal=cal, sc=sc, clean=clean, noisy=noisy, col=col, truth=truth)


def _pure_pixel(dr, u, v, i, ss):
    """True when all sub-samples of depth pixel (u, v) hit berry i."""
    blk = dr.sub_ids[v * ss:(v + 1) * ss, u * ss:(u + 1) * ss]
    return bool(np.all(blk == i))


def test_depth_at_visible_berry_centres_reads_the_true_surface(field):
    cal, sc, dr, p = field["cal"], field["sc"], field["clean"], field["p"]
    K = cal.depth.K
    errs = []
    for i, (b, t) in enumerate(zip(sc.berries, field["truth"])):
        if t["visible_depth"] < 0.5:
            continue
        u, v = (int(round(x)) for x in t["uv_depth"])
        if not (0 <= u < cal.depth.width and 0 <= v < cal.depth.height) or not _pure_pixel(dr, u, v, i, p.supersample):
            continue
        ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        z_true = _ray_ellipsoid_z(b, ray)
        errs.append(dr.depth_clean_m[v, u] - z_true)
    errs = np.abs(np.array(errs))
    assert len(errs) >= 20
    assert errs.max() < 1e-3, f"apex depth off the true surface by up to {errs.max() * 1e3:.2f} mm"
    # with the sensor noise on: unbiased, with the documented noise level
    nz = field["noisy"]
    d_noisy, d_clean = nz.depth_m, nz.depth_clean_m
    m = np.isfinite(d_noisy) & (dr.sub_ids[::2, ::2] < len(sc.berries)) & (dr.sub_ids[::2, ::2] >= 0)
    resid = (d_noisy - d_clean)[m]
    assert abs(np.median(resid)) < 1e-4
    ratio = np.std(resid / nz.noise_std_m[m])
    assert 0.9 < ratio < 1.1
    # the noise is small on berries at 150-400 mm: median std under 1.5 mm
    assert np.median(nz.noise_std_m[m]) < 1.5e-3


def test_each_visible_berry_peak_stands_out_by_a_configured_amount(field):
    cal, sc, dr, p = field["cal"], field["sc"], field["clean"], field["p"]
    K = cal.depth.K
    H, W = cal.depth.height, cal.depth.width
    vv, uu = np.mgrid[0:H, 0:W]
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    ss = p.supersample
    blocks = dr.sub_ids.reshape(H, ss, W, ss)
    pure = (blocks == blocks[:, :1, :, :1]).all(axis=(1, 3))
    pid = blocks[:, 0, :, 0]
    w_hi = p.peak_width[1]
    g_lo = 1 - np.exp(-0.7 ** 2 / (2 * w_hi ** 2))
    lo = p.peak_height_mm[0] * p.ageing_flatten[0] * g_lo * 1e-3
    hi = p.peak_height_mm[1] * p.ageing_flatten[1] * 1e-3
    excess_all, prom_all = [], []
    for i, (b, t) in enumerate(zip(sc.berries, field["truth"])):
        if t["visible_depth"] < 0.9 or b.withered:
            continue
        dist = np.linalg.norm(b.centre)
        ang_r = np.arcsin(b.radius / dist)
        if ang_r * K[0, 0] < 6:      # need a few pixels across the berry
            continue
        m = pure & (pid == i)
        cdir = b.centre / dist
        rn = rays[m] / np.linalg.norm(rays[m], axis=1, keepdims=True)
        rho = np.arccos(np.clip(rn @ cdir, -1, 1)) / ang_r
        ring = (rho > 0.7) & (rho < 0.9)
        apex = rho < 0.15
        if ring.sum() < 5 or apex.sum() < 1:
            continue
        meas = dr.depth_clean_m[m]
        z_true = np.array([_ray_ellipsoid_z(b, r) for r in rays[m][ring]])
        excess = float(np.mean(meas[ring] - z_true))      # scattering bias on the ring
        prominence = float(np.mean(meas[ring]) - np.min(meas[apex]))
        excess_all.append(excess)
        prom_all.append(prominence)
        assert lo * 0.9 <= excess <= hi * 1.05, (i, excess, lo, hi)
        assert prominence > excess  # the true dome adds to the scattering peak
    assert len(excess_all) >= 10
    assert np.std(excess_all) > 0.3e-3, "peaks must not all be the same"


def test_visible_fractions_agree_between_depth_and_colour(field):
    vd = np.array([t["visible_depth"] for t in field["truth"] if t["of_interest"]])
    vc = np.array([t["visible_color"] for t in field["truth"] if t["of_interest"]])
    m = np.maximum(vd, vc) > 0.05
    assert m.sum() >= 20
    diff = np.abs(vd[m] - vc[m])
    assert np.median(diff) < 0.08
    assert np.percentile(diff, 90) < 0.3
    assert np.corrcoef(vd[m], vc[m])[0, 1] > 0.85
    # hidden ones exist and are reported as such in both
    assert np.sum((vd < 0.02) & (vc < 0.02)) >= 1


def test_projected_truth_centres_fall_on_their_berries(field):
    sc = field["sc"]
    ids = field["col"].ids
    kinds = sc.material_tables()["kind"]
    H, W = ids.shape
    own, net_or_own, n, n_int, own_int = 0, 0, 0, 0, 0
    for i, t in enumerate(field["truth"]):
        if t["visible_color"] < 0.7:
            continue
        u, v = (int(round(x)) for x in t["uv_color"])
        if not (0 <= u < W and 0 <= v < H):
            continue
        n += 1
        hit = ids[v, u]
        own += int(hit == i)
        # a bird-netting strand in front of a background bunch may cross a centre
        net_or_own += int(hit == i or (hit >= 0 and kinds[hit] == 4))
        if t["of_interest"]:
            n_int += 1
            own_int += int(hit == i)
    assert n >= 20 and n_int >= 15
    assert own_int / n_int >= 0.95
    assert net_or_own / n >= 0.97


def test_confidence_is_quantised_and_high_on_berries_low_far_away(field):
    nz, sc = field["noisy"], field["sc"]
    conf = nz.confidence
    codes = np.unique(np.round(conf * 7, 4))
    assert np.allclose(codes, np.round(codes)) and codes.max() <= 7
    pid = nz.sub_ids[::2, ::2]
    berry = (pid >= 0) & (pid < len(sc.berries)) & np.isfinite(nz.depth_m)
    far = np.isfinite(nz.depth_m) & (nz.depth_m > 0.9)
    assert np.mean(conf[berry] >= 0.5) > 0.9
    if far.sum() > 50:
        assert np.median(conf[far]) < 0.5
    # no return where no sub-sample sees a surface
    H, W = conf.shape
    nothing = (nz.sub_ids.reshape(H, 2, W, 2) < 0).all(axis=(1, 3))
    assert nothing.sum() > 1000
    assert np.all(np.isnan(nz.depth_m[nothing])) and np.all(conf[nothing] == 0)


def test_flying_pixels_at_depth_edges_have_lower_confidence(field):
    nz, sc = field["noisy"], field["sc"]
    H, W = nz.depth_m.shape
    zt = nz.sub_z_true.reshape(H, 2, W, 2)
    ids = nz.sub_ids.reshape(H, 2, W, 2)
    zmin = np.where(np.isfinite(zt), zt, np.inf).min(axis=(1, 3))
    zmax = np.where(np.isfinite(zt), zt, -np.inf).max(axis=(1, 3))
    nb_ = len(sc.berries)
    hit_all = (ids >= 0).all(axis=(1, 3))
    edge = hit_all & (zmax - zmin > 0.05) & (ids < nb_).any(axis=(1, 3)) & np.isfinite(nz.depth_clean_m)
    pure = hit_all & (ids == ids[:, :1, :, :1]).all(axis=(1, 3)) & (ids[:, 0, :, 0] < nb_) & np.isfinite(nz.depth_m)
    assert edge.sum() > 50
    d = nz.depth_clean_m[edge]
    between = (d > zmin[edge] + 0.005) & (d < zmax[edge] - 0.005)
    assert between.mean() > 0.5          # mixed returns land between the two surfaces
    assert np.median(nz.confidence[edge]) < np.median(nz.confidence[pure])


def test_checkerboard_black_squares_return_no_depth():
    p = SimParams()
    cal = make_calibration("note10", np.random.default_rng([3, 1]))
    board = {"cols": 9, "rows": 7, "square_m": 0.02, "margin_m": 0.015}
    sc = S.build_checkerboard(np.random.default_rng(4), p, board)
    dr = render_depth(sc, cal.depth, p, np.random.default_rng(5))
    # classify depth pixels on the board by their square colour, from the geometry
    K = cal.depth.K
    b = sc.extras["board"]
    H, W = dr.depth_m.shape
    vv, uu = np.mgrid[0:H, 0:W]
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    t = (b["centre"] @ b["N"]) / (rays @ b["N"])
    P = rays * t[..., None] - b["centre"]
    s, q = P @ b["E1"], P @ b["E2"]
    i, j = np.floor(s / 0.02 + 4.5), np.floor(q / 0.02 + 3.5)
    inside = (i >= 0) & (i < 9) & (j >= 0) & (j < 7)
    fs, fq = s / 0.02 + 4.5, q / 0.02 + 3.5
    frac_s = np.abs(fs - np.round(fs))
    frac_q = np.abs(fq - np.round(fq))
    core = inside & (frac_s > 0.2) & (frac_q > 0.2)   # away from square edges
    black = core & ((i + j) % 2 == 0)
    white = core & ((i + j) % 2 == 1)
    assert black.sum() > 500 and white.sum() > 500
    assert np.mean(np.isnan(dr.depth_m[black])) > 0.98
    assert np.mean(np.isfinite(dr.depth_m[white])) > 0.98
    err = np.abs(dr.depth_m[white] - (rays[..., 2] * t)[white])
    assert np.median(err) < 2e-3


def test_lab_bunch_at_200mm_and_hidden_angles_left_out():
    from grape_yield_ros.sim.generate import _SceneSource

    p = SimParams()
    cal = make_calibration("note10", np.random.default_rng([9, 1]))
    src = _SceneSource("note10", "lab", 9, cal, p)
    angles = []
    for k in range(4):
        sc, info = src.scene(k, None)
        angles.append(info["angle_deg"])
        cz = np.mean([b.centre[2] for b in sc.berries])
        assert 0.18 < cz < 0.22
    g, sess, _ = src._lab
    hidden = [a for a in range(36) if S.lab_post_hides(g, sess, np.deg2rad(10 * a))]
    assert 0 < len(hidden) < 18
    assert all(a % 10 == 0 and a // 10 not in hidden for a in angles)


def _run_cli(args):
    from grape_yield_ros.cli import main

    assert main(args) == 0


def test_simulate_cli_bag_opens_with_rosbags_and_mcap(tmp_path):
    out = tmp_path / "x.mcap"
    _run_cli(["simulate", "--profile", "note10", "--scene", "field", "--frames", "3", "--seed", "7", "-o", str(out)])
    truth = json.loads((tmp_path / "x.truth.json").read_text())
    assert truth["profile"] == "note10" and truth["scene"] == "field" and truth["seed"] == 7
    assert [f["frame"] for f in truth["frames"]] == [0, 1, 2]
    f0 = truth["frames"][0]
    assert set(f0["calibration"]) >= {"color", "depth", "R", "T"}
    b0 = f0["berries"][0]
    assert set(b0) >= {"centre_m", "semi_axes_mm", "radius_mm", "visible_color", "visible_depth", "uv_color",
                       "bunch", "of_interest"}
    assert any(b["of_interest"] for b in f0["berries"])

    expected = {
        "/note10/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/note10/color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/note10/depth/image_raw": "sensor_msgs/msg/Image",
        "/note10/depth/confidence": "sensor_msgs/msg/Image",
        "/note10/depth/camera_info": "sensor_msgs/msg/CameraInfo",
        "/note10/fix": "sensor_msgs/msg/NavSatFix",
        "/note10/imu": "sensor_msgs/msg/Imu",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        assert topics == expected
        seen = {}
        for conn, stamp, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            seen.setdefault(conn.topic, []).append(msg)
    assert len(seen["/note10/depth/image_raw"]) == 3 and len(seen["/note10/color/image_raw/compressed"]) == 3
    d = seen["/note10/depth/image_raw"][0]
    assert (d.encoding, d.width, d.height, d.header.frame_id) == ("16UC1", 640, 480, "note10_depth_optical_frame")
    c = seen["/note10/depth/confidence"][0]
    assert (c.encoding, c.width, c.height) == ("mono8", 640, 480)
    jc = seen["/note10/color/image_raw/compressed"][0]
    assert jc.format.lower().startswith("jpeg") and bytes(jc.data[:3]) == b"\xff\xd8\xff"
    assert jc.header.frame_id == "note10_color_optical_frame"
    ci = seen["/note10/color/camera_info"][0]
    assert (ci.width, ci.height) == (4032, 3024)
    tf = seen["/tf_static"][0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("note10_color_optical_frame", "note10_depth_optical_frame")
    assert np.allclose([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z],
                       f0["calibration"]["T"], atol=1e-9)
    # depth/colour stamps pair within 20 ms and match the truth
    ds = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in seen["/note10/depth/image_raw"]]
    cs = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in seen["/note10/color/image_raw/compressed"]]
    assert ds == [f["stamp_ns"] for f in truth["frames"]]
    assert all(abs(a - b) < 20_000_000 for a, b in zip(ds, cs))

    # the independent reader: mcap + mcap-ros2-support decodes every message
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with open(out, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        got = set()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            got.add((channel.topic, schema.name))
            n += 1
    assert got == set(expected.items())
    assert n == sum(len(v) for v in seen.values())


def test_same_seed_same_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    args = ["simulate", "--profile", "azure_kinect", "--scene", "field", "--frames", "2", "--seed", "3",
            "--berries", "40", "60"]
    _run_cli(args + ["-o", str(a)])
    _run_cli(args + ["-o", str(b)])
    assert a.read_bytes() == b.read_bytes()
    assert (tmp_path / "a.truth.json").read_bytes() == (tmp_path / "b.truth.json").read_bytes()
    # the azure layout: driver topics, encodings, distortion, tf tree, one unpaired depth frame
    from rosbags.highlevel import AnyReader

    with AnyReader([a]) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        first = {}
        counts = {}
        for conn, _, raw in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            first.setdefault(conn.topic, r.deserialize(raw, conn.msgtype))
    assert {"/rgb/image_raw", "/rgb/camera_info", "/depth/image_raw", "/depth/camera_info", "/ir/image_raw",
            "/imu", "/tf_static"} <= set(topics)
    assert (first["/rgb/image_raw"].encoding, first["/rgb/image_raw"].width) == ("bgra8", 1280)
    assert (first["/depth/image_raw"].encoding, first["/depth/image_raw"].height) == ("16UC1", 576)
    assert first["/ir/image_raw"].encoding == "mono16"
    assert first["/rgb/camera_info"].distortion_model == "rational_polynomial"
    assert len(first["/tf_static"].transforms) == 3
    truth = json.loads((tmp_path / "a.truth.json").read_text())
    assert counts["/rgb/image_raw"] == len(truth["frames"]) == 2
    c = tmp_path / "c.mcap"
    _run_cli(args[:-5] + ["--seed", "4", "--berries", "40", "60", "-o", str(c)])
    assert c.read_bytes() != a.read_bytes()


@pytest.mark.parametrize("profile", ["note10", "azure_kinect"])
def test_checkerboard_truth_corners_match_the_rendered_colour_board(profile):
    import cv2

    from grape_yield_ros.sim.generate import BOARD, _board_truth

    p = SimParams()
    cal = make_calibration(profile, np.random.default_rng([3, 1]))
    sc = S.build_checkerboard(np.random.default_rng(4), p, BOARD, (0.25, 0.45) if profile == "note10" else (0.55, 0.9))
    col = render_color(sc, cal.color, cal.R, cal.T, p, 1, 1.8e-3 if profile == "note10" else 1e-3)
    truth = np.array(_board_truth(sc, cal)["corners_uv_color"])
    f = 4 if profile == "note10" else 1
    g = cv2.cvtColor(cv2.resize(col.image, (cal.color.width // f, cal.color.height // f),
                                interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(g, (BOARD["cols"] - 1, BOARD["rows"] - 1))
    assert ok
    corners = cv2.cornerSubPix(g, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
    found = (corners.reshape(-1, 2) + 0.5) * f - 0.5
    err = np.linalg.norm(found[:, None] - truth[None], axis=2).min(axis=1)
    assert len(found) == len(truth) == 48
    assert np.max(err) < 1.5 * f


def test_azure_rover_moves_to_a_new_stretch_of_vine_every_few_frames():
    # frames within one stretch: the same bunch drifting a few mm; the next stretch: another bunch
    from grape_yield_ros.sim.generate import _SceneSource

    p = SimParams()
    cal = make_calibration("azure_kinect", np.random.default_rng([5, 1]))
    src = _SceneSource("azure_kinect", "field", 5, cal, p)
    scenes = [src.scene(i, np.random.default_rng([5, 2, i]))[0] for i in range(2 * p.azure_frames_per_scene)]
    cent = [np.array([b.centre for b in sc.berries if b.of_interest]) for sc in scenes]
    k = p.azure_frames_per_scene
    for i in range(1, k):
        assert cent[i].shape == cent[0].shape
        assert np.median(np.linalg.norm(cent[i] - cent[0], axis=1)) < 0.02     # drift, not a new bunch
    assert cent[k].shape != cent[0].shape or np.median(np.linalg.norm(cent[k] - cent[0], axis=1)) > 0.02
    one = _SceneSource("azure_kinect", "field", 5, cal, p.replace(azure_frames_per_scene=1))
    a, b = (np.array([x.centre for x in one.scene(i, np.random.default_rng([5, 2, i]))[0].berries]) for i in (0, 1))
    assert a.shape != b.shape or np.median(np.linalg.norm(a - b, axis=1)) > 0.02


def test_azure_wfov_binned_is_the_nfov_lens_on_the_whole_sensor_halved():
    # one lens, two windows of its sensor: a point seen by both lands where the crop offset and
    # the 2x2 binning put it, and the distortion coefficients are the NFOV camera's
    import cv2

    from grape_yield_ros.sim.config import NFOV_OFFSET_PX

    nfov = make_calibration("azure_kinect", np.random.default_rng([8, 1]))
    wfov = make_calibration("azure_kinect", np.random.default_rng([8, 1]), "WFOV_2X2BINNED")
    assert (wfov.depth.width, wfov.depth.height) == (512, 512)
    assert np.array_equal(wfov.depth.D, nfov.depth.D) and np.array_equal(wfov.R, nfov.R)
    assert np.array_equal(wfov.color.K, nfov.color.K) and np.array_equal(wfov.T, nfov.T)
    P = np.random.default_rng(0).uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 1.0], (50, 3))
    uv_n = cv2.projectPoints(P, np.zeros(3), np.zeros(3), nfov.depth.K, nfov.depth.D)[0].reshape(-1, 2)
    uv_w = cv2.projectPoints(P, np.zeros(3), np.zeros(3), wfov.depth.K, wfov.depth.D)[0].reshape(-1, 2)
    assert np.allclose((uv_n + np.array(NFOV_OFFSET_PX) + 0.5) / 2 - 0.5, uv_w, atol=1e-6)


def test_azure_wfov_bag_sees_a_circle_from_a_quarter_metre(tmp_path):
    # WFOV binned: 512x512, nothing in the corners beyond the 120 deg circle, returns from 0.25 m,
    # and the rover's bunch about twice as near as in NFOV (berries of about the same size in px)
    from grape_yield_ros.bag.reader import FrameReader
    from grape_yield_ros.errors import ParameterError
    from grape_yield_ros.sim.generate import simulate

    out = {}
    for mode in ("NFOV_UNBINNED", "WFOV_2X2BINNED"):
        t = simulate("azure_kinect", "field", 1, 12, tmp_path / f"{mode}.mcap", shade_color=False, depth_mode=mode)
        (fr,) = list(FrameReader(tmp_path / f"{mode}.mcap"))
        oi = [b for b in t["frames"][0]["berries"] if b["of_interest"]]
        fx = fr.calibration.depth.fx
        out[mode] = (fr.depth_m, np.median([b["centre_m"][2] for b in oi]),
                     np.median([b["radius_mm"] * 1e-3 * fx / b["centre_m"][2] for b in oi]), t)
    d, z, r_px, t = out["WFOV_2X2BINNED"]
    assert t["depth_mode"] == "WFOV_2X2BINNED" and d.shape == (512, 512)
    corners = np.concatenate([d[:40, :40].ravel(), d[:40, -40:].ravel(), d[-40:, :40].ravel(), d[-40:, -40:].ravel()])
    assert not np.isfinite(corners).any()
    assert np.isfinite(d[256 - 50:256 + 50, 256 - 50:256 + 50]).mean() > 0.5
    d_n, z_n, r_px_n, _ = out["NFOV_UNBINNED"]
    assert 0.25 < z < 0.45 < z_n
    assert 0.6 < r_px / r_px_n < 1.6
    with pytest.raises(ParameterError, match="depth_mode"):
        simulate("note10", "field", 1, 1, tmp_path / "x.mcap", depth_mode="WFOV_2X2BINNED")


def test_simulate_berry_radius_sets_the_bunches_berry_sizes(tmp_path):
    out = tmp_path / "big.mcap"
    _run_cli(["simulate", "--profile", "note10", "--scene", "lab", "--frames", "1", "--seed", "5",
              "--berries", "40", "60", "--berry-radius", "9", "10.5", "-o", str(out)])
    b = json.loads(out.with_suffix(".truth.json").read_text())["frames"][0]["berries"]
    r = np.array([x["radius_mm"] for x in b if not x["withered"]])     # withered ones shrink
    k = 9.75 / 7.0                                     # the small berries scale with the range's centre
    assert np.all(((r >= 9.0) & (r <= 10.5)) | ((r >= 4.0 * k - 1e-3) & (r <= 5.0 * k + 1e-3))), r
    assert np.mean(r >= 9.0) > 0.6
    from grape_yield_ros.cli import main

    assert main(["simulate", "--frames", "1", "--berry-radius", "8", "6", "-o", str(tmp_path / "x.mcap")]) == 2
    assert not (tmp_path / "x.mcap").exists()
