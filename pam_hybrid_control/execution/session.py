"""One throw being streamed: its commands, its feedback and its supervision (no ROS).

The planner node makes a :class:`RunningThrow` when a plan is accepted, calls
:meth:`RunningThrow.tick` from its stream timer and sends what the tick returns;
a plant status that arrives meanwhile goes to :meth:`RunningThrow.note_plant_status`.
The payloads of the throw's ``started`` and end events are made here too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pam_hybrid_control.execution.controller import (
    Command,
    CommandStream,
    Controller,
    ExecutionConfig,
)
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.mpc import MpcConfig, RecedingHorizon, Replan, Replanner
from pam_hybrid_control.execution.observer import PressureObserver
from pam_hybrid_control.execution.request import plan_brief
from pam_hybrid_control.execution.supervision import SupervisionLimits, abort_reason, plant_change
from pam_hybrid_control.model.arm import PRESSURE, THETA
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.throw.cold_start import Plan, Strategy

# A plant status stamped this little before the throw's start [s] still counts as during
# it (stamps travel as float seconds).
STAMP_SLACK = 1e-9


@dataclass(frozen=True)
class Tick:
    """What one stream tick decided: the commands to send now, and whether the throw
    ended (``end``: "" while it runs, "aborted" with a ``reason``, or "finished")."""

    commands: list[Command] = field(default_factory=list)
    end: str = ""
    reason: str = ""
    events: list[dict[str, Any]] = field(default_factory=list)  # e.g. accepted re-plans


def feedback_gains(plan: Plan, values: dict[str, Any]) -> np.ndarray:
    """The gains (N, 2, 3) of the feedback law that ``execution.feedback_gains`` names:
    the iLQG's own (``plan``) or TV-LQR gains holding the whole plan (``tracking``)."""
    if values["execution.feedback_gains"] == "tracking":
        return plan.tracking_gains(values["execution.tracking.w_theta"],
                                   values["execution.tracking.w_theta_dot"],
                                   values["execution.tracking.w_valve"],
                                   values["execution.tracking.w_motor"])
    return plan.gains


