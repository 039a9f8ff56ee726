"""The outcome figures of a throw summary: SI keys, exact text, levels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pam_hybrid_control.analysis.outcome import (
    FIGURES,
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    TEXT_FIGURES,
    outcome,
)
from pam_hybrid_control.analysis.tracking import ThrowPlan, ThrowTracker

START, PERIOD, N = 50.0, 0.004, 3
QUIET = {"late_commands": 0, "clock_jumps": 0, "command_timeouts": 0}


def tracked_summary(end_counters=QUIET, finish: bool = True, stale: int = 0) -> dict:
    """A real tracker's summary: angle 0.01 rad above a ramp plan, 0.2 MPa, tau_m 0.5."""
    theta = np.array([0.0, 0.1, 0.2, 0.3])
    plan = ThrowPlan("t7", "pressure", "feedback", START, PERIOD, N, 2, (0.2, 1.0), (0.3, 2.0),
                     theta, np.full(N + 1, 1.0), np.full(N + 1, 0.5), np.full(N + 1, 0.2),
                     np.full(N + 1, 0.3), np.zeros(N + 1),
                     {"cost": 8.23, "solve_time_s": 12.5})
    tracker = ThrowTracker(plan)
    tracker.set_baseline_counters(QUIET)
    for k in range(N + 1):
        t = START + k * PERIOD
        tracker.add_joint_state(t, theta[k] + 0.01, 1.5, 0.5)
        tracker.add_pressure(t, 0.2)
        tracker.add_motor_command(t, 0.5)
    tracker.add_counters(end_counters)
    tracker.execution_stats = {"stale_measurements": stale}
    tracker.close("finished" if finish else "stopped", "" if finish else "shut down")
    return dict(tracker.summary(), record_path="/records/x_pressure")


def test_the_figures_are_the_summarys_in_si_units_as_exact_text():
    summary = tracked_summary()
    result = outcome(summary)
    assert list(result.values) == list(FIGURES)
    values = result.values
    assert float(values["mean_abs_error_theta_rad"]) == summary["mean_abs_error_theta_rad"]
    assert float(values["via_error_theta_dot_rad_s"]) == 0.5
    assert float(values["final_error_theta_rad"]) == summary["final_error"]["theta"]
    assert float(values["sum_P_Pa"]) == pytest.approx(3 * 0.2e6, rel=1e-12)  # Pa, not MPa
    assert float(values["sum_abs_tau_m_Nm"]) == 1.5
    assert values["plan_cost"] == "8.23" and values["plan_solve_time_s"] == "12.5"
    assert values["complete"] == "true" and values["timing"] == "ok"
    assert values["throw_id"] == "t7" and values["record_path"] == "/records/x_pressure"
    assert values["late_commands"] == "0" and values["stale_measurements"] == "0"
    assert result.level == LEVEL_OK and result.message == "complete, timing ok"


def test_a_complete_throw_with_late_commands_is_a_warning_naming_them():
    summary = tracked_summary(dict(QUIET, late_commands=4), stale=2)
    result = outcome(summary)
    assert result.level == LEVEL_WARN
    assert result.message == "complete, timing degraded: late_commands 4, stale_measurements 2"
    assert result.values["timing"] == "degraded" and result.values["late_commands"] == "4"


def test_an_incomplete_throw_is_an_error_and_unmeasured_figures_are_nan_or_empty():
    result = outcome(tracked_summary(finish=False))
    assert result.level == LEVEL_ERROR and result.message == "incomplete: stopped: shut down"
    empty = outcome({"complete": False, "end_reason": "timeout"})
    assert empty.level == LEVEL_ERROR and empty.message == "incomplete: timeout"
    for key, text in empty.values.items():
        if key in ("complete", "end_reason"):
            continue
        assert text == ("" if key in TEXT_FIGURES else "nan"), key


def test_docs_list_every_figure():
    text = (Path(__file__).resolve().parents[2] / "docs" / "interfaces.md").read_text()
    assert [key for key in FIGURES if f"`{key}`" not in text] == []
