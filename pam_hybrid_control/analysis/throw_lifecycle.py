"""The monitor's throw lifecycle: which messages open a throw, what its record holds, when it ends.

Pure Python (no ROS): the monitor node hands over every message it receives as a
:class:`Received` (role, CDR bytes for the record, content parsed on demand) with the
time of its clock, and gets the results through the callbacks given to
:class:`ThrowLifecycle`. Times are s of the monitor's ROS clock (the simulated clock of
a lockstep plant when the monitor runs with ``use_sim_time``, else the system clock)
unless named ``_ns``; a received message's ``received_ns`` is on that clock too.

- **Opening.** A ``started`` event on plan/events opens a throw once the plan/reference
  of the same start (:func:`~pam_hybrid_control.analysis.tracking.same_step`) is here, and
  plan/pam too or :data:`PLAN_WAIT` after the event without it; the three may arrive in
  any order (a ``finished`` event that comes before the plan is remembered). The record
  then gets the plan messages, the messages of the last ``pre_roll`` s in arrival order
  (without plans and events of other throws) and the started event itself.
- **Ignored started events.** Those of a throw already handled or open (transient-local
  replays, records salvaged at startup: :meth:`ThrowLifecycle.mark_done`) and those of a
  throw that was over before the monitor heard of it. A clock at 0 is not set yet (a
  ROS clock on sim time before its first ``/clock``): a started event heard then waits,
  and is judged once the clock is set.
- **Progress.** The planner's ``progress`` events (a solve under way, no throw id) are
  ignored: they open, close and join no record.
- **Superseded.** A started event while a throw is open closes that one as aborted.
- **Closing.** ``finished``: once the last plan step has a sample and, if the plant
  reports diagnostics, one stamped at or after the horizon is in (so that the counters
  cover the whole throw: the plant publishes late commands at most every 50 ms and at
  2 Hz), or ``end_margin`` after the horizon; then ``close_delay``. ``aborted``: once
  the joint states up to the abort's ``end_time`` are in, or ``close_delay`` after the
  event. ``timeout``: ``end_margin`` after the horizon without ``finished``, and when
  the clock stands still for :data:`CLOCK_STALL_LIMIT` s of wall time during a throw
  (the simulated clock stops with its plant, and every wait above would then last for
  ever): the lifecycle's only wait on the wall clock. ``stopped``:
  :meth:`ThrowLifecycle.shutdown`.
- **Errors.** A message its parser rejects is counted in ``malformed_messages``; an
  exception of our own code while tracking is logged with its traceback and counted in
  ``internal_errors``; both counts go into each summary.
"""

from __future__ import annotations

import math
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

from pam_hybrid_control.analysis.tracking import (
    END_ABORTED,
    END_FINISHED,
    END_STOPPED,
    END_TIMEOUT,
    PlanError,
    Sample,
    ThrowPlan,
    ThrowTracker,
    plan_from_messages,
    same_step,
)
from pam_hybrid_control.recording.record import ThrowRecord
from pam_hybrid_msgs_py.wire import PAM_CHANNELS, PROGRESS_EVENT, mpa_from_pa

__all__ = ["Role", "Received", "MalformedMessage", "UndecodableMessage", "ClosedThrow",
           "ThrowLifecycle", "PLAN_WAIT", "FLUSH_PERIOD", "WARNING_INTERVAL",
           "CLOCK_STALL_LIMIT", "LATE_SAMPLES_LIMIT"]

# A started event whose plan has not arrived after this long is tracked without the
# pressure side of the plan (if the reference is there) or dropped.
PLAN_WAIT = 1.0  # s
# How often the open record's bag is flushed to its file: a killed monitor loses at most
# this much of a throw (recording.record.recover_partials salvages the rest).
FLUSH_PERIOD = 0.5  # s
# A warning repeated at the streams' rate (malformed messages, internal errors) is
# logged at most this often; every occurrence is counted.
WARNING_INTERVAL = 5.0  # s
# A throw is closed when the monitor's clock has not moved for this long in wall time: a
# simulated clock stops when its plant dies (a lockstep plant waits on a silent planner
# for command_timeout only, then goes on at its pace). Long enough that a plant process
# starved by a busy machine is not taken for a dead one.
CLOCK_STALL_LIMIT = 5.0  # s of wall time
# A throw without a 'finished' event whose samples (or the plant's diagnostics) have not
# reached its horizon end_margin after it waits up to this much longer for them: a wall-mode
# plant whose node was held inside DDS (Fast DDS's shared-memory health check of a killed
# planner: 1-3 s) publishes what its physics ran meanwhile late, in a burst.
LATE_SAMPLES_LIMIT = 5.0  # s
# Throw ids remembered as done, so that their replayed started events are ignored.
DONE_MEMORY = 100


