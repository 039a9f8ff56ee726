"""The ``pam_plant`` node as a real subprocess over real (localhost) DDS."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import re
import resource
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from pam_hybrid_control.config import params as P
from pam_hybrid_msgs_py import (
    CLOCK,
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_REFERENCE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    RESET,
    motor_command_msg,
    ns_from_time,
    pressure_msg,
    time_from_ns,
    trajectory_msg,
)
from pam_hybrid_testing.ros_harness import START_TIMEOUT, NodeProcess, RosTestClient

DEFAULTS = P.load_params()
DT_NS = int(round(DEFAULTS.model["model.control_period"] * 1e9))
TIMEOUT_NS = int(round(DEFAULTS.plant["command_timeout"] * 1e9))


ns = ns_from_time
time_msg = time_from_ns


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
    # Wall mode: these tests are about its real-time timing (locked to the wall clock,
    # silence measured in plant time). No params file, so that -p wins: a params file's
    # values for the node beat -p's (ROS: node-specific over wildcard); the defaults come
    # from the packaged YAML all the same.
    started_ns = time.time_ns()
    proc = NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant",
                       params_file=None, params={"clock.mode": "wall"}).start()
    proc.started_ns = started_ns  # type: ignore[attr-defined]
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
           lead: int = 1) -> int:
    """A closed-loop stream like the planner's: per new joint state, one command pair
    stamped ``lead`` periods after it. Returns the last stamp [ns]."""
    last = 0
    for _ in range(n):
        m = client.newest(JOINT_STATES, process=plant)
        last = ns(m.header.stamp) + lead * DT_NS
        send(client, last, p_ref_mpa, tau_m)
    return last


def test_publishes_every_period_with_exact_stamps(at_rest: NodeProcess,
                                                  ros_client: RosTestClient) -> None:
    jumps_before = int(fresh_diagnostics(ros_client, at_rest)["clock_jumps"])
    joints = ros_client.wait_for_messages(JOINT_STATES, 250, timeout=60, process=at_rest)
    jumps = int(fresh_diagnostics(ros_client, at_rest)["clock_jumps"]) - jumps_before
    stamps = [ns(m.header.stamp) for m in joints]
    steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    # The plant advances by exactly dt per tick; a gap could only be a sample this
    # client dropped, and even then it is a whole number of periods -- unless the plant
    # stalled past its clock-jump lag (a busy machine), which it counts.
    assert all(s > 0 for s in steps)
    assert sum(s % DT_NS != 0 for s in steps) <= jumps, sorted(set(steps))[:10]
    assert sum(s == DT_NS for s in steps) >= 0.9 * len(steps)
    for m in joints:
        assert list(m.name) == [JOINT_NAME]
        assert all(math.isfinite(v) for v in (*m.position, *m.velocity, *m.effort))
    # Locked to the wall clock: its time began at the wall time of its start-up, and
    # never runs ahead of it (how far behind this client receives it is no measure).
    assert at_rest.started_ns <= stamps[0] <= stamps[-1] <= time.time_ns()
    # pam/pressure carries the same plant times.
    pressures = ros_client.wait_for_messages(PAM_PRESSURE, 20, process=at_rest)
    assert all(ns(m.header.stamp) % DT_NS == stamps[0] % DT_NS for m in pressures)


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


def test_an_unstamped_command_moves_the_arm_and_a_stale_one_is_counted_as_dropped(
        at_rest: NodeProcess, ros_client: RosTestClient) -> None:
    before = fresh_diagnostics(ros_client, at_rest)
    said = at_rest.log_text().count("no command for")
    unstamped = motor_command_msg(0.0, 1.0)  # stamp 0, as `ros2 topic pub` sends it
    assert (unstamped.header.stamp.sec, unstamped.header.stamp.nanosec) == (0, 0)
    ros_client.publish(MOTOR_COMMAND, unstamped)
    [first] = ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                           predicate=lambda m: m.effort[0] == 1.0)
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: m.position[0] > 0.0)
    # Alone, it times out 0.1 s later: the safe state, said without claiming a throw.
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, process=at_rest,
        predicate=lambda m: diag_values(m)["safe_state"] == "true")
    values = diag_values(diag)
    for key in ("rejected_commands", "late_commands", "dropped_stale", "dropped_malformed"):
        assert values[key] == before[key], key
    assert int(values["safe_since_ns"]) == ns(first.header.stamp) + TIMEOUT_NS
    ros_client.wait_until(lambda: at_rest.log_text().count("no command for") > said, 10.0,
                          "the timeout's log line", at_rest)
    line = at_rest.log_text().split("no command for")[-1].splitlines()[0]
    assert line.startswith(" 0.100 s (command_timeout 0.1 s): safe state"), line
    assert "throw" not in line
    # Stamped before the safe state began: stale, dropped and counted under its reason.
    send(ros_client, int(values["safe_since_ns"]) - DT_NS, tau_m=1.0)
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, process=at_rest,
        predicate=lambda m: diag_values(m)["dropped_stale"] != values["dropped_stale"])
    after = diag_values(diag)
    assert int(after["dropped_stale"]) == int(values["dropped_stale"]) + 1
    assert int(after["rejected_commands"]) == int(values["rejected_commands"]) + 1
    assert after["safe_state"] == "true"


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


def test_stream_stopping_mid_throw_makes_the_plant_safe(at_rest: NodeProcess,
                                                        ros_client: RosTestClient) -> None:
    before = fresh_diagnostics(ros_client, at_rest)
    said = at_rest.log_text().count("safe state, P_ref = 0")
    # Sent well ahead (as the planner may), so that a stall of this test process on
    # a busy machine is not yet a silence.
    last = stream(ros_client, at_rest, 75, 0.3, 0.5, lead=50)
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, timeout=10, process=at_rest,
        predicate=lambda m: diag_values(m)["safe_state"] == "true"
        and ns(m.header.stamp) >= last)
    values = diag_values(diag)
    safe_at = int(values["safe_since_ns"])
    # Silence counts from the last command's stamp, or its arrival if later (this client
    # may run behind): judged on what the plant measured, not on this client's clock.
    covered = int(values["commands_cover_until_ns"])
    assert last <= covered and safe_at >= covered + TIMEOUT_NS
    # Exactly then, unless the plant itself stalled past its clock-jump lag meanwhile
    # (a busy machine): then time was skipped, counted, and the silence ended there.
    jumped = values["clock_jumps"] != before["clock_jumps"]
    assert safe_at == covered + TIMEOUT_NS or jumped, (safe_at - covered, values)
    timeouts = int(values["command_timeouts"])
    assert timeouts >= int(before["command_timeouts"]) + 1
    assert float(values["held_p_ref_pa"]) == 0.0 and float(values["held_tau_m_nm"]) == 0.0
    # From then on: no motor torque, no PAM torque (P below the threshold), venting.
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: ns(m.header.stamp) > safe_at)
    joints = ros_client.wait_for_messages(JOINT_STATES, 10, process=at_rest)
    pressures = ros_client.wait_for_messages(PAM_PRESSURE, 10, process=at_rest,
                                             predicate=lambda m: ns(m.header.stamp) > safe_at)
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


def _locked_kb(proc: NodeProcess | int) -> int:
    """VmLck of a node's process (or of the process ``proc``, a pid) [kB]."""
    pid = proc if isinstance(proc, int) else proc.proc.pid
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines()
                    if line.startswith("VmLck:")))


