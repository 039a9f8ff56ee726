"""Reliability through the real nodes (issue 5): bad input, faults, load, and no record lost.

Every failure mode of ``docs/reliability.md`` is a *scenario function* below, run against the
three node executables as real processes over real (localhost-only) DDS, with this process as
the client. The tests at the end run each scenario briefly (``make test``, about two minutes);
``benchmarks/soak.py`` (``make soak``) imports the same functions and runs them long (1000+
parameter examples per node, a 10 s command flood, 20 planner kills, 100 throws, ...).

A scenario raises AssertionError (or :class:`ros_harness.TimeoutError_`) when the system
misbehaves and otherwise returns the figures it measured as a dict.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import resource
import signal
import subprocess
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType as PT
from rcl_interfaces.msg import ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically

from pam_hybrid_control.config import params as P
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_NAME,
    JOINT_STATES,
    LAST_SUMMARY,
    MONITOR_NODE,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_REFERENCE,
    PLAN_THROW,
    PLANNER_NODE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    RESET,
    TRACKING_ERROR,
    MessageError,
    motor_command_msg,
    ns_from_time,
    parse_event,
    parse_motor_command,
    parse_plant_status,
    parse_pressure,
    pressure_msg,
)
from pam_hybrid_testing.ros_harness import (
    REPO,
    START_TIMEOUT,
    NodeProcess,
    RosTestClient,
    TimeoutError_,
    ros_env,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # mcap_ros2 internals

# One precharge level keeps the torque-mode cold start to seconds (as in test_e2e.py);
# the strategy itself is tested offline.
FAST_PLANNER: dict[str, Any] = {"solver.precharge_levels_mpa": [0.64]}
PLAN_TIMEOUT = 300.0  # s: a cold-start plan takes 1-5 s here; CI may be much slower
SETTLE = 30.0  # s after a (re)start in which "no fresh measurement" refusals are retried
RECORD_TIMEOUT = 90.0  # s: horizon + end margin + finalising (PNG) on a busy machine
DEFAULTS = P.load_params()
PERIOD = DEFAULTS.model["model.control_period"]
PERIOD_NS = int(round(PERIOD * 1e9))
TIMEOUT_TICKS = int(round(DEFAULTS.plant["command_timeout"] / PERIOD))
FUZZ_EXAMPLES = 300  # per node in make test; the soak runs 1000+

MODULES = {"plant": "pam_hybrid_sim.plant_node", "planner": "pam_hybrid_control.ros.planner_node",
           "monitor": "pam_hybrid_control.ros.monitor_node"}
NODE_NAMES = {"plant": PLANT_NODE, "planner": PLANNER_NODE, "monitor": MONITOR_NODE}
SERVICES = {"plant": RESET, "planner": PLAN_THROW, "monitor": LAST_SUMMARY}
NODE_KEYS = {"plant": P.PLANT_NODE, "planner": P.PLANNER_NODE, "monitor": P.MONITOR_NODE}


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
        self.procs: dict[str, NodeProcess] = {}
        self.starts = Counter()
        self.started_at: dict[str, float] = {}  # monotonic time of each node's last start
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
        """Wait until each node answers on its parameter service (sent again every 2 s:
        after a SIGKILL, discovery lists the dead node's services for a while and a
        request matched only to them is never answered) and its main service is up."""
        for name in names or tuple(MODULES):
            proc, node = self.procs[name], NODE_NAMES[name]
            client.call_resending((GetParameters, f"/{node}/get_parameters"),
                                  lambda: GetParameters.Request(names=["model.mass"]), timeout,
                                  proc)
            client.wait_for_service(SERVICES[name], timeout, process=proc)
            if name == "plant":
                client.wait_for_messages(JOINT_STATES, 1, timeout, process=proc)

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


# --------------------------------------------------------------------------------------
# Small helpers


ns = ns_from_time


def now_ns(client: RosTestClient) -> int:
    return client.node.get_clock().now().nanoseconds


diag_values = parse_plant_status


def plant_counters(client: RosTestClient, cluster: Cluster) -> dict[str, str]:
    """Plant diagnostics published after this call (2 Hz, and on every change)."""
    since = now_ns(client)
    [msg] = client.wait_for_messages(
        DIAGNOSTICS, 1, 30.0, process=cluster.procs["plant"],
        predicate=lambda m: ns(m.header.stamp) >= since and diag_values(m) is not None)
    return diag_values(msg)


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

    Within SETTLE s of a planner or plant (re)start the planner may not hear the plant yet
    (DDS discovery: seconds on a loaded machine); it then refuses with "no fresh
    measurement" and streams nothing, and the request is sent again.
    """
    if mode:
        set_param(client, PLANNER_NODE, "task.mode", mode)
    reset(client, cluster)
    first = time.monotonic()
    deadline = max(cluster.started_at.get(n, 0.0) for n in ("planner", "plant")) + SETTLE
    retried = False
    while True:
        response = client.call(PLAN_THROW, timeout=PLAN_TIMEOUT,
                               process=cluster.procs["planner"])
        if response.success:
            if retried:
                cluster.settle_s.append(round(time.monotonic() - first, 2))
            return json.loads(response.message)
        if not (response.message.startswith("no fresh measurement")
                and time.monotonic() < deadline):
            raise AssertionError(f"throw refused: {response.message}")
        retried = True
        client.spin_for(0.5)


def wait_into_throw(client: RosTestClient, cluster: Cluster, start: float,
                    seconds: float) -> None:
    """Until the plant's time is ``seconds`` past the throw's start."""
    target = int(round((start + seconds) * 1e9))
    client.wait_until(lambda: ns(client.newest(JOINT_STATES).header.stamp) >= target,
                      30.0 + seconds, f"the throw {seconds:g} s in", cluster.procs["plant"])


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


