"""A throw request's decisions: start state, refusals, the plan cache's key, the start
grid, the throw id and one throw at a time."""

import json
import math
from datetime import UTC, datetime

import pytest

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.request import (
    DISCOVERY_TIMEOUT,
    PlanCache,
    PlannerActivity,
    RequestRules,
    accepted_answer,
    plan_key,
    refused_answer,
    throw_id,
)

BASE = load_params()
RULES = RequestRules(
    start={"theta": -0.5, "theta_dot": 0.0, "pressure": 0.1},
    start_tolerance={"theta": 0.01, "theta_dot": 0.02, "pressure": 0.01},
    target_tolerance_theta=0.01, target_tolerance_theta_dot=0.1, measurement_timeout=0.2,
    start_delay=0.2, lead_time=0.004, measured_topics="joint_states, pam/pressure",
    reset_service="/arm1/pam_plant/reset")
NOW = 100.0  # s, monotonic


def at_rest(theta=-0.5, theta_dot=0.0, pressure=0.1, joint_age=0.01, pressure_age=0.01):
    measured = LatestMeasurement()
    measured.record_joint_state(theta, theta_dot, 5_000, NOW - joint_age)
    measured.record_pressure(pressure, 5_000, NOW - pressure_age)
    return measured


def summary(status="converged", cost=8.23, via=(0.0, 0.0), final=(0.0, 0.0)):
    return {"mode": "pressure", "status": status, "reason": f"why {status}",
            "converged": status == "converged", "iterations": 12, "solve_time_s": 0.5,
            "cost": cost, "sum_P_MPa": 1.0, "sum_abs_tau_m_Nm": 2.0, "max_tau_p_Nm": 3.0,
            "via_error": {"theta": via[0], "theta_dot": via[1]},
            "final_error": {"theta": final[0], "theta_dot": final[1]},
            "strategy": {"chosen": "precharge_0.64", "starts": []}}


def test_rules_come_from_the_parameters():
    values = {**BASE.model, **BASE.planner, "start.theta": -0.4,
              "execution.start_tolerance_pressure_mpa": 0.03, "task.tolerance_theta": 0.02,
              "execution.start_delay": 0.5}
    rules = RequestRules.from_values(values, "topics", "/pam_plant/reset")
    assert rules.start["theta"] == -0.4 and rules.start_tolerance["pressure"] == 0.03
    assert rules.target_tolerance_theta == 0.02 and rules.start_delay == 0.5
    assert rules.reset_service == "/pam_plant/reset"


def test_an_arm_at_rest_measured_just_now_may_start():
    assert RULES.start_state_problem(at_rest(theta=-0.509, pressure=0.109), NOW) == ""


@pytest.mark.parametrize("part, offset", [("theta", 0.011), ("theta_dot", -0.021),
                                          ("pressure", 0.011)])
def test_an_arm_off_the_start_is_refused_with_the_reset_to_call(part, offset):
    state = {"theta": -0.5, "theta_dot": 0.0, "pressure": 0.1}
    state[part] += offset
    problem = RULES.start_state_problem(at_rest(**state), NOW)
    assert f"({part} off by {offset:+.4g}, allowed" in problem
    assert problem.endswith("call /arm1/pam_plant/reset")


def test_an_old_or_missing_measurement_is_refused_before_the_state_is_judged():
    problem = RULES.start_state_problem(at_rest(theta=3.0, pressure_age=0.3), NOW)
    assert problem.startswith("no fresh measurement of the arm (joint_states, pam/pressure) "
                              "for 0.3 s (allowed 0.2 s)")
    assert "no fresh measurement" in RULES.start_state_problem(LatestMeasurement(), NOW)
    never_pressure = LatestMeasurement()
    never_pressure.record_joint_state(-0.5, 0.0, 5_000, NOW)
    never_pressure.pressure_received = NOW  # arrived, but not a number
    assert "pressure off by +nan" in RULES.start_state_problem(never_pressure, NOW)


def test_a_first_request_waits_longer_for_the_plant_to_be_discovered():
    assert RULES.measurement_wait(LatestMeasurement()) == DISCOVERY_TIMEOUT
    assert RULES.measurement_wait(at_rest()) == 0.2


def test_a_plan_within_the_tolerances_is_streamed_whatever_its_iteration_count():
    assert RULES.refusal(summary(via=(0.0099, -0.099), final=(-0.0099, 0.099))) == ""
    assert RULES.refusal(summary(status="max_iterations")) == ""


def test_a_failed_stalled_or_unfinished_solve_is_refused_with_the_solvers_reason():
    assert RULES.refusal(summary(status="failed")) == "solver failed: why failed"
    assert RULES.refusal(summary(status="stalled")) == "solver stalled: why stalled"
    assert RULES.refusal(summary(status="cancelled")) == "planning cancelled: why cancelled"
    assert RULES.refusal(summary(status="deadline")) == "planning out of time: why deadline"
    assert RULES.refusal(summary(cost=math.nan)) == "solver failed: why converged"
    assert RULES.refusal(summary(cost=math.inf)).startswith("solver failed")


