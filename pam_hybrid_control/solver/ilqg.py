"""Box-constrained iterative LQG (control-limited DDP), independent of any robot.

Follows Tassa, Mansard and Todorov, "Control-limited differential dynamic
programming" (ICRA 2014):

* backward pass: the Q-function's control block is minimised by a projected-
  Newton box QP, so the feed-forward step respects the limits exactly and the
  feedback rows of clamped controls are zero;
* Levenberg-Marquardt regularisation ``Q_uu + mu I`` with the paper's
  quadratic increase/decrease schedule;
* backtracking line search on the closed-loop rollout, accepted when the actual
  cost reduction is a fair fraction of the expected one;
* stops on relative cost change or on a small feed-forward step (the gradient
  test): ``converged``; on the iteration limit: ``max_iterations``; when no
  step reduces the cost even at the largest regularisation: ``stalled`` (a
  point the solver cannot leave, not proven a minimum); when Q_uu cannot be
  made positive definite or the start is not finite: ``failed``. Each with a
  reason.

A problem supplies two trajectory functions (compiled or not; the driver only
calls them from Python):

* ``rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data)
  -> (xs (N+1, n), us (N, m), cost)``: the closed-loop rollout, whose controls
  are :func:`policy` of each step (so the control law lives here, once);
* ``linearize(xs, us, data) -> (A (N, n, n), B (N, n, m), l_x (N, n), l_u (N, m),
  l_xx (N, n, n), l_uu (N, m, m), l_ux (N, m, n), l_x_final (n,), l_xx_final (n, n))``

where ``data`` is whatever constants the problem needs. Passing compiled
functions into compiled code would defeat numba's on-disk cache, hence the
split at trajectory level.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.solver.box_qp import box_qp
from pam_hybrid_control.solver.linalg import (
    cholesky_solve,
    matmul,
    matmul_tn,
    matvec,
    matvec_t,
    quad_form,
)

# --------------------------------------------------------------------------
# Trajectory kernels, generic over the problem's compiled functions


@njit(cache=True)
def policy(u_ref: np.ndarray, alpha: float, k_ff: np.ndarray, gain: np.ndarray,
           x: np.ndarray, x_ref: np.ndarray, u_min: np.ndarray,
           u_max: np.ndarray) -> np.ndarray:
    """The iLQG control law of one step, clipped to the box:
    u = clip(u_ref + alpha k_ff + K (x - x_ref))."""
    u = u_ref + alpha * k_ff + matvec(gain, x - x_ref)
    return np.minimum(np.maximum(u, u_min), u_max)


@njit(cache=True, nogil=True)  # the planner node plans in a worker thread
def _backward_pass(a, b, lx, lu, lxx, luu, lux, lx_final, lxx_final, u_ref,
                   u_min, u_max, mu, k_prev):
    """Riccati recursion with a box QP per step.

    Returns ``(failed_at, k_ff, gains, expected)``: failed_at is -1 on success
    or the step whose regularised Q_uu was not positive definite; expected holds
    the two coefficients of the expected cost change, alpha e0 + alpha^2 e1.
    """
    horizon, n, m = b.shape
    k_ff = np.zeros((horizon, m))
    gains = np.zeros((horizon, m, n))
    v_x = lx_final.copy()
    v_xx = lxx_final.copy()
    expected = np.zeros(2)
    eye_m = np.eye(m)
    for k in range(horizon - 1, -1, -1):
        q_x = lx[k] + matvec_t(a[k], v_x)
        q_u = lu[k] + matvec_t(b[k], v_x)
        v_xx_a = matmul(v_xx, a[k])
        q_xx = lxx[k] + matmul_tn(a[k], v_xx_a)
        q_ux = lux[k] + matmul_tn(b[k], v_xx_a)
        q_uu = luu[k] + quad_form(b[k], v_xx)
        q_uu = 0.5 * (q_uu + q_uu.T)
        step, free, chol, ok = box_qp(q_uu + mu * eye_m, q_u, u_min[k] - u_ref[k],
                                      u_max[k] - u_ref[k], k_prev[k])
        if not ok:
            return k, k_ff, gains, expected
        # Feedback only through the free controls; clamped rows stay zero.
        rhs = q_ux * free.reshape(m, 1)
        gain = -cholesky_solve(chol, rhs)
        k_ff[k] = step
        gains[k] = gain
        q_uu_step = matvec(q_uu, step)
        expected[0] += step @ q_u
        expected[1] += 0.5 * step @ q_uu_step
        v_x = q_x + matvec_t(gain, q_uu_step + q_u) + matvec_t(q_ux, step)
        gt_q_ux = matmul_tn(gain, q_ux)
        v_xx = q_xx + quad_form(gain, q_uu) + gt_q_ux + gt_q_ux.T
        v_xx = 0.5 * (v_xx + v_xx.T)
    return -1, k_ff, gains, expected


# --------------------------------------------------------------------------
# The driver


@dataclass(frozen=True)
class Problem:
    """A discrete optimal-control problem over ``horizon`` steps (see module doc)."""

    x0: np.ndarray  # (n,)
    u_min: np.ndarray  # (N, m) lower control bounds per step
    u_max: np.ndarray  # (N, m)
    rollout: Callable[..., tuple[np.ndarray, np.ndarray, float]]
    linearize: Callable[..., tuple[np.ndarray, ...]]
    data: Any

    @property
    def horizon(self) -> int:
        return self.u_min.shape[0]


@dataclass(frozen=True)
class Options:
    """Solver settings. The stopping rules come from the parameters
    (:meth:`from_params`); the regularisation schedule's defaults follow
    Tassa et al. 2014 and are the algorithm's own constants."""

    max_iterations: int
    tolerance: float  # relative cost change
    gradient_tolerance: float  # mean max |k| / (|u| + 1)
    mu_init: float = 1e-6
    mu_min: float = 1e-8
    mu_max: float = 1e10
    mu_factor: float = 1.6
    accept_ratio: float = 1e-4  # actual / expected reduction
    mu_converged: float = 1e-5  # the gradient test counts only below this regularisation
    line_search: tuple[float, ...] = tuple(10.0 ** np.linspace(0.0, -3.0, 11))

    @classmethod
    def from_params(cls, params: Params) -> Options:
        """The stopping rules of ``solver.*`` (max_iterations, tolerance, gradient_tolerance)."""
        p = params.planner
        return cls(max_iterations=p["solver.max_iterations"], tolerance=p["solver.tolerance"],
                   gradient_tolerance=p["solver.gradient_tolerance"])


