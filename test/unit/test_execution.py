"""Executing a plan: the command stream's timing and the feedback law."""

from dataclasses import replace

import numpy as np
import pytest

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.execution.controller import (
    SAFE_COMMAND,
    CommandStream,
    Controller,
    ExecutionConfig,
)

N = 4
X_PLAN = np.array([[0.0, 0.0, 0.0], [0.01, 0.5, 0.1], [0.03, 1.0, 0.2], [0.06, 1.5, 0.3],
                   [0.1, 2.0, 0.4]])
U_PLAN = np.array([[0.2, 0.5], [0.3, 0.6], [0.4, 0.7], [0.5, 0.8]])
GAINS = np.array([[[-1.0, -0.1, -0.5], [-2.0, -0.2, 0.0]]] * N)
U_MIN = np.tile([0.0, -2.0], (N, 1))
U_MAX = np.tile([0.8, 2.0], (N, 1))


def shift(x, u):
    """A toy model: the state moves by the command (enough to check the prediction)."""
    return x + np.array([u[1], u[0], 0.0])


# Every field given here: the tests must not depend on the YAML's choices.
FEEDFORWARD = ExecutionConfig(mode="feedforward", ff_gain_pressure=1.0, ff_gain_motor=1.0,
                              predict=True, valve_feedback=True, max_measurement_age=0.02)


def controller(**config):
    return Controller(X_PLAN, U_PLAN, GAINS, U_MIN, U_MAX, shift, 0.004,
                      replace(FEEDFORWARD, **config))


def test_execution_config_comes_from_the_parameters_only():
    values = dict(load_params().planner, **{
        "execution.mode": "feedforward_scaled", "execution.ff_gain_pressure": 1.3,
        "execution.ff_gain_motor": 1.4, "execution.feedback_prediction": False,
        "execution.feedback_valve": False, "execution.max_measurement_age": 0.03})
    assert ExecutionConfig.from_values(values) == ExecutionConfig(
        "feedforward_scaled", 1.3, 1.4, False, False, 0.03)
    with pytest.raises(TypeError):
        ExecutionConfig()  # no defaults of its own: config/pam_hybrid.yaml is their home


def test_feedforward_and_scaled():
    assert controller(mode="feedforward").command(2, None) == (0.4, 0.7)
    scaled = controller(mode="feedforward_scaled", ff_gain_pressure=1.3, ff_gain_motor=1.4)
    assert scaled.command(2, None) == pytest.approx((0.52, 0.98))
    assert scaled.command(N, None) == SAFE_COMMAND  # the horizon: vent, no torque


def test_plain_feedback_by_hand():
    ctl = controller(mode="feedback", predict=False, valve_feedback=True)
    x_meas = X_PLAN[1] + np.array([0.01, -0.2, 0.0])  # measured at step 1, used for step 2
    p_ref, tau = ctl.command(2, (1, x_meas))
    # u = u_plan[2] + K (x_1 - x_plan[1]) = [0.4, 0.7] + [-0.01 + 0.02, -0.02 + 0.04]
    assert (p_ref, tau) == pytest.approx((0.41, 0.72))
    assert ctl.stats.feedback == 1 and ctl.stats.saturations == 0


def test_predicted_feedback_by_hand():
    ctl = controller(mode="feedback", predict=True, valve_feedback=True)
    ctl.sent[1] = (0.3, 0.6)  # what was sent for step 1
    x_meas = X_PLAN[1] + np.array([0.01, -0.2, 0.0])
    # predicted x_2 = x_1 + [tau_1, p_ref_1, 0] = [0.62, 0.6, 0.1]; error vs x_plan[2]
    error = x_meas + np.array([0.6, 0.3, 0.0]) - X_PLAN[2]
    expected = U_PLAN[2] + GAINS[2] @ error
    expected = np.clip(expected, U_MIN[2], U_MAX[2])
    assert ctl.command(2, (1, x_meas)) == pytest.approx(tuple(expected))
    assert ctl.stats.saturations == 1  # the correction hit the valve's lower limit


def test_with_an_input_delay_command_k_carries_the_plans_step_k_plus_the_delay():
    """A plant that applies each command one period after its stamp: command k is the
    plan's step k + 1, the prediction runs over the commands as applied (the one stamped
    a step earlier, the rest command before the first), and the commands that would
    apply after the horizon are the safe command."""
    ctl = controller(mode="feedback", predict=True, valve_feedback=True)
    ctl.delay = 1
    assert ctl.command(0, None) == tuple(U_PLAN[1])  # no measurement: feed-forward
    assert tuple(ctl.applied(0)) == SAFE_COMMAND
    assert tuple(ctl.applied(1)) == tuple(ctl.sent[0]) == tuple(U_PLAN[1])
    assert tuple(ctl.applied(2)) == tuple(U_PLAN[2])  # stamped 1, not sent yet: the plan's
    assert tuple(ctl.applied(1, delay=0)) == tuple(U_PLAN[1])  # another candidate delay
    x_meas = X_PLAN[1] + np.array([0.01, -0.2, 0.0])
    # command 1 applies at step 2: x_2 predicted over the command applied at step 1
    error = x_meas + np.array([U_PLAN[1][1], U_PLAN[1][0], 0.0]) - X_PLAN[2]
    expected = np.clip(U_PLAN[2] + GAINS[2] @ error, U_MIN[2], U_MAX[2])
    assert ctl.command(1, (1, x_meas)) == pytest.approx(tuple(expected))
    assert ctl.command(N - 1, (1, x_meas)) == SAFE_COMMAND  # would apply at the horizon


