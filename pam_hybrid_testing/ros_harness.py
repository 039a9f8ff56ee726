"""Shared helpers for tests with real ROS nodes over real (localhost-only) DDS.

* :func:`configure_environment`: one ``ROS_DOMAIN_ID`` per test run (held by a
  lock file, so parallel runs on this machine never share a domain) and the DDS transport
  (:data:`TRANSPORTS`, discovery on this machine only), set in ``os.environ`` (so
  in-process rclpy joins it) and in :func:`ros_env` for subprocesses.
* :class:`NodeProcess`: a node as a real subprocess, output in a log file,
  stopped with SIGTERM; the log tails of live processes are attached to a
  failing test's report (see ``conftest.py``).
* :class:`RosTestClient`: an in-process rclpy node with waiting helpers that
  spin its executor until a condition holds or a timeout passes (never sleeps).

Usage from a test module (``test/conftest.py`` puts the repo on sys.path) or a benchmark::

    from pam_hybrid_testing.ros_harness import NodeProcess, RosTestClient
"""

from __future__ import annotations

import fcntl
import functools
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

from pam_hybrid_control.config.dds import local_dds_environment

REPO = Path(__file__).resolve().parent.parent
DEFAULT_PARAMS_FILE = REPO / "config" / "pam_hybrid.yaml"
# Generous: CI is slow and a first start may compile numba kernels (~30 s).
START_TIMEOUT = 120.0
STOP_TIMEOUT = 30.0
DEFAULT_TIMEOUT = 20.0

# The Fast DDS transports a run can use: the environment of every participant of the run,
# all on this machine only. "udp", the default, is the project's own (pam_hybrid_control.config
# .dds: the LOCALHOST range with a profile that announces UDPv4 on 127.0.0.1 only, so that
# shared memory stays idle); "shm+udp" is rmw_fastrtps's plain LOCALHOST range (shared memory
# and UDPv4, whatever FASTDDS_BUILTIN_TRANSPORTS says); "shm" is shared memory only.
# docs/reliability.md ("DDS transport") compares them.
TRANSPORTS: dict[str, dict[str, str]] = {
    "udp": local_dds_environment(),
    "shm+udp": {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"},
    "shm": {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
            "FASTDDS_BUILTIN_TRANSPORTS": "SHM"},
}
DEFAULT_TRANSPORT = "udp"
TRANSPORT_VARIABLE = "PAM_HYBRID_DDS_TRANSPORT"  # another of TRANSPORTS for a whole run
_TRANSPORT_KEYS = sorted({key for env in TRANSPORTS.values() for key in env})

_DOMAIN: int | None = None
_TRANSPORT: str | None = None
_DOMAIN_LOCK: IO[Any] | None = None
_LIVE: list[NodeProcess] = []


def endpoint_pid(gid: Iterable[int]) -> int | None:
    """The low 16 bits of the id of the process that owns a DDS endpoint, from its GID, or
    None when the GID's vendor is not eProsima (Fast DDS puts vendor id 01.0f, host id and
    the pid's low 16 bits in the first 6 bytes of every GUID prefix; other vendors differ)."""
    raw = bytes(gid)
    if raw[:2] != b"\x01\x0f":
        return None
    return int.from_bytes(raw[4:6], "little")


# --------------------------------------------------------------------------
# Environment


def reserve_domain() -> tuple[int, IO[Any]]:
    """A ROS_DOMAIN_ID in 1..100 that no other process on this machine holds.

    Starts at a pid-derived id and takes the first whose lock file it can
    flock (the same scheme as test_ament_index.py); the lock lives as long as
    the returned file stays open, and dies with the process.
    """
    lock_dir = Path(tempfile.gettempdir()) / "pam_hybrid_ros_domains"
    lock_dir.mkdir(exist_ok=True)
    start = os.getpid() % 100
    for i in range(100):
        domain = 1 + (start + i) % 100
        handle = open(lock_dir / f"{domain}.lock", "w")  # held open: it is the lock
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return domain, handle
    raise RuntimeError("no free ROS_DOMAIN_ID in 1..100")


def configure_environment(transport: str | None = None) -> int:
    """Reserve this run's domain (once), choose its DDS transport (once: ``transport``, else
    ``$PAM_HYBRID_DDS_TRANSPORT``, else :data:`DEFAULT_TRANSPORT`) and export both; returns
    the domain id.

    Must run before ``rclpy.init`` in this process (conftest.py does it at import): Fast DDS
    reads its transport settings once per process.
    """
    global _DOMAIN, _DOMAIN_LOCK, _TRANSPORT
    wanted = transport or _TRANSPORT or os.environ.get(TRANSPORT_VARIABLE) or DEFAULT_TRANSPORT
    if wanted not in TRANSPORTS:
        raise ValueError(f"unknown DDS transport {wanted!r} (${TRANSPORT_VARIABLE}); "
                         f"known: {', '.join(TRANSPORTS)}")
    if _TRANSPORT is not None and wanted != _TRANSPORT:
        raise RuntimeError(f"this process already runs DDS transport {_TRANSPORT!r}")
    _TRANSPORT = wanted
    if _DOMAIN is None:
        _DOMAIN, _DOMAIN_LOCK = reserve_domain()
    os.environ["ROS_DOMAIN_ID"] = str(_DOMAIN)
    os.environ.update(transport_env(_TRANSPORT))
    for key in _TRANSPORT_KEYS:
        if key not in TRANSPORTS[_TRANSPORT]:
            os.environ.pop(key, None)
    os.environ.pop("ROS_STATIC_PEERS", None)
    hear_interrupts()
    return _DOMAIN


def hear_interrupts() -> None:
    """Let this process, and every process it starts, hear SIGINT (Ctrl-C).

    A shell without job control starts a background command with SIGINT ignored; that
    survives exec, and a Python started so installs no KeyboardInterrupt handler. A test
    run started that way (``make test &``, a CI runner) would hand it to every tool and node
    it starts, and its Ctrl-C tests would find a tool that cannot be interrupted. A handler
    of this process's own is reset to the default at exec: the children hear SIGINT again.
    """
    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.SIG_IGN):
        signal.signal(signal.SIGINT, signal.default_int_handler)


