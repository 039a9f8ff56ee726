"""The ``pam_monitor`` node: tracking error while a throw runs, and a record of each throw.

Thin wiring of :mod:`pam_hybrid_control.analysis.tracking` (alignment, summary) and
:mod:`pam_hybrid_control.recording.record` (the MCAP bag and the record folder):

- subscribes every project topic (:data:`pam_hybrid_msgs_py.TOPICS`) as raw
  CDR, so the bag holds exactly the bytes that were on the wire;
- on a ``started`` event on ``plan/events`` (with the matching ``plan/reference``
  and ``plan/pam``, which may arrive in any order) opens a throw: a record
  folder and a :class:`ThrowTracker`; messages of the last ``pre_roll`` seconds
  (the plan, commands sent ahead of their time) go into it first;
- publishes ``tracking/error`` for every joint state aligned with the plan;
- closes the throw on ``aborted`` once the joint states up to the abort's time are
  in (or ``close_delay`` after it), on ``finished`` once the last sample is in
  (plus ``close_delay``), or ``end_margin`` after the horizon without
  ``finished`` (``end_reason: timeout``); the record is finalised in a worker
  thread so that streams keep flowing, then its summary (with
  ``record_path``) is served by ``~/last_summary``;
- on SIGTERM/SIGINT mid-throw the throw is closed as ``stopped`` and its record
  finalised (``complete: false``, bag closed and readable) before the process
  exits; at startup, records left ``.partial`` by a killed monitor are
  salvaged (see :func:`pam_hybrid_control.recording.record.recover_partials`).

A record that cannot be written (unwritable folder, full disk) is logged once
and dropped; tracking and summaries go on, the summary then carries
``record_path: null`` and ``record_error``.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message

from pam_hybrid_control.analysis.tracking import (
    COUNTERS,
    END_ABORTED,
    END_FINISHED,
    END_STOPPED,
    END_TIMEOUT,
    PlanError,
    ThrowPlan,
    ThrowTracker,
    plan_from_messages,
)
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
    MONITOR_NODE,
    MOTOR_COMMAND,
    PAM_CHANNELS,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    PRESSURE_COMMAND,
    SERVICE_QOS,
    TOPICS,
    TRACKING_ERROR,
    MessageError,
    Topic,
    joint_state_msg,
    mpa_from_pa,
    parse_event,
    parse_joint_state,
    parse_motor_command,
    parse_plant_status,
    parse_pressure,
    parse_trajectory,
    recorder_qos,
)

TIMER_PERIOD = 0.05  # s: how often open throws are checked for their end
# Bound on the messages taken per topic at shutdown (a reader keeps at most 100).
DRAIN_LIMIT = 1000
# How often the open record's bag is flushed to the file: a killed monitor loses
# at most this much of a throw (recover_partials salvages the rest).
FLUSH_PERIOD = 0.5  # s
# A started event whose plan has not arrived after this long is tracked without
# the pressure side of the plan (if the reference is there) or dropped.
PLAN_WAIT = 1.0  # s
NO_SUMMARY = "no throw recorded yet"
# Topics decoded as they arrive (they change the monitor's state); the streams are
# decoded only when a throw uses them.
_CONTROL_TOPICS = frozenset(t.name for t in (PLAN_REFERENCE, PLAN_PAM, PLAN_EVENTS, DIAGNOSTICS))


@dataclass
class _Item:
    """One received message: its topic, CDR bytes, times (ns) and decoded form."""

    topic: Topic
    name: str  # resolved topic name, as recorded
    data: bytes
    received_ns: int
    published_ns: int
    _msg: Any = None

    @property
    def msg(self) -> Any:
        """The decoded message, decoded on first use: most stream messages between
        throws only pass through the pre-roll buffer and never need it."""
        if self._msg is None:
            self._msg = deserialize_message(self.data, self.topic.type)
        return self._msg


@dataclass(frozen=True)
class _Abort:
    reason: str
    end_time: float  # s, the planner's time of the abort (-inf: not given)
    heard_at: float  # s, node clock


@dataclass
class _OpenThrow:
    tracker: ThrowTracker
    record: ThrowRecord
    finished: bool = False
    closable_at: float | None = None  # s, node clock: when the close_delay started
    flushed_at: float = 0.0  # s, node clock
    abort: _Abort | None = None  # the planner's abort, its last samples still to come
    newest_joint_stamp: float = -math.inf  # s, plant time of the newest joint state taken


@dataclass
class _Pending:
    event: dict[str, Any]
    since: float  # s, node clock
    item: _Item
    later_events: list[str] = field(default_factory=list)  # e.g. finished before the plan


def _ended_before(event: dict[str, Any], now: float) -> bool:
    """True if the throw of a started ``event`` had ended by ``now`` [s] (False if the
    event cannot tell; it is then judged when the throw is opened)."""
    try:
        return float(event["start_time"]) + int(event["horizon"]) * float(event["period"]) < now
    except (KeyError, TypeError, ValueError):
        return False


def _end_time(event: dict[str, Any]) -> float:
    """An end event's ``end_time`` [s]; -inf when it has none (nothing to wait for)."""
    try:
        end = float(event["end_time"])
    except (KeyError, TypeError, ValueError):
        return -math.inf
    return end if math.isfinite(end) else -math.inf