def test_the_plant_locks_its_memory_on_request_only(
        plant: NodeProcess, ros_client: RosTestClient) -> None:
    assert DEFAULTS.plant["lock_memory"] is False
    physics = plant.child_pid()  # wall mode: its physics process follows the parameter
    assert _locked_kb(plant) == 0 and _locked_kb(physics) == 0  # the default: nothing locked
    [result] = ros_client.set_parameters(PLANT_NODE, {"lock_memory": True})
    assert result.successful and plant.running
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    may_lock = os.geteuid() == 0 or soft == resource.RLIM_INFINITY
    if "lock_memory: mlockall failed" in plant.log_text():
        # Refused by the system (not allowed, or short of memory): said, and it runs on.
        short = (os.strerror(errno.ENOMEM), os.strerror(errno.EAGAIN))
        assert not may_lock or any(why in plant.log_text() for why in short)
    else:
        assert may_lock and _locked_kb(plant) > 50_000  # every page, libraries included
        assert "kB locked in RAM" in plant.log_text()
        ros_client.wait_until(lambda: _locked_kb(physics) > 50_000, 10.0,
                              "the physics process to lock its memory", plant)
    [result] = ros_client.set_parameters(PLANT_NODE, {"lock_memory": False})
    assert result.successful, result.reason
    assert _locked_kb(plant) == 0
    ros_client.wait_until(lambda: _locked_kb(physics) == 0, 10.0,
                          "the physics process to unlock its memory", plant)


