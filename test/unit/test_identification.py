"""Model identification without ROS: the simulation of a record against the plant, the
record format, the fit on synthetic noisy records (known parameters recovered, an
unexcited parameter flagged), the excitation's safety, the planner params file."""

import math

import numpy as np
import pytest
import yaml

from pam_hybrid_control.config.params import ParameterError, apply_overrides, load_params
from pam_hybrid_control.identification.excitation import (
    ExcitationDesign,
    ExcitationError,
    design_excitation,
)
from pam_hybrid_control.identification.fit import FitOptions, identify
from pam_hybrid_control.identification.parameters import FITTABLE, check_fit_names
from pam_hybrid_control.identification.planner_file import (
    PLANNER_KEY,
    planner_params_text,
    read_planner_overlay,
    with_planner_overlays,
)
from pam_hybrid_control.identification.records import (
    RecordError,
    load_record,
    record_from_arrays,
)
from pam_hybrid_control.identification.simulate import Integration, simulate
from pam_hybrid_control.model.arm import arm_model_from_params, threshold_pressure
from pam_hybrid_sim.plant import Plant
from pam_hybrid_testing.identification_records import run_plant, throw_like, write_record

BASE = load_params()
ARM = arm_model_from_params(BASE.model_dict())
INTEGRATION = Integration.from_params(BASE)
PERIOD = INTEGRATION.period
REST = np.zeros(3)
ALL = tuple(FITTABLE)
# A plant that differs from the model in every parameter identification fits.
MISMATCH = {"mismatch.preset": "custom", "mismatch.inertia_scale": 1.15,
            "mismatch.friction_scale": 1.3, "mismatch.force_scale": 0.92,
            "mismatch.static_friction": 0.05, "mismatch.pressure_noise_pa": 2000.0}
TRUTH = {"inertia": 0.272 * 1.15, "friction": 0.169 * 1.3, "force_scale": 0.92,
         "tau_fill": 0.08, "tau_vent": 0.4, "coulomb_friction": 0.05}
# The same without the Coulomb friction, for the default fit (which does not fit it).
VISCOUS = {**MISMATCH, "mismatch.static_friction": 0.0}


@pytest.fixture(scope="module")
def excitation():
    return design_excitation(ARM, INTEGRATION, REST)


# ----------------------------------------------------------------------------- simulation

def test_simulation_of_the_applied_commands_is_the_plants_physics():
    commands = throw_like(PERIOD)
    commands[100:160, 1] = 5.0  # beyond the motor's limit: the plant clips it
    commands[:200, 0] = 0.9  # beyond the valve's limit
    plant_arm_overrides = {k: v for k, v in MISMATCH.items() if k != "mismatch.pressure_noise_pa"}
    measured, _ = run_plant(BASE, plant_arm_overrides, commands)
    truth = ARM._replace(**TRUTH)
    simulated = simulate(truth, INTEGRATION, INTEGRATION.clip(commands), REST)
    np.testing.assert_allclose(simulated, measured, atol=1e-12)
    # The hard stops act as the plant's do: a motor pinning the arm down stays at the stop.
    down = np.zeros((300, 2))
    down[:, 1] = -2.0
    strong = ARM._replace(gravity_torque=0.0)  # nothing but the motor: it reaches the stop
    states = simulate(strong, INTEGRATION, down, REST)
    assert states[-1, 0] == pytest.approx(INTEGRATION.lower)
    assert INTEGRATION.lower == pytest.approx(BASE.model["model.theta_lower"]
                                              - BASE.model["model.stop_margin"])


# -------------------------------------------------------------------------------- records

def test_a_monitor_record_loads_as_the_applied_commands_and_measured_states(tmp_path):
    commands = throw_like(PERIOD, 200)
    states, tau_p = run_plant(BASE, MISMATCH, commands)
    record = load_record(write_record(tmp_path / "rec", BASE, commands, states, tau_p, drop={50}))
    assert record.horizon == 200 and record.period == pytest.approx(INTEGRATION.period)
    np.testing.assert_allclose(record.commands, commands)
    np.testing.assert_allclose(record.theta[:50], states[:50, 0])
    assert math.isnan(record.theta[50]) and math.isnan(record.pressure[50])
    np.testing.assert_allclose(record.pressure[51:], states[51:, 2])
    np.testing.assert_allclose(record.tau_p[:50], tau_p[:50], atol=1e-9)
    assert record.mode == "pressure" and record.execution == "feedforward"