def _qos_dict(topic: Topic) -> dict[str, int]:
    qos = topic.qos
    return {"history": int(qos.history), "depth": int(qos.depth),
            "reliability": int(qos.reliability), "durability": int(qos.durability)}


def parse_counters(msg: Any) -> dict[str, int] | None:
    """The plant counters of a DiagnosticArray (status ``pam_plant``), or None."""
    status = parse_plant_status(msg)
    if status is None:
        return None
    counters = {}
    for key in COUNTERS:
        try:
            counters[key] = int(status[key])
        except (KeyError, ValueError):
            continue
    return counters


class MonitorNode(Node):
    """rclpy node ``pam_monitor``."""

    NODE_NAME = MONITOR_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(MONITOR_NODE, **kwargs)
        self._store = declare_node_parameters(self, P.MONITOR_NODE)
        # One lock for the throw state: data callbacks, timer, service and close()
        # may run on different executor threads.
        self._lock = threading.RLock()
        data_group = MutuallyExclusiveCallbackGroup()
        self._throw: _OpenThrow | None = None
        self._pending: _Pending | None = None
        self._pre_roll: deque[_Item] = deque()
        self._latest_plan: dict[str, tuple[_Item, dict[str, Any]]] = {}
        self._latest_counters: dict[str, int] | None = None
        self._done_ids: deque[str] = deque(maxlen=100)
        self._last_summary: dict[str, Any] | None = None
        self._record_error_logged = False
        self._malformed = 0
        self._jobs: queue.Queue[tuple[ThrowRecord, dict[str, Any], list] | None] = queue.Queue()
        self._worker = threading.Thread(target=self._finalise_loop, name="record-writer",
                                        daemon=True)
        self._worker.start()

        record_dir = self._store.get("record_dir")
        for path in recover_partials(record_dir, self.get_logger().warning):
            self.get_logger().warning(f"salvaged an interrupted record: {path}")
            try:  # done: its replayed (transient-local) started event must not reopen it
                self._done_ids.append(str(json.loads((path / "summary.json").read_text())
                                          ["throw_id"]))
            except (OSError, ValueError, KeyError):
                pass

        self._error_pub = self.create_publisher(TRACKING_ERROR.type, TRACKING_ERROR.name,
                                                TRACKING_ERROR.qos)
        self._error_topic = self.resolve_topic_name(TRACKING_ERROR.name)
        self._subscriptions_in: list[Any] = []
        # Every project topic but our own output, which is written to the bag as it is
        # published (its DDS loopback could come after the throw closed).
        for topic in TOPICS:
            if topic is TRACKING_ERROR:
                continue
            resolved = self.resolve_topic_name(topic.name)
            self._subscriptions_in.append(self.create_subscription(
                topic.type, topic.name,
                lambda data, info, t=topic, n=resolved: self._on_message(t, n, data, info),
                recorder_qos(topic), raw=True, callback_group=data_group,
                # No QoS-event handlers: each is one more entity in every wait of the
                # executor, which wakes ~500 times a second for the plant's streams.
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
        self.create_timer(TIMER_PERIOD, self._on_timer, callback_group=data_group)
        self.create_service(LAST_SUMMARY.type, LAST_SUMMARY.name, self._on_last_summary,
                            qos_profile=SERVICE_QOS,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(
            f"monitor up: records in '{record_dir}', end margin "
            f"{self._store.get('end_margin'):g} s, pre-roll {self._store.get('pre_roll'):g} s")

    # ------------------------------------------------------------------ helpers

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _log_record_error(self, text: str) -> None:
        # Logged once while the folder stays unwritable; again after a success.
        with self._lock:
            first = not self._record_error_logged
            self._record_error_logged = True
        if first:
            self.get_logger().error(text)
        else:
            self.get_logger().debug(text)

    # --------------------------------------------------------------- callbacks

    def _on_message(self, topic: Topic, name: str, data: bytes, info: dict[str, Any]) -> None:
        received = int(info.get("received_timestamp") or time.time_ns())
        published = int(info.get("source_timestamp") or received)
        item = _Item(topic, name, bytes(data), received, published)
        if topic.name in _CONTROL_TOPICS:
            try:
                item.msg  # noqa: B018 - decode now: a torn control message is dropped here
            except Exception as err:  # a torn message must not stop the monitor
                self._malformed += 1
                self.get_logger().warning(f"cannot decode a message on {name}: {err}",
                                          throttle_duration_sec=5.0)
                return
        with self._lock:
            if topic is PLAN_REFERENCE or topic is PLAN_PAM:
                try:
                    self._latest_plan[topic.name] = (item, parse_trajectory(item.msg))
                except (TypeError, ValueError) as err:
                    self.get_logger().warning(f"bad trajectory on {name}: {err}")
            elif topic is DIAGNOSTICS:
                counters = parse_counters(item.msg)
                if counters is not None:
                    self._latest_counters = counters
            if topic is PLAN_EVENTS:
                self._on_event(item)
            elif self._throw is not None:
                self._take(item)
            else:
                self._buffer(item)
            if self._pending is not None and topic in (PLAN_REFERENCE, PLAN_PAM):
                self._try_open(self._now())

    def _buffer(self, item: _Item) -> None:
        self._pre_roll.append(item)
        horizon = item.received_ns - int(self._store.get("pre_roll") * 1e9)
        while self._pre_roll and self._pre_roll[0].received_ns < horizon:
            self._pre_roll.popleft()

    def _take(self, item: _Item) -> None:
        """Record ``item`` in the open throw and feed the tracker."""
        throw = self._throw
        assert throw is not None
        throw.record.write(item.name, item.data, item.received_ns, item.published_ns)
        tracker = throw.tracker
        topic = item.topic
        try:
            msg = item.msg
            if topic is JOINT_STATES:
                stamp, theta, theta_dot = parse_joint_state(msg)
                throw.newest_joint_stamp = max(throw.newest_joint_stamp, stamp)
                i = list(msg.name).index(JOINT_NAME)
                effort = float(msg.effort[i]) if len(msg.effort) > i else float("nan")
                sample = tracker.add_joint_state(stamp, theta, theta_dot, effort)
                if sample is not None:
                    error = joint_state_msg(sample.stamp, sample.error_theta,
                                            sample.error_theta_dot, 0.0)
                    error.effort = []
                    self._error_pub.publish(error)
                    now_ns = time.time_ns()
                    throw.record.write(self._error_topic, serialize_message(error), now_ns)
            elif topic is PAM_PRESSURE:
                tracker.add_pressure(*parse_pressure(msg))
            elif topic is PRESSURE_COMMAND:
                tracker.add_pressure_command(*parse_pressure(msg))
            elif topic is MOTOR_COMMAND:
                tracker.add_motor_command(*parse_motor_command(msg))
            elif topic is DIAGNOSTICS:
                counters = parse_counters(msg)
                if counters is not None:
                    tracker.add_counters(counters)
        except Exception as err:  # undecodable or malformed: counted, never fatal
            self._malformed += 1
            self.get_logger().warning(f"ignored a malformed message on {item.name}: {err}",
                                      throttle_duration_sec=5.0)

    def _on_event(self, item: _Item) -> None:
        try:
            event = parse_event(item.msg)
        except MessageError as err:
            self.get_logger().warning(f"ignored a plan event: {err}")
            if self._throw is not None:
                self._take(item)
            return
        kind, throw_id = event.get("event"), str(event.get("throw_id"))
        throw = self._throw
        if kind == "started":
            if throw_id in self._done_ids or (throw and throw.tracker.plan.throw_id == throw_id):
                return  # a replay (transient local) of a throw already handled
            if _ended_before(event, self._now()):
                # A replay for a monitor (re)started after that throw ended: nothing of it is
                # left to record (it would only make an empty duplicate record).
                self.get_logger().info(f"ignored the started event of throw {throw_id}: "
                                       "it ended before this monitor heard of it")
                self._done_ids.append(throw_id)
                return
            if throw is not None:
                self._close(END_ABORTED, f"superseded by throw {throw_id}")
            self._pending = _Pending(event, self._now(), item)
            self._try_open(self._now())
            return
        if throw is not None and throw.tracker.plan.throw_id == throw_id:
            self._take(item)
            if isinstance(event.get("execution_stats"), dict):
                throw.tracker.execution_stats = event["execution_stats"]
            if kind == "finished":
                throw.finished = True
                self._check_end(self._now())
            elif kind == "aborted":
                throw.abort = _Abort(str(event.get("reason") or "aborted by the planner"),
                                     _end_time(event), self._now())
                self._check_end(self._now())
            return
        if self._pending is not None and self._pending.event.get("throw_id") == throw_id:
            if kind == "aborted":
                self.get_logger().warning(f"throw {throw_id} aborted before its plan arrived: "
                                          f"{event.get('reason')}")
                self._pending = None
                self._done_ids.append(throw_id)
            else:
                self._pending.later_events.append(kind)
            return
        if throw is not None:
            self._take(item)  # an event of another throw: still part of this record
        else:
            self._buffer(item)

    def _matching_plan(self, topic: Topic, start: float, period: float) -> dict | None:
        entry = self._latest_plan.get(topic.name)
        if entry is None or abs(entry[1]["start"] - start) > 0.5 * period:
            return None
        return entry[1]

    def _try_open(self, now: float) -> None:
        """Open the pending throw once its plan is here (or give up after PLAN_WAIT)."""
        pending = self._pending
        if pending is None:
            return
        event = pending.event
        throw_id = str(event.get("throw_id"))
        try:
            start, period = float(event["start_time"]), float(event["period"])
            end = start + int(event["horizon"]) * period
        except (KeyError, TypeError, ValueError) as err:
            self.get_logger().error(f"cannot track throw {throw_id}: bad started event ({err})")
            self._pending = None
            return
        if end + self._store.get("end_margin") < now:
            self.get_logger().info(f"ignored the started event of throw {throw_id}: it ended "
                                   f"{now - end:.1f} s ago")
            self._pending = None
            self._done_ids.append(throw_id)
            return
        reference = self._matching_plan(PLAN_REFERENCE, start, period)
        pam = self._matching_plan(PLAN_PAM, start, period)
        waited = now - pending.since
        if reference is None or (pam is None and waited < PLAN_WAIT):
            if waited >= PLAN_WAIT:
                self.get_logger().error(f"cannot track throw {throw_id}: its plan reference "
                                        f"did not arrive within {PLAN_WAIT:g} s")
                self._pending = None
                self._done_ids.append(throw_id)
            return
        try:
            plan = plan_from_messages(event, reference, pam, PAM_CHANNELS, mpa_from_pa)
        except PlanError as err:
            self.get_logger().error(f"cannot track throw {throw_id}: {err}")
            self._pending = None
            self._done_ids.append(throw_id)
            return
        if pam is None:
            self.get_logger().warning(f"throw {throw_id}: no plan/pam; planned pressures unknown")
        self._pending = None
        self._open(plan, event, pending)

    def _open(self, plan: ThrowPlan, event: dict[str, Any], pending: _Pending) -> None:
        tracker = ThrowTracker(plan, tau_motor_max=self._store.get("model.tau_motor_max"))
        tracker.set_baseline_counters(self._latest_counters)
        record = ThrowRecord(self._store.get("record_dir"), plan.mode, started=event,
                             log=self._log_record_error)
        for topic in TOPICS:
            record.add_topic(self.resolve_topic_name(topic.name), topic.type_name,
                             _qos_dict(topic))
        self._throw = _OpenThrow(tracker, record)
        # The plan messages first (they may predate the pre-roll), then the buffer
        # in arrival order, then the started event itself. Buffered plans and events
        # of other throws (e.g. transient-local replays of old ones) stay out.
        backlog = [item for item in self._pre_roll if self._belongs(item, plan)]
        self._pre_roll.clear()
        in_backlog = {id(item) for item in backlog}
        plans = [entry[0] for entry in self._latest_plan.values()
                 if id(entry[0]) not in in_backlog
                 and abs(entry[1]["start"] - plan.start_time) <= 0.5 * plan.period]
        for item in sorted(plans, key=lambda i: i.received_ns) + backlog + [pending.item]:
            self._take(item)
        if "finished" in pending.later_events:
            self._throw.finished = True
        self.get_logger().info(
            f"throw {plan.throw_id} ({plan.mode}, {plan.execution}): tracking {plan.horizon} "
            f"steps from t={plan.start_time:.3f} s, "
            + (f"recording to {record.partial_path}" if record.ok
               else "not recording (record folder unusable, error logged once)"))

    @staticmethod
    def _belongs(item: _Item, plan: ThrowPlan) -> bool:
        """False for a buffered plan or event of another throw than ``plan``'s."""
        if item.topic is PLAN_EVENTS:
            try:
                return str(parse_event(item.msg).get("throw_id")) == plan.throw_id
            except MessageError:
                return False
        if item.topic is PLAN_REFERENCE or item.topic is PLAN_PAM:
            stamp = item.msg.header.stamp
            return abs(stamp.sec + stamp.nanosec * 1e-9 - plan.start_time) <= 0.5 * plan.period
        return True

    def _check_end(self, now: float) -> None:
        throw = self._throw
        if throw is None:
            return
        plan = throw.tracker.plan
        late = now > plan.end_time + self._store.get("end_margin")
        if throw.abort is not None:
            # Closed once the samples up to the abort are in (the one the planner judged,
            # too), or close_delay after the event if none come (a plant that died).
            if throw.newest_joint_stamp >= throw.abort.end_time or \
                    now >= throw.abort.heard_at + self._store.get("close_delay"):
                self._close(END_ABORTED)
        elif throw.finished:
            if throw.closable_at is None and (throw.tracker.has_step(plan.horizon) or late):
                throw.closable_at = now
            if throw.closable_at is not None and \
                    now >= throw.closable_at + self._store.get("close_delay"):
                self._close(END_FINISHED)
        elif late:
            self._close(END_TIMEOUT, f"no 'finished' event within "
                        f"{self._store.get('end_margin'):g} s after the horizon")

    def _on_timer(self) -> None:
        with self._lock:
            now = self._now()
            if self._pending is not None:
                self._try_open(now)
            self._check_end(now)
            throw = self._throw
            if throw is not None and now - throw.flushed_at >= FLUSH_PERIOD:
                throw.flushed_at = now
                throw.record.flush()

    def _close(self, reason: str, detail: str = "") -> None:
        """Close the open throw (as the planner's abort if one came: that reason wins) and
        hand its record to the writer thread."""
        throw = self._throw
        if throw is None:
            return
        self._throw = None
        if throw.abort is not None:  # aborted by the planner, only its last samples awaited
            reason, detail = END_ABORTED, throw.abort.reason
        tracker = throw.tracker
        tracker.close(reason, detail)
        self._done_ids.append(tracker.plan.throw_id)
        summary = tracker.summary()
        summary["malformed_messages"] = self._malformed
        self.get_logger().info(
            f"throw {tracker.plan.throw_id} closed ({reason}{': ' + detail if detail else ''}): "
            f"{summary['samples']}/{summary['expected_samples']} samples, mean |e_theta| = "
            + (f"{summary['mean_abs_error_theta_rad'] * 1e3:.3f} mrad"
               if summary["mean_abs_error_theta_rad"] is not None else "n/a"))
        self._jobs.put((throw.record, summary, tracker.rows()))

    def _finalise_loop(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                record, summary, rows = job
                self._finalise(record, summary, rows)
            except Exception as err:  # the writer thread must survive any one record
                self.get_logger().error(f"finalising a record failed: {err!r}")
            finally:
                self._jobs.task_done()

    def _finalise(self, record: ThrowRecord, summary: dict[str, Any], rows: list) -> None:
        path = record.finalise(summary, rows)
        if path is not None:
            summary = dict(record.written_summary or summary)
            self.get_logger().info(f"record written: {path}")
        else:
            summary = dict(summary, record_path=None, record_error=record.error)
        with self._lock:
            if path is not None:
                self._record_error_logged = False  # a later failure is news again
            self._last_summary = summary

    def _on_last_summary(self, request: Any, response: Any) -> Any:
        with self._lock:
            summary = self._last_summary
        if summary is None:
            response.success = False
            response.message = NO_SUMMARY
        else:
            response.success = True
            response.message = json.dumps(summary, allow_nan=False)
        return response

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Finalise the open throw as stopped and wait for every record to be written
        (called by :func:`run_node` after SIGTERM/SIGINT, the executor stopped). What DDS
        delivered before the signal goes into the record first."""
        for subscription in self._subscriptions_in:
            take_delivered(subscription, DRAIN_LIMIT)
        with self._lock:
            if self._throw is not None:
                self._close(END_STOPPED, "the monitor was shut down mid-throw")
        self._jobs.put(None)
        self._worker.join(timeout=60.0)

    @property
    def last_summary(self) -> dict[str, Any] | None:
        with self._lock:
            return self._last_summary


def main(args: list[str] | None = None) -> None:
    """Entry point of ``pam-monitor`` / ``ros2 run pam_hybrid monitor``."""
    run_node(MonitorNode, args)


if __name__ == "__main__":
    main()