def transport_env(transport: str) -> dict[str, str]:
    """The environment variables of a DDS transport of :data:`TRANSPORTS`, plus its name in
    ``$PAM_HYBRID_DDS_TRANSPORT`` (so that a child test run or benchmark keeps it)."""
    return {**TRANSPORTS[transport], TRANSPORT_VARIABLE: transport}


def current_transport() -> str:
    """The DDS transport of this run (after :func:`configure_environment`)."""
    if _TRANSPORT is None:
        raise RuntimeError("configure_environment() has not run")
    return _TRANSPORT


def ros_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for a node subprocess: this run's domain and DDS transport (discovery on
    this machine only), the repo importable, unbuffered and uncoloured output."""
    domain = configure_environment()
    env = {k: v for k, v in os.environ.items() if k not in _TRANSPORT_KEYS}
    path = [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env.update(transport_env(current_transport()))
    env.update({
        "ROS_DOMAIN_ID": str(domain),
        "PYTHONPATH": os.pathsep.join(path),
        "PYTHONUNBUFFERED": "1",
        "RCUTILS_COLORIZED_OUTPUT": "0",
        "RCUTILS_LOGGING_BUFFERED_STREAM": "0",
    })
    env.update(extra or {})
    return env


# --------------------------------------------------------------------------
# Node subprocesses


def _param_text(value: Any) -> str:
    """A value as ``-p name:=VALUE`` wants it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_param_text(v) for v in value) + "]"
    return str(value)


