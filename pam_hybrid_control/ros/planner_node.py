"""``pam_planner``: plans a throw on request and streams it to the plant at 250 Hz.

Service ``~/plan_throw`` (std_srvs/Trigger): checks that the arm rests at the
start state, plans with the current parameters (pure library:
:func:`pam_hybrid_control.throw.cold_start.plan_throw`), publishes the plan, then
streams time-stamped P_ref and tau_m commands from the plan's start time and
ends with the safe command. The answer's message is one JSON object.
"""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.task import Future

from pam_hybrid_control.config import params as P
from pam_hybrid_control.execution.controller import (
    SAFE_COMMAND,
    CommandStream,
    Controller,
    ExecutionConfig,
    deviation_problem,
    lag_problem,
    plant_change,
)
from pam_hybrid_control.model.arm import P_REF, PRESSURE, TAU_MOTOR, THETA, THETA_DOT
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_control.ros.parameters import declare_node_parameters
from pam_hybrid_control.ros.queue import take_delivered
from pam_hybrid_control.ros.runtime import run_node
from pam_hybrid_control.throw.cold_start import Plan, plan_throw
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_CHANNELS,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PLAN_THROW,
    PLANNER_NODE,
    PRESSURE_COMMAND,
    SERVICE_QOS,
    MessageError,
    event_msg,
    from_time,
    motor_command_msg,
    ns_from_time,
    pa_from_mpa,
    parse_joint_state,
    parse_plant_status,
    parse_pressure,
    pressure_msg,
    trajectory_msg,
)

# How long a first request waits for the first joint state: services can be discovered
# before the planner's subscription has matched the plant's publisher.
DISCOVERY_TIMEOUT = 5.0  # s
# Bound on the measurements taken per topic before a stream tick judges them.
MEASUREMENT_DEPTH = 1000


@dataclass
class Measurement:
    """The latest measured state and when it arrived (monotonic clock)."""

    theta: float = float("nan")
    theta_dot: float = float("nan")
    pressure: float = float("nan")  # MPa
    joint_stamp_ns: int = 0  # the plant's time of the latest joint state
    pressure_stamp_ns: int = 0  # ... and of the latest pressure
    joint_received: float = -np.inf
    pressure_received: float = -np.inf

    def stamped_since(self, since_ns: int) -> bool:
        """Both the joint state and the pressure are stamped at or after ``since_ns``."""
        return min(self.joint_stamp_ns, self.pressure_stamp_ns) >= since_ns