class Role(Enum):
    """What a received message is to the lifecycle (one per subscribed project topic)."""

    JOINT_STATES = "joint_states"
    PAM_PRESSURE = "pam_pressure"
    PRESSURE_COMMAND = "pressure_command"
    MOTOR_COMMAND = "motor_command"
    PLAN_REFERENCE = "plan_reference"
    PLAN_PAM = "plan_pam"
    PLAN_EVENTS = "plan_events"
    DIAGNOSTICS = "diagnostics"
    OTHER = "other"  # recorded, never parsed


_PLANS = frozenset({Role.PLAN_REFERENCE, Role.PLAN_PAM})
# Parsed as they arrive (they change the lifecycle's state); the streams are parsed
# only when an open throw takes them.
_CONTROL = _PLANS | {Role.PLAN_EVENTS, Role.DIAGNOSTICS}


class MalformedMessage(ValueError):
    """A message that its parser rejects (wrong joint, missing field, bad JSON)."""


class UndecodableMessage(MalformedMessage):
    """Bytes that are not a message of the topic's type (torn CDR): never recorded
    when they arrive on a control topic."""


_UNPARSED = object()


@dataclass
class Received:
    """One received message.

    ``parse()`` gives its content, by role: JOINT_STATES (stamp s, theta rad, theta_dot
    rad/s, effort N m or NaN); PAM_PRESSURE and PRESSURE_COMMAND (stamp s, MPa);
    MOTOR_COMMAND (stamp s, N m); PLAN_REFERENCE and PLAN_PAM the
    ``pam_hybrid_msgs_py.parse_trajectory`` dict (pressures in Pa); PLAN_EVENTS the
    event dict; DIAGNOSTICS (stamp s of plant time, the plant counters of
    :func:`~pam_hybrid_control.analysis.tracking.counters_from_status`) or None. It
    raises :class:`MalformedMessage` (or :class:`UndecodableMessage`) for a bad message
    and is called at most once successfully (most stream messages between throws only
    pass through the pre-roll and are never parsed).
    """

    role: Role
    name: str  # the resolved topic name, as recorded
    data: bytes  # CDR
    received_ns: int
    published_ns: int
    parse: Callable[[], Any]
    _content: Any = field(default=_UNPARSED, repr=False)

    @property
    def content(self) -> Any:
        """The parsed content (see the class docstring)."""
        if self._content is _UNPARSED:
            self._content = self.parse()
        return self._content


class Log(Protocol):
    """Where the lifecycle reports (the node's logger)."""

    def info(self, text: str) -> object: ...
    def warning(self, text: str) -> object: ...
    def error(self, text: str) -> object: ...


@dataclass(frozen=True)
class ClosedThrow:
    """A throw that ended: its record (still to be finalised), summary and tracking rows."""

    record: ThrowRecord
    summary: dict[str, Any]
    rows: list[dict[str, Any]]


@dataclass(frozen=True)
class _Abort:
    reason: str
    end_time: float  # s, the planner's time of the abort (-inf: not given)
    heard_at: float  # s


@dataclass
class _OpenThrow:
    tracker: ThrowTracker
    record: ThrowRecord
    finished: bool = False
    closable_at: float | None = None  # s: when the close_delay started
    flushed_at: float = -math.inf  # s
    abort: _Abort | None = None  # the planner's abort, its last samples still to come
    newest_joint_stamp: float = -math.inf  # s, plant time of the newest joint state taken
    newest_status_stamp: float = -math.inf  # s, plant time of the newest diagnostics taken
    baseline_stamp: float = -math.inf  # s, plant time of the status the counters start at


@dataclass
class _Pending:
    event: dict[str, Any]
    since: float | None  # s; None: heard before the clock was set
    item: Received
    later_events: list[str] = field(default_factory=list)  # e.g. finished before the plan


def _clock_set(now: float) -> bool:
    """False for a clock that reads 0: a ROS clock on sim time before its first /clock."""
    return now > 0.0


