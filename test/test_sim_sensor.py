"""Simulator sensor variants (sim/sensor.py): each effect does what the README table says,
the default sensor is the simulator as it was, and the truth never depends on the sensor."""

import json

import numpy as np
import pytest

from grape_yield_ros.errors import ParameterError
from grape_yield_ros.sim import scenes as S
from grape_yield_ros.sim.config import SimParams, make_calibration
from grape_yield_ros.sim.generate import simulate
from grape_yield_ros.sim.render import make_canvas, render_depth
from grape_yield_ros.sim.sensor import (HELD_OUT, RANDOM_RANGES, VARIANTS, SensorModel, random_sensor,
                                        sensor_variant)


@pytest.fixture(scope="module")
def scene():
    p = SimParams()
    cal = make_calibration("note10", np.random.default_rng([21, 1]))
    sc = S.build_field(np.random.default_rng(22), p, cal.color.fy, cal.color.height)
    cv = make_canvas(cal.depth, p.supersample)

    def render(sensor=None, noise=True, seed=1, profile_quantise=True):
        pp = p if noise else p.replace(noise=False)
        return render_depth(sc, cal.depth, pp, np.random.default_rng(seed), quantise_depth16=profile_quantise,
                            cv=cv, sensor=sensor)
    return dict(p=p, cal=cal, sc=sc, render=render, nb=len(sc.berries))


def _berry_px(dr, nb):
    ids = dr.sub_ids[1::2, 1::2]
    return (ids >= 0) & (ids < nb)


def test_default_sensor_is_the_simulator_as_it_was(scene):
    a, b = scene["render"](None), scene["render"](SensorModel())
    for k in ("depth_m", "confidence", "ir"):
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
    assert SensorModel().is_default and not sensor_variant("noise_high", "note10").is_default


def test_correlated_noise_is_correlated_with_the_same_per_pixel_std(scene):
    white = scene["render"](sensor_variant("noise_range_law", "note10"))
    corr = scene["render"](SensorModel(noise_ref_mm=1.5, noise_law="range", noise_corr_px=1.0))
    for dr, lo, hi in ((white, -0.1, 0.1), (corr, 0.65, 0.9)):
        e = (dr.depth_m - dr.depth_clean_m).astype(np.float64)
        ok = np.isfinite(e[:, :-1]) & np.isfinite(e[:, 1:])
        r1 = np.corrcoef(e[:, :-1][ok], e[:, 1:][ok])[0, 1]
        assert lo < r1 < hi, r1               # Gaussian correlation over 1 px: exp(-1/4) = 0.78 at lag 1
    ew = (white.depth_m - white.depth_clean_m)[np.isfinite(white.depth_m)]
    ec = (corr.depth_m - corr.depth_clean_m)[np.isfinite(corr.depth_m)]
    assert abs(np.std(ec) / np.std(ew) - 1.0) < 0.15


def test_noise_laws_and_levels(scene):
    lo = scene["render"](sensor_variant("noise_low", "note10"))
    hi = scene["render"](sensor_variant("noise_high", "note10"))
    m = np.isfinite(lo.depth_m) & np.isfinite(hi.depth_m)
    assert np.median(hi.noise_std_m[m]) / np.median(lo.noise_std_m[m]) == pytest.approx(6.0, rel=0.01)
    rl = scene["render"](sensor_variant("noise_range_law", "note10"))
    z = rl.depth_clean_m
    ok = np.isfinite(z) & (z > 0.2) & (z < 1.0)
    # range law: std / range^2 is one constant whatever the amplitude
    k = rl.noise_std_m[ok] / z[ok] ** 2
    assert np.std(k) / np.mean(k) < 0.1


def test_vendor_smoothing_lowers_the_noise_and_removes_flying_pixels(scene):
    raw = scene["render"](SensorModel(noise_ref_mm=2.0))
    sm = scene["render"](SensorModel(noise_ref_mm=2.0, smoothing="vendor"))
    both = np.isfinite(raw.depth_m) & np.isfinite(sm.depth_m) & _berry_px(raw, scene["nb"])
    e_raw = np.std((raw.depth_m - raw.depth_clean_m)[both])
    e_sm = np.std((sm.depth_m - sm.depth_clean_m)[both])
    assert e_sm < 0.7 * e_raw
    assert np.count_nonzero(np.isfinite(sm.depth_m)) < np.count_nonzero(np.isfinite(raw.depth_m))