def _gone(pid: int) -> bool:
    """The process ``pid`` has exited (a zombie not yet reaped counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


STOP_S = 2.0  # s the node's process is stopped: longer than the plant's clock-jump lag (1 s)


def test_a_stopped_plant_node_does_not_stop_its_physics(at_rest: NodeProcess,
                                                        ros_client: RosTestClient) -> None:
    """Wall mode: the physics runs in a process of its own. With the node's process stopped
    (SIGSTOP, as a publish blocked inside DDS holds its thread) while a stream of commands
    sent ahead runs out, the command timeout still comes exactly one timeout after what the
    commands cover, no time is skipped, and once the node runs again it publishes every
    sample of the stop, on the tick grid."""
    before = fresh_diagnostics(ros_client, at_rest)
    physics = at_rest.child_pid()
    assert int(before["physics_pid"]) == physics
    # 1.2-1.4 s ahead of the plant: the diagnostics that confirm them come within 0.5 s.
    first = ns(ros_client.newest(JOINT_STATES, process=at_rest).header.stamp) + 300 * DT_NS
    stamps = [first + k * DT_NS for k in range(50)]
    for stamp_ns in stamps:
        send(ros_client, stamp_ns, 0.3, 0.5)
    mark = ros_client.subscribe(JOINT_STATES).total
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, timeout=10, process=at_rest,
        predicate=lambda m: int(diag_values(m)["commands_cover_until_ns"]) == stamps[-1])
    if ns(diag.header.stamp) >= stamps[0]:
        pytest.skip("this client was too slow: the stream had begun before the stop")
    os.kill(at_rest.proc.pid, signal.SIGSTOP)
    try:
        time.sleep(STOP_S)  # the fault's length, not a wait for anything
        assert not _gone(physics)
    finally:
        os.kill(at_rest.proc.pid, signal.SIGCONT)
    [diag] = ros_client.wait_for_messages(
        DIAGNOSTICS, 1, timeout=10, process=at_rest,
        predicate=lambda m: diag_values(m)["safe_state"] == "true")
    values = diag_values(diag)
    assert values["clock_jumps"] == before["clock_jumps"], values
    assert int(values["safe_since_ns"]) == stamps[-1] + TIMEOUT_NS, values
    assert float(values["max_tick_lag_ms"]) < 1e3 * STOP_S / 2, values
    after_stop = int(values["safe_since_ns"]) + 100 * DT_NS
    ros_client.wait_for_messages(JOINT_STATES, 1, process=at_rest,
                                 predicate=lambda m: ns(m.header.stamp) >= after_stop)
    got = [ns(m.header.stamp) for m in ros_client.subscribe(JOINT_STATES).since(mark)]
    got = [t for t in got if t <= after_stop]
    assert got and got[-1] == after_stop
    steps = {b - a for a, b in zip(got, got[1:], strict=False)}
    assert steps == {DT_NS}, sorted(steps)[:5]
    assert got[0] < stamps[0]  # the whole stream and the stop are in it


def test_a_plant_whose_physics_dies_stops_and_says_so(ros_client: RosTestClient,
                                                      node_log_dir: Path) -> None:
    # Under a namespace of its own: its topics and service never meet the module's plant's.
    with NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant_physics_kill",
                     params_file=None, params={"clock.mode": "wall"},
                     ros_args=["-r", "__ns:=/physics_kill"]) as plant:
        ros_client.wait_until(lambda: "plant up" in plant.log_text(), START_TIMEOUT,
                              "the plant to start", plant)
        os.kill(plant.child_pid(), signal.SIGKILL)
        assert plant.wait() == 1
        assert re.search(r"the physics process exited \(code -9\): stopping the plant",
                         plant.log_text()), plant.log_tail()


def test_sigint_stops_the_node_cleanly_and_says_so(plant: NodeProcess) -> None:
    assert plant.proc is not None
    physics = plant.child_pid()
    plant.proc.send_signal(signal.SIGINT)
    assert plant.wait() == 0
    assert _gone(physics)
    log = plant.log_text()
    assert "Traceback" not in log and "never retrieved" not in log
    assert re.search(r"pam_plant stopped after [1-9]\d* ticks \(plant time \d+\.\d{3} s\)",
                     log), log[-2000:]


# ------------------------------------------------------------------------------- lockstep
# A second plant, in lockstep, under its own namespace (its topics never meet the wall-mode
# plant's; /clock is absolute, and only this one publishes it).

LOCKSTEP_NS = "/lockstep"
# Wall time the lockstep plant waits for a tick's commands (its default).
WAIT_TIMEOUT = DEFAULTS.plant["clock.wait_timeout"]
LS_JOINT_STATES, LS_PRESSURE, LS_DIAGNOSTICS, LS_PRESSURE_COMMAND, LS_MOTOR_COMMAND, LS_PLAN = (
    dataclasses.replace(topic, name=f"{LOCKSTEP_NS}/{topic.name}")
    for topic in (JOINT_STATES, PAM_PRESSURE, DIAGNOSTICS, PRESSURE_COMMAND, MOTOR_COMMAND,
                  PLAN_REFERENCE))
LS_RESET = (RESET.type, f"{LOCKSTEP_NS}{RESET.full_name}")
LS_NODE = f"{LOCKSTEP_NS.strip('/')}/{PLANT_NODE}"


class LatestClock:
    """The newest /clock this client heard, on a reader as shallow as ROS's time source
    (the harness's recorder reader may hold seconds of backlog when this client lags)."""

    def __init__(self, client: RosTestClient) -> None:
        self.client, self.ns, self.count = client, 0, 0
        CLOCK.subscription(client.node, self._on_clock)

    def _on_clock(self, msg) -> None:
        self.ns, self.count = ns(msg.clock), self.count + 1

    def now(self, plant: NodeProcess) -> int:
        """The plant's time [ns] from a /clock heard after this call."""
        heard = self.count
        self.client.wait_until(lambda: self.count > heard, 30, "a /clock", plant)
        return self.ns

    def wait(self, plant: NodeProcess, at_least_ns: int) -> None:
        self.client.wait_until(lambda: self.ns >= at_least_ns, 30, "the plant's time", plant)


@pytest.fixture(scope="module")
def clock(ros_client: RosTestClient) -> LatestClock:
    return LatestClock(ros_client)


@pytest.fixture(scope="module")
def lockstep(ros_client: RosTestClient, node_log_dir: Path) -> Iterator[NodeProcess]:
    started_ns = time.time_ns()
    proc = NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant_lockstep",
                       params_file=None,  # so that -p wins (see the wall-mode fixture)
                       params={"clock.mode": "lockstep", "clock.real_time_factor": 1.0},
                       ros_args=["-r", f"__ns:={LOCKSTEP_NS}"]).start()
    proc.started_ns = started_ns  # type: ignore[attr-defined]
    try:
        for topic in (CLOCK, LS_JOINT_STATES, LS_PRESSURE, LS_DIAGNOSTICS):
            ros_client.subscribe(topic)
        ros_client.wait_for_service(LS_RESET, START_TIMEOUT, process=proc)
        ros_client.wait_for_messages(CLOCK, 1, START_TIMEOUT, process=proc)
        for topic in (LS_PRESSURE_COMMAND, LS_MOTOR_COMMAND, LS_PLAN):
            ros_client.wait_for_subscribers(topic)
        yield proc
    finally:
        if proc.running:
            proc.stop()


