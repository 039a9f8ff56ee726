"""The reliability scenarios of docs/reliability.md, run through the real nodes.

Bad commands on the wire, unreachable targets, faults (planner killed or paused, plant
restarted or reset, the arm off its plan, the monitor stopped), unusable record folders and
load (concurrent requests, endurance). Each scenario function raises AssertionError (or
:class:`~pam_hybrid_testing.ros_harness.TimeoutError_`) when the system misbehaves, or
:class:`NodePaused` when a paused process spoiled the trial, and otherwise returns the figures
it measured as a dict. test/reliability/ runs them briefly, ``benchmarks/soak.py`` long, both
on :func:`real_time_cluster` (the plant in ``clock.mode: wall``).
"""

from __future__ import annotations

import json
import math
import resource
import signal
import time
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pam_hybrid_control.ros.monitor_node import HEARING_PLANNER
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    MONITOR_NODE,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_REFERENCE,
    PLAN_THROW,
    PLANNER_NODE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    PROGRESS_EVENT,
    RESET,
    TRACKING_ERROR,
    motor_command_msg,
    ns_from_time,
    parse_event,
    parse_motor_command,
    parse_plant_status,
    parse_pressure,
    pressure_msg,
)
from pam_hybrid_testing.cluster import (
    DEFAULTS,
    MODULES,
    PERIOD,
    PERIOD_NS,
    PLAN_TIMEOUT,
    TIMEOUT_TICKS,
    Cluster,
    now_ns,
    plant_counters,
    request_throw,
    reset,
    seen_event,
    set_param,
    wait_event,
    wait_into_throw,
    wait_summary,
)
from pam_hybrid_testing.records import (
    check_record,
    digest,
    finished_records,
    flushed_messages,
    records_of,
)
from pam_hybrid_testing.ros_harness import (
    RosTestClient,
    TimeoutError_,
)


def real_time_cluster(log_dir: Path, record_dir: Path) -> Cluster:
    """The nodes these scenarios run on: the plant in ``clock.mode: wall``, planner and monitor
    then on the wall clock (Cluster's rule). The scenarios measure real-time behaviour (the
    plant's ``command_timeout`` after a planner kill, the planner's lag check during a SIGSTOP
    pause, a command flood at wall pace), which a lockstep plant, whose time waits for the
    commands, replaces by its ``clock.wait_timeout`` of wall time."""
    return Cluster(log_dir, record_dir, overlays={"plant": {"clock.mode": "wall"}})


# --------------------------------------------------------------------------------------
# Bad input: commands on the wire

# ms: the worst tick lag of a wall-mode plant during the flood that still counts as keeping
# up (beside 3 CPU burners: 24 ms; the flood stall of issue 11: 1400-1700 ms).
FLOOD_MAX_TICK_LAG_MS = 250.0


def _flood_messages(stamp_ns: int) -> list[tuple[str, Any, Any, str]]:
    """(kind, topic, message, expected effect) for one round of the flood."""
    def pressure(value_pa: float, stamp: int = stamp_ns) -> Any:
        msg = pressure_msg(0.0, 0.0)
        msg.fluid_pressure = value_pa
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        return msg

    def torque(value: float, names: list[str] | None = None, effort: list[float] | None = None,
               stamp: int = stamp_ns) -> Any:
        msg = motor_command_msg(0.0, value)
        if names is not None:
            msg.name = names
        if effort is not None:
            msg.effort = effort
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        return msg

    far = stamp_ns + 10 ** 15  # about 11.6 days ahead
    return [
        ("pressure NaN", PRESSURE_COMMAND, pressure(math.nan), "rejected"),
        ("pressure +inf", PRESSURE_COMMAND, pressure(math.inf), "rejected"),
        ("pressure -inf", PRESSURE_COMMAND, pressure(-math.inf), "rejected"),
        ("torque NaN", MOTOR_COMMAND, torque(math.nan), "rejected"),
        ("torque +inf", MOTOR_COMMAND, torque(math.inf), "rejected"),
        ("torque -inf", MOTOR_COMMAND, torque(-math.inf), "rejected"),
        ("torque wrong joint", MOTOR_COMMAND, torque(1.0, names=["elbow"]), "rejected"),
        ("torque empty effort", MOTOR_COMMAND, torque(1.0, effort=[]), "rejected"),
        ("torque no joint names", MOTOR_COMMAND, torque(1.0, names=[]), "rejected"),
        ("torque NaN among joints", MOTOR_COMMAND,
         torque(0.0, names=["elbow", JOINT_NAME], effort=[1.0, math.nan]), "rejected"),
        ("pressure stamped days ahead", PRESSURE_COMMAND, pressure(5e5, far), "rejected"),
        ("torque stamped days ahead", MOTOR_COMMAND, torque(1.0, stamp=far), "rejected"),
        ("pressure below 0", PRESSURE_COMMAND, pressure(-5e5), "saturated"),
    ]


