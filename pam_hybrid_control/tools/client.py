"""The one ROS client of the nodes' services, used by ``pam-hybrid throw``, ``demo`` and
``experiment``.

Every name comes from :mod:`pam_hybrid_msgs_py` and is resolved relative to the client
node (``pam_planner/plan_throw``, ``joint_states``), so the ``--ros-args`` of the
command line (``-r __ns:=/arm1``, ``-r joint_states:=...``) apply to the tools exactly
as they apply to the nodes: a client in namespace ``/arm1`` talks to the nodes started
in ``/arm1``.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from pam_hybrid_msgs_py.wire import (
    NO_MEASUREMENT_REFUSAL,
    PLANNER_NODE,
    PROGRESS_EVENT,
    START_STATE_REFUSAL,
)

CLIENT_NODE = "pam_hybrid_client"
START_ATTEMPTS = 3  # reset + plan_throw tries when the planner refuses the start state
# Refusals that right after a reset are races, not verdicts.
RACE_REFUSALS = (START_STATE_REFUSAL, NO_MEASUREMENT_REFUSAL)
POLL_INTERVAL = 0.2  # s, between two looks at the monitor's summary while a throw runs
CALL_TIMEOUT = 30.0  # s, for the quick services (reset, last_summary, parameters)
CANCEL_TIMEOUT = 5.0  # s, to find the planner's cancel service and hear its answer


class RosArgumentError(ValueError):
    """ROS arguments (``--ros-args``, ``--namespace``) that rcl cannot use."""


class ThrowRefused(RuntimeError):
    """The planner refused the throw; ``answer`` is its reply (the JSON object it sends
    with a refusal: ``error`` and the plan's figures, or ``{"error": text}``)."""

    def __init__(self, message: str) -> None:
        super().__init__(f"throw refused: {message}")
        try:
            answer = json.loads(message)
        except ValueError:
            answer = None
        self.answer: dict[str, Any] = answer if isinstance(answer, dict) else {"error": message}


def namespace_arguments(namespace: str | None) -> list[str]:
    """``--namespace NS`` as the ROS arguments it stands for (``-r __ns:=/NS``); raises
    RosArgumentError for a name ROS does not accept."""
    if not namespace:
        return []
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    absolute = namespace if namespace.startswith("/") else "/" + namespace
    try:
        validate_namespace(absolute)
    except InvalidNamespaceException as err:
        raise RosArgumentError(f"--namespace {namespace!r}: {str(err).splitlines()[0]}") from None
    return ["-r", f"__ns:={absolute}"]


def init_ros(ros_args: Sequence[str] = (), signal_handlers: bool = True) -> None:
    """rclpy initialised with the command line's ROS arguments (those after
    ``--ros-args``), unless it is already; raises RosArgumentError with rcl's reason
    for arguments it cannot parse. ``signal_handlers=False``: the caller handles SIGINT."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    if rclpy.ok():
        return
    options = SignalHandlerOptions.ALL if signal_handlers else SignalHandlerOptions.NO
    with _stderr_of_rcl() as rcl_output:
        try:
            rclpy.init(args=[CLIENT_NODE, "--ros-args", *ros_args],
                       signal_handler_options=options)
        except RuntimeError as err:  # rclpy's RCLError: a malformed remap or parameter rule
            rcl_output.replay = False  # its log line says what the exception says
            reason = str(err).strip().splitlines()[0].split(", at /")[0]
            raise RosArgumentError(f"--ros-args: {reason}") from None


@dataclass
class _HeldOutput:
    """Whether what was held back is written out at the end."""

    replay: bool = True


@contextmanager
def _stderr_of_rcl() -> Iterator[_HeldOutput]:
    """Hold back what rcl's C code writes to file descriptor 2 meanwhile and write it
    at the end, unless the caller sets ``replay = False``: rcl logs an error line of its
    own before raising, and the tools report bad input in one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    held = _HeldOutput()
    with tempfile.TemporaryFile() as spool:
        os.dup2(spool.fileno(), 2)
        try:
            yield held
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if held.replay:
                spool.seek(0)
                os.write(2, spool.read())


@dataclass
class ThrowResult:
    """One throw as the nodes reported it: ``plan`` the planner's plan_throw answer,
    ``summary`` the monitor's summary, ``finished`` the planner's finished event (None
    if it did not arrive)."""

    plan: dict[str, Any]
    summary: dict[str, Any]
    finished: dict[str, Any] | None = None


def _no_check() -> None:
    pass


class DeferredInterrupt:
    """Ctrl-C taken where the client can stop cleanly: meanwhile SIGINT only marks it, and
    :meth:`check` (a :class:`ThrowClient`'s ``alive``, called at each step of its waits)
    raises KeyboardInterrupt there, once per Ctrl-C.

    Python raises KeyboardInterrupt wherever the signal lands, and on a busy machine that
    can be inside rclpy's C++ bindings, which turn it into an unrelated error ("Unable to
    convert call argument '0' to Python object"). Use as a context manager in the main
    thread; the previous handler comes back on exit."""

    def __init__(self) -> None:
        self.pending = False
        self._previous: Any = None

    def __enter__(self) -> DeferredInterrupt:
        self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._previous)

    def _on_sigint(self, signum: int, frame: Any) -> None:
        self.pending = True

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came since the last check."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt


