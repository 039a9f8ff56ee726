"""Box-constrained iterative LQG (control-limited DDP), independent of any robot.

Follows Tassa, Mansard and Todorov, "Control-limited differential dynamic
programming" (ICRA 2014):

* backward pass: the Q-function's control block is minimised by a box QP
  (closed form for two controls, :mod:`~pam_hybrid_control.solver.box_qp`), so
  the feed-forward step respects the limits exactly and the feedback rows of
  clamped controls are zero;
* Levenberg-Marquardt regularisation ``Q_uu + mu I`` with the paper's
  quadratic increase/decrease schedule;
* a backtracking line search on the closed-loop rollout (halving the step),
  accepted when the actual cost reduction is a fair fraction of the expected
  one; it starts at the step accepted last time (longer after a first-try
  success), so that one or two rollouts per iteration are the rule;
* stops on relative cost change or on a small feed-forward step (the gradient
  test): ``converged``; on the iteration limit: ``max_iterations``; when no
  step reduces the cost even at the largest regularisation: ``stalled`` (a
  point the solver cannot leave, not proven a minimum); when Q_uu cannot be
  made positive definite or the start is not finite: ``failed``; on the
  caller's budget: ``deadline`` or ``cancelled`` (checked between iterations).
  Each with a reason. The cost only ever decreases, so the solution returned
  is always the best one found.

The kernels are unrolled for n = 3 states and m = 2 controls (scalar
arithmetic, nothing allocated per step); :mod:`~pam_hybrid_control.solver.linalg`
describes the packed row in which a problem hands over one step's
linearisation. A problem supplies one compiled trajectory function (the driver
calls it from Python, which keeps numba's on-disk cache working):

* ``rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data, xs, us, lin,
  derivs) -> cost``: the closed-loop rollout whose controls are :func:`control`
  of each step (the control law lives here, once), written into ``xs``
  (N+1, 3) and ``us`` (N, 2); with ``derivs`` it also fills ``lin`` (N+1, ROW)
  with the dynamics Jacobians and cost derivatives along the new trajectory
  (row N: the final cost), in the same pass.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.solver.box_qp import box_qp_2d
from pam_hybrid_control.solver.linalg import (
    DYN_A,
    DYN_B,
    GRAD,
    N_INPUT,
    N_STATE,
    ROW,
    hess_index,
    pack,
)

STATUSES = ("converged", "max_iterations", "stalled", "failed", "cancelled", "deadline")
_FINAL = ("converged", "stalled", "failed")  # a solver that ended so cannot go on

# --------------------------------------------------------------------------
# Kernels


@njit(cache=True, nogil=True, inline="always")
def control(k, x0, x1, x2, alpha, x_ref, u_ref, k_ff, gains, u_min, u_max):
    """The iLQG control law of step k, clipped to the box, as two scalars:
    u = clip(u_ref + alpha k_ff + K (x - x_ref))."""
    d0, d1, d2 = x0 - x_ref[k, 0], x1 - x_ref[k, 1], x2 - x_ref[k, 2]
    u0 = u_ref[k, 0] + alpha * k_ff[k, 0] + (gains[k, 0, 0] * d0 + gains[k, 0, 1] * d1
                                             + gains[k, 0, 2] * d2)
    u1 = u_ref[k, 1] + alpha * k_ff[k, 1] + (gains[k, 1, 0] * d0 + gains[k, 1, 1] * d1
                                             + gains[k, 1, 2] * d2)
    return min(max(u0, u_min[k, 0]), u_max[k, 0]), min(max(u1, u_min[k, 1]), u_max[k, 1])


@njit(cache=True, nogil=True)
def policy(u_ref: np.ndarray, alpha: float, k_ff: np.ndarray, gains: np.ndarray, k: int,
           x: np.ndarray, x_ref: np.ndarray, u_min: np.ndarray,
           u_max: np.ndarray) -> np.ndarray:
    """:func:`control` of step k for Python rollouts: (2,) from arrays of the whole
    trajectory (u_ref, k_ff, u_min, u_max (N, 2), gains (N, 2, 3), x_ref (N+1, 3))."""
    u = np.empty(N_INPUT)
    u[0], u[1] = control(k, x[0], x[1], x[2], alpha, x_ref, u_ref, k_ff, gains, u_min, u_max)
    return u


@njit(cache=True, nogil=True)
def backward_pass(lin, u_ref, u_min, u_max, mu, k_ff, gains, expected):
    """Riccati recursion with a box QP per step, in scalars (n = 3, m = 2).

    Reads the packed rows ``lin`` (N+1, ROW), writes the feed-forward steps
    ``k_ff`` (N, 2), the gains (N, 2, 3) and the two coefficients of the expected
    cost change alpha e0 + alpha^2 e1 into ``expected`` (2,). Returns -1, or the
    step whose regularised Q_uu was not positive definite on the free controls.
    """
    n = u_ref.shape[0]
    v0, v1, v2 = lin[n, GRAD], lin[n, GRAD + 1], lin[n, GRAD + 2]
    w00, w01, w02 = lin[n, hess_index(0, 0)], lin[n, hess_index(0, 1)], lin[n, hess_index(0, 2)]
    w11, w12, w22 = lin[n, hess_index(1, 1)], lin[n, hess_index(1, 2)], lin[n, hess_index(2, 2)]
    e0, e1 = 0.0, 0.0
    for k in range(n - 1, -1, -1):
        a00, a01, a02 = lin[k, DYN_A], lin[k, DYN_A + 1], lin[k, DYN_A + 2]
        a10, a11, a12 = lin[k, DYN_A + 3], lin[k, DYN_A + 4], lin[k, DYN_A + 5]
        a20, a21, a22 = lin[k, DYN_A + 6], lin[k, DYN_A + 7], lin[k, DYN_A + 8]
        b00, b01, b10 = lin[k, DYN_B], lin[k, DYN_B + 1], lin[k, DYN_B + 2]
        b11, b20, b21 = lin[k, DYN_B + 3], lin[k, DYN_B + 4], lin[k, DYN_B + 5]
        # Q_x = l_x + A'V_x, Q_u = l_u + B'V_x
        qx0 = lin[k, GRAD] + a00 * v0 + a10 * v1 + a20 * v2
        qx1 = lin[k, GRAD + 1] + a01 * v0 + a11 * v1 + a21 * v2
        qx2 = lin[k, GRAD + 2] + a02 * v0 + a12 * v1 + a22 * v2
        qu0 = lin[k, GRAD + 3] + b00 * v0 + b10 * v1 + b20 * v2
        qu1 = lin[k, GRAD + 4] + b01 * v0 + b11 * v1 + b21 * v2
        # V_xx A and V_xx B
        p00 = w00 * a00 + w01 * a10 + w02 * a20
        p01 = w00 * a01 + w01 * a11 + w02 * a21
        p02 = w00 * a02 + w01 * a12 + w02 * a22
        p10 = w01 * a00 + w11 * a10 + w12 * a20
        p11 = w01 * a01 + w11 * a11 + w12 * a21
        p12 = w01 * a02 + w11 * a12 + w12 * a22
        p20 = w02 * a00 + w12 * a10 + w22 * a20
        p21 = w02 * a01 + w12 * a11 + w22 * a21
        p22 = w02 * a02 + w12 * a12 + w22 * a22
        s00 = w00 * b00 + w01 * b10 + w02 * b20
        s01 = w00 * b01 + w01 * b11 + w02 * b21
        s10 = w01 * b00 + w11 * b10 + w12 * b20
        s11 = w01 * b01 + w11 * b11 + w12 * b21
        s20 = w02 * b00 + w12 * b10 + w22 * b20
        s21 = w02 * b01 + w12 * b11 + w22 * b21
        # Q_xx = l_xx + A'V_xx A (upper triangle), Q_ux = l_ux + B'V_xx A, Q_uu = l_uu + B'V_xx B
        q00 = lin[k, hess_index(0, 0)] + a00 * p00 + a10 * p10 + a20 * p20
        q01 = lin[k, hess_index(0, 1)] + a00 * p01 + a10 * p11 + a20 * p21
        q02 = lin[k, hess_index(0, 2)] + a00 * p02 + a10 * p12 + a20 * p22
        q11 = lin[k, hess_index(1, 1)] + a01 * p01 + a11 * p11 + a21 * p21
        q12 = lin[k, hess_index(1, 2)] + a01 * p02 + a11 * p12 + a21 * p22
        q22 = lin[k, hess_index(2, 2)] + a02 * p02 + a12 * p12 + a22 * p22
        x00 = lin[k, hess_index(3, 0)] + b00 * p00 + b10 * p10 + b20 * p20
        x01 = lin[k, hess_index(3, 1)] + b00 * p01 + b10 * p11 + b20 * p21
        x02 = lin[k, hess_index(3, 2)] + b00 * p02 + b10 * p12 + b20 * p22
        x10 = lin[k, hess_index(4, 0)] + b01 * p00 + b11 * p10 + b21 * p20
        x11 = lin[k, hess_index(4, 1)] + b01 * p01 + b11 * p11 + b21 * p21
        x12 = lin[k, hess_index(4, 2)] + b01 * p02 + b11 * p12 + b21 * p22
        h00 = lin[k, hess_index(3, 3)] + b00 * s00 + b10 * s10 + b20 * s20
        h01 = lin[k, hess_index(3, 4)] + b00 * s01 + b10 * s11 + b20 * s21
        h11 = lin[k, hess_index(4, 4)] + b01 * s01 + b11 * s11 + b21 * s21
        # The step: a box QP on the regularised Q_uu, bounds relative to u_ref.
        r00, r11 = h00 + mu, h11 + mu
        k0, k1, free0, free1, ok = box_qp_2d(
            r00, h01, r11, qu0, qu1, u_min[k, 0] - u_ref[k, 0], u_max[k, 0] - u_ref[k, 0],
            u_min[k, 1] - u_ref[k, 1], u_max[k, 1] - u_ref[k, 1])
        if not ok:
            return k
        # Feedback only through the free controls; clamped rows stay zero.
        g00 = g01 = g02 = g10 = g11 = g12 = 0.0
        if free0 and free1:
            det = r00 * r11 - h01 * h01
            i00, i01, i11 = r11 / det, -h01 / det, r00 / det
            g00, g01, g02 = (-(i00 * x00 + i01 * x10), -(i00 * x01 + i01 * x11),
                             -(i00 * x02 + i01 * x12))
            g10, g11, g12 = (-(i01 * x00 + i11 * x10), -(i01 * x01 + i11 * x11),
                             -(i01 * x02 + i11 * x12))
        elif free0:
            g00, g01, g02 = -x00 / r00, -x01 / r00, -x02 / r00
        elif free1:
            g10, g11, g12 = -x10 / r11, -x11 / r11, -x12 / r11
        k_ff[k, 0], k_ff[k, 1] = k0, k1
        gains[k, 0, 0], gains[k, 0, 1], gains[k, 0, 2] = g00, g01, g02
        gains[k, 1, 0], gains[k, 1, 1], gains[k, 1, 2] = g10, g11, g12
        # Expected change and the value function, with the unregularised Q_uu.
        t0 = h00 * k0 + h01 * k1
        t1 = h01 * k0 + h11 * k1
        e0 += k0 * qu0 + k1 * qu1
        e1 += 0.5 * (k0 * t0 + k1 * t1)
        c0, c1 = t0 + qu0, t1 + qu1  # Q_uu k + Q_u
        v0 = qx0 + g00 * c0 + g10 * c1 + x00 * k0 + x10 * k1
        v1 = qx1 + g01 * c0 + g11 * c1 + x01 * k0 + x11 * k1
        v2 = qx2 + g02 * c0 + g12 * c1 + x02 * k0 + x12 * k1
        # V_xx = Q_xx + K'Q_uu K + K'Q_ux + Q_ux'K
        m00, m01, m02 = h00 * g00 + h01 * g10, h00 * g01 + h01 * g11, h00 * g02 + h01 * g12
        m10, m11, m12 = h01 * g00 + h11 * g10, h01 * g01 + h11 * g11, h01 * g02 + h11 * g12
        w00 = q00 + g00 * (m00 + 2.0 * x00) + g10 * (m10 + 2.0 * x10)
        w01 = q01 + g00 * (m01 + x01) + g10 * (m11 + x11) + x00 * g01 + x10 * g11
        w02 = q02 + g00 * (m02 + x02) + g10 * (m12 + x12) + x00 * g02 + x10 * g12
        w11 = q11 + g01 * (m01 + 2.0 * x01) + g11 * (m11 + 2.0 * x11)
        w12 = q12 + g01 * (m02 + x02) + g11 * (m12 + x12) + x01 * g02 + x11 * g12
        w22 = q22 + g02 * (m02 + 2.0 * x02) + g12 * (m12 + 2.0 * x12)
    expected[0], expected[1] = e0, e1
    return -1


@njit(cache=True, nogil=True)
def _step_size(k_ff, us):
    """The gradient test's measure: mean over steps of max_i |k_i| / (|u_i| + 1)."""
    total = 0.0
    for k in range(us.shape[0]):
        total += max(abs(k_ff[k, 0]) / (abs(us[k, 0]) + 1.0),
                     abs(k_ff[k, 1]) / (abs(us[k, 1]) + 1.0))
    return total / us.shape[0]


