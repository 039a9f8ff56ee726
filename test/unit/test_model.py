"""The shared model: force law, dynamics, and the planner's RK4 step with its Jacobians."""

import math

import numpy as np
import pytest

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.model.arm import (
    FORCE_AFFINE,
    FORCE_CLAMPED,
    FORCE_SOFTPLUS,
    THETA_DOT,
    ForceLaw,
    affine_force,
    arm_model_from_params,
    dynamics,
    dynamics_jacobians,
    lag_time_constant,
    muscle_force,
    threshold_pressure,
)
from pam_hybrid_control.model.integrators import rk4_step, rk4_step_jacobians

ARM = arm_model_from_params(load_params().model_dict())
SOFT = ForceLaw(FORCE_SOFTPLUS, 50.0)
LAWS = [SOFT, ForceLaw(FORCE_AFFINE, 1.0), ForceLaw(FORCE_SOFTPLUS, 5.0)]
# The terms identification may fit (docs/model.md): a scaled muscle and Coulomb friction.
MISMATCHED = ARM._replace(force_scale=0.85, coulomb_friction=0.3)
STANDING = arm_model_from_params(
    apply_overrides(load_params(), {"model.gravity_sign": 1.0}).model_dict())
ARMS = {"nominal": ARM, "scaled_force_coulomb": MISMATCHED, "standing": STANDING}


def random_states(count, seed=0):
    """States inside the movable range, pressures around the dead-zone edge."""
    rng = np.random.default_rng(seed)
    xs = np.column_stack([rng.uniform(-0.5, 1.5, count), rng.uniform(-4, 4, count),
                          rng.uniform(0.6, 0.78, count)])
    us = np.column_stack([rng.uniform(0.0, 0.8, count), rng.uniform(-2, 2, count)])
    return xs, us


def central_difference(fun, x, h=1e-6):
    """d fun / d x by central differences; fun returns an array."""
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        step = np.zeros_like(x)
        step[i] = h
        cols.append((np.asarray(fun(x + step)) - np.asarray(fun(x - step))) / (2 * h))
    return np.stack(cols, axis=-1)


def test_dead_zone_matches_the_specification():
    # docs/model.md: no force below ~0.674 MPa at theta = -0.6 and ~0.698 MPa at 1.6.
    assert threshold_pressure(-0.6, ARM) == pytest.approx(0.674, abs=1e-3)
    assert threshold_pressure(1.6, ARM) == pytest.approx(0.698, abs=1e-3)
    f_lin, _, _ = affine_force(0.0, -0.6, ARM)
    assert f_lin < -30000.0  # the unclamped eq. (2) pulls with tens of kN at zero pressure
    clamped = ForceLaw(FORCE_CLAMPED)
    assert muscle_force(0.5, 0.0, ARM, clamped) == (0.0, 0.0, 0.0)
    force, d_p, _ = muscle_force(0.8, 0.0, ARM, clamped)
    tau, slope = ARM.pulley_radius * force, ARM.pulley_radius * d_p
    assert 50.0 < tau < 300.0 and 500.0 < slope < 2300.0


def test_softplus_approaches_the_clamp():
    for pressure in (0.5, 0.68, 0.7, 0.8):
        exact = muscle_force(pressure, 0.3, ARM, ForceLaw(FORCE_CLAMPED))[0]
        smooth = muscle_force(pressure, 0.3, ARM, ForceLaw(FORCE_SOFTPLUS, 1.0))[0]
        assert abs(smooth - exact) <= 1.0 * np.log(2) + 1e-9


def test_gravity_restores_the_hanging_arm():
    # theta = 0 hangs down: a small positive angle accelerates back towards 0.
    xdot = dynamics(np.array([0.1, 0.0, 0.0]), np.zeros(2), 0.4, ARM, SOFT)
    assert xdot[1] < 0.0


def test_lag_time_constant_follows_the_command():
    assert lag_time_constant(0.2, 0.5, ARM) == ARM.tau_fill
    assert lag_time_constant(0.5, 0.2, ARM) == ARM.tau_vent


def test_standing_arm_falls_away_by_hand():
    # gravity_sign = +1: theta = 0 is the upright balance; with no muscle force (P = 0,
    # below the dead zone) and no motor, I theta_ddot = m g l sin(theta) - mu theta_dot.
    model = load_params().model_dict()
    x = np.array([0.1, 0.5, 0.0])
    xdot = dynamics(x, np.zeros(2), 0.4, STANDING, ForceLaw(FORCE_CLAMPED))
    by_hand = (model["mass"] * model["gravity"] * model["com_length"] * math.sin(0.1)
               - model["friction"] * 0.5) / model["inertia"]
    assert xdot[1] == pytest.approx(by_hand, rel=1e-12)
    assert xdot[1] > 0.0  # away from the balance, where the hanging arm comes back
    assert dynamics(x, np.zeros(2), 0.4, ARM, ForceLaw(FORCE_CLAMPED))[1] < 0.0


def test_mismatch_terms_act_as_modelled():
    x, u = np.array([0.3, 0.5, 0.75]), np.array([0.75, 0.0])
    law = ForceLaw(FORCE_CLAMPED)
    scaled = ARM._replace(force_scale=0.85)
    assert muscle_force(0.75, 0.3, scaled, law)[0] == pytest.approx(
        0.85 * muscle_force(0.75, 0.3, ARM, law)[0], rel=1e-12)
    # Coulomb friction opposes the motion with (almost) its full value at 0.5 rad/s.
    coulomb = ARM._replace(coulomb_friction=0.3)
    drop = dynamics(x, u, 0.4, ARM, law)[1] - dynamics(x, u, 0.4, coulomb, law)[1]
    assert drop == pytest.approx(0.3 / ARM.inertia, rel=1e-6)


@pytest.mark.parametrize("arm", ARMS.values(), ids=ARMS.keys())
@pytest.mark.parametrize("law", LAWS)
def test_dynamics_jacobians_match_finite_differences(law, arm):
    xs, us = random_states(20)
    xs[:5, THETA_DOT] = np.linspace(-0.008, 0.008, 5)  # inside the Coulomb smoothing
    for x, u in zip(xs, us, strict=True):
        t_c = lag_time_constant(x[2], u[0], arm)
        _, fx, fu = dynamics_jacobians(x, u, t_c, arm, law)
        fx_num = central_difference(lambda z, u=u, t_c=t_c: dynamics(z, u, t_c, arm, law), x)
        fu_num = central_difference(lambda v, x=x, t_c=t_c: dynamics(x, v, t_c, arm, law), u)
        np.testing.assert_allclose(fx, fx_num, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(fu, fu_num, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("arm", ARMS.values(), ids=ARMS.keys())
@pytest.mark.parametrize("law", LAWS)
def test_rk4_step_jacobians_match_finite_differences(law, arm):
    xs, us = random_states(20, seed=1)
    xs[:5, THETA_DOT] = np.linspace(-0.008, 0.008, 5)  # inside the Coulomb smoothing
    h = 0.004
    for x, u in zip(xs, us, strict=True):
        if abs(u[0] - x[2]) < 1e-3:  # away from the t_c switch
            continue
        x_next, a, b = rk4_step_jacobians(x, u, h, arm, law)
        np.testing.assert_allclose(x_next, rk4_step(x, u, h, arm, law), rtol=1e-12)
        a_num = central_difference(lambda z, u=u: rk4_step(z, u, h, arm, law), x)
        b_num = central_difference(lambda v, x=x: rk4_step(x, v, h, arm, law), u)
        np.testing.assert_allclose(a, a_num, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b, b_num, rtol=1e-5, atol=1e-7)

