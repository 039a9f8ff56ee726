"""The PE-hybrid one-DoF arm: muscle, valve lag and the continuous dynamics
with their derivatives, the one model the planner and the plant share
(integrators in :mod:`pam_hybrid_control.model.integrators`).

State ``x = [theta, theta_dot, P]`` (rad, rad/s, MPa) and input
``u = [P_ref, tau_m]`` (MPa, N m). Pressure is in MPa inside the model because
the paper's fitted force curves (Table I) expect it; ROS topics carry Pa and
:mod:`pam_hybrid_msgs_py` converts at the boundary.

Equations (docs/model.md):

* contraction ``alpha = r (theta - theta_natural) / l_pam``            (eq. 5)
* affine force ``F_lin = ((f_u - f_l) P + P_u f_l - P_l f_u) / (P_u - P_l)`` (eqs. 2-4)
* a muscle only pulls: ``F = max(0, F_lin)`` [corrected]; the planner uses a
  softplus of width ``eps`` instead so that derivatives exist in the dead zone
* ``I theta_ddot = r F + tau_m - mu theta_dot + s m g l sin(theta)``, s = -1
  for a hanging arm [corrected]                                        (eq. 6)
* ``P_dot = (P_ref - P) / t_c``, t_c = t_fill if P_ref > P else t_vent (eqs. 8-9)

Every kernel is compiled with numba and takes the constants as a
:class:`ArmModel` named tuple, so planner and plant call the very same code.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

N_STATE = 3
N_INPUT = 2
THETA, THETA_DOT, PRESSURE = 0, 1, 2
P_REF, TAU_MOTOR = 0, 1

# Force laws (an int so that the compiled kernels can branch on it).
FORCE_CLAMPED = 0  # exact max(0, F_lin): the plant
FORCE_SOFTPLUS = 1  # eps * log(1 + exp(F_lin / eps)): the planner
FORCE_AFFINE = 2  # eq. (2) as printed, for comparison only
FORCE_MODEL_NAMES = ("clamped", "paper_affine")


class ForceLaw(NamedTuple):
    """How the muscle force is computed from F_lin (eq. 2).

    ``kind`` is a FORCE_* code; ``width`` [N] is the softplus width eps_F
    (used by FORCE_SOFTPLUS only).
    """

    kind: int
    width: float = 1.0


class ArmModel(NamedTuple):
    """Constants of the arm, muscle and valve (SI, pressure in MPa)."""

    inertia: float  # kg m^2
    friction: float  # N m s/rad
    gravity_torque: float  # N m, signed: s * m * g * l
    pressure_low: float  # MPa, P_l
    pressure_high: float  # MPa, P_u
    a_l: float  # N, f_l = a_l alpha^2 + b_l alpha + c_l
    b_l: float
    c_l: float
    a_u: float  # N, f_u = a_u alpha^2 + b_u alpha + c_u
    b_u: float
    c_u: float
    tau_fill: float  # s
    tau_vent: float  # s
    pulley_radius: float  # m
    pam_length: float  # m
    theta_natural: float  # rad, alpha = 0 here
    theta_lower: float  # rad, movable range; the force fits hold only inside it
    theta_upper: float  # rad
    force_law: int  # FORCE_* used by the plant (clamped or affine)
    force_scale: float  # [-], PAM force = scale * the fitted force
    coulomb_friction: float  # N m, Coulomb (static) friction torque of the joint


# Velocity [rad/s] over which the Coulomb friction torque reaches its full value (a smooth
# tanh instead of a sign, so that the integrator need not resolve stick-slip events).
COULOMB_VELOCITY = 0.01


def arm_model_from_params(model: dict) -> ArmModel:
    """Build the compiled-kernel constants from validated ``model.*`` parameters."""
    a_l, b_l, c_l = model["force_low_coeffs"]
    a_u, b_u, c_u = model["force_high_coeffs"]
    law = FORCE_CLAMPED if model["force_model"] == "clamped" else FORCE_AFFINE
    return ArmModel(
        inertia=float(model["inertia"]),
        friction=float(model["friction"]),
        gravity_torque=float(model["gravity_sign"] * model["mass"] * model["gravity"]
                             * model["com_length"]),
        pressure_low=float(model["pressure_low_mpa"]),
        pressure_high=float(model["pressure_high_mpa"]),
        a_l=float(a_l), b_l=float(b_l), c_l=float(c_l),
        a_u=float(a_u), b_u=float(b_u), c_u=float(c_u),
        tau_fill=float(model["tau_fill"]),
        tau_vent=float(model["tau_vent"]),
        pulley_radius=float(model["pulley_radius"]),
        pam_length=float(model["pam_length"]),
        theta_natural=float(model["theta_natural"]),
        theta_lower=float(model["theta_lower"]),
        theta_upper=float(model["theta_upper"]),
        force_law=law,
        force_scale=float(model["force_scale"]),
        coulomb_friction=float(model["coulomb_friction"]),
    )


def hard_stops(model: dict) -> tuple[float, float]:
    """The arm's hard joint stops (lower, upper) [rad] from validated ``model.*``
    parameters (keys without the prefix): the movable range widened by ``stop_margin``.
    The model has none (its range term is a soft cost); the plant has them."""
    margin = float(model["stop_margin"])
    return float(model["theta_lower"]) - margin, float(model["theta_upper"]) + margin


def plant_force_law(arm: ArmModel) -> ForceLaw:
    """The exact law of the arm's force model (the plant's)."""
    return ForceLaw(arm.force_law, 1.0)


def planner_force_law(arm: ArmModel, width: float) -> ForceLaw:
    """The law the planner differentiates: softplus of ``width`` [N] in place of the clamp
    (the paper's affine model has no clamp to smooth)."""
    if arm.force_law == FORCE_AFFINE:
        return ForceLaw(FORCE_AFFINE, float(width))
    return ForceLaw(FORCE_SOFTPLUS, float(width))


# --------------------------------------------------------------------------
# Muscle


@njit(cache=True, nogil=True)
def contraction(theta: float, arm: ArmModel) -> float:
    """Contraction rate alpha [-] at joint angle theta [rad] (eq. 5)."""
    return arm.pulley_radius * (theta - arm.theta_natural) / arm.pam_length


@njit(cache=True, nogil=True)
def affine_force(pressure: float, theta: float, arm: ArmModel):
    """Eq. (2): F_lin [N] and its partials dF/dP [N/MPa], dF/dtheta [N/rad].

    The quadratic fits hold only over the movable range (outside it they turn
    back up and would pull with tens of kN at zero pressure), so the angle is
    clamped to that range [assumed]; the plant never leaves it.
    """
    if theta < arm.theta_lower:
        theta, dalpha = arm.theta_lower, 0.0
    elif theta > arm.theta_upper:
        theta, dalpha = arm.theta_upper, 0.0
    else:
        dalpha = arm.pulley_radius / arm.pam_length
    alpha = contraction(theta, arm)
    f_l = (arm.a_l * alpha + arm.b_l) * alpha + arm.c_l
    f_u = (arm.a_u * alpha + arm.b_u) * alpha + arm.c_u
    df_l = (2.0 * arm.a_l * alpha + arm.b_l) * dalpha
    df_u = (2.0 * arm.a_u * alpha + arm.b_u) * dalpha
    span = arm.pressure_high - arm.pressure_low
    force = ((f_u - f_l) * pressure + arm.pressure_high * f_l - arm.pressure_low * f_u) / span
    d_pressure = (f_u - f_l) / span
    d_theta = ((df_u - df_l) * pressure + arm.pressure_high * df_l
               - arm.pressure_low * df_u) / span
    return force, d_pressure, d_theta


@njit(cache=True, nogil=True)
def muscle_force(pressure: float, theta: float, arm: ArmModel, law: ForceLaw):
    """PAM force F [N] under ``law`` with partials dF/dP, dF/dtheta.

    The exact clamp has a zero derivative in the dead zone (F_lin <= 0).
    """
    f_lin, d_p, d_th = affine_force(pressure, theta, arm)
    f_lin *= arm.force_scale
    d_p *= arm.force_scale
    d_th *= arm.force_scale
    if law.kind == FORCE_AFFINE:
        return f_lin, d_p, d_th
    if law.kind == FORCE_CLAMPED:
        if f_lin > 0.0:
            return f_lin, d_p, d_th
        return 0.0, 0.0, 0.0
    z = f_lin / law.width
    if z > 35.0:
        force, slope = f_lin, 1.0
    elif z < -700.0:
        force, slope = 0.0, 0.0
    else:
        e = math.exp(z)  # one exponential for the value and the slope
        force = law.width * math.log1p(e)
        slope = e / (1.0 + e)
    return force, slope * d_p, slope * d_th


@njit(cache=True, nogil=True)
def pam_torque(pressure: float, theta: float, arm: ArmModel, law: ForceLaw):
    """PAM joint torque tau_p = r F [N m] (eq. 1) with partials d/dP, d/dtheta."""
    force, d_p, d_th = muscle_force(pressure, theta, arm, law)
    r = arm.pulley_radius
    return r * force, r * d_p, r * d_th


@njit(cache=True, nogil=True)
def threshold_pressure(theta: float, arm: ArmModel) -> float:
    """Pressure [MPa] below which the muscle gives no force at angle theta."""
    f_lin0, d_p, _ = affine_force(0.0, theta, arm)
    return -f_lin0 / d_p


@njit(cache=True, nogil=True)
def lag_time_constant(pressure: float, p_ref: float, arm: ArmModel) -> float:
    """t_c [s] of the valve lag: filling when the command exceeds the pressure."""
    return arm.tau_fill if p_ref > pressure else arm.tau_vent


# --------------------------------------------------------------------------
# Continuous dynamics


@njit(cache=True, nogil=True)
def rates_and_partials(theta: float, theta_dot: float, pressure: float, p_ref: float,
                       tau_m: float, t_c: float, arm: ArmModel, law: ForceLaw):
    """f(x, u) with t_c held fixed, and the partials of theta_ddot, as six scalars:
    ``(theta_dot, theta_ddot, P_dot, d theta_ddot/d theta, d theta_ddot/d theta_dot,
    d theta_ddot/d P)``. The other partials are constants: d theta_ddot/d tau_m = 1/I,
    dP_dot/dP = -1/t_c, dP_dot/dP_ref = 1/t_c (the rest are 0 or 1).

    Scalar in, scalar out, so that the integrators allocate nothing per stage.
    """
    tau_p, dtau_dp, dtau_dth = pam_torque(pressure, theta, arm, law)
    coulomb, d_coulomb = _coulomb(theta_dot, arm)
    theta_ddot = (tau_p + tau_m - arm.friction * theta_dot - coulomb
                  + arm.gravity_torque * math.sin(theta)) / arm.inertia
    inv_i = 1.0 / arm.inertia
    return (theta_dot, theta_ddot, (p_ref - pressure) / t_c,
            (dtau_dth + arm.gravity_torque * math.cos(theta)) * inv_i,
            -(arm.friction + d_coulomb) * inv_i,
            dtau_dp * inv_i)


@njit(cache=True, nogil=True, inline="always")
def rates(theta: float, theta_dot: float, pressure: float, p_ref: float, tau_m: float,
          t_c: float, arm: ArmModel, law: ForceLaw):
    """f(x, u) as three scalars (theta_dot, theta_ddot, P_dot), t_c held fixed."""
    out = rates_and_partials(theta, theta_dot, pressure, p_ref, tau_m, t_c, arm, law)
    return out[0], out[1], out[2]


@njit(cache=True, nogil=True)
def _coulomb(theta_dot: float, arm: ArmModel):
    """Static (Coulomb) friction torque [N m], smoothed over COULOMB_VELOCITY, and its
    slope d/d theta_dot."""
    if arm.coulomb_friction == 0.0:
        return 0.0, 0.0
    slope = math.tanh(theta_dot / COULOMB_VELOCITY)
    return (arm.coulomb_friction * slope,
            arm.coulomb_friction * (1.0 - slope * slope) / COULOMB_VELOCITY)


@njit(cache=True, nogil=True)
def dynamics(x: np.ndarray, u: np.ndarray, t_c: float, arm: ArmModel,
             law: ForceLaw) -> np.ndarray:
    """x_dot = f(x, u) with the lag time constant t_c held fixed. Shapes (3,), (2,)."""
    return dynamics_jacobians(x, u, t_c, arm, law)[0]


@njit(cache=True, nogil=True)
def dynamics_jacobians(x: np.ndarray, u: np.ndarray, t_c: float, arm: ArmModel,
                       law: ForceLaw):
    """f(x, u) and its analytic Jacobians df/dx (3, 3) and df/du (3, 2)."""
    v, acc, p_dot, d_theta, d_theta_dot, d_p = rates_and_partials(
        x[THETA], x[THETA_DOT], x[PRESSURE], u[P_REF], u[TAU_MOTOR], t_c, arm, law)
    xdot = np.array([v, acc, p_dot])
    fx = np.zeros((N_STATE, N_STATE))
    fx[THETA, THETA_DOT] = 1.0
    fx[THETA_DOT, THETA] = d_theta
    fx[THETA_DOT, THETA_DOT] = d_theta_dot
    fx[THETA_DOT, PRESSURE] = d_p
    fx[PRESSURE, PRESSURE] = -1.0 / t_c
    fu = np.zeros((N_STATE, N_INPUT))
    fu[THETA_DOT, TAU_MOTOR] = 1.0 / arm.inertia
    fu[PRESSURE, P_REF] = 1.0 / t_c
    return xdot, fx, fu


@njit(cache=True, nogil=True)
def pam_torque_series(pressure: np.ndarray, theta: np.ndarray, arm: ArmModel,
                      law: ForceLaw) -> np.ndarray:
    """tau_p [N m] along a trajectory, shapes (N,) -> (N,)."""
    out = np.empty(pressure.shape[0])
    for k in range(pressure.shape[0]):
        out[k] = pam_torque(pressure[k], theta[k], arm, law)[0]
    return out