# --------------------------------------------------------------------------
# The driver


@dataclass(frozen=True)
class Problem:
    """A discrete optimal-control problem over ``horizon`` steps (see module doc)."""

    x0: np.ndarray  # (3,)
    u_min: np.ndarray  # (N, 2) lower control bounds per step
    u_max: np.ndarray  # (N, 2)
    rollout: Callable[..., float]
    data: Any

    def __post_init__(self) -> None:
        if self.x0.shape != (N_STATE,) or self.u_min.ndim != 2 or \
                self.u_min.shape[1] != N_INPUT or self.u_max.shape != self.u_min.shape:
            raise ValueError(f"the solver's kernels are unrolled for {N_STATE} states and "
                             f"{N_INPUT} controls: got x0 {self.x0.shape}, u_min "
                             f"{self.u_min.shape}, u_max {self.u_max.shape}")

    @property
    def horizon(self) -> int:
        return self.u_min.shape[0]


@dataclass(frozen=True)
class Options:
    """Solver settings. The stopping rules come from the parameters
    (:meth:`from_params`); the regularisation schedule's and the line search's
    defaults are the algorithm's own constants (Tassa et al. 2014)."""

    max_iterations: int
    tolerance: float  # relative cost change
    gradient_tolerance: float  # mean max |k| / (|u| + 1)
    mu_init: float = 1e-6
    mu_min: float = 1e-8
    mu_max: float = 1e10
    mu_factor: float = 1.6
    mu_converged: float = 1e-5  # the gradient test counts only below this regularisation
    accept_ratio: float = 1e-4  # actual / expected reduction
    alpha_min: float = 1e-3  # smallest line-search step tried
    alpha_shrink: float = 0.5  # a rejected step is multiplied by this
    alpha_growth: float = 2.0  # a step accepted at once is tried this much longer next time
    alpha_growth_good: float = 4.0  # ... or this much, if its reduction was > 1/2 the expected

    @classmethod
    def from_params(cls, params: Params) -> Options:
        """The stopping rules of ``solver.*`` (max_iterations, tolerance, gradient_tolerance)."""
        return cls.from_values(params.planner)

    @classmethod
    def from_values(cls, p: Mapping[str, Any]) -> Options:
        """:meth:`from_params` from the planner's flat parameter values."""
        return cls(max_iterations=p["solver.max_iterations"], tolerance=p["solver.tolerance"],
                   gradient_tolerance=p["solver.gradient_tolerance"])


