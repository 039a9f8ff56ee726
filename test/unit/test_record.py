"""The throw record: MCAP read back, rosbag2 layout, atomic finalise, crashes, write errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from datetime import UTC, datetime
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from pam_hybrid_control.recording.record import (
    BAG_FOLDER,
    ThrowRecord,
    csv_bytes,
    message_definition,
    recover_partials,
    type_hash,
)
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_STATES,
    PAM_CHANNELS,
    PAM_PRESSURE,
    PLAN_EVENTS,
    PLAN_PAM,
    PLAN_REFERENCE,
    TOPICS,
    joint_state_msg,
    pressure_msg,
    trajectory_msg,
)

# mcap_ros2.reader warns that it is deprecated; read_ros2_messages is what we test with.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

REPO = Path(__file__).resolve().parents[2]
WHEN = datetime(2025, 1, 31, 12, 0, 0, 123000, tzinfo=UTC)
T0_NS = 1_700_000_000_000_000_000


def qos_of(topic):
    return {"history": int(topic.qos.history), "depth": topic.qos.depth,
            "reliability": int(topic.qos.reliability), "durability": int(topic.qos.durability)}


def open_record(root: Path, **kwargs) -> ThrowRecord:
    record = ThrowRecord(root, "pressure", started={"throw_id": "t1", "mode": "pressure"},
                         when=WHEN, **kwargs)
    for topic in TOPICS:
        record.add_topic("/" + topic.name, topic.type_name, qos_of(topic))
    return record


def diagnostics(ticks: int) -> DiagnosticArray:
    status = DiagnosticStatus(name="pam_plant", level=DiagnosticStatus.OK,
                              values=[KeyValue(key="ticks", value=str(ticks)),
                                      KeyValue(key="saturations", value="0")])
    return DiagnosticArray(status=[status])


def test_message_definitions_are_rosbag2_ros2msg():
    text = message_definition("sensor_msgs/msg/JointState")
    lines = text.splitlines()
    assert "float64[] position" in lines
    # The top-level .msg first, without a delimiter, then each dependency once.
    assert not text.startswith("=")
    assert text.count("=" * 80 + "\nMSG: std_msgs/Header\n") == 1
    assert text.count("=" * 80 + "\nMSG: builtin_interfaces/Time\n") == 1
    assert text.index("MSG: std_msgs/Header") < text.index("MSG: builtin_interfaces/Time")
    trajectory = message_definition("trajectory_msgs/msg/JointTrajectory")
    assert [line for line in trajectory.splitlines() if line.startswith("MSG: ")] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
        "MSG: trajectory_msgs/JointTrajectoryPoint", "MSG: builtin_interfaces/Duration"]
    assert type_hash("sensor_msgs/msg/JointState").startswith("RIHS01_")


def test_bag_reads_back_with_schemas_and_rosbag2_metadata(tmp_path):
    record = open_record(tmp_path)
    js = [joint_state_msg(100.0 + 0.004 * k, 0.01 * k, 0.1 * k, 0.5) for k in range(20)]
    for k, msg in enumerate(js):
        record.write("/" + JOINT_STATES.name, serialize_message(msg), T0_NS + k * 4_000_000)
        record.write("/" + PAM_PRESSURE.name, serialize_message(pressure_msg(100.0, 0.25)),
                     T0_NS + k * 4_000_000 + 1)
    ref = trajectory_msg(100.0, 0.004, ["pam_joint"], [[0.1], [0.2]], [[1.0], [2.0]],
                         [[0.3], [0.0]])
    pam = trajectory_msg(100.0, 0.004, PAM_CHANNELS, [[1e5, 2e5, 0.1], [1e5, 2e5, 0.2]])
    record.write("/" + PLAN_REFERENCE.name, serialize_message(ref), T0_NS - 10)
    record.write("/" + PLAN_PAM.name, serialize_message(pam), T0_NS - 9)
    record.write("/" + PLAN_EVENTS.name, serialize_message(String(data='{"event": "x"}')),
                 T0_NS - 8)
    record.write("/" + DIAGNOSTICS.name, serialize_message(diagnostics(42)), T0_NS + 5)
    path = record.finalise({"throw_id": "t1", "mode": "pressure", "complete": True})
    assert path is not None and record.error is None
    assert path.name == "2025-01-31T12-00-00.123Z_pressure"
    bag = path / BAG_FOLDER / f"{path.name}_0.mcap"

    decoded = {}
    for m in read_ros2_messages(str(bag)):
        decoded.setdefault(m.channel.topic, []).append(m)
    assert {t: len(v) for t, v in decoded.items()} == {
        "/joint_states": 20, "/pam/pressure": 20, "/plan/reference": 1, "/plan/pam": 1,
        "/plan/events": 1, "/diagnostics": 1}
    first = decoded["/joint_states"][3]
    assert first.schema.name == "sensor_msgs/msg/JointState"
    assert first.schema.encoding == "ros2msg" and first.channel.message_encoding == "cdr"
    assert list(first.ros_msg.position) == [0.03] and list(first.ros_msg.velocity) == [
        pytest.approx(0.3)]
    assert first.ros_msg.header.stamp.sec == 100
    assert first.ros_msg.header.stamp.nanosec == 12_000_000
    assert first.log_time_ns == T0_NS + 12_000_000 and first.sequence_count == 3
    assert decoded["/pam/pressure"][0].ros_msg.fluid_pressure == pytest.approx(0.25e6)
    plan = decoded["/plan/reference"][0]
    assert plan.schema.name == "trajectory_msgs/msg/JointTrajectory"
    assert [list(p.positions) for p in plan.ros_msg.points] == [[0.1], [0.2]]
    assert plan.ros_msg.points[1].time_from_start.nanosec == 4_000_000
    assert list(decoded["/plan/pam"][0].ros_msg.joint_names) == list(PAM_CHANNELS)
    assert decoded["/plan/events"][0].ros_msg.data == '{"event": "x"}'
    status = decoded["/diagnostics"][0].ros_msg.status[0]
    assert status.name == "pam_plant" and status.values[0].value == "42"

    with open(bag, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"/" + t.name for t in TOPICS}
        js_channel = channels["/joint_states"]
        assert js_channel.metadata["topic_type_hash"] == type_hash("sensor_msgs/msg/JointState")
        assert yaml.safe_load(js_channel.metadata["offered_qos_profiles"])[0]["depth"] == 100
        schema = summary.schemas[js_channel.schema_id]
        assert schema.data.decode() == message_definition("sensor_msgs/msg/JointState")

    meta = yaml.safe_load((path / BAG_FOLDER / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap" and info["version"] == 8
    assert info["message_count"] == 44
    assert info["relative_file_paths"] == [bag.name]
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in info["topics_with_message_count"]}
    assert counts["/joint_states"] == 20 and counts["/tracking/error"] == 0
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"]
             for t in info["topics_with_message_count"]}
    assert types["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0_NS - 10
    assert info["duration"]["nanoseconds"] == 19 * 4_000_000 + 1 + 10


def test_finalise_is_atomic_and_writes_the_summary_and_the_callers_files(tmp_path):
    record = open_record(tmp_path)
    record.write("/joint_states", serialize_message(joint_state_msg(1.0, 0.0, 0.0, 0.0)), T0_NS)
    # While open: only the hidden partial folder exists.
    assert [p.name for p in tmp_path.iterdir()] == [".2025-01-31T12-00-00.123Z_pressure.partial"]
    path = record.finalise({"throw_id": "t1", "complete": False, "x": float("nan")},
                           {"table.csv": b"a,b\n1,2\n", "figure.png": b"\x89PNG"})
    assert path is not None
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    # Nothing else: no event.json, no partial files of the atomic writes.
    assert sorted(p.name for p in path.iterdir()) == ["bag", "figure.png", "summary.json",
                                                      "table.csv"]
    summary = json.loads((path / "summary.json").read_text())
    assert summary["record_path"] == str(path.resolve()) and summary["x"] is None
    assert summary["complete"] is False and summary["bag_messages"]["/joint_states"] == 1
    assert summary["bag_path"] == str((path / BAG_FOLDER).resolve())
    assert record.written_summary == summary
    assert (path / "table.csv").read_bytes() == b"a,b\n1,2\n"
    assert (path / "figure.png").read_bytes() == b"\x89PNG"
    # A second record at the same instant gets a name of its own.
    other = open_record(tmp_path)
    assert other.name == path.name + "-2"
    other.abandon()
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_finalise_refuses_files_that_would_overwrite_its_own(tmp_path):
    record = open_record(tmp_path)
    with pytest.raises(ValueError, match="summary.json"):
        record.finalise({"throw_id": "t1"}, {"summary.json": b"{}"})


def test_csv_bytes_writes_the_given_columns_exactly():
    rows = [{"k": 0, "x": 0.1, "y": None, "extra": 5}, {"k": 1, "x": 1e-17, "y": 2.5}]
    text = csv_bytes(("k", "x", "y"), rows).decode()
    assert text == "k,x,y\n0,0.1,\n1,1e-17,2.5\n"
    table = list(csv.DictReader(text.splitlines()))
    assert float(table[1]["x"]) == 1e-17 and table[0]["y"] == ""


CRASH = textwrap.dedent("""
    import os, sys
    from rclpy.serialization import serialize_message
    from pam_hybrid_control.recording.record import ThrowRecord
    from pam_hybrid_msgs_py import TOPICS, joint_state_msg
    root = sys.argv[1]
    done = ThrowRecord(root, "torque")
    for t in TOPICS:
        done.add_topic("/" + t.name, t.type_name)
    done.write("/joint_states", serialize_message(joint_state_msg(1.0, 0.5, 0.0, 0.0)), 1)
    assert done.finalise({"throw_id": "earlier", "complete": True}) is not None
    record = ThrowRecord(root, "pressure", started={"throw_id": "killed", "mode": "pressure"})
    for t in TOPICS:
        record.add_topic("/" + t.name, t.type_name)
    for k in range(3500):
        msg = joint_state_msg(1.0 + 0.004 * k, 0.001 * k, 0.0, 0.0)
        record.write("/joint_states", serialize_message(msg), 10**18 + k)
        if k == 2999:
            record.flush()  # as the monitor does periodically; the last 500 stay buffered
    os.kill(os.getpid(), 9)