def finished_records(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if root.exists() else []


def records_of(root: Path, throw_id: str) -> list[Path]:
    out = []
    for path in finished_records(root):
        try:
            if json.loads((path / "summary.json").read_text()).get("throw_id") == throw_id:
                out.append(path)
        except (OSError, ValueError):
            out.append(path)  # unreadable: check_record will say so
    return out


def check_record(path: Path, decode: bool = True) -> dict:
    """A finished record folder is whole: summary.json parses, the MCAP has its summary
    section and every message reads back (decoded with its embedded schema), and
    metadata.yaml counts the same messages. Returns summary.json."""
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError) as err:
        raise AssertionError(f"{path}: summary.json unreadable: {err}") from None
    bags = sorted((path / "bag").glob("*.mcap"))
    assert len(bags) == 1, f"{path}: expected one MCAP file, found {bags}"
    with open(bags[0], "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()] if decode else ())
        assert reader.get_summary() is not None, f"{bags[0]}: no MCAP summary section"
        try:
            items = reader.iter_decoded_messages() if decode else reader.iter_messages()
            count = sum(1 for _ in items)
        except Exception as err:  # noqa: BLE001 - any read error means a corrupt file
            raise AssertionError(f"{bags[0]}: unreadable: {type(err).__name__}: {err}") \
                from None
    metadata = yaml.safe_load((path / "bag" / "metadata.yaml").read_text())
    listed = metadata["rosbag2_bagfile_information"]["message_count"]
    assert listed == count, f"{path}: metadata.yaml counts {listed}, the bag holds {count}"
    summary["_bag_messages"] = count
    return summary


def flushed_messages(partial: Path) -> int:
    """Messages that reached the file of a bag still being written."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    for path in (partial / "bag").glob("*.mcap"):
        with open(path, "rb") as handle:
            try:
                for record in StreamReader(handle).records:
                    count += isinstance(record, Message)
            except Exception:  # noqa: BLE001 - the file ends mid-record: count what is there
                pass
    return count


def digest(paths: list[Path]) -> dict[str, str]:
    """sha256 of every file under ``paths``."""
    out = {}
    for root in paths:
        for file in sorted(root.rglob("*")):
            if file.is_file():
                out[str(file)] = hashlib.sha256(file.read_bytes()).hexdigest()
    return out


# --------------------------------------------------------------------------------------
# Bad input 1: parameters at run time, property-based


_FIELDS = {PT.PARAMETER_BOOL: "bool_value", PT.PARAMETER_INTEGER: "integer_value",
           PT.PARAMETER_DOUBLE: "double_value", PT.PARAMETER_STRING: "string_value",
           PT.PARAMETER_BYTE_ARRAY: "byte_array_value",
           PT.PARAMETER_BOOL_ARRAY: "bool_array_value",
           PT.PARAMETER_INTEGER_ARRAY: "integer_array_value",
           PT.PARAMETER_DOUBLE_ARRAY: "double_array_value",
           PT.PARAMETER_STRING_ARRAY: "string_array_value"}
_VALID_TYPES = frozenset(_FIELDS) | {PT.PARAMETER_NOT_SET}


def pv(kind: int, value: Any = None) -> ParameterValue:
    """A ParameterValue message of ``kind`` holding ``value`` (any type byte, even invalid)."""
    msg = ParameterValue(type=kind)
    if kind in _FIELDS:
        setattr(msg, _FIELDS[kind], value)
    return msg


def pv_python(value: ParameterValue) -> Any:
    """What get_parameters would return after ``value`` was accepted."""
    if value.type == PT.PARAMETER_NOT_SET:
        return None
    got = getattr(value, _FIELDS[value.type])
    return list(got) if hasattr(got, "__len__") and not isinstance(got, str) else got


def pv_from_python(value: Any) -> ParameterValue:
    if isinstance(value, bool):
        return pv(PT.PARAMETER_BOOL, value)
    if isinstance(value, int):
        return pv(PT.PARAMETER_INTEGER, value)
    if isinstance(value, float):
        return pv(PT.PARAMETER_DOUBLE, value)
    if isinstance(value, str):
        return pv(PT.PARAMETER_STRING, value)
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return pv(PT.PARAMETER_STRING_ARRAY, value)
    if isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool)
                                                for v in value):
        return pv(PT.PARAMETER_INTEGER_ARRAY, value)
    return pv(PT.PARAMETER_DOUBLE_ARRAY, [float(v) for v in value])


_NASTY_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, 5e-324, 0.0, -0.0,
                 -1.0, 2.0 ** 63]
_NASTY_STRINGS = ["", " ", "nan", "inf", "1.0", "pressure", "torque", "clamped", "precharge",
                  "\u00e9\u00e8", "x" * 2000, "runs/../..", "0"]

# Typos and another node's parameters: undeclared here, must be refused by name.
_UNDECLARED = ["model.mas", "task.modee", "substepz", "record_dir", "task.mode", "substeps"]


def nasty_values() -> st.SearchStrategy[ParameterValue]:
    """Wrong types, non-finite, huge, negative, empty, unset and unknown type bytes."""
    floats = st.floats(allow_nan=True, allow_infinity=True)
    return st.one_of(
        st.sampled_from(_NASTY_FLOATS).map(lambda x: pv(PT.PARAMETER_DOUBLE, x)),
        floats.map(lambda x: pv(PT.PARAMETER_DOUBLE, x)),
        st.integers(-2 ** 63, 2 ** 63 - 1).map(lambda x: pv(PT.PARAMETER_INTEGER, x)),
        st.sampled_from(_NASTY_STRINGS).map(lambda x: pv(PT.PARAMETER_STRING, x)),
        st.booleans().map(lambda x: pv(PT.PARAMETER_BOOL, x)),
        st.lists(floats, max_size=5).map(lambda x: pv(PT.PARAMETER_DOUBLE_ARRAY, x)),
        st.lists(st.integers(-10, 10), max_size=4).map(
            lambda x: pv(PT.PARAMETER_INTEGER_ARRAY, x)),
        st.lists(st.sampled_from(["motor_only", "precharge", "terminal_burst", "", "x"]),
                 max_size=4).map(lambda x: pv(PT.PARAMETER_STRING_ARRAY, x)),
        st.lists(st.booleans(), max_size=3).map(lambda x: pv(PT.PARAMETER_BOOL_ARRAY, x)),
        st.binary(max_size=3).map(
            lambda b: pv(PT.PARAMETER_BYTE_ARRAY, [bytes([c]) for c in b])),
        st.just(pv(PT.PARAMETER_NOT_SET)),
        st.integers(10, 255).map(lambda t: ParameterValue(type=t)),  # no such type
    )


_TIME_NAMES = ("task.horizon", "task.via_time", "solver.burst_min_duration",
               "solver.burst_max_duration")


def plausible_values(name: str, spec: P.Spec, default: Any) -> st.SearchStrategy[ParameterValue]:
    """Values near the allowed range, so that a good share of examples is accepted."""
    if spec.kind is float:
        options = [
            st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0, 1.1, 2.0, 10.0, -1.0]).map(
                lambda f: float(default) * f if default else f),
            st.integers(-3, 3).map(lambda i: pv(PT.PARAMETER_INTEGER, i)),
        ]
        if spec.low is not None and spec.high is not None:
            options.append(st.floats(spec.low, spec.high))
        if name in _TIME_NAMES:
            options.append(st.integers(1, 1000).map(lambda k: k * PERIOD))
        return st.one_of(options).map(
            lambda v: v if isinstance(v, ParameterValue) else pv(PT.PARAMETER_DOUBLE, float(v)))
    if spec.kind is int:
        low = int(spec.low) if spec.low is not None else -10
        high = min(int(spec.high), low + 2000) if spec.high is not None else low + 2000
        return st.integers(low - 2, high + 2).map(lambda i: pv(PT.PARAMETER_INTEGER, i))
    if spec.kind is bool:
        return st.booleans().map(lambda b: pv(PT.PARAMETER_BOOL, b))
    if spec.kind is str:
        choices = list(spec.choices) or [str(default)]
        return st.sampled_from(choices + ["", "other"]).map(
            lambda s: pv(PT.PARAMETER_STRING, s))
    if spec.kind is not list:  # a kind this fuzz does not know yet: its default, or hostile
        return st.just(pv_from_python(default))
    if spec.item is str:
        return st.lists(st.sampled_from(list(spec.choices)), max_size=4).map(
            lambda x: pv(PT.PARAMETER_STRING_ARRAY, x))
    base = [float(v) for v in default]
    return st.one_of(
        st.lists(st.sampled_from([0.5, 1.0, 2.0, -1.0]), min_size=len(base),
                 max_size=len(base)).map(lambda f: [b * x for b, x in zip(base, f, strict=True)]),
        st.lists(st.floats(-1e4, 1e4), max_size=6),
    ).map(lambda x: pv(PT.PARAMETER_DOUBLE_ARRAY, x))


def near_default(default: Any, name: str = "") -> st.SearchStrategy[ParameterValue]:
    """The default, or a number within 10 % of it (lists: every item; times: whole
    control periods)."""
    if name in _TIME_NAMES:
        return st.integers(-10, 10).map(
            lambda k: pv(PT.PARAMETER_DOUBLE, round(default / PERIOD + k) * PERIOD))
    if isinstance(default, bool) or isinstance(default, str) or \
            (isinstance(default, list) and default and isinstance(default[0], str)):
        return st.just(pv_from_python(default))
    factor = st.sampled_from([1.0, 0.9, 0.95, 1.05, 1.1])
    if isinstance(default, list):
        return factor.map(lambda f: pv(PT.PARAMETER_DOUBLE_ARRAY, [float(v) * f for v in default]))
    if isinstance(default, int):
        return st.integers(max(0, default - 2), default + 2).map(
            lambda i: pv(PT.PARAMETER_INTEGER, i))
    return factor.map(lambda f: pv(PT.PARAMETER_DOUBLE, float(default) * f))


# Pairs that must be consistent with each other (checked across parameters).
_PAIRS = {
    "planner": [("task.via_time", "task.horizon"), ("solver.burst_min_duration",
                                                    "solver.burst_max_duration"),
                ("solver.burst_max_duration", "task.horizon"),
                ("model.control_period", "task.horizon"),
                ("model.theta_lower", "model.theta_upper"),
                ("model.pressure_low_mpa", "model.pressure_high_mpa")],
    "plant": [("model.theta_lower", "model.theta_upper"), ("start.theta", "model.theta_lower"),
              ("start.theta", "model.theta_upper"),
              ("model.pressure_low_mpa", "model.pressure_high_mpa")],
}


def node_schema(name: str) -> dict[str, P.Spec]:
    return {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[NODE_KEYS[name]]}


def parameter_changes(name: str, baseline: dict[str, Any]) -> st.SearchStrategy:
    """(atomic, [(parameter, ParameterValue), ...]): a single-parameter update through
    ``set_parameters`` or a set of 1-6 through ``set_parameters_atomically``."""
    schema = node_schema(name)
    names = sorted(schema)

    def value(param: str) -> st.SearchStrategy[ParameterValue]:
        if param not in schema:
            return nasty_values()
        near = near_default(baseline[param], param)
        # Mostly near the default (so that sets of several are often accepted as a whole),
        # else around the allowed range, else hostile.
        return st.one_of(near, near, plausible_values(param, schema[param], baseline[param]),
                         nasty_values())

    @st.composite
    def change(draw: Any) -> tuple[bool, list[tuple[str, ParameterValue]]]:
        atomic = draw(st.booleans())
        if not atomic:
            chosen = [draw(st.sampled_from(names + _UNDECLARED))]
        elif draw(st.integers(0, 2)) == 0:
            chosen = list(draw(st.sampled_from(_PAIRS[name])))
        else:
            chosen = draw(st.lists(st.sampled_from(names), min_size=1, max_size=6, unique=True))
        return atomic, [(param, draw(value(param))) for param in chosen]

    return change()


def explicit_changes(name: str) -> list[tuple[bool, list[tuple[str, ParameterValue]]]]:
    """The classes the issue names, every one tried on every run."""
    num = {"planner": "task.horizon", "plant": "command_timeout"}[name]
    text = {"planner": "task.mode", "plant": "model.force_model"}[name]
    d = PT.PARAMETER_DOUBLE
    cases: list[tuple[bool, list[tuple[str, ParameterValue]]]] = [
        (False, [(num, pv(d, math.nan))]), (False, [(num, pv(d, math.inf))]),
        (False, [(num, pv(d, -math.inf))]), (False, [(num, pv(d, 1e308))]),
        (False, [(num, pv(d, -1.0))]), (False, [(num, pv(PT.PARAMETER_STRING, ""))]),
        (False, [(num, pv(PT.PARAMETER_STRING, "three"))]), (False, [(text, pv(d, 1.0))]),
        (False, [(text, pv(PT.PARAMETER_STRING, ""))]), (False, [(num, pv(PT.PARAMETER_NOT_SET))]),
        (False, [(num, ParameterValue(type=99))]), (True, [(num, ParameterValue(type=42))]),
        (False, [("model.force_low_coeffs", pv(PT.PARAMETER_DOUBLE_ARRAY, []))]),
        (False, [("model.force_low_coeffs", pv(PT.PARAMETER_DOUBLE_ARRAY, [1.0, math.nan, 2.0]))]),
        (True, [("model.theta_lower", pv(d, 1.0)), ("model.theta_upper", pv(d, 0.5))]),
        (False, [("no.such.parameter", pv(d, 1.0))]),
    ]
    if name == "planner":
        cases += [(False, [("task.via_time", pv(d, 3.5))]),  # after the horizon
                  (True, [("task.via_time", pv(d, 2.0)), ("task.horizon", pv(d, 1.8))]),
                  (False, [("task.horizon", pv(d, 3.001))]),  # not whole periods
                  (False, [("task.via_theta_dot", pv(d, 30.0))])]  # accepted: planning refuses
    return cases


def send_change(client: RosTestClient, node: str, atomic: bool,
                params: list[tuple[str, ParameterValue]]) -> list[Any]:
    msgs = [ParameterMsg(name=n, value=v) for n, v in params]
    if atomic:
        request = SetParametersAtomically.Request(parameters=msgs)
        response = client.call((SetParametersAtomically, f"/{node}/set_parameters_atomically"),
                               request, 30.0)
        return [response.result]
    response = client.call((SetParameters, f"/{node}/set_parameters"),
                           SetParameters.Request(parameters=msgs), 30.0)
    return list(response.results)


def as_stored(name: str, param: str, value: Any) -> Any:
    """What get_parameters returns once ``value`` was accepted: in the parameter's own
    type (any number spelling for a float, e.g. the string '1.0', as a float)."""
    spec = node_schema(name).get(param)
    return value if spec is None else P.typed_value(param, value, spec)


def _describe(params: list[tuple[str, ParameterValue]]) -> str:
    def text(v: ParameterValue) -> str:
        return f"type {v.type}" if v.type not in _VALID_TYPES else repr(pv_python(v))[:60]

    return ", ".join(f"{n}={text(v)}" for n, v in params)


def _validate(name: str, values: dict[str, Any]) -> None:
    """Raise ParameterError unless ``values`` is a configuration the node may run with."""
    shared = {k: values[k] for k in P.SCHEMA[P.ALL_NODES]}
    own = {k: values[k] for k in P.SCHEMA[NODE_KEYS[name]]}
    shared = P.validate_section(P.ALL_NODES, shared)
    P.validate_section(NODE_KEYS[name], own, shared)
    if name == "plant":
        from pam_hybrid_sim.plant import check_start_state

        check_start_state(shared)


def fuzz_parameters(client: RosTestClient, cluster: Cluster, name: str, examples: int,
                    explicit: bool = True) -> dict[str, Any]:
    """Throw ``examples`` random parameter changes (plus the explicit classes) at node
    ``name`` ("planner" or "plant") through its real parameter services.

    Every change must be either accepted, leaving values that ``params.validate_section``
    accepts and that equal what was sent, or refused with a reason naming a parameter of
    the change and every value unchanged; the node must stay up. An accepted change is put back (one
    atomic set) so that examples stay independent. Deterministic: hypothesis is
    derandomized (fixed seed), no example database.
    """
    node, proc = NODE_NAMES[name], cluster.procs[name]
    names = sorted(node_schema(name))
    baseline = client.get_parameters(node, names)
    _validate(name, baseline)
    stats: Counter = Counter()
    failures: list[str] = []

    def check(atomic: bool, params: list[tuple[str, ParameterValue]]) -> None:
        stats["examples"] += 1
        stats["atomic" if atomic else "single"] += 1
        what = ("atomic set " if atomic else "update ") + _describe(params)
        try:
            results = send_change(client, node, atomic, params)
        except AssertionError as err:
            failures.append(f"{what}: no answer ({err}); node running: {proc.running}")
            return
        if not proc.running:
            failures.append(f"{what}: the node died:\n{proc.log_tail(15)}")
            return
        after = client.get_parameters(node, names)
        [result] = results
        sent = {n: v for n, v in params}
        if result.successful:
            stats["accepted"] += 1
            if any(n not in names for n in sent):
                failures.append(f"{what}: an undeclared parameter was accepted")
            changed = {n: as_stored(name, n, pv_python(v)) for n, v in sent.items()}
            wrong = {n: (after.get(n), v) for n, v in changed.items() if after.get(n) != v}
            if wrong:
                failures.append(f"{what}: accepted but get_parameters says {wrong}")
            try:
                _validate(name, after)
            except P.ParameterError as err:
                failures.append(f"{what}: accepted an invalid configuration: {err}")
            restore = [(n, pv_from_python(baseline[n])) for n in sent if n in baseline]
            [back] = send_change(client, node, True, restore)
            if not back.successful:
                failures.append(f"{what}: restoring the baseline failed: {back.reason}")
        else:
            stats["rejected"] += 1
            reason = result.reason
            # The reason names a parameter of this change (a cross-check names both sides).
            if not any(n in reason for n in sent):
                failures.append(f"{what}: refused with a reason that names none of its "
                                f"parameters: {reason!r}")
            moved = {n: (baseline[n], after[n]) for n in names if after[n] != baseline[n]}
            if moved:
                failures.append(f"{what}: refused ({reason}) but values changed: {moved}")
            stats["reason:" + _reason_class(reason)] += 1

    if explicit:
        for atomic, params in explicit_changes(name):
            check(atomic, params)

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(parameter_changes(name, baseline))
    def property_(change: tuple[bool, list[tuple[str, ParameterValue]]]) -> None:
        check(*change)

    if examples > 0:
        property_()
    if not proc.running:
        failures.append(f"{name} died during the fuzz")
    else:
        final = client.get_parameters(node, names)
        if final != baseline:
            failures.append("the configuration did not return to the baseline: "
                            + str({n: final[n] for n in names if final[n] != baseline[n]}))
    return {"node": name, **stats, "failures": failures}


def _reason_class(reason: str) -> str:
    for needle, label in (("not declared", "undeclared"), ("unknown parameter type", "type byte"),
                          ("not finite", "non-finite"), ("expected", "wrong type"),
                          ("out of range", "out of range"), ("not a known value", "choice"),
                          ("got []", "empty list")):
        if needle in reason:
            return label
    return "cross-check"


# --------------------------------------------------------------------------------------
# Bad input 2: params files


def _yaml_section(node_key: str, dotted: str, raw: str) -> str:
    """A params file setting ``dotted`` to the raw YAML token ``raw`` under ``node_key``."""
    parts = dotted.split(".")
    lines = [f"{node_key}:", "  ros__parameters:"]
    for depth, part in enumerate(parts[:-1]):
        lines.append("    " + "  " * depth + f"{part}:")
    lines.append("    " + "  " * (len(parts) - 1) + f"{parts[-1]}: {raw}")
    return "\n".join(lines) + "\n"


_FILE_PARAMS = {  # node: (a positive number, another number, a string)
    "plant": ("command_timeout", "mismatch.inertia_scale", "model.force_model"),
    "planner": ("task.horizon", "solver.tolerance", "task.mode"),
    "monitor": ("end_margin", "pre_roll", "record_dir"),
}


def bad_file_cases(name: str) -> list[tuple[str, str | None, str]]:
    """(class, file text or None for a missing file, what the error must name)."""
    node = NODE_NAMES[name]
    num, other, text = _FILE_PARAMS[name]
    cases = [
        ("wrong type", _yaml_section(node, num, "three"), num),
        ("NaN", _yaml_section(node, num, ".nan"), num),
        ("+inf", _yaml_section(node, other, ".inf"), other),
        ("-inf", _yaml_section(node, num, "-.inf"), num),
        ("huge", _yaml_section(node, num, "1.0e+400"), num),
        ("negative", _yaml_section(node, num, "-1.0"), num),
        ("empty string", _yaml_section(node, text, "''"), text),
        ("null", _yaml_section(node, other, "null"), other),
        ("empty list", _yaml_section("/**", "model.force_low_coeffs", "[]"),
         "model.force_low_coeffs"),
        ("inconsistent pair", _yaml_section("/**", "model.theta_upper", "-1.0"),
         "model.theta_upper"),
        ("unknown parameter", _yaml_section(node, num + "_typo", "1.0"), num + "_typo"),
        ("malformed YAML", f"{node}:\n  ros__parameters: [\n", "not valid YAML"),
        ("missing file", None, "cannot read params file"),
    ]
    if name == "planner":
        cases.append(("via time after horizon", _yaml_section(node, "task.via_time", "3.5"),
                      "task.via_time"))
    return cases


def run_bad_params_file(name: str, label: str, text: str | None, needle: str,
                        folder: Path) -> dict[str, Any]:
    """Start node ``name`` with the repo's params file and then the bad one; it must exit
    non-zero with one line on stderr that names the problem, and no traceback."""
    folder.mkdir(parents=True, exist_ok=True)
    words = label.lower().replace("+", "plus ").replace("-", "minus ")
    path = folder / f"{name}_{re.sub(r'[^a-z0-9]+', '_', words)}.yaml"
    if text is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(text)
    cmd = [sys.executable, "-m", MODULES[name], "--ros-args", "--params-file",
           str(REPO / "config" / "pam_hybrid.yaml"), "--params-file", str(path)]
    try:
        done = subprocess.run(cmd, cwd=REPO, env=ros_env(), stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=START_TIMEOUT)
    except subprocess.TimeoutExpired:
        return {"node": name, "case": label, "ok": False,
                "why": "still running: the bad value was not noticed"}
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    problems = []
    if done.returncode == 0:
        problems.append("exit code 0")
    if len(lines) != 1:
        problems.append(f"{len(lines)} stderr lines")
    if "Traceback" in done.stderr + done.stdout:
        problems.append("a traceback")
    if lines and (needle not in lines[0] or ": error: " not in lines[0]):
        problems.append(f"the line does not name {needle!r}")
    return {"node": name, "case": label, "ok": not problems, "exit": done.returncode,
            "line": lines[0] if lines else "", "why": "; ".join(problems)}


def params_file_errors(folder: Path, cases: list[tuple[str, str, str | None, str]],
                       workers: int = 3) -> list[dict[str, Any]]:
    """Run ``(node, class, text, needle)`` cases, ``workers`` processes at a time."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda c: run_bad_params_file(c[0], c[1], c[2], c[3], folder),
                             cases))


