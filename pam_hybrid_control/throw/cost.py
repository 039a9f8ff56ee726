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
rollout, the linearisation and the per-term breakdown alike.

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

MODE_PRESSURE = 0
MODE_TORQUE = 1
MODE_CODES = {"pressure": MODE_PRESSURE, "torque": MODE_TORQUE}

COST_TERM_NAMES = ("effort_pam", "effort_motor", "via", "final", "range")
EFFORT_PAM, EFFORT_MOTOR, VIA, FINAL, RANGE = range(len(COST_TERM_NAMES))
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


@njit(cache=True)
def _square(weight, residual, i, slope_i, j, slope_j, derivs, grad, hess):
    """``weight * residual^2`` for a residual of z_i (and z_j, unless j is NO_COORDINATE)
    with slopes dr/dz_i, dr/dz_j; with ``derivs`` its gradient and Gauss-Newton
    Hessian are added to grad (n+m,) and hess (n+m, n+m)."""
    if derivs:
        g = 2.0 * weight * residual
        h = 2.0 * weight
        grad[i] += g * slope_i
        hess[i, i] += h * (slope_i * slope_i)
        if j != NO_COORDINATE:
            grad[j] += g * slope_j
            hess[j, j] += h * (slope_j * slope_j)
            cross = h * (slope_i * slope_j)
            hess[i, j] += cross
            hess[j, i] += cross
    return weight * residual * residual


@njit(cache=True)
def _effort_pam(x, u, k, final, data, derivs, grad, hess):
    c = data.cost
    weight = data.dt * c.w_pam
    if c.mode == MODE_PRESSURE:
        return _square(weight, x[PRESSURE], PRESSURE, 1.0, NO_COORDINATE, 0.0,
                       derivs, grad, hess)
    tau, d_p, d_th = pam_torque(x[PRESSURE], x[THETA], data.arm, data.force)
    return _square(weight, tau, PRESSURE, d_p, THETA, d_th, derivs, grad, hess)


@njit(cache=True)
def _effort_motor(x, u, k, final, data, derivs, grad, hess):
    if final:  # no control at the final state
        return 0.0
    return _square(data.dt * data.cost.w_motor, u[TAU_MOTOR], Z_TAU_MOTOR, 1.0,
                   NO_COORDINATE, 0.0, derivs, grad, hess)


@njit(cache=True)
def _target(active, x, w_theta, theta, w_theta_dot, theta_dot, derivs, grad, hess):
    """Squared misses of a target (theta, theta_dot), if ``active``."""
    if not active:
        return 0.0
    return (_square(w_theta, x[THETA] - theta, THETA, 1.0, NO_COORDINATE, 0.0,
                    derivs, grad, hess)
            + _square(w_theta_dot, x[THETA_DOT] - theta_dot, THETA_DOT, 1.0, NO_COORDINATE, 0.0,
                      derivs, grad, hess))


@njit(cache=True)
def _via(x, u, k, final, data, derivs, grad, hess):
    c = data.cost
    return _target(k == c.via_index, x, c.w_via_theta, c.via_theta, c.w_via_theta_dot,
                   c.via_theta_dot, derivs, grad, hess)


@njit(cache=True)
def _final(x, u, k, final, data, derivs, grad, hess):
    c = data.cost
    return _target(final, x, c.w_final_theta, c.final_theta, c.w_final_theta_dot,
                   c.final_theta_dot, derivs, grad, hess)


@njit(cache=True)
def _range(x, u, k, final, data, derivs, grad, hess):
    c = data.cost
    # Signed distance [rad] outside the movable range; its slope is 1 on both sides.
    violation = max(0.0, x[THETA] - c.theta_upper) - max(0.0, c.theta_lower - x[THETA])
    if violation == 0.0:
        return 0.0
    return _square(data.dt * c.w_range, violation, THETA, 1.0, NO_COORDINATE, 0.0,
                   derivs, grad, hess)


@njit(cache=True)
def stage_cost(x, u, k, final, data, derivs, grad, hess, terms):
    """The cost of step k (0 <= k <= N; ``final`` at k = N, where ``u`` is ignored).

    Adds each term's value to ``terms[TERM]`` (N_TERMS,) and returns their sum;
    with ``derivs`` also sets grad (n+m,) and hess (n+m, n+m) to the step's
    gradient and Gauss-Newton Hessian in z = (x, u).
    """
    if derivs:
        grad[:] = 0.0
        hess[:] = 0.0
    effort_pam = _effort_pam(x, u, k, final, data, derivs, grad, hess)
    effort_motor = _effort_motor(x, u, k, final, data, derivs, grad, hess)
    via = _via(x, u, k, final, data, derivs, grad, hess)
    final_value = _final(x, u, k, final, data, derivs, grad, hess)
    range_value = _range(x, u, k, final, data, derivs, grad, hess)
    terms[EFFORT_PAM] += effort_pam
    terms[EFFORT_MOTOR] += effort_motor
    terms[VIA] += via
    terms[FINAL] += final_value
    terms[RANGE] += range_value
    return effort_pam + effort_motor + via + final_value + range_value


@njit(cache=True)
def cost_terms(xs: np.ndarray, us: np.ndarray, data) -> np.ndarray:
    """J split into its terms (N_TERMS,), in the order of COST_TERM_NAMES, along
    states (N+1, n) and controls (N, m)."""
    horizon = us.shape[0]
    terms = np.zeros(N_TERMS)
    grad = np.empty(0)
    hess = np.empty((0, 0))
    for k in range(horizon):
        stage_cost(xs[k], us[k], k, False, data, False, grad, hess, terms)
    stage_cost(xs[horizon], us[horizon - 1], horizon, True, data, False, grad, hess, terms)
    return terms
