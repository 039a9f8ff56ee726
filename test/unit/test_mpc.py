"""Receding-horizon execution without ROS: the schedule, the shift and warm start, the
swap at a tick boundary, the online arm estimate, and whole throws on a mismatched
plant (pam_hybrid_testing.closed_loop runs the plant and the planner's execution code
tick by tick in one process, as lockstep does over DDS)."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from scipy.optimize import brentq

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.execution.controller import Controller, ExecutionConfig
from pam_hybrid_control.execution.mpc import (
    COLD_GAIN,
    RANGE_TOLERANCE,
    ArmEstimate,
    MpcConfig,
    RecedingHorizon,
    Replan,
    Replanner,
    cold_wins,
    range_overrun,
)
from pam_hybrid_control.execution.observer import PressureObserver
from pam_hybrid_control.model.arm import pam_torque, plant_force_law
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.throw.cold_start import plan_throw
from pam_hybrid_sim.plant import Plant
from pam_hybrid_testing.closed_loop import run_closed_loop

PARAMS = load_params()


@pytest.fixture(scope="module")
def plan():
    return plan_throw(PARAMS, "pressure")


def horizon_for(plan, **config) -> RecedingHorizon:
    values = dict(PARAMS.planner, **{"execution.mode": "mpc"})
    data = plan.spec.data
    controller = Controller(plan.x.copy(), plan.u.copy(), plan.gains.copy(), plan.spec.u_min,
                            plan.spec.u_max, lambda x, u: rk4_step(x, u, data.dt, data.arm,
                                                                   data.force),
                            plan.period, ExecutionConfig.from_values(values))
    mpc = dataclasses.replace(MpcConfig.from_values(values), **config)
    options = ilqg.Options(max_iterations=mpc.max_iterations, tolerance=0.0,
                           gradient_tolerance=0.0)
    return RecedingHorizon(plan.spec, plan.solution, controller, options, mpc)


def test_schedule_every_period_and_lookahead(plan) -> None:
    rh = horizon_for(plan, rate_hz=25.0, deadline=0.02, min_steps=10)
    assert (rh.every, rh.lookahead) == (10, 5)
    assert rh.replan_step(0) is None  # step 10 is 10 ahead: later
    assert rh.replan_step(5) == 10
    assert rh.replan_step(6) == 10  # a late start still aims at the next boundary
    assert rh.replan_step(6, last_step=10) is None  # ... once
    assert rh.replan_step(15, last_step=10) == 20
    assert rh.replan_step(735) == 740 and rh.replan_step(736, last_step=740) is None


def test_replan_from_the_plan_itself_changes_nothing_and_costs_no_more(plan) -> None:
    rh = horizon_for(plan, max_iterations=3)
    step = 200
    replan = rh.request(step, plan.x[step].copy())()
    assert replan.problem == ""
    assert replan.solution.u.shape == (plan.horizon - step, 2)
    assert replan.solution.cost <= replan.warm_cost * (1 + 1e-9)
    # From the plan's own state the warm start is the plan: the re-plan stays on it.
    assert np.max(np.abs(replan.solution.x[:, 0] - plan.x[step:, 0])) < 5e-3


def test_install_swaps_the_rest_at_a_tick_boundary_or_counts_it_late(plan) -> None:
    rh = horizon_for(plan)
    step = 300
    x_off = plan.x[step] + np.array([0.02, 0.1, 0.0])  # the arm is off the plan
    replan = rh.request(step, x_off)()
    before = rh.plan.u.copy()
    assert rh.install(replan, next_index=step + 1).startswith("late")
    assert np.array_equal(rh.plan.u, before) and rh.stats.late == 1
    assert rh.install(replan, next_index=step) == ""
    assert np.array_equal(rh.plan.u[:step], before[:step])  # what was sent stays
    assert np.array_equal(rh.plan.u[step:], replan.solution.u)
    assert np.array_equal(rh.controller.u_plan[step:], replan.solution.u)  # streamed from here
    assert rh.plan.x[step, 0] == pytest.approx(x_off[0])
    assert rh.stats.accepted == 1 and rh.accepted_steps == [step]


def test_a_worse_or_failed_replan_leaves_the_plan_in_force(plan) -> None:
    rh = horizon_for(plan)
    replan = rh.request(100, plan.x[100].copy())()
    worse = Replan(100, dataclasses.replace(replan.solution, cost=replan.warm_cost * 2),
                   replan.warm_cost, 0.001)
    failed = Replan(100, dataclasses.replace(replan.solution, cost=np.inf, status="failed",
                                             reason="initial rollout is not finite"),
                    replan.warm_cost, 0.001)
    before = rh.plan.u.copy()
    assert rh.install(worse, 100).startswith("rejected")
    assert rh.install(failed, 100).startswith("failed")
    assert np.array_equal(rh.plan.u, before)
    assert (rh.stats.rejected, rh.stats.failed, rh.stats.accepted) == (1, 1, 0)


def test_the_arm_estimate_recovers_inertia_friction_and_force_scale(plan) -> None:
    """From the plant's own samples of a feed-forward throw on a mismatched arm."""
    plant_section = dict(PARAMS.plant, **{"mismatch.preset": "custom",
                                          "mismatch.inertia_scale": 1.15,
                                          "mismatch.friction_scale": 1.4,
                                          "mismatch.force_scale": 0.9,
                                          "mismatch.pressure_noise_pa": 2000.0})
    plant = Plant.from_params(PARAMS.with_section("pam_plant", plant_section))
    estimate = ArmEstimate(plan.spec.data.arm, plan.period)
    observer = PressureObserver(plan.spec.data.arm, plan.period, 0.02)
    t0 = plant.time_ns
    for k in range(plan.horizon):
        stamp = t0 + k * plant.config.period_ns
        plant.command_pressure(None, plan.u[k, 0], stamp_ns=stamp)
        plant.command_torque(None, plan.u[k, 1], stamp_ns=stamp)
        sample = plant.settle()
        pressure = observer.update(k, sample.pressure, plan.u[k - 1, 0] if k else 0.0)
        estimate.add(k, np.array([sample.theta, sample.theta_dot, pressure]), plan.u[k],
                     observer.uncertainty)
        plant.tick()
    # The filtered pressure's error, from the sensor's 2 kPa: sqrt(gain / 2) of its noise.
    assert observer.uncertainty * 1e6 == pytest.approx(2000.0 * np.sqrt(0.01), rel=0.1)
    inertia, force, friction = estimate.relative()
    assert estimate.samples > 450  # of 749: the periods near the dead zone's edge left out
    assert inertia == pytest.approx(1.15, abs=0.02)
    assert friction == pytest.approx(1.4, abs=0.05)
    assert force == pytest.approx(0.9, abs=0.03)  # 0.92: the filtered pressure lags a little