def test_scattering_bias_shapes_and_age(scene):
    clean = {}
    for name, s in (("gauss", SensorModel(bias_radii=0.4)), ("rim", SensorModel(bias_shape="rim", bias_radii=0.4)),
                    ("aged", SensorModel(bias_radii=0.4, age=0.6))):
        clean[name] = scene["render"](s, noise=False).depth_clean_m
    none = scene["render"](SensorModel(bias_radii=0.0), noise=False).depth_clean_m
    bp = _berry_px(scene["render"](None, noise=False), scene["nb"])
    for name in clean:
        bias = (clean[name] - none)[bp & np.isfinite(none) & np.isfinite(clean[name])]
        assert np.median(bias) > 0.2e-3, name            # every berry reads long, more at the rim
    # the aged profile is flatter: more of its bias is at the apex than the fresh one's
    bg = (clean["gauss"] - none)[bp]
    ba = (clean["aged"] - none)[bp]
    assert np.nanpercentile(ba, 10) > 2 * np.nanpercentile(bg, 10)


def test_ir_scatter_keeps_each_berrys_light_and_flattens_its_dome(scene):
    a = scene["render"](None, noise=False)
    b = scene["render"](SensorModel(ir_scatter=0.6, ir_scatter_radii=0.8), noise=False)
    ids = a.sub_ids[1::2, 1::2]
    big = np.bincount(ids[(ids >= 0) & (ids < scene["nb"])]).argmax()
    m = ids == big
    assert b.amplitude[m].sum() == pytest.approx(a.amplitude[m].sum(), rel=1e-3)
    assert np.std(b.amplitude[m]) < 0.8 * np.std(a.amplitude[m])
    assert np.array_equal(a.amplitude[~((ids >= 0) & (ids < scene["nb"]))],
                          b.amplitude[~((ids >= 0) & (ids < scene["nb"]))])


def test_saturation_clips_the_ir_and_drops_its_depth(scene):
    s = SensorModel(saturation_m=0.25)
    dr = scene["render"](s)
    ref = scene["render"](None)
    assert dr.ir.max() < ref.ir.max()
    assert np.count_nonzero(np.isfinite(dr.depth_m)) < np.count_nonzero(np.isfinite(ref.depth_m))


def test_confidence_mapping(scene):
    dr = scene["render"](SensorModel(conf_gain=0.8, conf_offset=-0.05, conf_levels=4))
    assert set(np.unique(np.round(dr.confidence * 3, 6))) <= {0.0, 1.0, 2.0, 3.0}


def test_random_sensors_lie_in_the_documented_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = random_sensor(rng, "azure_kinect")
        for k in ("noise_ref_mm", "noise_corr_px", "bias_radii", "age", "multipath_mm", "ir_scatter",
                  "ir_scatter_radii", "conf_gain", "conf_offset", "ir_gain"):
            lo, hi = RANDOM_RANGES[k]
            assert lo <= getattr(s, k) <= hi, k
        assert s.conf_levels in RANDOM_RANGES["conf_levels"]
    assert set(HELD_OUT) <= set(VARIANTS)


def test_the_truth_does_not_depend_on_the_sensor(tmp_path):
    a = simulate("azure_kinect", "field", 2, 7, tmp_path / "a.mcap", shade_color=False)
    b = simulate("azure_kinect", "field", 2, 7, tmp_path / "b.mcap", shade_color=False,
                 sensor_variant="held_out_aged_translucent")
    c = simulate("azure_kinect", "field", 2, 7, tmp_path / "c.mcap", shade_color=False, randomize_sensor=True)
    berries = lambda t: [f["berries"] for f in t["frames"]]  # noqa: E731
    assert berries(a) == berries(b) == berries(c)
    assert b["frames"][0]["sensor"]["name"] == "held_out_aged_translucent"
    assert c["frames"][0]["sensor"] != c["frames"][1]["sensor"]
    assert json.loads((tmp_path / "c.truth.json").read_text())["sensor_variant"] == "random"
    with pytest.raises(ParameterError):
        simulate("note10", "field", 1, 1, tmp_path / "d.mcap", sensor_variant="no_such_sensor")
