"""Identification through the real nodes: ``pam-hybrid excite`` streams its excitation to
a plant with a known, seeded mismatch and the monitor records it like a throw;
``pam-hybrid identify`` recovers the mismatch from that record; the planner params file
it writes reaches the planner (in any namespace) and not the plant."""

import json
import subprocess
import sys

import pytest
import yaml

from pam_hybrid_msgs_py import LAST_SUMMARY, MONITOR_NODE, PLANNER_NODE, PLANT_NODE, RESET
from pam_hybrid_testing.ros_harness import NodeProcess, ros_env

# The plant's truth, relative to the model (0.272 kg m^2, 0.169 N m s/rad, force x1).
MISMATCH = {"mismatch.preset": "custom", "mismatch.inertia_scale": 1.15,
            "mismatch.friction_scale": 1.3, "mismatch.force_scale": 0.92,
            "mismatch.pressure_noise_pa": 2000.0, "mismatch.static_friction": 0.0,
            "seed": 5}
TRUTH = {"model.inertia": 0.272 * 1.15, "model.friction": 0.169 * 1.3,
         "model.force_scale": 0.92, "model.tau_fill": 0.08, "model.tau_vent": 0.4}


def pam_hybrid(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pam_hybrid_control.tools.cli", *args],
                          capture_output=True, text=True, timeout=600, env=ros_env())


def overlay(folder, node: str, values: dict) -> list[str]:
    """A params file for ``node`` (its own section beats the packaged file's, which
    ``-p`` would not)."""
    path = folder / f"{node}.yaml"
    path.write_text(yaml.safe_dump({f"/**/{node}": {"ros__parameters": values}}))
    return ["--params-file", str(path)]


@pytest.fixture(scope="module")
def plant_and_monitor(tmp_path_factory, ros_client):
    logs = tmp_path_factory.mktemp("logs")
    records = tmp_path_factory.mktemp("runs")
    procs = [NodeProcess("pam_hybrid_sim.plant_node", logs,
                         ros_args=overlay(logs, PLANT_NODE, MISMATCH)),
             NodeProcess("pam_hybrid_control.ros.monitor_node", logs,
                         ros_args=overlay(logs, MONITOR_NODE, {"record_dir": str(records)}))]
    for proc in procs:
        proc.start()
    try:
        for service, proc in ((RESET, procs[0]), (LAST_SUMMARY, procs[1])):
            ros_client.wait_for_service(service, timeout=180.0, process=proc)
        yield records
    finally:
        for proc in procs:
            if proc.running:
                proc.stop()


def test_identify_recovers_the_plants_mismatch_from_an_excitation(plant_and_monitor, tmp_path,
                                                                  ros_client):
    excited = pam_hybrid("excite", "--json", "--timeout", "120")
    assert excited.returncode == 0, excited.stderr[-3000:]
    summary = json.loads(excited.stdout)
    assert summary["complete"] and summary["mode"] == "excite"
    record = summary["record_path"]
    assert record.startswith(str(plant_and_monitor.resolve()))  # the monitor recorded it
    out = tmp_path / "fitted.yaml"
    identified = pam_hybrid("identify", record, "--json", "--out", str(out), "--record-dir",
                            str(tmp_path / "identify"))
    assert identified.returncode == 0, identified.stderr[-3000:]
    result = json.loads(identified.stdout)
    for key, truth in TRUTH.items():
        fitted = result["parameters"][key]
        assert fitted["excited"], key
        assert fitted["value"] == pytest.approx(truth, rel=0.02), key
    before, after = result["residuals"]["before"], result["residuals"]["after"]
    assert after["open_loop_mean_abs_error_theta_rad"] < \
        0.1 * before["open_loop_mean_abs_error_theta_rad"]
    # The planner file reaches the planner, in a namespace too; the plant keeps the model.
    assert list(yaml.safe_load(out.read_text())) == ["/**/pam_planner"]
    planner = NodeProcess("pam_hybrid_control.ros.planner_node", tmp_path,
                          ros_args=["--params-file", str(out), "-r", "__ns:=/arm2"]).start()
    try:
        ros_client.wait_for_node(PLANNER_NODE, timeout=120.0, namespace="/arm2",
                                 process=planner)
        values = ros_client.get_parameters(f"arm2/{PLANNER_NODE}", ["model.inertia",
                                                                    "model.force_scale"])
        assert values == {key: pytest.approx(result["parameters"][key]["value"])
                          for key in ("model.inertia", "model.force_scale")}
    finally:
        planner.stop()
    assert ros_client.get_parameters(PLANT_NODE, ["model.inertia"]) == {"model.inertia": 0.272}