# --------------------------------------------------------------------------------------
# Bad input 3: commands on the wire


def _flood_messages(stamp_ns: int) -> list[tuple[str, Any, Any, str]]:
    """(kind, topic, message, expected effect) for one round of the flood."""
    def pressure(value_pa: float, stamp: int = stamp_ns) -> Any:
        msg = pressure_msg(0.0, 0.0)
        msg.fluid_pressure = value_pa
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        return msg

    def torque(value: float, names: list[str] | None = None, effort: list[float] | None = None,
               stamp: int = stamp_ns) -> Any:
        msg = motor_command_msg(0.0, value)
        if names is not None:
            msg.name = names
        if effort is not None:
            msg.effort = effort
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        return msg

    far = stamp_ns + 10 ** 15  # about 11.6 days ahead
    return [
        ("pressure NaN", PRESSURE_COMMAND, pressure(math.nan), "rejected"),
        ("pressure +inf", PRESSURE_COMMAND, pressure(math.inf), "rejected"),
        ("pressure -inf", PRESSURE_COMMAND, pressure(-math.inf), "rejected"),
        ("torque NaN", MOTOR_COMMAND, torque(math.nan), "rejected"),
        ("torque +inf", MOTOR_COMMAND, torque(math.inf), "rejected"),
        ("torque -inf", MOTOR_COMMAND, torque(-math.inf), "rejected"),
        ("torque wrong joint", MOTOR_COMMAND, torque(1.0, names=["elbow"]), "rejected"),
        ("torque empty effort", MOTOR_COMMAND, torque(1.0, effort=[]), "rejected"),
        ("torque no joint names", MOTOR_COMMAND, torque(1.0, names=[]), "rejected"),
        ("torque NaN among joints", MOTOR_COMMAND,
         torque(0.0, names=["elbow", JOINT_NAME], effort=[1.0, math.nan]), "rejected"),
        ("pressure stamped days ahead", PRESSURE_COMMAND, pressure(5e5, far), "rejected"),
        ("torque stamped days ahead", MOTOR_COMMAND, torque(1.0, stamp=far), "rejected"),
        ("pressure below 0", PRESSURE_COMMAND, pressure(-5e5), "saturated"),
    ]