def command_flood(client: RosTestClient, cluster: Cluster, seconds: float,
                  rate: float = 1000.0) -> dict[str, Any]:
    """Publish bad commands at ``rate`` Hz for ``seconds`` at the resting plant.

    None may move the arm (every joint state of the window exactly at rest, pressure 0),
    each must be counted (rejected_commands or, for a negative pressure clipped to 0,
    saturations: exactly the numbers sent), and the plant must publish every tick: the
    joint-state stamps of the window step by exactly one period, 250 per second of
    plant time. NodePaused (after the checks of the arm and the counts) when the plant
    counted a clock jump: its process was starved for over a second.
    """
    plant = cluster.procs["plant"]
    reset(client, cluster)
    before = plant_counters(client, cluster)
    joints, pressures = client.subscribe(JOINT_STATES), client.subscribe(PAM_PRESSURE)
    diagnostics = client.subscribe(DIAGNOSTICS)
    client.drain()
    marks = (joints.total, pressures.total, diagnostics.total)
    for topic in (PRESSURE_COMMAND, MOTOR_COMMAND):
        client.wait_for_subscribers(topic)
    sent: Counter = Counter()
    expected: Counter = Counter()
    arrivals: list[float] = []
    t0 = time.monotonic()
    i = 0
    kinds = None
    while True:
        elapsed = time.monotonic() - t0
        if elapsed >= seconds:
            break
        due = int(elapsed * rate) + 1
        while i < due:
            if kinds is None or i % len(kinds) == 0:
                kinds = _flood_messages(now_ns(client) + PERIOD_NS)
            kind, topic, msg, effect = kinds[i % len(kinds)]
            client.publish(topic, msg)
            sent[kind] += 1
            expected[effect] += 1
            i += 1
        count = joints.total
        client.executor.spin_once(timeout_sec=0.0005)
        if joints.total > count:
            arrivals.append(time.monotonic())
    achieved = i / (time.monotonic() - t0)

    previous: list[tuple[str, str]] = []

    def counted() -> dict[str, str] | None:
        # Every bad command counted, or the counts settled (two diagnostics in a row
        # equal): the command topics keep the last 100 messages, so a plant stalled for
        # more than 0.1 s at 1 kHz never even sees the oldest ones.
        values = plant_counters(client, cluster)
        done = (int(values["rejected_commands"]) - int(before["rejected_commands"])
                >= expected["rejected"]
                and int(values["saturations"]) - int(before["saturations"])
                >= expected["saturated"])
        key = (values["rejected_commands"], values["saturations"])
        settled = previous[-1:] == [key]
        previous.append(key)
        return values if done or settled else None

    after = client.wait_until(counted, 60.0, "the plant to count the bad commands", plant)
    rejected = int(after["rejected_commands"]) - int(before["rejected_commands"])
    saturated = int(after["saturations"]) - int(before["saturations"])
    window = joints.since(marks[0])
    stamps = [ns_from_time(m.header.stamp) for m in window]
    steps = Counter(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    per_second = Counter(s // 1_000_000_000 for s in stamps)
    full_seconds = sorted(per_second)[1:-1]  # the first and last are partial
    moved = [m for m in window if (m.position[0], m.velocity[0], m.effort[0]) != (0.0, 0.0, 0.0)]
    pressurised = [m for m in pressures.since(marks[1]) if m.fluid_pressure != 0.0]
    wall = Counter(int(t - t0) for t in arrivals)
    figures = {
        "seconds": seconds, "sent": sum(sent.values()), "rate_hz": round(achieved, 1),
        "kinds": dict(sent), "expected_rejected": expected["rejected"],
        "rejected": rejected, "expected_saturated": expected["saturated"],
        "saturated": saturated,
        "dropped_before_the_plant": expected["rejected"] + expected["saturated"] - rejected
        - saturated, "joint_states": len(window),
        "stamp_steps_ns": {str(k): v for k, v in steps.items()},
        "min_states_per_plant_second": min((per_second[s] for s in full_seconds), default=None),
        "min_arrivals_per_wall_second": min((wall[s] for s in range(int(seconds))),
                                            default=None),
        "diagnostics_messages": diagnostics.total - marks[2],
        "moved_samples": len(moved), "pressurised_samples": len(pressurised),
        "safe_state": after["safe_state"], "plant_running": plant.running,
    }
    assert plant.running, f"the plant died:\n{plant.log_tail()}"
    assert not moved, f"bad commands moved the arm: {moved[:3]}"
    assert not pressurised, "bad commands pressurised the muscle"
    # Each counted once, as what it is. The command topics keep the last 100 messages
    # (0.1 s at 1 kHz): none may be lost unless the plant process fell that far behind.
    figures["plant_max_tick_lag_ms"] = float(after["max_tick_lag_ms"])
    assert rejected <= expected["rejected"] and saturated <= expected["saturated"], figures
    if figures["plant_max_tick_lag_ms"] < 50.0:
        assert rejected >= 0.95 * expected["rejected"], figures
        assert saturated >= 0.95 * expected["saturated"], figures
    # A plant process starved of the CPU for over 1 s (the machine's doing: it re-anchors its
    # clock and counts a clock jump) skips ticks: the trial measured the machine, not the flood.
    figures["plant_clock_jumps"] = int(after["clock_jumps"]) - int(before["clock_jumps"])
    if figures["plant_clock_jumps"]:
        raise NodePaused(f"the plant process paused for over 1 s during the flood: {figures}")
    # Whether the plant's tick loop kept up is the plant's own figure: what this client
    # received measures the client too (starved beside CPU burners it missed samples,
    # stamps 8-36 ms apart, while the plant's worst tick lag was 24 ms). The flood stall
    # this guards against lagged 1.4-1.7 s.
    assert figures["plant_max_tick_lag_ms"] < FLOOD_MAX_TICK_LAG_MS, figures
    assert len(window) >= 100 * seconds, figures  # the plant published throughout
    assert all(step > 0 and step % PERIOD_NS == 0 for step in steps), \
        f"joint-state stamps off the tick grid or repeated: {figures}"
    assert after["safe_state"] == "false", figures
    return figures


# --------------------------------------------------------------------------------------
# Bad input: targets the arm cannot reach


def unreachable_target(client: RosTestClient, cluster: Cluster, overrides: dict[str, Any],
                       mode: str = "pressure") -> dict[str, Any]:
    """With ``overrides`` (accepted parameters) making the targets unreachable, the planner
    answers success=false with the errors it would leave, and streams nothing."""
    defaults = client.get_parameters(PLANNER_NODE, list(overrides))
    set_param(client, PLANNER_NODE, "task.mode", mode)
    for name, value in overrides.items():
        set_param(client, PLANNER_NODE, name, value)
    try:
        reset(client, cluster)
        stores = [client.subscribe(t) for t in (PRESSURE_COMMAND, MOTOR_COMMAND, PLAN_EVENTS,
                                                PLAN_REFERENCE)]
        client.drain()
        marks = [s.total for s in stores]
        t = time.monotonic()
        response = client.call(PLAN_THROW, timeout=PLAN_TIMEOUT, process=cluster.procs["planner"])
        answer_s = time.monotonic() - t
        client.spin_for(1.0)  # anything streamed would be here by now (commands lead 4 ms)
        new = [s.total - m for s, m in zip(stores, marks, strict=True)]
        # Progress events while it planned are not streaming: count the others only.
        events = stores[2]
        new[2] = sum(1 for msg in events.since(marks[2])
                     if parse_event(msg).get("event") != PROGRESS_EVENT)
    finally:
        for name, value in defaults.items():
            set_param(client, PLANNER_NODE, name, value)
    assert not response.success, f"an unreachable target was accepted: {response.message}"
    answer = json.loads(response.message)
    assert "out of reach" in answer.get("error", ""), answer
    assert answer["via_error"] is not None and answer["final_error"] is not None, answer
    assert new == [0, 0, 0, 0], f"streamed after a refusal (commands, events, plans): {new}"
    return {"overrides": overrides, "mode": mode, "answer_s": round(answer_s, 2),
            "error": answer["error"], "streamed": sum(new)}


# --------------------------------------------------------------------------------------
# Faults


class NodePaused(AssertionError):
    """A node process paused long enough to spoil the trial (the plant skipped time, or
    the throw was aborted for a pause, PAUSE_REASONS, instead of the trial's fault), or
    DDS discovery left it no time: the trial measured the machine, not the logic
    (docs/reliability.md, "What the figures mean ...")."""


# Abort reasons that mean a node process paused, not a fault of the logic: the planner
# heard no joint state for its measurement timeout, the plant fell behind its clock or
# timed out waiting for commands, the planner fell behind its own command stream.
PAUSE_REASONS = ("no joint state", "the plant fell behind its clock",
                 "the plant timed out waiting for commands", "the planner fell")


def repeat_on_pause(client: RosTestClient, cluster: Cluster, trial: Callable[..., Any],
                    *args: Any, attempts: int = 5) -> Any:
    """Run ``trial(client, cluster, *args)``; on NodePaused, or a wait for the cluster that
    timed out (a fresh clone's run once waited 30 s for the arm at rest after a reset), run
    it again (at most ``attempts`` times in all), each repeat reported as a warning."""
    for attempt in range(attempts):
        try:
            return trial(client, cluster, *args)
        except (NodePaused, TimeoutError_) as paused:
            if attempt == attempts - 1:
                raise
            warnings.warn(f"trial repeated: {paused}", stacklevel=2)
            cluster.heal(client)


def no_clock_jump(jumps_before: str, status: dict[str, str]) -> None:
    """NodePaused if the plant ``status`` (diagnostics) counts a clock jump since
    ``jumps_before``: it paused for over a second during the trial."""
    if status["clock_jumps"] != jumps_before:
        raise NodePaused(f"the plant process paused for over 1 s and skipped time during "
                         f"the trial: {status}")


def wait_abort(client: RosTestClient, cluster: Cluster, throw_id: str, expected: str) -> dict:
    """The planner's end event of ``throw_id``: it must be an abort whose reason contains
    ``expected``; NodePaused when it was aborted for a pause (PAUSE_REASONS) instead."""
    event = wait_event(client, throw_id, ("aborted", "finished"), 60.0, cluster.procs["planner"])
    assert event["event"] == "aborted", f"the planner did not abort: {event}"
    if expected not in event.get("reason", ""):
        raise_if_paused(event, "for a pause, not the fault")
    assert expected in event.get("reason", ""), event
    return event


def raise_if_paused(event: dict, when: str) -> None:
    """NodePaused if the end ``event`` is an abort for a pause (PAUSE_REASONS)."""
    reason = event.get("reason", "")
    if event.get("event") == "aborted" and reason.startswith(PAUSE_REASONS):
        raise NodePaused(f"throw {event.get('throw_id')} aborted {when}: {reason}")


def ended_before_fault(client: RosTestClient, throw_id: str) -> None:
    """Raise if ``throw_id`` already ended although the trial's fault is still to come:
    NodePaused when it was aborted for a pause (PAUSE_REASONS), else AssertionError."""
    event = seen_event(client, throw_id, ("finished", "aborted"))
    if event is None:
        return
    raise_if_paused(event, "before the fault")
    if event["event"] == "finished":
        # It ran to its end while this client waited to be into it: the client was late.
        raise NodePaused(f"throw {throw_id} finished before this client got to its fault")
    raise AssertionError(f"throw {throw_id} ended before the fault: {event}")


def raise_if_fault_came_late(event: dict, fault_ns: int) -> None:
    """NodePaused if ``event`` is the throw's normal end and came before the trial's fault
    (at ``fault_ns`` [ns] on this client's clock): a starved client, not the logic."""
    if event.get("event") == "finished" and event.get("end_time", math.inf) <= fault_ns * 1e-9:
        raise NodePaused(f"throw {event.get('throw_id')} finished at {event['end_time']:.3f} s, "
                         f"before the fault at {fault_ns * 1e-9:.3f} s: the client was late")


def planner_kill_trial(client: RosTestClient, cluster: Cluster, into: float,
                       mode: str = "pressure") -> dict[str, Any]:
    """SIGKILL the planner ``into`` s into a throw: the plant must go to the safe state
    (P_ref = 0, tau_m = 0) one command timeout after the last command's time; measured in
    ticks from the time the plant's last command covers (``commands_cover_until_ns`` in its
    diagnostics) to the stamp of its safe-state diagnostics, and also from the newest command
    this client saw. The monitor must still close a record (end: timeout)."""
    for topic in (MOTOR_COMMAND, PRESSURE_COMMAND, DIAGNOSTICS):
        client.subscribe(topic)
    answer = request_throw(client, cluster, mode)
    start, throw_id = answer["start_time"], answer["throw_id"]
    jumps_before = plant_counters(client, cluster)["clock_jumps"]
    diag_mark = client.subscribe(DIAGNOSTICS).total
    wait_into_throw(client, cluster, start, into)
    client.drain()
    ended_before_fault(client, throw_id)
    assert cluster.kill("planner") == -signal.SIGKILL
    [diag] = client.wait_for_messages(
        DIAGNOSTICS, 1, 30.0, process=cluster.procs["plant"],
        predicate=lambda m: (parse_plant_status(m) or {}).get("safe_state") == "true")
    client.drain()
    start_ns = int(round(start * 1e9))
    sent = [ns_from_time(m.header.stamp) for t in (MOTOR_COMMAND, PRESSURE_COMMAND)
            for m in client.subscribe(t).items if ns_from_time(m.header.stamp) >= start_ns]
    values = parse_plant_status(diag)
    no_clock_jump(jumps_before, values)
    # Both in plant time, from the plant's own view: the tick the safe state began at, and
    # what its last command covers (its stamp, or its arrival if later). The newest command
    # this client saw may be older: what the planner had not yet delivered to this slower
    # reader died with it.
    safe_ns = int(values["safe_since_ns"])
    ticks = (safe_ns - int(values["commands_cover_until_ns"])) / PERIOD_NS
    seen_ticks = (safe_ns - max(sent)) / PERIOD_NS
    later = [ns_from_time(d.header.stamp) for d in client.subscribe(DIAGNOSTICS).since(diag_mark)]
    assert values["held_p_ref_pa"] in ("0.0", "0") and values["held_tau_m_nm"] in ("0.0", "0"), \
        values
    # One timeout after the last command, rounded up to a whole tick (command stamps are
    # float seconds: +-0.1 us).
    assert TIMEOUT_TICKS - 1e-3 <= ticks <= TIMEOUT_TICKS + 1 + 1e-3, (ticks, values)
    # The plant's view is never newer than the commands sent; a killed publisher's very last
    # sample may reach this client and not the plant (or the other way round): one tick.
    assert seen_ticks >= ticks - 1.01, (seen_ticks, ticks)
    # Venting: the measured pressure only falls from then on.
    pressures = client.wait_for_messages(PAM_PRESSURE, 10, 30.0, process=cluster.procs["plant"],
                                         predicate=lambda m: ns_from_time(m.header.stamp) > safe_ns)
    values_pa = [m.fluid_pressure for m in pressures]
    assert all(b <= a for a, b in zip(values_pa, values_pa[1:], strict=False)), values_pa
    cluster.start("planner")
    summary = wait_summary(client, cluster, throw_id)
    # No 'finished' event: closed end_margin after the horizon. (tracking.py counts such a
    # throw as complete when every sample arrived; the plant counters tell what happened.)
    assert summary["end_reason"] == "timeout" and summary["command_timeouts"] >= 1, summary
    cluster.wait_ready(client, "planner")
    return {"into_s": into, "throw_id": throw_id, "safe_ticks": round(ticks, 4),
            "safe_ms": round(ticks * PERIOD * 1e3, 1),
            "reported_after_ticks": round((ns_from_time(diag.header.stamp) - safe_ns)
                                          / PERIOD_NS, 2),
            "plant_max_tick_lag_ms": float(values["max_tick_lag_ms"]),
            "ticks_since_last_command_seen_here": round(seen_ticks, 2),
            "record": summary.get("record_path"),
            "diagnostics_after": len(later)}


# s, the planner's start_delay while a pause trial stops it before the first command: room for
# a loaded machine between the planner's answer and the client's SIGSTOP (0.2 s, the default,
# was not always enough beside CPU-burning processes).
PAUSE_START_DELAY = 1.0


def planner_pause_trial(client: RosTestClient, cluster: Cluster, into: float | None = 0.8,
                        pause: float = 0.5) -> dict[str, Any]:
    """Freeze the planner (SIGSTOP) for ``pause`` s, as a starved or swapped-out process
    would be, ``into`` s into a throw (None: as soon as it answers, before the first
    command). On waking it must abort the throw with the safe command instead of sending
    the commands it owed (the plant could only apply them late). Mid-throw the plant goes
    to the safe state after its command timeout meanwhile. The record: complete false, end
    aborted. The planner's measurement timeout is lifted meanwhile, so that its own lag
    check (``execution.max_command_lag``) is what catches the pause (mid-throw, the
    plant's timeout report may come first). Before the first command, the planner's
    ``execution.start_delay`` is lengthened to :data:`PAUSE_START_DELAY` meanwhile, so that a
    loaded client still stops it before the throw's start, and it stays stopped until
    ``pause`` s after that start."""
    for topic in (MOTOR_COMMAND, PRESSURE_COMMAND):
        client.subscribe(topic)
    set_param(client, PLANNER_NODE, "execution.measurement_timeout",
              10 * pause + PAUSE_START_DELAY)
    if into is None:
        set_param(client, PLANNER_NODE, "execution.start_delay", PAUSE_START_DELAY)
    try:
        before = plant_counters(client, cluster)
        timeouts_before = int(before["command_timeouts"])
        answer = request_throw(client, cluster, "pressure")
        start, throw_id = answer["start_time"], answer["throw_id"]
        if into is not None:
            # Counted after the request's reset: a stream an earlier trial left running
            # could time out between the first reading and the reset (a second timeout,
            # seen once from a fresh clone).
            timeouts_before = int(plant_counters(client, cluster)["command_timeouts"])
            wait_into_throw(client, cluster, start, into)
        planner = cluster.procs["planner"].proc
        assert planner is not None
        planner.send_signal(signal.SIGSTOP)
        stopped_ns = now_ns(client)
        wake_ns = (round(start * 1e9) if into is None else stopped_ns) + round(pause * 1e9)
        try:
            client.spin_for(max(0.0, (wake_ns - now_ns(client)) * 1e-9))
        finally:
            planner.send_signal(signal.SIGCONT)
            # Resumed, it may hear the plant only seconds later (on UDP its socket
            # overflowed while it was stopped, and the reliable streams wait for a
            # repair): the next request may retry a "no fresh measurement" refusal.
            cluster.started_at["planner"] = time.monotonic()
        stopped_s = (now_ns(client) - stopped_ns) * 1e-9
        event = wait_event(client, throw_id, ("aborted", "finished"), 60.0,
                           cluster.procs["planner"])
    finally:
        for name in ("execution.measurement_timeout", "execution.start_delay"):
            set_param(client, PLANNER_NODE, name, DEFAULTS.planner[name])
    raise_if_fault_came_late(event, stopped_ns)
    if into is None and stopped_ns >= start * 1e9:
        # A loaded client (beside CPU burners and more) took longer than
        # PAUSE_START_DELAY from the planner's answer to its SIGSTOP.
        raise NodePaused(f"the client stopped the planner {stopped_ns * 1e-9 - start:.3f} s "
                         "after the throw's start, not before it: the client was late")
    assert event["event"] == "aborted", f"the planner did not abort: {event}"
    counters = plant_counters(client, cluster)
    no_clock_jump(before["clock_jumps"], counters)
    plant_lag_ms = float(counters["max_tick_lag_ms"])  # since the request's reset
    if plant_lag_ms > 1e3 * DEFAULTS.plant["command_timeout"]:
        # The plant itself stood still longer than its command timeout (once in a suite run:
        # 498 ms; 7-11 ms in 12 quiet trials): it could not time out on schedule.
        raise NodePaused(f"the plant process paused {plant_lag_ms:.0f} ms during the trial, "
                         f"longer than its command timeout: {counters}")
    if into is None:
        assert event["reason"].startswith("the planner fell"), event
        assert "at step 0 " in event["reason"], event
        assert int(counters["command_timeouts"]) == timeouts_before, counters
    else:
        assert event["reason"].startswith(("the planner fell", "the plant timed out")), event
        assert int(counters["command_timeouts"]) == timeouts_before + 1, counters
    client.drain()
    # What the planner sent after it woke: only the safe command (the commands it released
    # before the stop apply at most lead_time after it).
    late = [(t.name, ns_from_time(m.header.stamp)) for t in (MOTOR_COMMAND, PRESSURE_COMMAND)
            for m in client.subscribe(t).items
            if ns_from_time(m.header.stamp) > stopped_ns + 50_000_000
            and command_value(t, m) != 0.0]
    assert not late, f"the planner sent commands it owed after waking: {late[:5]}"
    summary = wait_summary(client, cluster, throw_id)
    assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
    check_record(Path(summary["record_path"]))
    return {"into_s": into, "pause_s": pause, "stopped_s": round(stopped_s, 3),
            "throw_id": throw_id, "reason": event["reason"],
            "abort_after_stop_ms": round((event["end_time"] - stopped_ns * 1e-9) * 1e3, 1)}


def command_value(topic: Any, msg: Any) -> float:
    """P_ref [MPa] or tau_m [N m] of a command message of ``topic``."""
    if topic is PRESSURE_COMMAND:
        return parse_pressure(msg)[1]
    return parse_motor_command(msg)[1]


def plant_restart_trial(client: RosTestClient, cluster: Cluster, into: float = 1.0,
                        sig: int = signal.SIGKILL) -> dict[str, Any]:
    """Stop the plant ``into`` s into a throw (``sig``) and start a new one at once: the
    planner must notice the missing measurements, abort the throw and say why; the monitor
    must close the record as aborted with that reason."""
    answer = request_throw(client, cluster, "pressure")
    start, throw_id = answer["start_time"], answer["throw_id"]
    wait_into_throw(client, cluster, start, into)
    joints = client.subscribe(JOINT_STATES)
    client.drain()
    last_old = ns_from_time(joints.items[-1].header.stamp)
    killed_at, killed_ns = time.monotonic(), now_ns(client)
    cluster.kill("plant", sig)
    cluster.start("plant")
    try:
        event = wait_event(client, throw_id, ("aborted", "finished"), 60.0,
                           cluster.procs["planner"])
        reaction = time.monotonic() - killed_at
        raise_if_fault_came_late(event, killed_ns)
        assert event["event"] == "aborted", f"the planner did not abort: {event}"
        # Silence first, as a process restart takes seconds; a new plant would do too.
        if not any(w in event.get("reason", "") for w in ("joint state", "restarted")):
            raise_if_paused(event, "for a pause, not the restart")
        assert any(w in event.get("reason", "") for w in ("joint state", "restarted")), event
        summary = wait_summary(client, cluster, throw_id)
        assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
        assert summary.get("aborted_reason") == event["reason"], summary
        record = Path(summary["record_path"])
        check_record(record)
    finally:
        # Also after a failure: the next trial's reset must not meet a plant still starting
        # (a soak's second trial timed out on /pam_plant/reset after 20 s: heal() restarts
        # only dead nodes, and this one was alive, not yet up).
        cluster.wait_ready(client, "plant")
    [first_new] = client.wait_for_messages(
        JOINT_STATES, 1, 60.0, process=cluster.procs["plant"],
        predicate=lambda m: ns_from_time(m.header.stamp) > last_old)
    return {"into_s": into, "signal": signal.Signals(sig).name, "throw_id": throw_id,
            "abort_after_s": round(reaction, 2), "reason": event["reason"],
            "measurement_gap_s": round((ns_from_time(first_new.header.stamp) - last_old) * 1e-9, 2),
            "record": str(record)}


def plant_reset_trial(client: RosTestClient, cluster: Cluster, into: float = 1.0) -> dict[str, Any]:
    """Call ``/pam_plant/reset`` ``into`` s into a throw (the arm jumps back to the start,
    the stream of joint states never pauses): the planner must abort at once, saying why,
    and the monitor must close the record as aborted."""
    answer = request_throw(client, cluster, "pressure")
    start, throw_id = answer["start_time"], answer["throw_id"]
    wait_into_throw(client, cluster, start, into)
    response = client.call(RESET, process=cluster.procs["plant"])
    assert response.success, response.message
    reset_ns = now_ns(client)
    event = wait_abort(client, cluster, throw_id, "reset")
    summary = wait_summary(client, cluster, throw_id)
    assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
    check_record(Path(summary["record_path"]))
    return {"into_s": into, "throw_id": throw_id, "reason": event["reason"],
            "abort_after_ms": round((event["end_time"] - reset_ns * 1e-9) * 1e3, 1)}


def deviation_trial(client: RosTestClient, cluster: Cluster,
                    limit: float = 0.02) -> dict[str, Any]:
    """A plant that differs from the model (``hardware_like``) and a tight
    ``execution.abort_deviation_theta``: the planner must abort the throw once the arm is
    ``limit`` rad off the plan and vent; both parameters are put back."""
    set_param(client, PLANT_NODE, "mismatch.preset", "hardware_like")
    set_param(client, PLANNER_NODE, "execution.abort_deviation_theta", limit)
    try:
        answer = request_throw(client, cluster, "pressure")
        throw_id = answer["throw_id"]
        event = wait_abort(client, cluster, throw_id, "off the plan")
        summary = wait_summary(client, cluster, throw_id)
        assert summary["end_reason"] == "aborted" and summary["complete"] is False, summary
        # Measured before the abort: within one tick of the limit (plus the one-tick delay).
        assert summary["max_abs_error_theta_rad"] >= limit, summary
    finally:
        set_param(client, PLANNER_NODE, "execution.abort_deviation_theta",
                  DEFAULTS.planner["execution.abort_deviation_theta"])
        set_param(client, PLANT_NODE, "mismatch.preset", DEFAULTS.plant["mismatch.preset"])
    return {"throw_id": throw_id, "reason": event["reason"],
            "aborted_after_s": round(event["end_time"] - answer["start_time"], 3)}


BAG_FLUSH = 0.5  # s: how often the monitor flushes an open record's bag
MIN_RECORDED = 0.6  # s of a throw a stopped monitor must have recorded (a flush and more)


def monitor_stop_trial(client: RosTestClient, cluster: Cluster, sig: int,
                       into: float = 1.0) -> dict[str, Any]:
    """Stop the monitor with ``sig`` ``into`` s into a throw (less when the monitor heard
    of it so late that the throw would end first; NodePaused when under MIN_RECORDED).

    SIGTERM/SIGINT: the monitor exits 0 and the throw's record is finished, complete:
    false (end: stopped), its bag readable. SIGKILL: every earlier record stays byte for
    byte as it was, the current throw has no finished record (only its hidden .partial
    folder) until the restarted monitor salvages it (complete: false, end: killed). Every
    finished record passes check_record.
    """
    root = cluster.record_dir
    earlier = finished_records(root)
    before = digest(earlier)
    client.subscribe(PLAN_EVENTS)
    answer = request_throw(client, cluster, "torque")
    start, throw_id = answer["start_time"], answer["throw_id"]

    def unless_ended(predicate: Callable[[], Any]) -> Callable[[], Any]:
        def check() -> Any:
            value = predicate()
            if not value:
                ended_before_fault(client, throw_id)
            return value
        return check

    # A monitor restarted by the previous trial may hear of the throw late (discovery),
    # a loaded client may see its record late (once 0.45 s after it opened): the signal
    # comes `into` s after the record was seen open, or after the start if later, and at
    # least a bag flush before the throw's end.
    partial = client.wait_until(unless_ended(lambda: next(iter(root.glob(".*.partial")), None)),
                                30.0, "the open record's partial folder", cluster.procs["monitor"])
    seen = max(start, now_ns(client) * 1e-9)
    into = min(into, start + DEFAULTS.planner["task.horizon"] - BAG_FLUSH - seen)
    if into < MIN_RECORDED:
        raise NodePaused(f"the record of throw {throw_id} was seen open only "
                         f"{seen - start:.2f} s after its start (DDS discovery, or a slow "
                         "client): too late to stop the monitor mid-throw")
    wait_into_throw(client, cluster, seen, into)
    if sig == signal.SIGKILL:
        # Killed once part of the throw is on disk (the bag is flushed every 0.5 s), not in
        # the instant the folder appears (then only an empty, nameless record is salvaged).
        client.wait_until(unless_ended(lambda: flushed_messages(partial) > 0), 30.0,
                          "the partial bag flushed", cluster.procs["monitor"])
    client.drain()
    ended_before_fault(client, throw_id)
    code = cluster.kill("monitor", sig)
    out: dict[str, Any] = {"signal": signal.Signals(sig).name, "throw_id": throw_id,
                           "exit": code, "into_s": round(into, 3)}
    if sig == signal.SIGKILL:
        assert code == -signal.SIGKILL
        assert records_of(root, throw_id) == [], "a killed monitor left a finished record"
        assert partial.exists()
    else:
        assert code == 0, cluster.procs["monitor"].log_tail()
        [record] = records_of(root, throw_id)
        summary = check_record(record)
        assert summary["complete"] is False and summary["end_reason"] == "stopped", summary
        assert summary["samples"] >= into / PERIOD * 0.9, summary
        out["bag_messages"] = summary["_bag_messages"]
    assert not list(root.glob(".*.partial")) or sig == signal.SIGKILL
    assert digest(earlier) == before, "an earlier record changed"
    # Restart once the throw is over: a monitor started mid-throw would also open the
    # throw again from the replayed (transient-local) started event.
    wait_event(client, throw_id, ("finished", "aborted"), 60.0, cluster.procs["planner"])
    cluster.start("monitor")
    cluster.wait_ready(client, "monitor")
    # The planner's events reach it too (they replay this throw's): the next trial's
    # throw is then heard at its start.
    cluster.wait_monitor_hears(client, HEARING_PLANNER)
    if sig == signal.SIGKILL:
        client.wait_until(lambda: not partial.exists(), 60.0, "the partial record salvaged")
        [record] = records_of(root, throw_id)
        summary = check_record(record)
        assert summary["complete"] is False and summary["end_reason"] == "killed", summary
        out["recovered_messages"] = summary["recovered_messages"]
    for path in finished_records(root):
        check_record(path, decode=False)
    out["records"] = len(finished_records(root))
    return out


def unusable_record_dir(client: RosTestClient, cluster: Cluster, how: str,
                        folder: Path) -> dict[str, Any]:
    """Throw while the record folder cannot take the record: ``how`` = "not a folder" (a
    regular file where the folder should be), "file size limit" (RLIMIT_FSIZE of the
    monitor: writes fail with EFBIG, as on a full disk) or "full disk" (``folder`` is a
    tiny file system). The monitor must report it (summary: record_path null,
    record_error) and still track: tracking/error published, summary figures computed."""
    monitor = cluster.procs["monitor"]
    original = client.get_parameters(MONITOR_NODE, ["record_dir"])["record_dir"]
    limit = None
    if how == "not a folder":
        blocker = folder / "blocker"
        blocker.parent.mkdir(parents=True, exist_ok=True)
        blocker.write_text("a file where the record folder should be")
        target, needle = blocker / "runs", "Not a directory"
    elif how == "file size limit":
        pid = monitor.proc.pid
        limit = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        # Above the monitor's log (which it writes too), below one record's bag (~150 kB).
        size = monitor.log_path.stat().st_size + 48 * 1024
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, limit[1]))
        target, needle = folder / "runs", "File too large"
    elif how == "full disk":
        target, needle = folder, "No space left"
    else:
        raise ValueError(how)
    set_param(client, MONITOR_NODE, "record_dir", str(target))
    errors = client.subscribe(TRACKING_ERROR)
    try:
        answer = request_throw(client, cluster, "pressure")
        mark = errors.total
        summary = wait_summary(client, cluster, answer["throw_id"])
        tracked = errors.total - mark
    finally:
        if limit is not None and monitor.running:
            resource.prlimit(monitor.proc.pid, resource.RLIMIT_FSIZE, limit)
        set_param(client, MONITOR_NODE, "record_dir", original)
    assert monitor.running, monitor.log_tail()
    assert summary["record_path"] is None, summary
    assert needle in (summary.get("record_error") or ""), summary
    if summary.get("end_reason") == "aborted":  # tracking cut short by a paused node?
        raise_if_paused({"event": "aborted", "throw_id": answer["throw_id"],
                         "reason": summary.get("aborted_reason") or ""}, "for a pause")
    # What this trial is about is the record folder; a few samples a just-restarted monitor
    # did not get (a fresh clone's run once: 30 of 751, 2 s after the monitor-SIGKILL
    # trial's restart) are reported as such, and are the delivery trials' business.
    assert summary["samples"] >= 700, summary
    assert summary["complete"] is True or \
        (summary.get("incomplete_reason") or "").endswith("samples missing"), summary
    assert summary["mean_abs_error_theta_rad"] is not None, summary
    if Path(target).is_dir():
        left = [p for p in Path(target).iterdir()]
        assert not left, f"the failed record left {left}"
    return {"how": how, "throw_id": answer["throw_id"], "record_error": summary["record_error"],
            "tracking_errors_after_answer": tracked, "samples": summary["samples"],
            "mean_abs_error_theta_mrad": round(summary["mean_abs_error_theta_rad"] * 1e3, 4)}


