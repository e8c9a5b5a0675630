"""`grape-yield process --detector peaks` end to end on tiny hand-made bags."""

import csv
import json

import numpy as np
import pytest

from grape_yield_ros.cli import main
from synthbag import write_note10_bag


@pytest.fixture(scope="module")
def note10_bag(tmp_path_factory):
    p = tmp_path_factory.mktemp("bag") / "grid.mcap"
    calib, centres, r = write_note10_bag(p, frames=3)
    return p, centres, r


def _rows(out):
    with open(out / "berries.csv") as fh:
        return list(csv.DictReader(fh))


def test_process_peaks_finds_every_sphere_and_writes_contract_outputs(note10_bag, tmp_path):
    bag, centres, r = note10_bag
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-autoencoder"]) == 0
    rows = _rows(out)
    assert list(rows[0].keys()) == ["frame", "stamp_ns", "berry_id", "x_m", "y_m", "z_m", "radius_mm",
                                    "radius_rgb_mm", "u", "v", "score", "source"]
    summary = json.loads((out / "summary.json").read_text())
    assert [f["frame"] for f in summary["frames"]] == [0, 1, 2]
    # Every sphere is found once. Its centre is within half a radius: 16UC1 millimetre depth makes the
    # apex a plateau ~2.5 mm wide, and the peak is the plateau's nearest-z pixel, not the ray's tangent point.
    for f in range(3):
        got = np.array([[float(x[k]) for k in ("x_m", "y_m", "z_m")] for x in rows if int(x["frame"]) == f])
        assert summary["frames"][f]["berry_count"] == len(got)
        d = np.linalg.norm(got[:, None, :] - centres[None, :, :], axis=2)
        assert len(got) == len(centres)
        assert d.min(axis=0).max() < 0.6 * r, "a berry was missed or misplaced by more than 0.6 radius"
        assert len(set(d.argmin(axis=1))) == len(centres), "two detections on one berry"
    assert all(x["source"] == "peak" and x["radius_rgb_mm"] == "" for x in rows)
    assert summary["totals"]["frames"] == 3 and "config" in summary and "versions" in summary