def ls_diagnostics(client: RosTestClient, plant: NodeProcess, since_ns: int,
                   predicate=lambda values: True) -> dict[str, str]:
    """The lockstep plant's counters, stamped at or after plant time ``since_ns``."""
    [msg] = client.wait_for_messages(
        LS_DIAGNOSTICS, 1, timeout=30, process=plant,
        predicate=lambda m: ns(m.header.stamp) >= since_ns and predicate(diag_values(m)))
    return diag_values(msg)


def ls_send(client: RosTestClient, stamp_ns: int, p_ref_mpa: float, tau_m: float) -> None:
    msg = pressure_msg(0.0, p_ref_mpa)
    msg.header.stamp = time_msg(stamp_ns)
    client.publish(LS_PRESSURE_COMMAND, msg)
    msg = motor_command_msg(0.0, tau_m)
    msg.header.stamp = time_msg(stamp_ns)
    client.publish(LS_MOTOR_COMMAND, msg)


@contextlib.contextmanager
def ls_parameters(client: RosTestClient, values: dict) -> Iterator[None]:
    """The lockstep plant with ``values`` set for the block, then back to the defaults."""
    [result] = client.set_parameters(LS_NODE, values)
    assert result.successful, result.reason
    try:
        yield
    finally:
        [result] = client.set_parameters(LS_NODE, {k: DEFAULTS.plant.get(k, DEFAULTS.model.get(k))
                                                   for k in values})
        assert result.successful, result.reason