def command_flood(client: RosTestClient, cluster: Cluster, seconds: float,
                  rate: float = 1000.0) -> dict[str, Any]:
    """Publish bad commands at ``rate`` Hz for ``seconds`` at the resting plant.

    None may move the arm (every joint state of the window exactly at rest, pressure 0),
    each must be counted (rejected_commands or, for a negative pressure clipped to 0,
    saturations: exactly the numbers sent), and the plant must publish every tick: the
    joint-state stamps of the window step by exactly one period, 250 per second of
    plant time.
    """
    plant = cluster.procs["plant"]
    reset(client, cluster)
    before = plant_counters(client, cluster)
    joints, pressures = client.subscribe(JOINT_STATES), client.subscribe(PAM_PRESSURE)
    diagnostics = client.subscribe(DIAGNOSTICS)
    client.drain()
    marks = (joints.total, pressures.total, diagnostics.total)
    for topic in (PRESSURE_COMMAND, MOTOR_COMMAND):
        client.wait_for_subscribers(topic)
    sent: Counter = Counter()
    expected: Counter = Counter()
    arrivals: list[float] = []
    t0 = time.monotonic()
    i = 0
    kinds = None
    while True:
        elapsed = time.monotonic() - t0
        if elapsed >= seconds:
            break
        due = int(elapsed * rate) + 1
        while i < due:
            if kinds is None or i % len(kinds) == 0:
                kinds = _flood_messages(now_ns(client) + PERIOD_NS)
            kind, topic, msg, effect = kinds[i % len(kinds)]
            client.publish(topic, msg)
            sent[kind] += 1
            expected[effect] += 1
            i += 1
        count = joints.total
        client.executor.spin_once(timeout_sec=0.0005)
        if joints.total > count:
            arrivals.append(time.monotonic())
    achieved = i / (time.monotonic() - t0)

    previous: list[tuple[str, str]] = []

    def counted() -> dict[str, str] | None:
        # Every bad command counted, or the counts settled (two diagnostics in a row
        # equal): the command topics keep the last 100 messages, so a plant stalled for
        # more than 0.1 s at 1 kHz never even sees the oldest ones.
        values = plant_counters(client, cluster)
        done = (int(values["rejected_commands"]) - int(before["rejected_commands"])
                >= expected["rejected"]
                and int(values["saturations"]) - int(before["saturations"])
                >= expected["saturated"])
        key = (values["rejected_commands"], values["saturations"])
        settled = previous[-1:] == [key]
        previous.append(key)
        return values if done or settled else None

    after = client.wait_until(counted, 60.0, "the plant to count the bad commands", plant)
    rejected = int(after["rejected_commands"]) - int(before["rejected_commands"])
    saturated = int(after["saturations"]) - int(before["saturations"])
    window = joints.since(marks[0])
    stamps = [ns(m.header.stamp) for m in window]
    steps = Counter(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    per_second = Counter(s // 1_000_000_000 for s in stamps)
    full_seconds = sorted(per_second)[1:-1]  # the first and last are partial
    moved = [m for m in window if (m.position[0], m.velocity[0], m.effort[0]) != (0.0, 0.0, 0.0)]
    pressurised = [m for m in pressures.since(marks[1]) if m.fluid_pressure != 0.0]
    wall = Counter(int(t - t0) for t in arrivals)
    figures = {
        "seconds": seconds, "sent": sum(sent.values()), "rate_hz": round(achieved, 1),
        "kinds": dict(sent), "expected_rejected": expected["rejected"],
        "rejected": rejected, "expected_saturated": expected["saturated"],
        "saturated": saturated,
        "dropped_before_the_plant": expected["rejected"] + expected["saturated"] - rejected
        - saturated, "joint_states": len(window),
        "stamp_steps_ns": {str(k): v for k, v in steps.items()},
        "min_states_per_plant_second": min((per_second[s] for s in full_seconds), default=None),
        "min_arrivals_per_wall_second": min((wall[s] for s in range(int(seconds))),
                                            default=None),
        "diagnostics_messages": diagnostics.total - marks[2],
        "moved_samples": len(moved), "pressurised_samples": len(pressurised),
        "safe_state": after["safe_state"], "plant_running": plant.running,
    }
    assert plant.running, f"the plant died:\n{plant.log_tail()}"
    assert not moved, f"bad commands moved the arm: {moved[:3]}"
    assert not pressurised, "bad commands pressurised the muscle"
    # Each counted once, as what it is. The command topics keep the last 100 messages
    # (0.1 s at 1 kHz): none may be lost unless the plant process fell that far behind.
    figures["plant_max_tick_lag_ms"] = float(after["max_tick_lag_ms"])
    assert rejected <= expected["rejected"] and saturated <= expected["saturated"], figures
    if figures["plant_max_tick_lag_ms"] < 50.0:
        assert rejected >= 0.95 * expected["rejected"], figures
        assert saturated >= 0.95 * expected["saturated"], figures
    assert len(window) >= 200 * seconds, figures
    assert set(steps) == {PERIOD_NS}, f"joint-state stamps skipped or repeated ticks: {figures}"
    assert all(per_second[s] == round(1 / PERIOD) for s in full_seconds), figures
    assert after["safe_state"] == "false", figures
    return figures


# --------------------------------------------------------------------------------------
# Bad input 4: targets the arm cannot reach


def unreachable_target(client: RosTestClient, cluster: Cluster, overrides: dict[str, Any],
                       mode: str = "pressure") -> dict[str, Any]:
    """With ``overrides`` (accepted parameters) making the targets unreachable, the planner
    answers success=false with the errors it would leave, and streams nothing."""
    defaults = client.get_parameters(PLANNER_NODE, list(overrides))
    set_param(client, PLANNER_NODE, "task.mode", mode)
    for name, value in overrides.items():
        set_param(client, PLANNER_NODE, name, value)
    try:
        reset(client, cluster)
        stores = [client.subscribe(t) for t in (PRESSURE_COMMAND, MOTOR_COMMAND, PLAN_EVENTS,
                                                PLAN_REFERENCE)]
        client.drain()
        marks = [s.total for s in stores]
        t = time.monotonic()
        response = client.call(PLAN_THROW, timeout=PLAN_TIMEOUT, process=cluster.procs["planner"])
        answer_s = time.monotonic() - t
        client.spin_for(1.0)  # anything streamed would be here by now (commands lead 4 ms)
        new = [s.total - m for s, m in zip(stores, marks, strict=True)]
    finally:
        for name, value in defaults.items():
            set_param(client, PLANNER_NODE, name, value)
    assert not response.success, f"an unreachable target was accepted: {response.message}"
    answer = json.loads(response.message)
    assert "out of reach" in answer.get("error", ""), answer
    assert answer["via_error"] is not None and answer["final_error"] is not None, answer
    assert new == [0, 0, 0, 0], f"streamed after a refusal (commands, events, plans): {new}"
    return {"overrides": overrides, "mode": mode, "answer_s": round(answer_s, 2),
            "error": answer["error"], "streamed": sum(new)}


# --------------------------------------------------------------------------------------
# Faults


class NodePaused(AssertionError):
    """A node process paused long enough to spoil the trial (the plant skipped time, or
    the throw was aborted for a pause, PAUSE_REASONS, instead of the trial's fault), or
    DDS discovery left it no time: the trial measured the machine, not the logic
    (docs/reliability.md, "What the figures mean ...")."""


# Abort reasons that mean a node process paused, not a fault of the logic: the planner
# heard no joint state for its measurement timeout, the plant fell behind its clock or
# timed out waiting for commands, the planner fell behind its own command stream.
PAUSE_REASONS = ("no joint state", "the plant fell behind its clock",
                 "the plant timed out waiting for commands", "the planner fell")


def repeat_on_pause(client: RosTestClient, cluster: Cluster, trial: Callable[..., Any],
                    *args: Any, attempts: int = 3) -> Any:
    """Run ``trial(client, cluster, *args)``; on NodePaused run it again (at most
    ``attempts`` times in all), each repeat reported as a warning."""
    for attempt in range(attempts):
        try:
            return trial(client, cluster, *args)
        except NodePaused as paused:
            if attempt == attempts - 1:
                raise
            warnings.warn(f"trial repeated: {paused}", stacklevel=2)
            cluster.heal(client)


def no_clock_jump(jumps_before: str, status: dict[str, str]) -> None:
    """NodePaused if the plant ``status`` (diagnostics) counts a clock jump since
    ``jumps_before``: it paused for over a second during the trial."""
    if status["clock_jumps"] != jumps_before:
        raise NodePaused(f"the plant process paused for over 1 s and skipped time during "
                         f"the trial: {status}")


def wait_abort(client: RosTestClient, cluster: Cluster, throw_id: str, expected: str) -> dict:
    """The planner's end event of ``throw_id``: it must be an abort whose reason contains
    ``expected``; NodePaused when it was aborted for a pause (PAUSE_REASONS) instead."""
    event = wait_event(client, throw_id, ("aborted", "finished"), 60.0, cluster.procs["planner"])
    assert event["event"] == "aborted", f"the planner did not abort: {event}"
    if expected not in event.get("reason", ""):
        raise_if_paused(event, "for a pause, not the fault")
    assert expected in event.get("reason", ""), event
    return event


def raise_if_paused(event: dict, when: str) -> None:
    """NodePaused if the end ``event`` is an abort for a pause (PAUSE_REASONS)."""
    reason = event.get("reason", "")
    if event.get("event") == "aborted" and reason.startswith(PAUSE_REASONS):
        raise NodePaused(f"throw {event.get('throw_id')} aborted {when}: {reason}")


def ended_before_fault(client: RosTestClient, throw_id: str) -> None:
    """Raise if ``throw_id`` already ended although the trial's fault is still to come:
    NodePaused when it was aborted for a pause (PAUSE_REASONS), else AssertionError."""
    event = seen_event(client, throw_id, ("finished", "aborted"))
    if event is None:
        return
    raise_if_paused(event, "before the fault")
    raise AssertionError(f"throw {throw_id} ended before the fault: {event}")


def planner_kill_trial(client: RosTestClient, cluster: Cluster, into: float,
                       mode: str = "pressure") -> dict[str, Any]:
    """SIGKILL the planner ``into`` s into a throw: the plant must go to the safe state
    (P_ref = 0, tau_m = 0) one command timeout after the last command's time; measured in
    ticks from the time the plant's last command covers (``commands_cover_until_ns`` in its
    diagnostics) to the stamp of its safe-state diagnostics, and also from the newest command
    this client saw. The monitor must still close a record (end: timeout)."""
    for topic in (MOTOR_COMMAND, PRESSURE_COMMAND, DIAGNOSTICS):
        client.subscribe(topic)
    answer = request_throw(client, cluster, mode)
    start, throw_id = answer["start_time"], answer["throw_id"]
    jumps_before = plant_counters(client, cluster)["clock_jumps"]
    diag_mark = client.subscribe(DIAGNOSTICS).total
    wait_into_throw(client, cluster, start, into)
    client.drain()
    ended_before_fault(client, throw_id)
    assert cluster.kill("planner") == -signal.SIGKILL
    [diag] = client.wait_for_messages(
        DIAGNOSTICS, 1, 30.0, process=cluster.procs["plant"],
        predicate=lambda m: (diag_values(m) or {}).get("safe_state") == "true")
    client.drain()
    start_ns = int(round(start * 1e9))
    sent = [ns(m.header.stamp) for t in (MOTOR_COMMAND, PRESSURE_COMMAND)
            for m in client.subscribe(t).items if ns(m.header.stamp) >= start_ns]
    values = diag_values(diag)
    no_clock_jump(jumps_before, values)
    # Both in plant time, from the plant's own view: the tick the safe state began at, and
    # what its last command covers (its stamp, or its arrival if later). The newest command
    # this client saw may be older: what the planner had not yet delivered to this slower
    # reader died with it.
    safe_ns = int(values["safe_since_ns"])
    ticks = (safe_ns - int(values["commands_cover_until_ns"])) / PERIOD_NS
    seen_ticks = (safe_ns - max(sent)) / PERIOD_NS
    later = [ns(d.header.stamp) for d in client.subscribe(DIAGNOSTICS).since(diag_mark)]
    assert values["held_p_ref_pa"] in ("0.0", "0") and values["held_tau_m_nm"] in ("0.0", "0"), \
        values
    # One timeout after the last command, rounded up to a whole tick (command stamps are
    # float seconds: +-0.1 us).
    assert TIMEOUT_TICKS - 1e-3 <= ticks <= TIMEOUT_TICKS + 1 + 1e-3, (ticks, values)
    # The plant's view is never newer than the commands sent; a killed publisher's very last
    # sample may reach this client and not the plant (or the other way round): one tick.
    assert seen_ticks >= ticks - 1.01, (seen_ticks, ticks)
    # Venting: the measured pressure only falls from then on.
    pressures = client.wait_for_messages(PAM_PRESSURE, 10, 30.0, process=cluster.procs["plant"],
                                         predicate=lambda m: ns(m.header.stamp) > safe_ns)
    values_pa = [m.fluid_pressure for m in pressures]
    assert all(b <= a for a, b in zip(values_pa, values_pa[1:], strict=False)), values_pa
    cluster.start("planner")
    summary = wait_summary(client, cluster, throw_id)
    # No 'finished' event: closed end_margin after the horizon. (tracking.py counts such a
    # throw as complete when every sample arrived; the plant counters tell what happened.)
    assert summary["end_reason"] == "timeout" and summary["command_timeouts"] >= 1, summary
    cluster.wait_ready(client, "planner")
    return {"into_s": into, "throw_id": throw_id, "safe_ticks": round(ticks, 4),
            "safe_ms": round(ticks * PERIOD * 1e3, 1),
            "reported_after_ticks": round((ns(diag.header.stamp) - safe_ns) / PERIOD_NS, 2),
            "plant_max_tick_lag_ms": float(values["max_tick_lag_ms"]),
            "ticks_since_last_command_seen_here": round(seen_ticks, 2),
            "record": summary.get("record_path"),
            "diagnostics_after": len(later)}


def planner_pause_trial(client: RosTestClient, cluster: Cluster, into: float | None = 0.8,
                        pause: float = 0.5) -> dict[str, Any]:
    """Freeze the planner (SIGSTOP) for ``pause`` s, as a starved or swapped-out process
    would be, ``into`` s into a throw (None: as soon as it answers, before the first
    command). On waking it must abort the throw with the safe command instead of sending
    the commands it owed (the plant could only apply them late). Mid-throw the plant goes
    to the safe state after its command timeout meanwhile. The record: complete false, end
    aborted. The planner's measurement timeout is lifted meanwhile, so that its own lag
    check (``execution.max_command_lag``) is what catches the pause (mid-throw, the
    plant's timeout report may come first)."""
    for topic in (MOTOR_COMMAND, PRESSURE_COMMAND):
        client.subscribe(topic)
    set_param(client, PLANNER_NODE, "execution.measurement_timeout", 10 * pause)
    try:
        before = plant_counters(client, cluster)
        timeouts_before = int(before["command_timeouts"])
        answer = request_throw(client, cluster, "pressure")
        start, throw_id = answer["start_time"], answer["throw_id"]
        if into is not None:
            wait_into_throw(client, cluster, start, into)
        planner = cluster.procs["planner"].proc
        assert planner is not None
        planner.send_signal(signal.SIGSTOP)
        stopped_ns = now_ns(client)
        try:
            client.spin_for(pause)
        finally:
            planner.send_signal(signal.SIGCONT)
        event = wait_event(client, throw_id, ("aborted", "finished"), 60.0,
                           cluster.procs["planner"])
    finally:
        set_param(client, PLANNER_NODE, "execution.measurement_timeout",
                  DEFAULTS.planner["execution.measurement_timeout"])
    assert event["event"] == "aborted", f"the planner did not abort: {event}"
    counters = plant_counters(client, cluster)
    no_clock_jump(before["clock_jumps"], counters)
    if into is None:
        assert stopped_ns < start * 1e9, "the planner was stopped after the throw began"
        assert event["reason"].startswith("the planner fell"), event
        assert "at step 0 " in event["reason"], event
        assert int(counters["command_timeouts"]) == timeouts_before, counters
    else:
        assert event["reason"].startswith(("the planner fell", "the plant timed out")), event
        assert int(counters["command_timeouts"]) == timeouts_before + 1, counters
    client.drain()
    # What the planner sent after it woke: only the safe command (the commands it released
    # before the stop apply at most lead_time after it).
    late = [(t.name, ns(m.header.stamp)) for t in (MOTOR_COMMAND, PRESSURE_COMMAND)
            for m in client.subscribe(t).items
            if ns(m.header.stamp) > stopped_ns + 50_000_000 and command_value(t, m) != 0.0]
    assert not late, f"the planner sent commands it owed after waking: {late[:5]}"
    summary = wait_summary(client, cluster, throw_id)
    assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
    check_record(Path(summary["record_path"]))
    return {"into_s": into, "pause_s": pause, "throw_id": throw_id, "reason": event["reason"],
            "abort_after_stop_ms": round((event["end_time"] - stopped_ns * 1e-9) * 1e3, 1)}


def command_value(topic: Any, msg: Any) -> float:
    """P_ref [MPa] or tau_m [N m] of a command message of ``topic``."""
    if topic is PRESSURE_COMMAND:
        return parse_pressure(msg)[1]
    return parse_motor_command(msg)[1]


def plant_restart_trial(client: RosTestClient, cluster: Cluster, into: float = 1.0,
                        sig: int = signal.SIGKILL) -> dict[str, Any]:
    """Stop the plant ``into`` s into a throw (``sig``) and start a new one at once: the
    planner must notice the missing measurements, abort the throw and say why; the monitor
    must close the record as aborted with that reason."""
    answer = request_throw(client, cluster, "pressure")
    start, throw_id = answer["start_time"], answer["throw_id"]
    wait_into_throw(client, cluster, start, into)
    joints = client.subscribe(JOINT_STATES)
    client.drain()
    last_old = ns(joints.items[-1].header.stamp)
    killed_at = time.monotonic()
    cluster.kill("plant", sig)
    cluster.start("plant")
    event = wait_event(client, throw_id, ("aborted", "finished"), 60.0,
                       cluster.procs["planner"])
    reaction = time.monotonic() - killed_at
    assert event["event"] == "aborted", f"the planner did not abort: {event}"
    # Silence first, as a process restart takes seconds; a new plant instance would do too.
    assert any(w in event.get("reason", "") for w in ("joint state", "restarted")), event
    summary = wait_summary(client, cluster, throw_id)
    assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
    assert summary.get("aborted_reason") == event["reason"], summary
    record = Path(summary["record_path"])
    check_record(record)
    cluster.wait_ready(client, "plant")
    first_new = client.wait_for_messages(JOINT_STATES, 1, 60.0, process=cluster.procs["plant"],
                                         predicate=lambda m: ns(m.header.stamp) > last_old)[0]
    return {"into_s": into, "signal": signal.Signals(sig).name, "throw_id": throw_id,
            "abort_after_s": round(reaction, 2), "reason": event["reason"],
            "measurement_gap_s": round((ns(first_new.header.stamp) - last_old) * 1e-9, 2),
            "record": str(record)}


def plant_reset_trial(client: RosTestClient, cluster: Cluster, into: float = 1.0) -> dict[str, Any]:
    """Call ``/pam_plant/reset`` ``into`` s into a throw (the arm jumps back to the start,
    the stream of joint states never pauses): the planner must abort at once, saying why,
    and the monitor must close the record as aborted."""
    answer = request_throw(client, cluster, "pressure")
    start, throw_id = answer["start_time"], answer["throw_id"]
    wait_into_throw(client, cluster, start, into)
    response = client.call(RESET, process=cluster.procs["plant"])
    assert response.success, response.message
    reset_ns = now_ns(client)
    event = wait_abort(client, cluster, throw_id, "reset")
    summary = wait_summary(client, cluster, throw_id)
    assert summary["complete"] is False and summary["end_reason"] == "aborted", summary
    check_record(Path(summary["record_path"]))
    return {"into_s": into, "throw_id": throw_id, "reason": event["reason"],
            "abort_after_ms": round((event["end_time"] - reset_ns * 1e-9) * 1e3, 1)}


def deviation_trial(client: RosTestClient, cluster: Cluster,
                    limit: float = 0.02) -> dict[str, Any]:
    """A plant that differs from the model (``hardware_like``) and a tight
    ``execution.abort_deviation_theta``: the planner must abort the throw once the arm is
    ``limit`` rad off the plan and vent; both parameters are put back."""
    set_param(client, PLANT_NODE, "mismatch.preset", "hardware_like")
    set_param(client, PLANNER_NODE, "execution.abort_deviation_theta", limit)
    try:
        answer = request_throw(client, cluster, "pressure")
        throw_id = answer["throw_id"]
        event = wait_abort(client, cluster, throw_id, "off the plan")
        summary = wait_summary(client, cluster, throw_id)
        assert summary["end_reason"] == "aborted" and summary["complete"] is False, summary
        # Measured before the abort: within one tick of the limit (plus the one-tick delay).
        assert summary["max_abs_error_theta_rad"] >= limit, summary
    finally:
        set_param(client, PLANNER_NODE, "execution.abort_deviation_theta",
                  DEFAULTS.planner["execution.abort_deviation_theta"])
        set_param(client, PLANT_NODE, "mismatch.preset", DEFAULTS.plant["mismatch.preset"])
    return {"throw_id": throw_id, "reason": event["reason"],
            "aborted_after_s": round(event["end_time"] - answer["start_time"], 3)}


def monitor_stop_trial(client: RosTestClient, cluster: Cluster, sig: int,
                       into: float = 1.0) -> dict[str, Any]:
    """Stop the monitor with ``sig`` ``into`` s into a throw.

    SIGTERM/SIGINT: the monitor exits 0 and the throw's record is finished, complete:
    false (end: stopped), its bag readable. SIGKILL: every earlier record stays byte for
    byte as it was, the current throw has no finished record (only its hidden .partial
    folder) until the restarted monitor salvages it (complete: false, end: killed). Every
    finished record passes check_record.
    """
    root = cluster.record_dir
    earlier = finished_records(root)
    before = digest(earlier)
    client.subscribe(PLAN_EVENTS)
    answer = request_throw(client, cluster, "torque")
    start, throw_id = answer["start_time"], answer["throw_id"]

    def unless_ended(predicate: Callable[[], Any]) -> Callable[[], Any]:
        def check() -> Any:
            value = predicate()
            if not value:
                ended_before_fault(client, throw_id)
            return value
        return check

    # A monitor restarted by the previous trial may hear of the throw late (discovery):
    # the signal comes `into` s after it opened the record, or after the start if later.
    partial = client.wait_until(unless_ended(lambda: next(iter(root.glob(".*.partial")), None)),
                                30.0, "the open record's partial folder", cluster.procs["monitor"])
    heard = now_ns(client) * 1e-9
    if heard + into + 0.5 > start + DEFAULTS.planner["task.horizon"]:  # 0.5 s: a bag flush
        raise NodePaused(f"the monitor heard of throw {throw_id} only {heard - start:.2f} s "
                         "after its start (DDS discovery): too late to stop it mid-throw")
    wait_into_throw(client, cluster, max(start, heard), into)
    if sig == signal.SIGKILL:
        # Killed once part of the throw is on disk (the bag is flushed every 0.5 s), not in
        # the instant the folder appears (then only an empty, nameless record is salvaged).
        client.wait_until(unless_ended(lambda: flushed_messages(partial) > 0), 30.0,
                          "the partial bag flushed", cluster.procs["monitor"])
    client.drain()
    ended_before_fault(client, throw_id)
    code = cluster.kill("monitor", sig)
    out: dict[str, Any] = {"signal": signal.Signals(sig).name, "throw_id": throw_id,
                           "exit": code}
    if sig == signal.SIGKILL:
        assert code == -signal.SIGKILL
        assert records_of(root, throw_id) == [], "a killed monitor left a finished record"
        assert partial.exists()
    else:
        assert code == 0, cluster.procs["monitor"].log_tail()
        [record] = records_of(root, throw_id)
        summary = check_record(record)
        assert summary["complete"] is False and summary["end_reason"] == "stopped", summary
        assert summary["samples"] >= into / PERIOD * 0.9, summary
        out["bag_messages"] = summary["_bag_messages"]
    assert not list(root.glob(".*.partial")) or sig == signal.SIGKILL
    assert digest(earlier) == before, "an earlier record changed"
    # Restart once the throw is over: a monitor started mid-throw would also open the
    # throw again from the replayed (transient-local) started event.
    wait_event(client, throw_id, ("finished", "aborted"), 60.0, cluster.procs["planner"])
    cluster.start("monitor")
    cluster.wait_ready(client, "monitor")
    if sig == signal.SIGKILL:
        client.wait_until(lambda: not partial.exists(), 60.0, "the partial record salvaged")
        [record] = records_of(root, throw_id)
        summary = check_record(record)
        assert summary["complete"] is False and summary["end_reason"] == "killed", summary
        out["recovered_messages"] = summary["recovered_messages"]
    for path in finished_records(root):
        check_record(path, decode=False)
    out["records"] = len(finished_records(root))
    return out


def unusable_record_dir(client: RosTestClient, cluster: Cluster, how: str,
                        folder: Path) -> dict[str, Any]:
    """Throw while the record folder cannot take the record: ``how`` = "not a folder" (a
    regular file where the folder should be), "file size limit" (RLIMIT_FSIZE of the
    monitor: writes fail with EFBIG, as on a full disk) or "full disk" (``folder`` is a
    tiny file system). The monitor must report it (summary: record_path null,
    record_error) and still track: tracking/error published, summary figures computed."""
    monitor = cluster.procs["monitor"]
    original = client.get_parameters(MONITOR_NODE, ["record_dir"])["record_dir"]
    limit = None
    if how == "not a folder":
        blocker = folder / "blocker"
        blocker.parent.mkdir(parents=True, exist_ok=True)
        blocker.write_text("a file where the record folder should be")
        target, needle = blocker / "runs", "Not a directory"
    elif how == "file size limit":
        pid = monitor.proc.pid
        limit = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        # Above the monitor's log (which it writes too), below one record's bag (~150 kB).
        size = monitor.log_path.stat().st_size + 48 * 1024
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, limit[1]))
        target, needle = folder / "runs", "File too large"
    elif how == "full disk":
        target, needle = folder, "No space left"
    else:
        raise ValueError(how)
    set_param(client, MONITOR_NODE, "record_dir", str(target))
    errors = client.subscribe(TRACKING_ERROR)
    try:
        answer = request_throw(client, cluster, "pressure")
        mark = errors.total
        summary = wait_summary(client, cluster, answer["throw_id"])
        tracked = errors.total - mark
    finally:
        if limit is not None and monitor.running:
            resource.prlimit(monitor.proc.pid, resource.RLIMIT_FSIZE, limit)
        set_param(client, MONITOR_NODE, "record_dir", original)
    assert monitor.running, monitor.log_tail()
    assert summary["record_path"] is None, summary
    assert needle in (summary.get("record_error") or ""), summary
    assert summary["samples"] >= 700 and summary["complete"] is True, summary
    assert summary["mean_abs_error_theta_rad"] is not None, summary
    if Path(target).is_dir():
        left = [p for p in Path(target).iterdir()]
        assert not left, f"the failed record left {left}"
    return {"how": how, "throw_id": answer["throw_id"], "record_error": summary["record_error"],
            "tracking_errors_after_answer": tracked, "samples": summary["samples"],
            "mean_abs_error_theta_mrad": round(summary["mean_abs_error_theta_rad"] * 1e3, 4)}


