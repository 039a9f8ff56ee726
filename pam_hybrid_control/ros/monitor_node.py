"""The ``pam_monitor`` node: tracking error while a throw runs, and a record of each throw.

Thin wiring of :class:`pam_hybrid_control.analysis.throw_lifecycle.ThrowLifecycle` (which
messages open a throw, what goes into its record, when it closes: see that module) to
ROS:

- subscribes every project topic but its own output (:data:`pam_hybrid_msgs_py.MONITOR_INPUTS`)
  as raw CDR, so the
  bag holds exactly the bytes that were on the wire, and hands each message to the
  lifecycle with a parser that decodes it only when it is used;
- publishes ``tracking/error`` for every joint state aligned with the plan;
- finalises each closed throw's record (:mod:`pam_hybrid_control.recording.record`, with
  the files of :mod:`pam_hybrid_control.analysis.tracking_files`) in a worker thread so
  that streams keep flowing, then serves its summary (with ``record_dir`` and
  ``record_path``, absolute) on ``~/last_summary`` and publishes its outcome figures
  (:mod:`pam_hybrid_control.analysis.outcome`) as key/values on ``tracking/summary``;
- on SIGTERM/SIGINT mid-throw the throw is closed as ``stopped`` and its record
  finalised (``complete: false``, bag closed and readable) before the process exits; at
  startup, records left ``.partial`` by a killed monitor are salvaged (see
  :func:`pam_hybrid_control.recording.record.recover_partials`).

Time: every time the monitor uses (``close_delay``, ``end_margin``, ``pre_roll``, the
lifecycle's clock, the log times in the bag, the stamp of what it publishes) is the
node's ROS clock, so with ``use_sim_time: true`` it follows a lockstep plant's
``/clock``. Its timer runs on the steady clock, so that a stopped simulated clock (a dead
plant) is noticed: the lifecycle's one wall-clock wait
(:data:`~pam_hybrid_control.analysis.throw_lifecycle.CLOCK_STALL_LIMIT`).

A record that cannot be written (unwritable folder, full disk) is logged once and
dropped; tracking and summaries go on, the summary then carries ``record_path: null``
and ``record_error``.
"""

from __future__ import annotations

import functools
import json
import math
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockChange, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message

from pam_hybrid_control.analysis.outcome import outcome
from pam_hybrid_control.analysis.throw_lifecycle import (
    ClosedThrow,
    MalformedMessage,
    Received,
    Role,
    ThrowLifecycle,
    UndecodableMessage,
)
from pam_hybrid_control.analysis.tracking import Sample, ThrowPlan, counters_from_status
from pam_hybrid_control.analysis.tracking_files import tracking_files
from pam_hybrid_control.config import params as P
from pam_hybrid_control.recording.record import ThrowRecord, recover_partials
from pam_hybrid_control.ros.parameters import declare_node_parameters
from pam_hybrid_control.ros.queue import take_delivered
from pam_hybrid_control.ros.runtime import run_node
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    LAST_SUMMARY,
    MONITOR_INPUTS,
    MONITOR_NODE,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PRESSURE_COMMAND,
    SERVICE_QOS,
    TOPICS,
    TRACKING_ERROR,
    TRACKING_SUMMARY,
    MessageError,
    Topic,
    from_time,
    joint_state_msg,
    parse_event,
    parse_joint_state,
    parse_motor_command,
    parse_plant_status,
    parse_pressure,
    parse_trajectory,
    recorder_qos,
    status_array_msg,
    to_json,
)

TIMER_PERIOD = 0.05  # s of wall time: how often open throws are checked for their end
# A jump of the ROS clock this large is logged (the first /clock under use_sim_time, a
# restarted lockstep plant); a lockstep plant's clock otherwise moves one tick at a time.
LOGGED_CLOCK_JUMP = 1.0  # s
# Bound on the messages taken per topic before a timer check or at shutdown.
DRAIN_LIMIT = 1000
NO_SUMMARY = "no throw recorded yet"
# Logged once each, when the first message of those inputs arrives: DDS matches each
# reader on its own, and after a restart one may be matched seconds after the others.
HEARING_PLANT = "hearing the plant: joint states and PAM pressure arrive"
HEARING_PLANNER = "hearing the planner: its throw events arrive"
_PLANT_INPUTS = frozenset({Role.JOINT_STATES, Role.PAM_PRESSURE})
WRITER_JOIN_TIMEOUT = 60.0  # s of wall time: how long shutdown waits for the last records


