"""ROS parameter glue shared by the three nodes.

:func:`declare_node_parameters` declares every parameter a node reads (the
shared ``/**`` section, ``model.*`` and ``start.*``, plus the node's own
section) with the packaged YAML's defaults and a descriptor saying meaning,
unit and allowed values; ``--ros-args --params-file`` / ``-p`` override the
defaults (rclpy applies them at declaration). Every value, initial or set
later, is judged by :func:`pam_hybrid_control.config.params.validate_section`, the
same check the offline tools use, so a value means the same wherever it
enters. :func:`run_node` is the nodes' common ``main``.

Parameters are declared with dynamic typing so that a wrong type reaches our
validator (which names the parameter and says what is allowed) instead of
rclpy's generic "Wrong parameter type", and so that ``2`` for a float is
accepted as ``2.0``.
"""

from __future__ import annotations

import array
import itertools
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from typing import Any, NoReturn

import rclpy
import yaml
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros import realtime

__all__ = ["ParameterStore", "declare_node_parameters", "guard_parameter_services", "run_node",
           "describe"]

# Parameters rclpy declares on every node by itself; never "unknown".
_RCLPY_OWN = frozenset({"use_sim_time", "start_type_description_service"})


def describe(name: str, spec: P.Spec) -> ParameterDescriptor:
    """The descriptor of one parameter: meaning, unit and allowed values."""
    unit = f" [{spec.unit}]" if spec.unit else ""
    return ParameterDescriptor(
        name=name,
        description=f"{spec.description}{unit}; allowed: {spec.allowed()}",
        additional_constraints=spec.allowed(),
        dynamic_typing=True,
    )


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
        sections = {P.PLANNER_NODE: self._defaults.planner, P.PLANT_NODE: self._defaults.plant,
                    P.MONITOR_NODE: self._defaults.monitor}
        sections[self.node_key] = dict(self._own)
        return P.Params(model=dict(self._shared), planner=sections[P.PLANNER_NODE],
                        plant=sections[P.PLANT_NODE], monitor=sections[P.MONITOR_NODE])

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
    try:
        defaults = P.load_params()
        default_values = {**defaults.model, **getattr(defaults, _FIELD[node_key])}
        schema = {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[node_key]}
        raw: dict[str, Any] = {}
        for name, spec in schema.items():
            declared = node.declare_parameter(name, default_values[name], describe(name, spec))
            raw[name] = _python(declared.value)
        unknown = sorted(set(getattr(node, "_parameter_overrides", {}))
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
    except P.ParameterError as err:
        err.node_name = node.get_name()  # type: ignore[attr-defined]
        raise

    def on_set(parameters: list[Parameter]) -> SetParametersResult:
        changes = {p.name: _python(p.value) for p in parameters if p.name in schema}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            shared, own = store.validate(changes)
            if extra_check is not None:
                extra_check({**shared, **own})
        except P.ParameterError as err:
            node.get_logger().warning(f"rejected parameter change: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def post_set(parameters: list[Parameter]) -> None:
        changes = {p.name: _python(p.value) for p in parameters if p.name in schema}
        if not changes:
            return
        # Validated just before in on_set; re-running it here yields the coerced values.
        shared, own = store.validate(changes)
        store.commit(shared, own, sorted(changes))
        node.get_logger().info("parameters changed: " + ", ".join(
            f"{k}={store.values[k]!r}" for k in sorted(changes)))

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)
    guard_parameter_services(node)
    if "lock_memory" in schema:
        _apply_memory_lock(node, store.get("lock_memory"))

        def relock(changed: list[str]) -> None:
            if "lock_memory" in changed:
                _apply_memory_lock(node, store.get("lock_memory"))

        store.on_change(relock)
    return store


def _apply_memory_lock(node: Node, lock: bool) -> None:
    """Lock (or unlock) the process's memory as the ``lock_memory`` parameter says; a lock
    that the system refuses is a warning, not an error (the node runs unlocked)."""
    problem = realtime.lock_memory() if lock else realtime.unlock_memory()
    if problem:
        node.get_logger().warning(f"lock_memory: {problem}; page faults may pause this node")
    elif lock:
        node.get_logger().info(f"lock_memory: {realtime.locked_kb()} kB locked in RAM")


_VALID_TYPES = frozenset(t.value for t in Parameter.Type)


def guard_parameter_services(node: Node) -> None:
    """Answer a set request holding a ParameterValue of an unknown type, or naming an
    undeclared parameter, with a failed result that names the parameter.

    rclpy's ``set_parameters`` / ``set_parameters_atomically`` services turn each
    request into ``Parameter`` objects; a type byte outside ``Parameter.Type``
    raises ValueError in the service callback, which ends the executor's spin
    and so the node: any client could kill the plant with one request. And
    rclpy refuses an undeclared name with "Invalid access to undeclared
    parameter(s): []" (its list is a generator already consumed by ``any``).
    """
    for service in node.services:
        name = service.srv_name.rsplit("/", 1)[-1]
        if name == "set_parameters":
            service.callback = _guard_each(node, service.callback)
        elif name == "set_parameters_atomically":
            service.callback = _guard_atomic(node, service.callback)


def _request_problem(node: Node, parameters: Iterable[Any]) -> str:
    for p in parameters:
        if p.value.type not in _VALID_TYPES:
            return f"parameter '{p.name}': unknown parameter type {p.value.type}"
        if not node.has_parameter(p.name):
            return f"parameter '{p.name}' is not declared by node '{node.get_name()}'"
    return ""


def _guard_each(node: Node, callback: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    def guarded(request: Any, response: Any) -> Any:
        if not _request_problem(node, request.parameters):
            return callback(request, response)
        # One result per parameter, as the service promises: the good ones set as usual.
        for p in request.parameters:
            problem = _request_problem(node, [p])
            if problem:
                response.results.append(SetParametersResult(successful=False, reason=problem))
            else:
                single = type(request)(parameters=[p])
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


_FIELD = {P.PLANNER_NODE: "planner", P.PLANT_NODE: "plant", P.MONITOR_NODE: "monitor"}


def _ros_arguments(args: list[str]) -> list[str]:
    """The arguments between ``--ros-args`` and ``--`` (or the end), all such groups."""
    out: list[str] = []
    inside = False
    for arg in args:
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside:
            out.append(arg)
    return out


def _key_pattern(key: str) -> re.Pattern[str]:
    """A params-file node key (``/**``, ``pam_plant``, ``/ns/*``) as a regex on the fully
    qualified node name: ``**`` spans any number of name tokens, ``*`` one."""
    key = key if key.startswith("/") else "/" + key
    parts = []
    for token in key.split("/")[1:]:
        if token == "**":
            parts.append("(?:/[^/]+)*")
        else:
            parts.append("/" + re.escape(token).replace(r"\*", "[^/]*"))
    return re.compile("".join(parts) + "$")


def check_ros_arguments(args: list[str], node_key: str) -> None:
    """Judge every value that ``--params-file`` files and ``-p`` give this node, before
    rcl reads them; raise ParameterError naming the file and the parameter.

    rcl silently drops a value whose type differs from the same parameter's value in
    an earlier params file (an overlay's ``command_timeout: abc`` or ``1e400``, read
    as a string, leaves the base file's 0.1 in force), and prints its own error line
    before ours for a file it cannot parse. Checked here, every bad value ends the
    node with one line, whatever file it is in.
    """
    ros_args = _ros_arguments(args)
    name, namespace = node_key, "/"
    files: list[str] = []
    params: list[str] = []
    for flag, value in itertools.pairwise([*ros_args, ""]):  # each flag with what follows
        if flag == "--params-file":
            files.append(value)
        elif flag in ("-p", "--param"):
            params.append(value)
        elif flag in ("-r", "--remap"):
            target, _, replacement = value.rpartition(":=")
            if target.rsplit(":", 1)[-1] == "__node":
                name = replacement
            elif target.rsplit(":", 1)[-1] == "__ns":
                namespace = replacement if replacement.startswith("/") else "/" + replacement
    try:
        _check_values(files, params, namespace.rstrip("/") + "/" + name,
                      {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[node_key]})
    except P.ParameterError as err:
        err.node_name = name  # type: ignore[attr-defined]
        raise


def _check_values(files: list[str], params: list[str], full_name: str,
                  schema: dict[str, P.Spec]) -> None:
    for path in files:
        try:
            with open(path) as handle:
                document = yaml.safe_load(handle)
        except OSError as err:
            raise P.ParameterError(f"cannot read params file {path}: {err.strerror}") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
            why = getattr(err, "problem", None) or str(err).strip().splitlines()[0]
            raise P.ParameterError(f"params file {path} is not valid YAML: {why}{where}") \
                from None
        if document is None:
            continue
        if not isinstance(document, dict):
            raise P.ParameterError(f"params file {path}: expected a mapping of node names")
        for key, section in document.items():
            if not _key_pattern(str(key)).match(full_name):
                continue
            values = section.get("ros__parameters") if isinstance(section, dict) else None
            if not isinstance(values, dict):
                raise P.ParameterError(f"params file {path}: '{key}' needs a "
                                       "'ros__parameters' mapping")
            for dotted, value in P.flatten(values).items():
                if dotted in schema:
                    try:
                        P.check_value(dotted, value, schema[dotted])
                    except P.ParameterError as err:
                        raise P.ParameterError(f"{path}: {err}") from None
    for assignment in params:
        dotted, sep, text = assignment.partition(":=")
        if sep and dotted in schema:
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                raise P.ParameterError(f"parameter '{dotted}': cannot parse {text!r} as a "
                                       "YAML value (-p)") from None
            P.check_value(dotted, value, schema[dotted])


def run_node(node_factory: Callable[[], Node], args: list[str] | None = None,
             name: str | None = None) -> NoReturn:
    """The nodes' ``main``: init rclpy, build the node, spin it, exit.

    Exits (raises SystemExit) with 0 after a clean shutdown on SIGTERM/SIGINT,
    or with 2 after printing one line ``<node>: error: <reason>`` to stderr if
    the arguments or parameters are bad (no traceback). ``name`` is used in the
    message when the node could not even be created (default: the factory's
    ``NODE_NAME`` attribute or its name). A node may define ``close()``: it is
    called before the node is destroyed.
    """
    label = name or getattr(node_factory, "NODE_NAME", None) or getattr(
        node_factory, "__name__", "node")
    node_key = getattr(node_factory, "NODE_NAME", None)
    if node_key in P.SCHEMA:
        try:
            check_ros_arguments(list(sys.argv if args is None else args), node_key)
        except P.ParameterError as err:
            print(f"{getattr(err, 'node_name', label)}: error: {err}", file=sys.stderr)
            raise SystemExit(2) from None
    try:
        # Our own signal handlers (below) stop the spin loop between callbacks, so
        # that no callback runs into a context that rclpy's handler already shut down.
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as err:  # a malformed --ros-args or params file: rcl says why
        print(f"{label}: error: cannot start ROS: {str(err).strip().splitlines()[0]}",
              file=sys.stderr)
        raise SystemExit(2) from None
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGTERM, signal.SIGINT)}
    node = None
    executor = None
    code = 0
    try:
        node = node_factory()
        # One thread: rclpy's MultiThreadedExecutor costs ~5x the CPU per message and
        # drops samples at 250 Hz; long work (planning) runs in a worker thread.
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except P.ParameterError as err:
        print(f"{getattr(err, 'node_name', label)}: error: {err}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            # rclpy 7's Executor.shutdown does not wait for callbacks still running in
            # the pool; wait for them, so none touches an entity destroyed below.
            pool = getattr(executor, "_executor", None)
            if pool is not None:
                pool.shutdown(wait=True)
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    raise SystemExit(code)
