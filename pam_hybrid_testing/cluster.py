"""The three nodes as real processes, and the client-side steps of a throw.

:class:`Cluster` runs the plant, planner and monitor as subprocesses (each restartable on its
own, each with the repo's params file plus an overlay of its own section); the functions below
are what every scenario does through them: reset the arm, request a throw, wait into it, wait
for its end event or for the monitor's summary. Shared by test/ and benchmarks/.
"""

from __future__ import annotations

import json
import re
import signal
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.srv import GetParameters, SetParameters

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.monitor_node import HEARING_PLANT
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_STATES,
    LAST_SUMMARY,
    MONITOR_INPUTS,
    MONITOR_NODE,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_THROW,
    PLANNER_NODE,
    PLANT_NODE,
    RESET,
    MessageError,
    ns_from_time,
    parse_event,
    parse_plant_status,
)
from pam_hybrid_msgs_py.wire import NO_MEASUREMENT_REFUSAL
from pam_hybrid_testing.ros_harness import (
    START_TIMEOUT,
    NodeProcess,
    RosTestClient,
    TimeoutError_,
)

# One precharge level keeps the torque-mode cold start to seconds; the strategy itself is
# tested offline (test/unit/test_planner_study.py).
FAST_PLANNER: dict[str, Any] = {"solver.precharge_levels_mpa": [0.64]}
PLAN_TIMEOUT = 300.0  # s: a cold-start plan takes 1-5 s here; CI may be much slower
SETTLE = 30.0  # s after a (re)start in which "no fresh measurement" refusals are retried
RECORD_TIMEOUT = 90.0  # s: horizon + end margin + finalising (PNG) on a busy machine
SET_PROBE_TIMEOUT = 30.0  # s a (re)started node has to answer a no-op set_parameters
READY_RESTARTS = 2  # restarts of a node that never answers it (see Cluster.wait_ready)
DEFAULTS = P.load_params()
PERIOD = DEFAULTS.model["model.control_period"]
PERIOD_NS = int(round(PERIOD * 1e9))
TIMEOUT_TICKS = int(round(DEFAULTS.plant["command_timeout"] / PERIOD))

MODULES = {"plant": "pam_hybrid_sim.plant_node", "planner": "pam_hybrid_control.ros.planner_node",
           "monitor": "pam_hybrid_control.ros.monitor_node"}
NODE_NAMES = {"plant": PLANT_NODE, "planner": PLANNER_NODE, "monitor": MONITOR_NODE}
SERVICES = {"plant": RESET, "planner": PLAN_THROW, "monitor": LAST_SUMMARY}
NODE_KEYS = {"plant": P.PLANT_NODE, "planner": P.PLANNER_NODE, "monitor": P.MONITOR_NODE}
# What the scenarios wait on: subscribed before the first throw so that nothing is missed.
WATCHED_TOPICS = (JOINT_STATES, PAM_PRESSURE, DIAGNOSTICS, PLAN_EVENTS)


# --------------------------------------------------------------------------------------
# The nodes


