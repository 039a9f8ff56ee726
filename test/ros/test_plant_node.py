"""The ``pam_plant`` node as a real subprocess over real (localhost) DDS."""

from __future__ import annotations

import math
import os
import resource
from collections.abc import Iterator
from pathlib import Path

import pytest
from builtin_interfaces.msg import Time

from pam_hybrid_control.config import params as P
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    RESET,
    motor_command_msg,
    ns_from_time,
    pressure_msg,
)
from pam_hybrid_testing.ros_harness import START_TIMEOUT, NodeProcess, RosTestClient

DEFAULTS = P.load_params()
DT_NS = int(round(DEFAULTS.model["model.control_period"] * 1e9))
TIMEOUT_NS = int(round(DEFAULTS.plant["command_timeout"] * 1e9))


ns = ns_from_time


def time_msg(stamp_ns: int) -> Time:
    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def diag_values(msg) -> dict[str, str]:
    [status] = [s for s in msg.status if s.name == PLANT_NODE]
    return {kv.key: kv.value for kv in status.values}


def send(client: RosTestClient, stamp_ns: int, p_ref_mpa: float | None = None,
         tau_m: float | None = None) -> None:
    """Publish commands that apply at ``stamp_ns`` (exact stamps)."""
    if p_ref_mpa is not None:
        msg = pressure_msg(0.0, p_ref_mpa)
        msg.header.stamp = time_msg(stamp_ns)
        client.publish(PRESSURE_COMMAND, msg)
    if tau_m is not None:
        msg = motor_command_msg(0.0, tau_m)
        msg.header.stamp = time_msg(stamp_ns)
        client.publish(MOTOR_COMMAND, msg)


@pytest.fixture(scope="module")
def plant(ros_client: RosTestClient, node_log_dir: Path) -> Iterator[NodeProcess]:
    proc = NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant").start()
    try:
        for topic in (JOINT_STATES, PAM_PRESSURE, DIAGNOSTICS):
            ros_client.subscribe(topic)
        ros_client.wait_for_service(RESET, START_TIMEOUT, process=proc)
        ros_client.wait_for_messages(JOINT_STATES, 1, START_TIMEOUT, process=proc)
        ros_client.wait_for_subscribers(PRESSURE_COMMAND)
        ros_client.wait_for_subscribers(MOTOR_COMMAND)
        yield proc
    finally:
        if proc.running:
            proc.stop()


def reset_to_rest(client: RosTestClient, plant: NodeProcess) -> None:
    """Reset the plant and wait until it reports its start state at rest."""
    response = client.call(RESET, process=plant)
    assert response.success, response.message
    client.wait_for_messages(
        JOINT_STATES, 3, process=plant,
        predicate=lambda m: m.position[0] == 0.0 and m.velocity[0] == 0.0 and m.effort[0] == 0.0)


@pytest.fixture
def at_rest(plant: NodeProcess, ros_client: RosTestClient) -> NodeProcess:
    """The plant reset to its start state, inputs zero, no throw running."""
    reset_to_rest(ros_client, plant)
    return plant


def fresh_diagnostics(client: RosTestClient, plant: NodeProcess) -> dict[str, str]:
    """Counters published after this call (at 2 Hz or on a change). Judged by the
    stamp (plant time, locked to the ROS clock): a reader queue may hold old ones."""
    now = client.node.get_clock().now().nanoseconds
    [msg] = client.wait_for_messages(DIAGNOSTICS, 1, process=plant,
                                     predicate=lambda m: ns(m.header.stamp) >= now)
    return diag_values(msg)


def stream(client: RosTestClient, plant: NodeProcess, n: int, p_ref_mpa: float, tau_m: float,
           lead: int = 1) -> tuple[int, int]:
    """A closed-loop stream like the planner's: per new joint state, one command pair
    stamped ``lead`` periods after it. Returns (last stamp, ROS time it was sent) [ns]."""
    last = sent_at = 0
    for _ in range(n):
        m = client.newest(JOINT_STATES, process=plant)
        last = ns(m.header.stamp) + lead * DT_NS
        send(client, last, p_ref_mpa, tau_m)
        sent_at = client.node.get_clock().now().nanoseconds
    return last, sent_at


def test_publishes_every_period_with_exact_stamps(at_rest: NodeProcess,
                                                  ros_client: RosTestClient) -> None:
    joints = ros_client.wait_for_messages(JOINT_STATES, 250, timeout=60, process=at_rest)
    stamps = [ns(m.header.stamp) for m in joints]
    steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    # The plant advances by exactly dt per tick; a gap could only be a sample this
    # client dropped, and even then it is a whole number of periods.
    assert all(s > 0 and s % DT_NS == 0 for s in steps), sorted(set(steps))[:10]
    assert sum(s == DT_NS for s in steps) >= 0.9 * len(steps)
    for m in joints:
        assert list(m.name) == [JOINT_NAME]
        assert all(math.isfinite(v) for v in (*m.position, *m.velocity, *m.effort))
    # Locked to the ROS clock (not free-running from zero or drifting away).
    now = ros_client.node.get_clock().now().nanoseconds
    assert abs(now - stamps[-1]) < 2_000_000_000
    # pam/pressure carries the same plant times.
    pressures = ros_client.wait_for_messages(PAM_PRESSURE, 20, process=at_rest)
    assert all(ns(m.header.stamp) % DT_NS == stamps[0] % DT_NS for m in pressures)