def test_a_record_the_plant_intervened_in_unseen_is_refused(tmp_path):
    commands = throw_like(PERIOD, 100)
    states, tau_p = run_plant(BASE, {}, commands)
    folder = write_record(tmp_path / "rec", BASE, commands, states, tau_p, {"command_timeouts": 1})
    with pytest.raises(RecordError, match="timed out"):
        load_record(folder)
    late = write_record(tmp_path / "late", BASE, commands, states, tau_p, {"late_commands": 3})
    with pytest.raises(RecordError, match="later ticks than their stamps"):
        load_record(late)
    lost = write_record(tmp_path / "lost", BASE, commands, states, tau_p, {"motor_commands": 60})
    with pytest.raises(RecordError, match="saw 60 of the 100 motor commands"):
        load_record(lost)
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "tracking.csv").write_text("k,t_s\n0,0.0\n1,0.004\n")
    with pytest.raises(RecordError, match="no column 'theta_measured_rad'"):
        load_record(tmp_path / "bare")
    with pytest.raises(RecordError, match="cannot read"):
        load_record(tmp_path / "nothing")


# ------------------------------------------------------------------------------------ fit

@pytest.fixture(scope="module")
def excitation_record(excitation):
    states, tau_p = run_plant(BASE, MISMATCH, excitation.commands, seed=4)
    return record_from_arrays("excitation", INTEGRATION.period, states, excitation.commands,
                              tau_p)


def test_the_fit_recovers_a_known_plant_from_a_noisy_excitation(excitation_record):
    result = identify([excitation_record], ARM, INTEGRATION, ALL, validate=False)
    for name, truth in TRUTH.items():
        e = result.estimates[name]
        assert e.excited and e.warning is None, name
        assert e.value == pytest.approx(truth, rel=0.01, abs=1e-3), name
        assert e.ci95[0] <= e.value <= e.ci95[1]
        assert e.current == pytest.approx(getattr(ARM, name))
    assert result.estimates["inertia"].change == pytest.approx(0.15, abs=0.01)
    assert not result.warnings
    # The fitted model predicts the whole record open loop; the current one does not.
    before, after = result.residuals["before"], result.residuals["after"]
    assert after["open_loop_mean_abs_error_theta_rad"] < 1e-3 < \
        before["open_loop_mean_abs_error_theta_rad"]
    # What is left on the pressure is the sensor's 2 kPa of noise.
    assert after["pressure_mpa"] == pytest.approx(0.002, rel=0.15)
    assert result.parameters()["model.force_scale"]["value"] == pytest.approx(0.92, rel=0.01)


def test_a_parameter_the_records_do_not_excite_is_flagged_and_kept():
    """A throw whose muscle never vents inside the horizon says nothing of the vent
    time: a wide interval, the current value kept, a warning naming the excitation."""
    states, tau_p = run_plant(BASE, VISCOUS, throw_like(PERIOD), seed=1)
    record = record_from_arrays("throw", INTEGRATION.period, states, throw_like(PERIOD), tau_p)
    vented = ARM._replace(tau_vent=0.55)  # a current model that is wrong about it
    result = identify([record], vented, INTEGRATION, validate=False)
    vent = result.estimates["tau_vent"]
    assert not vent.excited and vent.value == 0.55
    assert vent.ci95[1] > 1.5 * vent.ci95[0]  # wide (here: unbounded)
    assert "model.tau_vent is not excited" in vent.warning and "vents" in vent.warning
    assert result.warnings == [vent.warning]
    assert result.after.tau_vent == 0.55
    for name in ("inertia", "friction", "force_scale", "tau_fill"):  # the others still fit
        assert result.estimates[name].excited
        assert result.estimates[name].value == pytest.approx(TRUTH[name], rel=0.02), name


def test_the_held_out_check_predicts_each_record_from_the_others(excitation_record):
    states, tau_p = run_plant(BASE, MISMATCH, throw_like(PERIOD), seed=2)
    throw = record_from_arrays("throw", INTEGRATION.period, states, throw_like(PERIOD), tau_p)
    result = identify([excitation_record, throw], ARM, INTEGRATION, ALL,
                      options=FitOptions(segment=0.25))
    folds = result.validation["folds"]
    assert [f["held_out"] for f in folds] == ["excitation", "throw"]
    assert folds[1]["fitted_on"] == ["excitation"]
    for fold in folds:
        before = fold["before"]["open_loop_mean_abs_error_theta_rad"]
        after = fold["after"]["open_loop_mean_abs_error_theta_rad"]
        assert after < 0.1 * before
    # The throw alone cannot pin the vent time: in the fold fitted on it, it is kept.
    assert folds[0]["parameters"]["model.tau_vent"] == ARM.tau_vent


