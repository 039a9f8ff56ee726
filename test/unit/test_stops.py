"""Plans inside the arm's hard stops (throw/stops.py): the range-weight ladder."""

from types import SimpleNamespace

import numpy as np
import pytest

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.model.arm import hard_stops
from pam_hybrid_control.throw import cold_start
from pam_hybrid_control.throw import stops as S

BASE = load_params()


def fake_planner(monkeypatch, lowest_at, status="converged"):
    """plan_throw replaced by a recorder whose plan dips to ``lowest_at(w_range)`` [rad]
    (planning takes minutes; the ladder's bookkeeping is tested here)."""
    planned = []

    def plan_throw(params, mode=None, progress=None, cancel=None):
        weight = params.planner["cost.w_range"]
        planned.append(weight)
        x = np.zeros((11, 3))
        x[5, 0] = lowest_at(weight)
        return SimpleNamespace(x=x, solution=SimpleNamespace(status=status, cost=weight),
                               range_weight=None)

    monkeypatch.setattr(cold_start, "plan_throw", plan_throw)
    return planned


def test_the_hard_stops_are_the_movable_range_widened_by_the_margin():
    assert hard_stops(BASE.model_dict()) == (pytest.approx(-0.65), pytest.approx(1.65))
    wide = apply_overrides(BASE, {"model.stop_margin": 0.2})
    assert hard_stops(wide.model_dict()) == (pytest.approx(-0.8), pytest.approx(1.8))


def test_a_plan_inside_the_stops_is_planned_once(monkeypatch):
    planned = fake_planner(monkeypatch, lambda w: -0.6095)  # the nominal throw's dip
    plan, passed = S.plan_inside_stops(BASE, "pressure")
    assert planned == [1e5] and passed is None and plan.range_weight is None


def test_a_plan_past_the_stops_is_planned_again_with_the_range_weight_raised(monkeypatch):
    # hardware_like pressure mode: -0.692 at 1e5, -0.663 at 1e6, inside at 3e6
    dips = {1e5: -0.692, 1e6: -0.663, 2e6: -0.655}
    planned = fake_planner(monkeypatch, lambda w: dips.get(w, -0.641))
    plan, passed = S.plan_inside_stops(BASE, "pressure")
    assert planned == [1e5, 1e6, 3e6]
    assert plan.range_weight == 3e6 and plan.x[:, 0].min() == -0.641
    assert passed.x[:, 0].min() == -0.692
    message = S.stops_message(passed, plan)
    assert "-0.692" in message and "cost.w_range 3e+06" in message
    # a configured weight above a rung is not tried again below it
    planned.clear()
    S.plan_inside_stops(apply_overrides(BASE, {"cost.w_range": 2e6}), "pressure")
    assert planned == [2e6, 3e6]


def test_no_weight_inside_keeps_the_first_plan_and_a_stopped_plan_is_not_retried(monkeypatch):
    planned = fake_planner(monkeypatch, lambda w: -0.7)
    plan, passed = S.plan_inside_stops(BASE, "torque")
    assert planned == [1e5, *S.STOPS_RANGE_WEIGHTS]
    assert passed is None and plan.range_weight is None and plan.x[:, 0].min() == -0.7
    planned = fake_planner(monkeypatch, lambda w: -0.7, status="cancelled")
    plan, passed = S.plan_inside_stops(BASE, "torque")
    assert planned == [1e5] and passed is None
