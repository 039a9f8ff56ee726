"""Parameter file validation: every class of bad value is rejected with its key."""

from pathlib import Path

import pytest
import yaml

from pam_hybrid_control.config.params import (
    ALL_NODES,
    NODE_KEYS,
    PLANNER_NODE,
    PLANT_NODE,
    SCHEMA,
    ParameterError,
    apply_overrides,
    default_params_path,
    load_params,
    validate_section,
)

REPO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "pam_hybrid.yaml"


def write_config(tmp_path, edit):
    document = yaml.safe_load(REPO_CONFIG.read_text())
    edit(document)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def test_the_packaged_file_is_the_one_home_of_every_default():
    """Every parameter of the schema has exactly one default, in config/pam_hybrid.yaml:
    no node section repeats a name of the shared one, and the file holds nothing the
    schema does not know (load_params refuses unknown and missing names)."""
    assert default_params_path() == REPO_CONFIG
    p = load_params()
    for key in NODE_KEYS:
        assert set(p.section(key)) == set(SCHEMA[key]), key
        if key != ALL_NODES:
            assert not set(SCHEMA[key]) & set(SCHEMA[ALL_NODES]), key
    document = yaml.safe_load(REPO_CONFIG.read_text())
    assert set(document) == set(NODE_KEYS)


def test_the_planner_section_is_judged_against_the_shared_one():
    """No fallback control period: the horizon's whole-period check needs the model."""
    p = load_params()
    with pytest.raises(TypeError, match="model="):
        validate_section(PLANNER_NODE, p.planner)
    slow = {**p.model, "model.control_period": 0.007}
    with pytest.raises(ParameterError, match="task.horizon"):
        validate_section(PLANNER_NODE, p.planner, slow)
    assert validate_section(PLANNER_NODE, p.planner, p.model) == p.planner


def test_with_section_replaces_one_section_only():
    p = load_params()
    changed = p.with_section(PLANT_NODE, {**p.plant, "substeps": 8})
    assert changed.plant["substeps"] == 8 and p.plant["substeps"] != 8
    assert changed.model == p.model and changed.planner == p.planner


@pytest.mark.parametrize("section,key,value,needle", [
    (ALL_NODES, ["model", "mass"], -1.0, "model.mass"),                 # impossible value
    (ALL_NODES, ["model", "tau_fill"], 0.0, "model.tau_fill"),          # t_in <= 0
    (ALL_NODES, ["model", "inertia"], "heavy", "model.inertia"),        # wrong type
    (ALL_NODES, ["model", "friction"], float("nan"), "model.friction"),  # non-finite
    (ALL_NODES, ["model", "pressure_high_mpa"], 0.6, "model.pressure_high_mpa"),  # P_u <= P_l
    (ALL_NODES, ["model", "force_model"], "magic", "model.force_model"),
    (ALL_NODES, ["model", "force_low_coeffs"], [1.0, 2.0], "model.force_low_coeffs"),
    (PLANNER_NODE, ["task", "via_time"], 3.5, "task.via_time"),          # outside the horizon
    (PLANNER_NODE, ["task", "mode"], "speed", "task.mode"),
    (PLANNER_NODE, ["solver", "max_iterations"], 2.5, "solver.max_iterations"),
    (PLANNER_NODE, ["task", "horizon"], 3.001, "task.horizon"),          # not whole periods
    (PLANNER_NODE, ["solver", "starts", "torque"], ["guess"], "solver.starts.torque"),
    (ALL_NODES, ["model", "control_period"], 0.0005, "model.control_period"),  # < 1 ms
])
def test_bad_values_are_rejected_with_their_key(tmp_path, section, key, value, needle):
    def edit(document):
        node = document[section]["ros__parameters"]
        for part in key[:-1]:
            node = node[part]
        node[key[-1]] = value

    with pytest.raises(ParameterError, match=needle.replace(".", r"\.")):
        load_params(write_config(tmp_path, edit))


@pytest.mark.parametrize("overrides,names", [
    ({"task.horizon": 2.0}, ("task.via_time", "task.horizon")),
    ({"solver.burst_max_duration": 3.5}, ("solver.burst_max_duration", "task.horizon")),
    ({"model.control_period": 0.007}, ("task.horizon", "model.control_period")),
    ({"model.theta_upper": -0.7}, ("model.theta_upper", "model.theta_lower")),
])
def test_a_cross_check_names_both_parameters(overrides, names):
    with pytest.raises(ParameterError) as refused:
        apply_overrides(load_params(), overrides)
    assert all(name in str(refused.value) for name in names), str(refused.value)


def test_unknown_and_missing_keys(tmp_path):
    unknown = write_config(tmp_path, lambda d: d[ALL_NODES]["ros__parameters"]["model"]
                           .update(colour="red"))
    with pytest.raises(ParameterError, match="unknown parameter 'model.colour'"):
        load_params(unknown)
    missing = write_config(tmp_path, lambda d: d[ALL_NODES]["ros__parameters"]["model"]
                           .pop("inertia"))
    with pytest.raises(ParameterError, match="missing parameter 'model.inertia'"):
        load_params(missing)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ParameterError, match="cannot read"):
        load_params(tmp_path / "absent.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("/**: {ros__parameters: [unclosed")
    with pytest.raises(ParameterError, match="not valid YAML"):
        load_params(broken)


def test_overrides_are_validated():
    p = apply_overrides(load_params(), {"model.tau_motor_max": 10})
    assert p.model["model.tau_motor_max"] == 10.0
    with pytest.raises(ParameterError, match="unknown parameter 'model.nope'"):
        apply_overrides(load_params(), {"model.nope": 1})
    with pytest.raises(ParameterError, match="model.tau_motor_max"):
        apply_overrides(load_params(), {"model.tau_motor_max": float("inf")})
