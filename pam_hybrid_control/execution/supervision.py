"""What ends a running throw early, and in which order (pure Python, no ROS).

Each rule returns the reason a throw must stop, or "" if it may go on. A throw is
judged at every stream tick by :func:`abort_reason`, which asks the rules in this
order, the first reason winning: the measurements stopped, the plant changed, the
planner fell behind its own stream, the arm left the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pam_hybrid_control.execution.controller import CommandStream

# Plant status keys (diagnostics) whose change mid-throw means the plant is not the one,
# or not in the state, that the plan was started on. A command timeout counts too: the
# plant vented and zeroed the motor for a while, so the rest of the plan no longer fits.
_PLANT_CHANGES = {"instance": "the plant restarted (new instance {after})",
                  "resets": "the plant was reset mid-throw",
                  "clock_jumps": "the plant fell behind its clock and skipped time",
                  "command_timeouts": "the plant timed out waiting for commands and went "
                                      "to the safe state"}


@dataclass(frozen=True)
class SupervisionLimits:
    """The abort limits (``execution.*`` parameters; read at every tick, so that a
    change applies to the running throw)."""

    measurement_timeout: float  # s without a joint state
    max_command_lag: float  # s a command may be overdue when the stream gets to it
    abort_deviation_theta: float  # rad off the planned angle (0: no limit)

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> SupervisionLimits:
        """From validated planner parameters (flat dotted names)."""
        return cls(measurement_timeout=values["execution.measurement_timeout"],
                   max_command_lag=values["execution.max_command_lag"],
                   abort_deviation_theta=values["execution.abort_deviation_theta"])


def silence_problem(silence: float, limit: float, now: float, start: float) -> str:
    """Why ``silence`` [s] without a joint state ends a throw that started at ``start``
    [s] (``now`` [s] past it) when more than ``limit`` [s] is allowed, or "". Before the
    start nothing is lost yet: the start-state check judged the measurements."""
    if silence > limit and now > start:
        return f"no joint state for {silence:.3f} s (plant lost?)"
    return ""


def plant_change(before: dict[str, str], after: dict[str, str]) -> str:
    """Why the plant status ``after`` (diagnostics key/values) ends a throw started
    with the plant at ``before``, or "" if it does not."""
    for key, text in _PLANT_CHANGES.items():
        if key in before and key in after and before[key] != after[key]:
            return text.format(before=before[key], after=after[key])
    return ""


def lag_problem(stream: CommandStream, now: float, limit: float) -> str:
    """Why ``stream`` must stop at ``now`` [s] instead of releasing
    what is due: its next command's time is more than ``limit`` [s] past (the planner
    fell behind: a paused process or an overloaded machine), so the plant would apply it
    late, or ""."""
    lag = stream.lag(now)
    if lag > limit:
        return (f"the planner fell {lag:.3f} s behind its command stream at step "
                f"{stream.next_index} (execution.max_command_lag = {limit:g} s)")
    return ""


def deviation_problem(theta_plan: np.ndarray, step: int, theta: float, limit: float) -> str:
    """Why a measured angle ``theta`` [rad] at plan step ``step`` ends the throw: farther
    than ``limit`` [rad] from ``theta_plan`` (N+1,) (0: no limit), or not finite."""
    if not math.isfinite(theta):
        return f"measured angle is {theta!r}"
    if limit <= 0 or not 0 <= step < len(theta_plan):
        return ""
    error = theta - float(theta_plan[step])
    if abs(error) > limit:
        return (f"measured angle {theta:+.3f} rad is {error:+.3f} rad off the plan at step "
                f"{step} (execution.abort_deviation_theta = {limit:g} rad)")
    return ""


def abort_reason(limits: SupervisionLimits, stream: CommandStream, now: float, silence: float,
                 plant_problem: str, measured: tuple[int, float] | None,
                 theta_plan: np.ndarray) -> str:
    """Why the throw streamed by ``stream`` must stop at ``now`` [s], or "".

    ``silence`` [s]: time since the latest joint state arrived; ``plant_problem``: a
    change of the plant since the start (:func:`plant_change`); ``measured``: (plan step,
    theta [rad]) of the latest joint state, None before the first; ``theta_plan`` (N+1,)
    [rad]. The first reason in the module doc's order wins.
    """
    reason = silence_problem(silence, limits.measurement_timeout, now, stream.start) \
        or plant_problem or lag_problem(stream, now, limits.max_command_lag)
    if reason or measured is None:
        return reason
    step, theta = measured
    return deviation_problem(theta_plan, step, theta, limits.abort_deviation_theta)
