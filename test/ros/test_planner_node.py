"""The planner node's own process: its progress while it plans, and a stop signal then.

A solve reports its progress on plan/events before the throw starts. ``~/cancel`` stops
a throw while it plans or while it streams. SIGTERM or SIGINT
during a long solve must stop the solve at once, answer the pending ``plan_throw`` call
with success=false and the reason, and end the process cleanly (exit code 0, no
traceback), instead of finishing the solve first.
"""

import json
import signal

import pytest
import yaml
from rcl_interfaces.srv import GetParameters

from pam_hybrid_control.config.params import load_params
from pam_hybrid_msgs_py import (
    CANCEL,
    DIAGNOSTICS,
    JOINT_STATES,
    PLAN_EVENTS,
    PLAN_THROW,
    PLANNER_NODE,
    RESET,
    from_time,
    parse_event,
    parse_plant_status,
)
from pam_hybrid_testing.cluster import (
    Cluster,
    request_throw,
    wait_event,
    wait_summary,
)

# A torque-mode solve that only ends when it runs out of descent: tolerances far below
# what the default plans stop at, so the request is still planning when the signal comes
# however fast the solver is.
ENDLESS_PLANNER = {"task.mode": "torque", "solver.tolerance": 1e-15,
                   "solver.stage_tolerance": 1e-15, "solver.gradient_tolerance": 1e-15,
                   "solver.max_iterations": 100000}
# Longer than a stopped node needs by far, shorter than the solve it interrupts would
# take (a hang guard, not a speed figure).
EXIT_TIMEOUT = 15.0


def overlay(folder, node, values):
    """A params file with ``node``'s own section (it beats the shared YAML)."""
    path = folder / f"{node}.yaml"
    path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}))
    return ["--params-file", str(path)]


def at_rest(ros_client, plant, planner):
    """Wait for both services, reset the arm and wait until it rests; the plan_throw
    client. The planner must answer first (resent until it does): a planner of an earlier
    test may still be listed, and a request matched only to it is never answered."""
    ros_client.call_resending((GetParameters, f"/{PLANNER_NODE}/get_parameters"),
                              lambda: GetParameters.Request(names=["task.mode"]), 120.0,
                              planner)
    ros_client.wait_for_service(RESET, timeout=120.0, process=plant)
    proxy = ros_client.wait_for_service(PLAN_THROW, timeout=120.0, process=planner)
    assert ros_client.call(RESET).success
    ros_client.wait_until(lambda: ros_client.newest(JOINT_STATES).velocity[0] == 0.0, 10.0,
                          "the arm at rest after reset")
    return proxy


def planning(tmp_path, node_process, ros_client):
    """Plant and planner running, a plan_throw call pending on an endless solve under way;
    the planner process and the call's future."""
    plant = node_process("pam_hybrid_sim.plant_node")
    planner = node_process("pam_hybrid_control.ros.planner_node",
                           ros_args=overlay(tmp_path, "pam_planner", ENDLESS_PLANNER))
    proxy = at_rest(ros_client, plant, planner)
    answer = proxy.call_async(PLAN_THROW.type.Request())
    # The solve logs its progress every 2 s: it is under way.
    ros_client.wait_until(lambda: ": iteration " in planner.log_text(), 120.0,
                          "the planner's solve under way", planner)
    assert not answer.done()
    return planner, answer


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_while_planning_stops_the_solve_and_the_process_cleanly(
        sig, tmp_path, node_process, ros_client):
    planner, _ = planning(tmp_path, node_process, ros_client)
    planner.proc.send_signal(sig)
    assert planner.wait(EXIT_TIMEOUT) == 0
    log = planner.log_text()
    assert "Traceback" not in log and "Exception" not in log, log[-3000:]
    assert "pam_planner stopped after 0 throws streamed" in log, log[-3000:]