@dataclass
class Solution:
    """States (N+1, n), controls (N, m), feed-forward steps (N, m) and feedback
    gains (N, m, n) of the last backward pass, with the run's bookkeeping."""

    x: np.ndarray
    u: np.ndarray
    k_ff: np.ndarray
    gains: np.ndarray
    cost: float
    cost_history: list[float]
    iterations: int
    status: str  # converged | max_iterations | stalled | failed
    reason: str
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.status == "converged"


Progress = Callable[[int, float, float], None]  # (iteration, cost, mu)


def lqr_gains(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
              q_final: np.ndarray, u_ref: np.ndarray, u_min: np.ndarray,
              u_max: np.ndarray) -> np.ndarray:
    """Time-varying LQR gains (N, m, n) for deviations from a trajectory.

    Dynamics Jacobians ``a`` (N, n, n), ``b`` (N, n, m); stage cost
    ``0.5 dx'q dx + 0.5 du'r du`` (q (n, n), r (m, m)), final ``0.5 dx'q_final dx``.
    A control held at a bound of ``u_min``/``u_max`` (N, m) by ``u_ref`` gets no
    feedback in the direction that would leave the box.
    """
    horizon, n, m = b.shape
    _, _, gains, _ = _backward_pass(
        a, b, np.zeros((horizon, n)), np.zeros((horizon, m)), np.repeat(q[None], horizon, 0),
        np.repeat(r[None], horizon, 0), np.zeros((horizon, m, n)), np.zeros(n),
        np.ascontiguousarray(q_final, float), u_ref, u_min, u_max, 0.0, np.zeros((horizon, m)))
    return gains


