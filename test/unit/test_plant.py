"""The simulated plant as a pure library (no ROS): timing, limits, timeout, mismatch."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from pam_hybrid_control.config import params as P
from pam_hybrid_control.model.arm import (
    arm_model_from_params,
    pam_torque,
    plant_force_law,
)
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_msgs_py.wire import STAMP_TOLERANCE_NS, command_due
from pam_hybrid_sim.plant import (
    CLOCK_JUMP_LAG_NS,
    DROP_REASONS,
    MAX_COMMAND_LEAD_NS,
    NS_PER_S,
    PACE_CATCH_UP_NS,
    TICK,
    UNSTAMPED,
    WAIT,
    Counters,
    Lockstep,
    Mismatch,
    Plant,
    PlantConfig,
    Step,
    Window,
    check_start_state,
    plant_arm,
)

T0 = 1_700_000_000 * NS_PER_S  # an epoch-like anchor: stamps as large as on the wire


@pytest.fixture(scope="module")
def base() -> P.Params:
    return P.load_params()


def make_plant(base: P.Params, **overrides) -> Plant:
    if any(k.startswith("mismatch.") for k in overrides):
        overrides.setdefault("mismatch.preset", "custom")  # the individual values count
    params = P.apply_overrides(base, overrides) if overrides else base
    return Plant.from_params(params, now_ns=T0)


def dt_ns(plant: Plant) -> int:
    return plant.config.period_ns


def model_period(x: np.ndarray, u: np.ndarray, period: float, substeps: int,
                 arm) -> np.ndarray:
    """The model's RK4 step over one period in ``substeps`` substeps, inputs held (no stops)."""
    for _ in range(substeps):
        x = rk4_step(x, u, period / substeps, arm, plant_force_law(arm))
    return x


def command_sequence(n: int, seed: int = 3) -> np.ndarray:
    """Piecewise-constant inputs (n, 2) that engage the muscle but stay inside the range."""
    rng = np.random.default_rng(seed)
    u = np.zeros((n, 2))
    for start in range(0, n, 25):
        u[start:start + 25, 0] = rng.uniform(0.0, 0.5)
        u[start:start + 25, 1] = rng.uniform(-1.0, 1.0)
    u[: min(n, 200), 0] = 0.69  # just above the threshold (~0.68 MPa): some N m of PAM torque
    return u


def test_replay_is_the_models_step(base: P.Params) -> None:
    plant = make_plant(base)
    dt = plant.config.period
    u = command_sequence(300)
    for k, (p_ref, tau) in enumerate(u):
        stamp = T0 + k * dt_ns(plant)
        assert plant.command_pressure(None, p_ref, stamp_ns=stamp)
        assert plant.command_torque(None, tau, stamp_ns=stamp)
    arm = arm_model_from_params(base.model_dict())
    x = np.zeros(3)
    law = plant_force_law(arm)
    saw_muscle = False
    for k in range(len(u)):
        sample = plant.tick()
        x = model_period(x, u[k], dt, base.plant["substeps"], arm)
        assert sample.stamp_ns == T0 + (k + 1) * dt_ns(plant)
        np.testing.assert_array_equal([sample.theta, sample.theta_dot, sample.pressure], x)
        # The sample at t_{k+1} reports the state there and the inputs held from then on.
        if k + 1 < len(u):
            assert (sample.p_ref, sample.tau_m) == tuple(u[k + 1])
        tau_p = pam_torque(x[2], x[0], arm, law)[0]
        assert sample.tau_p == tau_p
        assert sample.effort == pytest.approx(sample.tau_m + tau_p, abs=1e-12)
        saw_muscle |= tau_p > 1.0
        assert -0.5 < x[0] < 1.5  # never near the stops: nothing but the model acts
    assert saw_muscle, "the sequence should engage the muscle"
    assert plant.counters.saturations == 0 and plant.counters.rejected_commands == 0


def test_plant_period_is_the_planner_step_to_rk4_accuracy(base: P.Params) -> None:
    # Above the dead zone and filling: no clamp, no t_c switch inside the period.
    x0, u = (0.2, 1.0, 0.72), (0.8, 0.5)
    plants = {n: make_plant(base, substeps=n) for n in (1, 4)}
    for plant in plants.values():
        plant.reset(x0=x0)
        plant.command_pressure(None, u[0], stamp_ns=plant.time_ns)
        plant.command_torque(None, u[1], stamp_ns=plant.time_ns)
        plant.tick()
    planner_step = rk4_step(np.array(x0), np.array(u), plants[1].config.period, plants[1].arm,
                            plant_force_law(plants[1].arm))
    # One substep: the very step the planner takes; four 1 ms substeps: within RK4 accuracy.
    np.testing.assert_array_equal(plants[1].state, planner_step)
    np.testing.assert_allclose(plants[4].state, planner_step, atol=1e-6)
    assert not np.array_equal(plants[4].state, planner_step)


def test_command_stamped_ahead_applies_at_its_tick(base: P.Params) -> None:
    plant = make_plant(base)
    plant.command_pressure(None, 0.5, stamp_ns=T0 + 3 * dt_ns(plant))
    samples = [plant.tick() for _ in range(5)]
    # Held from t3 on: no pressure at t1..t3, rising from t4.
    assert [s.pressure for s in samples[:3]] == [0.0, 0.0, 0.0]
    assert [s.p_ref for s in samples] == [0.0, 0.0, 0.5, 0.5, 0.5]
    assert 0.0 < samples[3].pressure < samples[4].pressure
    assert plant.pending == 0


def test_stamp_rounding_within_tolerance_counts_as_the_tick(base: P.Params) -> None:
    plant = make_plant(base)
    # A float stamp a few hundred ns off the grid, as float seconds produce.
    plant.command_torque((T0 + 2 * dt_ns(plant)) / NS_PER_S + 3e-7, 1.0)
    samples = [plant.tick() for _ in range(2)]
    assert [s.tau_m for s in samples] == [0.0, 1.0]