def test_the_estimate_leaves_out_periods_whose_muscle_torque_the_pressure_leaves_open(
        plan) -> None:
    """Near the dead zone's edge the muscle torque changes by ~2 N m per kPa: a period
    there with 0.2 kPa of pressure uncertainty is left out; without uncertainty, or far
    from the edge, it counts."""
    arm = plan.spec.data.arm
    law = plant_force_law(arm)
    theta = 0.2
    edge = brentq(lambda p: pam_torque(p, theta, arm, law)[0] - 1.5, 0.3, 1.0)  # MPa
    for pressure, std, counted in [(edge, 2e-4, False), (edge, 0.0, True),
                                   (edge + 0.05, 2e-4, True)]:
        estimate = ArmEstimate(arm, plan.period)
        x = np.array([theta, 1.0, pressure])
        estimate.add(0, x, (pressure, 0.0), std)
        estimate.add(1, rk4_step(x, np.array([pressure, 0.0]), plan.period, arm, law),
                     (pressure, 0.0), std)
        assert estimate.samples == int(counted), (pressure, std)


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_mpc_reaches_the_targets_on_the_mild_plant_where_feedback_misses(mode: str) -> None:
    """Issue 12's mild targets (via 10 mrad / 0.1 rad/s, final 15 mrad / 0.3 rad/s,
    sum P within 1.5 x the plan's), deterministic, with every re-plan accepted."""
    plan = plan_throw(PARAMS, mode)
    mpc = run_closed_loop(PARAMS, plan, {"execution.mode": "mpc"}, "mild")
    again = run_closed_loop(PARAMS, plan, {"execution.mode": "mpc"}, "mild")
    feedback = run_closed_loop(PARAMS, plan, {"execution.mode": "feedback"}, "mild")
    errors = mpc.errors(plan)
    assert abs(errors["via_theta"]) <= 0.010 and abs(errors["via_theta_dot"]) <= 0.1
    assert abs(errors["final_theta"]) <= 0.015 and abs(errors["final_theta_dot"]) <= 0.3
    assert mpc.states[:-1, 2].sum() <= 1.5 * plan.x[:-1, 2].sum()
    # What mpc is for: feedback around the nominal plan misses the final angle (mild:
    # 31-34 mrad) and costs several times more.
    assert abs(feedback.errors(plan)["final_theta"]) > 0.02
    assert mpc.cost < feedback.cost / 3
    stats = mpc.end_event["execution_stats"]["mpc"]
    assert stats["replans"] >= 70 and stats["accepted"] == stats["replans"]
    assert stats["late"] == stats["failed"] == stats["rejected"] == 0
    assert np.array_equal(mpc.states, again.states)  # re-plans in a thread, same throw
    assert mpc.end_event["event"] == "finished"


