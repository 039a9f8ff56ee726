"""A throw's outcome as flat key/value figures, for typed views of the summary.

Pure Python (no ROS): :func:`outcome` picks the figures a user plots or compares from
a throw summary (:meth:`pam_hybrid_control.analysis.tracking.ThrowTracker.summary`,
the monitor's, with ``record_path``) into one flat mapping, SI units in the key names
(pressure in Pa, as on the wire), and judges the throw's level. The monitor publishes
them as ``diagnostic_msgs/KeyValue`` pairs on ``tracking/summary``; the JSON summary
stays the full account.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pam_hybrid_control.analysis.tracking import TIMING_OK
from pam_hybrid_msgs_py.wire import pa_from_mpa

__all__ = ["Outcome", "outcome", "FIGURES", "TEXT_FIGURES", "LEVEL_OK", "LEVEL_WARN", "LEVEL_ERROR"]

LEVEL_OK = "ok"  # complete, timing ok
LEVEL_WARN = "warn"  # complete, timing degraded or unknown
LEVEL_ERROR = "error"  # incomplete


def _get(*path: str) -> Callable[[dict[str, Any]], Any]:
    def get(summary: dict[str, Any]) -> Any:
        value: Any = summary
        for key in path:
            value = value.get(key) if isinstance(value, dict) else None
        return value
    return get


def _scaled(scale: Callable[[float], float], *path: str) -> Callable[[dict[str, Any]], Any]:
    get = _get(*path)

    def scaled(summary: dict[str, Any]) -> Any:
        value = get(summary)
        return None if value is None else scale(value)
    return scaled


# Key (unit in the name) -> where its value is in the summary.
FIGURES: dict[str, Callable[[dict[str, Any]], Any]] = {
    "throw_id": _get("throw_id"),
    "mode": _get("mode"),
    "execution": _get("execution"),
    "complete": _get("complete"),
    "timing": _get("timing"),
    "end_reason": _get("end_reason"),
    "samples": _get("samples"),
    "expected_samples": _get("expected_samples"),
    "mean_abs_error_theta_rad": _get("mean_abs_error_theta_rad"),
    "max_abs_error_theta_rad": _get("max_abs_error_theta_rad"),
    "mean_abs_error_theta_dot_rad_s": _get("mean_abs_error_theta_dot_rad_s"),
    "max_abs_error_theta_dot_rad_s": _get("max_abs_error_theta_dot_rad_s"),
    "via_error_theta_rad": _get("via_error", "theta"),
    "via_error_theta_dot_rad_s": _get("via_error", "theta_dot"),
    "final_error_theta_rad": _get("final_error", "theta"),
    "final_error_theta_dot_rad_s": _get("final_error", "theta_dot"),
    "sum_P_Pa": _scaled(pa_from_mpa, "sum_P_MPa"),
    "sum_abs_tau_m_Nm": _get("sum_abs_tau_m_Nm"),
    "plan_cost": _get("plan", "cost"),
    "plan_solve_time_s": _get("plan", "solve_time_s"),
    "late_commands": _get("late_commands"),
    "max_command_lateness_s": _scaled(lambda ns: ns * 1e-9, "max_command_lateness_ns"),
    "clock_jumps": _get("clock_jumps"),
    "command_timeouts": _get("command_timeouts"),
    "stale_measurements": _get("execution_stats", "stale_measurements"),
    "record_path": _get("record_path"),
}
# The figures that are text, not numbers (what was not measured is then empty, not nan).
TEXT_FIGURES = frozenset({"throw_id", "mode", "execution", "timing", "end_reason",
                          "record_path"})


@dataclass(frozen=True)
class Outcome:
    """``level`` (:data:`LEVEL_OK` | :data:`LEVEL_WARN` | :data:`LEVEL_ERROR`), a one-line
    ``message`` and the :data:`FIGURES` as text: numbers exact (``repr``), booleans
    ``true``/``false``, what was not measured ``nan`` (a number) or empty (text)."""

    level: str
    message: str
    values: dict[str, str]


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else "nan"
    return str(value)


def outcome(summary: dict[str, Any]) -> Outcome:
    """The outcome figures of a throw ``summary`` (see the module docstring)."""
    values = {}
    for key, get in FIGURES.items():
        value = get(summary)
        if value is None:
            values[key] = "" if key in TEXT_FIGURES else "nan"
        else:
            values[key] = _text(value)
    timing = summary.get("timing")
    if not summary.get("complete"):
        level = LEVEL_ERROR
        message = f"incomplete: {summary.get('incomplete_reason') or summary.get('end_reason')}"
    elif timing != TIMING_OK:
        level = LEVEL_WARN
        issues = summary.get("timing_issues") or {}
        message = f"complete, timing {timing}" + (
            ": " + ", ".join(f"{name} {count}" for name, count in issues.items())
            if issues else "")
    else:
        level, message = LEVEL_OK, "complete, timing ok"
    return Outcome(level, message, values)
