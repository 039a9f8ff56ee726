"""Every place where the package reaches into rclpy's internals, and why.

Each function works around one behaviour of rclpy 7 (ROS 2 Jazzy) and says how to
tell when it can go. Nothing else in the package touches a private attribute of
rclpy; when rclpy changes, this is the one module to read.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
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


def guard_set_parameter_services(node: Node) -> None:
    """Answer ``set_parameters`` / ``set_parameters_atomically`` requests that rclpy
    mishandles with a failed result naming the parameter.

    Rebinds the callbacks of the node's two services (rclpy offers no hook there):

    * a ParameterValue whose type byte is not a ``Parameter.Type`` makes rclpy's
      callback raise ValueError, which ends the executor's spin and so the node: any
      client could kill the plant with one request. Can go when rclpy answers such a
      request (the reliability fuzz sends type 99).
    * an undeclared name is refused by rclpy with "Invalid access to undeclared
      parameter(s): []" (it builds the list from a generator that ``any()`` already
      consumed). Can go when rclpy's reason lists the names.
    """
    for service in node.services:
        name = service.srv_name.rsplit("/", 1)[-1]
        if name == "set_parameters":
            service.callback = _guard_each(node, service.callback)
        elif name == "set_parameters_atomically":
            service.callback = _guard_atomic(node, service.callback)


def _request_problem(node: Node, messages: Iterable[Any]) -> str:
    """Why rclpy must not see these rcl_interfaces/Parameter messages ("" if it may)."""
    for message in messages:
        if message.value.type not in _VALID_TYPES:
            return f"parameter '{message.name}': unknown parameter type {message.value.type}"
        if not node.has_parameter(message.name):
            return f"parameter '{message.name}' is not declared by node '{node.get_name()}'"
    return ""


def _guard_each(node: Node, callback: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    def guarded(request: Any, response: Any) -> Any:
        if not _request_problem(node, request.parameters):
            return callback(request, response)
        # One result per parameter, as the service promises: the good ones set as usual.
        for message in request.parameters:
            problem = _request_problem(node, [message])
            if problem:
                response.results.append(SetParametersResult(successful=False, reason=problem))
            else:
                single = type(request)(parameters=[message])
                response.results.extend(callback(single, type(response)()).results)
        return response
    return guarded


def _guard_atomic(node: Node, callback: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    def guarded(request: Any, response: Any) -> Any:
        problem = _request_problem(node, request.parameters)
        if not problem:
            return callback(request, response)
        response.result = SetParametersResult(successful=False, reason=problem)
        return response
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