def ls_throw_ahead(client: RosTestClient, clock: LatestClock, plant: NodeProcess,
                   commands: list[tuple[float, float]],
                   ticks_ahead: int = 25) -> tuple[list, dict[str, str], dict[str, str]]:
    """A throw of ``commands`` [(P_ref MPa, tau_m N m)] on the lockstep plant, then the safe
    command, all sent as soon as the plan is in (so nothing waits on this client). Returns
    the joint states from its start to its end and the counters before and after."""
    start, before = ls_plan(client, clock, plant, ticks_ahead, len(commands))
    for k, (p_ref, tau_m) in enumerate([*commands, (0.0, 0.0)]):
        ls_send(client, start + k * DT_NS, p_ref, tau_m)
    end = start + len(commands) * DT_NS
    client.wait_for_messages(LS_JOINT_STATES, 1, process=plant,
                             predicate=lambda m: ns(m.header.stamp) > end)
    joints = [m for m in client.messages(LS_JOINT_STATES) if start <= ns(m.header.stamp) <= end]
    return joints, before, ls_diagnostics(client, plant, end)


def ls_plan(client: RosTestClient, clock: LatestClock, plant: NodeProcess, ticks_ahead: int,
            n: int) -> tuple[int, dict[str, str]]:
    """Reset the lockstep plant and announce a throw of ``n`` commands (then the safe
    command) starting at least ``ticks_ahead`` ticks from now, confirmed as a planner
    should: the plant's diagnostics at the plan's arrival are stamped before its start
    (else this client was slower than the plant's idle time: announce it further ahead).
    Returns the start [ns] and the counters the plant confirmed it with."""
    assert client.call(LS_RESET, process=plant).success
    for _ in range(4):
        start = clock.now(plant) + ticks_ahead * DT_NS
        plan = trajectory_msg(0.0, DT_NS * 1e-9, [JOINT_NAME], [[0.0]] * (n + 1))
        plan.header.stamp = time_msg(start)
        client.publish(LS_PLAN, plan)
        [msg] = client.wait_for_messages(
            LS_DIAGNOSTICS, 1, timeout=30, process=plant,
            predicate=lambda m, start=start: int(diag_values(m)["window_start_ns"]) == start)
        values = diag_values(msg)
        assert int(values["window_end_ns"]) == start + n * DT_NS
        if ns(msg.header.stamp) < start:
            return start, values
        ticks_ahead *= 4
    raise AssertionError("the plan never reached the lockstep plant before its start")


def test_lockstep_plant_publishes_its_time_on_clock(lockstep: NodeProcess,
                                                    ros_client: RosTestClient) -> None:
    clocks = [ns(m.clock) for m in ros_client.wait_for_messages(CLOCK, 100, timeout=60,
                                                                process=lockstep)]
    steps = [b - a for a, b in zip(clocks, clocks[1:], strict=False)]
    # Exactly one period per tick (best effort: a sample this client lost is a gap of
    # whole periods, never a fraction).
    assert all(s > 0 and s % DT_NS == 0 for s in steps), sorted(set(steps))[:10]
    assert sum(s == DT_NS for s in steps) >= 0.9 * len(steps)
    # Its time began at the wall time of its start-up, and idles no faster than the wall.
    assert lockstep.started_ns <= clocks[0] <= clocks[-1] <= time.time_ns()
    # /clock t follows the samples stamped t (they are sent first, on a reliable stream).
    joints = ros_client.wait_for_messages(LS_JOINT_STATES, 1, process=lockstep,
                                          predicate=lambda m: ns(m.header.stamp) >= clocks[-1])
    stamps = {ns(m.header.stamp) for m in ros_client.messages(LS_JOINT_STATES)}
    assert set(clocks) <= stamps and joints
    values = ls_diagnostics(ros_client, lockstep, clocks[-1])
    assert values["clock_mode"] == "lockstep" and values["real_time_factor"] == "1.0"


