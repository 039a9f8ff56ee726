"""The generic box-constrained iLQG solver: LQR, box limits, monotone cost, the
closed-form box QP, its failure and no-descent branches, the online interface
(budget, deadline, cancel, warm start, shift), and agreement with an
independent optimiser on a short PAM problem."""

import dataclasses
import threading
import time

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.solver.box_qp import box_qp_2d
from pam_hybrid_control.solver.linalg import GRAD, HESS, ROW, pack, unpack
from pam_hybrid_control.throw.problem import make_problem, throw_spec

OPTIONS = ilqg.Options.from_params(load_params())  # the planner's stopping rules

# --------------------------------------------------------------------------
# A linear-quadratic problem in plain Python: a double integrator (position,
# velocity; force) beside a scalar integrator (z; its rate), 3 states, 2 controls.


@dataclasses.dataclass(frozen=True)
class LQ:
    a: np.ndarray
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    q_final: np.ndarray
    horizon: int


def lq_rollout(x0, x_ref, u_ref, k_ff, gains, alpha, u_min, u_max, data, xs, us, lin,
               derivs):
    xs[0] = x0
    cost = 0.0
    for k in range(data.horizon):
        us[k] = ilqg.policy(u_ref, alpha, k_ff, gains, k, xs[k], x_ref, u_min, u_max)
        cost += 0.5 * xs[k] @ data.q @ xs[k] + 0.5 * us[k] @ data.r @ us[k]
        xs[k + 1] = data.a @ xs[k] + data.b @ us[k]
    cost += 0.5 * xs[-1] @ data.q_final @ xs[-1]
    if derivs:
        n = data.horizon
        hess = np.zeros((n + 1, 5, 5))
        hess[:n] = scipy.linalg.block_diag(data.q, data.r)
        hess[n, :3, :3] = data.q_final
        grad = np.zeros((n + 1, 5))
        grad[:n, :3], grad[:n, 3:], grad[n, :3] = xs[:n] @ data.q, us @ data.r, \
            data.q_final @ xs[n]
        a = np.concatenate([np.repeat(data.a[None], n, 0), np.zeros((1, 3, 3))])
        b = np.concatenate([np.repeat(data.b[None], n, 0), np.zeros((1, 3, 2))])
        lin[:] = pack(a, b, grad, hess)
    return cost


def lq_problem(horizon=60, box=np.inf):
    dt = 0.05
    a = np.eye(3)
    a[0, 1] = dt
    b = np.array([[0.5 * dt**2, 0.0], [dt, 0.0], [0.0, dt]])
    data = LQ(a=a, b=b, q=np.diag([1.0, 0.1, 0.5]) * dt, r=np.diag([0.01, 0.02]) * dt,
              q_final=np.diag([100.0, 10.0, 50.0]), horizon=horizon)
    problem = ilqg.Problem(x0=np.array([1.0, 0.0, -0.5]), u_min=np.full((horizon, 2), -box),
                           u_max=np.full((horizon, 2), box), rollout=lq_rollout, data=data)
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


def lq_cost(problem, data, u):
    return ilqg.rollout(problem, u.reshape(-1, 2))[2]


def test_lqr_solution_in_one_iteration():
    problem, data = lq_problem()
    # Without regularisation the first step is the exact Newton (= LQR) step.
    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)),
                          dataclasses.replace(OPTIONS, mu_init=0.0))
    np.testing.assert_allclose(solution.u, batch_lqr(data, problem.x0), rtol=1e-7, atol=1e-9)
    assert solution.converged
    assert solution.iterations <= 2
    # Feedback gains are the finite-horizon LQR gains: check the last one by hand.
    p_final = data.q_final
    k_last = -np.linalg.solve(data.r + data.b.T @ p_final @ data.b, data.b.T @ p_final @ data.a)
    np.testing.assert_allclose(solution.gains[-1], k_last, rtol=1e-8)


def test_lqr_gains_are_the_riccati_gains():
    _, data = lq_problem()
    n = data.horizon
    a, b = np.repeat(data.a[None], n, 0), np.repeat(data.b[None], n, 0)
    box = np.full((n, 2), np.inf)
    gains = ilqg.lqr_gains(a, b, data.q, data.r, data.q_final, np.zeros((n, 2)), -box, box)
    p = data.q_final
    for k in range(n - 1, n - 4, -1):  # the discrete Riccati recursion by hand
        gain = -np.linalg.solve(data.r + data.b.T @ p @ data.b, data.b.T @ p @ data.a)
        np.testing.assert_allclose(gains[k], gain, rtol=1e-9)
        p = data.q + data.a.T @ p @ (data.a + data.b @ gain)