# --------------------------------------------------------------------------------------
# Load


def service_spam(client: RosTestClient, cluster: Cluster, callers: int = 50,
                 timeout: float = 10.0) -> dict[str, Any]:
    """``callers`` separate clients call ``~/plan_throw`` at once, the arm at rest.

    Returns the answers: how many succeeded (exactly one may run), were refused as busy,
    or were never answered (``timeout`` s after the last answer); then waits for the one
    throw's record and checks that the planner answers again (refusing at once: the arm is
    not at rest).
    Each client keeps 100 answers: all clients of one process read every answer on the
    service's reply topic, and rmw drops a client's own answer from a shallower queue.
    """
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    proxies = [client.node.create_client(PLAN_THROW.type, PLAN_THROW.full_name, qos_profile=qos)
               for _ in range(callers)]
    try:
        client.wait_until(lambda: all(p.service_is_ready() for p in proxies), 60.0,
                          "every spam client matched")
        reset(client, cluster)
        futures = [p.call_async(PLAN_THROW.type.Request()) for p in proxies]
        t = time.monotonic()
        progress = {"count": 0, "at": t}

        def settled() -> bool:
            # Every call answered; or, once the throw's own answer (it comes after planning)
            # is in, ``timeout`` s without a new answer: the rest were dropped.
            count = sum(f.done() for f in futures)
            if count > progress["count"]:
                progress.update(count=count, at=time.monotonic())
            ran = any(f.done() and f.result().success for f in futures)
            return count == len(futures) or (ran and time.monotonic() - progress["at"] > timeout)

        try:
            client.wait_until(settled, PLAN_TIMEOUT, "the answers", cluster.procs["planner"])
        except TimeoutError_:
            pass
        answered_s = progress["at"] - t
        answers = [f.result() for f in futures if f.done()]
        for proxy, future in zip(proxies, futures, strict=True):
            if not future.done():
                proxy.remove_pending_request(future)
    finally:
        for proxy in proxies:
            client.node.destroy_client(proxy)
    ok = [a for a in answers if a.success]
    busy = [a for a in answers if not a.success and a.message.startswith("busy")]
    other = [a.message for a in answers if not a.success and not a.message.startswith("busy")]
    figures = {"callers": callers, "answered": len(answers), "unanswered": callers - len(answers),
               "succeeded": len(ok), "busy": len(busy), "other_refusals": other[:3],
               "answered_within_s": round(answered_s, 2),
               "busy_message": busy[0].message if busy else None}
    if len(ok) == 1:
        throw_id = json.loads(ok[0].message)["throw_id"]
        end = wait_event(client, throw_id, ("finished", "aborted"), 60.0,
                         cluster.procs["planner"])
        figures["throw_end"] = end["event"]
        # Not deadlocked: a new request is answered, refused at once since the arm is still
        # moving at the end of the throw (theta_dot = -2 rad/s at the final target).
        again = client.call(PLAN_THROW, timeout=60.0, process=cluster.procs["planner"])
        figures["after"] = again.message[:100]
        figures["answers_after"] = not again.success and "reset" in again.message
        summary = wait_summary(client, cluster, throw_id)
        figures["record"] = summary.get("record_path")
        figures["record_complete"] = summary.get("complete")
    return figures


