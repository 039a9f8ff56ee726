"""The throw's cost J as one named list of terms (docs/model.md, "The cost").

    J = sum_{k=0}^{N} [effort_pam + effort_motor + via + final + range](x_k, u_k, k)

    effort_pam    dt w_pam c(x_k)^2, c = P (mode pressure) or tau_p(x) (mode torque)
    effort_motor  dt w_motor tau_m,k^2                                (k < N)
    via           w_via_theta (theta - theta_th)^2 + w_via_theta_dot (...)^2   (k = k_th)
    final         w_final_theta (theta - theta_f)^2 + w_final_theta_dot (...)^2 (k = N)
    range         dt w_range (distance of theta outside the movable range)^2

Every term is a weighted square of a residual r(z) of z = (x, u) =
(theta, theta_dot, P, P_ref, tau_m) that depends on at most two coordinates, so
its value, gradient and Gauss-Newton Hessian (the square of the linearised
residual: exact for every term but the tau_p^2 effort) come from one function,
:func:`_square`. :func:`stage_cost` evaluates the list once per step for the
rollout (with or without derivatives) and the per-term breakdown alike; the
derivatives go into the step's packed row (:mod:`pam_hybrid_control.solver.linalg`).

The kernels read ``data.dt``, ``data.cost`` (a :class:`ThrowCost`), ``data.arm``
and ``data.force`` (see :class:`pam_hybrid_control.throw.problem.ThrowData`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from pam_hybrid_control.model.arm import (
    N_STATE,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    pam_torque,
)
from pam_hybrid_control.solver.linalg import GRAD, ROW, hess_index

MODE_PRESSURE = 0
MODE_TORQUE = 1
MODE_CODES = {"pressure": MODE_PRESSURE, "torque": MODE_TORQUE}

COST_TERM_NAMES = ("effort_pam", "effort_motor", "via", "final", "range")
N_TERMS = len(COST_TERM_NAMES)

Z_TAU_MOTOR = N_STATE + TAU_MOTOR  # tau_m's index in z = (x, u)
NO_COORDINATE = -1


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


@njit(cache=True, nogil=True, inline="always")
def _square(weight, residual, i, slope_i, j, slope_j, derivs, row):
    """``weight * residual^2`` for a residual of z_i (and z_j, unless j is NO_COORDINATE)
    with slopes dr/dz_i, dr/dz_j; with ``derivs`` its gradient and Gauss-Newton
    Hessian are added to the packed ``row``."""
    if derivs:
        g = 2.0 * weight * residual
        h = 2.0 * weight
        row[GRAD + i] += g * slope_i
        row[hess_index(i, i)] += h * (slope_i * slope_i)
        if j != NO_COORDINATE:
            row[GRAD + j] += g * slope_j
            row[hess_index(j, j)] += h * (slope_j * slope_j)
            row[hess_index(i, j)] += h * (slope_i * slope_j)
    return weight * residual * residual


@njit(cache=True, nogil=True, inline="always")
def _effort_pam(x, u, k, final, data, derivs, row):
    c = data.cost
    weight = data.dt * c.w_pam
    if c.mode == MODE_PRESSURE:
        return _square(weight, x[PRESSURE], PRESSURE, 1.0, NO_COORDINATE, 0.0,
                       derivs, row)
    tau, d_p, d_th = pam_torque(x[PRESSURE], x[THETA], data.arm, data.force)
    return _square(weight, tau, PRESSURE, d_p, THETA, d_th, derivs, row)


@njit(cache=True, nogil=True, inline="always")
def _effort_motor(x, u, k, final, data, derivs, row):
    if final:  # no control at the final state
        return 0.0
    return _square(data.dt * data.cost.w_motor, u[TAU_MOTOR], Z_TAU_MOTOR, 1.0,
                   NO_COORDINATE, 0.0, derivs, row)


@njit(cache=True, nogil=True, inline="always")
def _target(active, x, w_theta, theta, w_theta_dot, theta_dot, derivs, row):
    """Squared misses of a target (theta, theta_dot), if ``active``."""
    if not active:
        return 0.0
    return (_square(w_theta, x[THETA] - theta, THETA, 1.0, NO_COORDINATE, 0.0,
                    derivs, row)
            + _square(w_theta_dot, x[THETA_DOT] - theta_dot, THETA_DOT, 1.0, NO_COORDINATE, 0.0,
                      derivs, row))


@njit(cache=True, nogil=True, inline="always")
def _via(x, u, k, final, data, derivs, row):
    c = data.cost
    return _target(k == c.via_index, x, c.w_via_theta, c.via_theta, c.w_via_theta_dot,
                   c.via_theta_dot, derivs, row)


@njit(cache=True, nogil=True, inline="always")
def _final(x, u, k, final, data, derivs, row):
    c = data.cost
    return _target(final, x, c.w_final_theta, c.final_theta, c.w_final_theta_dot,
                   c.final_theta_dot, derivs, row)


@njit(cache=True, nogil=True, inline="always")
def _range(x, u, k, final, data, derivs, row):
    c = data.cost
    # Signed distance [rad] outside the movable range; its slope is 1 on both sides.
    violation = max(0.0, x[THETA] - c.theta_upper) - max(0.0, c.theta_lower - x[THETA])
    if violation == 0.0:
        return 0.0
    return _square(data.dt * c.w_range, violation, THETA, 1.0, NO_COORDINATE, 0.0,
                   derivs, row)


@njit(cache=True, nogil=True, inline="always")
def stage_cost(x, u, k, final, data, derivs, row):
    """The cost terms of step k (0 <= k <= N; ``final`` at k = N, where ``u`` is
    ignored), as a tuple in the order of COST_TERM_NAMES. With ``derivs`` the
    step's gradient and Gauss-Newton Hessian in z = (x, u) replace those in the
    packed ``row`` (ROW,)."""
    if derivs:
        row[GRAD:ROW] = 0.0
    return (_effort_pam(x, u, k, final, data, derivs, row),
            _effort_motor(x, u, k, final, data, derivs, row),
            _via(x, u, k, final, data, derivs, row),
            _final(x, u, k, final, data, derivs, row),
            _range(x, u, k, final, data, derivs, row))


@njit(cache=True, nogil=True)
def cost_terms(xs: np.ndarray, us: np.ndarray, data) -> np.ndarray:
    """J split into its terms (N_TERMS,), in the order of COST_TERM_NAMES, along
    states (N+1, n) and controls (N, m)."""
    horizon = us.shape[0]
    terms = np.zeros(N_TERMS)
    row = np.empty(0)
    for k in range(horizon + 1):
        final = k == horizon
        values = stage_cost(xs[k], us[min(k, horizon - 1)], k, final, data, False, row)
        for i in range(N_TERMS):
            terms[i] += values[i]
    return terms