def test_beside_a_wall_clock_plant_the_stream_never_waits_for_a_replan(plan) -> None:
    """hold=False: a re-plan still running at its step leaves the plan in force (the
    command goes out at once) and is counted late when it finishes."""
    rh = horizon_for(plan)
    release, started = threading.Event(), threading.Event()
    solve = rh.request

    def slow_request(step, x_start):
        run = solve(step, x_start)

        def blocked(deadline=None, cancel=None):
            started.set()
            release.wait()
            return run(deadline, cancel)
        return blocked

    rh.request = slow_request
    replanner = Replanner(rh, hold=False)
    try:
        step = rh.replan_step(5)
        replanner.after_release(5, (5, plan.x[5].copy()))
        assert started.wait(10.0)
        before = rh.plan.u.copy()
        for k in range(5, step + 1):
            replanner.before_command(k)  # returns at once: the solve is blocked
        assert np.array_equal(rh.plan.u, before) and rh.stats.accepted == 0
        release.set()
        replanner._running[1].result(10.0)
        replanner.before_command(step + 1)
        assert rh.stats.late == 1 and replanner.last_problem.startswith("late")
        assert np.array_equal(rh.plan.u, before)
    finally:
        release.set()
        replanner.close()


def test_on_a_lockstep_plant_the_stream_waits_for_the_replan_due(plan) -> None:
    rh = horizon_for(plan)
    accepted = []
    replanner = Replanner(rh, hold=True, on_accepted=accepted.append)
    try:
        step = rh.replan_step(5)
        replanner.after_release(5, (5, plan.x[5].copy() + np.array([0.01, 0.0, 0.0])))
        replanner.before_command(step)
        assert [r.step for r in accepted] == [step] and rh.stats.accepted == 1
        assert rh.plan.x[step, 0] != plan.x[step, 0]  # the re-plan from the offset state
    finally:
        replanner.close()


def _solution(x: np.ndarray, cost: float) -> ilqg.Solution:
    n = x.shape[0] - 1
    return ilqg.Solution(x, np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2, 3)), cost,
                         [cost], 0, "converged", "")


