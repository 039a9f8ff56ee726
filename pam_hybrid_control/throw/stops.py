"""Plans the arm can follow: inside its hard stops.

The cost's range term is soft (the paper's: ``cost.w_range`` on the squared distance
outside the movable range), and the model has no stops; a real arm (and the simulated
plant) has them ``model.stop_margin`` outside that range. Where a swing-up pays, the
optimal plan leaves the range to pump energy (hardware_like, pressure mode: 42 mrad
past the lower stop), and a plan past the stops cannot be followed: the arm hits
them, loses the energy, and the re-plans of an mpc throw chase a plan it cannot
execute. So a plan that passes the stops is planned again with the range weight
raised, :data:`STOPS_RANGE_WEIGHTS` in turn, and the first plan inside them (the
least held back) is the plan; its ``range_weight`` says which, and the re-plans of
its throw keep that cost.
"""

from __future__ import annotations

import threading

import numpy as np

from pam_hybrid_control.config.params import Params, apply_overrides
from pam_hybrid_control.model.arm import THETA, hard_stops
from pam_hybrid_control.throw import cold_start
from pam_hybrid_control.throw.cold_start import Plan, Progress

# Range weights [1/(rad^2 s)] tried in turn on a plan past the stops (the default is
# 1e5); hardware_like pressure mode needs 3e6 (-0.641 rad against the stop at -0.65).
STOPS_RANGE_WEIGHTS = (1.0e6, 3.0e6, 1.0e7, 1.0e8, 1.0e9)
_STOPPED = ("cancelled", "deadline")


def inside_stops(x: np.ndarray, stops: tuple[float, float]) -> bool:
    """The angles of the states x (N+1, 3) stay within ``stops`` (lower, upper) [rad]."""
    return bool(stops[0] <= x[:, THETA].min() and x[:, THETA].max() <= stops[1])


def plan_inside_stops(params: Params, mode: str | None = None,
                      progress: Progress | None = None,
                      cancel: threading.Event | None = None) -> tuple[Plan, Plan | None]:
    """:func:`~pam_hybrid_control.throw.cold_start.plan_throw`, again with the range
    weight raised while the plan passes the arm's hard stops (module doc).

    Returns (plan, unconstrained): the first plan inside the stops (``range_weight``
    set when raised) and the configured weight's plan that passed them (None if that
    one was inside, or planning was stopped by ``cancel``). If no weight keeps the plan
    inside, the configured weight's plan, and None.
    """
    stops = hard_stops(params.model_dict())
    first = cold_start.plan_throw(params, mode, progress, cancel=cancel)
    if inside_stops(first.x, stops) or first.solution.status in _STOPPED:
        return first, None
    for weight in STOPS_RANGE_WEIGHTS:
        if weight <= params.planner["cost.w_range"]:
            continue
        plan = cold_start.plan_throw(apply_overrides(params, {"cost.w_range": weight}), mode,
                                     progress, cancel=cancel)
        if plan.solution.status in _STOPPED:
            return first, None
        if inside_stops(plan.x, stops):
            plan.range_weight = weight
            return plan, first
    return first, None


def stops_message(passed: Plan, plan: Plan) -> str:
    """What :func:`plan_inside_stops` did, for a log: the plan that ``passed`` the stops
    and the ``plan`` inside them."""
    return (f"the plan (J = {passed.solution.cost:.4f}) reached "
            f"{passed.x[:, THETA].min():+.3f} .. {passed.x[:, THETA].max():+.3f} rad, past "
            f"the arm's hard stops; planned inside them with cost.w_range "
            f"{plan.range_weight:g} (J = {plan.solution.cost:.4f}, "
            f"{plan.x[:, THETA].min():+.3f} .. {plan.x[:, THETA].max():+.3f} rad)")