@pytest.mark.parametrize("extra_delay", [0, 2])
def test_the_plant_holds_by_the_shared_held_command_rule(base: P.Params,
                                                         extra_delay: int) -> None:
    # The tracker reconstructs what the plant applied with command_due: the plant must apply
    # a command exactly from the first tick at which command_due says it is in force.
    plant = make_plant(base, extra_delay_ticks=extra_delay)
    tick2 = T0 + 2 * dt_ns(plant)
    on_edge, past_edge = tick2 + STAMP_TOLERANCE_NS, tick2 + STAMP_TOLERANCE_NS + 1
    assert command_due(on_edge, tick2) and not command_due(past_edge, tick2)
    plant.command_torque(None, 1.0, stamp_ns=on_edge)
    plant.command_pressure(None, 0.5, stamp_ns=past_edge)
    samples = [plant.tick() for _ in range(3 + extra_delay)]
    assert [s.tau_m for s in samples] == [0.0] * (1 + extra_delay) + [1.0] * 2
    assert [s.p_ref for s in samples] == [0.0] * (2 + extra_delay) + [0.5]


def test_late_command_applies_next_tick_and_older_never_overrides(base: P.Params) -> None:
    plant = make_plant(base)
    period = dt_ns(plant)
    for _ in range(5):
        plant.tick()
    plant.command_torque(None, 1.0, stamp_ns=T0 + 2 * period)  # stamped in the past
    assert plant.tick().tau_m == 1.0
    # Counted, never silent: taken at t5 for t2.
    assert plant.counters.late_commands == 1
    assert plant.max_command_lateness_ns == 3 * period
    plant.command_torque(None, -1.0, stamp_ns=T0 + 1 * period)  # older than the held one
    assert plant.tick().tau_m == 1.0
    # Superseded, so never in force at all: late too (taken at t6 for t1).
    assert plant.counters.late_commands == 2
    assert plant.max_command_lateness_ns == 5 * period


@pytest.mark.parametrize("extra_delay", [0, 2])
def test_a_command_is_late_only_if_its_tick_was_simulated_before_it_came(
        base: P.Params, extra_delay: int) -> None:
    plant = make_plant(base, extra_delay_ticks=extra_delay)
    period = dt_ns(plant)
    for _ in range(4):
        plant.tick()  # now at t4: ticks t0..t3 are simulated
    applies_at = plant.time_ns - extra_delay * period  # the stamp this tick takes
    # Just in time: the tick at t4 has not been simulated yet. The float rounding of a
    # stamp (within the tolerance) is not lateness either.
    plant.command_pressure(None, 0.2, stamp_ns=applies_at)
    plant.command_torque(None, 0.5, stamp_ns=applies_at + STAMP_TOLERANCE_NS)
    plant.tick()
    assert plant.counters.late_commands == 0 and plant.max_command_lateness_ns == 0
    # One period too late on each channel (stamped for the tick just simulated), and a
    # stamp just past the previous tick's tolerance (so it was due at this tick: on time).
    plant.command_pressure(None, 0.3, stamp_ns=applies_at)
    plant.command_torque(None, 0.6, stamp_ns=applies_at + STAMP_TOLERANCE_NS + 1)
    sample = plant.tick()
    assert plant.counters.late_commands == 1
    assert plant.max_command_lateness_ns == period
    assert (sample.p_ref, sample.tau_m) == (0.3, 0.6)  # the late P_ref applied a tick late


def test_lateness_is_worst_since_the_reset_count_cumulative(base: P.Params) -> None:
    plant = make_plant(base)
    period = dt_ns(plant)
    for _ in range(10):
        plant.tick()
    plant.command_torque(None, 0.1, stamp_ns=T0 + 2 * period)
    plant.tick()
    assert (plant.counters.late_commands, plant.max_command_lateness_ns) == (1, 8 * period)
    plant.reset()
    assert (plant.counters.late_commands, plant.max_command_lateness_ns) == (1, 0)
    plant.command_torque(None, 0.1, stamp_ns=plant.time_ns - period)
    plant.tick()
    assert (plant.counters.late_commands, plant.max_command_lateness_ns) == (2, period)


