"""The paper's throw as an optimal-control problem (shared/MODEL.md section 4).

    J = sum_k dt (w_pam c(x_k)^2 + w_motor tau_m,k^2) + dt w_pam c(x_N)^2
        + w_via_theta (theta_kth - theta_th)^2 + w_via_theta_dot (...)^2
        + w_final_theta (theta_N - theta_f)^2 + w_final_theta_dot (...)^2
        + sum_{k=0}^{N} dt w_range (range violation of theta_k)^2

with c(x) = P (mode ``pressure``, the paper's proposal) or c(x) = tau_p(x)
(mode ``torque``, the conventional baseline). Effort sits on the state P, the
air held in the muscle. Hessians are Gauss-Newton (the square of the
linearised residuals), exact for every term but the tau_p^2 effort.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.model.arm import (
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    ArmModel,
    ForceLaw,
    arm_model_from_params,
    pam_torque,
    planner_force_law,
    rk4_step,
    rk4_step_jacobians,
)
from pam_hybrid_control.solver.ilqg import Problem, policy

MODE_PRESSURE = 0
MODE_TORQUE = 1
MODE_CODES = {"pressure": MODE_PRESSURE, "torque": MODE_TORQUE}


class ThrowCost(NamedTuple):
    """Weights and targets of J (see module doc)."""

    mode: int
    w_pam: float
    w_motor: float
    w_via_theta: float
    w_via_theta_dot: float
    w_final_theta: float
    w_final_theta_dot: float
    w_range: float
    theta_lower: float
    theta_upper: float
    via_index: int
    via_theta: float
    via_theta_dot: float
    final_theta: float
    final_theta_dot: float


class ThrowData(NamedTuple):
    """Everything the compiled step and cost functions need."""

    arm: ArmModel
    force: ForceLaw  # the law the planner differentiates (softplus, maybe blended)
    dt: float  # s
    cost: ThrowCost


@njit(cache=True)
def throw_step(x, u, k, data):
    return rk4_step(x, u, data.dt, data.arm, data.force)


@njit(cache=True)
def throw_step_jacobians(x, u, k, data):
    return rk4_step_jacobians(x, u, data.dt, data.arm, data.force)


@njit(cache=True)
def _effort(x, data):
    """c(x) and dc/dx (3,): pressure [MPa] or PAM torque [N m]."""
    grad = np.zeros(3)
    if data.cost.mode == MODE_PRESSURE:
        grad[PRESSURE] = 1.0
        return x[PRESSURE], grad
    tau, d_p, d_th = pam_torque(x[PRESSURE], x[THETA], data.arm, data.force)
    grad[PRESSURE] = d_p
    grad[THETA] = d_th
    return tau, grad


@njit(cache=True)
def _effort_value(x, data) -> float:
    if data.cost.mode == MODE_PRESSURE:
        return x[PRESSURE]
    return pam_torque(x[PRESSURE], x[THETA], data.arm, data.force)[0]


@njit(cache=True)
def _range_violation(theta, c) -> float:
    """Signed distance [rad] outside the movable range (0 inside)."""
    return max(0.0, theta - c.theta_upper) - max(0.0, c.theta_lower - theta)


@njit(cache=True)
def _state_cost_value(x, k, is_final, data) -> float:
    """State part of the cost at step k (the rollout's; no derivatives)."""
    c = data.cost
    effort = _effort_value(x, data)
    violation = _range_violation(x[THETA], c)
    value = data.dt * (c.w_pam * effort * effort + c.w_range * violation * violation)
    if k == c.via_index:
        value += c.w_via_theta * (x[THETA] - c.via_theta) ** 2 + \
            c.w_via_theta_dot * (x[THETA_DOT] - c.via_theta_dot) ** 2
    if is_final:
        value += c.w_final_theta * (x[THETA] - c.final_theta) ** 2 + \
            c.w_final_theta_dot * (x[THETA_DOT] - c.final_theta_dot) ** 2
    return value


@njit(cache=True)
def _state_cost(x, k, is_final, data):
    """State part of the cost at step k, with gradient (3,) and GN Hessian (3, 3)."""
    c = data.cost
    lx = np.zeros(3)
    lxx = np.zeros((3, 3))
    effort, d_effort = _effort(x, data)
    value = data.dt * c.w_pam * effort * effort
    lx += 2.0 * data.dt * c.w_pam * effort * d_effort
    lxx += 2.0 * data.dt * c.w_pam * np.outer(d_effort, d_effort)
    violation = _range_violation(x[THETA], c)
    if violation != 0.0:
        value += data.dt * c.w_range * violation * violation
        lx[THETA] += 2.0 * data.dt * c.w_range * violation
        lxx[THETA, THETA] += 2.0 * data.dt * c.w_range
    targets = (k == c.via_index, is_final)
    for which in range(2):
        if not targets[which]:
            continue
        if which == 0:
            w_th, w_v, th, v = c.w_via_theta, c.w_via_theta_dot, c.via_theta, c.via_theta_dot
        else:
            w_th, w_v = c.w_final_theta, c.w_final_theta_dot
            th, v = c.final_theta, c.final_theta_dot
        e_th, e_v = x[THETA] - th, x[THETA_DOT] - v
        value += w_th * e_th * e_th + w_v * e_v * e_v
        lx[THETA] += 2.0 * w_th * e_th
        lx[THETA_DOT] += 2.0 * w_v * e_v
        lxx[THETA, THETA] += 2.0 * w_th
        lxx[THETA_DOT, THETA_DOT] += 2.0 * w_v
    return value, lx, lxx


@njit(cache=True)
def throw_running_cost(x, u, k, data):
    value = _state_cost_value(x, k, False, data)
    return value + data.dt * data.cost.w_motor * u[TAU_MOTOR] ** 2


@njit(cache=True)
def throw_running_cost_derivatives(x, u, k, data):
    value, lx, lxx = _state_cost(x, k, False, data)
    w = data.dt * data.cost.w_motor
    lu = np.zeros(2)
    luu = np.zeros((2, 2))
    lu[TAU_MOTOR] = 2.0 * w * u[TAU_MOTOR]
    luu[TAU_MOTOR, TAU_MOTOR] = 2.0 * w
    return value + w * u[TAU_MOTOR] ** 2, lx, lu, lxx, luu, np.zeros((2, 3))


@njit(cache=True)
def throw_final_cost(x, data):
    return _state_cost_value(x, -1, True, data)


@njit(cache=True)
def throw_final_cost_derivatives(x, data):
    return _state_cost(x, -1, True, data)


@njit(cache=True)
def cost_terms(xs, us, data):
    """J split into its parts: effort_pam, effort_motor, via, final, range."""
    c = data.cost
    horizon = us.shape[0]
    out = np.zeros(5)
    for k in range(horizon + 1):
        effort = _effort_value(xs[k], data)
        out[0] += data.dt * c.w_pam * effort * effort
        violation = _range_violation(xs[k, THETA], c)
        out[4] += data.dt * c.w_range * violation * violation
        if k < horizon:
            out[1] += data.dt * c.w_motor * us[k, TAU_MOTOR] ** 2
    kv = c.via_index
    out[2] = c.w_via_theta * (xs[kv, THETA] - c.via_theta) ** 2 + \
        c.w_via_theta_dot * (xs[kv, THETA_DOT] - c.via_theta_dot) ** 2
    out[3] = c.w_final_theta * (xs[horizon, THETA] - c.final_theta) ** 2 + \
        c.w_final_theta_dot * (xs[horizon, THETA_DOT] - c.final_theta_dot) ** 2
    return out


@njit(cache=True, nogil=True)  # the planner node plans in a worker thread
def throw_rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data):
    """Closed-loop rollout of the iLQG policy (see ilqg.Problem); cost +inf if it
    leaves the finite numbers."""
    horizon = u_ref.shape[0]
    xs = np.empty((horizon + 1, 3))
    us = np.empty((horizon, 2))
    xs[0] = x0
    total = 0.0
    for k in range(horizon):
        us[k] = policy(u_ref[k], alpha, k_ff[k], gains[k], xs[k], x_ref[k], u_min[k], u_max[k])
        total += throw_running_cost(xs[k], us[k], k, data)
        xs[k + 1] = throw_step(xs[k], us[k], k, data)
    total += throw_final_cost(xs[horizon], data)
    if not np.isfinite(total) or not np.all(np.isfinite(xs)):
        total = np.inf
    return xs, us, total


