"""Compile the numba kernels once so that later processes load them from the cache.

The kernels are compiled with ``cache=True``: the first process that calls one
compiles it (tens of seconds for the whole set) and writes the machine code
to ``__pycache__``; every later process only loads it. ``make setup`` runs
this module so that the first test, node or tool start does not pay for it::

    python -m pam_hybrid_control.warmup

Each kernel is called once on tiny inputs with the argument types the planner
and the plant use (numba compiles per type signature). Only what exists is
called, so a kernel renamed while the library evolves gives a warning here,
not a broken setup; the exit status is 0 unless the model cannot be imported.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any


def _calls() -> list[tuple[str, Callable[[], Any]]]:
    """(name, thunk) for every kernel to compile, built from what the modules define."""
    import numpy as np

    from . import model
    from .params import load_params

    params = load_params()
    arm = model.arm_model_from_params(params.model_dict())
    law = model.planner_force_law(arm)
    eps = float(params.planner["solver.smoothing_force"])
    x = np.array([params.model["start.theta"], 0.0, 0.3])
    u = np.array([0.5, 0.1])
    h = float(params.model["model.control_period"])
    t_c = float(arm.tau_fill)
    theta = np.full(3, float(x[0]))
    pressure = np.full(3, 0.3)
    calls: list[tuple[str, Callable[[], Any]]] = []

    def add(module: Any, name: str, *args: Any) -> None:
        fn = getattr(module, name, None)
        if fn is not None:
            calls.append((f"{module.__name__.rsplit('.', 1)[-1]}.{name}", lambda: fn(*args)))

    add(model, "contraction", x[0], arm)
    add(model, "affine_force", x[2], x[0], arm)
    for force_law in sorted({law, arm.force_law}):
        add(model, "muscle_force", x[2], x[0], arm, force_law, eps)
        add(model, "pam_torque", x[2], x[0], arm, force_law, eps)
        add(model, "dynamics", x, u, t_c, arm, force_law, eps)
        add(model, "dynamics_jacobians", x, u, t_c, arm, force_law, eps)
        add(model, "rk4_step", x, u, h, arm, force_law, eps)
        add(model, "rk4_step_jacobians", x, u, h, arm, force_law, eps)
        add(model, "pam_torque_series", pressure, theta, arm, force_law, eps)
    add(model, "threshold_pressure", x[0], arm)
    add(model, "lag_time_constant", x[2], u[0], arm)
    substeps = int(params.plant.get("substeps", 4))
    add(model, "plant_step", x, u, h, substeps, arm)

    try:
        from . import ilqg, throw
    except ImportError as err:
        print(f"warmup: skipping the planner kernels: {err}", file=sys.stderr)
        return calls
    if not hasattr(throw, "throw_spec"):
        return calls
    spec = throw.throw_spec(params)
    data = spec.data
    for name in ("throw_step", "throw_step_jacobians", "throw_running_cost",
                 "throw_running_cost_derivatives"):
        add(throw, name, spec.x0, u, 0, data)
    add(throw, "throw_final_cost", spec.x0, data)
    add(throw, "throw_final_cost_derivatives", spec.x0, data)
    add(ilqg, "box_qp", np.eye(2), np.ones(2), np.zeros(2), np.ones(2), np.zeros(2))
    if hasattr(throw, "make_problem") and hasattr(ilqg, "solve"):
        # Two iterations of the real problem compile the solver's rollout,
        # linearisation and backward pass for the throw's kernels.
        problem = throw.make_problem(spec)
        u_init = np.zeros((spec.horizon, 2))
        options = ilqg.Options(max_iterations=2) if hasattr(ilqg, "Options") else None

        def solve() -> Any:
            solution = ilqg.solve(problem, u_init, options) if options else \
                ilqg.solve(problem, u_init)
            if hasattr(throw, "cost_terms"):
                throw.cost_terms(solution.x, solution.u, data)
            return solution

        calls.append(("ilqg.solve", solve))
    return calls


def main() -> int:
    """Compile (or load from the cache) every kernel; print one line per failure."""
    start = time.perf_counter()
    try:
        calls = _calls()
    except Exception as err:  # report, never block `make setup`
        print(f"warmup: cannot prepare the kernels: {type(err).__name__}: {err}",
              file=sys.stderr)
        return 1 if isinstance(err, ImportError) else 0
    failed = 0
    for name, thunk in calls:
        try:
            thunk()
        except Exception as err:  # one broken kernel must not hide the rest
            failed += 1
            print(f"warmup: {name} failed: {type(err).__name__}: {err}", file=sys.stderr)
    print(f"warmup: {len(calls) - failed}/{len(calls)} kernels ready in "
          f"{time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
