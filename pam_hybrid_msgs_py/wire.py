"""What the wire means, without ROS: names, units, the command rule, JSON payloads.

Pure Python (no rclpy), so that the library layers below the nodes (records,
tracking, the plant's physics) share these definitions without importing ROS.
:mod:`pam_hybrid_msgs_py.interfaces` adds the message types and QoS on top.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = [
    "PACKAGE", "PLANNER_NODE", "PLANT_NODE", "MONITOR_NODE", "NODE_NAMES", "JOINT_NAME",
    "PAM_CHANNELS", "PA_PER_MPA", "pa_from_mpa", "mpa_from_pa", "STAMP_TOLERANCE_NS",
    "command_due", "json_safe", "to_json", "PROGRESS_EVENT", "CANCELLED",
]

PACKAGE = "pam_hybrid"
PLANNER_NODE = "pam_planner"
PLANT_NODE = "pam_plant"
MONITOR_NODE = "pam_monitor"
NODE_NAMES = (PLANNER_NODE, PLANT_NODE, MONITOR_NODE)
JOINT_NAME = "pam_joint"
# Channels of the pressure side of the plan (positions of plan/pam, SI units).
PAM_CHANNELS = ("pam_pressure", "pam_pressure_command", "pam_torque")

PA_PER_MPA = 1.0e6

# plan/events: the event of a solve under way (no throw id yet), and the reason of a
# throw stopped by the planner's ~/cancel (an "aborted" event's reason, the answer).
PROGRESS_EVENT = "progress"
CANCELLED = "cancelled"
# How ~/plan_throw's refusals for an arm away from its start state, and for an arm not
# heard lately, begin (clients tell a race right after a reset by them).
START_STATE_REFUSAL = "arm is not at the start state"
NO_MEASUREMENT_REFUSAL = "no fresh measurement of the arm"

# A command stamped t applies at the first plant tick at or after t. Stamps travel as
# float seconds in some places (plans, tests), so a stamp up to this much after a tick
# still counts as that tick's: far below a period (4 ms), far above float rounding.
STAMP_TOLERANCE_NS = 10_000


def pa_from_mpa(pressure_mpa: float) -> float:
    """MPa (model) -> Pa (wire)."""
    return pressure_mpa * PA_PER_MPA


def mpa_from_pa(pressure_pa: float) -> float:
    """Pa (wire) -> MPa (model)."""
    return pressure_pa / PA_PER_MPA


def command_due(stamp_ns: int, tick_ns: int) -> bool:
    """A command stamped ``stamp_ns`` is in force at the tick at ``tick_ns`` (the held-
    command rule of the plant, and of everyone who reconstructs what it applied)."""
    return stamp_ns <= tick_ns + STAMP_TOLERANCE_NS


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON data: numpy scalars/arrays as Python, NaN/inf as None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return json_safe(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def to_json(value: Any, **kwargs: Any) -> str:
    """Strict JSON text of ``value`` (NaN/inf written as null, numpy as Python)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)