def test_lockstep_plant_waits_for_the_command_stream(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    n = 60
    # A wait timeout longer than this client can be starved: the test is the waiting.
    with ls_parameters(ros_client, {"clock.wait_timeout": 60.0}):
        start, before = ls_plan(ros_client, clock, lockstep, 50, n)
        # It idles up to the start, then holds its clock there for the first command: the
        # last sample it publishes is the one before the window.
        clock.wait(lockstep, start)
        ros_client.spin_for(0.5)  # a slow sender: observe that nothing moves
        assert clock.now(lockstep) == start
        assert max(ns(m.header.stamp) for m in ros_client.messages(LS_JOINT_STATES)) < start
        # The slowest sender there is: command k sent only on /clock start + k dt.
        torque = [0.01 * (k % 30) for k in range(n)] + [0.0]  # the last: the safe command
        for k in range(n + 1):
            clock.wait(lockstep, start + k * DT_NS)
            ls_send(ros_client, start + k * DT_NS, 0.0, torque[k])
    end = start + n * DT_NS
    ros_client.wait_for_messages(LS_JOINT_STATES, 1, process=lockstep,
                                 predicate=lambda m: ns(m.header.stamp) > end)
    throw = {ns(m.header.stamp): m for m in ros_client.messages(LS_JOINT_STATES)
             if start <= ns(m.header.stamp) <= end}
    # Every tick of the window, each holding the torque stamped for it (no muscle torque
    # at P = 0, so the effort is tau_m exactly): none applied late, none waited out.
    assert sorted(throw) == [start + k * DT_NS for k in range(n + 1)]
    assert [throw[start + k * DT_NS].effort[0] for k in range(n + 1)] == torque
    after = ls_diagnostics(ros_client, lockstep, end)
    assert after["late_commands"] == before["late_commands"]
    assert after["command_timeouts"] == before["command_timeouts"]
    assert after["safe_state"] == "false" and after["max_command_lateness_ns"] == "0"


def test_lockstep_plant_applies_an_unstamped_command_when_idle_but_not_in_a_window(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    assert ros_client.call(LS_RESET, process=lockstep).success
    before = ls_diagnostics(ros_client, lockstep, clock.now(lockstep))
    ros_client.publish(LS_MOTOR_COMMAND, motor_command_msg(0.0, 0.5))  # stamp 0
    ros_client.wait_for_messages(LS_JOINT_STATES, 1, process=lockstep,
                                 predicate=lambda m: m.effort[0] == 0.5)
    idle = ls_diagnostics(ros_client, lockstep, 0, lambda v: v["safe_state"] == "true")
    for key in ("rejected_commands", "late_commands"):
        assert idle[key] == before[key], key
    # Inside a window the plant waits for the throw's own commands: an unstamped one
    # must not stand in for them, so it is dropped, and the clock waits on.
    with ls_parameters(ros_client, {"clock.wait_timeout": 60.0}):
        start, confirmed = ls_plan(ros_client, clock, lockstep, 50, 20)
        clock.wait(lockstep, start)
        ros_client.publish(LS_MOTOR_COMMAND, motor_command_msg(0.0, 0.5))
        key = "dropped_unstamped_in_window"
        values = ls_diagnostics(ros_client, lockstep, 0,
                                lambda v: int(v[key]) == int(confirmed[key]) + 1)
        assert int(values["rejected_commands"]) == int(confirmed["rejected_commands"]) + 1
        assert clock.now(lockstep) == start
        assert ros_client.call(LS_RESET, process=lockstep).success  # ends the window


def test_lockstep_stream_that_stops_goes_safe_after_the_wall_timeout_and_time_goes_on(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    start, before = ls_plan(ros_client, clock, lockstep, 25, 200)
    said = lockstep.log_text().count("wall time (lockstep")
    sent = 20  # all at once: the plant runs through them without waiting on this client
    for k in range(sent):
        last_sent = time.monotonic()  # before the plant can have the last one
        ls_send(ros_client, start + k * DT_NS, 0.3, 0.5)
    stopped_at = start + sent * DT_NS  # the tick whose commands never come
    values = ls_diagnostics(ros_client, lockstep, stopped_at, lambda v: v["safe_state"] == "true")
    # The plant waited wait_timeout of wall time (it cannot have begun before our last
    # command came), then went safe at that very tick, counted once.
    assert time.monotonic() - last_sent >= WAIT_TIMEOUT
    assert int(values["safe_since_ns"]) == stopped_at
    assert int(values["command_timeouts"]) == int(before["command_timeouts"]) + 1
    assert float(values["held_p_ref_pa"]) == 0.0 and float(values["held_tau_m_nm"]) == 0.0
    # And its clock moves on (inside the window still) at the idle pace: vented, no torque.
    ros_client.wait_for_messages(LS_JOINT_STATES, 1, timeout=30, process=lockstep,
                                 predicate=lambda m: ns(m.header.stamp) >= stopped_at + 25 * DT_NS)
    after = [m for m in ros_client.messages(LS_JOINT_STATES)
             if stopped_at <= ns(m.header.stamp) <= stopped_at + 25 * DT_NS]
    assert len(after) == 26 and all(m.effort[0] == 0.0 for m in after)
    assert lockstep.log_text().count("wall time (lockstep") == said + 1


def test_the_identified_model_parameters_reach_the_plants_physics(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    # model.coulomb_friction is a model parameter (shared with the planner): set on the
    # running plant, it must rebuild the plant's arm. 0.3 N m of motor torque lifts the
    # free arm by tens of mrad in 0.4 s; 0.5 N m of static friction all but holds it.
    # (Lockstep: the physics under test, not this client's timing.)
    def push() -> tuple[list[float], dict[str, str], dict[str, str]]:
        joints, before, after = ls_throw_ahead(ros_client, clock, lockstep, [(0.0, 0.3)] * 100)
        assert after["late_commands"] == before["late_commands"]
        assert after["command_timeouts"] == before["command_timeouts"]
        assert len(joints) == 101  # every sample of the window
        return [m.position[0] for m in joints], before, after

    free, free_before, free_after = push()
    with ls_parameters(ros_client, {"model.coulomb_friction": 0.5}):
        held = push()[0]
    # At the end of the push the arm still rises; static friction all but holds it.
    assert free[-1] > 0.03 and held[-1] < 0.2 * free[-1], (free[-1], held[-1])
    again, again_before, again_after = push()  # the same throw again, to the last bit
    if again != free:  # say where it parted (seen twice beside CPU burners, not found yet)
        k = next(i for i, (a, b) in enumerate(zip(free, again, strict=True)) if a != b)
        raise AssertionError(f"the repeated throw parted at sample {k}: {free[k - 1:k + 2]} vs "
                             f"{again[k - 1:k + 2]}; end {free[-1]!r} vs {again[-1]!r}; "
                             f"counters {free_before} -> {free_after}, then {again_before} "
                             f"-> {again_after}")


def test_reset_returns_to_the_start_state(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    # Drive the arm away, the stream ending with the safe command; then reset.
    joints, _, _ = ls_throw_ahead(ros_client, clock, lockstep, [(0.2, 1.5)] * 50)
    assert joints[-1].position[0] > 0.01
    response = ros_client.call(LS_RESET, process=lockstep)
    assert response.success and "reset" in response.message
    ros_client.wait_for_messages(LS_JOINT_STATES, 1, process=lockstep,
                                 predicate=lambda m: m.position[0] == 0.0)
    joints = ros_client.wait_for_messages(LS_JOINT_STATES, 25, process=lockstep)
    pressures = ros_client.wait_for_messages(LS_PRESSURE, 5, process=lockstep)
    assert all((m.position[0], m.velocity[0], m.effort[0]) == (0.0, 0.0, 0.0) for m in joints)
    assert all(m.fluid_pressure == 0.0 for m in pressures)


def test_command_stamped_ahead_takes_effect_at_its_tick(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    # P_ref 0.5 from the 50th tick on, every command sent well before its tick.
    joints, before, after = ls_throw_ahead(ros_client, clock, lockstep,
                                           [(0.0, 0.0)] * 50 + [(0.5, 0.0)] * 20)
    start = ns(joints[0].header.stamp)
    ros_client.wait_for_messages(LS_PRESSURE, 1, process=lockstep,
                                 predicate=lambda m: ns(m.header.stamp) >= start + 70 * DT_NS)
    pressures = {ns(m.header.stamp): m.fluid_pressure for m in ros_client.messages(LS_PRESSURE)
                 if start <= ns(m.header.stamp) <= start + 70 * DT_NS}
    series = [pressures[start + k * DT_NS] for k in range(71)]
    # Held from its stamp on: no pressure up to the 50th tick, rising from the very next.
    assert all(p == 0.0 for p in series[:51])
    assert all(b > a for a, b in zip(series[50:], series[51:], strict=False))
    assert after["late_commands"] == before["late_commands"]


def test_lockstep_plant_confirms_a_plan_at_once_and_a_reset_clears_it(
        lockstep: NodeProcess, ros_client: RosTestClient, clock: LatestClock) -> None:
    start = clock.now(lockstep) + 2500 * DT_NS  # 10 s ahead: the plant is nowhere near it
    plan = trajectory_msg(0.0, DT_NS * 1e-9, [JOINT_NAME], [[0.0]] * 11)
    plan.header.stamp = time_msg(start)
    ros_client.publish(LS_PLAN, plan)
    # Published on arrival, stamped with the plant's time then: a planner sees that its
    # plan came before its start.
    [confirmed] = ros_client.wait_for_messages(
        LS_DIAGNOSTICS, 1, process=lockstep,
        predicate=lambda m: int(diag_values(m)["window_start_ns"]) == start)
    assert ns(confirmed.header.stamp) < start
    assert int(diag_values(confirmed)["window_end_ns"]) == start + 10 * DT_NS
    assert ros_client.call(LS_RESET, process=lockstep).success
    values = ls_diagnostics(ros_client, lockstep, 0, lambda v: v["window_start_ns"] == "0")
    assert values["window_end_ns"] == "0"
    # A plan that cannot be a window is refused and counted.
    before = int(values["rejected_plans"])
    empty = trajectory_msg(0.0, DT_NS * 1e-9, [JOINT_NAME], [])
    empty.header.stamp = time_msg(start)
    ros_client.publish(LS_PLAN, empty)
    values = ls_diagnostics(ros_client, lockstep, 0,
                            lambda v: int(v["rejected_plans"]) == before + 1)
    assert values["window_start_ns"] == "0"
    assert "rejected a plan: malformed plan: plan without points" in lockstep.log_text()


def test_lockstep_plant_at_factor_zero_still_serves_and_keeps_its_mode(
        lockstep: NodeProcess, ros_client: RosTestClient) -> None:
    # Last in the module: at factor 0 the plant floods this client, which drops samples.
    [result] = ros_client.set_parameters(LS_NODE, {"clock.real_time_factor": 0.0})
    assert result.successful, result.reason
    try:
        # As fast as it can, in batches: services are still answered, and its clock still
        # steps one period per tick.
        response = ros_client.call(LS_RESET, process=lockstep)
        assert response.success
        joints = ros_client.wait_for_messages(LS_JOINT_STATES, 250, timeout=60,
                                              process=lockstep)
        stamps = [ns(m.header.stamp) for m in joints]
        steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
        # (A gap can only be samples this client's reader queue dropped: it may not keep
        # up with a plant at factor 0.)
        assert all(s > 0 and s % DT_NS == 0 for s in steps), sorted(set(steps))[:10]
        values = ls_diagnostics(ros_client, lockstep, stamps[-1])
        assert values["real_time_factor"] == "0.0"
        # The clock's owner cannot be switched while running (time would jump).
        [result] = ros_client.set_parameters(LS_NODE, {"clock.mode": "wall"})
        assert not result.successful and "'clock.mode'" in result.reason
    finally:
        [result] = ros_client.set_parameters(LS_NODE, {"clock.real_time_factor": 1.0})
        assert result.successful, result.reason