class RunningThrow:
    """The throw ``throw_id``: ``plan`` streamed from ``start`` [s] with ``execution``
    and ``gains``, each command sent ``lead_time`` [s] ahead, fed back from
    ``measured`` (which the node keeps up to date)."""

    def __init__(self, plan: Plan, start: float, throw_id: str, execution: ExecutionConfig,
                 gains: np.ndarray, lead_time: float, measured: LatestMeasurement,
                 mpc: tuple[ilqg.Options, MpcConfig, bool, tuple[Strategy, str] | None]
                 | None = None,
                 pressure_gain: float = 1.0) -> None:
        data = plan.spec.data
        self.plan, self.throw_id, self.execution = plan, throw_id, execution
        self.measured = measured
        self.controller = Controller(
            x_plan=plan.x, u_plan=plan.u, gains=gains, u_min=plan.spec.u_min,
            u_max=plan.spec.u_max, period=plan.period, config=execution,
            step=lambda x, u: rk4_step(x, u, data.dt, data.arm, data.force))
        self.stream = CommandStream(plan.horizon, start, plan.period, lead_time, self._command)
        self.plant_problem = ""  # a change of the plant since the start that ends the throw
        self.observer = PressureObserver(data.arm, plan.period, pressure_gain)
        self._events: list[dict[str, Any]] = []
        self.replanner: Replanner | None = None
        if mpc is not None:  # (re-plan solver options, schedule, hold the stream for them)
            options, config, hold, cold = mpc
            horizon = RecedingHorizon(plan.spec, plan.solution, self.controller, options,
                                      config, cold)
            self.replanner = Replanner(horizon, hold, on_accepted=self._on_replan)

    @classmethod
    def from_values(cls, plan: Plan, start: float, throw_id: str, values: dict[str, Any],
                    measured: LatestMeasurement, hold: bool = False) -> RunningThrow:
        """The throw executed as the planner parameters ``values`` say; ``hold``: the
        plant waits for each command (lockstep), so mpc's stream waits for its re-plans
        (see :class:`~pam_hybrid_control.execution.mpc.Replanner`)."""
        mpc = None
        if values["execution.mode"] == "mpc":
            options = dataclasses.replace(ilqg.Options.from_values(values),
                                          max_iterations=values["execution.mpc.max_iterations"])
            config = MpcConfig.from_values(values)
            # The cold re-plan: the planner's start families, its own precharge levels.
            strategy = dataclasses.replace(
                Strategy.from_values(values, plan.mode, plan.spec.data.dt),
                precharge_levels=tuple(config.cold_precharge_levels_mpa))
            mpc = (options, config, hold, (strategy, plan.mode))
        return cls(plan, start, throw_id, ExecutionConfig.from_values(values),
                   feedback_gains(plan, values), values["execution.lead_time"], measured, mpc,
                   values["execution.pressure_filter_gain"])

    def _command(self, k: int) -> tuple[float, float]:
        if self.replanner is not None:
            self.replanner.before_command(k)
        return self.controller.command(k, self.measured_step())

    def _on_replan(self, replan: Replan) -> None:
        sol = replan.solution
        self._events.append({"event": "replan", "throw_id": self.throw_id,
                             "step": replan.step, "time": self.stream.stamp(replan.step),
                             "cost": sol.cost, "warm_cost": replan.warm_cost,
                             "iterations": sol.iterations, "solve_time_s": replan.solve_time,
                             "cold": replan.cold})

    def close(self) -> None:
        """Stop the re-planning worker, if any (at the throw's end)."""
        if self.replanner is not None:
            self.replanner.close()

    @property
    def start(self) -> float:
        """When the first command applies [s]."""
        return self.stream.start

    def measured_step(self) -> tuple[int, np.ndarray] | None:
        """The latest measured state (3,) and its step index in this throw, or None;
        its pressure filtered by the valve model (see execution.observer)."""
        step = self.measured.step_in(self.stream.start, self.stream.period)
        if step is None:
            return None
        state = np.array(self.measured.state(), float)
        controller = self.controller
        # the valve command the plant applied from the step before (the input delay in force)
        before = float(controller.applied(step - 1)[0]) if 1 <= step <= controller.horizon \
            else 0.0
        state[PRESSURE] = self.observer.update(step, float(state[PRESSURE]), before)
        return step, state

    def note_plant_status(self, before: dict[str, str] | None, after: dict[str, str],
                          stamp: float) -> None:
        """The plant's status went from ``before`` (None: first heard) to ``after`` at
        ``stamp`` [s]: a restart, reset, clock jump or command timeout from the throw's
        start on ends it (at the next tick); earlier ones are the past. The first such
        change is the one reported."""
        if before is not None and stamp >= self.stream.start - STAMP_SLACK:
            self.plant_problem = self.plant_problem or plant_change(before, after)

    def tick(self, now: float, received_now: float, limits: SupervisionLimits,
             limit: int | None = None) -> Tick:
        """The stream at ``now`` [s, the plant's clock] (``received_now`` [s, the clock of
        the measurements' arrival times]: for their age): abort (nothing released), or
        the commands now due (at most ``limit``), and "finished" once the final safe
        command is out."""
        measured = self.measured_step()
        reason = abort_reason(
            limits, self.stream, now, self.measured.silence(received_now), self.plant_problem,
            None if measured is None else (measured[0], float(measured[1][THETA])),
            self.controller.x_plan[:, THETA])
        if reason:
            return Tick(end="aborted", reason=reason)
        commands = self.stream.due(now, limit)
        if self.replanner is not None:
            self.replanner.after_release(self.stream.next_index, measured,
                                         self.observer.uncertainty)
        events, self._events = self._events, []
        return Tick(commands, "finished" if self.stream.done else "", events=events)

    def started_event(self, summary: dict[str, Any]) -> dict[str, Any]:
        """The ``started`` event's payload; ``summary``: the plan's (Plan.summary)."""
        plan, c = self.plan, self.plan.spec.data.cost
        return {"event": "started", "throw_id": self.throw_id, "mode": plan.mode,
                "execution": self.execution.mode, "start_time": self.start,
                "period": plan.period, "horizon": plan.horizon, "via_index": c.via_index,
                "targets": {"via": {"theta": c.via_theta, "theta_dot": c.via_theta_dot},
                            "final": {"theta": c.final_theta, "theta_dot": c.final_theta_dot}},
                "plan": plan_brief(summary)}

    def end_event(self, event: str, now: float, reason: str) -> dict[str, Any]:
        """The payload of the end ``event`` ("finished" or "aborted" with ``reason``) at
        ``now`` [s]."""
        stats: dict[str, Any] = self.controller.stats.as_dict()
        if self.replanner is not None:
            stats["mpc"] = self.replanner.horizon.stats.as_dict()
        body: dict[str, Any] = {"event": event, "throw_id": self.throw_id, "end_time": now,
                                "execution_stats": stats}
        if reason:
            body["reason"] = reason
        return body