def endurance(client: RosTestClient, cluster: Cluster, throws: int,
              progress: Any = None) -> dict[str, Any]:
    """``throws`` consecutive throws, alternating the cost modes: every one must leave a
    complete, readable record. RSS of every node at the start, after the first two throws
    (numba and matplotlib loaded) and at the end; planning time of every throw."""
    rss_start = {name: cluster.rss_kb(name) for name in MODULES}
    rss_warm: dict[str, int] = {}
    trend: list[dict[str, int]] = []  # RSS after every 10th throw
    ids, solve, failures = [], [], []
    t0 = time.monotonic()
    for k in range(throws):
        mode = ("pressure", "torque")[k % 2]
        try:
            answer = request_throw(client, cluster, mode)
            ids.append(answer["throw_id"])
            solve.append(answer["solve_time_s"])
            summary = wait_summary(client, cluster, answer["throw_id"])
            if not (summary.get("record_path") and summary["complete"]):
                failures.append(f"throw {k} ({mode}): {summary.get('incomplete_reason')} "
                                f"{summary.get('record_error')}")
        except AssertionError as err:
            failures.append(f"throw {k} ({mode}): {err}")
            cluster.heal(client)
        if k == 1:
            rss_warm = {name: cluster.rss_kb(name) for name in MODULES}
        if (k + 1) % 10 == 0:
            trend.append({name: cluster.rss_kb(name) for name in MODULES})
        if progress is not None:
            progress(k + 1, throws, failures)
    rss_end = {name: cluster.rss_kb(name) for name in MODULES}
    found = {i: records_of(cluster.record_dir, i) for i in ids}
    lost = [i for i, paths in found.items() if len(paths) != 1]
    for paths in found.values():
        for path in paths:
            try:
                check_record(path, decode=False)
            except AssertionError as err:
                failures.append(f"corrupt record: {err}")
    return {"throws": throws, "answered": len(ids), "records": sum(map(len, found.values())),
            "lost": len(lost) + (throws - len(ids)), "failures": failures,
            "rss_kb_start": rss_start, "rss_kb_warm": rss_warm, "rss_kb_end": rss_end,
            "rss_kb_every_10": trend,
            "solve_s_first": solve[:2], "solve_s_last": solve[-2:],
            "solve_s_max": max(solve, default=None),
            "minutes": round((time.monotonic() - t0) / 60, 1)}


