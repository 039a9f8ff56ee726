"""End to end: plant, planner and monitor as real processes over real DDS.

A throw is requested by service call in each cost mode; the plant must follow
the feed-forward plan closely (the nominal plant has no mismatch, so any error
is delay added by the pipeline), and the monitor's record must read back.
"""

import json
import signal
from pathlib import Path

import pytest
import yaml
from mcap_ros2.reader import read_ros2_messages
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters

from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_STATES,
    LAST_SUMMARY,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PLAN_THROW,
    PRESSURE_COMMAND,
    RESET,
    from_time,
    parse_event,
)
from pam_hybrid_testing.ros_harness import NodeProcess

# One precharge level keeps the torque-mode cold start short; the strategy
# itself is tested offline (test_planner_study.py).
FAST_PLANNER = {"solver.precharge_levels_mpa": [0.64]}
PLAN_TIMEOUT = 600.0


def overlay(folder, node, values):
    """A second params file for ``node``: a node's own section in a file beats the
    ``-p`` overrides, which ROS applies to every node (``/**``)."""
    path = folder / f"{node}.yaml"
    path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}))
    return ["--params-file", str(path)]


@pytest.fixture(scope="module")
def nodes(tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    records = tmp_path_factory.mktemp("runs")
    procs = {
        "plant": NodeProcess("pam_hybrid_sim.plant_node", logs),
        "planner": NodeProcess("pam_hybrid_control.ros.planner_node", logs,
                               ros_args=overlay(logs, "pam_planner", FAST_PLANNER)),
        "monitor": NodeProcess("pam_hybrid_control.ros.monitor_node", logs,
                               ros_args=overlay(logs, "pam_monitor",
                                                {"record_dir": str(records)})),
    }
    for proc in procs.values():
        proc.start()
    yield procs, records
    for proc in procs.values():
        if proc.running:
            proc.stop()


@pytest.fixture(scope="module")
def ready(nodes, ros_client):
    procs, _ = nodes
    for service, name in ((PLAN_THROW, "planner"), (RESET, "plant"), (LAST_SUMMARY, "monitor")):
        ros_client.wait_for_service(service, timeout=180.0, process=procs[name])
    return ros_client


def set_planner_param(client, name, value):
    if isinstance(value, str):
        pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    else:
        pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
    request = SetParameters.Request(parameters=[Parameter(name=name, value=pv)])
    return client.call((SetParameters, "/pam_planner/set_parameters"), request).results[0]


def monitor_summary(client, throw_id, process):
    def done():
        response = client.call(LAST_SUMMARY)
        if response.success:
            summary = json.loads(response.message)
            if summary.get("throw_id") == throw_id and summary.get("record_path"):
                return summary
        client.spin_for(0.2)
        return None

    return client.wait_until(done, 60.0, f"the monitor's record of {throw_id}", process)


def reset(client):
    assert client.call(RESET).success
    client.wait_until(lambda: client.newest(JOINT_STATES).velocity[0] == 0.0, 10.0,
                      "the arm at rest after reset")


def throw(client, nodes, mode):
    procs, _ = nodes
    assert set_planner_param(client, "task.mode", mode).successful
    reset(client)
    joints = client.subscribe(JOINT_STATES)
    mark = joints.total
    response = client.call(PLAN_THROW, timeout=PLAN_TIMEOUT, process=procs["planner"])
    assert response.success, response.message
    answer = json.loads(response.message)
    summary = monitor_summary(client, answer["throw_id"], procs["monitor"])
    states = joints.since(mark)
    return answer, summary, states


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_throw_end_to_end(ready, nodes, mode):
    answer, summary, states = throw(ready, nodes, mode)
    assert answer["mode"] == mode and answer["converged"]
    start = answer["start_time"]
    during = [m for m in states if start <= from_time(m.header.stamp) < start + 3.0]
    assert len(during) >= 700
    assert summary["mode"] == mode and summary["complete"] is True
    assert summary["samples"] >= 700
    # Nominal plant, feed-forward: only the pipeline can add error (an ideal
    # replay reaches 0.02 mrad; one period of delay would cost ~5 mrad).
    assert summary["mean_abs_error_theta_rad"] <= 2e-3
    assert abs(summary["via_error"]["theta"]) < 0.02
    assert summary["saturations"] == 0 and summary["command_timeouts"] == 0
    record = Path(summary["record_path"])
    assert json.loads((record / "summary.json").read_text())["throw_id"] == answer["throw_id"]
    assert (record / "tracking.png").stat().st_size > 10000
    counts = {}
    for item in read_ros2_messages(str(next((record / "bag").glob("*.mcap")))):
        counts[item.channel.topic] = counts.get(item.channel.topic, 0) + 1
    for topic in (JOINT_STATES, PAM_PRESSURE, PRESSURE_COMMAND, MOTOR_COMMAND):
        assert counts.get("/" + topic.name, 0) >= 700, (topic.name, counts)
    for topic in (PLAN_REFERENCE, PLAN_PAM):
        assert counts.get("/" + topic.name) == 1, counts
    events = [parse_event(item.ros_msg)["event"] for item in
              read_ros2_messages(str(next((record / "bag").glob("*.mcap"))),
                                 topics=["/" + PLAN_EVENTS.name])]
    assert events == ["started", "finished"]
    assert counts.get("/" + DIAGNOSTICS.name, 0) >= 1


def test_second_request_while_executing_is_refused(ready, nodes):
    procs, _ = nodes
    assert set_planner_param(ready, "task.mode", "pressure").successful
    assert ready.call(RESET).success
    first = ready.call(PLAN_THROW, timeout=PLAN_TIMEOUT, process=procs["planner"])
    assert first.success, first.message
    second = ready.call(PLAN_THROW, timeout=30.0)
    assert not second.success and "busy" in second.message
    monitor_summary(ready, json.loads(first.message)["throw_id"], procs["monitor"])


def test_moving_arm_is_refused(ready, nodes):
    assert ready.call(RESET).success
    # Make the arm move: a motor command to the plant directly.
    from pam_hybrid_msgs_py import motor_command_msg

    now = ready.node.get_clock().now().nanoseconds * 1e-9
    ready.wait_for_subscribers(MOTOR_COMMAND)
    ready.publish(MOTOR_COMMAND, motor_command_msg(now, 2.0))
    ready.wait_until(lambda: abs(ready.newest(JOINT_STATES).velocity[0]) > 0.05, 10.0,
                     "the arm moving")
    response = ready.call(PLAN_THROW, timeout=60.0)
    assert not response.success and "reset" in response.message
    assert ready.call(RESET).success


def test_bad_parameter_is_rejected_and_the_old_value_stays(ready):
    result = set_planner_param(ready, "task.via_time", 5.0)
    assert not result.successful and "task.via_time" in result.reason
    request = GetParameters.Request(names=["task.via_time"])
    values = ready.call((GetParameters, "/pam_planner/get_parameters"), request).values
    assert values[0].double_value == 2.6
    result = set_planner_param(ready, "task.mode", "speed")
    assert not result.successful and "task.mode" in result.reason


def test_planner_killed_mid_throw_makes_the_plant_safe(ready, nodes):
    """Last in this module: it kills the planner."""
    procs, _ = nodes
    assert set_planner_param(ready, "task.mode", "pressure").successful
    assert ready.call(RESET).success
    response = ready.call(PLAN_THROW, timeout=PLAN_TIMEOUT, process=procs["planner"])
    assert response.success, response.message
    start = json.loads(response.message)["start_time"]
    ready.wait_until(lambda: from_time(ready.newest(JOINT_STATES).header.stamp) > start + 1.0,
                     20.0, "the throw one second in")
    procs["planner"].proc.send_signal(signal.SIGKILL)
    procs["planner"].wait(10.0)

    def safe():
        msg = ready.newest(DIAGNOSTICS)
        values = {kv.key: kv.value for kv in msg.status[0].values}
        return values.get("safe_state") in ("true", "True", "1") and \
            int(values.get("command_timeouts", "0")) >= 1

    ready.wait_until(safe, 10.0, "the plant's safe state after the planner died")
    # Vented: the pressure only falls from here on.
    first = ready.newest(PAM_PRESSURE).fluid_pressure
    ready.spin_for(0.2)
    assert ready.newest(PAM_PRESSURE).fluid_pressure <= first + 1.0

