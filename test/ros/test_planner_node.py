"""The planner node's own process: a stop signal while it plans.

SIGTERM or SIGINT during a long solve must stop the solve at once, answer the pending
``plan_throw`` call with success=false and the reason, and end the process cleanly
(exit code 0, no traceback), instead of finishing the solve first.
"""

import json
import signal

import pytest
import yaml

from pam_hybrid_msgs_py import JOINT_STATES, PLAN_THROW, RESET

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


def planning(tmp_path, node_process, ros_client):
    """Plant and planner running, a plan_throw call pending on an endless solve under way;
    the planner process and the call's future."""
    plant = node_process("pam_hybrid_sim.plant_node")
    planner = node_process("pam_hybrid_control.ros.planner_node",
                           ros_args=overlay(tmp_path, "pam_planner", ENDLESS_PLANNER))
    ros_client.wait_for_service(RESET, timeout=120.0, process=plant)
    proxy = ros_client.wait_for_service(PLAN_THROW, timeout=120.0, process=planner)
    assert ros_client.call(RESET).success
    ros_client.wait_until(lambda: ros_client.newest(JOINT_STATES).velocity[0] == 0.0, 10.0,
                          "the arm at rest after reset")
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