# --------------------------------------------------------------------------------------
# Load


def service_spam(client: RosTestClient, cluster: Cluster, callers: int = 50,
                 timeout: float = 10.0) -> dict[str, Any]:
    """``callers`` separate clients call ``~/plan_throw`` at once, the arm at rest.

    Returns the answers: how many succeeded (exactly one may run), were refused as busy,
    or were never answered (``timeout`` s after the last answer); then waits for the one
    throw's record and checks that the planner answers again (refusing at once: the arm is
    not at rest).
    Each client keeps 100 answers: all clients of one process read every answer on the
    service's reply topic, and rmw drops a client's own answer from a shallower queue.
    """
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    proxies = [client.node.create_client(PLAN_THROW.type, PLAN_THROW.full_name, qos_profile=qos)
               for _ in range(callers)]
    try:
        client.wait_until(lambda: all(p.service_is_ready() for p in proxies), 60.0,
                          "every spam client matched")
        reset(client, cluster)
        futures = [p.call_async(PLAN_THROW.type.Request()) for p in proxies]
        t = time.monotonic()
        progress = {"count": 0, "at": t}

        def settled() -> bool:
            # Every call answered; or, once the throw's own answer (it comes after planning)
            # is in, ``timeout`` s without a new answer: the rest were dropped.
            count = sum(f.done() for f in futures)
            if count > progress["count"]:
                progress.update(count=count, at=time.monotonic())
            ran = any(f.done() and f.result().success for f in futures)
            return count == len(futures) or (ran and time.monotonic() - progress["at"] > timeout)

        try:
            client.wait_until(settled, PLAN_TIMEOUT, "the answers", cluster.procs["planner"])
        except TimeoutError_:
            pass
        answered_s = progress["at"] - t
        answers = [f.result() for f in futures if f.done()]
        for proxy, future in zip(proxies, futures, strict=True):
            if not future.done():
                proxy.remove_pending_request(future)
    finally:
        for proxy in proxies:
            client.node.destroy_client(proxy)
    ok = [a for a in answers if a.success]
    busy = [a for a in answers if not a.success and a.message.startswith("busy")]
    other = [a.message for a in answers if not a.success and not a.message.startswith("busy")]
    figures = {"callers": callers, "answered": len(answers), "unanswered": callers - len(answers),
               "succeeded": len(ok), "busy": len(busy), "other_refusals": other[:3],
               "answered_within_s": round(answered_s, 2),
               "busy_message": busy[0].message if busy else None}
    if len(ok) == 1:
        throw_id = json.loads(ok[0].message)["throw_id"]
        end = wait_event(client, throw_id, ("finished", "aborted"), 60.0,
                         cluster.procs["planner"])
        figures["throw_end"] = end["event"]
        # Not deadlocked: a new request is answered, refused at once since the arm is still
        # moving at the end of the throw (theta_dot = -2 rad/s at the final target).
        again = client.call(PLAN_THROW, timeout=60.0, process=cluster.procs["planner"])
        figures["after"] = again.message[:100]
        figures["answers_after"] = not again.success and "reset" in again.message
        summary = wait_summary(client, cluster, throw_id)
        figures["record"] = summary.get("record_path")
        figures["record_complete"] = summary.get("complete")
    return figures