def test_motor_only_feedback():
    ctl = controller(mode="feedback", predict=False, valve_feedback=False)
    p_ref, tau = ctl.command(2, (1, X_PLAN[1] + np.array([0.01, -0.2, 0.0])))
    assert p_ref == 0.4 and tau == pytest.approx(0.72)


def test_saturation_is_counted_and_the_box_holds():
    ctl = controller(mode="feedback", predict=False, valve_feedback=True)
    p_ref, tau = ctl.command(1, (0, X_PLAN[0] + np.array([-5.0, 0.0, 0.0])))
    assert 0.0 <= p_ref <= 0.8 and tau == 2.0
    assert ctl.stats.saturations == 1


def test_stale_or_missing_measurements_fall_back_to_feedforward():
    ctl = controller(mode="feedback", max_measurement_age=0.004)
    assert ctl.command(3, (1, X_PLAN[1] + 1.0)) == (0.5, 0.8)  # two periods old
    assert ctl.command(3, None) == (0.5, 0.8)
    assert ctl.command(3, (2, np.array([np.nan, 0.0, 0.0]))) == (0.5, 0.8)
    assert ctl.stats.stale_measurements == 3 and ctl.stats.feedback == 0


def test_stream_releases_each_command_a_lead_ahead_then_the_safe_command():
    ctl = controller(mode="feedforward")
    stream = CommandStream(N, start=10.0, period=0.004, lead=0.004,
                           source=lambda k: ctl.command(k, None))
    assert stream.due(9.990) == []
    first = stream.due(9.996)  # one lead before the start: command 0
    assert [(c.index, c.stamp) for c in first] == [(0, 10.0)]
    late = stream.due(10.0061)  # a late tick releases everything now due, in order
    assert [c.index for c in late] == [1, 2]
    rest = stream.due(11.0)
    assert [c.index for c in rest] == [3, 4] and (rest[-1].p_ref, rest[-1].tau_m) == SAFE_COMMAND
    assert rest[-1].stamp == pytest.approx(10.0 + N * 0.004) and stream.done


def test_stream_names_the_sample_each_command_is_fed_back_from():
    """Lockstep feedback: command k comes from the sample of its release tick, never a
    later one (the plant publishes sample t_j only once it holds the commands up to t_j),
    one command per sample however late the sender is."""
    stream = CommandStream(N, start=10.0, period=0.004, lead=0.004, source=lambda k: (0.0, 0.0))
    assert stream.sample_needed(9.990) is None  # nothing due yet
    assert stream.sample_needed(9.996) == pytest.approx(9.996)  # command 0: the tick before
    late = 10.0121  # a sender three ticks late (lost /clock messages)
    assert [c.index for c in stream.due(late, limit=1)] == [0]
    assert stream.sample_needed(late) == pytest.approx(10.0)  # command 1: sample t_0
    assert [c.index for c in stream.due(late, limit=1)] == [1]
    assert stream.sample_needed(late) == pytest.approx(10.004)
    zero_lead = CommandStream(N, start=10.0, period=0.004, lead=0.0, source=lambda k: (0.0, 0.0))
    zero_lead.due(10.0)
    # Without a lead the release tick is the command's own: the tick before it instead.
    assert zero_lead.sample_needed(10.004) == pytest.approx(10.0)
    assert [c.index for c in zero_lead.due(11.0, limit=2)] == [1, 2]
    zero_lead.due(11.0)
    assert zero_lead.done and zero_lead.sample_needed(11.0) is None


def test_an_abort_stamps_its_safe_command_after_every_command_released():
    # Released a lead ahead, command 3 (t = 10.012) is out at 10.008: a safe command stamped
    # 10.008 would be overtaken by it; it is stamped 10.016, the first stamp not released.
    stream = CommandStream(N, start=10.0, period=0.004, lead=0.004, source=lambda k: (0.0, 0.0))
    assert stream.abort_time(9.9) == pytest.approx(10.0)  # nothing out yet: the first stamp
    stream.due(10.008)
    assert stream.next_index == 4
    assert stream.abort_time(10.008) == pytest.approx(10.016)
    assert stream.abort_time(10.5) == 10.5  # a sender behind its stream: now
    stream.due(20.0)
    assert stream.done and stream.abort_time(20.0) == 20.0


def test_stream_never_releases_a_non_finite_command():
    stream = CommandStream(2, 0.0, 0.004, 0.0, source=lambda k: (float("nan"), 1.0))
    assert all((c.p_ref, c.tau_m) == SAFE_COMMAND for c in stream.due(1.0))
