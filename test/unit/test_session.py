"""A running throw: what each stream tick sends, when it aborts, and its events.

The plan's trajectory is set by hand (the rest state held, known commands): what is
tested here is the streaming and the supervision, not the solver."""

from dataclasses import replace

import numpy as np
import pytest

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.execution.controller import SAFE_COMMAND
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.session import RunningThrow, feedback_gains
from pam_hybrid_control.execution.supervision import SupervisionLimits
from pam_hybrid_control.throw.cold_start import plan_throw

PARAMS = load_params()
VALUES = {**PARAMS.model, **PARAMS.planner, "execution.mode": "feedforward",
          "execution.feedback_gains": "plan", "execution.lead_time": 0.004}
LIMITS = SupervisionLimits(measurement_timeout=0.2, max_command_lag=0.1,
                           abort_deviation_theta=1.0)
START = 10.0  # s, plant time of command 0
NOW = 50.0  # s, monotonic


@pytest.fixture(scope="module")
def plan():
    """A real plan's structure (one solver iteration) with a trajectory set by hand."""
    n = round(PARAMS.planner["task.horizon"] / PARAMS.model["model.control_period"])
    base = plan_throw(apply_overrides(PARAMS, {"solver.max_iterations": 1}), "pressure",
                      warm_start=np.zeros((n, 2)))
    x = np.tile(base.x[0], (n + 1, 1))  # the rest state held
    u = np.column_stack([np.linspace(0.1, 0.5, n), np.full(n, 0.25)])
    return replace(base, solution=replace(base.solution, x=x, u=u,
                                          gains=np.full((n, 2, 3), 0.5)))


def running(plan, measured=None, **values):
    measured = measured or LatestMeasurement()
    return RunningThrow.from_values(plan, START, "t1", {**VALUES, **values}, measured)


def at_rest(plan, stamp, received=NOW):
    measured = LatestMeasurement()
    measured.record_joint_state(float(plan.x[0, 0]), 0.0, round(stamp * 1e9), received)
    measured.record_pressure(float(plan.x[0, 2]), round(stamp * 1e9), received)
    return measured


def test_the_plan_is_streamed_a_lead_ahead_and_ends_with_the_safe_command(plan):
    throw = running(plan, at_rest(plan, START - 0.1))
    assert throw.tick(START - 0.01, NOW, LIMITS).commands == []
    first = throw.tick(START - 0.004, NOW, LIMITS)
    assert [(c.index, c.stamp, c.p_ref, c.tau_m) for c in first.commands] == \
        [(0, START, pytest.approx(0.1), 0.25)] and first.end == ""
    sent, tick, now = list(first.commands), first, START - 0.004
    while not tick.end:  # a tick every period, the measurements keeping up
        now += plan.period
        throw.measured.record_joint_state(float(plan.x[0, 0]), 0.0, round(now * 1e9), NOW)
        tick = throw.tick(now, NOW, LIMITS)
        sent += tick.commands
    assert tick.end == "finished" and now == pytest.approx(START + (plan.horizon - 1) * 0.004)
    assert [c.index for c in sent] == list(range(plan.horizon + 1))
    assert (sent[-1].p_ref, sent[-1].tau_m) == SAFE_COMMAND
    assert sent[-2].p_ref == pytest.approx(0.5)


def test_an_abort_releases_nothing_and_says_why(plan):
    throw = running(plan, at_rest(plan, START, received=NOW - 0.5))  # 0.5 s of silence
    tick = throw.tick(START + 0.01, NOW, LIMITS)
    assert tick.end == "aborted" and tick.commands == []
    assert tick.reason.startswith("no joint state for 0.500 s")
    assert throw.stream.next_index == 0


def test_the_arm_off_the_plan_is_judged_on_the_latest_joint_state(plan):
    measured = at_rest(plan, START + 0.008)
    measured.theta += 1.5
    tick = running(plan, measured).tick(START + 0.01, NOW, LIMITS)
    assert "off the plan at step 2" in tick.reason


def test_a_plant_change_from_the_start_on_ends_the_throw_at_the_next_tick(plan):
    before = {"instance": "1", "resets": "0"}
    throw = running(plan, at_rest(plan, START))
    throw.note_plant_status(before, dict(before, resets="1"), START - 0.5)  # the past
    throw.note_plant_status(None, dict(before, instance="2"), START + 0.1)  # first heard
    assert throw.tick(START, NOW, LIMITS).end == ""
    throw.note_plant_status(before, dict(before, resets="1"), START + 0.1)
    throw.note_plant_status(before, dict(before, instance="2"), START + 0.2)
    tick = throw.tick(START + 0.004, NOW, LIMITS)
    assert (tick.end, tick.reason) == ("aborted", "the plant was reset mid-throw")  # the first


def test_feedback_uses_the_latest_measurement_and_the_chosen_gains(plan):
    measured = at_rest(plan, START - 0.004)
    measured.theta_dot = 0.1  # off the plan's rest by 0.1 rad/s
    throw = running(plan, measured, **{"execution.mode": "feedback",
                                       "execution.feedback_prediction": False})
    command = throw.tick(START - 0.004, NOW, LIMITS).commands[0]
    # u_0 + K (x - x_plan) with K = 0.5 everywhere: +0.05 on both inputs
    assert (command.p_ref, command.tau_m) == pytest.approx((0.15, 0.30))
    assert throw.controller.stats.feedback == 1


def test_the_feedback_gains_are_the_plans_or_tracking_gains(plan):
    assert feedback_gains(plan, VALUES) is plan.gains
    tracking = feedback_gains(plan, {**VALUES, "execution.feedback_gains": "tracking"})
    assert tracking.shape == plan.gains.shape and not np.allclose(tracking, plan.gains)


def test_the_events_carry_the_throw_its_targets_and_its_statistics(plan):
    throw = running(plan, at_rest(plan, START))
    started = throw.started_event({
        "mode": "pressure", "status": "converged", "converged": True, "iterations": 3,
        "solve_time_s": 0.1, "cost": 8.0, "sum_P_MPa": 1.0, "sum_abs_tau_m_Nm": 1.0,
        "max_tau_p_Nm": 1.0, "via_error": {}, "final_error": {},
        "strategy": {"chosen": "by_hand"}})
    c = plan.spec.data.cost
    assert (started["event"], started["throw_id"], started["execution"], started["start_time"],
            started["horizon"], started["via_index"]) == \
        ("started", "t1", "feedforward", START, plan.horizon, c.via_index)
    assert started["targets"]["final"] == {"theta": c.final_theta,
                                           "theta_dot": c.final_theta_dot}
    assert started["plan"]["strategy"] == "by_hand"
    throw.tick(START, NOW, LIMITS)
    ended = throw.end_event("aborted", START + 1.0, "why")
    assert ended == {"event": "aborted", "throw_id": "t1", "end_time": START + 1.0,
                     "execution_stats": {"commands": 2, "feedback": 0, "saturations": 0,
                                         "stale_measurements": 0}, "reason": "why"}
    assert "reason" not in throw.end_event("finished", START + 3.0, "")
