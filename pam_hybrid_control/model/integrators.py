"""Integrators of the arm's dynamics: the planner's RK4 step with its exact
Jacobians, and the plant's substepped RK4.

Both hold the inputs over the step (zero-order hold). The planner fixes the
valve lag's time constant t_c by the state at the step's start; the plant
re-evaluates it at every substep (docs/model.md, "The discrete step").

:func:`rk4_jacobians_scalar` gives the step and its Jacobians on scalars
(nothing allocated); :func:`rk4_scalar`, the step alone for rollouts that need
no derivatives, evaluates the same stage points in the same order.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pam_hybrid_control.model.arm import (
    N_INPUT,
    N_STATE,
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    ArmModel,
    ForceLaw,
    lag_time_constant,
    rates,
    rates_and_partials,
)


@njit(cache=True, nogil=True, inline="always")
def _stage(c, d, f_theta, f_theta_dot, f_p, inv_i, inv_tc):
    """Jacobians of the next stage's slope, dk/dx = F (I + c D) and
    dk/du = G + F (c E), from the previous stage's D = dk/dx and E = dk/du and this
    stage's partials F (rows [0 1 0], [f_theta f_theta_dot f_p], [0 0 -1/t_c]) and
    G = df/du. Row 2 of D is [0 0 d22] and of E [e20 0] (the pressure's own lag), so
    ``d`` = (d00, d01, d02, d10, d11, d12, d22, e00, e01, e10, e11, e20)."""
    d00, d01, d02, d10, d11, d12, d22, e00, e01, e10, e11, e20 = d
    m00, m01, m02 = 1.0 + c * d00, c * d01, c * d02
    m10, m11, m12 = c * d10, 1.0 + c * d11, c * d12
    m22 = 1.0 + c * d22
    n00, n01, n10, n11, n20 = c * e00, c * e01, c * e10, c * e11, c * e20
    return (m10, m11, m12,
            f_theta * m00 + f_theta_dot * m10,
            f_theta * m01 + f_theta_dot * m11,
            f_theta * m02 + f_theta_dot * m12 + f_p * m22,
            -inv_tc * m22,
            n10, n11,
            f_theta * n00 + f_theta_dot * n10 + f_p * n20,
            inv_i + f_theta * n01 + f_theta_dot * n11,
            inv_tc - inv_tc * n20)


@njit(cache=True, nogil=True, inline="always")
def _mean(w, d1, d2, d3, d4, i):
    """RK4's weighted sum w (d1 + 2 d2 + 2 d3 + d4) of entry i of the stage Jacobians."""
    return w * (d1[i] + 2.0 * d2[i] + 2.0 * d3[i] + d4[i])


@njit(cache=True, nogil=True)
def rk4_jacobians_scalar(theta: float, theta_dot: float, pressure: float, p_ref: float,
                         tau_m: float, h: float, arm: ArmModel, law: ForceLaw):
    """The planner's step (one RK4 step of length h [s], t_c fixed at its start) and
    its exact Jacobians, as scalars: ``(theta', theta_dot', P',
    A00, A01, A02, A10, A11, A12, A20, A21, A22, B00, B01, B10, B11, B20, B21)``.

    Chain rule through the four stages: with x_i the stage points and F_i the
    Jacobians of f there, dk_i/dx = F_i (I + c_i h dk_{i-1}/dx), likewise for u.
    """
    t_c = lag_time_constant(pressure, p_ref, arm)
    inv_tc, inv_i = 1.0 / t_c, 1.0 / arm.inertia
    half = 0.5 * h
    a1, b1, c1, ft1, fv1, fp1 = rates_and_partials(theta, theta_dot, pressure, p_ref, tau_m,
                                                   t_c, arm, law)
    a2, b2, c2, ft2, fv2, fp2 = rates_and_partials(
        theta + half * a1, theta_dot + half * b1, pressure + half * c1, p_ref, tau_m, t_c,
        arm, law)
    a3, b3, c3, ft3, fv3, fp3 = rates_and_partials(
        theta + half * a2, theta_dot + half * b2, pressure + half * c2, p_ref, tau_m, t_c,
        arm, law)
    a4, b4, c4, ft4, fv4, fp4 = rates_and_partials(
        theta + h * a3, theta_dot + h * b3, pressure + h * c3, p_ref, tau_m, t_c, arm, law)
    w = h / 6.0
    # Stage 1: D1 = F1, E1 = G.
    d1 = (0.0, 1.0, 0.0, ft1, fv1, fp1, -inv_tc, 0.0, 0.0, 0.0, inv_i, inv_tc)
    d2 = _stage(half, d1, ft2, fv2, fp2, inv_i, inv_tc)
    d3 = _stage(half, d2, ft3, fv3, fp3, inv_i, inv_tc)
    d4 = _stage(h, d3, ft4, fv4, fp4, inv_i, inv_tc)
    return (theta + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            theta_dot + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            pressure + w * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
            1.0 + _mean(w, d1, d2, d3, d4, 0), _mean(w, d1, d2, d3, d4, 1),
            _mean(w, d1, d2, d3, d4, 2),
            _mean(w, d1, d2, d3, d4, 3), 1.0 + _mean(w, d1, d2, d3, d4, 4),
            _mean(w, d1, d2, d3, d4, 5),
            0.0, 0.0, 1.0 + _mean(w, d1, d2, d3, d4, 6),
            _mean(w, d1, d2, d3, d4, 7), _mean(w, d1, d2, d3, d4, 8),
            _mean(w, d1, d2, d3, d4, 9), _mean(w, d1, d2, d3, d4, 10),
            _mean(w, d1, d2, d3, d4, 11), 0.0)


@njit(cache=True, nogil=True)
def rk4_scalar(theta: float, theta_dot: float, pressure: float, p_ref: float, tau_m: float,
               h: float, arm: ArmModel, law: ForceLaw):
    """The planner's step on scalars, without the Jacobians: the same stage points
    and weights as :func:`rk4_jacobians_scalar`, so the two agree to the last bit."""
    t_c = lag_time_constant(pressure, p_ref, arm)
    half = 0.5 * h
    a1, b1, c1 = rates(theta, theta_dot, pressure, p_ref, tau_m, t_c, arm, law)
    a2, b2, c2 = rates(theta + half * a1, theta_dot + half * b1, pressure + half * c1, p_ref,
                       tau_m, t_c, arm, law)
    a3, b3, c3 = rates(theta + half * a2, theta_dot + half * b2, pressure + half * c2, p_ref,
                       tau_m, t_c, arm, law)
    a4, b4, c4 = rates(theta + h * a3, theta_dot + h * b3, pressure + h * c3, p_ref, tau_m,
                       t_c, arm, law)
    w = h / 6.0
    return (theta + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            theta_dot + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            pressure + w * (c1 + 2.0 * c2 + 2.0 * c3 + c4))


@njit(cache=True, nogil=True)
def rk4_step(x: np.ndarray, u: np.ndarray, h: float, arm: ArmModel,
             law: ForceLaw) -> np.ndarray:
    """The planner's step (docs/model.md): one RK4 step of length h [s], t_c fixed at
    start. Shapes (3,), (2,) -> (3,)."""
    out = np.empty(N_STATE)
    out[THETA], out[THETA_DOT], out[PRESSURE] = rk4_scalar(
        x[THETA], x[THETA_DOT], x[PRESSURE], u[P_REF], u[TAU_MOTOR], h, arm, law)
    return out


@njit(cache=True, nogil=True)
def rk4_step_jacobians(x: np.ndarray, u: np.ndarray, h: float, arm: ArmModel,
                       law: ForceLaw):
    """The planner's step and its exact Jacobians A (3, 3), B (3, 2)."""
    out = rk4_jacobians_scalar(x[THETA], x[THETA_DOT], x[PRESSURE], u[P_REF], u[TAU_MOTOR],
                               h, arm, law)
    x_next = np.empty(N_STATE)
    a = np.empty((N_STATE, N_STATE))
    b = np.empty((N_STATE, N_INPUT))
    for i in range(N_STATE):
        x_next[i] = out[i]
        for j in range(N_STATE):
            a[i, j] = out[N_STATE + N_STATE * i + j]
        for j in range(N_INPUT):
            b[i, j] = out[N_STATE + N_STATE * N_STATE + N_INPUT * i + j]
    return x_next, a, b