def test_a_cold_replan_wins_only_in_another_basin_finite_and_inside_the_stops(plan) -> None:
    spec, lower = plan.spec, plan.spec.data.cost.theta_lower
    inside = plan.x.copy()
    beyond = plan.x.copy()
    beyond[100, 0] = lower - (RANGE_TOLERANCE + 0.01)  # where the plant's hard stop is
    touching = plan.x.copy()
    touching[100, 0] = lower - RANGE_TOLERANCE / 2
    local = _solution(inside, 100.0)
    cheap = 100.0 / COLD_GAIN - 1.0  # another basin
    assert cold_wins(spec, local, _solution(inside, cheap))
    assert not cold_wins(spec, local, _solution(inside, 100.0 / COLD_GAIN + 1.0))  # a refinement
    assert cold_wins(spec, local, _solution(touching, cheap))
    assert not cold_wins(spec, local, _solution(beyond, cheap))
    assert cold_wins(spec, _solution(beyond, 100.0), _solution(beyond, cheap))  # no further
    nan = inside.copy()
    nan[5, 1] = np.nan
    assert not cold_wins(spec, local, _solution(nan, cheap))
    assert range_overrun(spec, beyond) == pytest.approx(RANGE_TOLERANCE + 0.01)


def test_the_cold_replan_runs_once_after_cold_after_and_never_beside_a_wall_clock(
        plan) -> None:
    rh = horizon_for(plan, cold_after=120)
    assert rh.cold is None  # horizon_for passes no strategy: nothing to run
    rh.cold = ("strategy", "pressure")
    assert not rh._cold_due(130)  # no estimate in use yet
    rh.estimated_arm = rh.spec.data.arm
    rh.estimate.significant = lambda: np.array([1.2, 1.0, 1.0])
    assert not rh._cold_due(110) and rh._cold_due(120)
    rh.estimate.significant = lambda: np.ones(3)  # the model is right: nothing to escape
    assert not rh._cold_due(130)
    replanner = Replanner(rh, hold=False)
    try:
        assert rh.cold is None
    finally:
        replanner.close()


def test_on_hardware_like_the_cold_replan_escapes_the_basin_local_replans_stay_in(
        default_plans: dict) -> None:
    """Torque mode, noise seed 3: local re-plans from the nominal plan end in another basin
    (the release 45 mrad early); the one cold re-plan at step 120 puts the arm's best
    throw in force: its via and final errors within 15 mrad / 0.1 rad/s of the oracle's
    (via -7.6 mrad / -0.169 rad/s, final +77.7 mrad / -0.001 rad/s). Either way the cost
    stays about 2 J*: the final velocity needs the muscle's force scale, which this throw
    cannot observe in time (the next test)."""
    plan = default_plans["torque"]
    params = PARAMS.with_section("pam_plant", dict(PARAMS.plant, seed=3))
    cold = run_closed_loop(params, plan, {"execution.mode": "mpc"}, "hardware_like")
    local = run_closed_loop(params, plan, {"execution.mode": "mpc",
                                           "execution.mpc.cold_after": 0}, "hardware_like")
    stats = cold.end_event["execution_stats"]["mpc"]
    assert stats["cold"] == stats["cold_taken"] == 1
    assert local.end_event["execution_stats"]["mpc"]["cold"] == 0
    errors = cold.errors(plan)
    oracle = {"via_theta": -0.0076, "via_theta_dot": -0.169, "final_theta": 0.0777,
              "final_theta_dot": -0.0014}
    # The final velocity misses by about 0.1 rad/s: the unobservable force scale.
    for name, bound in [("via_theta", 0.015), ("via_theta_dot", 0.1), ("final_theta", 0.015),
                        ("final_theta_dot", 0.12)]:
        assert abs(errors[name] - oracle[name]) <= bound, (name, errors[name])
    assert abs(local.errors(plan)["via_theta"] - oracle["via_theta"]) > 0.015


