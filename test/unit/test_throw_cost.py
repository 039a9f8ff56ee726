"""The throw's cost terms: derivatives against finite differences, terms adding up."""

import numpy as np
import pytest

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.solver.ilqg import rollout
from pam_hybrid_control.solver.linalg import ROW, unpack
from pam_hybrid_control.throw.cost import COST_TERM_NAMES, cost_terms, stage_cost
from pam_hybrid_control.throw.problem import make_problem, throw_spec

PARAMS = load_params()


def data_for(mode):
    return make_problem(throw_spec(PARAMS, mode), eps=50.0).data


def evaluate(z, k, final, data):
    """(total, terms (N_TERMS,), grad (5,), hess (5, 5)) of stage_cost at z = (x, u)."""
    row = np.full(ROW, np.nan)  # stage_cost must set every derivative it owns
    terms = np.array(stage_cost(z[:3].copy(), z[3:].copy(), k, final, data, True, row))
    _, _, grad, hess = unpack(row[None])
    return terms.sum(), terms, grad[0], hess[0]


def central_difference(fun, z, h=1e-6):
    cols = []
    for i in range(z.size):
        step = np.zeros_like(z)
        step[i] = h
        cols.append((np.asarray(fun(z + step)) - np.asarray(fun(z - step))) / (2 * h))
    return np.stack(cols, axis=-1)


def random_points(count, seed):
    rng = np.random.default_rng(seed)
    return [np.array([rng.uniform(-0.9, 1.9), rng.uniform(-3, 3), rng.uniform(0.65, 0.75),
                      rng.uniform(0, 0.8), rng.uniform(-2, 2)]) for _ in range(count)]


VIA = throw_spec(PARAMS, "pressure").data.cost.via_index
HORIZON = throw_spec(PARAMS, "pressure").horizon
STEPS = [(0, False), (VIA, False), (HORIZON, True)]  # a plain step, the via point, the end


@pytest.mark.parametrize("mode", ["pressure", "torque"])
@pytest.mark.parametrize(("k", "final"), STEPS)
def test_gradient_of_every_term_matches_finite_differences(mode, k, final):
    data = data_for(mode)
    for z in random_points(12, seed=k):  # theta in and outside the movable range
        total, _, grad, _ = evaluate(z, k, final, data)
        # Each term's own value, differentiated numerically, adds up to the analytic gradient.
        per_term = central_difference(lambda v: evaluate(v, k, final, data)[1], z)  # (5 terms, 5)
        atol = 1e-6 + 1e-9 * abs(total)  # round-off of a difference scales with the cost
        np.testing.assert_allclose(grad, per_term.sum(axis=0), rtol=1e-5, atol=atol)
        if final:
            assert not grad[3:].any()  # no control at the final state


@pytest.mark.parametrize(("k", "final"), STEPS)
def test_gauss_newton_hessian_is_exact_in_pressure_mode(k, final):
    # Every pressure-mode residual is affine in z (piecewise for the range term):
    # the Gauss-Newton Hessian is the Hessian, i.e. the Jacobian of the gradient.
    data = data_for("pressure")
    for z in random_points(12, seed=10 + k):
        _, _, _, hess = evaluate(z, k, final, data)
        numeric = central_difference(lambda v: evaluate(v, k, final, data)[2], z)
        np.testing.assert_allclose(hess, numeric, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("k", "final"), STEPS)
def test_torque_mode_hessian_is_gauss_newton(k, final):
    # The tau_p(theta, P)^2 effort: GN keeps 2 w dtau dtau' and drops 2 w tau d2tau, so
    # only the (theta, P) block differs from the exact Hessian, and GN stays semi-definite.
    data = data_for("torque")
    others = [1, 3, 4]  # theta_dot, P_ref, tau_m
    for z in random_points(12, seed=20 + k):
        _, _, _, hess = evaluate(z, k, final, data)
        assert np.all(np.linalg.eigvalsh(hess) >= -1e-9 * max(1.0, abs(hess).max()))
        exact = central_difference(lambda v: evaluate(v, k, final, data)[2], z)
        np.testing.assert_allclose(hess[others], exact[others], rtol=1e-6, atol=1e-6)


def test_terms_are_active_where_they_belong():
    data = data_for("pressure")
    inside = np.array([0.3, 1.0, 0.7, 0.5, 1.0])
    below = np.array([-0.7, 1.0, 0.7, 0.5, 1.0])
    named = {name: i for i, name in enumerate(COST_TERM_NAMES)}
    _, plain, _, _ = evaluate(inside, 0, False, data)
    assert plain[named["via"]] == plain[named["final"]] == plain[named["range"]] == 0.0
    assert plain[named["effort_pam"]] == pytest.approx(data.dt * data.cost.w_pam * 0.7**2)
    assert plain[named["effort_motor"]] == pytest.approx(data.dt * data.cost.w_motor * 1.0)
    _, at_via, _, _ = evaluate(inside, VIA, False, data)
    c = data.cost
    assert at_via[named["via"]] == pytest.approx(c.w_via_theta * (0.3 - c.via_theta) ** 2
                                                 + c.w_via_theta_dot * (1.0 - c.via_theta_dot) ** 2)
    _, at_end, _, _ = evaluate(below, HORIZON, True, data)
    assert at_end[named["effort_motor"]] == 0.0 and at_end[named["via"]] == 0.0
    assert at_end[named["final"]] > 0.0
    assert at_end[named["range"]] == pytest.approx(data.dt * c.w_range * 0.1**2)


def test_cost_terms_add_up_to_the_rollout_cost():
    problem = make_problem(throw_spec(PARAMS, "pressure"))
    rng = np.random.default_rng(3)
    u = np.column_stack([rng.uniform(0, 0.8, 750), rng.uniform(-2, 2, 750)])
    xs, us, total = rollout(problem, u)
    terms = cost_terms(xs, us, problem.data)
    assert terms.shape == (len(COST_TERM_NAMES),)
    assert terms.sum() == pytest.approx(total, rel=1e-12)