def _joint_state(msg: Any) -> tuple[float, float, float, float]:
    stamp, theta, theta_dot = parse_joint_state(msg)
    i = list(msg.name).index(JOINT_NAME)
    effort = float(msg.effort[i]) if len(msg.effort) > i else math.nan
    return stamp, theta, theta_dot, effort


def _plant_counters(msg: Any) -> tuple[float, dict[str, float]] | None:
    counters = counters_from_status(parse_plant_status(msg))
    return None if counters is None else (from_time(msg.header.stamp), counters)


# Each subscribed topic: its role in the lifecycle and the parser of its content.
_WIRING: dict[str, tuple[Role, Callable[[Any], Any]]] = {
    JOINT_STATES.name: (Role.JOINT_STATES, _joint_state),
    PAM_PRESSURE.name: (Role.PAM_PRESSURE, parse_pressure),
    PRESSURE_COMMAND.name: (Role.PRESSURE_COMMAND, parse_pressure),
    MOTOR_COMMAND.name: (Role.MOTOR_COMMAND, parse_motor_command),
    PLAN_REFERENCE.name: (Role.PLAN_REFERENCE, parse_trajectory),
    PLAN_PAM.name: (Role.PLAN_PAM, parse_trajectory),
    PLAN_EVENTS.name: (Role.PLAN_EVENTS, parse_event),
    DIAGNOSTICS.name: (Role.DIAGNOSTICS, _plant_counters),
}


def _unparsed(msg: Any) -> None:
    return None


def _content(msg_type: Any, parse: Callable[[Any], Any], data: bytes) -> Any:
    """``data`` decoded as ``msg_type`` and parsed; MalformedMessage if either fails."""
    try:
        msg = deserialize_message(data, msg_type)
    except Exception as err:  # rclpy raises a bare RMWError for bytes of no such message
        raise UndecodableMessage(str(err)) from err
    try:
        return parse(msg)
    except MessageError as err:
        raise MalformedMessage(str(err)) from err


def _qos_dict(topic: Topic) -> dict[str, int]:
    qos = topic.qos
    return {"history": int(qos.history), "depth": int(qos.depth),
            "reliability": int(qos.reliability), "durability": int(qos.durability)}


