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
    check_value,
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


@pytest.mark.parametrize("value,expected", [
    ("1e-6", 1e-6), ("1E-6", 1e-6), ("+2.5e3", 2500.0), (".5", 0.5), ("-3.", -3.0),
    ("3", 3.0), (3, 3.0), (-2, -2.0), (1.0e-6, 1e-6),
])
def test_a_float_parameter_takes_any_number_spelling(value, expected):
    """YAML 1.2 and rcl spell 1e-6 without a dot; PyYAML (YAML 1.1) and so `ros2 param
    set` read it as a string. Whatever the spelling, the value is a float."""
    spec = SCHEMA[PLANNER_NODE]["task.via_theta"]
    got = check_value("task.via_theta", value, spec)
    assert got == expected and type(got) is float


@pytest.mark.parametrize("value,needle", [
    ("abc", "expected a number"), ("1_000", "expected a number"), ("0x10", "expected a number"),
    (" 1", "expected a number"), ("nan", "expected a number"), (True, "expected a number"),
    (None, "expected a number"), ("1e400", "not finite"), (10 ** 400, "not finite"),
])
def test_what_is_not_a_finite_number_is_refused_by_name(value, needle):
    with pytest.raises(ParameterError, match=rf"parameter 'task\.via_theta': .*{needle}"):
        check_value("task.via_theta", value, SCHEMA[PLANNER_NODE]["task.via_theta"])


def test_integers_and_lists_keep_their_own_rules():
    assert check_value("substeps", 4, SCHEMA[PLANT_NODE]["substeps"]) == 4
    for text in ("4", 4.0):
        with pytest.raises(ParameterError, match="expected an integer"):
            check_value("substeps", text, SCHEMA[PLANT_NODE]["substeps"])
    widths = SCHEMA[PLANNER_NODE]["solver.continuation_widths"]
    assert check_value("w", [300, "1e1", 3.0], widths) == [300.0, 10.0, 3.0]
    assert check_value("w", "[3e2, 0.5]", widths) == [300.0, 0.5]  # as rclpy leaves it
    with pytest.raises(ParameterError, match="'w'"):
        check_value("w", "[3e2, x]", widths)


def test_a_params_file_may_spell_floats_as_yaml_1_2_does(tmp_path):
    text = REPO_CONFIG.read_text().replace("tolerance: 1.0e-7", "tolerance: 1e-7") \
        .replace("horizon: 3.0", "horizon: 3")
    assert "tolerance: 1e-7" in text and "horizon: 3 " in text
    path = tmp_path / "spelled.yaml"
    path.write_text(text)
    p = load_params(path)
    assert p.planner["solver.tolerance"] == 1e-7 and p.planner["task.horizon"] == 3.0
    assert type(p.planner["task.horizon"]) is float
