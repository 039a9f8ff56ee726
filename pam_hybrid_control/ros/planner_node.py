"""``pam_planner``: plans a throw on request and streams it to the plant at 250 Hz.

Service ``~/plan_throw`` (std_srvs/Trigger): checks that the arm rests at the
start state, plans with the current parameters (pure library:
:func:`pam_hybrid_control.throw.cold_start.plan_throw`), publishes the plan, then
streams time-stamped P_ref and tau_m commands from the plan's start time and
ends with the safe command. The answer's message is one JSON object.

Every decision lives in :mod:`pam_hybrid_control.execution` (no ROS): the request's
rules, the plan cache and the start grid in ``request``, the measurement record in
``measurement``, the running throw and its abort order in ``session`` and
``supervision``. This module only translates messages, parameters and clocks into
calls of those.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future as Job
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any

import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.task import Future

from pam_hybrid_control.config import params as P
from pam_hybrid_control.execution.controller import SAFE_COMMAND
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.request import (
    PlanCache,
    PlannerActivity,
    RequestRules,
    accepted_answer,
    plan_key,
    refused_answer,
    throw_id,
)
from pam_hybrid_control.execution.session import RunningThrow
from pam_hybrid_control.execution.supervision import SupervisionLimits
from pam_hybrid_control.model.arm import P_REF, PRESSURE, TAU_MOTOR, THETA, THETA_DOT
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
    RESET,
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

# Bound on the measurements taken per topic before a stream tick judges them.
MEASUREMENT_DEPTH = 1000
# Progress of a long solve is logged at most this often [s].
PROGRESS_INTERVAL = 2.0
# How long close() lets a pending request be answered before the node goes [s]: the
# solve stops within one iteration once cancelled (milliseconds).
ANSWER_TIMEOUT = 0.5
SHUTDOWN_REASON = "planner shutting down"


class PlannerNode(Node):
    """Thin wiring of the planner library to ROS (see module doc)."""

    NODE_NAME = PLANNER_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(PLANNER_NODE, **kwargs)
        self.store = declare_node_parameters(self, P.PLANNER_NODE)
        self._activity = PlannerActivity()
        self._measured = LatestMeasurement()
        self._cache = PlanCache()
        self._throw: RunningThrow | None = None
        self._stream_timer = None
        self._plant_status: dict[str, str] | None = None  # the plant's latest diagnostics
        # The plant's reset service in this node's namespace (the plant runs beside it).
        self._reset_service = self.get_namespace().rstrip("/") + RESET.full_name
        # Set by close(): the running solve and a wait for measurements stop at once.
        self._stopping = threading.Event()
        self._answered: Future | None = None  # done once the pending request is answered
        self._handback_lock = threading.Lock()
        self._closed = False  # no executor to hand the worker's results back to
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
        self._measured.record_joint_state(theta, theta_dot, ns_from_time(msg.header.stamp),
                                          time.monotonic())

    def _on_pressure(self, msg: Any) -> None:
        _, pressure = parse_pressure(msg)
        self._measured.record_pressure(pressure, ns_from_time(msg.header.stamp),
                                       time.monotonic())

    def _on_plant_status(self, msg: Any) -> None:
        status = parse_plant_status(msg)
        if status is None:
            return
        previous, self._plant_status = self._plant_status, status
        running = self._throw
        if running is not None:
            running.note_plant_status(previous, status, from_time(msg.header.stamp))

    # -- the service ----------------------------------------------------------

    def _rules(self) -> RequestRules:
        """The request rules of the parameters as they are now."""
        return RequestRules.from_values(self.store.values,
                                        f"{JOINT_STATES.name}, {PAM_PRESSURE.name}",
                                        self._reset_service)

    async def _on_plan_throw(self, request: Any, response: Any) -> Any:
        busy = self._activity.claim()
        if busy:
            response.success, response.message = False, busy
            return response
        answered = self._answered = Future(executor=self.executor)
        try:
            ok, message = await self._plan_and_start()
        except Exception as err:  # never leave the node busy on a bug
            self.get_logger().error(f"planning failed: {err!r}")
            ok, message = False, f"planning failed: {err}"
        if not ok:
            self._activity.release()
        response.success, response.message = ok, message
        answered.set_result(ok)  # the executor sends the response as this returns
        return response

    async def _in_worker(self, function: Any, *args: Any, **kwargs: Any) -> Any:
        """Run ``function(*args, **kwargs)`` in the planning thread; the executor goes on."""
        done = Future(executor=self.executor)
        done.add_done_callback(lambda _: None)  # completing it then wakes the executor

        def hand_back(job: Job) -> None:
            with self._handback_lock:
                if self._closed:  # the executor is gone: completing would raise in rclpy
                    self.get_logger().info(f"{SHUTDOWN_REASON}: a result of the planning "
                                           f"thread is dropped ({function.__name__})")
                    return
                done.set_result(job)

        self._worker.submit(function, *args, **kwargs).add_done_callback(hand_back)
        return (await done).result()

    async def _start_state_problem(self) -> str:
        """Wait (off the executor) for a joint state and a pressure stamped after this
        call, so that a reset just before the request is seen (a sample still in flight
        is not); then why the arm is not ready for a throw, or ""."""
        since_ns = self.get_clock().now().nanoseconds
        timeout = self._rules().measurement_wait(self._measured)
        await self._in_worker(self._measured.wait_stamped_since, since_ns, timeout,
                              cancel=self._stopping)
        if self._stopping.is_set():
            return SHUTDOWN_REASON
        return self._rules().start_state_problem(self._measured, time.monotonic())

    async def _plan_and_start(self) -> tuple[bool, str]:
        problem = await self._start_state_problem()
        if problem:
            return False, problem
        params = self.store.as_params()
        mode = params.planner["task.mode"]
        self.get_logger().info(f"planning a {mode}-mode throw ...")
        key = plan_key(params)
        plan = self._cache.get(key)
        cached = plan is not None
        if plan is not None:
            self.get_logger().info("parameters unchanged since the last plan: reusing it")
        else:
            plan = await self._in_worker(plan_throw, params, mode, self._progress_logger(),
                                         cancel=self._stopping)
        summary = plan.summary()
        if self._stopping.is_set():
            return False, refused_answer(f"{SHUTDOWN_REASON}: planning stopped "
                                         f"({summary['reason']})", summary)
        refusal = self._rules().refusal(summary)
        if refusal:
            self.get_logger().warning(f"plan refused, nothing streamed: {refusal}")
            return False, refused_answer(refusal, summary)
        self._cache.put(key, plan)
        problem = await self._start_state_problem()  # the arm may have moved while we planned
        if problem:
            return False, problem
        start = self._rules().start_time(self._measured.joint_stamp_ns,
                                         self.get_clock().now().nanoseconds, plan.period)
        running = RunningThrow.from_values(plan, start, throw_id(datetime.now(UTC), mode),
                                           self.store.values, self._measured)
        self._publish_plan(plan, start)
        self._pub_events.publish(event_msg(running.started_event(summary)))
        self._begin_stream(running)
        self.get_logger().info(f"throw {running.throw_id}: J = {plan.solution.cost:.4f}, "
                               f"{running.execution.mode}, streaming from t = {start:.3f}")
        return True, accepted_answer(summary, running.throw_id, start, running.execution.mode,
                                     cached)

    def _progress_logger(self) -> Any:
        """A progress callback of plan_throw that logs every PROGRESS_INTERVAL s."""
        last_log = [time.monotonic()]

        def progress(stage: str, iteration: int, cost: float) -> None:
            if time.monotonic() - last_log[0] > PROGRESS_INTERVAL:
                last_log[0] = time.monotonic()
                self.get_logger().info(f"  {stage}: iteration {iteration}, J = {cost:.4f}")

        return progress

    # -- publishing and streaming ---------------------------------------------

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _publish_plan(self, plan: Plan, start: float) -> None:
        dt, x = plan.period, plan.x
        tau_m = np.append(plan.u[:, TAU_MOTOR], SAFE_COMMAND[1])
        p_ref = np.append(plan.u[:, P_REF], SAFE_COMMAND[0])
        self._pub_reference.publish(trajectory_msg(
            start, dt, [JOINT_NAME], x[:, THETA:THETA + 1], x[:, THETA_DOT:THETA_DOT + 1],
            tau_m[:, None]))
        channels = np.column_stack([pa_from_mpa(x[:, PRESSURE]), pa_from_mpa(p_ref),
                                    plan.pam_torque()])
        self._pub_pam.publish(trajectory_msg(start, dt, PAM_CHANNELS, channels))

    def _begin_stream(self, running: RunningThrow) -> None:
        self._throw = running
        self._activity.executing()
        self._stream_timer = self.create_timer(running.plan.period, self._on_stream_tick)

    def _on_stream_tick(self) -> None:
        running = self._throw
        if running is None:
            return
        # Judge (and feed back) what has arrived, not what the executor got to yet.
        for sub in self._measurement_subs:
            take_delivered(sub, MEASUREMENT_DEPTH)
        tick = running.tick(self._now(), time.monotonic(),
                            SupervisionLimits.from_values(self.store.values))
        for command in tick.commands:
            self._send(command.stamp, command.p_ref, command.tau_m)
        if tick.end:
            self._end_stream(running, tick.end, tick.reason)

    def _send(self, stamp: float, p_ref: float, tau_m: float) -> None:
        self._pub_pressure.publish(pressure_msg(stamp, p_ref))
        self._pub_motor.publish(motor_command_msg(stamp, tau_m))

    def _end_stream(self, running: RunningThrow, event: str, reason: str) -> None:
        if self._stream_timer is not None:
            self._stream_timer.cancel()
            self.destroy_timer(self._stream_timer)
            self._stream_timer = None
        now = self._now()
        if event == "aborted":
            self._send(now, *SAFE_COMMAND)
            self.get_logger().error(f"throw {running.throw_id} aborted: {reason}")
        else:
            self.get_logger().info(f"throw {running.throw_id} finished")
        self._pub_events.publish(event_msg(running.end_event(event, now, reason)))
        self._throw = None
        self._activity.release()

    def close(self) -> None:
        """On shutdown: stop a running solve at once and answer its request (while the
        executor still spins this node); mid-throw, vent and zero the torque, and say so."""
        executor = self.executor
        answerable = executor is not None and self in executor.get_nodes()
        if not answerable:
            self._close_handback()  # before the cancel: the solve then ends unheard
        self._stopping.set()
        self._measured.wake()
        answered = self._answered
        if answered is not None and not answered.done():
            if answerable:
                executor.spin_until_future_complete(answered, timeout_sec=ANSWER_TIMEOUT)
            if not answered.done():
                why = (f"its planning did not stop within {ANSWER_TIMEOUT:g} s" if answerable
                       else "the executor stopped before the node was closed")
                self.get_logger().warning(f"{SHUTDOWN_REASON}: the pending {PLAN_THROW.name} "
                                          f"call is not answered ({why})")
        self._close_handback()
        running = self._throw
        if running is not None:
            self._end_stream(running, "aborted", SHUTDOWN_REASON)
        self._worker.shutdown(wait=False, cancel_futures=True)

    def _close_handback(self) -> None:
        with self._handback_lock:
            self._closed = True


def main(args: list[str] | None = None) -> None:
    run_node(PlannerNode, args)


if __name__ == "__main__":
    main()