class MonitorNode(Node):
    """rclpy node ``pam_monitor``."""

    NODE_NAME = MONITOR_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(MONITOR_NODE, **kwargs)
        self._store = declare_node_parameters(self, P.MONITOR_NODE)
        # One lock for the lifecycle and the summary: data callbacks, timer, service,
        # writer thread and close() may run on different threads.
        self._lock = threading.RLock()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        jump_ns = int(LOGGED_CLOCK_JUMP * 1e9)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=Duration(nanoseconds=jump_ns),
                          min_backward=Duration(nanoseconds=-jump_ns)),
            post_callback=self._on_clock_jump)
        data_group = MutuallyExclusiveCallbackGroup()
        self._last_summary: dict[str, Any] | None = None
        self._record_error_logged = False
        self._unheard = set(_PLANT_INPUTS | {Role.PLAN_EVENTS})  # each logged when first heard
        self._records_written = 0  # by the writer thread; read once it has ended
        self._jobs: queue.Queue[ClosedThrow | None] = queue.Queue()
        self._error_pub = TRACKING_ERROR.publisher(self)
        self._error_topic = self.resolve_topic_name(TRACKING_ERROR.name)
        self._summary_pub = TRACKING_SUMMARY.publisher(self)
        self._lifecycle = ThrowLifecycle(self._store.get, self._open_record,
                                         self._publish_error, self._jobs.put, self.get_logger())
        self._worker = threading.Thread(target=self._finalise_loop, name="record-writer",
                                        daemon=True)
        self._worker.start()

        record_dir = self._record_dir()
        for path in recover_partials(record_dir, self.get_logger().warning):
            self.get_logger().warning(f"salvaged an interrupted record: {path}")
            try:  # done: its replayed (transient-local) started event must not reopen it
                self._lifecycle.mark_done(str(json.loads((path / "summary.json").read_text())
                                              ["throw_id"]))
            except (OSError, ValueError, KeyError):
                pass

        self._subscriptions_in: list[Any] = []
        for topic in MONITOR_INPUTS:
            role, parse = _WIRING.get(topic.name, (Role.OTHER, _unparsed))
            on_message = functools.partial(self._on_message, topic, role, parse,
                                           self.resolve_topic_name(topic.name))
            self._subscriptions_in.append(self.create_subscription(
                topic.type, topic.name, on_message, recorder_qos(topic), raw=True,
                callback_group=data_group,
                # No QoS-event handlers: each is one more entity in every wait of the
                # executor, which wakes ~500 times a second for the plant's streams.
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
        self.create_timer(TIMER_PERIOD, self._on_timer, callback_group=data_group,
                          clock=self._steady)
        self.create_service(LAST_SUMMARY.type, LAST_SUMMARY.name, self._on_last_summary,
                            qos_profile=SERVICE_QOS,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(
            f"monitor up: records in {record_dir}, end margin "
            f"{self._store.get('end_margin'):g} s, pre-roll {self._store.get('pre_roll'):g} s")

    # ------------------------------------------------------------------ helpers

    def _now_ns(self) -> int:
        """The node's ROS clock [ns]: simulated time under ``use_sim_time``."""
        return self.get_clock().now().nanoseconds

    def _now(self) -> float:
        return self._now_ns() * 1e-9

    def _on_clock_jump(self, jump: TimeJump) -> None:
        if jump.clock_change == ClockChange.ROS_TIME_ACTIVATED:
            self.get_logger().info("use_sim_time on: the monitor's clock follows /clock")
        elif jump.clock_change == ClockChange.ROS_TIME_DEACTIVATED:
            self.get_logger().info("use_sim_time off: the monitor's clock is system time")
        else:
            self.get_logger().info(f"the ROS clock jumped {jump.delta.nanoseconds * 1e-9:+.3f} s "
                                   f"to {self._now():.3f} s")

    def _record_dir(self) -> Path:
        """The ``record_dir`` parameter as an absolute path (relative: to the working
        folder of the monitor process)."""
        return Path(self._store.get("record_dir")).resolve()

    def _log_record_error(self, text: str) -> None:
        # Logged once while the folder stays unwritable; again after a success.
        with self._lock:
            first = not self._record_error_logged
            self._record_error_logged = True
        if first:
            self.get_logger().error(text)
        else:
            self.get_logger().debug(text)

    def _note_heard(self, role: Role) -> None:
        """Log the first message of the plant's measurements (both) or the planner's events."""
        self._unheard.discard(role)
        if role == Role.PLAN_EVENTS:
            self.get_logger().info(HEARING_PLANNER)
        elif not self._unheard & _PLANT_INPUTS:
            self.get_logger().info(HEARING_PLANT)

    def _open_record(self, plan: ThrowPlan, started: dict[str, Any]) -> ThrowRecord:
        if self._unheard & _PLANT_INPUTS:
            self.get_logger().warning(
                f"throw {started.get('throw_id')} opened before this monitor heard the plant "
                "(no joint state or PAM pressure yet: no plant, or DDS still matching): its "
                "record misses what came before")
        record = ThrowRecord(self._record_dir(), plan.mode, started=started,
                             log=self._log_record_error)
        for topic in TOPICS:
            record.add_topic(self.resolve_topic_name(topic.name), topic.type_name,
                             _qos_dict(topic))
        return record

    def _publish_error(self, sample: Sample) -> tuple[str, bytes, int]:
        error = joint_state_msg(sample.stamp, sample.error_theta, sample.error_theta_dot, 0.0)
        error.effort = []
        self._error_pub.publish(error)
        return self._error_topic, serialize_message(error), self._now_ns()

    # --------------------------------------------------------------- callbacks

    def _on_message(self, topic: Topic, role: Role, parse: Callable[[Any], Any], name: str,
                    data: bytes, info: dict[str, Any]) -> None:
        # Log time: the ROS clock at the take (pre_roll counts on it). Publish time: the
        # DDS source stamp, which is system time, so only when the ROS clock is too.
        received = self._now_ns()
        published = received if self.get_clock().ros_time_is_active else \
            int(info.get("source_timestamp") or received)
        data = bytes(data)
        item = Received(role, name, data, received, published,
                        functools.partial(_content, topic.type, parse, data))
        with self._lock:
            if role in self._unheard:
                self._note_heard(role)
            self._lifecycle.on_message(item, self._now())

    def _take_all_delivered(self) -> None:
        """Run the callbacks of every message DDS already delivered to the readers."""
        for subscription in self._subscriptions_in:
            take_delivered(subscription, DRAIN_LIMIT)

    def _on_timer(self) -> None:
        # What DDS delivered first: the executor runs a ready timer before the queued
        # messages, and beside CPU burners an abort's close delay ran out while the throw's
        # last 13 samples sat in the readers (a record of 152 samples up to a 165-step
        # abort). The timer shares the subscriptions' callback group, so this never races
        # the executor's own take.
        self._take_all_delivered()
        with self._lock:
            self._lifecycle.on_timer(self._now(), self._steady.now().nanoseconds * 1e-9)

    def _finalise_loop(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                self._finalise(job)
            except Exception:  # the writer thread must survive any one record
                with self._lock:
                    self._lifecycle.internal_error("finalising a record", self._now())
            finally:
                self._jobs.task_done()

    def _finalise(self, closed: ClosedThrow) -> None:
        record = closed.record
        summary, files = tracking_files(dict(closed.summary, record_dir=str(record.record_dir)),
                                        closed.rows)
        path = record.finalise(summary, files)
        if path is not None:
            summary = dict(record.written_summary or summary)
            self.get_logger().info(f"record written: {path}")
            self._records_written += 1
        else:
            summary = dict(summary, record_path=None, record_error=record.error)
        with self._lock:
            if path is not None:
                self._record_error_logged = False  # a later failure is news again
            self._last_summary = summary
        self._publish_outcome(summary)

    def _publish_outcome(self, summary: dict[str, Any]) -> None:
        figures = outcome(summary)
        self._summary_pub.publish(status_array_msg(
            MONITOR_NODE, figures.level, figures.message, figures.values,
            summary.get("start_time") or 0.0, hardware_id=str(summary.get("throw_id"))))

    def _on_last_summary(self, request: Any, response: Any) -> Any:
        with self._lock:
            summary = self._last_summary
        if summary is None:
            response.success = False
            response.message = NO_SUMMARY
        else:
            response.success = True
            response.message = to_json(summary)
        return response

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Finalise the open throw as stopped and wait for every record to be written
        (called by :func:`run_node` after SIGTERM/SIGINT, the executor no longer spinning). What DDS
        delivered before the signal goes into the record first."""
        self._take_all_delivered()
        with self._lock:
            self._lifecycle.shutdown()
        self._jobs.put(None)
        self._worker.join(timeout=WRITER_JOIN_TIMEOUT)
        if self._worker.is_alive():
            self.get_logger().warning(
                f"monitor stopped with a record still being written (not done in "
                f"{WRITER_JOIN_TIMEOUT:g} s); records in {self._record_dir()}")

    def stop_summary(self) -> str:
        """What :func:`run_node` logs after "pam_monitor stopped"."""
        return f"after {self._records_written} records; records in {self._record_dir()}"

    @property
    def last_summary(self) -> dict[str, Any] | None:
        with self._lock:
            return self._last_summary


def main(args: list[str] | None = None) -> None:
    """Entry point of ``pam-monitor`` / ``ros2 run pam_hybrid monitor``."""
    run_node(MonitorNode, args)


if __name__ == "__main__":
    main()