def test_bad_fit_requests_are_refused():
    with pytest.raises(ValueError, match="unknown parameter 'mass'"):
        check_fit_names(["inertia", "mass"])
    assert check_fit_names(["tau_vent", "inertia", "inertia"]) == ("inertia", "tau_vent")
    with pytest.raises(ValueError, match="no records"):
        identify([], ARM, INTEGRATION)
    with pytest.raises(ValueError, match="--segment"):
        identify([record_from_arrays("r", 0.004, np.zeros((3, 3)), np.zeros((2, 2)))], ARM,
                 INTEGRATION, options=FitOptions(segment=0.0))
    other_period = record_from_arrays("r", 0.002, np.zeros((3, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="period"):
        identify([other_period], ARM, INTEGRATION)


# ----------------------------------------------------------------------------- excitation

def test_the_excitation_stays_safe_and_keeps_the_valve_steps_below_the_threshold(excitation):
    lower, upper = ARM.theta_lower, ARM.theta_upper
    assert lower < excitation.worst_theta[0] and excitation.worst_theta[1] < upper
    assert np.all(np.abs(excitation.commands[:, 1]) <= INTEGRATION.tau_max)
    assert np.all((excitation.commands[:, 0] >= 0) & (excitation.commands[:, 0] <= 0.8))
    # The valve steps (before the pulses) never reach the muscle's threshold: they move
    # nothing; the pulses do go over it.
    threshold = min(threshold_pressure(float(a), ARM) for a in np.linspace(lower, upper, 45))
    steps = int(round(2.2 / INTEGRATION.period))
    assert excitation.predicted[:steps, 2].max() < threshold
    assert excitation.commands[steps:, 0].max() > threshold
    # On the mismatched plant the arm stays inside the range too.
    states, _ = run_plant(BASE, MISMATCH, excitation.commands)
    assert lower < states[:, 0].min() and states[:, 0].max() < upper


def test_an_excitation_that_cannot_be_made_safe_is_refused():
    narrow = ARM._replace(theta_lower=-0.05, theta_upper=0.05)
    with pytest.raises(ExcitationError, match="no safe"):
        design_excitation(narrow, INTEGRATION, REST, ExcitationDesign(torque_fraction=1.0))
    with pytest.raises(ValueError, match="--pulses"):
        design_excitation(ARM, INTEGRATION, REST, ExcitationDesign(pulses=-1))


# --------------------------------------------------------------------- planner params file

def test_the_planner_params_file_gives_the_planner_the_fitted_model_only(tmp_path):
    path = tmp_path / "fitted.yaml"
    path.write_text(planner_params_text({"model.inertia": 0.3, "model.tau_fill": 0.09},
                                        ["fitted", "for the planner"]))
    document = yaml.safe_load(path.read_text())
    assert list(document) == [PLANNER_KEY] == ["/**/pam_planner"]
    assert document[PLANNER_KEY]["ros__parameters"] == {"model": {"inertia": 0.3,
                                                                  "tau_fill": 0.09}}
    assert path.read_text().startswith("# fitted\n# for the planner\n")
    assert read_planner_overlay(path) == {"model.inertia": 0.3, "model.tau_fill": 0.09}
    planner = with_planner_overlays(BASE, [path])
    assert planner.model["model.inertia"] == 0.3 and BASE.model["model.inertia"] == 0.272
    # Later files win; a plant parameter or a bad value is refused, naming the file.
    raised = tmp_path / "tolerance.yaml"
    raised.write_text(planner_params_text({"task.tolerance_theta": 0.2, "model.inertia": 0.31}))
    both = with_planner_overlays(BASE, [path, raised])
    assert both.model["model.inertia"] == 0.31 and both.planner["task.tolerance_theta"] == 0.2
    plant_key = tmp_path / "plant.yaml"
    plant_key.write_text(planner_params_text({"seed": 3}))
    with pytest.raises(ParameterError, match="'seed' is not a parameter of pam_planner"):
        read_planner_overlay(plant_key)
    bad = tmp_path / "bad.yaml"
    bad.write_text(planner_params_text({"model.inertia": -1.0}))
    with pytest.raises(ParameterError, match="bad.yaml"):
        with_planner_overlays(BASE, [bad])
    other = tmp_path / "monitor.yaml"
    other.write_text(yaml.safe_dump({"pam_monitor": {"ros__parameters": {"record_dir": "x"}}}))
    with pytest.raises(ParameterError, match="no section for pam_planner"):
        read_planner_overlay(other)


def test_the_plant_presets_include_mild():
    plant = Plant.from_params(apply_overrides(BASE, {"mismatch.preset": "mild"}))
    assert plant.arm.inertia == pytest.approx(0.272 * 1.05)
    assert plant.arm.friction == pytest.approx(0.169 * 1.2)
    assert plant.arm.force_scale == pytest.approx(0.95)
    assert plant.config.pressure_noise_pa == 2000.0
