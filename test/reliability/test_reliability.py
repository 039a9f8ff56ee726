"""Reliability through the real nodes (issue 5): bad input, faults, load, and no record lost.

Every failure mode of ``docs/reliability.md`` is a scenario function in
:mod:`pam_hybrid_testing.scenarios` (with :mod:`~pam_hybrid_testing.parameter_fuzz` and
:mod:`~pam_hybrid_testing.params_files`), run against the three node executables as real
processes over real (localhost-only) DDS, with this process as the client. The tests here run
each scenario briefly (``make test``, about two minutes); ``benchmarks/soak.py`` (``make soak``)
runs the same functions long (1000+ parameter examples per node, a 10 s command flood, 20
planner kills, 100 throws, ...).

Clock mode: every scenario here exercises the plant in ``clock.mode: wall``
(:func:`~pam_hybrid_testing.scenarios.real_time_cluster`, as the soak; planner and monitor then
run on the wall clock): they measure real-time behaviour (the plant's ``command_timeout`` after
a planner kill, the planner's lag check during a SIGSTOP pause, a command flood at wall pace),
which a lockstep plant replaces by its ``clock.wait_timeout`` of wall time.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from rcl_interfaces.msg import ParameterValue

from pam_hybrid_msgs_py import JOINT_STATES, ns_from_time
from pam_hybrid_testing.cluster import DEFAULTS, NODE_NAMES, PERIOD_NS, Cluster, plant_time_ns
from pam_hybrid_testing.parameter_fuzz import explicit_changes, fuzz_parameters, send_change
from pam_hybrid_testing.params_files import bad_file_cases, params_file_errors
from pam_hybrid_testing.ros_harness import RosTestClient
from pam_hybrid_testing.scenarios import (
    command_flood,
    deviation_trial,
    monitor_stop_trial,
    planner_kill_trial,
    planner_pause_trial,
    plant_reset_trial,
    plant_restart_trial,
    real_time_cluster,
    repeat_on_pause,
    service_spam,
    unreachable_target,
    unusable_record_dir,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # mcap_ros2 internals

FUZZ_EXAMPLES = 300  # per node in make test; the soak runs 1000+


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory,
            ros_client: RosTestClient) -> Iterator[Cluster]:
    nodes = real_time_cluster(tmp_path_factory.mktemp("reliability_logs"),
                              tmp_path_factory.mktemp("reliability_runs"))
    with nodes.running(ros_client):
        yield nodes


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
        # Samples simulated after the baseline's restore (of model.control_period too): on a
        # busy machine samples of an earlier period can still be on their way.
        restored_ns = plant_time_ns(ros_client, nodes)
        joints = ros_client.wait_for_messages(
            JOINT_STATES, 25, process=nodes.procs["plant"],
            predicate=lambda m: ns_from_time(m.header.stamp) >= restored_ns)
        stamps = [ns_from_time(m.header.stamp) for m in joints]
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
    figures = repeat_on_pause(ros_client, nodes, command_flood, 2.0)
    assert figures["sent"] >= 1500  # about 1 kHz


def test_an_unreachable_target_is_refused_and_nothing_streams(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    unreachable_target(ros_client, nodes, {"task.via_theta_dot": 30.0})


@pytest.mark.parametrize("into", [0.5, 2.2])
def test_planner_killed_mid_throw_leaves_the_plant_safe_within_its_timeout(
        nodes: Cluster, ros_client: RosTestClient, into: float) -> None:
    # A planner's death pauses the plant process for whole seconds in a few % of the kills
    # here (DDS, not our logic; the soak counts them as failures): then the trial is run
    # again, at most four times, and the pause is reported.
    repeat_on_pause(ros_client, nodes, planner_kill_trial, into)


@pytest.mark.parametrize("into", [None, 0.8], ids=["before the first command", "mid-throw"])
def test_a_paused_planner_aborts_instead_of_sending_late_commands(
        nodes: Cluster, ros_client: RosTestClient, into: float | None) -> None:
    repeat_on_pause(ros_client, nodes, planner_pause_trial, into)


def test_plant_restarted_mid_throw_aborts_the_throw_and_its_record(
        nodes: Cluster, ros_client: RosTestClient) -> None:
    repeat_on_pause(ros_client, nodes, plant_restart_trial)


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
    # throw: the trial is then run again, at most four times, and the pause reported.
    repeat_on_pause(ros_client, nodes, monitor_stop_trial, sig)


@pytest.mark.parametrize("how", ["not a folder", "file size limit"])
def test_an_unusable_record_folder_is_reported_and_tracking_goes_on(
        nodes: Cluster, ros_client: RosTestClient, tmp_path: Path, how: str) -> None:
    repeat_on_pause(ros_client, nodes, unusable_record_dir, how, tmp_path)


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

