"""Compile the numba kernels once so that later processes load them from the cache.

The kernels are compiled with ``cache=True``: the first process that calls one
compiles it (tens of seconds for the whole set) and writes the machine code
to ``__pycache__``; later processes only load it. ``make setup`` runs this
module so that the first test, node or tool start does not pay for it::

    python -m pam_hybrid_control.tools.warmup

numba compiles per argument-type signature, so each kernel is called with the
types the planner and the plant pass: every compiled function of
:mod:`~pam_hybrid_control.model.arm` and :mod:`~pam_hybrid_control.throw.problem` is
called once on tiny inputs chosen by its parameter names (``x``, ``u``,
``arm``, ``law``, ``data``, ...), and a two-iteration iLQG solve of the real
throw compiles the solver's loops for the throw's kernels. Only what exists is
called and a failing call is reported, never fatal: the library evolves, and
a renamed kernel must not break ``make setup`` (the tests will tell). The exit
status is 1 only if the model cannot be imported.
"""

from __future__ import annotations

import inspect
import sys
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

Thunk = Callable[[], Any]


def _kernels(module: ModuleType) -> list[tuple[str, Any]]:
    """The numba dispatchers defined in ``module`` (not imported into it)."""
    found = []
    for name, obj in vars(module).items():
        py_func = getattr(obj, "py_func", None)
        if py_func is not None and getattr(py_func, "__module__", None) == module.__name__:
            found.append((name, obj))
    return found


def _arguments() -> dict[str, list[Any]]:
    """Candidate values per parameter name; each list holds the variants to compile."""
    import numpy as np

    from pam_hybrid_control.config.params import load_params

    model = sys.modules["pam_hybrid_control.model.arm"]
    params = load_params()
    arm = model.arm_model_from_params(params.model_dict())
    period = float(params.model["model.control_period"])
    width = float(params.planner["solver.smoothing_force"])
    laws: list[Any] = []
    for make in (lambda: model.planner_force_law(arm, width),
                 lambda: model.plant_force_law(arm),
                 lambda: model.planner_force_law(arm)):
        try:
            law = make()
        except (AttributeError, TypeError):
            continue
        if all(law != other for other in laws):
            laws.append(law)
    x = np.array([float(params.model["start.theta"]), 0.0, 0.3])
    u = np.array([0.5, 0.1])
    values: dict[str, list[Any]] = {
        "x": [x], "x0": [x], "u": [u], "arm": [arm], "law": laws,
        "h": [period], "period": [period], "dt": [period], "t_c": [float(arm.tau_fill)],
        "substeps": [int(params.plant.get("substeps", 4))],
        "eps": [width], "width": [width],
        "pressure": [0.3], "theta": [float(x[0])], "p_ref": [0.5],
        "k": [0], "is_final": [False],
    }
    throw = sys.modules.get("pam_hybrid_control.throw.problem")
    if throw is not None and hasattr(throw, "throw_spec"):
        spec = throw.throw_spec(params)
        values["data"] = [spec.data]
        values["xs"] = [np.tile(spec.x0, (spec.horizon + 1, 1))]
        values["us"] = [np.zeros((spec.horizon, 2))]
    return values


def _kernel_calls(module: ModuleType, values: dict[str, list[Any]]) -> list[tuple[str, Thunk]]:
    """One call per kernel and argument variant; kernels with unknown parameters are skipped."""
    import numpy as np

    calls: list[tuple[str, Thunk]] = []
    short = module.__name__.rsplit(".", 1)[-1]
    for name, kernel in _kernels(module):
        parameters = inspect.signature(kernel.py_func).parameters.values()
        required = [p.name for p in parameters if p.default is inspect.Parameter.empty]
        if not required or any(p not in values for p in required):
            continue
        variants: list[list[Any]] = [[]]
        for p in required:
            options = values[p]
            if "series" in name and p in ("pressure", "theta"):
                options = [np.full(3, float(options[0]))]  # the *_series take arrays
            variants = [v + [o] for v in variants for o in options]
        for args in variants:
            calls.append((f"{short}.{name}", lambda kernel=kernel, args=args: kernel(*args)))
    return calls


def _solver_call() -> list[tuple[str, Thunk]]:
    """Two iterations of the real problem: the solver's rollout, linearisation and
    backward pass compiled for the throw's kernels."""
    import numpy as np

    from pam_hybrid_control.config.params import load_params
    from pam_hybrid_control.solver import ilqg
    from pam_hybrid_control.throw import problem as throw

    spec = throw.throw_spec(load_params())

    def solve() -> Any:
        problem = throw.make_problem(spec)
        solution = ilqg.solve(problem, np.zeros((spec.horizon, 2)),
                              ilqg.Options(max_iterations=2))
        if hasattr(throw, "cost_terms"):
            throw.cost_terms(solution.x, solution.u, spec.data)
        return solution

    return [("ilqg.solve", solve)]


def main() -> int:
    """Compile (or load from the cache) every kernel; one stderr line per failure."""
    start = time.perf_counter()
    try:
        from pam_hybrid_control.model import arm as model
    except Exception as err:  # the library itself is broken: say so, fail setup
        print(f"warmup: cannot import the model: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    modules = [model]
    try:
        from pam_hybrid_control.solver import ilqg  # noqa: F401  (registers it in sys.modules)
        from pam_hybrid_control.throw import problem as throw

        modules.append(throw)
    except Exception as err:  # keep the model's kernels even if the planner is broken
        print(f"warmup: skipping the planner: {type(err).__name__}: {err}", file=sys.stderr)
    calls: list[tuple[str, Thunk]] = []
    try:
        values = _arguments()
        for module in modules:
            calls += _kernel_calls(module, values)
        if len(modules) > 1:
            calls += _solver_call()
    except Exception as err:  # report, never block `make setup`
        print(f"warmup: cannot prepare the inputs: {type(err).__name__}: {err}",
              file=sys.stderr)
    failed = 0
    for name, thunk in calls:
        try:
            thunk()
        except Exception as err:  # one broken kernel must not hide the rest
            failed += 1
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            print(f"warmup: {name} failed: {type(err).__name__}: {first}", file=sys.stderr)
    print(f"warmup: {len(calls) - failed}/{len(calls)} kernel calls done in "
          f"{time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