def test_command_stamped_ahead_takes_effect_at_its_tick(at_rest: NodeProcess,
                                                        ros_client: RosTestClient) -> None:
    latest = ns(ros_client.newest(JOINT_STATES, process=at_rest).header.stamp)
    apply_at = latest + 125 * DT_NS  # 0.5 s ahead: well before the plant gets there
    store = ros_client.subscribe(PAM_PRESSURE)
    mark = store.total
    send(ros_client, apply_at, p_ref_mpa=0.5)
    ros_client.wait_for_messages(PAM_PRESSURE, 1, process=at_rest,
                                 predicate=lambda m: ns(m.header.stamp) >= apply_at + 5 * DT_NS)
    samples = [(ns(m.header.stamp), m.fluid_pressure) for m in store.since(mark)]
    before = [p for t, p in samples if t <= apply_at]
    after = [(t, p) for t, p in samples if t > apply_at]
    assert before and all(p == 0.0 for p in before)
    # Held from its stamp on: the pressure rises from the very next sample.
    assert after[0][0] == apply_at + DT_NS and after[0][1] > 0.0
    assert all(b[1] > a[1] for a, b in zip(after, after[1:], strict=False))


def test_non_finite_and_malformed_commands_are_rejected(at_rest: NodeProcess,
                                                        ros_client: RosTestClient) -> None:
    before = int(fresh_diagnostics(ros_client, at_rest)["rejected_commands"])
    now = ns(ros_client.newest(JOINT_STATES, process=at_rest).header.stamp)
    send(ros_client, now + DT_NS, p_ref_mpa=float("nan"), tau_m=float("inf"))
    wrong_joint = motor_command_msg(0.0, 1.0)
    wrong_joint.name = ["elbow"]
    ros_client.publish(MOTOR_COMMAND, wrong_joint)
    no_effort = motor_command_msg(0.0, 1.0)
    no_effort.effort = []
    ros_client.publish(MOTOR_COMMAND, no_effort)
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, process=at_rest,
        predicate=lambda m: int(diag_values(m)["rejected_commands"]) >= before + 4)
    assert int(diag_values(diag)["rejected_commands"]) == before + 4
    assert diag_values(diag)["safe_state"] == "false"
    joints = ros_client.wait_for_messages(JOINT_STATES, 25, process=at_rest)
    for m in joints:  # nothing was integrated: still at rest
        assert (m.position[0], m.velocity[0], m.effort[0]) == (0.0, 0.0, 0.0)


def test_bad_parameter_is_rejected_with_its_name(at_rest: NodeProcess,
                                                 ros_client: RosTestClient) -> None:
    for name, value in [("mismatch.inertia_scale", -1.0), ("substeps", "four"),
                        ("model.theta_upper", -2.0)]:
        old = ros_client.get_parameters(PLANT_NODE, [name])[name]
        [result] = ros_client.set_parameters(PLANT_NODE, {name: value})
        assert not result.successful
        assert f"'{name}" in result.reason
        assert ros_client.get_parameters(PLANT_NODE, [name])[name] == old
    # A good value is taken, and can be put back.
    [result] = ros_client.set_parameters(PLANT_NODE, {"mismatch.force_scale": 0.9})
    assert result.successful, result.reason
    assert ros_client.get_parameters(PLANT_NODE, ["mismatch.force_scale"]) == {
        "mismatch.force_scale": 0.9}
    [result] = ros_client.set_parameters(PLANT_NODE, {"mismatch.force_scale": 1.0})
    assert result.successful, result.reason


def test_the_identified_model_parameters_reach_the_plants_physics(
        at_rest: NodeProcess, ros_client: RosTestClient) -> None:
    # model.coulomb_friction is a model parameter (shared with the planner): set on the
    # running plant, it must rebuild the plant's arm. 0.3 N m of motor torque lifts the
    # free arm by tens of mrad in 0.4 s; 0.5 N m of static friction all but holds it.
    def highest_angle() -> float:
        joints = ros_client.subscribe(JOINT_STATES)
        mark = joints.total
        last, _ = stream(ros_client, at_rest, 100, 0.0, 0.3, lead=50)
        send(ros_client, last + DT_NS, p_ref_mpa=0.0, tau_m=0.0)
        ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                     predicate=lambda m: ns(m.header.stamp) > last)
        return max(m.position[0] for m in joints.since(mark))

    free = highest_angle()
    reset_to_rest(ros_client, at_rest)
    [result] = ros_client.set_parameters(PLANT_NODE, {"model.coulomb_friction": 0.5})
    assert result.successful, result.reason
    try:
        held = highest_angle()
    finally:
        [result] = ros_client.set_parameters(PLANT_NODE, {"model.coulomb_friction": 0.0})
        assert result.successful, result.reason
    assert free > 0.03 and held < 0.2 * free, (free, held)