class NodeProcess:
    """A node run as a real subprocess: ``python -m MODULE --ros-args ...``.

    ``params`` become ``-p name:=value``; ``params_file`` defaults to the
    repo's YAML (None: no params file). Output (stdout and stderr) goes to
    ``log_path``. Use as a context manager or call :meth:`start`/:meth:`stop`.
    """

    def __init__(self, module: str, log_dir: Path | str, *, name: str | None = None,
                 params_file: Path | str | None = DEFAULT_PARAMS_FILE,
                 params: dict[str, Any] | None = None, ros_args: Iterable[str] = (),
                 args: Iterable[str] = (), env: dict[str, str] | None = None,
                 cwd: Path | str = REPO) -> None:
        self.module = module
        self.name = name or module.rsplit(".", 1)[-1]
        self.log_path = Path(log_dir) / f"{self.name}-{time.monotonic_ns()}.log"
        cmd = [sys.executable, "-m", module, *args, "--ros-args"]
        if params_file is not None:
            cmd += ["--params-file", str(params_file)]
        for key, value in (params or {}).items():
            cmd += ["-p", f"{key}:={_param_text(value)}"]
        cmd += list(ros_args)
        self.cmd = cmd
        self.env = ros_env(env)
        self.cwd = Path(cwd)
        self.proc: subprocess.Popen | None = None
        self._log: IO[bytes] | None = None

    def start(self) -> NodeProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.cmd, cwd=self.cwd, env=self.env,
                                     stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        _LIVE.append(self)
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def wait(self, timeout: float = STOP_TIMEOUT) -> int:
        """Wait for the process to exit by itself; its exit code."""
        assert self.proc is not None, "not started"
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is not None:
                self._closed()

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGTERM, wait up to ``timeout`` s (then SIGKILL); the exit code
        (negative: killed by that signal)."""
        if self.proc is None:
            raise RuntimeError("not started")
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._closed()
        return self.proc.returncode

    def _closed(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self in _LIVE:
            _LIVE.remove(self)

    def log_text(self) -> str:
        if self._log is not None:
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def child_pid(self) -> int:
        """The pid of this node's one child process (a wall-mode plant's physics process)."""
        assert self.proc is not None, "not started"
        pid = self.proc.pid
        [child] = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        return int(child)

    def log_tail(self, lines: int = 60) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        if self.proc is not None:
            self.stop()

    def __repr__(self) -> str:
        return f"NodeProcess({self.name!r}, pid={self.proc.pid if self.proc else None})"


def live_processes() -> list[NodeProcess]:
    """Node processes started and not yet stopped (for failure reports)."""
    return list(_LIVE)


# --------------------------------------------------------------------------
# In-process test client


class TimeoutError_(AssertionError):
    """A wait ran out of time (an AssertionError, so pytest shows it as a failure)."""


class Collector:
    """Messages of one topic: the last ``keep`` in ``items``, ``total`` ever received."""

    def __init__(self, keep: int) -> None:
        self.items: deque = deque(maxlen=keep)
        self.total = 0

    def append(self, msg: Any) -> None:
        self.items.append(msg)
        self.total += 1

    def since(self, mark: int) -> list:
        """Messages received after ``total`` was ``mark`` (as many as are kept)."""
        new = self.total - mark
        if new <= 0:
            return []
        items = list(self.items)
        return items[-new:] if new <= len(items) else items


class RosTestClient:
    """An rclpy node in the test process with helpers that spin while waiting.

    Topics are the :class:`pam_hybrid_msgs_py.Topic` objects (name, type, QoS);
    services the :class:`pam_hybrid_msgs_py.Service` objects or a
    ``(srv_type, absolute_name)`` pair. Every wait spins this client's executor
    until the condition holds and raises :class:`TimeoutError_` (an
    AssertionError naming what was awaited) when ``timeout`` s pass.
    """

    def __init__(self, name: str = "pam_test_client", context: Any = None,
                 keep: int = 20000) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self._rclpy = rclpy
        self.node = rclpy.create_node(f"{name}_{os.getpid()}", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._keep = keep
        self._messages: dict[str, Collector] = {}
        self._subscriptions: dict[str, Any] = {}
        self._publishers: dict[str, Any] = {}
        self._clients: dict[str, Any] = {}

    # -- spinning ------------------------------------------------------------

    def spin_once(self, timeout: float = 0.05) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def wait_until(self, predicate: Callable[[], Any], timeout: float = DEFAULT_TIMEOUT,
                   what: str = "a condition", process: NodeProcess | None = None) -> Any:
        """Spin until ``predicate()`` is truthy; return its value. Fails early
        if ``process`` (a node the condition depends on) has exited."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if process is not None and process.proc is not None and not process.running:
                raise TimeoutError_(f"{process.name} exited with {process.returncode} while "
                                    f"waiting for {what}:\n{process.log_tail()}")
            if time.monotonic() > deadline:
                raise TimeoutError_(f"timed out after {timeout:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, duration: float) -> None:
        """Keep processing callbacks for ``duration`` s (to observe that something
        does NOT happen, or to collect a window of messages)."""
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, deadline - time.monotonic())))

    # -- topics ----------------------------------------------------------------

    def subscribe(self, topic: Any) -> Collector:
        """Start collecting ``topic``'s messages (idempotent); its :class:`Collector`."""
        if topic.name not in self._subscriptions:
            store = Collector(self._keep)
            self._messages[topic.name] = store
            # A recorder's deep reader queue: DDS fills it in its own threads, so this
            # client loses nothing while busy (publishing a flood, checking a record).
            from pam_hybrid_msgs_py import recorder_qos

            self._subscriptions[topic.name] = self.node.create_subscription(
                topic.type, topic.name, store.append, recorder_qos(topic))
        return self._messages[topic.name]

    def messages(self, topic: Any) -> list:
        """All messages kept on ``topic`` so far (subscribing if needed)."""
        return list(self.subscribe(topic).items)

    def clear(self, topic: Any) -> None:
        self.subscribe(topic).items.clear()

    def wait_for_messages(self, topic: Any, count: int = 1, timeout: float = DEFAULT_TIMEOUT,
                          predicate: Callable[[Any], bool] | None = None,
                          process: NodeProcess | None = None) -> list:
        """Spin until ``count`` messages (those matching ``predicate``, if given)
        arrived on ``topic`` after this call; returns them in arrival order."""
        store = self.subscribe(topic)
        mark = store.total
        got: list = []

        def collect() -> bool:
            nonlocal mark
            for msg in store.since(mark):
                if predicate is None or predicate(msg):
                    got.append(msg)
            mark = store.total
            return len(got) >= count

        self.wait_until(collect, timeout, f"{count} message(s) on '{topic.name}'", process)
        return got[:count]

    def latest(self, topic: Any, timeout: float = DEFAULT_TIMEOUT) -> Any:
        """The next message to arrive on ``topic`` (may be one queued a while ago
        if this client has not spun lately; see :meth:`newest`)."""
        return self.wait_for_messages(topic, 1, timeout)[0]

    def drain(self, max_spins: int = 10000) -> None:
        """Process every message already delivered to this client (without waiting)."""
        for _ in range(max_spins):
            before = sum(c.total for c in self._messages.values())
            self.executor.spin_once(timeout_sec=0.0)
            if sum(c.total for c in self._messages.values()) == before:
                return

    def newest(self, topic: Any, timeout: float = DEFAULT_TIMEOUT,
               process: NodeProcess | None = None) -> Any:
        """The most recent message on ``topic``: waits for one new message, then
        drains the backlog (a reader queue can hold samples hundreds of ms old)."""
        self.wait_for_messages(topic, 1, timeout, process=process)
        self.drain()
        return self.subscribe(topic).items[-1]

    def publisher(self, topic: Any) -> Any:
        if topic.name not in self._publishers:
            self._publishers[topic.name] = self.node.create_publisher(
                topic.type, topic.name, topic.qos)
        return self._publishers[topic.name]

    def publish(self, topic: Any, msg: Any) -> None:
        self.publisher(topic).publish(msg)

    def wait_for_subscribers(self, topic: Any, count: int = 1,
                             timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until ``count`` subscriptions matched our publisher of ``topic``
        (discovery done: what we publish next is received)."""
        pub = self.publisher(topic)
        self.wait_until(lambda: pub.get_subscription_count() >= count, timeout,
                        f"{count} subscriber(s) of '{topic.name}'")

    def wait_for_publishers(self, topic: Any, count: int = 1,
                            timeout: float = DEFAULT_TIMEOUT) -> None:
        sub = self._subscription(topic)
        self.wait_until(lambda: sub.get_publisher_count() >= count, timeout,
                        f"{count} publisher(s) of '{topic.name}'")

    def wait_for_endpoints(self, process: NodeProcess, subscribes: Iterable[Any] = (),
                           publishes: Iterable[Any] = (),
                           timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until discovery lists a subscription of ``process`` itself on each of
        ``subscribes`` and a publisher of it on each of ``publishes`` — not those of a
        killed predecessor with the same node name, which stay listed (and matched) until
        their lease runs out, so that a count of matched endpoints cannot tell them apart."""
        assert process.proc is not None, f"{process.name} was never started"
        pid = process.proc.pid & 0xFFFF
        graph = self.node

        def listed(endpoints: Callable[[str], list], topic: Any) -> bool:
            return any(endpoint_pid(info.endpoint_gid) in (pid, None)
                       for info in endpoints(graph.resolve_topic_name(topic.name)))

        wanted = [(graph.get_subscriptions_info_by_topic, topic) for topic in subscribes]
        wanted += [(graph.get_publishers_info_by_topic, topic) for topic in publishes]
        for endpoints, topic in wanted:
            self.wait_until(functools.partial(listed, endpoints, topic), timeout,
                            f"{process.name}'s endpoint on '{topic.name}'", process)

    def _subscription(self, topic: Any) -> Any:
        self.subscribe(topic)
        return self._subscriptions[topic.name]

    def wait_for_node(self, name: str, timeout: float = DEFAULT_TIMEOUT,
                      namespace: str = "/", process: NodeProcess | None = None) -> None:
        """Wait until node ``name`` is on the graph."""
        self.wait_until(lambda: (name, namespace) in self.node.get_node_names_and_namespaces(),
                        timeout, f"node '{name}' on the graph", process)

    # -- services ------------------------------------------------------------

    @staticmethod
    def _service(service: Any) -> tuple[Any, str]:
        if isinstance(service, tuple):
            return service
        return service.type, service.full_name

    def client(self, service: Any) -> Any:
        srv_type, name = self._service(service)
        if name not in self._clients:
            self._clients[name] = self.node.create_client(srv_type, name)
        return self._clients[name]

    def wait_for_service(self, service: Any, timeout: float = DEFAULT_TIMEOUT,
                         process: NodeProcess | None = None) -> Any:
        """Wait until ``service`` is available; returns its client."""
        client = self.client(service)
        self.wait_until(client.service_is_ready, timeout,
                        f"service '{self._service(service)[1]}'", process)
        return client

    def call(self, service: Any, request: Any = None, timeout: float = DEFAULT_TIMEOUT,
             process: NodeProcess | None = None) -> Any:
        """Call ``service`` (waiting for it first) and return the response."""
        srv_type, name = self._service(service)
        client = self.wait_for_service(service, timeout, process)
        future = client.call_async(request if request is not None else srv_type.Request())
        self.wait_until(future.done, timeout, f"the answer of '{name}'", process)
        if future.exception() is not None:
            raise future.exception()
        return future.result()

    def call_resending(self, service: Any, make_request: Callable[[], Any] | None = None,
                       timeout: float = 120.0, process: NodeProcess | None = None,
                       every: float = 2.0) -> Any:
        """Call an idempotent ``service``, sending the request again every ``every`` s until
        one is answered: after a SIGKILL, discovery lists the dead server for a while, and a
        request matched only to it is never answered (service requests are volatile).
        ``make_request()`` builds each request (default: an empty one)."""
        srv_type, name = self._service(service)
        proxy = self.wait_for_service(service, timeout, process)
        state: dict[str, Any] = {"future": None, "sent": 0.0}

        def answered() -> Any:
            future = state["future"]
            if future is not None and future.done():
                return future.result()
            if time.monotonic() - state["sent"] >= every:
                if future is not None:
                    proxy.remove_pending_request(future)
                state["future"] = proxy.call_async(
                    make_request() if make_request else srv_type.Request())
                state["sent"] = time.monotonic()
            return None

        return self.wait_until(answered, timeout, f"an answer of '{name}'", process)

    def set_parameters(self, node_name: str, values: dict[str, Any],
                       timeout: float = DEFAULT_TIMEOUT) -> list:
        """Set parameters of ``node_name`` through its real ``set_parameters``
        service; the list of ``rcl_interfaces/msg/SetParametersResult``."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request()
        request.parameters = [Parameter(k, value=v).to_parameter_msg()
                              for k, v in values.items()]
        # Resent until answered (setting the same values again changes nothing): beside
        # CPU burners, a restarted planner once never received this service's requests
        # for 12 minutes while it answered get_parameters (which was resent).
        response = self.call_resending((SetParameters, f"/{node_name}/set_parameters"),
                                       lambda: request, timeout)
        return list(response.results)

    def get_parameters(self, node_name: str, names: Iterable[str],
                       timeout: float = DEFAULT_TIMEOUT) -> dict[str, Any]:
        """Current values of ``names`` on ``node_name`` (Python values; arrays as lists)."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        names = list(names)
        response = self.call_resending((GetParameters, f"/{node_name}/get_parameters"),
                                       lambda: GetParameters.Request(names=names), timeout)
        out = {}
        for name, value in zip(names, response.values, strict=True):
            v = parameter_value_to_python(value)
            out[name] = list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v
        return out

    def destroy(self) -> None:
        for client in self._clients.values():
            self.node.destroy_client(client)
        self.executor.shutdown()
        self.node.destroy_node()