class PlannerNode(Node):
    """Thin wiring of the planner library to ROS (see module doc)."""

    NODE_NAME = PLANNER_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(PLANNER_NODE, **kwargs)
        self.store = declare_node_parameters(self, P.PLANNER_NODE)
        self._busy_lock = threading.Lock()
        self._busy = ""  # "" | "planning" | "executing"
        self._measured = Measurement()
        self._fresh = threading.Event()  # set by every joint state and pressure
        self._stream: CommandStream | None = None
        self._controller: Controller | None = None
        self._cache: tuple[str, Plan] | None = None  # (what it was planned for, the plan)
        self._throw_id = ""
        self._stream_timer = None
        self._plant_status: dict[str, str] | None = None  # the plant's latest diagnostics
        self._plant_problem = ""  # a change of the plant that ends the running throw
        # Planning takes seconds: it runs here, off the executor's thread, so that
        # measurements, parameters and refusals of a second request go on meanwhile.
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planning")
        self._measurement_subs = [
            self.create_subscription(JOINT_STATES.type, JOINT_STATES.name,
                                     self._on_joint_state, JOINT_STATES.qos),
            self.create_subscription(PAM_PRESSURE.type, PAM_PRESSURE.name, self._on_pressure,
                                     PAM_PRESSURE.qos),
            self.create_subscription(DIAGNOSTICS.type, DIAGNOSTICS.name, self._on_plant_status,
                                     DIAGNOSTICS.qos)]
        self._pub_pressure = self.create_publisher(PRESSURE_COMMAND.type, PRESSURE_COMMAND.name,
                                                   PRESSURE_COMMAND.qos)
        self._pub_motor = self.create_publisher(MOTOR_COMMAND.type, MOTOR_COMMAND.name,
                                                MOTOR_COMMAND.qos)
        self._pub_reference = self.create_publisher(PLAN_REFERENCE.type, PLAN_REFERENCE.name,
                                                    PLAN_REFERENCE.qos)
        self._pub_pam = self.create_publisher(PLAN_PAM.type, PLAN_PAM.name, PLAN_PAM.qos)
        self._pub_events = self.create_publisher(PLAN_EVENTS.type, PLAN_EVENTS.name,
                                                 PLAN_EVENTS.qos)
        # Reentrant: while a request awaits its plan, the node's default (mutually
        # exclusive) group stays free for measurements, timers, and a second request.
        self.create_service(PLAN_THROW.type, PLAN_THROW.name, self._on_plan_throw,
                            qos_profile=SERVICE_QOS, callback_group=ReentrantCallbackGroup())
        self.get_logger().info(f"ready: call {PLAN_THROW.full_name} "
                               f"(mode {self.store.get('task.mode')})")

    # -- measurements -------------------------------------------------------

    def _on_joint_state(self, msg: Any) -> None:
        try:
            _, theta, theta_dot = parse_joint_state(msg)
        except MessageError:
            return
        m = self._measured
        m.theta, m.theta_dot, m.joint_received = theta, theta_dot, time.monotonic()
        m.joint_stamp_ns = ns_from_time(msg.header.stamp)
        self._fresh.set()

    def _on_pressure(self, msg: Any) -> None:
        _, pressure = parse_pressure(msg)
        m = self._measured
        m.pressure, m.pressure_received = pressure, time.monotonic()
        m.pressure_stamp_ns = ns_from_time(msg.header.stamp)
        self._fresh.set()

    def _on_plant_status(self, msg: Any) -> None:
        """A restart, reset, clock jump or command timeout of the plant stamped after the
        throw's start ends the throw (on the next stream tick); earlier ones are the past."""
        status = parse_plant_status(msg)
        if status is None:
            return
        previous, self._plant_status = self._plant_status, status
        stream = self._stream
        if stream is not None and previous is not None and \
                from_time(msg.header.stamp) >= stream.start - 1e-9:
            self._plant_problem = self._plant_problem or plant_change(previous, status)

    def _start_state_problem(self) -> str:
        """Why the arm is not ready for a throw, or "" if it is."""
        v, m, now = self.store.values, self._measured, time.monotonic()
        timeout = v["execution.measurement_timeout"]
        age = now - min(m.joint_received, m.pressure_received)
        if age > timeout:
            return (f"no fresh measurement of the arm ({JOINT_STATES.name}, {PAM_PRESSURE.name}) "
                    f"for {age:.3g} s (allowed {timeout:g} s): is the plant running?")
        errors = {"theta": (m.theta - v["start.theta"], v["execution.start_tolerance_theta"]),
                  "theta_dot": (m.theta_dot - v["start.theta_dot"],
                                v["execution.start_tolerance_theta_dot"]),
                  "pressure": (m.pressure - v["start.pressure_mpa"],
                               v["execution.start_tolerance_pressure_mpa"])}
        for name, (error, tolerance) in errors.items():
            if not abs(error) <= tolerance:
                return (f"arm is not at the start state ({name} off by {error:+.4g}, allowed "
                        f"{tolerance:g}); call /pam_plant/reset")
        return ""

    # -- the service ----------------------------------------------------------

    async def _on_plan_throw(self, request: Any, response: Any) -> Any:
        with self._busy_lock:
            if self._busy:
                response.success = False
                response.message = f"busy: a throw is {self._busy}; try again when it ends"
                return response
            self._busy = "planning"
        try:
            ok, message = await self._plan_and_start()
        except Exception as err:  # never leave the node busy on a bug
            self.get_logger().error(f"planning failed: {err!r}")
            ok, message = False, f"planning failed: {err}"
        if not ok:
            with self._busy_lock:
                self._busy = ""
        response.success, response.message = ok, message
        return response

    async def _in_worker(self, function: Any, *args: Any) -> Any:
        """Run ``function(*args)`` in the planning thread; the executor goes on."""
        done = Future(executor=self.executor)
        done.add_done_callback(lambda _: None)  # completing it then wakes the executor
        job = self._worker.submit(function, *args)
        job.add_done_callback(done.set_result)
        return (await done).result()

    async def _fresh_measurement(self) -> None:
        """Wait (off the executor) for a joint state and a pressure stamped after this
        call, so that a reset just before the request is seen (a sample still in flight
        is not)."""
        since_ns = self.get_clock().now().nanoseconds
        timeout = self.store.get("execution.measurement_timeout")
        if not self._measured.stamped_since(1):  # not heard both yet
            timeout = max(timeout, DISCOVERY_TIMEOUT)  # the plant may just be discovered
        await self._in_worker(self._wait_for_stamp, since_ns, timeout)

    def _wait_for_stamp(self, since_ns: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self._measured.stamped_since(since_ns):
            self._fresh.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._fresh.wait(remaining):
                return False
        return True

    async def _plan_and_start(self) -> tuple[bool, str]:
        await self._fresh_measurement()
        problem = self._start_state_problem()
        if problem:
            return False, problem
        params = self.store.as_params()
        mode = params.planner["task.mode"]
        self.get_logger().info(f"planning a {mode}-mode throw ...")
        last_log = [time.monotonic()]

        def progress(stage: str, iteration: int, cost: float) -> None:
            if time.monotonic() - last_log[0] > 2.0:
                last_log[0] = time.monotonic()
                self.get_logger().info(f"  {stage}: iteration {iteration}, J = {cost:.4f}")

        key = _plan_key(params)
        cached = self._cache is not None and self._cache[0] == key
        if cached:
            plan = self._cache[1]
            self.get_logger().info("parameters unchanged since the last plan: reusing it")
        else:
            plan = await self._in_worker(plan_throw, params, mode, progress)
        summary = plan.summary()
        refusal = self._refusal(plan, summary)
        if refusal:
            self.get_logger().warning(f"plan refused, nothing streamed: {refusal}")
            return False, json.dumps({"error": refusal, **_brief(summary)})
        self._cache = (key, plan)
        await self._fresh_measurement()
        problem = self._start_state_problem()  # the arm may have moved while we planned
        if problem:
            return False, problem
        start = self._start_time(plan.period)
        throw_id = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")[:-4] + "Z_" + mode
        execution = ExecutionConfig.from_values(self.store.values)
        self._publish_plan(plan, start, throw_id, summary, execution.mode)
        self._begin_stream(plan, start, throw_id, execution)
        self.get_logger().info(f"throw {throw_id}: J = {plan.solution.cost:.4f}, "
                               f"{execution.mode}, streaming from t = {start:.3f}")
        return True, json.dumps({**_brief(summary), "throw_id": throw_id, "start_time": start,
                                 "execution": execution.mode, "cached": cached})

    def _start_time(self, period: float) -> float:
        """The first command's time [s]: at least start_delay (and the lead time) from
        now, on the plant's tick grid (its joint-state stamps), so that command k
        applies exactly at a tick instead of up to one period late."""
        delay = max(self.store.get("execution.start_delay"), self.store.get("execution.lead_time"))
        period_ns = int(round(period * 1e9))
        grid_ns = self._measured.joint_stamp_ns
        earliest_ns = self.get_clock().now().nanoseconds + int(delay * 1e9)
        ticks = max(0, -(-(earliest_ns - grid_ns) // period_ns))  # ceiling division
        return (grid_ns + ticks * period_ns) * 1e-9

    def _refusal(self, plan: Plan, summary: dict[str, Any]) -> str:
        if not np.isfinite(plan.solution.cost) or plan.solution.status == "failed":
            return f"solver failed: {plan.solution.reason}"
        v = self.store.values
        for when in ("via_error", "final_error"):
            e = summary[when]
            if abs(e["theta"]) > v["task.tolerance_theta"] or \
                    abs(e["theta_dot"]) > v["task.tolerance_theta_dot"]:
                return (f"the targets are out of reach: the best plan found misses the "
                        f"{when.split('_')[0]} target by {e['theta']:+.4f} rad, "
                        f"{e['theta_dot']:+.4f} rad/s (J = {plan.solution.cost:.3f})")
        return ""

    # -- publishing and streaming ---------------------------------------------

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _publish_plan(self, plan: Plan, start: float, throw_id: str,
                      summary: dict[str, Any], execution: str) -> None:
        dt, x = plan.period, plan.x
        tau_m = np.append(plan.u[:, TAU_MOTOR], SAFE_COMMAND[1])
        p_ref = np.append(plan.u[:, P_REF], SAFE_COMMAND[0])
        self._pub_reference.publish(trajectory_msg(
            start, dt, [JOINT_NAME], x[:, THETA:THETA + 1], x[:, THETA_DOT:THETA_DOT + 1],
            tau_m[:, None]))
        channels = np.column_stack([pa_from_mpa(x[:, PRESSURE]), pa_from_mpa(p_ref),
                                    plan.pam_torque()])
        self._pub_pam.publish(trajectory_msg(start, dt, PAM_CHANNELS, channels))
        c = plan.spec.data.cost
        self._pub_events.publish(event_msg({
            "event": "started", "throw_id": throw_id, "mode": plan.mode,
            "execution": execution, "start_time": start, "period": dt,
            "horizon": plan.horizon, "via_index": c.via_index,
            "targets": {"via": {"theta": c.via_theta, "theta_dot": c.via_theta_dot},
                        "final": {"theta": c.final_theta, "theta_dot": c.final_theta_dot}},
            "plan": _brief(summary),
        }))

    def _begin_stream(self, plan: Plan, start: float, throw_id: str,
                      execution: ExecutionConfig) -> None:
        data, v = plan.spec.data, self.store.values
        gains = plan.gains
        if v["execution.feedback_gains"] == "tracking":
            gains = plan.tracking_gains(v["execution.tracking.w_theta"],
                                        v["execution.tracking.w_theta_dot"],
                                        v["execution.tracking.w_valve"],
                                        v["execution.tracking.w_motor"])
        controller = Controller(
            x_plan=plan.x, u_plan=plan.u, gains=gains, u_min=plan.spec.u_min,
            u_max=plan.spec.u_max, period=plan.period, config=execution,
            step=lambda x, u: rk4_step(x, u, data.dt, data.arm, data.force))
        with self._busy_lock:
            self._plant_problem = ""
            self._controller = controller
            self._stream = CommandStream(plan.horizon, start, plan.period,
                                         self.store.get("execution.lead_time"),
                                         lambda k: controller.command(k, self._measured_step()))
            self._throw_id = throw_id
            self._busy = "executing"
        self._stream_timer = self.create_timer(plan.period, self._on_stream_tick)

    def _measured_step(self) -> tuple[int, np.ndarray] | None:
        """The latest measured state and its step index in the running throw."""
        m, stream = self._measured, self._stream
        if stream is None or m.joint_stamp_ns == 0:
            return None
        j = int(round((m.joint_stamp_ns * 1e-9 - stream.start) / stream.period))
        return j, np.array([m.theta, m.theta_dot, m.pressure])

    def _on_stream_tick(self) -> None:
        stream = self._stream
        if stream is None:
            return
        # Judge (and feed back) what has arrived, not what the executor got to yet.
        for sub in self._measurement_subs:
            take_delivered(sub, MEASUREMENT_DEPTH)
        now = self._now()
        problem = self._execution_problem(stream, now)
        if problem:
            self._end_stream("aborted", problem)
            return
        for command in stream.due(now):
            self._send(command.stamp, command.p_ref, command.tau_m)
        if stream.done:
            self._end_stream("finished", "")

    def _execution_problem(self, stream: CommandStream, now: float) -> str:
        """Why the running throw must stop now, or "": the measurements stopped, the plant
        restarted, was reset, skipped time or timed out, this planner fell behind its
        stream, or the arm left the plan."""
        silent = time.monotonic() - self._measured.joint_received
        if silent > self.store.get("execution.measurement_timeout") and now > stream.start:
            return f"no joint state for {silent:.3f} s (plant lost?)"
        if self._plant_problem:
            return self._plant_problem
        late = lag_problem(stream, now, self.store.get("execution.max_command_lag"))
        if late:
            return late
        measured, controller = self._measured_step(), self._controller
        if measured is None or controller is None:
            return ""
        step, x = measured
        return deviation_problem(controller.x_plan[:, THETA], step, float(x[THETA]),
                                 self.store.get("execution.abort_deviation_theta"))

    def _send(self, stamp: float, p_ref: float, tau_m: float) -> None:
        self._pub_pressure.publish(pressure_msg(stamp, p_ref))
        self._pub_motor.publish(motor_command_msg(stamp, tau_m))

    def _end_stream(self, event: str, reason: str) -> None:
        if self._stream_timer is not None:
            self._stream_timer.cancel()
            self.destroy_timer(self._stream_timer)
            self._stream_timer = None
        now = self._now()
        if event == "aborted":
            self._send(now, *SAFE_COMMAND)
            self.get_logger().error(f"throw {self._throw_id} aborted: {reason}")
        else:
            self.get_logger().info(f"throw {self._throw_id} finished")
        body = {"event": event, "throw_id": self._throw_id, "end_time": now}
        if self._controller is not None:
            body["execution_stats"] = self._controller.stats.as_dict()
        if reason:
            body["reason"] = reason
        self._pub_events.publish(event_msg(body))
        with self._busy_lock:
            self._stream = None
            self._controller = None
            self._busy = ""

    def close(self) -> None:
        """On shutdown mid-throw: vent and zero the torque, and say so."""
        if self._stream is not None:
            self._end_stream("aborted", "planner shutting down")
        self._worker.shutdown(wait=False, cancel_futures=True)


def _plan_key(params: P.Params) -> str:
    """What a plan depends on: the model, the start, the task, the cost and the solver
    (not how it is executed)."""
    relevant = {k: v for k, v in params.planner.items() if not k.startswith("execution.")}
    return json.dumps([params.model, relevant], sort_keys=True)


def _brief(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("mode", "status", "converged", "iterations", "solve_time_s", "cost", "sum_P_MPa",
            "sum_abs_tau_m_Nm", "max_tau_p_Nm", "via_error", "final_error")
    out = {k: summary[k] for k in keys}
    out["strategy"] = summary["strategy"]["chosen"]
    return out


def main(args: list[str] | None = None) -> None:
    run_node(PlannerNode, args)


if __name__ == "__main__":
    main()
