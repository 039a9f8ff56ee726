"""A record's applied commands through the model, as the plant runs them.

The plant integrates the model's RK4 step at ``substeps`` per control period with
the inputs held and the exact force law, its hard stops acting between substeps
(pam_hybrid_sim.plant.plant_period, which this module calls). :func:`simulate_segments`
does the same from given start states over given step ranges: one range from the
record's start is an open-loop prediction of the whole throw; many short ones are the
multiple shooting of the fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.model.arm import ArmModel, ForceLaw, hard_stops, plant_force_law
from pam_hybrid_sim.plant import plant_period


@dataclass(frozen=True)
class Integration:
    """How the plant integrates: ``substeps`` RK4 steps per ``period`` [s], hard stops
    at ``lower``/``upper`` [rad] (the movable range widened by ``model.stop_margin``),
    command limits ``p_ref_max`` [MPa] and ``tau_max`` [N m]."""

    period: float
    substeps: int
    lower: float
    upper: float
    p_ref_max: float
    tau_max: float

    @classmethod
    def from_params(cls, params: Params) -> Integration:
        lower, upper = hard_stops(params.model_dict())
        return cls(period=params.model["model.control_period"],
                   substeps=params.plant["substeps"], lower=lower, upper=upper,
                   p_ref_max=params.model["model.p_ref_max_mpa"],
                   tau_max=params.model["model.tau_motor_max"])

    def clip(self, commands: np.ndarray) -> np.ndarray:
        """Commands (N, 2) inside the plant's limits (it clips what it receives)."""
        return np.column_stack([np.clip(commands[:, 0], 0.0, self.p_ref_max),
                                np.clip(commands[:, 1], -self.tau_max, self.tau_max)])


@njit(cache=True)
def _segments(starts, ends, x_starts, u, h, substeps, arm, law, lower, upper):
    out = np.full((u.shape[0] + 1, 3), np.nan)
    for s in range(starts.shape[0]):
        x = x_starts[s].copy()
        for k in range(starts[s], ends[s]):
            x = plant_period(x, u[k], h, substeps, lower, upper, arm, law)[0]
            out[k + 1] = x
    return out


def simulate_segments(arm: ArmModel, integration: Integration, commands: np.ndarray,
                      starts: np.ndarray, ends: np.ndarray, x_starts: np.ndarray,
                      law: ForceLaw | None = None) -> np.ndarray:
    """Predicted states (N+1, 3) [rad, rad/s, MPa]: from ``x_starts[s]`` (S, 3) at step
    ``starts[s]`` through the commands (N, 2) to step ``ends[s]``; row k holds the
    prediction of the segment that ends at or runs through k (never a start state),
    NaN outside every segment. Segments must not overlap (a start may equal the
    previous end). ``law`` defaults to the arm's exact law, the plant's."""
    return _segments(np.asarray(starts, np.int64), np.asarray(ends, np.int64),
                     np.ascontiguousarray(x_starts, dtype=float),
                     np.ascontiguousarray(commands, dtype=float),
                     integration.period / integration.substeps, integration.substeps, arm,
                     law or plant_force_law(arm), integration.lower, integration.upper)


def simulate(arm: ArmModel, integration: Integration, commands: np.ndarray,
             x0: np.ndarray) -> np.ndarray:
    """The open-loop prediction (N+1, 3) of the whole record from ``x0`` (3,)."""
    states = simulate_segments(arm, integration, commands, np.array([0]),
                               np.array([commands.shape[0]]), np.asarray(x0, float)[None, :])
    states[0] = x0
    return states
