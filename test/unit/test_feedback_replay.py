"""The feedback law on the simulated plant (no ROS): with the hardware-like
mismatch it must at least halve the feed-forward tracking error in both cost
modes, and with the nominal plant it must not make a good plan worse."""

from dataclasses import replace

import numpy as np
import pytest

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.execution.controller import Controller, ExecutionConfig
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_control.throw.cold_start import plan_throw
from pam_hybrid_control.tools.replay import replay
from pam_hybrid_sim.plant import Plant

BASE = load_params()
FAST = {"solver.precharge_levels_mpa": [0.64]}


@pytest.fixture(scope="module", params=["pressure", "torque"])
def plan(request):
    return plan_throw(apply_overrides(BASE, FAST), request.param)


def mean_error(plan, preset, execution, extra_delay=0):
    params = apply_overrides(BASE, {"mismatch.preset": preset, "extra_delay_ticks": extra_delay})
    v = params.planner
    gains = plan.gains if execution.get("gains") == "plan" else plan.tracking_gains(
        v["execution.tracking.w_theta"], v["execution.tracking.w_theta_dot"],
        v["execution.tracking.w_valve"], v["execution.tracking.w_motor"])
    data = plan.spec.data
    config = replace(ExecutionConfig.from_values(v),
                     **{k: val for k, val in execution.items() if k != "gains"})
    controller = Controller(plan.x, plan.u, gains, plan.spec.u_min, plan.spec.u_max,
                            lambda x, u: rk4_step(x, u, data.dt, data.arm, data.force),
                            plan.period, config)
    measured = replay(controller, Plant.from_params(params))
    return float(np.mean(np.abs(measured[:, 0] - plan.x[:, 0]))), controller.stats


def test_hardware_like_feedback_halves_the_error(plan):
    feedforward, _ = mean_error(plan, "hardware_like", {"mode": "feedforward"})
    feedback, stats = mean_error(plan, "hardware_like", {"mode": "feedback"})
    assert 0.04 < feedforward < 0.12  # the paper's hardware size (0.05-0.07 rad)
    assert feedback <= 0.5 * feedforward
    assert stats.feedback == plan.horizon and stats.stale_measurements == 0


def test_feedback_survives_an_extra_period_of_delay(plan):
    feedforward, _ = mean_error(plan, "hardware_like", {"mode": "feedforward"}, extra_delay=1)
    feedback, _ = mean_error(plan, "hardware_like", {"mode": "feedback"}, extra_delay=1)
    assert feedback <= 0.5 * feedforward


def test_nominal_feedback_does_not_spoil_a_good_plan(plan):
    feedforward, _ = mean_error(plan, "nominal", {"mode": "feedforward"})
    feedback, _ = mean_error(plan, "nominal", {"mode": "feedback"})
    # The plan follows itself to a fraction of a mrad on the nominal plant (the torque
    # optimum sits two softplus widths below the muscle's threshold, where the planner's
    # smooth force and the plant's exact clamp differ a little); feedback adds no error.
    assert feedforward < 1e-3
    assert feedback <= feedforward + 1e-4
