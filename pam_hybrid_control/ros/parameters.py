"""ROS parameter glue shared by the three nodes: declaration, validation, the store.

:func:`declare_node_parameters` declares every parameter a node reads (the
shared ``/**`` section, ``model.*`` and ``start.*``, plus the node's own
section) with the packaged YAML's defaults and a descriptor saying meaning,
unit and allowed values; ``--ros-args --params-file`` / ``-p`` override the
defaults (rclpy applies them at declaration). Every value, initial or set
later, is judged by :func:`pam_hybrid_control.config.params.validate_section`, the
same check the offline tools use, so a value means the same wherever it
enters. The current values live in a :class:`ParameterStore`.

Types. Parameters are declared with dynamic typing so that a wrong type reaches
our validator (which names the parameter and says what is allowed) instead of
rclpy's generic "Wrong parameter type". A value that has the parameter's type in
another spelling is stored in the parameter's own type: any number (``3``, or the
string ``'1e-6'`` that ``ros2 param set`` and ``ros2 param load`` send for
``1e-6``) for a float becomes a double, so a float parameter always reports itself
as a double and ``ros2 param dump`` output loads back. Numeric bounds are declared
as ``FloatingPointRange`` / ``IntegerRange`` (the closed hull of the allowed
values; an open bound is enforced by the validator). No parameter is read-only:
every node takes every change at run time (the plant rebuilds its model, the
planner and the monitor read their values at each throw).
"""

from __future__ import annotations

import array
import math
import threading
from collections.abc import Callable, Iterable
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros import runtime
from pam_hybrid_control.ros.rclpy_compat import guard_set_parameter_services, parameter_overrides

__all__ = ["ParameterStore", "declare_node_parameters", "describe"]

# Parameters rclpy declares on every node by itself; never "unknown".
_RCLPY_OWN = frozenset({"use_sim_time", "start_type_description_service"})


def describe(name: str, spec: P.Spec, with_range: bool = True) -> ParameterDescriptor:
    """The descriptor of one parameter: meaning, unit, allowed values and, for a bounded
    number, its range (a missing bound is infinite)."""
    unit = f" [{spec.unit}]" if spec.unit else ""
    descriptor = ParameterDescriptor(
        name=name,
        description=f"{spec.description}{unit}; allowed: {spec.allowed()}",
        additional_constraints=spec.allowed(),
        dynamic_typing=True,
    )
    if not with_range or (spec.low is None and spec.high is None):
        return descriptor
    if spec.kind is float:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if spec.low is None else float(spec.low),
            to_value=math.inf if spec.high is None else float(spec.high), step=0.0)]
    elif spec.kind is int:
        # Every integer spec has both bounds (an unbounded one would need the int64 limits).
        descriptor.integer_range = [IntegerRange(from_value=int(spec.low),
                                                 to_value=int(spec.high), step=1)]
    return descriptor


def _python(value: Any) -> Any:
    """A parameter value as plain Python (arrays as lists, so they compare as lists)."""
    if isinstance(value, (array.array, tuple)) or hasattr(value, "tolist"):
        return list(value.tolist() if hasattr(value, "tolist") else value)
    return value