# --------------------------------------------------------------------------------------
# The fast tests (make test)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory, ros_client: RosTestClient):
    nodes = Cluster(tmp_path_factory.mktemp("reliability_logs"),
                    tmp_path_factory.mktemp("reliability_runs"))
    nodes.start()
    try:
        for topic in (JOINT_STATES, PAM_PRESSURE, DIAGNOSTICS, PLAN_EVENTS):
            ros_client.subscribe(topic)
        nodes.wait_ready(ros_client)
        yield nodes
    finally:
        nodes.stop_all()


@pytest.fixture
def nodes(cluster: Cluster, ros_client: RosTestClient) -> Cluster:
    """The cluster with every node running (restarting any that an earlier test left dead)."""
    cluster.heal(ros_client)
    return cluster


@pytest.mark.parametrize("name", ["plant", "planner"])
def test_random_parameter_changes_are_accepted_valid_or_refused_by_name(
        nodes: Cluster, ros_client: RosTestClient, name: str) -> None:
    result = fuzz_parameters(ros_client, nodes, name, examples=FUZZ_EXAMPLES)
    assert not result["failures"], "\n".join(result["failures"][:10])
    assert result["examples"] >= FUZZ_EXAMPLES + len(explicit_changes(name))
    # Both outcomes well represented (else the property tests little).
    assert result["accepted"] >= FUZZ_EXAMPLES // 10, result
    assert result["rejected"] >= FUZZ_EXAMPLES // 5, result
    if name == "plant":  # it kept ticking through all of that, on its grid
        joints = ros_client.wait_for_messages(JOINT_STATES, 25, process=nodes.procs["plant"])
        stamps = [ns(m.header.stamp) for m in joints]
        assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {PERIOD_NS}