""")


def run_python(script: str, *args: str, **kwargs) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True,
                          text=True, timeout=120, **kwargs)


def test_a_killed_writer_leaves_a_partial_folder_that_recovery_finalises(tmp_path,
                                                                         monkeypatch):
    result = run_python(CRASH, str(tmp_path))
    assert result.returncode == -signal.SIGKILL, result.stderr
    names = sorted(p.name for p in tmp_path.iterdir())
    finished = [n for n in names if not n.startswith(".")]
    partial = [n for n in names if n.endswith(".partial")]
    assert len(finished) == 1 and finished[0].endswith("_torque") and len(partial) == 1
    # The earlier record is intact; the killed one is not a finished record.
    earlier = tmp_path / finished[0]
    assert json.loads((earlier / "summary.json").read_text())["throw_id"] == "earlier"
    assert len(list(read_ros2_messages(str(next((earlier / "bag").glob("*.mcap")))))) == 1
    with pytest.raises(Exception):  # noqa: B017 - the torn MCAP has no summary section
        with open(next((tmp_path / partial[0] / "bag").glob("*.mcap")), "rb") as handle:
            make_reader(handle).get_summary().statistics  # noqa: B018

    logs: list[str] = []
    monkeypatch.chdir(tmp_path.parent)  # a record_dir relative to the working folder
    recovered = recover_partials(tmp_path.name, logs.append)
    assert len(recovered) == 1 and recovered[0].name.endswith("_pressure")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
    summary = json.loads((recovered[0] / "summary.json").read_text())
    assert summary["complete"] is False and summary["end_reason"] == "killed"
    assert summary["throw_id"] == "killed" and summary["mode"] == "pressure"
    assert summary["record_dir"] == str(tmp_path.resolve())  # shown resolved
    assert summary["record_path"] == str((tmp_path / recovered[0].name).resolve())
    messages = list(read_ros2_messages(str(next((recovered[0] / "bag").glob("*.mcap")))))
    # Everything flushed survives; what was still buffered in the writer is lost.
    assert len(messages) == 3000 and summary["recovered_messages"] == 3000
    assert [m.ros_msg.position[0] for m in messages[:3]] == [0.0, 0.001, 0.002]
    meta = yaml.safe_load((recovered[0] / "bag" / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["message_count"] == len(messages)
    assert logs and "recovered" in logs[0]
    assert recover_partials(tmp_path, logs.append) == []  # nothing left to do


def test_an_unwritable_record_dir_is_reported_once_and_never_raises(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    logs: list[str] = []
    record = open_record(blocker / "runs", log=logs.append)
    record.write("/joint_states", serialize_message(joint_state_msg(1.0, 0.0, 0.0, 0.0)), 1)
    assert record.finalise({"complete": True}) is None
    assert not record.ok and "cannot create the record folder" in record.error
    assert "Not a directory" in record.error
    assert len(logs) == 1 and "summary is kept" in logs[0]


DISK_FULL = textwrap.dedent("""
    import resource, signal, sys
    from rclpy.serialization import serialize_message
    from pam_hybrid_control.recording.record import ThrowRecord
    from pam_hybrid_msgs_py import TOPICS, joint_state_msg
    # A file-size limit makes writes fail with EFBIG, as a full disk does with ENOSPC.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))
    logs = []
    record = ThrowRecord(sys.argv[1], "pressure", log=logs.append, compression="none")
    for t in TOPICS:
        record.add_topic("/" + t.name, t.type_name)
    for k in range(5000):
        record.write("/joint_states",
                     serialize_message(joint_state_msg(1.0 + 0.004 * k, 0.0, 0.0, 0.0)), k)
    print(record.finalise({"complete": True}), record.error, len(logs), sep="|")
""")


def test_a_full_disk_is_reported_once_and_never_raises(tmp_path):
    result = run_python(DISK_FULL, str(tmp_path))
    assert result.returncode == 0, result.stderr
    final, error, logs = result.stdout.strip().split("|")
    assert final == "None" and "cannot write the bag" in error and "too large" in error
    assert logs == "1"
    assert list(tmp_path.iterdir()) == []  # the partial folder is removed, space freed
