"""The Azure Kinect end to end: both depth modes through ``process``, and the driver's own
registration (``depth_to_rgb``) as a check on the calibration in use."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from grape_yield_ros.cli import main
from grape_yield_ros.sim.generate import simulate


@pytest.mark.parametrize("mode, depth_encoding, color_encoding",
                         [("NFOV_UNBINNED", "16UC1", "bgra8"), ("WFOV_2X2BINNED", "32FC1", "jpeg")])
def test_process_finds_the_berries_in_either_depth_mode(tmp_path, mode, depth_encoding, color_encoding):
    # the depth stage and the colour sizing work from the frame's own scale (pixels per berry from
    # f / z), so the same defaults hold in the wide mode at half the pixels per degree
    bag = tmp_path / f"{mode}.mcap"
    simulate("azure_kinect", "field", 2, 31, bag, depth_mode=mode, depth_encoding=depth_encoding,
             color_encoding=color_encoding)
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--no-mcap"]) == 0
    assert main(["evaluate", str(out), str(tmp_path / f"{mode}.truth.json"), "--json", str(tmp_path / "e.json")]) == 0
    ev = json.loads((tmp_path / "e.json").read_text())["total"]
    assert ev["tp"] >= 40, ev
    assert ev["precision"] >= 0.9 and ev["recall"] >= 0.7, ev
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bags"][0]["profile"] == "azure_kinect" and "driver_registration" not in summary


def test_driver_registration_checks_the_calibration(tmp_path, caplog):
    # the driver's depth_to_rgb (its factory calibration) agrees with the bag's own calibration; a
    # calibration YAML 5 mm off along x is reported as disagreeing, with a warning, and the
    # driver's rgb_to_depth colour is read past
    from grape_yield_ros.bag.reader import FrameReader

    bag = tmp_path / "a.mcap"
    simulate("azure_kinect", "field", 2, 32, bag, driver_registered=True, shade_color=False)
    reader = FrameReader(bag)
    frames = list(reader)
    assert all(f.extras["depth_to_rgb"].shape == (720, 1280) for f in frames)
    assert reader.stats["depth_to_rgb_messages"] == 2 and "rgb_to_depth_messages" not in reader.stats
    cal = reader.calibration
    dataclasses.replace(cal, T=cal.T + np.array([0.005, 0.0, 0.0])).to_yaml(tmp_path / "off.yaml")
    got = {}
    for name, extra in (("own", []), ("off", ["--calibration", str(tmp_path / "off.yaml")])):
        out = tmp_path / name
        caplog.clear()
        assert main(["process", str(bag), "-o", str(out), "--detector", "peaks", "--sizing", "prior",
                     "--no-mcap"] + extra) == 0
        got[name] = (json.loads((out / "summary.json").read_text()), caplog.text)
    own, off = got["own"][0], got["off"][0]
    assert own["driver_registration"]["calibration"] == "agrees"
    assert all(f["driver_registration"]["pixels"] > 50_000 for f in own["frames"])
    assert own["driver_registration"]["in_front_share_median"] < 0.005
    assert off["driver_registration"] == {**off["driver_registration"], "calibration": "disagrees",
                                          "frames_disagreeing": 2}
    assert "disagrees with the driver's depth_to_rgb" in got["off"][1]
    assert "disagrees" not in got["own"][1]


def test_live_ingest_leaves_the_driver_registration_alone():
    # a live node would pay for colour-sized depth images it does not use, and wait for a topic
    # most drivers do not publish
    from grape_yield_ros.messages.assembler import FrameAssembler
    from grape_yield_ros.messages.profiles import AZURE_KINECT

    assert AZURE_KINECT.depth_to_rgb not in FrameAssembler(AZURE_KINECT).topics
    assert AZURE_KINECT.depth_to_rgb in FrameAssembler(AZURE_KINECT, driver_registered=True).topics
