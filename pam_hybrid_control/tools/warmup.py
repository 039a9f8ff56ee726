"""Compile the numba kernels once so that later processes load them from the cache.

The kernels are compiled with ``cache=True``: the first process that calls one
compiles it (tens of seconds for the whole set) and writes the machine code
to ``__pycache__``; later processes only load it. ``make setup`` runs this
module so that the first test, node or tool start does not pay for it::

    python -m pam_hybrid_control.tools.warmup

numba compiles per argument-type signature, so :func:`kernel_calls` lists,
by name, every kernel that Python code calls, with arguments of the types the
planner and the plant pass (kernels called only from other kernels are
compiled with their callers). A kernel that fails to compile is reported and
the exit status is 1: a broken kernel must stop ``make setup``, not surface in
the first throw.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

Thunk = Callable[[], Any]


def kernel_calls() -> list[tuple[str, Thunk]]:
    """(name, call) for every kernel entry point, on the default parameters."""
    import numpy as np

    from pam_hybrid_control.config.params import load_params
    from pam_hybrid_control.model import arm as model
    from pam_hybrid_control.model import integrators
    from pam_hybrid_control.solver import box_qp, ilqg
    from pam_hybrid_control.throw import cost, problem
    from pam_hybrid_sim.plant import plant_period

    params = load_params()
    arm = model.arm_model_from_params(params.model_dict())
    spec = problem.throw_spec(params)
    period = spec.data.dt
    planner_law, plant_law = spec.data.force, model.plant_force_law(arm)
    x, u = np.array([0.1, 0.5, 0.7]), np.array([0.75, 0.2])
    controls = np.zeros((spec.horizon, 2))
    states = problem.linearize(spec, controls)[0]

    def solve() -> ilqg.Solution:  # the driver's kernels (backward pass, step size)
        return ilqg.solve(problem.make_problem(spec), controls,
                          ilqg.Options(max_iterations=2, tolerance=0.0, gradient_tolerance=0.0))

    def tracking_gains() -> np.ndarray:
        _, a, b = problem.linearize(spec, controls)
        q = np.eye(3)
        return ilqg.lqr_gains(a, b, q, np.eye(2), q, controls, spec.u_min, spec.u_max)

    calls: list[tuple[str, Thunk]] = []
    for law_name, law in (("planner", planner_law), ("plant", plant_law)):
        calls += [
            (f"arm.muscle_force[{law_name}]", lambda law=law: model.muscle_force(0.7, 0.1, arm,
                                                                                 law)),
            (f"arm.pam_torque[{law_name}]", lambda law=law: model.pam_torque(0.7, 0.1, arm, law)),
            (f"arm.pam_torque_series[{law_name}]", lambda law=law: model.pam_torque_series(
                states[:, 2].copy(), states[:, 0].copy(), arm, law)),
            (f"arm.rates_and_partials[{law_name}]", lambda law=law: model.rates_and_partials(
                0.1, 0.5, 0.7, 0.75, 0.2, arm.tau_fill, arm, law)),
            (f"arm.dynamics[{law_name}]", lambda law=law: model.dynamics(x, u, arm.tau_fill, arm,
                                                                         law)),
            (f"arm.dynamics_jacobians[{law_name}]", lambda law=law: model.dynamics_jacobians(
                x, u, arm.tau_fill, arm, law)),
            (f"integrators.rk4_step[{law_name}]", lambda law=law: integrators.rk4_step(
                x, u, period, arm, law)),
            (f"integrators.rk4_step_jacobians[{law_name}]",
             lambda law=law: integrators.rk4_step_jacobians(x, u, period, arm, law)),
            (f"integrators.rk4_jacobians_scalar[{law_name}]",
             lambda law=law: integrators.rk4_jacobians_scalar(0.1, 0.5, 0.7, 0.75, 0.2, period,
                                                              arm, law)),
        ]
    calls += [
        ("arm.affine_force", lambda: model.affine_force(0.7, 0.1, arm)),
        ("arm.threshold_pressure", lambda: model.threshold_pressure(0.1, arm)),
        ("arm.lag_time_constant", lambda: model.lag_time_constant(0.3, 0.5, arm)),
        ("box_qp.box_qp_2d", lambda: box_qp.box_qp_2d(2.0, 0.5, 1.0, -4.0, 1.0, -1.0, 1.0,
                                                      -1.0, 1.0)),
        ("problem.throw_rollout[derivatives]", lambda: problem.linearize(spec, controls)),
        ("problem.throw_rollout[cost only]",
         lambda: ilqg.rollout(problem.make_problem(spec), controls)),
        ("cost.cost_terms", lambda: cost.cost_terms(states, controls, spec.data)),
        ("ilqg.policy", lambda: ilqg.policy(controls, 0.0, controls, np.zeros((spec.horizon, 2, 3)),
                                            0, x, states, spec.u_min, spec.u_max)),
        ("plant.plant_period", lambda: plant_period(x.copy(), u, period / 4, 4, -0.65, 1.65,
                                                    arm, plant_law)),
        ("ilqg.solve", solve),
        ("ilqg.lqr_gains", tracking_gains),
    ]
    return calls


def main() -> int:
    """Compile (or load from the cache) every kernel; one stderr line per failure,
    exit status 1 if any failed."""
    start = time.perf_counter()
    try:
        calls = kernel_calls()
    except Exception as err:  # the library cannot even be imported or set up: fail setup
        print(f"warmup: cannot prepare the kernel calls: {type(err).__name__}: {err}",
              file=sys.stderr)
        return 1
    failed = []
    for name, thunk in calls:
        try:
            thunk()
        except Exception as err:  # one broken kernel must not hide the rest
            failed.append(name)
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            print(f"warmup: {name} failed: {type(err).__name__}: {first}", file=sys.stderr)
    print(f"warmup: {len(calls) - len(failed)}/{len(calls)} kernels compiled or loaded in "
          f"{time.perf_counter() - start:.1f} s")
    if failed:
        print(f"warmup: FAILED: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