def rollout(problem: Problem, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Open-loop rollout of controls ``u`` (N, m), clipped to the box."""
    n, (horizon, m) = problem.x0.shape[0], u.shape
    return problem.rollout(problem.x0, np.zeros((horizon + 1, n)),
                           np.ascontiguousarray(u, float), np.zeros((horizon, m)),
                           np.zeros((horizon, m, n)), 0.0, problem.u_min, problem.u_max,
                           problem.data)


def solve(problem: Problem, u_init: np.ndarray, options: Options,
          progress: Progress | None = None) -> Solution:
    """Run box-constrained iLQG from the controls ``u_init`` (N, m)."""
    timings = {"derivatives": 0.0, "backward": 0.0, "forward": 0.0}
    horizon, m = u_init.shape
    n = problem.x0.shape[0]
    t0 = time.perf_counter()
    xs, us, cost = rollout(problem, u_init)
    timings["forward"] += time.perf_counter() - t0
    if not np.isfinite(cost):
        return Solution(xs, us, np.zeros((horizon, m)), np.zeros((horizon, m, n)), cost,
                        [cost], 0, "failed", "initial rollout is not finite", timings)
    history = [cost]
    mu, mu_factor = options.mu_init, 1.0
    k_ff = np.zeros((horizon, m))
    gains = np.zeros((horizon, m, n))
    status, reason = "max_iterations", f"reached {options.max_iterations} iterations"
    iteration = 0
    for iteration in range(1, options.max_iterations + 1):
        t0 = time.perf_counter()
        derivs = problem.linearize(xs, us, problem.data)
        timings["derivatives"] += time.perf_counter() - t0
        # Backward pass, raising mu until every Q_uu is positive definite.
        t0 = time.perf_counter()
        while True:
            failed_at, new_k, new_gains, expected = _backward_pass(
                *derivs, us, problem.u_min, problem.u_max, mu, k_ff)
            if failed_at < 0:
                break
            mu, mu_factor = _increase(mu, mu_factor, options)
            if mu > options.mu_max:
                break
        timings["backward"] += time.perf_counter() - t0
        if failed_at >= 0:
            status, reason = "failed", f"Q_uu not positive definite at step {failed_at}"
            break
        k_ff, gains = new_k, new_gains
        step_size = float(np.mean(np.max(np.abs(k_ff) / (np.abs(us) + 1.0), axis=1)))
        if step_size < options.gradient_tolerance and mu < options.mu_converged:
            status, reason = "converged", f"feed-forward step {step_size:.2e} below tolerance"
            break
        # Line search on the closed-loop rollout.
        t0 = time.perf_counter()
        accepted = False
        for alpha in options.line_search:
            new_x, new_u, new_cost = problem.rollout(
                problem.x0, xs, us, k_ff, gains, alpha, problem.u_min, problem.u_max,
                problem.data)
            predicted = -(alpha * expected[0] + alpha * alpha * expected[1])
            actual = cost - new_cost
            ratio = actual / predicted if predicted > 0 else np.sign(actual)
            if ratio > options.accept_ratio:
                accepted = True
                break
        timings["forward"] += time.perf_counter() - t0
        if accepted:
            mu, mu_factor = _decrease(mu, mu_factor, options)
            relative = actual / max(abs(cost), 1e-12)
            xs, us, cost = new_x, new_u, new_cost
            history.append(cost)
            if progress is not None:
                progress(iteration, cost, mu)
            if relative < options.tolerance:
                status, reason = "converged", f"relative cost change {relative:.2e} " \
                                              "below tolerance"
                break
        else:
            mu, mu_factor = _increase(mu, mu_factor, options)
            if mu > options.mu_max:
                status, reason = "stalled", "no step reduces the cost, even at the " \
                                            f"largest regularisation (mu > {options.mu_max:g})"
                break
    return Solution(xs, us, k_ff, gains, cost, history, iteration, status, reason, timings)


def _increase(mu: float, factor: float, options: Options) -> tuple[float, float]:
    factor = max(options.mu_factor, factor * options.mu_factor)
    return max(options.mu_min, mu * factor), factor


def _decrease(mu: float, factor: float, options: Options) -> tuple[float, float]:
    factor = min(1.0 / options.mu_factor, factor / options.mu_factor)
    mu = mu * factor
    return (mu if mu > options.mu_min else 0.0), factor
