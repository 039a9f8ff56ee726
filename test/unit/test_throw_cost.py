"""The throw's cost: gradients against finite differences, terms adding up."""

import numpy as np
import pytest

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.throw.problem import (
    cost_terms,
    make_problem,
    throw_final_cost,
    throw_final_cost_derivatives,
    throw_running_cost,
    throw_running_cost_derivatives,
    throw_spec,
)

PARAMS = load_params()


def numeric_gradient(fun, x, h=1e-6):
    grad = np.zeros_like(x)
    for i in range(x.size):
        step = np.zeros_like(x)
        step[i] = h
        grad[i] = (fun(x + step) - fun(x - step)) / (2 * h)
    return grad


@pytest.mark.parametrize("mode", ["pressure", "torque"])
@pytest.mark.parametrize("k", [0, 650, 700])  # plain step, via point
def test_running_cost_gradients(mode, k):
    data = make_problem(throw_spec(PARAMS, mode), eps=50.0).data
    rng = np.random.default_rng(k)
    for _ in range(10):
        x = np.array([rng.uniform(-0.5, 1.5), rng.uniform(-3, 3), rng.uniform(0.65, 0.75)])
        u = np.array([rng.uniform(0, 0.8), rng.uniform(-2, 2)])
        value, lx, lu, lxx, luu, lux = throw_running_cost_derivatives(x, u, k, data)
        assert value == pytest.approx(throw_running_cost(x, u, k, data))
        # Round-off of a central difference scales with the cost (1e4 at the via point).
        atol = 1e-6 + 1e-9 * abs(value)
        np.testing.assert_allclose(lx, numeric_gradient(
            lambda z, u=u: throw_running_cost(z, u, k, data), x), rtol=1e-5, atol=atol)
        np.testing.assert_allclose(lu, numeric_gradient(
            lambda v, x=x: throw_running_cost(x, v, k, data), u), rtol=1e-5, atol=atol)
        assert np.all(np.linalg.eigvalsh(lxx) >= -1e-9)  # Gauss-Newton: never indefinite
        assert luu[1, 1] == pytest.approx(2 * data.dt * data.cost.w_motor)
        assert not lux.any()


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_final_cost_gradient_including_range_penalty(mode):
    data = make_problem(throw_spec(PARAMS, mode), eps=50.0).data
    for theta in (0.2, 1.7, -0.7):  # inside, above and below the movable range
        x = np.array([theta, -1.5, 0.7])
        value, lx, _ = throw_final_cost_derivatives(x, data)
        assert value == pytest.approx(throw_final_cost(x, data))
        np.testing.assert_allclose(lx, numeric_gradient(lambda z: throw_final_cost(z, data), x),
                                   rtol=1e-5, atol=1e-5)


def test_cost_terms_add_up_to_the_rollout_cost():
    from pam_hybrid_control.solver.ilqg import rollout

    problem = make_problem(throw_spec(PARAMS, "pressure"))
    rng = np.random.default_rng(3)
    u = np.column_stack([rng.uniform(0, 0.8, 750), rng.uniform(-2, 2, 750)])
    xs, us, total = rollout(problem, u)
    assert cost_terms(xs, us, problem.data).sum() == pytest.approx(total, rel=1e-12)
