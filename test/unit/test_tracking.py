"""The tracking library: alignment and the throw summary against hand-computed values."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from pam_hybrid_control.analysis.tracking import (
    CSV_COLUMNS,
    PlanError,
    ThrowTracker,
    counters_from_status,
    plan_from_messages,
    same_step,
)
from pam_hybrid_control.analysis.tracking_files import tracking_files
from pam_hybrid_msgs_py.wire import STAMP_TOLERANCE_NS, json_safe, to_json

START = 100.0
PERIOD = 0.004
N = 4
CHANNELS = ("pam_pressure", "pam_pressure_command", "pam_torque")
THETA_PLAN = [0.0, 0.1, 0.2, 0.3, 0.4]
THETA_DOT_PLAN = [0.0, 1.0, 2.0, 3.0, 4.0]
TAU_PLAN = [0.5, -0.5, 1.0, 0.0, 0.0]
# Offsets of the measured angle from the plan, per step.
OFFSETS = [0.01, -0.02, 0.03, -0.04, 0.05]


def event(**changes):
    base = {"event": "started", "throw_id": "t1", "mode": "pressure",
            "execution": "feedforward", "start_time": START, "period": PERIOD, "horizon": N,
            "via_index": 2, "targets": {"via": {"theta": 0.25, "theta_dot": 1.0},
                                        "final": {"theta": 0.4, "theta_dot": 5.0}},
            "plan": {"status": "converged", "cost": 1.5}}
    base.update(changes)
    return base


def reference(start=START, points=N + 1):
    return {"start": start, "joint_names": ["pam_joint"],
            "t": [k * PERIOD for k in range(points)],
            "positions": [[THETA_PLAN[k]] for k in range(points)],
            "velocities": [[THETA_DOT_PLAN[k]] for k in range(points)],
            "effort": [[TAU_PLAN[k]] for k in range(points)]}


def pam(start=START):
    # Pa on the wire: 0.1 MPa steps; the torque channel in N m.
    return {"start": start, "joint_names": list(CHANNELS),
            "t": [k * PERIOD for k in range(N + 1)],
            "positions": [[1e5 * k, 2e5 * k, 0.3 * k] for k in range(N + 1)],
            "velocities": [[] for _ in range(N + 1)], "effort": [[] for _ in range(N + 1)]}


def make_plan(**changes):
    return plan_from_messages(event(**changes), reference(), pam(), CHANNELS,
                              lambda pa: pa / 1e6)


def fill(tracker, offsets=OFFSETS, jitter=None, skip=()):
    for k in range(N + 1):
        if k in skip:
            continue
        stamp = START + k * PERIOD + (jitter[k] if jitter else 0.0)
        tracker.add_joint_state(stamp, THETA_PLAN[k] + offsets[k], THETA_DOT_PLAN[k] + 0.5,
                                effort=2.0)
        tracker.add_pressure(stamp, 0.1 * (k + 1))


def test_plan_from_messages_converts_the_pressure_channels():
    plan = make_plan()
    assert plan.horizon == N and plan.via_index == 2
    assert plan.end_time == pytest.approx(START + N * PERIOD)
    np.testing.assert_allclose(plan.theta, THETA_PLAN)
    np.testing.assert_allclose(plan.pressure, [0.0, 0.1, 0.2, 0.3, 0.4])  # MPa
    np.testing.assert_allclose(plan.pressure_command, [0.0, 0.2, 0.4, 0.6, 0.8])
    np.testing.assert_allclose(plan.tau_p, [0.0, 0.3, 0.6, 0.9, 1.2])  # not converted
    assert plan.planner_summary == {"status": "converged", "cost": 1.5}


@pytest.mark.parametrize("bad, why", [
    ({"start_time": None}, "start_time"),
    ({"period": -1.0}, "period"),
    ({"horizon": 0}, "horizon"),
    ({"via_index": 9}, "via_index"),
    ({"targets": {"via": {"theta": 0.1}}}, "targets.via"),
    ({"targets": {"via": {"theta": math.nan, "theta_dot": 0.0},
                  "final": {"theta": 0.0, "theta_dot": 0.0}}}, "not finite"),
])
def test_bad_started_events_are_plan_errors(bad, why):
    with pytest.raises(PlanError, match=why.replace(".", r"\.")):
        plan_from_messages(event(**bad), reference(), pam(), CHANNELS, lambda pa: pa / 1e6)


def test_a_reference_of_another_throw_or_too_short_is_refused():
    with pytest.raises(PlanError, match="not the same throw"):
        plan_from_messages(event(), reference(start=START + 1.0), pam(), CHANNELS,
                           lambda pa: pa)
    with pytest.raises(PlanError, match="points"):
        plan_from_messages(event(), reference(points=N), pam(), CHANNELS, lambda pa: pa)
    with pytest.raises(PlanError, match="no plan reference"):
        plan_from_messages(event(), None, pam(), CHANNELS, lambda pa: pa)


def test_a_pam_plan_of_another_throw_leaves_planned_pressure_unknown():
    plan = plan_from_messages(event(), reference(), pam(start=START - 5.0), CHANNELS,
                              lambda pa: pa / 1e6)
    assert np.isnan(plan.pressure).all()


def test_summary_matches_hand_computed_metrics():
    tracker = ThrowTracker(make_plan(), tau_motor_max=2.0)
    tracker.set_baseline_counters({"saturations": 3, "rejected_commands": 0,
                                   "command_timeouts": 0})
    # Motor commands, stamped with the time they apply at: the one for 100.004 is
    # beyond the limit (clipped to -2), the one for 100.010 applies from tick 3 on.
    tracker.add_motor_command(START, 1.0)
    tracker.add_motor_command(START + 0.004, -3.0)
    tracker.add_motor_command(START + 0.010, 0.5)
    tracker.add_motor_command(START + 0.002, math.nan)  # rejected by the plant: ignored
    fill(tracker)
    tracker.add_counters({"saturations": 5, "rejected_commands": 0, "command_timeouts": 0})
    tracker.close("finished")
    s = tracker.summary()

    assert s["complete"] is True and s["end_reason"] == "finished"
    assert s["aborted_reason"] is None and s["incomplete_reason"] is None
    assert (s["samples"], s["expected_samples"], s["missing_samples"]) == (5, 5, 0)
    assert s["mean_abs_error_theta_rad"] == pytest.approx(0.03)
    assert s["rms_error_theta_rad"] == pytest.approx(0.01 * math.sqrt(11.0))
    assert s["max_abs_error_theta_rad"] == pytest.approx(0.05)
    assert s["mean_abs_error_theta_dot_rad_s"] == pytest.approx(0.5)
    # via (k = 2): theta 0.23 vs 0.25, theta_dot 2.5 vs 1.0; final (k = 4): 0.45 vs 0.4, 4.5 vs 5
    assert s["via_error"]["theta"] == pytest.approx(-0.02)
    assert s["via_error"]["theta_dot"] == pytest.approx(1.5)
    assert s["final_error"]["theta"] == pytest.approx(0.05)
    assert s["final_error"]["theta_dot"] == pytest.approx(-0.5)
    # Measured P over k = 0..N-1: 0.1 + 0.2 + 0.3 + 0.4 MPa.
    assert s["sum_P_MPa"] == pytest.approx(1.0)
    assert s["planned_sum_P_MPa"] == pytest.approx(0.6)
    # Applied tau_m per tick: 1, -2 (clipped), -2 (held), 0.5 -> 1 + 2 + 2 + 0.5.
    assert s["sum_abs_tau_m_Nm"] == pytest.approx(5.5)
    assert s["planned_sum_abs_tau_m_Nm"] == pytest.approx(2.0)
    assert (s["saturations"], s["rejected_commands"], s["command_timeouts"]) == (2, 0, 0)
    assert (s["mode"], s["execution"], s["throw_id"]) == ("pressure", "feedforward", "t1")
    assert s["plan"]["status"] == "converged"
    json.dumps(s, allow_nan=False)  # plain JSON
    assert all(type(v) in (float, int, bool, str, dict, type(None)) for v in s.values())


def test_rows_hold_plan_measurement_and_applied_torques():
    tracker = ThrowTracker(make_plan(), tau_motor_max=2.0)
    tracker.add_motor_command(START, 1.0)
    tracker.add_pressure_command(START + PERIOD, 0.7)
    fill(tracker)
    rows = tracker.rows()
    assert len(rows) == N + 1 and list(rows[0]) == list(CSV_COLUMNS)
    assert rows[2]["error_theta_rad"] == pytest.approx(0.03)
    assert rows[0]["P_ref_commanded_MPa"] is None and rows[1]["P_ref_commanded_MPa"] == 0.7
    assert rows[3]["tau_m_applied_Nm"] == 1.0
    # effort 2.0 measured = tau_m + tau_p -> tau_p = 1.0
    assert rows[3]["tau_p_measured_Nm"] == pytest.approx(1.0)
    assert rows[3]["P_planned_MPa"] == pytest.approx(0.3)


def test_with_a_plant_input_delay_the_commands_apply_that_many_periods_late():
    # The plant says extra_delay_ticks 1: at step k it applies the commands stamped k - 1,
    # and the measured muscle torque is effort minus that torque, not the newest one.
    tracker = ThrowTracker(make_plan(), tau_motor_max=2.0)
    tracker.add_counters(counters_from_status({"extra_delay_ticks": "1", "resets": "0"}))
    for k in range(N + 1):
        tracker.add_motor_command(START + k * PERIOD, 0.1 * k)
        tracker.add_pressure_command(START + k * PERIOD, 0.5 + 0.1 * k)
    fill(tracker)
    rows = tracker.rows()
    assert tracker.input_delay_ticks == 1
    assert rows[0]["tau_m_applied_Nm"] == 0.0 and rows[0]["P_ref_commanded_MPa"] is None
    assert [r["tau_m_applied_Nm"] for r in rows[1:]] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert [r["P_ref_commanded_MPa"] for r in rows[1:]] == pytest.approx([0.5, 0.6, 0.7, 0.8])
    assert rows[3]["tau_p_measured_Nm"] == pytest.approx(2.0 - 0.2)


def test_alignment_tolerates_jitter_and_reports_missing_samples():
    tracker = ThrowTracker(make_plan())
    jitter = [0.0015, -0.0019, 0.001, -0.0005, 0.0019]  # < half a period
    fill(tracker, jitter=jitter, skip=(1,))
    tracker.close("finished")
    s = tracker.summary()
    assert s["samples"] == 4 and s["missing_samples"] == 1
    assert s["complete"] is False and "1 of 5 samples missing" in s["incomplete_reason"]
    assert s["mean_abs_error_theta_rad"] == pytest.approx((0.01 + 0.03 + 0.04 + 0.05) / 4)
    assert s["sum_P_MPa"] == pytest.approx(0.1 + 0.3 + 0.4)  # k = 1 was not measured
    assert s["pressure_samples"] == 3


def test_duplicates_keep_the_sample_nearest_its_step_and_outsiders_are_ignored():
    tracker = ThrowTracker(make_plan())
    assert tracker.add_joint_state(START - PERIOD, 9.0, 9.0) is None  # before the plan
    assert tracker.add_joint_state(START + (N + 1) * PERIOD, 9.0, 9.0) is None  # after it
    assert tracker.add_joint_state(START, math.nan, 0.0) is None
    first = tracker.add_joint_state(START + 2 * PERIOD + 0.0015, 0.5, 2.0)
    assert first is not None and first.k == 2 and first.error_theta == pytest.approx(0.3)
    closer = tracker.add_joint_state(START + 2 * PERIOD - 0.0003, 0.25, 2.0)
    assert closer is not None and closer.error_theta == pytest.approx(0.05)
    assert tracker.add_joint_state(START + 2 * PERIOD + 0.001, 0.9, 2.0) is None  # farther
    assert tracker.samples == 1 and tracker.ignored_samples == 4
    assert tracker.summary()["max_abs_error_theta_rad"] == pytest.approx(0.05)


def test_aborted_throw_is_incomplete_with_its_reason_and_ignores_later_samples():
    tracker = ThrowTracker(make_plan())
    fill(tracker)
    tracker.close("aborted", "plant restarted")
    assert tracker.add_joint_state(START, 0.0, 0.0) is None
    s = tracker.summary()
    assert s["complete"] is False and s["aborted_reason"] == "plant restarted"
    assert s["samples"] == 5


def test_stopped_throw_is_incomplete_even_with_every_sample():
    tracker = ThrowTracker(make_plan())
    fill(tracker)
    tracker.close("stopped", "monitor shut down")
    s = tracker.summary()
    assert s["complete"] is False and s["end_reason"] == "stopped"
    assert "monitor shut down" in s["incomplete_reason"]


def test_a_throw_that_timed_out_with_samples_missing_says_why_it_ended():
    tracker = ThrowTracker(make_plan())
    fill(tracker, skip=(3, 4))
    tracker.close("timeout", "the clock stood still at 100.008 s for 5.0 s of wall time")
    assert tracker.summary()["incomplete_reason"] == (
        "2 of 5 samples missing (the clock stood still at 100.008 s for 5.0 s of wall time)")


def test_every_sample_without_a_finished_event_is_incomplete():
    # A planner killed mid-throw: the plant went on (safe state) and every sample came.
    tracker = ThrowTracker(make_plan())
    fill(tracker)
    tracker.close("timeout", "no 'finished' event within 1 s after the horizon")
    s = tracker.summary()
    assert s["complete"] is False and s["end_reason"] == "timeout"
    assert s["incomplete_reason"].startswith("no 'finished' event from the planner")


@pytest.mark.parametrize(("counter", "why"), [("command_timeouts", "timed out waiting"),
                                              ("clock_jumps", "skipped time"),
                                              ("resets", "was reset")])
def test_a_plant_timeout_or_clock_jump_during_the_throw_makes_it_incomplete(counter, why):
    tracker = ThrowTracker(make_plan())
    tracker.set_baseline_counters({counter: 2})
    fill(tracker)
    tracker.add_counters({counter: 3})
    tracker.close("finished")
    s = tracker.summary()
    assert s["complete"] is False and why in s["incomplete_reason"] and s[counter] == 1


def test_an_empty_throw_is_json_safe_with_nulls():
    plan = plan_from_messages(event(), reference(), None, CHANNELS, lambda pa: pa)
    tracker = ThrowTracker(plan)
    tracker.close("timeout", "no finished event")
    s = tracker.summary()
    text = json.dumps(s, allow_nan=False)
    assert s["mean_abs_error_theta_rad"] is None and s["sum_P_MPa"] is None
    assert s["via_error"] == {"theta": None, "theta_dot": None}
    assert s["planned_sum_P_MPa"] is None and s["saturations"] is None
    assert "NaN" not in text


def test_counters_of_a_restarted_plant_count_from_the_restart():
    tracker = ThrowTracker(make_plan())
    tracker.set_baseline_counters({"saturations": 10, "command_timeouts": 4})
    tracker.add_counters({"saturations": 2, "command_timeouts": 5})
    s = tracker.summary()
    assert s["saturations"] == 2 and s["command_timeouts"] == 1


def test_json_safe_handles_numpy_and_non_finite_values():
    value = json_safe({"a": np.float64(1.5), "b": np.array([1.0, np.inf]), "c": (np.int64(2),),
                       "d": np.bool_(True), "e": -math.inf, 3: np.float32(0.5)})
    assert value == {"a": 1.5, "b": [1.0, None], "c": [2], "d": True, "e": None, "3": 0.5}
    assert type(value["c"][0]) is int and type(value["d"]) is bool


def test_to_json_writes_nan_and_inf_as_null_and_refuses_what_json_cannot_hold():
    text = to_json({"nan": math.nan, "inf": np.float64(np.inf), "row": np.array([np.nan, 2.0]),
                    "n": np.int32(7), "ok": np.bool_(False)})
    assert text == '{"nan": null, "inf": null, "row": [null, 2.0], "n": 7, "ok": false}'
    with pytest.raises(TypeError, match="set"):
        to_json({"a": {1, 2}})


def test_same_step_is_within_half_a_period():
    assert same_step(START, START + 0.5 * PERIOD, PERIOD)
    assert same_step(START + 0.49 * PERIOD, START, PERIOD)
    assert not same_step(START, START + 0.51 * PERIOD, PERIOD)
    assert not same_step(START, START - 0.51 * PERIOD, PERIOD)


def test_counters_from_status_keeps_the_counters_and_the_worst_figures():
    status = {"saturations": "4", "command_timeouts": "x", "ticks": "9", "resets": "1",
              "late_commands": "12", "max_command_lateness_ns": "4000000",
              "max_tick_lag_ms": "1.25", "clock_mode": "wall"}
    assert counters_from_status(status) == {"saturations": 4, "resets": 1, "late_commands": 12,
                                            "max_command_lateness_ns": 4_000_000,
                                            "max_tick_lag_ms": 1.25}
    assert counters_from_status(None) is None


def finished_throw(baseline, end, execution_stats=None):
    tracker = ThrowTracker(make_plan())
    tracker.set_baseline_counters(baseline)
    fill(tracker)
    if end is not None:
        tracker.add_counters(end)
    tracker.execution_stats = execution_stats
    tracker.close("finished")
    return tracker.summary()


QUIET = {"late_commands": 3, "clock_jumps": 0, "command_timeouts": 0}


def test_timing_is_ok_when_nothing_was_late_during_the_throw():
    # Late commands before the throw (3) are not this throw's.
    s = finished_throw(QUIET, QUIET, {"stale_measurements": 0, "commands": 4})
    assert s["complete"] is True and s["timing"] == "ok" and s["timing_issues"] == {}
    assert s["late_commands"] == 0


def test_late_commands_and_stale_measurements_degrade_the_timing_of_a_complete_throw():
    s = finished_throw(QUIET, dict(QUIET, late_commands=7),
                       {"stale_measurements": 2, "commands": 4})
    assert s["complete"] is True  # every sample, finished: complete, but not on time
    assert s["timing"] == "degraded" and s["late_commands"] == 4
    assert s["timing_issues"] == {"late_commands": 4, "stale_measurements": 2}


@pytest.mark.parametrize("counter", ["clock_jumps", "command_timeouts"])
def test_a_stalled_or_silent_plant_degrades_the_timing(counter):
    s = finished_throw(QUIET, dict(QUIET, **{counter: 1}))
    assert s["timing"] == "degraded" and s["timing_issues"] == {counter: 1}
    assert s["complete"] is False


def test_timing_is_unknown_without_the_plants_late_command_counter():
    assert finished_throw(None, None)["timing"] == "unknown"
    older_plant = {"saturations": 0, "clock_jumps": 0}  # no late_commands key
    assert finished_throw(older_plant, older_plant)["timing"] == "unknown"
    # ...unless what it does report shows a degraded throw.
    s = finished_throw(None, None, {"stale_measurements": 5})
    assert s["timing"] == "degraded" and s["timing_issues"] == {"stale_measurements": 5}


def test_the_worst_lateness_of_the_throw_is_taken_when_it_or_its_count_changed():
    before = {"late_commands": 1, "max_command_lateness_ns": 2_000_000, "max_tick_lag_ms": 3.0}
    worse = finished_throw(before, dict(before, late_commands=2,
                                        max_command_lateness_ns=6_000_000, max_tick_lag_ms=4.5))
    assert worse["max_command_lateness_ns"] == 6_000_000 and worse["max_tick_lag_ms"] == 4.5
    # A late command no worse than the worst since the reset: that worst bounds it.
    bounded = finished_throw(before, dict(before, late_commands=2))
    assert bounded["max_command_lateness_ns"] == 2_000_000
    # Nothing late in the throw: 0, whatever happened before it.
    quiet = finished_throw(before, before)
    assert quiet["max_command_lateness_ns"] == 0 and quiet["max_tick_lag_ms"] == 0
    # After a reset the plant's worst starts again: its value is the throw's.
    reset = finished_throw(before, dict(before, max_command_lateness_ns=0, max_tick_lag_ms=0.5))
    assert reset["max_tick_lag_ms"] == 0.5
    assert finished_throw(None, None)["max_command_lateness_ns"] is None


def test_held_commands_follow_the_plants_stamp_tolerance():
    # A command stamped a little after a tick is that tick's while within the plant's
    # tolerance (float stamps), the next tick's beyond it.
    tolerance = STAMP_TOLERANCE_NS * 1e-9
    tracker = ThrowTracker(make_plan())
    tracker.add_motor_command(START + PERIOD + 0.8 * tolerance, 1.5)
    tracker.add_motor_command(START + 3 * PERIOD + 1.2 * tolerance, -0.5)
    tracker.add_pressure_command(START + 2 * PERIOD + 0.8 * tolerance, 0.3)
    np.testing.assert_array_equal(tracker.applied_motor_torque(), [0.0, 1.5, 1.5, 1.5, -0.5])
    held = tracker.held_pressure_command()
    assert np.isnan(held[:2]).all() and list(held[2:]) == [0.3, 0.3, 0.3]


def test_tracking_files_hold_the_rows_as_csv_and_a_figure():
    tracker = ThrowTracker(make_plan())
    fill(tracker, skip=(2,))
    tracker.close("finished")
    summary, files = tracking_files(tracker.summary(), tracker.rows())
    assert sorted(files) == ["tracking.csv", "tracking.png"] and "plot_error" not in summary
    table = list(csv.DictReader(io.StringIO(files["tracking.csv"].decode())))
    assert list(table[0]) == list(CSV_COLUMNS) and len(table) == N + 1
    assert float(table[3]["error_theta_rad"]) == pytest.approx(-0.04)
    assert table[2]["theta_measured_rad"] == ""  # not measured: an empty cell
    assert files["tracking.png"][:8] == b"\x89PNG\r\n\x1a\n"


def test_a_figure_that_cannot_be_drawn_is_reported_and_the_csv_is_kept():
    tracker = ThrowTracker(make_plan())
    tracker.close("timeout")
    rows = [dict(row, error_theta_rad="not a number") for row in tracker.rows()]
    summary, files = tracking_files(tracker.summary(), rows)
    assert sorted(files) == ["tracking.csv"]
    assert summary["plot_error"].startswith("plot failed: TypeError")
