"""What ends a running throw early: each rule, and the order they are asked in."""

import numpy as np

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.execution.controller import CommandStream
from pam_hybrid_control.execution.supervision import (
    SupervisionLimits,
    abort_reason,
    deviation_problem,
    lag_problem,
    plant_change,
    silence_problem,
)

N = 4
THETA_PLAN = np.array([0.0, 0.01, 0.03, 0.06, 0.1])
LIMITS = SupervisionLimits(measurement_timeout=0.2, max_command_lag=0.1,
                           abort_deviation_theta=0.1)


def stream(start=1.0, lead=0.004):
    return CommandStream(N, start, 0.004, lead, source=lambda k: (0.1, 0.0))


def test_a_restart_reset_clock_jump_or_timeout_of_the_plant_ends_a_throw():
    before = {"instance": "12-100", "resets": "3", "clock_jumps": "0", "saturations": "0",
              "command_timeouts": "2"}
    assert plant_change(before, dict(before, saturations="5")) == ""  # not a change of plant
    assert "restarted" in plant_change(before, dict(before, instance="13-200"))
    assert "reset" in plant_change(before, dict(before, resets="4"))
    assert "skipped time" in plant_change(before, dict(before, clock_jumps="1"))
    assert "safe state" in plant_change(before, dict(before, command_timeouts="3"))
    assert plant_change({}, before) == ""  # an older plant without these keys: no judgement


def test_the_arm_leaving_the_plan_ends_a_throw():
    theta_plan = THETA_PLAN
    assert deviation_problem(theta_plan, 2, 0.03 + 0.099, 0.1) == ""
    assert "off the plan at step 2" in deviation_problem(theta_plan, 2, 0.03 + 0.101, 0.1)
    assert deviation_problem(theta_plan, 2, 5.0, 0.0) == ""  # 0: no limit
    assert deviation_problem(theta_plan, -1, 5.0, 0.1) == ""  # before the start
    assert deviation_problem(theta_plan, N + 1, 5.0, 0.1) == ""  # after the end
    assert "nan" in deviation_problem(theta_plan, 2, float("nan"), 0.1)


def test_a_planner_that_falls_behind_its_stream_stops_instead_of_sending_late_commands():
    stream = CommandStream(10, 1.0, 0.004, 0.004, source=lambda k: (0.1, 0.0))
    assert lag_problem(stream, 0.9, 0.1) == ""  # before the start: nothing due yet
    assert stream.lag(1.0) == 0.0
    assert lag_problem(stream, 1.09, 0.1) == ""  # under 0.1 s late: tolerated
    assert "0.150 s behind" in lag_problem(stream, 1.15, 0.1)
    stream.due(1.15)  # once released, lateness counts from the next command
    assert lag_problem(stream, 1.16, 0.1) == ""
    assert "step 0" in lag_problem(CommandStream(10, 1.0, 0.004, 0.0, lambda k: (0, 0)), 2.0, 0.1)


def test_silent_measurements_end_a_throw_only_once_it_has_started():
    assert "no joint state for 0.300 s" in silence_problem(0.3, 0.2, now=1.01, start=1.0)
    assert silence_problem(0.3, 0.2, now=0.99, start=1.0) == ""  # not started yet
    assert silence_problem(0.19, 0.2, now=1.01, start=1.0) == ""


def test_the_limits_come_from_the_parameters():
    values = dict(load_params().planner, **{"execution.measurement_timeout": 0.5,
                                            "execution.max_command_lag": 0.05,
                                            "execution.abort_deviation_theta": 0.3})
    assert SupervisionLimits.from_values(values) == SupervisionLimits(0.5, 0.05, 0.3)


def test_abort_order_silence_then_plant_then_lag_then_deviation():
    # Every rule has a reason at t = 1.2 s: 0.5 s of silence, a plant reset, the next
    # command (step 0, due at 1.0 s) 0.2 s overdue, the arm 1 rad off at step 2.
    args = dict(limits=LIMITS, now=1.2, silence=0.5, plant_problem="the plant was reset",
                measured=(2, 1.03), theta_plan=THETA_PLAN)
    assert abort_reason(stream=stream(), **args).startswith("no joint state")
    args["silence"] = 0.01
    assert abort_reason(stream=stream(), **args) == "the plant was reset"
    args["plant_problem"] = ""
    assert abort_reason(stream=stream(), **args).startswith("the planner fell 0.200 s")
    args["now"] = 1.05  # 0.05 s overdue: tolerated
    assert "off the plan at step 2" in abort_reason(stream=stream(), **args)
    args["measured"] = (2, 0.03)
    assert abort_reason(stream=stream(), **args) == ""
    args["measured"] = None  # no joint state yet: no deviation to judge
    assert abort_reason(stream=stream(), **args) == ""
