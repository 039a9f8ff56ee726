"""The paper's throw as an optimal-control problem (docs/model.md).

The cost J and its named terms are in :mod:`pam_hybrid_control.throw.cost`;
this module holds the problem's constants (:class:`ThrowData`,
:class:`ThrowSpec`, built from the parameters) and the two trajectory kernels
the generic solver calls: the closed-loop rollout and the linearisation.
"""

from __future__ import annotations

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
from pam_hybrid_control.model.integrators import rk4_step, rk4_step_jacobians
from pam_hybrid_control.solver.ilqg import Problem, policy
from pam_hybrid_control.throw.cost import MODE_CODES, N_TERMS, ThrowCost, stage_cost


class ThrowData(NamedTuple):
    """Everything the compiled step and cost functions need."""

    arm: ArmModel
    force: ForceLaw  # the law the planner differentiates (softplus)
    dt: float  # s
    cost: ThrowCost


@njit(cache=True, nogil=True)  # the planner node plans in a worker thread
def throw_rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data):
    """Closed-loop rollout of the iLQG policy (see ilqg.Problem); cost +inf if it
    leaves the finite numbers."""
    horizon = u_ref.shape[0]
    xs = np.empty((horizon + 1, N_STATE))
    us = np.empty((horizon, N_INPUT))
    terms = np.zeros(N_TERMS)
    grad = np.empty(0)
    hess = np.empty((0, 0))
    xs[0] = x0
    total = 0.0
    for k in range(horizon):
        us[k] = policy(u_ref[k], alpha, k_ff[k], gains[k], xs[k], x_ref[k], u_min[k], u_max[k])
        total += stage_cost(xs[k], us[k], k, False, data, False, grad, hess, terms)
        xs[k + 1] = rk4_step(xs[k], us[k], data.dt, data.arm, data.force)
    total += stage_cost(xs[horizon], us[horizon - 1], horizon, True, data, False, grad, hess,
                        terms)
    if not np.isfinite(total) or not np.all(np.isfinite(xs)):
        total = np.inf
    return xs, us, total


@njit(cache=True, nogil=True)  # the planner node plans in a worker thread
def throw_linearize(xs, us, data):
    """RK4 Jacobians and cost derivatives along a trajectory (see ilqg.Problem)."""
    horizon = us.shape[0]
    n, m = N_STATE, N_INPUT
    a = np.empty((horizon, n, n))
    b = np.empty((horizon, n, m))
    lx = np.empty((horizon, n))
    lu = np.empty((horizon, m))
    lxx = np.empty((horizon, n, n))
    luu = np.empty((horizon, m, m))
    lux = np.empty((horizon, m, n))
    terms = np.zeros(N_TERMS)
    grad = np.empty(n + m)
    hess = np.empty((n + m, n + m))
    for k in range(horizon):
        _, a[k], b[k] = rk4_step_jacobians(xs[k], us[k], data.dt, data.arm, data.force)
        stage_cost(xs[k], us[k], k, False, data, True, grad, hess, terms)
        lx[k] = grad[:n]
        lu[k] = grad[n:]
        lxx[k] = hess[:n, :n]
        luu[k] = hess[n:, n:]
        lux[k] = hess[n:, :n]
    stage_cost(xs[horizon], us[horizon - 1], horizon, True, data, True, grad, hess, terms)
    return a, b, lx, lu, lxx, luu, lux, grad[:n].copy(), hess[:n, :n].copy()


class ThrowSpec(NamedTuple):
    """The problem's sizes and constants, in the planner's units."""

    data: ThrowData
    horizon: int
    x0: np.ndarray
    u_min: np.ndarray  # (N, 2)
    u_max: np.ndarray  # (N, 2)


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
    return Problem(x0=spec.x0, u_min=spec.u_min, u_max=spec.u_max,
                   rollout=throw_rollout, linearize=throw_linearize, data=data)