def test_bad_params_files_end_each_node_with_one_line(tmp_path: Path) -> None:
    # Every class once, spread over the three executables; every node gets a missing file.
    cases = []
    for i, (label, text, needle) in enumerate(bad_file_cases("planner")):
        name = ("plant", "planner", "monitor")[i % 3]
        if label == "via time after horizon":
            name = "planner"
        elif name != "planner":
            text, needle = next((t, n) for c, t, n in bad_file_cases(name) if c == label)
        cases.append((name, label, text, needle))
    cases += [(n, "missing file", None, "cannot read params file") for n in ("plant", "monitor")]
    results = params_file_errors(tmp_path, cases)
    bad = [r for r in results if not r["ok"]]
    assert not bad, "\n".join(f"{r['node']} / {r['case']}: {r['why']}: {r.get('line')}"
                              for r in bad)


def test_a_malformed_parameter_type_is_refused_and_the_node_lives(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    for name in ("plant", "planner", "monitor"):
        node = NODE_NAMES[name]
        [result] = send_change(ros_client, node, False, [("model.mass", ParameterValue(type=99))])
        assert not result.successful and "'model.mass'" in result.reason
        [result] = send_change(ros_client, node, True, [("model.mass", ParameterValue(type=77))])
        assert not result.successful and "'model.mass'" in result.reason
        assert nodes.procs[name].running
        assert ros_client.get_parameters(node, ["model.mass"])["model.mass"] == \
            DEFAULTS.model["model.mass"]


def test_bad_commands_never_reach_the_physics_and_are_counted(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    figures = command_flood(ros_client, nodes, seconds=2.0)
    assert figures["sent"] >= 1500  # about 1 kHz


def test_an_unreachable_target_is_refused_and_nothing_streams(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    unreachable_target(ros_client, nodes, {"task.via_theta_dot": 30.0})


@pytest.mark.parametrize("into", [0.5, 2.2])
def test_planner_killed_mid_throw_leaves_the_plant_safe_within_its_timeout(
        nodes: Cluster, ros_client: RosTestClient, into: float) -> None:
    # A planner's death pauses the plant process for whole seconds in a few % of the kills
    # here (DDS, not our logic; the soak counts them as failures): then the trial is run
    # again, at most twice, and the pause is reported.
    repeat_on_pause(ros_client, nodes, planner_kill_trial, into)


@pytest.mark.parametrize("into", [None, 0.8], ids=["before the first command", "mid-throw"])
def test_a_paused_planner_aborts_instead_of_sending_late_commands(
        nodes: Cluster, ros_client: RosTestClient, into: float | None) -> None:
    repeat_on_pause(ros_client, nodes, planner_pause_trial, into)


def test_plant_restarted_mid_throw_aborts_the_throw_and_its_record(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    plant_restart_trial(ros_client, nodes)


def test_plant_reset_mid_throw_aborts_the_throw_and_its_record(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    repeat_on_pause(ros_client, nodes, plant_reset_trial)


def test_the_arm_leaving_the_plan_aborts_the_throw(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    repeat_on_pause(ros_client, nodes, deviation_trial)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_monitor_stopped_mid_throw_leaves_only_whole_records(
        nodes: Cluster, ros_client: RosTestClient, sig: int) -> None:
    # A node process that pauses before the signal (a few % of the trials here) spoils the
    # throw: the trial is then run again, at most twice, and the pause reported.
    repeat_on_pause(ros_client, nodes, monitor_stop_trial, sig)


@pytest.mark.parametrize("how", ["not a folder", "file size limit"])
def test_an_unusable_record_folder_is_reported_and_tracking_goes_on(
        nodes: Cluster, ros_client: RosTestClient, tmp_path: Path, how: str) -> None:
    unusable_record_dir(ros_client, nodes, how, tmp_path)


@pytest.fixture(scope="module")
def spam(cluster: Cluster, ros_client: RosTestClient) -> dict[str, Any]:
    cluster.heal(ros_client)
    return service_spam(ros_client, cluster)


def test_service_spam_runs_one_throw_and_refuses_the_others(spam: dict[str, Any]) -> None:
    assert spam["succeeded"] == 1, spam
    assert spam["busy"] == spam["answered"] - 1 and not spam["other_refusals"], spam
    assert "busy" in spam["busy_message"] and "try again" in spam["busy_message"], spam
    assert spam["record"] and spam["record_complete"] is True, spam
    assert spam["answers_after"], spam["after"]


def test_service_spam_answers_every_caller(spam: dict[str, Any]) -> None:
    # Needs a service request queue deeper than rclpy's default of 10 (SERVICE_QOS).
    assert spam["unanswered"] == 0, spam

