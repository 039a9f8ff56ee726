"""Topic and service names, message types, QoS, units and message builders.

Standard message types only. Angles in rad, velocities in rad/s, torques in
N m, pressures in Pa, stamps in ROS time. See docs/interfaces.md for the table.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from typing import Any

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import FluidPressure, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

__all__ = [
    "PACKAGE", "PLANNER_NODE", "PLANT_NODE", "MONITOR_NODE", "JOINT_NAME",
    "PAM_CHANNELS", "Topic", "Service", "JOINT_STATES", "PAM_PRESSURE",
    "PRESSURE_COMMAND", "MOTOR_COMMAND", "PLAN_REFERENCE", "PLAN_PAM", "PLAN_EVENTS",
    "TRACKING_ERROR", "TRACKING_SUMMARY", "DIAGNOSTICS", "CLOCK", "PLAN_THROW", "CANCEL",
    "RESET", "LAST_SUMMARY", "parameter_service", "STREAM_QOS", "CLOCK_QOS",
    "PLAN_QOS", "EVENT_QOS", "SERVICE_QOS", "RECORDER_DEPTH", "recorder_qos", "TOPICS",
    "MONITOR_INPUTS",
    "MessageError", "pa_from_mpa",
    "mpa_from_pa", "to_time", "from_time", "ns_from_time", "time_from_ns", "to_duration",
    "from_duration", "ns_from_duration", "clock_msg", "pressure_msg",
    "parse_pressure",
    "joint_state_msg", "parse_joint_state", "motor_command_msg", "parse_motor_command",
    "trajectory_msg", "parse_trajectory", "event_msg", "parse_event", "parse_plant_status",
    "status_array_msg",
]

from pam_hybrid_msgs_py.wire import (  # noqa: E402,F401  (re-exported)
    JOINT_NAME,
    MONITOR_NODE,
    PA_PER_MPA,
    PACKAGE,
    PAM_CHANNELS,
    PLANNER_NODE,
    PLANT_NODE,
    mpa_from_pa,
    pa_from_mpa,
    to_json,
)


def _keep_last(depth: int, reliability: ReliabilityPolicy,
               durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


# Streams: reliable so the monitor records every sample; deep enough to hold
# the commands sent one lead time ahead of when they apply.
STREAM_QOS = _keep_last(100, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
# The plan: the latest one stays available to late joiners.
PLAN_QOS = _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
# Services: deep enough that a burst of requests is answered (each refused at once
# while a throw runs) instead of dropped; rclpy's default keeps only 10.
SERVICE_QOS = _keep_last(100, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
# A recorder's readers (the monitor): 10 s of a 250 Hz stream. DDS fills a reader's queue
# in its own threads, so a pause of the recording process loses nothing shorter than this;
# the depth of a reader does not affect QoS compatibility.
RECORDER_DEPTH = 2500
# /clock: what ROS's own time source subscribes with (rclpy TimeSource, rclcpp ClockQoS):
# the newest time only, best effort. A lockstep plant repeats it while it waits.
CLOCK_QOS = _keep_last(1, ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)
# Throw events: a few kept for a monitor that starts late.
EVENT_QOS = _keep_last(10, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


@dataclass(frozen=True)
class Topic:
    """A topic: name (relative: remappable, namespaced), type, QoS and units."""

    name: str
    type: Any
    qos: QoSProfile
    units: str

    @property
    def type_name(self) -> str:
        """Full ROS type name, e.g. ``sensor_msgs/msg/JointState``."""
        module = self.type.__module__.split(".")[0]
        return f"{module}/msg/{self.type.__name__}"

    def publisher(self, node: Any, qos: QoSProfile | None = None) -> Any:
        """``node``'s publisher of this topic, with the topic's QoS unless ``qos`` is given."""
        return node.create_publisher(self.type, self.name, self.qos if qos is None else qos)

    def subscription(self, node: Any, callback: Any, **options: Any) -> Any:
        """``node``'s subscription to this topic, with the topic's QoS; ``options`` go to
        ``create_subscription`` (e.g. ``callback_group``)."""
        return node.create_subscription(self.type, self.name, callback, self.qos, **options)


@dataclass(frozen=True)
class Service:
    """A service: name (``~/`` = private to the node that serves it) and type."""

    name: str
    type: Any
    node: str

    @property
    def full_name(self) -> str:
        """The absolute name in the root namespace, e.g. ``/pam_planner/plan_throw``."""
        return "/" + self.relative_name if self.name.startswith("~") else self.name

    @property
    def relative_name(self) -> str:
        """The name a client in the serving node's namespace calls, e.g.
        ``pam_planner/plan_throw``: the client's namespace and remaps apply to it."""
        return self.node + self.name[1:] if self.name.startswith("~") else self.name


JOINT_STATES = Topic("joint_states", JointState, STREAM_QOS,
                     "position rad, velocity rad/s, effort N m (tau_m + tau_p applied)")
PAM_PRESSURE = Topic("pam/pressure", FluidPressure, STREAM_QOS, "fluid_pressure Pa (measured P)")
PRESSURE_COMMAND = Topic("pam/pressure_command", FluidPressure, STREAM_QOS,
                         "fluid_pressure Pa (P_ref); stamp = time it applies at")
