"""Execute a plan on the simulated plant without ROS (for tests and studies).

The same loop the nodes run, minus the transport: command k is computed from
the measurement ``measurement_delay`` periods old (1 = the newest sample when a
command is released one period ahead, as the planner node does), applies at
tick k, and the plant advances one period.
"""

from __future__ import annotations

import numpy as np

from pam_hybrid_control.execution.controller import Controller
from pam_hybrid_sim.plant import Plant


def replay(controller: Controller, plant: Plant, measurement_delay: int = 1) -> np.ndarray:
    """Run the N commands of ``controller`` on ``plant`` (reset beforehand); returns
    the measured states (N+1, 3) [rad, rad/s, MPa] at the ticks k = 0..N."""
    horizon = controller.horizon
    t0, dt_ns = plant.time_ns, plant.config.period_ns
    first = plant.state
    measured = [np.array([first[0], first[1], first[2]])]
    for k in range(horizon):
        j = max(k - measurement_delay, 0)
        p_ref, tau_m = controller.command(k, (j, measured[j]))
        plant.command_pressure(None, p_ref, stamp_ns=t0 + k * dt_ns)
        plant.command_torque(None, tau_m, stamp_ns=t0 + k * dt_ns)
        sample = plant.tick()
        measured.append(np.array([sample.theta, sample.theta_dot, sample.pressure]))
    return np.array(measured)