def test_reset_returns_to_the_start_state(at_rest: NodeProcess,
                                          ros_client: RosTestClient) -> None:
    # Drive the arm away with a closed-loop stream, then end it with the safe command.
    last, _ = stream(ros_client, at_rest, 50, 0.2, 1.5)
    send(ros_client, last + DT_NS, p_ref_mpa=0.0, tau_m=0.0)
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: m.position[0] > 0.01)
    response = ros_client.call(RESET, process=at_rest)
    assert response.success and "reset" in response.message
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: m.position[0] == 0.0)
    joints = ros_client.wait_for_messages(JOINT_STATES, 25, process=at_rest)
    pressures = ros_client.wait_for_messages(PAM_PRESSURE, 5, process=at_rest)
    assert all((m.position[0], m.velocity[0], m.effort[0]) == (0.0, 0.0, 0.0) for m in joints)
    assert all(m.fluid_pressure == 0.0 for m in pressures)


def test_stream_stopping_mid_throw_makes_the_plant_safe(at_rest: NodeProcess,
                                                        ros_client: RosTestClient) -> None:
    before = fresh_diagnostics(ros_client, at_rest)
    said = at_rest.log_text().count("safe state, P_ref = 0")
    # Sent well ahead (as the planner may), so that a stall of this test process on
    # a busy machine is not yet a silence.
    last, sent_at = stream(ros_client, at_rest, 75, 0.3, 0.5, lead=50)
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, timeout=10, process=at_rest,
        predicate=lambda m: diag_values(m)["safe_state"] == "true"
        and ns(m.header.stamp) >= last)
    values = diag_values(diag)
    safe_at = ns(diag.header.stamp)
    # Silence counts from the last command's stamp, or its arrival if later (this
    # client may run behind); the plant's clock is the same ROS clock as ours.
    assert last + TIMEOUT_NS <= safe_at
    assert safe_at <= max(last, sent_at) + TIMEOUT_NS + 100_000_000  # + delivery, generous
    timeouts = int(values["command_timeouts"])
    assert timeouts >= int(before["command_timeouts"]) + 1
    assert float(values["held_p_ref_pa"]) == 0.0 and float(values["held_tau_m_nm"]) == 0.0
    # From then on: no motor torque, no PAM torque (P below the threshold), venting.
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: ns(m.header.stamp) > safe_at)
    joints = ros_client.wait_for_messages(JOINT_STATES, 10, process=at_rest)
    pressures = ros_client.wait_for_messages(PAM_PRESSURE, 10, process=at_rest)
    assert all(m.effort[0] == 0.0 for m in joints)
    values = [m.fluid_pressure for m in pressures]
    assert all(b < a for a, b in zip(values, values[1:], strict=False))
    # Said once: one log line per timeout, and no more timeouts while it stays safe.
    later = fresh_diagnostics(ros_client, at_rest)
    assert later["safe_state"] == "true" and int(later["command_timeouts"]) == timeouts
    assert at_rest.log_text().count("safe state, P_ref = 0") - said == \
        timeouts - int(before["command_timeouts"])


def test_bad_startup_parameter_exits_with_one_line(node_log_dir: Path) -> None:
    # Renamed so it never shares the graph with the running plant under its name.
    proc = NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant_bad",
                       params={"mismatch.inertia_scale": -1.0},
                       ros_args=["-r", "__node:=pam_plant_bad"]).start()
    assert proc.wait(START_TIMEOUT) == 2
    log = proc.log_text()
    assert "pam_plant_bad: error: parameter 'mismatch.inertia_scale'" in log
    assert "Traceback" not in log


def _locked_kb(proc: NodeProcess) -> int:
    assert proc.proc is not None
    status = Path(f"/proc/{proc.proc.pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines()
                    if line.startswith("VmLck:")))


def test_the_plant_locks_its_memory_and_unlocks_on_request(
        plant: NodeProcess, ros_client: RosTestClient) -> None:
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if os.geteuid() == 0 or soft == resource.RLIM_INFINITY:
        assert _locked_kb(plant) > 50_000  # every mapped page, libraries included
        assert "kB locked in RAM" in plant.log_text()
    else:  # refused by the system: said once, and the node runs on
        assert "lock_memory: mlockall failed" in plant.log_text()
    [result] = ros_client.set_parameters(PLANT_NODE, {"lock_memory": False})
    assert result.successful, result.reason
    assert _locked_kb(plant) == 0
    [result] = ros_client.set_parameters(PLANT_NODE, {"lock_memory": True})
    assert result.successful and plant.running


def test_sigterm_stops_the_node_cleanly(plant: NodeProcess) -> None:
    assert plant.stop() == 0
    log = plant.log_text()
    assert "Traceback" not in log and "never retrieved" not in log
