"""The real ``pam_monitor`` node in a subprocess; this test plays planner and plant over DDS."""

from __future__ import annotations

import csv
import json
import os
import signal
from collections import Counter
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.reader import read_ros2_messages
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from pam_hybrid_control.ros.monitor_node import HEARING_PLANNER, HEARING_PLANT
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    LAST_SUMMARY,
    MOTOR_COMMAND,
    PAM_CHANNELS,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    TRACKING_ERROR,
    TRACKING_SUMMARY,
    Topic,
    event_msg,
    joint_state_msg,
    motor_command_msg,
    pressure_msg,
    to_time,
    trajectory_msg,
)
from pam_hybrid_testing.ros_harness import RosTestClient, endpoint_pid

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # mcap_ros2.reader

MODULE = "pam_hybrid_control.ros.monitor_node"
N = 50
PERIOD = 0.004
VIA = 40
OFFSET = 0.002  # rad: the "plant" follows the plan this far above it
DOT_OFFSET = -0.01  # rad/s
P_MPA = 0.1
TAU_M = 0.5
# The simulated clock this test plays (pam_hybrid_msgs_py.CLOCK once the lockstep plant's
# interfaces are on main); reliable, so that no tick is lost on the way.
SIM_CLOCK = Topic("/clock", Clock, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
                  "clock")
FED = (JOINT_STATES, PAM_PRESSURE, MOTOR_COMMAND, PRESSURE_COMMAND, PLAN_REFERENCE, PLAN_PAM,
       PLAN_EVENTS, DIAGNOSTICS)


def plan_theta(k: int) -> float:
    return 0.01 * k


