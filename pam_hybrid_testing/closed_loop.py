"""A throw executed offline: the simulated plant and the planner's execution code in one
process, tick by tick, as a lockstep plant and the planner run it over DDS (without
DDS). For ROS-free tests and benchmarks of the execution modes (mpc above all)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.session import RunningThrow
from pam_hybrid_control.execution.supervision import SupervisionLimits
from pam_hybrid_control.throw.cold_start import Plan
from pam_hybrid_control.throw.cost import COST_TERM_NAMES, cost_terms
from pam_hybrid_sim.plant import Plant

NS = 1_000_000_000
OFFLINE_HOLD_LIMIT = 3600.0  # s of wall time the offline stream waits for a due re-plan


@dataclass
class ClosedLoopResult:
    """The executed throw: true states (N+1, 3) at the plan's steps, applied commands
    (N, 2), the realized cost and its terms, and the planner's end event."""

    states: np.ndarray
    commands: np.ndarray
    cost: float
    cost_terms: dict[str, float]
    end_event: dict[str, Any]
    running: RunningThrow

    def errors(self, plan: Plan) -> dict[str, float]:
        """Target errors (executed minus target) [rad, rad/s] and mean |theta - plan|."""
        c, x = plan.spec.data.cost, self.states
        return {"via_theta": float(x[c.via_index, 0] - c.via_theta),
                "via_theta_dot": float(x[c.via_index, 1] - c.via_theta_dot),
                "final_theta": float(x[-1, 0] - c.final_theta),
                "final_theta_dot": float(x[-1, 1] - c.final_theta_dot),
                "mean_abs_theta": float(np.mean(np.abs(x[:, 0] - plan.x[:, 0])))}


def run_closed_loop(params: Params, plan: Plan, execution: dict[str, Any],
                    preset: str = "nominal", plant_params: Params | None = None
                    ) -> ClosedLoopResult:
    """Execute ``plan`` on the plant ``preset`` with the planner parameters ``params``
    overridden by ``execution`` ({"execution.mode": "mpc", ...}): each command sent
    lead_time ahead, fed back from the sample of its release tick (lockstep).
    ``plant_params``: the plant's own parameters when the planner's model differs (a
    fitted model; default ``params``): the preset is relative to their model."""
    # Nothing times out offline: the stream waits for each re-plan however long it takes,
    # so that a throw does not depend on the machine's load (beside CPU burners a cold
    # re-plan took longer than the node's hold_limit and was late).
    values = {**params.planner, "execution.mpc.hold_limit": OFFLINE_HOLD_LIMIT, **execution}
    base = plant_params or params
    plant = Plant.from_params(base.with_section(
        "pam_plant", dict(base.plant, **{"mismatch.preset": preset})))
    period_ns = plant.config.period_ns
    start_ns = plant.time_ns + 10 * period_ns
    measured = LatestMeasurement()
    running = RunningThrow.from_values(plan, start_ns / NS, "offline", values, measured,
                                       hold=True)
    limits = SupervisionLimits.from_values(values)
    sample = plant.reset()
    states, commands = [], []
    end: dict[str, Any] = {}
    try:
        while len(states) <= plan.horizon:
            sample = plant.settle()
            now = sample.stamp_ns / NS
            measured.record_joint_state(sample.theta, sample.theta_dot, sample.stamp_ns, now)
            measured.record_pressure(sample.pressure, sample.stamp_ns, now)
            if start_ns <= sample.stamp_ns <= start_ns + plan.horizon * period_ns:
                states.append((sample.theta, sample.theta_dot, sample.pressure_true))
                if len(states) <= plan.horizon:
                    commands.append((sample.p_ref, sample.tau_m))
            while not end and running.stream.sample_needed(now) is not None:
                tick = running.tick(now, now, limits, limit=1)
                for command in tick.commands:
                    stamp_ns = int(round(command.stamp * NS))
                    plant.command_pressure(None, command.p_ref, stamp_ns=stamp_ns)
                    plant.command_torque(None, command.tau_m, stamp_ns=stamp_ns)
                if tick.end:
                    end = running.end_event(tick.end, now, tick.reason)
                    break
            plant.tick()
    finally:
        running.close()
    xs, us = np.array(states), np.array(commands)
    terms = cost_terms(xs, np.ascontiguousarray(us), plan.spec.data)
    return ClosedLoopResult(xs, us, float(terms.sum()),
                            {n: float(v) for n, v in zip(COST_TERM_NAMES, terms, strict=True)},
                            end, running)
