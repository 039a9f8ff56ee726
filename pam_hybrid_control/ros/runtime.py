"""How a node process runs: arguments checked, rclpy started, one executor, clean exit.

:func:`run_node` is the ``main`` of the three nodes. :func:`follow_lock_memory`
keeps the process's memory locked in RAM as a node's ``lock_memory`` parameter
says (:mod:`pam_hybrid_control.realtime`).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, NoReturn

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from pam_hybrid_control import realtime
from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.params_files import check_ros_arguments

if TYPE_CHECKING:
    from pam_hybrid_control.ros.parameters import ParameterStore

__all__ = ["run_node", "follow_lock_memory"]

# How long one spin waits for work before it looks at the stop flag again [s].
SPIN_TIMEOUT = 0.1
# How long the executor may take to finish at shutdown [s].
EXECUTOR_SHUTDOWN_TIMEOUT = 2.0


def run_node(node_factory: Callable[[], Node], args: list[str] | None = None,
             name: str | None = None) -> NoReturn:
    """The nodes' ``main``: check the arguments, init rclpy, build the node, spin it, exit.

    Exits (raises SystemExit) with 0 after a clean shutdown on SIGTERM/SIGINT,
    or with 2 after printing one line ``<node>: error: <reason>`` to stderr if
    the arguments or parameters are bad (no traceback). ``name`` is used in the
    message when the node could not even be created (default: the factory's
    ``NODE_NAME`` attribute or its name). A node may define ``close()``: it is
    called before the node is destroyed. Every node that was built logs one line
    when it stops, ``<node> stopped``, followed by its ``stop_summary()`` if it has one
    (e.g. ``pam_plant stopped after 1250 ticks``). A node that stopped itself for a
    failure (by a SIGTERM to its own process) sets ``exit_code`` to the code to exit with.
    """
    label = name or getattr(node_factory, "NODE_NAME", None) or getattr(
        node_factory, "__name__", "node")
    node_key = getattr(node_factory, "NODE_NAME", None)
    if node_key in P.SCHEMA:
        try:
            check_ros_arguments(list(sys.argv if args is None else args), node_key)
        except P.ParameterError as err:
            _fail(getattr(err, "node_name", label), str(err))
    try:
        # Our own signal handlers (below) stop the spin loop between callbacks, so
        # that no callback runs into a context that rclpy's handler already shut down.
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as err:  # a malformed --ros-args or params file: rcl says why
        _fail(label, f"cannot start ROS: {str(err).strip().splitlines()[0]}")
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGTERM, signal.SIGINT)}
    node = None
    executor = None
    code = 0
    try:
        node = node_factory()
        # One thread: rclpy's MultiThreadedExecutor costs ~5x the CPU per message and
        # drops samples at 250 Hz; long work (planning) runs in a worker thread. Its
        # callbacks run in this thread, so none is running once the loop has ended.
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
    except P.ParameterError as err:
        print(f"{getattr(err, 'node_name', label)}: error: {err}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # close() first, while the executor still holds the node: a node may spin it once
        # more to answer a request that the shutdown interrupted (the planner does).
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
        if executor is not None:
            executor.shutdown(timeout_sec=EXECUTOR_SHUTDOWN_TIMEOUT)
        if node is not None:
            node.get_logger().info(stop_line(node))
            code = code or getattr(node, "exit_code", 0)
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    raise SystemExit(code)


def stop_line(node: Node) -> str:
    """The line a node logs as it stops: its name and its ``stop_summary()`` if any."""
    summary = getattr(node, "stop_summary", None)
    text = summary() if callable(summary) else ""
    return f"{node.get_name()} stopped" + (f" {text}" if text else "")


def _fail(label: str, reason: str) -> NoReturn:
    print(f"{label}: error: {reason}", file=sys.stderr)
    raise SystemExit(2) from None


def follow_lock_memory(node: Node, store: ParameterStore) -> None:
    """Lock the process's memory now if ``lock_memory`` is true, and again (or unlock)
    whenever the parameter changes."""
    _apply_memory_lock(node, store.get("lock_memory"))

    def relock(changed: list[str]) -> None:
        if "lock_memory" in changed:
            _apply_memory_lock(node, store.get("lock_memory"))

    store.on_change(relock)


def _apply_memory_lock(node: Node, lock: bool) -> None:
    """Lock (or unlock) the process's memory; a lock that the system refuses is a
    warning, not an error (the node runs unlocked)."""
    problem = realtime.lock_memory() if lock else realtime.unlock_memory()
    if problem:
        node.get_logger().warning(f"lock_memory: {problem}; page faults may pause this node")
    elif lock:
        node.get_logger().info(f"lock_memory: {realtime.locked_kb()} kB locked in RAM")
