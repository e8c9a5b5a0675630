"""``grape-yield import-note10``: phone capture folder -> note10 bag."""

from __future__ import annotations

import os

import numpy as np
import pytest

from grape_yield_ros.bag.reader import FrameReader
from grape_yield_ros.cli import main
from grape_yield_ros.commands.import_note10 import parse_txt, stamp_from_stem
from grape_yield_ros.core import units
from grape_yield_ros.core.image import encode_jpeg
from grape_yield_ros.core.types import Calibration, CameraModel

CW, CH = 400, 300  # a small "full-resolution" colour image keeps the test fast


def _calibration():
    return Calibration(CameraModel(CW, CH, [[380.0, 0, 199.5], [0, 381.0, 150.5], [0, 0, 1]],
                                   [0.1, -0.05, 0.001, 0.0005, 0.01, 0.0, 0.0, 0.0], "rational_polynomial"),
                       CameraModel(640, 480, [[490.0, 0, 319.5], [0, 491.0, 239.5], [0, 0, 1]]),
                       np.eye(3), [0.011, 0.0, 0.0])


def _capture(folder, stem, rng, txt=None):
    mm = rng.integers(150, 3000, (480, 640)).astype(np.uint16)
    mm[rng.random(mm.shape) < 0.05] = 0
    code = rng.integers(0, 8, mm.shape).astype(np.uint16)
    raw = (code << 13) | mm
    (folder / f"{stem}.depth16").write_bytes(raw.astype("<u2").tobytes())
    import cv2

    img = cv2.GaussianBlur(rng.integers(0, 255, (CH, CW, 3), dtype=np.uint8), (5, 5), 1.0)
    jpeg = encode_jpeg(img, 90)
    (folder / f"{stem}.jpg").write_bytes(jpeg)
    if txt is not None:
        (folder / f"{stem}.txt").write_text(txt)
    return raw, jpeg


def test_import_folder_round_trip(tmp_path):
    rng = np.random.default_rng(31)
    folder = tmp_path / "phone"
    folder.mkdir()
    caps = {
        "IMG_20210930_152419432": _capture(folder, "IMG_20210930_152419432", rng,
                                           "GPS: -36.8485, 174.7633, 35.5\nAccelerometer = 0.12 9.79 -0.3\n"),
        "IMG_20210930_152425007": _capture(folder, "IMG_20210930_152425007", rng,
                                           "# phone log\nlat -36.8486\nlon 174.7634\nacc x=0.1 y=9.8 z=0.2\n"
                                           "battery: 81%\n"),
        "bunch_a": _capture(folder, "bunch_a", rng),  # no time in the name: the file time is used
    }
    os.utime(folder / "bunch_a.jpg", ns=(1_700_000_000_123_456_789, 1_700_000_000_123_456_789))
    (folder / "orphan.jpg").write_bytes(caps["bunch_a"][1])  # no depth16: skipped
    calib = tmp_path / "calib.yaml"
    _calibration().to_yaml(calib)
    out = tmp_path / "phone.mcap"
    assert main(["import-note10", str(folder), "-o", str(out), "--calibration", str(calib)]) == 0

    r = FrameReader(out)
    assert r.profile == "note10"
    frames = list(r)
    assert len(frames) == 3
    order = ["IMG_20210930_152419432", "IMG_20210930_152425007", "bunch_a"]
    stamps = [1_633_015_459_432_000_000, 1_633_015_465_007_000_000, 1_700_000_000_123_456_789]
    for f, stem, s in zip(frames, order, stamps):
        raw, jpeg = caps[stem]
        assert f.stamp_ns == s and f.color_stamp_ns == s
        assert f.color_compressed == jpeg
        np.testing.assert_array_equal(units.depth_m_to_mm_u16(f.depth_m), raw & 0x1FFF)
        _, conf = units.decode_depth16(raw)
        np.testing.assert_array_equal(units.confidence_to_mono8(f.confidence), units.confidence_to_mono8(conf))
        # DEPTH16 code 0 means confidence 1.0, code 1 means 0
        assert np.all(f.confidence[(raw >> 13) == 0] == 1.0) and np.all(f.confidence[(raw >> 13) == 1] == 0.0)
    assert frames[0].extras["fix"]["latitude"] == -36.8485 and frames[0].extras["fix"]["altitude"] == 35.5
    assert frames[0].extras["imu"]["linear_acceleration"] == (0.12, 9.79, -0.3)
    assert frames[1].extras["fix"]["longitude"] == 174.7634 and frames[1].extras["fix"]["altitude"] == 0.0
    assert frames[1].extras["imu"]["linear_acceleration"] == (0.1, 9.8, 0.2)
    cal = r.calibration
    ref = _calibration()
    np.testing.assert_array_equal(cal.color.K, ref.color.K)
    np.testing.assert_array_equal(cal.color.D, ref.color.D)
    assert cal.color.model == "rational_polynomial"
    np.testing.assert_allclose(cal.T, ref.T, atol=1e-15)