@dataclass
class Solution:
    """States (N+1, 3), controls (N, 2), feed-forward steps (N, 2) and feedback
    gains (N, 2, 3) of the last backward pass, with the run's bookkeeping."""

    x: np.ndarray
    u: np.ndarray
    k_ff: np.ndarray
    gains: np.ndarray
    cost: float
    cost_history: list[float]
    iterations: int
    status: str  # one of STATUSES
    reason: str
    timings: dict[str, float] = field(default_factory=dict)  # CPU s of the solving thread
    rollouts: int = 0  # closed-loop rollouts, the initial one and every line-search trial

    @property
    def converged(self) -> bool:
        return self.status == "converged"


Progress = Callable[[int, float, float], None]  # (iteration, cost, mu)


class Workspace:
    """Every array a solve of ``horizon`` steps writes, allocated once: the current
    trajectory, a trial trajectory, their packed linearisations and the policy.
    Reuse it for later solves of the same size (one per thread)."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.xs, self.trial_xs = np.empty((2, horizon + 1, N_STATE))
        self.us, self.trial_us = np.empty((2, horizon, N_INPUT))
        self.lin, self.trial_lin = np.zeros((2, horizon + 1, ROW))
        self.k_ff, self.zero_k_ff = np.zeros((2, horizon, N_INPUT))
        self.gains, self.zero_gains = np.zeros((2, horizon, N_INPUT, N_STATE))
        self.expected = np.zeros(2)

    def swap_trial(self) -> None:
        """The trial trajectory (and its linearisation) becomes the current one."""
        self.xs, self.trial_xs = self.trial_xs, self.xs
        self.us, self.trial_us = self.trial_us, self.us
        self.lin, self.trial_lin = self.trial_lin, self.lin


class Solver:
    """One box-constrained iLQG solve that can be run in slices (a budget of
    iterations, a deadline, a cancel event per call) and resumed."""

    def __init__(self, problem: Problem, options: Options,
                 workspace: Workspace | None = None) -> None:
        if workspace is not None and workspace.horizon != problem.horizon:
            raise ValueError(f"workspace for {workspace.horizon} steps, problem has "
                             f"{problem.horizon}")
        self.problem, self.options = problem, options
        self.ws = workspace or Workspace(problem.horizon)
        self.cost = math.inf
        self.history: list[float] = []
        self.iterations = 0
        self.status, self.reason = "", ""
        self.mu, self.mu_factor, self.alpha = options.mu_init, 1.0, 1.0
        self.timings = {"backward": 0.0, "forward": 0.0}
        self.rollouts = 0
        self._busy = 0.0  # time spent in iterations (for the deadline estimate)

    # -- starting ------------------------------------------------------------

    def start(self, u_init: np.ndarray | None = None,
              warm_start: Solution | None = None) -> None:
        """The initial rollout: open loop from ``u_init`` (N, 2), or closed loop
        around ``warm_start`` (its controls and gains about its states, so that a
        new x0 is pulled back towards the old plan)."""
        ws, p = self.ws, self.problem
        if warm_start is not None:
            _check_shape("warm_start.u", warm_start.u, (p.horizon, N_INPUT))
            x_ref, u_ref, gains = warm_start.x, warm_start.u, warm_start.gains
        elif u_init is not None:
            _check_shape("u_init", u_init, (p.horizon, N_INPUT))
            x_ref, u_ref, gains = ws.trial_xs, u_init, ws.zero_gains
            x_ref[:] = 0.0
        else:
            raise ValueError("solve needs u_init or warm_start")
        t0 = time.thread_time()
        cost = p.rollout(p.x0, np.ascontiguousarray(x_ref, float),
                         np.ascontiguousarray(u_ref, float), ws.zero_k_ff,
                         np.ascontiguousarray(gains, float), 0.0, p.u_min, p.u_max, p.data,
                         ws.xs, ws.us, ws.lin, True)
        self.timings["forward"] += time.thread_time() - t0
        self.rollouts += 1
        self.cost, self.history = cost, [cost]
        if not np.isfinite(cost):
            self.status, self.reason = "failed", "initial rollout is not finite"

    # -- running -------------------------------------------------------------

    @property
    def finished(self) -> bool:
        """True once the solve has ended for good (converged, stalled, failed or
        at its total iteration limit)."""
        return self.status in _FINAL or self.iterations >= self.options.max_iterations

    def run(self, max_iterations: int | None = None, deadline: float | None = None,
            cancel: threading.Event | None = None,
            progress: Progress | None = None) -> Solution:
        """Iterate until the solve ends or this call's budget is spent:
        ``max_iterations`` more iterations, the ``deadline`` (time.monotonic()
        seconds; an iteration that would end after it is not started) or
        ``cancel`` set. Returns the best solution so far."""
        budget = max_iterations if max_iterations is not None else self.options.max_iterations
        done = 0
        while not self.finished:
            if cancel is not None and cancel.is_set():
                return self.solution("cancelled", "cancelled by the caller")
            if deadline is not None:
                mean = self._busy / self.iterations if self.iterations else 0.0
                if time.monotonic() + mean > deadline:
                    return self.solution("deadline", "the deadline left no time for an "
                                                     "iteration")
            if done >= budget:
                return self.solution("max_iterations", f"reached {done} iterations of this "
                                                       "call's budget")
            started = time.perf_counter()
            self._iterate(progress)
            self._busy += time.perf_counter() - started
            done += 1
        if self.status in _FINAL:
            return self.solution(self.status, self.reason)
        return self.solution("max_iterations", f"reached {self.options.max_iterations} "
                                               "iterations")

    def solution(self, status: str, reason: str) -> Solution:
        """A copy of the current (best) trajectory and policy."""
        ws = self.ws
        return Solution(ws.xs.copy(), ws.us.copy(), ws.k_ff.copy(), ws.gains.copy(),
                        self.cost, list(self.history), self.iterations, status, reason,
                        dict(self.timings), self.rollouts)

    def _iterate(self, progress: Progress | None) -> None:
        ws, p, o = self.ws, self.problem, self.options
        self.iterations += 1
        # Backward pass, raising mu until Q_uu is positive definite on the free controls.
        t0 = time.thread_time()
        while True:
            failed_at = backward_pass(ws.lin, ws.us, p.u_min, p.u_max, self.mu, ws.k_ff,
                                      ws.gains, ws.expected)
            if failed_at < 0:
                break
            self._increase()
            if self.mu > o.mu_max:
                break
        self.timings["backward"] += time.thread_time() - t0
        if failed_at >= 0:
            self.status = "failed"
            self.reason = f"Q_uu not positive definite at step {failed_at}"
            return
        step_size = _step_size(ws.k_ff, ws.us)
        if step_size < o.gradient_tolerance and self.mu < o.mu_converged:
            self.status = "converged"
            self.reason = f"feed-forward step {step_size:.2e} below tolerance"
            return
        t0 = time.thread_time()
        accepted, actual, alpha = self._line_search()
        self.timings["forward"] += time.thread_time() - t0
        if not accepted:
            self._increase()
            if self.mu > o.mu_max:
                self.status = "stalled"
                self.reason = ("no step reduces the cost, even at the largest regularisation "
                               f"(mu > {o.mu_max:g})")
            return
        ws.swap_trial()
        self._decrease()
        relative = actual / max(abs(self.cost), 1e-12)
        self.cost = self.cost - actual
        self.history.append(self.cost)
        if progress is not None:
            progress(self.iterations, self.cost, self.mu)
        if relative < o.tolerance:
            self.status = "converged"
            self.reason = f"relative cost change {relative:.2e} below tolerance"

    def _line_search(self) -> tuple[bool, float, float]:
        """(accepted, actual reduction, step) of the closed-loop rollouts tried; the
        accepted trajectory and its linearisation are in the workspace's trial slot.

        Steps alpha, alpha/2, alpha/4, ... down to alpha_min, the first that reduces
        the cost by a fair fraction of the expected reduction
        -(alpha e0 + alpha^2 e1) accepted. The search starts at the step accepted
        last time, or two (four, if the model predicted it well) times that step if
        it was accepted at once, capped at 1: most iterations take one or two
        rollouts, and the steps grow back quickly where the model is good.
        """
        ws, p, o = self.ws, self.problem, self.options
        slope, curvature = ws.expected[0], ws.expected[1]
        first = alpha = self.alpha
        while alpha >= o.alpha_min:
            cost = p.rollout(p.x0, ws.xs, ws.us, ws.k_ff, ws.gains, alpha, p.u_min, p.u_max,
                             p.data, ws.trial_xs, ws.trial_us, ws.trial_lin, True)
            self.rollouts += 1
            predicted = -(alpha * slope + alpha * alpha * curvature)
            actual = self.cost - cost
            ratio = actual / predicted if predicted > 0 else np.sign(actual)
            if ratio > o.accept_ratio:
                if alpha == first:  # next time try further, the more so if the model held
                    grow = o.alpha_growth_good if ratio > 0.5 else o.alpha_growth
                    self.alpha = min(1.0, grow * alpha)
                else:
                    self.alpha = alpha
                return True, actual, alpha
            alpha *= o.alpha_shrink
        return False, 0.0, alpha  # mu goes up; the next search starts where this one did

    def _increase(self) -> None:
        o = self.options
        self.mu_factor = max(o.mu_factor, self.mu_factor * o.mu_factor)
        self.mu = max(o.mu_min, self.mu * self.mu_factor)

    def _decrease(self) -> None:
        o = self.options
        self.mu_factor = min(1.0 / o.mu_factor, self.mu_factor / o.mu_factor)
        mu = self.mu * self.mu_factor
        self.mu = mu if mu > o.mu_min else 0.0


def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if np.shape(array) != shape:
        raise ValueError(f"{name} has shape {np.shape(array)}, the problem needs {shape}")


def solve(problem: Problem, u_init: np.ndarray | None, options: Options,
          progress: Progress | None = None, *, warm_start: Solution | None = None,
          max_iterations: int | None = None, deadline: float | None = None,
          cancel: threading.Event | None = None,
          workspace: Workspace | None = None) -> Solution:
    """Run box-constrained iLQG from the controls ``u_init`` (N, 2), or from a
    previous ``warm_start`` solution (its policy about its trajectory).

    ``max_iterations`` (default: the options'), ``deadline`` (a time.monotonic()
    value) and ``cancel`` bound this call; the solution returned is the best one
    found, with its status (see module doc). ``workspace`` reuses arrays.
    """
    if max_iterations is not None:
        options = dataclasses.replace(options, max_iterations=max_iterations)
    solver = Solver(problem, options, workspace)
    solver.start(u_init, warm_start)
    return solver.run(deadline=deadline, cancel=cancel, progress=progress)


def shift(solution: Solution, steps: int) -> Solution:
    """The solution with its first ``steps`` steps dropped, for a shrinking horizon:
    the warm start of the re-plan from x_steps (whose problem has N - steps steps)."""
    if not 0 <= steps < solution.u.shape[0]:
        raise ValueError(f"cannot shift a {solution.u.shape[0]}-step solution by {steps}")
    return dataclasses.replace(
        solution, x=solution.x[steps:].copy(), u=solution.u[steps:].copy(),
        k_ff=solution.k_ff[steps:].copy(), gains=solution.gains[steps:].copy(),
        cost_history=list(solution.cost_history), timings=dict(solution.timings))


def rollout(problem: Problem, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Open-loop rollout of controls ``u`` (N, 2), clipped to the box."""
    horizon = problem.horizon
    _check_shape("u", u, (horizon, N_INPUT))
    xs, us = np.empty((horizon + 1, N_STATE)), np.empty((horizon, N_INPUT))
    cost = problem.rollout(problem.x0, np.zeros((horizon + 1, N_STATE)),
                           np.ascontiguousarray(u, float), np.zeros((horizon, N_INPUT)),
                           np.zeros((horizon, N_INPUT, N_STATE)), 0.0, problem.u_min,
                           problem.u_max, problem.data, xs, us,
                           np.zeros((horizon + 1, ROW)), False)
    return xs, us, cost


