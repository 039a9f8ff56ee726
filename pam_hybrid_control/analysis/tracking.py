"""Tracking error of one throw: measured samples aligned with the plan.

Pure Python (no ROS): the monitor node feeds it parsed messages, the tests feed
it numbers. Units are the model's: rad, rad/s, N m, s, and **MPa** for
pressure (the node converts from Pa on the wire with ``pam_hybrid_msgs_py``).

Alignment: a sample stamped ``t`` belongs to plan step
``k = round((t - start_time) / period)``; only ``0 <= k <= N`` counts. When two
samples fall on the same step (jitter), the one closest to the step's time is
kept. The plan has N + 1 points (k = 0..N): a throw is *complete* when every
one of them was measured, the planner said it finished, and the plant neither
timed out waiting for commands nor skipped time during it.

Applied motor torque: the plant holds, at each tick, the newest command whose
stamp has come, saturated to its limit. The tracker does the same from the
commands it saw: tau_m applied at step k = the newest motor command due at t_k
by the plant's own rule (:func:`pam_hybrid_msgs_py.wire.command_due`), clipped to
+-tau_motor_max, 0 before any command; with a deliberate plant delay of d periods
(``extra_delay_ticks`` in the plant's diagnostics) the command due at t_k - d periods,
as the plant applies it. It cannot see the plant's safe state; the plant counters
(``command_timeouts``) in the summary tell when that happened. The measured PAM torque is then
``tau_p = effort - tau_m_applied`` (the plant publishes effort = tau_m + tau_p).

Timing: a throw may be complete and still not have run as planned in time. The
summary's ``timing`` is ``degraded`` when, during the throw, the plant applied
commands at a later tick than their stamp (``late_commands``), skipped time
(``clock_jumps``) or timed out waiting for commands (``command_timeouts``), or the
planner's feedback fell back to feed-forward on stale measurements
(``execution_stats.stale_measurements``); ``timing_issues`` holds those counts.
``ok`` when none happened, ``unknown`` when the plant never reported
``late_commands`` during the throw.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pam_hybrid_msgs_py.wire import command_due, json_safe

# Plant counters whose increase during a throw goes into the summary.
COUNTERS = ("saturations", "rejected_commands", "command_timeouts", "clock_jumps", "resets",
            "late_commands")
# Plant figures that are the worst since its last reset (not cumulative), with their type:
# the worst lateness of a late command [ns], the worst lag of a wall-mode tick [ms].
WORST_SINCE_RESET = {"max_command_lateness_ns": int, "max_tick_lag_ms": float}
# Plant settings the tracker needs: the deliberate input delay [periods].
PLANT_SETTINGS = {"extra_delay_ticks": int}
# The counts that make a throw's timing degraded (plant counters, then the planner's).
TIMING_COUNTERS = ("late_commands", "clock_jumps", "command_timeouts")
TIMING_EXECUTION_STATS = ("stale_measurements",)
TIMING_OK = "ok"
TIMING_DEGRADED = "degraded"
TIMING_UNKNOWN = "unknown"

# Ways a throw ends.
END_FINISHED = "finished"
END_ABORTED = "aborted"
END_TIMEOUT = "timeout"
END_STOPPED = "stopped"


class PlanError(ValueError):
    """A plan (event plus trajectories) that cannot be tracked."""


def same_step(t_a: float, t_b: float, period: float) -> bool:
    """True if times ``t_a`` and ``t_b`` [s] fall on the same step of a ``period`` [s] grid
    (less than half a period apart): e.g. a plan message and the started event of one throw."""
    return abs(t_a - t_b) <= 0.5 * period


def counters_from_status(status: dict[str, str] | None) -> dict[str, float] | None:
    """The :data:`COUNTERS` (integers), :data:`WORST_SINCE_RESET` figures and
    :data:`PLANT_SETTINGS` in the plant's diagnostics key/values (those that parse), or
    None when the message held no plant status."""
    if status is None:
        return None
    counters: dict[str, float] = {}
    for key, kind in {**dict.fromkeys(COUNTERS, int), **WORST_SINCE_RESET,
                      **PLANT_SETTINGS}.items():
        try:
            counters[key] = kind(status[key])
        except (KeyError, ValueError):
            continue
    return counters


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


@dataclass
class ThrowPlan:
    """What a throw is tracked against. Arrays have N + 1 entries (k = 0..N).

    ``theta`` rad, ``theta_dot`` rad/s, ``tau_m`` N m, ``pressure``/``pressure_command``
    MPa, ``tau_p`` N m; times in s of ROS time.
    """

    throw_id: str
    mode: str
    execution: str
    start_time: float
    period: float
    horizon: int
    via_index: int
    via_target: tuple[float, float]
    final_target: tuple[float, float]
    theta: np.ndarray
    theta_dot: np.ndarray
    tau_m: np.ndarray
    pressure: np.ndarray
    pressure_command: np.ndarray
    tau_p: np.ndarray
    planner_summary: dict[str, Any] = field(default_factory=dict)

    @property
    def end_time(self) -> float:
        """Time of the last plan point, s."""
        return self.start_time + self.horizon * self.period

    def step_time(self, k: int) -> float:
        return self.start_time + k * self.period


def _target(targets: Any, name: str) -> tuple[float, float]:
    try:
        entry = targets[name]
        theta, theta_dot = float(entry["theta"]), float(entry["theta_dot"])
    except (KeyError, TypeError, ValueError):
        raise PlanError(f"event 'targets.{name}' needs numbers 'theta' and 'theta_dot'") from None
    if not (math.isfinite(theta) and math.isfinite(theta_dot)):
        raise PlanError(f"event 'targets.{name}' is not finite")
    return theta, theta_dot


def _column(rows: list[list[float]], index: int, length: int, what: str,
            required: bool = True) -> np.ndarray:
    out = np.full(length, np.nan)
    for k, row in enumerate(rows[:length]):
        if len(row) > index:
            out[k] = float(row[index])
        elif required:
            raise PlanError(f"{what}: point {k} has no value")
    return out


def plan_from_messages(event: dict[str, Any], reference: dict[str, Any] | None,
                       pam: dict[str, Any] | None,
                       pam_channels: tuple[str, ...],
                       pressure_to_mpa: Callable[[float], float]) -> ThrowPlan:
    """Build a :class:`ThrowPlan` from a "started" event and parsed trajectories.

    ``reference``/``pam`` are :func:`pam_hybrid_msgs_py.parse_trajectory` dicts; ``pam``
    holds ``pam_channels`` (pressure, pressure command, PAM torque) in its positions, the
    pressures in wire units, which ``pressure_to_mpa`` (the interfaces module's
    ``mpa_from_pa``, so the one conversion stays there) turns into MPa.
    ``reference`` None is a PlanError; ``pam`` None leaves the planned pressures NaN.
    """
    def field_of(name: str, kind: type) -> Any:
        try:
            value = event[name]
            if isinstance(value, bool) or value is None:
                raise TypeError(f"got {value!r}")
            return kind(value)
        except KeyError:
            raise PlanError(f"'started' event lacks '{name}'") from None
        except (TypeError, ValueError) as err:
            raise PlanError(f"'started' event: bad '{name}': {err}") from None

    throw_id = str(field_of("throw_id", str))
    mode = str(event.get("mode", ""))
    execution = str(event.get("execution", ""))
    start = field_of("start_time", float)
    period = field_of("period", float)
    horizon = field_of("horizon", int)
    via_index = field_of("via_index", int)
    if not (math.isfinite(start) and math.isfinite(period) and period > 0):
        raise PlanError(f"'started' event: bad start_time {start} or period {period}")
    if horizon < 1 or not 0 <= via_index <= horizon:
        raise PlanError(f"'started' event: horizon {horizon} / via_index {via_index} invalid")
    targets = event.get("targets") or {}
    via_target = _target(targets, "via")
    final_target = _target(targets, "final")
    if reference is None:
        raise PlanError("no plan reference for this throw")
    n_points = horizon + 1
    if len(reference["positions"]) < n_points:
        raise PlanError(f"plan reference has {len(reference['positions'])} points, "
                        f"the event says {n_points}")
    if not same_step(reference["start"], start, period):
        raise PlanError(f"plan reference starts at {reference['start']:.6f} s, the event at "
                        f"{start:.6f} s: not the same throw")
    theta = _column(reference["positions"], 0, n_points, "plan reference positions")
    theta_dot = _column(reference["velocities"], 0, n_points, "plan reference velocities")
    tau_m = _column(reference["effort"], 0, n_points, "plan reference effort", required=False)
    tau_m[~np.isfinite(tau_m)] = 0.0
    pressure = np.full(n_points, np.nan)
    pressure_command = np.full(n_points, np.nan)
    tau_p = np.full(n_points, np.nan)
    if pam is not None and same_step(pam["start"], start, period):
        names = list(pam["joint_names"])
        for channel, target, convert in ((pam_channels[0], pressure, pressure_to_mpa),
                                         (pam_channels[1], pressure_command, pressure_to_mpa),
                                         (pam_channels[2], tau_p, None)):
            if channel in names:
                col = _column(pam["positions"], names.index(channel), n_points,
                              f"plan pam {channel}", required=False)
                target[:] = [convert(v) for v in col] if convert else col
    summary = event.get("plan") if isinstance(event.get("plan"), dict) else {}
    return ThrowPlan(throw_id, mode, execution, start, period, horizon, via_index, via_target,
                     final_target, theta, theta_dot, tau_m, pressure, pressure_command, tau_p,
                     summary)


@dataclass(frozen=True)
class Sample:
    """One aligned measurement: step k, its stamp, and the error measured - planned."""

    k: int
    stamp: float
    theta: float
    theta_dot: float
    error_theta: float
    error_theta_dot: float


class ThrowTracker:
    """Accumulates one throw's measurements and computes its summary.

    ``tau_motor_max`` (N m) clips the applied motor torque as the plant does.
    """

    def __init__(self, plan: ThrowPlan, tau_motor_max: float = math.inf) -> None:
        self.plan = plan
        self.tau_motor_max = float(tau_motor_max)
        n_points = plan.horizon + 1
        self._stamp = np.full(n_points, np.nan)
        self._theta = np.full(n_points, np.nan)
        self._theta_dot = np.full(n_points, np.nan)
        self._effort = np.full(n_points, np.nan)
        self._pressure = np.full(n_points, np.nan)
        self._pressure_stamp = np.full(n_points, np.nan)
        self._motor: list[tuple[int, float]] = []  # (stamp ns, tau_m), sorted by stamp
        self._valve: list[tuple[int, float]] = []  # (stamp ns, P_ref MPa), sorted by stamp
        self._counters_start: dict[str, float] | None = None
        self._counters_end: dict[str, float] | None = None
        self.end_reason: str | None = None
        self.end_detail: str = ""
        self.ignored_samples = 0  # outside 0..N or non-finite
        self.execution_stats: dict[str, int] | None = None  # the planner's, at the end

    # -- input ---------------------------------------------------------------------------
    def _step(self, stamp: float) -> int | None:
        if not math.isfinite(stamp):
            return None
        k = int(round((stamp - self.plan.start_time) / self.plan.period))
        return k if 0 <= k <= self.plan.horizon else None

    def _closer(self, stamps: np.ndarray, k: int, stamp: float) -> bool:
        """True if ``stamp`` should replace what step k holds (empty, or nearer t_k)."""
        old = stamps[k]
        t_k = self.plan.step_time(k)
        return bool(np.isnan(old) or abs(stamp - t_k) < abs(old - t_k))

    def add_joint_state(self, stamp: float, theta: float, theta_dot: float,
                        effort: float = math.nan) -> Sample | None:
        """Add a measured state; returns the aligned sample, or None if it is outside
        the plan, not finite, or a worse duplicate of a step already measured."""
        if self.end_reason is not None:
            return None
        k = self._step(stamp)
        if k is None or not (math.isfinite(theta) and math.isfinite(theta_dot)):
            self.ignored_samples += 1
            return None
        if not self._closer(self._stamp, k, stamp):
            self.ignored_samples += 1
            return None
        self._stamp[k] = stamp
        self._theta[k] = theta
        self._theta_dot[k] = theta_dot
        self._effort[k] = effort
        return Sample(k, stamp, theta, theta_dot, theta - self.plan.theta[k],
                      theta_dot - self.plan.theta_dot[k])

    def add_pressure(self, stamp: float, pressure_mpa: float) -> None:
        """Add a measured PAM pressure (MPa)."""
        if self.end_reason is not None:
            return
        k = self._step(stamp)
        if k is None or not math.isfinite(pressure_mpa):
            return
        if self._closer(self._pressure_stamp, k, stamp):
            self._pressure_stamp[k] = stamp
            self._pressure[k] = pressure_mpa

    @staticmethod
    def _insert(commands: list[tuple[int, float]], stamp: float, value: float) -> None:
        if math.isfinite(stamp) and math.isfinite(value):
            bisect.insort(commands, (_ns(stamp), value))

    def add_motor_command(self, stamp: float, tau_m: float) -> None:
        """Add a motor command (N m) stamped with the time it applies at. Non-finite
        commands are ignored (the plant rejects them)."""
        if self.end_reason is None:
            self._insert(self._motor, stamp, tau_m)

    def add_pressure_command(self, stamp: float, p_ref_mpa: float) -> None:
        """Add a valve command (MPa) stamped with the time it applies at."""
        if self.end_reason is None:
            self._insert(self._valve, stamp, p_ref_mpa)

    def set_baseline_counters(self, counters: dict[str, float] | None) -> None:
        """The plant counters as they were when the throw started."""
        if counters is not None:
            self._counters_start = dict(counters)

    def add_counters(self, counters: dict[str, float]) -> None:
        """The plant counters from a diagnostics message received during the throw."""
        if self.end_reason is not None:
            return
        if self._counters_start is None:
            self._counters_start = dict(counters)
        self._counters_end = dict(counters)

    def close(self, reason: str, detail: str = "") -> None:
        """End the throw: ``reason`` is one of finished, aborted, timeout, stopped."""
        if self.end_reason is None:
            self.end_reason = reason
            self.end_detail = detail

    # -- queries -------------------------------------------------------------------------
    @property
    def samples(self) -> int:
        return int(np.count_nonzero(~np.isnan(self._stamp)))

    def has_step(self, k: int) -> bool:
        """Step k has a measured state."""
        return 0 <= k <= self.plan.horizon and not math.isnan(self._stamp[k])

    def all_seen(self) -> bool:
        """Every plan step (0..N) has a measured state."""
        return self.samples == self.plan.horizon + 1

    @staticmethod
    def _held(commands: list[tuple[int, float]], t: float) -> float:
        """The value of the newest command due at time ``t`` [s], NaN before the first."""
        tick_ns = _ns(t)
        # Sorted by stamp, so the commands due at the tick come first.
        i = bisect.bisect_left(commands, True, key=lambda c: not command_due(c[0], tick_ns))
        return commands[i - 1][1] if i > 0 else math.nan

    @property
    def input_delay_ticks(self) -> int:
        """The plant's deliberate input delay [periods] during the throw (its diagnostics'
        ``extra_delay_ticks``; 0 if it never said)."""
        for counters in (self._counters_end, self._counters_start):
            if counters and "extra_delay_ticks" in counters:
                return max(0, int(counters["extra_delay_ticks"]))
        return 0

    def _applied_times(self) -> list[float]:
        """The times [s] of the commands that the plant applies at steps k = 0..N."""
        delay = self.input_delay_ticks * self.plan.period
        return [self.plan.step_time(k) - delay for k in range(self.plan.horizon + 1)]

    def applied_motor_torque(self) -> np.ndarray:
        """tau_m applied at each step k = 0..N (N m), see the module docstring."""
        out = np.zeros(self.plan.horizon + 1)
        for k, t in enumerate(self._applied_times()):
            held = self._held(self._motor, t)
            if math.isfinite(held):
                out[k] = min(max(held, -self.tau_motor_max), self.tau_motor_max)
        return out

    def held_pressure_command(self) -> np.ndarray:
        """P_ref in force at each step (MPa; applied, as tau_m is), NaN before the first
        command seen."""
        return np.array([self._held(self._valve, t) for t in self._applied_times()])

    def _counter_increase(self, name: str) -> int | None:
        start, end = self._counters_start, self._counters_end
        if end is None or name not in end:
            return None
        base = (start or {}).get(name, 0)
        # A smaller value means the plant restarted: count from its restart.
        return int(end[name] - base) if end[name] >= base else int(end[name])

    def _worst_during(self, name: str, counter: str | None = None) -> float | None:
        """A worst-since-reset plant figure over the throw: its value at the end if it
        changed during the throw (it grew, or the plant was reset or restarted), or if
        ``counter`` (the events it is the worst of) grew: the throw's worst is then at most
        that value. 0 if neither, None if the plant never reported it."""
        start, end = self._counters_start or {}, self._counters_end
        if end is None or name not in end:
            return None
        if end[name] != start.get(name) or (counter and self._counter_increase(counter)):
            return end[name]
        return 0

    def timing(self) -> tuple[str, dict[str, int]]:
        """(``ok`` | ``degraded`` | ``unknown``, the counts > 0 that degraded it): see the
        module docstring."""
        counts = {name: self._counter_increase(name) for name in TIMING_COUNTERS}
        stats = self.execution_stats or {}
        counts.update({name: stats.get(name) for name in TIMING_EXECUTION_STATS})
        issues = {name: int(n) for name, n in counts.items() if n}
        if issues:
            return TIMING_DEGRADED, issues
        return (TIMING_UNKNOWN if counts["late_commands"] is None else TIMING_OK), {}

    def _state_error(self, k: int, target: tuple[float, float]) -> dict[str, float | None]:
        return {"theta": _finite_or_none(self._theta[k] - target[0]),
                "theta_dot": _finite_or_none(self._theta_dot[k] - target[1])}

    def _incomplete_reason(self) -> str | None:
        """Why the throw did not run as planned from start to end, or None if it did:
        every sample measured, the planner's finished event, no command timeout, lost
        plant time or reset (a planner killed mid-throw leaves every sample but no
        commands)."""
        n, end_reason = self.plan.horizon, self.end_reason
        if end_reason in (END_ABORTED, END_STOPPED):
            return f"{end_reason}: {self.end_detail}" if self.end_detail else end_reason
        if end_reason is None:
            return "throw still running"
        if not self.all_seen():
            missing = f"{n + 1 - self.samples} of {n + 1} samples missing"
            if end_reason == END_TIMEOUT and self.end_detail:  # e.g. the clock stood still
                return f"{missing} ({self.end_detail})"
            return missing
        if end_reason != END_FINISHED:
            return ("no 'finished' event from the planner"
                    + (f" ({self.end_detail})" if self.end_detail else ""))
        why = {"command_timeouts": "the plant timed out waiting for commands",
               "clock_jumps": "the plant fell behind its clock and skipped time",
               "resets": "the plant was reset"}
        for counter, text in why.items():
            increase = self._counter_increase(counter)
            if increase:
                return f"{text} {increase} time(s) during the throw"
        return None

    def summary(self) -> dict[str, Any]:
        """The throw summary (JSON-safe: plain numbers, None for what was not measured)."""
        plan = self.plan
        n = plan.horizon
        e_theta = self._theta - plan.theta
        e_theta_dot = self._theta_dot - plan.theta_dot
        seen = ~np.isnan(self._stamp)

        def stats(err: np.ndarray) -> tuple[float | None, float | None, float | None]:
            values = err[seen]
            if values.size == 0:
                return None, None, None
            return (float(np.mean(np.abs(values))), float(np.sqrt(np.mean(values ** 2))),
                    float(np.max(np.abs(values))))

        mean_t, rms_t, max_t = stats(e_theta)
        mean_td, rms_td, max_td = stats(e_theta_dot)
        pressure = self._pressure[:n]
        pressure_seen = ~np.isnan(pressure)
        tau_applied = self.applied_motor_torque()
        end_reason = self.end_reason
        incomplete_reason = self._incomplete_reason()
        complete = incomplete_reason is None
        timing, timing_issues = self.timing()
        summary = {
            "throw_id": plan.throw_id,
            "mode": plan.mode,
            "execution": plan.execution,
            "complete": bool(complete),
            "timing": timing,
            "timing_issues": timing_issues,
            "end_reason": end_reason,
            "aborted_reason": (self.end_detail or "aborted") if end_reason == END_ABORTED
            else None,
            "incomplete_reason": incomplete_reason,
            "finished_event": end_reason == END_FINISHED,
            # What the planner's feedback did (feedback corrections, saturations of the
            # commands, stale-measurement fallbacks), from its finished/aborted event.
            "execution_stats": self.execution_stats,
            "start_time": plan.start_time,
            "period": plan.period,
            "horizon": n,
            "via_index": plan.via_index,
            "samples": self.samples,
            "expected_samples": n + 1,
            "missing_samples": int(n + 1 - self.samples),
            "ignored_samples": self.ignored_samples,
            "mean_abs_error_theta_rad": mean_t,
            "rms_error_theta_rad": rms_t,
            "max_abs_error_theta_rad": max_t,
            "mean_abs_error_theta_dot_rad_s": mean_td,
            "rms_error_theta_dot_rad_s": rms_td,
            "max_abs_error_theta_dot_rad_s": max_td,
            "via_error": self._state_error(plan.via_index, plan.via_target),
            "final_error": self._state_error(n, plan.final_target),
            "targets": {"via": {"theta": plan.via_target[0], "theta_dot": plan.via_target[1]},
                        "final": {"theta": plan.final_target[0],
                                  "theta_dot": plan.final_target[1]}},
            # Sums over the N control steps k = 0..N-1, as the planner's cost counts them.
            "sum_P_MPa": float(np.sum(pressure[pressure_seen])) if pressure_seen.any() else None,
            "pressure_samples": int(np.count_nonzero(pressure_seen)),
            "sum_abs_tau_m_Nm": float(np.sum(np.abs(tau_applied[:n]))),
            "motor_commands": len(self._motor),
            "planned_sum_P_MPa": _finite_or_none(float(np.sum(plan.pressure[:n]))),
            "planned_sum_abs_tau_m_Nm": float(np.sum(np.abs(plan.tau_m[:n]))),
            **{name: self._counter_increase(name) for name in COUNTERS},
            # The worst of the throw (bounds: see _worst_during).
            "max_command_lateness_ns": self._worst_during("max_command_lateness_ns",
                                                          "late_commands"),
            "max_tick_lag_ms": self._worst_during("max_tick_lag_ms"),
            "plan": plan.planner_summary,
        }
        return json_safe(summary)

    def rows(self) -> list[dict[str, float | int | None]]:
        """One row per plan step for tracking.csv (units in the column names)."""
        plan = self.plan
        tau_applied = self.applied_motor_torque()
        p_ref = self.held_pressure_command()
        rows = []
        for k in range(plan.horizon + 1):
            row = {
                "k": k,
                "t_s": k * plan.period,
                "stamp_s": self._stamp[k],
                "theta_planned_rad": plan.theta[k],
                "theta_measured_rad": self._theta[k],
                "error_theta_rad": self._theta[k] - plan.theta[k],
                "theta_dot_planned_rad_s": plan.theta_dot[k],
                "theta_dot_measured_rad_s": self._theta_dot[k],
                "error_theta_dot_rad_s": self._theta_dot[k] - plan.theta_dot[k],
                "P_planned_MPa": plan.pressure[k],
                "P_measured_MPa": self._pressure[k],
                "P_ref_planned_MPa": plan.pressure_command[k],
                "P_ref_commanded_MPa": p_ref[k],
                "tau_m_planned_Nm": plan.tau_m[k],
                "tau_m_applied_Nm": tau_applied[k],
                "tau_p_planned_Nm": plan.tau_p[k],
                "tau_p_measured_Nm": self._effort[k] - tau_applied[k],
            }
            rows.append(json_safe(row))
        return rows


CSV_COLUMNS = ("k", "t_s", "stamp_s", "theta_planned_rad", "theta_measured_rad",
               "error_theta_rad", "theta_dot_planned_rad_s", "theta_dot_measured_rad_s",
               "error_theta_dot_rad_s", "P_planned_MPa", "P_measured_MPa", "P_ref_planned_MPa",
               "P_ref_commanded_MPa", "tau_m_planned_Nm", "tau_m_applied_Nm",
               "tau_p_planned_Nm", "tau_p_measured_Nm")