class Cluster:
    """Plant, planner and monitor as real subprocesses, each restartable on its own.

    Each node gets the repo's params file plus an overlay of its own section (a node's
    section in a file beats ``-p``): the planner's fast strategy, the monitor's record
    folder, and whatever the caller adds.
    """

    def __init__(self, log_dir: Path, record_dir: Path,
                 overlays: dict[str, dict[str, Any]] | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.record_dir = Path(record_dir)
        self.overlays = {"plant": {}, "planner": dict(FAST_PLANNER),
                         "monitor": {"record_dir": str(self.record_dir)}}
        for name, values in (overlays or {}).items():
            self.overlays[name].update(values)
        # Planner and monitor follow the plant's clock: sim time from a lockstep plant's
        # /clock (the default), the wall clock beside a wall-mode plant (no /clock).
        lockstep = self.overlays["plant"].get("clock.mode",
                                              DEFAULTS.plant["clock.mode"]) == "lockstep"
        self.wall_clock = not lockstep  # the plant's time is the system clock
        for name in ("planner", "monitor"):
            self.overlays[name].setdefault("use_sim_time", lockstep)
        self.procs: dict[str, NodeProcess] = {}
        self.starts = Counter()
        # Monotonic time of each node's last start, or resume after a SIGSTOP.
        self.started_at: dict[str, float] = {}
        self.settle_s: list[float] = []  # waits for the planner to hear a (re)started node

    def _process(self, name: str) -> NodeProcess:
        node = NODE_NAMES[name]
        overlay = self.log_dir / f"{node}_overlay.yaml"
        overlay.write_text(yaml.safe_dump({node: {"ros__parameters": self.overlays[name]}}))
        self.starts[name] += 1
        return NodeProcess(MODULES[name], self.log_dir, name=f"{name}{self.starts[name]}",
                           ros_args=["--params-file", str(overlay)])

    def start(self, *names: str) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for name in names or tuple(MODULES):
            self.procs[name] = self._process(name).start()
            self.started_at[name] = time.monotonic()

    def wait_ready(self, client: RosTestClient, *names: str,
                   timeout: float = START_TIMEOUT) -> None:
        """Wait until each node answers on its parameter services (sent again every 2 s:
        after a SIGKILL, discovery lists the dead node's services for a while and a
        request matched only to them is never answered) and its main service is up; the
        plant has published, the monitor's own readers are discovered.

        A running node that does not answer ``get_parameters`` within ``timeout``, or an
        empty (no-op) ``set_parameters`` within SET_PROBE_TIMEOUT, is restarted, at most
        READY_RESTARTS times, with a warning: beside CPU burners a planner restarted after
        a SIGKILL twice answered the one and, for the 12 minutes the run went on, never
        the other, and once answered neither for 10 minutes; every later test failed.

        The monitor is ready once it logs that it hears the plant (when one runs): DDS
        matches each reader on its own, and a monitor restarted in the soak had its readers
        discovered, the plant's diagnostics arriving, and no joint state for 6 s."""
        for name in names or tuple(MODULES):
            for restarts in range(READY_RESTARTS + 1):
                if self._ready(client, name, timeout):
                    break
                if restarts == READY_RESTARTS:
                    raise TimeoutError_(f"{name} never answered its parameter services "
                                        f"after {READY_RESTARTS} restarts")
                warnings.warn(f"{name} did not answer its parameter services: restarted",
                              stacklevel=2)
                self.kill(name, signal.SIGTERM)
                self.start(name)

    def _ready(self, client: RosTestClient, name: str, timeout: float) -> bool:
        proc, node = self.procs[name], NODE_NAMES[name]
        try:
            # Beside CPU burners a planner restarted after a SIGKILL once answered neither
            # for the 10 minutes the run went on: restarted like one that answers only this.
            client.call_resending((GetParameters, f"/{node}/get_parameters"),
                                  lambda: GetParameters.Request(names=["model.mass"]), timeout,
                                  proc)
            client.call_resending((SetParameters, f"/{node}/set_parameters"),
                                  SetParameters.Request, SET_PROBE_TIMEOUT, proc)
        except TimeoutError_:
            if not proc.running:
                raise
            return False
        client.wait_for_service(SERVICES[name], timeout, process=proc)
        if name == "plant":
            client.wait_for_messages(JOINT_STATES, 1, timeout, process=proc)
        if name == "monitor":  # subscribed (itself: a killed one's readers linger)
            client.wait_for_endpoints(proc, subscribes=MONITOR_INPUTS, timeout=timeout)
            if "plant" in self.procs and self.procs["plant"].running:
                self.wait_monitor_hears(client, HEARING_PLANT, timeout)
        return True

    def wait_monitor_hears(self, client: RosTestClient, line: str,
                           timeout: float = START_TIMEOUT) -> None:
        """Wait until the running monitor has logged ``line`` (HEARING_PLANT: the plant's
        measurements reach it; HEARING_PLANNER: the planner's events do)."""
        proc = self.procs["monitor"]
        client.wait_until(lambda: line in proc.log_text(), timeout, f"the monitor {line!r}", proc)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Send ``sig`` and wait for the exit; the exit code."""
        proc = self.procs[name]
        assert proc.proc is not None
        proc.proc.send_signal(sig)
        return proc.wait(60.0)

    def restart(self, client: RosTestClient, name: str, sig: int = signal.SIGTERM) -> None:
        if self.procs[name].running:
            self.kill(name, sig)
        self.start(name)
        self.wait_ready(client, name)

    def heal(self, client: RosTestClient) -> None:
        """Restart whatever died (so that one failed test does not fail the next ones)."""
        dead = [name for name, proc in self.procs.items() if not proc.running]
        for name in dead:
            self.start(name)
        if dead:
            self.wait_ready(client, *dead)

    def rss_kb(self, name: str) -> int:
        """Resident set size of a node process [kB] (VmRSS in /proc/<pid>/status)."""
        proc = self.procs[name].proc
        assert proc is not None
        status = Path(f"/proc/{proc.pid}/status").read_text()
        return int(re.search(r"^VmRSS:\s+(\d+)\s+kB", status, re.M).group(1))

    def stop_all(self) -> dict[str, int | None]:
        return {name: (proc.stop() if proc.running else proc.returncode)
                for name, proc in self.procs.items()}

    @contextmanager
    def running(self, client: RosTestClient) -> Iterator[Cluster]:
        """Every node started, ``client`` subscribed to :data:`WATCHED_TOPICS` and every node
        ready; every node stopped on leaving."""
        self.start()
        try:
            for topic in WATCHED_TOPICS:
                client.subscribe(topic)
            self.wait_ready(client)
            yield self
        finally:
            self.stop_all()


# --------------------------------------------------------------------------------------
# The steps of a throw, seen from the client


def now_ns(client: RosTestClient) -> int:
    return client.node.get_clock().now().nanoseconds


def plant_time_ns(client: RosTestClient, cluster: Cluster) -> int:
    """The plant's time now [ns]: a wall-mode plant's is the system clock, read here (its
    samples may come late, in a burst, after the node's thread was held inside DDS); a
    lockstep plant's is its own, which falls behind the system clock whenever it waits
    (the newest joint state's stamp)."""
    if cluster.wall_clock:
        return time.time_ns()
    return ns_from_time(client.newest(JOINT_STATES, process=cluster.procs["plant"]).header.stamp)


def plant_counters(client: RosTestClient, cluster: Cluster) -> dict[str, str]:
    """Plant diagnostics published after this call (2 Hz, and on every change), judged by
    their stamps in the plant's time (:func:`plant_time_ns`)."""
    since = plant_time_ns(client, cluster)
    [msg] = client.wait_for_messages(
        DIAGNOSTICS, 1, 30.0, process=cluster.procs["plant"],
        predicate=lambda m: (ns_from_time(m.header.stamp) >= since
                             and parse_plant_status(m) is not None))
    return parse_plant_status(msg)


def set_param(client: RosTestClient, node: str, name: str, value: Any) -> None:
    [result] = client.set_parameters(node, {name: value})
    assert result.successful, f"{node} refused {name}={value!r}: {result.reason}"


def at_rest(msg: Any) -> bool:
    return msg.position[0] == 0.0 and msg.velocity[0] == 0.0


def reset(client: RosTestClient, cluster: Cluster) -> None:
    response = client.call(RESET, process=cluster.procs["plant"])
    assert response.success, response.message
    client.wait_until(lambda: at_rest(client.newest(JOINT_STATES)), 30.0,
                      "the arm at rest after reset", cluster.procs["plant"])


def request_throw(client: RosTestClient, cluster: Cluster, mode: str | None = None) -> dict:
    """Reset the arm and request a throw; the planner's answer (it must succeed).

    Within SETTLE s of a node's (re)start or resume the planner may not hear the plant yet (DDS
    discovery: seconds on a loaded machine) or just missed 0.2 s of it (a new participant's
    shared-memory port check stalls the plant's publishing for 333 ms: a quick soak's
    trial 2 s after a monitor restart); it then refuses with "no fresh measurement" and
    streams nothing, and the request is sent again.
    """
    if mode:
        set_param(client, PLANNER_NODE, "task.mode", mode)
    reset(client, cluster)
    first = time.monotonic()
    deadline = max(cluster.started_at.values(), default=0.0) + SETTLE
    retried = False
    while True:
        response = client.call(PLAN_THROW, timeout=PLAN_TIMEOUT,
                               process=cluster.procs["planner"])
        if response.success:
            if retried:
                cluster.settle_s.append(round(time.monotonic() - first, 2))
            return json.loads(response.message)
        if not (response.message.startswith(NO_MEASUREMENT_REFUSAL)
                and time.monotonic() < deadline):
            raise AssertionError(f"throw refused: {response.message}")
        retried = True
        client.spin_for(0.5)


def wait_into_throw(client: RosTestClient, cluster: Cluster, start: float,
                    seconds: float) -> None:
    """Until the plant's time is ``seconds`` past the throw's start. A wall-mode plant's time
    is the system clock, read here: the samples that tell it may come late, in a burst,
    after the plant node's thread was held inside DDS (its physics runs on meanwhile), and a
    trial that waited for them came to its fault after the throw had ended. In lockstep: the
    newest joint state's stamp."""
    target = int(round((start + seconds) * 1e9))
    client.wait_until(lambda: plant_time_ns(client, cluster) >= target, 30.0 + seconds,
                      f"the throw {seconds:g} s in",
                      cluster.procs["plant"])


def wait_summary(client: RosTestClient, cluster: Cluster, throw_id: str,
                 timeout: float = RECORD_TIMEOUT) -> dict:
    """The monitor's summary of ``throw_id`` once its record is finalised (or failed)."""
    def done() -> dict | None:
        response = client.call(LAST_SUMMARY, process=cluster.procs["monitor"])
        if response.success:
            summary = json.loads(response.message)
            if summary.get("throw_id") == throw_id:
                return summary
        client.spin_for(0.2)
        return None

    return client.wait_until(done, timeout, f"the monitor's summary of {throw_id}",
                             cluster.procs["monitor"])


def wait_event(client: RosTestClient, throw_id: str, kinds: tuple[str, ...],
               timeout: float = 60.0, process: NodeProcess | None = None) -> dict:
    """A plan event of ``throw_id`` whose kind is in ``kinds`` (seen since subscribing)."""
    return client.wait_until(lambda: seen_event(client, throw_id, kinds), timeout,
                             f"event {kinds} of {throw_id}", process)


def seen_event(client: RosTestClient, throw_id: str, kinds: tuple[str, ...]) -> dict | None:
    """The first plan event of ``throw_id`` of a kind in ``kinds`` this client has seen."""
    for msg in list(client.subscribe(PLAN_EVENTS).items):
        try:
            event = parse_event(msg)
        except MessageError:
            continue
        if event.get("throw_id") == throw_id and event.get("event") in kinds:
            return event
    return None

