"""``pam-hybrid throw`` honours namespaces as the nodes do: plant, planner and monitor
started under ``-r __ns:=/arm1`` are driven through a whole throw by the tool given
the same namespace (``--namespace`` or ``--ros-args -r __ns:=``)."""

import copy
import json
import re
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from rclpy.qos import DurabilityPolicy

from pam_hybrid_control.config.params import load_params
from pam_hybrid_msgs_py import (
    LAST_SUMMARY,
    MONITOR_NODE,
    PLAN_EVENTS,
    PLAN_THROW,
    PLANNER_NODE,
    RESET,
)
from pam_hybrid_testing.ros_harness import NodeProcess, ros_env

NAMESPACE = "/arm1"
DEFAULTS_START_DELAY = load_params().planner["execution.start_delay"]
# A cheap plan: the motor-only start alone (about a second), with target tolerances
# it meets; the throw's names are under test here, not the planner.
CHEAP_PLANNER = {"solver.starts.pressure": ["motor_only"], "task.tolerance_theta": 0.1,
                 "task.tolerance_theta_dot": 1.0}


def namespaced_overlay(folder: Path, node: str, values: dict) -> list[str]:
    """A params file for ``node`` in :data:`NAMESPACE` (a plain ``node:`` key would
    match the root namespace only)."""
    path = folder / f"{node}.yaml"
    path.write_text(yaml.safe_dump({f"{NAMESPACE}/{node}": {"ros__parameters": values}}))
    return ["--params-file", str(path)]


@pytest.fixture(scope="module")
def namespaced_nodes(tmp_path_factory, ros_client):
    logs = tmp_path_factory.mktemp("logs")
    records = tmp_path_factory.mktemp("runs")
    remap = ["-r", f"__ns:={NAMESPACE}"]
    procs = {
        "plant": NodeProcess("pam_hybrid_sim.plant_node", logs, ros_args=remap),
        "planner": NodeProcess("pam_hybrid_control.ros.planner_node", logs, ros_args=[
            *remap, *namespaced_overlay(logs, PLANNER_NODE,
                                        {**CHEAP_PLANNER, "use_sim_time": True})]),
        # The repo's plant is a lockstep one: planner and monitor run on its /clock.
        "monitor": NodeProcess("pam_hybrid_control.ros.monitor_node", logs, ros_args=[
            *remap, *namespaced_overlay(logs, MONITOR_NODE, {"record_dir": str(records),
                                                             "use_sim_time": True})]),
    }
    for proc in procs.values():
        proc.start()
    try:
        for service, name in ((PLAN_THROW, "planner"), (RESET, "plant"),
                              (LAST_SUMMARY, "monitor")):
            ros_client.wait_for_service((service.type, f"{NAMESPACE}/{service.relative_name}"),
                                        timeout=180.0, process=procs[name])
        yield procs, records
    finally:
        for proc in procs.values():
            if proc.running:
                proc.stop()


def pam_hybrid(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pam_hybrid_control.tools.cli", *args],
                          capture_output=True, text=True, timeout=600, env=ros_env())


def thrown_record(result: subprocess.CompletedProcess, records: Path) -> dict:
    """The summary.json of the record ``pam-hybrid throw`` printed, after checking that
    its output reports a complete pressure-mode throw."""
    assert result.returncode == 0, result.stderr[-3000:]
    first, *_ = result.stdout.splitlines()
    header = re.fullmatch(r"throw \S+: pressure mode, feedforward, complete, (timing \w+).*",
                          first)
    assert header, first
    (record_line,) = [line for line in result.stdout.splitlines()
                      if line.startswith("  record: ")]
    record = Path(record_line.removeprefix("  record: "))
    assert record.parent == records.resolve()  # the namespaced monitor's own folder
    summary = json.loads((record / "summary.json").read_text())
    assert header.group(1) == f"timing {summary['timing']}"  # the record's own verdict
    return summary


def test_throw_with_namespace_reaches_the_namespaced_nodes(namespaced_nodes):
    _, records = namespaced_nodes
    summary = thrown_record(pam_hybrid("throw", "--namespace", NAMESPACE.lstrip("/"),
                                       "--mode", "pressure", "--timeout", "300"), records)
    assert summary["complete"] and summary["mode"] == "pressure"
    assert summary["samples"] > 0


def test_throw_with_ros_args_namespace_reaches_the_namespaced_nodes(namespaced_nodes):
    _, records = namespaced_nodes
    summary = thrown_record(pam_hybrid("throw", "--timeout", "300", "--ros-args",
                                       "-r", f"__ns:={NAMESPACE}"), records)
    assert summary["complete"]


def test_ctrl_c_mid_throw_exits_130_and_the_planner_cancels_the_throw(
        namespaced_nodes, ros_client):
    """SIGINT while the throw streams: the tool leaves its real ROS wait, asks the
    namespaced planner's cancel service, says so in one line and exits 130; the planner
    aborts the throw with the reason "cancelled"."""
    procs, _ = namespaced_nodes
    # Volatile: not the kept events of earlier throws, whose "started" would come at once.
    qos = copy.copy(PLAN_EVENTS.qos)
    qos.durability = DurabilityPolicy.VOLATILE
    events = replace(PLAN_EVENTS, name=f"{NAMESPACE}/{PLAN_EVENTS.name}", qos=qos)
    ros_client.subscribe(events)
    ros_client.wait_for_publishers(events)
    # The throw's first command 20 s of plant time (wall time, the plant idling at real
    # time) after its start: the throw streams until the SIGINT however loaded the machine
    # (beside CPU burners a lockstep throw, 3 s long, once finished before this client had
    # heard that it started).
    planner = f"{NAMESPACE.lstrip('/')}/{PLANNER_NODE}"
    ros_client.set_parameters(planner, {"execution.start_delay": 20.0})
    throw = subprocess.Popen(
        [sys.executable, "-m", "pam_hybrid_control.tools.cli", "throw", "--namespace",
         NAMESPACE.lstrip("/"), "--timeout", "300"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ros_env())
    try:
        ros_client.wait_for_messages(
            events, timeout=300.0, process=procs["planner"],
            predicate=lambda msg: json.loads(msg.data).get("event") == "started")
        throw.send_signal(signal.SIGINT)
        out, err = throw.communicate(timeout=60)
    finally:
        if throw.poll() is None:
            throw.kill()
            throw.communicate()
        ros_client.set_parameters(planner, {"execution.start_delay": DEFAULTS_START_DELAY})
    assert throw.returncode == 130, err[-3000:]
    lines = [line for line in err.splitlines() if not line.startswith("planning: ")]
    told = "the planner cancelled the throw (throw "
    assert len(lines) == 1 and lines[0].startswith(f"pam-hybrid: interrupted; {told}"), err
    assert lines[0].endswith(" cancelled while streaming)"), err
    assert out == ""
    aborted = ros_client.wait_until(
        lambda: [json.loads(m.data) for m in ros_client.subscribe(events).items
                 if json.loads(m.data).get("event") == "aborted"], 30.0, "the aborted event",
        procs["planner"])
    assert [event["reason"] for event in aborted] == ["cancelled"]
