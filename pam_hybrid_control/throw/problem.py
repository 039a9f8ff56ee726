"""The paper's throw as an optimal-control problem (docs/model.md).

The cost J and its named terms are in :mod:`pam_hybrid_control.throw.cost`;
this module holds the problem's constants (:class:`ThrowData`,
:class:`ThrowSpec`, built from the parameters) and the trajectory kernel the
generic solver calls: the closed-loop rollout, which also linearises the new
trajectory in the same pass (one RK4 evaluation per step for the step, its
Jacobians and the cost derivatives).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.model.arm import (
    N_INPUT,
    N_STATE,
    ArmModel,
    ForceLaw,
    arm_model_from_params,
    planner_force_law,
)
from pam_hybrid_control.model.integrators import rk4_jacobians_scalar, rk4_scalar
from pam_hybrid_control.solver.ilqg import Problem, control
from pam_hybrid_control.solver.linalg import DYN_A, ROW, unpack
from pam_hybrid_control.throw.cost import MODE_CODES, ThrowCost, stage_cost


class ThrowData(NamedTuple):
    """Everything the compiled step and cost functions need."""

    arm: ArmModel
    force: ForceLaw  # the law the planner differentiates (softplus)
    dt: float  # s
    cost: ThrowCost


@njit(cache=True, nogil=True)
def throw_rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data, xs, us, lin,
                  derivs):
    """The closed-loop rollout of the iLQG policy (see ilqg's module doc): the
    states, controls and cost, and with ``derivs`` in the same pass the RK4
    Jacobians and the cost derivatives of every step into the packed rows ``lin``.
    The cost is +inf if the trajectory leaves the finite numbers."""
    horizon = u_ref.shape[0]
    theta, theta_dot, pressure = x0[0], x0[1], x0[2]
    total = 0.0
    for k in range(horizon):
        xs[k, 0], xs[k, 1], xs[k, 2] = theta, theta_dot, pressure
        p_ref, tau_m = control(k, theta, theta_dot, pressure, alpha, x_ref, u_ref, k_ff, gains,
                               u_min, u_max)
        us[k, 0], us[k, 1] = p_ref, tau_m
        row = lin[k]
        for value in stage_cost(xs[k], us[k], k, False, data, derivs, row):
            total += value
        if derivs:
            step = rk4_jacobians_scalar(theta, theta_dot, pressure, p_ref, tau_m, data.dt,
                                        data.arm, data.force)
            for i in range(N_STATE * N_STATE + N_STATE * N_INPUT):
                row[DYN_A + i] = step[N_STATE + i]
            theta, theta_dot, pressure = step[0], step[1], step[2]
        else:
            theta, theta_dot, pressure = rk4_scalar(theta, theta_dot, pressure, p_ref, tau_m,
                                                    data.dt, data.arm, data.force)
    xs[horizon, 0], xs[horizon, 1], xs[horizon, 2] = theta, theta_dot, pressure
    for value in stage_cost(xs[horizon], us[horizon - 1], horizon, True, data, derivs,
                            lin[horizon]):
        total += value
    return total if math.isfinite(total) else math.inf


class ThrowSpec(NamedTuple):
    """The problem's sizes and constants, in the planner's units."""

    data: ThrowData
    horizon: int
    x0: np.ndarray
    u_min: np.ndarray  # (N, 2)
    u_max: np.ndarray  # (N, 2)

    def shifted(self, steps: int, x0: np.ndarray) -> ThrowSpec:
        """The rest of the throw from step ``steps`` on, starting at ``x0`` (3,): the
        problem of a shrinking-horizon re-plan (pair it with ilqg.shift of the plan).
        Targets keep their times; a via point already passed no longer counts."""
        if not 0 <= steps < self.horizon:
            raise ValueError(f"cannot shift a {self.horizon}-step throw by {steps}")
        cost = self.data.cost._replace(via_index=self.data.cost.via_index - steps)
        return ThrowSpec(self.data._replace(cost=cost), self.horizon - steps,
                         np.asarray(x0, float).copy(), self.u_min[steps:].copy(),
                         self.u_max[steps:].copy())


def throw_spec(params: Params, mode: str | None = None, eps: float | None = None,
               dt: float | None = None, horizon_s: float | None = None) -> ThrowSpec:
    """Build the throw for ``mode`` (default: task.mode) from validated params.

    ``dt`` and ``horizon_s`` override the period and horizon (resampling the same
    throw, e.g. for scaling benchmarks); the via time keeps its value in seconds.
    """
    p = params.planner
    mode = mode or p["task.mode"]
    arm = arm_model_from_params(params.model_dict())
    dt = dt or params.model["model.control_period"]
    horizon_s = horizon_s or p["task.horizon"]
    horizon = int(round(horizon_s / dt))
    weights = {k.split(".")[-1]: v for k, v in p.items() if k.startswith(f"cost.{mode}.")}
    cost = ThrowCost(
        mode=MODE_CODES[mode],
        w_pam=weights["w_pam"], w_motor=weights["w_motor"],
        w_via_theta=weights["w_via_theta"], w_via_theta_dot=weights["w_via_theta_dot"],
        w_final_theta=weights["w_final_theta"],
        w_final_theta_dot=weights["w_final_theta_dot"],
        w_range=p["cost.w_range"],
        theta_lower=params.model["model.theta_lower"],
        theta_upper=params.model["model.theta_upper"],
        via_index=int(round(p["task.via_time"] / dt)),
        via_theta=p["task.via_theta"], via_theta_dot=p["task.via_theta_dot"],
        final_theta=p["task.final_theta"], final_theta_dot=p["task.final_theta_dot"],
    )
    force = planner_force_law(arm, eps or p["solver.smoothing_force"])
    data = ThrowData(arm=arm, force=force, dt=float(dt), cost=cost)
    x0 = np.array([params.model["start.theta"], params.model["start.theta_dot"],
                   params.model["start.pressure_mpa"]])
    u_min = np.tile([0.0, -params.model["model.tau_motor_max"]], (horizon, 1))
    u_max = np.tile([params.model["model.p_ref_max_mpa"], params.model["model.tau_motor_max"]],
                    (horizon, 1))
    return ThrowSpec(data, horizon, x0, u_min, u_max)


def make_problem(spec: ThrowSpec, eps: float | None = None) -> Problem:
    """The generic solver's view of the throw, optionally with another softplus
    width ``eps`` [N] of the force law."""
    data = spec.data
    if eps is not None:
        data = data._replace(force=planner_force_law(data.arm, eps))
    return Problem(x0=spec.x0, u_min=spec.u_min, u_max=spec.u_max, rollout=throw_rollout,
                   data=data)


def linearize(spec: ThrowSpec, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The open-loop trajectory of controls ``u`` (N, 2) from spec.x0 and its RK4
    Jacobians: (states (N+1, 3), A (N, 3, 3), B (N, 3, 2))."""
    n = spec.horizon
    xs, us, lin = np.empty((n + 1, N_STATE)), np.empty((n, N_INPUT)), np.zeros((n + 1, ROW))
    throw_rollout(spec.x0, np.zeros((n + 1, N_STATE)), np.ascontiguousarray(u, float),
                  np.zeros((n, N_INPUT)), np.zeros((n, N_INPUT, N_STATE)), 0.0, spec.u_min,
                  spec.u_max, spec.data, xs, us, lin, True)
    a, b, _, _ = unpack(lin[:n])
    return xs, a, b
