"""Every place where the package reaches into rclpy's internals, and why.

Each function works around one behaviour of rclpy 7 (ROS 2 Jazzy) and says how to
tell when it can go. Nothing else in the package touches a private attribute of
rclpy; when rclpy changes, this is the one module to read.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.subscription import Subscription

__all__ = ["parameter_overrides", "guard_set_parameter_services", "TakeUnsupported",
           "take_message", "deliver"]


def parameter_overrides(node: Node) -> dict[str, Parameter]:
    """The overrides rclpy was given for ``node`` (params files, ``-p``,
    ``parameter_overrides=``), by parameter name.

    rclpy silently ignores an override that names no declared parameter, so a typo in a
    params file would go unnoticed; the node compares these names with the ones it
    declares. rclpy 7 keeps them only in the private ``Node._parameter_overrides``
    (rclcpp has ``get_parameter_overrides()``). Can go when ``rclpy.node.Node`` offers
    a public accessor.
    """
    return dict(getattr(node, "_parameter_overrides", {}))


_VALID_TYPES = frozenset(t.value for t in Parameter.Type)

# judge(parameters) -> "" if rclpy may go on to set them, else the reason of the refusal.
Judge = Callable[[list[Parameter]], str]


def guard_set_parameter_services(node: Node, judge: Judge) -> None:
    """Answer ``set_parameters`` / ``set_parameters_atomically`` requests that rclpy
    mishandles, and let ``judge`` refuse a set before rclpy applies its descriptors.

    Rebinds the callbacks of the node's two services (rclpy offers no hook there):

    * a ParameterValue whose type byte is not a ``Parameter.Type`` makes rclpy's
      callback raise ValueError, which ends the executor's spin and so the node: any
      client could kill the plant with one request. Refused, naming the parameter.
      Can go when rclpy answers such a request (the reliability fuzz sends type 99).
    * an undeclared name is refused by rclpy with "Invalid access to undeclared
      parameter(s): []" (it builds the list from a generator that ``any()`` already
      consumed). Refused, naming it. Can go when rclpy's reason lists the names.
    * rclpy judges a value by the descriptor (type, range) before the on-set callbacks
      run and, with dynamic typing, records the new value's type in the stored
      descriptor even when the set is then refused: one refused string for a float
      parameter made ``describe_parameters`` report a string. ``judge`` (the node's own
      validation) runs first, so a refused set never reaches rclpy and every refusal
      has the node's reason. Can go when rclpy runs the on-set callbacks before it
      touches the descriptor (``Node._set_parameters_atomically_common``).
    * a read-only parameter set to the value it already has, as ``ros2 param load``
      does with a dump (which holds rclpy's own read-only
      ``start_type_description_service``), is answered successful: nothing changes.
      rclpy refuses it. Can go when rclpy accepts a set that changes nothing.
    """
    for service in node.services:
        name = service.srv_name.rsplit("/", 1)[-1]
        if name == "set_parameters":
            service.callback = _guard_each(node, judge, service.callback)
        elif name == "set_parameters_atomically":
            service.callback = _guard_atomic(node, judge, service.callback)


def _message_problem(node: Node, message: Any) -> str:
    """Why rclpy must not see this rcl_interfaces/Parameter message ("" if it may)."""
    if message.value.type not in _VALID_TYPES:
        return f"parameter '{message.name}': unknown parameter type {message.value.type}"
    if not node.has_parameter(message.name):
        return f"parameter '{message.name}' is not declared by node '{node.get_name()}'"
    return ""


def _changes_nothing(node: Node, message: Any) -> bool:
    """A valid message that sets a read-only parameter to the value it has."""
    return (not _message_problem(node, message)
            and node.describe_parameter(message.name).read_only
            and Parameter.from_parameter_msg(message).value == node.get_parameter(
                message.name).value)


def _problem(node: Node, judge: Judge, messages: list[Any]) -> str:
    """Why these messages are refused as one set ("" if rclpy may set them)."""
    for message in messages:
        problem = _message_problem(node, message)
        if problem:
            return problem
    return judge([Parameter.from_parameter_msg(m) for m in messages])


def _guard_each(node: Node, judge: Judge, callback: Callable[[Any, Any], Any]
                ) -> Callable[[Any, Any], Any]:
    def guarded(request: Any, response: Any) -> Any:
        # As rclpy does: one by one, each set atomically, so each is judged against the
        # values the ones before it left; one result per parameter.
        for message in request.parameters:
            if _changes_nothing(node, message):
                response.results.append(SetParametersResult(successful=True))
                continue
            problem = _problem(node, judge, [message])
            if problem:
                response.results.append(SetParametersResult(successful=False, reason=problem))
            else:
                single = type(request)(parameters=[message])
                response.results.extend(callback(single, type(response)()).results)
        return response
    return guarded


def _guard_atomic(node: Node, judge: Judge, callback: Callable[[Any, Any], Any]
                  ) -> Callable[[Any, Any], Any]:
    def guarded(request: Any, response: Any) -> Any:
        messages = [m for m in request.parameters if not _changes_nothing(node, m)]
        problem = _problem(node, judge, messages)
        if problem or not messages:
            response.result = SetParametersResult(successful=not problem, reason=problem)
            return response
        return callback(type(request)(parameters=messages), response)
    return guarded


class TakeUnsupported(RuntimeError):
    """This rclpy offers no way to take a delivered message outside the executor."""


def take_message(subscription: Subscription) -> tuple[Any, ...] | None:
    """The next message already delivered to ``subscription`` as the executor would pass
    it to the callback (``(msg,)`` or ``(msg, info)``), or None if there is none.

    rclpy has no public "take" on a subscription; this does what its executor does
    (``Executor._take_subscription``) with the same private handle. Raises
    :class:`TakeUnsupported` if this rclpy lacks that API (then nothing can be taken
    ahead of the executor), and rclpy's ``InvalidHandle`` once the subscription is
    destroyed. Can go when rclpy offers a public take (rclcpp's
    ``Subscription::take``), or when its executor runs ready subscriptions before
    ready timers.
    """
    handle = getattr(subscription, "handle", None)
    if not hasattr(handle, "take_message") or not hasattr(subscription, "_callback_type"):
        raise TakeUnsupported(f"rclpy {_rclpy_version()} has no Subscription.handle."
                              "take_message / _callback_type")
    with handle:
        taken = handle.take_message(subscription.msg_type, subscription.raw)
    if taken is None:
        return None
    if subscription._callback_type is Subscription.CallbackType.MessageOnly:
        return (taken[0],)
    return tuple(taken)


def deliver(subscription: Subscription, taken: tuple[Any, ...]) -> None:
    """Run ``subscription``'s callback on what :func:`take_message` returned."""
    subscription.callback(*taken)


def _rclpy_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rclpy")
    except PackageNotFoundError:
        return "(unknown version)"