def test_a_stop_signal_while_planning_answers_the_pending_call(tmp_path, node_process,
                                                               ros_client):
    planner, answer = planning(tmp_path, node_process, ros_client)
    planner.proc.send_signal(signal.SIGTERM)
    ros_client.wait_until(answer.done, EXIT_TIMEOUT, "the answer of the pending call")
    assert planner.wait(EXIT_TIMEOUT) == 0
    response = answer.result()
    assert not response.success
    reply = json.loads(response.message)
    assert reply["error"].startswith("planner shutting down: planning stopped"), reply
    assert reply["mode"] == "torque"


def test_a_cancel_while_planning_stops_the_solve_and_answers_the_pending_call(
        tmp_path, node_process, ros_client):
    planner, answer = planning(tmp_path, node_process, ros_client)
    response = ros_client.call(CANCEL, process=planner)
    assert response.success and response.message.startswith("cancelled while planning")
    ros_client.wait_until(answer.done, EXIT_TIMEOUT, "the answer of the pending call", planner)
    assert not answer.result().success
    reply = json.loads(answer.result().message)
    assert reply["error"] == "cancelled: planning stopped (cancelled by the caller)", reply
    assert reply["status"] == "cancelled" and planner.running
    idle = ros_client.call(CANCEL, process=planner)
    assert (idle.success, idle.message) == (False, "nothing to cancel")


def test_a_cancel_while_streaming_makes_the_plant_safe_and_the_record_incomplete(
        tmp_path, ros_client):
    with Cluster(tmp_path / "logs", tmp_path / "records").running(ros_client) as nodes:
        answer = request_throw(ros_client, nodes, "pressure")
        response = ros_client.call(CANCEL, process=nodes.procs["planner"])
        assert response.success, response.message
        assert response.message == f"throw {answer['throw_id']} cancelled while streaming"
        aborted = wait_event(ros_client, answer["throw_id"], ("aborted", "finished"),
                             process=nodes.procs["planner"])
        assert aborted["event"] == "aborted" and aborted["reason"] == "cancelled"
        summary = wait_summary(ros_client, nodes, answer["throw_id"])
        assert summary["complete"] is False and summary["aborted_reason"] == "cancelled"
        # The plant holds the safe command (P_ref = 0, tau_m = 0) from the cancel on.
        [status] = ros_client.wait_for_messages(
            DIAGNOSTICS, 1, process=nodes.procs["plant"],
            predicate=lambda m: parse_plant_status(m) is not None
            and from_time(m.header.stamp) >= aborted["end_time"])
        held = parse_plant_status(status)
        assert (held["held_p_ref_pa"], held["held_tau_m_nm"]) == ("0.0", "0.0"), held
        idle = ros_client.call(CANCEL, process=nodes.procs["planner"])
        assert (idle.success, idle.message) == (False, "nothing to cancel")


def test_a_torque_plan_reports_its_progress_before_the_throw_starts(tmp_path, ros_client):
    events = ros_client.subscribe(PLAN_EVENTS)
    with Cluster(tmp_path / "logs", tmp_path / "records").running(ros_client) as nodes:
        mark = events.total
        throw_id = request_throw(ros_client, nodes, "torque")["throw_id"]
        wait_event(ros_client, throw_id, ("started",), process=nodes.procs["planner"])
        got = [parse_event(m) for m in events.since(mark)]
        before = got[:[e["event"] for e in got].index("started")]
        assert got[len(before)]["throw_id"] == throw_id
        assert before and {e["event"] for e in before} == {"progress"}
        assert {e["throw_id"] for e in before} == {""}
        starts = set(load_params().planner["solver.starts.torque"])
        assert {e["start"] for e in before} <= starts
        elapsed = [e["elapsed_s"] for e in before]
        assert elapsed == sorted(elapsed) and all(isinstance(e["iteration"], int) for e in before)
        planner = nodes.procs["planner"]
        # One summary line per start family, logged before the throw started.
        lines = ros_client.wait_until(
            lambda: [line for line in planner.log_text().splitlines() if "]: start " in line]
            or None, 10.0, "the start families' lines", planner)
        assert sorted(line.split("]: start ")[1].split(":")[0] for line in lines) == \
            sorted(starts), lines
