"""The planner's progress reports (execution/progress.py): throttled events and log lines,
and the start family of every stage that plan_throw reports."""

import json

import pytest

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.execution.progress import PlanningProgress, start_family
from pam_hybrid_control.throw.cold_start import Strategy, plan_throw
from pam_hybrid_msgs_py.wire import to_json


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def reporter(clock):
    events, lines = [], []
    return PlanningProgress(events.append, lines.append, 0.25, 2.0, clock), events, lines


def test_events_go_out_at_most_every_interval_and_log_lines_more_rarely():
    clock = FakeClock()
    progress, events, lines = reporter(clock)
    for step in range(41):  # 4 s at 10 reports per second
        clock.now = 100.0 + 0.1 * step
        progress("precharge_0.100MPa eps=0.1N", step, 10.0 - 0.1 * step)
    assert [e["iteration"] for e in events] == [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33,
                                                 36, 39]
    assert progress.events == len(events)
    assert events[1] == {"event": "progress", "throw_id": "", "stage":
                         "precharge_0.100MPa eps=0.1N", "start": "precharge", "iteration": 3,
                         "cost": pytest.approx(9.7), "elapsed_s": pytest.approx(0.3)}
    assert [line.split(",")[0] for line in lines] == [
        f"  precharge_0.100MPa eps=0.1N: iteration {k}" for k in (0, 20, 40)]


def test_a_non_finite_cost_still_makes_strict_json():
    progress, events, _ = reporter(FakeClock())
    progress("motor_only", 1, float("inf"))
    assert json.loads(to_json(events[0]))["cost"] is None


@pytest.mark.parametrize("stage,family", [
    ("motor_only", "motor_only"), ("ranking burst 0.120s", "terminal_burst"),
    ("terminal_burst_0.120s", "terminal_burst"), ("precharge_0.100MPa eps=0.1N", "precharge"),
    ("precharge_0.100MPa", "precharge"), ("warm_start", "warm_start"), ("other", "")])
def test_each_stage_name_belongs_to_its_start_family(stage, family):
    assert start_family(stage) == family


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_every_stage_of_a_real_plan_is_reported_under_a_start_family_it_runs(mode):
    params = load_params()
    stages = []

    def record(stage, iteration, cost):
        stages.append(stage)

    plan = plan_throw(params, mode, record, max_iterations=3)
    starts = Strategy.from_params(params, mode, params.model["model.control_period"]).starts
    assert stages and {start_family(s) for s in stages} <= set(starts)
    lines = PlanningProgress(lambda e: None, lambda line: None).family_lines(plan)
    assert [line.split(":")[0] for line in lines] == [f"start {f}" for f in starts]
    assert sum("(chosen)" in line for line in lines) == 1