@njit(cache=True, nogil=True)  # the planner node plans in a worker thread
def throw_linearize(xs, us, data):
    """RK4 Jacobians and cost derivatives along a trajectory (see ilqg.Problem)."""
    horizon = us.shape[0]
    a = np.empty((horizon, 3, 3))
    b = np.empty((horizon, 3, 2))
    lx = np.empty((horizon, 3))
    lu = np.empty((horizon, 2))
    lxx = np.empty((horizon, 3, 3))
    luu = np.empty((horizon, 2, 2))
    lux = np.empty((horizon, 2, 3))
    for k in range(horizon):
        _, a[k], b[k] = throw_step_jacobians(xs[k], us[k], k, data)
        _, lx[k], lu[k], lxx[k], luu[k], lux[k] = throw_running_cost_derivatives(
            xs[k], us[k], k, data)
    _, lx_final, lxx_final = throw_final_cost_derivatives(xs[horizon], data)
    return a, b, lx, lu, lxx, luu, lux, lx_final, lxx_final


COST_TERM_NAMES = ("effort_pam", "effort_motor", "via", "final", "range")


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


def make_problem(spec: ThrowSpec, eps: float | None = None,
                 affine_weight: float = 0.0) -> Problem:
    """The generic solver's view of the throw, optionally with another force law:
    softplus width ``eps`` [N] and blend ``affine_weight`` (see ForceLaw)."""
    data = spec.data
    if eps is not None or affine_weight:
        width = data.force.width if eps is None else eps
        data = data._replace(force=planner_force_law(data.arm, width, affine_weight))
    return Problem(x0=spec.x0, u_min=spec.u_min, u_max=spec.u_max,
                   rollout=throw_rollout, linearize=throw_linearize, data=data)


def effort_series(xs: np.ndarray, data: ThrowData) -> np.ndarray:
    """c(x_k) along a trajectory (N+1,)."""
    return np.array([_effort_value(x, data) for x in xs])

