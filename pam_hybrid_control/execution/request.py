"""A throw request's decisions, without ROS: may the arm start, may the plan run, when.

The planner node answers ``plan_throw`` by asking, in order: is another throw
planning or executing (:class:`PlannerActivity`)? does the arm rest at the start
state, measured recently (:meth:`RequestRules.start_state_problem`)? is a plan for
these parameters at hand (:class:`PlanCache`)? may the plan be streamed
(:meth:`RequestRules.refusal`)? — and if so when its first command applies
(:meth:`RequestRules.start_time`) and under which id (:func:`throw_id`).
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.throw.cold_start import Plan
from pam_hybrid_msgs_py.wire import NO_MEASUREMENT_REFUSAL, START_STATE_REFUSAL

# How long a first request waits for the first joint state: services can be discovered
# before the planner's subscription has matched the plant's publisher.
DISCOVERY_TIMEOUT = 5.0  # s
# Solver statuses whose plan is never streamed, with the words the refusal starts with:
# a failed solve has no usable plan; a stalled one stopped with its regularisation
# saturated, short of convergence, so its plan is not the optimum it claims to be; a
# cancelled or timed-out one is the best candidate so far of an unfinished cold start.
REFUSED_STATUSES = {"failed": "solver failed", "stalled": "solver stalled",
                    "cancelled": "planning cancelled", "deadline": "planning out of time"}
# The summary keys (Plan.summary) an answer and the "started" event carry.
BRIEF_KEYS = ("mode", "status", "converged", "iterations", "solve_time_s", "cost", "sum_P_MPa",
              "sum_abs_tau_m_Nm", "max_tau_p_Nm", "via_error", "final_error")



@dataclass(frozen=True)
class RequestRules:
    """What a throw request checks, from the planner's parameters (:meth:`from_values`)."""

    start: dict[str, float]  # theta rad, theta_dot rad/s, pressure MPa: the rest state
    start_tolerance: dict[str, float]  # the same keys: allowed |measured - start|
    target_tolerance_theta: float  # rad, allowed miss of a planned target angle
    target_tolerance_theta_dot: float  # rad/s, of a target velocity
    measurement_timeout: float  # s, the oldest measurement a start may rely on
    start_delay: float  # s, from the answer to the first command
    lead_time: float  # s, how far ahead of its time a command is sent
    measured_topics: str  # where the measurements come from, named in a refusal
    reset_service: str  # the plant's reset service, named in the advice of a refusal

    @classmethod
    def from_values(cls, values: dict[str, Any], measured_topics: str,
                    reset_service: str) -> RequestRules:
        """From validated planner parameters (flat dotted names) and the names a refusal
        gives the user."""
        return cls(
            start={"theta": values["start.theta"], "theta_dot": values["start.theta_dot"],
                   "pressure": values["start.pressure_mpa"]},
            start_tolerance={"theta": values["execution.start_tolerance_theta"],
                             "theta_dot": values["execution.start_tolerance_theta_dot"],
                             "pressure": values["execution.start_tolerance_pressure_mpa"]},
            target_tolerance_theta=values["task.tolerance_theta"],
            target_tolerance_theta_dot=values["task.tolerance_theta_dot"],
            measurement_timeout=values["execution.measurement_timeout"],
            start_delay=values["execution.start_delay"],
            lead_time=values["execution.lead_time"],
            measured_topics=measured_topics, reset_service=reset_service)

    def measurement_wait(self, measured: LatestMeasurement) -> float:
        """How long [s] a request waits for measurements stamped after it: the timeout,
        or longer while the plant is not heard yet (it may just be being discovered)."""
        if measured.heard_both:
            return self.measurement_timeout
        return max(self.measurement_timeout, DISCOVERY_TIMEOUT)

    def start_state_problem(self, measured: LatestMeasurement, now: float) -> str:
        """Why the arm is not ready for a throw at ``now`` [s, the node's clock], or "": a
        measurement older than the timeout, or a part of the state off the start."""
        age = measured.age(now)
        if age > self.measurement_timeout:
            return (f"{NO_MEASUREMENT_REFUSAL} ({self.measured_topics}) for {age:.3g} s "
                    f"(allowed {self.measurement_timeout:g} s): is the plant running?")
        values = {"theta": measured.theta, "theta_dot": measured.theta_dot,
                  "pressure": measured.pressure}
        for name, value in values.items():
            error, tolerance = value - self.start[name], self.start_tolerance[name]
            if not abs(error) <= tolerance:  # NaN (never measured) fails too
                return (f"{START_STATE_REFUSAL} ({name} off by {error:+.4g}, "
                        f"allowed {tolerance:g}); call {self.reset_service}")
        return ""

    def refusal(self, summary: dict[str, Any]) -> str:
        """Why the plan of ``summary`` (:meth:`Plan.summary`) must not be streamed, or "".

        In order: the solver failed (or its cost is not finite), it stalled or was
        stopped early, the plan misses the via or the final target by more than the
        task's tolerances.
        """
        status, cost = summary["status"], summary["cost"]
        if not math.isfinite(cost):
            return f"{REFUSED_STATUSES['failed']}: {summary['reason']}"
        if status in REFUSED_STATUSES:
            return f"{REFUSED_STATUSES[status]}: {summary['reason']}"
        for when in ("via_error", "final_error"):
            e = summary[when]
            if abs(e["theta"]) > self.target_tolerance_theta or \
                    abs(e["theta_dot"]) > self.target_tolerance_theta_dot:
                return (f"the targets are out of reach: the best plan found misses the "
                        f"{when.split('_')[0]} target by {e['theta']:+.4f} rad, "
                        f"{e['theta_dot']:+.4f} rad/s (J = {cost:.3f})")
        return ""

    def start_time(self, grid_ns: int, now_ns: int, period: float,
                   delay: float | None = None) -> float:
        """The first command's time [s]: at least ``delay`` (default: ``start_delay``, and
        the lead time) after ``now_ns``, on the plant's tick grid through ``grid_ns`` (a
        joint-state stamp) every ``period`` [s], so that command k applies exactly at a
        tick instead of up to one period late."""
        delay = max(self.start_delay if delay is None else delay, self.lead_time)
        period_ns = int(round(period * 1e9))
        earliest_ns = now_ns + int(delay * 1e9)
        ticks = max(0, -(-(earliest_ns - grid_ns) // period_ns))  # ceiling division
        return (grid_ns + ticks * period_ns) * 1e-9


def plan_key(params: Params) -> str:
    """What a plan depends on: the model, the start, the task, the cost and the solver
    (every planner parameter but ``execution.*``: how a plan is executed)."""
    relevant = {k: v for k, v in params.planner.items() if not k.startswith("execution.")}
    return json.dumps([params.model, relevant], sort_keys=True)


class PlanCache:
    """The latest plan that was accepted, under the :func:`plan_key` it was made for."""

    def __init__(self) -> None:
        self._entry: tuple[str, Plan] | None = None

    def get(self, key: str) -> Plan | None:
        """The plan made for ``key``, or None."""
        if self._entry is not None and self._entry[0] == key:
            return self._entry[1]
        return None

    def put(self, key: str, plan: Plan) -> None:
        """Keep ``plan`` (made for ``key``) instead of the previous one."""
        self._entry = (key, plan)


class PlannerActivity:
    """What the planner is doing: nothing, planning or executing (thread-safe). One
    throw at a time: a request while another is planned or executed is refused.

    Each claim comes with a fresh :attr:`stop` event: the request's waits and its solve
    stop once it is set (by :meth:`cancel` while planning, or by the node's shutdown)."""

    IDLE, PLANNING, EXECUTING = "", "planning", "executing"

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = self.IDLE
        self.stop = threading.Event()

    @property
    def state(self) -> str:
        return self._state

    def claim(self) -> str:
        """Start planning a throw: "" if the planner was idle, else why not."""
        with self._lock:
            if self._state != self.IDLE:
                return f"busy: a throw is {self._state}; try again when it ends"
            self._state = self.PLANNING
            self.stop = threading.Event()
            return ""

    def cancel(self) -> str:
        """Cancel the throw in progress; what it was doing: PLANNING (its :attr:`stop`
        is set now), EXECUTING (the caller ends the stream) or IDLE (nothing to cancel)."""
        with self._lock:
            if self._state == self.PLANNING:
                self.stop.set()
            return self._state

    def executing(self) -> None:
        """The planned throw is being streamed."""
        with self._lock:
            self._state = self.EXECUTING

    def release(self) -> None:
        """The throw ended (or was never started)."""
        with self._lock:
            self._state = self.IDLE


def throw_id(wall: datetime, mode: str) -> str:
    """The id of a throw started at ``wall`` (UTC) in cost ``mode``, e.g.
    ``20250101T120000.123Z_pressure``: sortable, millisecond resolution."""
    return wall.strftime("%Y%m%dT%H%M%S.%f")[:-3] + "Z_" + mode


def plan_brief(summary: dict[str, Any]) -> dict[str, Any]:
    """The part of a plan's summary that answers and events carry."""
    out = {k: summary[k] for k in BRIEF_KEYS}
    out["strategy"] = summary["strategy"]["chosen"]
    return out


def refused_answer(refusal: str, summary: dict[str, Any]) -> str:
    """The service answer's message (JSON) for a plan refused with ``refusal``."""
    return json.dumps({"error": refusal, **plan_brief(summary)})


def accepted_answer(summary: dict[str, Any], throw: str, start: float, execution: str,
                    cached: bool) -> str:
    """The service answer's message (JSON) for throw ``throw`` streamed from ``start``
    [s] in execution mode ``execution`` (``cached``: the plan was reused)."""
    return json.dumps({**plan_brief(summary), "throw_id": throw, "start_time": start,
                       "execution": execution, "cached": cached})