def test_calibration_is_required_and_checked(tmp_path, capsys):
    rng = np.random.default_rng(32)
    folder = tmp_path / "phone"
    folder.mkdir()
    _capture(folder, "IMG_20210930_152419432", rng)
    with pytest.raises(SystemExit) as e:
        main(["import-note10", str(folder), "-o", str(tmp_path / "x.mcap")])
    assert e.value.code == 2 and "--calibration" in capsys.readouterr().err
    wrong = Calibration(CameraModel(4032, 3024, np.diag([3000.0, 3000, 1])), _calibration().depth)
    calib = tmp_path / "wrong.yaml"
    wrong.to_yaml(calib)
    assert main(["import-note10", str(folder), "-o", str(tmp_path / "x.mcap"), "--calibration", str(calib)]) == 2
    assert not (tmp_path / "x.mcap").exists()  # atomic: nothing half-written


def test_bad_captures_are_named_and_the_rest_goes_on(tmp_path, caplog):
    # a short DEPTH16 file, a JPEG that does not decode, a .txt without a GPS line: each named in a
    # warning; the readable captures are written (the one without GPS with no position)
    rng = np.random.default_rng(33)
    folder = tmp_path / "phone"
    folder.mkdir()
    stems = [f"IMG_20210930_15{24 + k}10000" for k in range(4)]     # a minute apart
    _capture(folder, stems[0], rng, "GPS: -36.8485, 174.7633, 35.5\n")
    _capture(folder, stems[1], rng, "Accelerometer = 0.12 9.79 -0.3\n")           # no GPS line
    _capture(folder, stems[2], rng, "GPS: -36.8485, 174.7633, 35.5\n")
    (folder / f"{stems[2]}.depth16").write_bytes(b"\x00" * 1000)                    # short
    _, jpeg = _capture(folder, stems[3], rng, "GPS: -36.8485, 174.7633, 35.5\n")
    (folder / f"{stems[3]}.jpg").write_bytes(jpeg[:2] + bytes(rng.integers(0, 256, len(jpeg) - 2, np.uint8)))
    calib = tmp_path / "calib.yaml"
    _calibration().to_yaml(calib)
    out = tmp_path / "x.mcap"
    assert main(["import-note10", str(folder), "-o", str(out), "--calibration", str(calib)]) == 0
    log = caplog.text
    assert f"{stems[2]}.depth16" in log and "1000 bytes" in log
    assert f"{stems[3]}.jpg" in log
    assert f"no GPS line in {folder / stems[1]}.txt" in log
    frames = list(FrameReader(out))
    assert len(frames) == 2 and [("fix" in f.extras) for f in frames] == [True, False]
    # nothing readable at all: refused, and no bag is left
    for s in stems[:2]:
        (folder / f"{s}.depth16").write_bytes(b"\x00" * 10)
    assert main(["import-note10", str(folder), "-o", str(tmp_path / "y.mcap"), "--calibration", str(calib)]) == 2
    assert not (tmp_path / "y.mcap").exists()


def test_parsers():
    assert stamp_from_stem("IMG_20210930_152419432") == 1_633_015_459_432_000_000
    assert stamp_from_stem("20210930-152419") == 1_633_015_459_000_000_000
    assert stamp_from_stem("IMG_20210930_152419432", utc_offset_hours=13) == 1_633_015_459_432_000_000 - 13 * 3600 * 10**9
    assert stamp_from_stem("bunch_a") is None and stamp_from_stem("IMG_20211340_999999") is None
    assert parse_txt("gps 1.5 2.5") == {"gps": (1.5, 2.5, 0.0)}
    assert parse_txt("Latitude: 10\nLongitude: 20\nAltitude: 30\ngyro: 0.1, 0.2, 0.3") == {
        "gps": (10.0, 20.0, 30.0), "gyro": (0.1, 0.2, 0.3)}
    assert parse_txt("accel: 1 2\ngps: 95 10\nnonsense\n") == {}  # too few numbers, out of range: ignored
