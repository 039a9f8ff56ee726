"""The paper's study from a cold start (docs/model.md).

Best known costs on the default problem: J = 8.230 (pressure, also an
independent direct solver with continuation and hand-picked warm starts) and
J = 9.269 (torque: this planner since the ready valve between continuation
stages; the direct solver found 9.469); motor-only costs ~400 and misses the
targets.
"""

import threading

import numpy as np
import pytest

from pam_hybrid_control.config.params import START_FAMILIES, apply_overrides, load_params
from pam_hybrid_control.model.arm import (
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    pam_torque_series,
    threshold_pressure,
)
from pam_hybrid_control.throw.cold_start import START_FUNCTIONS, plan_throw, ready_valve
from pam_hybrid_control.throw.problem import linearize

BEST_KNOWN = {"pressure": 8.230, "torque": 9.269}
ALLOWED = {"pressure": 0.01, "torque": 0.025}  # torque: <= 9.50


@pytest.fixture(scope="module")
def study(default_plans):
    return default_plans


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_cold_start_finds_the_hybrid_plan(study, mode):
    plan = study[mode]
    s = plan.summary()
    assert plan.converged, s["reason"]
    assert s["cost"] <= BEST_KNOWN[mode] * (1 + ALLOWED[mode])
    for when in ("via_error", "final_error"):
        assert abs(s[when]["theta"]) < 0.01 and abs(s[when]["theta_dot"]) < 0.1
    assert s["max_tau_p_Nm"] >= 2.0  # the muscle is engaged
    motor_only = next(c for c in s["strategy"]["candidates"] if c["name"] == "motor_only")
    assert motor_only["cost"] > 300.0  # the trap the strategy escapes
    assert s["strategy"]["chosen"] != "motor_only"


def test_pressure_mode_uses_far_less_air(study):
    pressure, torque = (study[m].summary() for m in ("pressure", "torque"))
    assert pressure["sum_P_MPa"] < 0.5 * torque["sum_P_MPa"]
    # ... with similar motor effort (paper: 606 vs 655 N m).
    assert pressure["sum_abs_tau_m_Nm"] == pytest.approx(torque["sum_abs_tau_m_Nm"], rel=0.2)


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_plans_respect_the_box(study, mode):
    plan = study[mode]
    assert np.all(plan.u[:, P_REF] >= 0.0) and np.all(plan.u[:, P_REF] <= 0.8)
    assert np.all(np.abs(plan.u[:, TAU_MOTOR]) <= 2.0 + 1e-12)


def test_strong_motor_makes_pressure_mode_motor_only():
    params = apply_overrides(load_params(), {"model.tau_motor_max": 10.0})
    plan = plan_throw(params, "pressure")
    s = plan.summary()
    assert plan.converged
    assert s["cost"] == pytest.approx(4.17, abs=0.02)
    assert s["sum_P_MPa"] < 1e-3 and s["max_tau_p_Nm"] < 1e-3  # no air to speak of


def test_warm_replan_with_moved_targets_starts_from_the_plan(study):
    params = apply_overrides(load_params(), {"task.via_theta": 0.36})
    replan = plan_throw(params, "pressure", warm_start=study["pressure"].u)
    assert replan.converged
    assert replan.chosen == "warm_start"
    assert abs(replan.summary()["via_error"]["theta"]) < 0.01


def test_every_start_family_has_a_start_function():
    params = apply_overrides(load_params(), {
        "task.horizon": 0.16, "task.via_time": 0.08, "task.via_theta": 0.01,
        "task.via_theta_dot": 0.3, "task.final_theta": 0.03, "task.final_theta_dot": 0.2,
        "solver.burst_max_duration": 0.12, "solver.burst_min_duration": 0.1,
        "solver.precharge_levels_mpa": [0.6]})
    assert set(START_FUNCTIONS) == set(START_FAMILIES)
    for family in START_FAMILIES:
        plan = plan_throw(apply_overrides(params, {"solver.starts.pressure": [family]}),
                          "pressure")
        assert plan.candidates and all(c.name.startswith(family) for c in plan.candidates)
        assert np.isfinite(plan.solution.cost)


def test_ready_valve_readies_the_idle_muscle_for_a_sliver_of_force(study):
    # Where the plan leaves the muscle idle deep in the dead zone, the ready valve
    # brings the pressure up to margin softplus widths below the threshold: there the
    # force is at most eps_F log(1 + e^-margin), and the motor is left alone.
    plan = study["torque"]
    spec = plan.spec
    arm, law = spec.data.arm, spec.data.force
    margin = 2.0
    lifted = ready_valve(plan.x, plan.u, law.width, margin, float(spec.u_max[0, P_REF]),
                         spec.data)
    np.testing.assert_array_equal(lifted[:, TAU_MOTOR], plan.u[:, TAU_MOTOR])
    xs = linearize(spec, lifted)[0]
    thresholds = np.array([threshold_pressure(theta, arm) for theta in xs[:, 0]])
    deep = plan.x[:, PRESSURE] < thresholds - 0.01  # MPa: idle, far from ready
    deep[0] = False  # x0 is given
    assert deep.sum() > 50
    assert np.all(xs[deep, PRESSURE] > plan.x[deep, PRESSURE])
    assert np.all(xs[:, PRESSURE] >= plan.x[:, PRESSURE] - 1e-7)  # (RK4 of the lag vs its exp)
    sliver = arm.pulley_radius * law.width * np.log1p(np.exp(-margin))
    idle = pam_torque_series(plan.x[:, PRESSURE].copy(), plan.x[:, THETA].copy(), arm,
                             law) < 1e-6
    ready = pam_torque_series(xs[:, PRESSURE].copy(), xs[:, THETA].copy(), arm, law)
    assert np.all(ready[idle & deep] <= 1.01 * sliver)
    assert ready[deep].max() > 0.1 * sliver  # ... and it is at the edge, not below


def test_cancel_stops_a_cold_start_within_an_iteration():
    cancel = threading.Event()
    stages = []

    def progress(stage, iteration, cost):
        stages.append(stage)
        if len(stages) == 5:
            cancel.set()  # as the planner node's shutdown would, from another thread

    plan = plan_throw(load_params(), "torque", progress, cancel=cancel)
    assert plan.solution.status == "cancelled" and not plan.converged
    assert "cancelled" in plan.summary()["reason"]
    # Each solve running at that moment finishes at most its current iteration.
    assert len(stages) <= 5 + 4
    assert plan.iterations < 50