@pytest.mark.parametrize("delay", [1, 3])
def test_extra_delay_shifts_by_whole_ticks(base: P.Params, delay: int) -> None:
    u = command_sequence(120, seed=5)
    runs = {}
    for d in (0, delay):
        plant = make_plant(base, extra_delay_ticks=d)
        for k, (p_ref, tau) in enumerate(u):
            plant.command_pressure(None, p_ref, stamp_ns=T0 + k * dt_ns(plant))
            plant.command_torque(None, tau, stamp_ns=T0 + k * dt_ns(plant))
        runs[d] = np.array([[s.theta, s.theta_dot, s.pressure]
                            for s in (plant.tick() for _ in range(len(u) + delay))])
    # The start state is an equilibrium at zero input, so a delay is a pure shift.
    np.testing.assert_array_equal(runs[delay][delay:], runs[0][:len(u)])
    np.testing.assert_array_equal(runs[delay][:delay], 0.0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_commands_are_rejected_and_never_integrated(base: P.Params,
                                                               bad: float) -> None:
    clean, dirty = make_plant(base), make_plant(base)
    for plant in (clean, dirty):
        plant.command_torque(None, 0.8, stamp_ns=T0)
        plant.command_pressure(None, 0.3, stamp_ns=T0)
    for k in range(1, 40):
        stamp = T0 + k * dt_ns(clean)
        assert dirty.command_pressure(None, bad, stamp_ns=stamp) is False
        assert dirty.command_torque(None, bad, stamp_ns=stamp) is False
        assert dirty.command_torque(bad, 0.0) is False  # a non-finite stamp
        a, b = clean.tick(), dirty.tick()
        assert a == b
        assert np.all(np.isfinite(dirty.state))
    assert dirty.counters.rejected_commands == 3 * 39
    assert clean.counters.rejected_commands == 0
    dirty.reject("wrong joint name")
    assert dirty.counters.rejected_commands == 3 * 39 + 1
    assert dirty.last_rejection == "wrong joint name"


def dropped(plant: Plant) -> dict[str, int]:
    counts = plant.counters.as_dict()
    return {reason: counts[f"dropped_{reason}"] for reason in DROP_REASONS}


def test_every_dropped_command_is_counted_under_its_reason_and_in_the_total(
        base: P.Params) -> None:
    plant = make_plant(base)
    assert not plant.command_torque(None, float("nan"), stamp_ns=T0)
    assert not plant.command_torque(None, 0.5, stamp_ns=T0 + MAX_COMMAND_LEAD_NS + 1)
    plant.reject("wrong joint name")
    plant.command_torque(None, 0.5, stamp_ns=T0 + dt_ns(plant))
    while not plant.counters.safe_state:  # the command timeout
        plant.tick()
    assert not plant.command_torque(None, 0.5, stamp_ns=T0)
    assert dropped(plant) == {"malformed": 1, "non_finite": 1, "stamped_ahead": 1,
                              "stale": 1, "unstamped_in_window": 0}
    assert plant.counters.rejected_commands == 4


def test_an_unstamped_command_applies_at_the_next_tick_and_is_not_late(base: P.Params) -> None:
    """The node's rule for a zero stamp: stamped with the plant's next tick on arrival."""
    plant = make_plant(base)
    for _ in range(3):
        plant.tick()
    assert UNSTAMPED == 0
    assert plant.command_torque(None, 0.7, stamp_ns=plant.next_tick_ns)
    assert plant.held == (0.0, 0.0)  # not in the sample already published
    sample = plant.tick()
    assert sample.stamp_ns == T0 + 4 * dt_ns(plant) and sample.tau_m == 0.7
    assert plant.counters.late_commands == 0 and plant.counters.rejected_commands == 0
    # Alone, it times out like any stream, and the message claims no throw.
    while not plant.counters.safe_state:
        plant.tick()
    [event] = plant.pop_events()
    assert event.startswith("no command for 0.100 s (command_timeout 0.1 s): safe state")
    # Another one after the safe state is a new command, not a stale one.
    assert plant.command_torque(None, 0.2, stamp_ns=plant.next_tick_ns)
    assert not plant.counters.safe_state


def test_a_lockstep_plant_refuses_an_unstamped_command_inside_a_window_only(
        base: P.Params) -> None:
    plant = make_plant(base, **{"clock.mode": "lockstep"})
    lockstep = Lockstep(plant.config)
    assert lockstep.unstamped_problem(plant) == ""  # no window
    period = dt_ns(plant)
    lockstep.expect(Window(T0 + 10 * period, T0 + 20 * period))
    assert lockstep.unstamped_problem(plant) == ""  # its next tick comes before the window
    for _ in range(9):
        plant.tick()
    assert "inside the throw's window" in lockstep.unstamped_problem(plant)
    for _ in range(11):
        plant.tick()
    assert lockstep.unstamped_problem(plant) == ""  # after the window


def test_out_of_range_commands_are_saturated_and_counted(base: P.Params) -> None:
    plant = make_plant(base)
    p_max, tau_max = base.model["model.p_ref_max_mpa"], base.model["model.tau_motor_max"]
    cases = [("p", 1.5, p_max), ("p", -0.1, 0.0), ("t", 5.0, tau_max), ("t", -5.0, -tau_max),
             ("p", 0.4, 0.4), ("t", 1.0, 1.0)]
    for k, (channel, value, expected) in enumerate(cases):
        stamp = T0 + k * dt_ns(plant)
        if channel == "p":
            plant.command_pressure(None, value, stamp_ns=stamp)
        else:
            plant.command_torque(None, value, stamp_ns=stamp)
        plant.tick()  # applies the command stamped at t_k (held from t_k on)
        held = plant.held[0] if channel == "p" else plant.held[1]
        assert held == expected, (channel, value)
    assert plant.counters.saturations == 4


def _stream(plant: Plant, n: int, p_ref: float, tau: float, samples: list | None = None,
            lead_ticks: int = 1) -> int:
    """Send one command pair per tick, stamped ``lead_ticks`` ahead, and tick; returns
    the last stamp [ns], appends the samples to ``samples``."""
    stamp = plant.time_ns
    for _ in range(n):
        stamp = plant.time_ns + lead_ticks * dt_ns(plant)
        plant.command_pressure(None, p_ref, stamp_ns=stamp)
        plant.command_torque(None, tau, stamp_ns=stamp)
        sample = plant.tick()
        if samples is not None:
            samples.append(sample)
    return stamp


def test_hard_stops_hold(base: P.Params) -> None:
    margin = base.model["model.stop_margin"]
    low = base.model["model.theta_lower"] - margin
    high = base.model["model.theta_upper"] + margin
    plant = make_plant(base)
    samples: list = []
    _stream(plant, 200, 0.8, 2.0, samples)  # tens of N m of PAM torque: into the upper stop
    assert max(s.theta for s in samples) == high
    pinned = [s for s in samples if s.theta == high]
    assert len(pinned) > 50 and all(s.theta_dot == 0.0 for s in pinned)

    # Moving fast towards the lower stop: clamped there, then gravity lifts it back.
    plant.reset(x0=(-0.5, -5.0, 0.0))
    samples = [plant.tick() for _ in range(100)]
    assert min(s.theta for s in samples) == low
    assert samples[-1].theta > low
    # Without the stop the same motion would have left the range.
    x = np.array([-0.5, -5.0, 0.0])
    free = [x := model_period(x, np.zeros(2), 0.004, 4, plant.arm) for _ in range(20)]
    assert min(f[0] for f in free) < low


def test_silence_mid_throw_goes_to_the_safe_state_once(base: P.Params) -> None:
    plant = make_plant(base)
    plant.pop_events()
    last = _stream(plant, 50, 0.3, 0.5)
    assert plant.throw_active and plant.held == (0.3, 0.5)
    timeout_ns = int(round(base.plant["command_timeout"] * NS_PER_S))
    safe_at = None
    for _ in range(100):
        sample = plant.tick()
        if safe_at is None and plant.counters.safe_state:
            safe_at = sample
    assert safe_at is not None
    assert safe_at.stamp_ns == last + timeout_ns  # the first tick with 100 ms of silence
    assert plant.safe_since_ns == safe_at.stamp_ns == plant.commands_cover_until_ns + timeout_ns
    assert (safe_at.p_ref, safe_at.tau_m) == (0.0, 0.0)
    assert plant.counters.command_timeouts == 1
    events = plant.pop_events()
    assert len(events) == 1 and "safe state" in events[0]
    for _ in range(100):
        plant.tick()
    assert plant.pop_events() == [] and plant.counters.command_timeouts == 1
    assert plant.sample.p_ref == 0.0 and plant.sample.tau_m == 0.0
    assert plant.sample.pressure < 0.3  # venting

    # A command delivered after the timeout but stamped before it is stale: ignored.
    assert not plant.command_torque(None, 1.0, stamp_ns=safe_at.stamp_ns - dt_ns(plant))
    assert plant.counters.safe_state and plant.counters.rejected_commands == 1
    # A new stream is a new throw: the safe state is left.
    _stream(plant, 3, 0.1, 0.1)
    assert not plant.counters.safe_state and plant.held == (0.1, 0.1)


def test_stream_ending_on_the_safe_command_is_orderly(base: P.Params) -> None:
    plant = make_plant(base)
    _stream(plant, 50, 0.3, 0.5)
    _stream(plant, 5, 0.0, 0.0)
    for _ in range(100):
        plant.tick()
    assert plant.counters.command_timeouts == 0
    assert not plant.counters.safe_state and not plant.throw_active
    assert plant.pop_events() == []


def test_commands_sent_far_ahead_keep_the_throw_alive(base: P.Params) -> None:
    plant = make_plant(base)
    # The whole 0.5 s throw sent at once: silence counts from the newest stamp.
    for k in range(125):
        plant.command_torque(None, 0.5, stamp_ns=T0 + k * dt_ns(plant))
        plant.command_pressure(None, 0.2, stamp_ns=T0 + k * dt_ns(plant))
    # Newest stamp at tick 124: silence reaches the 100 ms timeout at tick 149.
    for _ in range(148):
        plant.tick()
        assert plant.counters.command_timeouts == 0
    assert plant.held == (0.2, 0.5)
    plant.tick()
    assert plant.counters.command_timeouts == 1


def test_the_longest_plan_may_be_sent_ahead_but_no_further(base: P.Params) -> None:
    longest = P.apply_overrides(base, {"task.horizon": P.PLANNER_SCHEMA["task.horizon"].high,
                                       "task.via_time": 1.0})  # the longest valid horizon
    plant = make_plant(base)
    last_stamp = T0 + int(round(longest.planner["task.horizon"] * NS_PER_S))
    assert plant.command_torque(None, 0.5, stamp_ns=last_stamp)
    assert not plant.command_torque(None, 0.5, stamp_ns=last_stamp + 1)
    assert plant.counters.rejected_commands == 1 and "ahead" in plant.last_rejection


def test_reset_clears_pending_commands_and_reseeds(base: P.Params) -> None:
    plant = make_plant(base, **{"mismatch.pressure_noise_pa": 2000.0})
    first = [plant.tick().pressure for _ in range(10)]
    plant.command_torque(None, 1.0, stamp_ns=plant.time_ns + 5 * dt_ns(plant))
    assert plant.counters.resets == 0  # construction is not a reset
    plant.reset(now_ns=T0)
    assert plant.pending == 0 and plant.time_ns == T0 and plant.counters.resets == 1
    again = [plant.tick() for _ in range(10)]
    assert all(s.tau_m == 0.0 and s.theta == 0.0 for s in again)
    assert [s.pressure for s in again] == first


def test_a_clock_jump_is_counted_and_ends_a_throw_in_the_safe_state(base: P.Params) -> None:
    plant = make_plant(base)
    plant.reanchor(T0, jump=False)  # the first anchoring
    _stream(plant, 10, 0.3, 0.5)
    assert plant.counters.clock_jumps == 0
    plant.reanchor(plant.time_ns + 2 * NS_PER_S)  # the process stalled for 2 s
    plant.tick()
    assert plant.counters.clock_jumps == 1 and plant.counters.safe_state
    assert plant.held == (0.0, 0.0)


def test_a_stall_beyond_the_jump_lag_skips_time_a_shorter_one_is_caught_up(
        base: P.Params) -> None:
    plant = make_plant(base)
    period = dt_ns(plant)
    assert not plant.skip_if_stalled(T0 + CLOCK_JUMP_LAG_NS)  # caught up by ticking
    assert plant.time_ns == T0 and plant.counters.clock_jumps == 0
    now = T0 + CLOCK_JUMP_LAG_NS + 1
    assert plant.skip_if_stalled(now)
    assert plant.counters.clock_jumps == 1 and plant.time_ns == now - period
    assert len(plant.advance_to(now)) == 1  # one tick to now, not 250 of catching up


def test_mismatch_scales_change_the_response(base: P.Params) -> None:
    def run(**overrides) -> Plant:
        plant = make_plant(base, **overrides)
        plant.reset(x0=(0.2, 0.0, 0.75))  # above the threshold: the muscle pulls
        plant.command_torque(None, 1.0, stamp_ns=plant.time_ns)
        plant.command_pressure(None, 0.75, stamp_ns=plant.time_ns)
        return plant

    nominal = run()
    assert nominal.arm == arm_model_from_params(base.model_dict())
    tau_p = nominal.sample.tau_p
    assert tau_p > 1.0
    weak = run(**{"mismatch.force_scale": 0.9})
    assert weak.arm.force_scale == 0.9
    assert weak.sample.tau_p == pytest.approx(0.9 * tau_p, rel=1e-12)
    heavy = run(**{"mismatch.inertia_scale": 1.2})
    assert heavy.arm.inertia == pytest.approx(1.2 * nominal.arm.inertia)
    sticky = run(**{"mismatch.friction_scale": 1.5})
    assert sticky.arm.friction == pytest.approx(1.5 * nominal.arm.friction)
    first = {name: p.tick() for name, p in
             (("nominal", nominal), ("weak", weak), ("heavy", heavy), ("sticky", sticky))}
    # One period from rest: the velocity gain is (torque / inertia) dt to first order.
    assert first["heavy"].theta_dot == pytest.approx(first["nominal"].theta_dot / 1.2, rel=0.02)
    assert first["weak"].theta_dot < first["nominal"].theta_dot
    more = {name: [p.tick() for _ in range(10)][-1] for name, p in
            (("nominal", nominal), ("sticky", sticky))}
    assert more["sticky"].theta_dot < more["nominal"].theta_dot


def test_pressure_noise_is_seeded_and_only_on_the_measurement(base: P.Params) -> None:
    noise = {"mismatch.pressure_noise_pa": 1000.0}
    a = make_plant(base, **noise)
    b = make_plant(base, **noise)
    c = make_plant(base, **noise, seed=7)
    quiet = make_plant(base)
    for plant in (a, b, c, quiet):
        _stream(plant, 1, 0.3, 0.2)
    runs = {id(p): [p.tick() for _ in range(2000)] for p in (a, b, c, quiet)}
    ra, rb, rc, rq = (runs[id(p)] for p in (a, b, c, quiet))
    assert [s.pressure for s in ra] == [s.pressure for s in rb]
    assert [s.pressure for s in ra] != [s.pressure for s in rc]
    errors = np.array([(s.pressure - s.pressure_true) * 1e6 for s in ra])
    assert errors.std() == pytest.approx(1000.0, rel=0.1)
    assert abs(errors.mean()) < 100.0
    # The physics uses the true pressure: the state is the noise-free plant's.
    assert [(s.theta, s.theta_dot, s.pressure_true) for s in ra] == \
        [(s.theta, s.theta_dot, s.pressure_true) for s in rq]


def test_advance_to_catches_up_whole_ticks(base: P.Params) -> None:
    plant = make_plant(base)
    period = dt_ns(plant)
    samples = plant.advance_to(T0 + 10 * period + period // 2)
    assert len(samples) == 10 and plant.time_ns == T0 + 10 * period
    assert [s.stamp_ns for s in samples] == [T0 + k * period for k in range(1, 11)]
    assert plant.advance_to(T0 + 10 * period + period - 1) == []
    assert len(plant.advance_to(T0 + 100 * period, max_ticks=7)) == 7


def test_start_state_outside_the_range_is_refused(base: P.Params) -> None:
    with pytest.raises(P.ParameterError, match="start.theta"):
        check_start_state({**base.model, "start.theta": 2.0})
    with pytest.raises(P.ParameterError, match="start.theta"):
        Plant.from_params(P.apply_overrides(base, {"start.theta": -1.0}))


def test_advance_to_takes_commands_before_each_tick(base: P.Params) -> None:
    period = dt_ns(make_plant(base))
    commands = [(T0 + k * period, 0.3 * k) for k in range(6)]
    ahead = make_plant(base)  # every command known in advance
    for stamp, tau in commands:
        ahead.command_torque(None, tau, stamp_ns=stamp)
    late = make_plant(base)  # each command delivered only just before its tick
    inbox = list(commands)

    def deliver() -> None:  # what the node does: take what arrived, then tick
        if inbox:
            stamp, tau = inbox.pop(0)
            late.command_torque(None, tau, stamp_ns=stamp)

    expected = ahead.advance_to(T0 + 6 * period)
    got = late.advance_to(T0 + 6 * period, before_tick=deliver)
    # Same physics: every command was applied from its own tick, none late.
    assert [(s.theta, s.theta_dot) for s in got] == [(s.theta, s.theta_dot) for s in expected]
    assert got[-1].theta_dot > 0.0


def test_reconfigure_keeps_state_and_time_and_changes_the_model(base: P.Params) -> None:
    plant = make_plant(base)
    _stream(plant, 20, 0.2, 1.0)
    state, time_ns = plant.state, plant.time_ns
    heavy = P.apply_overrides(base, {"mismatch.preset": "custom", "mismatch.inertia_scale": 2.0,
                                     "extra_delay_ticks": 2})
    plant.reconfigure(plant_arm(heavy.model, heavy.plant),
                      PlantConfig.from_sections(heavy.model, heavy.plant))
    np.testing.assert_array_equal(plant.state, state)
    assert plant.time_ns == time_ns and plant.held == (0.2, 1.0)
    assert plant.arm.inertia == 2.0 * base.model["model.inertia"]
    assert plant.config.extra_delay_ticks == 2


def test_presets_select_the_mismatch(base: P.Params) -> None:
    # Preset values that differ from every default, so that each one must be routed.
    preset = {"inertia_scale": 1.3, "friction_scale": 1.7, "force_scale": 0.8,
              "pressure_noise_pa": 1500.0, "static_friction": 0.04}
    hardware = make_plant(base, **{"mismatch.preset": "hardware_like",
                                   **{f"presets.hardware_like.{k}": v for k, v in preset.items()}})
    assert hardware.arm.inertia == pytest.approx(1.3 * 0.272)
    assert hardware.arm.friction == pytest.approx(1.7 * 0.169)
    assert hardware.arm.force_scale == 0.8
    assert hardware.arm.coulomb_friction == 0.04
    assert hardware.config.pressure_noise_pa == 1500.0
    # A preset wins over the individual values; custom uses them.
    ignored = make_plant(base, **{"mismatch.preset": "nominal", "mismatch.inertia_scale": 3.0,
                                  "mismatch.static_friction": 0.05})
    assert ignored.arm.inertia == pytest.approx(0.272) and ignored.arm.coulomb_friction == 0.0
    custom = make_plant(base, **{"mismatch.inertia_scale": 3.0, "mismatch.static_friction": 0.05})
    assert custom.arm.inertia == pytest.approx(3 * 0.272)
    assert custom.arm.coulomb_friction == 0.05


def test_every_mismatch_parameter_is_a_field_of_the_mismatch(base: P.Params) -> None:
    # A key added to the schema but not to Mismatch would be accepted and never act.
    for prefix in ("mismatch.", "presets.nominal.", "presets.hardware_like."):
        keys = {k.removeprefix(prefix) for k in P.PLANT_SCHEMA if k.startswith(prefix)}
        assert keys - {"preset"} == {f.name for f in fields(Mismatch)}, prefix


def test_mismatch_acts_on_top_of_the_identified_model(base: P.Params) -> None:
    # Model identification sets model.force_scale / model.coulomb_friction: the planner's arm
    # has them, and the plant's mismatch scales / adds to them.
    identified = {"model.force_scale": 0.8, "model.coulomb_friction": 0.02}
    model_arm = arm_model_from_params(P.apply_overrides(base, identified).model_dict())
    assert (model_arm.force_scale, model_arm.coulomb_friction) == (0.8, 0.02)
    plant = make_plant(base, **identified, **{"mismatch.force_scale": 0.9,
                                              "mismatch.static_friction": 0.03})
    assert plant.arm.force_scale == pytest.approx(0.72)
    assert plant.arm.coulomb_friction == pytest.approx(0.05)
    assert plant.arm._replace(force_scale=0.8, coulomb_friction=0.02) == model_arm
    nominal = make_plant(base, **identified)
    assert nominal.arm == model_arm  # no mismatch: the plant is the identified model


def test_static_friction_holds_a_small_torque(base: P.Params) -> None:
    def drift(**overrides) -> float:
        plant = make_plant(base, **overrides)
        plant.reset(x0=(0.0, 0.0, 0.0))
        plant.command_torque(None, 0.04, stamp_ns=plant.time_ns)  # below the stiction
        return max(abs(plant.tick().theta) for _ in range(100))

    assert drift(**{"mismatch.static_friction": 0.05}) < 0.5 * drift()


# ------------------------------------------------------------------------------- lockstep

MS = 1_000_000  # ns


def lockstep_plant(base: P.Params, factor: float = 1.0, **overrides) -> tuple[Plant, Lockstep]:
    plant = make_plant(base, **{"clock.mode": "lockstep", "clock.real_time_factor": factor,
                                **overrides})
    return plant, Lockstep(plant.config)


@pytest.mark.parametrize("factor", [1.0, 2.0, 0.5])
def test_lockstep_idle_ticks_at_the_real_time_factor(base: P.Params, factor: float) -> None:
    plant, clock = lockstep_plant(base, factor)
    period = dt_ns(plant)
    wall = 7 * NS_PER_S
    # The pace starts at the first decision: the first tick is due one (scaled) period on.
    first = clock.next_step(plant.time_ns, plant.newest_stamps_ns, wall)
    assert first == Step(WAIT, wall + int(period / factor))
    for k in range(1, 6):
        due = wall + int(k * period / factor)
        assert clock.next_step(plant.time_ns, plant.newest_stamps_ns, due - 1).action == WAIT
        assert clock.next_step(plant.time_ns, plant.newest_stamps_ns, due).action == TICK
        plant.tick()
    # A late caller catches up whole ticks (one decision per tick)...
    late = wall + int(8 * period / factor)
    samples, step = clock.advance(plant, lambda: late, 100)
    assert len(samples) == 3 and step.action == WAIT
    # ...but a stall beyond PACE_CATCH_UP_NS resumes the pace instead of a burst.
    stalled = late + PACE_CATCH_UP_NS + 10 * period
    samples, step = clock.advance(plant, lambda: stalled, 100)
    assert len(samples) == 1 and step == Step(WAIT, stalled + int(period / factor))


def test_lockstep_at_factor_zero_runs_as_fast_as_allowed_in_batches(base: P.Params) -> None:
    plant, clock = lockstep_plant(base, 0.0)
    samples, step = clock.advance(plant, lambda: 0, 50)
    # No wall time passed, yet 50 ticks: and the batch ends with "more is due".
    assert len(samples) == 50 and step.action == TICK
    # Each sample is published at its tick's start, before the tick is simulated.
    assert [s.stamp_ns for s in samples] == [T0 + k * dt_ns(plant) for k in range(50)]
    assert plant.time_ns == T0 + 50 * dt_ns(plant)


def test_lockstep_publishes_exact_clock_stamps_one_period_per_tick(base: P.Params) -> None:
    from pam_hybrid_msgs_py import clock_msg, ns_from_time

    odd_anchor = T0 + 123_456_789  # not a multiple of anything: float seconds would round it
    plant = Plant.from_params(P.apply_overrides(base, {"clock.mode": "lockstep",
                                                       "clock.real_time_factor": 0.0}),
                              now_ns=odd_anchor)
    clock = Lockstep(plant.config)
    published: list[int] = []
    samples, _ = clock.advance(plant, lambda: 0, 300, on_time=lambda t: published.append(
        ns_from_time(clock_msg(t).clock)))
    period = dt_ns(plant)
    # Each time as the plant reaches it (the sample at that time follows with the tick).
    assert published == [odd_anchor + k * period for k in range(1, 301)]
    assert [s.stamp_ns for s in samples] == [odd_anchor + k * period for k in range(300)]
    assert float(published[-1] / NS_PER_S) * NS_PER_S != published[-1]  # ns, not float s


def window_ahead(plant: Plant, first: int, last: int) -> Window:
    """Commands expected for the ticks ``first``..``last`` periods from now."""
    return Window(plant.time_ns + first * dt_ns(plant), plant.time_ns + last * dt_ns(plant))


def test_lockstep_in_the_window_waits_for_both_channels(base: P.Params) -> None:
    plant, clock = lockstep_plant(base, 0.0)
    period, timeout = dt_ns(plant), plant.config.wait_timeout_ns
    clock.expect(window_ahead(plant, 2, 10))
    wall = 5 * NS_PER_S
    samples, step = clock.advance(plant, lambda: wall, 100)  # idle up to the window's start
    t_k = plant.time_ns
    assert len(samples) == 2 and t_k == clock.window.start_ns
    assert step == Step(WAIT, wall + timeout, True)
    assert clock.next_step(t_k, (None, None), wall) == Step(WAIT, wall + timeout, True)
    # Only one channel, or both only up to the previous tick: still waiting (the wait's
    # deadline counts from when it began).
    assert clock.next_step(t_k, (t_k, None), wall + MS) == Step(WAIT, wall + timeout, True)
    assert clock.next_step(t_k, (t_k - period, t_k - period), wall + MS).action == WAIT
    # Both in (a float stamp's rounding counts), or stamped ahead: tick.
    assert clock.next_step(t_k, (t_k - 300, t_k), wall + 2 * MS).action == TICK
    assert clock.next_step(t_k, (t_k + 5 * period, t_k + period), wall).action == TICK
    # The window's last tick waits too; the one after it is idle again.
    end = clock.window.end_ns
    assert clock.next_step(end, (end - period, end - period), wall).action == WAIT
    assert clock.next_step(end + period, (None, None), wall).action == TICK


def test_lockstep_with_extra_delay_waits_for_the_commands_of_its_own_time(
        base: P.Params) -> None:
    """With 3 ticks of extra delay the tick at t_k applies the commands stamped t_k-3 but
    waits for those stamped t_k (the sender's reply to the sample at t_k-1): the plant never
    runs ahead of a feedback sender."""
    plant, clock = lockstep_plant(base, 0.0, extra_delay_ticks=3)
    period = dt_ns(plant)
    clock.expect(window_ahead(plant, 0, 10))
    t0, end = plant.time_ns, clock.window.end_ns
    for k in range(11):  # t0..t10: the window's own ticks wait for their own stamps
        t_k = t0 + k * period
        assert clock.next_step(t_k, (t_k - 3 * period, t_k - 3 * period), 0).action == WAIT
        assert clock.next_step(t_k, (t_k, t_k), 0).action == TICK
    # Past the window the ticks still apply its commands (to t10 + 3): they wait for its last.
    for k in range(1, 4):
        assert clock.next_step(end + k * period, (end - period, end - period), 0).action == WAIT
        assert clock.next_step(end + k * period, (end, end), 0).action == TICK
    assert clock.next_step(end + 4 * period, (None, None), 0).action == TICK  # idle again


def test_a_stream_that_stops_times_out_on_wall_time_and_the_clock_moves_on(
        base: P.Params) -> None:
    plant, clock = lockstep_plant(base, 1.0)
    period, timeout = dt_ns(plant), plant.config.wait_timeout_ns
    clock.expect(window_ahead(plant, 0, 100))
    wall = 0
    for _ in range(20):  # the sender keeps up for 20 ticks
        wall += MS
        stamp = plant.time_ns
        plant.command_pressure(None, 0.3, stamp_ns=stamp)
        plant.command_torque(None, 0.5, stamp_ns=stamp)
        samples, step = clock.advance(plant, lambda w=wall: w, 10)
        assert len(samples) == 1 and step.for_commands  # one tick, then waiting again
    stopped_at = plant.time_ns
    # Silence: the plant holds its clock for wait_timeout of wall time...
    samples, step = clock.advance(plant, lambda: wall + timeout - 1, 10)
    assert samples == [] and step == Step(WAIT, wall + timeout, True)
    assert plant.counters.command_timeouts == 0 and plant.time_ns == stopped_at
    # ...then goes to the safe state at that tick (counted once) and paces on, in the window.
    events = plant.pop_events()
    samples, step = clock.advance(plant, lambda: wall + timeout, 10)
    assert samples == [] and step.action == WAIT and not step.for_commands
    assert plant.counters.command_timeouts == 1 and plant.safe_since_ns == stopped_at
    assert plant.held == (0.0, 0.0)
    [said] = plant.pop_events()
    assert events == [] and "wall time" in said and "safe state" in said
    wall += timeout
    for _ in range(30):  # the pace of real_time_factor 1, no more waiting
        wall += period
        samples, step = clock.advance(plant, lambda w=wall: w, 10)
        assert len(samples) == 1 and not step.for_commands
    assert plant.counters.command_timeouts == 1
    assert all(s.p_ref == 0.0 and s.tau_m == 0.0 for s in samples)
    # Commands resume (a new stream): the plant waits for them again.
    resume = plant.time_ns
    plant.command_pressure(None, 0.1, stamp_ns=resume)
    plant.command_torque(None, 0.1, stamp_ns=resume)
    assert not plant.counters.safe_state
    samples, step = clock.advance(plant, lambda: wall, 10)
    assert len(samples) == 1 and step.for_commands


def test_after_a_timeout_the_dropped_commands_do_not_count_as_arrived(base: P.Params) -> None:
    plant, clock = lockstep_plant(base, 0.0)
    period, timeout = dt_ns(plant), plant.config.wait_timeout_ns
    clock.expect(window_ahead(plant, 0, 100))
    t0 = plant.time_ns
    for k in range(10):  # P_ref sent 10 ticks ahead, tau_m for the first tick only
        plant.command_pressure(None, 0.3, stamp_ns=t0 + k * period)
    plant.command_torque(None, 0.5, stamp_ns=t0)
    samples, step = clock.advance(plant, lambda: 0, 50)
    assert len(samples) == 1 and step.for_commands  # waiting for tau_m at t1
    clock.advance(plant, lambda: timeout, 1)  # times out, drops the queue, paces a tick
    assert plant.counters.command_timeouts == 1 and plant.pending == 0
    assert plant.time_ns == t0 + 2 * period  # still among the dropped P_ref stamps
    # A new stream on one channel: the plant waits for the other again, instead of
    # taking the dropped P_ref commands for arrived.
    t_k = plant.time_ns
    plant.command_torque(None, 0.5, stamp_ns=t_k)
    samples, step = clock.advance(plant, lambda: timeout, 50)
    assert samples == [] and step.for_commands
    plant.command_pressure(None, 0.2, stamp_ns=t_k)
    samples, _ = clock.advance(plant, lambda: timeout, 50)
    assert (samples[0].stamp_ns, samples[0].p_ref, samples[0].tau_m) == (t_k, 0.2, 0.5)


def test_a_timeout_on_the_safe_command_is_an_orderly_end(base: P.Params) -> None:
    # A sender that ends its stream early with the safe command (an aborted throw): the
    # plant waits, then paces on without a timeout or the safe state.
    plant, clock = lockstep_plant(base, 0.0)
    timeout = plant.config.wait_timeout_ns
    clock.expect(window_ahead(plant, 0, 100))
    plant.command_pressure(None, 0.0, stamp_ns=plant.time_ns)
    plant.command_torque(None, 0.0, stamp_ns=plant.time_ns)
    clock.advance(plant, lambda: 0, 10)
    samples, _ = clock.advance(plant, lambda: timeout, 10)
    assert len(samples) == 10 and plant.counters.command_timeouts == 0
    assert not plant.counters.safe_state and plant.pop_events() == []


def run_lockstep_throw(base: P.Params, delays_ns: list[int], late_plan_ticks: int | None = None,
                       lead_ticks: int = 1, idle_ticks: int = 10,
                       **overrides) -> tuple[list, Plant]:
    """A throw of ``len(delays_ns) - 1`` commands (then the safe command) through a lockstep
    plant at factor 0, driven as the node drives it, by a sender like the planner: on each
    /clock t it releases the commands stamped up to t + ``lead_ticks`` periods, command k
    reaching the plant ``delays_ns[k]`` of wall time later (in order).
    ``late_plan_ticks``: the plan (and with it the sender) reaches the plant only when its
    time is that many ticks past the start (None: known from the beginning); the start
    lies ``idle_ticks`` ahead. Returns the samples from the start to a little after the
    end, and the plant."""
    plant, clock = lockstep_plant(base, 0.0, **overrides)
    period, n = dt_ns(plant), len(delays_ns) - 1
    u = np.vstack([command_sequence(n), np.zeros((1, 2))])
    start = plant.time_ns + idle_ticks * period
    window = Window(start, start + n * period)
    wall, released, last_clock = 0, 0, plant.time_ns
    inbox: list[tuple[int, int]] = []  # (arrival wall ns, k), in order
    if late_plan_ticks is None:
        clock.expect(window)

    def release(up_to_ns: int) -> None:
        nonlocal released
        while released <= n and start + released * period <= up_to_ns:
            arrival = max([wall + delays_ns[released]] + [t for t, _ in inbox[-1:]])
            inbox.append((arrival, released))
            released += 1

    def deliver() -> None:  # the node's take-delivered: what has arrived by now
        if clock.window is None and plant.time_ns >= start + late_plan_ticks * period:
            clock.expect(window)
            release(last_clock + lead_ticks * period)
        while inbox and inbox[0][0] <= wall:
            _, k = inbox.pop(0)
            plant.command_pressure(None, u[k, 0], stamp_ns=start + k * period)
            plant.command_torque(None, u[k, 1], stamp_ns=start + k * period)

    def sender(time_ns: int) -> None:  # on /clock
        nonlocal last_clock
        last_clock = time_ns
        if clock.window is not None:
            release(time_ns + lead_ticks * period)

    def read_wall() -> int:
        return wall

    samples: list = []
    while plant.time_ns <= window.end_ns + 5 * period:
        got, step = clock.advance(plant, read_wall, 50, before_step=deliver, on_time=sender)
        samples += got
        if step.action == WAIT:  # the node sleeps until an arrival or the wake-up time
            wall = min([step.wake_ns] + [t for t, _ in inbox[:1]])
    return [s for s in samples if start <= s.stamp_ns <= window.end_ns + 5 * period], plant


def test_a_lockstep_throw_does_not_depend_on_how_fast_the_sender_runs(base: P.Params) -> None:
    n = 150
    rng = np.random.default_rng(11)
    timeout = int(base.plant["clock.wait_timeout"] * NS_PER_S)
    prompt, _ = run_lockstep_throw(base, [0] * (n + 1))
    # A sender taking up to 90 % of the wait timeout per command, at random.
    slow, plant = run_lockstep_throw(base, list(rng.integers(0, int(0.9 * timeout), n + 1)))
    assert len(prompt) == n + 6 and slow == prompt  # every sample equal, to the last bit
    # Each sample holds the command stamped at its time (the plan's u_k), and moved the arm.
    u = command_sequence(n)
    assert [(s.p_ref, s.tau_m) for s in slow[:n]] == [tuple(row) for row in u]
    assert max(s.theta for s in slow) > 0.05
    assert plant.counters.late_commands == 0 and plant.counters.command_timeouts == 0


def test_a_lockstep_throw_has_the_same_noise_however_long_the_plant_idled_before(
        base: P.Params) -> None:
    noisy = {"mismatch.pressure_noise_pa": 2000.0}
    throws = [run_lockstep_throw(base, [0] * 61, idle_ticks=idle, **noisy)[0]
              for idle in (10, 37)]
    # Equal but for the stamps (the second started 27 ticks later).
    first, second = ([s[1:] for s in throw] for throw in throws)
    assert first == second
    assert len({s.pressure - s.pressure_true for s in throws[0]}) == len(throws[0])  # noisy


def test_the_noise_of_a_sample_is_set_by_its_time_from_the_origin_before_it_too(
        base: P.Params) -> None:
    # The planner feeds its first command back from the sample before the window: that
    # sample's noise, too, must not depend on the idle ticks before it.
    noisy = {"mismatch.pressure_noise_pa": 2000.0}
    noise = []
    for idle in (10, 37):
        plant = make_plant(base, **noisy)
        for _ in range(idle):
            plant.tick()
        origin = plant.time_ns + 3 * dt_ns(plant)
        plant.reseed(origin)
        samples = [plant.tick() for _ in range(6)]  # origin - 2 .. origin + 3 periods
        noise.append([(s.stamp_ns - origin, s.pressure - s.pressure_true) for s in samples])
        assert plant.noise_pa(origin) == plant.noise_pa(origin)  # a function of the time
    assert noise[0] == noise[1]
    assert len({n for _, n in noise[0]}) == 6  # and noisy
    other = make_plant(base, **noisy, seed=7)
    other.reseed(T0)
    assert other.noise_pa(T0) != make_plant(base, **noisy).noise_pa(T0)  # the seed counts


def test_a_sender_without_lead_gets_the_same_throw(base: P.Params) -> None:
    # /clock t comes before the plant waits for the commands of t: a sender may send them
    # on /clock t itself (no lead), and the throw is the same.
    rng = np.random.default_rng(5)
    ahead, _ = run_lockstep_throw(base, [0] * 81)
    on_time, plant = run_lockstep_throw(base, list(rng.integers(0, 10**8, 81)), lead_ticks=0)
    assert on_time == ahead
    assert plant.counters.command_timeouts == 0 and plant.counters.late_commands == 0


def test_a_plan_that_arrives_after_its_start_makes_late_commands_counted(
        base: P.Params) -> None:
    # The factor-0 race: the plant idled past the plan's start before the plan came. The
    # commands for the ticks already simulated apply late (counted); from the tick the
    # plan reached the plant on, lockstep again: no timeout.
    late_by = 4
    samples, plant = run_lockstep_throw(base, [0] * 101, late_plan_ticks=late_by)
    period = dt_ns(plant)
    assert plant.counters.late_commands == 2 * late_by  # both channels
    assert plant.max_command_lateness_ns == late_by * period
    assert plant.counters.command_timeouts == 0
    on_time, _ = run_lockstep_throw(base, [0] * 101)
    assert samples[:late_by] != on_time[:late_by]  # the first ticks ran without commands
    assert samples[late_by].tau_m == on_time[late_by].tau_m  # then the plan's commands


def test_a_window_too_far_ahead_or_backwards_is_refused(base: P.Params) -> None:
    plant = make_plant(base)
    now = plant.time_ns
    assert Window(now, now + NS_PER_S).problem(now) == ""
    assert "before it starts" in Window(now, now - 1).problem(now)
    assert "ahead" in Window(now + MAX_COMMAND_LEAD_NS + 1, now + MAX_COMMAND_LEAD_NS + 2).problem(
        now)
    plant.reject_plan("plan without points")
    assert plant.counters.rejected_plans == 1 and plant.last_rejection == "plan without points"


def test_docs_list_every_counter_of_the_plant() -> None:
    text = (Path(__file__).resolve().parents[2] / "docs" / "interfaces.md").read_text()
    assert [f.name for f in fields(Counters) if f"`{f.name}`" not in text] == []