def diagnostics(stamp: float, saturations: int, late_commands: int) -> DiagnosticArray:
    """The plant's status at plant time ``stamp``."""
    values = {"saturations": saturations, "rejected_commands": 0, "command_timeouts": 0,
              "late_commands": late_commands, "clock_jumps": 0, "safe_state": "false",
              "ticks": 1000}
    status = DiagnosticStatus(name=PLANT_NODE, level=DiagnosticStatus.OK,
                              values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = to_time(stamp)
    return array


def start_monitor(node_process, record_dir: Path | str, cwd: Path | None = None, **params):
    # No params file: a node-specific value in it would win over -p (rcl's precedence);
    # the defaults come from the packaged YAML anyway.
    return node_process(MODULE, params_file=None,
                        params={"record_dir": str(record_dir), "close_delay": 0.5, **params},
                        **({"cwd": cwd} if cwd is not None else {}))


def connect(client, monitor) -> None:
    """Wait until this monitor process (not a killed one's lingering endpoints) is up and
    matched with everything this test publishes."""
    client.wait_for_service(LAST_SUMMARY, timeout=120.0, process=monitor)
    client.wait_for_endpoints(monitor, subscribes=FED, publishes=(TRACKING_ERROR,))
    for topic in FED:
        client.wait_for_subscribers(topic)
    client.wait_for_publishers(TRACKING_ERROR)


def reader_pids(client) -> set[int | None]:
    """The processes (low 16 bits of their ids) of the listed joint-state readers (the
    monitors': this test has no other; the node name is no filter, as discovery learns it
    after the endpoint)."""
    infos = client.node.get_subscriptions_info_by_topic(
        client.node.resolve_topic_name(JOINT_STATES.name))
    return {endpoint_pid(info.endpoint_gid) for info in infos} - {os.getpid() & 0xFFFF}


def start_throw(client, throw_id: str, start: float, mode: str = "pressure") -> None:
    """Publish the plan (both topics) and the started event, as the planner does."""
    k = range(N + 1)
    reference = trajectory_msg(start, PERIOD, [JOINT_NAME], [[plan_theta(i)] for i in k],
                               [[0.5] for _ in k], [[TAU_M if i < N else 0.0] for i in k])
    pam = trajectory_msg(start, PERIOD, PAM_CHANNELS,
                         [[0.2e6, 0.3e6, 1.0] for _ in k])
    client.publish(PLAN_REFERENCE, reference)
    client.publish(PLAN_PAM, pam)
    client.publish(PLAN_EVENTS, event_msg({
        "event": "started", "throw_id": throw_id, "mode": mode, "execution": "feedforward",
        "start_time": start, "period": PERIOD, "horizon": N, "via_index": VIA,
        "targets": {"via": {"theta": plan_theta(VIA), "theta_dot": 0.5},
                    "final": {"theta": plan_theta(N), "theta_dot": 0.5}},
        "plan": {"status": "test", "iterations": 0}}))


def play_plant(client, start: float, steps: range) -> None:
    """Commands for each tick and the measured state, OFFSET above the plan."""
    for k in steps:
        t = start + k * PERIOD
        if k < N:
            client.publish(MOTOR_COMMAND, motor_command_msg(t, TAU_M))
            client.publish(PRESSURE_COMMAND, pressure_msg(t, 0.3))
        client.publish(PAM_PRESSURE, pressure_msg(t, P_MPA))
        client.publish(JOINT_STATES, joint_state_msg(t, plan_theta(k) + OFFSET,
                                                     0.5 + DOT_OFFSET, TAU_M + 1.0))


def wait_errors(client, throw_start: float, count: int, monitor) -> list:
    return client.wait_for_messages(
        TRACKING_ERROR, count, timeout=60.0, process=monitor,
        predicate=lambda m: m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
        >= throw_start - 1e-6)


def wait_summary(client, throw_id: str, monitor, timeout: float = 60.0) -> dict:
    found: dict = {}

    def check() -> bool:
        response = client.call(LAST_SUMMARY, process=monitor)
        if response.success:
            summary = json.loads(response.message)
            if summary.get("throw_id") == throw_id:
                found.update(summary)
                return True
        return False

    client.wait_until(check, timeout, f"the summary of throw {throw_id}", monitor)
    return found


def records(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if not p.name.startswith(".")) if root.exists() \
        else []


def flushed_joint_states(partial: Path) -> int:
    """Joint states that reached the file of a bag still being written."""
    channels, count = set(), 0
    for path in (partial / "bag").glob("*.mcap"):
        with open(path, "rb") as handle:
            try:
                for record in StreamReader(handle).records:
                    if isinstance(record, Channel) and record.topic == "/joint_states":
                        channels.add(record.id)
                    elif isinstance(record, Message) and record.channel_id in channels:
                        count += 1
            except Exception:  # noqa: BLE001 - the file ends mid-record: count what is there
                pass
    return count


def bag_messages(record: Path) -> list:
    return list(read_ros2_messages(str(next((record / "bag").glob("*.mcap")))))


def test_a_throw_is_tracked_summarised_and_recorded(ros_client, node_process, tmp_path):
    root = tmp_path / "runs"
    # record_dir relative to the monitor's working folder, shown resolved.
    monitor = start_monitor(node_process, "runs", cwd=tmp_path)
    connect(ros_client, monitor)
    ros_client.wait_for_publishers(TRACKING_SUMMARY)
    # The start line is logged after the node's publishers exist: wait for it (beside CPU
    # burners it was not in the log file yet when the publisher was discovered).
    ros_client.wait_until(lambda: f"records in {root.resolve()}," in monitor.log_text(),
                          30.0, "the monitor's start line with its record folder", monitor)
    answer = ros_client.call(LAST_SUMMARY, process=monitor)
    assert answer.success is False and answer.message == "no throw recorded yet"

    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    ros_client.publish(DIAGNOSTICS, diagnostics(start - 0.2, saturations=4, late_commands=2))
    start_throw(ros_client, "throw-a", start)
    play_plant(ros_client, start, range(N + 1))
    errors = wait_errors(ros_client, start, N + 1, monitor)
    # Stamped after the horizon: the counters up to the throw's end, which it waits for.
    ros_client.publish(DIAGNOSTICS, diagnostics(start + (N + 1) * PERIOD, saturations=7,
                                                late_commands=5))
    ros_client.publish(PLAN_EVENTS, event_msg({"event": "finished", "throw_id": "throw-a",
                                               "end_time": start + N * PERIOD}))

    # The tracking error topic: one per aligned sample, measured minus planned.
    assert sorted(round((e.header.stamp.sec + e.header.stamp.nanosec * 1e-9 - start) / PERIOD)
                  for e in errors) == list(range(N + 1))
    assert all(e.position[0] == pytest.approx(OFFSET, abs=1e-12) for e in errors)
    assert all(e.velocity[0] == pytest.approx(DOT_OFFSET, abs=1e-12) for e in errors)

    summary = wait_summary(ros_client, "throw-a", monitor)
    assert summary["complete"] is True and summary["end_reason"] == "finished"
    assert summary["mode"] == "pressure" and summary["execution"] == "feedforward"
    assert summary["samples"] == N + 1
    assert summary["mean_abs_error_theta_rad"] == pytest.approx(OFFSET, abs=1e-12)
    assert summary["rms_error_theta_rad"] == pytest.approx(OFFSET, abs=1e-12)
    assert summary["max_abs_error_theta_rad"] == pytest.approx(OFFSET, abs=1e-12)
    assert summary["via_error"]["theta"] == pytest.approx(OFFSET, abs=1e-12)
    assert summary["via_error"]["theta_dot"] == pytest.approx(DOT_OFFSET, abs=1e-12)
    assert summary["final_error"]["theta"] == pytest.approx(OFFSET, abs=1e-12)
    assert summary["sum_P_MPa"] == pytest.approx(N * P_MPA)
    assert summary["planned_sum_P_MPa"] == pytest.approx(N * 0.2)
    assert summary["sum_abs_tau_m_Nm"] == pytest.approx(N * TAU_M)
    assert summary["saturations"] == 3 and summary["command_timeouts"] == 0
    assert summary["late_commands"] == 3
    assert summary["timing"] == "degraded" and summary["timing_issues"] == {"late_commands": 3}
    assert summary["plan"] == {"status": "test", "iterations": 0}
    assert summary["malformed_messages"] == 0 and summary["internal_errors"] == 0

    # The record folder, finalised (no partial left) and matching the service.
    [record] = records(root)
    assert record.name.endswith("_pressure")
    assert summary["record_path"] == str(record.resolve())
    assert summary["record_dir"] == str(root.resolve())
    assert not [p for p in root.iterdir() if p.name.startswith(".")]
    assert json.loads((record / "summary.json").read_text()) == summary
    with open(record / "tracking.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == N + 1
    assert float(rows[VIA]["error_theta_rad"]) == pytest.approx(OFFSET, abs=1e-12)
    assert float(rows[10]["tau_m_applied_Nm"]) == TAU_M
    assert float(rows[10]["tau_p_measured_Nm"]) == pytest.approx(1.0)
    assert (record / "tracking.png").read_bytes()[:4] == b"\x89PNG"

    messages = bag_messages(record)
    counts = Counter(m.channel.topic for m in messages)
    assert counts == {"/joint_states": N + 1, "/pam/pressure": N + 1,
                      "/motor/torque_command": N, "/pam/pressure_command": N,
                      "/plan/reference": 1, "/plan/pam": 1, "/plan/events": 2,
                      "/diagnostics": 2, "/tracking/error": N + 1}
    schemas = {m.channel.topic: m.schema.name for m in messages}
    assert schemas["/joint_states"] == "sensor_msgs/msg/JointState"
    assert schemas["/plan/reference"] == "trajectory_msgs/msg/JointTrajectory"
    assert schemas["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert schemas["/plan/events"] == "std_msgs/msg/String"
    states = [m.ros_msg for m in messages if m.channel.topic == "/joint_states"]
    assert [s.position[0] for s in states] == pytest.approx(
        [plan_theta(k) + OFFSET for k in range(N + 1)])
    assert summary["bag_messages"]["/joint_states"] == N + 1

    # The typed view: one key/value per outcome figure, SI units in the keys.
    [typed] = ros_client.wait_until(
        lambda: [m for m in ros_client.messages(TRACKING_SUMMARY)
                 if m.status[0].hardware_id == "throw-a"], 30.0, "the typed summary", monitor)
    status = typed.status[0]
    values = {pair.key: pair.value for pair in status.values}
    assert status.name == "pam_monitor" and status.level == DiagnosticStatus.WARN
    assert status.message == "complete, timing degraded: late_commands 3"
    assert float(values["mean_abs_error_theta_rad"]) == summary["mean_abs_error_theta_rad"]
    assert float(values["max_abs_error_theta_rad"]) == pytest.approx(OFFSET, abs=1e-12)
    assert float(values["via_error_theta_dot_rad_s"]) == pytest.approx(DOT_OFFSET, abs=1e-12)
    assert float(values["final_error_theta_rad"]) == pytest.approx(OFFSET, abs=1e-12)
    assert float(values["sum_P_Pa"]) == pytest.approx(N * P_MPA * 1e6)
    assert float(values["sum_abs_tau_m_Nm"]) == pytest.approx(N * TAU_M)
    assert values["complete"] == "true" and values["timing"] == "degraded"
    assert values["late_commands"] == "3" and values["record_path"] == str(record.resolve())
    assert values["plan_cost"] == "nan"  # the test's plan summary has no cost
    assert typed.header.stamp.sec + typed.header.stamp.nanosec * 1e-9 == pytest.approx(start)

    assert monitor.stop() == 0
    assert f"pam_monitor stopped after 1 records; records in {root.resolve()}" \
        in monitor.log_text()


@pytest.fixture
def sim_client(rclpy_context):
    """A client of its own: its transient-local plans and events (stamped on the played
    clock, a day ahead) go with it, so no later test's monitor replays them."""
    client = RosTestClient("pam_test_sim_client")
    try:
        yield client
    finally:
        client.destroy()


def test_on_sim_time_the_monitor_runs_on_the_clock_it_is_given(sim_client, node_process,
                                                               tmp_path):
    # A lockstep plant's clock, played by this test: a day ahead of the wall clock (so the
    # transient-local replays of earlier tests' throws are long over on it), moving only
    # when the test moves it.
    client = sim_client
    root = tmp_path / "runs"
    monitor = start_monitor(node_process, root, use_sim_time=True)
    connect(client, monitor)
    client.wait_for_subscribers(SIM_CLOCK)
    sim = {"now": round(client.node.get_clock().now().nanoseconds * 1e-9) + 86400.0}

    def tick(t: float) -> None:
        sim["now"] = t
        client.publish(SIM_CLOCK, Clock(clock=to_time(t)))

    # The monitor logs the first /clock (its clock jumps from 0 to it): from then on it
    # runs on this clock.
    first = f"the ROS clock jumped +{sim['now']:.3f} s to {sim['now']:.3f} s"
    client.wait_until(lambda: tick(sim["now"]) or first in monitor.log_text(), 60.0,
                          "the first /clock", monitor)
    start = sim["now"] + 0.3
    client.publish(DIAGNOSTICS, diagnostics(start - 0.3, saturations=0, late_commands=0))
    start_throw(client, "throw-s", start)
    # As a lockstep plant would, the clock reaches the throw's start only after its plan
    # and started event are out; the test also waits for the monitor to take them.
    client.wait_until(lambda: "throw throw-s (pressure" in monitor.log_text(), 60.0,
                          "throw-s opened", monitor)
    # Opened before any joint state: said (a record then misses what came before).
    assert "throw throw-s opened before this monitor heard the plant" in monitor.log_text()
    assert HEARING_PLANT not in monitor.log_text()
    for k in range(N + 1):
        tick(start + k * PERIOD)
        play_plant(client, start, range(k, k + 1))
    wait_errors(client, start, N + 1, monitor)
    assert monitor.log_text().count(HEARING_PLANT) == 1  # once: when both measurements came
    assert monitor.log_text().count(HEARING_PLANNER) == 1
    client.publish(DIAGNOSTICS, diagnostics(start + (N + 1) * PERIOD, saturations=0,
                                                late_commands=0))
    client.publish(PLAN_EVENTS, event_msg({"event": "finished", "throw_id": "throw-s",
                                               "end_time": start + N * PERIOD}))

    found: dict = {}

    def closed_on_sim_time() -> bool:
        tick(sim["now"] + 0.02)  # close_delay (0.5 s) passes on this clock only
        response = client.call(LAST_SUMMARY, process=monitor)
        if response.success and json.loads(response.message)["throw_id"] == "throw-s":
            found.update(json.loads(response.message))
        return bool(found)

    client.wait_until(closed_on_sim_time, 60.0, "the summary of throw-s", monitor)
    assert found["complete"] is True and found["timing"] == "ok", found
    assert found["samples"] == N + 1
    assert found["mean_abs_error_theta_rad"] == pytest.approx(OFFSET, abs=1e-12)
    # The bag's log times are the simulated clock's.
    [record] = records(root)
    log_times = [m.log_time_ns * 1e-9 for m in bag_messages(record)]
    assert min(log_times) >= start - 1.0 and max(log_times) <= sim["now"] + 1e-6
    assert all(m.publish_time_ns == m.log_time_ns for m in bag_messages(record))

    # The plant dies mid-throw: its clock stops. The throw is closed after the stall limit
    # of wall time (the monitor's one wall-clock wait), not left open for ever.
    start = sim["now"] + 0.3
    start_throw(client, "throw-dead", start)
    client.wait_until(lambda: "throw throw-dead (pressure" in monitor.log_text(), 60.0,
                          "throw-dead opened", monitor)
    for k in range(10):
        tick(start + k * PERIOD)
        play_plant(client, start, range(k, k + 1))
    wait_errors(client, start, 10, monitor)
    assert "throw throw-dead opened before" not in monitor.log_text()
    summary = wait_summary(client, "throw-dead", monitor)
    assert summary["end_reason"] == "timeout" and summary["samples"] == 10, summary
    assert "clock stood still" in summary["incomplete_reason"]


def test_sigterm_mid_throw_finalises_an_incomplete_readable_record(ros_client, node_process,
                                                                   tmp_path):
    root = tmp_path / "runs"
    monitor = start_monitor(node_process, root)
    connect(ros_client, monitor)
    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    start_throw(ros_client, "throw-b", start, mode="torque")
    # A joint state of another joint: malformed for us, recorded all the same (it comes
    # before the plant's on the same topic, so it is in once their errors are).
    stranger = joint_state_msg(start, 0.0, 0.0, 0.0)
    stranger.name = ["another_joint"]
    ros_client.publish(JOINT_STATES, stranger)
    play_plant(ros_client, start, range(25))
    wait_errors(ros_client, start, 25, monitor)

    assert monitor.stop() == 0, monitor.log_tail()
    [record] = records(root)
    assert record.name.endswith("_torque")
    assert not [p for p in root.iterdir() if p.name.startswith(".")]
    summary = json.loads((record / "summary.json").read_text())
    assert summary["complete"] is False and summary["end_reason"] == "stopped"
    assert summary["samples"] == 25 and summary["throw_id"] == "throw-b"
    assert summary["malformed_messages"] == 1 and summary["internal_errors"] == 0
    counts = Counter(m.channel.topic for m in bag_messages(record))
    assert counts["/joint_states"] == 26 and counts["/tracking/error"] == 25
    assert counts["/plan/events"] == 1


def test_an_aborted_throw_keeps_the_samples_up_to_the_abort(ros_client, node_process, tmp_path):
    # The planner aborts on a joint state that may reach the monitor after the aborted
    # event (different topics): the record must still hold it, so the monitor waits for a
    # joint state stamped at the abort's end_time, or close_delay if none comes.
    root = tmp_path / "runs"
    monitor = start_monitor(node_process, root)
    connect(ros_client, monitor)
    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    start_throw(ros_client, "throw-f", start)
    play_plant(ros_client, start, range(10))
    wait_errors(ros_client, start, 10, monitor)
    ros_client.publish(PLAN_EVENTS, event_msg({
        "event": "aborted", "throw_id": "throw-f", "end_time": start + 20 * PERIOD,
        "reason": "measured angle is off the plan at step 20"}))
    play_plant(ros_client, start, range(10, 30))
    summary = wait_summary(ros_client, "throw-f", monitor)
    assert summary["end_reason"] == "aborted" and summary["complete"] is False, summary
    assert "step 20" in summary["aborted_reason"], summary
    assert 21 <= summary["samples"] <= 30, summary  # steps 0-20 at least, then closed

    # A plant that died with the throw: nothing more comes; closed after close_delay.
    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    start_throw(ros_client, "throw-g", start)
    play_plant(ros_client, start, range(5))
    wait_errors(ros_client, start, 5, monitor)
    ros_client.publish(PLAN_EVENTS, event_msg({
        "event": "aborted", "throw_id": "throw-g", "end_time": start + 1.0,
        "reason": "no joint state for 0.2 s"}))
    summary = wait_summary(ros_client, "throw-g", monitor)
    assert summary["end_reason"] == "aborted" and summary["samples"] == 5, summary
    assert len(records(root)) == 2


def test_an_unwritable_record_dir_is_reported_once_and_tracking_goes_on(
        ros_client, node_process, tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file where the record folder should be")
    monitor = start_monitor(node_process, blocker / "runs")
    connect(ros_client, monitor)
    for throw_id in ("throw-c1", "throw-c2"):
        start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
        start_throw(ros_client, throw_id, start)
        play_plant(ros_client, start, range(N + 1))
        errors = wait_errors(ros_client, start, N + 1, monitor)
        assert all(e.position[0] == pytest.approx(OFFSET, abs=1e-12) for e in errors)
        ros_client.publish(PLAN_EVENTS, event_msg({"event": "finished", "throw_id": throw_id,
                                                   "end_time": start + N * PERIOD}))
        summary = wait_summary(ros_client, throw_id, monitor)
        assert summary["complete"] is True and summary["record_path"] is None
        assert "Not a directory" in summary["record_error"]
        assert summary["mean_abs_error_theta_rad"] == pytest.approx(OFFSET, abs=1e-12)
    assert monitor.stop() == 0
    assert monitor.log_text().count("cannot create the record folder") == 1


def test_sigkill_leaves_earlier_records_intact_and_the_next_start_recovers(
        ros_client, node_process, tmp_path):
    root = tmp_path / "runs"
    first = start_monitor(node_process, root)
    connect(ros_client, first)
    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    start_throw(ros_client, "throw-d1", start)
    play_plant(ros_client, start, range(N + 1))
    wait_errors(ros_client, start, N + 1, first)
    ros_client.publish(PLAN_EVENTS, event_msg({"event": "finished", "throw_id": "throw-d1",
                                               "end_time": start + N * PERIOD}))
    wait_summary(ros_client, "throw-d1", first)
    [done] = records(root)

    start = ros_client.node.get_clock().now().nanoseconds * 1e-9 + 0.3
    start_throw(ros_client, "throw-d2", start, mode="torque")
    play_plant(ros_client, start, range(20))
    wait_errors(ros_client, start, 20, first)
    partial = ros_client.wait_until(
        lambda: next((p for p in root.glob(".*.partial")), None), 30.0, "a partial record")
    # The open bag is flushed periodically: wait until the 20 states reached the file.
    ros_client.wait_until(lambda: flushed_joint_states(partial) == 20, 30.0,
                          "the partial bag to be flushed", first)
    first.proc.send_signal(signal.SIGKILL)
    assert first.wait() == -signal.SIGKILL
    # Discovery still lists the killed monitor's readers, each GID naming its process.
    assert first.proc.pid & 0xFFFF in reader_pids(ros_client)

    # The earlier record is intact; the killed one is no finished record.
    assert records(root) == [done]
    assert json.loads((done / "summary.json").read_text())["complete"] is True
    assert Counter(m.channel.topic for m in bag_messages(done))["/joint_states"] == N + 1
    assert partial.exists()

    second = start_monitor(node_process, root)
    connect(ros_client, second)  # waits for the new monitor's own readers, not the killed one's
    assert second.proc.pid & 0xFFFF in reader_pids(ros_client)
    # (Discovery still lists the killed monitor's service for a while: wait on the folder.)
    ros_client.wait_until(lambda: not partial.exists(), 120.0, "the partial record salvaged",
                          second)
    answer = ros_client.call_resending(LAST_SUMMARY, process=second)
    assert answer.success is False and answer.message == "no throw recorded yet"
    recovered = [r for r in records(root) if r != done]
    assert len(recovered) == 1 and recovered[0].name.endswith("_torque")
    summary = json.loads((recovered[0] / "summary.json").read_text())
    assert summary["complete"] is False and summary["end_reason"] == "killed"
    assert summary["throw_id"] == "throw-d2"
    states = [m for m in bag_messages(recovered[0]) if m.channel.topic == "/joint_states"]
    assert len(states) == 20
    assert [s.ros_msg.position[0] for s in states] == pytest.approx(
        [plan_theta(k) + OFFSET for k in range(20)])
    assert summary["recovered_messages"] == len(bag_messages(recovered[0]))
    assert second.stop() == 0
