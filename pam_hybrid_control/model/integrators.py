"""Integrators of the arm's dynamics: the planner's RK4 step with its exact
Jacobians, and the plant's substepped RK4.

Both hold the inputs over the step (zero-order hold). The planner fixes the
valve lag's time constant t_c by the state at the step's start; the plant
re-evaluates it at every substep (docs/model.md, "The discrete step").
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pam_hybrid_control.model.arm import (
    N_STATE,
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    ArmModel,
    ForceLaw,
    dynamics_jacobians,
    lag_time_constant,
    rates,
)
from pam_hybrid_control.solver.linalg import matmul


@njit(cache=True)
def rk4_scalar(theta: float, theta_dot: float, pressure: float, p_ref: float, tau_m: float,
               t_c: float, h: float, arm: ArmModel, law: ForceLaw):
    """One classical RK4 step of length h [s] on scalars, inputs and t_c held."""
    a1, b1, c1 = rates(theta, theta_dot, pressure, p_ref, tau_m, t_c, arm, law)
    a2, b2, c2 = rates(theta + 0.5 * h * a1, theta_dot + 0.5 * h * b1, pressure + 0.5 * h * c1,
                       p_ref, tau_m, t_c, arm, law)
    a3, b3, c3 = rates(theta + 0.5 * h * a2, theta_dot + 0.5 * h * b2, pressure + 0.5 * h * c2,
                       p_ref, tau_m, t_c, arm, law)
    a4, b4, c4 = rates(theta + h * a3, theta_dot + h * b3, pressure + h * c3,
                       p_ref, tau_m, t_c, arm, law)
    w = h / 6.0
    return (theta + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            theta_dot + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            pressure + w * (c1 + 2.0 * c2 + 2.0 * c3 + c4))




@njit(cache=True)
def rk4_step(x: np.ndarray, u: np.ndarray, h: float, arm: ArmModel,
             law: ForceLaw) -> np.ndarray:
    """The planner's step (docs/model.md): one RK4 step of length h [s], t_c fixed at start."""
    t_c = lag_time_constant(x[PRESSURE], u[P_REF], arm)
    out = np.empty(N_STATE)
    out[THETA], out[THETA_DOT], out[PRESSURE] = rk4_scalar(
        x[THETA], x[THETA_DOT], x[PRESSURE], u[P_REF], u[TAU_MOTOR], t_c, h, arm, law)
    return out


@njit(cache=True)
def rk4_step_jacobians(x: np.ndarray, u: np.ndarray, h: float, arm: ArmModel,
                       law: ForceLaw):
    """The planner's step and its exact Jacobians A (3, 3), B (3, 2).

    Chain rule through the four stages: with x_i the stage points and F_i the
    Jacobians of f there, dk_i = F_ix (dx_i) + F_iu, dx_i = I + c_i h dk_{i-1}.
    """
    t_c = lag_time_constant(x[PRESSURE], u[P_REF], arm)
    eye = np.eye(N_STATE)
    k1, f1x, f1u = dynamics_jacobians(x, u, t_c, arm, law)
    k2, f2x, f2u = dynamics_jacobians(x + 0.5 * h * k1, u, t_c, arm, law)
    k3, f3x, f3u = dynamics_jacobians(x + 0.5 * h * k2, u, t_c, arm, law)
    k4, f4x, f4u = dynamics_jacobians(x + h * k3, u, t_c, arm, law)
    d1x = f1x
    d1u = f1u
    d2x = matmul(f2x, eye + 0.5 * h * d1x)
    d2u = f2u + 0.5 * h * matmul(f2x, d1u)
    d3x = matmul(f3x, eye + 0.5 * h * d2x)
    d3u = f3u + 0.5 * h * matmul(f3x, d2u)
    d4x = matmul(f4x, eye + h * d3x)
    d4u = f4u + h * matmul(f4x, d3u)
    x_next = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    a = eye + (h / 6.0) * (d1x + 2.0 * d2x + 2.0 * d3x + d4x)
    b = (h / 6.0) * (d1u + 2.0 * d2u + 2.0 * d3u + d4u)
    return x_next, a, b