def _ended_before(event: dict[str, Any], now: float) -> bool:
    """True if the throw of a started ``event`` had ended by ``now`` (False if the event
    cannot tell; it is then judged when the throw is opened)."""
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


class ThrowLifecycle:
    """The monitor's state: at most one open throw, one pending started event, the pre-roll.

    ``setting(name)`` reads a parameter of the monitor (``pre_roll``, ``end_margin``,
    ``close_delay`` s, ``model.tau_motor_max`` N m) at each use, so that changes apply.
    ``open_record(plan, started_event)`` makes the record of a throw being opened.
    ``on_sample(sample)`` is called for each joint state aligned with the plan; it may
    return a message published about it, ``(topic name, CDR bytes, time ns)``, which is
    recorded right after it. ``on_closed`` receives each throw that ends.
    """

    def __init__(self, setting: Callable[[str], Any],
                 open_record: Callable[[ThrowPlan, dict[str, Any]], ThrowRecord],
                 on_sample: Callable[[Sample], tuple[str, bytes, int] | None],
                 on_closed: Callable[[ClosedThrow], None], log: Log) -> None:
        self._setting = setting
        self._open_record = open_record
        self._on_sample = on_sample
        self._on_closed = on_closed
        self._log = log
        self._throw: _OpenThrow | None = None
        self._pending: _Pending | None = None
        self._pre_roll: deque[Received] = deque()
        self._latest_plan: dict[Role, tuple[Received, dict[str, Any]]] = {}
        # The newest plant status (stamp s, counters); None: the plant reported none yet.
        self._latest_status: tuple[float, dict[str, float]] | None = None
        self._done_ids: deque[str] = deque(maxlen=DONE_MEMORY)
        self._warned_at: dict[str, float] = {}
        self._clock_moved: tuple[float, float] | None = None  # (clock s, wall s) it last moved
        self.malformed_messages = 0
        self.internal_errors = 0

    # ---------------------------------------------------------------- queries
    @property
    def open_throw_id(self) -> str | None:
        """The id of the throw being recorded, or None."""
        return self._throw.tracker.plan.throw_id if self._throw is not None else None

    @property
    def pending_throw_id(self) -> str | None:
        """The id of a started throw whose plan is awaited, or None."""
        return str(self._pending.event.get("throw_id")) if self._pending is not None else None

    # ------------------------------------------------------------------ input
    def mark_done(self, throw_id: str) -> None:
        """Remember ``throw_id`` as recorded (e.g. salvaged): its started event is ignored."""
        self._done_ids.append(str(throw_id))

    def on_message(self, item: Received, now: float) -> None:
        """Take one received message."""
        if item.role in _CONTROL:
            try:
                item.content  # noqa: B018 - parse now: a torn control message is dropped here
            except UndecodableMessage as err:
                self.malformed_messages += 1
                self._warn_throttled("undecodable",
                                     f"cannot decode a message on {item.name}: {err}", now)
                return
            except MalformedMessage:
                pass  # judged below, by role
        if item.role is Role.PLAN_EVENTS:
            self._on_event(item, now)
            return
        if item.role in _PLANS or item.role is Role.DIAGNOSTICS:
            self._note_state(item)
        if self._throw is not None:
            self._take(item, now)
        else:
            self._buffer(item)
        if self._pending is not None and item.role in _PLANS:
            self._try_open(now)

    def on_timer(self, now: float, wall: float | None = None) -> None:
        """Open a pending throw whose plan came or close one that ended; flush the record.

        ``wall`` [s] is a steady wall clock (any origin): with it, a throw is closed when
        ``now`` stood still for :data:`CLOCK_STALL_LIMIT` s of it. None: ``now`` is a wall
        clock itself (no simulated time), nothing to watch."""
        if wall is not None:
            self._watch_clock(now, wall)
        if self._pending is not None:
            self._try_open(now)
        self._check_end(now)
        throw = self._throw
        if throw is not None and now - throw.flushed_at >= FLUSH_PERIOD:
            throw.flushed_at = now
            throw.record.flush()

    def shutdown(self) -> None:
        """Close the open throw, if any, as stopped (the monitor is shutting down)."""
        if self._throw is not None:
            self._close(END_STOPPED, "the monitor was shut down mid-throw")

    def internal_error(self, what: str, now: float) -> None:
        """Count an exception of our own code and log it with its traceback; call it from
        the ``except`` block that caught it."""
        self.internal_errors += 1
        self._warn_throttled("internal", f"internal error {what} (internal_errors: "
                             f"{self.internal_errors}):\n{traceback.format_exc()}", now,
                             level=self._log.error)

    # ---------------------------------------------------------------- helpers
    def _watch_clock(self, now: float, wall: float) -> None:
        """Close the open throw if the clock has not moved for CLOCK_STALL_LIMIT of wall."""
        if self._clock_moved is None or now != self._clock_moved[0]:
            self._clock_moved = (now, wall)
            return
        still = wall - self._clock_moved[1]
        if self._throw is not None and still >= CLOCK_STALL_LIMIT:
            self._close(END_TIMEOUT, f"the clock stood still at {now:.3f} s for {still:.1f} s "
                        "of wall time (its plant stopped?)")

    def _warn_throttled(self, key: str, text: str, now: float,
                        level: Callable[[str], object] | None = None) -> None:
        last = self._warned_at.get(key)
        if last is not None and now - last < WARNING_INTERVAL:
            return
        self._warned_at[key] = now
        (level or self._log.warning)(text)

    def _note_state(self, item: Received) -> None:
        """Keep the newest plan message of each kind and the newest plant counters."""
        try:
            content = item.content
        except MalformedMessage as err:
            self._log.warning(f"bad message on {item.name} (recorded, not used): {err}")
            return
        if item.role is Role.DIAGNOSTICS:
            if content is not None:
                if self._latest_status is None or content[0] >= self._latest_status[0]:
                    self._latest_status = content
        else:
            self._latest_plan[item.role] = (item, content)

    def _buffer(self, item: Received) -> None:
        self._pre_roll.append(item)
        horizon = item.received_ns - int(self._setting("pre_roll") * 1e9)
        while self._pre_roll and self._pre_roll[0].received_ns < horizon:
            self._pre_roll.popleft()

    def _take(self, item: Received, now: float) -> None:
        """Record ``item`` in the open throw and feed the tracker."""
        throw = self._throw
        assert throw is not None
        throw.record.write(item.name, item.data, item.received_ns, item.published_ns)
        try:
            self._track(throw, item)
        except MalformedMessage as err:
            self.malformed_messages += 1
            self._warn_throttled("malformed",
                                 f"ignored a malformed message on {item.name}: {err}", now)
        except Exception:  # a bug of ours must not stop the recording: counted, logged
            self.internal_error(f"tracking a message on {item.name}", now)

    def _track(self, throw: _OpenThrow, item: Received) -> None:
        tracker, role = throw.tracker, item.role
        if role is Role.JOINT_STATES:
            stamp, theta, theta_dot, effort = item.content
            throw.newest_joint_stamp = max(throw.newest_joint_stamp, stamp)
            sample = tracker.add_joint_state(stamp, theta, theta_dot, effort)
            if sample is not None:
                published = self._on_sample(sample)
                if published is not None:
                    throw.record.write(*published)
        elif role is Role.PAM_PRESSURE:
            tracker.add_pressure(*item.content)
        elif role is Role.PRESSURE_COMMAND:
            tracker.add_pressure_command(*item.content)
        elif role is Role.MOTOR_COMMAND:
            tracker.add_motor_command(*item.content)
        elif role is Role.DIAGNOSTICS and item.content is not None:
            stamp, counters = item.content
            if stamp < tracker.plan.start_time:
                if stamp > throw.baseline_stamp:  # from before the throw, heard late
                    throw.baseline_stamp = stamp
                    tracker.set_baseline_counters(counters)
            else:
                throw.newest_status_stamp = max(throw.newest_status_stamp, stamp)
                tracker.add_counters(counters)

    def _on_event(self, item: Received, now: float) -> None:
        try:
            event = item.content
        except MalformedMessage as err:
            self._log.warning(f"ignored a plan event: {err}")
            if self._throw is not None:
                self._take(item, now)
            return
        kind, throw_id = event.get("event"), str(event.get("throw_id"))
        if kind == PROGRESS_EVENT:
            return
        throw = self._throw
        if kind == "started":
            self._on_started(item, event, throw_id, now)
            return
        if throw is not None and throw.tracker.plan.throw_id == throw_id:
            self._take(item, now)
            if isinstance(event.get("execution_stats"), dict):
                throw.tracker.execution_stats = event["execution_stats"]
            if kind == "finished":
                throw.finished = True
                self._check_end(now)
            elif kind == "aborted":
                throw.abort = _Abort(str(event.get("reason") or "aborted by the planner"),
                                     _end_time(event), now)
                self._check_end(now)
            return
        if self._pending is not None and self.pending_throw_id == throw_id:
            if kind == "aborted":
                self._log.warning(f"throw {throw_id} aborted before its plan arrived: "
                                  f"{event.get('reason')}")
                self._pending = None
                self.mark_done(throw_id)
            else:
                self._pending.later_events.append(kind)
            return
        if throw is not None:
            self._take(item, now)  # an event of another throw: still part of this record
        else:
            self._buffer(item)

    def _on_started(self, item: Received, event: dict[str, Any], throw_id: str,
                    now: float) -> None:
        if throw_id in self._done_ids or self.open_throw_id == throw_id:
            return  # a replay (transient local) of a throw already handled
        if _clock_set(now) and _ended_before(event, now):
            # A replay for a monitor (re)started after that throw ended: nothing of it is
            # left to record (it would only make an empty duplicate record).
            self._log.info(f"ignored the started event of throw {throw_id}: it ended "
                           f"before this monitor heard of it (at {now:.3f} s)")
            self.mark_done(throw_id)
            return
        if self._throw is not None:
            self._close(END_ABORTED, f"superseded by throw {throw_id}")
        if not _clock_set(now):
            self._log.info(f"throw {throw_id} heard before this monitor's clock was set "
                           "(use_sim_time without /clock yet?): judged once it is")
        self._pending = _Pending(event, now if _clock_set(now) else None, item)
        self._try_open(now)

    def _matching_plan(self, role: Role, start: float, period: float) -> dict[str, Any] | None:
        entry = self._latest_plan.get(role)
        if entry is None or not same_step(entry[1]["start"], start, period):
            return None
        return entry[1]

    def _give_up(self, throw_id: str, text: str, level: Callable[[str], object]) -> None:
        level(text)
        self._pending = None
        self.mark_done(throw_id)

    def _try_open(self, now: float) -> None:
        """Open the pending throw once its plan is here (or give up after PLAN_WAIT)."""
        pending = self._pending
        if pending is None or not _clock_set(now):
            return
        if pending.since is None:  # heard before the clock was set: waits from now on
            pending.since = now
        event = pending.event
        throw_id = str(event.get("throw_id"))
        try:
            start, period = float(event["start_time"]), float(event["period"])
            end = start + int(event["horizon"]) * period
        except (KeyError, TypeError, ValueError) as err:
            self._log.error(f"cannot track throw {throw_id}: bad started event ({err})")
            self._pending = None
            return
        if end + self._setting("end_margin") < now:
            self._give_up(throw_id, f"ignored the started event of throw {throw_id}: it ended "
                          f"{now - end:.1f} s ago", self._log.info)
            return
        reference = self._matching_plan(Role.PLAN_REFERENCE, start, period)
        pam = self._matching_plan(Role.PLAN_PAM, start, period)
        waited = now - pending.since
        if reference is None or (pam is None and waited < PLAN_WAIT):
            if waited >= PLAN_WAIT:
                self._give_up(throw_id, f"cannot track throw {throw_id}: its plan reference "
                              f"did not arrive within {PLAN_WAIT:g} s", self._log.error)
            return
        try:
            plan = plan_from_messages(event, reference, pam, PAM_CHANNELS, mpa_from_pa)
        except PlanError as err:
            self._give_up(throw_id, f"cannot track throw {throw_id}: {err}", self._log.error)
            return
        if pam is None:
            self._log.warning(f"throw {throw_id}: no plan/pam; planned pressures unknown")
        self._pending = None
        self._open(plan, pending, now)

    def _open(self, plan: ThrowPlan, pending: _Pending, now: float) -> None:
        tracker = ThrowTracker(plan, tau_motor_max=self._setting("model.tau_motor_max"))
        if self._latest_status is not None:
            tracker.set_baseline_counters(self._latest_status[1])
        record = self._open_record(plan, pending.event)
        self._throw = _OpenThrow(tracker, record, baseline_stamp=(
            self._latest_status[0] if self._latest_status is not None else -math.inf))
        # The plan messages first (they may predate the pre-roll), then the buffer
        # in arrival order, then the started event itself. Buffered plans and events
        # of other throws (e.g. transient-local replays of old ones) stay out.
        backlog = [item for item in self._pre_roll if self._belongs(item, plan)]
        self._pre_roll.clear()
        in_backlog = {id(item) for item in backlog}
        plans = [item for item, trajectory in self._latest_plan.values()
                 if id(item) not in in_backlog
                 and same_step(trajectory["start"], plan.start_time, plan.period)]
        for item in sorted(plans, key=lambda i: i.received_ns) + backlog + [pending.item]:
            self._take(item, now)
        if "finished" in pending.later_events:
            self._throw.finished = True
        self._log.info(
            f"throw {plan.throw_id} ({plan.mode}, {plan.execution}): tracking {plan.horizon} "
            f"steps from t={plan.start_time:.3f} s, "
            + (f"recording to {record.partial_path}" if record.ok
               else "not recording (record folder unusable, error logged once)"))

    @staticmethod
    def _belongs(item: Received, plan: ThrowPlan) -> bool:
        """False for a buffered plan or event of another throw than ``plan``'s."""
        if item.role is not Role.PLAN_EVENTS and item.role not in _PLANS:
            return True
        try:
            content = item.content
        except MalformedMessage:
            return False
        if item.role is Role.PLAN_EVENTS:
            return str(content.get("throw_id")) == plan.throw_id
        return same_step(content["start"], plan.start_time, plan.period)

    def _check_end(self, now: float) -> None:
        throw = self._throw
        if throw is None:
            return
        plan = throw.tracker.plan
        close_delay = self._setting("close_delay")
        late = now > plan.end_time + self._setting("end_margin")
        if throw.abort is not None:
            # Closed once the samples up to the abort are in (the one the planner judged,
            # too), or close_delay after the event if none come (a plant that died).
            if throw.newest_joint_stamp >= throw.abort.end_time or \
                    now >= throw.abort.heard_at + close_delay:
                self._close(END_ABORTED)
        elif throw.finished:
            # The plant's counters up to the end too, from a plant that reports them.
            counted = self._latest_status is None or \
                throw.newest_status_stamp >= plan.end_time
            if throw.closable_at is None and (
                    (throw.tracker.has_step(plan.horizon) and counted) or late):
                throw.closable_at = now
            if throw.closable_at is not None and now >= throw.closable_at + close_delay:
                self._close(END_FINISHED)
        elif late and not self._plant_behind(throw, now):
            self._close(END_TIMEOUT, f"no 'finished' event within "
                        f"{self._setting('end_margin'):g} s after the horizon")

    def _plant_behind(self, throw: _OpenThrow, now: float) -> bool:
        """The plant's samples, or its diagnostics if it reports them, have not reached the
        horizon yet, and the wait for them is within LATE_SAMPLES_LIMIT."""
        end = throw.tracker.plan.end_time
        behind = throw.newest_joint_stamp < end or (
            self._latest_status is not None and throw.newest_status_stamp < end)
        return behind and now <= end + self._setting("end_margin") + LATE_SAMPLES_LIMIT

    def _close(self, reason: str, detail: str = "") -> None:
        """Close the open throw (as the planner's abort if one came: that reason wins) and
        hand it to ``on_closed``."""
        throw = self._throw
        if throw is None:
            return
        self._throw = None
        if throw.abort is not None:  # aborted by the planner, only its last samples awaited
            reason, detail = END_ABORTED, throw.abort.reason
        tracker = throw.tracker
        tracker.close(reason, detail)
        self.mark_done(tracker.plan.throw_id)
        summary = tracker.summary()
        summary["malformed_messages"] = self.malformed_messages
        summary["internal_errors"] = self.internal_errors
        self._log.info(
            f"throw {tracker.plan.throw_id} closed ({reason}{': ' + detail if detail else ''}): "
            f"{summary['samples']}/{summary['expected_samples']} samples, mean |e_theta| = "
            + (f"{summary['mean_abs_error_theta_rad'] * 1e3:.3f} mrad"
               if summary["mean_abs_error_theta_rad"] is not None else "n/a"))
        self._on_closed(ClosedThrow(throw.record, summary, tracker.rows()))