def test_on_hardware_like_with_the_identified_model_mpc_gets_within_a_quarter_of_j_star(
        ) -> None:
    """Torque mode on hardware_like with the plant's true parameters as the planner's
    model (what ``pam-hybrid identify`` fits from recorded throws): J_exec within 1.25 J*
    (987.05), and the online estimate, which sees the muscle only at the dead zone's edge
    under 2 kPa of sensor noise, stays at the model (before such periods were left out
    they moved its force scale by 5-10 % on a quarter of the seeds, and the final velocity
    with it: J_exec up to 8.8 J*)."""
    from pam_hybrid_control.tools.experiment import oracle_params

    truth = oracle_params(PARAMS, "hardware_like")
    plan = plan_throw(truth, "torque")
    plant = PARAMS.with_section("pam_plant", dict(PARAMS.plant, seed=15))
    mpc = run_closed_loop(truth, plan, {"execution.mode": "mpc"}, "hardware_like",
                          plant_params=plant)
    assert mpc.cost < 1.25 * 987.05
    assert np.array_equal(mpc.running.replanner.horizon.estimate.significant(), np.ones(3))


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_an_input_delay_the_model_does_not_know_is_estimated_and_compensated(
        mode: str, default_plans) -> None:
    """A nominal plant that applies every command one period late: the estimate under a
    delay of one period explains the motion exactly, so mpc takes that delay (once) and
    sends each command a period early; the throw then costs the plan's own J. Without
    the estimate (max_delay_ticks 0) the late valve and motor cost it 40-1400 times J."""
    plan = default_plans[mode]
    plant = PARAMS.with_section("pam_plant", dict(PARAMS.plant, extra_delay_ticks=1))
    mpc = run_closed_loop(PARAMS, plan, {"execution.mode": "mpc"}, "nominal",
                          plant_params=plant)
    stats = mpc.running.replanner.horizon.stats.as_dict()
    assert stats["delay_ticks"] == 1 and stats["delay_changes"] == 1
    assert mpc.cost == pytest.approx(plan.solution.cost, rel=0.01)
    blind = run_closed_loop(PARAMS, plan, {"execution.mode": "mpc",
                                           "execution.mpc.max_delay_ticks": 0}, "nominal",
                            plant_params=plant)
    assert blind.cost > 30 * plan.solution.cost
    # No delay: the candidate of none fits best and nothing changes.
    on_time = run_closed_loop(PARAMS, plan, {"execution.mode": "mpc"}, "nominal")
    assert on_time.running.replanner.horizon.stats.delay_changes == 0
    assert on_time.cost == pytest.approx(plan.solution.cost, rel=1e-3)


def test_on_hardware_like_pressure_mode_the_identified_model_plans_inside_the_stops(
        ) -> None:
    """Pressure mode on hardware_like with the plant's true parameters as the model: the
    best throw passes the lower stop (-0.692 rad) and is planned again inside it
    (cost.w_range 3e6, -0.641 rad); mpc of that plan gets J* (1522.41, the oracle's
    under the default cost) where the plan past the stops cost 3 J*."""
    from pam_hybrid_control.throw.cost import cost_terms
    from pam_hybrid_control.throw.problem import throw_spec
    from pam_hybrid_control.throw.stops import plan_inside_stops
    from pam_hybrid_control.tools.experiment import oracle_params

    truth = oracle_params(PARAMS, "hardware_like")
    plan, passed = plan_inside_stops(truth, "pressure")
    assert plan.range_weight == 3e6 and passed.x[:, 0].min() < -0.65 <= plan.x[:, 0].min()
    mpc = run_closed_loop(truth, plan, {"execution.mode": "mpc"}, "hardware_like",
                          plant_params=PARAMS)
    own_cost = float(np.sum(cost_terms(mpc.states, np.ascontiguousarray(mpc.commands),
                                       throw_spec(truth, "pressure").data)))
    assert own_cost < 1.1 * 1522.41  # seeds 0-5: 1519-1600 (the final velocity, by the noise)