def lqr_gains(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
              q_final: np.ndarray, u_ref: np.ndarray, u_min: np.ndarray,
              u_max: np.ndarray) -> np.ndarray:
    """Time-varying LQR gains (N, 2, 3) for deviations from a trajectory.

    Dynamics Jacobians ``a`` (N, 3, 3), ``b`` (N, 3, 2); stage cost
    ``0.5 dx'q dx + 0.5 du'r du`` (q (3, 3), r (2, 2)), final ``0.5 dx'q_final dx``.
    A control held at a bound of ``u_min``/``u_max`` (N, 2) by ``u_ref`` gets no
    feedback in the direction that would leave the box.
    """
    horizon = b.shape[0]
    hess = np.zeros((horizon + 1, N_STATE + N_INPUT, N_STATE + N_INPUT))
    hess[:horizon, :N_STATE, :N_STATE] = q
    hess[:horizon, N_STATE:, N_STATE:] = r
    hess[horizon, :N_STATE, :N_STATE] = q_final
    a_all = np.concatenate([a, np.zeros((1, N_STATE, N_STATE))])
    b_all = np.concatenate([b, np.zeros((1, N_STATE, N_INPUT))])
    lin = pack(a_all, b_all, np.zeros((horizon + 1, N_STATE + N_INPUT)), hess)
    k_ff = np.zeros((horizon, N_INPUT))
    gains = np.zeros((horizon, N_INPUT, N_STATE))
    failed_at = backward_pass(lin, np.ascontiguousarray(u_ref, float), u_min, u_max, 0.0,
                              k_ff, gains, np.zeros(2))
    if failed_at >= 0:
        raise ValueError(f"the tracking cost's Q_uu is not positive definite at step "
                         f"{failed_at}: r must be positive definite")
    return gains
