"""Receding-horizon execution through the real nodes: a seeded throw on the `mild`
plant in ``execution.mode: mpc`` re-plans while it runs, hits the targets that
feed-forward misses, and the record holds every accepted re-plan."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap_ros2.reader import read_ros2_messages

from pam_hybrid_msgs_py import PLAN_EVENTS, parse_event
from pam_hybrid_testing.cluster import Cluster, request_throw, reset, wait_summary
from pam_hybrid_testing.ros_harness import RosTestClient


@pytest.fixture(scope="module")
def mild_mpc(tmp_path_factory: pytest.TempPathFactory,
             ros_client: RosTestClient) -> Iterator[Cluster]:
    nodes = Cluster(tmp_path_factory.mktemp("mpc_logs"), tmp_path_factory.mktemp("mpc_runs"),
                    overlays={"plant": {"mismatch.preset": "mild", "seed": 3},
                              "planner": {"execution.mode": "mpc"}})
    with nodes.running(ros_client):
        reset(ros_client, nodes)
        yield nodes


def test_mpc_throw_on_the_mild_plant_reaches_the_targets(mild_mpc: Cluster,
                                                         ros_client: RosTestClient) -> None:
    answer = request_throw(ros_client, mild_mpc, "pressure")
    assert answer["execution"] == "mpc"
    summary = wait_summary(ros_client, mild_mpc, answer["throw_id"])
    assert summary["complete"] is True, summary.get("incomplete_reason")
    # Feed-forward on this plant misses the release by ~45 mrad and the final angle
    # by ~34 mrad (docs/experiment.md); the re-plans must bring both within the targets.
    via, final = summary["via_error"], summary["final_error"]
    assert abs(via["theta"]) <= 0.010 and abs(via["theta_dot"]) <= 0.1, via
    assert abs(final["theta"]) <= 0.015 and abs(final["theta_dot"]) <= 0.3, final
    stats = summary["execution_stats"]["mpc"]
    assert stats["replans"] >= 70 and stats["accepted"] == stats["replans"], stats
    assert stats["late"] == 0 and stats["failed"] == 0, stats
    bag = str(next((Path(summary["record_path"]) / "bag").glob("*.mcap")))
    events = [parse_event(item.ros_msg)
              for item in read_ros2_messages(bag, topics=["/" + PLAN_EVENTS.name])]
    replans = [e for e in events if e["event"] == "replan"]
    assert len(replans) == stats["accepted"]
    assert all(e["throw_id"] == answer["throw_id"] and e["cost"] <= e["warm_cost"] * (1 + 1e-9)
               for e in replans)
    assert [e["step"] for e in replans] == sorted({e["step"] for e in replans})
    assert events[0]["event"] == "started" and events[-1]["event"] == "finished"
