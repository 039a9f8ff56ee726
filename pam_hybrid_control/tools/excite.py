"""``pam-hybrid excite``: stream a designed excitation to the plant, recorded as a throw.

The excitation (:mod:`pam_hybrid_control.identification.excitation`: valve steps
below the muscle's threshold, motor torque steps, short muscle pulses, checked safe
in simulation) is designed for the current model (``--params`` and
``--planner-params``), then sent through the same stamped command path as a plan:
the arm is reset, the commands apply from a tick of the plant's grid on, each sent
ahead of its time, and the stream ends with the safe command. To the monitor it is a
throw: a ``started`` event (mode ``excite``), ``plan/reference`` and ``plan/pam``
holding what the model predicts, then ``finished``; its record folder is then input
for ``pam-hybrid identify``. The planner need not run (it must not be throwing).

The stream stops early, vents the muscle and zeroes the motor (an ``aborted``
event) if the joint states stop or the arm leaves the predicted path by more than
the planner's ``execution.abort_deviation_theta``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.execution.controller import SAFE_COMMAND, CommandStream
from pam_hybrid_control.execution.request import RequestRules, throw_id
from pam_hybrid_control.identification.excitation import (
    Excitation,
    ExcitationDesign,
    design_excitation,
)
from pam_hybrid_control.identification.planner_file import with_planner_overlays
from pam_hybrid_control.identification.simulate import Integration
from pam_hybrid_control.model.arm import (
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    arm_model_from_params,
    pam_torque_series,
    plant_force_law,
)
from pam_hybrid_msgs_py.wire import to_json

MODE = "excite"  # the started event's mode: the record folder's name ends in it
# Commands go this far ahead of their time: there is no feedback to keep fresh, so a
# longer lead only protects the stream from the client's own stalls (the plant times out
# a command timeout after the newest stamp). 75 commands per topic: inside the depth
# (100) of the plant's command queues.
LEAD = 0.3  # s
START_DELAY = 0.5  # s, from the reset to the first command
JOINT_STATES_NAME = "joint_states"  # named in a start refusal (the excitation checks none)
MEASUREMENT_DEPTH = 1000  # joint states taken at most before a look at the arm


@dataclass
class ExciteConfig:
    """What ``pam-hybrid excite`` does."""

    design: ExcitationDesign = field(default_factory=ExcitationDesign)
    params_file: str | None = None
    planner_params: tuple[str, ...] = ()
    timeout: float = 60.0  # s, for the nodes and for the monitor's record
    ros_args: tuple[str, ...] = ()
    retries: int = 2  # repeats of an excitation whose record is not usable


class ExcitationStream:
    """Publishes one excitation as a throw through ``client`` (a ThrowClient, whose joint
    states it watches)."""

    def __init__(self, client: Any, excitation: Excitation, arm: Any, period: float,
                 abort_deviation: float) -> None:
        from pam_hybrid_msgs_py import (
            MOTOR_COMMAND,
            PLAN_EVENTS,
            PLAN_PAM,
            PLAN_REFERENCE,
            PRESSURE_COMMAND,
        )

        node = client.node
        self.client, self.excitation, self.arm, self.period = client, excitation, arm, period
        self.abort_deviation = abort_deviation
        self._pressure = PRESSURE_COMMAND.publisher(node)
        self._motor = MOTOR_COMMAND.publisher(node)
        self._reference = PLAN_REFERENCE.publisher(node)
        self._pam = PLAN_PAM.publisher(node)
        self._events = PLAN_EVENTS.publisher(node)

    def publish_plan(self, excitation_id: str, start: float) -> None:
        """plan/reference, plan/pam (the model's prediction) and the started event."""
        from pam_hybrid_msgs_py import (
            JOINT_NAME,
            PAM_CHANNELS,
            event_msg,
            pa_from_mpa,
            trajectory_msg,
        )

        ex, dt = self.excitation, self.period
        x, n = ex.predicted, ex.horizon
        tau_m = np.append(ex.commands[:, TAU_MOTOR], SAFE_COMMAND[1])
        p_ref = np.append(ex.commands[:, P_REF], SAFE_COMMAND[0])
        self._reference.publish(trajectory_msg(
            start, dt, [JOINT_NAME], x[:, THETA:THETA + 1], x[:, THETA_DOT:THETA_DOT + 1],
            tau_m[:, None]))
        tau_p = pam_torque_series(x[:, PRESSURE].copy(), x[:, THETA].copy(), self.arm,
                                  plant_force_law(self.arm))
        channels = np.column_stack([pa_from_mpa(x[:, PRESSURE]), pa_from_mpa(p_ref), tau_p])
        self._pam.publish(trajectory_msg(start, dt, PAM_CHANNELS, channels))
        via = n // 2
        self._events.publish(event_msg({
            "event": "started", "throw_id": excitation_id, "mode": MODE,
            "execution": "feedforward",
            "start_time": start, "period": dt, "horizon": n, "via_index": via,
            # No task: the "targets" are the prediction's own states, so the record's
            # via/final errors are the model's prediction errors there.
            "targets": {"via": {"theta": float(x[via, THETA]),
                                "theta_dot": float(x[via, THETA_DOT])},
                        "final": {"theta": float(x[n, THETA]),
                                  "theta_dot": float(x[n, THETA_DOT])}},
            "plan": {"mode": MODE, "excitation": {
                "torque_amplitude_Nm": ex.torque_amplitude, "pulse_excess_MPa": ex.pulse_excess,
                "predicted_theta_range_rad": list(ex.worst_theta)}},
        }))

    def send(self, stamp: float, p_ref: float, tau_m: float) -> None:
        from pam_hybrid_msgs_py import motor_command_msg, pressure_msg

        self._pressure.publish(pressure_msg(stamp, p_ref))
        self._motor.publish(motor_command_msg(stamp, tau_m))

    def problem(self, stream: CommandStream, now: float, measurement_timeout: float) -> str:
        """Why the excitation must stop now, or "" (judged on every joint state delivered
        so far, not only on those the executor got to)."""
        client = self.client
        client.take_joint_states(MEASUREMENT_DEPTH)
        if now > stream.start and \
                time.monotonic() - client.newest_joint_received > measurement_timeout:
            return "no joint state (plant lost?)"
        k = int(round((client.newest_joint_ns * 1e-9 - stream.start) / self.period))
        if 0 <= k <= self.excitation.horizon and self.abort_deviation > 0:
            error = client.newest_theta - float(self.excitation.predicted[k, THETA])
            if not abs(error) <= self.abort_deviation:
                return (f"measured angle {client.newest_theta:+.3f} rad is {error:+.3f} rad off "
                        f"the prediction at step {k}")
        return ""

    def finish(self, excitation_id: str, event: str, reason: str, now: float) -> None:
        from pam_hybrid_msgs_py import event_msg

        body = {"event": event, "throw_id": excitation_id, "end_time": now}
        if reason:
            body["reason"] = reason
        self._events.publish(event_msg(body))


def stream_excitation(client: Any, excitation: Excitation, period: float, values: dict,
                      arm: Any) -> tuple[str, str]:
    """Reset the arm, publish the excitation's plan and stream its commands; returns
    (throw id, "" or why it was aborted). ``values``: the planner's parameters and the
    shared ones (flat dotted names)."""
    streamer = ExcitationStream(client, excitation, arm, period,
                                values["execution.abort_deviation_theta"])
    # The planner's start rule (on the plant's tick grid), with the excitation's lead.
    rules = replace(RequestRules.from_values(values, JOINT_STATES_NAME, "reset"),
                    start_delay=START_DELAY, lead_time=LEAD)
    client.reset_arm()
    excitation_id = throw_id(datetime.now(UTC), MODE)
    start = rules.start_time(client.newest_joint_ns, client.node.get_clock().now().nanoseconds,
                             period)
    streamer.publish_plan(excitation_id, start)
    stream = CommandStream(excitation.horizon, start, period, LEAD,
                           lambda k: tuple(excitation.commands[k]))
    now = client.node.get_clock().now().nanoseconds * 1e-9
    reason = ""
    while not stream.done:
        reason = streamer.problem(stream, now, values["execution.measurement_timeout"])
        if reason:
            streamer.send(now, *SAFE_COMMAND)
            break
        for command in stream.due(now):
            streamer.send(command.stamp, command.p_ref, command.tau_m)
        client.spin_once(period / 2)
        now = client.node.get_clock().now().nanoseconds * 1e-9
    # The monitor closes a throw at its 'finished' event: send it once the horizon is over.
    while now < stream.end_time and not reason:
        client.spin_once(period)
        now = client.node.get_clock().now().nanoseconds * 1e-9
    streamer.finish(excitation_id, "aborted" if reason else "finished", reason, now)
    return excitation_id, reason


def _wait_for_services(client: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for service in (client.reset, client.last_summary):
        while not service.wait_for_service(timeout_sec=0.5):
            if time.monotonic() > deadline:
                raise TimeoutError(f"service {client.service_name(service)} not found within "
                                   f"{timeout:g} s; are the plant and the monitor running?")


def usable(summary: dict[str, Any]) -> bool:
    """A record identification can use: complete, and the plant applied every command at
    its stamp (no late commands, clock jumps or timeouts: ``timing`` not degraded)."""
    return bool(summary.get("complete")) and summary.get("timing") != "degraded"


def run_excite(config: ExciteConfig, as_json: bool = False) -> int:
    """``pam-hybrid excite``: design, stream, wait for the monitor's record; repeat (up to
    ``config.retries`` times) while the record is not usable (:func:`usable`: on a loaded
    machine the stream can fall behind); print its summary (or JSON). 0 for a usable
    record, 1 otherwise (aborted, degraded, a node missing). Raises ValueError /
    ExcitationError / ParameterError for bad input."""
    from pam_hybrid_control.tools.client import ThrowClient, init_ros

    params = with_planner_overlays(load_params(config.params_file), config.planner_params)
    arm = arm_model_from_params(params.model_dict())
    integration = Integration.from_params(params)
    x0 = np.array([params.model["start.theta"], params.model["start.theta_dot"],
                   params.model["start.pressure_mpa"]])
    excitation = design_excitation(arm, integration, x0, config.design)
    print(f"excite: {excitation.horizon * integration.period:.2f} s, motor up to "
          f"{excitation.torque_amplitude:.2f} N m, {config.design.pulses} muscle pulse(s) "
          f"{excitation.pulse_excess * 1e3:.1f} kPa over the threshold; predicted angle "
          f"{excitation.worst_theta[0]:+.2f} .. {excitation.worst_theta[1]:+.2f} rad over the "
          "perturbed models", file=sys.stderr, flush=True)
    init_ros(config.ros_args)
    client = ThrowClient()
    try:
        _wait_for_services(client, config.timeout)
        for attempt in range(config.retries + 1):
            excitation_id, aborted = stream_excitation(client, excitation, integration.period,
                                                       {**params.model, **params.planner}, arm)
            summary = client.wait_for_summary(excitation_id, config.timeout)
            if usable(summary) or attempt == config.retries:
                break
            why = aborted or summary.get("incomplete_reason") or \
                f"timing degraded: {summary.get('timing_issues')}"
            print(f"excite: record not usable ({why}); again", file=sys.stderr, flush=True)
    except (TimeoutError, RuntimeError) as err:
        print(f"pam-hybrid excite: error: {err}", file=sys.stderr)
        return 1
    finally:
        client.close()
    if as_json:
        print(to_json(summary))
    else:
        mean = summary.get("mean_abs_error_theta_rad")
        state = "usable" if usable(summary) else \
            "INCOMPLETE" if not summary.get("complete") else "DEGRADED timing"
        print(f"excitation {excitation_id}: {state}"
              + (f" (aborted: {aborted})" if aborted else "")
              + ("" if mean is None else f"; the model predicted it to a mean |e_theta| of "
                 f"{mean * 1e3:.2f} mrad")
              + f"\nrecord: {summary.get('record_path')}")
    return 0 if usable(summary) else 1
