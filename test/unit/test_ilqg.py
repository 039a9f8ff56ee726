"""The generic box-constrained iLQG solver: LQR, box limits, monotone cost, its
failure and no-descent branches, and agreement with an independent optimiser on
a short PAM problem."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.solver.box_qp import box_qp
from pam_hybrid_control.throw.problem import make_problem, throw_spec

OPTIONS = ilqg.Options.from_params(load_params())  # the planner's stopping rules

# --------------------------------------------------------------------------
# A linear-quadratic problem (a double integrator), written in plain Python


@dataclasses.dataclass(frozen=True)
class LQ:
    a: np.ndarray
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    q_final: np.ndarray
    horizon: int


def lq_rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data):
    xs = [np.asarray(x0, float)]
    us = []
    cost = 0.0
    for k in range(data.horizon):
        u = ilqg.policy(u_ref[k], alpha, k_ff[k], gains[k], xs[k], x_ref[k], u_min[k], u_max[k])
        us.append(u)
        cost += 0.5 * xs[k] @ data.q @ xs[k] + 0.5 * u @ data.r @ u
        xs.append(data.a @ xs[k] + data.b @ u)
    cost += 0.5 * xs[-1] @ data.q_final @ xs[-1]
    return np.array(xs), np.array(us), cost


def lq_linearize(xs, us, data):
    n, m, horizon = data.a.shape[0], data.b.shape[1], data.horizon
    return (np.repeat(data.a[None], horizon, 0), np.repeat(data.b[None], horizon, 0),
            xs[:-1] @ data.q, us @ data.r, np.repeat(data.q[None], horizon, 0),
            np.repeat(data.r[None], horizon, 0), np.zeros((horizon, m, n)),
            data.q_final @ xs[-1], data.q_final)


def double_integrator(horizon=60, box=np.inf):
    dt = 0.05
    data = LQ(a=np.array([[1.0, dt], [0.0, 1.0]]), b=np.array([[0.5 * dt**2], [dt]]),
              q=np.diag([1.0, 0.1]) * dt, r=np.array([[0.01]]) * dt,
              q_final=np.diag([100.0, 10.0]), horizon=horizon)
    problem = ilqg.Problem(x0=np.array([1.0, 0.0]), u_min=np.full((horizon, 1), -box),
                           u_max=np.full((horizon, 1), box), rollout=lq_rollout,
                           linearize=lq_linearize, data=data)
    return problem, data


def batch_lqr(data: LQ, x0: np.ndarray) -> np.ndarray:
    """The optimal controls of the LQ problem from one linear solve (independent of DDP):
    x = S x0 + T u, minimise 0.5 x'Qx + 0.5 u'Ru over the stacked trajectory."""
    n, m, horizon = data.a.shape[0], data.b.shape[1], data.horizon
    s = np.zeros(((horizon + 1) * n, n))
    t = np.zeros(((horizon + 1) * n, horizon * m))
    power = np.eye(n)
    for k in range(horizon + 1):
        s[k * n:(k + 1) * n] = power
        power = data.a @ power
        for j in range(k):
            t[k * n:(k + 1) * n, j * m:(j + 1) * m] = \
                np.linalg.matrix_power(data.a, k - 1 - j) @ data.b
    q_big = scipy.linalg.block_diag(*([data.q] * horizon + [data.q_final]))
    r_big = scipy.linalg.block_diag(*([data.r] * horizon))
    hessian = t.T @ q_big @ t + r_big
    return np.linalg.solve(hessian, -t.T @ q_big @ s @ x0).reshape(horizon, m)


def test_lqr_solution_in_one_iteration():
    problem, data = double_integrator()
    # Without regularisation the first step is the exact Newton (= LQR) step.
    solution = ilqg.solve(problem, np.zeros((data.horizon, 1)),
                          dataclasses.replace(OPTIONS, mu_init=0.0))
    np.testing.assert_allclose(solution.u, batch_lqr(data, problem.x0), rtol=1e-7, atol=1e-9)
    assert solution.converged
    assert solution.iterations <= 2
    # Feedback gains are the finite-horizon LQR gains: check the last one by hand.
    p_final = data.q_final
    k_last = -np.linalg.solve(data.r + data.b.T @ p_final @ data.b, data.b.T @ p_final @ data.a)
    np.testing.assert_allclose(solution.gains[-1], k_last, rtol=1e-8)


def test_box_limits_hold_exactly_and_cost_never_increases():
    problem, data = double_integrator(box=0.8)
    solution = ilqg.solve(problem, np.zeros((data.horizon, 1)), OPTIONS)
    assert solution.converged
    assert np.all(solution.u >= -0.8) and np.all(solution.u <= 0.8)
    assert np.isclose(solution.u.min(), -0.8)  # the limit is active: a real test of the box
    assert np.all(np.diff(solution.cost_history) <= 1e-12)
    # Against an independent bounded optimiser on the same convex problem.
    def cost(u):
        return lq_rollout(problem.x0, np.zeros((data.horizon + 1, 2)), u.reshape(-1, 1),
                          np.zeros((data.horizon, 1)), np.zeros((data.horizon, 1, 2)), 0.0,
                          problem.u_min, problem.u_max, data)[2]
    reference = scipy.optimize.minimize(cost, np.zeros(data.horizon), method="L-BFGS-B",
                                        bounds=[(-0.8, 0.8)] * data.horizon,
                                        options={"maxiter": 5000, "ftol": 1e-14, "gtol": 1e-10})
    assert solution.cost <= reference.fun * (1 + 1e-6)


def test_box_qp_respects_bounds_and_optimality():
    hessian = np.array([[2.0, 0.5], [0.5, 1.0]])
    gradient = np.array([-4.0, 1.0])
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    x, free, _, ok = box_qp(hessian, gradient, lower, upper, np.zeros(2))
    assert ok
    reference = scipy.optimize.minimize(lambda z: 0.5 * z @ hessian @ z + gradient @ z,
                                        np.zeros(2), bounds=list(zip(lower, upper, strict=True)))
    np.testing.assert_allclose(x, reference.x, atol=1e-6)
    assert x[0] == 1.0 and not free[0]  # clamped at the upper bound


def test_options_come_from_the_parameters():
    params = apply_overrides(load_params(), {"solver.max_iterations": 17,
                                             "solver.tolerance": 3e-6,
                                             "solver.gradient_tolerance": 2e-4})
    options = ilqg.Options.from_params(params)
    assert (options.max_iterations, options.tolerance, options.gradient_tolerance) == \
        (17, 3e-6, 2e-4)


def test_concave_problem_fails_with_the_step():
    # R negative definite beyond any regularisation: Q_uu never becomes positive definite.
    problem, data = double_integrator()
    concave = dataclasses.replace(problem, data=dataclasses.replace(data, r=np.array([[-1e12]])))
    solution = ilqg.solve(concave, np.zeros((data.horizon, 1)), OPTIONS)
    assert solution.status == "failed"
    assert "not positive definite" in solution.reason
    assert solution.iterations == 1 and not solution.converged


def test_non_finite_start_fails():
    problem, data = double_integrator()
    solution = ilqg.solve(dataclasses.replace(problem, x0=np.array([np.nan, 0.0])),
                          np.zeros((data.horizon, 1)), OPTIONS)
    assert solution.status == "failed" and "not finite" in solution.reason
    assert solution.iterations == 0


def test_no_descent_is_stalled_not_converged():
    # A linearisation whose gradient points uphill: every step the model predicts to
    # help raises the true cost, the line search rejects them all and the
    # regularisation climbs to its maximum.
    problem, data = double_integrator()

    def uphill(xs, us, data):
        a, b, lx, lu, lxx, luu, lux, lx_final, lxx_final = lq_linearize(xs, us, data)
        return a, b, -lx, -lu, lxx, luu, lux, -lx_final, lxx_final  # gradients reversed

    stuck = dataclasses.replace(problem, linearize=uphill)
    u0 = np.zeros((data.horizon, 1))
    solution = ilqg.solve(stuck, u0, OPTIONS)
    assert solution.status == "stalled", solution.reason
    assert not solution.converged
    assert "regularisation" in solution.reason
    assert solution.cost == ilqg.rollout(problem, u0)[2]  # no step was taken
    assert solution.cost_history == [solution.cost]
    assert solution.iterations < OPTIONS.max_iterations


def short_pam_problem():
    """A 40-step throw (0.16 s) starting above the dead zone, smooth force law."""
    params = apply_overrides(load_params(), {
        "task.horizon": 0.16, "task.via_time": 0.08, "task.via_theta": 0.01,
        "task.via_theta_dot": 0.3, "task.final_theta": 0.03, "task.final_theta_dot": 0.2,
        "start.pressure_mpa": 0.69, "solver.burst_max_duration": 0.16,
        "solver.burst_min_duration": 0.1})
    spec = throw_spec(params, "pressure")
    return make_problem(spec, eps=300.0), spec


def test_short_horizon_matches_scipy_single_shooting():
    problem, spec = short_pam_problem()
    u0 = np.zeros((spec.horizon, 2))
    u0[:, 0] = 0.69
    solution = ilqg.solve(problem, u0,
                          dataclasses.replace(OPTIONS, tolerance=1e-10, max_iterations=2000))
    assert solution.status == "converged"

    def cost(flat):
        return ilqg.rollout(problem, flat.reshape(-1, 2))[2]

    bounds = [(lo, hi) for lo, hi in zip(spec.u_min.ravel(), spec.u_max.ravel(), strict=True)]
    reference = scipy.optimize.minimize(cost, u0.ravel(), method="L-BFGS-B", bounds=bounds,
                                        options={"maxiter": 20000, "maxfun": 10**6,
                                                 "ftol": 1e-15, "gtol": 1e-12})
    assert solution.cost == pytest.approx(reference.fun, rel=1e-3)
    assert np.all(solution.u >= spec.u_min) and np.all(solution.u <= spec.u_max)