def endurance(client: RosTestClient, cluster: Cluster, throws: int,
              progress: Any = None) -> dict[str, Any]:
    """``throws`` consecutive throws, alternating the cost modes: every one must leave a
    complete, readable record. RSS of every node at the start, after the first two throws
    (numba and matplotlib loaded) and at the end; planning time of every throw."""
    rss_start = {name: cluster.rss_kb(name) for name in MODULES}
    rss_warm: dict[str, int] = {}
    trend: list[dict[str, int]] = []  # RSS after every 10th throw
    ids, solve, failures = [], [], []
    t0 = time.monotonic()
    for k in range(throws):
        mode = ("pressure", "torque")[k % 2]
        try:
            answer = request_throw(client, cluster, mode)
            ids.append(answer["throw_id"])
            solve.append(answer["solve_time_s"])
            summary = wait_summary(client, cluster, answer["throw_id"])
            if not (summary.get("record_path") and summary["complete"]):
                failures.append(f"throw {k} ({mode}): {summary.get('incomplete_reason')} "
                                f"{summary.get('record_error')}")
        except AssertionError as err:
            failures.append(f"throw {k} ({mode}): {err}")
            cluster.heal(client)
        if k == 1:
            rss_warm = {name: cluster.rss_kb(name) for name in MODULES}
        if (k + 1) % 10 == 0:
            trend.append({name: cluster.rss_kb(name) for name in MODULES})
        if progress is not None:
            progress(k + 1, throws, failures)
    rss_end = {name: cluster.rss_kb(name) for name in MODULES}
    found = {i: records_of(cluster.record_dir, i) for i in ids}
    lost = [i for i, paths in found.items() if len(paths) != 1]
    for paths in found.values():
        for path in paths:
            try:
                check_record(path, decode=False)
            except AssertionError as err:
                failures.append(f"corrupt record: {err}")
    return {"throws": throws, "answered": len(ids), "records": sum(map(len, found.values())),
            # A request refused (or unanswered) is a failure above, not a record lost: only
            # a throw the planner accepted owes a record.
            "lost": len(lost), "failures": failures,
            "rss_kb_start": rss_start, "rss_kb_warm": rss_warm, "rss_kb_end": rss_end,
            "rss_kb_every_10": trend,
            "solve_s_first": solve[:2], "solve_s_last": solve[-2:],
            "solve_s_max": max(solve, default=None),
            "minutes": round((time.monotonic() - t0) / 60, 1)}