MOTOR_COMMAND = Topic("motor/torque_command", JointState, STREAM_QOS,
                      "effort N m (tau_m); stamp = time it applies at")
PLAN_REFERENCE = Topic("plan/reference", JointTrajectory, PLAN_QOS,
                       "positions rad, velocities rad/s, effort N m (tau_m); "
                       "header.stamp = execution start")
PLAN_PAM = Topic("plan/pam", JointTrajectory, PLAN_QOS,
                 "channels pam_pressure Pa, pam_pressure_command Pa, pam_torque N m "
                 "in positions; header.stamp = execution start")
PLAN_EVENTS = Topic("plan/events", String, EVENT_QOS,
                    "JSON: throw id, event (progress while planning, started, finished, "
                    "aborted), plan summary")
TRACKING_ERROR = Topic("tracking/error", JointState, STREAM_QOS,
                       "position rad, velocity rad/s: measured minus planned")
DIAGNOSTICS = Topic("diagnostics", DiagnosticArray, EVENT_QOS,
                    "the plant's status (status name pam_plant): counters, safe state, "
                    "held commands, instance as key/value pairs, stamp = plant time; "
                    "at 2 Hz and on changes (at most 20 Hz; safe state, timeouts, resets "
                    "and clock jumps at once)")
# The monitor's view of the last throw for typed tools (ros2 topic echo --field, plotters);
# plan QoS: the latest throw stays available to a late joiner. Published after the
# throw's record is written, so not in TOPICS (not recorded).
TRACKING_SUMMARY = Topic("tracking/summary", DiagnosticArray, PLAN_QOS,
                         "status pam_monitor, hardware_id = throw id, one key/value per "
                         "outcome figure, SI units in the key names (e.g. "
                         "mean_abs_error_theta_rad, sum_P_Pa); level OK complete, WARN "
                         "timing not ok, ERROR incomplete; stamp = the throw's start")
# The simulation time of a lockstep plant (absolute, as ROS's time source expects; remap
# it per arm, -r /clock:=/arm1/clock, when several lockstep plants share a domain).
CLOCK = Topic("/clock", Clock, CLOCK_QOS,
              "clock: the lockstep plant's time, exact ns, as it reaches each tick (before "
              "it waits for that tick's commands; the sample at that time follows them)")
# The project's topics, each recorded by the monitor (/clock is not: the stamps carry it).
TOPICS = (JOINT_STATES, PAM_PRESSURE, PRESSURE_COMMAND, MOTOR_COMMAND, PLAN_REFERENCE,
          PLAN_PAM, PLAN_EVENTS, TRACKING_ERROR, DIAGNOSTICS)
# What the monitor subscribes to: every project topic but its own output, which it writes to
# the bag as it publishes it (its DDS loopback could come after the throw closed).
MONITOR_INPUTS = tuple(topic for topic in TOPICS if topic is not TRACKING_ERROR)

PLAN_THROW = Service("~/plan_throw", Trigger, PLANNER_NODE)
# Stops the throw in progress: its solve (the pending plan_throw is answered
# success=false, "cancelled") or its stream (safe command, "aborted" event, reason
# "cancelled"); success=false "nothing to cancel" while idle.
CANCEL = Service("~/cancel", Trigger, PLANNER_NODE)
RESET = Service("~/reset", Trigger, PLANT_NODE)
LAST_SUMMARY = Service("~/last_summary", Trigger, MONITOR_NODE)


def parameter_service(node: str) -> Service:
    """The standard ``~/set_parameters`` service of ``node`` (every node has one)."""
    return Service("~/set_parameters", SetParameters, node)


def recorder_qos(topic: Topic) -> QoSProfile:
    """``topic``'s QoS with a reader queue at least :data:`RECORDER_DEPTH` deep."""
    qos = copy.copy(topic.qos)
    qos.depth = max(qos.depth, RECORDER_DEPTH)
    return qos


NS_PER_S = 1_000_000_000


class MessageError(ValueError):
    """A message that is badly formed for its topic (wrong joint, empty field)."""


def to_time(seconds: float) -> Time:
    """Seconds of ROS time -> builtin_interfaces/Time."""
    return time_from_ns(int(round(seconds * 1e9)))


def from_time(stamp: Time) -> float:
    """builtin_interfaces/Time -> seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def ns_from_time(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (exact)."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def time_from_ns(stamp_ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time (exact, no float rounding)."""
    return Time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


def clock_msg(stamp_ns: int) -> Clock:
    """A rosgraph_msgs/Clock at exactly ``stamp_ns`` [ns]."""
    return Clock(clock=time_from_ns(stamp_ns))