class ThrowClient:
    """An rclpy node that talks to the planner, plant and monitor.

    ``alive`` is called while waiting and raises (RuntimeError) when a node the
    caller started has died, so that a wait ends at once instead of at its timeout.
    ``on_progress``, if set, is called with each progress event of the planner (its
    JSON object) heard while a plan_throw call waits. rclpy must be initialised
    (:func:`init_ros`).
    """

    def __init__(self, alive: Callable[[], None] = _no_check) -> None:
        import rclpy

        from pam_hybrid_msgs_py import (
            CANCEL,
            DIAGNOSTICS,
            JOINT_STATES,
            LAST_SUMMARY,
            PLAN_EVENTS,
            PLAN_THROW,
            RESET,
            parameter_service,
        )

        self._rclpy, self._alive = rclpy, alive
        self.node = rclpy.create_node(CLIENT_NODE)
        self.plan_throw = self._client(PLAN_THROW)
        self.reset = self._client(RESET)
        self.last_summary = self._client(LAST_SUMMARY)
        self.cancel = self._client(CANCEL)
        self.on_progress: Callable[[dict[str, Any]], None] | None = None
        self._planning = False  # a plan_throw call waits for its answer
        self._parameter_clients: dict[str, Any] = {}
        self._parameter_service = parameter_service
        self.set_planner_params = self._parameters_client(PLANNER_NODE)
        self.events: dict[str, dict[str, dict[str, Any]]] = {}  # throw id -> event -> event
        self.malformed_events = 0
        self.newest_joint_ns = -1  # stamp of the newest joint state seen [ns]
        self.newest_theta = float("nan")  # its angle [rad]
        self.newest_joint_received = float("-inf")  # when it came [s, monotonic]
        self.plant_status: dict[str, str] | None = None  # the plant's newest diagnostics
        self.plant_status_ns = -1  # its stamp: the plant's time [ns]
        PLAN_EVENTS.subscription(self.node, self._on_event)
        self._joint_states = JOINT_STATES.subscription(self.node, self._on_joint_state)
        DIAGNOSTICS.subscription(self.node, self._on_diagnostics)

    # ------------------------------------------------------------------ plumbing

    def _client(self, service: Any) -> Any:
        return self.node.create_client(service.type, service.relative_name)

    def _parameters_client(self, node_name: str) -> Any:
        if node_name not in self._parameter_clients:
            self._parameter_clients[node_name] = self._client(self._parameter_service(node_name))
        return self._parameter_clients[node_name]

    def service_name(self, client: Any) -> str:
        """The name ``client`` calls after namespace and remaps, e.g. /arm1/pam_plant/reset."""
        return self.node.resolve_service_name(client.srv_name)

    def _on_event(self, msg: Any) -> None:
        from pam_hybrid_msgs_py import MessageError, parse_event

        try:
            event = parse_event(msg)
        except MessageError as err:
            self.malformed_events += 1
            self.node.get_logger().warning(f"ignored a malformed plan event: {err}",
                                           throttle_duration_sec=5.0)
            return
        if event["event"] == PROGRESS_EVENT:  # many per throw, often before its id is known
            # Only while our request plans: the topic keeps its last events for late
            # joiners, and a past plan's progress is not this one's.
            if self.on_progress is not None and self._planning:
                self.on_progress(event)
            return
        self.events.setdefault(str(event["throw_id"]), {})[str(event["event"])] = event

    def _on_joint_state(self, msg: Any) -> None:
        from pam_hybrid_msgs_py import MessageError, ns_from_time, parse_joint_state

        stamp_ns = ns_from_time(msg.header.stamp)
        if stamp_ns > self.newest_joint_ns:
            self.newest_joint_ns = stamp_ns
            try:
                self.newest_theta = parse_joint_state(msg)[1]
            except MessageError:
                self.newest_theta = float("nan")
            self.newest_joint_received = time.monotonic()

    def take_joint_states(self, limit: int) -> None:
        """Handle the joint states already delivered (ahead of the executor's one callback
        per spin), so that the newest angle is current."""
        from pam_hybrid_control.ros.queue import take_delivered

        take_delivered(self._joint_states, limit)

    def _on_diagnostics(self, msg: Any) -> None:
        from pam_hybrid_msgs_py import ns_from_time, parse_plant_status

        status = parse_plant_status(msg)
        stamp_ns = ns_from_time(msg.header.stamp)
        # A new plant process starts its clock anew: its status wins whatever its stamp.
        new_instance = status is not None and self.plant_status is not None and \
            status.get("instance") != self.plant_status.get("instance")
        if status is not None and (new_instance or stamp_ns >= self.plant_status_ns):
            self.plant_status, self.plant_status_ns = status, stamp_ns

    def wait_until(self, predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        """Spin until ``predicate()`` is true; its value (raises TimeoutError naming
        ``what``)."""
        deadline = time.monotonic() + timeout
        while not (value := predicate()):
            self._alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} not within {timeout:g} s")
            self._rclpy.spin_once(self.node, timeout_sec=0.1)
        return value

    def spin_once(self, timeout: float) -> None:
        """Handle what has arrived, waiting at most ``timeout`` s for something."""
        self._alive()
        self._rclpy.spin_once(self.node, timeout_sec=timeout)

    def wait_for_nodes(self, timeout: float) -> None:
        """Block until every service is discovered (raises TimeoutError)."""
        deadline = time.monotonic() + timeout
        for client in (self.plan_throw, self.reset, self.last_summary, self.set_planner_params):
            while not client.wait_for_service(timeout_sec=0.5):
                self._alive()
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"service {self.service_name(client)} not found within {timeout:g} s;"
                        " are the nodes running on this ROS_DOMAIN_ID and namespace?")

    def call(self, client: Any, request: Any, timeout: float) -> Any:
        """``request`` to ``client``'s service; its response (raises TimeoutError)."""
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            self._alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"no answer from {self.service_name(client)} within "
                                   f"{timeout:g} s")
            self._rclpy.spin_until_future_complete(self.node, future, timeout_sec=1.0)
        return future.result()

    def trigger(self, client: Any, timeout: float) -> tuple[bool, str]:
        """Call a Trigger service: (success, message)."""
        response = self.call(client, client.srv_type.Request(), timeout)
        return response.success, response.message

    # ------------------------------------------------------------------ requests

    def set_parameters(self, node_name: str, values: dict[str, Any],
                       timeout: float = CALL_TIMEOUT) -> None:
        """Set ``values`` ({name: bool/int/float/str/list}) on ``node_name`` through its
        ``set_parameters`` service, all in one request (raises RuntimeError naming the
        parameters the node refused, TimeoutError if it does not answer)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self._parameters_client(node_name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {self.service_name(client)} not found within "
                               f"{timeout:g} s")
        request = SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()
                        for name, value in values.items()])
        results = self.call(client, request, timeout).results
        refused = [f"{name}={value!r} ({result.reason or 'refused'})"
                   for (name, value), result in zip(values.items(), results, strict=True)
                   if not result.successful]
        if refused:
            raise RuntimeError(f"{node_name} refused " + "; ".join(refused))

    def reset_arm(self, timeout: float = CALL_TIMEOUT) -> None:
        """Reset the arm and wait until a joint state stamped after the reset is here:
        the planner, on the same stream, then judges the start state on it (not on a
        sample from before the reset still in flight). The reset's time is the stamp
        of the plant's diagnostics that count it (``resets``)."""
        before = self.wait_until(lambda: self.plant_status, timeout, "the plant's diagnostics")
        ok, message = self.trigger(self.reset, timeout)
        if not ok:
            raise RuntimeError(f"reset refused: {message}")

        def counted() -> bool:
            now = self.plant_status or {}
            if now.get("instance") != before.get("instance"):
                return int(now.get("resets", 0)) >= 1
            return int(now.get("resets", 0)) > int(before.get("resets", 0))

        self.wait_until(counted, timeout, "the plant's diagnostics after the reset")
        reset_ns = self.plant_status_ns
        self.wait_until(lambda: self.newest_joint_ns > reset_ns, timeout,
                        "a joint state from after the reset")

    def throw(self, mode: str | None, timeout: float) -> ThrowResult:
        """Set the cost mode (None: keep the planner's), reset the arm, request a throw
        and wait for the monitor's summary of it (at most ``timeout`` s for the plan
        and as long again for the record)."""
        if mode:
            self.set_parameters(PLANNER_NODE, {"task.mode": mode})
        for attempt in range(START_ATTEMPTS):
            self.reset_arm()
            self._planning = True
            try:
                ok, message = self.trigger(self.plan_throw, timeout)
            finally:
                self._planning = False
            # Right after a reset, a start-state refusal is a race with samples in flight,
            # and "no fresh measurement" (this client has just heard the plant) the planner
            # still discovering it, as after a start on a loaded machine: not verdicts on
            # the arm. Reset and ask again.
            if ok or not any(words in message for words in RACE_REFUSALS) \
                    or attempt == START_ATTEMPTS - 1:
                break
            self.node.get_logger().info(f"refused ({message}); resetting again")
        if not ok:
            raise ThrowRefused(message)
        plan = json.loads(message)
        throw_id = str(plan["throw_id"])
        summary = self.wait_for_summary(throw_id, timeout)
        return ThrowResult(plan, summary, self.events.get(throw_id, {}).get("finished"))

    def wait_for_summary(self, throw_id: str, timeout: float) -> dict[str, Any]:
        """The monitor's summary of throw ``throw_id`` once its record is closed (raises
        TimeoutError after ``timeout`` s)."""
        def reported() -> dict[str, Any] | None:
            ok, text = self.trigger(self.last_summary, CALL_TIMEOUT)
            if ok:
                summary = json.loads(text)
                # record_path (None if the record could not be written) comes last.
                if str(summary.get("throw_id")) == throw_id and "record_path" in summary:
                    return summary
            self._rclpy.spin_once(self.node, timeout_sec=POLL_INTERVAL)  # the throw runs
            return None

        summary = self.wait_until(reported, timeout, f"the monitor's report of throw {throw_id}")
        # The finished event precedes the monitor's close; take a last look.
        self._rclpy.spin_once(self.node, timeout_sec=0.05)
        return summary

    def cancel_throw(self, timeout: float = CANCEL_TIMEOUT) -> tuple[bool, str] | None:
        """Ask the planner to cancel the throw in progress: its (success, message), or
        None if its cancel service is not there within ``timeout`` s (raises
        TimeoutError if it does not answer)."""
        if not self.cancel.wait_for_service(timeout_sec=timeout):
            return None
        return self.trigger(self.cancel, timeout)

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.try_shutdown()