def test_box_limits_hold_exactly_and_cost_never_increases():
    problem, data = lq_problem(box=0.8)
    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS)
    assert solution.converged
    assert np.all(solution.u >= -0.8) and np.all(solution.u <= 0.8)
    assert np.isclose(solution.u.min(), -0.8)  # the limit is active: a real test of the box
    assert np.all(np.diff(solution.cost_history) <= 1e-12)
    # Against an independent bounded optimiser on the same convex problem.
    reference = scipy.optimize.minimize(lambda u: lq_cost(problem, data, u),
                                        np.zeros(2 * data.horizon), method="L-BFGS-B",
                                        bounds=[(-0.8, 0.8)] * (2 * data.horizon),
                                        options={"maxiter": 5000, "ftol": 1e-14, "gtol": 1e-10})
    assert solution.cost <= reference.fun * (1 + 1e-6)


@pytest.mark.parametrize("seed", range(40))
def test_box_qp_matches_a_bounded_optimiser(seed):
    rng = np.random.default_rng(seed)
    root = rng.normal(size=(2, 2))
    hessian = root @ root.T + (0.0 if seed % 5 == 0 else 0.1) * np.eye(2)  # some singular
    gradient = rng.normal(size=2) * 3.0
    lower = -rng.uniform(0.0, 1.5, 2)
    upper = rng.uniform(0.0, 1.5, 2)
    x0, x1, free0, free1, ok = box_qp_2d(hessian[0, 0], hessian[0, 1], hessian[1, 1],
                                         *gradient, lower[0], upper[0], lower[1], upper[1])
    x = np.array([x0, x1])
    value = 0.5 * x @ hessian @ x + gradient @ x
    reference = scipy.optimize.minimize(lambda z: 0.5 * z @ hessian @ z + gradient @ z,
                                        np.zeros(2), jac=lambda z: hessian @ z + gradient,
                                        bounds=list(zip(lower, upper, strict=True)),
                                        method="L-BFGS-B",
                                        options={"ftol": 1e-15, "gtol": 1e-12})
    assert np.all(x >= lower) and np.all(x <= upper)
    assert value <= reference.fun + 1e-9
    grad = hessian @ x + gradient
    for i, free in enumerate((free0, free1)):
        if not free:  # held at a bound by a gradient pointing out of the box
            assert (x[i] == lower[i] and grad[i] > 0) or (x[i] == upper[i] and grad[i] < 0)
        else:
            assert abs(grad[i]) < 1e-9 or lower[i] < x[i] < upper[i] or grad[i] == 0.0
    if ok and free0 and free1:
        assert np.linalg.det(hessian) > 0.0


def test_box_qp_refuses_an_indefinite_hessian():
    assert not box_qp_2d(1.0, 2.0, 1.0, 0.1, 0.1, -1.0, 1.0, -1.0, 1.0)[4]
    assert not box_qp_2d(-1.0, 0.0, 1.0, 0.1, 0.1, -1.0, 1.0, -1.0, 1.0)[4]
    # A control without curvature and without a bound in its descent direction.
    assert not box_qp_2d(0.0, 0.0, 1.0, -1.0, 0.0, -np.inf, np.inf, -1.0, 1.0)[4]


def test_packed_rows_round_trip():
    rng = np.random.default_rng(0)
    a, b, g = rng.normal(size=(4, 3, 3)), rng.normal(size=(4, 3, 2)), rng.normal(size=(4, 5))
    h = rng.normal(size=(4, 5, 5))
    h = h + h.transpose(0, 2, 1)
    rows = pack(a, b, g, h)
    assert rows.shape == (4, ROW)
    for got, want in zip(unpack(rows), (a, b, g, h), strict=True):
        np.testing.assert_array_equal(got, want)


def test_options_come_from_the_parameters():
    params = apply_overrides(load_params(), {"solver.max_iterations": 17,
                                             "solver.tolerance": 3e-6,
                                             "solver.gradient_tolerance": 2e-4})
    options = ilqg.Options.from_params(params)
    assert (options.max_iterations, options.tolerance, options.gradient_tolerance) == \
        (17, 3e-6, 2e-4)


def test_other_sizes_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="3 states and 2 controls"):
        ilqg.Problem(x0=np.zeros(2), u_min=np.zeros((5, 1)), u_max=np.ones((5, 1)),
                     rollout=lq_rollout, data=None)


def test_concave_problem_fails_with_the_step():
    # R negative definite beyond any regularisation: Q_uu never becomes positive definite.
    problem, data = lq_problem()
    concave = dataclasses.replace(problem, data=dataclasses.replace(data, r=-1e12 * np.eye(2)))
    solution = ilqg.solve(concave, np.zeros((data.horizon, 2)), OPTIONS)
    assert solution.status == "failed"
    assert "not positive definite" in solution.reason
    assert solution.iterations == 1 and not solution.converged


