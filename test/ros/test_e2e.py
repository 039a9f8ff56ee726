"""End to end: plant, planner and monitor as real processes over real DDS.

A throw is requested by service call in each cost mode; the plant must follow
the feed-forward plan closely (the nominal plant has no mismatch, so any error
is delay added by the pipeline), and the monitor's record must read back.

Each test starts from the same state whatever ran before it: every node running
(one that an earlier test killed is started again), the arm reset and at rest,
and the test sets the cost mode it needs.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PLAN_THROW,
    PLANNER_NODE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    from_time,
    motor_command_msg,
    ns_from_time,
    parse_event,
    parse_plant_status,
)
from pam_hybrid_testing.cluster import (
    PERIOD,
    Cluster,
    plant_counters,
    request_throw,
    reset,
    set_param,
    wait_into_throw,
    wait_summary,
)
from pam_hybrid_testing.load import cpu_burners
from pam_hybrid_testing.ros_harness import RosTestClient


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory,
            ros_client: RosTestClient) -> Iterator[Cluster]:
    nodes = Cluster(tmp_path_factory.mktemp("e2e_logs"), tmp_path_factory.mktemp("e2e_runs"))
    with nodes.running(ros_client):
        yield nodes


@pytest.fixture
def nodes(cluster: Cluster, ros_client: RosTestClient) -> Cluster:
    """Every node running (restarting any an earlier test killed) and the arm at rest."""
    cluster.heal(ros_client)
    reset(ros_client, cluster)
    return cluster


@pytest.mark.parametrize("mode", ["pressure", "torque"])
def test_throw_end_to_end(nodes: Cluster, ros_client: RosTestClient, mode: str) -> None:
    joints = ros_client.subscribe(JOINT_STATES)
    mark = joints.total
    answer = request_throw(ros_client, nodes, mode)
    summary = wait_summary(ros_client, nodes, answer["throw_id"])
    assert answer["mode"] == mode and answer["converged"]
    start = answer["start_time"]
    during = [m for m in joints.since(mark) if start <= from_time(m.header.stamp) < start + 3.0]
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
    bag = str(next((record / "bag").glob("*.mcap")))
    counts: dict[str, int] = {}
    for item in read_ros2_messages(bag):
        counts[item.channel.topic] = counts.get(item.channel.topic, 0) + 1
    for topic in (JOINT_STATES, PAM_PRESSURE, PRESSURE_COMMAND, MOTOR_COMMAND):
        assert counts.get("/" + topic.name, 0) >= 700, (topic.name, counts)
    for topic in (PLAN_REFERENCE, PLAN_PAM):
        assert counts.get("/" + topic.name) == 1, counts
    events = [parse_event(item.ros_msg)["event"]
              for item in read_ros2_messages(bag, topics=["/" + PLAN_EVENTS.name])]
    assert events == ["started", "finished"]
    assert counts.get("/" + DIAGNOSTICS.name, 0) >= 1


def recorded_samples(summary: dict, start: float) -> dict[str, np.ndarray]:
    """The record's joint-state and pressure samples of the throw, by plan step: arrays of
    step index, theta [rad], theta_dot [rad/s] and P [Pa] (the plant's clock differs
    between throws, its step grid from the start does not)."""
    bag = str(next((Path(summary["record_path"]) / "bag").glob("*.mcap")))
    start_ns, period_ns = int(round(start * 1e9)), int(round(PERIOD * 1e9))
    joints, pressures = [], []
    for item in read_ros2_messages(bag, topics=["/" + JOINT_STATES.name,
                                                "/" + PAM_PRESSURE.name]):
        # The start travels as float seconds (~0.24 us resolution): round to the grid.
        step = round((ns_from_time(item.ros_msg.header.stamp) - start_ns) / period_ns)
        if not 0 <= step < summary["samples"]:  # idle samples around the throw vary in number
            continue
        if item.channel.topic == "/" + JOINT_STATES.name:
            joints.append((step, item.ros_msg.position[0], item.ros_msg.velocity[0]))
        else:
            pressures.append((step, item.ros_msg.fluid_pressure))
    joint, pressure = np.array(sorted(joints)), np.array(sorted(pressures))
    return {"joint_step": joint[:, 0], "theta": joint[:, 1], "theta_dot": joint[:, 2],
            "pressure_step": pressure[:, 0], "pressure": pressure[:, 1]}


@pytest.mark.parametrize(("execution", "preset"), [
    ("feedforward", "nominal"), ("feedback", "nominal"), ("feedback", "mild")])
def test_lockstep_throw_is_the_same_beside_cpu_burners(nodes: Cluster,
                                                       ros_client: RosTestClient,
                                                       execution: str, preset: str) -> None:
    """Issue 11: on the (default) lockstep plant, the same plan (cached by the planner)
    and seed give bit-identical samples on a quiet machine and beside 3 CPU burners, in
    feed-forward and in feedback (each feedback command from the sample of its tick), and
    with a noisy pressure sensor (`mild`: the noise of the sample before the window, which
    the first command feeds back from, does not depend on the idle ticks before it)."""
    assert plant_counters(ros_client, nodes)["clock_mode"] == "lockstep"
    set_param(ros_client, PLANNER_NODE, "execution.mode", execution)
    set_param(ros_client, PLANT_NODE, "mismatch.preset", preset)
    try:
        runs = []
        for burners in (0, 3):
            with cpu_burners(burners):
                answer = request_throw(ros_client, nodes, "pressure")
                summary = wait_summary(ros_client, nodes, answer["throw_id"])
            assert summary["complete"] is True, summary.get("incomplete_reason")
            runs.append(recorded_samples(summary, answer["start_time"]))
        assert answer["cached"] is True  # the second throw ran the first one's plan
    finally:
        set_param(ros_client, PLANNER_NODE, "execution.mode", "feedforward")
        set_param(ros_client, PLANT_NODE, "mismatch.preset", "nominal")
    quiet, loaded = runs
    assert len(quiet["theta"]) >= 750
    assert quiet["theta"].std() > 0.1  # the arm threw
    for key in quiet:
        assert np.array_equal(quiet[key], loaded[key]), key


def test_second_request_while_executing_is_refused(nodes: Cluster,
                                                   ros_client: RosTestClient) -> None:
    first = request_throw(ros_client, nodes, "pressure")
    second = ros_client.call(PLAN_THROW, timeout=30.0, process=nodes.procs["planner"])
    assert not second.success and "busy" in second.message
    wait_summary(ros_client, nodes, first["throw_id"])


def test_moving_arm_is_refused(nodes: Cluster, ros_client: RosTestClient) -> None:
    # Make the arm move: a motor command to the plant directly, stamped at the plant's time
    # (a lockstep plant's clock is not this client's wall clock).
    now = from_time(ros_client.newest(JOINT_STATES).header.stamp)
    ros_client.wait_for_subscribers(MOTOR_COMMAND)
    ros_client.publish(MOTOR_COMMAND, motor_command_msg(now, 2.0))
    ros_client.wait_until(lambda: abs(ros_client.newest(JOINT_STATES).velocity[0]) > 0.05, 10.0,
                          "the arm moving", nodes.procs["plant"])
    response = ros_client.call(PLAN_THROW, timeout=60.0, process=nodes.procs["planner"])
    assert not response.success and "reset" in response.message


def test_bad_parameter_is_rejected_and_the_old_value_stays(nodes: Cluster,
                                                           ros_client: RosTestClient) -> None:
    before = ros_client.get_parameters(PLANNER_NODE, ["task.via_time", "task.mode"])
    [result] = ros_client.set_parameters(PLANNER_NODE, {"task.via_time": 5.0})
    assert not result.successful and "task.via_time" in result.reason
    [result] = ros_client.set_parameters(PLANNER_NODE, {"task.mode": "speed"})
    assert not result.successful and "task.mode" in result.reason
    assert ros_client.get_parameters(PLANNER_NODE, ["task.via_time", "task.mode"]) == before


def test_planner_killed_mid_throw_makes_the_plant_safe(nodes: Cluster,
                                                       ros_client: RosTestClient) -> None:
    timeouts_before = int(plant_counters(ros_client, nodes)["command_timeouts"])
    answer = request_throw(ros_client, nodes, "pressure")
    wait_into_throw(ros_client, nodes, answer["start_time"], 1.0)
    nodes.kill("planner")

    def safe_state(msg: Any) -> bool:
        values = parse_plant_status(msg) or {}
        return values.get("safe_state") == "true" and \
            int(values["command_timeouts"]) > timeouts_before

    [diag] = ros_client.wait_for_messages(DIAGNOSTICS, 1, 30.0, predicate=safe_state,
                                          process=nodes.procs["plant"])
    # Vented: the measured pressure only falls from the safe state on.
    safe_ns = int(parse_plant_status(diag)["safe_since_ns"])
    pressures = ros_client.wait_for_messages(
        PAM_PRESSURE, 10, 30.0, process=nodes.procs["plant"],
        predicate=lambda m: ns_from_time(m.header.stamp) > safe_ns)
    values_pa = [m.fluid_pressure for m in pressures]
    assert all(b <= a for a, b in zip(values_pa, values_pa[1:], strict=False)), values_pa
    # The monitor closes the throw without its planner (and so is idle for the next test).
    summary = wait_summary(ros_client, nodes, answer["throw_id"])
    assert summary["end_reason"] == "timeout", summary
