"""``pam_planner``: plans a throw on request and streams it to the plant at 250 Hz.

Service ``~/plan_throw`` (std_srvs/Trigger): checks that the arm rests at the
start state, plans with the current parameters (pure library:
:func:`pam_hybrid_control.throw.stops.plan_inside_stops`: the cold-start plan, again
with a raised range weight if it passes the arm's hard stops), publishes the plan, then
streams time-stamped P_ref and tau_m commands from the plan's start time and
ends with the safe command. The answer's message is one JSON object. While it
plans, progress events go out on ``plan/events`` (``execution.progress``).

Service ``~/cancel`` (std_srvs/Trigger): stops the throw in progress, planning (the
pending ``plan_throw`` is answered success=false, "cancelled") or streaming (safe
command, ``aborted`` event with reason "cancelled").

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
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.task import Future

from pam_hybrid_control.config import params as P
from pam_hybrid_control.execution.controller import FEEDBACK_MODES, SAFE_COMMAND
from pam_hybrid_control.execution.measurement import LatestMeasurement
from pam_hybrid_control.execution.progress import PlanningProgress
from pam_hybrid_control.execution.request import (
    PlanCache,
    PlannerActivity,
    RequestRules,
    accepted_answer,
    plan_key,
    refused_answer,
    throw_id,
)
from pam_hybrid_control.execution.session import RunningThrow, Tick
from pam_hybrid_control.execution.supervision import SupervisionLimits
from pam_hybrid_control.model.arm import P_REF, PRESSURE, TAU_MOTOR, THETA, THETA_DOT
from pam_hybrid_control.ros.parameters import declare_node_parameters
from pam_hybrid_control.ros.queue import take_delivered
from pam_hybrid_control.ros.runtime import run_node
from pam_hybrid_control.throw.cold_start import Plan
from pam_hybrid_control.throw.stops import plan_inside_stops, stops_message
from pam_hybrid_msgs_py import (
    CANCEL,
    CANCELLED,
    CLOCK,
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
from pam_hybrid_msgs_py.wire import START_STATE_REFUSAL

# Bound on the measurements taken per topic before a stream tick judges them.
MEASUREMENT_DEPTH = 1000
# How long close() lets a pending request be answered before the node goes [s]: the
# solve stops within one iteration once cancelled (milliseconds).
ANSWER_TIMEOUT = 0.5
SHUTDOWN_REASON = "planner shutting down"
# Wall-clock guards (they stay on the wall clock under use_sim_time: a dead plant stops
# /clock, and with it every timer and age on the ROS clock):
# no joint state for this long [s of wall time] mid-throw ends it (plant or /clock lost;
# longer than a lockstep plant's clock.wait_timeout, 5 s, for which a plant may rightly
# stand still waiting for this node's commands when it is starved of CPU) ...
WALL_SILENCE_LIMIT = 6.0
WATCHDOG_PERIOD = 0.1  # s of wall time between the checks
# ... a feedback tick on sim time waits this long [s of wall time] for the sample of its
# release tick (published on another topic than /clock) ...
FEEDBACK_SAMPLE_WAIT = 0.5
FEEDBACK_POLL = 2e-4  # s between the takes of that wait
# ... and a lockstep plant confirms a plan's window within this long [s of wall time].
WINDOW_CONFIRM_TIMEOUT = 2.0
# A lockstep plan that reached the plant after its start is published again with a start
# delay this many times longer, at most WINDOW_ATTEMPTS times in all (idle time at
# real_time_factor 0 runs fast, so the delay that suffices is not known ahead).
WINDOW_DELAY_GROWTH = 4.0
WINDOW_ATTEMPTS = 4
WINDOW_TOLERANCE_NS = 10_000  # stamps travel as float seconds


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
        self._throws_streamed = 0
        self._stream_timer = None
        self._plant_status: dict[str, str] | None = None  # the plant's latest diagnostics
        # The first plant status naming a plan window: (window_start_ns, stamp_ns), set by
        # the diagnostics callback while a lockstep plan waits for its confirmation.
        self._window_heard: tuple[int, int] | None = None
        self._window_event = threading.Event()
        self._joint_wall = -float("inf")  # when the latest joint state arrived [s, monotonic]
        self._wall_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._watchdog = None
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
            JOINT_STATES.subscription(self, self._on_joint_state),
            PAM_PRESSURE.subscription(self, self._on_pressure),
            DIAGNOSTICS.subscription(self, self._on_plant_status)]
        if self._sim_time():
            # On sim time the stream advances with each /clock (see _begin_stream).
            self._clock_sub = CLOCK.subscription(self, self._on_clock)
        self._pub_pressure = PRESSURE_COMMAND.publisher(self)
        self._pub_motor = MOTOR_COMMAND.publisher(self)
        self._pub_reference = PLAN_REFERENCE.publisher(self)
        self._pub_pam = PLAN_PAM.publisher(self)
        self._pub_events = PLAN_EVENTS.publisher(self)
        # Reentrant: while a request awaits its plan, the node's default (mutually
        # exclusive) group stays free for measurements, timers, and a second request.
        self.create_service(PLAN_THROW.type, PLAN_THROW.name, self._on_plan_throw,
                            qos_profile=SERVICE_QOS, callback_group=ReentrantCallbackGroup())
        self.create_service(CANCEL.type, CANCEL.name, self._on_cancel, qos_profile=SERVICE_QOS)
        self.get_logger().info(f"ready: call {PLAN_THROW.full_name} "
                               f"(mode {self.store.get('task.mode')})")

    # -- measurements -------------------------------------------------------

    def _on_joint_state(self, msg: Any) -> None:
        try:
            _, theta, theta_dot = parse_joint_state(msg)
        except MessageError:
            return
        self._joint_wall = time.monotonic()
        self._measured.record_joint_state(theta, theta_dot, ns_from_time(msg.header.stamp),
                                          self._now())

    def _on_pressure(self, msg: Any) -> None:
        _, pressure = parse_pressure(msg)
        self._measured.record_pressure(pressure, ns_from_time(msg.header.stamp),
                                       self._now())

    def _on_plant_status(self, msg: Any) -> None:
        status = parse_plant_status(msg)
        if status is None:
            return
        previous, self._plant_status = self._plant_status, status
        window_ns = int(status.get("window_start_ns", "0") or 0)
        if window_ns and self._window_heard is None:
            self._window_heard = (window_ns, ns_from_time(msg.header.stamp))
            self._window_event.set()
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
        rules = self._rules()
        timeout = rules.measurement_wait(self._measured)
        settle_until = time.monotonic() + rules.measurement_timeout
        while True:
            await self._in_worker(self._measured.wait_stamped_since, since_ns, timeout,
                                  cancel=self._activity.stop)
            problem = self._stop_reason() or rules.start_state_problem(self._measured,
                                                                       self._now())
            # A sample from before a reset may still arrive after it (this node's clock
            # can lag a lockstep plant's): judge the next ones too, for a little while.
            if not problem.startswith(START_STATE_REFUSAL) or time.monotonic() > settle_until:
                return problem
            since_ns = self._measured.joint_stamp_ns + 1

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
            progress = PlanningProgress(lambda e: self._pub_events.publish(event_msg(e)),
                                        self.get_logger().info)
            plan, passed = await self._in_worker(plan_inside_stops, params, mode, progress,
                                                 cancel=self._activity.stop)
            for line in progress.family_lines(plan):
                self.get_logger().info(line)
            if passed is not None:
                self.get_logger().warning(stops_message(passed, plan))
        summary = plan.summary()
        if stop := self._stop_reason():
            return False, refused_answer(f"{stop}: planning stopped ({summary['reason']})",
                                         summary)
        refusal = self._rules().refusal(summary)
        if refusal:
            self.get_logger().warning(f"plan refused, nothing streamed: {refusal}")
            return False, refused_answer(refusal, summary)
        self._cache.put(key, plan)
        problem = await self._start_state_problem()  # the arm may have moved while we planned
        if problem:
            return False, problem
        start, problem = await self._publish_confirmed(plan)
        if problem:
            self.get_logger().warning(f"nothing streamed: {problem}")
            return False, refused_answer(problem, summary)
        running = RunningThrow.from_values(plan, start, throw_id(datetime.now(UTC), mode),
                                           self.store.values, self._measured,
                                           hold=self._lockstep_plant())
        self._pub_events.publish(event_msg(running.started_event(summary)))
        self._begin_stream(running)
        self.get_logger().info(f"throw {running.throw_id}: J = {plan.solution.cost:.4f}, "
                               f"{running.execution.mode}, streaming from t = {start:.3f}")
        return True, accepted_answer(summary, running.throw_id, start, running.execution.mode,
                                     cached)

    def _stop_reason(self) -> str:
        """Why the pending request stops now (shutdown, or ~/cancel), or ""."""
        if self._stopping.is_set():
            return SHUTDOWN_REASON
        return CANCELLED if self._activity.stop.is_set() else ""

    def _on_cancel(self, request: Any, response: Any) -> Any:
        state, running = self._activity.cancel(), self._throw
        response.success = True
        if state == PlannerActivity.PLANNING:
            response.message = (f"{CANCELLED} while planning: the pending "
                                f"{self.resolve_service_name(PLAN_THROW.name)} call is "
                                "answered success=false")
        elif running is not None:
            self._end_stream(running, "aborted", CANCELLED)
            response.message = f"throw {running.throw_id} {CANCELLED} while streaming"
        else:
            response.success, response.message = False, "nothing to cancel"
        self.get_logger().info(f"{self.resolve_service_name(CANCEL.name)}: {response.message}")
        return response

    # -- publishing and streaming ---------------------------------------------

    def _lockstep_plant(self) -> bool:
        status = self._plant_status or {}
        return status.get("clock_mode") == "lockstep"

    def _sim_time(self) -> bool:
        return bool(self.get_parameter("use_sim_time").value)

    async def _publish_confirmed(self, plan: Plan) -> tuple[float, str]:
        """Publish ``plan`` with a start on the plant's grid; (start [s], "") once it may
        stream, or (0, why not).

        A lockstep plant confirms the window at once (diagnostics stamped at the plan's
        arrival with ``window_start_ns``). A plan that arrived after its start is
        published again with a longer start delay (a new plan replaces the window), so
        that no command of a throw is ever applied late for want of its window; after
        WINDOW_ATTEMPTS the request is refused. A wall-mode plant has no windows.
        """
        rules = self._rules()
        delay = max(rules.start_delay, rules.lead_time)
        for attempt in range(1, WINDOW_ATTEMPTS + 1):
            self._window_heard = None
            self._window_event.clear()
            start = rules.start_time(self._measured.joint_stamp_ns,
                                     self.get_clock().now().nanoseconds, plan.period,
                                     delay=delay)
            self._publish_plan(plan, start)
            if not self._lockstep_plant():
                return start, ""
            start_ns = int(round(start * 1e9))
            heard = await self._window_confirmation(start_ns)
            if stop := self._stop_reason():
                return 0.0, stop
            if heard is None:
                return 0.0, (f"the lockstep plant did not confirm the plan's window within "
                             f"{WINDOW_CONFIRM_TIMEOUT:g} s of wall time")
            if heard <= start_ns + WINDOW_TOLERANCE_NS:
                return start, ""
            self.get_logger().warning(
                f"the plan reached the plant {(heard - start_ns) * 1e-9:.3f} s after its "
                f"start (attempt {attempt}, start delay {delay:g} s): publishing it again "
                f"with a start delay of {delay * WINDOW_DELAY_GROWTH:g} s")
            delay *= WINDOW_DELAY_GROWTH
        return 0.0, (f"the plan reached the lockstep plant after its start {WINDOW_ATTEMPTS} "
                     f"times (last start delay {delay / WINDOW_DELAY_GROWTH:g} s)")

    async def _window_confirmation(self, start_ns: int) -> int | None:
        """The plant's time [ns] when the window starting at ``start_ns`` reached it, or
        None if no status named it within WINDOW_CONFIRM_TIMEOUT."""
        deadline = time.monotonic() + WINDOW_CONFIRM_TIMEOUT
        while not self._stop_reason():
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not await self._in_worker(self._window_event.wait, remaining):
                return None
            heard = self._window_heard
            if heard is not None and abs(heard[0] - start_ns) <= WINDOW_TOLERANCE_NS:
                return heard[1]
            self._window_heard = None  # an older window's status: wait for this one
            self._window_event.clear()
        return None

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
        self._throws_streamed += 1
        self._activity.executing()
        # On sim time each /clock drives the stream (_on_clock): a timer on the ROS clock
        # fires at its own phase, which may lie just after a tick; a lockstep plant holding
        # /clock at that tick for its command would then never reach it. A wall-clock timer
        # looks at the ROS clock too, in case this node's /clock reader lost a message that
        # the time source got (both are best effort, depth 1).
        self._stream_timer = self.create_timer(
            running.plan.period, self._on_stream_tick,
            clock=self._wall_clock if self._sim_time() else None)
        self._watchdog = self.create_timer(WATCHDOG_PERIOD, self._on_watchdog,
                                           clock=self._wall_clock)

    def _on_watchdog(self) -> None:
        """The wall-clock guard of a running throw: on sim time a dead plant stops /clock
        and with it the stream timer, so silence is judged here on the wall clock."""
        running = self._throw
        silence = time.monotonic() - self._joint_wall
        if running is not None and silence > WALL_SILENCE_LIMIT:
            self._end_stream(running, "aborted",
                             f"no joint state for {silence:.3f} s of wall time (plant or "
                             f"/clock lost?)")

    def _await_feedback_sample(self, sample: float) -> None:
        """Take the sample stamped ``sample`` [s] (CommandStream.sample_needed), waiting
        at most FEEDBACK_SAMPLE_WAIT of wall time: a lockstep plant publishes it on
        another topic than /clock, so it may not be delivered yet when /clock is."""
        sample_ns = int(round(sample * 1e9)) - WINDOW_TOLERANCE_NS  # float seconds
        deadline = time.monotonic() + FEEDBACK_SAMPLE_WAIT
        while not self._measured.stamped_since(sample_ns) and time.monotonic() < deadline:
            time.sleep(FEEDBACK_POLL)  # the executor is this thread: take directly
            for sub in self._measurement_subs[:2]:
                take_delivered(sub, MEASUREMENT_DEPTH)

    def _on_clock(self, msg: Any) -> None:
        if self._throw is not None:
            self._stream_tick(ns_from_time(msg.clock))

    def _on_stream_tick(self) -> None:
        self._stream_tick(self.get_clock().now().nanoseconds)

    def _stream_tick(self, now_ns: int) -> None:
        """Release the commands due at ``now_ns`` [ns, the ROS clock], or end the throw."""
        running = self._throw
        if running is None:
            return
        # Judge (and feed back) what has arrived, not what the executor got to yet.
        for sub in self._measurement_subs:
            take_delivered(sub, MEASUREMENT_DEPTH)
        limits = SupervisionLimits.from_values(self.store.values)
        if running.execution.mode in FEEDBACK_MODES and self._sim_time():
            # One command per sample: each from the sample of its release tick, however
            # late this node got to it (the result does not depend on the load).
            while (sample := running.stream.sample_needed(now_ns * 1e-9)) is not None:
                self._await_feedback_sample(sample)
                if not self._release(running, running.tick(now_ns * 1e-9, self._now(),
                                                           limits, limit=1)):
                    return
            return
        self._release(running, running.tick(now_ns * 1e-9, self._now(), limits))

    def _release(self, running: RunningThrow, tick: Tick) -> bool:
        """Send ``tick``'s commands and events; end the throw if it says so. False once
        ended."""
        for command in tick.commands:
            self._send(command.stamp, command.p_ref, command.tau_m)
        for event in tick.events:  # accepted re-plans: the monitor records them
            self._pub_events.publish(event_msg(event))
        if tick.end:
            self._end_stream(running, tick.end, tick.reason)
            return False
        return bool(tick.commands)

    def _send(self, stamp: float, p_ref: float, tau_m: float) -> None:
        self._pub_pressure.publish(pressure_msg(stamp, p_ref))
        self._pub_motor.publish(motor_command_msg(stamp, tau_m))

    def _end_stream(self, running: RunningThrow, event: str, reason: str) -> None:
        if self._stream_timer is not None:
            self._stream_timer.cancel()
            self.destroy_timer(self._stream_timer)
            self._stream_timer = None
        if self._watchdog is not None:
            self._watchdog.cancel()
            self.destroy_timer(self._watchdog)
            self._watchdog = None
        running.close()  # an mpc re-plan still running is dropped
        now = self._now()
        if event == "aborted":
            now = running.stream.abort_time(now)  # the throw ends when the safe command holds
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
        self._activity.stop.set()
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

    def stop_summary(self) -> str:
        """What :func:`run_node` logs after "pam_planner stopped"."""
        return f"after {self._throws_streamed} throws streamed"

    def _close_handback(self) -> None:
        with self._handback_lock:
            self._closed = True


def main(args: list[str] | None = None) -> None:
    run_node(PlannerNode, args)


if __name__ == "__main__":
    main()
