"""`grape-yield calibrate`: checkerboard stereo calibration on simulator bags of both profiles, and
the phone-folder sequence calibrate -> import-note10 -> process --geojson."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import yaml

from grape_yield_ros.cli import main
from grape_yield_ros.core.types import Calibration


def _simulate(path, profile, scene, frames, seed):
    assert main(["simulate", "--profile", profile, "--scene", scene, "--frames", str(frames), "--seed", str(seed),
                 "--orphans", "0", "-o", str(path)]) == 0
    return json.loads(path.with_name(path.stem + ".truth.json").read_text())


@pytest.fixture(scope="module")
def note10_board(tmp_path_factory):
    """Six poses of the board before a note10 (the fewest that calibrate well), seed 3."""
    p = tmp_path_factory.mktemp("board") / "note10_board.mcap"
    return p, _simulate(p, "note10", "checkerboard", 6, 3)


def _errors(est: Calibration, truth: dict) -> dict:
    t = Calibration.from_dict(truth)
    c = (np.trace(est.R @ t.R.T) - 1) / 2
    return {"T_mm": 1000 * float(np.linalg.norm(est.T - t.T)),
            "R_deg": float(np.degrees(np.arccos(np.clip(c, -1, 1)))),
            "f_pct": max(100 * abs(getattr(est, cam).K[i, i] / getattr(t, cam).K[i, i] - 1)
                         for cam in ("color", "depth") for i in (0, 1))}


def _calibrate(bag, out, *extra):
    assert main(["calibrate", str(bag), "-o", str(out), *map(str, extra)]) == 0
    doc = yaml.safe_load(out.read_text())
    return Calibration.from_yaml(out), doc["calibration_report"]


def test_note10_board_recovers_the_calibration(note10_board, tmp_path):
    bag, truth = note10_board
    cal, report = _calibrate(bag, tmp_path / "calib.yaml")
    err = _errors(cal, truth["frames"][0]["calibration"])
    # the bars: T within 1 mm, R within 0.2 degrees, focal lengths within 0.5 %
    assert err["T_mm"] < 1.0 and err["R_deg"] < 0.2 and err["f_pct"] < 0.5, err
    assert report["poses"] == 6 and report["depth_refined_with_tof"] is True
    assert report["stereo_rms_px"] < 1.0 and abs(report["tof_over_board_distance"] - 1) < 0.03
    assert (cal.color.width, cal.color.height, cal.depth.width, cal.depth.height) == (4032, 3024, 640, 480)


@pytest.fixture(scope="module")
def azure_board(tmp_path_factory):
    """Twelve poses of the board before an Azure Kinect (NFOV), seed 4."""
    p = tmp_path_factory.mktemp("board") / "azure_board.mcap"
    return p, _simulate(p, "azure_kinect", "checkerboard", 12, 4)["frames"][0]["calibration"]


def test_azure_board_focal_lengths_from_the_tof(azure_board, tmp_path):
    """Azure Kinect, intrinsics fitted: the board is small in its wide view at >= 0.55 m, where the
    corners alone miss the depth focal length; the ToF's distances bring it within 0.5 %. R wants
    more poses than 12 (the README's table)."""
    bag, truth = azure_board
    cal, report = _calibrate(bag, tmp_path / "tof.yaml", "--intrinsics", "fit")
    err = _errors(cal, truth)
    assert err["f_pct"] < 0.5 and err["T_mm"] < 1.5 and err["R_deg"] < 1.0, err
    assert cal.depth.model == "rational_polynomial" and cal.color.model == "plumb_bob"
    assert len(cal.depth.D) == 8 and len(cal.color.D) == 5 and cal.color.D[4] == 0.0   # the models' own, k3 fixed
    assert report["intrinsics"] == "fitted"
    plain, rep_plain = _calibrate(bag, tmp_path / "corners.yaml", "--intrinsics", "fit", "--no-tof")
    assert rep_plain["depth_refined_with_tof"] is False
    assert _errors(plain, truth)["f_pct"] > 2 * err["f_pct"]


def test_azure_board_with_the_factory_intrinsics(azure_board, tmp_path):
    """Azure Kinect, by default: the driver's CameraInfo (the device's factory calibration) is kept,
    and the board gives R and T, within the issue's bars from the same 12 poses."""
    bag, truth = azure_board
    cal, report = _calibrate(bag, tmp_path / "bag.yaml")
    err = _errors(cal, truth)
    assert report["intrinsics"] == "given" and err["f_pct"] < 1e-6
    assert err["T_mm"] < 1.0 and err["R_deg"] < 0.2, err
    assert abs(report["tof_over_board_distance"] - 1) < 0.01    # the ToF agrees with the poses


def test_refusals_name_the_reason(note10_board, tmp_path, caplog):
    bag, _ = note10_board
    caplog.set_level(logging.INFO)
    # a wrong square size: the ToF and the corners disagree by 25 %; it says so, and uses the corners alone
    cal, report = _calibrate(bag, tmp_path / "wrong.yaml", "--square-mm", "25")
    assert report["depth_refined_with_tof"] is False and abs(report["tof_over_board_distance"] - 0.8) < 0.02
    assert "is the square size right?" in caplog.text
    # more poses asked for than the bag has
    caplog.clear()
    assert main(["calibrate", str(bag), "-o", str(tmp_path / "few.yaml"), "--min-poses", "7"]) == 2
    assert "6 of 6 captures, fewer than the 7 poses" in caplog.text
    # the wrong board: found in no capture, each refused with its reason, nothing written
    caplog.clear()
    assert main(["calibrate", str(bag), "-o", str(tmp_path / "none.yaml"), "--board", "6x13"]) == 2
    assert "board not found in the colour image" in caplog.text and "0 of 6 captures" in caplog.text
    assert not (tmp_path / "none.yaml").exists()
    assert main(["calibrate", str(bag), "-o", str(tmp_path / "x.yaml"), "--board", "nine"]) == 2


def _depth16(depth_m, confidence):
    """Android DEPTH16 samples from depth (m, NaN none) and confidence 0..1."""
    mm = np.where(np.isfinite(depth_m), np.clip(np.rint(depth_m * 1000), 0, 8191), 0).astype(np.uint16)
    code = np.where(confidence >= 0.999, 0, np.clip(np.rint(confidence * 7) + 1, 1, 7)).astype(np.uint16)
    return ((code << 13) | mm).astype("<u2").tobytes()


def _to_folder(bag, folder, gps=None, day="20210930"):
    """A bag's captures as a phone folder: <stem>.jpg, <stem>.depth16, and <stem>.txt with the GPS."""
    from grape_yield_ros.bag.reader import FrameReader

    folder.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(FrameReader(bag)):
        stem = f"IMG_{day}_1524{10 + 2 * k:02d}000"
        (folder / f"{stem}.jpg").write_bytes(bytes(f.color_compressed))
        (folder / f"{stem}.depth16").write_bytes(_depth16(f.depth_m, f.confidence))
        if gps is not None:
            (folder / f"{stem}.txt").write_text(f"GPS: {gps[k][0]}, {gps[k][1]}, 20.0\n")


def test_phone_folder_calibrate_import_process_geojson(note10_board, tmp_path, caplog):
    """The documented sequence on generated captures: calibrate a board folder, import a field folder
    with it, process, map. The berries match `process` with the simulator's own calibration."""
    board_bag, truth = note10_board
    _to_folder(board_bag, tmp_path / "board_captures")
    (tmp_path / "board_captures" / "IMG_20210930_160000000.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    (tmp_path / "board_captures" / "IMG_20210930_160000000.depth16").write_bytes(b"\x00" * 100)
    caplog.set_level(logging.INFO)
    calib = tmp_path / "calib.yaml"
    cal, report = _calibrate(tmp_path / "board_captures", calib)
    assert "IMG_20210930_160000000" in caplog.text and report["poses"] == 6     # the bad capture named, skipped
    err = _errors(cal, truth["frames"][0]["calibration"])
    assert err["T_mm"] < 1.0 and err["R_deg"] < 0.2 and err["f_pct"] < 0.5, err
    assert report["intrinsics"] == "fitted"
    # a phone folder has no CameraInfo to keep
    assert main(["calibrate", str(tmp_path / "board_captures"), "-o", str(tmp_path / "x.yaml"),
                 "--intrinsics", "bag"]) == 2

    field = tmp_path / "field.mcap"
    _simulate(field, "note10", "field", 2, 3)              # seed 3: the same phone as the board bag
    gps = [(-36.98680, 174.80800), (-36.98690, 174.80810)]
    _to_folder(field, tmp_path / "field_captures", gps, day="20211001")
    imported = tmp_path / "imported.mcap"
    assert main(["import-note10", str(tmp_path / "field_captures"), "-o", str(imported),
                 "--calibration", str(calib)]) == 0
    out = tmp_path / "out"
    assert main(["process", str(imported), "-o", str(out), "--geojson", "--detector", "peaks", "--no-mcap"]) == 0
    geo = json.loads((out / "captures.geojson").read_text())
    assert [f["geometry"]["coordinates"][:2] for f in geo["features"]] == [[lon, lat] for lat, lon in gps]
    ref = tmp_path / "ref"
    assert main(["process", str(field), "-o", str(ref), "--detector", "peaks", "--no-mcap"]) == 0
    mine = [f["berry_count"] for f in json.loads((out / "summary.json").read_text())["frames"]]
    theirs = [f["berry_count"] for f in json.loads((ref / "summary.json").read_text())["frames"]]
    assert sum(mine) == pytest.approx(sum(theirs), rel=0.05) and sum(theirs) > 20