def test_non_finite_start_fails():
    problem, data = lq_problem()
    solution = ilqg.solve(dataclasses.replace(problem, x0=np.array([np.nan, 0.0, 0.0])),
                          np.zeros((data.horizon, 2)), OPTIONS)
    assert solution.status == "failed" and "not finite" in solution.reason
    assert solution.iterations == 0


def test_no_descent_is_stalled_not_converged():
    # A linearisation whose gradient points uphill: every step the model predicts to
    # help raises the true cost, the line search rejects them all and the
    # regularisation climbs to its maximum.
    problem, data = lq_problem()

    def uphill(*args):
        cost = lq_rollout(*args)
        if args[-1]:  # derivs: the gradients reversed
            lin = args[-2]
            lin[:, GRAD:HESS] *= -1.0
        return cost

    stuck = dataclasses.replace(problem, rollout=uphill)
    u0 = np.zeros((data.horizon, 2))
    solution = ilqg.solve(stuck, u0, OPTIONS)
    assert solution.status == "stalled", solution.reason
    assert not solution.converged
    assert "regularisation" in solution.reason
    assert solution.cost == ilqg.rollout(problem, u0)[2]  # no step was taken
    assert solution.cost_history == [solution.cost]
    assert solution.iterations < OPTIONS.max_iterations


# --------------------------------------------------------------------------
# The online interface


def test_iteration_budget_returns_the_best_so_far_and_resumes():
    problem, data = lq_problem(box=0.8)
    full = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS)
    solver = ilqg.Solver(problem, OPTIONS)
    solver.start(np.zeros((data.horizon, 2)))
    first = solver.run(max_iterations=2)
    assert first.status == "max_iterations" and first.iterations == 2
    assert first.cost == first.cost_history[-1] > full.cost
    assert not solver.finished
    rest = solver.run()
    assert rest.status == full.status and rest.cost == full.cost  # resumed, same iterates
    np.testing.assert_array_equal(rest.u, full.u)


def test_a_past_deadline_stops_before_the_first_iteration():
    problem, data = lq_problem()
    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS,
                          deadline=time.monotonic() - 1.0)
    assert solution.status == "deadline" and solution.iterations == 0
    assert np.isfinite(solution.cost)  # the initial rollout is the best so far


def test_cancel_stops_a_running_solve_between_iterations():
    problem, data = lq_problem(box=0.8)
    cancel = threading.Event()
    seen = []

    def progress(iteration, cost, mu):
        seen.append(iteration)
        if iteration == 3:
            cancel.set()  # as another thread would, mid-solve

    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS, progress,
                          cancel=cancel)
    assert solution.status == "cancelled"
    assert solution.iterations == 3 == seen[-1]
    assert solution.cost == solution.cost_history[-1]


def test_cancel_from_another_thread_stops_a_long_solve():
    spec = throw_spec(load_params(), "torque")
    problem = make_problem(spec, eps=100.0)
    cancel = threading.Event()
    started = threading.Event()
    result = {}

    def run():
        result["solution"] = ilqg.solve(
            problem, np.full((spec.horizon, 2), 0.6) * [1.0, 0.0],
            dataclasses.replace(OPTIONS, tolerance=0.0, gradient_tolerance=0.0,
                                max_iterations=10**6),
            lambda *_: started.set(), cancel=cancel)

    worker = threading.Thread(target=run)
    worker.start()
    assert started.wait(timeout=60.0)
    cancel.set()
    worker.join(timeout=60.0)
    assert not worker.is_alive()
    solution = result["solution"]
    assert solution.status == "cancelled" and 0 < solution.iterations < 10**6


def test_warm_start_from_the_solution_is_already_converged():
    problem, data = lq_problem(box=0.8)
    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS)
    again = ilqg.solve(problem, None, OPTIONS, warm_start=solution)
    assert again.converged and again.iterations <= 2
    assert again.cost == pytest.approx(solution.cost, rel=1e-12)


def test_shift_drops_the_first_steps():
    problem, data = lq_problem(box=0.8)
    solution = ilqg.solve(problem, np.zeros((data.horizon, 2)), OPTIONS)
    shifted = ilqg.shift(solution, 10)
    np.testing.assert_array_equal(shifted.x, solution.x[10:])
    np.testing.assert_array_equal(shifted.gains, solution.gains[10:])
    # The rest of an LQ problem's optimum is the optimum of the rest (Bellman).
    rest_problem, rest_data = lq_problem(horizon=50, box=0.8)
    rest_problem = dataclasses.replace(rest_problem, x0=solution.x[10])
    rest = ilqg.solve(rest_problem, None, OPTIONS, warm_start=shifted)
    assert rest.converged and rest.iterations <= 2
    np.testing.assert_allclose(rest.u, solution.u[10:], atol=1e-6)
    with pytest.raises(ValueError):
        ilqg.shift(solution, data.horizon)


# --------------------------------------------------------------------------
# The throw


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