class ParameterStore:
    """The validated parameters of one node, kept current by the on-set callback.

    ``values`` is a flat dict (dotted names) of the shared section and the
    node's own section, coerced to their types (floats as float, lists as
    lists). Read it, never write it; it is replaced as a whole after every
    successful set, so a reader holding the old dict sees a consistent set.
    """

    def __init__(self, node_key: str, defaults: P.Params, shared: dict[str, Any],
                 own: dict[str, Any]) -> None:
        self.node_key = node_key
        self._defaults = defaults
        self._shared = shared
        self._own = own
        self.values: dict[str, Any] = {**shared, **own}
        self._listeners: list[Callable[[list[str]], None]] = []
        self._lock = threading.Lock()

    @property
    def shared(self) -> dict[str, Any]:
        """The validated ``/**`` section (``model.*`` and ``start.*``)."""
        return self._shared

    @property
    def section(self) -> dict[str, Any]:
        """The validated section of this node (e.g. the plant's)."""
        return self._own

    def get(self, name: str) -> Any:
        """One current value by dotted name; KeyError if not this node's."""
        return self.values[name]

    def model_dict(self) -> dict[str, Any]:
        """The ``model.*`` parameters without the prefix (as ``Params.model_dict``)."""
        return {k.removeprefix("model."): v for k, v in self._shared.items()
                if k.startswith("model.")}

    def as_params(self) -> P.Params:
        """A :class:`params.Params` with the current shared section and this node's
        section; the other nodes' sections are the packaged defaults."""
        return self._defaults.with_section(P.ALL_NODES, self._shared).with_section(
            self.node_key, self._own)

    def on_change(self, callback: Callable[[list[str]], None]) -> None:
        """Call ``callback(changed_names)`` after every successful parameter set."""
        self._listeners.append(callback)

    # -- used by the callbacks installed by declare_node_parameters --------

    def validate(self, changes: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """The candidate (current values + ``changes``) validated: (shared, own).
        Raises ParameterError naming the offending parameter."""
        shared = {**self._shared, **{k: v for k, v in changes.items()
                                     if k in P.SCHEMA[P.ALL_NODES]}}
        own = {**self._own, **{k: v for k, v in changes.items()
                               if k in P.SCHEMA[self.node_key]}}
        shared = P.validate_section(P.ALL_NODES, shared)
        own = P.validate_section(self.node_key, own, shared)
        return shared, own

    def commit(self, shared: dict[str, Any], own: dict[str, Any], changed: list[str]) -> None:
        with self._lock:
            self._shared, self._own = shared, own
            self.values = {**shared, **own}
        for listener in list(self._listeners):
            listener(changed)


def declare_node_parameters(
    node: Node,
    node_key: str,
    extra_check: Callable[[dict[str, Any]], None] | None = None,
    allow_unknown: Iterable[str] = (),
) -> ParameterStore:
    """Declare the shared and the ``node_key`` parameters on ``node`` and keep them valid.

    Defaults come from the packaged YAML; overrides given to the node (params
    file, ``-p``) replace them. The initial set must validate, else
    ParameterError (with ``node_name`` set to the node's name) is raised; an
    override that names no parameter of this node is an error too (a typo
    would otherwise be silently ignored), unless listed in ``allow_unknown``.
    ``extra_check(values)`` may add node-specific checks on the flat values
    and raise ParameterError. Later sets are validated as a whole candidate
    configuration (cross-checks included); a rejected set keeps the old value
    and answers ``successful=False`` with the reason.
    """
    schema = {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[node_key]}
    try:
        store = _declare(node, node_key, schema, extra_check, allow_unknown)
    except P.ParameterError as err:
        err.node_name = node.get_name()  # type: ignore[attr-defined]
        raise

    def refusal(parameters: list[Parameter]) -> str:
        """Why this set is refused ("" if it is not), logged."""
        changes = {p.name: _python(p.value) for p in parameters if p.name in schema}
        if not changes:
            return ""
        try:
            shared, own = store.validate(changes)
            if extra_check is not None:
                extra_check({**shared, **own})
        except P.ParameterError as err:
            node.get_logger().warning(f"rejected parameter change: {err}")
            return str(err)
        return ""

    def in_own_type(parameters: list[Parameter]) -> list[Parameter]:
        return [_in_own_type(p, schema.get(p.name)) for p in parameters]

    def on_set(parameters: list[Parameter]) -> SetParametersResult:
        reason = refusal(parameters)
        return SetParametersResult(successful=not reason, reason=reason)

    def post_set(parameters: list[Parameter]) -> None:
        changes = {p.name: _python(p.value) for p in parameters if p.name in schema}
        if not changes:
            return
        # Validated just before in on_set; re-running it here yields the coerced values.
        shared, own = store.validate(changes)
        store.commit(shared, own, sorted(changes))
        node.get_logger().info("parameters changed: " + ", ".join(
            f"{k}={store.values[k]!r}" for k in sorted(changes)))

    node.add_pre_set_parameters_callback(in_own_type)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)
    guard_set_parameter_services(node, refusal)
    if "lock_memory" in schema:
        runtime.follow_lock_memory(node, store)
    return store


def _declare(node: Node, node_key: str, schema: dict[str, P.Spec],
             extra_check: Callable[[dict[str, Any]], None] | None,
             allow_unknown: Iterable[str]) -> ParameterStore:
    """Declare, judge the initial values, store them in their own types, then add the
    ranges (rclpy would judge an override against them first, with its own words)."""
    defaults = P.load_params()
    default_values = {**defaults.model, **defaults.section(node_key)}
    raw: dict[str, Any] = {}
    for name, spec in schema.items():
        declared = node.declare_parameter(name, default_values[name],
                                          describe(name, spec, with_range=False))
        raw[name] = _python(declared.value)
    unknown = sorted(set(parameter_overrides(node))
                     - set(schema) - _RCLPY_OWN - set(allow_unknown))
    if unknown:
        raise P.ParameterError(f"unknown parameter '{unknown[0]}' for node "
                               f"'{node.get_name()}' (not in the '{node_key}' or "
                               f"'{P.ALL_NODES}' sections)")
    store = ParameterStore(node_key, defaults, {}, {})
    shared, own = store.validate(raw)
    if extra_check is not None:
        extra_check({**shared, **own})
    store.commit(shared, own, [])
    current = [node.get_parameter(name) for name in schema]
    retyped = [typed for p in current if (typed := _in_own_type(p, schema[p.name])) is not p]
    if retyped:
        node.set_parameters(retyped)  # no callbacks yet: the values are judged already
    for name, spec in schema.items():
        node.set_descriptor(name, describe(name, spec))
    return store


def _in_own_type(parameter: Parameter, spec: P.Spec | None) -> Parameter:
    """``parameter`` with its value in the spec's type (an integer or a numeric string
    for a float as a double), or unchanged if it has that type already, is not ours,
    or cannot have it (then the validator refuses it with the reason)."""
    if spec is None:
        return parameter
    try:
        value = P.typed_value(parameter.name, _python(parameter.value), spec)
    except P.ParameterError:
        return parameter
    typed = Parameter(parameter.name, value=value)
    return parameter if typed.type_ == parameter.type_ else typed