def test_output_mcap_decodes_with_independent_reader(note10_bag, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag, _, _ = note10_bag
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-autoencoder"]) == 0
    topics = {}
    with open(out / "output.mcap", "rb") as fh:
        for schema, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages():
            topics.setdefault(channel.topic, []).append(decoded)
    assert set(topics) >= {"/grape/depth/filtered", "/grape/points", "/grape/peaks", "/grape/berries",
                           "/grape/berries/markers", "/grape/yield"}
    assert all(len(v) == 3 for v in topics.values())
    counts = [m.berry_count for m in topics["/grape/yield"]]
    assert counts == [len(m.berries) for m in topics["/grape/berries"]]
    assert topics["/grape/depth/filtered"][0].encoding == "32FC1"
    assert topics["/grape/points"][0].width > 10000


def test_truncated_bag_keeps_frames_done_and_fails_clearly(tmp_path):
    bag = tmp_path / "grid.mcap"
    write_note10_bag(bag, frames=4)
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    out = tmp_path / "out"
    rc = main(["process", str(cut), "-o", str(out), "--detector", "peaks", "--no-autoencoder"])
    assert rc != 0
    summary = json.loads((out / "summary.json").read_text())
    assert "cut.mcap" in summary["error"]
    assert 1 <= len(summary["frames"]) < 4
    frames_in_csv = {int(r["frame"]) for r in _rows(out)}
    assert frames_in_csv == {f["frame"] for f in summary["frames"] if f["berry_count"]}
    assert not list(out.glob(".*partial"))


def test_missing_yolo_model_refused_clearly(note10_bag, tmp_path, caplog):
    bag, _, _ = note10_bag
    missing = tmp_path / "no_such_model.onnx"
    rc = main(["process", str(bag), "-o", str(tmp_path / "o"), "--detector", "yolo", "--yolo-model", str(missing)])
    assert rc == 2 and str(missing) in caplog.text and "does not exist" in caplog.text
    assert not (tmp_path / "o" / "berries.csv").exists()


def test_sample_bag_frames_are_gps_tagged(tmp_path):
    from pathlib import Path

    bag = Path(__file__).resolve().parents[1] / "bags" / "note10_field.mcap"
    truth = json.loads(bag.with_name("note10_field.truth.json").read_text())
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-mcap"]) == 0
    frames = json.loads((out / "summary.json").read_text())["frames"]
    assert [f["stamp_ns"] for f in frames] == [f["stamp_ns"] for f in truth["frames"]]
    assert all(-90 <= f["gps"]["latitude"] <= 90 and -180 <= f["gps"]["longitude"] <= 180 for f in frames)
    assert not (out / "output.mcap").exists()
    # scored against the bag's truth through the CLI (berries.csv uv and 3D centres): the depth-only
    # detector's accuracy on the sample bag (0.994 / 0.855 when written; a regression guard)
    score = tmp_path / "score.json"
    assert main(["evaluate", str(out), str(bag.with_name("note10_field.truth.json")), "--json", str(score)]) == 0
    tot = json.loads(score.read_text())["total"]
    assert tot["frames"] == 5 and tot["counted"] > 150
    assert tot["precision"] >= 0.95 and tot["recall"] >= 0.8


def test_azure_sample_bag_ir_domes_add_berries(tmp_path):
    # the Azure Kinect sample bag through the CLI, with and without the IR domes (ir_domes.py):
    # the domes find berries the depth alone misses, at no cost in precision (precision / recall
    # 0.993 / 0.922 with, 1.000 / 0.451 without when written)
    from pathlib import Path

    bag = Path(__file__).resolve().parents[1] / "bags" / "azure_kinect_field.mcap"
    truth = bag.with_name("azure_kinect_field.truth.json")
    off = tmp_path / "off.yaml"
    off.write_text("/**:\n  ros__parameters:\n    peaks:\n      ir_domes: false\n")
    tot = {}
    for name, extra in (("on", []), ("off", ["--params-file", str(off)])):
        out = tmp_path / name
        assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-mcap"] + extra) == 0
        score = tmp_path / f"{name}.json"
        assert main(["evaluate", str(out), str(truth), "--json", str(score)]) == 0
        tot[name] = json.loads(score.read_text())["total"]
    assert tot["on"]["counted"] > 100
    assert tot["on"]["precision"] >= 0.95 and tot["on"]["recall"] >= 0.85
    assert tot["on"]["recall"] >= tot["off"]["recall"] + 0.3


def test_autoencoder_switch(note10_bag, tmp_path):
    bag, _, _ = note10_bag
    for flag, expect in (([], None), (["--autoencoder"], "autoencoder.onnx")):
        out = tmp_path / ("on" if flag else "off")
        assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-mcap"] + flag) == 0
        used = json.loads((out / "summary.json").read_text())["config"]["autoencoder"]
        assert (used is None) if expect is None else used.endswith(expect)


def test_registration_cache_reuses_per_calibration_object():
    import dataclasses

    from grape_yield_ros.core.params import RegistrationParams
    from grape_yield_ros.core.pipeline import RegistrationCache
    from synthbag import small_calibration

    cache, calib, p = RegistrationCache(), small_calibration(), RegistrationParams()
    r = cache.get(calib, p)
    assert cache.get(calib, p) is r
    other = dataclasses.replace(calib)  # equal values, another object: no ambiguous array comparison
    assert cache.get(other, p) is not r
    assert cache.get(calib, RegistrationParams(reverse_search_px=3)) is not r


def test_geojson_one_point_per_located_capture_and_none_invented(tmp_path):
    """`process --geojson`: RFC 7946 Points (longitude first) for the captures with a fix; a fix
    without a position (NaN, or NavSatFix STATUS_NO_FIX) and a capture with no fix give none, and
    summary.json says how many."""
    import dataclasses

    import cv2

    from grape_yield_ros.bag.writer import InputBagWriter
    from synthbag import render_depth, small_calibration, sphere_grid

    calib = small_calibration()
    centres, r = sphere_grid()
    depth = render_depth(centres, r, calib.depth)
    img = np.full((calib.color.height, calib.color.width, 3), (40, 160, 120), np.uint8)
    cv2.circle(img, (500, 380), 200, (60, 200, 170), -1)
    bag = tmp_path / "gps.mcap"
    with InputBagWriter(bag, "note10", calib) as w:
        for i in range(4):
            t = 1_700_000_000_000_000_000 + i * 500_000_000
            w.write_depth(t, depth, confidence=np.where(np.isfinite(depth), 0.9, 0.0))
            w.write_color(t + 2_000_000, img)
            if i == 0:
                w.write_fix(t, -36.9868, 174.8080, 23.5)
            elif i == 1:
                w.write_fix(t, float("nan"), float("nan"), 0.0)
            elif i == 2:                       # STATUS_NO_FIX: the receiver says the numbers mean nothing
                from grape_yield_ros.messages.conversions import make_navsatfix

                msg = make_navsatfix(None, t, "note10_gps", -36.9, 174.8, 20.0)
                msg = dataclasses.replace(msg, status=dataclasses.replace(msg.status, status=-1))
                w.write("/note10/fix", "sensor_msgs/msg/NavSatFix", msg, t)
            # frame 3: no fix at all
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--geojson", "--no-mcap"]) == 0
    geo = json.loads((out / "captures.geojson").read_text())
    assert geo["type"] == "FeatureCollection" and geo["captures_without_fix"] == 3
    assert len(geo["features"]) == 1
    f = geo["features"][0]
    assert f["geometry"] == {"type": "Point", "coordinates": [174.8080, -36.9868, 23.5]}
    assert f["properties"]["frame"] == 0 and f["properties"]["berry_count"] == 30
    assert f["properties"]["stamp_ns"] == 1_700_000_000_000_000_000 and f["properties"]["mass_g"] > 0
    summary = json.loads((out / "summary.json").read_text())
    assert [fr["gps"] is None for fr in summary["frames"]] == [False, True, True, True]
    assert summary["gps"]["captures_with_fix"] == 1 and summary["gps"]["captures_without_fix"] == 3
    assert summary["bags"][0]["fix_without_position"] == 2