def to_duration(seconds: float) -> Duration:
    """Seconds -> builtin_interfaces/Duration."""
    nanoseconds = int(round(seconds * 1e9))
    return Duration(sec=nanoseconds // NS_PER_S, nanosec=nanoseconds % NS_PER_S)


def from_duration(duration: Duration) -> float:
    """builtin_interfaces/Duration -> seconds."""
    return duration.sec + duration.nanosec * 1e-9


def ns_from_duration(duration: Duration) -> int:
    """builtin_interfaces/Duration -> integer nanoseconds (exact)."""
    return duration.sec * NS_PER_S + duration.nanosec


def pressure_msg(stamp: float, pressure_mpa: float) -> FluidPressure:
    """A FluidPressure in Pa from a model pressure in MPa."""
    msg = FluidPressure()
    msg.header.stamp = to_time(stamp)
    msg.fluid_pressure = pa_from_mpa(pressure_mpa)
    return msg


def parse_pressure(msg: FluidPressure) -> tuple[float, float]:
    """(stamp s, pressure MPa) of a FluidPressure; the value may be non-finite."""
    return from_time(msg.header.stamp), mpa_from_pa(msg.fluid_pressure)


def joint_state_msg(stamp: float, theta: float, theta_dot: float, effort: float) -> JointState:
    msg = JointState()
    msg.header.stamp = to_time(stamp)
    msg.name = [JOINT_NAME]
    msg.position = [float(theta)]
    msg.velocity = [float(theta_dot)]
    msg.effort = [float(effort)]
    return msg


def _joint_index(msg: JointState) -> int:
    try:
        return list(msg.name).index(JOINT_NAME)
    except ValueError:
        raise MessageError(f"no joint named '{JOINT_NAME}' in {list(msg.name)}") from None


def parse_joint_state(msg: JointState) -> tuple[float, float, float]:
    """(stamp s, theta rad, theta_dot rad/s) of our joint."""
    i = _joint_index(msg)
    if len(msg.position) <= i or len(msg.velocity) <= i:
        raise MessageError("joint state without position or velocity for our joint")
    return from_time(msg.header.stamp), float(msg.position[i]), float(msg.velocity[i])


def motor_command_msg(stamp: float, torque: float) -> JointState:
    msg = JointState()
    msg.header.stamp = to_time(stamp)
    msg.name = [JOINT_NAME]
    msg.effort = [float(torque)]
    return msg


def parse_motor_command(msg: JointState) -> tuple[float, float]:
    """(stamp s, tau_m N m); raises MessageError if the joint or effort is missing."""
    i = _joint_index(msg)
    if len(msg.effort) <= i:
        raise MessageError("motor command without an effort for our joint")
    return from_time(msg.header.stamp), float(msg.effort[i])


def trajectory_msg(start: float, period: float, joint_names: tuple[str, ...] | list[str],
                   positions, velocities=None, efforts=None) -> JointTrajectory:
    """A JointTrajectory sampled every ``period`` s from ``start``; arrays (K, J)."""
    msg = JointTrajectory()
    msg.header.stamp = to_time(start)
    msg.joint_names = list(joint_names)
    for k in range(len(positions)):
        point = JointTrajectoryPoint()
        point.positions = [float(v) for v in positions[k]]
        if velocities is not None:
            point.velocities = [float(v) for v in velocities[k]]
        if efforts is not None:
            point.effort = [float(v) for v in efforts[k]]
        point.time_from_start = to_duration(k * period)
        msg.points.append(point)
    return msg


def parse_trajectory(msg: JointTrajectory) -> dict[str, Any]:
    """Arrays of a trajectory: ``start`` s, ``t`` (K,), ``positions``/``velocities``/
    ``effort`` lists of rows, ``joint_names``."""
    return {
        "start": from_time(msg.header.stamp),
        "joint_names": list(msg.joint_names),
        "t": [from_duration(p.time_from_start) for p in msg.points],
        "positions": [list(p.positions) for p in msg.points],
        "velocities": [list(p.velocities) for p in msg.points],
        "effort": [list(p.effort) for p in msg.points],
    }


def event_msg(event: dict[str, Any]) -> String:
    """A throw event (JSON object) on plan/events."""
    return String(data=to_json(event))


def parse_event(msg: String) -> dict[str, Any]:
    try:
        event = json.loads(msg.data)
    except json.JSONDecodeError as err:
        raise MessageError(f"plan event is not JSON: {err}") from None
    if not isinstance(event, dict) or "event" not in event or "throw_id" not in event:
        raise MessageError("plan event needs 'event' and 'throw_id'")
    return event


def parse_plant_status(msg: DiagnosticArray) -> dict[str, str] | None:
    """The key/value pairs of the plant's status (name ``pam_plant``) in a
    ``DiagnosticArray``, or None if it holds none (docs/interfaces.md lists the keys)."""
    for status in msg.status:
        if status.name == PLANT_NODE:
            return {pair.key: pair.value for pair in status.values}
    return None


_LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN,
           "error": DiagnosticStatus.ERROR, "stale": DiagnosticStatus.STALE}


def status_array_msg(name: str, level: str, message: str, values: dict[str, str],
                     stamp: float, hardware_id: str = "") -> DiagnosticArray:
    """A DiagnosticArray of one status: ``level`` ok | warn | error | stale, ``values``
    (key -> text) as KeyValue pairs in their order, header stamp ``stamp`` s."""
    status = DiagnosticStatus(level=_LEVELS[level], name=name, message=message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = to_time(stamp)
    return array
