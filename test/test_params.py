"""The parameter schema: defaults, validation, params-file round trip, shipped config files."""

from pathlib import Path

import pytest

from grape_yield_ros.core.params import (SECTIONS, PipelineParams, all_specs, dump_params_file,
                                         load_params_file)
from grape_yield_ros.errors import ParameterError

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_every_parameter_has_description_and_valid_default():
    specs = all_specs()
    assert len(specs) >= 5
    for name, spec in specs.items():
        assert spec.description.strip(), name
        assert spec.coerce(spec.default) == spec.default, name
    assert len({c.SECTION for c in SECTIONS}) == len(SECTIONS)


def test_paper_defaults():
    p = PipelineParams.defaults()
    assert p.depth_filter.confidence_threshold == 0.5
    assert p.ingest.pair_tolerance_ms == 20.0


@pytest.mark.parametrize("name,value", [
    ("depth_filter.confidence_threshold", 1.5),
    ("depth_filter.confidence_threshold", "high"),
    ("depth_filter.confidence_threshold", float("nan")),
    ("registration.apply_distortion", 1),
    ("registration.reverse_search_px", 2.5),
    ("no_such.parameter", 1),
])
def test_bad_value_refused_naming_parameter_value_and_range(name, value):
    with pytest.raises(ParameterError) as ei:
        PipelineParams.defaults().replace(**{name: value})
    msg = str(ei.value)
    assert name in msg and repr(value) in msg


def test_int_accepted_for_float_and_range_message():
    p = PipelineParams.defaults().replace(**{"depth_filter.confidence_threshold": 1})
    assert p.depth_filter.confidence_threshold == 1.0 and isinstance(p.depth_filter.confidence_threshold, float)
    with pytest.raises(ParameterError, match=r"\[0.0, 1.0\]"):
        PipelineParams.defaults().replace(**{"depth_filter.confidence_threshold": -0.1})


def test_params_file_round_trip(tmp_path):
    p = PipelineParams.defaults().replace(**{"depth_filter.confidence_threshold": 0.7,
                                             "ingest.pair_tolerance_ms": 5.0})
    f = tmp_path / "p.yaml"
    f.write_text(dump_params_file(p))
    assert load_params_file(f).to_flat() == p.to_flat()


def test_params_file_node_section_overrides_wildcard(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    depth_filter:\n      confidence_threshold: 0.6\n"
                 "peaks_node:\n  ros__parameters:\n    depth_filter.confidence_threshold: 0.8\n"
                 "    use_sim_time: false\n")
    assert load_params_file(f).depth_filter.confidence_threshold == 0.6
    assert load_params_file(f, node_name="peaks_node").depth_filter.confidence_threshold == 0.8


def test_params_file_bad_value_names_file_entry(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    depth_filter:\n      confidence_threshold: 3\n")
    with pytest.raises(ParameterError, match="depth_filter.confidence_threshold"):
        load_params_file(f)


@pytest.mark.parametrize("profile", ["note10", "azure_kinect"])
def test_shipped_profile_configs_are_complete_and_valid(profile):
    f = CONFIG / f"{profile}.yaml"
    p = load_params_file(f)
    import yaml

    flat = {}
    from grape_yield_ros.core.params import flatten

    for entry in yaml.safe_load(f.read_text()).values():
        flat.update(flatten(entry["ros__parameters"]))
    missing = set(all_specs()) - set(flat)
    assert not missing, f"{f.name} lacks {sorted(missing)}"
    assert p.to_flat().keys() == all_specs().keys()