@pytest.mark.parametrize("via, final, target", [
    ((0.011, 0.0), (0.0, 0.0), "via"), ((0.0, -0.11), (0.0, 0.0), "via"),
    ((0.0, 0.0), (-0.011, 0.0), "final"), ((0.0, 0.0), (0.0, 0.11), "final")])
def test_a_target_out_of_reach_is_refused(via, final, target):
    refusal = RULES.refusal(summary(via=via, final=final))
    assert refusal.startswith(f"the targets are out of reach: the best plan found misses "
                              f"the {target} target by")
    assert refusal.endswith("(J = 8.230)")


def test_refusals_come_in_order_failed_stalled_via_final():
    far = dict(via=(0.5, 0.0), final=(0.5, 0.0))
    assert RULES.refusal(summary(status="failed", **far)).startswith("solver failed")
    assert RULES.refusal(summary(status="stalled", **far)).startswith("solver stalled")
    assert "misses the via target by +0.5000 rad" in RULES.refusal(summary(**far))


def test_the_answers_carry_the_plans_brief():
    refused = json.loads(refused_answer("solver stalled: x", summary(status="stalled")))
    assert refused["error"] == "solver stalled: x" and refused["status"] == "stalled"
    assert refused["strategy"] == "precharge_0.64" and "reason" not in refused
    accepted = json.loads(accepted_answer(summary(), "t1", 12.5, "feedback", True))
    assert (accepted["throw_id"], accepted["start_time"], accepted["execution"],
            accepted["cached"], accepted["cost"]) == ("t1", 12.5, "feedback", True, 8.23)


@pytest.mark.parametrize("name, value", [
    ("model.inertia", 0.06), ("start.theta", -0.45), ("task.via_theta", 0.3),
    ("task.mode", "torque"), ("cost.pressure.w_pam", 2.0), ("cost.w_range", 1e3),
    ("solver.max_iterations", 10), ("task.tolerance_theta", 0.02)])
def test_the_plan_key_changes_with_what_a_plan_depends_on(name, value):
    assert BASE.model.get(name, BASE.planner.get(name)) != value
    assert plan_key(apply_overrides(BASE, {name: value})) != plan_key(BASE)


@pytest.mark.parametrize("name, value", [
    ("execution.mode", "feedback"), ("execution.start_delay", 0.5),
    ("execution.abort_deviation_theta", 0.3), ("execution.tracking.w_theta", 10.0),
    ("execution.start_tolerance_theta", 0.05)])
def test_the_plan_key_ignores_how_a_plan_is_executed(name, value):
    assert BASE.planner[name] != value
    assert plan_key(apply_overrides(BASE, {name: value})) == plan_key(BASE)


def test_the_cache_holds_the_latest_plan_under_its_key():
    cache, plan_a, plan_b = PlanCache(), object(), object()
    assert cache.get("a") is None
    cache.put("a", plan_a)
    assert cache.get("a") is plan_a and cache.get("b") is None
    cache.put("b", plan_b)
    assert cache.get("b") is plan_b and cache.get("a") is None  # only the latest


PERIOD_NS = 4_000_000


@pytest.mark.parametrize("grid_ns, now_ns, expected_ns", [
    # the earliest time (now + 0.2 s) between two ticks: the next tick
    (1_000_000_000, 1_001_000_000, 1_204_000_000),
    # the earliest time exactly on a tick: that tick
    (1_000_000_000, 1_000_000_000, 1_200_000_000),
    # a grid stamp older than now by many periods, off the round numbers
    (7_777_777, 10_000_000_000, 10_203_777_777),
    # a grid stamp later than now + delay (a plant clock ahead): not before the stamp
    (20_000_000_000, 10_000_000_000, 20_000_000_000)])
def test_the_first_command_is_on_the_plants_tick_grid_at_least_the_delay_away(
        grid_ns, now_ns, expected_ns):
    start = RULES.start_time(grid_ns, now_ns, PERIOD_NS * 1e-9)
    assert start == pytest.approx(expected_ns * 1e-9, abs=1e-12)
    assert round(start * 1e9 - grid_ns) % PERIOD_NS == 0


def test_the_start_is_at_least_the_lead_time_away_when_that_is_longer():
    rules = RequestRules(**{**RULES.__dict__, "start_delay": 0.0, "lead_time": 0.01})
    assert rules.start_time(0, 1_000_000_000, 0.004) == pytest.approx(1.012)


def test_throw_ids_sort_by_time_to_the_millisecond_and_name_the_mode():
    wall = datetime(2025, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)
    assert throw_id(wall, "torque") == "20250102T030405.678Z_torque"
    later = datetime(2025, 1, 2, 3, 4, 5, 679000, tzinfo=UTC)
    assert throw_id(wall, "pressure") < throw_id(later, "pressure")


def test_one_throw_at_a_time():
    activity = PlannerActivity()
    assert activity.claim() == ""
    assert activity.claim() == "busy: a throw is planning; try again when it ends"
    activity.executing()
    assert activity.claim() == "busy: a throw is executing; try again when it ends"
    activity.release()
    assert activity.claim() == "" and activity.state == "planning"
