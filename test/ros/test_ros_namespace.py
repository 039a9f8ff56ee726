"""Nodes under a namespace and with remaps, as real processes.

``-r __ns:=/arm1`` puts a node's parameters, services and relative topics under
``/arm1``; a params file keyed ``/arm1/<node>`` applies to it, and sections keyed for
another namespace (even with values that would be refused) do not.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from rcl_interfaces.srv import GetParameters

from pam_hybrid_msgs_py import JOINT_STATES, PAM_PRESSURE, PLAN_THROW, PLANNER_NODE
from pam_hybrid_testing.ros_harness import START_TIMEOUT, NodeProcess, RosTestClient

NAMESPACE = "/arm1"
PLANNER_MODULE = "pam_hybrid_control.ros.planner_node"


def wait_for_graph(client: RosTestClient, kind: str, node: str, namespace: str,
                   wanted: str, process: NodeProcess) -> set[str]:
    """The ``kind`` ("service" or "subscriber") names of ``namespace/node``, once the
    client's graph lists ``wanted`` among them."""
    by_node = {"service": client.node.get_service_names_and_types_by_node,
               "subscriber": client.node.get_subscriber_names_and_types_by_node}[kind]
    client.wait_for_node(node, START_TIMEOUT, namespace=namespace, process=process)

    def listed() -> set[str] | None:
        names = {name for name, _ in by_node(node, namespace)}
        return names if wanted in names else None

    return client.wait_until(listed, START_TIMEOUT, f"{kind} {wanted}", process)


def test_a_namespaced_planner_takes_its_own_sections_and_lives_under_the_namespace(
        ros_client: RosTestClient, node_process, tmp_path: Path) -> None:
    overlay = tmp_path / "arms.yaml"
    overlay.write_text(yaml.safe_dump({
        f"{NAMESPACE}/{PLANNER_NODE}": {"ros__parameters": {"task": {"mode": "torque"},
                                                            "lock_memory": False}},
        # Another arm's planner and the root one: not this node's, so neither their
        # values (bad ones here) nor rcl's application of them concern it.
        f"/arm2/{PLANNER_NODE}": {"ros__parameters": {"task": {"mode": "speed"}}},
        PLANNER_NODE: {"ros__parameters": {"task": {"horizon": -1.0}}},
    }))
    proc = node_process(PLANNER_MODULE, name="planner_arm1", ros_args=[
        "--params-file", str(overlay), "-r", f"__ns:={NAMESPACE}",
        "-r", f"{JOINT_STATES.name}:=/remapped/{JOINT_STATES.name}"])
    # Resent until answered: the first request may reach the node before it can answer.
    response = ros_client.call_resending(
        (GetParameters, f"{NAMESPACE}/{PLANNER_NODE}/get_parameters"),
        lambda: GetParameters.Request(names=["task.mode"]), START_TIMEOUT, proc)
    assert [v.string_value for v in response.values] == ["torque"]

    prefix = f"{NAMESPACE}/{PLANNER_NODE}/"
    services = wait_for_graph(ros_client, "service", PLANNER_NODE, NAMESPACE,
                              prefix + PLAN_THROW.name.removeprefix("~/"), proc)
    for service in ("get_parameters", "set_parameters", "describe_parameters"):
        assert prefix + service in services
    assert not any(name.startswith(f"/{PLANNER_NODE}/") for name in services)
    subscribed = wait_for_graph(ros_client, "subscriber", PLANNER_NODE, NAMESPACE,
                                f"/remapped/{JOINT_STATES.name}", proc)
    assert f"{NAMESPACE}/{PAM_PRESSURE.name}" in subscribed  # relative: under the namespace
    assert f"{NAMESPACE}/{JOINT_STATES.name}" not in subscribed  # remapped away
    assert proc.running
    assert "take_delivered" not in proc.log_text()


def test_a_bad_value_in_the_namespaced_section_ends_the_node_with_one_line(
        node_process, tmp_path: Path) -> None:
    overlay = tmp_path / "arm1_bad.yaml"
    overlay.write_text(yaml.safe_dump({
        f"{NAMESPACE}/*": {"ros__parameters": {"task": {"mode": "speed"}}}}))
    proc = node_process(PLANNER_MODULE, name="planner_arm1_bad", ros_args=[
        "--params-file", str(overlay), "-r", f"__ns:={NAMESPACE}"])
    assert proc.wait(START_TIMEOUT) == 2
    log = proc.log_text()
    assert f"{PLANNER_NODE}: error: {overlay}: parameter 'task.mode'" in log
    assert "Traceback" not in log
